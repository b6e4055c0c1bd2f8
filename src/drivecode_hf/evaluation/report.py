"""Table cells: a number to fixed decimals, a number with its 95 % interval in brackets; `json_safe` for results.

Owns the formatting shared by the demo's `results.md`, the closed-loop table and the model card. Each caller
keeps its own look through parameters: the mark for a missing value (`missing`), whether non-numbers count as
missing (`numbers_only`), whether brackets stand without an interval (`always`). Computing intervals lives in
`metrics` / `comparison`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """`value` with non-finite floats as `None`, so results.json stays standard JSON (bucket edges use inf)."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value


def finite_number(value: Any) -> float | None:
    """`value` as a float when it is a finite int or float (not a bool; numpy's too: a `float32` metric had been
    shown as missing), else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    return float(value) if math.isfinite(value) else None


def fmt(value: Any, digits: int = 3, missing: str = "n/a", numbers_only: bool = False) -> str:
    """`value` with `digits` decimals; `missing` for None, a non-finite float or (with `numbers_only`) a non-number."""
    if numbers_only:
        value = finite_number(value)
    if value is None or (isinstance(value, (float, np.floating)) and not math.isfinite(value)):
        return missing  # (numpy's float32 NaN too, which had been written "nan")
    return f"{value:.{digits}f}"


def with_ci(
    value: Any,
    ci: Sequence | None,
    digits: int = 3,
    missing: str = "n/a",
    numbers_only: bool = False,
    always: bool = False,
) -> str:
    """`value [low, high]`, or just `value` when there is no interval: `ci` empty or None, its low None (or, with
    `numbers_only`, not a finite number). With `always`, the brackets stand regardless (`[–, –]` style)."""
    text = fmt(value, digits, missing, numbers_only)
    if not always and (not ci or ci[0] is None or (numbers_only and finite_number(ci[0]) is None)):
        return text
    low, high = ci[0], ci[1]
    return f"{text} [{fmt(low, digits, missing, numbers_only)}, {fmt(high, digits, missing, numbers_only)}]"


def metric_with_ci(
    metrics: Mapping,
    key: str,
    digits: int = 3,
    over_seeds: bool = True,
    missing: str = "n/a",
    numbers_only: bool = False,
) -> str:
    """`metrics[key]` with its interval: `{key}_seed_ci` (over training seeds, the interval that carries the
    seed-to-seed spread) when `over_seeds` and it is finite, else `{key}_ci` (bootstrap over samples)."""
    seed_ci = metrics.get(f"{key}_seed_ci") if over_seeds else None
    finite = seed_ci and seed_ci[0] is not None and math.isfinite(seed_ci[0])
    ci = seed_ci if finite else metrics.get(f"{key}_ci")
    return with_ci(metrics.get(key), ci, digits, missing, numbers_only)


__all__ = ["finite_number", "fmt", "json_safe", "metric_with_ci", "with_ci"]
