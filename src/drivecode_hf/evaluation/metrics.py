"""The paper's evaluation metrics (Evaluation Metrics section, Tables I, III, A1-A6), in plain numpy.

Numeric metrics: RMSE, MAE, `A_delta` (share of samples with |error| <= delta, Table I), mean point L2 over
waypoints, heading from the 2D direction with wrap-around, and the paper's normalised L2 norm ||e||_2 / N
(Tables III, A6 and A1's DriveGPT4-V2 rows). Robustness tables: buckets by ground-truth magnitude quantiles
(Table A3) and by sign (Table A4), each with its RMSE and a bootstrap 95 % CI; a paired bootstrap between two
arms. Text metrics: BLEU-4 and CIDEr (Table II) via pycocoevalcap's pure-Python scorers with our own tokeniser
(its PTB tokeniser needs Java).

Paper table -> `evaluate_predictions` key: Table I speed / turning angle RMSE and A_delta -> `speed_rmse`,
`speed_acc_{0.1,0.5,1,5}`, `steer_rmse`, `steer_acc_*`; Table II L2 -> `waypoint_l2` (mean point L2);
Tables III / A6 and the DriveGPT4-V2 rows of A1 "Theta / Point / Speed Error" -> `heading_norm_l2`,
`waypoint_norm_l2`, `speed_norm_l2` (||e||_2 / N; the paper's e_n is one error per sample: for a trajectory of
several points, that sample's mean point L2 / mean heading error); Table A5 and the DriveGPT4 rows of A1 "Theta / Speed Error"
are Table I's RMSE (7.71 / 1.08 for DriveCode in all three) -> `steer_rmse`, `speed_rmse`; Table A3 / A4 ->
`buckets["magnitude"]` / `buckets["sign"]` (RMSE per bucket, as the paper's buckets recombine to Table I's RMSE,
with its 95 % CI, N, and the MAE); the mean absolute errors are `speed_mae`, `steer_mae`, `heading_error`.

This module does not parse text (see `drivecode_hf.evaluation.answers`) and never drops a failed parse silently:
`evaluate_predictions` counts and lists them.
"""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from .answers import ParsedAnswer

__all__ = [
    "ACCURACY_DELTAS",
    "MAGNITUDE_QUANTILES",
    "SIGN_EPS",
    "accuracy_within",
    "bootstrap_ci",
    "bucket_by_magnitude",
    "bucket_by_sign",
    "evaluate_predictions",
    "heading_deg",
    "heading_error",
    "mae",
    "normalised_l2",
    "paired_bootstrap",
    "point_l2",
    "rmse",
    "text_metrics",
    "tokenize",
]

ACCURACY_DELTAS = (0.1, 0.5, 1.0, 5.0)
"""Thresholds of `A_delta` in Table I (same unit as the quantity: m/s for speed, degrees for angles)."""
MAGNITUDE_QUANTILES = (1 / 3, 2 / 3, 0.95)
"""Quantiles of |ground truth| that split the magnitude buckets (Table A3)."""
SIGN_EPS = 0.05
"""Half-width of the near-zero sign bucket [-0.05, 0.05] (Table A4)."""


