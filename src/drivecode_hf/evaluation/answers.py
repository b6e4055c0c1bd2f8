"""The fixed driving-answer format: writing it (`format_answer`) and reading it back (`parse_answer`).

The data generator writes every target answer with `format_answer`, and evaluation reads generated text with
`parse_answer`, so the two cannot drift. The format is one line::

    Speed: 23.41 m/s. Steering: -0.52 degrees. Acceleration: 0.31 m/s^2. Waypoints: (4.71, 0.00), (9.43, 0.02),
    (14.16, 0.05), (18.90, 0.09), (23.65, 0.13), (28.41, 0.18). Action: The car keeps its lane.
    Justification: The road ahead is clear.

This module owns the text format only: no metric, no tokenizer, no numpy.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from ..models.drivecode.number_text_drivecode import format_number as _format_number

__all__ = [
    "ANSWER_DECIMALS",
    "N_WAYPOINTS",
    "ParsedAnswer",
    "format_answer",
    "format_number",
    "parse_answer",
    "parse_answers",
]

ANSWER_DECIMALS = 2
"""Decimals written for every number of an answer (targets are rounded to the same precision)."""

N_WAYPOINTS = 6
"""Number of (x, y) waypoints an answer carries (0.5 s apart, 3 s horizon)."""

# A plain decimal number, optionally signed, optionally in exponent form ("3", "3.0", "-.5", "3e0").
_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_SPEED_RE = re.compile(rf"speed\s*:\s*({_NUM})\s*(?:m\s*/\s*s)?", re.IGNORECASE)
_STEER_RE = re.compile(rf"steering(?:\s+angle)?\s*:\s*({_NUM})\s*(?:deg(?:rees?)?)?", re.IGNORECASE)
_ACCEL_RE = re.compile(rf"acceleration\s*:\s*({_NUM})\s*(?:m\s*/\s*s\s*(?:\^\s*2|²|2))?", re.IGNORECASE)
_WAYPOINTS_RE = re.compile(r"waypoints\s*:(.*?)(?=action\s*:|justification\s*:|$)", re.IGNORECASE | re.DOTALL)
_PAIR_RE = re.compile(rf"\(\s*({_NUM})\s*,\s*({_NUM})\s*\)")
_ACTION_RE = re.compile(r"action\s*:\s*(.*?)\s*(?=justification\s*:|$)", re.IGNORECASE | re.DOTALL)
_JUSTIFICATION_RE = re.compile(r"justification\s*:\s*(.*?)\s*$", re.IGNORECASE | re.DOTALL)


def format_number(value: float, decimals: int = ANSWER_DECIMALS) -> str:
    """Write `value` as plain decimal text with `decimals` decimals, never as "-0.00".

    Args:
        value (`float`): the number (must be finite).
        decimals (`int`, *optional*, defaults to `ANSWER_DECIMALS`): digits after the point.
    """
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"cannot write the non-finite number {value!r} into an answer")
    # The processor's rule with every decimal kept: never "-0.00" (a sign on zero would be a spurious token).
    return _format_number(value, decimals, strip_trailing_zeros=False)


def _sentence(text: str) -> str:
    text = " ".join(str(text).split())
    if text and text[-1] not in ".!?":
        text += "."
    return text


def format_answer(targets: Mapping[str, object], decimals: int = ANSWER_DECIMALS) -> str:
    """Write the fixed-format answer for one sample's targets.

    Args:
        targets (`Mapping`): with `speed` (m/s), `steer` (degrees), `accel` (m/s^2), `waypoints` (sequence of
            `N_WAYPOINTS` `(x, y)` pairs in metres), `action` and `justification` (sentences).
        decimals (`int`, *optional*, defaults to `ANSWER_DECIMALS`): digits written after the point.

    Returns:
        `str`: e.g. ``"Speed: 23.41 m/s. Steering: -0.52 degrees. ... Justification: The road ahead is clear."``
    """
    missing = [
        k for k in ("speed", "steer", "accel", "waypoints", "action", "justification") if k not in targets
    ]
    if missing:
        raise KeyError(f"format_answer: targets lack {missing} (got keys {sorted(targets)})")
    waypoints = targets["waypoints"]
    if not isinstance(waypoints, Sequence) or any(len(p) != 2 for p in waypoints):
        raise ValueError(f"format_answer: waypoints must be a sequence of (x, y) pairs, got {waypoints!r}")
    pts = ", ".join(f"({format_number(x, decimals)}, {format_number(y, decimals)})" for x, y in waypoints)
    return (
        f"Speed: {format_number(targets['speed'], decimals)} m/s. "
        f"Steering: {format_number(targets['steer'], decimals)} degrees. "
        f"Acceleration: {format_number(targets['accel'], decimals)} m/s^2. "
        f"Waypoints: {pts}. "
        f"Action: {_sentence(targets['action'])} "
        f"Justification: {_sentence(targets['justification'])}"
    )


@dataclass
class ParsedAnswer:
    """What `parse_answer` read from one answer.

    Args:
        speed (`float`, *optional*): m/s.
        steer (`float`, *optional*): degrees, positive = to the right.
        accel (`float`, *optional*): m/s^2.
        waypoints (`list[tuple[float, float]]`, *optional*): ego-frame (x forward, y right) metres.
        action (`str`, *optional*): the action sentence.
        justification (`str`, *optional*): the justification sentence.
        ok (`bool`): every field parsed (and `N_WAYPOINTS` waypoints found).
        error (`str`, *optional*): what failed, field by field (`None` when `ok`).
        failed_fields (`list[str]`): the fields that did not parse; every other field is usable on its own.
        text (`str`): the text that was parsed.
    """

    speed: float | None = None
    steer: float | None = None
    accel: float | None = None
    waypoints: list[tuple[float, float]] | None = None
    action: str | None = None
    justification: str | None = None
    ok: bool = False
    error: str | None = None
    failed_fields: list[str] = field(default_factory=list)
    text: str = field(default="", repr=False)

    def to_targets(self) -> dict:
        """The parsed fields as a targets dict (same keys as a sample's `targets`)."""
        return {
            "speed": self.speed,
            "steer": self.steer,
            "accel": self.accel,
            "waypoints": None if self.waypoints is None else [list(p) for p in self.waypoints],
            "action": self.action,
            "justification": self.justification,
        }


def _finite(text: str) -> float | None:
    value = float(text)
    return value if math.isfinite(value) else None


def parse_answer(text: str, n_waypoints: int = N_WAYPOINTS) -> ParsedAnswer:
    """Read an answer written in the `format_answer` format, tolerant to spacing, case and missing units.

    Never raises on bad text: a field that cannot be read stays `None`, `ok` is `False` and `error` names every
    failed field (e.g. ``"speed: missing; waypoints: expected 6 (x, y) pairs, found 4"``).

    Args:
        text (`str`): generated or reference answer text.
        n_waypoints (`int`, *optional*, defaults to `N_WAYPOINTS`): required number of waypoints.
    """
    if not isinstance(text, str):
        return ParsedAnswer(
            ok=False, error=f"answer is not a string but {type(text).__name__}", text=repr(text)
        )
    errors: list[str] = []
    out = ParsedAnswer(text=text)
    for name, regex in (("speed", _SPEED_RE), ("steer", _STEER_RE), ("accel", _ACCEL_RE)):
        match = regex.search(text)
        if match is None:
            errors.append(f"{name}: missing")
            continue
        value = _finite(match.group(1))
        if value is None:
            errors.append(f"{name}: not a finite number ({match.group(1)!r})")
        setattr(out, name, value)

    match = _WAYPOINTS_RE.search(text)
    if match is None:
        errors.append("waypoints: missing")
    else:
        pairs = [(float(x), float(y)) for x, y in _PAIR_RE.findall(match.group(1))]
        if len(pairs) != n_waypoints:
            errors.append(f"waypoints: expected {n_waypoints} (x, y) pairs, found {len(pairs)}")
        elif not all(math.isfinite(v) for p in pairs for v in p):
            errors.append("waypoints: a coordinate is not finite")
        else:
            out.waypoints = pairs

    match = _ACTION_RE.search(text)
    if match is None or not match.group(1).strip():
        errors.append("action: missing")
    else:
        out.action = match.group(1).strip()
    match = _JUSTIFICATION_RE.search(text)
    if match is None or not match.group(1).strip():
        errors.append("justification: missing")
    else:
        out.justification = match.group(1).strip()

    out.ok = not errors
    out.error = "; ".join(errors) if errors else None
    out.failed_fields = [e.split(":", 1)[0] for e in errors]
    return out


def parse_answers(texts: Sequence[str], n_waypoints: int = N_WAYPOINTS) -> list[ParsedAnswer]:
    """`parse_answer` over a list of texts."""
    return [parse_answer(t, n_waypoints=n_waypoints) for t in texts]
