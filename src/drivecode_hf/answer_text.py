"""The patterns of answer text that the data loaders (`data.loaders`, reading a dataset's reference answers into
targets) and evaluation (`evaluation.answers`, reading answers back) share, so that both read a number, an
`(x, y)` pair, an OmniDrive trajectory and a value stated in free text ("the speed is 5.31") alike, units included.

The standard library and the processor's unit table (`UNITS`, so that an answer's "km/h" reads as the processor
reads it) only: nothing of `evaluation`, so that `data.loaders` imports nothing of it. The answer format itself
(labels, `format_answer` / `parse_answer`) is `evaluation.answers`'s.
"""

from __future__ import annotations

import math
import re

from .models.drivecode.number_text_drivecode import UNITS

__all__ = [
    "ANGLE_WORDS",
    "FIELD_UNITS",
    "FREE_TEXT_WORDS",
    "NUM",
    "PAIR_RE",
    "PT_RE",
    "RUNS_ON_RE",
    "SCALAR_RE",
    "SCALAR_WHOLE_RE",
    "number_after",
    "unit_key",
]

# A plain decimal number, optionally signed, optionally in exponent form ("3", "3.0", "-.5", "3e0").
NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
# One waypoint, "(x, y)".
PAIR_RE = re.compile(rf"\(\s*({NUM})\s*,\s*({NUM})\s*\)")
# OmniDrive's trajectory, "[PT, (x1, y1), ..., (x6, y6)]"; the group is the text between "PT," and "]".
PT_RE = re.compile(r"\[\s*PT\s*,([^\]]*)\]")
# The words a free-text answer names the steering angle with ("the turning angle is -2.5"; BDD-X's course), not
# the idiom "of course".
ANGLE_WORDS = r"(?:turning\s+angle|(?<!\bof\s)course|steering(?:\s+angle)?|angle)"
# Each field's words in free text, matched as whole words (not "speeding", "speedometer", "triangle").
FREE_TEXT_WORDS = {"speed": r"speed", "steer": ANGLE_WORDS}

# A number (`NUM`) that ends there: not cut off by the end of the text (a truncated answer) nor running on into
# ".5" or ",234" (garbled).
_END = r"(?=[^\d])(?!\.\d)(?!,\d)"
# The units a scalar field may be written in -> the factor to the answer's unit (m/s, degrees, m/s^2): the
# processor's own table (`UNITS`) for the field's kind, so that both read an answer alike; compared lower-cased and
# without blanks ("KM / h" is "km/h").
_FIELD_KINDS = {"speed": "speed", "steer": "angle", "accel": "acceleration"}
_KEY = re.compile(r"\s+")
FIELD_UNITS = {
    name: {_KEY.sub("", unit.lower()): factor for unit, (kind, factor) in UNITS.items() if kind == field_kind}
    for name, field_kind in _FIELD_KINDS.items()
}
# Every unit of the table -> its kind (a free-text number in another kind's unit is another quantity).
_UNIT_KINDS = {_KEY.sub("", unit.lower()): kind for unit, (kind, _) in UNITS.items()}
# A unit the one-word pattern reads whole: letters, "/", "^", "°" and a square ("km / h", "m/s^2", "m/s²", "m/s2").
_ONE_WORD_UNIT = r"[a-z°/^²]+(?:\s*/\s*[a-z]+)?(?:\s*(?:\^\s*2|²)|(?<=[s^])2)?"
# The units of several words ("miles per hour") and those the one-word pattern would cut short ("ms-1", "ms^-1",
# "ms⁻¹", "m·s⁻¹": it read "ms" and then a number, or milliseconds), tried before it, longest first.
_WHOLE_UNITS = "|".join(
    sorted(
        (
            re.escape(u)
            for u, (k, _) in UNITS.items()
            if k in _FIELD_KINDS.values() and (" " in u or not re.fullmatch(_ONE_WORD_UNIT, u, re.IGNORECASE))
        ),
        key=len,
        reverse=True,
    )
)
_UNIT = rf"((?:{_WHOLE_UNITS})\b|{_ONE_WORD_UNIT})?"
# A number and the word after it (its unit, if the table lists it).
SCALAR_RE = re.compile(rf"\s*({NUM}){_END}\s*{_UNIT}", re.IGNORECASE)
# The same where the text is known to be whole (a reference answer, or one that ended with end-of-sequence): a
# number may end the text ("Speed: 5.31, Turning angle: -2.5").
SCALAR_WHOLE_RE = re.compile(rf"\s*({NUM})(?:{_END}|\Z)\s*{_UNIT}", re.IGNORECASE)
# What may not follow a scalar (and its unit): another number, glued on by a unit ("2x5", "23.41 m/s5"), by a
# digit-group mark ("1_000", "1'000"), as a range ("5-6 km/h", "5 to" is words) or a power of ten ("2.3×10^1",
# "2.3 * 10"): the scalar read alone would be a wrong number ("5-6 km/h" had read 5 m/s).
RUNS_ON_RE = re.compile(r"[_'’\-–]?\s*(?:[x×*·]\s*)?\d", re.IGNORECASE)