def _arr(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _scale(e: np.ndarray) -> float:
    """The largest |e|, by which a root-sum-of-squares is scaled so that squaring a large error (a number
    ~1e154, a runaway answer) cannot overflow to inf; 1 when that is 0 or not finite."""
    m = float(np.max(np.abs(e))) if e.size else 0.0
    return m if 0.0 < m < math.inf else 1.0


def _mean(values: np.ndarray, axis: int | None = None) -> Any:
    """`np.mean`, but where its sum overflows finite values (errors near the float maximum, which `rmse` survives:
    `mae` had been inf) the mean of the values scaled by the largest |value|; exactly `np.mean` wherever that is
    finite."""
    with np.errstate(over="ignore"):
        out = np.mean(values, axis=axis)
    if np.all(np.isfinite(out)) or not np.all(np.isfinite(values)):
        return out
    m = _scale(values)
    return np.where(np.isfinite(out), out, m * np.mean(values / m, axis=axis))


def rmse(errors: Any) -> float:
    """Root mean square of `errors` (pred - gt), without overflow. NaN for an empty input."""
    e = _arr(errors).ravel()
    if not e.size:
        return math.nan
    m = _scale(e)
    return float(m * np.sqrt(np.mean((e / m) ** 2)))


def mae(errors: Any) -> float:
    """Mean absolute value of `errors`, without overflow. NaN for an empty input."""
    e = _arr(errors).ravel()
    return float(_mean(np.abs(e))) if e.size else math.nan


ACCURACY_ATOL = 1e-9
"""Slack on `|error| <= delta`: answers and targets are written with a few decimals, and the float difference of
two such values misses an exact delta by ~1e-14 (23.51 - 23.41 = 0.10000000000000142), which would count an
error of exactly delta as outside it about half the time."""


def accuracy_within(errors: Any, delta: float) -> float:
    """`A_delta` of Table I: percentage (0-100) of samples with |error| <= delta (up to `ACCURACY_ATOL`). NaN for
    an empty input."""
    e = _arr(errors).ravel()
    return float(100.0 * np.mean(np.abs(e) <= delta + ACCURACY_ATOL)) if e.size else math.nan


def heading_deg(points: Any) -> np.ndarray:
    """Heading (degrees) of 2D direction vectors, the paper's theta = -deg(arctan2(-p_y, p_x)).

    In our ego frame (x forward, y right) a positive heading points to the right; (0, 0) gives 0.

    Args:
        points (`array-like` of shape `(..., 2)`): direction vectors (e.g. waypoints seen from the ego).
    """
    p = _arr(points)
    if p.shape[-1] != 2:
        raise ValueError(f"heading_deg expects (..., 2) points, got shape {p.shape}")
    return -np.degrees(np.arctan2(-p[..., 1], p[..., 0]))


def _wrap_deg(d: np.ndarray) -> np.ndarray:
    """Wrap degrees to [-180, 180)."""
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def heading_error(pred_pts: Any, gt_pts: Any) -> np.ndarray:
    """Signed heading error (degrees, wrapped to [-180, 180)) between predicted and ground-truth directions.

    Args:
        pred_pts, gt_pts (`array-like` of shape `(..., 2)`): same shape.

    Returns:
        `np.ndarray` of shape `(...)`: `wrap(heading(pred) - heading(gt))`; 179 vs -179 degrees gives -2, not 358.
    """
    return _wrap_deg(heading_deg(pred_pts) - heading_deg(gt_pts))


def point_l2(pred_pts: Any, gt_pts: Any) -> np.ndarray:
    """Euclidean distance per point, `||p_hat - p||_2`; shape `(...)` for inputs `(..., 2)`."""
    a, b = _arr(pred_pts), _arr(gt_pts)
    if a.shape != b.shape or a.shape[-1] != 2:
        raise ValueError(f"point_l2 needs equal (..., 2) shapes, got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=-1)


def normalised_l2(errors: Any) -> float:
    """The paper's normalised L2 norm of a per-sample error sequence: `||[e_1, ..., e_N]||_2 / N`.

    Note this is not the RMS (`||e||_2 / sqrt(N)`): it shrinks as `1/sqrt(N)` for a fixed error level, which is
    why Table III's values are tiny. Compare it only between runs with the same N. NaN for an empty input.
    """
    e = _arr(errors).ravel()
    if not e.size:
        return math.nan
    m = _scale(e)
    return float(m * np.linalg.norm(e / m) / e.size)


def _check_bootstrap(n: Any, alpha: Any, name: str) -> None:
    """`n` resamples (an int >= 1) and `alpha` in (0, 1): n = 0 had failed inside `np.quantile` with 'index -1 is
    out of bounds', and alpha = 1.5 had given the interval (2.0, 1.5), its low above its high."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name}: n (resamples) must be an int >= 1, got {n!r}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"{name}: alpha must lie in (0, 1) (0.05 for a 95 % interval), got {alpha!r}")


def bootstrap_ci(
    values: Any,
    stat: Callable[[np.ndarray], float] = np.mean,
    n: int = 1000,
    seed: int = 0,
    alpha: float = 0.05,
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of `stat(values)`.

    Args:
        values (`array-like` of shape `(N,)`): per-sample values (e.g. absolute errors).
        stat (`Callable`, *optional*, defaults to `np.mean`): statistic of one resample.
        n (`int`, *optional*, defaults to 1000): resamples.
        seed (`int`, *optional*, defaults to 0): RNG seed (same seed -> same interval).
        alpha (`float`, *optional*, defaults to 0.05): 1 - confidence level.

    Returns:
        `(low, high)`; `(nan, nan)` for fewer than two values (one value resamples to itself: a zero-width
        interval would pass for certainty).
    """
    _check_bootstrap(n, alpha, "bootstrap_ci")
    v = _arr(values).ravel()
    if v.size < 2:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.size, size=(n, v.size))
    stats = np.array([stat(v[row]) for row in idx]) if stat is not np.mean else _mean(v[idx], axis=1)
    low, high = np.quantile(stats, [alpha / 2, 1 - alpha / 2])
    return (float(low), float(high))


def paired_bootstrap(
    err_a: Any,
    err_b: Any,
    stat: Callable[[np.ndarray], float] = np.mean,
    n: int = 1000,
    seed: int = 0,
    alpha: float = 0.05,
) -> dict[str, Any]:
    """Paired bootstrap of `stat(err_a) - stat(err_b)` over the same samples (e.g. two arms' absolute errors).

    Only the pairs finite in both arms count (a NaN is a sample that arm did not answer).

    Returns:
        `dict` with `diff` (observed difference; negative means arm A has the smaller error), `ci` ([low, high]),
        `p_a_not_better` (share of resamples with difference >= 0), `p_two_sided`
        (`min(1, 2 * min(share >= 0, share <= 0))`) and `n` (the pairs); all NaN and `n = 0` without a pair. One
        pair gives its difference, and NaN for the interval and the p-values: every resample of one pair is that
        pair, so a bootstrap would report a zero-width interval and p = 0 ("significant") for any difference.
    """
    _check_bootstrap(n, alpha, "paired_bootstrap")
    a, b = _arr(err_a).ravel(), _arr(err_b).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired_bootstrap needs the same samples in both arms, got {a.size} and {b.size}")
    both = np.isfinite(a) & np.isfinite(b)
    a, b = a[both], b[both]
    if a.size == 0:
        return {
            "diff": math.nan,
            "ci": [math.nan, math.nan],
            "p_a_not_better": math.nan,
            "p_two_sided": math.nan,
            "n": 0,
        }
    if a.size == 1:
        return {
            "diff": float(stat(a) - stat(b)),
            "ci": [math.nan, math.nan],
            "p_a_not_better": math.nan,
            "p_two_sided": math.nan,
            "n": 1,
        }
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.size, size=(n, a.size))
    if stat is np.mean:
        stat = _mean  # (the same values, but no overflow)
        diffs = _mean(a[idx], axis=1) - _mean(b[idx], axis=1)
    else:
        diffs = np.array([stat(a[row]) - stat(b[row]) for row in idx])
    low, high = np.quantile(diffs, [alpha / 2, 1 - alpha / 2])
    ge, le = float(np.mean(diffs >= 0)), float(np.mean(diffs <= 0))
    return {
        "diff": float(stat(a) - stat(b)),
        "ci": [float(low), float(high)],
        "p_a_not_better": ge,
        "p_two_sided": min(1.0, 2 * min(ge, le)),
        "n": int(a.size),
    }


