"""Writing and reading a driving dataset folder: crash-safe, never over a user's files, a `datasets` DatasetDict.

Owns the on-disk form of `generate_dataset(out_dir)` / `drivecode data --output DIR` and its reader
`load_driving_dataset`. It does not make samples (`highway.py`) and does not parse other layouts (`loaders.py`).

A folder holds `train.json`, `test.json` (LLaVA rows, the sample schema of docs/data.md), `images/` (with
`render=True`), `README.md` (a Hub dataset card whose `configs` map the splits, so `datasets.load_dataset(DIR)`
gives a `DatasetDict`; datasets caches such a folder by its name and those file names, not by its files, so the card
also shows the call that names the files) and `meta.json` (generator settings, counts, and the size and SHA-256 of
every split file).

Why a partial write never loads: everything is written into a hidden sibling folder (`.NAME.partial-PID@HOST.*`,
same parent, so the same filesystem) which is renamed onto `DIR` only once complete; a crash leaves `DIR` as it was.
A write killed outright (`kill -9`) leaves that folder; the next write into `DIR` removes it once its writer is
provably gone (`atomic_file.remove_stale`), but keeps one that holds a finished dataset, and says so.
`load_driving_dataset` also checks `meta.json`'s sizes and digests, so split files from two runs never load
as one dataset, and reads only the split files `meta.json` lists; a `meta.json` that cannot be read is an error.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import tempfile
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..atomic_file import hold_lock, remove_stale, writer_tag
from .loaders import _load_normalised, _refuse_number_tokens, load_llava_json, split_of

__all__ = [
    "DATASET_ENTRIES",
    "GENERATOR",
    "abandon_dataset_write",
    "check_output_dir",
    "check_unedited",
    "finish_dataset_write",
    "is_driving_dataset",
    "load_driving_dataset",
    "read_dataset_rows",
    "split_file_digests",
    "start_dataset_write",
]

GENERATOR = "drivecode_hf.data.highway.generate_dataset"
SPLITS = ("train", "test")
# Everything a dataset folder holds; any other entry is someone else's and is never replaced silently.
DATASET_ENTRIES = frozenset({"train.json", "test.json", "meta.json", "README.md", "images"})


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_meta(folder: Path) -> dict | None:
    """`folder`'s `meta.json` object; `None` without one (or when it is not an object: a user's own file).

    Raises:
        `ValueError`: `meta.json` exists but cannot be read or parsed (a truncated or damaged file must not
            pass for "not generated", which would skip the checks of the split files).
    """
    path = folder / "meta.json"
    if not path.exists():
        return None
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(
            f"{path}: cannot be read as JSON ({err}); if `drivecode data` wrote this folder it is damaged, "
            "regenerate it; if the file is your own, fix or remove it"
        ) from err
    return meta if isinstance(meta, dict) else None


def is_dagger_dataset(folder: str | Path) -> bool:
    """True for a `drivecode dagger` output (a dataset folder whose `meta.json` records a DAgger round)."""
    return is_driving_dataset(folder) and "dagger" in (_read_meta(Path(folder)) or {})


def is_driving_dataset(folder: str | Path) -> bool:
    """True when `folder` holds only what `generate_dataset` writes, with its `meta.json` (readable)."""
    folder = Path(folder)
    try:
        meta = _read_meta(folder)
    except ValueError:  # a damaged meta.json: not provably ours, so never replaced without --overwrite
        return False
    if meta is None or meta.get("generator") != GENERATOR:
        return False
    return all(entry.name in DATASET_ENTRIES for entry in folder.iterdir())


def check_unedited(folder: str | Path) -> bool:
    """True when none of the split files `folder`'s `meta.json` lists differs from it (a missing one loses
    nothing); an earlier dataset folder is then replaced without `--overwrite`.

    Raises:
        `FileExistsError`: a listed file was changed since it was written (edited by hand, say): replacing the
            folder would lose the change, so it needs `--overwrite` (named, with the file).
    """
    folder = Path(folder)
    files = (_read_meta(folder) or {}).get("files")
    for name, expected in (files if isinstance(files, dict) else {}).items():
        path = folder / name
        if not isinstance(expected, dict) or not path.is_file():
            continue
        if path.stat().st_size != expected.get("bytes") or _sha256(path) != expected.get("sha256"):
            raise FileExistsError(
                f"data folder {folder} is an earlier dataset whose {name} was changed since it was written (it "
                "does not match meta.json); replacing it would lose the change: choose another folder, or pass "
                "--overwrite to replace it"
            )
    return True


def check_output_dir(
    path: str | Path, *, overwrite: bool, owned: Any = None, what: str = "output", flag: str = "--overwrite"
) -> Path:
    """Refuse an output folder holding files this command did not write, and prove the place writable.

    Called before any long work. `owned(folder) -> bool` says whether an existing non-empty folder is a
    previous output of the same command (which may be replaced); anything else needs `overwrite`.

    Raises:
        `FileExistsError`: `path` is a file, or a non-empty folder not `owned` (without `overwrite`).
        `PermissionError`: the folder (or its nearest existing parent) cannot be written.
    """
    path = Path(path).expanduser()
    # The folder `path` names once written: `a/new/..` is `a` though `a/new` does not exist yet (its writer
    # creates it), where `path.exists()` is False and `a`'s files had passed unchecked.
    folder = Path(os.path.realpath(path)) if ".." in path.parts else path
    if folder.exists() and not folder.is_dir():
        raise FileExistsError(f"{what} {path} is a file, not a folder")
    if folder.is_dir() and not overwrite:
        entries = sorted(p.name for p in folder.iterdir())
        if entries and not (owned is not None and owned(folder)):
            shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise FileExistsError(
                f"{what} {path} already holds files this command did not write ({shown}); "
                f"choose an empty or new folder, or pass {flag} to replace them"
            )
    if overwrite and folder.is_dir():
        resolved = folder.resolve()
        for guarded in (Path.cwd().resolve(), Path.home().resolve()):
            if resolved == guarded or resolved in guarded.parents:
                raise FileExistsError(
                    f"{what} {path} contains the {'current' if guarded == Path.cwd().resolve() else 'home'} folder; refusing {flag} there"
                )
    probe_dir = folder if folder.is_dir() else next(p for p in (folder, *folder.parents) if p.exists())
    try:
        with tempfile.TemporaryFile(dir=probe_dir):
            pass
    except OSError as err:
        raise PermissionError(f"{what} {path}: cannot write in {probe_dir} ({err.strerror or err})") from None
    return path


def start_dataset_write(
    out_dir: str | Path, *, overwrite: bool = False, owned: Any = is_driving_dataset
) -> Path:
    """Check `out_dir` (see `check_output_dir`) and create the hidden staging folder the writer fills.

    Replacing a previous dataset folder (`owned`, by default any `drivecode data` folder) needs no `overwrite`,
    unless a split file was changed since it was written (`check_unedited`); a folder holding anything else does.
    The path is taken absolute (`a/b/..` is `a`); the current folder, or one holding it, is refused
    (`FileExistsError`): the rename that completes the write would pull it from under the running process.
    """
    # (made absolute first: `a/b/..` is checked as the folder `a` it names, even where `a/b` does not exist)
    out = check_output_dir(
        _absolute(Path(out_dir).expanduser()),
        overwrite=overwrite,
        # (an earlier dataset whose files were edited since is not replaced without `overwrite`: the edits)
        owned=None if owned is None else lambda folder: owned(folder) and check_unedited(folder),
        what="data folder",
    )
    cwd = Path.cwd().resolve()
    if out.resolve() == cwd or out.resolve() in cwd.parents:
        # (renamed away and deleted from under the running process, which would be left in a deleted folder)
        raise FileExistsError(
            f"data folder {out_dir} is the current folder{'' if out.resolve() == cwd else ' or holds it'}: the "
            "dataset is written beside it and renamed onto it when complete; give a new folder (e.g. ./data) or "
            "run from another folder"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_writes(out)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{writer_tag()}.", dir=out.parent))
    lock = hold_lock(staging)  # (held until the write ends: `remove_stale` leaves a locked folder alone)
    if lock is not None:
        _STAGING_LOCKS[str(staging)] = lock
    return staging


def _absolute(path: Path) -> Path:
    """`path` absolute, `.` and `..` taken out (`a/b/..` is `a`): the staging folder goes in the parent of the folder
    the path names, under its name (`Path("a/b/..").parent` is `a/b`, inside it; `Path(".")` has neither)."""
    return Path(os.path.abspath(path))


# The staging folders this process writes -> the descriptor holding each one's lock.
_STAGING_LOCKS: dict[str, int] = {}


def _release(staging: str | Path) -> None:
    lock = _STAGING_LOCKS.pop(str(staging), None)
    if lock is not None:
        os.close(lock)


def _remove_stale_writes(out: Path) -> None:
    """Remove what writes into `out` killed outright left beside it (`remove_stale`): staging folders, and the
    earlier dataset moved aside to be deleted, but neither where it holds a finished dataset that is nowhere else."""

    def finished(staging: Path) -> str | None:  # (meta.json is written last)
        if (staging / "meta.json").is_file():
            return f"it holds a finished dataset, never moved to {out}: move it there yourself, or delete it"
        return None

    def replaced(old: Path) -> str | None:
        if not out.exists():  # killed between the two renames: the only copy of the dataset `out` held
            return (
                f"it holds the dataset {out} held before, in {old / out.name}: move that back, or delete it"
            )
        return None

    remove_stale(out.parent, f".{out.name}.partial-", keep=finished)
    remove_stale(out.parent, f".{out.name}.old-", keep=replaced)


def abandon_dataset_write(staging: str | Path | None) -> None:
    """Remove a staging folder after a failed or interrupted generation."""
    if staging is not None:
        _release(staging)
        shutil.rmtree(staging, ignore_errors=True)


def _dagger_lines(meta: dict) -> list[str]:
    rounds = meta.get("dagger_rounds") or ([meta["dagger"]] if meta.get("dagger") else [])
    if not rounds:
        return []
    if len(rounds) == 1:
        (dagger,) = rounds
        return [
            "## DAgger round",
            "",
            f"{dagger['rows']} of the train samples (origin `dagger`) are states visited by the model `{dagger['checkpoint']}`",
            f"in {dagger['episodes']} closed-loop episodes (env seeds {dagger['seed']}+), labelled by the expert",
            f"(`drivecode dagger`); the other rows are those of `{dagger['source']}`.",
            "",
        ]
    total = sum(r["rows"] for r in rounds)
    return [
        "## DAgger rounds",
        "",
        f"{total} of the train samples (origin `dagger`) are states visited by a model in closed-loop episodes,",
        f"labelled by the expert (`drivecode dagger`), in {len(rounds)} rounds, oldest first; the other rows are",
        f"those of `{rounds[0]['source']}`.",
        "",
        "| round | model | episodes | env seeds | rows |",
        "|---|---|---|---|---|",
        *(
            f"| {i} | `{r['checkpoint']}` | {r['episodes']} | {r['seed']}+ | {r['rows']} |"
            for i, r in enumerate(rounds, 1)
        ),
        "",
    ]


# The Hub's size categories: each bound is 10x the one before it ("n<1K", "1K<n<10K", ..., "100B<n<1T", "n>1T").
_SIZE_BOUNDS = ("1K", "10K", "100K", "1M", "10M", "100M", "1B", "10B", "100B", "1T")


def _size_category(n: int) -> str:
    """The Hub's `size_categories` value for `n` rows."""
    k = next((k for k in range(len(_SIZE_BOUNDS)) if n < 1_000 * 10**k), None)
    if k is None:
        return f"n>{_SIZE_BOUNDS[-1]}"
    return f"n<{_SIZE_BOUNDS[0]}" if k == 0 else f"{_SIZE_BOUNDS[k - 1]}<n<{_SIZE_BOUNDS[k]}"