# The text between a free-text field's word and its number: at most 40 characters, no other number, within the
# clause (no ".", ",", ";", "!", "?": "the speed is five, 3 cars ahead" is no speed of 3) and no limit ("the speed
# limit of 25 mph", "its speed is below the limit of 25": another speed than the car's).
_WINDOW = r"(?:(?!limit)[^0-9+\-.,;!?]){0,40}?"


def unit_key(unit: str | None) -> str:
    """A unit as the tables hold it: lower-cased, without blanks ("KM / h" -> "km/h")."""
    return _KEY.sub("", (unit or "").lower())


def number_after(name: str, text: str, complete: bool = True) -> float | None:
    """Field `name` (`speed` or `steer`) stated in free text, in the field's unit (m/s, degrees), or None.

    How a reference answer without labels states a value ("the speed is 5.31", "a turning angle of 0.1 rad"): the
    first number after the field's word (`FREE_TEXT_WORDS`, a whole word, any case) within 40 characters of it in
    the same clause, with no other number or a limit between ("the speed limit is 25" is no speed). Its unit is
    read as `parse_answer` reads a labelled field's ("20 km/h" is 5.56 m/s, "0.1 rad" 5.73 degrees; a word that
    is no unit, "5.31 and", is the field's unit). None, a field that cannot be read rather than a wrong number,
    when that number runs on into another ("5-6 km/h", "1_000", "1,234", "2.3×10^1"), is not finite, or is in a
    unit of another kind ("speed ... 5 m", "2 seconds": in free text the number near the word may be another
    quantity); with `complete=False` also when the number, or a word after it that is no unit of the field, ends
    the text (it may have been cut off: "20 km" of "20 km/h"), as `parse_answer` reads it.
    """
    if name not in FREE_TEXT_WORDS:
        raise ValueError(f"number_after: name must be one of {list(FREE_TEXT_WORDS)}, got {name!r}")
    word = re.search(rf"\b(?:{FREE_TEXT_WORDS[name]})\b{_WINDOW}(?={NUM})", text, re.IGNORECASE)
    match = None if word is None else SCALAR_WHOLE_RE.match(text, word.end())
    if match is None or RUNS_ON_RE.match(text, match.end()):
        return None
    unit = unit_key(match.group(2))
    if not complete and (
        match.end(1) >= len(text.rstrip())
        or (unit not in FIELD_UNITS[name] and match.end(2) >= len(text.rstrip()))
    ):
        return None
    factor = FIELD_UNITS[name].get(unit, None if unit in _UNIT_KINDS else 1.0)
    value = float(match.group(1))
    return value * factor if factor is not None and math.isfinite(value) else None
