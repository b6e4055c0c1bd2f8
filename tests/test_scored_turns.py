"""Evaluation answers each question of a multi-turn row that asks for a target (DriveGPT4 BDD-X, OmniDrive) and
reads each field from the answer to its own question; a generated row is parsed exactly as before."""

from __future__ import annotations

import json

import pytest
from _helpers_data import ANSWER_TARGETS, BDDX_ROW

from drivecode_hf.data.loaders import load_drivegpt4_bddx, load_omnidrive_path_data
from drivecode_hf.evaluation.answers import (
    ScoredTurn,
    combine_turn_answers,
    format_answer,
    parse_answer,
    scored_turns,
)
from drivecode_hf.evaluation.metrics import evaluate_predictions

PT = "[PT, (1.00, 0.00), (2.00, 0.10), (3.00, 0.20), (4.00, 0.30), (5.00, 0.40), (6.00, 0.50)]"
OMNI_ROW = {
    "id": "x",
    "image": ["cam.jpg"],
    "conversations": [
        {"from": "human", "value": "<image>\nDescribe the scene."},
        {"from": "gpt", "value": "A junction with a truck ahead."},
        {"from": "human", "value": "Plan the ego trajectory for the next 3 seconds."},
        {"from": "gpt", "value": PT},
    ],
}


@pytest.fixture
def bddx(tmp_path) -> dict:
    path = tmp_path / "BDD_X_testing_label.json"
    path.write_text(json.dumps([BDDX_ROW]))
    return load_drivegpt4_bddx(path)[0]


@pytest.fixture
def omnidrive(tmp_path) -> dict:
    path = tmp_path / "test.json"
    path.write_text(json.dumps([OMNI_ROW]))
    return load_omnidrive_path_data(path)[0]


def _reference_answers(sample: dict, plan: list[ScoredTurn]) -> list[str]:
    return [sample["conversations"][turn.turn + 1]["value"] for turn in plan]


def _oracle(monkeypatch, answer, asked: list | None = None):
    """`generate_answers` replaced: each question (a sample cut after its human turn) answered `answer(question)`
    (a dict: `answer[k]` for the question at turn k), ended with end-of-sequence; `asked` collects the prompts.
    Returns `answer_samples`."""
    from drivecode_hf.training import experiment

    pick = (lambda q: answer[len(q["conversations"]) - 1]) if isinstance(answer, dict) else answer

    def generate(model, processor, samples, **kwargs):
        if asked is not None:
            asked.extend(s["conversations"] for s in samples)
        texts = [pick(s) for s in samples]
        return experiment.GenerationResult(
            texts, [1] * len(texts), 0.0, len(texts), finished=[True] * len(texts)
        )

    monkeypatch.setattr(experiment, "generate_answers", generate)
    return experiment.answer_samples


def _reference_of(*samples: dict):
    """An `answer` for `_oracle`: each question answered with its sample's reference answer."""
    by_id = {s["id"]: s for s in samples}
    return lambda q: by_id[q["id"]]["conversations"][len(q["conversations"])]["value"]


def test_the_datasets_own_answer_formats_parse():
    parsed = parse_answer("Speed: 5.31, Turning angle: -2.5.")
    assert (parsed.speed, parsed.steer) == (5.31, -2.5)
    assert parse_answer(f"The plan: {PT}").waypoints == [(i + 1.0, i / 10) for i in range(6)]
    # A "Waypoints:" label wins over a [PT, ...] list elsewhere in the text.
    labelled = parse_answer(f"Before: {PT}. Waypoints: (1, 1), (2, 2), (3, 3), (4, 4), (5, 5), (6, 6).")
    assert labelled.waypoints == [(float(i), float(i)) for i in range(1, 7)]


def test_a_number_ending_the_text_is_read_only_from_a_whole_answer():
    assert parse_answer("Speed: 5.31, Turning angle: -2.5").steer is None  # may have been cut off ("-2.57")
    whole = parse_answer("Speed: 5.31, Turning angle: -2.5", complete=True)
    assert whole.steer == -2.5 and whole.speed == 5.31
    assert "steer" not in whole.failed_fields
    assert parse_answer("Speed: 23 km/h", complete=True).speed == pytest.approx(23 / 3.6)


def test_bddx_fields_come_from_the_questions_that_ask_for_them(bddx):
    plan = scored_turns(bddx["conversations"], bddx["targets"])
    assert plan == [
        ScoredTurn(0, ("action",), ("action",)),
        ScoredTurn(2, ("justification",), ("justification",)),
        ScoredTurn(4, ("speed", "steer")),
    ]
    perfect = combine_turn_answers(_reference_answers(bddx, plan), plan, complete=[True] * 3)
    assert perfect.ok, perfect.error
    metrics = evaluate_predictions([perfect], [bddx["targets"]], n_boot=10)
    assert metrics["parse_failures"] == 0
    assert metrics["speed_rmse"] == 0.0 and metrics["steer_rmse"] == 0.0
    assert metrics["field_evaluated"] == {"speed": 1, "steer": 1, "accel": 0, "waypoints": 0}
    assert (perfect.action, perfect.justification) == (
        "The car slows down",
        "Because the traffic light turns red",
    )


