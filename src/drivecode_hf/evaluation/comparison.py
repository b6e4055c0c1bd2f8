"""Comparing arms and training seeds: per-sample errors, paired bootstraps between arms, intervals over seeds.

Owns the statistics the demo reports beside `evaluate_predictions` (one arm, one seed): the per-sample errors
that pair two arms on the same test samples, bootstrap CIs of the RMSE, the paired bootstrap of a reference arm
against each other arm, and the aggregation of an arm's metrics (and probe responses) over training seeds with
a t-interval. Pure numpy on top of `metrics`; it does not train, generate or format tables (`report`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import numpy as np

from .metrics import bootstrap_ci, paired_bootstrap, rmse

# The per-sample errors that pair two arms: absolute speed and steering error, mean waypoint L2.
PAIRED_METRICS = ("speed", "steer", "waypoint")
# The metrics given per seed (`*_seeds`) and with a t-interval over seeds (`*_seed_ci`).
HEADLINE_METRICS = (
    "speed_rmse",
    "steer_rmse",
    "waypoint_l2",
    "speed_mae",
    "heading_error",
    "accel_rmse",
    "parse_failures",
)


def _t_central(t: float, df: int) -> float:
    """`P(|T| <= t)` for Student's t with integer `df` (Abramowitz & Stegun 26.7.3 / 26.7.4, exact)."""
    theta = math.atan(t / math.sqrt(df))
    c2, term = math.cos(theta) ** 2, 1.0
    if df % 2:  # odd: (2 / pi) (theta + sin cos (1 + 2/3 c^2 + 2*4/(3*5) c^4 + ... up to c^(df-3)))
        total = 1.0 if df > 1 else 0.0
        for k in range(2, df - 1, 2):
            term *= c2 * k / (k + 1)
            total += term
        return 2 / math.pi * (theta + math.sin(theta) * math.cos(theta) * total)
    total = 1.0  # even: sin (1 + 1/2 c^2 + 1*3/(2*4) c^4 + ... up to c^(df-2))
    for k in range(1, df - 2, 2):
        term *= c2 * k / (k + 1)
        total += term
    return math.sin(theta) * total


@functools.cache
def _t975(df: int) -> float:
    """The 0.975 quantile of Student's t with `df` degrees of freedom, for the 95 % intervals over training seeds:
    12.706 for df 1, 2.228 for 10, 2.045 for 29, -> 1.960. Bisection of the exact CDF up to df 1000, beyond it
    the Cornish-Fisher series in 1 / df (off by < 1e-12 there)."""
    if df < 1:
        raise ValueError(f"_t975 needs df >= 1, got {df}")
    if df > 1000:
        z = 1.959963984540054
        return (
            z
            + (z**3 + z) / (4 * df)
            + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3)
            + (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / (92160 * df**4)
        )
    low, high = 1.959, 12.71  # the normal's quantile and df 1's bound every df's
    for _ in range(60):
        mid = (low + high) / 2
        low, high = (mid, high) if _t_central(mid, df) < 0.95 else (low, mid)
    return (low + high) / 2


def per_sample_errors(parsed: Sequence, targets: Sequence[dict]) -> dict[str, np.ndarray]:
    """Absolute speed / steering error and mean waypoint L2 per sample; NaN where that field did not parse, or the
    sample's target does not have it (`None` or absent: an OmniDrive row has no speed, a BDD-X row no waypoints),
    as `evaluate_predictions` scores a field only where the target has it."""
    if len(parsed) != len(targets):
        raise ValueError(f"per_sample_errors: {len(parsed)} answers but {len(targets)} targets")
    n = len(targets)
    errors = {name: np.full(n, np.nan) for name in PAIRED_METRICS}
    for i, (answer, target) in enumerate(zip(parsed, targets)):
        target = target or {}
        # Each field on its own: an answer that lost its waypoints still has a speed error.
        if answer.speed is not None and target.get("speed") is not None:
            errors["speed"][i] = abs(answer.speed - target["speed"])
        if answer.steer is not None and target.get("steer") is not None:
            errors["steer"][i] = abs(answer.steer - target["steer"])
        if answer.waypoints is not None and target.get("waypoints") is not None:
            pred = np.asarray(answer.waypoints, dtype=float)
            gt = np.asarray(target["waypoints"], dtype=float)
            if pred.shape != gt.shape:  # never broadcast one point against six
                raise ValueError(
                    f"sample {i}: waypoint shapes differ, prediction {pred.shape}, target {gt.shape}"
                )
            errors["waypoint"][i] = float(np.linalg.norm(pred - gt, axis=-1).mean())
    return errors


