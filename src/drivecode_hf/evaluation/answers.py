"""The fixed driving-answer format: writing it (`format_answer`) and reading it back (`parse_answer`).

The data generator writes every target answer with `format_answer`, and evaluation reads generated text with
`parse_answer`, so the two cannot drift. The format is one line::

    Speed: 23.41 m/s. Steering: -0.52 degrees. Acceleration: 0.31 m/s^2. Waypoints: (4.71, 0.00), (9.43, 0.02),
    (14.16, 0.05), (18.90, 0.09), (23.65, 0.13), (28.41, 0.18). Action: The car keeps its lane.
    Justification: The road ahead is clear.

`parse_answer` also reads the loaded datasets' own answers (DriveGPT4 BDD-X `Speed: 5.31, Turning angle: -2.5`,
OmniDrive `[PT, (x1, y1), ...]`), and `scored_turns` / `combine_turn_answers` say which question of a multi-turn
row each field is read from. This module owns the text format only: no metric, no tokenizer, no numpy.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

from ..answer_text import (
    FIELD_UNITS,
    FREE_TEXT_WORDS,
    PAIR_RE,
    PT_RE,
    RUNS_ON_RE,
    SCALAR_RE,
    SCALAR_WHOLE_RE,
    number_after,
    unit_key,
)
from ..models.drivecode.number_text_drivecode import format_number as _format_number

__all__ = [
    "ANSWER_DECIMALS",
    "N_WAYPOINTS",
    "ParsedAnswer",
    "ScoredTurn",
    "combine_turn_answers",
    "format_answer",
    "format_number",
    "loose_field",
    "number_after",
    "parse_answer",
    "parse_answers",
    "scored_turns",
]

ANSWER_DECIMALS = 2
"""Decimals written for every number of an answer (targets are rounded to the same precision)."""

N_WAYPOINTS = 6
"""Number of (x, y) waypoints an answer carries (0.5 s apart, 3 s horizon)."""

# Each field's label, as a word (not the end of "Airspeed"); a field's text runs to the next label.
_LABELS = {
    "speed": r"speed",
    "steer": r"steering(?:\s+angle)?|turning\s+angle",  # (BDD-X / DriveGPT4 answers: "Turning angle: -2.5")
    "accel": r"acceleration",
    "waypoints": r"waypoints",
    "action": r"action",
    "justification": r"justification",
}
_LABEL_RE = {name: re.compile(rf"\b(?:{label})\s*:", re.IGNORECASE) for name, label in _LABELS.items()}
_SEPARATORS_AT_ENDS = re.compile(r"^[\s,.;]+|[\s,.;]+$")
_ANY_LABEL_RE = re.compile(rf"\b(?:{'|'.join(_LABELS.values())})\s*:", re.IGNORECASE)
# A scalar field's number and unit (`SCALAR_RE`; `SCALAR_WHOLE_RE` where the text is known to be whole), and what
# may not follow it (`RUNS_ON_RE`: "5-6 km/h" had read 5 m/s), are the loaders' too (`answer_text`). Its unit is
# converted to the answer's (m/s, degrees, m/s^2) with the processor's own table (`FIELD_UNITS`, from `UNITS`), so
# that both read an answer alike. A unit not listed (none, or "degrees" after Speed) is read in the answer's unit,
# as the processor reads a wrong unit.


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

    Raises:
        `ValueError`: a target `parse_answer` could not read back (not `N_WAYPOINTS` waypoints, an empty sentence,
            a sentence that holds a field label), or `decimals` below 0.
    """
    if not isinstance(decimals, int) or decimals < 0:
        raise ValueError(f"format_answer: decimals must be an int >= 0, got {decimals!r}")
    missing = [
        k for k in ("speed", "steer", "accel", "waypoints", "action", "justification") if k not in targets
    ]
    if missing:
        raise KeyError(f"format_answer: targets lack {missing} (got keys {sorted(targets)})")
    waypoints = targets["waypoints"]
    if not isinstance(waypoints, Sequence) or any(len(p) != 2 for p in waypoints):
        raise ValueError(f"format_answer: waypoints must be a sequence of (x, y) pairs, got {waypoints!r}")
    if len(waypoints) != N_WAYPOINTS:
        raise ValueError(f"format_answer: {len(waypoints)} waypoints; an answer carries {N_WAYPOINTS}")
    for key in ("action", "justification"):
        sentence = " ".join(str(targets[key]).split())
        if not sentence or _ANY_LABEL_RE.search(sentence):
            raise ValueError(
                f"format_answer: targets[{key!r}] = {targets[key]!r:.60} is empty or holds a field label "
                f"(e.g. 'Speed:'), which parse_answer would read as a field"
            )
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