def test_a_failed_field_names_the_turn_whose_answer_lacked_it(bddx):
    plan = scored_turns(bddx["conversations"], bddx["targets"])
    parsed = combine_turn_answers(["The car stops", "  ", "Speed: 3.0 m/s."], plan, complete=[True] * 3)
    assert parsed.failed_fields == ["justification", "steer"]
    assert parsed.error == "justification: missing (answer to turn 2); steer: missing (answer to turn 4)"
    assert (parsed.action, parsed.speed) == ("The car stops", 3.0)
    with pytest.raises(ValueError, match="2 answers and 2 complete flags for 3 questions"):
        combine_turn_answers(["a", "b"], plan, complete=[True, True])


def test_omnidrive_waypoints_come_from_the_trajectory_question(omnidrive):
    plan = scored_turns(omnidrive["conversations"], omnidrive["targets"])
    assert plan == [ScoredTurn(2, ("waypoints",))]
    parsed = combine_turn_answers(_reference_answers(omnidrive, plan), plan)
    metrics = evaluate_predictions([parsed], [omnidrive["targets"]], n_boot=10)
    assert metrics["parse_failures"] == 0 and metrics["waypoint_l2"] == 0.0


def test_the_answer_giving_the_targets_value_wins_over_an_earlier_one(omnidrive):
    # Two trajectory answers: the loader's target is the last one; scoring reads the answer to that question.
    conversations = [
        *omnidrive["conversations"][:2],
        {"from": "human", "value": "Plan for 3 seconds at low speed."},
        {"from": "gpt", "value": PT.replace("(6.00, 0.50)", "(9.00, 0.50)")},
        *omnidrive["conversations"][2:],
    ]
    assert scored_turns(conversations, omnidrive["targets"]) == [ScoredTurn(4, ("waypoints",))]


def test_a_generated_row_is_one_question_parsed_as_before():
    targets = ANSWER_TARGETS
    conversations = [{"from": "human", "value": "Speed 23.41 m/s. What next?"},
                     {"from": "gpt", "value": format_answer(targets)}]  # fmt: skip
    plan = scored_turns(conversations, targets)
    fields = ("speed", "steer", "accel", "waypoints", "action", "justification")
    assert plan == [ScoredTurn(0, fields, labelled=True)]  # (its reference is in format_answer's layout)
    for text in (format_answer(targets), "Speed: 3 m/s. Steering: 1.", "garbage"):
        assert combine_turn_answers([text], plan) == parse_answer(text)
    # Rows without answers or targets (probe prompts) are one question too.
    assert scored_turns(conversations[:1], None) == [ScoredTurn(0, ())]


def test_answer_samples_prompts_each_question_with_the_turns_before_it(bddx, omnidrive, monkeypatch):
    asked = []
    answer_samples = _oracle(monkeypatch, _reference_of(bddx, omnidrive), asked)
    answers = answer_samples(None, None, [bddx, omnidrive], batch_size=2)
    parsed, result = answers.parsed, answers.result
    assert answers.text_answers == []  # (text_answers=False: only the questions that give targets)
    assert [len(c) for c in asked] == [1, 3, 5, 3]  # BDD-X: action, why, speed; OmniDrive: the trajectory
    assert all(c[-1]["from"] == "human" for c in asked) and asked[2] == bddx["conversations"][:5]
    assert result.n_samples == 4
    metrics = evaluate_predictions(parsed, [bddx["targets"], omnidrive["targets"]], n_boot=10)
    assert metrics["parse_failures"] == 0, metrics["failure_reasons"]
    assert metrics["speed_rmse"] == metrics["steer_rmse"] == metrics["waypoint_l2"] == 0.0


