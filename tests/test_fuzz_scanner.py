"""Fuzzing the number scanner and the processor: invariants on arbitrary text, and linear time on hostile text.

Two halves. Hypothesis feeds the scanner and the processor texts built from the pieces that drive its rules
(digits, signs, dots, dates, clocks, brackets, units, keywords, blanks, look-alike placeholders) and checks
what must hold for any text: spans in order and in bounds, every extracted value kept exactly by the float32
number path, placeholders and values aligned, the text arm equal to what decode writes, each placeholder read
(kind, unit, pair, label, statistics group) as the number it replaced was read at encoding, and nothing but a
`ValueError` / `TypeError` naming the input from the processor. The timing half runs one long (100 kB)
adversarial text of each kind that used to be quadratic (repeated dates and clocks, a bracket before a long
run of blanks, ...) and bounds each to well under a second.

Runs in the default suite: ~10 s on a quiet 2-core machine.
"""

from __future__ import annotations

import math
import time

import pytest
from _helpers_processor import driving_tokenizer
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from drivecode_hf.models.drivecode.number_text_drivecode import (
    KINDS,
    NUMBER_TOKEN,
    NumberScanner,
    NumberTextConfig,
    float32_holds,
)

PIECES = [
    *"0123456789",
    "12.5", "-3", "+0.25", ".5", "1e3", "1E-2", "16777217", "1700000000123", "1e39", "3.14159",
    ".", "-", "+", "/", ":", ",", ";", "(", ")", "[", "]", "#", "_", "^",
    " ", "  ", "\t", "\n", "e", "E", "10^", "×", "^{", "}",
    "m", " m", "m/s", " km/h", " mph", " deg", "°", " s", " %", "m/s^2", " rad", " deg/s", "²", "^-", " s^2",
    "speed ", "heading ", "gap ", "lane ", "camera ", "GPT-", "Town", "cars", " vehicles", " of ",
    "2024-01-02", "12:30", "1/2/2024", "1.2.3", "1. ", "2) ",
    NUMBER_TOKEN, "<number_", "token>", "Waypoints: ", "speed history: ",
]  # fmt: skip
TEXTS = st.lists(st.sampled_from(PIECES), max_size=40).map("".join) | st.text(max_size=60)
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

SCANNERS = {
    "raw": NumberScanner(),
    "symlog_units": NumberScanner(NumberTextConfig(normalization="symlog", convert_units=True)),
}


@pytest.mark.parametrize("name", sorted(SCANNERS))
@SETTINGS
@given(text=TEXTS)
def test_scan_invariants(name, text):
    sc = SCANNERS[name]
    spans = sc.scan(text)
    last = 0
    for sp in spans:
        assert last <= sp.start < sp.end <= len(text)
        assert text[sp.start : sp.end] == sp.text
        assert sp.start <= sp.end <= sp.unit_end
        last = sp.end
        if sp.reason == "placeholder":
            assert sp.text == NUMBER_TOKEN
        if sp.is_quantity:
            assert sp.kind in KINDS
            assert sp.reason in ("quantity", "placeholder")
        if sp.reason == "quantity":
            # Exactness: a quantity is a value the float32 path holds to the decimals it is written with.
            assert float32_holds(sp.value, 0 if "." not in sp.text and "e" not in sp.text.lower() else 2)
        if sp.pair_index >= 0:
            assert sp.pair_role in (0, 1) and sp.kind == "coordinate"
    pairs: dict[int, list[int]] = {}
    for sp in spans:
        if sp.pair_index >= 0:
            pairs.setdefault(sp.pair_index, []).append(sp.pair_role)
    assert all(sorted(roles) == [0, 1] for roles in pairs.values())
    assert sorted(pairs) == list(range(len(pairs)))


@pytest.mark.parametrize("name", sorted(SCANNERS))
@SETTINGS
@given(text=TEXTS)
@example(text="1E-2 %0")  # a unit right before a number: it once read as a unit only after replacement
@example(text="+0.25 %-3")  # the same before a signed number: the text arm and fill wrote 0.2 vs 0.25
@example(text="1 km/h+0.25")  # "km/h" was refused before "+0.25", not before "+<number_token>"
def test_replace_and_fill_agree(name, text):
    """Placeholders and values stay aligned, and filling the values back writes what the text arm writes."""
    sc = SCANNERS[name]
    if NUMBER_TOKEN in text:
        text = text.replace(NUMBER_TOKEN, "")  # the processor refuses literal placeholders in raw text
    new_text, values, spans = sc.replace(text)
    assert all(math.isfinite(v) for v in values)
    if NUMBER_TOKEN in text:  # removing one can join pieces into another
        return
    assert len(sc.placeholder_spans(new_text)) >= len(values) == len(spans)
    if new_text.count(NUMBER_TOKEN) == len(values):
        assert sc.fill(new_text, values) == sc.replace(text, to_placeholder=False)[0]


