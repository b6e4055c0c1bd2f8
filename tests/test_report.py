"""Table cells (`evaluation.report`): one formatter, each caller's look kept by its parameters."""

from __future__ import annotations

import math

import numpy as np

from drivecode_hf.evaluation.report import finite_number, fmt, metric_with_ci, with_ci


def test_fmt_marks_missing_values_the_callers_way():
    assert fmt(1.23456) == "1.235"
    assert fmt(np.float64(2.5), 1) == "2.5"
    assert fmt(None) == fmt(math.nan) == fmt(math.inf) == "n/a"
    assert fmt(math.nan, 2, missing="–") == "–"  # the closed-loop table
    assert fmt(3) == "3.000" and fmt(True) == "1.000"
    assert fmt(True, numbers_only=True) == fmt("x", numbers_only=True) == "n/a"  # the model card
    assert finite_number(np.int64(3)) is None and finite_number(4) == 4.0


def test_metric_with_ci_prefers_the_seed_interval_and_keeps_each_tables_brackets():
    m = {"x": 1.23456, "x_ci": [1.0, 1.5], "x_seed_ci": [0.9, 1.6], "y": None, "y_ci": [None, None]}
    # demo results.md: the interval over training seeds when there is one
    assert metric_with_ci(m, "x") == "1.235 [0.900, 1.600]"
    assert metric_with_ci(m, "x", 2, over_seeds=False) == "1.23 [1.00, 1.50]"
    assert metric_with_ci({**m, "x_seed_ci": [math.nan, math.nan]}, "x") == "1.235 [1.000, 1.500]"
    assert metric_with_ci(m, "y") == "n/a"
    assert metric_with_ci({"x": 1.0, "x_ci": [math.nan, math.nan]}, "x") == "1.000 [n/a, n/a]"
    # model card: a non-finite interval is no interval
    card = {"x": 1.0, "x_ci": [math.nan, math.nan]}
    assert metric_with_ci(card, "x", over_seeds=False, numbers_only=True) == "1.000"
    # closed loop: brackets whether or not there is an interval
    assert with_ci(0.5, (None, None), 2, missing="–", always=True) == "0.50 [–, –]"


def test_callers_render_through_the_shared_cells():
    from drivecode_hf.driving.closed_loop import _with_ci
    from drivecode_hf.model_card import results_table

    assert _with_ci({"d": 0.5, "d_ci": [0.25, 0.75]}, "d") == "0.50 [0.25, 0.75]"
    assert _with_ci({"d": None}, "d") == "– [–, –]"
    table = results_table({"drivecode": {"speed_rmse": 0.5, "speed_rmse_ci": [0.4, 0.6], "speed_rmse_seed_ci": [0, 1],
                                         "steer_rmse": math.nan, "parse_failures": 2}})  # fmt: skip
    assert table.splitlines()[-1] == "| drivecode | 0.500 [0.400, 0.600] | n/a | n/a | 2 |"


def test_the_model_cards_default_example_is_a_prompt_of_the_highway_data(monkeypatch):
    # A card built without one of the model's own prompts shows `EXAMPLE_PROMPT`: it must be what the data's
    # tracker writes for such a state, so that the example stays in the format the models are trained on.
    from _helpers_card import card_example_prompt

    from drivecode_hf.data.highway import DrivingStateTracker
    from drivecode_hf.model_card import EXAMPLE_PROMPT, build_model_card

    state = {
        "leader": {"gap": 30.0, "rel_speed": -2.0},
        "lane": 2,
        "lanes": 3,
        "speed_limit": 30.0,
        "offset": 0.0,
        "heading": 0.0,
        "speeds": [24.1, 24.0, 23.9, 23.8],
        "accel": -0.2,
        "n_vehicles": 1,
        "vehicles": [{"relation": "same lane", "x": 30.0, "y": 0.0, "rel_speed": -2.0}],
    }
    tracker = DrivingStateTracker()
    monkeypatch.setattr(tracker, "state", lambda: state)
    assert tracker.prompt() == EXAMPLE_PROMPT
    card = build_model_card(number_mode="drivecode", metrics=None, results_section="-", training="-",
                            parameters=1, n_train=1, scenarios=["highway"])  # fmt: skip
    assert card_example_prompt(card.text) == EXAMPLE_PROMPT  # split over lines as adjacent literals
