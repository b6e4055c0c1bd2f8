"""Numbers in driving text: find, classify, parse, normalise and format them (pure Python, no torch).

Owns the paper's preprocessing (§ Data Preprocessing and the Robustness Experiments): which numbers in a
sentence are physical quantities (they become `<number_token>` plus a float) and which stay text (object
counts, identifiers, list markers, dates, versions); the unit after a number and the *kind* it implies
(speed, angle, distance, ...); optional conversion to canonical units; (x, y) waypoint pairs; per-kind
normalisation; and the formatting that writes a value back as text. It does not own tokenisation or
tensors (that is `processing_drivecode.py`).

The same scanner reads raw text (numbers) and placeholder text (`<number_token>`), so the kind that decoding
infers from context for a generated `<number_token>` is the kind the processor recorded for it at encoding.

This file travels with saved processors (remote code): standard library only.
"""

from __future__ import annotations

import bisect
import math
import re
import statistics
import struct
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from fractions import Fraction
from typing import Any

NUMBER_TOKEN = "<number_token>"
# Bumped whenever the scanner reads some text differently (saved as `number_scanner_version` in processor_config.json,
# compared at load): 1, the rules up to 2026-12-24 (saved without the field); 2, rate units in any case, m/min and
# km/hour; 3, km/hours and km/hrs, a unit raised to a power not in the table is no unit ("1.5 deg/s^2" had been
# 1.5 deg/s, "5 m²" 5 m; only before an exponent: "2 m/s^2 ^ rising" and a footnote "30 km/h¹" keep theirs, and
# "0.5m/s^3" is a unit-less quantity, no identifier), the digits of a power are no number (the "2" of "s^2"; after a
# caret that follows a word or a closing bracket, and not "speed ^ 5 km/h", an arrow), and ms⁻¹, m s⁻¹, m s^-1,
# m·s⁻¹ and their accelerations are units ("5 ms⁻¹" had been 5 milliseconds); with it, a change in writing,
# not reading: `splice_numbers` puts a blank between a word character and a number written after it, so the text
# arm writes "speed<number_token>" as "speed 5"; 4, a power of ten written with a caret is one number ("10^-3 m" is
# 0.001 m, "2×10^-3 m" 0.002 m; they had been 10 without a unit, and 2 and 10), and a caret glued to a word or
# bracket, or one blank away, before a number with a unit is a mark, no exponent's ("speed ^5 km/h", "gap^12 m" had
# been no numbers, "12 m^5 km/h" a unit-less 12), and a typeset minus in a unit's caret exponent is its "-" ("9.8
# ms^−1" had been a unit-less 9.8, "2 m s^−2" 2 m), and an exponent in braces is one ("x^{2}" had held a number,
# "2 m/s^{2}" had been 2 m/s and 2), and rad s⁻¹, rad s^-1, rad·s⁻¹ and their deg spellings are angular speeds
# ("0.1 rad s⁻¹" had been an angle of 0.1 rad), and the unit-less items of a list take the unit of its last one
# ("Speed history: 72, 75, 78 km/h": the middle ones had been scalars, the first a speed without a unit); 5, the "-"
# of a "+/-" (or "+/−") glued to the next number is no sign ("30+/-5 km/h" had been a unit-less 30 and -5 km/h), a
# clock time glued to letters and a year-first date with slashes are dates ("12:30pm", "14:05h", "2023/05/12" had been
# numbers),
# a no-break or thin space is a blank ("30\u00a0km/h" had been a unit-less 30, "5\u00a0vehicles" a quantity), thousands
# glued to a unit stay text ("1,200m" had been 1 m and 200 m);
# with it, a change in writing: the `text` arm writes a quantity from its float32 model-space value, as decode gets it
# ("0.005 m" is "0 m", float64 had given "0.01 m"); 6, a power of ten is a pair member ("(10^3, 2)" had been two
# scalars, its placeholder text a pair), and a compound unit's slash may have blanks around it ("5 m / s" had been
# 5 m, a distance; "36 km / h" 36 km), and an integer joined to a count noun by a hyphen is a count ("a 4-lane road"
# had been a scalar 4, "a 4 lane road" a count); 7, the "-" of a "+-" (or "+−") glued to the next number is no sign,
# as that of a "+/-" ("30+-5 km/h" had been a unit-less 30 and -5 km/h, "+-0.2 m" -0.2 m); 8, a number with thousands
# separators before a comma that ends a clause stays text ("Gap 1,050, then" had been 1 and 50), and float32 holds a
# number at a rounding tie of its last decimal ("542488.62", float32 542488.625, had been inexact, text).
NUMBER_SCANNER_VERSION = 8


def add_special_token(tokenizer: Any, token: str) -> int:
    """Adds `token` to `tokenizer` as a special token when its vocabulary lacks it; returns the token's id.

    The only place the package adds tokens: the default `replace_extra_special_tokens=True` of transformers 5.x
    would drop the tokenizer's own extra special tokens. Resize the model's embeddings to `len(tokenizer)`.
    """
    if token not in tokenizer.get_vocab():
        tokenizer.add_special_tokens({"extra_special_tokens": [token]}, replace_extra_special_tokens=False)
    return tokenizer.convert_tokens_to_ids(token)


# Kinds of quantity. "scalar" is a quantity of unknown physical meaning (no unit, no keyword).
KINDS = (
    "speed",
    "acceleration",
    "angle",
    "angular_speed",
    "distance",
    "time",
    "coordinate",
    "ratio",
    "scalar",
)

# The kinds whose units are read in any case (`NumberScanner`): compounds ("km/h", "m/s^2", "deg/s") and
# abbreviations ("mph", "kph") that no upper-case word or prefix spells.
_RATE_KINDS = ("speed", "acceleration", "angular_speed")

# Canonical unit of each kind (what `convert_units=True` converts to).
CANONICAL_UNITS = {
    "speed": "m/s",
    "acceleration": "m/s^2",
    "angle": "deg",
    "angular_speed": "deg/s",
    "distance": "m",
    "time": "s",
    "ratio": "%",
}

# unit as written -> (kind, factor): canonical_value = value * factor.
UNITS: dict[str, tuple[str, float]] = {
    # speed
    "m/s": ("speed", 1.0),
    "m/sec": ("speed", 1.0),
    "ms-1": ("speed", 1.0),
    "ms^-1": ("speed", 1.0),
    "ms⁻¹": ("speed", 1.0),
    "m s⁻¹": ("speed", 1.0),
    "m s^-1": ("speed", 1.0),
    "m·s⁻¹": ("speed", 1.0),
    "meters/second": ("speed", 1.0),
    "metres/second": ("speed", 1.0),
    "mps": ("speed", 1.0),
    "meters per second": ("speed", 1.0),
    "metres per second": ("speed", 1.0),
    "meter per second": ("speed", 1.0),
    "metre per second": ("speed", 1.0),
    "km/h": ("speed", 1 / 3.6),
    # (the rates, speed, acceleration and angular speed, are read in any case, "KM/h", "Mph", "M/S"; the other
    # units only as listed: "M" alone can be mega, "S" a name, "MIN" a minimum)
    "KM/H": ("speed", 1 / 3.6),
    "Km/h": ("speed", 1 / 3.6),
    "KMH": ("speed", 1 / 3.6),
    "KMPH": ("speed", 1 / 3.6),
    "KPH": ("speed", 1 / 3.6),
    "km/hr": ("speed", 1 / 3.6),
    "km/hour": ("speed", 1 / 3.6),
    "km/hours": ("speed", 1 / 3.6),
    "km/hrs": ("speed", 1 / 3.6),
    "kmh": ("speed", 1 / 3.6),
    "kmph": ("speed", 1 / 3.6),
    "kph": ("speed", 1 / 3.6),
    "km per hour": ("speed", 1 / 3.6),
    "kilometers per hour": ("speed", 1 / 3.6),
    "kilometres per hour": ("speed", 1 / 3.6),
    "km/s": ("speed", 1000.0),
    "m/min": ("speed", 1 / 60),
    "cm/s": ("speed", 0.01),
    "ft/s": ("speed", 0.3048),
    "ft/sec": ("speed", 0.3048),
    "mph": ("speed", 0.44704),
    "MPH": ("speed", 0.44704),
    "Mph": ("speed", 0.44704),
    "mi/h": ("speed", 0.44704),
    "miles per hour": ("speed", 0.44704),
    # acceleration
    "m/s^2": ("acceleration", 1.0),
    "m/s²": ("acceleration", 1.0),
    "m/s2": ("acceleration", 1.0),
    "m/s/s": ("acceleration", 1.0),
    "m/sec^2": ("acceleration", 1.0),
    "m/sec²": ("acceleration", 1.0),
    "ms-2": ("acceleration", 1.0),
    "ms^-2": ("acceleration", 1.0),
    "ms⁻²": ("acceleration", 1.0),
    "m s⁻²": ("acceleration", 1.0),
    "m s^-2": ("acceleration", 1.0),
    "m·s⁻²": ("acceleration", 1.0),
    "meters per second squared": ("acceleration", 1.0),
    "metres per second squared": ("acceleration", 1.0),
    # angular speed
    "rad/s": ("angular_speed", 180 / math.pi),
    "rad/sec": ("angular_speed", 180 / math.pi),
    "rad s⁻¹": ("angular_speed", 180 / math.pi),
    "rad s^-1": ("angular_speed", 180 / math.pi),
    "rad·s⁻¹": ("angular_speed", 180 / math.pi),
    "deg/s": ("angular_speed", 1.0),
    "deg/sec": ("angular_speed", 1.0),
    "deg s⁻¹": ("angular_speed", 1.0),
    "deg s^-1": ("angular_speed", 1.0),
    "deg·s⁻¹": ("angular_speed", 1.0),
    "°/s": ("angular_speed", 1.0),
    # angle
    "deg": ("angle", 1.0),
    "degree": ("angle", 1.0),
    "degrees": ("angle", 1.0),
    "°": ("angle", 1.0),
    "rad": ("angle", 180 / math.pi),
    "radian": ("angle", 180 / math.pi),
    "radians": ("angle", 180 / math.pi),
    # distance
    "m": ("distance", 1.0),
    "meter": ("distance", 1.0),
    "meters": ("distance", 1.0),
    "metre": ("distance", 1.0),
    "metres": ("distance", 1.0),
    "km": ("distance", 1000.0),
    "kms": ("distance", 1000.0),
    "kilometer": ("distance", 1000.0),
    "kilometers": ("distance", 1000.0),
    "kilometre": ("distance", 1000.0),
    "kilometres": ("distance", 1000.0),
    "cm": ("distance", 0.01),
    "mm": ("distance", 0.001),
    "ft": ("distance", 0.3048),
    "foot": ("distance", 0.3048),
    "feet": ("distance", 0.3048),
    "mi": ("distance", 1609.344),
    "mile": ("distance", 1609.344),
    "miles": ("distance", 1609.344),
    # time
    "s": ("time", 1.0),
    "sec": ("time", 1.0),
    "secs": ("time", 1.0),
    "second": ("time", 1.0),
    "seconds": ("time", 1.0),
    "ms": ("time", 0.001),
    "min": ("time", 60.0),
    "mins": ("time", 60.0),
    "minute": ("time", 60.0),
    "minutes": ("time", 60.0),
    "h": ("time", 3600.0),
    "hr": ("time", 3600.0),
    "hrs": ("time", 3600.0),
    "hour": ("time", 3600.0),
    "hours": ("time", 3600.0),
    # ratio
    "%": ("ratio", 1.0),
    "percent": ("ratio", 1.0),
}

