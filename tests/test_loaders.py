"""Loaders on hand-written rows: LLaVA JSON, DriveGPT4 BDD-X labels, OmniDrive path_data; malformed rows."""

import json
import math
import re
import warnings

import pytest
from _helpers_data import BDDX_ROW  # (a DriveGPT4 BDD-X label entry, docs/data.md's layout)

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
    # A file's split is a filter on its rows' `split` field; one no row has is an error, as in `load_dataset`.
    with pytest.raises(
        ValueError, match=r"train.json: no row has split 'test' \(the rows' 'split' fields: \['train'\]\)"
    ):
        load_driving_dataset(tmp_path / "train.json", split="test")
    assert len(load_driving_dataset(tmp_path / "test.json", split="test")) == 1
    assert len(load_driving_dataset(_write(tmp_path / "empty.json", []), split="test")) == 0
    no_field = _write(tmp_path / "plain.json", [{k: v for k, v in _row(0).items() if k != "split"}])
    with pytest.raises(
        ValueError, match=r"plain.json: no row has split 'train' \(the rows have no 'split' field\)"
    ):
        load_driving_dataset(no_field, split="train")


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
    # The suffix in capitals is JSON Lines too (it was read as one JSON document: "Extra data" at line 2).
    upper = tmp_path / "rows.JSONL"
    upper.write_text("\n".join(json.dumps(_row(i)) for i in range(2)) + "\n")
    assert [r["id"] for r in load_llava_json(upper)] == ["s0", "s1"]
    assert load_driving_dataset(upper)["id"] == ["s0", "s1"]


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"id": "x"}, "missing 'conversations'"),
        ({"id": "x", "conversations": []}, "non-empty list"),
        ({"id": "x", "conversations": [{"from": "user", "value": "hi"}]}, "role 'user'"),
        ({"id": "x", "conversations": [{"from": "gpt", "value": "hi"}]}, "must alternate"),
        ({"id": "x", "conversations": [{"from": "human", "value": 3}]}, "'value' must be a string"),
        # A "\ud800" escape: before, load_driving_dataset failed in pyarrow with a UnicodeEncodeError, no row named.
        (
            {"id": "x", "conversations": [{"from": "human", "value": "bad \ud800 x"}]},
            r"'conversations'\[0\]\['value'\] holds '\\ud800' at character 4, a lone UTF-16 surrogate",
        ),
        # Every other field too: before, only turn text was checked.
        (
            {"id": "x\udc00", "conversations": [{"from": "human", "value": "a"}]},
            r"'id' holds '\\udc00' at character 1, a lone UTF-16 surrogate",
        ),
        (
            {
                "id": "x",
                "conversations": [{"from": "human", "value": "a"}],
                "images": ["ok.png", "\ud801.png"],
            },
            r"'images'\[1\] holds",
        ),
        (
            {
                "id": "x",
                "conversations": [{"from": "human", "value": "a"}],
                "targets": {"justification": "\ud800"},
            },
            r"'targets'\['justification'\] holds",
        ),
        ({"id": "x", "conversations": [{"from": "human", "value": "a"}], "images": "a.png"}, "'images'"),
        ("just a string", "must be a JSON object"),
    ],
)
def test_malformed_rows_name_file_and_row(tmp_path, bad, message):
    path = tmp_path / "broken.json"  # a row a line, after the "[" line: row 2 starts on line 4
    path.write_text("[\n" + ",\n".join(json.dumps(r) for r in [_row(0), _row(1), bad]) + "\n]\n")
    with pytest.raises(ValueError, match=message) as info:
        load_llava_json(path)
    assert "broken.json: line 4 (row 2" in str(info.value)
    with pytest.raises(ValueError, match=r"line 4 \(row 2"):
        load_driving_dataset(path)


def test_a_key_given_twice_is_refused_with_its_row_or_line(tmp_path):
    # Before, json kept the last of the two values silently (a value pasted in front of the old one was lost).
    text = json.dumps([_row(0), _row(1), _row(2)])
    first = text.index('"speed"', text.index('"s1"'))
    path = tmp_path / "twice.json"
    path.write_text(text[:first] + '"speed": 99.0, ' + text[first:])
    with pytest.raises(
        ValueError, match=r"twice\.json: line 1 \(row 1\): an object gives the key 'speed' twice"
    ):
        load_driving_dataset(path)
    lines = [json.dumps(_row(i)) for i in range(2)] + ['{"id": "a", "id": "b", "conversations": []}']
    (tmp_path / "twice.jsonl").write_text("\n".join(lines))
    with pytest.raises(ValueError, match=r"twice\.jsonl: line 3: an object gives the key 'id' twice"):
        load_llava_json(tmp_path / "twice.jsonl")


