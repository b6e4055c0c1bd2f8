"""Tests of `DriveCodeProcessor`: alignment of values under padding/truncation, arms, conversations, decode."""

from __future__ import annotations

import copy
import math
import os
import random
import re
import subprocess
import sys
import textwrap

import pytest
import torch
from _helpers_processor import TEMPLATES, driving_tokenizer, fmt, smollm2_tokenizer
from hypothesis import given, settings
from hypothesis import strategies as st

from drivecode_hf import DriveCodeProcessor, NumberTextConfig
from drivecode_hf.models.drivecode.number_text_drivecode import NUMBER_TOKEN

PAPER_IN = "The video length is 8 seconds. There are 5 vehicles ahead within a distance of 10.5 meters"
CONV = [
    {"from": "human", "value": "Speed 5 m/s, 3 cars ahead, gap 12.5 m. Predict the next waypoints."},
    {"from": "gpt", "value": "Waypoints: (1.5, -0.25), (3, 0.5). Target speed 6 m/s."},
    {"from": "human", "value": "And the steering?"},
    {"from": "gpt", "value": "Steering angle -0.12 rad."},
]


@pytest.fixture(scope="module")
def tok():
    return driving_tokenizer()


@pytest.fixture
def proc(tok):
    return DriveCodeProcessor(tokenizer=tok)


def values_at_tokens(batch, row, number_token_id):
    ids, vals = batch["input_ids"][row], batch["number_values"][row]
    return vals[ids == number_token_id].tolist()


def test_paper_example(proc):
    b = proc(PAPER_IN, return_tensors="pt")
    assert set(b.keys()) == {"input_ids", "attention_mask", "number_values", "number_pair_ids"}
    assert b["number_values"].dtype == torch.float32 and b["number_pair_ids"].dtype == torch.int64
    is_num = b["input_ids"] == proc.number_token_id
    assert is_num.sum() == 2
    assert b["number_values"][is_num].tolist() == [8.0, 10.5]
    assert torch.isnan(b["number_values"][~is_num]).all()
    assert (b["number_pair_ids"] == -1).all()
    assert proc.decode(b["input_ids"][0], b["number_values"][0], skip_special_tokens=True) == PAPER_IN
    assert "5 vehicles" in proc.decode(b["input_ids"][0])  # the count stays text


@pytest.mark.parametrize(
    ("text", "values", "decoded"),  # docs/processor.md, "Known limits"
    [
        # Thousands separators: the number stays text (it had been 1 and 0, decoded "1,0").
        ("a gap of 1,000 m", [], "a gap of 1,000 m"),
        # U+2212 is a sign (it had been text, and the number path saw +3.2); decode writes "-".
        ("steering −3.2 degrees", [-3.2], "steering -3.2 degrees"),
        ("The speed is 3.", [3.0], "The speed is 3."),  # a trailing dot is a full stop
        ("speed 90. km/h", [90.0], "speed 90. km/h"),  # ... so the unit after it is not the number's
    ],
)
def test_documented_limits_read_and_decode_as_documented(proc, text, values, decoded):
    b = proc(text, return_tensors="pt")
    is_num = b["input_ids"] == proc.number_token_id
    assert b["number_values"][is_num].tolist() == pytest.approx(values)
    assert proc.decode(b["input_ids"][0], b["number_values"][0], skip_special_tokens=True) == decoded


@pytest.mark.parametrize("side", ["left", "right"])
def test_padding_keeps_values_under_their_tokens(proc, side):
    texts = [PAPER_IN, "Waypoints (1.5, -2) and (3, 4) at speed 4 km/h", "No numbers here."]
    b = proc(texts, padding=True, padding_side=side, return_tensors="pt")
    for i, t in enumerate(texts):
        single = proc(t, return_tensors="pt")
        n = single["input_ids"].shape[1]
        row = slice(-n, None) if side == "left" else slice(0, n)
        for key in ("input_ids", "number_pair_ids"):
            assert torch.equal(b[key][i, row], single[key][0])
        assert torch.equal(
            b["number_values"][i, row].nan_to_num(7.0), single["number_values"][0].nan_to_num(7.0)
        )
        pad = b["attention_mask"][i] == 0
        assert torch.isnan(b["number_values"][i][pad]).all() and (b["number_pair_ids"][i][pad] == -1).all()
    assert b["attention_mask"][2].sum() < b["attention_mask"][0].sum()


def test_pair_ids(proc):
    b = proc("Waypoints (1.5, -2) and [3, 4], speed 4 km/h", return_tensors="pt")
    ids, pairs = b["input_ids"][0], b["number_pair_ids"][0]
    assert pairs[ids == proc.number_token_id].tolist() == [0, 0, 1, 1, -1]
    assert (pairs[ids != proc.number_token_id] == -1).all()


def test_explicit_values_match_extraction(proc):
    raw = proc(PAPER_IN, return_tensors="pt")
    placeholder = PAPER_IN.replace("8 seconds", f"{NUMBER_TOKEN} seconds").replace(
        "10.5 meters", f"{NUMBER_TOKEN} meters"
    )
    explicit = proc([placeholder], number_values=[[8, 10.5]], return_tensors="pt")
    for key in ("input_ids", "number_pair_ids", "attention_mask"):
        assert torch.equal(raw[key], explicit[key])
    assert torch.equal(raw["number_values"].nan_to_num(0), explicit["number_values"].nan_to_num(0))


def test_count_mismatch_names_sample_and_counts(proc):
    texts = ["ok", f"speed {NUMBER_TOKEN} m/s and gap {NUMBER_TOKEN} m"]
    with pytest.raises(
        ValueError, match=r"sample 1: the text has 2 <number_token> but number_values\[1\] has 1"
    ):
        proc(texts, number_values=[[], [3.0]])
    with pytest.raises(ValueError, match="sample 0: the text has 1 <number_token> but no number_values"):
        proc(f"speed {NUMBER_TOKEN}")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_values_rejected(proc, bad):
    with pytest.raises(ValueError, match=r"number_values\[0\]\[1\] = .* is not finite"):
        proc([f"a {NUMBER_TOKEN} b {NUMBER_TOKEN}"], number_values=[[1.0, bad]])


@pytest.mark.parametrize("side", ["left", "right"])
def test_truncation_keeps_alignment_and_drops_half_pairs(proc, side):
    text = "speed 1.25 m/s then (2.5, 3.5) and gap 4.75 m"
    full = proc(text)
    ids = full["input_ids"]
    positions = [i for i, t in enumerate(ids) if t == proc.number_token_id]
    # cut right between the two members of the pair (on the left, the kept <|bos|> takes one place)
    cut = positions[1] + 1 if side == "right" else len(ids) - positions[2] + 1
    b = proc(text, truncation=True, max_length=cut, truncation_side=side, return_tensors="pt")
    assert b["input_ids"].shape[1] == cut
    kept = values_at_tokens(b, 0, proc.number_token_id)
    assert kept == ([1.25, 2.5] if side == "right" else [3.5, 4.75])
    assert (b["number_pair_ids"] == -1).all()  # the pair lost a member
    expected_ids = ids[:cut] if side == "right" else ids[:1] + ids[-(cut - 1) :]
    assert b["input_ids"][0].tolist() == expected_ids


@pytest.mark.parametrize("side", ["left", "right"])
def test_truncation_keeps_the_tokenizers_special_tokens_as_the_tokenizer_does(proc, side):
    """The row was cut after the tokenizer had added `<|bos|>`, so left truncation cut it off; the tokenizer's own
    truncation keeps it. A text without quantities gives the tokenizer's ids; values stay under their tokens."""
    tok = proc.tokenizer
    text = "The car in lane 3 keeps its lane on route_07 in Town05 with 6 cameras."
    old_side = tok.truncation_side
    try:
        for limit in (1, 2, 5, 10):  # (1: the row is `<|bos|>` alone, as for the tokenizer)
            tok.truncation_side = side
            expected = tok(text, truncation=True, max_length=limit)["input_ids"]
            tok.truncation_side = old_side
            got = proc(text, truncation=True, max_length=limit, truncation_side=side)["input_ids"]
            assert got == expected, limit
            assert got[0] == tok.bos_token_id
    finally:
        tok.truncation_side = old_side
    numbers = "speed 1.25 m/s then (2.5, 3.5) and gap 4.75 m"
    b = proc(numbers, truncation=True, max_length=6, truncation_side=side)
    assert b["input_ids"][0] == tok.bos_token_id and len(b["input_ids"]) == 6
    assert proc.decode(b["input_ids"], b["number_values"]).startswith("<|bos|>")
    kept = [v for t, v in zip(b["input_ids"], b["number_values"]) if t == proc.number_token_id]
    assert kept == ([4.75] if side == "left" else [1.25])
    # A conversation (no special tokens added by the tokenizer) is cut as before.
    conv = proc([CONV], truncation=True, max_length=8, truncation_side=side)
    full = proc([CONV])
    assert conv["input_ids"][0] == (full["input_ids"][0][-8:] if side == "left" else full["input_ids"][0][:8])
    assert conv["labels"][0] == (full["labels"][0][-8:] if side == "left" else full["labels"][0][:8])
    # A tokenizer that also appends `<|eos|>` keeps both, on either side.
    import copy

    from tokenizers.processors import TemplateProcessing

    both = copy.deepcopy(tok)
    both._tokenizer.post_processor = TemplateProcessing(
        single=f"{both.bos_token} $A {both.eos_token}",
        special_tokens=[(both.bos_token, both.bos_token_id), (both.eos_token, both.eos_token_id)],
    )
    for limit in (2, 7):  # (2: `<|bos|> <|eos|>` alone)
        both.truncation_side = side
        expected = both(text, truncation=True, max_length=limit)["input_ids"]
        both.truncation_side = "right"
        got = DriveCodeProcessor(tokenizer=both)(
            text, truncation=True, max_length=limit, truncation_side=side
        )
        assert got["input_ids"] == expected
        assert expected[0] == both.bos_token_id and expected[-1] == both.eos_token_id


def test_conversation_labels_mask_all_but_assistant(proc, tok):
    b = proc([CONV], return_tensors="pt")
    assert "labels" in b
    labels, ids = b["labels"][0], b["input_ids"][0]
    keep = labels != -100
    assert torch.equal(labels[keep], ids[keep])
    labelled = proc.decode(ids[keep], b["number_values"][0][keep])
    assert labelled == f"Waypoints: (1.5, -0.25), (3, 0.5). Target speed 6 m/s.{tok.eos_token}\n" + (
        f"Steering angle -0.12 rad.{tok.eos_token}\n"
    )
    # number values through the whole dialogue, in order; counts stay text
    assert values_at_tokens(b, 0, proc.number_token_id) == pytest.approx(
        [5.0, 12.5, 1.5, -0.25, 3.0, 0.5, 6.0, -0.12]
    )
    assert "3 cars" in proc.decode(ids)
    # the role/content form gives the same encoding
    roles = [{"role": {"human": "user", "gpt": "assistant"}[m["from"]], "content": m["value"]} for m in CONV]
    b2 = proc([roles], return_tensors="pt")
    assert torch.equal(b["input_ids"], b2["input_ids"]) and torch.equal(b["labels"], b2["labels"])