DEFAULT_COUNT_NOUNS = (
    "vehicle", "car", "truck", "bus", "van", "motorcycle", "bicycle", "bike", "cyclist", "pedestrian",
    "person", "people", "agent", "object", "obstacle", "camera", "view", "image", "frame", "lane",
    "sensor", "lidar", "radar", "sign", "light", "cone", "barrier", "intersection", "option", "waypoint",
    "point", "step", "turn", "car", "actor", "instance", "sample", "token", "time", "exit",
)  # fmt: skip
DEFAULT_COUNT_STOPWORDS = ("of", "the", "a", "an", "to", "in", "on", "at", "and", "or", "for", "from", "by")
DEFAULT_IDENTIFIER_PREFIXES = (
    "lane", "camera", "cam", "town", "route", "id", "frame", "step", "scenario", "map", "version",
    "model", "llama", "qwen", "gpt", "no", "episode", "seed", "waypoint", "point", "exit", "gate",
    "sample", "image", "view", "intersection", "checkpoint", "epoch", "chapter", "section", "table",
    "figure", "fig", "case", "rule", "option", "turn",
)  # fmt: skip
DEFAULT_KIND_KEYWORDS = {
    "speed": ("speed", "velocity"),
    "acceleration": ("acceleration", "accel", "deceleration"),
    "angle": ("angle", "heading", "steering", "steer", "yaw", "orientation", "theta", "curvature"),
    # (longer than "velocity" / "yaw", so they win where they overlap: the keyword regex tries the longest first)
    "angular_speed": (
        "angular velocity",
        "angular speed",
        "angular rate",
        "yaw rate",
        "turn rate",
        "turning rate",
    ),
    "distance": ("distance", "gap", "offset", "range", "headway"),
    "time": ("duration", "time", "ttc"),
}
DEFAULT_PRECISION = {
    "speed": 2,
    "acceleration": 2,
    "angle": 2,
    "angular_speed": 2,
    "distance": 2,
    "time": 2,
    "coordinate": 2,
    "ratio": 1,
    "scalar": 2,
}
NORMALIZATIONS = ("raw", "zscore", "minmax", "symlog")
# The model's number path is float32 (`number_values`, projector, head): its largest finite value.
FLOAT32_MAX = 3.4028234663852886e38
_FLOAT32 = struct.Struct("<f")


def _float32_up(x: float) -> float:
    """The smallest float32 >= `x` (> 0): a decode limit for model-space values, which the number path holds as
    float32, so that the float32 of the largest value encoded (symlog of 3.4e38, rounded up) still decodes."""
    nearest = _FLOAT32.unpack(_FLOAT32.pack(x))[0]
    if nearest >= x:
        return nearest
    return _FLOAT32.unpack(struct.pack("<I", struct.unpack("<I", _FLOAT32.pack(nearest))[0] + 1))[0]


_SYMLOG_MAX = _float32_up(math.log1p(FLOAT32_MAX))  # the largest model-space value symlog decodes (~3.4e38)
NORMALIZATION_GROUPS = ("kind", "axis", "context")
NORMALIZATION_TRANSFORMS = ("asinh",)


# A statistics group: a kind, `.x` / `.y` for a pair axis (coordinates only), then `@` and a label (lower-case ASCII
# words, one blank apart), as `NumberScanner.stat_key` writes it.
_GROUP_KEY_RE = re.compile(r"(?P<kind>[a-z_]+)(?P<axis>\.[xy])?(?:@[a-z]+(?: [a-z]+)*)?")


def _check_group_key(group: Any, field_name: str) -> None:
    """Refuses a statistics-group key that no number can have (it would be ignored silently), naming it."""
    m = _GROUP_KEY_RE.fullmatch(group) if isinstance(group, str) else None
    if m is None or m.group("kind") not in KINDS or (m.group("axis") and m.group("kind") != "coordinate"):
        raise ValueError(
            f"NumberTextConfig: {field_name} key {group!r} is no statistics group: expected a kind of {KINDS}, "
            f"then optionally '.x' / '.y' (coordinate only), then optionally '@' and a lower-case label of words "
            f"one blank apart ('angle@steering', 'coordinate.y@waypoints')."
        )


