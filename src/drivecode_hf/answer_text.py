"""The patterns of answer text that the data loaders (`data.loaders`, reading a dataset's reference answers into
targets) and evaluation (`evaluation.answers`, reading answers back) share, so that both read a number, an
`(x, y)` pair and an OmniDrive trajectory alike.

Standard library only, and nothing else of the package: `data.loaders` reads it without importing `evaluation`.
The answer format itself (labels, units, `format_answer` / `parse_answer`) is `evaluation.answers`'s.
"""

from __future__ import annotations

import re

__all__ = ["NUM", "PAIR_RE", "PT_RE"]

# A plain decimal number, optionally signed, optionally in exponent form ("3", "3.0", "-.5", "3e0").
NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
# One waypoint, "(x, y)".
PAIR_RE = re.compile(rf"\(\s*({NUM})\s*,\s*({NUM})\s*\)")
# OmniDrive's trajectory, "[PT, (x1, y1), ..., (x6, y6)]"; the group is the text between "PT," and "]".
PT_RE = re.compile(r"\[\s*PT\s*,([^\]]*)\]")
