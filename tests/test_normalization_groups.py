"""Per-quantity normalisation: pair axes and sentence labels get their own statistics, older folders keep theirs."""

from __future__ import annotations

import math
import random

import pytest
from _helpers_processor import driving_tokenizer

from drivecode_hf import DriveCodeProcessor
from drivecode_hf.models.drivecode.number_text_drivecode import NumberScanner, NumberTextConfig

PROMPT = (
    "Speed history: {v0}, {v1} m/s. 2 vehicles nearby: same lane ({gx}, 0.0) m, {rv} m/s; "
    "left lane (12.0, -4.0) m, -0.5 m/s."
)
ANSWER = "Speed: {v1} m/s. Waypoints: ({x1}, {y1}), ({x2}, {y2})."


def _texts(n: int = 40) -> list[str]:
    out = []
    for i in range(n):
        v = 20.0 + (i % 7) * 0.5
        y = 0.02 * ((i % 5) - 2)
        out.append(PROMPT.format(v0=v, v1=v + 0.1, gx=30.0 + i, rv=-3.0 + (i % 4)))
        out.append(ANSWER.format(v1=v + 0.1, x1=10.0 + i * 0.1, y1=y, x2=20.0 + i * 0.2, y2=2 * y))
    return out


def test_axes_and_labels_get_their_own_statistics():
    scanner = NumberScanner(NumberTextConfig(normalization="zscore"))
    stats = scanner.fit_normalization(_texts())
    assert {
        "coordinate.x@waypoints",
        "coordinate.y@waypoints",
        "speed@speed history",
        "speed@vehicles nearby",
    } <= set(stats)
    # The lateral waypoint scale is centimetres, the longitudinal one metres: one shared std would hide the first.
    assert stats["coordinate.y@waypoints"]["std"] < 0.1 < 1.0 < stats["coordinate.x@waypoints"]["std"]
    assert stats["coordinate"]["std"] > 5.0  # the per-kind fallback pools everything
    # A lateral 5 cm error is many standard deviations now, not 0.002.
    (y_span,) = [sp for sp in scanner.scan("Waypoints: (10.0, 0.05).") if sp.pair_role == 1]
    assert scanner.encode_value(0.05, y_span) == pytest.approx(
        (0.05 - stats["coordinate.y@waypoints"]["mean"]) / stats["coordinate.y@waypoints"]["std"]
    )


def test_round_trip_through_model_space_per_group():
    scanner = NumberScanner(NumberTextConfig(normalization="zscore"))
    scanner.fit_normalization(_texts())
    text = ANSWER.format(v1=21.3, x1=10.5, y1=-0.03, x2=21.2, y2=-0.06)
    placeholder, values, _ = scanner.replace(text)
    assert scanner.fill(placeholder, values) == text


def test_kind_grouping_and_small_groups_fall_back_to_the_kind():
    per_kind = NumberScanner(NumberTextConfig(normalization="zscore", normalization_groups="kind"))
    stats = per_kind.fit_normalization(_texts())
    assert all("@" not in k and "." not in k for k in stats)
    sparse = NumberScanner(NumberTextConfig(normalization="zscore", min_group_count=10_000))
    stats = sparse.fit_normalization(_texts())
    assert set(stats) <= {"speed", "coordinate", "scalar", "distance", "angle", "acceleration"}
    (span,) = [sp for sp in sparse.scan("Waypoints: (1.0, 0.05).") if sp.pair_role == 1]
    assert sparse.encode_value(0.05, span) == pytest.approx(
        (0.05 - stats["coordinate"]["mean"]) / stats["coordinate"]["std"]
    )


def test_a_folder_saved_with_per_kind_statistics_loads_and_behaves_as_before(tmp_path):
    tok = driving_tokenizer()
    old_stats = {"coordinate": {"mean": 10.0, "std": 20.0, "min": -5.0, "max": 60.0, "count": 100}}
    processor = DriveCodeProcessor(
        tokenizer=tok, number_config={"normalization": "zscore", "normalization_stats": old_stats}
    )
    processor.save_pretrained(tmp_path)
    # What an older version wrote: no normalization_groups / min_group_count keys.
    import json

    cfg_path = tmp_path / "processor_config.json"
    cfg = json.loads(cfg_path.read_text())
    for key in ("normalization_groups", "min_group_count"):
        cfg["number_config"].pop(key, None)
    cfg_path.write_text(json.dumps(cfg))
    loaded = DriveCodeProcessor.from_pretrained(tmp_path)
    enc = loaded(text=["Waypoints: (30.0, 0.5)."], return_tensors="pt")
    values = enc["number_values"][~enc["number_values"].isnan()].tolist()
    assert values == pytest.approx([(30.0 - 10.0) / 20.0, (0.5 - 10.0) / 20.0])
    assert not any(math.isnan(v) for v in values)