@dataclass
class NumberTextConfig:
    r"""
    The rules that decide which numbers become `<number_token>`, how they are read and written. Saved with
    the processor (`processor_config.json`, key `number_config`).

    Args:
        count_nouns (`list[str]`):
            Nouns after which an integer is an object count and stays text ("5 vehicles"). Matched on the
            first word after the number, or the second when the first is not a stop word ("3 parked cars");
            a trailing "s"/"es" is accepted (plural).
        count_stopwords (`list[str]`):
            First words that forbid looking at the second word for a count noun ("5 of the cars" is not a count).
        identifier_prefixes (`list[str]`):
            Words after which a number is an index or a name and stays text ("lane 2", "Town 05", "camera 3").
        kind_keywords (`dict[str, list[str]]`):
            A unit-less quantity gets the kind of the last keyword between it and the previous number or
            punctuation mark ("steering angle -0.12" -> angle).
        precision (`dict[str, int]`):
            Decimals written per kind (decode and the `text` arm). `default_precision` for kinds not listed.
        strip_trailing_zeros (`bool`):
            Write "8" not "8.00" and "10.5" not "10.50" (so the paper's example round-trips exactly).
        convert_units (`bool`):
            Convert values to the kind's canonical unit (km/h, mph -> m/s; rad -> deg; km, ft -> m; ...) before
            normalisation; the unit text is left in the sentence, so decode converts back to the written unit.
        normalization (`str`):
            `"raw"` (paper default), `"zscore"` / `"minmax"` (per kind, fitted with `fit_normalization`) or
            `"symlog"` (sign(x)·log1p(|x|), no statistics).
        normalization_stats (`dict[str, dict[str, float]]`):
            `mean`, `std`, `min`, `max`, `count` per statistics group (canonical units when `convert_units`):
            per kind, and per finer group when `normalization_groups` asks for it. A value whose group has no
            statistics uses its kind's; kinds without statistics pass through unchanged.
        normalization_groups (`str`):
            Which numbers share statistics (`"kind"`, `"axis"` or `"context"`, the default). `"kind"`: one per kind.
            `"axis"`: also per pair axis, so the x and y of `(x, y)` pairs (longitudinal vs lateral, scales
            that differ tenfold in driving) get their own. `"context"`: also per label, the last words before
            the `:` that opens the number's sentence ("Speed history: ...", "3 vehicles nearby: ..."), so the ego's
            speeds and other cars' relative speeds are not one distribution. Groups seen fewer than
            `min_group_count` times in `fit_normalization` fall back to their kind. A `kind@label` group never
            fitted whose label was fitted with one group only uses that group, pair members excepted (see
            `NumberScanner.stats_group`). Folders saved before this field hold per-kind statistics only and so
            behave as before.
        normalization_transforms (`dict[str, str]`):
            Per statistics group (a kind such as `"angle"`, an axis group such as `"coordinate.y"` or a label group
            such as `"angle@steering"`; the most specific one given applies), `"asinh"` maps a value to
            `asinh((value - median) / scale)` instead of its z-score, with the group's median and robust scale
            (1.4826 x its median absolute deviation; its std when that is 0). For heavy-tailed quantities: steering
            angles lie mostly within a degree or two and lane changes reach 25 degrees, so a z-score spends the
            model-space range on the tail. Only with `normalization="zscore"`; empty (the default) changes nothing.
        min_group_count (`int`):
            The fewest values a finer statistics group needs (fewer: its kind's statistics are used).
        extra_units (`dict[str, list]`):
            More units, `{"unit": [kind, factor_to_canonical]}`.
        keep_counts, keep_identifiers, keep_list_markers, keep_dates, keep_versions, keep_thousands (`bool`):
            Turn the text-keeping rules off one by one (`keep_thousands`: a number with thousands separators,
            "1,050", outside brackets, stays text; off, it reads as the numbers 1 and 50, as before).
        detect_pairs (`bool`):
            Mark `(x, y)` and `[x, y]` as coordinate pairs.
    """

    count_nouns: list[str] = field(default_factory=lambda: list(DEFAULT_COUNT_NOUNS))
    count_stopwords: list[str] = field(default_factory=lambda: list(DEFAULT_COUNT_STOPWORDS))
    identifier_prefixes: list[str] = field(default_factory=lambda: list(DEFAULT_IDENTIFIER_PREFIXES))
    kind_keywords: dict[str, list[str]] = field(
        default_factory=lambda: {k: list(v) for k, v in DEFAULT_KIND_KEYWORDS.items()}
    )
    precision: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_PRECISION))
    default_precision: int = 2
    strip_trailing_zeros: bool = True
    convert_units: bool = False
    normalization: str = "raw"
    normalization_stats: dict[str, dict[str, float]] = field(default_factory=dict)
    normalization_groups: str = "context"
    normalization_transforms: dict[str, str] = field(default_factory=dict)
    min_group_count: int = 20
    extra_units: dict[str, list] = field(default_factory=dict)
    keep_counts: bool = True
    keep_identifiers: bool = True
    keep_list_markers: bool = True
    keep_dates: bool = True
    keep_versions: bool = True
    keep_thousands: bool = True
    detect_pairs: bool = True

    def __post_init__(self) -> None:
        self._check_types()
        if self.normalization_groups not in NORMALIZATION_GROUPS:
            raise ValueError(
                f"NumberTextConfig: unknown normalization_groups={self.normalization_groups!r}; expected one of "
                f"{NORMALIZATION_GROUPS}."
            )
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(
                f"NumberTextConfig: unknown normalization={self.normalization!r}; expected one of {NORMALIZATIONS}."
            )
        if not isinstance(self.normalization_transforms, dict):
            raise ValueError(
                f"NumberTextConfig: normalization_transforms must be a dict (statistics group -> transform), got "
                f"{self.normalization_transforms!r:.80}."
            )
        for group, transform in self.normalization_transforms.items():
            _check_group_key(group, "normalization_transforms")
            if transform not in NORMALIZATION_TRANSFORMS:
                raise ValueError(
                    f"NumberTextConfig: normalization_transforms[{group!r}] = {transform!r}; expected one of "
                    f"{NORMALIZATION_TRANSFORMS}."
                )
        if self.normalization_transforms and self.normalization != "zscore":
            raise ValueError(
                f"NumberTextConfig: normalization_transforms {self.normalization_transforms} need "
                f"normalization='zscore', got {self.normalization!r}."
            )
        if not isinstance(self.extra_units, dict):
            raise ValueError(
                f"NumberTextConfig: extra_units must be a dict (unit -> [kind, factor]), got {self.extra_units!r:.80}."
            )
        for unit, spec in self.extra_units.items():
            if not isinstance(unit, str) or not unit.strip():
                raise ValueError(
                    f"NumberTextConfig: extra_units has the unit {unit!r}; a unit is a non-blank string."
                )
            if (
                not isinstance(spec, (list, tuple))
                or len(spec) != 2
                or not isinstance(spec[0], str)
                or isinstance(spec[1], bool)
                or not isinstance(spec[1], (int, float))
            ):
                raise ValueError(
                    f"NumberTextConfig: extra_units[{unit!r}] must be [kind, factor], got {spec!r}."
                )
            if spec[0] not in KINDS:
                raise ValueError(
                    f"NumberTextConfig: extra_units[{unit!r}] has kind {spec[0]!r}; expected one of {KINDS}."
                )
            # canonical = value * factor: 0 would send every value to 0 (and decoding divide by it), a negative
            # factor flip signs, NaN / inf poison every value of the unit.
            if not (math.isfinite(spec[1]) and spec[1] > 0):
                raise ValueError(
                    f"NumberTextConfig: extra_units[{unit!r}] has factor {spec[1]!r}; the factor to the canonical "
                    f"unit must be a finite number > 0."
                )
        # Statistics read from a file: an `Infinity`/`NaN` (valid in Python's JSON) would silently turn every
        # number of that kind into NaN or inf.
        if not isinstance(self.normalization_stats, dict):
            raise ValueError(
                f"NumberTextConfig: normalization_stats must be a dict, got {self.normalization_stats!r:.80}."
            )
        needed = {"zscore": ("mean", "std"), "minmax": ("min", "max")}.get(self.normalization, ())
        for group, stats in self.normalization_stats.items():
            if not isinstance(stats, dict):
                raise ValueError(
                    f"NumberTextConfig: normalization_stats[{group!r}] must be a dict of statistics, got "
                    f"{stats!r:.80}."
                )
            missing = [key for key in needed if key not in stats]
            if missing:
                raise ValueError(
                    f"NumberTextConfig: normalization_stats[{group!r}] lacks {missing} (normalization="
                    f"{self.normalization!r} needs {list(needed)}); run fit_normalization or give them."
                )
            for key in ("mean", "std", "min", "max", "median", "scale"):
                value = stats.get(key, 0.0)
                if (
                    isinstance(value, bool)
                    or not isinstance(value, (int, float))
                    or not abs(value) <= FLOAT32_MAX
                ):
                    raise ValueError(
                        f"NumberTextConfig: normalization_stats[{group!r}][{key!r}] = {value!r} is not a finite "
                        f"float32 number."
                    )
            if "scale" in stats and not stats["scale"] > 0:
                raise ValueError(
                    f"NumberTextConfig: normalization_stats[{group!r}]['scale'] = {stats['scale']!r} must be > 0."
                )

    def _check_types(self) -> None:
        """Each field's type: a string where a word list is expected would be read letter by letter, `"no"` for a
        switch would be true, and a negative or non-integer precision would fail only when a number is written."""
        for name in ("strip_trailing_zeros", "convert_units", "keep_counts", "keep_identifiers", "keep_list_markers",
                     "keep_dates", "keep_versions", "keep_thousands", "detect_pairs"):  # fmt: skip
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"NumberTextConfig: {name} must be True or False, got {getattr(self, name)!r}."
                )
        word_lists = {
            name: getattr(self, name) for name in ("count_nouns", "count_stopwords", "identifier_prefixes")
        }
        if not isinstance(self.kind_keywords, dict):
            raise ValueError(
                f"NumberTextConfig: kind_keywords must be a dict, got {self.kind_keywords!r:.80}."
            )
        word_lists.update({f"kind_keywords[{kind!r}]": words for kind, words in self.kind_keywords.items()})
        for name, words in word_lists.items():
            if not isinstance(words, (list, tuple)) or not all(isinstance(w, str) for w in words):
                raise ValueError(f"NumberTextConfig: {name} must be a list of strings, got {words!r:.80}.")
        if not isinstance(self.precision, dict):
            raise ValueError(f"NumberTextConfig: precision must be a dict, got {self.precision!r:.80}.")
        for name in ("precision", "kind_keywords"):
            unknown = [kind for kind in getattr(self, name) if kind not in KINDS]
            if unknown:
                raise ValueError(
                    f"NumberTextConfig: {name} has unknown kind {unknown[0]!r}; expected one of {KINDS}."
                )
        decimals = {"default_precision": self.default_precision}
        decimals.update({f"precision[{kind!r}]": value for kind, value in self.precision.items()})
        for name, value in decimals.items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(
                    f"NumberTextConfig: {name} must be a whole number of decimals >= 0, got {value!r}."
                )
        if (
            isinstance(self.min_group_count, bool)
            or not isinstance(self.min_group_count, int)
            or self.min_group_count < 0
        ):
            raise ValueError(
                f"NumberTextConfig: min_group_count must be a whole number >= 0, got {self.min_group_count!r}."
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> NumberTextConfig:
        data = dict(data or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"NumberTextConfig: unknown keys {unknown}; known keys are {sorted(known)}.")
        return cls(**data)


@dataclass(slots=True)
class NumberSpan:
    r"""
    One number (or `<number_token>`) found in a text.

    Attributes:
        start, end (`int`): character span of the number (or placeholder) in the text.
        text (`str`): the number as written (`"<number_token>"` for a placeholder).
        value (`float`): parsed value in the written unit (NaN for a placeholder).
        is_quantity (`bool`): whether it becomes `<number_token>`.
        reason (`str`): `"quantity"`, `"placeholder"`, or why it stays text: `"count"`, `"identifier"`,
            `"list_marker"`, `"date"`, `"version"`, `"thousands"`.
        kind (`str`): one of `KINDS` (quantities only, else `""`).
        unit (`str`): the unit as written after the number, `""` if none.
        unit_end (`int`): end of the unit text (`end` when no unit).
        pair_index (`int`): index of the (x, y) pair within the text, -1 when not in a pair.
        pair_role (`int`): 0 for x, 1 for y, -1 when not in a pair.
        label (`str`): the lower-cased last words before the `:` that opens the number's sentence ("speed
            history", "waypoints"), `""` when none; it names the statistics group (see `normalization_groups`).
    """

    start: int
    end: int
    text: str
    value: float
    is_quantity: bool
    reason: str
    kind: str = ""
    unit: str = ""
    unit_end: int = -1
    pair_index: int = -1
    pair_role: int = -1
    label: str = ""


# ---------------------------------------------------------------------------------------------------------
# Parsing and formatting
# ---------------------------------------------------------------------------------------------------------

# Written so that no two parts can match the same characters (no backtracking blow-up on long digit runs).
_UNSIGNED_NUM = r"(?:\d+(?:\.\d+)?|\.\d+)(?:[eE][+-]?\d+)?"
# A sign is `+`, `-` or the Unicode minus U+2212 ("−1.2", typeset text), read as `-`.
_MINUS = "\u2212"
_NUM_CORE = rf"[+\-{_MINUS}]?{_UNSIGNED_NUM}"
_NUM_FULL_RE = re.compile(rf"\s*{_NUM_CORE}\s*")


def parse_number(text: str) -> float:
    """Parses `"3"`, `"3.0"`, `"+3.00"`, `"3e0"`, `".5"`, `"-1.2E-3"` to a float (all variants of a value agree)."""
    if not _NUM_FULL_RE.fullmatch(text):
        raise ValueError(f"parse_number: {text!r} is not a number (sign, digits, decimals, exponent).")
    return float(text.replace(_MINUS, "-"))


def float32_holds(value: float, decimals: int) -> bool:
    """Whether float32 (the model's number path) holds `value` to `decimals` decimals.

    False for values beyond float32's range (they would become inf) and for digits float32 cannot keep:
    `16777217` (above 2^24, an id or a timestamp) comes back as `16777216`, `1234567.89` as `1234567.88`.
    "Holds" means the float32 value lies within half a unit of the last decimal (it rounds back to the same
    digits): a rounding tie does not count against it (float32 `0.005` is `0.0049999999`, which a string
    comparison at 2 decimals wrote as "0.00" against float64's "0.01", so 0.005 and 12.355 had been inexact).
    A tie is decided on the decimal `value` stands for (its shortest repr), not on its float64: float32 holds
    `542488.62` as `542488.625`, half a unit away, which the float64 difference (0.0050000000047) had made inexact,
    so a number that the text arm wrote as `542488.62` read back as text.
    """
    if not math.isfinite(value) or abs(value) > FLOAT32_MAX:
        return False
    try:
        rounded = _FLOAT32.unpack(_FLOAT32.pack(value))[0]
    except OverflowError:  # rounds up past FLOAT32_MAX
        return False
    half, gap = 0.5 * 10.0 ** -min(decimals, 400), abs(rounded - value)
    if gap <= half or gap > half + 4 * math.ulp(value) or decimals > 400:
        return gap <= half
    return abs(Fraction(rounded) - Fraction(repr(value))) <= Fraction(1, 2 * 10**decimals)  # (at a tie)


def written_decimals(num: str) -> int:
    """Decimals a number is written with: `"12.50"` -> 2, `"3"` -> 0, `"1.5e-3"` -> 4, `"1e30"` -> 0."""
    mantissa, _, exponent = num.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    if not exponent:
        return decimals
    # An exponent of thousands of digits (a value of 0 or inf anyway) would exceed Python's int-string limit.
    digits = exponent.lstrip("+-").lstrip("0")
    if len(digits) > 12:
        return 10**12 if exponent.startswith("-") else 0
    power = int(digits or "0")
    return max(0, decimals + power if exponent.startswith("-") else decimals - power)


def splice_spans(text: str, spans: Sequence[NumberSpan], replacements: Iterable[str]) -> str:
    """`text` with each span (in order, not overlapping) replaced by the matching string; spans without a
    replacement stay as they are."""
    pieces, last = [], 0
    for span, new in zip(spans, replacements):
        pieces += [text[last : span.start], new]
        last = span.end
    pieces.append(text[last:])
    return "".join(pieces)


def splice_numbers(text: str, spans: Sequence[NumberSpan], written: Sequence[str]) -> str:
    """`splice_spans` for numbers written into `<number_token>`s, so that the text reads back as the same numbers.

    A written number gets a blank before it where it would otherwise run on from what precedes it:

    * another written number (placeholders with nothing between them): "-0.05" and "0.01" would read back as the
      one text "-0.050.01";
    * a word character or a dot ("speed<number_token>" with 5, "速度<number_token>", "at.<number_token>"): the
      scanner reads no number right after one ("speed5", "Turn3", "cam2" are identifiers).

    Nothing else gets one: after a blank, "(", ":" or "-" (a sign or a range: "-5", "10-15") the number reads back
    as written, and what follows a number ("2x", "5m/s") is never touched. A placeholder left as `<number_token>`
    needs no blank, nor does the number right after one.
    """
    written = list(written)
    for k, new in enumerate(written):
        if new == NUMBER_TOKEN:
            continue
        start = spans[k].start
        if k > 0 and start == spans[k - 1].end:
            glued = written[k - 1] != NUMBER_TOKEN
        else:
            glued = runs_on(text[:start])
        if glued:
            written[k] = " " + new
    return splice_spans(text, spans, written)


def runs_on(before: str) -> bool:
    r"""Whether a number written right after `before` would run on from it, so that it needs a blank: `before`
    ends with a character the scanner reads no number after (`(?<![\w.])` in `_ITEM_RE`), a word character
    ("speed5", "速度5", "-0.050.01") or a dot ("at.5"). The rule of `splice_numbers` (and of the data loaders)."""
    return _RUNS_ON_RE.match(before[-1:]) is not None


_RUNS_ON_RE = re.compile(r"[\w.]")


def format_number(value: float, decimals: int = 2, strip_trailing_zeros: bool = True) -> str:
    """Writes `value` with `decimals` decimals; `strip_trailing_zeros` gives "8" for 8.0 and "10.5" for 10.50."""
    if not math.isfinite(value):
        raise ValueError(f"format_number: value must be finite, got {value!r}.")
    out = f"{value:.{decimals}f}"
    if strip_trailing_zeros and "." in out:
        out = out.rstrip("0").rstrip(".")
    if out.startswith("-") and not out.strip("-0."):
        out = out[1:]  # "-0" / "-0.00" -> "0"
    return out


# ---------------------------------------------------------------------------------------------------------
# Scanner
# ---------------------------------------------------------------------------------------------------------


# A number (not preceded by a letter, digit, `_` or `.`) or a placeholder. A hyphen right after a number's unit is
# a range, not a sign (`scan`): "10m-15m", "50%-60%" are 10 and 15, 50 and 60. An exponent is no number. A `^` is an
# exponent's caret after a word character or a closing bracket (`_CARET_BASE`), with one blank between or none; the
# exponent follows it after one blank or none and an optional sign ("s^2", "x^-1", "(a+b)^2", "x ^2", "x^ -2"; a
# superscript, "m²", is no digit `\d` reads), unless a unit follows it: then the caret is an arrow or a mark and the
# number a quantity ("speed ^5 km/h", "gap^12 m", "speed ^ 5 km/h"; an exponent has no unit). A caret after anything
# else is no exponent's ("speed: ^5 km/h", "^5 m ahead"). The unit is `scan`'s to check (`_caret_marks`,
# `_spaced_power_at`), not these fixed-width look-behinds (no backtracking), which every caret needs: a text without
# one is read with `_ITEM_RE`, which has none.
_CARET_BASE = r"[\w)\]}]"
_SIGN = rf"[+\-{_MINUS}]"
# What lies between a caret's base and an exponent's number: the caret, one blank or none on each side (not both:
# `_spaced_power_at`'s), and a sign or none; or the caret, after one blank or none, and a brace (LaTeX: "x^{2}",
# "s^{-2}", "x ^{2}"), the exponent's whatever follows it (`_BRACE_LEADS`, only where a text holds "^{").
_EXPONENT_LEADS = [
    f"{_CARET_BASE}{caret}{sign}" for caret in (r"\^", r"[ \t]\^", r"\^[ \t]") for sign in ("", _SIGN)
]
_BRACE_LEADS = [f"{_CARET_BASE}{caret}{sign}" for caret in (r"\^\{", r"[ \t]\^\{") for sign in ("", _SIGN)]


def _exponent_before(leads: list[str]) -> str:
    """Look-behinds that refuse a number after any of `leads`. Each lead holds its caret within the three characters
    before the number, so where none is (most numbers, also in a text with a caret) three one-character checks pass
    it."""
    return rf"(?:(?<!\^)(?<!\^(?s:.))(?<!\^(?s:..))|{''.join(f'(?<!{lead})' for lead in leads)})"


# (The lookahead, which every number's first character passes, lets the look-behinds run only where one can start.)
_ITEM = rf"(?P<ph>{re.escape(NUMBER_TOKEN)})|(?=[+\-{_MINUS}.\d])(?<![\w.])"
_ITEM_RE = re.compile(rf"{_ITEM}(?P<num>{_NUM_CORE})")
_ITEM_CARET_RE = re.compile(rf"{_ITEM}{_exponent_before(_EXPONENT_LEADS)}(?P<num>{_NUM_CORE})")
_ITEM_BRACE_RE = re.compile(rf"{_ITEM}{_exponent_before(_EXPONENT_LEADS + _BRACE_LEADS)}(?P<num>{_NUM_CORE})")
# Where `_ITEM_BRACE_RE`'s look-behinds refuse a number (`NumberScanner._items_after_marks`).
_EXPONENT_AT_RE = re.compile("|".join(f"(?<={lead})" for lead in _EXPONENT_LEADS + _BRACE_LEADS))
# A caret that an exponent could follow, one blank or none on each side (not both, `_spaced_power_at`'s), and the
# number or placeholder after it, for `NumberScanner._caret_marks`; not after a digit: a caret after a number is its
# power's ("2^10", "110^2 m"; "10^3" is one number, `_POWER_OF_TEN_RE`).
_MARK_BASE = r"(?:[^\W\d]|[)\]}])"
_CARET_NUMBER_RE = re.compile(
    rf"\^(?:(?<={_MARK_BASE}\^)[ \t]?|(?<={_MARK_BASE}[ \t]\^))(?P<num>{_SIGN}?{re.escape(NUMBER_TOKEN)}|{_NUM_CORE})"
)

# The superscript digits and signs of an exponent written as such ("m²", "s⁻¹").
_SUPERSCRIPTS = "⁰¹²³⁴⁵⁶⁷⁸⁹⁺⁻"
# A power in superscripts: a sign and a digit ("s⁻¹", "s⁻²"), or a digit other than `¹` ("m²", "m/s³"). A lone `¹`
# (or a run from it, "¹⁰") after a unit is a footnote mark ("30 km/h¹"): a first power is never written.
_SUPERSCRIPT_POWER = "[⁺⁻][⁰¹²³⁴⁵⁶⁷⁸⁹]|[⁰²³⁴⁵⁶⁷⁸⁹]"
# A unit that ends in its power, a digit, a superscript or a brace ("m/s^2", "m/s²", "m/s2", "ms^-1", "m s⁻¹",
# "m/s^{2}"), is never refused as raised to another (`_NOT_ENDS_IN_POWER` at a unit's end): "2 m/s^2 ^ 3", "decel 3
# m/s^2^" keep "m/s^2".
_POWER_DIGITS = "0123456789" + _SUPERSCRIPTS + "}"
_NOT_ENDS_IN_POWER = rf"(?<![{_POWER_DIGITS}])"
# A caret with a blank on both sides and an exponent, written or a placeholder (`NumberScanner._spaced_power_at`).
_SPACED_CARET_RE = re.compile(rf"[ \t]\^[ \t](?:{re.escape(NUMBER_TOKEN)}|{_NUM_CORE})")
_CARET_BASE_RE = re.compile(_CARET_BASE)
# A power of ten written with a caret, glued, right after a number: `10` itself ("10^-3", "10^{-3}") or a mantissa
# and a times sign, one blank or none on each side ("2.5×10^3", "2.5 x 10^-3", "3*10^2", "1.5·10^{-2}"), for
# `NumberScanner._power_of_ten`. An exponent with a decimal part or raised again ("10^3.5", "10^2^3", "10^2³") is
# none.
_POWER_OF_TEN_RE = re.compile(
    rf"(?:[ \t]?[×x*·⋅][ \t]?(?P<ten>10))?\^(?:\{{(?P<braced>{_SIGN}?\d+)\}}|(?P<exp>{_SIGN}?\d+))"
    rf"(?![\d^{_SUPERSCRIPTS}]|\.\d)"
)

# A pair member: a placeholder or a number, also a power of ten as `NumberScanner._power_of_ten` reads one (`10` or a
# mantissa without an exponent of its own, a times sign and `10`, then the caret's exponent: "(10^3, 2)",
# "(2×10^-3, 1)"), so that the raw text is a pair as its placeholder text is.
_EXPONENT_OF_TEN = rf"\^(?:\{{{_SIGN}?\d+\}}|{_SIGN}?\d+)(?![\d^{_SUPERSCRIPTS}]|\.\d)"
_ITEM_IN_PAIR = (
    rf"(?:{re.escape(NUMBER_TOKEN)}|(?<![\w.])(?:{_SIGN}?10{_EXPONENT_OF_TEN}"
    rf"|{_SIGN}?(?:\d+(?:\.\d+)?|\.\d+)[ \t]?[×x*·⋅][ \t]?10{_EXPONENT_OF_TEN}|{_NUM_CORE}))"
)
# One whitespace run per gap (`[ \t]*(?:m\b[ \t]*)?`, not `[ \t]*(?:m\b)?[ \t]*`): two adjacent runs can split a
# long run of blanks in quadratically many ways before the match fails ("(1" followed by 100 kB of spaces).
_PAIR_GAP = r"[ \t]*(?:m\b[ \t]*)?"
_PAIR_RE = re.compile(
    rf"[(\[][ \t]*(?P<x>{_ITEM_IN_PAIR}){_PAIR_GAP},[ \t]*(?P<y>{_ITEM_IN_PAIR}){_PAIR_GAP}[)\]]"
)
# A date ends before a full stop ("On 2023-05-12.") but not before a decimal part; a clock time may have fractional
# seconds ("10:30:00.123"), an ISO date a `T` time and a `Z` or offset ("2023-05-12T10:30:00Z"). A clock time may
# also run on into letters ("12:30pm", "10:30Z", "14:05h"; its hour had been a quantity, its minutes an identifier or
# a time in hours), not into a digit or `_`.
_CLOCK = r"\d{1,2}:\d{2}(?::\d{2}(?:\.\d+)?)?"
_DATE_RE = re.compile(
    rf"(?<![\w.])(?:(?:\d{{4}}-\d{{1,2}}-\d{{1,2}}(?:T{_CLOCK}(?:Z|[+-]\d{{2}}:?\d{{2}})?)?"
    rf"|\d{{1,2}}/\d{{1,2}}/\d{{2,4}}|\d{{4}}/\d{{1,2}}/\d{{1,2}})(?!\w|\.\d)|{_CLOCK}(?![\d_]|\.\d))"
)
# A number with thousands separators ("1,050", "12,500.5"), which the scanner would read as 1 and 50; also glued to a
# unit or a word ("1,200m": it had been the distances 1 m and 200 m), not to a digit, `_` or a comma and a digit
# (before a comma that ends a clause, "Gap 1,050, then", it is one: it had been read as the numbers 1 and 50).
_THOUSANDS_RE = re.compile(r"(?<![\w.,])\d{1,3}(?:,\d{3})+(?:\.\d+)?(?![\d_]|[,.]\d)")
_PREV_WORD_RE = re.compile(r"([A-Za-z]+)[ \t]*([#:]?)[ \t]*$")
_INDEX_OF_RE = re.compile(r"([A-Za-z_]+)\s+\d+\s+of\s+$")
# The words after a count: after blanks, or a hyphen as a compound adjective writes it ("a 4-lane road", "a 3-car queue").
_NEXT_WORDS_RE = re.compile(r"(?:[ \t]+|-(?=[A-Za-z]))([A-Za-z][A-Za-z-]*)(?:[ \t]+([A-Za-z][A-Za-z-]*))?")
# Clause boundaries for a unit-less number's keyword: punctuation, unless a number starts right after it
# ("speed,12.3", "Speed:\n-2.5": the keyword is the number's), written (signed or not) or a placeholder, so that
# raw text and its placeholder text agree. A `.` is never followed by a number's start (a number is not preceded by
# a dot: in ".-3" the number is "3"), only by a digit.
_BOUNDARY_RE = re.compile(
    rf"[;!?,\n](?![+\-{_MINUS}]?\.?\d|{re.escape(NUMBER_TOKEN)})|\.(?!\d|{re.escape(NUMBER_TOKEN)})"
)
# What joins the two endpoints of a range ("30-50 km/h", "30 – 50 km/h", "30±5 km/h", "30+-5 km/h", "3 to 5 m"): the first
# endpoint takes the second's unit (`NumberScanner._share_range_units`).
_RANGE_GAP_RE = re.compile(r"[ \t]*(?:-|\u2212|\u2013|\u2014|\u00b1|\+/?[-\u2212])[ \t]*|[ \t]+to[ \t]+")
# What joins the items of a list ("72, 75, 78 km/h", "72 and 78 km/h", "1, 2, or 3 km"): the unit-less items take the
# last item's unit when they are of its kind or of none (`NumberScanner._share_range_units`).
_LIST_GAP_RE = re.compile(r"[ \t]*,[ \t]*(?:(?:and|or)[ \t]+)?|[ \t]+(?:and|or)[ \t]+")
# Sentence ends (a number's label never reaches across one) and the words of a label.
_SENTENCE_END_RE = re.compile(r"[.!?](?=\s|$)|\n")
_LABEL_WORDS_RE = re.compile(r"[A-Za-z]+")
_LABEL_MAX_WORDS = 3
# The blanks other than " " and a tab that text puts between a number and its unit, a count and its noun, a prefix and
# its index: no-break space, figure space, thin space, narrow no-break space (the SI's between a number and its
# unit). `NumberScanner.scan` reads each as " " (they had been no blank: "30\u00a0km/h" was a unit-less 30).
_BLANKS = str.maketrans(dict.fromkeys("\u00a0\u2007\u2009\u202f", " "))
_LABEL_MAX_CHARS = 48


class NumberScanner:
    """Applies a [`NumberTextConfig`] to texts. Build once (it compiles the unit and keyword tables)."""

    def __init__(self, config: NumberTextConfig | dict | None = None):
        if config is None:
            config = NumberTextConfig()
        elif isinstance(config, dict):
            config = NumberTextConfig.from_dict(config)
        self.config = config
        self.units: dict[str, tuple[str, float]] = dict(UNITS)
        for unit, (kind, factor) in config.extra_units.items():
            self.units[unit] = (kind, float(factor))
        # A rate's unit is read in any case ("KM/h", "Mph", "DEG/S"): lower-cased spelling -> the table's spelling.
        self._rates = {}
        for unit, (kind, _) in self.units.items():
            if kind in _RATE_KINDS:
                self._rates.setdefault(unit.lower(), unit)
        alternation = "|".join(
            f"(?i:{_unit_pattern(u)})" if u in self._rates else _unit_pattern(u)
            for u in sorted({*self._rates, *self.units}, key=len, reverse=True)
        )
        # A unit follows the number directly or after one space and is not the start of a longer word, nor of a
        # longer unit: not before `/` and a letter ("5 km/hr" is no "km", "5 m/sec" no "m", "5 rad/sec" no "rad";
        # a compound not in the table has no unit), nor before an exponent: a caret and a power as `_ITEM_RE` reads
        # it (a caret after a unit ending in a word character, a blank on one side of it at most, a sign and a digit
        # or a placeholder; a caret with a blank on both sides is `_attach_unit`'s) or a superscript power, "²" or
        # "⁻¹" (not "¹", a footnote mark: "30 km/h¹" is km/h): "5 s^2" is no "s", "1.5 deg/s^2" and "1.5 deg/s²" no
        # "deg/s", "5 m²" no "m" (a unit raised to a power is another unit, and without it in the table the number
        # has none). A caret that is no exponent's ("2 m ^ closing", "12 m^5 km/h": `_unit_before_mark_re`) leaves the
        # unit, and a unit that ends in its power (`_NOT_ENDS_IN_POWER`: "m/s^2", "m/s²", "ms^-2") is never refused.
        # A unit ends where a word would: not before a letter, digit or underscore, nor before a number, written
        # or a placeholder (which stands for a digit run), nor before a `+` (then any signs) and a number when
        # that `+` could be the number's sign (the unit ends in no letter, digit or `.`, as `_ITEM_RE` reads it):
        # so "5 %0" and "5 %+3" read like "<number_token> %<number_token>" (no unit), while "1 km/h+0.25" reads
        # like "<number_token> km/h+<number_token>" (after "h" the `+` is text; the unit is "km/h"). A `-` and a number
        # after a unit is a range ("10m-15m", "30 km/h-50 km/h", "50%-60%"): the unit is the first number's and
        # the hyphen no sign (`scan`). Only the first sign after the unit decides, so that the raw text and
        # its placeholder text (where a number's own sign is gone) read alike.
        placeholder = re.escape(NUMBER_TOKEN)
        power = (
            rf"{_NOT_ENDS_IN_POWER}(?:(?<=\w)(?:[ \t]?\^\{{?|\^[ \t]){_SIGN}?(?:\d|{placeholder})"
            rf"|{_SUPERSCRIPT_POWER})"
        )
        self._unit_re = re.compile(
            rf"[ \t]?(?P<unit>{alternation})"
            rf"(?![A-Za-z0-9_]|/[A-Za-z]|{power}|\.?(?:\d|{placeholder})"
            rf"|(?<![\w.])\+[+\-{_MINUS}]*\.?(?:\d|{placeholder}))"
        )
        # A unit written right after a number and raised to a power not in the table ("0.5m/s^3", "20m²", "5s ^ 2",
        # checked by `_spaced_power_at`): the number is a unit-less quantity, as with a blank between ("0.5 m/s^3"),
        # not an identifier as before an unknown word ("5kW").
        self._glued_power_re = re.compile(rf"(?:{alternation})(?:(?P<power>(?={power}))|(?=[ \t]\^[ \t]))")
        # A unit that `_unit_re` refuses before a caret and a number, for when that caret is a mark (`_caret_marks`):
        # "12 m^5 km/h" is 12 m and 5 km/h, as "12 m ^ 5 km/h" is.
        self._unit_before_mark_re = re.compile(
            rf"[ \t]?(?P<unit>{alternation}){_NOT_ENDS_IN_POWER}(?<=\w)(?=[ \t]?\^)"
        )
        # `_CARET_NUMBER_RE` before a unit's first character, for `_caret_marks` (so that the regex, not a loop over
        # its matches, passes over the carets of "m/s^2." and "x^2 = 4").
        firsts = {c for unit in self.units for c in (unit[0], unit[0].lower(), unit[0].upper())}
        self._caret_number_re = re.compile(
            rf"{_CARET_NUMBER_RE.pattern}(?=[ \t]?[{re.escape(''.join(sorted(firsts)))}])"
        )
        self._max_precision = max([config.default_precision, *config.precision.values()])
        # (the statistics it was built from, label -> its one fitted group), for `stats_group`.
        self._label_groups: tuple[dict, dict[str, str]] | None = None
        self._count_nouns = {w.lower() for w in config.count_nouns}
        self._count_stop = {w.lower() for w in config.count_stopwords}
        self._id_prefixes = {w.lower() for w in config.identifier_prefixes}
        keyword_to_kind = {}
        for kind, words in config.kind_keywords.items():
            for w in words:
                keyword_to_kind[w.lower()] = kind
        self._keyword_to_kind = keyword_to_kind
        self._min_keyword_len = min(map(len, keyword_to_kind), default=0)
        self._keyword_re = (
            re.compile(
                r"\b("
                + "|".join(re.escape(w) for w in sorted(keyword_to_kind, key=len, reverse=True))
                + r")\b",
                re.I,
            )
            if keyword_to_kind
            else None
        )

    # -- rules -------------------------------------------------------------------------------------------

    def _is_count_noun(self, word: str | None) -> bool:
        if not word:
            return False
        w = word.lower()
        return (
            w in self._count_nouns
            or (w.endswith("s") and w[:-1] in self._count_nouns)
            or (w.endswith("es") and w[:-2] in self._count_nouns)
        )

    def _keep_reason(self, text: str, s: int, e: int, num: str) -> str:
        """Why the number text[s:e] stays text, or "" when it is a quantity (units/pairs checked elsewhere)."""
        cfg = self.config
        nxt = text[e : e + 2]
        if cfg.keep_versions and nxt[:1] == "." and nxt[1:2].isdigit():
            return "version"  # 1.2.3, 0.9.10
        if s > 0:
            prev = text[s - 1]
            if cfg.keep_identifiers and prev == "#":
                return "identifier"
            if (
                cfg.keep_identifiers
                and prev == "-"
                and s > 1
                and (text[s - 2].isalpha() or text[s - 2] == "_")
            ):
                return "identifier"  # GPT-4, CAM-3
        if cfg.keep_identifiers and s > 0:
            before = text[s - 1]
            # (cheap guards first: dense number lists skip both regex searches)
            if before.isalpha() or before in " \t#:":
                m = _PREV_WORD_RE.search(text, max(0, s - 24), s)
                # Across a colon only an unsigned integer ("Lane: 2", "Frame: 120"): "Speed in current lane: 12.3",
                # "Time step: 0.5", "Turn: -12.5" end a label with the prefix word and name a quantity.
                if m and m.group(1).lower() in self._id_prefixes and (m.group(2) != ":" or num.isdigit()):
                    return "identifier"
            # The total after an index: "lane 2 of 4", "camera 3 of 6".
            if before.isspace() and num.isdigit():
                m = _INDEX_OF_RE.search(text, max(0, s - 40), s)
                if m and m.group(1).lower() in self._id_prefixes:
                    return "identifier"
        plain_int = num.isdigit()
        if (
            cfg.keep_list_markers
            and plain_int
            and nxt[:1] in (".", ")")
            and (len(nxt) < 2 or nxt[1] in " \t\n")
        ):
            # Only blanks back to the start of the line (a backward walk over them, not a rescan of the line).
            k = s
            while k > 0 and text[k - 1] != "\n" and text[k - 1].isspace():
                k -= 1
            if k == 0 or text[k - 1] == "\n":
                return "list_marker"
        if cfg.keep_counts and plain_int:
            m = _NEXT_WORDS_RE.match(text, e)
            if m and (
                self._is_count_noun(m.group(1))
                or (m.group(1).lower() not in self._count_stop and self._is_count_noun(m.group(2)))
            ):
                return "count"
        return ""

    def _keyword_kind(self, text: str, lo: int, hi: int) -> str:
        if self._keyword_re is None or hi - lo < self._min_keyword_len:
            return ""  # (no room for a keyword: skips a regex call per number in dense number lists)
        kind = ""
        for m in self._keyword_re.finditer(text, lo, hi):
            kind = self._keyword_to_kind[m.group(1).lower()]
        return kind

    # -- scanning ----------------------------------------------------------------------------------------

    def scan(self, text: str) -> list[NumberSpan]:
        """Every standalone number and every `<number_token>` in `text`, classified, in order.

        Digits inside words (`route_07`, `Town05`, `cam3`) are not standalone numbers and are not listed. A no-break
        or thin space (`_BLANKS`: "30\u00a0km/h", "5\u202fvehicles", as typeset text writes them) is read as a blank.
        """
        if not text.isascii():
            text = text.translate(_BLANKS)  # (one character for one: the spans' positions are the text's)
        protected = self._protected_spans(text)
        pairs = self._pair_positions(text)
        boundaries: list[int] | None = None  # computed on first need (a unit-less quantity)
        spans: list[NumberSpan] = []
        next_protected = 0
        skip_until = 0
        prev_end = 0
        caret = "^" in text  # (without one, no exponent, no power of ten, no mark)
        tens = caret and "10^" in text
        marks = self._caret_marks(text) if caret else None
        if marks is None:
            items = _ITEM_RE.finditer(text)  # (no caret, no exponent)
        elif not marks:
            items = (_ITEM_BRACE_RE if "^{" in text else _ITEM_CARET_RE).finditer(text)
        else:
            items = _items_after_marks(text, set(marks.values()))
        for m in items:
            s, e = m.span()
            if s < skip_until:
                continue  # inside a unit we already consumed ("^2" of m/s^2) or a protected date
            num = m.group("num")
            if num is not None and s >= 4 and text[s - 2] == "^" and self._spaced_power_at(text, s - 3):
                continue  # an exponent after a caret with a blank on both sides ("x ^ 2"; `_ITEM_RE`)
            if (
                num is not None
                and num[0] in "-" + _MINUS
                and spans
                and spans[-1].unit
                and spans[-1].unit_end == s
            ):
                s, num = s + 1, num[1:]  # a range: "50%-60%", "30 km/h-50 km/h" (the hyphen is text)
            elif (
                num is not None
                and num[0] in "-" + _MINUS
                and (text[s - 2 : s] == "+/" or text[s - 1 : s] == "+")
            ):
                # the "-" of "+/-" or "+-" (or with "−"), no sign: "30+/-5 km/h" and "30+-5 km/h" are 30 and 5 km/h, as
                # "30±5 km/h" is
                s, num = s + 1, num[1:]
            if num is None:
                span = NumberSpan(s, e, NUMBER_TOKEN, math.nan, True, "placeholder")
            else:
                # Numbers come in order, so one forward pointer finds the date around each (linear overall).
                while next_protected < len(protected) and protected[next_protected][1] <= s:
                    next_protected += 1
                # From the first digit: a sign before a date is not part of it ("at -12:30" is a time).
                digits = s + (num[0] in "+-" + _MINUS)
                in_date = next_protected < len(protected) and protected[next_protected][0] <= digits
                if in_date:
                    skip_until = protected[next_protected][1]
                power = None
                if tens and not in_date:
                    # (an exponent that would end in a date, "10^1/2/2024", is none)
                    limit = protected[next_protected][0] if next_protected < len(protected) else len(text)
                    power = self._power_of_ten(text, num, e, limit)
                if power is None:
                    span = self._number_span(num, s, e, protected[next_protected][2] if in_date else "")
                else:
                    e_notation, e = power
                    skip_until = max(skip_until, e)  # (the "10" and the exponent after a mantissa)
                    span = self._number_span(e_notation, s, e, "")
                    span.text = num = text[s:e]
            skip_until = max(skip_until, self._attach_unit(text, span, num, marks))
            pair = pairs.get(s)
            if num is not None and not span.reason:
                # A pair member or a unit makes it a physical quantity, whatever precedes it.
                quantity = pair is not None or span.unit
                span.reason = "quantity" if quantity else self._keep_reason(text, s, e, num) or "quantity"
            if span.reason in ("quantity", "placeholder"):
                span.is_quantity = True
                if pair is not None:
                    span.kind = "coordinate"
                    span.pair_index, span.pair_role = pair
                elif span.unit:
                    span.kind = self.unit_spec(span.unit)[0]
                else:
                    if boundaries is None and self._keyword_re is not None:
                        boundaries = [b.start() for b in _BOUNDARY_RE.finditer(text)]
                    span.kind = self._scalar_kind(text, prev_end, s, boundaries)
            spans.append(span)
            prev_end = span.unit_end
        self._share_range_units(text, spans)
        if pairs:
            _renumber_pairs(spans)
        _set_labels(text, spans)
        return spans

    def _share_range_units(self, text: str, spans: list[NumberSpan]) -> None:
        """A unit-less quantity joined by a range connector (`-`, en/em dash, `±`, `+/-`, ` to `) to a quantity with
        a unit takes that unit and its kind: "30-50 km/h", "1 to 2 km", "30±5 km/h" are two speeds / distances in
        km/h / km (the first endpoint had kept no unit, so `convert_units` left it unconverted). So does an item of
        a list (", ", " and ", " or ", ", and ") ended by a quantity with a unit, when it has that unit's kind (by a
        keyword) or none: "Speed history: 72, 75, 78 km/h" is three speeds in km/h (the middle ones had been
        scalars, and with `convert_units` the first two stayed in km/h beside the last in m/s), while in "Speed
        20, 30 m ahead" the speed keeps its kind. Right to left, so that "10-20-30 m" gives all three the unit."""
        for k in range(len(spans) - 2, -1, -1):
            a, b = spans[k], spans[k + 1]
            if (
                a.is_quantity
                and not a.unit
                and a.kind != "coordinate"
                and b.is_quantity
                and b.unit
                and b.kind != "coordinate"
                and (
                    _RANGE_GAP_RE.fullmatch(text, a.end, b.start)
                    or (a.kind in ("scalar", b.kind) and _LIST_GAP_RE.fullmatch(text, a.end, b.start))
                )
            ):
                a.unit, a.kind = b.unit, b.kind

    def _protected_spans(self, text: str) -> list[tuple[int, int, str]]:
        """The dates and clock times of `text` and its numbers with thousands separators (kept as text), as
        `(start, end, reason)` in order; no dates without a `-`, `/` or `:`, no thousands without a `,`."""
        spans = []
        if self.config.keep_dates and ("-" in text or "/" in text or ":" in text):
            spans = [(*m.span(), "date") for m in _DATE_RE.finditer(text)]
        if self.config.keep_thousands and "," in text:
            thousands = [m.span() for m in _THOUSANDS_RE.finditer(text)]
            if thousands:
                # Not inside brackets: "(1,200)" and "[100,200]" are pairs and lists of numbers.
                opens = [m.start() for m in re.finditer(r"[(\[]", text)]
                closes = [m.start() for m in re.finditer(r"[)\]]", text)]
                extra = []
                for a, b in thousands:
                    k = bisect.bisect_left(opens, a) - 1  # the last bracket opened before it
                    j = bisect.bisect_left(closes, a) - 1  # the last one closed before it
                    if k >= 0 and (j < 0 or closes[j] < opens[k]):
                        continue  # inside brackets
                    extra.append((a, b, "thousands"))
                if extra:
                    merged = sorted(spans + extra)
                    spans = [merged[0]]
                    for sp in merged[1:]:
                        if sp[0] >= spans[-1][1]:  # (a date wins where the two overlap)
                            spans.append(sp)
        return spans

    def _pair_positions(self, text: str) -> dict[int, tuple[int, int]]:
        """Start of each bracketed (x, y) member -> (pair index, 0 for x / 1 for y)."""
        pairs: dict[int, tuple[int, int]] = {}
        if self.config.detect_pairs and ("(" in text or "[" in text):
            for i, m in enumerate(_PAIR_RE.finditer(text)):
                pairs[m.start("x")] = (i, 0)
                pairs[m.start("y")] = (i, 1)
        return pairs

    def _number_span(self, num: str, s: int, e: int, reason: str) -> NumberSpan:
        """The span of the number `num` at text[s:e]; `"inexact"` when the float32 number path would change it."""
        value = float(num.replace(_MINUS, "-"))
        if (
            not reason
            and not (len(num) <= 7 and num.isdigit())  # (fast path: such integers are exact)
            and not float32_holds(value, min(written_decimals(num), self._max_precision))
        ):
            reason = "inexact"  # ids, timestamps, 1e39: the float32 number path would change them
        return NumberSpan(s, e, num, value, False, reason)

    @staticmethod
    def _power_of_ten(text: str, num: str, e: int, limit: int) -> tuple[str, int] | None:
        """The number `num` that ends at `e` as the start of a power of ten (`_POWER_OF_TEN_RE`: `num` is `10`, or the
        mantissa, without an exponent of its own, before a times sign and `10`) that ends by `limit`: `(the number in
        e-notation, its end)`, "10^-3" -> "1e-3", "-2.5×10^{3}" -> "-2.5e3", so that it reads as "1e-3" and "-2.5e3"
        do."""
        m = _POWER_OF_TEN_RE.match(text, e)
        if m is None or m.end() > limit:
            return None
        if m.group("ten") is None:
            if num.lstrip("+-" + _MINUS) != "10":
                return None  # "2^10" is a power of 2, "110^2" no power of ten
            mantissa = num[:-2] + "1"  # (its sign kept)
        elif "e" in num or "E" in num:
            return None
        else:
            mantissa = num
        return f"{mantissa}e{(m.group('braced') or m.group('exp')).replace(_MINUS, '-')}", m.end()

    def _attach_unit(self, text: str, span: NumberSpan, num: str | None, marks: dict[int, int] | None) -> int:
        """Sets `span.unit` / `unit_end` from the unit right after it; returns the unit's end (0 without one).

        A number glued to a letter or `_` without a unit (3D, 2nd, 7B) is an identifier, unless that is a unit raised
        to a power ("20m²", "0.5m/s^3": a unit-less quantity, as "20 m²"). A unit before a caret that is a mark
        (`marks`, see `_caret_marks`), not an exponent's, is the number's ("12 m^5 km/h").
        """
        e = span.end
        um = self._unit_re.match(text, e)
        if um is None and marks:
            um = self._unit_before_mark_re.match(text, e)
            if um is not None and um.end() + (text[um.end()] != "^") not in marks:
                um = None
        if um is not None and not (
            text[um.end() + 1 : um.end() + 2] == "^" and self._unit_spaced_power_at(text, um.end())
        ):
            span.unit = um.group("unit")
            span.unit_end = um.end()
            return um.end()
        span.unit_end = e
        if num is not None and e < len(text) and (text[e].isalnum() or text[e] == "_"):
            gm = self._glued_power_re.match(text, e)
            if gm is None or (gm.group("power") is None and not self._unit_spaced_power_at(text, gm.end())):
                span.reason = span.reason or "identifier"
        return 0

    def _caret_marks(self, text: str) -> dict[int, int]:
        """The carets of `text` that an exponent could follow (one blank or none on each side, after a letter or a
        closing bracket, see `_EXPONENT_LEADS` and `_MARK_BASE`) but that a number or placeholder with a unit follows:
        such a caret is an arrow or a mark and its number a quantity ("speed ^5 km/h", "gap^12 m", "12 m^<number_token>
        km/h"; an exponent has no unit, as in "x^2" and "m/s^2"). Each caret's position -> its number's start."""
        marks: dict[int, int] = {}
        if self._caret_number_re.search(text) is None:
            return marks  # (the common case: "m/s^2.", "x^2 = 4")
        for m in self._caret_number_re.finditer(text):
            um = self._unit_re.match(text, m.end())
            # (as `_attach_unit` reads it: "x^-3 mph ^ 2" has no unit, its "mph" raised to a power)
            if um is not None and not (
                text[um.end() + 1 : um.end() + 2] == "^" and self._unit_spaced_power_at(text, um.end())
            ):
                marks[m.start()] = m.start("num")
        return marks

    def _unit_spaced_power_at(self, text: str, p: int) -> bool:
        """`_spaced_power_at` after a unit ending at `p` that does not end in its power ("2 m/s^2 ^ 3" keeps m/s^2)."""
        return text[p - 1] not in _POWER_DIGITS and self._spaced_power_at(text, p)

    def _spaced_power_at(self, text: str, p: int) -> bool:
        """Whether `p` starts a power written with a blank on both sides of its caret: the caret after a word
        character or a closing bracket, then a number or a placeholder without a unit ("x ^ 2", "deg/s ^ 2",
        "deg/s ^ <number_token>"). With a unit, "speed ^ 5 km/h", the caret is an arrow and the number a quantity."""
        m = _SPACED_CARET_RE.match(text, p)
        if m is None or p == 0 or not _CARET_BASE_RE.match(text, p - 1):
            return False
        return self._unit_re.match(text, m.end()) is None

    def _scalar_kind(self, text: str, lo: int, s: int, boundaries: list[int] | None) -> str:
        """The kind of a unit-less quantity at `s`: the last keyword since `lo` (the previous number's end) and
        within its clause (`boundaries`), else `"scalar"`."""
        if self._keyword_re is not None:
            k = bisect.bisect_left(boundaries, s) - 1
            if k >= 0 and boundaries[k] >= lo:
                lo = boundaries[k]
        return self._keyword_kind(text, lo, s) or "scalar"

    def stat_key(self, span: NumberSpan) -> str:
        """The statistics group of a quantity: its kind, then `.x`/`.y` for a pair axis, then `@label`."""
        groups = self.config.normalization_groups
        key = span.kind
        if groups == "kind":
            return key
        if span.pair_role >= 0:
            key += ".x" if span.pair_role == 0 else ".y"
        if groups == "context" and span.label:
            key += "@" + span.label
        return key

    @staticmethod
    def _most_specific(table: dict, key: str):
        # Most specific first: "coordinate.y@waypoints" -> "coordinate.y" -> "coordinate".
        axis_key = key.split("@", 1)[0]
        return table.get(key) or table.get(axis_key) or table.get(axis_key.split(".", 1)[0])

    def stats_group(self, key: str) -> str:
        """The statistics group that the `stat_key` `key` uses.

        `key` itself when fitted. A scalar `kind@label` never fitted whose label was fitted with exactly one
        group uses that group: in a generated "Speed: <number_token> degrees" the number head produced the value
        after "Speed:", before the unit was written, so the value is a speed in speed@speed's space, not an
        angle. A pair member keeps its own fallback (the pair, not the label, says it is a coordinate: a
        generated "Acceleration: (<number_token>, <number_token>)" is no acceleration). Otherwise its axis
        group, then its kind (as `_most_specific`).
        """
        stats = self.config.normalization_stats
        if key in stats:
            return key
        kind_axis, _, label = key.partition("@")
        if not label or "." in kind_axis:
            return key
        # Built on first need, and again when the statistics are replaced.
        if self._label_groups is None or self._label_groups[0] is not stats:
            by_label: dict[str, list[str]] = {}
            for group in stats:
                if "@" in group:
                    by_label.setdefault(group.split("@", 1)[1], []).append(group)
            one_group = {lab: groups[0] for lab, groups in by_label.items() if len(groups) == 1}
            self._label_groups = (stats, one_group)
        return self._label_groups[1].get(label, key)

    def _lookup(self, key: str) -> tuple[dict[str, float] | None, str | None]:
        """`(statistics, transform)` of the `stat_key` `key`: those of its `stats_group`, most specific first."""
        group = self.stats_group(key)
        stats = self._most_specific(self.config.normalization_stats, group)
        transforms = self.config.normalization_transforms
        if stats is None or not transforms:
            return stats, None
        transform = self._most_specific(transforms, group)
        if transform is not None and "scale" not in stats:
            raise ValueError(
                f"NumberScanner: normalization_transforms asks {transform!r} for {group!r}, but its statistics "
                f"have no median / scale (fitted before transforms existed); run fit_normalization again."
            )
        return stats, transform

    # -- conversions -------------------------------------------------------------------------------------

    def unit_spec(self, unit: str) -> tuple[str, float]:
        """`(kind, factor to canonical)` of a unit as a span holds it (as written: "KM/h" is the table's "km/h", "ms^−1"
        its "ms^-1", `_unit_pattern`)."""
        spec = self.units.get(unit)
        if spec is not None:
            return spec
        table = self._rates.get(unit.lower())
        if table is None:
            plain = _table_spelling(unit)
            table = plain if plain in self.units else self._rates[plain.lower()]
        return self.units[table]

    def to_canonical(self, value: float, unit: str) -> float:
        if not self.config.convert_units or not unit:
            return value
        return value * self.unit_spec(unit)[1]

    def from_canonical(self, value: float, unit: str) -> float:
        if not self.config.convert_units or not unit:
            return value
        return value / self.unit_spec(unit)[1]

    def normalize(self, value: float, kind: str) -> float:
        """Written (canonical) value -> model space; `kind` is a kind or a `stat_key` group."""
        method = self.config.normalization
        if method == "raw":
            return value
        if method == "symlog":
            return math.copysign(math.log1p(abs(value)), value)
        stats, transform = self._lookup(kind)
        if stats is None:
            return value
        if method == "zscore":
            if transform == "asinh":
                return math.asinh((value - stats["median"]) / stats["scale"])
            return (value - stats["mean"]) / (stats["std"] or 1.0)
        return (value - stats["min"]) / ((stats["max"] - stats["min"]) or 1.0)

    def denormalize(self, value: float, kind: str) -> float:
        """Model space -> written (canonical) value; `kind` is a kind or a `stat_key` group."""
        method = self.config.normalization
        if method == "raw":
            return value
        if method == "symlog":
            if not abs(value) <= _SYMLOG_MAX:
                raise ValueError(
                    f"NumberScanner.denormalize: model-space value {value!r} ({kind!r}) is beyond symlog's float32 "
                    f"range (|value| <= {_SYMLOG_MAX:.2f}, i.e. {FLOAT32_MAX:.4g}); the number head's output is out "
                    f"of range."
                )
            return math.copysign(math.expm1(abs(value)), value)
        stats, transform = self._lookup(kind)
        if stats is None:
            return value
        if method == "zscore":
            if transform == "asinh":
                limit = _float32_up(math.asinh(FLOAT32_MAX / stats["scale"]))
                if math.isnan(value):
                    return value  # no number, as for the other methods
                if not abs(value) <= limit:
                    raise ValueError(
                        f"NumberScanner.denormalize: model-space value {value!r} ({kind!r}, asinh) is beyond the "
                        f"float32 range (|value| <= {limit:.2f}); the number head's output is out of range."
                    )
                return math.sinh(value) * stats["scale"] + stats["median"]
            return value * (stats["std"] or 1.0) + stats["mean"]
        return value * ((stats["max"] - stats["min"]) or 1.0) + stats["min"]

    def encode_value(self, value: float, span: NumberSpan) -> float:
        """Written value -> model space (canonical unit if configured, then normalised by kind)."""
        return self.normalize(self.to_canonical(value, span.unit), self.stat_key(span))

    def decode_value(self, model_value: float, span: NumberSpan) -> float:
        """Model space -> value in the unit written after the placeholder."""
        return self.from_canonical(self.denormalize(model_value, self.stat_key(span)), span.unit)

    def precision(self, kind: str) -> int:
        return self.config.precision.get(kind, self.config.default_precision)

    def format(self, value: float, kind: str) -> str:
        return format_number(value, self.precision(kind), self.config.strip_trailing_zeros)

    # -- text <-> (placeholder text, values) --------------------------------------------------------------

    def replace(
        self, text: str, to_placeholder: bool = True, spans: list[NumberSpan] | None = None
    ) -> tuple[str, list[float], list[NumberSpan]]:
        """Rewrites the quantities of a raw `text`.

        Returns `(new_text, values, spans)` where `spans` are the quantity spans (in the original text) in order.
        With `to_placeholder=True` each quantity becomes `<number_token>` and `values` holds its model-space
        value; with `False` each quantity is rewritten as decode would write it (the `text` arm) and `values`
        is empty. Numbers that are not quantities are left untouched. `spans`: the quantity spans of `text`, when
        already scanned.
        """
        if spans is None:
            spans = [sp for sp in self.scan(text) if sp.reason == "quantity"]
        if not spans:
            return text, [], spans
        if to_placeholder:
            values = [self.encode_value(sp.value, sp) for sp in spans]
            return splice_spans(text, spans, [NUMBER_TOKEN] * len(spans)), values, spans
        return splice_spans(text, spans, [self.format_as_decoded(sp.value, sp) for sp in spans]), [], spans

    def format_as_decoded(self, value: float, span: NumberSpan) -> str:
        """`value` (written unit) as decode would write it: through model space, as float32 (the model's number path:
        a perfect prediction is the float32 value), and back, so that the `text` arm sees exactly the text that
        decoding a perfect prediction gives (at a rounding tie of the precision the two differ: "0.005 m" decodes
        from float32 as "0", float64 gave "0.01")."""
        model_value = self.encode_value(value, span)
        if (
            abs(model_value) <= FLOAT32_MAX
        ):  # (beyond, the number path refuses it; the text is written as before)
            try:
                model_value = _FLOAT32.unpack(_FLOAT32.pack(model_value))[0]
            except OverflowError:  # rounds up past FLOAT32_MAX
                pass
        return self.format(self.decode_value(model_value, span), span.kind)

    def placeholder_spans(self, text: str) -> list[NumberSpan]:
        """The `<number_token>` spans of a placeholder text, with kind, unit and pair inferred from context."""
        if NUMBER_TOKEN not in text:
            return []
        return [sp for sp in self.scan(text) if sp.reason == "placeholder"]

    def fill(self, text: str, model_values: Sequence[float], spans: list[NumberSpan] | None = None) -> str:
        """Writes `model_values` (model space) into the `<number_token>`s of `text`, at per-kind precision.

        Extra placeholders without a value stay `<number_token>`; extra values are ignored. A number that would run
        on from what precedes it gets a blank before it (`splice_numbers`): two numbers written side by side
        (`<number_token><number_token>`, nothing generated between them; "-0.05" and "0.01" would read back as the
        one text "-0.050.01"), and a number right after a word character ("speed<number_token>" is "speed 5", since
        the scanner does not read the number of "speed5").
        """
        if spans is None:
            spans = self.placeholder_spans(text)
        if not spans:
            return text
        return splice_numbers(
            text, spans, [self._write(v, sp) for sp, v in zip(spans, map(float, model_values))]
        )

    def read_value(self, model_value: float, span: NumberSpan, canonical: bool = False) -> float:
        """`decode_value` (or the canonical value) for a model output, NaN where it cannot be read: a NaN / inf
        value, one beyond what its normalisation decodes to a float32 (symlog beyond +-88.72, zscore+asinh), a
        result that is not finite. Decode writes `<number_token>` exactly there, `postprocess_numbers` gives NaN."""
        if not math.isfinite(model_value):
            return math.nan
        try:
            value = self.denormalize(model_value, self.stat_key(span))
        except ValueError:  # (an out-of-range head output: shown unread instead of the whole decode failing)
            return math.nan
        if not canonical:
            value = self.from_canonical(value, span.unit)
        return value if math.isfinite(value) else math.nan

    def _write(self, model_value: float, span: NumberSpan) -> str:
        """One value's text; `<number_token>` where `read_value` is NaN."""
        value = self.read_value(model_value, span)
        return NUMBER_TOKEN if math.isnan(value) else self.format(value, span.kind)

    # -- normalisation fitting ---------------------------------------------------------------------------

    def fit_normalization(
        self, texts: Iterable[str | tuple[str, Sequence[float]]]
    ) -> dict[str, dict[str, float]]:
        """Per-group mean/std/min/max/median/scale of the quantities in `texts` (canonical units when
        `convert_units`); `scale` is the robust one that `normalization_transforms` use.

        An item is a raw text, or a `(placeholder_text, values)` pair for pre-placeholdered data (the kinds then
        come from each `<number_token>`'s context); a raw text holding `<number_token>` is refused (it has nothing to
        fit). Stores the statistics in `config.normalization_stats`.
        """
        acc: dict[str, list[float]] = {}

        def add(sp: NumberSpan, value: float) -> None:
            acc.setdefault(sp.kind, []).append(value)
            key = self.stat_key(sp)
            if key != sp.kind:
                acc.setdefault(key, []).append(value)

        for i, item in enumerate(texts):
            if isinstance(item, str):
                if NUMBER_TOKEN in item:
                    raise ValueError(
                        f"fit_normalization: text {i} holds {NUMBER_TOKEN} but no values; give pre-placeholdered "
                        f"data as (text, values) pairs."
                    )
                for sp in self.scan(item):
                    if sp.reason == "quantity":
                        add(sp, self.to_canonical(sp.value, sp.unit))
            else:
                text, values = item
                for sp, v in zip(self.placeholder_spans(text), values):
                    add(sp, self.to_canonical(float(v), sp.unit))
        stats = {}
        for kind, vals in sorted(acc.items()):
            if kind not in KINDS and len(vals) < self.config.min_group_count:
                continue  # too few for its own statistics: its kind's are used
            n = len(vals)
            # Finite float32 values keep every sum below finite (no `mean=inf`, no OverflowError in `var`).
            bad = next((v for v in vals if not abs(v) <= FLOAT32_MAX), None)
            if bad is not None:
                raise ValueError(
                    f"fit_normalization: a {kind!r} value {bad!r} is not a finite float32 (|value| <= "
                    f"{FLOAT32_MAX:.4g}); the number path cannot hold it."
                )
            mean = sum(vals) / n
            # A spread at float rounding level is no spread: ten 0.1s have a float mean of 0.09999999999999999
            # and a std of 1.4e-17, which would send 0.2 to 7e15. Such a group gets scale 1 (values - mean).
            rounding = 1e-9 * max(abs(v) for v in vals)
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / n)
            std = std if std > rounding else 1.0
            median = statistics.median(vals)
            mad = statistics.median(abs(v - median) for v in vals)
            mad = mad if mad > rounding else 0.0
            stats[kind] = {
                "mean": mean,
                "std": std,
                "min": min(vals),
                "max": max(vals),
                "count": n,
                "median": median,
                "scale": 1.4826 * mad or std,  # robust scale (normalization_transforms)
            }
        self.config.normalization_stats = stats
        return stats


