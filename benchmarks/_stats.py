"""What the benchmarks share: the median of per-pair ratios with its bootstrap interval."""

from __future__ import annotations

import math

import numpy as np

from drivecode_hf.evaluation.metrics import bootstrap_ci


def median_with_ci(values: list[float]) -> tuple[float, float, float]:
    """The median of `values` and a 95% percentile-bootstrap interval for it (fixed seed: reproducible); NaN
    bounds for a single value, which says nothing about its spread.

    With 5 values or fewer the interval is their range (min, max), whose coverage of the true median is below 95%
    (about 94% at 5, 75% at 3); the bootstrap holds roughly 90-95% from about 9 values. An interval that holds a target is
    inconclusive, not a pass."""
    low, high = bootstrap_ci(values, stat=np.median, n=2000) if len(values) > 1 else (math.nan, math.nan)
    return float(np.median(values)), low, high