def errors_by_group(errors: Sequence[dict[str, np.ndarray]], groups: Sequence[str]) -> dict[str, dict]:
    """One arm's speed / steering RMSE and mean waypoint L2 per group of test samples (e.g. their `origin`).

    `errors` holds `per_sample_errors` of each training seed on the same samples, `groups` each sample's group.
    Each value is the mean over seeds of the seed's statistic on the group's samples whose field parsed (a seed
    where none did is left out; NaN when no seed has one); `n` is the group's sample count. With several seeds,
    `{key}_seeds` holds each seed's statistic (NaN where it is left out). Groups sorted by name.
    """
    labels = np.asarray(groups)
    if any(len(e[name]) != len(labels) for e in errors for name in PAIRED_METRICS):
        raise ValueError(
            f"errors_by_group: every error array must have one entry per group label ({len(labels)})"
        )

    def stat(values: np.ndarray, name: str) -> float:
        values = values[np.isfinite(values)]
        if not len(values):
            return math.nan
        return float(rmse(values)) if name != "waypoint" else float(values.mean())

    out = {}
    for group in sorted(set(groups)):
        mask = labels == group
        out[group] = {"n": int(mask.sum())}
        for name, key in (("speed", "speed_rmse"), ("steer", "steer_rmse"), ("waypoint", "waypoint_l2")):
            seeds = [stat(e[name][mask], name) for e in errors]
            out[group][key] = finite_mean(seeds)
            # (how many seeds a mean is over: a seed may parse no such field in the group)
            if len(errors) > 1:
                out[group][f"{key}_seeds"] = seeds
    return out


def _seed_stats(
    values: np.ndarray, keep: np.ndarray, idx: np.ndarray, stat: Callable[[np.ndarray], float]
) -> np.ndarray:
    """`stat` of each seed (row of `values`) on its kept entries of each resample (row of column indices `idx`):
    `(resamples, seeds)`, NaN where a seed keeps no entry of that resample. `np.mean` and `rmse` vectorised, the
    RMSE of each resample scaled by its largest |value| as `rmse` is (an error of 1e200 had squared to inf, and the
    interval, the paired difference and with it its p-value had been NaN, NaN and 0)."""
    out = np.full((len(idx), len(values)), np.nan)
    for s, (row, k) in enumerate(zip(values, keep)):
        picked, kept = row[idx], k[idx]
        if stat is np.mean or stat is rmse:
            power = 1 if stat is np.mean else 2
            count = kept.sum(axis=1)
            picked = np.where(kept, picked, 0.0)
            scale = np.ones(len(idx))
            if power == 2:
                largest = np.abs(picked).max(axis=1, initial=0.0)
                scale = np.where((largest > 0) & np.isfinite(largest), largest, 1.0)
            total = (picked / scale[:, None]) ** power
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = total.sum(axis=1) / count
            out[:, s] = np.where(count > 0, mean if power == 1 else scale * np.sqrt(mean), np.nan)
        else:
            out[:, s] = [stat(p[m]) if m.any() else math.nan for p, m in zip(picked, kept)]
    return out


def _mean_over_seeds(stats: np.ndarray) -> np.ndarray:
    """The mean over seeds (last axis) of the finite per-seed values, as `finite_mean` gives the headline; NaN
    where no seed has one."""
    finite = np.isfinite(stats)
    count = finite.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.where(finite, stats, 0.0).sum(axis=-1) / count, np.nan)


def seeds_statistic(errors: np.ndarray, stat: Callable[[np.ndarray], float] = np.mean) -> float:
    """The point estimate whose interval `seeds_bootstrap_ci` gives: the mean over training seeds of each seed's
    `stat` on its finite entries (a seed with none left out; NaN when no seed has one). `(N,)` or `(S, N)` as
    there; one seed gives `stat` of its finite values. With as many finite entries in every seed and `np.mean`, the
    mean of all finite entries."""
    v = np.atleast_2d(np.asarray(errors, dtype=float))
    keep = np.isfinite(v)
    if v.shape[0] == 1:
        return float(stat(v[0][keep[0]])) if keep.any() else math.nan
    return float(_mean_over_seeds(_seed_stats(v, keep, np.arange(v.shape[1])[None, :], stat))[0])