def test_a_quantity_named_in_running_text_gets_its_own_statistics():
    # "offset 0.3 m" has no "Label:" before it; it must not share the statistics of every other distance (a
    # leader gap of tens of metres), or a 0.5 m offset becomes a hundredth of a standard deviation.
    texts = [
        f"Leader: gap {20 + i} m. Lane 1 of 3, offset {0.1 * (i % 7 - 3):.1f} m, heading {0.5 * (i % 5 - 2):.1f} degrees."
        for i in range(40)
    ]
    scanner = NumberScanner(NumberTextConfig(normalization="zscore"))
    stats = scanner.fit_normalization(texts)
    assert stats["distance@offset"]["std"] < 0.5 < 5.0 < stats["distance@leader"]["std"]
    assert "angle@heading" in stats
    (offset,) = [sp for sp in scanner.scan("Lane 1 of 3, offset 0.5 m.") if sp.is_quantity]
    assert scanner.stat_key(offset) == "distance@offset"
    assert abs(scanner.encode_value(0.5, offset)) > 2.0  # many standard deviations, visible to the model


def test_a_generated_number_with_the_wrong_unit_keeps_its_labels_statistics():
    # The number head regresses "Speed: <number_token>" before the unit is written; a wrong unit after it
    # ("degrees") must not reread a speed as an angle (the drivecode arm once turned 19.7 m/s into "1.95 degrees").
    scanner = NumberScanner(NumberTextConfig(normalization="zscore"))
    stats = scanner.fit_normalization([*_texts(), *(f"Steering: {0.1 * i} degrees." for i in range(30))])
    speed = stats["speed@speed"]
    assert "angle@speed" not in stats and "angle" in stats
    z = 0.4
    expected = scanner.format(z * speed["std"] + speed["mean"], "speed")
    assert scanner.fill("Speed: <number_token> degrees.", [z]) == f"Speed: {expected} degrees."
    assert scanner.fill("Speed: <number_token> m/s.", [z]) == f"Speed: {expected} m/s."
    # Encoding reads it the same way, so the text arm's round trip stays exact.
    assert scanner.replace(f"Speed: {expected} degrees.")[1] == pytest.approx([z], abs=1e-3)
    # A label fitted with several groups is ambiguous: the kind's statistics, as before.
    assert {"speed@waypoints", "coordinate.x@waypoints"} - set(stats) == {"speed@waypoints"}
    ang = stats["angle"]
    got = scanner.fill("Waypoints: <number_token> degrees.", [z])
    assert got == f"Waypoints: {scanner.format(z * ang['std'] + ang['mean'], 'angle')} degrees."
    # A pair after a wrong label is still a coordinate: its kind's statistics, not the label's (acceleration).
    stats = scanner.fit_normalization([*_texts(), *(f"Acceleration: {0.1 * i} m/s^2." for i in range(30))])
    assert "coordinate.x@acceleration" not in stats and "acceleration@acceleration" in stats
    coord = stats["coordinate"]
    got = scanner.fill("Acceleration: (<number_token>, <number_token>).", [z, z])
    want = scanner.format(z * coord["std"] + coord["mean"], "coordinate")
    assert got == f"Acceleration: ({want}, {want})."
    # Replacing the statistics drops the label table built from the old ones.
    scanner.config.normalization_stats = {
        "angle": {"mean": 0.0, "std": 1.0},
        "speed": {"mean": 100.0, "std": 1.0},
    }
    assert scanner.fill("Speed: <number_token> degrees.", [z]) == "Speed: 0.4 degrees."


