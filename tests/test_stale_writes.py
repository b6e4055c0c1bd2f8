"""What a write killed outright (`kill -9`) leaves beside its target is removed by the next write into the same
place once provably no one's (`atomic_file.remove_stale`), and said so; a live writer's, another host's, or one
holding a finished result is left as it is."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from drivecode_hf.atomic_file import write_text_atomic, writer_tag
from drivecode_hf.data.dataset_io import finish_dataset_write, start_dataset_write

pytestmark = pytest.mark.skipif(os.name != "posix", reason="liveness by PID and flock: POSIX")

ATOMIC_FILE = Path(__file__).resolve().parents[1] / "src" / "drivecode_hf" / "atomic_file.py"


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def _tag(pid: int) -> str:
    return f"{pid}@{writer_tag().split('@', 1)[1]}"


def test_a_temporary_file_of_a_killed_write_is_removed_by_the_next_write(tmp_path, capsys):
    # Before, `kill -9` during `write_text_atomic` left `.NAME.<random>.tmp` beside the target for good.
    target = tmp_path / "metrics.json"
    target.write_text("old")
    # A writer killed after writing its temporary file, before the rename (the module loaded alone: stdlib only).
    child = textwrap.dedent(f"""
        import importlib.util, os, time
        spec = importlib.util.spec_from_file_location("atomic_file", {str(ATOMIC_FILE)!r})
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        os.replace = lambda *a: time.sleep(600)
        module.write_text_atomic({str(target)!r}, "half")
    """)
    process = subprocess.Popen([sys.executable, "-c", child])
    deadline = time.monotonic() + 60
    while not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]:
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    (left,) = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert left.name.startswith(f".metrics.json.{process.pid}@")
    write_text_atomic(target, "live")  # the writer still runs: its file stays
    assert left.exists()
    process.send_signal(signal.SIGKILL)
    process.wait()
    write_text_atomic(target, "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"] and target.read_text() == "new"
    err = capsys.readouterr().err
    assert f"note: {left}: left by process {process.pid} of this host, which no longer runs" in err
    assert "removed it" in err


def test_only_provably_stale_temporary_files_are_removed(tmp_path):
    target = tmp_path / "results.json"
    dead = _dead_pid()
    stale = tmp_path / f".results.json.{_tag(dead)}.0123abcd.tmp"
    other_host = tmp_path / f".results.json.{dead}@another-host.0123abcd.tmp"
    locked = tmp_path / f".results.json.{_tag(dead)}.4567abcd.tmp"  # (a writer of another process space)
    untagged = tmp_path / ".results.json.89abcdef.tmp"  # (an older version's: its writer is unknown)
    other_target = tmp_path / f".results.json.bak.{_tag(dead)}.0123abcd.tmp"
    for path in (stale, other_host, locked, untagged, other_target):
        path.write_text("x")
    with open(locked) as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        write_text_atomic(target, "new")
    assert not stale.exists()
    assert all(p.exists() for p in (other_host, locked, untagged, other_target))


def _dataset(out: Path) -> None:
    sample = {"id": "0", "split": "train", "conversations": [{"from": "human", "value": "hi"},
                                                             {"from": "gpt", "value": "Speed: 1.0 m/s"}]}  # fmt: skip
    finish_dataset_write(start_dataset_write(out), out, [sample], {"settings": {}, "counts": {"train": 1}})


def test_a_killed_data_writes_staging_folder_is_removed_unless_it_holds_a_finished_dataset(tmp_path, capsys):
    # Before, a `drivecode data` killed with SIGKILL left `.NAME.partial-*` beside the output for good.
    out = tmp_path / "data"
    dead = _dead_pid()
    half = tmp_path / f".data.partial-{_tag(dead)}.abcd1234"
    (half / "images").mkdir(parents=True)
    finished = tmp_path / f".data.partial-{_tag(dead)}.efgh5678"
    finished.mkdir()
    (finished / "meta.json").write_text("{}")  # (written last: the write was killed just before its rename)
    live = tmp_path / f".data.partial-{writer_tag()}.ijkl9012"  # this process: a write going on
    live.mkdir()
    _dataset(out)
    assert not half.exists() and finished.exists() and live.exists()
    err = capsys.readouterr().err
    assert f"note: {half}: left by process {dead} of this host" in err and "removed it" in err
    assert f"note: {finished}: left by process {dead}" in err and "kept: it holds a finished dataset" in err


def test_a_dataset_moved_aside_by_a_killed_replace_is_kept_while_it_is_the_only_copy(tmp_path, capsys):
    out = tmp_path / "data"
    dead = _dead_pid()
    # Killed between the two renames: the earlier dataset sits in `.data.old-*/data`, and `data` is missing.
    aside = tmp_path / f".data.old-{_tag(dead)}.abcd1234"
    _dataset(aside / "data")
    _dataset(out)
    assert (aside / "data" / "meta.json").is_file()
    assert "kept: it holds the dataset" in capsys.readouterr().err
    _dataset(out)  # now `data` holds a dataset: the one aside was being deleted
    assert not aside.exists()


def test_a_saves_staging_folders_are_judged_as_atomic_file_judges_its_own(tmp_path, capsys):
    # `save_drivecode_folder` (remote code: no `drivecode_hf`) names its staging folder and removes a killed save's
    # with a copy of `remove_stale`'s rule: both must keep and remove the same folders.
    import fcntl

    from drivecode_hf.atomic_file import remove_stale
    from drivecode_hf.models.drivecode.pipeline_drivecode import _remove_killed_saves, _writer_tag

    assert _writer_tag() == writer_tag()
    dead = _dead_pid()
    names = {
        f".ckpt.tmp-{_tag(dead)}.ab_c1234": "removed",  # (mkdtemp's random part may hold "_")
        f".ckpt.tmp-{_tag(dead)}.locked12": "kept",  # a writer of another process space under this host name
        f".ckpt.tmp-{dead}@another-host.abcd1234": "kept",
        f".ckpt.tmp-{writer_tag()}.abcd1234": "kept",  # this process: a save going on
        ".ckpt.tmp-abcd1234": "kept",  # an older version's: its writer is unknown
        f".ckpt2.tmp-{_tag(dead)}.abcd1234": "kept",  # another folder's
        f".ckpt.old-{_tag(dead)}.abcd1234": "kept",  # the replaced checkpoint moved aside: not a staging folder
    }
    left = {}
    for how, clean in [("remote", lambda d: _remove_killed_saves(str(d), "ckpt")),
                       ("atomic_file", lambda d: remove_stale(d, ".ckpt.tmp-"))]:  # fmt: skip
        folder = tmp_path / how
        for name in names:
            (folder / name).mkdir(parents=True)
            (folder / name / "model.safetensors").write_bytes(b"weights")
        fd = os.open(folder / f".ckpt.tmp-{_tag(dead)}.locked12", os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            clean(folder)
        finally:
            os.close(fd)
        left[how] = sorted(p.name for p in folder.iterdir())
    assert left["remote"] == left["atomic_file"] == sorted(n for n, fate in names.items() if fate == "kept")
    err = capsys.readouterr().err
    assert (
        f"note: {tmp_path / 'remote' / f'.ckpt.tmp-{_tag(dead)}.ab_c1234'}: left by process {dead} of this host"
        in err
    )