def _dataset_card(meta: dict) -> str:
    from huggingface_hub import DatasetCard, DatasetCardData

    counts = meta.get("counts", {})
    splits = [s for s in SPLITS if counts.get(s, 0) > 0]
    n_total = sum(counts.get(s, 0) for s in SPLITS)
    size = _size_category(n_total)
    settings = meta.get("settings", {})
    data = DatasetCardData(
        license="apache-2.0",
        language="en",
        task_categories=["text-generation"],
        tags=["driving", "highway-env", "drivecode", "synthetic", "numbers"],
        pretty_name="DriveCode highway-env rule-based driving",
        size_categories=size,
        configs=[
            {"config_name": "default", "data_files": [{"split": s, "path": f"{s}.json"} for s in splits]}
        ],
    )
    lines = [
        "# DriveCode highway-env rule-based driving",
        "",
        "LLaVA-style conversations written by `drivecode_hf.data.generate_dataset` (`drivecode data`): a rule-based",
        "(IDM/MOBIL) ego drives in the highway-env simulator; each 0.5 s policy step gives one sample whose prompt",
        "states the ego's situation and whose answer holds the next speed, steering, acceleration, 6 waypoints",
        "and the action with its justification. Whole episodes go to `train` or `test`. Simulated data: simple",
        "vehicle dynamics, no real sensors.",
        "",
        f"Samples: {counts.get('train', 0)} train, {counts.get('test', 0)} test.",
        "",
        *_dagger_lines(meta),
        "## Generator settings",
        "",
        "| setting | value |",
        "|---|---|",
        *(f"| {k} | `{json.dumps(v)}` |" for k, v in settings.items() if k != "scenario_configs"),
        "",
        "Per-scenario highway-env configurations and the full settings are in `meta.json`.",
        "",
        "## Load",
        "",
        "```python",
        "from drivecode_hf.data import load_driving_dataset",
        "",
        'ds = load_driving_dataset("PATH")  # DatasetDict; checks meta.json; frames as an Image feature',
        "# or, without drivecode_hf (frames stay paths relative to the folder):",
        "import datasets",
        'ds = datasets.load_dataset("PATH")',
        "# a local folder: datasets caches it by its name and the card's file names, not by its files, so after",
        "# the folder is rewritten (or for another folder of that name) name the files, cached by their dates:",
        "ds = datasets.load_dataset("
        + '"json", data_files={'
        + ", ".join(f'"{s}": "PATH/{s}.json"' for s in splits)
        + "})",
        "```",
        "",
        f"Schema and units: docs/data.md of drivecode_hf. Frames: {meta.get('frames', '')}",
        "",
    ]
    return str(DatasetCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(lines)))