def _unit_pattern(unit: str) -> str:
    """`unit` as the unit regex reads it: its caret exponent may be written in braces (LaTeX: "m/s^{2}", "m s^{-2}"
    are "m/s^2", "m s^-2"), a minus in it may be the typeset one, U+2212 ("ms^−1" is "ms^-1"), as a number's may
    (`_SIGN`), and its slash may have a blank on either side or both ("m / s", "km /h" are "m/s", "km/h")."""

    def exponent(m: re.Match) -> str:
        power = (rf"[\-{_MINUS}]" if m.group(1) else "") + m.group(2)
        return rf"\^(?:{power}|\{{{power}\}})"

    return re.sub(r"\\\^(\\-)?(\d+)", exponent, re.escape(unit)).replace("/", r"[ \t]?/[ \t]?")


def _table_spelling(unit: str) -> str:
    """The spelling in the unit table of a unit read by `_unit_pattern`: "ms^−1" -> "ms^-1", "m/s^{2}" -> "m/s^2",
    "m / s" -> "m/s"."""
    if "/" in unit:
        unit = re.sub(r"[ \t]?/[ \t]?", "/", unit)
    if "{" in unit:
        unit = re.sub(r"\^\{([^{}]*)\}", r"^\1", unit)
    return unit.replace("^" + _MINUS, "^-")