def _bucket_summary(
    errors: np.ndarray, mask: np.ndarray, lo: float, hi: float, n_boot: int, seed: int
) -> dict:
    """One bucket's RMSE (what Tables A3 / A4 report: their buckets recombine to Table I's RMSE), its percentile
    bootstrap CI (that of the mean square, square-rooted: the same interval, sqrt being monotone), and the MAE.
    Errors whose squares overflow (1e200: the interval had been [x, nan]) take `rmse` per resample instead."""
    sel = errors[mask]
    with np.errstate(over="ignore"):
        squares = sel**2
    if np.all(np.isfinite(squares)):
        low, high = (math.sqrt(x) for x in bootstrap_ci(squares, n=n_boot, seed=seed))
    else:
        low, high = bootstrap_ci(sel, stat=rmse, n=n_boot, seed=seed)
    return {
        "range": [lo, hi],
        "n": int(sel.size),
        "rmse": rmse(sel),
        "ci": [low, high],  # (NaN for an empty bucket)
        "mae": mae(sel),
    }


def _check_finite_gt(gt: np.ndarray, name: str) -> None:
    """A NaN ground truth falls in no bucket (NaN quantiles had made every magnitude bucket empty, and the sign
    buckets left the sample out): refused, naming the first."""
    bad = np.flatnonzero(~np.isfinite(gt))
    if bad.size:
        raise ValueError(
            f"{name}: ground truth {bad[0]} is {float(gt[bad[0]])!r}, not finite ({bad.size} such)"
        )


