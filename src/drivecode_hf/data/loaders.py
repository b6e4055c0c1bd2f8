"""Loaders: LLaVA conversation JSON, DriveGPT4 BDD-X label files and OmniDrive `path_data` files.

Every loader returns rows in the sample schema of docs/data.md (`id`, `conversations`, `targets`, optional
`images`, `scenario`, `episode`, `step`, `split`) and validates each row once, here at the boundary: a malformed
row raises `ValueError` naming the file and the line the row starts on (and, in a JSON list, its index). This module
does not generate data (`drivecode_hf.data.highway`) and does not tokenise (`DriveCodeProcessor`).

Assumed public layouts (docs/data.md gives the details and why):

* **LLaVA**: a JSON list (or JSON Lines) of `{"id", "image"?, "conversations": [{"from": "human"|"gpt",
  "value": str}, ...]}`; turns alternate, the first is `human`.
* **DriveGPT4 BDD-X** (`BDD_X_{training,testing}[_text|_varient]_label.json`): LLaVA-like entries with
  `"image": "<clip>.png"` and `"idx_list": [frame indices]` (frames are `<clip>_<idx>.png`), optional
  `time_length`, a multi-turn `conversations` whose first human turn carries `<video>`.
* **OmniDrive path_data** (`omnidrive_json/path_data/{number,text}/{train,val,test}.json`): LLaVA-like
  entries whose answer holds the planned trajectory, OmniDrive style `[PT, (x1, y1), ..., (x6, y6)]`.

Frames: numbers keep the published files' frame and sign, in the text and in `targets` (units are converted,
axes and signs never): OmniDrive's waypoints are in the nuScenes ego frame (x forward, **y left**, the mirror of the
generated data's y-right), and BDD-X's steering sign is DriveGPT4's, assumed and not checked (docs/data.md,
"Frames, units, timing", says why and what depends on it).

In the `number` variants a turn may hold `<number_token>` placeholders; the values are then read, in order,
from the row's number list (`numbers`, `number_list`, `num_list`, `nums` or `values`) and written back.
"""

from __future__ import annotations

import json
import math
import re
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from ..answer_text import NUM, PAIR_RE, PT_RE, number_after
from ..models.drivecode.number_text_drivecode import NUMBER_TOKEN, runs_on

__all__ = [
    "NUMBER_LIST_KEYS",
    "NUMBER_TOKEN",
    "load_drivegpt4_bddx",
    "load_llava_json",
    "load_omnidrive_path_data",
    "public_format",
    "read_json_rows",
    "split_of",
    "validate_rows",
]

NUMBER_LIST_KEYS = ("numbers", "number_list", "num_list", "nums", "values")
_ROLES = ("human", "gpt")
_TARGET_KEYS = ("speed", "steer", "accel", "waypoints", "action", "justification")
_PT_START_RE = re.compile(r"\[\s*PT\s*,")
_PAIR_SEPARATORS_RE = re.compile(r"^[\s,]+|[\s,]+$")
# "Speed: 5.31, Turning angle: -2.5": a speed stated as a labelled value, not a speed named in free text.
_SPEED_LABEL_RE = re.compile(rf"\bspeed\s*:\s*({NUM})", re.IGNORECASE)


def read_json_rows(path: str | Path) -> list[Any]:
    """Read a JSON list (`.json`) or JSON Lines (`.jsonl`) file; errors name the file and line (and row)."""
    return _read_rows(Path(path))[0]


def _unreadable_number(text: str, err: ValueError, start: int = 0) -> tuple[int | None, str]:
    """The line and a short form of the integer `json` could not read (Python's int/str digit limit), the first
    from `text[start]` on."""
    limit = getattr(sys, "get_int_max_str_digits", lambda: 0)()
    match = re.compile(rf"\d{{{limit + 1},}}").search(text, start) if limit else None
    if match is None:
        return None, str(err)
    digits = match.group()
    line = text.count("\n", 0, match.start()) + 1
    return line, (
        f"the number {digits[:12]}... has {len(digits)} digits, more than Python reads as an integer ({limit}; "
        "sys.set_int_max_str_digits() raises the limit)"
    )


class _RepeatedKey(ValueError):
    pass


def _no_repeated_keys() -> Callable[[list[tuple[str, Any]]], dict]:
    """A `json` object hook that refuses an object naming a key twice (a hand edit that pasted a value in front
    of the old one; `json` alone keeps the last value silently). Objects are decoded innermost first, in order,
    so the rows (objects with `conversations`) finished before the failing object give its row index."""
    rows_done = 0

    def hook(pairs: list[tuple[str, Any]]) -> dict:
        nonlocal rows_done
        out = dict(pairs)
        if len(out) != len(pairs):
            seen: set[str] = set()
            key = next(k for k, _ in pairs if k in seen or seen.add(k))
            raise _RepeatedKey(f"row {rows_done}: an object gives the key {key!r} twice")
        rows_done += "conversations" in out
        return out

    return hook


