"""Dataset folders: a DatasetDict with a card, never written over foreign files, never loaded half-written."""

from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path

import pytest

from drivecode_hf.data.dataset_io import (
    abandon_dataset_write,
    check_output_dir,
    finish_dataset_write,
    is_driving_dataset,
    load_driving_dataset,
    read_dataset_rows,
    start_dataset_write,
)


def _sample(i: int, split: str, images: list[str] | None = None) -> dict:
    sample = {
        "id": f"highway-s0-e{i:05d}-t0000",
        "scenario": "highway",
        "episode": i,
        "step": 0,
        "split": split,
        "conversations": [
            {"from": "human", "value": f"Speed history: 2{i}.0 m/s. Predict the speed."},
            {"from": "gpt", "value": f"Speed: 2{i}.5 m/s."},
        ],
        "targets": {
            "speed": 20.5 + i,
            "steer": 0.0,
            "accel": 0.1,
            "waypoints": [[1.0, 0.0]] * 6,
            "action": "keeps its lane",
            "justification": "the road is clear",
        },  # fmt: skip
    }
    if images is not None:
        sample["images"] = images
    return sample


META = {"generator": "drivecode_hf.data.highway.generate_dataset", "settings": {"seed": 0, "n_episodes": 3},
        "counts": {"train": 2, "test": 1}}  # fmt: skip
SAMPLES = [_sample(0, "train"), _sample(1, "train"), _sample(2, "test")]


def _write(out: Path, samples=SAMPLES, overwrite: bool = False) -> Path:
    staging = start_dataset_write(out, overwrite=overwrite)
    finish_dataset_write(staging, out, samples, META)
    return out


def test_folder_is_a_datasetdict_for_us_and_for_datasets_load_dataset(tmp_path):
    import datasets

    out = _write(tmp_path / "data")
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "meta.json", "test.json", "train.json"]
    ours = load_driving_dataset(out)
    assert isinstance(ours, datasets.DatasetDict) and {k: len(v) for k, v in ours.items()} == {
        "train": 2,
        "test": 1,
    }
    assert ours["test"][0]["targets"]["speed"] == 22.5
    # The card's `configs` map the splits. (A cache of its own: datasets caches such a folder by its name and the
    # card's file names, so the user's cache would hand this test's rows to every later folder named `data`.)
    theirs = datasets.load_dataset(str(out), cache_dir=str(tmp_path / "datasets-cache"))
    assert {k: len(v) for k, v in theirs.items()} == {"train": 2, "test": 1}
    assert theirs["train"]["id"] == ours["train"]["id"]
    meta = json.loads((out / "meta.json").read_text())
    assert set(meta["files"]) == {"train.json", "test.json"} and meta["settings"] == META["settings"]


def test_the_cards_datasets_example_loads_a_rewritten_folders_rows(tmp_path):
    # datasets caches a local folder whose card has `configs` by its name and file names: a folder rewritten in
    # place (or another `data` folder) loaded with `load_dataset(folder)` as the rows cached first. The card's
    # example that names the files reads the files there are.
    import datasets

    out = tmp_path / "data"

    def card_example_rows() -> dict:
        text = (out / "README.md").read_text()
        (line,) = [x for x in text.splitlines() if x.startswith('ds = datasets.load_dataset("json"')]
        call = line.removeprefix("ds = datasets.").replace("PATH", str(out))
        cached = str(tmp_path / "datasets-cache")  # one cache for both loads, as the user's would be
        assert call.endswith(")")
        ds = eval("datasets." + call[:-1] + ", cache_dir=cached)", {"datasets": datasets, "cached": cached})
        return {split: ds[split]["id"] for split in ds}

    _write(out)
    assert card_example_rows() == {"train": [SAMPLES[0]["id"], SAMPLES[1]["id"]], "test": [SAMPLES[2]["id"]]}
    other = [_sample(5, "train"), _sample(6, "test"), _sample(7, "test")]
    _write(out, samples=other)
    assert card_example_rows() == {"train": [other[0]["id"]], "test": [other[1]["id"], other[2]["id"]]}