def bucket_by_magnitude(
    gt: Any,
    abs_errors: Any,
    quantiles: Sequence[float] = MAGNITUDE_QUANTILES,
    n_boot: int = 1000,
    seed: int = 0,
    edges_from: Any = None,
) -> list[dict]:
    """Group samples by |ground truth| at the given quantiles and summarise each group's errors (Table A3).

    Edges are `[0, q_1, q_2, q_3, inf)` of |gt|; buckets are half-open `[lo, hi)`. Equal edges (many exact
    zeros, as for BDD-X turning angles) merge, so there may be fewer buckets, as in the paper's angle rows.

    Args:
        gt (`array-like` of shape `(N,)`): ground-truth values.
        abs_errors (`array-like` of shape `(N,)`): per-sample absolute errors.
        quantiles (`Sequence[float]`, *optional*, defaults to `(1/3, 2/3, 0.95)`).
        n_boot (`int`, *optional*, defaults to 1000): bootstrap resamples per bucket.
        seed (`int`, *optional*, defaults to 0).
        edges_from (`array-like`, *optional*): the ground truths whose |value| quantiles set the edges (default:
            `gt`). `evaluate_predictions` passes every target of the field, parsed or not, so that arms on the
            same test set share the edges, as the paper's table shares its "GT Value Range" column (per-arm
            quantiles of the parsed samples had moved with each arm's parse failures).

    Returns:
        `list[dict]`: per bucket `range` ([lo, hi]), `n`, `rmse`, `ci` (its 95 % interval, [low, high]) and
        `mae`.
    """
    mag, err = np.abs(_arr(gt).ravel()), np.abs(_arr(abs_errors).ravel())
    if mag.shape != err.shape:
        raise ValueError(f"bucket_by_magnitude: {mag.size} ground truths but {err.size} errors")
    _check_finite_gt(mag, "bucket_by_magnitude")
    if mag.size == 0:
        return []
    ref = mag if edges_from is None else np.abs(_arr(edges_from).ravel())
    _check_finite_gt(ref, "bucket_by_magnitude (edges_from)")
    inner = [float(q) for q in np.quantile(ref if ref.size else mag, list(quantiles))]
    edges = sorted(set([0.0, *inner]))
    edges.append(math.inf)
    out = []
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        mask = (mag >= lo) & (mag < hi)
        if (
            mask.any() or ((ref >= lo) & (ref < hi)).any()
        ):  # (an arm's empty share of a test-set bucket: n = 0)
            out.append(_bucket_summary(err, mask, lo, hi, n_boot, seed + k))
    return out