def seeds_bootstrap_ci(
    errors: np.ndarray, stat: Callable[[np.ndarray], float] = np.mean, n_bootstrap: int = 1000, seed: int = 0
) -> list[float]:
    """95 % percentile-bootstrap CI of the mean over training seeds of each seed's `stat` on its finite entries.

    `errors` is `(N,)` (one training seed) or `(S, N)`: S seeds' errors on the same N test samples. The test
    samples are resampled, each with all its seeds' errors: they are one draw of the test set, not S draws. In
    each resample every seed's `stat` is computed on its own finite entries and the S values averaged, the
    statistic `aggregate_seeds` reports (the mean of the per-seed RMSEs), not `stat` of all seeds' errors pooled.
    One seed gives `bootstrap_ci` over the finite values.
    """
    v = np.atleast_2d(np.asarray(errors, dtype=float))
    if v.shape[0] == 1:
        return list(bootstrap_ci(v[0][np.isfinite(v[0])], stat=stat, n=n_bootstrap, seed=seed))
    keep = np.isfinite(v)
    columns = keep.any(axis=0)
    v, keep = v[:, columns], keep[:, columns]
    if v.shape[1] < 2:  # no test sample, or one, which resamples to itself (as `bootstrap_ci`)
        return [math.nan, math.nan]
    idx = np.random.default_rng(seed).integers(0, v.shape[1], size=(n_bootstrap, v.shape[1]))
    stats = _mean_over_seeds(_seed_stats(v, keep, idx, stat))
    return [float(q) for q in np.quantile(stats, [0.025, 0.975])]


def seeds_paired_bootstrap(
    err_a: np.ndarray,
    err_b: np.ndarray,
    stat: Callable[[np.ndarray], float] = np.mean,
    n_bootstrap: int = 1000,
    seed: int = 0,
) -> dict:
    """`paired_bootstrap` of `stat(err_a) - stat(err_b)` on the entries both arms have (finite in both).

    `(N,)` or `(S, N)` arrays as in `seeds_bootstrap_ci`: with several seeds the test samples are resampled, each
    with all its seeds' errors in both arms, and the difference is the mean over seeds of each seed's
    `stat(a) - stat(b)` on its paired entries (with every entry paired, the difference of the two arms' headline
    means over seeds). `n` counts the paired entries (samples x seeds); none gives NaN throughout, `n = 0`; one
    sample (with any number of seeds) its difference, and NaN for the interval and the p-values.
    """
    a, b = np.atleast_2d(np.asarray(err_a, dtype=float)), np.atleast_2d(np.asarray(err_b, dtype=float))
    if a.shape != b.shape:
        raise ValueError(
            f"seeds_paired_bootstrap needs the same samples and seeds in both arms, got {a.shape} and {b.shape}"
        )
    both = np.isfinite(a) & np.isfinite(b)
    if a.shape[0] == 1 or not both.any():  # no paired entry: NaN throughout, as `paired_bootstrap` gives
        return paired_bootstrap(a[0], b[0], stat=stat, n=n_bootstrap, seed=seed)  # (it keeps finite pairs)
    columns = both.any(axis=0)
    a, b, both = a[:, columns], b[:, columns], both[:, columns]
    # Row 0: the observed sample (every column once); then the resamples, none for one sample (every resample of
    # it is that sample: no interval nor p-value, as `paired_bootstrap` gives for one pair).
    n_resamples = n_bootstrap if a.shape[1] > 1 else 0
    idx = np.random.default_rng(seed).integers(0, a.shape[1], size=(n_resamples, a.shape[1]))
    idx = np.concatenate([np.arange(a.shape[1])[None, :], idx])
    per_seed = _mean_over_seeds(_seed_stats(a, both, idx, stat) - _seed_stats(b, both, idx, stat))
    observed, diffs = per_seed[0], per_seed[1:]
    if not diffs.size:
        nan = math.nan
        return {"diff": float(observed), "ci": [nan, nan], "p_a_not_better": nan, "p_two_sided": nan,
                "n": int(both.sum())}  # fmt: skip
    low, high = np.quantile(diffs, [0.025, 0.975])
    ge, le = float(np.mean(diffs >= 0)), float(np.mean(diffs <= 0))
    return {
        "diff": float(observed),
        "ci": [float(low), float(high)],
        "p_a_not_better": ge,
        "p_two_sided": min(1.0, 2 * min(ge, le)),
        "n": int(both.sum()),
    }


def rmse_cis(errors: dict[str, np.ndarray], n_bootstrap: int, seed: int) -> dict[str, list[float]]:
    """`speed_rmse_ci` / `steer_rmse_ci`: bootstrap CIs of the RMSE over the samples whose field parsed (errors
    `(N,)` or `(S, N)`, see `seeds_bootstrap_ci`)."""
    return {
        f"{name}_rmse_ci": seeds_bootstrap_ci(errors[name], stat=rmse, n_bootstrap=n_bootstrap, seed=seed)
        for name in ("speed", "steer")
    }