def _field_span(text: str, name: str) -> tuple[int, int] | None:
    """Where the text of field `name` lies: from after its first label to the next field's label (or the end);
    None when the label is not there. Plain scans, linear in the text (no backtracking over long whitespace runs)."""
    label = _LABEL_RE[name].search(text)
    if label is None:
        return None
    after = _ANY_LABEL_RE.search(text, label.end())
    return label.end(), after.start() if after else len(text)


def _field_text(text: str, name: str) -> str | None:
    """The text of field `name` (`_field_span`), or None."""
    span = _field_span(text, name)
    return None if span is None else text[span[0] : span[1]]


def parse_answer(text: str, n_waypoints: int = N_WAYPOINTS, complete: bool = False) -> ParsedAnswer:
    """Read an answer written in the `format_answer` format, tolerant to spacing, case and missing units.

    Never raises on bad text: a field that cannot be read stays `None`, `ok` is `False` and `error` names every
    failed field (e.g. ``"speed: missing; waypoints: expected 6 (x, y) pairs, found 4"``).

    Args:
        text (`str`): generated or reference answer text.
        n_waypoints (`int`, *optional*, defaults to `N_WAYPOINTS`): required number of waypoints.
        complete (`bool`, *optional*, defaults to `False`): `text` is known to be the whole answer (a reference
            answer, or a generated one that ended with end-of-sequence), so a number that ends it is read
            (``"Turning angle: -2.5"``). Otherwise such a number may have been cut off by the token budget and
            its field fails, as does one followed by only blanks or by a word that ends the text and is no unit of
            the field (its unit may have been cut off: ``"Speed: 72 km"`` of ``"72 km/h"``).
    """
    if not isinstance(text, str):
        return ParsedAnswer(
            ok=False, error=f"answer is not a string but {type(text).__name__}", text=repr(text)
        )
    out, errors = _parse_fields(text, n_waypoints, complete)
    out.ok = not errors
    out.error = "; ".join(errors.values()) if errors else None
    out.failed_fields = list(errors)
    return out


