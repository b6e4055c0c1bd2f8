"""Table cells (`evaluation.report`): one formatter, each caller's look kept by its parameters."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivecode_hf.evaluation.report import finite_number, fmt, metric_with_ci, with_ci


def test_fmt_marks_missing_values_the_callers_way():
    assert fmt(1.23456) == "1.235"
    assert fmt(np.float64(2.5), 1) == "2.5"
    assert fmt(None) == fmt(math.nan) == fmt(math.inf) == "n/a"
    assert fmt(math.nan, 2, missing="–") == "–"  # the closed-loop table
    assert fmt(3) == "3.000" and fmt(True) == "1.000"
    assert fmt(True, numbers_only=True) == fmt("x", numbers_only=True) == "n/a"  # the model card
    assert finite_number(np.int64(3)) == 3.0 and finite_number(4) == 4.0  # (numpy integers are numbers too)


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
    # A mean over seeds to one decimal, as results.md writes it (it had printed 2.3333333333333335).
    table = results_table({"xval": {"parse_failures": 7 / 3}, "text": {"parse_failures": 2.0}, "token": {}})
    assert [row.rsplit("|", 2)[1].strip() for row in table.splitlines()[2:]] == ["2.3", "2", "n/a"]


def test_the_model_cards_default_example_is_a_prompt_of_the_highway_data(monkeypatch):
    # A card built without one of the model's own prompts shows `EXAMPLE_PROMPT`, written by the data's own
    # `state_prompt`, which the tracker's prompts are too: the example stays in the format the models train on.
    from _helpers_card import card_example_prompt

    from drivecode_hf.data.highway import DrivingStateTracker
    from drivecode_hf.model_card import EXAMPLE_PROMPT, build_model_card

    assert EXAMPLE_PROMPT.startswith("Leader: gap 30.0 m, relative speed -2.0 m/s. Lane 2 of 3, limit 30 m/s")
    state = {"leader": None, "lane": 1, "lanes": 2, "speed_limit": None, "offset": -0.3, "heading": 1.0,
             "speeds": [20.0], "accel": 0.0, "n_vehicles": 0, "vehicles": []}  # fmt: skip
    tracker = DrivingStateTracker()
    monkeypatch.setattr(tracker, "state", lambda: state)
    assert tracker.prompt() == (
        "Leader: none. Lane 1 of 2, offset -0.3 m, heading 1.0 degrees. Speed history: 20.00 m/s. "
        "Acceleration: 0.00 m/s^2. No vehicles nearby. Predict speed, steering, acceleration, waypoints, action and "
        "justification."
    )
    card = build_model_card(number_mode="drivecode", metrics=None, results_section="-", training="-",
                            parameters=1, n_train=1, scenarios=["highway"])  # fmt: skip
    assert card_example_prompt(card.text) == EXAMPLE_PROMPT  # split over lines as adjacent literals
    # The example's model is a placeholder, and the card says what goes there (a card written for a local folder
    # and uploaded by hand keeps it; it said nothing of it).
    assert (
        '# PATH_OR_REPO: this model\'s folder, or the Hub repo id ("user/name") it was uploaded to.\n'
        'driver = pipeline(model="PATH_OR_REPO", trust_remote_code=True)\n'
    ) in card.text


@pytest.mark.parametrize(
    "prompt",
    [" Leading space.", "Two  spaces", "Runs" + " of  three   spaces " * 12, "x" * 100 + "   tail  "],
)
def test_the_card_writes_its_example_prompt_as_it_is(prompt):
    # Adjacent literals that join to the prompt exactly: a leading space, or a run of spaces where a line broke,
    # was lost (the example asked another prompt than the model's).
    from _helpers_card import card_example_prompt

    from drivecode_hf.model_card import build_model_card

    card = build_model_card(number_mode="drivecode", metrics=None, results_section="-", training="-",
                            parameters=1, n_train=1, scenarios=["highway"], example_prompt=prompt)  # fmt: skip
    assert card_example_prompt(card.text) == prompt


def test_a_vlm_cards_example_passes_one_image_per_placeholder_of_its_prompt():
    # A VLM trained on frames: its card's example gave its pipeline the prompt alone (a chat of text), never a frame.
    import ast

    from _helpers_card import card_example_prompt, card_snippet

    from drivecode_hf.model_card import build_model_card

    kwargs = dict(number_mode="drivecode", metrics=None, results_section="-", training="-", parameters=1,
                  n_train=1, scenarios=["highway"])  # fmt: skip
    prompt = "<image>\n<image>\nSpeed: 3 m/s. Predict the speed."
    card = build_model_card(**kwargs, vision=True, example_prompt=prompt)
    snippet = card_snippet(card.text)
    ast.parse(snippet)
    assert card_example_prompt(card.text) == prompt and "from PIL import Image" in snippet
    assert 'images = [Image.open(f"frame_{i}.png") for i in range(2)]' in snippet
    assert 'driver({"text": [{"role": "user", "content": prompt}], "images": images})' in snippet
    # A VLM trained on text prompts (none holds `<image>`), and a text model: a chat of the prompt alone.
    for card in (build_model_card(**kwargs, vision=True), build_model_card(**kwargs)):
        snippet = card_snippet(card.text)
        assert "Image" not in snippet and 'out = driver([{"role": "user", "content": prompt}])' in snippet


def test_a_base_under_license_other_gives_the_card_its_license_name_and_link(tmp_path):
    """A base whose README says `license: other` names its license in `license_name` / `license_link` (Qwen2.5-3B's
    research license, say): the card declares them beside `other`; before, it declared `license: other` alone, which
    names no license. A relative link becomes the base repo's file on the Hub, or goes where the base has no Hub id."""
    from huggingface_hub import ModelCard

    from drivecode_hf.model_card import base_license_terms, build_model_card

    base = tmp_path / "qwen"
    base.mkdir()
    (base / "config.json").write_text(json.dumps({"_name_or_path": "Qwen/Qwen2.5-3B"}))
    (base / "README.md").write_text(
        "---\nlicense: other\nlicense_name: qwen-research\nlicense_link: LICENSE\n---\n"
    )
    terms = base_license_terms(str(base))
    assert terms == {"license_name": "qwen-research",
                     "license_link": "https://huggingface.co/Qwen/Qwen2.5-3B/blob/main/LICENSE"}  # fmt: skip
    card = build_model_card(number_mode="drivecode", metrics=None, results_section="-", training="-", parameters=1,
                            n_train=1, scenarios=["highway"], license="other", license_terms=terms)  # fmt: skip
    data = ModelCard(str(card)).data
    assert (data.license, data.license_name, data.license_link) == ("other", *terms.values())
    (base / "config.json").write_text("{}")  # no Hub id: the relative link would name a file the folder lacks
    assert base_license_terms(str(base)) == {"license_name": "qwen-research"}
    (base / "README.md").write_text("---\nlicense: mit\nlicense_name: x\n---\n")
    assert base_license_terms(str(base)) == {} == base_license_terms("scratch")


