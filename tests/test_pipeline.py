"""The `drivecode` pipeline, the number-aware streamer, decoding, and the saved remote-code folder."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil

import pytest
import torch
from _helpers_model import TINY_TEXT_CONFIGS
from _helpers_processor import driving_tokenizer
from _helpers_subprocess import run_without_drivecode
from transformers import GenerationConfig, LogitsProcessor, LogitsProcessorList, pipeline

from drivecode_hf import (
    DriveCodeConfig,
    DriveCodeForCausalLM,
    DriveCodePipeline,
    DriveCodeProcessor,
    DriveCodeTextStreamer,
    NumberTextConfig,
    save_drivecode_folder,
)

PROMPT = "The ego vehicle drives at 12.5 m/s with an acceleration of 0.3 m/s^2."
CHAT = [{"role": "user", "content": "There are 3 vehicles ahead; the closest is 24.6 meters away."}]


class ForceTokenAt(LogitsProcessor):
    """Forces `token_id` at the given decode steps (0 = first generated token), for every row.

    One instance per `generate` call: the first call fixes the prompt length.
    """

    def __init__(self, steps, token_id: int):
        self.steps, self.token_id, self.prompt_length = set(steps), token_id, None

    def __call__(self, input_ids, scores):
        if self.prompt_length is None:
            self.prompt_length = input_ids.shape[1]
        if input_ids.shape[1] - self.prompt_length in self.steps:
            scores = torch.full_like(scores, -math.inf)
            scores[:, self.token_id] = 0.0
        return scores


class ForceAnswer(LogitsProcessor):
    """Forces the tokens of `answer` one per decode step (the last one after), whatever the weights."""

    def __init__(self, answer):
        self.answer, self.start = list(answer), None

    def __call__(self, input_ids, scores):
        self.start = input_ids.shape[1] if self.start is None else self.start
        forced_scores = torch.full_like(scores, -math.inf)
        forced_scores[:, self.answer[min(input_ids.shape[1] - self.start, len(self.answer) - 1)]] = 0.0
        return forced_scores


class CollectStreamer(DriveCodeTextStreamer):
    """Keeps the streamed chunks in `chunks` instead of printing them."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.chunks = []

    def on_finalized_text(self, text, stream_end=False):
        self.chunks.append(text)


@pytest.fixture(scope="module")
def processor():
    return DriveCodeProcessor(tokenizer=driving_tokenizer())