def _parse_fields(text: str, n_waypoints: int, complete: bool) -> tuple[ParsedAnswer, dict[str, str]]:
    """The fields of `text` and, field by field, why one failed (in field order)."""
    errors: dict[str, str] = {}
    out = ParsedAnswer(text=text)
    scalar = SCALAR_WHOLE_RE if complete else SCALAR_RE
    for name in ("speed", "steer", "accel"):
        span = _field_span(text, name)
        field_text = None if span is None else text[span[0] : span[1]]
        match = None if field_text is None else scalar.match(field_text)
        if match is None:
            if field_text is None:
                errors[name] = f"{name}: missing"
            elif SCALAR_WHOLE_RE.match(field_text):  # a number that ends the text ("Speed: 72" of "72.5 m/s")
                errors[name] = f"{name}: cut off after its number ({field_text.strip()[:30]!r})"
            else:
                errors[name] = f"{name}: no number ({field_text.strip()[:30]!r})"
            continue
        if RUNS_ON_RE.match(field_text, match.end()):  # "2x5", "1_000", "5-6 km/h", "2.3×10^1"
            errors[name] = f"{name}: unreadable number ({field_text.strip()[:30]!r})"
            continue
        value = _finite(match.group(1))
        if value is None:
            errors[name] = f"{name}: not a finite number ({match.group(1)!r})"
        unit = unit_key(match.group(2))  # "km / h" -> "km/h"
        end = span[0] + max(match.end(1), match.end(2))
        if not complete and unit not in FIELD_UNITS[name] and end >= len(text.rstrip()):
            # the number, or a word after it that is no unit of the field, ends a text that may be cut off: its
            # unit may be to come ("72 km" of "72 km/h", "72 " of "72 km/h"), not 72 m/s
            errors[name] = f"{name}: cut off after its number ({field_text.strip()[:30]!r})"
            continue
        setattr(out, name, None if value is None else value * FIELD_UNITS[name].get(unit, 1.0))

    field_text = _field_text(text, "waypoints")
    if field_text is None and (trajectory := PT_RE.search(text)) is not None:
        field_text = trajectory.group(1)
    if field_text is None:
        errors["waypoints"] = "waypoints: missing"
    else:
        pairs = [(float(x), float(y)) for x, y in PAIR_RE.findall(field_text)]
        # (any blank between the pairs, as within them: a "\r\n" line end or a no-break space failed the field)
        rest = _SEPARATORS_AT_ENDS.sub("", PAIR_RE.sub("", field_text))
        if rest:  # a pair that is not one, e.g. "(15.0 0.2)" or "(nan, 0.2)": the points after it would shift
            errors["waypoints"] = f"waypoints: unreadable text between the pairs ({rest[:30]!r})"
        elif len(pairs) != n_waypoints:
            errors["waypoints"] = f"waypoints: expected {n_waypoints} (x, y) pairs, found {len(pairs)}"
        elif not all(math.isfinite(v) for p in pairs for v in p):
            errors["waypoints"] = "waypoints: a coordinate is not finite"
        else:
            out.waypoints = pairs

    for name in ("action", "justification"):
        field_text = _field_text(text, name)
        if field_text is None or not field_text.strip():
            errors[name] = f"{name}: missing"
        else:
            setattr(out, name, " ".join(field_text.split()))

    return out, errors


def parse_answers(texts: Sequence[str], n_waypoints: int = N_WAYPOINTS) -> list[ParsedAnswer]:
    """`parse_answer` over a list of texts."""
    if isinstance(texts, str):
        raise TypeError("parse_answers takes a list of texts; use parse_answer for one text")
    return [parse_answer(t, n_waypoints=n_waypoints) for t in texts]


# The loaders' free-text reading (`data.loaders`, `number_after`): "the speed is 5.31 and the turning angle is -2.5"
# gives the first number within 40 characters after the word "speed" / an angle word; a trajectory without
# "[PT, ...]" is every (x, y) pair.


def loose_field(text: str, name: str, n_waypoints: int = N_WAYPOINTS, complete: bool = True) -> object:
    """Field `name` (`speed`, `steer` or `waypoints`) of a free-text answer, read as the loaders read a reference
    answer without labels: the number after the word "speed" / an angle word (`number_after`; not "speeding"
    or "triangle"), or every `(x, y)` pair (exactly `n_waypoints`, all finite); None when it is not there.
    (`parse_answer` reads the labelled format.)"""
    if name == "waypoints":
        pairs = [(float(x), float(y)) for x, y in PAIR_RE.findall(text)]
        ok = len(pairs) == n_waypoints and all(math.isfinite(v) for pair in pairs for v in pair)
        return pairs if ok else None
    return number_after(name, text, complete) if name in FREE_TEXT_WORDS else None


_TEXT_FIELDS = ("action", "justification")
_TARGET_FIELDS = ("speed", "steer", "accel", "waypoints", *_TEXT_FIELDS)