def test_the_card_declares_the_base_models_license_and_hub_id_where_they_can_be_read(tmp_path):
    from huggingface_hub import ModelCard

    from drivecode_hf.model_card import base_license, build_model_card, hub_base_model, local_base_description

    assert base_license("scratch") == base_license("smollm2") == "apache-2.0"
    assert (
        base_license("meta-llama/Llama-2-7b-hf") is None
    )  # a Hub id whose card is not here to read (offline)
    local = tmp_path / "llama"
    local.mkdir()
    assert base_license(str(local)) is None
    (local / "README.md").write_text("---\nlicense: llama2\n---\n# Llama 2\n")
    assert base_license(str(local)) == "llama2"
    # A Hub cache snapshot folder names its repo.
    snapshot = tmp_path / "hub" / "models--Qwen--Qwen2-0.5B" / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    (snapshot / "config.json").write_text("{}")
    assert hub_base_model(str(snapshot)) == "Qwen/Qwen2-0.5B"
    # A local folder without a Hub id is named by its architecture and its own name, never its path.
    assert (
        local_base_description("scratch") is None and local_base_description(str(local)) is None
    )  # no config
    (local / "config.json").write_text('{"architectures": ["LlamaForCausalLM"], "model_type": "llama"}')
    described = local_base_description(str(local / "."))
    assert described == "a local `LlamaForCausalLM` checkpoint (folder `llama`; no Hub id in its config)"
    assert str(tmp_path) not in described
    kwargs = dict(number_mode="drivecode", metrics=None, results_section="", training="", parameters=1,
                  n_train=1, scenarios=["highway"], base_model="meta-llama/Llama-2-7b-hf")  # fmt: skip
    assert ModelCard(str(build_model_card(**kwargs, license=None))).data.license is None
    assert ModelCard(str(build_model_card(**kwargs, license="llama2"))).data.license == "llama2"