def test_a_bddx_clip_trains_and_is_answered_by_a_wrapped_llava_next(tmp_path):
    # The loaded clip's frames are images of a pretrained VLM: one image place each, a finite joint loss, and
    # each question answered with the frames and the turns before it.
    import torch
    from _helpers_vlm import random_image, tiny_llava_next_folder
    from PIL import Image

    from drivecode_hf import wrap_pretrained_vlm
    from drivecode_hf.training.experiment import answer_samples

    path = tmp_path / "BDD_X_testing_label.json"
    path.write_text(json.dumps([BDDX_ROW]))
    (sample,) = load_drivegpt4_bddx(path)
    frames = [Image.fromarray(random_image(seed=k)) for k in range(len(sample["images"]))]
    model, processor = wrap_pretrained_vlm(tiny_llava_next_folder())
    batch = processor(text=[sample["conversations"]], images=[frames], return_tensors="pt")
    assert batch["image_sizes"].shape[0] == 3
    assert (batch["labels"] != -100).any() and torch.isfinite(model(**batch).loss)
    answers = answer_samples(
        model, processor, [{**sample, "images": frames}], max_new_tokens=4, progress=False
    )
    parsed, result = answers.parsed, answers.result
    assert result.n_samples == 3 and len(parsed) == 1
    assert all(f in ("speed", "steer", "action", "justification") for f in parsed[0].failed_fields)


def test_a_folder_of_bddx_label_files_trains_and_evaluates_by_its_names(tmp_path):
    # `--data` a folder holding the released file names: each file through its loader, the split from its name.
    from drivecode_hf.data import load_driving_dataset

    folder = tmp_path / "bddx"
    folder.mkdir()
    (folder / "BDD_X_training_label.json").write_text(
        json.dumps([{**BDDX_ROW, "id": f"{i}_1"} for i in range(3)])
    )
    (folder / "BDD_X_testing_label.json").write_text(json.dumps([BDDX_ROW]))
    data = load_driving_dataset(folder)
    assert sorted(data) == ["test", "train"] and len(data["train"]) == 3
    (row,) = data["test"].to_list()
    assert (row["targets"]["speed"], row["targets"]["steer"]) == (5.31, -2.5) and row["scenario"] == "bddx"
    assert row["conversations"][0]["value"].startswith("<image>\n<image>\n<image>\n")
    (folder / "BDD_X_training_text_label.json").write_text(json.dumps([BDDX_ROW]))
    with pytest.raises(ValueError, match="two files for split 'train'"):
        load_driving_dataset(folder)


def test_an_omnidrive_path_data_folder_loads_its_trajectories(tmp_path):
    from drivecode_hf.data import load_driving_dataset

    folder = tmp_path / "omnidrive_json" / "path_data" / "text"
    folder.mkdir(parents=True)
    (folder / "test.json").write_text(json.dumps([OMNI_ROW]))
    (row,) = load_driving_dataset(folder, split="test").to_list()
    assert row["targets"]["waypoints"][5] == [6.0, 0.5] and row["scenario"] == "omnidrive"


def test_text_answers_adds_the_questions_that_give_no_target(omnidrive, bddx, monkeypatch):
    plan = scored_turns(omnidrive["conversations"], omnidrive["targets"], text_answers=True)
    assert plan == [ScoredTurn(0, (), (), "A junction with a truck ahead."), ScoredTurn(2, ("waypoints",))]
    assert scored_turns(bddx["conversations"], bddx["targets"], text_answers=True) == scored_turns(
        bddx["conversations"], bddx["targets"]
    )  # (every BDD-X question gives a target)

    answer_samples = _oracle(monkeypatch, _reference_of(omnidrive))
    answers = answer_samples(None, None, [omnidrive], text_answers=True)
    assert answers.result.n_samples == 2
    assert answers.text_answers == [("A junction with a truck ahead.", "A junction with a truck ahead.")]
    assert answers.parsed[0].waypoints == [(i + 1.0, i / 10) for i in range(6)]


@pytest.mark.parametrize(
    "parts, meta, expected",
    [
        (("path_data", "text", "test.json"), False, "omnidrive"),
        (("path_data", "val.json"), False, "omnidrive"),
        (("runs", "path_data", "data", "test.json"), True, None),  # a `drivecode data` folder put there
        (("path_data", "a", "b", "test.json"), False, None),  # deeper: not an OmniDrive layout
        (("data", "BDD_X_testing_label.json"), False, "bddx"),
        (("data", "test.json"), False, None),
    ],
)
def test_public_formats_are_told_by_name_and_place_only(tmp_path, parts, meta, expected):
    from drivecode_hf.data.loaders import public_format

    path = tmp_path.joinpath(*parts)
    path.parent.mkdir(parents=True)
    if meta:
        (path.parent / "meta.json").write_text("{}")
    assert public_format(path) == expected


def test_a_generated_rows_answer_ending_in_a_number_is_read_as_before(monkeypatch):
    # Its reference ends with a sentence: an answer that stops right after a number stays possibly cut off, even
    # when it ended with end-of-sequence (as the demo's parse_answers reads it).
    targets = {"speed": 20.45, "steer": 0.0, "accel": 0.4, "waypoints": [[1.0, 0.0]] * 6, "action": "a.",
               "justification": "j."}  # fmt: skip
    sample = {"id": "g", "targets": targets, "conversations": [
        {"from": "human", "value": "q"}, {"from": "gpt", "value": format_answer(targets)}]}  # fmt: skip
    answer_samples = _oracle(monkeypatch, {0: "Speed: 20.45 m/s. Steering: 3"})
    (parsed,) = answer_samples(None, None, [sample]).parsed
    assert parsed == parse_answer("Speed: 20.45 m/s. Steering: 3") and parsed.steer is None