@dataclass(frozen=True)
class ScoredTurn:
    """One question of a sample that evaluation answers, and the target fields read from its answer.

    Args:
        turn (`int`): index in the sample's `conversations` of the human turn answered (the turns before it are
            the prompt's history, their reference answers included).
        fields (`tuple[str, ...]`): the target fields read from the generated answer.
        whole (`tuple[str, ...]`): of them, the free-text fields that are the whole answer (a BDD-X action or
            justification turn has no "Action:" label).
        loose (`tuple[str, ...]`): of them, the numeric fields read as free text (`loose_field`: a reference
            answer that states them without labels, "the speed is 5.31").
        reference (`str`, *optional*): for a question that gives no field (`scored_turns(..., text_answers=True)`:
            an OmniDrive scene question), its reference answer, which the generated answer is scored against as
            text (BLEU-4, CIDEr: Table II's "text answering").
        labelled (`bool`, *optional*, defaults to `False`): the turn after the question (its reference answer) is in
            `format_answer`'s layout, every field parsed (a generated row). Such a reference ends with a sentence,
            so `answer_samples` reads a generated answer that ends in a number as possibly cut off even when it
            ended with end-of-sequence.
    """

    turn: int
    fields: tuple[str, ...]
    whole: tuple[str, ...] = ()
    reference: str | None = None
    loose: tuple[str, ...] = ()
    labelled: bool = False


def _same(value: object, target: object) -> bool:
    if isinstance(value, str):
        return " ".join(value.split()) == " ".join(str(target).split())
    if isinstance(value, list):  # waypoints
        return len(value) == len(target) and all(
            len(t) == 2 and all(math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9) for a, b in zip(p, t))
            for p, t in zip(value, target)
        )
    return math.isclose(float(value), float(target), rel_tol=1e-6, abs_tol=1e-9)


def scored_turns(
    conversations: Sequence[Mapping[str, str]],
    targets: Mapping[str, object] | None,
    n_waypoints: int = N_WAYPOINTS,
    text_answers: bool = False,
) -> list[ScoredTurn]:
    """Which questions of a sample evaluation answers, so that each target field is read from the answer to the
    question that asks for it.

    A generated row (highway-env) asks one question whose answer gives every field: one `ScoredTurn(0, ...)`.
    A multi-turn row (DriveGPT4 BDD-X: action, then why, then speed and turning angle; OmniDrive: the
    trajectory answer) gives each field in its own answer. A field is read from the answer to the question whose
    *reference* answer gives it: parsed (`parse_answer`: "Speed: 5.31, Turning angle: -2.5", "[PT, (x, y),
    ...]") with the target's value; else one that states it in free text as the loaders read it (`loose_field`:
    "the speed is 5.31", a trajectory's bare pairs) with the target's value; else the first that parses it. A
    free-text field is also read from a reference answer that *is* the target text (then the whole generated
    answer is that field). A field no reference answer gives is read from the first question's answer, as for a
    generated row.

    Args:
        conversations (`Sequence[dict]`): the sample's LLaVA turns (`{"from": "human"|"gpt", "value": str}`).
        targets (`Mapping`, *optional*): the sample's targets (`None` values: fields it does not have).
        n_waypoints (`int`, *optional*, defaults to `N_WAYPOINTS`).
        text_answers (`bool`, *optional*, defaults to `False`): also every other question with a non-empty
            reference answer, as a `ScoredTurn` with no field and its `reference` (scored as text).

    Returns:
        `list[ScoredTurn]`, in conversation order, at least one.
    """
    targets = targets or {}
    wanted = [name for name in _TARGET_FIELDS if targets.get(name) is not None]
    answered = [
        (k, conversations[k + 1]["value"])
        for k in range(len(conversations) - 1)
        if conversations[k].get("from") == "human" and conversations[k + 1].get("from") == "gpt"
    ]
    references = [_parse_fields(answer, n_waypoints, complete=True) for _, answer in answered]
    labelled = {k: not errors for (k, _), (_, errors) in zip(answered, references)}
    first_question = next((k for k, t in enumerate(conversations) if t.get("from") == "human"), 0)
    fields: dict[int, list[str]] = {}
    whole: dict[int, list[str]] = {}
    loose: dict[int, list[str]] = {}
    for name in wanted:
        found = []  # (turn, how its answer gives the field, whether the reference gives the target's value)
        for (k, answer), (reference, _) in zip(answered, references):
            value = getattr(reference, name)
            if value is not None:
                found.append((k, "parsed", _same(value, targets[name])))
            elif name in _TEXT_FIELDS and _same(answer, targets[name]):
                found.append((k, "whole", True))
        if not any(same for *_, same in found) and name in ("speed", "steer", "waypoints"):
            found = [
                (k, "loose", True)
                for k, answer in answered
                if (value := loose_field(answer, name, n_waypoints)) is not None
                and _same(value, targets[name])
            ] + found
        turn, how, _ = next(
            (f for f in found if f[2]), found[0] if found else (first_question, "parsed", False)
        )
        fields.setdefault(turn, []).append(name)
        if how == "whole":
            whole.setdefault(turn, []).append(name)
        elif how == "loose":
            loose.setdefault(turn, []).append(name)
    plan = (
        [
            ScoredTurn(k, tuple(fields[k]), tuple(whole.get(k, ())), loose=tuple(loose.get(k, ())))
            for k in sorted(fields)
        ]
        if fields
        else [ScoredTurn(first_question, ())]
    )
    if text_answers:
        asked = {turn.turn for turn in plan if turn.fields}
        plan = [turn for turn in plan if turn.fields]
        plan += [ScoredTurn(k, (), (), answer) for k, answer in answered if k not in asked and answer.strip()]
        plan = sorted(plan, key=lambda turn: turn.turn) or [ScoredTurn(first_question, ())]
    for k in {turn.turn for turn in plan} - labelled.keys():  # (a first question that no answer follows)
        labelled[k] = (
            k + 1 < len(conversations)
            and parse_answer(
                str(conversations[k + 1].get("value", "")), n_waypoints=n_waypoints, complete=True
            ).ok
        )
    return [replace(turn, labelled=labelled[turn.turn]) for turn in plan]