def _indented(path, rows, wrap=None):
    """`rows` written as `json.dumps(..., indent=2)` does (in `{"data": rows}` with `wrap`), and the line each
    row's `{` is on."""
    text = json.dumps(rows if wrap is None else {**wrap, "data": rows}, indent=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    brace = "  {" if wrap is None else "    {"
    return path, [k + 1 for k, line in enumerate(text.split("\n")) if line == brace]


@pytest.mark.parametrize("wrap", [None, {"version": "1.0"}])
def test_json_list_errors_name_the_line_the_row_starts_on(tmp_path, wrap):
    # Before, a `.json` list named the row's index only ("bad.json: row 3 (id='s3')"), a count to make in an
    # editor; JSON Lines named the line. Now the line the row's object starts on, and the index.
    bad = _row(3)
    bad["targets"] = {**TARGETS, "speed": "fast"}
    path, lines = _indented(tmp_path / "bad.json", [_row(0), _row(1), _row(2), bad], wrap)
    assert len(lines) == 4 and lines[3] > 40
    for load in (load_llava_json, load_driving_dataset):
        with pytest.raises(
            ValueError, match=rf"bad\.json: line {lines[3]} \(row 3, id='s3'\): targets\['speed'\]"
        ):
            load(path)
    nan = _row(1)
    nan["targets"] = {**TARGETS, "steer": math.nan}
    path, lines = _indented(tmp_path / "nan.json", [_row(0), nan], wrap)
    with pytest.raises(
        ValueError, match=rf"nan\.json: line {lines[1]} \(row 1, id='s1'\): targets\['steer'\]"
    ):
        load_llava_json(path)
    # a key given twice, deep in the row: the row's line (the hook names no place)
    path, lines = _indented(tmp_path / "twice.json", [_row(0), _row(1), _row(2)], wrap)
    text = path.read_text()
    at = text.index('"speed"', text.index('"s2"'))
    path.write_text(text[:at] + '"speed": 99.0, ' + text[at:])
    with pytest.raises(
        ValueError, match=rf"twice\.json: line {lines[2]} \(row 2\): an object gives the key 'speed'"
    ):
        load_driving_dataset(path)
    # an integer beyond 64 bits, and a field of two kinds (load_driving_dataset's column checks)
    path, lines = _indented(tmp_path / "wide.json", [_row(0), {**_row(1), "step": 2**70}], wrap)
    with pytest.raises(
        ValueError, match=rf"wide\.json: line {lines[1]} \(row 1, id='s1'\): field 'step' is the"
    ):
        load_driving_dataset(path)
    path, lines = _indented(tmp_path / "kinds.json", [_row(0), {**_row(1), "step": "7"}], wrap)
    match = rf"kinds\.json: line {lines[1]} \(row 1, id='s1'\): field 'step' is a string, .* line {lines[0]} \(row 0,"
    with pytest.raises(ValueError, match=match):
        load_driving_dataset(path)
    # OmniDrive's number variant: placeholders against the row's number list
    row = json.loads(json.dumps(OMNI_ROW))
    row["conversations"][1]["value"] = "Trajectory [PT, (<number_token>, <number_token>)]"
    row["number_list"] = [1.5]
    path, lines = _indented(tmp_path / "path_data" / "number" / "test.json", [OMNI_ROW, OMNI_ROW, row], wrap)
    with pytest.raises(
        ValueError, match=rf"test\.json: line {lines[2]} \(row 2, id='a3f9e1'\): 2 <number_token>"
    ):
        load_omnidrive_path_data(path)
    # the rows read are the rows `json.loads` reads
    rows = [_row(0), {**_row(1), "n": [1, 2.5, None, "x"]}, _row(2)]
    path, _ = _indented(tmp_path / "good.json", rows, wrap)
    assert load_llava_json(path) == rows


def test_json_list_files_not_read_as_rows_keep_jsons_errors(tmp_path):
    for text, message in [
        (
            '[{"id": 1},\n {"id": 2} {"id": 3}]',
            r"not valid JSON \(line 2, column 12\): Expecting ',' delimiter",
        ),
        ('[{"id": 1}] x', r"not valid JSON \(line 1, column 13\): Extra data"),
        ('[{"id": 1},]', r"not valid JSON \(line 1, column 12\)"),
        # a key given twice in the wrapper object (before: "row 0: an object gives the key 'data' twice")
        ('{"data": [], "data": [{"id": 1}]}', r"f\.json: the top-level object gives the key 'data' twice"),
        ('{"v": 1, "data": [], "v": 2}', r"f\.json: the top-level object gives the key 'v' twice"),
        ('{"rows": []}', r"expected a JSON list of rows, got dict"),
        ("7", r"expected a JSON list of rows, got int"),
        ("[]", None),
        (" \n [ ] \n", None),
    ]:
        path = tmp_path / "f.json"
        path.write_text(text)
        if message is None:
            assert load_llava_json(path) == []
            continue
        with pytest.raises(ValueError, match=message):
            load_llava_json(path)


def test_bad_targets_and_bad_json(tmp_path):
    row = _row(0)
    row["targets"] = {**TARGETS, "speed": "fast"}
    with pytest.raises(ValueError, match=r"bad\.json: line \d+ \(row 0, id='s0'\): targets\['speed'\]"):
        load_llava_json(_write(tmp_path / "bad.json", [row]))
    (tmp_path / "trunc.json").write_text('[{"id": 1,')
    with pytest.raises(ValueError, match=r"trunc\.json: not valid JSON \(line 1"):
        load_llava_json(tmp_path / "trunc.json")
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_llava_json(tmp_path / "nope.json")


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
    # The clip's <video> is one <image> per frame, as a VLM reads the frames (a text model drops them).
    assert s["conversations"][0]["value"] == "<image>\n<image>\n<image>\nWhat is the action of ego car?"
    assert s["conversations"][1:] == BDDX_ROW["conversations"][1:]


@pytest.mark.parametrize(
    "first_turn, expected",
    [
        ("<video>\nWhat now?", "<image>\nWhat now?"),  # one frame
        ("<image>\nWhat now?", "<image>\nWhat now?"),  # already one per frame
        ("What now?", "What now?"),  # no placeholder: left as written
        ("<image><image>\nWhat now?", "<image><image>\nWhat now?"),  # several: left for the processor to name
    ],
)
def test_a_single_placeholder_becomes_one_image_per_frame_and_others_are_kept(tmp_path, first_turn, expected):
    row = json.loads(json.dumps(BDDX_ROW))
    del row["idx_list"]
    row["conversations"][0]["value"] = first_turn
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_testing_label.json", [row]))
    assert s["images"] == ["0a1b2c3d.png"] and s["conversations"][0]["value"] == expected


def test_drivegpt4_number_variant_fills_placeholders(tmp_path):
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = "Speed: <number_token>, Turning angle: <number_token>"
    row["numbers"] = [5.31, -2.5]
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_training_label.json", [row]))
    assert s["split"] == "train" and (s["targets"]["speed"], s["targets"]["steer"]) == (5.31, -2.5)
    row["numbers"] = [5.31]
    with pytest.raises(
        ValueError, match=r"line \d+ \(row 0, id='1_3'\): 2 <number_token> placeholders but 'numbers' holds 1"
    ):
        load_drivegpt4_bddx(_write(tmp_path / "BDD_X_training_label.json", [row]))


def test_a_number_list_no_placeholder_takes_is_warned_about(tmp_path):
    # A file whose rows spell the placeholder otherwise loaded with its values dropped and its targets None,
    # without a word.
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = "Speed: <num>, Turning angle: <num>"
    row["numbers"] = [5.31, -2.5]
    path = _write(tmp_path / "BDD_X_training_label.json", [row, {**row, "numbers": []}])
    with pytest.warns(
        UserWarning,
        match=r"BDD_X_training_label\.json: 1 of 2 rows hold a number list but no <number_token> placeholder, so "
        r"their values are not loaded \(the first: line \d+ \(row 0, id='1_3'\), 'numbers' holds 2 values\)",
    ):
        load_drivegpt4_bddx(path)
    omni = tmp_path / "path_data" / "number" / "test.jsonl"
    omni.parent.mkdir(parents=True)
    text = {"from": "gpt", "value": "[PT, (1.50, 0.25)]"}
    omni.write_text(
        json.dumps({"id": "o", "values": [1.5], "conversations": [row["conversations"][0], text]})
    )
    with pytest.warns(
        UserWarning, match=r"test\.jsonl: 1 of 1 rows .* \(the first: line 1 \(id='o'\), 'values'"
    ):
        load_driving_dataset(omni)
    # Rows whose list their placeholders take, or with an empty list, load without a warning.
    row["conversations"][5]["value"] = "Speed: <number_token>, Turning angle: <number_token>"
    _write(path, [row, {**row, "numbers": [], "conversations": BDDX_ROW["conversations"]}])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_drivegpt4_bddx(path)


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
    assert s["conversations"][0]["value"].startswith("<image>\n<image>\nPlease provide")  # one per camera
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
    with pytest.raises(ValueError, match=r"test\.json: line 1 \(row 1, .*no number list"):
        load_omnidrive_path_data(_write(tmp_path / "test.json", [OMNI_ROW, row]))


def test_a_literal_number_token_in_a_llava_file_is_refused_naming_file_line_and_turn(tmp_path):
    # Before, it loaded: the processor then stopped training with "item 2 has 1 <number_token> but no
    # number_values were given; pass number_values=[[...], ...]" (no file, no line; a Python-API hint for a CLI
    # user), and the text arm named "row 2 of the dataset".
    rows = [_row(0), _row(1), _row(2)]
    rows[2]["conversations"][1]["value"] = rows[2]["conversations"][1]["value"].replace(
        "Speed: ", "Speed: <number_token> ", 1
    )
    (tmp_path / "train.jsonl").write_text(
        "\n".join([json.dumps(rows[0]), json.dumps(rows[1]), "", json.dumps(rows[2])])
    )
    message = (
        r"train\.jsonl: line 4 \(id='s2'\): turn 1 holds a literal <number_token> \('Speed: <number_token> 20\.50"
        r".*write the number there as text.*BDD_X_\*_label\.json, or a file in an OmniDrive path_data/number/"
    )
    with pytest.raises(ValueError, match=message):
        load_driving_dataset(tmp_path)
    with pytest.raises(ValueError, match=message):
        load_driving_dataset(tmp_path / "train.jsonl", split="train")
    with pytest.raises(
        ValueError, match=message
    ):  # the public LLaVA reader too (it returned the row as stored)
        load_llava_json(tmp_path / "train.jsonl")
    # With a number list too (a number-variant file outside a number/ folder): the list is named.
    _write(
        tmp_path / "test.json",
        [
            {
                **OMNI_ROW,
                "conversations": [
                    OMNI_ROW["conversations"][0],
                    {"from": "gpt", "value": "[PT, (<number_token>, 1.0)]"},
                ],
                "nums": [2.5],
            }
        ],
    )
    (tmp_path / "train.jsonl").unlink()
    with pytest.raises(
        ValueError, match=r"test\.json: line \d+ \(row 0, id='a3f9e1'\): turn 1 .*number list \('nums'\)"
    ):
        load_driving_dataset(tmp_path)
    # The same file as a number variant loads, its values written back.
    number = tmp_path / "path_data" / "number"
    number.mkdir(parents=True)
    (tmp_path / "test.json").rename(number / "test.json")
    (s,) = load_driving_dataset(number)["test"]
    assert (
        s["targets"]["waypoints"] == [[2.5, 1.0]] and "<number_token>" not in s["conversations"][1]["value"]
    )


def test_data_package_imports_without_the_sim_extra(monkeypatch):
    import sys

    import drivecode_hf.data as data
    from drivecode_hf.data import highway

    monkeypatch.setitem(sys.modules, "highway_env", None)  # makes `import highway_env` raise ImportError
    assert callable(data.load_driving_dataset) and callable(data.generate_dataset)
    with pytest.raises(ImportError, match=r'pip install "drivecode_hf\[sim\]"'):
        highway.make_env("highway", seed=0)


def test_jsonl_strings_may_hold_unicode_line_separators(tmp_path):
    # json.dumps(ensure_ascii=False) writes U+2028 / U+0085 raw; only "\n" ends a JSON Lines record.
    path = tmp_path / "rows.jsonl"
    rows = [_row(0), _row(1)]
    rows[0]["conversations"][0]["value"] = "left\u2028lane\x85ahead\x0cend"
    path.write_bytes("\r\n".join(json.dumps(r, ensure_ascii=False) for r in rows).encode() + b"\r\n\n{bad\n")
    with pytest.raises(ValueError, match=r"rows\.jsonl: line 4 is not valid JSON"):
        load_llava_json(path)
    path.write_bytes(path.read_bytes().removesuffix(b"{bad\n"))
    loaded = load_llava_json(path)
    assert [r["id"] for r in loaded] == ["s0", "s1"]
    assert loaded[0]["conversations"][0]["value"] == "left\u2028lane\x85ahead\x0cend"


def test_jsonl_errors_name_the_line_not_the_row_index(tmp_path):
    path = tmp_path / "rows.jsonl"
    bad = {"id": "x", "conversations": [{"from": "gpt", "value": "hi"}]}
    path.write_text("\n".join([json.dumps(_row(0)), "", "", json.dumps(bad)]) + "\n")
    with pytest.raises(ValueError, match=r"rows\.jsonl: line 4 \(id='x'\): turn 0 .*must alternate"):
        load_llava_json(path)
    with pytest.raises(ValueError, match=r"rows\.jsonl: line 4 \(id='x'\)"):
        load_driving_dataset(path)
    omni = tmp_path / "val.jsonl"
    omni.write_text("\n" + json.dumps(OMNI_ROW).replace("(+2.51, -0.02)", "(<number_token>, -0.02)") + "\n")
    with pytest.raises(ValueError, match=r"val\.jsonl: line 2 \(id='a3f9e1'\): 1 <number_token>"):
        load_omnidrive_path_data(omni)


def test_public_jsonl_files_name_the_line_in_load_driving_dataset_errors(tmp_path):
    # Before, a BDD-X label file in JSON Lines gave 0-based row indices here ("row 1 (id='b') ... in row 0"),
    # where the same rows as a LLaVA test.jsonl gave "line 4 ... line 2", as docs/data.md says.
    rows = [{**BDDX_ROW, "id": "a"}, {**BDDX_ROW, "id": "b", "time_length": "8 s"}]
    path = tmp_path / "BDD_X_testing_label.jsonl"
    path.write_text("\n" + json.dumps(rows[0]) + "\n\n" + json.dumps(rows[1]) + "\n")
    message = (
        r"BDD_X_testing_label\.jsonl: line 4 \(id='b'\): field 'time_length' is a string, but it is a number in "
        r"line 2 \(id='a'\)"
    )
    with pytest.raises(ValueError, match=message):
        load_driving_dataset(tmp_path)
    with pytest.raises(ValueError, match=message):
        load_driving_dataset(path)
    path.unlink()  # a JSON list: its row indices, as before
    with pytest.raises(
        ValueError, match=r"label\.json: line \d+ \(row 1, id='b'\): .* number in line \d+ \(row 0, id='a'\)"
    ):
        load_driving_dataset(_write(tmp_path / "BDD_X_testing_label.json", rows))
    # OmniDrive's too (its loader keeps a turn's other keys: here one of two kinds).
    omni = tmp_path / "path_data" / "val.jsonl"
    omni.parent.mkdir()
    turns = [[{**t, "weight": w} for t in OMNI_ROW["conversations"]] for w in (1.0, "high")]
    omni.write_text(
        "\n\n" + "\n".join(json.dumps({**OMNI_ROW, "id": k, "conversations": c}) for k, c in zip("ab", turns))
    )
    with pytest.raises(
        ValueError,
        match=r"val\.jsonl: line 4 \(id='b'\): field 'conversations\[\]\.weight' is a string, .* in line 3 \(id='a'\)",
    ):
        load_driving_dataset(omni.parent)


@pytest.mark.parametrize(
    "load, row, message",
    [
        (load_driving_dataset, {"image": 5}, r"'image' must be a path string or a list of them, got 5"),
        (load_llava_json, {"image": [1, 2]}, r"'image' must be a path string .*got \[1, 2\]"),
        (load_omnidrive_path_data, {"image": 5}, r"'image' must be a path string .*got 5"),
        (
            load_omnidrive_path_data,
            {"image": {"CAM_FRONT": "front.jpg"}},
            r"'image' must be a path string .*got \{'CAM_FRONT': 'front.jpg'\}",
        ),
        (load_drivegpt4_bddx, {"image": 7}, r"'image' must be a path string .*got 7"),
        (
            load_drivegpt4_bddx,
            {"image": "c.png", "idx_list": [0, None]},
            r"'idx_list' must be a list of integer frame indices, got \[0, None\]",
        ),
        (load_drivegpt4_bddx, {"image": "c.png", "idx_list": [0, 4.0]}, r"'idx_list' .*got \[0, 4.0\]"),
    ],
)
def test_image_fields_of_the_wrong_type_name_file_row_and_value(tmp_path, load, row, message):
    path = _write(tmp_path / "data.json", [_row(0), {**_row(1), **row}])
    with pytest.raises(ValueError, match=r"data\.json: line \d+ \(row 1, id='s1'\): " + message):
        load(path)


@pytest.mark.parametrize("key, value", [("action", 5), ("justification", ["too", "close"])])
def test_action_and_justification_must_be_strings(tmp_path, key, value):
    bad = _row(1)
    bad["targets"] = {**TARGETS, key: value}
    path = _write(tmp_path / "mixed.json", [_row(0), bad])
    got = re.escape(repr(value))
    with pytest.raises(
        ValueError, match=rf"mixed\.json: line \d+ \(row 1, id='s1'\): targets\['{key}'\] must .*got {got}"
    ):
        load_driving_dataset(path)


def test_image_and_images_are_both_kept(tmp_path):
    rows = [
        {**_row(0), "image": "a.png", "images": ["b.png"]},
        {**_row(1), "image": "b.png", "images": ["b.png", "c.png"]},  # already there: not repeated
    ]
    ds = load_driving_dataset(_write(tmp_path / "both.json", rows))
    assert ds["images"] == [["a.png", "b.png"], ["b.png", "c.png"]] and "image" not in ds.column_names
    omni = {**OMNI_ROW, "images": ["extra/x.jpg"]}
    (s,) = load_omnidrive_path_data(_write(tmp_path / "val.json", [omni]))
    assert s["images"] == [*OMNI_ROW["image"], "extra/x.jpg"]


def test_unknown_target_keys_are_refused_not_dropped(tmp_path):
    row = _row(1)
    row["targets"] = {**TARGETS, "yaw_rate": 0.3}
    path = _write(tmp_path / "extra.json", [_row(0), row])
    with pytest.raises(
        ValueError,
        match=r"extra\.json: line \d+ \(row 1, id='s1'\): unknown target key 'yaw_rate' \(the targets are \['speed', ",
    ):
        load_driving_dataset(path)
    assert load_llava_json(path)[1]["targets"]["yaw_rate"] == 0.3  # rows as stored: nothing dropped there


def test_drivegpt4_controls_come_from_the_turn_that_states_them(tmp_path):
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][3]["value"] = "Because the speed limit drops to 25 mph"
    row["conversations"][5]["value"] = "The speed limit is 30. Speed: 5.31, Turning angle: -2.5"
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_testing_label.json", [row]))
    assert (s["targets"]["speed"], s["targets"]["steer"]) == (5.31, -2.5)
    assert s["targets"]["justification"] == "Because the speed limit drops to 25 mph"
    row["conversations"][5]["value"] = (
        "It drives at a speed of 4.2 m/s with a course of 1.5"  # free text only
    )
    row["conversations"][3]["value"] = "Because the road is clear"
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_testing_label.json", [row]))
    assert (s["targets"]["speed"], s["targets"]["steer"]) == (4.2, 1.5)
    # "speed" is a whole word: this justification's "speeding ... 2 seconds" had given speed 2 (and no steer).
    row["conversations"][3]["value"] = "The car is speeding up because the light turned green 2 seconds ago"
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_testing_label.json", [row]))
    assert (s["targets"]["speed"], s["targets"]["steer"]) == (4.2, 1.5)