def test_a_group_whose_values_are_all_equal_gets_scale_one_not_a_rounding_error():
    """Ten 0.1s have a float mean of 0.09999999999999999 and a std of 1.4e-17: a z-score by that std sent 0.2 to
    7e15, beyond what the model accepts. A spread at float rounding level is no spread."""
    scanner = NumberScanner(NumberTextConfig(normalization="zscore"))
    stats = scanner.fit_normalization(
        [f"Time step: 0.1 s. Speed history: {20 + i}.0 m/s." for i in range(10)]
    )
    group = stats["time"]
    assert group["std"] == 1.0 and group["scale"] == 1.0
    (span,) = [sp for sp in scanner.scan("Time step: 0.2 s.") if sp.kind == "time"]
    assert scanner.encode_value(0.2, span) == pytest.approx(0.2 - group["mean"])
    assert stats["speed"]["std"] == pytest.approx(math.sqrt(8.25))  # a real spread is kept


@pytest.mark.parametrize(
    "text",
    [
        "Speed: 5.31, Turning angle: -2.5",
        "Turn rate 1e3: 3",  # an exponent's e is no word
        "Ego speed 12.5 13.5 14.5 15.5 16.5 17.5 18.5 19.5 20.5 21.5: 3",  # the digits do not shorten the window
        "1:7",
    ],
)
def test_a_label_is_the_same_before_and_after_replacement(text):
    """The words of `<number_token>` (and the digits of a written number) are not part of a label: a number
    before the colon of the same sentence gave the placeholder the label "token turning angle" instead of
    "speed turning angle", so decoding de-normalised it with other statistics."""
    scanner = NumberScanner(NumberTextConfig(normalization="zscore"))
    placeholder, _, spans = scanner.replace(text)
    assert [(sp.label, scanner.stat_key(sp)) for sp in scanner.placeholder_spans(placeholder)] == [
        (sp.label, scanner.stat_key(sp)) for sp in spans
    ]


def test_a_number_before_a_colon_decodes_with_the_statistics_it_was_encoded_with():
    rng = random.Random(0)
    train = []
    for _ in range(100):
        train.append(f"Speed: {rng.uniform(0, 20):.2f}, Turning angle: {rng.gauss(0, 2):.2f}")
        train.append(f"Heading: {rng.gauss(90, 30):.2f} degrees")
    processor = DriveCodeProcessor(
        tokenizer=driving_tokenizer(), number_config=NumberTextConfig(normalization="zscore")
    )
    processor.fit_normalization(train)
    assert "angle@speed turning angle" in processor.number_config["normalization_stats"]
    text = "Speed: 5.31, Turning angle: -2.5"
    enc = processor(text, return_tensors="pt")
    decoded = processor.decode(enc["input_ids"][0], enc["number_values"][0], skip_special_tokens=True)
    assert decoded == text  # the angle had decoded as -21.3 (the kind's statistics, not its label's)


VICUNA = (
    "{{ bos_token }}{% for m in messages %}{% if m['role'] == 'user' %}{{ 'USER: ' + m['content'] + ' ' }}"
    "{% else %}{{ 'ASSISTANT: ' + m['content'] + eos_token }}{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}{{ 'ASSISTANT:' }}{% endif %}"
)
LLAMA2 = (
    "{{ bos_token }}{% for m in messages %}{% if m['role'] == 'user' %}{{ '[INST] ' + m['content'] + ' [/INST]' }}"
    "{% else %}{{ ' ' + m['content'] + ' ' + eos_token }}{% endif %}{% endfor %}"
)


@pytest.mark.parametrize(
    "template, user, answer, groups",
    [
        (VICUNA, "The ego drives at {} m/s.", "Keep {} m/s.", {"speed@at", "speed@keep"}),
        (LLAMA2, "Speed: {} m/s.", "Target: {} m/s.", {"speed@speed", "speed@target"}),
    ],
    ids=["vicuna", "llama2"],
)
def test_a_whole_chat_with_text_role_headers_decodes_to_its_numbers(template, user, answer, groups):
    # Each message is scanned alone at encoding; decoding the rendered chat must not read the template's
    # "USER:" / "[INST]" as the numbers' labels (they were de-normalised with another group: 150 -> 41.59).
    import copy

    tokenizer = copy.deepcopy(driving_tokenizer())
    tokenizer.chat_template = template
    processor = DriveCodeProcessor(tokenizer=tokenizer, number_config={"normalization": "zscore"})
    train = [[{"role": "user", "content": user.format(v)},
              {"role": "assistant", "content": answer.format(f"{v / 10:.1f}")}] for v in range(100, 400, 3)]  # fmt: skip
    train += [[{"role": "user", "content": user.format(f"{v / 10:.1f}")},
               {"role": "assistant", "content": answer.format(v)}] for v in range(5, 40, 3)]  # fmt: skip
    assert groups <= set(processor.fit_normalization(train))
    chat = [
        {"role": "user", "content": user.format(150)},
        {"role": "assistant", "content": answer.format(15)},
    ]
    batch = processor(text=[chat])
    for skip in (False, True):
        text = processor.decode(batch["input_ids"][0], batch["number_values"][0], skip_special_tokens=skip)
        assert user.format(150) in text and answer.format(15) in text, text
    assert processor.postprocess_numbers(batch["input_ids"][0], batch["number_values"][0]) == pytest.approx(
        [150.0, 15.0], abs=1e-3
    )