def paired_comparisons(
    errors: dict[str, dict[str, np.ndarray]], reference: str, n_bootstrap: int, seed: int
) -> dict:
    """Paired bootstrap of `reference` minus each other arm, on samples both arms parsed.

    Each arm's errors are `(N,)` per metric, or `(S, N)` for S training seeds on the same N test samples: then the
    test samples are resampled with all their seeds (`seeds_paired_bootstrap`), and `n` counts samples x seeds.
    """
    out = {}
    for arm in errors:
        if arm == reference:
            continue
        out[f"{reference}_vs_{arm}"] = {}
        for metric in PAIRED_METRICS:
            a, b = errors[reference][metric], errors[arm][metric]
            # (numpy would broadcast one seed's row against several, or say only "could not be broadcast")
            if np.shape(a) != np.shape(b):
                raise ValueError(
                    f"paired_comparisons: {metric} errors of {reference!r} are shaped {np.shape(a)} but those of "
                    f"{arm!r} {np.shape(b)}; a paired comparison needs the same test samples (and seeds) in both arms"
                )
            both = np.isfinite(a) & np.isfinite(b)
            if both.sum() < 2:
                out[f"{reference}_vs_{arm}"][metric] = {
                    "n": int(both.sum()),
                    "error": "too few samples parsed by both",
                }
                continue
            stat = rmse if metric in ("speed", "steer") else np.mean
            res = seeds_paired_bootstrap(a, b, stat=stat, n_bootstrap=n_bootstrap, seed=seed)
            res["statistic"] = "rmse" if metric in ("speed", "steer") else "mean"
            out[f"{reference}_vs_{arm}"][metric] = res
    return out


# The range of a non-negative metric (an error, a count, a time), for `seed_interval`'s `bounds`.
NON_NEGATIVE = (0.0, math.inf)


def seed_interval(values: Sequence[float], bounds: tuple[float, float] | None = None) -> list[float]:
    """95 % t-interval of the mean over training seeds (`[nan, nan]` with fewer than two finite values).

    With `bounds` (the metric's range, e.g. `NON_NEGATIVE` or `(0, 1)`), the interval is cut at the range: a
    t-interval over few seeds (t = 12.7 for two) can reach values the metric cannot take, and as the true mean lies
    in the range, the cut interval covers it whenever the uncut one does (the same 95 %). The mean is unchanged."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size < 2:
        return [math.nan, math.nan]
    half = _t975(v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    low, high = float(v.mean() - half), float(v.mean() + half)
    if bounds is not None:
        low, high = max(low, bounds[0]), min(high, bounds[1])
    return [low, high]


def finite_mean(values: Sequence) -> float:
    """The mean of the finite values (None and NaN left out); NaN when there are none."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def aggregate_seeds(
    per_seed: Sequence[dict], pooled: dict[str, np.ndarray], n_bootstrap: int, seed: int
) -> dict:
    """One arm's metrics over training seeds: the mean of every number (of the seeds that have it; the counts `parse_failures`,
    `field_failures` and `field_evaluated` too: per seed, beside `n`), `*_seeds` and `*_seed_ci` (t-interval over
    seeds, cut at 0: see `seed_interval`) for the headline metrics, and `*_ci` recomputed from all seeds' errors (`pooled`: `(S, N)` per metric),
    resampling test samples with all their seeds (`seeds_bootstrap_ci`: the CI of the same mean of per-seed values
    as the headline). One seed: unchanged."""
    if len(per_seed) == 1:
        return dict(per_seed[0])
    out: dict = {"n_seeds": len(per_seed)}

    def number(value) -> bool:
        return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
            value, (bool, np.bool_)
        )

    # Every seed's keys, a number in any seed: seed 0's value alone had decided, and a key it had as None (a NaN
    # through results.json) or not at all was dropped with the other seeds' values (the headline cell "n/a").
    for key in dict.fromkeys(key for m in per_seed for key in m):
        values = [m.get(key) for m in per_seed]
        if any(number(v) for v in values):
            out[key] = finite_mean([v if number(v) else None for v in values])
    for key in (*HEADLINE_METRICS, "mean_decode_steps", "ms_per_answer"):  # errors, counts, times: all >= 0
        out[f"{key}_seeds"] = [m.get(key) for m in per_seed]
        out[f"{key}_seed_ci"] = seed_interval(out[f"{key}_seeds"], NON_NEGATIVE)
    out.update(rmse_cis(pooled, n_bootstrap, seed))
    out["waypoint_l2_ci"] = seeds_bootstrap_ci(pooled["waypoint"], n_bootstrap=n_bootstrap, seed=seed)
    out["n"] = per_seed[0].get("n")
    out["text_tokenizer"] = per_seed[0].get("text_tokenizer")
    # Per field, the mean count per seed, as `parse_failures` and beside `n` (the samples of one seed): a sum over
    # seeds had read as "6 of the 10 samples" for 2 failures in each of 3 seeds.
    for name in ("field_failures", "field_evaluated"):
        if name in per_seed[0]:
            out[name] = {k: finite_mean([m[name][k] for m in per_seed]) for k in per_seed[0][name]}
    return out


