"""Loaders on hand-written rows: LLaVA JSON, DriveGPT4 BDD-X labels, OmniDrive path_data; malformed rows."""

import json

import pytest

from drivecode_hf.data.dataset_io import load_driving_dataset
from drivecode_hf.data.loaders import (
    load_drivegpt4_bddx,
    load_llava_json,
    load_omnidrive_path_data,
)
from drivecode_hf.evaluation.answers import format_answer

TARGETS = {
    "speed": 20.5,
    "steer": -1.25,
    "accel": 0.3,
    "waypoints": [[10.0 * k, 0.1 * k] for k in range(1, 7)],
    "action": "The car keeps its lane.",
    "justification": "The road ahead is clear.",
}


def _row(i, split="train", **extra):
    return {
        "id": f"s{i}",
        "scenario": "highway",
        "episode": i,
        "step": 0,
        "split": split,
        "conversations": [
            {"from": "human", "value": f"Ego speed {i}.50 m/s. What next?"},
            {"from": "gpt", "value": format_answer(TARGETS)},
        ],
        "targets": TARGETS,
        **extra,
    }


def _write(path, rows):
    path.write_text(json.dumps(rows), encoding="utf-8")
    return path


def test_llava_json_and_dataset_from_a_folder(tmp_path):
    _write(tmp_path / "train.json", [_row(0), _row(1, images=["images/a.png"])])
    _write(tmp_path / "test.json", [_row(2, split="test")])
    (tmp_path / "meta.json").write_text("{}")
    assert len(load_llava_json(tmp_path / "train.json")) == 2
    train = load_driving_dataset(tmp_path, split="train")
    assert len(train) == 2 and train[1]["images"] == ["images/a.png"] and train[0]["images"] == []
    assert train[0]["targets"]["waypoints"][5] == [60.0, pytest.approx(0.6)]
    both = load_driving_dataset(tmp_path)  # a DatasetDict; meta.json is not a data file
    assert sorted(both) == ["test", "train"] and both["test"]["split"] == ["test"]
    only_test = load_driving_dataset(tmp_path / "train.json", split="test")
    assert len(only_test) == 0


def test_llava_image_key_is_folded_into_images(tmp_path):
    row = {
        "id": 7,
        "image": "x.jpg",
        "conversations": [{"from": "human", "value": "<image>\nHi"}, {"from": "gpt", "value": "Hello"}],
    }
    ds = load_driving_dataset(_write(tmp_path / "data.json", [row]))
    assert ds[0]["images"] == ["x.jpg"] and ds[0]["id"] == "7" and "image" not in ds.column_names


def test_jsonl(tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_text("\n".join(json.dumps(_row(i)) for i in range(3)) + "\n")
    assert [r["id"] for r in load_llava_json(path)] == ["s0", "s1", "s2"]
    path.write_text(json.dumps(_row(0)) + "\n{not json\n")
    with pytest.raises(ValueError, match=r"rows\.jsonl: line 2"):
        load_llava_json(path)


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"id": "x"}, "missing 'conversations'"),
        ({"id": "x", "conversations": []}, "non-empty list"),
        ({"id": "x", "conversations": [{"from": "user", "value": "hi"}]}, "role 'user'"),
        ({"id": "x", "conversations": [{"from": "gpt", "value": "hi"}]}, "must alternate"),
        ({"id": "x", "conversations": [{"from": "human", "value": 3}]}, "'value' must be a string"),
        ({"id": "x", "conversations": [{"from": "human", "value": "a"}], "images": "a.png"}, "'images'"),
        ("just a string", "must be a JSON object"),
    ],
)
def test_malformed_rows_name_file_and_row(tmp_path, bad, message):
    path = _write(tmp_path / "broken.json", [_row(0), _row(1), bad])
    with pytest.raises(ValueError, match=message) as info:
        load_llava_json(path)
    assert "broken.json: row 2" in str(info.value)
    with pytest.raises(ValueError, match="row 2"):
        load_driving_dataset(path)


def test_bad_targets_and_bad_json(tmp_path):
    row = _row(0)
    row["targets"] = {**TARGETS, "speed": "fast"}
    with pytest.raises(ValueError, match=r"bad\.json: row 0 \(id='s0'\): targets\['speed'\]"):
        load_llava_json(_write(tmp_path / "bad.json", [row]))
    (tmp_path / "trunc.json").write_text('[{"id": 1,')
    with pytest.raises(ValueError, match=r"trunc\.json: not valid JSON \(line 1"):
        load_llava_json(tmp_path / "trunc.json")
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_llava_json(tmp_path / "nope.json")