def test_conversation_padding_labels(proc):
    b = proc([CONV, CONV[:2]], padding=True, padding_side="left", return_tensors="pt")
    pad = b["attention_mask"] == 0
    assert pad.any() and (b["labels"][pad] == -100).all()
    assert (b["number_pair_ids"][1][b["input_ids"][1] == proc.number_token_id] >= 0).sum() == 4


def test_generation_prompt_has_no_labels(proc, tok):
    b = proc([CONV[:1]], add_generation_prompt=True, return_tensors="pt")
    assert "labels" not in b
    assert proc.decode(b["input_ids"][0]).endswith("<|assistant|>\n")


def test_continue_final_message_leaves_the_prefill_open(proc, tok):
    prefill = [
        {"role": "user", "content": "Ego speed 21.3 m/s. Predict."},
        {"role": "assistant", "content": "Speed: 3.5 m"},
    ]
    b = proc([prefill], continue_final_message=True, return_tensors="pt")
    assert "labels" not in b and values_at_tokens(b, 0, proc.number_token_id) == [pytest.approx(21.3), 3.5]
    # The stock rendering of a prefill, numbers as <number_token>.
    stock = tok.apply_chat_template(prefill, tokenize=False, continue_final_message=True)
    assert tok.decode(b["input_ids"][0]) == stock.replace("21.3", "<number_token>").replace(
        "3.5", "<number_token>"
    )
    assert proc.decode(b["input_ids"][0], b["number_values"][0]) == stock
    with pytest.raises(ValueError, match="continue_final_message=True leaves the final message open"):
        proc([prefill], continue_final_message=True, add_generation_prompt=True)
    # A chat of the assistant's message alone keeps the template's head (BOS, header), as in transformers.
    alone = prefill[1:]
    got = proc([alone], continue_final_message=True, return_tensors="pt")
    want = tok.apply_chat_template(alone, tokenize=False, continue_final_message=True)
    assert want.startswith("<|bos|><|assistant|>")
    assert proc.decode(got["input_ids"][0], got["number_values"][0]) == want
    # A template whose history header differs from its generation prompt is rendered as transformers does.
    think = (
        "{% for m in messages %}{% if m['role'] == 'assistant' %}<|assistant|>\n<think></think>\n"
        "{% else %}<|user|>\n{% endif %}{{ m['content'] | trim }}<|eos|>\n{% endfor %}"
        "{% if add_generation_prompt %}<|assistant|>\n{% endif %}"
    )
    padded = [prefill[0], {"role": "assistant", "content": "Speed: 3.5 m "}]
    got = proc([padded], continue_final_message=True, chat_template=think, return_tensors="pt")
    want = tok.apply_chat_template(padded, tokenize=False, continue_final_message=True, chat_template=think)
    assert want.endswith("<think></think>\nSpeed: 3.5 m")
    assert proc.decode(got["input_ids"][0], got["number_values"][0]) == want
    with pytest.raises(
        ValueError, match="continue_final_message must be True or False, got 'reasoning_content'"
    ):
        proc([prefill], continue_final_message="reasoning_content")
    with pytest.raises(ValueError, match="needs conversations, not plain text"):
        proc("Speed: 3 m", continue_final_message=True)
    # apply_chat_template: the stock text when not tokenizing, __call__'s inputs when tokenizing.
    assert proc.apply_chat_template(prefill, continue_final_message=True) == stock
    ids = proc.apply_chat_template(prefill, continue_final_message=True, tokenize=True, return_tensors="pt")
    assert torch.equal(ids, b["input_ids"])


def test_mixed_batch_takes_each_samples_special_tokens(proc):
    """A batch mixing a plain text and a conversation encodes each as it is encoded alone: the plain text keeps the
    `<|bos|>` the tokenizer adds (`add_special_tokens` had been decided once, False, for the whole batch)."""
    text, conv = "Speed 5 m/s.", CONV[:2]
    batch = proc([text, conv, text])
    for row, sample in zip(range(3), [text, conv, text]):
        alone = proc(sample, return_labels=False)
        for key in ("input_ids", "number_values", "number_pair_ids"):
            assert batch[key][row] == pytest.approx(alone[key], nan_ok=True), (row, key)
    assert batch["input_ids"][0][0] == proc.tokenizer.bos_token_id
    # An explicit add_special_tokens is still one setting for the whole batch.
    off = proc([text, conv], add_special_tokens=False)
    assert off["input_ids"][0] == proc(text, add_special_tokens=False)["input_ids"]


def test_conversation_pair_ids_unique_across_turns(proc):
    conv = [{"from": "human", "value": "at (1, 2)"}, {"from": "gpt", "value": "go to (3, 4)"}]
    b = proc([conv], return_tensors="pt")
    assert b["number_pair_ids"][0][b["input_ids"][0] == proc.number_token_id].tolist() == [0, 0, 1, 1]


def test_arms_from_same_raw_data(proc):
    """drivecode/xval: all tokens; text: none; variant: assistant only; variant2: prompt only."""
    n_tokens = {}
    decoded = {}
    for mode in ("drivecode", "xval", "text", "variant", "variant2"):
        b = proc([CONV], number_mode=mode, return_tensors="pt")
        n_tokens[mode] = int((b["input_ids"] == proc.number_token_id).sum())
        decoded[mode] = proc.decode(b["input_ids"][0], b["number_values"][0])
    assert n_tokens == {"drivecode": 8, "xval": 8, "text": 0, "variant": 6, "variant2": 2}
    # every arm sees the same text once numbers are written back
    assert len(set(decoded.values())) == 1
    b = proc(PAPER_IN, number_mode="variant")  # plain text is prompt
    assert proc.number_token_id not in b["input_ids"]


def test_text_arm_writes_at_decode_precision(tok):
    proc = DriveCodeProcessor(tokenizer=tok, number_mode="text")
    b = proc("speed 3.14159 m/s, heading 2.000 deg")
    assert proc.decode(b["input_ids"], skip_special_tokens=True) == "speed 3.14 m/s, heading 2 deg"
    assert all(math.isnan(v) for v in b["number_values"])
    explicit = proc([f"speed {NUMBER_TOKEN} m/s"], number_values=[[3.14159]])
    assert proc.decode(explicit["input_ids"][0], skip_special_tokens=True) == "speed 3.14 m/s"


def test_text_arm_separates_adjacent_placeholders_as_decode_does(proc):
    """`<number_token><number_token>` with -0.05 and 0.01: decode writes "-0.05 0.01" (`NumberScanner.fill`); the
    text arm, and the prompt side of `variant`, had spliced them glued ("-0.050.01", read back as one number)."""
    text, values = f"Offsets {NUMBER_TOKEN}{NUMBER_TOKEN} m", [[-0.05, 0.01]]
    b = proc(text, number_values=values)
    assert proc.decode(b["input_ids"], b["number_values"], skip_special_tokens=True) == "Offsets -0.05 0.01 m"
    t = proc(text, number_values=values, number_mode="text")
    written = proc.tokenizer.decode(t["input_ids"], skip_special_tokens=True)
    assert written == "Offsets -0.05 0.01 m"
    assert [s.value for s in proc.extract_numbers(written)] == [-0.05, 0.01]
    conv = [{"role": "user", "content": text}, {"role": "assistant", "content": f"Go {NUMBER_TOKEN} m"}]
    v = proc([conv], number_values=[[-0.05, 0.01, 2.0]], number_mode="variant")
    assert "Offsets -0.05 0.01 m" in proc.tokenizer.decode(v["input_ids"][0], skip_special_tokens=True)
    # Placeholders with text between them are written as before.
    t = proc(f"x {NUMBER_TOKEN}, {NUMBER_TOKEN} m", number_values=[[1.5, 2.0]], number_mode="text")
    assert proc.tokenizer.decode(t["input_ids"], skip_special_tokens=True) == "x 1.5, 2 m"


def test_normalisation_and_units_round_trip(tok):
    cfg = NumberTextConfig(convert_units=True, normalization="zscore")
    proc = DriveCodeProcessor(tokenizer=tok, number_config=cfg)
    stats = proc.fit_normalization([f"speed {v} m/s, gap {2 * v} m" for v in range(10)] + [CONV])
    assert proc.number_config["normalization_stats"]["speed"] == stats["speed"]
    text = "speed 36 km/h, gap 7.25 m"
    b = proc(text, return_tensors="pt")
    vals = values_at_tokens(b, 0, proc.number_token_id)
    assert vals[0] == pytest.approx((10.0 - stats["speed"]["mean"]) / stats["speed"]["std"], rel=1e-5)
    assert proc.decode(b["input_ids"][0], b["number_values"][0], skip_special_tokens=True) == text
    assert proc.postprocess_numbers(b["input_ids"][0], b["number_values"][0]) == pytest.approx(
        [36.0, 7.25], rel=1e-5
    )
    assert proc.postprocess_numbers(b["input_ids"], b["number_values"], to_canonical=True)[
        0
    ] == pytest.approx([10.0, 7.25], rel=1e-5)


def test_km_per_hours_is_normalised_as_a_speed(tok):
    """ "90 km/hours" had no unit: fed as a unit-less scalar (90, not normalised with the speed statistics nor converted
    to m/s); it is a speed now, converted, normalised and written back in km/hours."""
    cfg = NumberTextConfig(
        convert_units=True, normalization="zscore", normalization_stats={"speed": {"mean": 20.0, "std": 5.0}}
    )
    proc = DriveCodeProcessor(tokenizer=tok, number_config=cfg)
    for text in ("cruising at 90 km/hours", "cruising at 90 km/hrs"):
        b = proc(text, return_tensors="pt")
        assert values_at_tokens(b, 0, proc.number_token_id) == pytest.approx([1.0]), text  # (25 m/s - 20) / 5
        assert proc.decode(b["input_ids"][0], b["number_values"][0], skip_special_tokens=True) == text