def finish_dataset_write(
    staging: str | Path, out_dir: str | Path, samples: Sequence[dict], meta: dict
) -> None:
    """Write the split files, the dataset card and `meta.json` into `staging`, then rename it onto `out_dir`.

    `meta` is completed with `files` (bytes and SHA-256 of each split file) and written last. An existing
    `out_dir` (already checked by `start_dataset_write`) is moved aside, replaced, then deleted. Every sample's
    `split` must be `train` or `test` (`ValueError` otherwise: nothing is dropped).
    """
    staging, out = Path(staging), _absolute(Path(out_dir).expanduser())
    other = next((s for s in samples if s.get("split") not in SPLITS), None)
    if other is not None:  # (only the splits' files are written: such a row was dropped without a word)
        raise ValueError(
            f"finish_dataset_write: row {other.get('id')!r} has split {other.get('split')!r}; a dataset folder "
            f"holds the splits {list(SPLITS)} only"
        )
    files = {}
    for split in SPLITS:
        path = staging / f"{split}.json"
        with open(path, "w", encoding="utf-8") as fh:
            json.dump([s for s in samples if s["split"] == split], fh, indent=1, ensure_ascii=False)
        files[path.name] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
    meta = {**meta, "generator": meta.get("generator", GENERATOR), "files": files}
    (staging / "README.md").write_text(_dataset_card(meta), encoding="utf-8")
    with open(staging / "meta.json", "w", encoding="utf-8") as fh:
        json.dump(meta, fh, indent=1)
    os.chmod(staging, 0o777 & ~_umask())  # mkdtemp makes it 0700; a dataset folder is an ordinary folder
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{writer_tag()}.", dir=out.parent))
        # (Ctrl-C / SIGTERM between the renames raised there: `out` was left missing and the caller removed the
        # finished staging folder; held off, either signal now ends the run once the swap is done and the
        # earlier dataset deleted, `out` whole)
        with _signals_held():
            os.replace(out, old / out.name)
            try:
                os.replace(staging, out)
            except BaseException:
                os.replace(old / out.name, out)
                raise
            shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, out)
    _release(staging)