@pytest.mark.parametrize(
    ("folder", "name_or_path", "hub_id"),
    [
        ("out/checkpoint-1000", "checkpoint-500", None),  # a Trainer checkpoint, as transformers 4.x saved it
        ("out/final", "out/checkpoint-500", None),
        ("runs/base", "tmp_trainer", None),  # the Trainer's default output folder
        ("out/checkpoint-1000", "out", None),  # a folder that holds the base: its training's output
        ("runs/exp1/final", "runs/exp1", None),
        ("runs/exp1/final", "./runs/exp1", None),
        ("models/meta-llama/Llama-2-7b-hf", "meta-llama/Llama-2-7b-hf", "meta-llama/Llama-2-7b-hf"),  # a copy
        ("models/gpt2", "gpt2", "gpt2"),
        ("out/final", "Qwen/Qwen2-0.5B", "Qwen/Qwen2-0.5B"),
    ],
)
def test_a_base_folders_relative_name_or_path_is_no_hub_id(
    tmp_path, monkeypatch, folder, name_or_path, hub_id
):
    """A checkpoint saved by transformers 4.x holds the path it was loaded from as `_name_or_path`, a relative one as
    given: the card declared "checkpoint-500", "out" or "runs/exp1" as its `base_model` (a Hub id or nothing)."""
    from drivecode_hf.model_card import hub_base_model

    base = tmp_path / "work" / folder
    base.mkdir(parents=True)
    (base / "config.json").write_text(json.dumps({"_name_or_path": name_or_path, "model_type": "llama"}))
    monkeypatch.chdir(tmp_path)  # (not where the path was relative to)
    assert hub_base_model(str(base)) == hub_id
    assert (
        hub_base_model("alice/checkpoint-500") == "alice/checkpoint-500"
    )  # a Hub id given as `--base` stands


@pytest.mark.parametrize("scenarios", [["bddx"], ["omnidrive"], ["unknown"], ["bddx", "highway"]])
def test_the_card_says_what_data_the_model_was_trained_on(scenarios):
    """`drivecode train` on BDD-X / OmniDrive / LLaVA rows (scenario `bddx`, `omnidrive`, or none): before, the card
    said "rule-based (IDM/MOBIL) driving in highway-env (bddx)", "trained on a simulator ... never seen real sensor
    data", tagged `highway-env` and named the model-index dataset highway-env's."""
    from huggingface_hub import ModelCard

    from drivecode_hf.model_card import build_model_card

    kwargs = dict(number_mode="drivecode", metrics={"speed_rmse": 1.5}, results_section="-", training="-",
                  parameters=1, n_train=7)  # fmt: skip
    card = ModelCard(str(build_model_card(**kwargs, scenarios=scenarios)))
    simulated = "highway" in scenarios
    assert "simulator" not in card.text and "never seen real sensor data" not in card.text
    assert ("highway-env (highway)" in card.text) == simulated
    assert "BDD-X" in card.text if "bddx" in scenarios else "BDD-X" not in card.text
    assert "highway-env" not in card.data.tags
    (result,) = card.data.eval_results
    assert "highway" not in result.dataset_type or simulated
    assert "highway-env rule-based" not in result.dataset_name
    assert card.data.model_name == "drivecode-drivecode"
    # highway-env data alone: the simulator's text, tag and dataset, as before.
    card = ModelCard(str(build_model_card(**kwargs, scenarios=["highway", "merge"])))
    assert (
        "7 samples of rule-based (IDM/MOBIL) driving in highway-env (highway, merge), split by episode"
        in card.text
    )
    assert "trained on a simulator" in card.text and "highway-env" in card.data.tags
    assert card.data.eval_results[0].dataset_type == "highway-env"
    assert card.data.model_name == "drivecode-highway-drivecode"
    assert card.data.eval_results[0].task_type == card.data.pipeline_tag == "text-generation"
    # A VLM's results are of its own task (they had said text-generation beside an image-text-to-text tag).
    card = ModelCard(str(build_model_card(**kwargs, scenarios=["highway"], vision=True)))
    assert card.data.eval_results[0].task_type == card.data.pipeline_tag == "image-text-to-text"


def _bench_seeds(monkeypatch):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_seeds

    return bench_seeds