def test_decode_kind_inferred_from_generated_context(tok):
    """A generated <number_token> is de-normalised with the kind its context implies."""
    cfg = NumberTextConfig(
        normalization="zscore",
        normalization_stats={"speed": {"mean": 10.0, "std": 2.0}, "coordinate": {"mean": 0.0, "std": 5.0}},
    )
    proc = DriveCodeProcessor(tokenizer=tok, number_config=cfg)
    ids = tok.encode(
        f"go to ({NUMBER_TOKEN}, {NUMBER_TOKEN}) at {NUMBER_TOKEN} m/s", add_special_tokens=False
    )
    assert proc.decode(ids, number_values=[1.0, -0.5, 0.5]) == "go to (5, -2.5) at 11 m/s"
    aligned = [1.0 if t == proc.number_token_id else float("nan") for t in ids]
    assert proc.batch_decode([ids], number_values=[aligned]) == ["go to (5, 5) at 12 m/s"]
    assert proc.decode(ids) == f"go to ({NUMBER_TOKEN}, {NUMBER_TOKEN}) at {NUMBER_TOKEN} m/s"
    with pytest.raises(ValueError, match="3 <number_token> in the ids but 2 values"):
        proc.decode(ids, number_values=[1.0, 2.0])


def test_skip_special_tokens_does_not_change_a_decoded_numbers_reading(tok):
    """A special token the model wrote between a keyword and a number: `decode(skip_special_tokens=True)` had read
    the kind without it ("Speed: <number_token> m/s", labelled speed: 20) where `postprocess_numbers` and the
    default decode read it as a line break (no label: 10), so the pipeline's text and numbers disagreed."""
    cfg = NumberTextConfig(
        normalization="zscore",
        normalization_stats={"speed": {"mean": 0.0, "std": 10.0}, "speed@speed": {"mean": 0.0, "std": 20.0}},
    )
    proc = DriveCodeProcessor(tokenizer=tok, number_config=cfg)
    eos = tok.eos_token
    for text, skipped, kept in [
        (f"Speed:{eos} {NUMBER_TOKEN} m/s", "Speed: 10 m/s", f"Speed:{eos} 10 m/s"),
        (f"{NUMBER_TOKEN}{eos} m/s", "1 m/s", f"1{eos} m/s"),
        (
            f"{tok.bos_token}Speed: {NUMBER_TOKEN} m/s{eos}",
            "Speed: 20 m/s",
            f"{tok.bos_token}Speed: 20 m/s{eos}",
        ),
    ]:
        ids = tok.encode(text, add_special_tokens=False)
        values = [1.0 if t == proc.number_token_id else math.nan for t in ids]
        assert proc.decode(ids, values, skip_special_tokens=True) == skipped
        assert proc.decode(ids, values) == kept
        assert proc.postprocess_numbers(ids, values) == [float(re.search(r"-?[\d.]+", skipped).group())]
    # With a prefill read as context, the same.
    ids = tok.encode(f"{eos} {NUMBER_TOKEN} m/s", add_special_tokens=False)
    values = [1.0 if t == proc.number_token_id else math.nan for t in ids]
    assert proc.decode(ids, values, skip_special_tokens=True, context="Speed:") == " 10 m/s"
    assert proc.postprocess_numbers(ids, values, context="Speed:") == [10.0]


def test_decode_keeps_adjacent_generated_numbers_apart(proc, tok):
    """A generated `<number_token><number_token>` decoded as "-0.050.01", which re-encodes to other values."""
    ids = tok.encode(f"Lateral offsets: {NUMBER_TOKEN}{NUMBER_TOKEN} m", add_special_tokens=False)
    assert ids.count(proc.number_token_id) == 2
    aligned = [-0.05 if t == proc.number_token_id else math.nan for t in ids]
    aligned[len(ids) - 1 - ids[::-1].index(proc.number_token_id)] = 0.01
    text = proc.decode(ids, number_values=aligned)
    assert text == "Lateral offsets: -0.05 0.01 m"
    assert proc.batch_decode([ids], number_values=[aligned]) == [text]
    b = proc(text, return_tensors="pt")
    assert values_at_tokens(b, 0, proc.number_token_id) == pytest.approx([-0.05, 0.01])


def test_decode_keeps_a_generated_number_apart_from_the_word_before(proc, tok):
    """A model that generates "speed" then `<number_token>` (5) had decoded "speed5", which re-encodes as text (an
    identifier); decode and the text arm now write "speed 5", which re-encodes as the same value."""
    text = f"Predicted speed{NUMBER_TOKEN} m/s"
    ids = tok.encode(text, add_special_tokens=False)
    aligned = [5.25 if t == proc.number_token_id else math.nan for t in ids]
    decoded = proc.decode(ids, number_values=aligned)
    assert decoded == "Predicted speed 5.25 m/s"
    b = proc(decoded, return_tensors="pt")
    assert values_at_tokens(b, 0, proc.number_token_id) == pytest.approx([5.25])
    t = proc(text, number_values=[[5.25]], number_mode="text")
    assert proc.tokenizer.decode(t["input_ids"], skip_special_tokens=True) == decoded


def test_number_metadata_outside_model_inputs(proc):
    spans = proc.extract_numbers("speed 5 km/h with 2 cars")
    assert [(s.text, s.is_quantity, s.kind, s.unit, s.reason) for s in spans] == [
        ("5", True, "speed", "km/h", "quantity"),
        ("2", False, "", "", "count"),
    ]
    text, values, qspans = proc.encode_numbers("speed 5 km/h with 2 cars")
    assert text == f"speed {NUMBER_TOKEN} km/h with 2 cars" and values == [5.0] and len(qspans) == 1


def test_adds_number_token_when_missing():
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    backend = Tokenizer(models.BPE())
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    backend.train_from_iterator(
        ["speed 5 m/s", "gap 3 m"] * 50,
        trainers.BpeTrainer(
            vocab_size=300,
            special_tokens=["<|pad|>"],
            show_progress=False,
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        ),
    )
    bare = PreTrainedTokenizerFast(tokenizer_object=backend, pad_token="<|pad|>")
    assert NUMBER_TOKEN not in bare.get_vocab()
    before = len(bare)
    proc = DriveCodeProcessor(tokenizer=bare)
    assert len(bare) == before + 1
    assert bare.convert_tokens_to_ids(NUMBER_TOKEN) == proc.number_token_id == before
    assert proc("speed 5 m/s")["input_ids"].count(proc.number_token_id) == 1
    assert DriveCodeProcessor(tokenizer=bare).number_token_id == before  # not added twice


def test_bad_arguments(proc):
    with pytest.raises(ValueError, match="number_mode='digits'"):
        proc("a", number_mode="digits")
    with pytest.raises(ValueError, match="return_labels=True needs conversations"):
        proc("a", return_labels=True)
    with pytest.raises(ValueError, match="unknown role 'robot'"):
        proc([[{"from": "robot", "value": "x"}]])
    with pytest.raises(ValueError, match="different lengths"):
        proc(["a", "a much longer text here"], return_tensors="pt")
    with pytest.raises(TypeError, match="unexpected arguments \\['bogus'\\]"):
        proc("a", bogus=1)


def test_text_only_needs_no_image_processor(proc):
    assert proc.get_attributes() == ["tokenizer"]
    assert DriveCodeProcessor.get_attributes() == ["tokenizer", "image_processor"]
    with pytest.raises(ValueError, match="no image processor"):
        proc("a", images=[object()])


def test_save_and_auto_load(proc, tmp_path):
    from transformers import AutoProcessor

    proc.number_config["precision"]["speed"] = 3
    proc = DriveCodeProcessor(
        tokenizer=proc.tokenizer, number_config=proc.number_config, number_mode="variant"
    )
    proc.save_pretrained(tmp_path)
    files = set(os.listdir(tmp_path))
    assert {"processing_drivecode.py", "number_text_drivecode.py", "processor_config.json"} <= files
    loaded = AutoProcessor.from_pretrained(tmp_path)
    assert type(loaded) is DriveCodeProcessor
    assert loaded.number_mode == "variant" and loaded.number_config == proc.number_config
    assert loaded.get_attributes() == ["tokenizer"]
    b1, b2 = proc([CONV], return_tensors="pt"), loaded([CONV], return_tensors="pt")
    assert torch.equal(b1["input_ids"], b2["input_ids"]) and torch.equal(b1["labels"], b2["labels"])


def test_the_scanner_version_is_saved_and_another_one_is_warned_about_at_load(proc, tmp_path, caplog):
    """A folder saved before a scanner change had been read with the new rules silently."""
    import json

    from drivecode_hf.models.drivecode.number_text_drivecode import NUMBER_SCANNER_VERSION

    proc.save_pretrained(tmp_path)
    path = tmp_path / "processor_config.json"
    saved = json.loads(path.read_text())
    assert saved["number_scanner_version"] == NUMBER_SCANNER_VERSION
    for version, warned in [
        (NUMBER_SCANNER_VERSION, False),
        (NUMBER_SCANNER_VERSION - 1, True),
        (NUMBER_SCANNER_VERSION - 2, True),
        (None, False),
    ]:
        if version is None:
            # (a folder saved before the field existed)
            saved.pop("number_scanner_version")
        else:
            saved["number_scanner_version"] = version
        path.write_text(json.dumps(saved))
        caplog.clear()
        with caplog.at_level("WARNING"):
            loaded = DriveCodeProcessor.from_pretrained(tmp_path)
        assert (f"saved with number scanner version {version}, this code's is" in caplog.text) == warned
        assert loaded.number_scanner_version == NUMBER_SCANNER_VERSION
    saved["number_scanner_version"] = "2"
    path.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="number_scanner_version must be a whole number, got '2'"):
        DriveCodeProcessor.from_pretrained(tmp_path)


def test_with_image_processor_slot(tok, tmp_path):
    pytest.importorskip("PIL")
    from transformers import SiglipImageProcessorPil

    proc = DriveCodeProcessor(tokenizer=tok, image_processor=SiglipImageProcessorPil())
    assert proc.get_attributes() == ["tokenizer", "image_processor"]
    proc.save_pretrained(tmp_path)
    loaded = DriveCodeProcessor.from_pretrained(tmp_path)
    assert loaded.get_attributes() == ["tokenizer", "image_processor"]
    assert type(loaded.image_processor).__name__ == "SiglipImageProcessorPil"


def test_remote_code_files_are_self_contained(proc, tmp_path):
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    proc.save_pretrained(tmp_path)
    for name in ("processing_drivecode.py", "number_text_drivecode.py"):
        source = (tmp_path / name).read_text()
        assert "import drivecode_hf" not in source and "from drivecode_hf" not in source
    cls = get_class_from_dynamic_module("processing_drivecode.DriveCodeProcessor", str(tmp_path))
    assert cls is not DriveCodeProcessor and cls.__module__.startswith("transformers_modules")
    remote = cls.from_pretrained(tmp_path)
    b = remote(PAPER_IN)
    assert remote.decode(b["input_ids"], b["number_values"], skip_special_tokens=True) == PAPER_IN
    assert b["input_ids"] == proc(PAPER_IN)["input_ids"]