def _items_after_marks(text: str, marked: set[int]):
    """`_ITEM_BRACE_RE.finditer(text)`, but for the numbers starting at `marked` (after a caret that is a mark, see
    `NumberScanner._caret_marks`), which its look-behinds (`_EXPONENT_AT_RE`) would refuse: as they do, a refused number
    is looked for again from the next character on ("x^-2": "-2", then "2")."""
    pos = 0
    while (m := _ITEM_RE.search(text, pos)) is not None:
        if m.group("num") is not None and m.start() not in marked and _EXPONENT_AT_RE.match(text, m.start()):
            pos = m.start() + 1
            continue
        yield m
        pos = m.end()


def _word_before(text: str, pos: int) -> str:
    """The ASCII word right before `pos` (blanks skipped), lower-cased; a backward walk, no regex rescans."""
    end = pos
    while end > 0 and text[end - 1] in " \t":
        end -= 1
    start = end
    while (
        start > 0
        and end - start < _LABEL_MAX_CHARS
        and text[start - 1].isascii()
        and text[start - 1].isalpha()
    ):
        start -= 1
    return text[start:end].lower()


def _renumber_pairs(spans: list[NumberSpan]) -> None:
    """Renumber pairs so that only complete quantity pairs count, 0, 1, 2, ... in order; lone members lose theirs."""
    members: dict[int, list[NumberSpan]] = {}
    for sp in spans:
        if sp.pair_index >= 0:
            members.setdefault(sp.pair_index, []).append(sp)
    new_index = 0
    for idx in sorted(members):
        group = members[idx]
        if len(group) == 2:
            for sp in group:
                sp.pair_index = new_index
            new_index += 1
        else:
            for sp in group:
                sp.pair_index = sp.pair_role = -1