def test_bench_seeds_ratio_table_prints_a_t_interval_of_the_per_seed_ratios(monkeypatch):
    """The docstring promised t-intervals over seeds that the ratio rows did not print; a per-seed error of 0.0
    read as missing (a truthiness test) instead of a ratio of 0."""
    from drivecode_hf.evaluation.comparison import NON_NEGATIVE, seed_interval

    bench = _bench_seeds(monkeypatch)

    def metrics(speed):
        return {"speed_rmse": speed, "waypoint_l2": 1.0, "steer_rmse": 2.0}

    per_seed = {"drivecode": [metrics(0.0), metrics(1.0), metrics(0.5)], "text": [metrics(1.0)] * 3}
    results = {"arms": {"drivecode": metrics(0.5), "text": metrics(1.0)}, "per_seed": per_seed}
    rows = bench.ratio_table(results).splitlines()
    assert "t-interval over seeds" in rows[0] and rows[1].count("|") == rows[0].count("|")
    low, high = seed_interval([0.0, 1.0, 0.5], NON_NEGATIVE)
    assert low == 0.0  # (cut: a ratio of errors is not negative)
    assert (
        rows[2]
        == f"| speed_rmse | 0.500 | 1.000 | text | 0.500 | 0.000, 1.000, 0.500 | 0.500 [{low:.3f}, {high:.3f}] |"
    )
    assert rows[3].endswith("| 1.000 | 1.000, 1.000, 1.000 | 1.000 [1.000, 1.000] |")
    # A 0.0 denominator has no ratio; one seed has no interval.
    per_seed["text"] = [metrics(0.0), metrics(1.0), metrics(1.0)]
    assert "| n/a, 1.000, 0.500 | 0.750 [" in bench.ratio_table(results).splitlines()[2]
    one = bench.ratio_table({"arms": results["arms"], "per_seed": None}).splitlines()[2]
    assert one.endswith("| 0.500 | 0.500 | 0.500 [n/a, n/a] |")


def test_bench_seeds_from_results_reads_null_metrics_as_missing(monkeypatch, tmp_path, capsys):
    """results.json stores a NaN metric as null: --from-results had crashed with a TypeError (None / float)."""
    import json
    import sys

    bench = _bench_seeds(monkeypatch)
    arm = {"speed_rmse": None, "waypoint_l2": 1.0, "steer_rmse": 1.0}
    results = {
        "settings": {"train_seeds": 2},
        "arms": {"drivecode": arm, "text": {**arm, "speed_rmse": 1.0}},
        "per_seed": {
            "drivecode": [arm, {**arm, "speed_rmse": 0.5}],
            "text": [{**arm, "speed_rmse": 1.0}] * 2,
        },
        "probe": {
            "drivecode": {"gap": {"ratio": None, "ratio_seeds": [None, 0.8], "ratio_seed_ci": [None, None]}}
        },
        "closed_loop": {
            "paired": {"drivecode_vs_text": {"in_distribution": {"diff": None, "ci": [None, None], "n": 0}}}
        },
    }
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    monkeypatch.setattr(sys, "argv", ["bench_seeds.py", "--from-results", str(path)])
    bench.main()
    out = capsys.readouterr().out
    assert "| speed_rmse | n/a | 1.000 | text | n/a | n/a, 0.500 | 0.500 [n/a, n/a] |" in out
    assert "| gap | drivecode | n/a, 0.80 | 0.80 [n/a, n/a] |" in out  # (the probe's own table)
    assert "| drivecode_vs_text | in_distribution | n/a | [n/a, n/a] | 0 |" in out


def test_numpy_scalars_are_numbers_and_their_nan_is_missing():
    # A float32 / int64 metric had been "n/a" in the numbers-only cells (the model card) and a float32 NaN "nan".
    assert finite_number(np.float32(2.0)) == 2.0 and finite_number(np.int64(2)) == 2.0
    assert finite_number(np.bool_(True)) is None and finite_number(np.float32("nan")) is None
    assert fmt(np.float32("nan")) == "n/a" and fmt(np.float32(1.5)) == "1.500"
    m = {"a": np.float32(1.0), "a_ci": [np.float32(0.5), np.float32(1.5)]}
    assert metric_with_ci(m, "a", numbers_only=True) == "1.000 [0.500, 1.500]"
    assert with_ci(1.0, [np.float32("nan"), np.float32("nan")]) == "1.000 [n/a, n/a]"