@pytest.mark.slow
def test_remote_code_load_without_package(proc, tmp_path):
    proc.save_pretrained(tmp_path)
    script = textwrap.dedent(
        f"""
        import sys, importlib.abc
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "drivecode_hf":
                    raise ImportError("drivecode_hf is blocked")
        sys.meta_path.insert(0, Block())
        from transformers import AutoProcessor
        p = AutoProcessor.from_pretrained({str(tmp_path)!r}, trust_remote_code=True)
        assert type(p).__module__.startswith("transformers_modules"), type(p).__module__
        b = p({PAPER_IN!r})
        print(p.decode(b["input_ids"], b["number_values"], skip_special_tokens=True))
        """
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_MODULES_CACHE": str(tmp_path / "modules")}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == PAPER_IN


# ----------------------------------------------------------------------------------------------------------
# Property-based round trip
# ----------------------------------------------------------------------------------------------------------

_value = st.floats(min_value=-999.0, max_value=999.0, allow_nan=False).map(lambda v: round(v, 2))
_fields = ("speed", "acc", "dist", "angle", "time", "kmh", "x", "y", "x2", "y2")


@settings(max_examples=60, deadline=None)
@given(
    template=st.sampled_from(TEMPLATES),
    values=st.fixed_dictionaries({k: _value for k in _fields}),
    count=st.integers(1, 9),
    normalization=st.sampled_from(["raw", "zscore", "symlog"]),
    convert_units=st.booleans(),
)
def test_round_trip_property(template, values, count, normalization, convert_units):
    tok = driving_tokenizer()
    cfg = NumberTextConfig(
        convert_units=convert_units,
        normalization=normalization,
        normalization_stats={
            k: {"mean": 3.0, "std": 7.0} for k in ("speed", "distance", "coordinate", "angle")
        },
    )
    proc = DriveCodeProcessor(tokenizer=tok, number_config=cfg)
    text = template.format(count=count, **{k: fmt(v) for k, v in values.items()})
    b = proc(text, return_tensors="pt")
    assert proc.decode(b["input_ids"][0], b["number_values"][0], skip_special_tokens=True) == text
    expected = [s.value for s in proc.extract_numbers(text) if s.is_quantity]
    assert proc.postprocess_numbers(b["input_ids"][0], b["number_values"][0]) == pytest.approx(
        expected, abs=5e-3
    )
    assert len(expected) == int((b["input_ids"] == proc.number_token_id).sum())


def test_random_batch_left_padding_round_trip(proc):
    rng = random.Random(3)
    texts = [t.format(count=2, **{k: fmt(rng.uniform(-9, 9)) for k in _fields}) for t in TEMPLATES]
    b = proc(texts, padding=True, padding_side="left", return_tensors="pt")
    assert proc.batch_decode(b["input_ids"], b["number_values"], skip_special_tokens=True) == texts


# ----------------------------------------------------------------------------------------------------------
# Real tokenizer
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_smollm2_tokenizer():
    tok = smollm2_tokenizer()
    n_extra = len(tok.extra_special_tokens)
    proc = DriveCodeProcessor(tokenizer=tok)  # adds <number_token>, keeping the existing extra special tokens
    assert len(tok.extra_special_tokens) == n_extra + 1 and proc.number_token_id == len(tok) - 1
    b = proc([PAPER_IN, "speed 3 m/s"], padding=True, padding_side="left", return_tensors="pt")
    assert (b["input_ids"] == proc.number_token_id).sum() == 3
    assert proc.batch_decode(b["input_ids"], b["number_values"], skip_special_tokens=True) == [
        PAPER_IN,
        "speed 3 m/s",
    ]
    c = proc([CONV], return_tensors="pt")
    keep = c["labels"][0] != -100
    labelled = proc.decode(c["input_ids"][0][keep], c["number_values"][0][keep], skip_special_tokens=True)
    assert "Waypoints: (1.5, -0.25), (3, 0.5). Target speed 6 m/s." in labelled
    assert "Predict" not in labelled and "Steering angle -0.12 rad." in labelled


def test_benchmark_tiny_runs(monkeypatch, capsys):
    import runpy
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_processor.py"
    # (its sibling modules, `_args`: `python benchmarks/bench_processor.py` puts the folder first on sys.path)
    monkeypatch.syspath_prepend(str(script.parent))
    monkeypatch.setattr(sys, "argv", [str(script), "--tiny", "--n", "128"])
    runpy.run_path(str(script), run_name="__main__")
    out = capsys.readouterr().out
    assert "prompts: 128" in out and "processor / tokenizer throughput (median of 1 per-pair ratios)" in out


def test_explicit_conversation_values_match_extraction(tok):
    proc = DriveCodeProcessor(tokenizer=tok, number_config={"normalization": "zscore"})
    raw_stats = proc.fit_normalization([CONV])
    scanner = proc.scanner
    placeholdered, values = [], []
    for turn in CONV:
        text, _, spans = scanner.replace(turn["value"])  # raw mode: the values are the written ones
        placeholdered.append({"from": turn["from"], "value": text})
        values += [sp.value for sp in spans]
    assert proc.fit_normalization([placeholdered], number_values=[values]) == raw_stats
    for mode in ("drivecode", "variant", "variant2", "text"):
        a = proc([CONV], number_mode=mode, return_tensors="pt")
        b = proc([placeholdered], number_values=[values], number_mode=mode, return_tensors="pt")
        assert torch.equal(a["input_ids"], b["input_ids"]) and torch.equal(a["labels"], b["labels"])
        assert torch.equal(a["number_values"].nan_to_num(9.0), b["number_values"].nan_to_num(9.0))
        assert torch.equal(a["number_pair_ids"], b["number_pair_ids"])
    with pytest.raises(
        ValueError, match="sample 0: the text has 8 <number_token> but number_values\\[0\\] has 7"
    ):
        proc([placeholdered], number_values=[values[:-1]])


def _sentencepiece_style_tokenizer():
    """A tokenizer built like Llama-2's / Mistral's `tokenizer.json` (Metaspace pre-tokenizer; Replace, ByteFallback,
    Fuse and a one-space left `Strip` decoder), trained offline on the driving corpus."""
    from _helpers_processor import driving_corpus
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    backend = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True))
    backend.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="first", split=False),
            pre_tokenizers.Digits(individual_digits=True),
        ]
    )
    backend.decoder = decoders.Sequence(
        [
            decoders.Replace("▁", " "),
            decoders.ByteFallback(),
            decoders.Fuse(),
            decoders.Strip(content=" ", left=1, right=0),
        ]
    )
    backend.train_from_iterator(
        driving_corpus(500), trainers.BpeTrainer(vocab_size=800, special_tokens=["<unk>", "<s>", "</s>"])
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=backend, bos_token="<s>", eos_token="</s>", unk_token="<unk>", pad_token="</s>"
    )


@pytest.mark.parametrize(
    "text",
    [
        "The speed is 5 m/s and the gap 12.5 m ahead",
        "5 m ahead",
        "Predict the waypoints. Answer: [(1.5, -0.25), (3, 0.5)] and target speed 6 mph.",
    ],
)
def test_decode_keeps_the_space_after_a_number_with_sentencepiece_style_tokenizers(text):
    """Decoding each run between number tokens on its own let such decoders strip the space after every number
    ("5 m/s" came back as "5m/s"); the tokenizer alone decodes the same ids with the space."""
    tokenizer = _sentencepiece_style_tokenizer()
    processor = DriveCodeProcessor(tokenizer=tokenizer)
    enc = processor(text)
    assert tokenizer.decode(tokenizer(text)["input_ids"], skip_special_tokens=True) == text
    assert processor.decode(enc["input_ids"], enc["number_values"], skip_special_tokens=True) == text
    assert processor.postprocess_numbers(enc["input_ids"], enc["number_values"]) == [
        sp.value for sp in processor.encode_numbers(text)[2]
    ]


def test_decode_with_byte_level_bpe_is_the_tokenizers_text_around_each_number(proc, tok):
    """The project's byte-level BPE decodes each token's bytes as they are: the same text as the tokenizer's own
    decode of the placeholder text, special tokens skipped or kept."""
    text = f"{tok.bos_token}Speed: 5 m/s,  gap 12.5 m.\nSteering: -0.1 degrees{tok.eos_token}"
    enc = proc(text, allow_special_tokens=True, add_special_tokens=False)
    for skip in (True, False):
        placeholder = tok.decode(enc["input_ids"], skip_special_tokens=False)
        if skip:
            placeholder = placeholder.replace(tok.bos_token, "").replace(tok.eos_token, "")
        assert proc.decode(enc["input_ids"], skip_special_tokens=skip) == placeholder
        written = text.replace(tok.bos_token, "").replace(tok.eos_token, "") if skip else text
        assert proc.decode(enc["input_ids"], enc["number_values"], skip_special_tokens=skip) == written


def test_decode_without_values_does_not_scan_the_text_for_kinds(proc, tok, monkeypatch):
    """Without values `decode` only writes `<number_token>` back: it had also scanned the text for the numbers'
    kinds, which only values need (a scan a decode, a streamer's at every step)."""
    from drivecode_hf.models.drivecode.number_text_drivecode import NumberScanner

    text = f"Speed: 5 m/s, gap 12.5 m, heading -3 degrees{tok.eos_token}"
    enc = proc(text, allow_special_tokens=True, add_special_tokens=False)
    ids, values = enc["input_ids"], enc["number_values"]
    scans, scan = [], NumberScanner.scan
    monkeypatch.setattr(NumberScanner, "scan", lambda self, t: scans.append(1) or scan(self, t))
    assert proc.decode(ids, values, skip_special_tokens=True) == text.replace(tok.eos_token, "")
    assert len(scans) == 1
    scans.clear()
    assert proc.decode(ids, skip_special_tokens=True) == tok.decode(ids).replace(tok.eos_token, "")
    assert not scans