def _read_rows(path: Path) -> tuple[list[Any], list[int] | None]:
    """The rows of a JSON list / JSON Lines file and the line of each row (for a JSON list of rows, `_RowLines`:
    the line each starts on; `None` for a file `json.loads` read whole)."""
    if not path.is_file():
        raise FileNotFoundError(f"no such data file: {path}")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise ValueError(
            f"{path}: line {line} (byte {err.start}) is not UTF-8 ({raw[err.start : err.start + 1]!r}; a Latin-1 or "
            f"other legacy encoding?); re-encode the file as UTF-8, e.g. iconv -f latin1 -t utf-8"
        ) from None
    # A byte-order mark, as Windows editors and PowerShell write UTF-8, is no text of the first row (`json` refuses
    # it: "Unexpected UTF-8 BOM").
    text = text.removeprefix("\ufeff")
    if (
        path.suffix.lower() == ".jsonl"
    ):  # (`train.JSONL` was read as one JSON document: "Extra data" at line 2)
        rows, lines = [], []
        # Only "\n" ends a record: str.splitlines() also splits at U+2028, U+0085, ... that JSON strings may hold.
        for lineno, line in enumerate(text.split("\n"), start=1):
            line = line.removesuffix("\r")
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line, object_pairs_hook=_no_repeated_keys()))
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}: line {lineno} is not valid JSON: {err.msg}") from err
            except _RepeatedKey as err:
                raise ValueError(f"{path}: line {lineno}: {str(err).split(': ', 1)[1]}") from None
            except ValueError as err:
                raise ValueError(f"{path}: line {lineno}: {_unreadable_number(line, err)[1]}") from err
            lines.append(lineno)
        return rows, lines
    try:
        return _json_list_rows(text, path)
    except _NotARowList:
        pass  # (not a list of rows, or not valid JSON: `json.loads` reads it again for its own error message)
    try:
        data = json.loads(text, object_pairs_hook=_no_repeated_keys())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path}: not valid JSON (line {err.lineno}, column {err.colno}): {err.msg}"
        ) from err
    except _RepeatedKey as err:
        raise ValueError(f"{path}: {err}") from None
    except ValueError as err:
        line, what = _unreadable_number(text, err)
        raise ValueError(f"{path}: " + (f"line {line}: " if line else "") + what) from err
    if isinstance(data, dict) and isinstance(data.get("data"), list):
        data = data["data"]
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON list of rows, got {type(data).__name__}")
    return data, None


class _NotARowList(Exception):
    pass


class _RowError(ValueError):
    pass


class _RowLines(list):
    """The line each row of a JSON list (`.json`) starts on: a place there names the line and the row's index."""


_JSON_SPACE = re.compile(r"[ \t\n\r]*")


def _json_list_rows(text: str, path: Path) -> tuple[list[Any], _RowLines]:
    """The rows of a `.json` file holding a list of rows (or `{"data": [rows], ...}`) and the line each row starts
    on (a row's index alone was a count to make in an editor): each row decoded on its own from its offset, in one
    pass. Raises `_NotARowList` for any other document, and for invalid JSON but a row's repeated key or
    unreadable integer (named here), which `_read_rows` then reads with `json.loads` for its error message."""
    decoder = json.JSONDecoder(object_pairs_hook=_no_repeated_keys())
    starts: list[int] = []
    at = _JSON_SPACE.match(text).end()
    try:
        if text.startswith("[", at):
            rows, at = _json_row_list(text, at, decoder, starts, path)
        elif text.startswith("{", at):  # `{"data": [rows], ...}`: the other members are decoded whole
            pairs: list[tuple[Any, Any]] = []
            at += 1
            while True:
                at = _JSON_SPACE.match(text, at).end()
                key, at = decoder.raw_decode(text, at)
                at = _JSON_SPACE.match(text, at).end()
                if not isinstance(key, str) or not text.startswith(":", at):
                    raise _NotARowList
                at = _JSON_SPACE.match(text, at + 1).end()
                if key == "data" and text.startswith("[", at) and not starts:
                    value, at = _json_row_list(text, at, decoder, starts, path)
                else:
                    value, at = decoder.raw_decode(text, at)
                pairs.append((key, value))
                at = _JSON_SPACE.match(text, at).end()
                if not text.startswith(",", at):
                    break
                at += 1
            if not text.startswith("}", at):
                raise _NotARowList
            at += 1
            data = dict(pairs)
            if len(data) != len(pairs):  # (`json.loads`' hook had named it "row <the rows' count>")
                seen: set[str] = set()
                key = next(k for k, _ in pairs if k in seen or seen.add(k))
                raise _RowError(f"{path}: the top-level object gives the key {key!r} twice")
            if not isinstance(data.get("data"), list):
                raise _NotARowList
            rows = data["data"]
        else:
            raise _NotARowList
    except _RowError as err:
        raise ValueError(str(err)) from None
    except (_RepeatedKey, ValueError):  # (outside a row, or invalid JSON: as `json.loads` names it)
        raise _NotARowList from None
    if _JSON_SPACE.match(text, at).end() != len(text):
        raise _NotARowList  # ("Extra data")
    lines, line, last = _RowLines(), 1, 0
    for start in starts:
        line += text.count("\n", last, start)
        lines.append(line)
        last = start
    return rows, lines