@pytest.mark.parametrize(
    "answer, speed, steer",
    [
        # units are read as parse_answer reads them (these had given 20 m/s and 0.1 degrees, and 30 m/s)
        ("Speed: 20 km/h, Turning angle: 0.1 rad", 20 / 3.6, math.degrees(0.1)),
        ("It drives at a speed of 30 mph with a course of 2 degrees", 30 * 0.44704, 2.0),
        # a number running on into another is no target (these had given 5 and 1)
        ("Speed: 5-6 km/h, Turning angle: 2", None, 2.0),
        ("The speed is 1_000 and the turning angle is 2", None, None),
    ],
)
def test_drivegpt4_controls_are_read_in_their_units(tmp_path, answer, speed, steer):
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = answer
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_testing_label.json", [row]))
    assert s["targets"]["speed"] == (None if speed is None else pytest.approx(speed))
    assert s["targets"]["steer"] == (None if steer is None else pytest.approx(steer))


@pytest.mark.parametrize(
    "field, values, message",
    [
        (
            "scenario",
            ["highway", 7],
            r"line 2 \(id='s1'\): field 'scenario' is a number, but it is a string in line 1",
        ),
        (
            "extra",
            [{"a": 1}, [1]],
            r"line 2 \(id='s1'\): field 'extra' is a list, but it is an object in line 1",
        ),
        (
            "extra",
            [{"a": 1}, {"a": "x"}],
            r"line 2 \(id='s1'\): field 'extra.a' is a string, but it is a number",
        ),
        ("flag", [True, 1], r"line 2 \(id='s1'\): field 'flag' is a number, but it is a boolean in line 1"),
    ],
)
def test_a_field_of_two_kinds_names_its_file_and_rows(tmp_path, field, values, message):
    # Arrow refuses such a column with a message that names neither ("Expected bytes, got a 'int' object").
    path = tmp_path / "train.jsonl"
    path.write_text("\n".join(json.dumps({**_row(i), field: v}) for i, v in enumerate(values)) + "\n")
    with pytest.raises(ValueError, match=r"train\.jsonl: " + message):
        load_driving_dataset(path)
    with pytest.raises(ValueError, match=message):
        load_driving_dataset(tmp_path, split="train")
    # Ints and floats, and missing values, share a column.
    path.write_text(
        "\n".join(json.dumps({**_row(i), "weight": v}) for i, v in enumerate([1, 2.5, None])) + "\n"
    )
    assert load_driving_dataset(path)["weight"] == [1.0, 2.5, None]