# DriveGPT4 BDD-X label entry, hand-written after the public layout (see docs/data.md).
BDDX_ROW = {
    "id": "1_3",
    "image": "0a1b2c3d.png",
    "idx_list": [0, 4, 8],
    "time_length": 8.0,
    "conversations": [
        {"from": "human", "value": "<video>\nWhat is the action of ego car?"},
        {"from": "gpt", "value": "The car slows down"},
        {"from": "human", "value": "Why does the ego car doing this?"},
        {"from": "gpt", "value": "Because the traffic light turns red"},
        {"from": "human", "value": "Predict the speed and turning angle of the ego car in the next frame."},
        {"from": "gpt", "value": "Speed: 5.31, Turning angle: -2.5"},
    ],
}


def test_drivegpt4_bddx(tmp_path):
    samples = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_testing_label.json", [BDDX_ROW]))
    (s,) = samples
    assert s["split"] == "test" and s["id"] == "1_3" and s["scenario"] == "bddx"
    assert s["images"] == ["0a1b2c3d_0.png", "0a1b2c3d_4.png", "0a1b2c3d_8.png"]
    t = s["targets"]
    assert t["action"] == "The car slows down"
    assert t["justification"] == "Because the traffic light turns red"
    assert (t["speed"], t["steer"]) == (5.31, -2.5)
    assert t["accel"] is None and t["waypoints"] is None
    assert len(s["conversations"]) == 6


def test_drivegpt4_number_variant_fills_placeholders(tmp_path):
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = "Speed: <number_token>, Turning angle: <number_token>"
    row["numbers"] = [5.31, -2.5]
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_training_label.json", [row]))
    assert s["split"] == "train" and (s["targets"]["speed"], s["targets"]["steer"]) == (5.31, -2.5)
    row["numbers"] = [5.31]
    with pytest.raises(
        ValueError, match=r"row 0 \(id='1_3'\): 2 <number_token> placeholders but 'numbers' holds 1"
    ):
        load_drivegpt4_bddx(_write(tmp_path / "BDD_X_training_label.json", [row]))


OMNI_ROW = {
    "id": "a3f9e1",
    "image": [f"nuscenes/samples/{cam}/x.jpg" for cam in ("CAM_FRONT", "CAM_BACK")],
    "conversations": [
        {"from": "human", "value": "<image>\nPlease provide the planning trajectory for the ego car."},
        {
            "from": "gpt",
            "value": "Here is the planned trajectory [PT, (+2.51, -0.02), (+5.03, -0.05), "
            "(+7.55, -0.09), (+10.08, -0.14), (+12.61, -0.20), (+15.15, -0.27)]",
        },
    ],
}


def test_omnidrive_path_data_file_and_folder(tmp_path):
    folder = tmp_path / "path_data" / "text"
    folder.mkdir(parents=True)
    _write(folder / "val.json", [OMNI_ROW])
    _write(folder / "train.json", [OMNI_ROW, {**OMNI_ROW, "id": "b"}])
    (s,) = load_omnidrive_path_data(folder / "val.json")
    assert s["split"] == "val" and len(s["images"]) == 2
    assert s["targets"]["waypoints"][0] == [2.51, -0.02] and len(s["targets"]["waypoints"]) == 6
    assert s["targets"]["speed"] is None
    assert [x["split"] for x in load_omnidrive_path_data(folder)] == ["train", "train", "val"]


def test_omnidrive_number_variant_and_errors(tmp_path):
    row = json.loads(json.dumps(OMNI_ROW))
    row["conversations"][1]["value"] = (
        "Trajectory [PT, " + ", ".join(["(<number_token>, <number_token>)"] * 2) + "]"
    )
    row["number_list"] = [1.5, 0.1, 3.0, 0.25]
    (s,) = load_omnidrive_path_data(_write(tmp_path / "test.json", [row]))
    assert s["targets"]["waypoints"] == [[1.5, 0.1], [3.0, 0.25]]
    del row["number_list"]
    with pytest.raises(ValueError, match=r"test\.json: row 1 .*no number list"):
        load_omnidrive_path_data(_write(tmp_path / "test.json", [OMNI_ROW, row]))


def test_data_package_imports_without_the_sim_extra(monkeypatch):
    import sys

    import drivecode_hf.data as data
    from drivecode_hf.data import highway

    monkeypatch.setitem(sys.modules, "highway_env", None)  # makes `import highway_env` raise ImportError
    assert callable(data.load_driving_dataset) and callable(data.generate_dataset)
    with pytest.raises(ImportError, match=r'pip install "drivecode_hf\[sim\]"'):
        highway.make_env("highway", seed=0)
