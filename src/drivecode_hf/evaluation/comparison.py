"""Comparing arms and training seeds: per-sample errors, paired bootstraps between arms, intervals over seeds.

Owns the statistics the demo reports beside `evaluate_predictions` (one arm, one seed): the per-sample errors
that pair two arms on the same test samples, bootstrap CIs of the RMSE, the paired bootstrap of a reference arm
against each other arm, and the aggregation of an arm's metrics (and probe responses) over training seeds with
a t-interval. Pure numpy on top of `metrics`; it does not train, generate or format tables (`report`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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
# 0.975 quantiles of Student's t (df 1..10) for the intervals over training seeds.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def per_sample_errors(parsed: Sequence, targets: Sequence[dict]) -> dict[str, np.ndarray]:
    """Absolute speed / steering error and mean waypoint L2 per sample; NaN where that field did not parse."""
    n = len(targets)
    errors = {name: np.full(n, np.nan) for name in PAIRED_METRICS}
    for i, (answer, target) in enumerate(zip(parsed, targets)):
        # Each field on its own: an answer that lost its waypoints still has a speed error.
        if answer.speed is not None:
            errors["speed"][i] = abs(answer.speed - target["speed"])
        if answer.steer is not None:
            errors["steer"][i] = abs(answer.steer - target["steer"])
        if answer.waypoints is not None:
            pred = np.asarray(answer.waypoints, dtype=float)
            gt = np.asarray(target["waypoints"], dtype=float)
            errors["waypoint"][i] = float(np.linalg.norm(pred - gt, axis=-1).mean())
    return errors


def errors_by_group(errors: Sequence[dict[str, np.ndarray]], groups: Sequence[str]) -> dict[str, dict]:
    """One arm's speed / steering RMSE and mean waypoint L2 per group of test samples (e.g. their `origin`).

    `errors` holds `per_sample_errors` of each training seed on the same samples, `groups` each sample's group.
    Each value is the mean over seeds of the seed's statistic on the group's samples whose field parsed (a seed
    where none did is left out; NaN when no seed has one); `n` is the group's sample count. Groups sorted by name.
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
            out[group][key] = finite_mean([stat(e[name][mask], name) for e in errors])
    return out


def rmse_cis(errors: dict[str, np.ndarray], n_bootstrap: int, seed: int) -> dict[str, list[float]]:
    """`speed_rmse_ci` / `steer_rmse_ci`: bootstrap CIs of the RMSE over the samples whose field parsed."""
    return {
        f"{name}_rmse_ci": list(
            bootstrap_ci(errors[name][np.isfinite(errors[name])], stat=rmse, n=n_bootstrap, seed=seed)
        )
        for name in ("speed", "steer")
    }


def paired_comparisons(
    errors: dict[str, dict[str, np.ndarray]], reference: str, n_bootstrap: int, seed: int
) -> dict:
    """Paired bootstrap of `reference` minus each other arm, on samples both arms parsed."""
    out = {}
    for arm in errors:
        if arm == reference:
            continue
        out[f"{reference}_vs_{arm}"] = {}
        for metric in PAIRED_METRICS:
            a, b = errors[reference][metric], errors[arm][metric]
            both = np.isfinite(a) & np.isfinite(b)
            if both.sum() < 2:
                out[f"{reference}_vs_{arm}"][metric] = {
                    "n": int(both.sum()),
                    "error": "too few samples parsed by both",
                }
                continue
            stat = rmse if metric in ("speed", "steer") else np.mean
            res = paired_bootstrap(a[both], b[both], stat=stat, n=n_bootstrap, seed=seed)
            res["n"] = int(both.sum())
            res["statistic"] = "rmse" if metric in ("speed", "steer") else "mean"
            out[f"{reference}_vs_{arm}"][metric] = res
    return out


def seed_interval(values: Sequence[float]) -> list[float]:
    """95 % t-interval of the mean over training seeds (`[nan, nan]` with fewer than two finite values)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size < 2:
        return [math.nan, math.nan]
    half = _T975[min(v.size - 1, len(_T975)) - 1] * float(v.std(ddof=1)) / math.sqrt(v.size)
    return [float(v.mean() - half), float(v.mean() + half)]


def finite_mean(values: Sequence) -> float:
    """The mean of the finite values (None and NaN left out); NaN when there are none."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def aggregate_seeds(
    per_seed: Sequence[dict], pooled: dict[str, np.ndarray], n_bootstrap: int, seed: int
) -> dict:
    """One arm's metrics over training seeds: the mean of every number, `*_seeds` and `*_seed_ci` (t-interval over
    seeds) for the headline metrics, and `*_ci` recomputed on the samples pooled over seeds. One seed: unchanged."""
    if len(per_seed) == 1:
        return dict(per_seed[0])
    out: dict = {"n_seeds": len(per_seed)}
    for key, first in per_seed[0].items():
        if isinstance(first, (int, float, np.floating)) and not isinstance(first, bool):
            out[key] = finite_mean([m.get(key) for m in per_seed])
    for key in (*HEADLINE_METRICS, "mean_decode_steps", "ms_per_answer"):
        out[f"{key}_seeds"] = [m.get(key) for m in per_seed]
        out[f"{key}_seed_ci"] = seed_interval(out[f"{key}_seeds"])
    out.update(rmse_cis(pooled, n_bootstrap, seed))
    wp = pooled["waypoint"][np.isfinite(pooled["waypoint"])]
    out["waypoint_l2_ci"] = list(bootstrap_ci(wp, n=n_bootstrap, seed=seed))
    out["n"] = per_seed[0].get("n")
    out["text_tokenizer"] = per_seed[0].get("text_tokenizer")
    out["field_failures"] = {
        k: int(sum(m["field_failures"][k] for m in per_seed)) for k in per_seed[0].get("field_failures", {})
    }
    return out


def paired_over_seeds(
    per_seed: dict[str, Sequence[dict]],
    reference: str,
    keys: Sequence[str] = ("speed_rmse", "steer_rmse", "waypoint_l2"),
) -> dict:
    """Per other arm and metric: `reference` minus that arm seed by seed (`diffs`), their mean and t-interval."""
    out = {}
    for arm in per_seed:
        if arm == reference:
            continue
        out[f"{reference}_vs_{arm}"] = {
            key: {
                "diffs": (d := [a.get(key) - b.get(key) for a, b in zip(per_seed[reference], per_seed[arm])]),
                "mean": finite_mean(d),
                "ci": seed_interval(d),
            }
            for key in keys
        }
    return out


def aggregate_probe(per_seed: Sequence[dict]) -> dict:
    """Probe responses over seeds: the model's mean response and ratio to the expert, with t-intervals."""
    out = {}
    for family, first in per_seed[0].items():
        models = [p[family]["model"] for p in per_seed]
        ratios = [p[family]["ratio"] for p in per_seed]
        out[family] = {
            "model": finite_mean(models),
            "model_ci": first["model_ci"] if len(per_seed) == 1 else seed_interval(models),
            "ratio": finite_mean(ratios),
            "ratio_seeds": ratios,
            "ratio_seed_ci": seed_interval(ratios),
            "expert": first["expert"],
            "expert_ci": first["expert_ci"],
            "n_scenes": first["n_scenes"],
            "unit": first["unit"],
        }
    return out


__all__ = [
    "HEADLINE_METRICS",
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
]
