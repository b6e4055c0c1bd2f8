"""The patterns of answer text that the data loaders (`data.loaders`, reading a dataset's reference answers into
targets) and evaluation (`evaluation.answers`, reading answers back) share, so that both read a number, an
`(x, y)` pair, an OmniDrive trajectory and a value stated in free text ("the speed is 5.31") alike.

Standard library only and nothing else of the package, so that `data.loaders` imports nothing of `evaluation`.
The answer format itself (labels, units, `format_answer` / `parse_answer`) is `evaluation.answers`'s.
"""

from __future__ import annotations

import math
import re

__all__ = ["ANGLE_WORDS", "NUM", "PAIR_RE", "PT_RE", "number_after"]

# A plain decimal number, optionally signed, optionally in exponent form ("3", "3.0", "-.5", "3e0").
NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
# One waypoint, "(x, y)".
PAIR_RE = re.compile(rf"\(\s*({NUM})\s*,\s*({NUM})\s*\)")
# OmniDrive's trajectory, "[PT, (x1, y1), ..., (x6, y6)]"; the group is the text between "PT," and "]".
PT_RE = re.compile(r"\[\s*PT\s*,([^\]]*)\]")
# The words a free-text answer names the steering angle with ("the turning angle is -2.5"; BDD-X's course).
ANGLE_WORDS = r"(?:turning\s+angle|course|steering(?:\s+angle)?|angle)"


def number_after(pattern: str, text: str, complete: bool = True) -> float | None:
    """The first number within 40 characters after `pattern` (a regex, any case) in `text`, or None (also for a
    number that is not finite); with `complete=False` not a number that ends the text (it may have been cut off).
    How a reference answer without labels states a value ("the speed is 5.31")."""
    match = re.search(pattern + rf"[^0-9+\-.]{{0,40}}?({NUM})", text, re.IGNORECASE)
    if match is None or (not complete and match.end(1) == len(text.rstrip())):
        return None
    value = float(match.group(1))
    return value if math.isfinite(value) else None