@pytest.mark.parametrize("name", sorted(SCANNERS))
@SETTINGS
@given(text=TEXTS)
@example(text="Speed: 5.31, Turning angle: -2.5")  # the placeholder's words had entered the angle's label
@example(text="1:7")
@example(text="Speed;9")  # punctuation before "<" of a placeholder had been a clause boundary: scalar
@example(text="Speed:\n12.5\nGap:\n40")
@example(text=" 7 m--3 deg Gap+")  # "m" had been a unit before "--3" but not before "-<number_token>"
@example(text="-3°--412.5")
@example(text="gap 1e3m++.51")
def test_placeholders_read_like_the_numbers_they_replace(name, text):
    """Decoding infers each `<number_token>`'s kind, unit, pair, label and statistics group from its context: the
    placeholder text must give each what the raw text gave its number at encoding, or decode de-normalises the
    value with other statistics (or writes it in another unit)."""
    sc = SCANNERS[name]
    text = text.replace(NUMBER_TOKEN, "")
    if NUMBER_TOKEN in text:  # removing one can join pieces into another
        return
    new_text, _, spans = sc.replace(text)
    decoded = sc.placeholder_spans(new_text)
    assert len(decoded) == len(spans)

    def read(sp):
        return sp.kind, sp.unit, sp.pair_index, sp.pair_role, sp.label, sc.stat_key(sp)

    assert [read(sp) for sp in decoded] == [read(sp) for sp in spans]


@SETTINGS
@given(text=TEXTS)
def test_processor_never_fails_unclearly(text):
    """Any text gives aligned inputs or a ValueError/TypeError that says what is wrong; decode writes it back."""
    from drivecode_hf import DriveCodeProcessor

    processor = _processor(DriveCodeProcessor)
    try:
        out = processor(text=text)
    except ValueError as err:
        assert "DriveCodeProcessor" in str(err)
        return
    ids, values = out["input_ids"], out["number_values"]
    assert len(ids) == len(values)
    nid = processor.number_token_id
    assert all((t == nid) == math.isfinite(v) for t, v in zip(ids, values))
    decoded = processor.decode(ids, number_values=values, skip_special_tokens=True)
    assert (NUMBER_TOKEN in decoded) <= (NUMBER_TOKEN in text.replace(NUMBER_TOKEN, ""))


_PROCESSOR = {}


def _processor(cls):
    if "p" not in _PROCESSOR:
        _PROCESSOR["p"] = cls(tokenizer=driving_tokenizer())
    return _PROCESSOR["p"]


# ---------------------------------------------------------------------------------------------------------
# Linear time: each hostile kind at 100 kB. Before the fix, repeated dates and clocks and "(1" + blanks took
# seconds to tens of seconds at this size (quadratic); a linear scanner takes tens of milliseconds.
# ---------------------------------------------------------------------------------------------------------

SIZE = 100_000
# Per 100 kB. A quiet 2-core machine scans the densest linear case (a number every 2 characters, "3 3 3 ...")
# in ~0.3 s and ordinary driving text in ~0.05 s; the quadratic scans took 4-19 s. On a loaded machine the
# bound grows with the time the same machine takes for the dense case, measured just before.
BUDGET_S = 1.0
LOAD_FACTOR = 3
ADVERSARIAL = {
    "dates": "2024-01-02 ",
    "clocks": "12:30 ",
    "clock_chain": "1:2:3:4:5:6:7:8:9:",
    "slash_chain": "1/2/3/4/5/",
    "bracket_blanks": None,  # "(1" then blanks
    "open_bracket_blanks": None,  # "(" then blanks
    "pairs_unclosed": "( 1 , ",
    "list_markers_one_line": "1) ",
    "dense_numbers": "3 ",
    "digits": "1",
    "versions": "1.",
    "placeholders": NUMBER_TOKEN + " ",
    "keywords": "speed heading gap ",
    "blanks_then_number": None,
    "exponents": "5 m^2 x ^ -3 1 deg/s² ",
    "caret_marks": "gap^5 m x^-2 km/h 12 m^3 s ",
    "powers_of_ten": "10^3 m 2×10^-3 s x^{2} ",
}


def _adversarial(kind: str) -> str:
    if kind == "bracket_blanks":
        return "(1" + " " * SIZE
    if kind == "open_bracket_blanks":
        return "[" + "\t" * SIZE + "1"
    if kind == "blanks_then_number":
        return " " * SIZE + "3 m"
    unit = ADVERSARIAL[kind]
    return unit * (SIZE // len(unit))


def _best_of(fn, repeats: int = 2, good_enough: float = 0.0) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
        if best < good_enough:
            break  # (a second run only to rule out a hiccup of a loaded machine)
    return best


@pytest.fixture(scope="module")
def budget_s() -> float:
    """`BUDGET_S`, or `LOAD_FACTOR` times this machine's time for the dense linear case when it is slower."""
    sc, text = NumberScanner(), _adversarial("dense_numbers")
    return max(BUDGET_S, LOAD_FACTOR * _best_of(lambda: sc.replace(text), repeats=3))


@pytest.mark.parametrize("kind", sorted(ADVERSARIAL))
def test_scanner_linear_time(kind, budget_s):
    text = _adversarial(kind)
    sc = NumberScanner()
    if kind == "placeholders":
        elapsed = _best_of(lambda: sc.placeholder_spans(text), good_enough=budget_s / 2)
    else:
        elapsed = _best_of(lambda: sc.replace(text), good_enough=budget_s / 2)
    assert elapsed < budget_s, f"{kind}: {len(text)} chars took {elapsed:.2f} s (budget {budget_s:.2f} s)"


@pytest.mark.parametrize("kind", ["dates", "clocks", "bracket_blanks", "list_markers_one_line", "keywords"])
def test_processor_linear_time(kind, budget_s):
    """Scanner plus tokeniser (the tokeniser alone takes about as long as the scan on these texts)."""
    from drivecode_hf import DriveCodeProcessor

    processor = _processor(DriveCodeProcessor)
    text = _adversarial(kind)
    elapsed = _best_of(lambda: processor(text=text), repeats=1)
    assert elapsed < 2 * budget_s, f"{kind}: processor on {len(text)} chars took {elapsed:.2f} s"