def test_headers_on_their_own_line_are_not_masked():
    # ChatML-style: "<|im_start|>user\n" shares no line with a number; nothing of the text is masked then.
    import copy

    tokenizer = copy.deepcopy(driving_tokenizer())
    tokenizer.chat_template = (
        "{% for m in messages %}{{ '<|' + m['role'] + '|>\\n' + m['content'] + eos_token + '\\n' }}{% endfor %}"
        "{% if add_generation_prompt %}{{ '<|assistant|>\\n' }}{% endif %}"
    )
    assert DriveCodeProcessor(tokenizer=tokenizer)._template_headers() == ()
    tokenizer.chat_template = VICUNA
    assert DriveCodeProcessor(tokenizer=tokenizer)._template_headers() == ("ASSISTANT:", "USER:")


def test_a_whole_vlm_chat_with_text_role_headers_decodes_to_its_numbers():
    # The llava-hf style template takes typed text parts: its headers are found with a typed probe.
    from _helpers_vlm import tiny_llava_next_folder

    from drivecode_hf import wrap_pretrained_vlm

    def chat(a, b):
        return [
            {"role": "user", "content": [{"type": "text", "text": f"The ego drives at {a} m/s."}]},
            {"role": "assistant", "content": [{"type": "text", "text": f"Keep {b} m/s."}]},
        ]

    _, processor = wrap_pretrained_vlm(tiny_llava_next_folder(), number_config={"normalization": "zscore"})
    train = [chat(v, f"{v / 10:.1f}") for v in range(100, 400, 3)] + [
        chat(f"{v / 10:.1f}", v) for v in range(5, 40, 3)
    ]
    assert {"speed@at", "speed@keep"} <= set(processor.fit_normalization(train))
    batch = processor(text=[chat(150, 15)])
    text = processor.decode(batch["input_ids"][0], batch["number_values"][0])
    assert "drives at 150 m/s." in text and "Keep 15 m/s." in text, text


def test_a_short_header_is_not_masked_inside_a_word():
    # A Q/A template's "A:" must not cut the "ETA:" label of a number (150 had decoded as 41.59).
    import copy

    tokenizer = copy.deepcopy(driving_tokenizer())
    tokenizer.chat_template = (
        "{{ bos_token }}{% for m in messages %}{% if m['role'] == 'user' %}{{ 'Q: ' + m['content'] + '\\n' }}"
        "{% else %}{{ 'A: ' + m['content'] + eos_token + '\\n' }}{% endif %}{% endfor %}"
        "{% if add_generation_prompt %}{{ 'A:' }}{% endif %}"
    )
    processor = DriveCodeProcessor(tokenizer=tokenizer, number_config={"normalization": "zscore"})
    assert processor._template_headers() == ("A:", "Q:")

    def chat(a, b):
        return [
            {"role": "user", "content": f"The ETA: {a} s."},
            {"role": "assistant", "content": f"Wait {b} s."},
        ]

    train = [chat(v, f"{v / 10:.1f}") for v in range(100, 400, 3)] + [
        chat(f"{v / 10:.1f}", v) for v in range(5, 40, 3)
    ]
    assert "time@the eta" in processor.fit_normalization(train)
    batch = processor(text=[chat(150, 15)])
    assert processor.postprocess_numbers(batch["input_ids"][0], batch["number_values"][0]) == pytest.approx(
        [150.0, 15.0]
    )