def test_apply_chat_template_uses_the_template_of_call_and_routes_tokenize_through_call(proc, tok):
    """`ProcessorMixin.apply_chat_template` ignored the tokenizer's template (which `processor(conversation)` uses)
    and with `tokenize=True` passed `videos=` / `audio=` to `__call__` (a TypeError). TRL calls it."""
    conv = [{"role": "user", "content": "Speed 5 m/s?"}, {"role": "assistant", "content": "Go 6 m/s."}]
    rendered = proc.apply_chat_template(conv)
    assert rendered == tok.apply_chat_template(conv, tokenize=False)
    assert "Speed 5 m/s?" in rendered  # numbers as written
    llava = [{"from": "human", "value": "Speed 5 m/s?"}, {"from": "gpt", "value": "Go 6 m/s."}]
    assert proc.apply_chat_template([llava, conv[:1]], add_generation_prompt=True) == [
        tok.apply_chat_template(conv, tokenize=False, add_generation_prompt=True),
        tok.apply_chat_template(conv[:1], tokenize=False, add_generation_prompt=True),
    ]
    out = proc.apply_chat_template(conv, tokenize=True, return_dict=True)
    expected = proc(conv)
    assert set(out) == set(expected) and all(out[k] == expected[k] for k in expected)
    assert proc.apply_chat_template(conv, tokenize=True) == expected["input_ids"]
    prompt = proc.apply_chat_template(
        [conv[:1], conv],
        tokenize=True,
        return_dict=True,
        return_tensors="pt",
        padding=True,
        add_generation_prompt=True,
    )
    want = proc([conv[:1], conv], return_tensors="pt", padding=True, add_generation_prompt=True)
    assert torch.equal(prompt["input_ids"], want["input_ids"]) and "labels" not in prompt
    # An explicit template renders both ways.
    other = "{% for m in messages %}{{ m['role'] + ': ' + m['content'] + eos_token }}{% endfor %}"
    assert (
        proc.apply_chat_template(conv, chat_template=other)
        == f"user: Speed 5 m/s?{tok.eos_token}assistant: Go 6 m/s.{tok.eos_token}"
    )
    ids = proc.apply_chat_template(conv, chat_template=other, tokenize=True)
    assert proc.decode(ids, number_values=[5.0, 6.0]) == proc.apply_chat_template(conv, chat_template=other)
    with pytest.raises(ValueError, match="tools=.* is not supported"):
        proc.apply_chat_template(conv, tools=[{"name": "brake"}])
    with pytest.raises(TypeError, match="not a string"):
        proc.apply_chat_template("Speed 5 m/s")
    with pytest.raises(TypeError, match="not a string"):
        proc.apply_chat_template([conv, "Speed 5 m/s"])
    # Typed content parts (which only __call__ refuses) render as ProcessorMixin renders them.
    typed = [{"role": "user", "content": [{"type": "text", "text": "Speed 5 m/s?"}]}]
    parts = "{% for m in messages %}{{ m['role'] + ': ' + m['content'][0]['text'] }}{% endfor %}"
    assert proc.apply_chat_template(typed, chat_template=parts) == "user: Speed 5 m/s?"
    # The stock signature's other keywords: accepted (nothing to sanitise: __call__ refuses control tokens) or named.
    assert (
        proc.apply_chat_template(conv, tokenize=True, sanitize_control_tokens=True) == expected["input_ids"]
    )
    with pytest.raises(ValueError, match="load_audio_from_video=True is not supported"):
        proc.apply_chat_template(conv, load_audio_from_video=True)
    for empty in ([], [[]]):  # errors that say what is wrong, not an IndexError or a rendered "<bos>"
        with pytest.raises((TypeError, ValueError), match="empty list|non-empty list"):
            proc.apply_chat_template(empty)


def test_the_first_answer_token_is_labelled_when_the_generation_prompt_ends_with_a_space(tok):
    """Byte-level BPE glues the prompt's last space to the first answer word (" the"), whose offset starts in the
    prompt: labelling only tokens that *start* inside the assistant turn had left that word untrained."""
    template = (
        "{% for m in messages %}{% if m['role'] == 'user' %}{{ 'User: ' + m['content'] + '\\n' }}"
        "{% else %}{{ 'Assistant: ' + m['content'] + eos_token + '\\n' }}{% endif %}{% endfor %}"
        "{% if add_generation_prompt %}{{ 'Assistant: ' }}{% endif %}"
    )
    proc = DriveCodeProcessor(tokenizer=tok, chat_template=template)
    conv = [
        {"role": "user", "content": "Speed 5 m/s?"},
        {"role": "assistant", "content": "the car brakes to 4 m/s."},
        {"role": "user", "content": "And now?"},
        {"role": "assistant", "content": "the car keeps 4 m/s."},
    ]
    enc = proc(conv)
    ids, labels = enc["input_ids"], enc["labels"]
    kept = [i for i, label in enumerate(labels) if label != -100]
    assert all(labels[i] == ids[i] for i in kept)
    answer = proc.decode([ids[i] for i in kept], number_values=[enc["number_values"][i] for i in kept])
    # Each answer's tokens, the prompt's space that the first one carries included; nothing else of the prompt.
    assert answer == f" the car brakes to 4 m/s.{tok.eos_token}\n the car keeps 4 m/s.{tok.eos_token}\n"


def test_batch_decode_and_postprocess_numbers_refuse_a_values_batch_of_another_size(proc):
    """zip had silently dropped the rows without values (2 sequences in, 1 string out)."""
    b = proc(["speed 5 m/s", "gap 3 m"], padding=True, return_tensors="pt")
    with pytest.raises(ValueError, match="batch_decode: 2 sequences but number_values has 1 rows"):
        proc.batch_decode(b["input_ids"], number_values=b["number_values"][:1])
    with pytest.raises(ValueError, match="postprocess_numbers: 2 sequences but number_values has 1 rows"):
        proc.postprocess_numbers(b["input_ids"], b["number_values"][:1])
    assert proc.postprocess_numbers(b["input_ids"], b["number_values"]) == [[5.0], [3.0]]


@pytest.mark.parametrize(
    "config, value",
    [
        ({"normalization": "symlog"}, 1000.0),  # beyond +-88.72: no float32 to decode to
        ({"normalization": "symlog"}, math.nan),  # had been refused as "beyond symlog's float32 range" too
        ({"normalization": "zscore", "normalization_stats": {"speed": {"mean": 0.0, "std": 1.0, "median": 0.0, "scale": 1.0}},
          "normalization_transforms": {"speed": "asinh"}}, 200.0),
        ({"normalization": "minmax", "normalization_stats": {"speed": {"min": 0.0, "max": 3e38}}}, 1e300),
    ],
)  # fmt: skip
def test_postprocess_numbers_gives_nan_where_decode_leaves_the_token_unread(config, value):
    """A head output out of its normalisation's range: decode wrote `<number_token>` for it, postprocess_numbers
    raised ValueError (and so the whole pipeline call failed on one number; a NaN value under symlog too)."""
    proc = DriveCodeProcessor(tokenizer=driving_tokenizer(), number_config=NumberTextConfig(**config))
    ids = proc(text="Speed 5 m/s, gap 3 m.")["input_ids"]
    slots = [k for k, t in enumerate(ids) if t == proc.number_token_id]
    values = [math.nan] * len(ids)
    values[slots[0]] = value
    values[slots[1]] = 0.5
    text = proc.decode(ids, number_values=values, skip_special_tokens=True)
    assert text.startswith("Speed <number_token> m/s, gap ")
    for canonical in (False, True):
        first, second = proc.postprocess_numbers(ids, values, to_canonical=canonical)
        assert math.isnan(first) and f"gap {fmt(second)} m" in text
    assert [math.isnan(v) for v in proc.postprocess_numbers([ids, ids], [values, values])[1]] == [True, False]


def test_postprocess_numbers_reads_the_context_for_every_row_as_batch_decode():
    """A 2-D input dropped `context`: " <number_token> m/s" after "Speed:" was 20 (speed@speed) in `decode`,
    `batch_decode` and a 1-D `postprocess_numbers`, 10 (speed) in a 2-D one."""
    stats = {"speed@speed": {"mean": 20.0, "std": 1.0}, "speed": {"mean": 10.0, "std": 1.0}}
    proc = DriveCodeProcessor(
        tokenizer=driving_tokenizer(),
        number_config=NumberTextConfig(normalization="zscore", normalization_stats=stats),
    )
    ids = proc.tokenizer.encode(" <number_token> m/s", add_special_tokens=False)
    values = [0.0] * len(ids)
    assert proc.batch_decode([ids, ids], [values, values], context="Speed:") == [" 20 m/s"] * 2
    assert proc.postprocess_numbers(ids, values, context="Speed:") == [20.0]
    assert proc.postprocess_numbers([ids, ids], [values, values], context="Speed:") == [[20.0], [20.0]]
    assert proc.postprocess_numbers([ids], [values]) == [[10.0]]


@pytest.mark.parametrize(
    "config",
    [
        {"normalization": "symlog"},
        {"normalization": "zscore", "normalization_transforms": {"distance": "asinh"},
         "normalization_stats": {"distance": {"mean": 0.0, "std": 1.0, "median": 0.0, "scale": 2.0}}},
    ],
)  # fmt: skip
def test_the_largest_float32_quantity_decodes_in_every_arm(config):
    """symlog(3.4e38) = 88.7228390 is 88.7228394 in float32, just past the decode limit (float64's 88.7228390): the
    drivecode arm decoded its own perfect value as `<number_token>`, and the text arm failed in decode ("the number
    head's output is out of range"); so did z-score + asinh at its limit. The limits are now their float32s."""
    text = f"Gap {int(3.4028234663852886e38)} m ahead."  # (float32's largest value, in digits: a quantity)
    written = DriveCodeProcessor(
        tokenizer=driving_tokenizer(), number_config=NumberTextConfig(**config), number_mode="text"
    )(text=text)
    proc = DriveCodeProcessor(tokenizer=driving_tokenizer(), number_config=NumberTextConfig(**config))
    enc = proc(text=text, return_tensors="pt")
    decoded = proc.decode(enc["input_ids"][0], enc["number_values"][0], skip_special_tokens=True)
    assert decoded.startswith("Gap 34028") and decoded == proc.tokenizer.decode(
        written["input_ids"], skip_special_tokens=True
    )


@pytest.mark.parametrize("mode", ["drivecode", "text", "variant"])
@pytest.mark.parametrize("normalization", ["raw", "symlog"])
def test_a_quantity_beyond_float32_once_converted_names_the_conversion(mode, normalization):
    """ "2^127 km" in digits is a float32 as written but 1.7e41 m: refused with "check the normalisation statistics"
    (raw, where there are none), accepted by symlog as 94.9 (a perfect prediction then decoded as
    `<number_token>`), and the text arm failed in decode, blaming "the number head's output"."""
    proc = DriveCodeProcessor(
        tokenizer=driving_tokenizer(),
        number_config=NumberTextConfig(normalization=normalization, convert_units=True),
        number_mode=mode,
    )
    match = r"sample 0: the quantity 1.70141.*e\+38 km is 1.701e\+41 m once converted to its canonical unit"
    with pytest.raises(ValueError, match=match):
        proc(text=f"Gap {2**127} km ahead.")
    with pytest.raises(ValueError, match=match):
        proc(text="Gap <number_token> km ahead.", number_values=[[float(2**127)]])
    assert proc(text=f"Gap {2**127} m ahead.")  # (held in metres)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"padding": True, "padding_side": "lefft"}, "padding_side must be 'left' or 'right', got 'lefft'"),
        (
            {"truncation": True, "max_length": 3, "truncation_side": "lefft"},
            "truncation_side must be 'left' or 'right', got 'lefft'",
        ),
        ({"truncation": True, "max_length": -2}, "max_length must be a positive int or None, got -2"),
        ({"truncation": True, "max_length": 0}, "max_length must be a positive int or None, got 0"),
        ({"padding": "max_length", "max_length": 8.5}, "max_length must be a positive int or None, got 8.5"),
        ({"truncation": "longest", "max_length": 3}, "truncation must be True, False, .* got 'longest'"),
        (
            {"padding": True, "pad_to_multiple_of": -8},
            "pad_to_multiple_of must be a positive int or None, got -8",
        ),
        (
            {"padding": True, "pad_to_multiple_of": 8.0},
            "pad_to_multiple_of must be a positive int or None, got 8.0",
        ),
        (
            {"padding": True, "pad_to_multiple_of": "8"},
            "pad_to_multiple_of must be a positive int or None, got '8'",
        ),
        (
            {"padding": True, "truncation": True, "max_length": 9, "pad_to_multiple_of": 8},
            r"truncation to max_length=9 and padding to a multiple of pad_to_multiple_of=8 would give rows longer",
        ),
        (
            {"truncation": "only_second", "max_length": 3},
            r"\(each sample is one sequence\), got 'only_second'",
        ),
    ],
)
def test_sides_and_max_length_are_checked(proc, kwargs, match):
    """A typo had been read as 'right', and max_length=-2 had cut the rows as a Python slice does; any truthy
    `truncation` (a typo, 'only_second', which the tokenizer refuses for single sequences) had truncated. A
    pad_to_multiple_of of -8 had left the rows unpadded (then "use padding=True", given), 8.0 and '8' had raised
    bare TypeErrors; truncation to 9 padded to a multiple of 8 had given rows of 16, longer than max_length,
    where the tokenizer refuses the call."""
    with pytest.raises(ValueError, match=match):
        proc(["speed 5 m/s", "a"], **kwargs)