def test_dataset_card_loads_with_huggingface_hub(tmp_path):
    from huggingface_hub import DatasetCard

    card = DatasetCard.load(_write(tmp_path / "data") / "README.md")
    assert card.data.configs[0]["data_files"] == [
        {"split": "train", "path": "train.json"},
        {"split": "test", "path": "test.json"},
    ]
    assert "n_episodes" in card.text and card.data.license == "apache-2.0"
    assert card.data.size_categories == "n<1K"


@pytest.mark.parametrize(
    ("rows", "size"),
    [
        (999, "n<1K"),
        (1_000, "1K<n<10K"),
        (99_999, "10K<n<100K"),
        (150_000, "100K<n<1M"),
        (2_500_000, "1M<n<10M"),
    ],
)
def test_the_dataset_cards_size_category_holds_its_row_count(rows, size):
    # Every folder of 10,000 rows or more was "10K<n<100K", a 150,000-row one too.
    from huggingface_hub import DatasetCard

    from drivecode_hf.data.dataset_io import _dataset_card

    card = DatasetCard(
        _dataset_card({"counts": {"train": rows - rows // 5, "test": rows // 5}, "settings": {}})
    )
    assert card.data.size_categories == size


def test_rendered_frames_load_as_an_image_feature(tmp_path):
    import datasets
    from PIL import Image

    out = tmp_path / "data"
    staging = start_dataset_write(out)
    (staging / "images").mkdir()
    Image.new("RGB", (8, 4), (255, 0, 0)).save(staging / "images" / "a.png")
    finish_dataset_write(
        staging, out, [_sample(0, "train", ["images/a.png"]), _sample(1, "test", ["images/a.png"])], META
    )
    ds = load_driving_dataset(out, split="train")
    assert isinstance(ds.features["images"].feature, datasets.Image)
    assert ds[0]["images"][0].size == (8, 4)


def test_an_empty_or_non_image_frame_is_named_at_load_and_missing_frames_warn(tmp_path):
    # Before, such a frame failed only when its row was read, with PIL's "cannot identify image file" and no row;
    # and one missing frame silently left every row's frames as path strings.
    from PIL import Image

    out = tmp_path / "data"
    staging = start_dataset_write(out)
    (staging / "images").mkdir()
    Image.new("RGB", (8, 4)).save(staging / "images" / "a.png")
    (staging / "images" / "b.png").write_bytes(b"")
    (staging / "images" / "c.png").write_text("not an image")
    rows = [_sample(0, "train", ["images/a.png"]), _sample(1, "train", ["images/b.png"]),
            _sample(2, "test", ["images/a.png"])]  # fmt: skip
    finish_dataset_write(staging, out, rows, META)
    with pytest.raises(ValueError, match=r"line \d+ \(row 1, id=.*\): frame images/b.png is empty"):
        load_driving_dataset(out)
    (out / "images" / "b.png").write_bytes((out / "images" / "c.png").read_bytes())
    with pytest.raises(
        ValueError, match="frame images/b.png is not a PNG, JPEG, GIF, BMP, TIFF or WebP image"
    ):
        load_driving_dataset(out)
    # Cut short (an interrupted copy) with a valid header: before, it failed only when its row was read.
    (out / "meta.json").unlink()  # a plain LLaVA folder from here on: its train.json is rewritten below
    for name, image_format in (("b.png", "PNG"), ("b.jpg", "JPEG"), ("b.gif", "GIF"), ("b.webp", "WEBP")):
        Image.new("RGB", (32, 16), (200, 10, 10)).save(out / "images" / name, format=image_format)
        rows[1]["images"] = [f"images/{name}"]
        (out / "train.json").write_text(json.dumps(rows[:2]))
        assert len(load_driving_dataset(out, split="train")) == 2, name
        whole = (out / "images" / name).read_bytes()
        (out / "images" / name).write_bytes(whole[: len(whole) * 2 // 3])
        with pytest.raises(
            ValueError, match=rf"line \d+ \(row 1, id=.*\): frame images/{name} is cut short: "
        ):
            load_driving_dataset(out, split="train")
        # Padding or data appended after the end marker (sector padding, a motion-photo JPEG) is no cut.
        (out / "images" / name).write_bytes(whole + b"\0" * 128)
        assert len(load_driving_dataset(out, split="train")) == 2, name
    # A larger frame cut in half (a GIF's ";" trailer byte occurs inside its data; a JPEG's EXIF thumbnail has its
    # own end marker): refused too, by the decode.
    import numpy as np

    noise = Image.fromarray(np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8))
    thumb = noise.resize((32, 24))
    exif = Image.Exif()
    for name, save in (("big.gif", dict(format="GIF")), ("big.jpg", dict(format="JPEG", exif=exif))):
        noise.save(out / "images" / name, **save)
        if name.endswith(".jpg"):  # a JPEG that holds a thumbnail JPEG (its own FFD9) early on
            data = (out / "images" / name).read_bytes()
            small = __import__("io").BytesIO()
            thumb.save(small, format="JPEG")
            (out / "images" / name).write_bytes(
                data[:2]
                + b"\xff\xfe"
                + (len(small.getvalue()) + 2).to_bytes(2, "big")
                + small.getvalue()
                + data[2:]
            )
        rows[1]["images"] = [f"images/{name}"]
        (out / "train.json").write_text(json.dumps(rows[:2]))
        assert len(load_driving_dataset(out, split="train")) == 2, name
        whole = (out / "images" / name).read_bytes()
        (out / "images" / name).write_bytes(whole[: len(whole) // 2])
        with pytest.raises(ValueError, match=rf"frame images/{name} is cut short: "):
            load_driving_dataset(out, split="train")
    rows[1]["images"] = ["images/b.png"]
    (out / "train.json").write_text(json.dumps(rows[:2]))
    (out / "images" / "b.png").unlink()
    with pytest.warns(UserWarning, match="1 of 2 frames are not on disk .* every row keeps its frame paths"):
        ds = load_driving_dataset(out, split="train")
    assert ds[0]["images"] == ["images/a.png"]


def test_a_bad_frame_names_its_file_and_line(tmp_path):
    # Before: "<folder>: row 1 (id=...)" for a JSON Lines file, and, with split= on a file, the row's index among
    # that split's rows ("row 0").
    from PIL import Image

    (tmp_path / "images").mkdir()
    Image.new("RGB", (8, 4)).save(tmp_path / "images" / "a.png")
    (tmp_path / "images" / "b.png").write_bytes(b"")
    rows = [_sample(0, "test", ["images/a.png"]), _sample(1, "train", ["images/b.png"])]
    (tmp_path / "train.jsonl").write_text("\n" + json.dumps(rows[0]) + "\n\n" + json.dumps(rows[1]) + "\n")
    message = r"train\.jsonl: line 4 \(id='highway-s0-e00001-t0000'\): frame images/b\.png is empty"
    for args in ((tmp_path,), (tmp_path / "train.jsonl",), (tmp_path / "train.jsonl", "train")):
        with pytest.raises(ValueError, match=message):
            load_driving_dataset(*args)


def test_a_mixed_or_truncated_folder_refuses_to_load(tmp_path):
    out = _write(tmp_path / "data")
    other = _write(tmp_path / "other", samples=[_sample(5, "train"), _sample(6, "test")])
    (out / "test.json").write_bytes((other / "test.json").read_bytes())  # a test split from another run
    with pytest.raises(ValueError, match="test.json does not match meta.json"):
        load_driving_dataset(out)
    (out / "test.json").unlink()
    with pytest.raises(ValueError, match="incomplete dataset, test.json is missing"):
        load_driving_dataset(out)


def test_an_interrupted_write_leaves_the_previous_dataset_whole(tmp_path, monkeypatch):
    out = _write(tmp_path / "data")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    import drivecode_hf.data.dataset_io as io

    def fail(*args, **kwargs):  # the disk fills up while the dataset card is written
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(io, "_dataset_card", fail)
    staging = start_dataset_write(out)
    with pytest.raises(OSError, match="No space left"):
        try:
            finish_dataset_write(staging, out, [_sample(7, "train"), _sample(8, "test")], META)
        except BaseException:
            abandon_dataset_write(staging)
            raise
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # no staging folder left behind
    assert len(load_driving_dataset(out)["train"]) == 2


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
def test_a_signal_between_the_two_renames_leaves_a_whole_dataset(tmp_path, monkeypatch, signum):
    # Before, SIGTERM (raised by `drivecode data`'s handler) or Ctrl-C right after the earlier dataset was moved
    # aside left the output missing, and the caller's cleanup removed the finished staging folder: only the
    # `.data.old-*` folder held a dataset. Now the signal ends the run after the swap, the new dataset in place.
    import signal

    class Terminated(BaseException):
        pass

    def on_signal(*_):
        raise Terminated

    out = _write(tmp_path / "data")
    previous = signal.signal(getattr(signal, signum), on_signal)
    real, calls = os.replace, []

    def replace(src, dst):
        real(src, dst)
        calls.append(dst)
        if len(calls) == 1:
            signal.raise_signal(getattr(signal, signum))

    staging = start_dataset_write(out)
    monkeypatch.setattr(os, "replace", replace)
    try:
        with pytest.raises(Terminated):
            try:
                finish_dataset_write(staging, out, [_sample(7, "train"), _sample(8, "test")], META)
            except BaseException:
                abandon_dataset_write(staging)
                raise
        assert signal.getsignal(getattr(signal, signum)) is on_signal  # (the handler put back)
    finally:
        monkeypatch.setattr(os, "replace", real)
        signal.signal(getattr(signal, signum), previous)
    assert len(calls) == 2 and load_driving_dataset(out)["test"]["id"] == ["highway-s0-e00008-t0000"]
    assert sorted(os.listdir(tmp_path)) == ["data"]  # (the earlier dataset deleted before the signal ran)


def test_generate_dataset_killed_midway_leaves_nothing_loadable(tmp_path, monkeypatch):
    pytest.importorskip("highway_env")
    from drivecode_hf.data import highway

    calls = {"n": 0}
    real = highway._episode_samples

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # Ctrl-C during the second episode
        return real(*args, **kwargs)

    monkeypatch.setattr(highway, "_episode_samples", interrupted)
    with pytest.raises(KeyboardInterrupt):
        highway.generate_dataset(tmp_path / "data", n_episodes=2, steps_per_episode=3, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the folder nor a staging folder


def test_foreign_files_are_refused_before_any_work_unless_overwrite(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "train.json").write_text("my own file")
    with pytest.raises(FileExistsError, match=r"did not write \(train.json\).*--overwrite"):
        start_dataset_write(out)
    assert (out / "train.json").read_text() == "my own file"
    _write(out, overwrite=True)
    assert is_driving_dataset(out) and len(load_driving_dataset(out)["test"]) == 1
    _write(out)  # an earlier dataset may be replaced without --overwrite
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        start_dataset_write(out)


def test_an_earlier_dataset_edited_by_hand_is_not_replaced_without_overwrite(tmp_path):
    # Before, a folder `drivecode data` wrote was replaced whatever its files held since: a row fixed by hand in
    # train.json was lost without a word (the loaders already refuse such a folder: it does not match meta.json).
    from drivecode_hf.cli import precheck

    out = _write(tmp_path / "data")
    written = (out / "train.json").read_bytes()
    rows = json.loads(written)
    rows[0]["conversations"][1]["value"] = "Speed: 21.0 m/s. (fixed by hand)"
    (out / "train.json").write_text(json.dumps(rows))
    edited = (out / "train.json").read_bytes()
    message = (
        rf"data folder {re.escape(str(out))} is an earlier dataset whose train.json was changed .*--overwrite"
    )
    with pytest.raises(FileExistsError, match=message):
        start_dataset_write(out)
    args = argparse.Namespace(command="data", output=str(out), overwrite=False)
    assert precheck(args) == 2  # (the launcher's check, before the simulation is imported)
    assert (out / "train.json").read_bytes() == edited and sorted(os.listdir(tmp_path)) == ["data"]
    (out / "train.json").write_bytes(written)
    (out / "test.json").unlink()  # a split file deleted loses nothing: replaced as before
    _write(out, samples=SAMPLES[:2] + [_sample(3, "test")])
    assert load_driving_dataset(out)["test"]["id"] == ["highway-s0-e00003-t0000"]
    (out / "train.json").write_text(json.dumps(rows))
    _write(out, overwrite=True)
    assert len(load_driving_dataset(out)["train"]) == 2


def test_check_output_dir_checks_the_folder_a_dotted_path_names(tmp_path, monkeypatch):
    # `mine/new/..` is `mine` once its writer creates `mine/new`; `Path("mine/new/..").exists()` is False, so
    # `drivecode train --output mine/new/..` (and `demo` / `drive --output`) wrote among mine's files unchecked.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"out mine/new/\.\. already holds files .* \(notes\.txt\)"):
        check_output_dir("mine/new/..", overwrite=False, what="out")
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="is a file"):
        check_output_dir("mine/new/../../file", overwrite=False)
    assert check_output_dir("mine/new/..", overwrite=True) == Path("mine/new/..")
    assert check_output_dir("other/new/..", overwrite=False) == Path("other/new/..")  # (a new folder)
    assert sorted(os.listdir(tmp_path)) == ["file", "mine"] and os.listdir("mine") == ["notes.txt"]


def test_generate_dataset_checks_the_output_before_simulating(tmp_path, monkeypatch):
    from drivecode_hf.data import highway

    monkeypatch.setattr(
        highway, "make_env", lambda *a, **k: pytest.fail("simulated before checking the output")
    )
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        highway.generate_dataset(tmp_path, n_episodes=1, steps_per_episode=1, progress=False)
    target = tmp_path / "a_file"
    target.write_text("x")
    with pytest.raises(FileExistsError, match="is a file"):
        highway.generate_dataset(target, n_episodes=1, steps_per_episode=1, progress=False)


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_place_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(PermissionError, match="cannot write"):
            check_output_dir(locked / "data", overwrite=False)
    finally:
        locked.chmod(0o700)


def test_unwritable_place_is_refused_even_as_root(tmp_path):
    with pytest.raises(PermissionError, match="cannot write"):
        check_output_dir("/proc/drivecode-data", overwrite=False)


def test_overwrite_refuses_the_home_and_current_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x").write_text("x")
    with pytest.raises(FileExistsError, match="current folder"):
        check_output_dir(tmp_path, overwrite=True)


def test_the_current_folder_is_refused_and_dotted_paths_stage_beside_their_folder(tmp_path, monkeypatch):
    # `--output .` (an empty folder, or an earlier dataset regenerated in place) ran the whole simulation, then
    # failed renaming "." (Device or resource busy), leaving a `..old-*` folder there; `a/b/..` staged inside a/b.
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileExistsError, match=r"data folder \. is the current folder: "):
        start_dataset_write(".")
    assert os.listdir(tmp_path) == []
    data = _write(tmp_path / "data")
    (data / "images").mkdir()
    for cwd, out in ((data, "."), (data / "images", "..")):
        monkeypatch.chdir(cwd)
        with pytest.raises(FileExistsError, match=rf"data folder {re.escape(out)} is the current folder"):
            start_dataset_write(out)
    monkeypatch.chdir(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["data"] and is_driving_dataset(data)
    (tmp_path / "a" / "b").mkdir(parents=True)
    _write(Path("a/b/.."), overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["a", "data"]
    assert is_driving_dataset(tmp_path / "a") and len(load_driving_dataset("a")["train"]) == 2
    (tmp_path / "mine").mkdir()  # `mine/new/..` is `mine` and its files, though `mine/new` does not exist
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"mine already holds files this command did not write \(notes"):
        start_dataset_write("mine/new/..")
    assert os.listdir(tmp_path / "mine") == ["notes.txt"]


def test_a_row_of_another_split_is_refused_not_dropped(tmp_path):
    # Only train.json and test.json are written: a "val" row was left out without a word.
    out = tmp_path / "data"
    staging = start_dataset_write(out)
    with pytest.raises(
        ValueError, match=r"row 'highway-s0-e00001-t0000' has split 'val'; .* \['train', 'test'\] only"
    ):
        finish_dataset_write(staging, out, [SAMPLES[0], {**SAMPLES[1], "split": "val"}], META)
    abandon_dataset_write(staging)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_two_files_for_one_split_are_refused(tmp_path):
    (tmp_path / "train.json").write_text(json.dumps([_sample(0, "train")]))
    (tmp_path / "train.jsonl").write_text(json.dumps(_sample(1, "train")) + "\n")
    with pytest.raises(ValueError, match=r"two files for split 'train', train\.json and train\.jsonl"):
        load_driving_dataset(tmp_path)


def test_a_generated_folder_reads_only_the_splits_meta_json_lists(tmp_path):
    out = _write(tmp_path / "data")
    (out / "results.json").write_text(json.dumps({"accuracy": 0.9}))  # someone's notes beside the splits
    ds = load_driving_dataset(out)
    assert sorted(ds) == ["test", "train"] and len(ds["train"]) == 2
    with pytest.raises(
        FileNotFoundError, match=r"no split 'results' .*results\.json is not one of its split"
    ):
        load_driving_dataset(out, split="results")
    plain = tmp_path / "plain"  # a user's folder without meta.json: every <split>.json is a split
    plain.mkdir()
    (plain / "val.json").write_text((out / "test.json").read_text())
    assert list(load_driving_dataset(plain)) == ["val"]


def test_a_generated_folder_with_a_literal_number_token_is_refused_by_every_reader(tmp_path):
    # `drivecode dagger` and `drivecode demo --extra-data` read a folder's rows as `load_driving_dataset` does.
    bad = json.loads(json.dumps(SAMPLES))
    bad[1]["conversations"][0]["value"] = "Speed history: <number_token> m/s. Predict the speed."
    out = _write(tmp_path / "data", bad)
    message = r"train\.json: line \d+ \(row 1, id='highway-s0-e00001-t0000'\): turn 0 holds a literal <number_token>"
    with pytest.raises(ValueError, match=message):
        load_driving_dataset(out)
    with pytest.raises(ValueError, match=message):
        read_dataset_rows(out, "train")
    assert len(read_dataset_rows(out, "test")) == 1


def test_a_damaged_meta_json_is_an_error_not_a_plain_folder(tmp_path):
    out = _write(tmp_path / "data")
    meta = out / "meta.json"
    meta.write_text(meta.read_text()[:40])  # truncated
    (out / "train.json").write_text(json.dumps([_sample(9, "train")]))  # edited: the digest check must run
    with pytest.raises(ValueError, match=r"data/meta\.json: cannot be read as JSON"):
        load_driving_dataset(out)
    assert not is_driving_dataset(out)  # not provably ours: `drivecode data` refuses to replace it
    with pytest.raises(FileExistsError):
        start_dataset_write(out)


@pytest.mark.parametrize("entry", ["abc", None, ["x"]])
def test_a_meta_json_file_entry_that_is_no_object_is_named(tmp_path, entry):
    # It failed with "AttributeError: 'str' object has no attribute 'get'" (a traceback from the commands).
    from drivecode_hf.data.dataset_io import split_file_digests

    out = _write(tmp_path / "data")
    meta = json.loads((out / "meta.json").read_text())
    meta["files"]["train.json"] = entry
    (out / "meta.json").write_text(json.dumps(meta))
    for read in (load_driving_dataset, split_file_digests, lambda f: read_dataset_rows(f, "test")):
        with pytest.raises(
            ValueError, match=r"meta\.json's entry for train\.json is .*, not its bytes and sha256"
        ):
            read(out)


def test_drivecode_data_killed_by_sigterm_cleans_up_its_staging_folder(tmp_path):
    # SIGTERM (`kill`, a job scheduler) had ended the process without the cleanup Ctrl-C runs: the hidden
    # `.NAME.partial-*` folder stayed beside the output for good.
    import signal
    import subprocess
    import sys
    import time

    pytest.importorskip("highway_env")
    out = tmp_path / "highway"
    command = [sys.executable, "-m", "drivecode_hf.cli", "data", "--output", str(out), "--episodes", "400"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(p.name.startswith(".highway.partial-") for p in tmp_path.iterdir()):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 143 and "drivecode data: terminated (SIGTERM)" in err, err
    assert list(tmp_path.iterdir()) == []  # neither the output nor its staging folder