def bucket_by_sign(
    gt: Any,
    abs_errors: Any,
    eps: float = SIGN_EPS,
    n_boot: int = 1000,
    seed: int = 0,
) -> list[dict]:
    """Group samples by the sign of the ground truth: `(-inf, -eps)`, `[-eps, eps]`, `(eps, inf)` (Table A4).

    Returns:
        `list[dict]` of three buckets (empty ones have `n = 0` and NaN RMSE / CI / MAE), each with `name`
        ("negative", "near_zero", "positive"), `range`, `n`, `rmse`, `ci` (of the RMSE), `mae`.
    """
    g, err = _arr(gt).ravel(), np.abs(_arr(abs_errors).ravel())
    if g.shape != err.shape:
        raise ValueError(f"bucket_by_sign: {g.size} ground truths but {err.size} errors")
    _check_finite_gt(g, "bucket_by_sign")
    specs = [
        ("negative", g < -eps, -math.inf, -eps),
        ("near_zero", (g >= -eps) & (g <= eps), -eps, eps),
        ("positive", g > eps, eps, math.inf),
    ]
    return [
        {"name": name, **_bucket_summary(err, mask, lo, hi, n_boot, seed + k)}
        for k, (name, mask, lo, hi) in enumerate(specs)
    ]


def _target(t: Any, key: str) -> Any:
    if isinstance(t, ParsedAnswer):
        return getattr(t, key)
    if isinstance(t, Mapping):
        return t.get(key)
    if t is None:  # a sample without targets (`"targets": null`): no field to score, as `{}`
        return None
    raise TypeError(f"a target must be a dict or ParsedAnswer, got {type(t).__name__}")


def check_scoring_targets(samples: Sequence[Mapping[str, Any]], source: str) -> None:
    """Refuse, before any answer is generated, samples whose `targets` `evaluate_predictions` could not score:
    targets that are not a dict, a scored field that is not finite (NaN, inf: `evaluate_predictions` refuses it),
    waypoints that are not `N_WAYPOINTS` `(x, y)` pairs (the answers' count), named by `source`, index and id.
    (Loaders accept any count; rows without targets, or `"targets": null`, are scored on no field.)"""
    from .answers import N_WAYPOINTS

    for i, sample in enumerate(samples):
        where = f"{source}: sample {i} (id={sample.get('id')!r})"
        targets = sample.get("targets") or {}
        if not isinstance(targets, Mapping):
            raise ValueError(f"{where}: targets is a {type(targets).__name__}, not a dict of fields")
        waypoints = targets.get("waypoints")
        if waypoints is not None and (
            isinstance(waypoints, (str, bytes))
            or not hasattr(waypoints, "__len__")
            or any(isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 2 for p in waypoints)
        ):
            raise ValueError(
                f"{where}: targets['waypoints'] = {waypoints!r:.60} is not a list of (x, y) pairs, so it cannot "
                "be scored"
            )
        if waypoints is not None and len(waypoints) != N_WAYPOINTS:
            raise ValueError(
                f"{where}: targets['waypoints'] holds {len(waypoints)} "
                f"points; answers give {N_WAYPOINTS} (x, y) pairs, so it cannot be scored"
            )
        for key in SCORED_FIELDS:  # (before the answers: evaluate_predictions would refuse it after them all)
            value = targets.get(key)
            if value is not None and _non_finite(value):
                raise ValueError(
                    f"{where}: targets[{key!r}] = {value!r:.60} is not finite, so it cannot be scored (a "
                    "sample without the field holds None)"
                )


SCORED_FIELDS = ("speed", "steer", "accel", "waypoints")
"""The numeric answer fields `evaluate_predictions` scores, each on its own."""


def _non_finite(value: Any) -> bool:
    """A scored field's value (a number or `(x, y)` pairs) holding NaN or inf."""
    return not bool(np.all(np.isfinite(_arr(value))))


def _finite_fields(p: ParsedAnswer) -> ParsedAnswer:
    """`p` with each scored field holding NaN or inf failed (None, named in `failed_fields` and `error`), as
    `parse_answer` fails a non-finite number: a `ParsedAnswer` built by hand, from another model's output, may
    hold one, which would make the RMSE NaN and pass for an answered sample."""
    bad = [key for key in SCORED_FIELDS if getattr(p, key) is not None and _non_finite(getattr(p, key))]
    if not bad:
        return p
    errors = [p.error] if p.error else []
    errors += [f"{key}: not a finite number ({getattr(p, key)!r:.40})" for key in bad]
    return replace(
        p,
        **dict.fromkeys(bad),
        ok=False,
        error="; ".join(errors),
        failed_fields=[*p.failed_fields, *(key for key in bad if key not in p.failed_fields)],
    )