@contextlib.contextmanager
def _signals_held():
    """SIGINT and SIGTERM held off: one arriving inside is raised again on leaving (its handler runs then). Only
    in the main thread, where Python runs signal handlers (blocking them with `pthread_sigmask` there would not
    do: the process's other threads take the signal, and the main thread still runs the handler at once)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived: list[int] = []
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(signum)
        if handler is not None:  # (None: installed outside Python, which could not put it back)
            previous[signum] = signal.signal(signum, lambda signum, frame: arrived.append(signum))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(arrived):
            signal.raise_signal(signum)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_complete(folder: Path, meta: dict) -> None:
    for name, expected in (meta.get("files") or {}).items():
        if not isinstance(expected, dict):  # (a hand-edited meta.json: `.get` failed with an AttributeError)
            raise ValueError(
                f"{folder}: meta.json's entry for {name} is {expected!r:.60}, not its bytes and sha256; if "
                "`drivecode data` wrote this folder it is damaged, regenerate it"
            )
        path = folder / name
        if not path.is_file():
            raise ValueError(f"{folder}: incomplete dataset, {name} is missing (meta.json lists it)")
        size = path.stat().st_size
        if size != expected.get("bytes") or _sha256(path) != expected.get("sha256"):
            raise ValueError(
                f"{folder}: {name} does not match meta.json ({size} bytes, digest differs): the folder mixes "
                "files of different runs or was modified; regenerate it with `drivecode data`"
            )


# The first bytes of the image files a frame may be (WebP: "RIFF", 4 bytes, "WEBP", checked apart).
_IMAGE_SIGNATURES = (
    b"\x89PNG\r\n\x1a\n",
    b"\xff\xd8\xff",
    b"GIF87a",
    b"GIF89a",
    b"BM",
    b"II*\x00",
    b"MM\x00*",
)


# The bytes a complete file of each format ends with (PNG's IEND chunk, JPEG's EOI, GIF's trailer), looked for
# in its last `_TAIL` bytes; a file without them there (padding or data appended after them, or a cut) is
# decoded once, and refused only when that fails. BMP and TIFF have no such end.
_IMAGE_ENDS = {b"\x89PNG": b"IEND\xaeB`\x82", b"\xff\xd8\xff": b"\xff\xd9", b"GIF8": b"\x3b"}
# (short: GIF's one-byte trailer, or a JPEG thumbnail's own end marker, sits somewhere in any long stretch)
_TAIL = 64


def _frame_problem(path: str) -> str | None:
    """What is wrong with an image file, judged by its first and last bytes (no decoding): `None` when nothing
    is; else "empty", "not a ... image", or cut short (a partial copy: its format's end is missing)."""
    with open(path, "rb") as handle:
        head = handle.read(12)
        size = handle.seek(0, os.SEEK_END)
        handle.seek(max(0, size - _TAIL))
        tail = handle.read()
    if not head:
        return "empty"
    webp = head[:4] == b"RIFF" and head[8:12] == b"WEBP"
    if not head.startswith(_IMAGE_SIGNATURES) and not webp:
        return "not a PNG, JPEG, GIF, BMP, TIFF or WebP image"
    if webp:
        declared = int.from_bytes(head[4:8], "little") + 8
        return f"cut short: {size} bytes, its header says {declared}" if size < declared else None
    end = next((e for h, e in _IMAGE_ENDS.items() if head.startswith(h)), None)
    if end is not None and end not in tail and not _decodes(path):
        return f"cut short: {size} bytes, its format's end marker {end!r} missing, and it does not decode"
    return None


def _decodes(path: str) -> bool:
    """Whether PIL decodes the image file whole (only for a file that looks cut short)."""
    try:
        from PIL import Image

        with Image.open(path) as image:
            image.load()
    except Exception:  # (PIL raises OSError, SyntaxError, ValueError... for a damaged file)
        return False
    return True


def _to_dataset(rows: list[dict], places: Sequence[str], folder: Path | None):
    """`rows` as a `datasets.Dataset`, frames (relative to `folder`) as an `Image` feature; `places` name the
    rows (`<file>: line <n> (id=...)`) in the errors."""
    import datasets

    keys: dict[str, None] = {}
    for r in rows:
        keys.update(dict.fromkeys(r))
    ds = datasets.Dataset.from_list([{k: r.get(k) for k in keys} for r in rows])
    paths = [p for r in rows for p in r.get("images") or []]
    if folder is None or not paths:
        return ds

    # Frames are stored relative to the data folder; the Image feature needs paths that resolve anywhere.
    # Rows whose frames are not on disk (a label file without its images) keep their path strings.
    def resolve(p: str) -> str:
        return p if os.path.isabs(p) else str(folder / p)

    present = sum(os.path.isfile(resolve(p)) for p in paths)
    if present < len(paths):
        if present:  # some frames there and some not: a folder copied in part, most likely
            missing = next(p for p in paths if not os.path.isfile(resolve(p)))
            warnings.warn(
                f"{folder}: {len(paths) - present} of {len(paths)} frames are not on disk (the first: {missing}); "
                "every row keeps its frame paths as strings, and no frame is loaded",
                stacklevel=3,
            )
        return ds
    for i, row in enumerate(rows):  # an empty, cut or non-image file would fail only when its row is read
        for p in row.get("images") or []:
            problem = _frame_problem(resolve(p))
            if problem:
                raise ValueError(f"{places[i]}: frame {p} is {problem}")
    ds = ds.map(lambda row: {"images": [resolve(p) for p in row["images"]]})
    return ds.cast_column("images", datasets.Sequence(datasets.Image()))


def _check_generated_folder(path: Path) -> list[str] | None:
    """A folder whose `meta.json` says `drivecode data` wrote it must hold the files it lists, unchanged.

    Returns the split file names `meta.json` lists, or `None` for a folder `drivecode data` did not write.
    """
    meta = _read_meta(path)
    if meta is None or meta.get("generator") != GENERATOR:
        return None
    if not isinstance(meta.get("files"), dict):
        raise ValueError(
            f"{path}: meta.json lists no split files (written by an older drivecode_hf, or incomplete); "
            "regenerate the folder with `drivecode data`"
        )
    _check_complete(path, meta)
    return sorted(meta["files"])


def _split_files(path: Path, listed: list[str] | None) -> dict[str, Path]:
    """`{split: file}` of a folder: the files `meta.json` lists (generated), else every `<split>.json(l)`."""
    if listed is not None:
        return {Path(name).stem: path / name for name in listed}
    found: dict[str, Path] = {}
    for p in sorted(path.iterdir()):
        if p.suffix not in (".json", ".jsonl") or p.stem == "meta":
            continue
        split = split_of(p)  # (a DriveGPT4 BDD-X label file's split is in its name)
        if split in found:
            raise ValueError(
                f"{path}: two files for split {split!r}, {found[split].name} and {p.name}; keep one of them"
            )
        found[split] = p
    return found


def split_file_digests(folder: str | Path) -> tuple[dict[str, str], bool]:
    """The SHA-256 of each file `load_driving_dataset(folder)` reads rows from, by file name, and whether
    `drivecode data` wrote the folder: then the files its `meta.json` lists, checked against it (the digests are
    its own), else every `<split>.json(l)`. Nothing else in the folder is the data (a user's `notes.json` beside a
    generated folder's splits, its `README.md`); frames are not hashed (the rows name them).

    Raises:
        `ValueError`: a generated folder whose files do not match its `meta.json` (named), or a damaged `meta.json`.
    """
    folder = Path(folder).expanduser()
    listed = _check_generated_folder(folder)
    if listed is not None:
        files = _read_meta(folder)["files"]
        return {name: files[name]["sha256"] for name in listed}, True
    return {p.name: _sha256(p) for p in _split_files(folder, None).values()}, False


def read_dataset_rows(folder: str | Path, split: str) -> list[dict]:
    """The rows of `folder`'s `<split>.json` as stored, checked as `load_driving_dataset` checks the folder
    (its `meta.json`, when `drivecode data` wrote it, must match the files; every row is validated)."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise FileNotFoundError(f"no such data folder: {folder}")
    listed = _check_generated_folder(folder)
    path = folder / f"{split}.json"
    if not path.is_file() or (listed is not None and path.name not in listed):
        raise FileNotFoundError(
            f"{folder}: no {split}.json" + (f" (meta.json lists {listed})" if listed else "")
        )
    rows = load_llava_json(path)
    _refuse_number_tokens(rows, path)
    return rows


def load_driving_dataset(path: str | Path, split: str | None = None):
    """Load driving conversations as `datasets` objects (validated; errors name the file and row).

    Args:
        path (`str` or `Path`): a folder written by `generate_dataset` / `drivecode data` (its `meta.json` must
            be readable and match the split files: a partial or mixed folder raises; only the split files it
            lists are read), any folder of `<split>.json` / `<split>.jsonl` LLaVA files (one file per split),
            or one such file.
        split (`str`, *optional*): the split to load. With a folder, `None` loads every split.

    Returns:
        A `datasets.DatasetDict` (folder, `split=None`) or a `datasets.Dataset` (a split, or a file: with a file
        and `split`, the rows whose `split` field equals it). Columns: `id`, `conversations`, `images` (a
        sequence of `Image` when any row has frames, else of path strings), `split`, and `targets`,
        `scenario`, `episode`, `step` when the rows have them.
    """
    import datasets

    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"no such data file or folder: {path}")
    if path.is_file():
        rows, places = _load_normalised(path, None)
        if split is not None:
            present = sorted({str(r["split"]) for r in rows if r.get("split") is not None})
            n_rows = len(rows)
            places = [w for r, w in zip(rows, places) if r.get("split") == split]
            rows = [r for r in rows if r.get("split") == split]
            if n_rows and not rows:  # (an empty file is empty in every split)
                raise ValueError(
                    f"{path}: no row has split {split!r} "
                    + (
                        f"(the rows' 'split' fields: {present}); give one of them, or no split to load every row"
                        if present
                        else "(the rows have no 'split' field); load the file without split=, or its folder, "
                        "where a file's name is its split"
                    )
                )
        return _to_dataset(rows, places, path.parent)
    listed = _check_generated_folder(path)
    found = _split_files(path, listed)
    if split is not None:
        if split not in found:
            stray = [f"{split}{x}" for x in (".json", ".jsonl") if (path / f"{split}{x}").exists()]
            raise FileNotFoundError(
                f"{path}: no {split}.json or {split}.jsonl (splits here: {sorted(found)})"
                if listed is None
                else f"{path}: no split {split!r} in this `drivecode data` folder (meta.json lists {listed}"
                + (f"; {stray[0]} is not one of its split files)" if stray else ")")
            )
        found = {split: found[split]}
    if not found:
        raise FileNotFoundError(f"{path}: no .json/.jsonl data files")
    loaded = {name: _to_dataset(*_load_normalised(f, name), folder=path) for name, f in found.items()}
    if split is None:
        _warn_shared_ids(path, loaded)
    return loaded[split] if split is not None else datasets.DatasetDict(loaded)


def _warn_shared_ids(path: Path, splits: dict) -> None:
    """Warn when two splits of a folder hold the same row (the same id and the same turns: train copied into
    test, say): an evaluation there would score rows the model trained on. Ids alone may repeat across files
    (per-file counters), so the turns are compared too."""
    ids = {name: ds["id"] for name, ds in splits.items() if "id" in ds.column_names}
    seen: dict[
        str, set[tuple[str, str]]
    ] = {}  # split -> its (id, turns as JSON), of the ids another split has
    for name, ds in splits.items():
        if name not in ids:
            continue
        # Only the rows whose id another split holds have their turns compared (JSON of every row would cost
        # every load of a large folder).
        elsewhere = {i for other, its in ids.items() if other != name for i in its}
        mine = [k for k, i in enumerate(ids[name]) if i is not None and i in elsewhere]
        turns = ds.select(mine)["conversations"] if mine else []
        rows = {(ids[name][k], json.dumps(t, sort_keys=True)) for k, t in zip(mine, turns)}
        shared = {
            other: sorted(i for i, _ in rows & earlier) for other, earlier in seen.items() if rows & earlier
        }
        seen[name] = rows
        for other, common in shared.items():
            warnings.warn(
                f"{path}: {len(common)} row(s) of {other!r} are in {name!r} too, same id and turns (the first: "
                f"{common[0]!r}); an evaluation on one would score rows trained on in the other",
                stacklevel=3,
            )