def test_truncation_strategies_are_the_tokenizers(proc, tok):
    """The strategy names the tokenizer takes for one sequence per sample mean what they mean there."""
    from transformers.tokenization_utils_base import TruncationStrategy

    text = "speed 1.25 m/s then (2.5, 3.5) and gap 4.75 m"
    cut, whole = proc(text, truncation=True, max_length=6), proc(text)
    for strategy in ("longest_first", "only_first", TruncationStrategy.LONGEST_FIRST):
        assert proc(text, truncation=strategy, max_length=6) == cut
        assert len(tok(text, truncation=strategy, max_length=6)["input_ids"]) == 6
    assert proc(text, truncation="do_not_truncate", max_length=6) == whole
    # A max_length that is a multiple of pad_to_multiple_of pads within it, as for the tokenizer.
    batch = ["speed 5 m/s and the gap is 12.5 m now", "go"]
    padded = proc(batch, padding=True, truncation=True, max_length=8, pad_to_multiple_of=4)
    assert [len(row) for row in padded["input_ids"]] == [8, 8]
    assert [
        len(row)
        for row in tok(batch, padding=True, truncation=True, max_length=8, pad_to_multiple_of=4)["input_ids"]
    ] == [8, 8]


def test_fit_normalization_refuses_placeholder_text_without_values(tok):
    """It had fitted nothing for such text and silently replaced the statistics with {} (z-scores then passed
    every value through unnormalised), where __call__ refuses that text."""
    proc = DriveCodeProcessor(tokenizer=tok, number_config={"normalization": "zscore"})
    stats = proc.fit_normalization([f"speed {i} m/s" for i in range(30)])
    with pytest.raises(ValueError, match="item 1 has 1 <number_token> but no number_values"):
        proc.fit_normalization(["speed 3 m/s", f"speed {NUMBER_TOKEN} m/s"])
    with pytest.raises(ValueError, match="item 0 has 2 <number_token> but no number_values"):
        proc.fit_normalization([[{"from": "human", "value": f"gap {NUMBER_TOKEN} m"}, CONV[1]] * 2])
    with pytest.raises(ValueError, match="text 0 holds <number_token> but no values"):
        proc.scanner.fit_normalization([f"speed {NUMBER_TOKEN} m/s"])
    assert proc.number_config["normalization_stats"] == stats  # unchanged


def test_an_edited_number_config_is_what_encodes_decodes_and_saves(tok, tmp_path):
    """`number_config` is what `save_pretrained` writes: an edit to it (in place or a new dict) had been saved but not
    applied, so the processor encoded one way and its reloaded copy another."""
    proc = DriveCodeProcessor(tokenizer=tok)
    text = "3 vehicles ahead, speed 12.5 m/s"
    assert proc.encode_numbers(text)[1] == [12.5]  # a count stays text by default
    proc.number_config["keep_counts"] = False  # in place
    assert proc.encode_numbers(text)[1] == [3.0, 12.5]
    proc.save_pretrained(tmp_path)
    assert DriveCodeProcessor.from_pretrained(tmp_path).encode_numbers(text)[1] == [3.0, 12.5]
    proc.number_config = {"keep_counts": True}  # a new (partial) dict: the rest are the defaults
    assert proc.encode_numbers(text)[1] == [12.5]
    assert proc.number_config == NumberTextConfig().to_dict()
    proc.number_config = NumberTextConfig(
        keep_counts=False
    )  # held as its dict: saved as it is, before any call
    proc.save_pretrained(tmp_path / "config_object")
    assert DriveCodeProcessor.from_pretrained(tmp_path / "config_object").encode_numbers(text)[1] == [
        3.0,
        12.5,
    ]
    assert proc.encode_numbers(text)[1] == [3.0, 12.5] and isinstance(proc.number_config, dict)
    # Each processor its own copy of the dict it was given.
    config = {"keep_counts": False}
    first = DriveCodeProcessor(tokenizer=tok, number_config=config)
    second = DriveCodeProcessor(tokenizer=tok, number_config=config)
    first.number_config["keep_counts"] = True
    assert config == {"keep_counts": False}
    assert second.encode_numbers(text)[1] == [3.0, 12.5]
    proc.number_config["normalization"] = "log10"  # checked when next used, named
    with pytest.raises(ValueError, match=r"unknown normalization='log10'"):
        proc.encode_numbers(text)


def test_decode_labels_ignore_special_tokens():
    """The tokenizer's `<|bos|>` (or left padding) before "Speed:" is no part of the number's label: with
    `skip_special_tokens=False` (decode's default, and `postprocess_numbers`) the label had been "bos speed", a
    group never fitted, so the value was de-normalised with the speed kind's statistics (29.3 -> 94.84)."""
    from drivecode_hf.training.tokenizer import train_driving_tokenizer

    train = [f"Speed: {v} m/s" for v in range(40)] + [
        f"The lead car moves at {v} m/s" for v in range(80, 120)
    ]
    tok = train_driving_tokenizer(train, vocab_size=300)
    p = DriveCodeProcessor(tokenizer=tok, number_config=NumberTextConfig(normalization="zscore"))
    p.fit_normalization(train)
    b = p("Speed: 29.3 m/s")
    assert p.decode(b["input_ids"], number_values=b["number_values"]) == "<|bos|>Speed: 29.3 m/s"
    assert p.postprocess_numbers(b["input_ids"], b["number_values"]) == pytest.approx([29.3])
    batch = p(["Speed: 29.3 m/s", "Speed: 12.5 m/s, and more words here"], padding=True, padding_side="left")
    decoded = p.batch_decode(batch["input_ids"], number_values=batch["number_values"])
    assert decoded[0].endswith("<|bos|>Speed: 29.3 m/s") and decoded[0].startswith("<|pad|>")
    assert decoded[1] == "<|bos|>Speed: 12.5 m/s, and more words here"
    assert p.postprocess_numbers(batch["input_ids"], batch["number_values"]) == [
        pytest.approx([29.3]),
        pytest.approx([12.5]),
    ]


def test_tokenizer_vocabulary_floor_counts_each_special_token_once():
    from drivecode_hf.training.tokenizer import train_driving_tokenizer

    texts = ["Speed 5 m/s, gap 3 m."] * 4
    # "<number_token>" again as an extra token is the built-in one: 256 bytes + 7 specials = 263 holds.
    tok = train_driving_tokenizer(texts, vocab_size=263, extra_special_tokens=["<number_token>"])
    assert len(tok) <= 263
    with pytest.raises(ValueError, match="vocab_size 262 is below 263"):
        train_driving_tokenizer(texts, vocab_size=262)


# Qwen3-style: an empty <think> block only on an assistant turn after the last user message.
QWEN3_STYLE_TEMPLATE = (
    "{%- set ns = namespace(last_query=0) -%}"
    "{%- for m in messages -%}{%- if m['role'] == 'user' -%}{%- set ns.last_query = loop.index0 -%}"
    "{%- endif -%}{%- endfor -%}"
    "{%- for m in messages -%}{%- if m['role'] == 'assistant' -%}{{ '<|assistant|>\n' }}"
    "{%- if loop.index0 > ns.last_query and loop.last -%}{{ '<think>\n\n</think>\n\n' }}{%- endif -%}"
    "{{ m['content'] + eos_token + '\n' }}"
    "{%- else -%}{{ '<|' + m['role'] + '|>\n' + m['content'] + eos_token + '\n' }}{%- endif -%}{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{ '<|assistant|>\n' }}{%- endif -%}"
)


def test_a_template_that_renders_the_last_assistant_turn_otherwise_labels_every_turn(tok):
    # Qwen3-style: an empty <think> block only on an assistant turn after the last user message. Each turn was
    # located by rendering the chat up to it, which must be a prefix of the whole chat: multi-turn chats failed.
    template = QWEN3_STYLE_TEMPLATE
    proc = DriveCodeProcessor(tokenizer=tok, chat_template=template)
    conv = [
        {"role": "user", "content": "Speed 5 m/s. Next?"},
        {"role": "assistant", "content": "Go 6 m/s."},
        {"role": "user", "content": "And then?"},
        {"role": "assistant", "content": "Stop at 0 m/s."},
    ]
    enc = proc(conv)
    placeholdered = [{**m, "content": re.sub(r"\d+(?= m/s)", "<number_token>", m["content"])} for m in conv]
    rendered = tok.apply_chat_template(placeholdered, chat_template=template, tokenize=False)
    assert tok.decode(enc["input_ids"]) == rendered
    labelled = tok.decode([t for t in enc["labels"] if t != -100])
    assert (
        labelled
        == "Go <number_token> m/s.<|eos|>\n<think>\n\n</think>\n\nStop at <number_token> m/s.<|eos|>\n"
    )
    # A user message holding the answer's text is not the answer (the search starts at the turn's header), and an
    # empty earlier answer, which cannot be told apart, is refused as before.
    echo = [
        {"role": "user", "content": "Answer with one word: Stop."},
        {"role": "assistant", "content": "Stop."},
        {"role": "user", "content": "And then?"},
        {"role": "assistant", "content": "Go."},
    ]
    enc = proc(echo)
    first = next(k for k, label in enumerate(enc["labels"]) if label != -100)
    assert tok.decode(enc["input_ids"][:first]).endswith("<|assistant|>\n")
    with pytest.raises(ValueError, match="turn 1: cannot locate the assistant turn"):
        proc([echo[0], {"role": "assistant", "content": ""}, *echo[2:]])


