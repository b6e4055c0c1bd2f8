"""The number-sensitivity probe: slopes per scene, model against expert on the same scenes."""

from __future__ import annotations

import math

import pytest

from drivecode_hf.evaluation.answers import ParsedAnswer
from drivecode_hf.evaluation.probe import probe_responses


def _rows():
    rows = []
    for scene in range(3):
        for gap in (8.0, 16.0, 40.0):
            rows.append({"scene": scene, "family": "gap", "x": gap, "targets": {"speed": 10.0 + 0.08 * gap}})
        for offset in (-0.5, 0.5):
            wp = [[5.0 * k, -offset] for k in range(1, 7)]
            rows.append(
                {"scene": scene, "family": "offset", "x": offset, "targets": {"speed": 10.0, "waypoints": wp}}
            )
    return rows


def test_a_model_that_copies_the_expert_responds_fully_and_a_deaf_one_not_at_all():
    rows = _rows()
    copying = [
        ParsedAnswer(speed=r["targets"]["speed"], waypoints=r["targets"].get("waypoints")) for r in rows
    ]
    deaf = [ParsedAnswer(speed=12.0, waypoints=[(5.0 * k, 0.0) for k in range(1, 7)]) for _ in rows]
    full = probe_responses(rows, copying, n_bootstrap=50)
    assert full["gap"]["expert"] == pytest.approx(0.8)  # m/s per 10 m
    assert full["gap"]["ratio"] == pytest.approx(1.0) and full["offset"]["ratio"] == pytest.approx(1.0)
    assert full["offset"]["expert"] == pytest.approx(-1.0) and full["gap"]["n_scenes"] == 3
    none = probe_responses(rows, deaf, n_bootstrap=50)
    assert none["gap"]["model"] == pytest.approx(0.0, abs=1e-9) and none["gap"]["ratio"] == pytest.approx(
        0.0, abs=1e-9
    )
    assert math.isnan(none["closing"]["ratio"])  # no closing rows: not measured, not zero


def test_unparsed_answers_drop_their_points_and_a_count_mismatch_is_an_error():
    rows = _rows()
    answers = [ParsedAnswer(speed=None) for _ in rows]
    assert probe_responses(rows, answers, n_bootstrap=20)["gap"]["n_scenes"] == 0
    with pytest.raises(ValueError, match="probe rows"):
        probe_responses(rows, answers[:-1])


def test_one_sided_offset_probes_see_a_model_that_returns_from_one_side_only():
    """Pushed right it steers back like the expert, pushed left it does not: the two-sided slope is half the
    expert's, `offset_right` is the expert's and `offset_left` is zero."""
    rows = []
    for scene in range(3):
        for offset in (-0.6, -0.3, 0.3, 0.6):
            wp = [[5.0 * k, -offset] for k in range(1, 7)]
            rows.append({"scene": scene, "family": "offset", "x": offset, "targets": {"waypoints": wp}})
    one_sided = [
        ParsedAnswer(speed=10.0, waypoints=[(5.0 * k, -max(r["x"], 0.0)) for k in range(1, 7)]) for r in rows
    ]
    out = probe_responses(rows, one_sided, n_bootstrap=20)
    assert out["offset_right"]["ratio"] == pytest.approx(1.0) and out["offset_left"][
        "ratio"
    ] == pytest.approx(0.0)
    assert out["offset_left"]["expert"] == pytest.approx(-1.0) and out["offset_left"]["n_scenes"] == 3
    assert 0.3 < out["offset"]["ratio"] < 0.7


def test_the_heading_probe_tells_a_model_that_drives_where_it_points_from_one_that_returns():
    """Turned off its lane, the expert's 3 s point lies on the lane's centre line (about -1 m per degree in the
    ego frame); a model whose waypoints run straight ahead whatever the heading has response 0."""
    rows = []
    for scene in range(3):
        for heading in (-3.0, -1.5, 1.5, 3.0):
            wp = [[10.0 * k, -10.0 * k * math.sin(math.radians(heading))] for k in range(1, 7)]
            rows.append({"scene": scene, "family": "heading", "x": heading, "targets": {"waypoints": wp}})
    returning = [ParsedAnswer(speed=10.0, waypoints=r["targets"]["waypoints"]) for r in rows]
    straight = [ParsedAnswer(speed=10.0, waypoints=[(10.0 * k, 0.0) for k in range(1, 7)]) for _ in rows]
    full, deaf = (
        probe_responses(rows, returning, n_bootstrap=20),
        probe_responses(rows, straight, n_bootstrap=20),
    )
    assert full["heading"]["expert"] == pytest.approx(-60.0 * math.pi / 180.0, rel=1e-3)  # m per degree
    assert full["heading"]["ratio"] == pytest.approx(1.0) and full["heading"]["n_scenes"] == 3
    assert deaf["heading"]["ratio"] == pytest.approx(0.0, abs=1e-9)
    assert full["heading"]["unit"] == "m of 3 s lateral position per degree of heading"
    assert math.isnan(full["offset"]["ratio"])  # heading rows are no offset rows


def test_the_closing_slope_is_per_m_s_of_the_leaders_relative_speed_not_of_a_closing_speed():
    """The `closing` rows' x is the leader's speed minus the ego's (`place_leader`; the prompt's "relative speed"):
    an expert that slows for a leader 4 m/s slower has a positive slope. Its unit had said "per m/s of closing
    speed", whose sign is the opposite: +0.16 read as speeding up when the leader closes in."""
    rows = [
        {"scene": 0, "family": "closing", "x": rel, "targets": {"speed": 17.0 + 0.25 * rel}}
        for rel in (-4.0, -2.0, 0.0, 2.0)
    ]
    out = probe_responses(rows, [ParsedAnswer(speed=r["targets"]["speed"]) for r in rows], n_bootstrap=20)
    assert out["closing"]["expert"] == pytest.approx(0.25)
    assert out["closing"]["unit"] == "m/s per m/s of the leader's relative speed"
    assert "closing speed" not in out["closing"]["unit"]