@pytest.mark.parametrize(
    "field, value, name",
    [
        ("targets", {"speed": 10**30}, r"'targets\.speed' is the integer 100000000000\.\.\. \(31 digits\)"),
        (
            "targets",
            {"waypoints": [[2**63, 1.0]]},
            r"'targets\.waypoints\[\]\[\]' is the integer 9223372036854775808,",
        ),
        ("episode", -(2**63) - 1, r"'episode' is the integer -9223372036854775809,"),
        ("step", 2**64, r"'step' is the integer 18446744073709551616,"),
    ],
)
def test_an_integer_beyond_64_bits_names_its_field_and_row(tmp_path, field, value, name):
    # Arrow failed with "Python int too large to convert to C long" (or "PyLong is too large to fit int64"),
    # naming neither the file nor the row; the validation had passed (10**30 is a finite number).
    path = tmp_path / "train.jsonl"
    path.write_text("\n".join(json.dumps({**_row(i), field: v}) for i, v in enumerate([None, value])) + "\n")
    with pytest.raises(ValueError, match=r"train\.jsonl: line 2 \(id='s1'\): field " + name):
        load_driving_dataset(path)
    # The 64-bit bounds themselves load, as integers.
    path.write_text(
        "\n".join(json.dumps({**_row(i), "step": v}) for i, v in enumerate([2**63 - 1, -(2**63)]))
    )
    assert load_driving_dataset(path)["step"] == [2**63 - 1, -(2**63)]