@pytest.mark.parametrize("answer", ["eos", "s", "|>", "Go 5 m/s."])
def test_an_answer_found_by_its_text_is_not_found_in_what_closes_it(tok, answer):
    """A turn located by its text (a chat that opens with the assistant; a template that renders the last answer
    otherwise) was searched from the end of the chat up to it, so an answer that spells part of its closing token
    ("eos", "s" of `<|eos|>`) was found there: the answer went unlabelled (only `<|eos|>` and what follows), or the
    turn could not be located."""
    opening = [
        {"role": "assistant", "content": answer},
        {"role": "user", "content": "Next?"},
        {"role": "assistant", "content": "Stop."},
    ]
    proc = DriveCodeProcessor(tokenizer=tok)
    enc = proc(opening, number_mode="text")
    labelled = tok.decode([t for t in enc["labels"] if t != -100])
    assert labelled == f"{answer}<|eos|>\nStop.<|eos|>\n"
    # Qwen3-style (as in the test above): the earlier answer is found by its text and what closes it.
    think = QWEN3_STYLE_TEMPLATE
    chat = [{"role": "user", "content": "Speed 5 m/s. Next?"}, *opening[:1], *opening[1:]]
    enc = DriveCodeProcessor(tokenizer=tok, chat_template=think)(chat, number_mode="text")
    labelled = tok.decode([t for t in enc["labels"] if t != -100])
    assert labelled == f"{answer}<|eos|>\n<think>\n\n</think>\n\nStop.<|eos|>\n"


def test_labels_do_not_depend_on_trimmed_offsets(tok):
    """A tokenizer whose post-processor trims the offsets (`ByteLevel(trim_offsets=True)`, RoBERTa's) gives a
    token of blanks no characters: the blank before each `<number_token>` of an answer went unlabelled, so the
    model was never trained to write it. The labels are those of the same tokenizer without trimming."""
    import copy

    from tokenizers import processors

    trimmed = copy.deepcopy(tok)
    trimmed._tokenizer.post_processor = processors.Sequence(
        [
            processors.ByteLevel(trim_offsets=True),
            processors.TemplateProcessing(
                single=f"{tok.bos_token} $A", special_tokens=[(tok.bos_token, tok.bos_token_id)]
            ),
        ]
    )
    spaced = (  # a generation prompt that ends with a blank, before an answer that opens with a number
        "{% for m in messages %}{% if m['role'] == 'user' %}{{ 'User: ' + m['content'] + '\\n' }}"
        "{% else %}{{ 'Assistant: ' + m['content'] + eos_token + '\\n' }}{% endif %}{% endfor %}"
        "{% if add_generation_prompt %}{{ 'Assistant: ' }}{% endif %}"
    )
    conv = [
        {"role": "user", "content": "Speed 5 m/s?"},
        {"role": "assistant", "content": "Go  to 6 m/s, then (1.5, 2)."},
        {"role": "user", "content": "And?"},
        {"role": "assistant", "content": "4 m/s. "},
    ]
    for template in (None, spaced):
        want = DriveCodeProcessor(tokenizer=tok, chat_template=template)(conv)
        got = DriveCodeProcessor(tokenizer=trimmed, chat_template=template)(conv)
        assert got["input_ids"] == want["input_ids"]
        assert got["labels"] == want["labels"], template


@pytest.mark.parametrize("side", ["left", "right"])
def test_truncation_that_cuts_every_answer_token_is_warned_about(proc, side, caplog):
    """A row whose assistant turns all lay beyond max_length came back with labels all -100, without a word: it
    trains on nothing. A row that keeps some answer tokens, and one without labels before, are not warned about."""
    human = {
        "from": "human",
        "value": "Speed 5 m/s, 3 cars ahead, gap 12.5 m. Predict the next waypoints. " * 3,
    }
    answer = {"from": "gpt", "value": "Go."}
    conversations = [[human, answer], [answer, human], [answer, human, answer]]
    full = proc(conversations)
    keep = 12
    with caplog.at_level("WARNING"):
        out = proc(conversations, truncation=True, max_length=keep, truncation_side=side)
    emptied = [i for i, row in enumerate(out["labels"]) if all(label == -100 for label in row)]
    assert emptied == ([1] if side == "left" else [0])
    assert all(any(label != -100 for label in row) for row in full["labels"])
    assert f"samples {emptied}: their labels are all -100" in caplog.text
    assert f"max_length={keep} on the {side}" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        proc(conversations, truncation=True, max_length=1000, truncation_side=side)
        proc([[human]], truncation=True, max_length=keep, return_labels=True)  # (no label to lose)
    assert "labels are all -100" not in caplog.text


def test_max_length_alone_truncates_as_the_tokenizer_does(proc, tok):
    """`max_length` without `truncation` or `padding` truncates, as tokenizers do (transformers' rule): the rows had
    come back at full length, longer than asked for."""
    text = "The car in lane 3 keeps its lane on route_07 in Town05 with 6 cameras."
    assert proc(text, max_length=6)["input_ids"] == tok(text, max_length=6)["input_ids"]
    numbers = "speed 1.25 m/s then (2.5, 3.5) and gap 4.75 m"
    assert proc(numbers, max_length=6) == proc(numbers, max_length=6, truncation=True)
    assert len(proc([CONV], max_length=8)["labels"][0]) == 8
    # With padding or truncation=False it does not, as for tokenizers.
    assert len(proc(text, max_length=6, truncation=False)["input_ids"]) > 6
    assert len(proc(text, max_length=6, padding="max_length")["input_ids"]) > 6


def test_processor_leaves_the_backend_tokenizers_padding_and_truncation_as_it_found_them(tmp_path):
    """Each transformers tokenizer call sets padding / truncation on the backend `tokenizers.Tokenizer` and leaves
    them there, and `save_pretrained` writes them into tokenizer.json (read as is by `tokenizers` users, and
    reloaded as the tokenizer's `padding_side`). A base tokenizer's own state was lost at the first call."""
    import copy
    import json

    tok = copy.deepcopy(driving_tokenizer())
    backend = tok.backend_tokenizer
    backend.enable_padding(direction="right", pad_id=tok.pad_token_id, pad_token=tok.pad_token, length=64)
    backend.enable_truncation(max_length=64, direction="left")
    state = (backend.padding, backend.truncation)
    proc = DriveCodeProcessor(tokenizer=tok)
    assert (backend.padding, backend.truncation) == state  # (the checks of __init__ encode probes)
    conv = [{"role": "user", "content": "Speed 5 m/s?"}, {"role": "assistant", "content": "Go 6 m/s."}]
    batch = proc([conv, conv[:1]], padding=True, padding_side="left", return_tensors="pt")
    proc.apply_chat_template(conv, tokenize=True)
    proc.decode(batch["input_ids"][0], batch["number_values"][0])
    proc.postprocess_numbers(batch["input_ids"][0], batch["number_values"][0])
    assert (backend.padding, backend.truncation) == state
    proc.save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "tokenizer.json").read_text())
    assert (saved["padding"]["direction"], saved["truncation"]["direction"]) == ("Right", "Left")


# Templates of real families as their tokenizers ship them (tools and images left out), over the test tokenizer with
# their special tokens added.
CHATML_TEMPLATE = (  # SmolLM2 / Qwen2.5 without their default system prompt
    "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\\n' + message['content'] + '<|im_end|>' + "
    "'\\n' }}{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\\n' }}{% endif %}"
)
PHI3_TEMPLATE = (  # Phi-3-mini / Phi-3.5-mini-instruct
    "{% for message in messages %}{% if message['role'] == 'system' and message['content'] %}{{'<|system|>\\n' + "
    "message['content'] + '<|end|>\\n'}}{% elif message['role'] == 'user' %}{{'<|user|>\\n' + message['content'] + "
    "'<|end|>\\n'}}{% elif message['role'] == 'assistant' %}{{'<|assistant|>\\n' + message['content'] + "
    "'<|end|>\\n'}}{% endif %}{% endfor %}{% if add_generation_prompt %}{{ '<|assistant|>\\n' }}"
    "{% else %}{{ eos_token }}{% endif %}"
)
NO_GENERATION_PROMPT = re.compile(r"\{% if add_generation_prompt %\}.*?\{% endif %\}$", re.DOTALL)
TWO_ANSWERS = [
    {"role": "user", "content": "Ego speed 5 m/s, gap 12.5 m. Predict."},
    {"role": "assistant", "content": "Target speed 6 m/s, waypoint (1.5, -0.25)."},
    {"role": "user", "content": "And 3 s later?"},
    {"role": "assistant", "content": "Brake to 4.5 m/s."},
]


@pytest.fixture(scope="module")
def chat_tok(tok):
    chat = copy.deepcopy(tok)
    chat.add_special_tokens(
        {"extra_special_tokens": ["<|im_start|>", "<|im_end|>", "<|end|>"]},
        replace_extra_special_tokens=False,
    )
    return chat


def _labelled(tok, enc, row=None):
    labels = enc["labels"] if row is None else enc["labels"][row]
    return tok.decode([t for t in labels if t != -100])


@pytest.mark.parametrize("template", ["chatml", "driving"])
def test_a_template_without_a_generation_prompt_does_not_label_the_assistant_header(chat_tok, template):
    """A template that ignores `add_generation_prompt` writes the assistant header in the turn itself; the turn
    ran from the end of the chat before it with the (absent) generation prompt, so the header was labelled on every
    turn (`<|im_start|>assistant\\n`, `<|assistant|>\\n`). Now its labels are those of the same template with a
    generation prompt: the answer and what closes it, up to the next turn."""
    tok = chat_tok
    with_prompt = CHATML_TEMPLATE if template == "chatml" else tok.chat_template
    without = NO_GENERATION_PROMPT.sub("", with_prompt)
    assert without != with_prompt
    expected = DriveCodeProcessor(tokenizer=tok, chat_template=with_prompt)([TWO_ANSWERS], number_mode="text")
    enc = DriveCodeProcessor(tokenizer=tok, chat_template=without)([TWO_ANSWERS], number_mode="text")
    assert enc["input_ids"] == expected["input_ids"]
    assert enc["labels"] == expected["labels"]
    end = "<|im_end|>\n" if template == "chatml" else "<|eos|>\n"
    assert _labelled(tok, enc, 0) == f"Target speed 6 m/s, waypoint (1.5, -0.25).{end}Brake to 4.5 m/s.{end}"
    # An empty answer is what closes it.
    empty = [TWO_ANSWERS[0], {"role": "assistant", "content": ""}, *TWO_ANSWERS[2:]]
    enc = DriveCodeProcessor(tokenizer=tok, chat_template=without)([empty], number_mode="text")
    assert _labelled(tok, enc, 0) == f"{end}Brake to 4.5 m/s.{end}"
    # Vicuna's header (no generation prompt here) is not labelled either.
    vicuna = (
        "{% for message in messages %}{% if message['role'] == 'user' %}{{ 'USER: ' + message['content'] + ' ' }}"
        "{% else %}{{ 'ASSISTANT: ' + message['content'] + eos_token }}{% endif %}{% endfor %}"
    )
    enc = DriveCodeProcessor(tokenizer=tok, chat_template=vicuna)([TWO_ANSWERS], number_mode="text")
    assert "ASSISTANT" not in _labelled(tok, enc, 0)
    assert _labelled(tok, enc, 0).endswith("Brake to 4.5 m/s.<|eos|>")


