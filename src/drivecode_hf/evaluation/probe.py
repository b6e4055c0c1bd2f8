"""Number-sensitivity probe: does an answer move when one number of the prompt moves, as the expert's does?

The prompts come from `drivecode_hf.data.highway.sensitivity_probe_scenes`: copies of one scene that differ in
the leader's gap, its closing speed, the ego's lateral offset or its heading, each with the expert's own answer on that
copy. Per scene the response is the least-squares slope of the answer against the varied number; the probe
reports its mean over scenes (with a bootstrap CI) for a model and for the expert on the same scenes:

* `gap`: next speed per 10 m of leader gap (m/s per 10 m). An IDM driver slows for a near leader.
* `closing`: next speed per m/s of the leader's relative speed, its speed minus the ego's as the prompt states it
  (positive: pulling away, which lets one speed up; the opposite sign of a closing speed).
* `offset`: lateral position at 3 s per m of ego offset (about -1 for a driver that returns to its lane);
  `offset_left` / `offset_right`: the same from the pushes to one side only (a model may return from one side
  and not from the other, which the two-sided slope averages away).
* `heading`: lateral position at 3 s per degree of ego heading off its lane (about -1 m per degree: turned right,
  the expert steers back, and its path lies to the left of where the car points). A model whose waypoints
  ignore the heading keeps driving where it points and drifts out of its lane.

This module owns the arithmetic only (no simulator, no model).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .answers import ParsedAnswer
from .metrics import bootstrap_ci

__all__ = ["PROBE_UNITS", "probe_responses", "probe_samples"]

PROBE_UNITS = {
    "gap": ("speed", 10.0, "m/s per 10 m of gap"),
    "closing": ("speed", 1.0, "m/s per m/s of the leader's relative speed"),
    "offset": ("lateral", 1.0, "m of 3 s lateral position per m of offset"),
    "offset_left": ("lateral", 1.0, "the same, pushes to the left only"),
    "offset_right": ("lateral", 1.0, "the same, pushes to the right only"),
    "heading": ("lateral", 1.0, "m of 3 s lateral position per degree of heading"),
}
"""family -> (answer quantity, scale of the slope, unit text)."""

_ONE_SIDE = {"offset_left": ("offset", -1.0), "offset_right": ("offset", 1.0)}
"""Families measured on one side of another's rows: family -> (rows' family, sign of their `x`)."""


def probe_samples(rows: Sequence[dict]) -> list[dict]:
    """The probe prompts as samples for `training.experiment.generate_answers` (one human turn each)."""
    return [{"conversations": [{"from": "human", "value": row["prompt"]}]} for row in rows]


def _quantity(answer: Any, quantity: str) -> float | None:
    if isinstance(answer, ParsedAnswer):
        speed, waypoints = answer.speed, answer.waypoints
    else:
        speed, waypoints = answer.get("speed"), answer.get("waypoints")
    if quantity == "speed":
        return None if speed is None else float(speed)
    return None if not waypoints else float(waypoints[-1][1])


def _slopes(rows: Sequence[dict], answers: Sequence[Any], family: str) -> dict[int, float]:
    quantity, scale, _ = PROBE_UNITS[family]
    rows_family, side = _ONE_SIDE.get(family, (family, None))
    per_scene: dict[int, list[tuple[float, float]]] = {}
    for row, answer in zip(rows, answers):
        if row["family"] != rows_family or (side is not None and row["x"] * side <= 0):
            continue
        value = _quantity(answer, quantity)
        if value is not None and math.isfinite(value):
            per_scene.setdefault(row["scene"], []).append((row["x"], value))
    slopes = {}
    for scene, points in per_scene.items():
        xs = np.asarray([p[0] for p in points])
        if len(points) >= 2 and np.ptp(xs) > 0:
            slopes[scene] = float(np.polyfit(xs, [p[1] for p in points], 1)[0]) * scale
    return slopes


def probe_responses(
    rows: Sequence[dict], parsed: Sequence[ParsedAnswer], n_bootstrap: int = 1000, seed: int = 0
) -> dict[str, dict[str, Any]]:
    """The model's and the expert's response per probe family, on the scenes where both could be measured.

    Args:
        rows (`Sequence[dict]`): probe rows (`scene`, `family`, `x`, `targets`).
        parsed (`Sequence[ParsedAnswer]`): the model's parsed answers to `rows[i]["prompt"]`, same order.

    Returns:
        `{family: {"model", "model_ci", "expert", "expert_ci", "ratio", "n_scenes", "unit"}}`; `ratio` is the
        model's mean response over the expert's (1.0 = reacts as strongly as the expert).
    """
    if len(rows) != len(parsed):
        raise ValueError(f"probe_responses: {len(rows)} probe rows but {len(parsed)} answers")
    out: dict[str, dict[str, Any]] = {}
    for family in PROBE_UNITS:
        model = _slopes(rows, parsed, family)
        expert = _slopes(rows, [r["targets"] for r in rows], family)
        scenes = sorted(set(model) & set(expert))
        m = np.asarray([model[s] for s in scenes])
        e = np.asarray([expert[s] for s in scenes])
        m_mean = float(m.mean()) if m.size else math.nan
        e_mean = float(e.mean()) if e.size else math.nan
        out[family] = {
            "model": m_mean,
            "model_ci": list(bootstrap_ci(m, n=n_bootstrap, seed=seed)),
            "expert": e_mean,
            "expert_ci": list(bootstrap_ci(e, n=n_bootstrap, seed=seed)),
            "ratio": m_mean / e_mean if e.size and e_mean != 0 else math.nan,
            "n_scenes": len(scenes),
            "unit": PROBE_UNITS[family][2],
        }
    return out