def test_a_folder_whose_splits_share_ids_is_warned_about(tmp_path):
    # Before, train copied into test trained and evaluated on the same rows without a word.
    _write(tmp_path / "train.json", [_row(0), _row(1)])
    _write(tmp_path / "test.json", [_row(1, split="test"), _row(2, split="test")])
    with pytest.warns(
        UserWarning, match=r"1 row\(s\) of 'test' are in 'train' too, same id and turns \(the first: 's1'\)"
    ):
        load_driving_dataset(tmp_path)
    # An id that repeats within a split, one of whose rows is copied into another split, is found too.
    _write(tmp_path / "test.json", [_row(5, split="test"), {**_row(1, split="test"), "id": "s5"}])
    _write(tmp_path / "train.json", [{**_row(1), "id": "s5"}])
    with pytest.warns(UserWarning, match=r"1 row\(s\) of 'test' are in 'train' too"):
        load_driving_dataset(tmp_path)
    _write(tmp_path / "train.json", [_row(0), _row(1)])
    # Other rows under the same ids (per-file counters) are not the same rows: no warning.
    other = [_row(1, split="test"), _row(2, split="test")]
    other[0]["conversations"] = [{**other[0]["conversations"][0], "value": "Ego speed 9.00 m/s. What next?"},
                                 other[0]["conversations"][1]]  # fmt: skip
    _write(tmp_path / "test.json", other)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_driving_dataset(tmp_path)