@pytest.mark.parametrize(
    "arm, says, does_not_say",
    [
        (
            "drivecode",
            [
                "**number projector**",
                "**number head**",
                "fed back through the projector",
                "regressed numbers",
            ],
            ["numbers included"],
        ),
        (
            "text",
            ["stay text tokens", "writes its numbers as text", "Outputs are text, numbers included"],
            ["**number projector**", "**number head**", "regressed numbers"],
        ),
        ("xval", ["scaled by its value (xVal)", "**number head**"], ["**number projector**"]),
        ("variant", ["stay text tokens", "**number head**"], ["**number projector**"]),
        (
            "variant2",
            ["**number projector**", "writes its numbers as text", "numbers included"],
            ["**number head**", "regressed numbers"],
        ),
    ],
)
def test_the_card_describes_the_arms_own_number_path(arm, says, does_not_say):
    """Before, every arm's card said its numbers were embedded by a number projector and regressed by a number head
    (also the `text` baseline, which has neither)."""
    from drivecode_hf.model_card import build_model_card

    card = build_model_card(number_mode=arm, metrics=None, results_section="-", training="-", parameters=1,
                            n_train=1, scenarios=["highway"])  # fmt: skip
    for text in says:
        assert text in card.text, text
    for text in does_not_say:
        assert text not in card.text, text


def test_the_demo_cards_figures_are_its_checkpoints_own_seed_with_several_seeds():
    # `drivecode demo --train-seeds 3` saves training seed 0's drivecode arm as checkpoint/, but its card had given
    # the means over the three seeds as that model's `model-index` values and table, saying nothing of seeds.
    from huggingface_hub import ModelCard

    from drivecode_hf.model_card import render_model_card

    def metrics(speed):
        return {"n": 10, "speed_rmse": speed, "speed_rmse_ci": [speed - 0.1, speed + 0.1], "steer_rmse": 2.0,
                "waypoint_l2": 1.0, "parse_failures": 0}  # fmt: skip

    per_seed = {"drivecode": [metrics(0.3), metrics(0.6), metrics(0.9)], "text": [metrics(2.0)] * 3}
    results = {
        "arms": {"drivecode": metrics(0.6), "text": metrics(2.0)},  # the means over seeds
        "per_seed": per_seed,
        "settings": {
            "train_seeds": 3,
            "size": {"hidden_size": 64, "num_hidden_layers": 2},
            "train": {
                "learning_rate": 1e-3,
                "warmup_ratio": 0.1,
                "max_steps": 10,
                "batch_size": 4,
                "seed": 0,
            },
        },  # fmt: skip
        "data": {"n_eval": 10, "n_train": 20, "scenarios": ["highway"]},
        "parameters": 1000,
    }
    card = render_model_card(results)
    values = {m.metric_name: m.metric_value for m in ModelCard(card).data.eval_results}
    assert values["speed RMSE (m/s)"] == 0.3  # seed 0's, the checkpoint's own
    assert "| drivecode | 0.300 [0.200, 0.400] | 2.000 | 1.000 | 0 |" in card
    assert (
        "training seed 0 of 3, this checkpoint's, where `results.md` gives the means over the seeds" in card
    )
    # One seed (`per_seed` None): the arms' figures, as before.
    one = render_model_card(
        {**results, "per_seed": None, "settings": {**results["settings"], "train_seeds": 1}}
    )
    assert {m.metric_name: m.metric_value for m in ModelCard(one).data.eval_results}[
        "speed RMSE (m/s)"
    ] == 0.6
    assert "training seed" not in one


def test_a_hub_id_bases_license_is_read_from_its_repos_card(tmp_path, monkeypatch):
    """`drivecode train --base user/name`: `from_pretrained` fetches the model's files, not its README.md, so the
    card declared no license for a Hub id's base (only a local folder's README was read). Now the repo's README is
    taken from the Hub cache (downloaded where the Hub is reachable; offline here)."""
    from huggingface_hub import constants

    from drivecode_hf.model_card import base_license, base_license_terms

    commit = "0123456789abcdef" * 2 + "01234567"
    repo = tmp_path / "hub" / "models--Qwen--Qwen2.5-3B"
    (repo / "snapshots" / commit).mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    (repo / "snapshots" / commit / "README.md").write_text(
        "---\nlicense: other\nlicense_name: qwen-research\nlicense_link: LICENSE\n---\n# Qwen2.5-3B\n"
    )
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    assert base_license("Qwen/Qwen2.5-3B") == "other"
    assert base_license_terms("Qwen/Qwen2.5-3B") == {
        "license_name": "qwen-research",
        "license_link": "https://huggingface.co/Qwen/Qwen2.5-3B/blob/main/LICENSE",
    }
    assert base_license("Qwen/Qwen2.5-7B") is None  # not in the cache, and offline