def test_a_template_that_ends_only_the_whole_chat_with_its_end_of_text_labels_every_turn(chat_tok):
    """Phi-3's template closes each turn with `<|end|>\\n` and writes `<|endoftext|>` (here `<|eos|>`) only after
    the whole chat: the chat up to an earlier answer, which ends with it, was not a prefix of the whole chat, and
    every multi-turn chat failed ("cannot locate the assistant turn"), for training and for a generation prompt.
    Now each earlier turn is its answer and what closes it up to the next turn, as under other templates; the last
    one keeps the end of text, as before."""
    tok = chat_tok
    proc = DriveCodeProcessor(tokenizer=tok, chat_template=PHI3_TEMPLATE)
    alone = proc([TWO_ANSWERS[:2]], number_mode="text")
    assert (
        _labelled(tok, alone, 0) == "Target speed 6 m/s, waypoint (1.5, -0.25).<|end|>\n<|eos|>"
    )  # (as before)
    enc = proc([TWO_ANSWERS], number_mode="text")
    assert tok.decode(enc["input_ids"][0]) == tok.apply_chat_template(
        TWO_ANSWERS, tokenize=False, chat_template=PHI3_TEMPLATE
    )
    assert _labelled(tok, enc, 0) == (
        "Target speed 6 m/s, waypoint (1.5, -0.25).<|end|>\nBrake to 4.5 m/s.<|end|>\n<|eos|>"
    )
    # Numbers: each labelled <number_token> carries its value; padding keeps each row's labels.
    batch = proc([TWO_ANSWERS, TWO_ANSWERS[:2]], padding=True, padding_side="left", return_tensors="pt")
    row = batch["labels"][0]
    assert row.tolist() == proc([TWO_ANSWERS])["labels"][0]
    assert batch["number_values"][0][row == proc.number_token_id].tolist() == pytest.approx(
        [6.0, 1.5, -0.25, 4.5]
    )
    short = torch.tensor(proc([TWO_ANSWERS[:2]])["labels"][0])
    assert torch.equal(batch["labels"][1][-len(short) :], short)
    # A generation prompt after an earlier answer (inference), and a prefill, are rendered as before.
    for options in ({"add_generation_prompt": True}, {"continue_final_message": True}):
        chat = TWO_ANSWERS[:3] if "add_generation_prompt" in options else TWO_ANSWERS
        prompt = proc([chat], number_mode="text", **options)
        rendered = tok.apply_chat_template(chat, tokenize=False, chat_template=PHI3_TEMPLATE, **options)
        assert tok.decode(prompt["input_ids"][0]) == rendered


# The system message written after the first user message (as templates that fold it into a user turn do), and
# the messages written last first.
SYSTEM_SECOND = (
    "{% for m in messages if m['role'] != 'system' %}{{ m['role'] }}: {{ m['content'] }}\n"
    "{% if loop.first and messages[0]['role'] == 'system' %}system: {{ messages[0]['content'] }}\n{% endif %}"
    "{% endfor %}{% if add_generation_prompt %}assistant:{% endif %}"
)
REVERSED = "{% for m in messages | reverse %}{{ m['role'] }}: {{ m['content'] }}\n{% endfor %}"
SYSTEM_CHAT = [
    {"role": "system", "content": "Limit 30 m/s."},
    {"role": "user", "content": "Speed 7 m/s, gap 12.5 m."},
    {"role": "assistant", "content": "Waypoints: (1.5, -0.25). Target 8 m/s."},
    {"role": "user", "content": "Now 9 m/s?"},
]


def test_a_template_that_writes_the_messages_in_another_order_gets_each_value_under_its_number(tok):
    """The values followed the messages' order and were placed on the `<number_token>`s in the rendered order: a
    template writing the system message after the user's ("Speed 30 m/s, gap 7 m" ... "Limit 12.5 m/s") or the
    messages reversed gave each number another's value, silently. Now they follow the rendering, also with a
    generation prompt, a prefill, explicit values, and in a batch of chats of different lengths."""
    proc = DriveCodeProcessor(tokenizer=tok, chat_template=SYSTEM_SECOND)

    def written(enc, row=0):
        ids, values = enc["input_ids"][row], enc["number_values"][row]
        return proc.decode(ids, number_values=values, skip_special_tokens=True).replace("\n", " | ")

    enc = proc([SYSTEM_CHAT[:1] + SYSTEM_CHAT[3:], SYSTEM_CHAT], return_tensors="pt", padding=True)
    assert written(enc, 1) == (
        "user: Speed 7 m/s, gap 12.5 m. | system: Limit 30 m/s. | assistant: Waypoints: (1.5, -0.25). Target 8 m/s. "
        "| user: Now 9 m/s? | "
    )
    assert written(enc, 0) == "user: Now 9 m/s? | system: Limit 30 m/s. | "
    pairs = enc["number_pair_ids"][1][enc["input_ids"][1] == proc.number_token_id].tolist()
    assert pairs == [-1, -1, -1, 0, 0, -1, -1]  # the waypoint's pair moves with its values
    prompt = proc([SYSTEM_CHAT[:2]], add_generation_prompt=True)
    assert written(prompt) == "user: Speed 7 m/s, gap 12.5 m. | system: Limit 30 m/s. | assistant:"
    prefill = proc(
        [[*SYSTEM_CHAT[:2], {"role": "assistant", "content": "Target 8"}]], continue_final_message=True
    )
    assert written(prefill) == "user: Speed 7 m/s, gap 12.5 m. | system: Limit 30 m/s. | assistant: Target 8"
    explicit = [
        {"role": m["role"], "content": re.sub(r"\d+(\.\d+)?", NUMBER_TOKEN, m["content"])}
        for m in SYSTEM_CHAT
    ]
    again = proc([explicit[:2]], number_values=[[30.0, 7.0, 12.5]], add_generation_prompt=True)
    assert written(again) == written(prompt)
    ids = proc.apply_chat_template(
        [SYSTEM_CHAT[:2]], tokenize=True, return_dict=True, add_generation_prompt=True
    )
    assert ids["number_values"] == prompt["number_values"]
    reversed_ = proc([SYSTEM_CHAT], chat_template=REVERSED, return_labels=False)
    assert written(reversed_) == (
        "user: Now 9 m/s? | assistant: Waypoints: (1.5, -0.25). Target 8 m/s. | user: Speed 7 m/s, gap 12.5 m. | "
        "system: Limit 30 m/s. | "
    )


def test_a_prompt_renders_with_a_template_whose_earlier_answers_cannot_be_located(tok):
    """The assistant turns were located in every rendering, labels asked for or not: a prompt for inference (with a
    generation prompt, or return_labels=False) whose template writes the system message last was refused, "cannot
    locate the assistant turn", though no labels were to be made. Now only labels need them."""
    last = "{% for m in messages if m['role'] != 'system' %}{{ m['role'] }}: {{ m['content'] }}\n{% endfor %}"
    last += "system: {{ messages[0]['content'] }}\n{% if add_generation_prompt %}assistant:{% endif %}"
    proc = DriveCodeProcessor(tokenizer=tok, chat_template=last)
    chat = [*SYSTEM_CHAT, {"role": "assistant", "content": "Go."}, {"role": "user", "content": "And now?"}]
    for options in ({"add_generation_prompt": True}, {"return_labels": False}):
        enc = proc([chat], **options)
        assert proc.decode(enc["input_ids"][0], number_values=enc["number_values"][0]).endswith(
            "And now?\nsystem: Limit 30 m/s.\n"
            + ("assistant:" if options.get("add_generation_prompt") else "")
        )
    with pytest.raises(ValueError, match="turn 2: cannot locate the assistant turn"):
        proc([chat])


@pytest.mark.parametrize(
    "template, written",
    [
        ("{% for m in messages if m['role'] != 'system' %}{{ m['content'] }}\n{% endfor %}", "0 times"),
        ("{% for m in messages %}{{ m['content'] }}\n{% endfor %}{{ messages[0]['content'] }}", "2 times"),
    ],
)
def test_a_template_that_leaves_out_or_repeats_a_numbered_message_is_refused_naming_it(
    tok, template, written
):
    """A template dropping the system message, or writing it twice, was refused only after tokenisation, asking
    whether the text held a literal <number_token>. Now the message is named; without numbers there it works."""
    proc = DriveCodeProcessor(tokenizer=tok, chat_template=template)
    with pytest.raises(ValueError, match=rf"sample 0: .*turn 0 \(system\) written {written}"):
        proc(SYSTEM_CHAT[:2], add_generation_prompt=True)
    enc = proc(
        [{"role": "system", "content": "Drive safely."}, SYSTEM_CHAT[1]],
        add_generation_prompt=True,
        return_tensors="pt",
    )
    assert enc["number_values"][enc["input_ids"] == proc.number_token_id].tolist() == [7.0, 12.5]


@pytest.mark.parametrize("config", [{}, {"convert_units": True}])
@pytest.mark.parametrize(
    "text", ["Gap 0.005 m.", "Speed 1.115 m/s.", "Speed 2.675 km/h.", "Throttle 0.45 %.", "Gap 12.5 m."]
)
def test_the_text_arm_writes_a_rounding_tie_as_decode_writes_the_float32_value(tok, config, text):
    """docs/processor.md §6: a quantity the text arm keeps as text is written as decode writes a perfect prediction,
    which the float32 number path holds. At a tie of the precision float64 rounded the other way: the text arm had
    "Gap 0.01 m." where decoding the drivecode arm's own number_values gave "Gap 0 m.", "1.11" against "1.12"."""
    number_config = NumberTextConfig(**config)
    drive = DriveCodeProcessor(tokenizer=tok, number_config=number_config)
    text_arm = DriveCodeProcessor(tokenizer=tok, number_mode="text", number_config=number_config)
    enc = drive(text=[text], return_tensors="pt")
    decoded = drive.batch_decode(
        enc["input_ids"], number_values=enc["number_values"], skip_special_tokens=True
    )
    written = text_arm.batch_decode(text_arm(text=[text])["input_ids"], skip_special_tokens=True)
    assert written == decoded