def _json_row_list(
    text: str, at: int, decoder: json.JSONDecoder, starts: list[int], path: Path
) -> tuple[list[Any], int]:
    """The list starting at `text[at]` (`[`) and the offset after it, each item's offset appended to `starts`; a
    repeated key or an unreadable integer in an item is a `_RowError` naming the item's line and index."""
    rows: list[Any] = []
    at = _JSON_SPACE.match(text, at + 1).end()
    if text.startswith("]", at):
        return rows, at + 1
    while True:
        starts.append(at)
        try:
            row, at = decoder.raw_decode(text, at)
        except json.JSONDecodeError:
            raise
        except _RepeatedKey as err:
            line = text.count("\n", 0, starts[-1]) + 1
            raise _RowError(f"{path}: line {line} (row {len(rows)}): {str(err).split(': ', 1)[1]}") from None
        except ValueError as err:  # (an integer of more digits than Python reads)
            line, what = _unreadable_number(text, err, starts[-1])
            raise _RowError(
                f"{path}: " + (f"line {line} " if line else "") + f"(row {len(rows)}): {what}"
            ) from None
        rows.append(row)
        at = _JSON_SPACE.match(text, at).end()
        if text.startswith("]", at):
            return rows, at + 1
        if not text.startswith(",", at):
            raise _NotARowList
        at = _JSON_SPACE.match(text, at + 1).end()