def paired_over_seeds(
    per_seed: dict[str, Sequence[dict]],
    reference: str,
    keys: Sequence[str] = ("speed_rmse", "steer_rmse", "waypoint_l2"),
) -> dict:
    """Per other arm and metric: `reference` minus that arm seed by seed (`diffs`), their mean and t-interval.

    `per_seed[arm][k]` is the arm's metrics of training seed `k`: every arm needs as many seeds, paired by position
    (an arm with a seed fewer is an error, not a shorter pairing). A metric missing (`None`) in a seed gives NaN
    there, left out of the mean and interval."""

    def value(metrics: dict, key: str) -> float:
        got = metrics.get(key)
        return math.nan if got is None else float(got)

    out = {}
    for arm in per_seed:
        if arm == reference:
            continue
        if len(per_seed[arm]) != len(per_seed[reference]):
            raise ValueError(
                f"paired_over_seeds: {len(per_seed[reference])} training seeds of {reference!r} but "
                f"{len(per_seed[arm])} of {arm!r}; seeds pair by position, so every arm needs the same seeds"
            )
        out[f"{reference}_vs_{arm}"] = {
            key: {
                "diffs": (
                    d := [value(a, key) - value(b, key) for a, b in zip(per_seed[reference], per_seed[arm])]
                ),
                "mean": finite_mean(d),
                "ci": seed_interval(d),
            }
            for key in keys
        }
    return out


def _missing(value) -> bool:
    return value is None or math.isnan(value)


def aggregate_probe(per_seed: Sequence[dict]) -> dict:
    """Probe responses over seeds: the model's mean response and ratio to the expert, with t-intervals.

    Each seed's expert is measured on the scenes that seed's model could be (`probe_responses`). Where every seed
    has the same scenes, the expert is the same for all (with its bootstrap CI over scenes); where they differ (a
    seed whose answers did not parse in a scene), the expert is the mean over seeds as the model's response is,
    with its t-interval, `n_scenes` the fewest any seed was measured on and `n_scenes_seeds` each seed's. A value
    None (a NaN read back from JSON) counts as missing, as NaN does."""
    out = {}
    for family, first in per_seed[0].items():
        models = [p[family]["model"] for p in per_seed]
        ratios = [p[family]["ratio"] for p in per_seed]
        experts = [p[family]["expert"] for p in per_seed]
        scenes = [p[family]["n_scenes"] for p in per_seed]
        # (seed 0's expert and scene count had been reported beside the other seeds' responses and ratios; None is a
        # NaN read back from JSON, and math.isnan(None) had raised TypeError)
        same = len(set(scenes)) == 1 and all(
            x == experts[0] or (_missing(x) and _missing(experts[0])) for x in experts
        )
        out[family] = {
            "model": finite_mean(models),
            "model_ci": first["model_ci"] if len(per_seed) == 1 else seed_interval(models),
            "ratio": finite_mean(ratios),
            "ratio_seeds": ratios,
            "ratio_seed_ci": seed_interval(ratios),
            "expert": first["expert"] if same else finite_mean(experts),
            "expert_ci": first["expert_ci"] if same else seed_interval(experts),
            "n_scenes": first["n_scenes"] if same else min(scenes),
            **({} if same else {"n_scenes_seeds": scenes}),
            "unit": first["unit"],
        }
    return out


__all__ = [
    "HEADLINE_METRICS",
    "NON_NEGATIVE",
    "PAIRED_METRICS",
    "aggregate_probe",
    "aggregate_seeds",
    "errors_by_group",
    "finite_mean",
    "paired_comparisons",
    "paired_over_seeds",
    "per_sample_errors",
    "rmse_cis",
    "seed_interval",
    "seeds_bootstrap_ci",
    "seeds_paired_bootstrap",
    "seeds_statistic",
]