def test_free_text_references_are_read_as_the_loaders_read_them(tmp_path, monkeypatch):
    # A BDD-X answer stating speed and angle in words, an OmniDrive trajectory without [PT, ...]: a model that
    # answers as the reference scores zero error, and the answers are read the same way.
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = "The speed is 5.31 and the turning angle is -2.5"
    path = tmp_path / "BDD_X_testing_label.json"
    path.write_text(json.dumps([row]))
    (bddx,) = load_drivegpt4_bddx(path)
    plan = scored_turns(bddx["conversations"], bddx["targets"])
    assert plan[-1] == ScoredTurn(4, ("speed", "steer"), loose=("speed", "steer"))
    omni_row = json.loads(json.dumps(OMNI_ROW))
    omni_row["conversations"][3]["value"] = "Go (1, 0), (2, 0.1), (3, 0.2), (4, 0.3), (5, 0.4), (6, 0.5)."
    path = tmp_path / "test.json"
    path.write_text(json.dumps([omni_row]))
    (omni,) = load_omnidrive_path_data(path)
    assert scored_turns(omni["conversations"], omni["targets"]) == [
        ScoredTurn(2, ("waypoints",), loose=("waypoints",))
    ]
    answer_samples = _oracle(monkeypatch, _reference_of(bddx))
    parsed = answer_samples(None, None, [bddx]).parsed
    metrics = evaluate_predictions(parsed, [bddx["targets"]], n_boot=10)
    assert metrics["parse_failures"] == 0 and metrics["speed_rmse"] == metrics["steer_rmse"] == 0.0
    answer_samples = _oracle(monkeypatch, _reference_of(omni))
    metrics = evaluate_predictions(answer_samples(None, None, [omni]).parsed, [omni["targets"]], n_boot=10)
    assert metrics["parse_failures"] == 0 and metrics["waypoint_l2"] == 0.0
    # A free-text answer that does not state the field fails it, naming the turn.
    answer_samples = _oracle(monkeypatch, {0: "Slows.", 2: "Red light.", 4: "It will stop soon."})
    (parsed,) = answer_samples(None, None, [bddx]).parsed
    assert parsed.error.startswith("speed: not stated ('It will stop soon.') (answer to turn 4)")


@pytest.mark.parametrize(
    "control", ["Speed: 5.31 m/s, Turning angle: -2.5 degrees", "Speed: 5.31, Turning angle: -2.5."]
)
def test_a_bddx_answer_that_stops_after_its_last_number_is_read(tmp_path, monkeypatch, control):
    # The reference ends with a unit or a period; a model that ended its answer right after the number has
    # given it (end-of-sequence), so it is read, unlike a generated row's answer.
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = control
    path = tmp_path / "BDD_X_testing_label.json"
    path.write_text(json.dumps([row]))
    (bddx,) = load_drivegpt4_bddx(path)
    answer_samples = _oracle(
        monkeypatch, {0: "Slows.", 2: "Red light.", 4: "Speed: 5.31, Turning angle: -2.5"}
    )
    (parsed,) = answer_samples(None, None, [bddx]).parsed
    assert (parsed.speed, parsed.steer) == (5.31, -2.5) and parsed.ok, parsed.error


def test_an_action_naming_a_speed_does_not_hide_the_control_answer(tmp_path):
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][1]["value"] = "The car drives forward at a constant speed"
    row["conversations"][5]["value"] = "The speed is 5.31 m/s and the turning angle is -2.5 degrees"
    path = tmp_path / "BDD_X_testing_label.json"
    path.write_text(json.dumps([row]))
    (bddx,) = load_drivegpt4_bddx(path)
    assert (bddx["targets"]["speed"], bddx["targets"]["steer"]) == (5.31, -2.5)


def test_an_answer_ended_by_any_stop_token_counts_as_finished():
    # A chat model stops at its generation config's `<|im_end|>`, which is not the tokenizer's eos.
    from types import SimpleNamespace

    from drivecode_hf.training.experiment import _stop_ids

    processor = SimpleNamespace(tokenizer=SimpleNamespace(eos_token_id=2))
    model = SimpleNamespace(generation_config=SimpleNamespace(eos_token_id=[7, 2]))
    assert _stop_ids(model, processor) == [2, 7]
    assert _stop_ids(SimpleNamespace(generation_config=SimpleNamespace(eos_token_id=None)), processor) == [2]