def _set_labels(text: str, spans: list[NumberSpan]) -> None:
    """Sets `label` on the quantity spans: the last words before the nearest `:` in the same sentence, else the
    word right before the number ("offset 0.4 m" -> "offset"), so that a quantity named in running text does not
    share the statistics of every other number of its kind (an offset of centimetres with gaps of tens of m).

    The label window reads each quantity between the sentence start and the colon as one blank, whether it is
    written (`5.31`, `1e3`) or a placeholder: "Speed: 5.31, Turning angle: -2.5" and "Speed: <number_token>,
    Turning angle: <number_token>" give the second number the same label ("speed turning angle"), so decoding
    de-normalises it with the statistics it was encoded with (the placeholder's letters, or an exponent's `e`,
    would otherwise enter the label, and the written digits would shift the window's character limit)."""
    colons = [m.start() for m in re.finditer(":", text)]
    ends = [m.start() for m in _SENTENCE_END_RE.finditer(text)]
    quantities = [sp for sp in spans if sp.is_quantity]
    starts = [sp.start for sp in quantities]
    by_colon: dict[int, str] = {}  # (numbers after one colon share its label)
    for sp in quantities:
        c = bisect.bisect_left(colons, sp.start) - 1
        e = bisect.bisect_left(ends, sp.start) - 1
        if c < 0 or (e >= 0 and ends[e] > colons[c]):  # no colon in this sentence: the word before the number
            sp.label = _word_before(text, sp.start)
            continue
        colon = colons[c]
        if colon not in by_colon:
            lo = ends[e] + 1 if e >= 0 else 0
            by_colon[colon] = _label_before(
                text, lo, colon, quantities, bisect.bisect_left(starts, colon) - 1
            )
        sp.label = by_colon[colon]