def make_model(processor, mode: str = "drivecode", base: str = "llama", seed: int = 0):
    tok = processor.tokenizer
    text_config = dict(
        TINY_TEXT_CONFIGS[base],
        vocab_size=len(tok),
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    torch.manual_seed(seed)
    config = DriveCodeConfig(
        text_config=text_config, number_token_id=processor.number_token_id, number_mode=mode
    )
    return DriveCodeForCausalLM(config).eval()


def forced(processor, steps=(1, 4)):
    return LogitsProcessorList([ForceTokenAt(steps, processor.number_token_id)])


def test_pipeline_string_and_chat(processor):
    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    assert isinstance(pipe, DriveCodePipeline)
    for inputs in (PROMPT, CHAT):
        out = pipe(inputs, max_new_tokens=6, logits_processor=forced(processor))  # a new processor per call
        assert set(out) == {"generated_text", "numbers"}
        assert isinstance(out["generated_text"], str) and "<number_token>" not in out["generated_text"]
        assert len(out["numbers"]) == 2 and all(
            isinstance(x, float) and math.isfinite(x) for x in out["numbers"]
        )


def test_a_conversation_in_the_datas_llava_format_is_one_input(processor):
    # The processor reads LLaVA turns (`from` / `value`, the data's format); the pipeline took a batch of such
    # conversations but one alone, which transformers knows no chat of, went in as a batch of dicts: "got dict".
    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    kwargs = dict(max_new_tokens=4, logits_processor=forced(processor, (1,)), eos_token_id=None)
    llava = [{"from": "human", "value": CHAT[0]["content"]}]
    want = pipe(CHAT, **kwargs)
    assert pipe(llava, **{**kwargs, "logits_processor": forced(processor, (1,))}) == want
    assert pipe([llava], **{**kwargs, "logits_processor": forced(processor, (1,))}) == [want]
    # A prefill to continue, as in a role / content chat.
    prefill = [*llava, {"from": "gpt", "value": "Speed:"}]
    # A message that is neither is named with its keys (it had been "got dict").
    with pytest.raises(ValueError, match=r"an input dict is a chat message .* got one with keys \['role'\]"):
        pipe([{"role": "user"}], max_new_tokens=1)
    with pytest.raises(ValueError, match=r"got one chat message alone; a chat is a list of messages"):
        pipe(CHAT[0], max_new_tokens=1)
    continued = pipe(prefill, **{**kwargs, "logits_processor": forced(processor, (1,))})
    assert continued == pipe(
        CHAT + [{"role": "assistant", "content": "Speed:"}],
        **{**kwargs, "logits_processor": forced(processor, (1,))},
    )


def test_a_chat_ending_with_an_assistant_message_is_continued(processor):
    # As in the stock text-generation pipeline. Before, the prefill was closed and a new assistant turn begun.
    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    chat = [
        {"role": "user", "content": "Ego speed 21.3 m/s. Predict."},
        {"role": "assistant", "content": "Speed:"},
    ]
    decode = processor.tokenizer.decode
    assert decode(pipe.preprocess(chat)["input_ids"][0]).endswith("<|assistant|>\nSpeed:")
    closed = decode(pipe.preprocess(chat, continue_final_message=False)["input_ids"][0])
    assert closed.endswith("Speed:<|eos|>\n<|assistant|>\n")
    # An explicit add_generation_prompt=True closes it too; with continue_final_message=True it is an error.
    assert decode(pipe.preprocess(chat, add_generation_prompt=True)["input_ids"][0]) == closed
    with pytest.raises(ValueError, match="give one of them"):
        pipe.preprocess(chat, add_generation_prompt=True, continue_final_message=True)
    out = pipe(chat, max_new_tokens=4, logits_processor=forced(processor))
    assert isinstance(out["generated_text"], str)


@pytest.mark.parametrize("batch_size", [1, 2])
def test_a_continued_prefill_gives_the_answers_number_the_statistics_of_its_label(batch_size):
    # Trained as "Speed: 150 m/s" (group speed@speed); continuing the prefill "Speed:", the answer's ids alone,
    # "<number_token> m/s", had lost the label and were de-normalised with the pooled speed statistics (60.84).
    import copy
    import random

    from drivecode_hf import NumberTextConfig

    proc = DriveCodeProcessor(
        tokenizer=copy.deepcopy(driving_tokenizer()), number_config=NumberTextConfig(normalization="zscore")
    )
    rng = random.Random(0)
    train = [
        [
            {"role": "user", "content": f"Lead car at {rng.uniform(0, 5):.1f} m/s. Predict."},
            {"role": "assistant", "content": f"Speed: {rng.uniform(100, 200):.1f} m/s"},
        ]
        for _ in range(50)
    ]
    proc.fit_normalization(train)
    encoded = proc(train[0][:1] + [{"role": "assistant", "content": "Speed: 150 m/s"}])
    trained = [v for v in encoded["number_values"] if not math.isnan(v)][-1]  # 150 m/s in model space
    model = make_model(proc)
    model.number_head.register_forward_hook(lambda module, args, out: torch.full_like(out, trained))
    answer = [proc.number_token_id, *proc.tokenizer.encode(" m/s", add_special_tokens=False)]
    chat = [train[0][0], {"role": "assistant", "content": "Speed:"}]
    pipe = pipeline("drivecode", model=model, processor=proc)
    outs = pipe(
        [chat, chat],
        batch_size=batch_size,
        max_new_tokens=len(answer),
        logits_processor=LogitsProcessorList([ForceAnswer(answer)]),
        eos_token_id=None,
    )
    for out in outs:
        assert out["numbers"] == pytest.approx([150.0], abs=0.01)
        assert out["generated_text"].strip().startswith("150")
    # A prompt that is not continued has no such context.
    assert pipe.preprocess(train[0][:1])["prefill"] == [""]


def test_the_streamer_reads_a_number_after_its_keyword_as_the_decode_does():
    """A number's statistics come from its kind and label, which the stream must read where the final decode does:
    in an assistant prefill that generation continued (not among the streamed tokens), and on the line before a
    line break ("Speed:\n" + number). Both had streamed the number de-normalised with another group's statistics."""
    import copy
    import random

    from drivecode_hf import NumberTextConfig

    def zscore_processor(train):
        proc = DriveCodeProcessor(
            tokenizer=copy.deepcopy(driving_tokenizer()),
            number_config=NumberTextConfig(normalization="zscore"),
        )
        proc.fit_normalization(train)
        return proc

    def hold_head_at(value):  # every number the head gives is `value` (model space)
        return lambda module, args, out: torch.full_like(out, value)

    # 1. The pipeline continues the prefill "Speed:" (group speed@speed) and tells the streamer.
    rng = random.Random(0)
    train = [
        [
            {"role": "user", "content": f"Lead car at {rng.uniform(0, 5):.1f} m/s. Predict."},
            {"role": "assistant", "content": f"Speed: {rng.uniform(100, 200):.1f} m/s"},
        ]
        for _ in range(50)
    ]
    proc = zscore_processor(train)
    encoded = proc(train[0][:1] + [{"role": "assistant", "content": "Speed: 150 m/s"}])
    model = make_model(proc)
    model.number_head.register_forward_hook(hold_head_at([v for v in encoded["number_values"] if v == v][-1]))
    answer = [proc.number_token_id, *proc.tokenizer.encode(" m/s", add_special_tokens=False)]
    streamer = CollectStreamer(proc, skip_prompt=True, skip_special_tokens=True)
    out = pipeline("drivecode", model=model, processor=proc)(
        [train[0][0], {"role": "assistant", "content": "Speed:"}],
        max_new_tokens=len(answer),
        logits_processor=LogitsProcessorList([ForceAnswer(answer)]),
        eos_token_id=None,
        streamer=streamer,
    )
    assert out["numbers"] == pytest.approx([150.0], abs=0.01)
    assert "".join(streamer.chunks) == out["generated_text"]
    assert streamer._context == ""  # (the prefill served that stream only)

    # 2. The keyword is generated and the number comes after a line break: a speed, not a unit-less scalar.
    proc = zscore_processor([f"Speed:\n{10 + i * 0.5}. Count {i * 7}." for i in range(40)])
    trained = [v for v in proc("Speed:\n12.5")["number_values"] if v == v][0]
    model = make_model(proc)
    model.number_head.register_forward_hook(hold_head_at(trained))
    tokens = proc.tokenizer.encode
    answer = [
        *tokens("Speed:\n", add_special_tokens=False),
        proc.number_token_id,
        *tokens(" then stop.", add_special_tokens=False),
    ]
    streamer = CollectStreamer(proc, skip_prompt=True, skip_special_tokens=True)
    prompt = proc(text="Predict the speed.", return_tensors="pt")
    generated = model.generate(
        **{k: prompt[k] for k in ("input_ids", "attention_mask", "number_values")},
        max_new_tokens=len(answer),
        logits_processor=LogitsProcessorList([ForceAnswer(answer)]),
        eos_token_id=None,
        streamer=streamer,
        return_dict_in_generate=True,
    )
    start = prompt["input_ids"].shape[1]
    expected = proc.decode(
        generated.sequences[0, start:],
        number_values=generated.number_values[0, start:],
        skip_special_tokens=True,
    )
    assert expected.strip() == "Speed:\n12.5 then stop."
    assert "".join(streamer.chunks) == expected


def test_pipeline_output_is_generate_plus_decode(processor):
    """The pipeline = processor -> generate -> processor.decode / postprocess_numbers, nothing lost."""
    model = make_model(processor, base="gpt2")
    pipe = pipeline(
        "drivecode", model=model, processor=processor, max_new_tokens=7
    )  # init-time generate kwarg
    out = pipe(PROMPT, logits_processor=forced(processor, (0, 2, 3)))
    inputs = processor(text=PROMPT, return_tensors="pt")
    ref = model.generate(
        input_ids=inputs["input_ids"],
        attention_mask=inputs["attention_mask"],
        number_values=inputs["number_values"],
        max_new_tokens=7,
        logits_processor=forced(processor, (0, 2, 3)),
        return_dict_in_generate=True,
    )
    start = inputs["input_ids"].shape[1]
    ids, values = ref.sequences[0, start:], ref.number_values[0, start:]
    assert len(ids) == 7
    assert out["generated_text"] == processor.decode(ids, number_values=values, skip_special_tokens=True)
    assert out["numbers"] == pytest.approx(processor.postprocess_numbers(ids.tolist(), values.tolist()))
    assert len(out["numbers"]) == 3


def test_pipeline_batch_equals_one_by_one(processor):
    pipe = pipeline("drivecode", model=make_model(processor, base="qwen2"), processor=processor)
    inputs = [PROMPT, "Steering angle 0.12 rad, speed 40 km/h.", CHAT, "a 3.5 m/s"]
    kwargs = dict(max_new_tokens=5, eos_token_id=None)
    batched = pipe(inputs, batch_size=4, logits_processor=forced(processor, (1,)), **kwargs)
    single = [pipe(x, logits_processor=forced(processor, (1,)), **kwargs) for x in inputs]
    assert len(batched) == len(inputs)
    for got, want in zip(batched, single):
        assert got["generated_text"] == want["generated_text"]
        assert got["numbers"] == pytest.approx(want["numbers"], abs=1e-4)


def test_pipeline_generate_kwargs_pass_through(processor):
    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    torch.manual_seed(0)
    many = pipe(PROMPT, max_new_tokens=4, do_sample=True, num_return_sequences=3, eos_token_id=None)
    assert isinstance(many, list) and len(many) == 3
    short = pipe(PROMPT, max_new_tokens=1, logits_processor=forced(processor, (0,)))
    assert len(short["numbers"]) == 1
    # The stock text-generation pipeline's own options are named as such (they reached `generate`, which called
    # them unused model kwargs).
    for option in ("return_full_text", "clean_up_tokenization_spaces"):
        with pytest.raises(
            ValueError, match=rf"DriveCodePipeline: {option}: text-generation pipeline option"
        ):
            pipe(PROMPT, max_new_tokens=1, **{option: True})


def test_text_mode_pipeline_reads_numbers_from_text(processor):
    model = make_model(processor, mode="text")
    pipe = pipeline(
        "drivecode", model=model, processor=DriveCodeProcessor(processor.tokenizer, number_mode="text")
    )
    digits = [processor.tokenizer.convert_tokens_to_ids(d) for d in "42"]

    assert all(d is not None for d in digits)
    out = pipe(
        PROMPT,
        max_new_tokens=len(processor.tokenizer.encode(" 42 m/s", add_special_tokens=False)),
        logits_processor=LogitsProcessorList(
            [ForceAnswer(processor.tokenizer.encode(" 42 m/s", add_special_tokens=False))]
        ),
    )
    assert out["generated_text"].strip() == "42 m/s"
    assert out["numbers"] == [42.0]


def test_text_mode_number_token_without_a_value_is_no_number(processor):
    # A `text` model can generate `<number_token>` (the stock loop does not ban it); with no value it stays in the
    # text. Before, `numbers` read it back as NaN (`[nan, 42.0]`), where the number-head modes leave such a token out.
    model = make_model(processor, mode="text")
    pipe = pipeline(
        "drivecode", model=model, processor=DriveCodeProcessor(processor.tokenizer, number_mode="text")
    )
    answer = [
        processor.number_token_id,
        *processor.tokenizer.encode(" m/s, 42 m/s", add_special_tokens=False),
    ]
    out = pipe(
        PROMPT, max_new_tokens=len(answer), logits_processor=LogitsProcessorList([ForceAnswer(answer)])
    )
    assert out["generated_text"].strip() == "<number_token> m/s, 42 m/s"
    assert out["numbers"] == [42.0]


def test_number_head_modes_give_only_the_heads_values(processor):
    # An answer that writes a quantity as digits instead of `<number_token>`: the text keeps it, `numbers` (the
    # head's values) has none. Before, such an answer's `numbers` were read from its text, and an answer with one
    # number token and one written number gave the head's value only.
    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    answer = processor.tokenizer.encode(" 42 m/s", add_special_tokens=False)
    out = pipe(
        PROMPT, max_new_tokens=len(answer), logits_processor=LogitsProcessorList([ForceAnswer(answer)])
    )
    assert out["generated_text"].strip() == "42 m/s" and out["numbers"] == []


def test_a_head_output_out_of_range_is_no_number_and_fails_nothing():
    """symlog decodes nothing beyond +-88.72: decode wrote `<number_token>` for such a head output, but `numbers`
    (postprocess_numbers) raised ValueError, so the whole pipeline call failed on one number."""
    proc = DriveCodeProcessor(driving_tokenizer(), number_config=NumberTextConfig(normalization="symlog"))
    model = make_model(proc)
    with torch.no_grad():
        model.number_head.linear_2.weight.zero_()
        model.number_head.linear_2.bias.fill_(1000.0)  # every number out of range
    pipe = pipeline("drivecode", model=model, processor=proc)
    out = pipe(PROMPT, max_new_tokens=6, logits_processor=forced(proc))
    assert out["generated_text"].count("<number_token>") == 2 and out["numbers"] == []
    streamer = CollectStreamer(proc, skip_prompt=True, skip_special_tokens=True)
    inputs = proc(text=PROMPT, return_tensors="pt")
    model.generate(
        **{k: inputs[k] for k in ("input_ids", "attention_mask", "number_values")},
        max_new_tokens=6,
        logits_processor=forced(proc),
        streamer=streamer,
    )
    assert "".join(streamer.chunks) == out["generated_text"]


def test_numbers_are_read_with_the_kinds_of_the_text_around_an_unread_one():
    """`numbers` dropped a `<number_token>` without a value before reading the others' kinds: in
    "(<number_token>, <number_token>)" with the first NaN, the second lost its pair and was read with the scalar's
    statistics (0.2) where the text wrote it as a coordinate (20)."""
    stats = {"coordinate": {"min": 0.0, "max": 100.0}, "scalar": {"min": 0.0, "max": 1.0}}
    proc = DriveCodeProcessor(
        driving_tokenizer(), number_config=NumberTextConfig(normalization="minmax", normalization_stats=stats)
    )
    pipe = pipeline("drivecode", model=make_model(proc), processor=proc)
    enc = proc(text="Waypoints: (<number_token>, <number_token>).", number_values=[[10.0, 20.0]])
    ids, values = list(enc["input_ids"]), list(enc["number_values"])
    values[ids.index(proc.number_token_id)] = math.nan
    text = proc.decode(ids, values, skip_special_tokens=True)
    assert text.endswith("Waypoints: (<number_token>, 20).")
    assert pipe._numbers(ids, values, text) == [pytest.approx(20.0)]


def test_stop_strings_and_stop_sequence_stop_the_answer(processor):
    # `generate` needs the tokenizer to match stop strings: the pipeline passes its own, and takes the stock
    # text-generation pipeline's `stop_sequence` too.
    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    answer = processor.tokenizer.encode(" Keep lane. Speed up.", add_special_tokens=False)
    force = dict(max_new_tokens=len(answer), logits_processor=LogitsProcessorList([ForceAnswer(answer)]))
    assert pipe(PROMPT, **force)["generated_text"].strip() == "Keep lane. Speed up."
    for stop in (dict(stop_strings=["lane"]), dict(stop_sequence="lane")):
        force["logits_processor"] = LogitsProcessorList([ForceAnswer(answer)])
        assert pipe(PROMPT, **force, **stop)["generated_text"].strip() == "Keep lane", stop


def test_stop_strings_in_a_generation_config_stop_the_answer_without_a_deprecation_warning(processor):
    # The tokenizer was passed only for `stop_strings` given as an option or in the model's generation config, and
    # `pad_token_id` went beside a given `generation_config` (generate deprecates that), not into its copy.
    model = make_model(processor)
    answer = processor.tokenizer.encode(" Keep lane. Speed up.", add_special_tokens=False)
    config = GenerationConfig(max_new_tokens=len(answer), stop_strings=["lane"])
    per_call = pipeline("drivecode", model=model, processor=processor)
    at_init = pipeline("drivecode", model=model, processor=processor, generation_config=config)
    # transformers logs the deprecation (its library logger does not propagate to pytest's capture).
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    transformers_logger = logging.getLogger("transformers")
    transformers_logger.addHandler(handler)
    try:
        for pipe, kwargs in ((per_call, {"generation_config": config}), (at_init, {})):
            out = pipe(PROMPT, logits_processor=LogitsProcessorList([ForceAnswer(answer)]), **kwargs)
            assert out["generated_text"].strip() == "Keep lane"
        # (and a given generation_config without stop strings: pad_token_id goes into its copy too)
        assert "generated_text" in per_call(PROMPT, generation_config=GenerationConfig(max_new_tokens=2))
    finally:
        transformers_logger.removeHandler(handler)
    messages = [record.getMessage() for record in records]
    assert not [m for m in messages if "Passing `generation_config` together with" in m], messages


def test_streamer_writes_numbers_as_they_come(processor):
    model = make_model(processor)
    chunks = []

    class Collect(DriveCodeTextStreamer):
        def on_finalized_text(self, text, stream_end=False):
            chunks.append(text)

    inputs = processor(text=PROMPT, return_tensors="pt")
    out = model.generate(
        input_ids=inputs["input_ids"],
        attention_mask=inputs["attention_mask"],
        number_values=inputs["number_values"],
        max_new_tokens=8,
        logits_processor=forced(processor, (1, 5)),
        streamer=Collect(processor, skip_prompt=True, skip_special_tokens=True),
        return_dict_in_generate=True,
    )
    start = inputs["input_ids"].shape[1]
    expected = processor.decode(
        out.sequences[0, start:], number_values=out.number_values[0, start:], skip_special_tokens=True
    )
    assert "".join(chunks) == expected and "<number_token>" not in expected
    assert len(chunks) >= 3  # streamed step by step, not once at the end

    # With the prompt: its numbers are written in too.
    chunks.clear()
    model.generate(
        **{k: inputs[k] for k in ("input_ids", "attention_mask", "number_values")},
        max_new_tokens=2,
        streamer=Collect(processor, skip_special_tokens=True),
    )
    assert "".join(chunks).startswith("The ego vehicle drives at 12.5 m/s")


@pytest.mark.parametrize("convert_units", [False, True])
def test_streamed_text_equals_the_decode_when_what_follows_a_number_sets_its_text(convert_units):
    """A number's text depends on what follows it in its sentence: its unit (precision, conversion) and the pair
    it closes. The stream must not print it before that, nor print text that the final decode changes."""
    from drivecode_hf import NumberTextConfig

    processor = DriveCodeProcessor(
        tokenizer=driving_tokenizer(), number_config=NumberTextConfig(convert_units=convert_units)
    )
    model = make_model(processor)
    answer_text = "Speed 30 km/h, ratio 40 % and done. Waypoints: (3.5, -0.2), (7.0, 0.1). Next."
    answer = processor(text=[answer_text])["input_ids"][0]
    answer = [i for i in answer if i != processor.tokenizer.bos_token_id]

    streamer = CollectStreamer(processor, skip_prompt=True, skip_special_tokens=True)
    inputs = processor(text=PROMPT, return_tensors="pt")
    out = model.generate(
        **{k: inputs[k] for k in ("input_ids", "attention_mask", "number_values")},
        max_new_tokens=len(answer),
        logits_processor=LogitsProcessorList([ForceAnswer(answer)]),
        streamer=streamer,
        return_dict_in_generate=True,
    )
    start = inputs["input_ids"].shape[1]
    expected = processor.decode(
        out.sequences[0, start:], number_values=out.number_values[0, start:], skip_special_tokens=True
    )
    assert "".join(streamer.chunks) == expected and expected.startswith("Speed ")
    assert sum(bool(c) for c in streamer.chunks) >= 3  # still streamed, sentence by sentence at least


def test_a_loaded_checkpoint_saved_again_with_save_pretrained_still_runs_its_pipeline(
    processor, tmp_path, monkeypatch
):
    """config.json keeps `custom_pipelines` through a load: `save_pretrained` must write the code it names, or
    drop the entry where that code is not at hand, so that the folder never names a file it lacks."""
    from drivecode_hf.models.drivecode import modeling_drivecode

    first, again = tmp_path / "first", tmp_path / "again"
    save_drivecode_folder(make_model(processor), processor, first)
    loaded = DriveCodeForCausalLM.from_pretrained(first)
    loaded.save_pretrained(again)
    DriveCodeProcessor.from_pretrained(first).save_pretrained(again)
    assert (again / "pipeline_drivecode.py").read_text() == (first / "pipeline_drivecode.py").read_text()
    want = pipeline(model=str(first), trust_remote_code=True)(PROMPT, max_new_tokens=4)
    assert pipeline(model=str(again), trust_remote_code=True)(PROMPT, max_new_tokens=4) == want
    # Remote code without the package has no pipeline file beside it: it comes from the folder loaded from...
    monkeypatch.setattr(modeling_drivecode, "_CODE_DIR", str(tmp_path / "elsewhere"))
    loaded.save_pretrained(tmp_path / "resaved")
    assert (tmp_path / "resaved" / "pipeline_drivecode.py").read_text() == (
        first / "pipeline_drivecode.py"
    ).read_text()
    # ... and where that folder lacks it too, the folder gets no entry, not a dead one.
    (first / "pipeline_drivecode.py").unlink()
    loaded.save_pretrained(tmp_path / "bare")
    assert "custom_pipelines" not in json.loads((tmp_path / "bare" / "config.json").read_text())
    assert not (tmp_path / "bare" / "pipeline_drivecode.py").exists()


def test_the_pipelines_own_save_pretrained_writes_a_folder_that_loads(processor, tmp_path):
    """`pipe.save_pretrained(folder)` saves the processor too: the stock save wrote the model and the tokenizer only,
    so `pipeline(model=folder, trust_remote_code=True)` failed (here: no processor_config.json; without the package:
    no processing_drivecode.py, which the tokenizer's config names)."""
    from drivecode_hf.models.drivecode.pipeline_drivecode import check_drivecode_folder

    pipe = pipeline("drivecode", model=make_model(processor), processor=processor)
    pipe.save_pretrained(tmp_path)
    assert check_drivecode_folder(tmp_path) == []
    again = pipeline(model=str(tmp_path), trust_remote_code=True)
    assert again(PROMPT, max_new_tokens=4, logits_processor=forced(processor)) == pipe(
        PROMPT, max_new_tokens=4, logits_processor=forced(processor)
    )


def test_save_pretrained_over_an_older_save_rewrites_its_pipeline_code(processor, tmp_path, monkeypatch):
    """A re-save into a folder holding an older save's pipeline_drivecode.py writes today's, as transformers rewrites
    the modeling code there: before, an existing file was kept, so the folder paired an older package's pipeline
    with today's model code."""
    from drivecode_hf.models.drivecode import modeling_drivecode

    folder = tmp_path / "run"
    save_drivecode_folder(make_model(processor), processor, folder)
    current = (folder / "pipeline_drivecode.py").read_text()
    for name in ("pipeline_drivecode.py", "modeling_drivecode.py"):
        with open(folder / name, "a", encoding="utf-8") as handle:
            handle.write("\nOLDER_PACKAGE = True\n")
    loaded = DriveCodeForCausalLM.from_pretrained(folder)
    loaded.save_pretrained(folder)
    assert "OLDER_PACKAGE" not in (folder / "modeling_drivecode.py").read_text()
    assert (folder / "pipeline_drivecode.py").read_text() == current
    # Remote code without the package, saved into the folder it was loaded from: that folder's file is the source.
    monkeypatch.setattr(modeling_drivecode, "_CODE_DIR", str(tmp_path / "elsewhere"))
    loaded.save_pretrained(folder)
    assert (folder / "pipeline_drivecode.py").read_text() == current
    assert "custom_pipelines" in json.loads((folder / "config.json").read_text())


def test_save_pretrained_with_push_to_hub_uploads_the_pipeline_code(processor, tmp_path, monkeypatch):
    """`save_pretrained(push_to_hub=True)` uploads from inside the stock save: the pipeline code config.json names
    must be among the files it uploads (the Hub calls are replaced; transformers 5.27.1 internals)."""
    import types

    from transformers import modeling_utils
    from transformers.utils.hub import PushToHubMixin

    save_drivecode_folder(make_model(processor), processor, tmp_path / "first")
    loaded = DriveCodeForCausalLM.from_pretrained(tmp_path / "first")
    uploaded = []

    def upload(self, working_dir, repo_id, files_timestamps, **kwargs):
        uploaded.extend(
            name
            for name in os.listdir(working_dir)
            if name not in files_timestamps
            or os.path.getmtime(os.path.join(working_dir, name)) > files_timestamps[name]
        )

    api = types.SimpleNamespace(create_repo=lambda repo_id, **kwargs: types.SimpleNamespace(repo_id=repo_id))
    monkeypatch.setattr(modeling_utils, "hf_api", lambda: api)
    monkeypatch.setattr(
        modeling_utils,
        "create_and_tag_model_card",
        lambda *a, **k: types.SimpleNamespace(save=lambda path: None),
    )
    monkeypatch.setattr(PushToHubMixin, "_upload_modified_files", upload)
    loaded.save_pretrained(tmp_path / "pushed", push_to_hub=True, repo_id="someone/drivecode-tiny")
    assert {"config.json", "model.safetensors", "pipeline_drivecode.py"} <= set(uploaded), uploaded


def test_save_drivecode_folder_push_to_hub_uploads_the_whole_folder(processor, tmp_path, monkeypatch):
    """`save_drivecode_folder(..., push_to_hub=True)` uploads the finished folder, processor included, under the
    folder's name by default. Before, the flag went to `model.save_pretrained`, which uploaded the temporary
    folder's model files under its `.NAME.tmp-*` name, before the processor was written."""
    import types

    import huggingface_hub
    from huggingface_hub.errors import HfHubHTTPError
    from huggingface_hub.utils import httpx

    calls, cards, uploads, forbidden = [], [], [], False

    class FakeApi:
        def __init__(self, token=None):
            calls.append(("token", token))

        def create_repo(self, repo_id, private=None, exist_ok=False):
            calls.append(("create_repo", repo_id, private, exist_ok))
            return types.SimpleNamespace(repo_id=f"someone/{repo_id}" if "/" not in repo_id else repo_id)

        def create_branch(self, repo_id, branch, exist_ok=False):
            calls.append(("create_branch", repo_id, branch, exist_ok))
            if forbidden:  # (a repo one cannot write to)
                request = httpx.Request(
                    "POST", f"https://huggingface.co/api/models/{repo_id}/branch/{branch}"
                )
                raise HfHubHTTPError("403 Forbidden", response=httpx.Response(403, request=request))

        def upload_folder(self, repo_id, folder_path, ignore_patterns, **kwargs):
            calls.append(("upload", repo_id, folder_path, sorted(os.listdir(folder_path)), ignore_patterns))
            uploads.append({key: kwargs[key] for key in ("create_pr", "revision")})
            readme = os.path.join(folder_path, "README.md")
            cards.append(open(readme, encoding="utf-8").read() if os.path.exists(readme) else None)

        def create_commit(self, repo_id, operations, commit_message, create_pr=None, revision=None):
            paths = sorted(op.path_in_repo for op in operations)
            calls.append(("create_commit", repo_id, paths, create_pr, revision))

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    folder = tmp_path / "drivecode-tiny"
    save_drivecode_folder(make_model(processor), processor, folder, push_to_hub=True, private=True)
    assert calls[1] == ("create_repo", "drivecode-tiny", True, True)
    _, repo_id, uploaded_from, files, ignored = calls[2]
    assert repo_id == "someone/drivecode-tiny" and uploaded_from == os.path.realpath(folder)
    assert {"config.json", "model.safetensors", "processor_config.json", "tokenizer.json",
            "pipeline_drivecode.py"} <= set(files), files  # fmt: skip
    assert "trainer/*" in ignored
    calls.clear()
    # The model card's example (`drivecode train` writes it after the save: here a copy in the folder) loads the
    # pushed repo; it said `PATH_OR_REPO` on the Hub.
    from drivecode_hf.model_card import build_model_card

    card = str(build_model_card(number_mode="drivecode", metrics=None, results_section="-", training="-",
                                parameters=1, n_train=1, scenarios=["highway"]))  # fmt: skip
    example = 'driver = pipeline(model="PATH_OR_REPO", trust_remote_code=True)\n'
    assert card.count(example) == 1
    # The line above it says what to put there (a card uploaded by hand, `hf upload`, keeps the placeholder; it
    # said nothing of it): the push names the repo and drops it.
    note = '# PATH_OR_REPO: this model\'s folder, or the Hub repo id ("user/name") it was uploaded to.\n'
    assert card.count(note + example) == 1
    (folder / "README.md").write_text(card)
    save_drivecode_folder(
        make_model(processor), processor, folder, push_to_hub=True, repo_id="org/x", token="t"
    )
    assert calls[0] == ("token", "t") and calls[1][1] == "org/x" and calls[2][1] == "org/x"
    named = example.replace("PATH_OR_REPO", "org/x")
    assert cards[-1] == (folder / "README.md").read_text() == card.replace(note + example, named)
    # A `revision` branch is created first, as `push_to_hub` does: `upload_folder` commits only to an existing
    # branch (a new one was a 404 from the Hub, after the whole save).
    calls.clear()
    save_drivecode_folder(make_model(processor), processor, folder, push_to_hub=True, revision="dev")
    assert calls[2] == ("create_branch", "someone/drivecode-tiny", "dev", True) and calls[3][0] == "upload"
    # A pull request against a branch, as `push_to_hub` opens it: huggingface_hub's `upload_folder` opens pull
    # requests against the default branch only and refused it (a ValueError), after the whole save; now one commit
    # (`create_commit`, as `push_to_hub` makes it) of the folder's files, without its Trainer state, into a PR,
    # against the branch created first, as `push_to_hub` does (it was not: a new one was a 404 after the save).
    (folder / "trainer").mkdir()
    (folder / "trainer" / "state.json").write_text("{}")
    calls.clear()
    save_drivecode_folder(
        make_model(processor), processor, folder, push_to_hub=True, create_pr=True, revision="dev"
    )
    assert [call[0] for call in calls] == ["token", "create_repo", "create_branch", "create_commit"]
    assert calls[2] == ("create_branch", "someone/drivecode-tiny", "dev", True)
    _, repo_id, paths, create_pr, revision = calls[3]
    assert (repo_id, create_pr, revision) == ("someone/drivecode-tiny", True, "dev")
    assert {"config.json", "model.safetensors", "processor_config.json", "pipeline_drivecode.py"} <= set(
        paths
    )
    assert not any(path.startswith("trainer") for path in paths), paths
    # A pull request to a repo one cannot write to: the branch cannot be created there (403), the PR still opens;
    # without `create_pr` the 403 is the error.
    calls.clear()
    forbidden = True
    save_drivecode_folder(
        make_model(processor), processor, folder, push_to_hub=True, create_pr=True, revision="dev"
    )
    assert [call[0] for call in calls] == ["token", "create_repo", "create_branch", "create_commit"]
    with pytest.raises(HfHubHTTPError, match="403"):
        save_drivecode_folder(make_model(processor), processor, folder, push_to_hub=True, revision="dev")
    forbidden = False
    # An open pull request's ref with `create_pr`: a commit onto that PR (`upload_folder` to the ref). Before, it
    # went to `create_commit(create_pr=True, revision="refs/pr/3")`: a new PR opened from a PR ref, which is not a
    # branch (refused by the Hub, after the whole save).
    calls.clear()
    save_drivecode_folder(
        make_model(processor), processor, folder, push_to_hub=True, create_pr=True, revision="refs/pr/3"
    )
    assert [call[0] for call in calls] == ["token", "create_repo", "upload"]
    assert uploads[-1] == {"create_pr": False, "revision": "refs/pr/3"}
    # Saved into the current folder: the repo is still that folder's name (it was ".", refused by the Hub as a repo
    # id after the whole save).
    calls.clear()
    monkeypatch.chdir(folder)
    save_drivecode_folder(make_model(processor), processor, ".", push_to_hub=True)
    assert calls[1] == ("create_repo", "drivecode-tiny", None, True)


@pytest.mark.parametrize("source", ["folder", "hub"])
def test_saved_folder_generates_the_same_in_a_fresh_process(processor, tmp_path, source):
    """(f) model + processor + pipeline code in one folder; a Python without drivecode_hf reproduces them, from the
    folder's path or, as pushed to the Hub, by its repo id (the folder as a snapshot in an offline Hub cache)."""
    model = make_model(processor)
    folder = tmp_path / "drivecode_tiny"
    save_drivecode_folder(model, processor, folder)
    name, env = str(folder), None
    if source == "hub":
        commit, repo = "0" * 40, tmp_path / "hub" / "models--me--drivecode-tiny"
        shutil.copytree(folder, repo / "snapshots" / commit)
        (repo / "refs").mkdir()
        (repo / "refs" / "main").write_text(commit)
        name, env = "me/drivecode-tiny", {"HF_HUB_CACHE": str(tmp_path / "hub")}
    pipe = pipeline("drivecode", model=model, processor=processor)
    want_pipe = pipe(
        [PROMPT, CHAT], batch_size=2, max_new_tokens=6, logits_processor=forced(processor), eos_token_id=None
    )
    inputs = processor(text=PROMPT, return_tensors="pt")
    want = model.generate(
        **{k: inputs[k] for k in ("input_ids", "attention_mask", "number_values")},
        max_new_tokens=6,
        logits_processor=forced(processor),
        return_dict_in_generate=True,
        eos_token_id=None,
    )

    code = f"""
    import json, math
    import torch
    from transformers import AutoModelForCausalLM, AutoProcessor, LogitsProcessor, LogitsProcessorList, pipeline

    class ForceTokenAt(LogitsProcessor):
        def __init__(self, steps, token_id):
            self.steps, self.token_id, self.prompt_length = set(steps), token_id, None
        def __call__(self, input_ids, scores):
            if self.prompt_length is None:
                self.prompt_length = input_ids.shape[1]
            if input_ids.shape[1] - self.prompt_length in self.steps:
                scores = torch.full_like(scores, -math.inf)
                scores[:, self.token_id] = 0.0
            return scores

    folder = {name!r}
    pipe = pipeline(model=folder, trust_remote_code=True)
    assert type(pipe).__module__.startswith("transformers_modules"), type(pipe).__module__
    assert type(pipe.model).__module__.startswith("transformers_modules"), type(pipe.model).__module__
    nid = pipe.model.config.number_token_id
    got_pipe = pipe({[PROMPT, CHAT]!r}, batch_size=2, max_new_tokens=6,
                    logits_processor=LogitsProcessorList([ForceTokenAt((1, 4), nid)]), eos_token_id=None)
    processor = AutoProcessor.from_pretrained(folder, trust_remote_code=True)
    model = AutoModelForCausalLM.from_pretrained(folder, trust_remote_code=True).eval()
    inputs = processor(text={PROMPT!r}, return_tensors="pt")
    out = model.generate(**{{k: inputs[k] for k in ("input_ids", "attention_mask", "number_values")}},
                         max_new_tokens=6, logits_processor=LogitsProcessorList([ForceTokenAt((1, 4), nid)]),
                         return_dict_in_generate=True, eos_token_id=None)
    print("RESULT" + json.dumps(dict(pipe=got_pipe, sequences=out.sequences.tolist(),
                                     values=[[None if math.isnan(v) else v for v in row]
                                             for row in out.number_values.tolist()])))
    """
    result = run_without_drivecode(code, env=env)
    got = json.loads(result.stdout.split("RESULT", 1)[1])
    assert got["sequences"] == want.sequences.tolist()
    got_values = torch.tensor([[math.nan if v is None else v for v in row] for row in got["values"]])
    torch.testing.assert_close(got_values, want.number_values, atol=1e-5, rtol=0, equal_nan=True)
    assert [o["generated_text"] for o in got["pipe"]] == [o["generated_text"] for o in want_pipe]
    for g, w in zip(got["pipe"], want_pipe):
        assert g["numbers"] == pytest.approx(w["numbers"], abs=1e-4) and len(w["numbers"]) == 2


def test_a_model_loaded_from_the_hub_by_remote_code_saves_its_pipeline_code_again(processor, tmp_path):
    """A Python without drivecode_hf loads a pushed folder by repo id with `AutoModelForCausalLM` and saves it (a
    fine-tune's usual round): the new folder keeps its `drivecode` pipeline, the code taken from the repo at the
    loaded commit. Before, the pipeline code was looked for beside the remote code (transformers fetches only the
    files the model imports) and in `_name_or_path` as a folder (a repo id is none), so the entry was dropped with a
    warning, and `pipeline(model=new_folder)` could not load the folder."""
    folder = tmp_path / "drivecode_tiny"
    save_drivecode_folder(make_model(processor), processor, folder)
    commit, repo = "0123456789abcdef" * 2 + "01234567", tmp_path / "hub" / "models--me--drivecode-tiny"
    shutil.copytree(folder, repo / "snapshots" / commit)  # (as in the Hub cache once its files were fetched)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    again = tmp_path / "again"
    code = f"""
        import json, os
        from transformers import AutoModelForCausalLM
        model = AutoModelForCausalLM.from_pretrained("me/drivecode-tiny", trust_remote_code=True)
        model.save_pretrained({str(again)!r})
        print("RESULT" + json.dumps(json.load(open(os.path.join({str(again)!r}, "config.json"))).get("custom_pipelines")))
    """
    result = run_without_drivecode(code, env={"HF_HUB_CACHE": str(tmp_path / "hub")})
    assert (
        json.loads(result.stdout.split("RESULT", 1)[1])
        == json.loads((folder / "config.json").read_text())["custom_pipelines"]
    )
    assert (again / "pipeline_drivecode.py").read_text() == (folder / "pipeline_drivecode.py").read_text()


@pytest.mark.slow
def test_fresh_process_helper_really_blocks_the_package():
    out = run_without_drivecode(
        """
        import importlib.util, sys
        try:
            import drivecode_hf.models.drivecode.modeling_drivecode
        except ModuleNotFoundError as e:
            print("blocked", e.name)
        """
    )
    assert "blocked drivecode_hf" in out.stdout


def test_save_folder_rejects_mismatched_number_token(processor, tmp_path):
    model = make_model(processor)
    model.config.number_token_id = processor.number_token_id + 1
    with pytest.raises(ValueError, match="number_token_id"):
        save_drivecode_folder(model, processor, tmp_path / "bad")


def test_parts_of_another_number_mode_are_refused_and_load_checkpoint_checks_the_parts(processor, tmp_path):
    # A text-arm model with a drivecode processor reads no value at all (every number a token it embeds as a word);
    # before, nothing compared the modes. drivecode and xval processors write numbers alike.
    from drivecode_hf.models.drivecode.pipeline_drivecode import check_drivecode_parts
    from drivecode_hf.pretrained_base import load_checkpoint

    with pytest.raises(ValueError, match="processor.number_mode='drivecode' writes every quantity as <number_token>, "
                                         "but the model is number_mode='text'"):  # fmt: skip
        check_drivecode_parts(make_model(processor, mode="text"), processor)
    check_drivecode_parts(make_model(processor, mode="xval"), processor)
    folder = tmp_path / "saved"
    save_drivecode_folder(make_model(processor), processor, folder)
    load_checkpoint(folder)
    # The folder's processor edited to another mode: `load_checkpoint` (eval, drive) refused it only now.
    config_path = folder / "processor_config.json"
    config = json.loads(config_path.read_text())
    config_path.write_text(json.dumps({**config, "number_mode": "text"}))
    with pytest.raises(ValueError, match=f"{folder}: DriveCode: processor.number_mode='text'"):
        load_checkpoint(folder)


def test_stop_strings_stop_the_number_loop(processor):
    model = make_model(processor)
    inputs = processor(text=PROMPT, return_tensors="pt")
    kwargs = dict(input_ids=inputs["input_ids"], number_values=inputs["number_values"], do_sample=False)
    start = inputs["input_ids"].shape[1]
    full = model.generate(**kwargs, max_new_tokens=12, eos_token_id=None)[0, start:]
    text = processor.tokenizer.decode(full)
    pieces = [processor.tokenizer.decode(full[i : i + 1]) for i in range(len(full))]
    # A plain-text token in the middle (byte-level pieces of a random model may be partial characters).
    stop = next(p for i, p in enumerate(pieces) if 2 <= i < len(full) - 1 and p.strip().isalnum())
    cut = model.generate(
        **kwargs, max_new_tokens=12, eos_token_id=None, stop_strings=[stop], tokenizer=processor.tokenizer
    )[0, start:]
    assert len(cut) < len(full) and torch.equal(cut, full[: len(cut)])
    assert processor.tokenizer.decode(cut).endswith(stop) and text.startswith(processor.tokenizer.decode(cut))