def _finite_number(value: Any) -> bool:
    """A JSON number (not a bool) that is a finite float (a 400-digit integer is not)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _number_text(value: int | float) -> str:
    """A number as text with every digit kept (`repr` round-trips a float; `:g` kept 6 significant digits)."""
    return str(value) if isinstance(value, int) else repr(float(value))


def _where(source: str | Path, index: int, row: Any, lines: Sequence[int] | None = None) -> str:
    """`<file>: <_place(...)>`: the row's place within its file, with the row's id when it has one."""
    return f"{source}: {_place(index, row, lines)}"


def _place(index: int, row: Any, lines: Sequence[int] | None = None) -> str:
    """`row <index>`, `line <n>` (JSON Lines) or `line <n> (row <index>)` (a JSON list, `_RowLines`: the line the
    row starts on), with the row's id when it has one: a row's place within its file."""
    rid = row.get("id") if isinstance(row, dict) else None
    ident = f"id={rid!r}" if rid is not None else ""
    if isinstance(lines, _RowLines):
        return f"line {lines[index]} (row {index}" + (f", {ident})" if ident else ")")
    place = f"line {lines[index]}" if lines is not None else f"row {index}"
    return place + (f" ({ident})" if ident else "")


def validate_rows(
    rows: Sequence[Any], source: str | Path = "<rows>", *, lines: Sequence[int] | None = None
) -> None:
    """Check LLaVA conversation rows; raise `ValueError` naming `source` and the row index on the first bad row.

    A row must be a dict with a non-empty `conversations` list of `{"from": "human"|"gpt", "value": str}`
    turns, alternating and starting with `human`; `id`, when present, a string or an int; `image`, when
    present, a path string or a list of them; `images`, when present, a list of strings; `targets`, when
    present, a dict whose numbers are finite and whose `action` / `justification` are strings (or null).
    `lines` (the line number of each row, for JSON Lines) makes the errors name the line instead of the index
    (`_read_rows`' lines of a JSON list name both).
    """
    for i, row in enumerate(rows):
        where = _where(source, i, row, lines)
        if not isinstance(row, dict):
            raise ValueError(f"{where}: a row must be a JSON object, got {type(row).__name__}")
        if "id" in row and (not isinstance(row["id"], (str, int)) or isinstance(row["id"], bool)):
            raise ValueError(f"{where}: 'id' must be a string, got {type(row['id']).__name__}")
        conv = row.get("conversations")
        if conv is None:
            raise ValueError(f"{where}: missing 'conversations'")
        if not isinstance(conv, list) or not conv:
            raise ValueError(f"{where}: 'conversations' must be a non-empty list, got {conv!r:.80}")
        for t, turn in enumerate(conv):
            if not isinstance(turn, dict):
                raise ValueError(
                    f"{where}: turn {t} must be an object with 'from' and 'value', got {turn!r:.80}"
                )
            role = turn.get("from")
            if role not in _ROLES:
                raise ValueError(f"{where}: turn {t} has role {role!r}; expected one of {list(_ROLES)}")
            expected = _ROLES[t % 2]
            if role != expected:
                raise ValueError(
                    f"{where}: turn {t} is from {role!r} but turns must alternate human/gpt "
                    f"starting with human (expected {expected!r})"
                )
            if not isinstance(turn.get("value"), str):
                raise ValueError(
                    f"{where}: turn {t} 'value' must be a string, got {type(turn.get('value')).__name__}"
                )
        _check_no_lone_surrogates(row, where)
        image = row.get("image")
        if image is not None and not isinstance(image, str) and not _path_list(image):
            raise ValueError(f"{where}: 'image' must be a path string or a list of them, got {image!r:.80}")
        images = row.get("images")
        if images is not None and not _path_list(images):
            raise ValueError(f"{where}: 'images' must be a list of path strings, got {images!r:.80}")
        targets = row.get("targets")
        if targets is not None:
            if not isinstance(targets, dict):
                raise ValueError(f"{where}: 'targets' must be an object, got {type(targets).__name__}")
            for key in ("speed", "steer", "accel"):
                value = targets.get(key)
                if value is not None and not _finite_number(value):
                    raise ValueError(
                        f"{where}: targets[{key!r}] must be a finite number or null, got {value!r:.60}"
                    )
            wps = targets.get("waypoints")
            if wps is not None and (
                not isinstance(wps, list)
                or not all(isinstance(p, list | tuple) and len(p) == 2 for p in wps)
                or not all(_finite_number(c) for p in wps for c in p)
            ):
                raise ValueError(
                    f"{where}: targets['waypoints'] must be a list of finite [x, y] pairs, got {wps!r:.80}"
                )
            for key in ("action", "justification"):
                value = targets.get(key)
                if value is not None and not isinstance(value, str):
                    raise ValueError(f"{where}: targets[{key!r}] must be a string or null, got {value!r:.60}")


def _check_no_lone_surrogates(row: dict, where: str) -> None:
    """JSON's "\\ud800" escapes decode to lone UTF-16 surrogates, which no UTF-8 file or Arrow column holds
    (pyarrow would fail with a `UnicodeEncodeError` naming no row): the first such string is named by its field."""
    try:  # one pass over the whole row; the walk below runs only for a row that fails it
        json.dumps(row, ensure_ascii=False).encode("utf-8")
        return
    except (UnicodeEncodeError, TypeError, ValueError):
        pass

    def walk(value: Any, name: str) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(key, f"{name} key")
                walk(item, f"{name}[{key!r}]")
        elif isinstance(value, list | tuple):
            for k, item in enumerate(value):
                walk(item, f"{name}[{k}]")
        elif isinstance(value, str):
            try:
                value.encode("utf-8")
            except UnicodeEncodeError as err:
                raise ValueError(
                    f"{where}: {name} holds {value[err.start]!r} at character {err.start}, a lone UTF-16 "
                    "surrogate (an invalid escape in the file), not text"
                ) from None

    for key, value in row.items():
        walk(key, "a key")
        walk(value, repr(key))


def _refuse_number_tokens(
    rows: Sequence[dict], source: str | Path, lines: Sequence[int] | None = None
) -> None:
    """A literal `<number_token>` in a LLaVA row (validated) is refused, naming the turn: the processor makes each
    number a placeholder itself and would find no value for it (only the public number variants, where
    `_fill_number_tokens` writes the row's number list back, give one)."""
    for i, row in enumerate(rows):
        for t, turn in enumerate(row["conversations"]):
            at = turn["value"].find(NUMBER_TOKEN)
            if at < 0:
                continue
            key = next((k for k in NUMBER_LIST_KEYS if k in row), None)
            lists = repr(key) if key else "/".join(NUMBER_LIST_KEYS)
            raise ValueError(
                f"{_where(source, i, row, lines)}: turn {t} holds a literal {NUMBER_TOKEN} "
                f"({turn['value'][max(0, at - 30) : at + len(NUMBER_TOKEN) + 10]!r}), to which a LLaVA file gives no "
                "value: write the number there as text (the processor makes each number a placeholder itself). "
                f"Rows whose placeholders take their values from a number list ({lists}) load as a number-variant "
                "file: a DriveGPT4 label file BDD_X_*_label.json, or a file in an OmniDrive path_data/number/ "
                'folder (docs/data.md, "Number variants")'
            )


def _path_list(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(p, str) for p in value)


def load_llava_json(path: str | Path) -> list[dict]:
    """Read and validate a LLaVA conversation file (JSON list or JSON Lines). Rows are returned as stored.

    A turn holding a literal `<number_token>` is refused, naming the file, line (or row) and turn: a LLaVA file
    gives no value for it (the number-variant files, whose rows carry a number list, load through
    `load_drivegpt4_bddx` / `load_omnidrive_path_data`)."""
    rows, lines = _read_rows(Path(path))
    validate_rows(rows, source=path, lines=lines)
    _refuse_number_tokens(rows, path, lines)
    return rows


_BDDX_FILE_RE = re.compile(r"^BDD_X_.*label$", re.IGNORECASE)


def public_format(path: str | Path) -> str | None:
    """The public layout a data file is in, by its name and place: `"bddx"` for a DriveGPT4 BDD-X label file
    (`BDD_X_testing_label.json`, `BDD_X_training_text_label.json`, ...), `"omnidrive"` for a file in an OmniDrive
    `path_data` folder or one of its variant folders (`.../path_data/number/test.json`; a folder there with a
    `meta.json` is a `drivecode data` folder), else `None` (LLaVA conversations)."""
    path = Path(path)
    if _BDDX_FILE_RE.match(path.stem):
        return "bddx"
    in_path_data = path.parent.name == "path_data" or path.parent.parent.name == "path_data"
    if in_path_data and not (path.parent / "meta.json").exists():  # (not a `drivecode data` folder put there)
        return "omnidrive"
    return None


def split_of(path: str | Path) -> str:
    """The split a data file holds: a BDD-X label file's from its name (`BDD_X_testing_label` -> `test`), else
    the file's stem (`test.json` -> `test`)."""
    path = Path(path)
    return _split_from_name(path) if public_format(path) == "bddx" else path.stem


def _load_normalised(path: Path, split: str | None) -> tuple[list[dict], list[str]]:
    """The rows of a data file with the uniform keys of `_normalise_row` (errors name the file and row or line),
    and each row's place (`<file>: line <n> (id=...)`, for the errors raised on the rows later): a DriveGPT4
    BDD-X or OmniDrive file (`public_format`) through its loader, else `load_llava_json`'s rows."""
    layout = public_format(path)
    if layout is not None:
        rows, lines = (_bddx_samples if layout == "bddx" else _omnidrive_samples)(path)
    else:
        rows, lines = _read_rows(path)
        validate_rows(rows, source=path, lines=lines)
        _refuse_number_tokens(rows, path, lines)
    places = [_where(path, i, row, lines) for i, row in enumerate(rows)]
    out = [_normalise_row(row, split, where) for row, where in zip(rows, places)]
    _check_column_kinds(out, path, lines)
    return out, places


def _kind(value: Any) -> str | None:
    """What Arrow stores `value` as: one kind per column (ints and floats mix; `None` is a missing value)."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, (list, tuple)):
        return "a list"
    return type(value).__name__


# The integers an Arrow column holds (int64).
_INT64 = (-(2**63), 2**63 - 1)


def _check_column_kinds(rows: list[dict], source: Path, lines: Sequence[int] | None) -> None:
    """A field (at any depth) that holds values of two kinds, or an integer beyond 64 bits, is named with the row,
    before Arrow refuses it with a message that names neither (`Expected bytes, got a 'int' object`)."""
    first: dict[str, tuple[str, int]] = {}

    def walk(value: Any, name: str, index: int) -> None:
        kind = _kind(value)
        if kind is None:
            return
        if kind == "a number" and isinstance(value, int) and not _INT64[0] <= value <= _INT64[1]:
            # (pyarrow failed with "Python int too large to convert to C long" or "PyLong is too large to fit
            # int64", naming neither the file nor the row)
            digits = str(value)
            shown = digits if len(digits) <= 24 else f"{digits[:12]}... ({len(digits.lstrip('-'))} digits)"
            raise ValueError(
                f"{_where(source, index, rows[index], lines)}: field {name!r} is the integer {shown}, beyond the "
                "64-bit integers a dataset column holds; write it as a float (e.g. 1e30) if that value is meant"
            )
        seen = first.setdefault(name, (kind, index))
        if seen[0] != kind:
            raise ValueError(
                f"{_where(source, index, rows[index], lines)}: field {name!r} is {kind}, but it is {seen[0]} in "
                f"{_place(seen[1], rows[seen[1]], lines)}; a column holds one kind "
                "of value"
            )
        if kind == "an object":
            for key, item in value.items():
                walk(item, f"{name}.{key}", index)
        elif kind == "a list":
            for item in value:
                walk(item, f"{name}[]", index)

    for index, row in enumerate(rows):
        for key, value in row.items():
            walk(value, key, index)


def _split_from_name(path: Path) -> str:
    name = path.stem.lower()
    if "test" in name:
        return "test"
    if "val" in name:
        return "val"
    return "train"


def _row_images(row: dict) -> list[str]:
    """`image` (a path or a list of paths) folded into `images`: its paths first, unless `images` holds them."""
    image = row.get("image")
    images = list(row.get("images") or [])
    head = [image] if isinstance(image, str) else list(image or [])
    return [p for p in head if p not in images] + images


def _normalise_row(row: dict, split: str | None, where: str) -> dict:
    """Uniform keys for a `datasets.Dataset` (Arrow needs one type per column); `row` is already validated."""
    out = dict(row)
    if "id" in out:
        out["id"] = str(out["id"])
    out["images"] = _row_images(out)
    out.pop("image", None)
    if split is not None:
        out.setdefault("split", split)
    targets = out.get("targets")
    if isinstance(targets, dict):
        unknown = [k for k in targets if k not in _TARGET_KEYS]
        if unknown:
            raise ValueError(
                f"{where}: unknown target key {unknown[0]!r} (the targets are {list(_TARGET_KEYS)}); "
                "it would be dropped here, so move it out of 'targets' or remove it"
            )
        out["targets"] = {k: targets.get(k) for k in _TARGET_KEYS}
    return out


# ------------------------------------------------------------------------------------------------------------
# Public DriveCode layouts
# ------------------------------------------------------------------------------------------------------------


def _fill_number_tokens(row: dict, where: str) -> list[dict]:
    """Write the row's number list back into `<number_token>` placeholders (number variants)."""
    conv = row["conversations"]
    n_tokens = sum(turn["value"].count(NUMBER_TOKEN) for turn in conv)
    if n_tokens == 0:
        return [dict(turn) for turn in conv]
    key = next((k for k in NUMBER_LIST_KEYS if k in row), None)
    if key is None:
        raise ValueError(
            f"{where}: {n_tokens} {NUMBER_TOKEN} placeholders but no number list (looked for {list(NUMBER_LIST_KEYS)})"
        )
    values = row[key]
    if not isinstance(values, list) or len(values) != n_tokens:
        got = len(values) if isinstance(values, list) else type(values).__name__
        raise ValueError(f"{where}: {n_tokens} {NUMBER_TOKEN} placeholders but {key!r} holds {got} values")
    it = iter(values)
    out = []
    for turn in conv:
        parts = turn["value"].split(NUMBER_TOKEN)
        text = parts[0]
        for part in parts[1:]:
            value = next(it)
            if not _finite_number(value):
                raise ValueError(f"{where}: {key!r} holds {value!r:.60}, not a finite number")
            # A blank where the number would run on from a word or the number before it ("speed<number_token>",
            # "<number_token><number_token>"): the processor would not read "speed5" or "-0.050.01" back.
            text += (" " if runs_on(text) else "") + _number_text(value) + part
        out.append({**turn, "value": text})
    return out


def _warn_unused_number_lists(rows: Sequence[dict], path: Path, lines: Sequence[int] | None) -> None:
    """Warn of the rows (validated) whose number list holds values that no `<number_token>` takes: those values
    are not loaded (a file whose placeholder is spelled otherwise, `<num>`, loaded with its numbers dropped and its
    targets `None`, without a word). A warning, not an error: a text-variant row may carry its list as well."""
    unused = []
    for i, row in enumerate(rows):
        key = next((k for k in NUMBER_LIST_KEYS if k in row), None)
        values = row.get(key) if key else None
        if (
            isinstance(values, list)
            and values
            and not any(NUMBER_TOKEN in t["value"] for t in row["conversations"])
        ):
            unused.append((i, row, key, len(values)))
    if unused:
        i, row, key, n = unused[0]
        warnings.warn(
            f"{path}: {len(unused)} of {len(rows)} rows hold a number list but no {NUMBER_TOKEN} placeholder, so "
            f"their values are not loaded (the first: {_place(i, row, lines)}, {key!r} holds {n} values); if the "
            "file's rows spell the placeholder otherwise, write it as <number_token>",
            stacklevel=3,
        )


def _one_placeholder_per_frame(conv: list[dict], n_frames: int) -> list[dict]:
    """The turns with a row's single `<video>` / `<image>` placeholder written as one `<image>` per frame, as a
    VLM reads a clip or a camera rig (one image each; LLaVA's own convention); a row whose placeholders already
    match its frames, or that has several placeholders or no frames, is unchanged (a VLM's processor names a
    mismatch when it encodes the row)."""
    counts = [t["value"].count("<video>") + t["value"].count("<image>") for t in conv]
    if n_frames == 0 or sum(counts) != 1 or (n_frames == 1 and "<image>" in conv[counts.index(1)]["value"]):
        return conv
    frames = "<image>\n" * n_frames
    turn = counts.index(1)
    value = re.sub(r"<(?:video|image)>\n?", lambda _: frames, conv[turn]["value"])
    return [*conv[:turn], {**conv[turn], "value": value}, *conv[turn + 1 :]]


def _iter_pairs(conv: list[dict]) -> Iterable[tuple[str, str]]:
    for k in range(0, len(conv) - 1, 2):
        yield conv[k]["value"], conv[k + 1]["value"]


def _bddx_controls(answers: list[str]) -> tuple[float | None, float | None]:
    """Speed and steer from the answer stating `Speed: <n>, Turning angle: <n>`, else the first with a number
    after the word "speed" (not "speeding"); each in the field's unit (m/s, degrees), None where it cannot be
    read."""
    # (`number_after` is also how evaluation's `loose_field` reads a value stated in free text)
    for answer in answers:
        match = _SPEED_LABEL_RE.search(answer)
        if match:  # (its number, read from the label on: "Speed: 20 km/h" is 5.56 m/s, "Speed: 5-6" None)
            return number_after("speed", answer[match.start() :]), number_after("steer", answer)
    for answer in answers:  # free text ("the speed is 5.3 m/s ..."): only when no answer states the values
        speed = number_after("speed", answer)
        if speed is not None:  # (not an action "at a constant speed" before the answer that gives it)
            return speed, number_after("steer", answer)
    return None, None


def load_drivegpt4_bddx(path: str | Path, image_suffix: str = ".png") -> list[dict]:
    """Load a DriveGPT4 BDD-X label file into the sample schema (one sample per clip, all turns kept).

    Targets come from the answers: `action` from the turn whose question asks for the action ("What is the action
    ..."), `justification` from the "Why ..." turn, `speed` (m/s) and `steer` (BDD-X course / turning angle,
    degrees) from the answer that states them (`"Speed: 5.31, Turning angle: -2.5"`: the first answer with
    `speed:` and a number; only without one, the first answer with a number after "speed"), the numbers after the
    words (whole words: not "speeding", "triangle") "speed" and "turning angle"/"course"/"steering"/"angle", in
    their units as `parse_answer` reads them (`"Speed: 20 km/h, Turning angle: 0.1 rad"` is 5.56 m/s and 5.73
    degrees); `None`, rather than a wrong target, for a number running on into another (`"5-6 km/h"`, `"1_000"`)
    or in another kind's unit (`"speed ... 5 m"`); in free text only a number in the word's clause with no limit
    between (not `"the speed limit of 25 mph"`). `accel` and `waypoints` stay `None` (BDD-X has no waypoints).
    `steer` keeps the sign the file states: DriveGPT4's turning-angle convention is assumed, not checked (BDD-X's
    GPS course is a compass heading, clockwise from north; docs/data.md, "Frames, units, timing").
    Frames: `image` `"<clip>.png"` + `idx_list` (integers) give `images = ["<clip>_<idx>.png", ...]`; without
    `idx_list`, `image` itself; a row's `images` are kept after them.

    Args:
        path (`str` or `Path`): e.g. `BDD_X_testing_label.json`.
        image_suffix (`str`, *optional*, defaults to `".png"`): suffix of the per-frame file names.
    """
    return _bddx_samples(Path(path), image_suffix)[0]


def _bddx_samples(path: Path, image_suffix: str = ".png") -> tuple[list[dict], list[int] | None]:
    """`load_drivegpt4_bddx`'s samples and, for JSON Lines, each one's line (for the errors raised after it)."""
    rows, lines = _read_rows(path)
    validate_rows(rows, source=path, lines=lines)
    _warn_unused_number_lists(rows, path, lines)
    split = _split_from_name(path)
    samples = []
    for i, row in enumerate(rows):
        where = _where(path, i, row, lines)
        conv = _fill_number_tokens(row, where)
        image = row.get("image")
        idx_list = row.get("idx_list")
        if idx_list is not None and (
            not isinstance(idx_list, list)
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in idx_list)
        ):
            raise ValueError(
                f"{where}: 'idx_list' must be a list of integer frame indices, got {idx_list!r:.80}"
            )
        if isinstance(image, str) and idx_list:
            base = image.rsplit(".", 1)[0] if "." in image else image
            image = [f"{base}_{idx}{image_suffix}" for idx in idx_list]
        images = _row_images({**row, "image": image})
        conv = _one_placeholder_per_frame(conv, len(images))
        targets: dict[str, Any] = dict.fromkeys(_TARGET_KEYS)
        for question, answer in _iter_pairs(conv):
            q = question.lower()
            if targets["justification"] is None and re.search(r"\bwhy\b|reason|justif", q):
                targets["justification"] = answer.strip()
            elif targets["action"] is None and "action" in q:
                targets["action"] = answer.strip()
        targets["speed"], targets["steer"] = _bddx_controls([answer for _, answer in _iter_pairs(conv)])
        samples.append(
            {
                "id": str(row.get("id", i)),
                "scenario": "bddx",
                "episode": i,
                "step": 0,
                "split": split,
                "conversations": conv,
                "targets": targets,
                "images": images,
                **({"time_length": row["time_length"]} if "time_length" in row else {}),
            }
        )
    validate_rows(samples, source=path, lines=lines)
    return samples, lines


def _parse_trajectory(text: str, where: str) -> list[list[float]] | None:
    """The `[PT, (x, y), ...]` list of an answer (every item a pair), else every `(x, y)` pair in it."""
    match = PT_RE.search(text)
    if match is None and _PT_START_RE.search(text):
        raise ValueError(f"{where}: truncated trajectory: '[PT, ...' has no closing ']' ({text[-60:]!r})")
    region = match.group(1) if match else text
    if match is not None:
        # Between the pairs, commas and any blank the pairs themselves may hold (`\s`: a "\r\n" line end, a
        # no-break or thin space; only " ", "\t" and "\n" had passed, the others failed the row as malformed).
        rest = _PAIR_SEPARATORS_RE.sub("", PAIR_RE.sub("", region))
        if rest:
            raise ValueError(
                f"{where}: malformed trajectory: {rest[:40]!r} inside '[PT, ...]' is not an (x, y) pair"
            )
    pairs = [[float(x), float(y)] for x, y in PAIR_RE.findall(region)]
    if not all(math.isfinite(c) for p in pairs for c in p):
        raise ValueError(f"{where}: a trajectory coordinate is not a finite number ({pairs!r:.80})")
    return pairs or None


def load_omnidrive_path_data(path: str | Path) -> list[dict]:
    """Load OmniDrive `path_data` (planning) files into the sample schema.

    `waypoints` come from the last answer holding an OmniDrive `[PT, (x, y), ...]` list; in a row without one,
    every `(x, y)` pair of the last answer holding pairs. Other targets are `None`. Images: `image` (a path or the
    list of camera paths) is folded into `images`.

    The waypoints, like the answer text they are read from, stay in OmniDrive's frame, the nuScenes ego frame: x
    forward, **y to the left** (the generated data's y points right). Not converted on purpose: the text and the
    targets must agree, and the rest of a row (object positions, where a row has OmniDrive scene answers) is in that frame too; L2 and the
    absolute heading error are the same in both frames (docs/data.md, "Frames, units, timing").

    Args:
        path (`str` or `Path`): a `train.json`/`val.json`/`test.json` file, or a folder holding them (all
            loaded, split from the file name).
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".json", ".jsonl"))
        if not files:
            raise FileNotFoundError(f"{path}: no .json/.jsonl path_data files")
        return [s for f in files for s in load_omnidrive_path_data(f)]
    return _omnidrive_samples(path)[0]


def _omnidrive_samples(path: Path) -> tuple[list[dict], list[int] | None]:
    """`load_omnidrive_path_data`'s samples of one file and, for JSON Lines, each one's line."""
    rows, lines = _read_rows(path)
    validate_rows(rows, source=path, lines=lines)
    _warn_unused_number_lists(rows, path, lines)
    split = _split_from_name(path)
    samples = []
    for i, row in enumerate(rows):
        where = _where(path, i, row, lines)
        conv = _fill_number_tokens(row, where)
        # The last `[PT, ...]` answer; only in a row without one, the last answer with `(x, y)` pairs (a later
        # scene answer, "a car at (12.30, -2.10)", had replaced the planned trajectory with that point).
        answers = [turn["value"] for turn in conv if turn["from"] == "gpt"]
        planned = [answer for answer in answers if _PT_START_RE.search(answer)]
        waypoints = None
        for answer in reversed(planned or answers):
            waypoints = _parse_trajectory(answer, where)
            if waypoints:
                break
        images = _row_images(row)
        conv = _one_placeholder_per_frame(conv, len(images))
        targets: dict[str, Any] = dict.fromkeys(_TARGET_KEYS)
        targets["waypoints"] = waypoints
        rid = row.get("id", row.get("sample_token", row.get("token", i)))
        samples.append(
            {
                "id": str(rid),
                "scenario": "omnidrive",
                "episode": i,
                "step": 0,
                "split": split,
                "conversations": conv,
                "targets": targets,
                "images": images,
            }
        )
    validate_rows(samples, source=path, lines=lines)
    return samples, lines