def test_filled_numbers_do_not_run_on_from_the_word_or_number_before(tmp_path):
    # The released number variants may put a placeholder right after a word or another placeholder; the text
    # must read back as the same numbers ("speed5" is an identifier, "-0.050.01" one garbled number).
    row = json.loads(json.dumps(BDDX_ROW))
    row["conversations"][5]["value"] = (
        "Speed:<number_token> m/s, Turning angle: <number_token>, gap<number_token><number_token> m"
    )
    row["numbers"] = [5.31, -2.5, -0.05, 0.01]
    (s,) = load_drivegpt4_bddx(_write(tmp_path / "BDD_X_training_label.json", [row]))
    assert s["conversations"][5]["value"] == "Speed:5.31 m/s, Turning angle: -2.5, gap -0.05 0.01 m"


def test_a_utf8_byte_order_mark_is_read_past(tmp_path):
    # Windows tools write UTF-8 with a BOM; the file had been refused as "not valid JSON: Unexpected UTF-8 BOM".
    rows = [_row(0), _row(1)]
    (tmp_path / "train.json").write_bytes(b"\xef\xbb\xbf" + json.dumps(rows).encode())
    (tmp_path / "test.jsonl").write_bytes(b"\xef\xbb\xbf" + "\r\n".join(json.dumps(r) for r in rows).encode())
    assert load_llava_json(tmp_path / "train.json") == rows == load_llava_json(tmp_path / "test.jsonl")
    assert load_driving_dataset(tmp_path / "test.jsonl")["id"] == ["s0", "s1"]
    # Only at the start: elsewhere U+FEFF is a character of the text, kept.
    rows[1]["conversations"][0]["value"] = "\ufeffEgo speed 1.50 m/s."
    (tmp_path / "train.json").write_bytes(b"\xef\xbb\xbf" + json.dumps(rows, ensure_ascii=False).encode())
    assert load_llava_json(tmp_path / "train.json")[1]["conversations"][0]["value"].startswith("\ufeff")


def test_a_later_answer_naming_a_point_does_not_replace_the_planned_trajectory(tmp_path):
    # The last answer with any (x, y) pair had won: a scene answer after the [PT, ...] one made the target one point.
    row = {
        **OMNI_ROW,
        "conversations": [
            *OMNI_ROW["conversations"],
            {"from": "human", "value": "Where is the closest car?"},
            {"from": "gpt", "value": "A car at (12.30, -2.10) ahead on the left, moving slowly."},
        ],
    }
    (s,) = load_omnidrive_path_data(_write(tmp_path / "test.json", [row]))
    assert s["targets"]["waypoints"][0] == [2.51, -0.02] and len(s["targets"]["waypoints"]) == 6
    # Without a [PT, ...] list anywhere, the last answer with pairs still gives them.
    bare = {
        **row,
        "conversations": [row["conversations"][0], {"from": "gpt", "value": "(1.0, 0.5), (2.0, 1.0)"}],
    }
    (s,) = load_omnidrive_path_data(_write(tmp_path / "test.json", [bare]))
    assert s["targets"]["waypoints"] == [[1.0, 0.5], [2.0, 1.0]]