def evaluate_predictions(
    parsed: Sequence[ParsedAnswer],
    targets: Sequence[Mapping[str, Any] | ParsedAnswer],
    n_boot: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """All numeric metrics of one arm, each field scored on its own, with failed parses counted per field.

    A field is scored on every sample whose target has it and whose answer parsed it (an answer with only speed
    and steering, DriveGPT4-style, is scored on those two); `field_failures[field]` counts the samples whose
    target has the field but whose answer did not give it (a value that is NaN or inf counts as not given). Per
    sample `n`: speed error `e_n = v_hat - v`, steering error (degrees),
    acceleration error, point error = mean over waypoints of `||p_hat - p||_2`, heading error = mean over waypoints
    of |wrap(theta_hat - theta)| with theta the heading of each waypoint seen from the ego.

    Args:
        parsed (`Sequence[ParsedAnswer]`): predictions, from `parse_answer`.
        targets (`Sequence[dict]`): ground-truth `targets` dicts (or parsed reference answers), same order.
        n_boot (`int`, *optional*, defaults to 1000): bootstrap resamples for every CI.
        seed (`int`, *optional*, defaults to 0).

    Returns:
        `dict` with flat keys `n`, `n_evaluated` (every field its target has parsed), `parse_failures` (some failed),
        `field_failures` / `field_evaluated` (per field), `failed_indices`, `failure_reasons`,
        `speed_rmse`, `speed_mae`, `speed_acc_{0.1,0.5,1,5}` (percent), the same for `steer_*` and `accel_*`,
        `waypoint_l2`, `heading_error`, `speed_norm_l2`, `steer_norm_l2`, `waypoint_norm_l2`, `heading_norm_l2`,
        `*_ci` ([low, high] bootstrap CIs of the MAE-type entries) and `buckets` ({"magnitude": {quantity: [...]},
        "sign": {quantity: [...]}} for speed, steer and accel).

    Raises:
        `ValueError`: a target field that is NaN or inf (a target without the field is `None`).
    """
    if len(parsed) != len(targets):
        raise ValueError(f"evaluate_predictions: {len(parsed)} predictions but {len(targets)} targets")
    failed: list[int] = []
    reasons: dict[int, str] = {}
    rows: list[tuple[ParsedAnswer, Any]] = []
    field_failures = dict.fromkeys(SCORED_FIELDS, 0)
    field_evaluated = dict.fromkeys(SCORED_FIELDS, 0)
    for i, (p, t) in enumerate(zip(parsed, targets)):
        if not isinstance(p, ParsedAnswer):
            raise TypeError(f"prediction {i} is a {type(p).__name__}, not a ParsedAnswer (use parse_answer)")
        p = _finite_fields(p)
        for key in SCORED_FIELDS:
            if _target(t, key) is None:
                continue  # the dataset has no such field for this sample: nothing to score or to fail
            if _non_finite(_target(t, key)):
                raise ValueError(
                    f"evaluate_predictions: target {i} has {key} = {_target(t, key)!r:.60}, not finite; a target "
                    "without the field is None"
                )
            if getattr(p, key) is None:
                field_failures[key] += 1
            else:
                field_evaluated[key] += 1
        # A sample fails when a field its target has did not parse (DriveGPT4-style targets: speed and steer), or
        # is not there at all (a ParsedAnswer built by hand, `ok` and without the field, had counted as evaluated
        # while `field_failures` counted the field).
        wanted = [key for key in (*SCORED_FIELDS, "action", "justification") if _target(t, key) is not None]
        missing = [key for key in wanted if key in p.failed_fields or getattr(p, key) is None]
        if missing or (not p.ok and not p.failed_fields):
            failed.append(i)
            reasons[i] = p.error or "; ".join(f"{key}: missing" for key in missing) or "unparsed"
        rows.append((p, t))

    out: dict[str, Any] = {
        "n": len(parsed),
        "n_evaluated": len(parsed) - len(failed),
        "parse_failures": len(failed),
        "field_failures": field_failures,
        "field_evaluated": field_evaluated,
        "failed_indices": failed,
        "failure_reasons": reasons,
    }
    buckets: dict[str, dict[str, list]] = {"magnitude": {}, "sign": {}}
    for key, name in (("speed", "speed"), ("steer", "steer"), ("accel", "accel")):
        pairs = [(p_val, _target(t, key)) for p, t in rows if (p_val := getattr(p, key)) is not None]
        pairs = [(a, b) for a, b in pairs if b is not None]
        pred = _arr([a for a, _ in pairs])
        gt = _arr([b for _, b in pairs])
        err = pred - gt
        out[f"{name}_rmse"] = rmse(err)
        out[f"{name}_mae"] = mae(err)
        out[f"{name}_mae_ci"] = list(bootstrap_ci(np.abs(err), n=n_boot, seed=seed))
        for d in ACCURACY_DELTAS:
            out[f"{name}_acc_{d:g}"] = accuracy_within(err, d)
        out[f"{name}_norm_l2"] = normalised_l2(err)
        every_gt = [v for t in targets if (v := _target(t, key)) is not None]  # (parsed or not: shared edges)
        buckets["magnitude"][name] = bucket_by_magnitude(
            gt, np.abs(err), n_boot=n_boot, seed=seed, edges_from=every_gt
        )
        buckets["sign"][name] = bucket_by_sign(gt, np.abs(err), n_boot=n_boot, seed=seed)

    l2s, heads = [], []
    for p, t in rows:
        gt_wp = _target(t, "waypoints")
        if gt_wp is None or p.waypoints is None:
            continue
        a, b = _arr(p.waypoints), _arr(gt_wp)
        if a.shape != b.shape:
            raise ValueError(
                f"waypoint shapes differ: prediction {a.shape}, target {b.shape} (check_scoring_targets names such "
                "samples before any answer is generated)"
            )
        l2s.append(float(point_l2(a, b).mean()))
        heads.append(float(np.abs(heading_error(a, b)).mean()))
    out["waypoint_l2"] = float(_mean(_arr(l2s))) if l2s else math.nan
    out["waypoint_l2_ci"] = list(bootstrap_ci(l2s, n=n_boot, seed=seed))
    out["waypoint_norm_l2"] = normalised_l2(l2s)
    out["heading_error"] = float(np.mean(heads)) if heads else math.nan
    out["heading_error_ci"] = list(bootstrap_ci(heads, n=n_boot, seed=seed))
    out["heading_norm_l2"] = normalised_l2(heads)
    out["buckets"] = buckets
    return out


# ------------------------------------------------------------------------------------------------------------
# Text metrics
# ------------------------------------------------------------------------------------------------------------

# A word of letters and digits of any script (`[^\W_]`; ASCII letters only had split "fährt" into "f hrt" and
# read "前方道路畅通" as no word at all, which the PTB tokeniser keeps whole), "it's" and "3.5" whole.
_TOKEN_RE = re.compile(r"[^\W_]+(?:['.][^\W_]+)*")


def tokenize(text: str) -> str:
    """Lower-case, keep word/number tokens, drop punctuation (an approximation of the COCO PTB tokeniser,
    which needs Java); returns the tokens joined by spaces, as pycocoevalcap's scorers expect. An ASCII text's
    tokens are its runs of `[a-z0-9]` (joined by ' or .); other scripts' letters are word letters too."""
    return " ".join(_TOKEN_RE.findall(str(text).lower()))


def text_metrics(
    preds: Sequence[str], refs: Sequence[str | Sequence[str]], tokenizer: str = "auto"
) -> dict[str, float | str]:
    """Corpus BLEU-4 and CIDEr (pycocoevalcap's `Bleu(4)` and `Cider`) of generated justifications.

    Args:
        preds (`Sequence[str]`): one generated sentence per sample.
        refs (`Sequence[str]` or `Sequence[Sequence[str]]`): one reference (or a list of references) per sample,
            none blank (a sample without a reference is a `ValueError` naming it: leave such samples out).
        tokenizer (`str`, *optional*, defaults to `"auto"`): `"ptb"` is the COCO reference's PTB tokeniser
            (pycocoevalcap runs it in Java), `"regex"` the pure-Python approximation `tokenize`; `"auto"` takes
            PTB when a `java` executable is on the PATH. Scores from the two are close but not identical.

    Returns:
        `dict` with `bleu4` (0-1, pycocoevalcap's corpus BLEU-4; Table II reports x100), `cider` (CIDEr-D as in
        pycocoevalcap; its IDF comes from the references, so it is 0 for a single sample) and `text_tokenizer`
        (`"ptb"` or `"regex"`: which one produced them).
    """
    if len(preds) != len(refs):
        raise ValueError(f"text_metrics: {len(preds)} predictions but {len(refs)} references")
    if tokenizer not in ("auto", "ptb", "regex"):
        raise ValueError(f"text_metrics: tokenizer must be 'auto', 'ptb' or 'regex', got {tokenizer!r}")
    use_ptb = tokenizer == "ptb" or (tokenizer == "auto" and shutil.which("java") is not None)
    if use_ptb and shutil.which("java") is None:
        raise RuntimeError(
            "text_metrics: tokenizer='ptb' runs the COCO PTB tokeniser in Java; no `java` on PATH"
        )
    name = "ptb" if use_ptb else "regex"
    if not preds:
        return {"bleu4": math.nan, "cider": math.nan, "text_tokenizer": name}
    try:
        from pycocoevalcap.bleu.bleu import Bleu
        from pycocoevalcap.cider.cider import Cider
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError('BLEU/CIDEr need pycocoevalcap: pip install "drivecode_hf[metrics]"') from err
    ref_lists = {i: [r] if isinstance(r, str) else list(r or []) for i, r in enumerate(refs)}
    # A sample without a reference is refused: a blank one had been scored against nothing, lowering BLEU-4 and
    # CIDEr; None and [] had raised a bare TypeError / AssertionError.
    for i, rs in ref_lists.items():
        if not rs or not all(isinstance(r, str) and r.strip() for r in rs):
            raise ValueError(
                f"text_metrics: reference {i} is {refs[i]!r:.60}; each sample needs a non-empty reference text "
                "(or a list of them): leave out the samples without one"
            )
    if use_ptb:  # the COCO reference tokenisation (Java)
        from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

        # One line per text, its whitespace runs as single spaces: pycocoevalcap writes the texts one a line and
        # reads the Java tokeniser's lines back in order, replacing only "\n" in them, so a text holding "\r\n",
        # "\u2028" or "\x0c" (a line break to Java) had become two lines and every later text had been scored
        # against the reference of the one before it. (The tokeniser splits on whitespace: the same tokens.)
        def one_line(text: Any) -> str:
            return " ".join(str(text).split())

        ptb = PTBTokenizer()
        res = ptb.tokenize({i: [{"caption": one_line(p)}] for i, p in enumerate(preds)})
        res = {i: [t or "<empty>" for t in v] for i, v in res.items()}
        gts = ptb.tokenize({i: [{"caption": one_line(r)} for r in v] for i, v in ref_lists.items()})
    else:
        res = {i: [tokenize(p) or "<empty>"] for i, p in enumerate(preds)}
        gts = {i: [tokenize(r) for r in v] for i, v in ref_lists.items()}
    # A reference of punctuation only ("...") tokenises to nothing: it had been scored as a blank one is.
    for i, rs in gts.items():
        if not all(r.strip() for r in rs):
            raise ValueError(
                f"text_metrics: reference {i} is {refs[i]!r:.60}, which holds no word once tokenised; each sample "
                "needs a non-empty reference text (or a list of them): leave out the samples without one"
            )
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    cider, _ = Cider().compute_score(gts, res)
    return {"bleu4": float(bleu[3]), "cider": float(cider), "text_tokenizer": name}