def combine_turn_answers(
    texts: Sequence[str],
    plan: Sequence[ScoredTurn],
    n_waypoints: int = N_WAYPOINTS,
    complete: Sequence[bool] | None = None,
) -> ParsedAnswer:
    """One `ParsedAnswer` for a sample from the generated answers to its `scored_turns` (`texts[i]` answers
    `plan[i]`; `complete[i]`: it ended with end-of-sequence, see `parse_answer`): each field from the answer to
    its question. With one question whose answer is labelled (a generated row), exactly `parse_answer(texts[0],
    complete=complete[0])`.

    A field that a question should have given and did not is failed, its error naming the turn
    (``"speed: missing (answer to turn 4)"``); fields no question gives stay `None` and are not failed (the
    sample's target does not have them).
    """
    complete = [False] * len(texts) if complete is None else list(complete)
    if not len(texts) == len(plan) == len(complete):
        raise ValueError(
            f"combine_turn_answers: {len(texts)} answers and {len(complete)} complete flags for {len(plan)} questions"
        )
    if len(plan) == 1 and not plan[0].whole and not plan[0].loose:
        return parse_answer(texts[0], n_waypoints=n_waypoints, complete=complete[0])
    out = ParsedAnswer(text="\n".join(str(t) for t in texts))
    errors: dict[str, str] = {}
    for text, turn, whole_text in zip(texts, plan, complete):
        if not isinstance(text, str):
            for name in turn.fields:
                errors[name] = (
                    f"{name}: answer is not a string but {type(text).__name__} (answer to turn {turn.turn})"
                )
            continue
        parsed, failed = _parse_fields(text, n_waypoints, whole_text)
        for name in turn.fields:
            if name in turn.whole:
                value = " ".join(text.split()) or None
                error = None if value else f"{name}: missing"
            elif name in turn.loose:
                value = loose_field(text, name, n_waypoints, whole_text)
                error = None if value is not None else f"{name}: not stated ({' '.join(text.split())[:30]!r})"
            else:
                value, error = getattr(parsed, name), failed.get(name)
            setattr(out, name, value)
            if error is not None:
                errors[name] = f"{error} (answer to turn {turn.turn})"
    out.ok = not errors
    out.error = "; ".join(errors.values()) if errors else None
    out.failed_fields = list(errors)
    return out