def _label_before(text: str, lo: int, colon: int, quantities: list[NumberSpan], k: int) -> str:
    """The last `_LABEL_MAX_WORDS` words of the `_LABEL_MAX_CHARS` characters before `colon` (not before `lo`),
    each quantity among them (`quantities[k]` the last one before the colon) read as one blank."""
    pieces, pos, budget = [], colon, _LABEL_MAX_CHARS
    while pos > lo and budget > 0:
        start = max(lo, pos - budget, quantities[k].end if k >= 0 else lo)
        pieces.append(text[start:pos])
        budget -= pos - start
        pos = start
        if k >= 0 and pos == quantities[k].end and pos > lo and budget > 0:
            pieces.append(" ")
            budget -= 1
            pos = quantities[k].start
            k -= 1
    words = _LABEL_WORDS_RE.findall("".join(reversed(pieces)))[-_LABEL_MAX_WORDS:]
    return " ".join(words).lower()


def extract_numbers(text: str, config: NumberTextConfig | dict | None = None) -> list[NumberSpan]:
    """Every standalone number in `text` with its classification (see [`NumberScanner.scan`])."""
    return NumberScanner(config).scan(text)


def replace_numbers(
    text: str, config: NumberTextConfig | dict | None = None
) -> tuple[str, list[float], list[NumberSpan]]:
    """`text` with its quantities replaced by `<number_token>`, their model-space values and their spans."""
    return NumberScanner(config).replace(text)


__all__ = [
    "CANONICAL_UNITS",
    "KINDS",
    "NORMALIZATIONS",
    "NORMALIZATION_GROUPS",
    "NUMBER_SCANNER_VERSION",
    "NUMBER_TOKEN",
    "UNITS",
    "NumberScanner",
    "NumberSpan",
    "NumberTextConfig",
    "extract_numbers",
    "add_special_token",
    "format_number",
    "runs_on",
    "splice_numbers",
    "splice_spans",
    "parse_number",
    "replace_numbers",
]
