"""Contract of number-aware generation (`DriveCodeGenerationMixin`): feedback, cache, padding, modes, errors.

A random tiny model rarely emits `<number_token>`, so `ForceTokenAt` forces it at chosen decode steps; the
number head then gives each forced token its value, which the loop must feed back through the projector.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch
from _helpers_model import NUMBER_TOKEN_ID, tiny_model
from transformers import LogitsProcessor, LogitsProcessorList, StoppingCriteria, StoppingCriteriaList
from transformers.generation import GenerateDecoderOnlyOutput

from drivecode_hf.models.drivecode.generation_drivecode import DriveCodeGenerateOutput, step_number_values
from drivecode_hf.models.drivecode.modeling_drivecode import gelu_native

HEAD_MODES = ["drivecode", "xval", "variant"]
NAN = float("nan")


class ForceTokenAt(LogitsProcessor):
    """Forces `token_id` at the given decode steps (0 = first generated token) for the given rows (default all)."""

    def __init__(self, steps, prompt_length: int, token_id: int = NUMBER_TOKEN_ID, rows=None):
        self.steps, self.prompt_length, self.token_id, self.rows = set(steps), prompt_length, token_id, rows

    def __call__(self, input_ids, scores):
        if input_ids.shape[1] - self.prompt_length in self.steps:
            rows = slice(None) if self.rows is None else list(self.rows)
            forced = torch.full_like(scores[rows], -math.inf)
            forced[:, self.token_id] = 0.0
            scores = scores.clone()
            scores[rows] = forced
        return scores


def prompts(lengths=(7, 4, 9), seed: int = 0):
    """Prompts of different lengths, each with one or two numbers, and their values."""
    generator = torch.Generator().manual_seed(seed)
    out = []
    for i, length in enumerate(lengths):
        ids = torch.randint(3, NUMBER_TOKEN_ID, (length,), generator=generator)
        values = torch.full((length,), NAN)
        for pos in {1, length - 2 - (i % 2)}:
            ids[pos] = NUMBER_TOKEN_ID
            values[pos] = float(torch.randn((), generator=generator) * 2)
        out.append((ids, values))
    return out


def left_pad(items, pad_id: int = 0):
    width = max(len(ids) for ids, _ in items)
    input_ids = torch.full((len(items), width), pad_id, dtype=torch.long)
    values = torch.full((len(items), width), NAN)
    mask = torch.zeros((len(items), width), dtype=torch.long)
    for row, (ids, vals) in enumerate(items):
        input_ids[row, width - len(ids) :], values[row, width - len(ids) :] = ids, vals
        mask[row, width - len(ids) :] = 1
    return input_ids, mask, values


def generate(model, input_ids, number_values, steps=(1, 3, 4), new=6, **kwargs):
    processors = LogitsProcessorList([ForceTokenAt(steps, input_ids.shape[1])])
    return model.generate(
        input_ids=input_ids,
        number_values=number_values,
        max_new_tokens=new,
        do_sample=False,
        return_dict_in_generate=True,
        logits_processor=processors,
        **kwargs,
    )


def recompute_loop(model, input_ids, number_values, steps=(1, 3, 4), new=6):
    """Reference: no cache, the whole sequence recomputed every step, feedback written by hand."""
    force = ForceTokenAt(steps, input_ids.shape[1])
    ids, vals = input_ids.clone(), number_values.clone()
    for _ in range(new):
        with torch.no_grad():
            out = model(input_ids=ids, number_values=vals)
        token = force(ids, out.logits[:, -1].float()).argmax(-1)  # (batch,)
        value = torch.full((ids.shape[0],), NAN)
        if out.number_predictions is not None:
            value = torch.where(token == NUMBER_TOKEN_ID, out.number_predictions[:, -1], value)
        ids, vals = torch.cat([ids, token[:, None]], 1), torch.cat([vals, value[:, None]], 1)
    return ids, vals


# --------------------------------------------------------------------------------------------------------------
# (a) cache == no cache == recompute-everything loop
@pytest.mark.parametrize("mode", HEAD_MODES)
def test_cached_generation_equals_recompute_loop(base, mode):
    model = tiny_model(base, mode)
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    ref_ids, ref_vals = recompute_loop(model, ids, vals)
    assert (ref_ids[0, ids.shape[1] :] == NUMBER_TOKEN_ID).sum() >= 3
    for use_cache in (True, False):
        out = generate(model, ids, vals, use_cache=use_cache, eos_token_id=None)
        assert torch.equal(out.sequences, ref_ids), use_cache
        torch.testing.assert_close(out.number_values, ref_vals, atol=1e-5, rtol=0, equal_nan=True)


# (b) left-padded batch == one by one
@pytest.mark.parametrize("mode", ["drivecode", "xval"])
def test_left_padded_batch_equals_one_by_one(base, mode):
    model = tiny_model(base, mode)
    items = prompts()
    input_ids, mask, values = left_pad(items)
    batch = generate(model, input_ids, values, attention_mask=mask, eos_token_id=None)
    assert (batch.sequences[:, input_ids.shape[1] :] == NUMBER_TOKEN_ID).sum() >= 3 * len(items)
    for row, (ids, vals) in enumerate(items):
        alone = generate(model, ids[None], vals[None], eos_token_id=None)
        width = input_ids.shape[1] - len(ids)
        assert torch.equal(batch.sequences[row, width:], alone.sequences[0])
        torch.testing.assert_close(
            batch.number_values[row, width:], alone.number_values[0], atol=1e-5, rtol=0, equal_nan=True
        )


# (b2) a cached decode step runs the wrapped LM, not the wrapper's forward: only the prefill calls it
@pytest.mark.parametrize("mode", ["drivecode", "xval", "variant2"])
def test_cached_decode_steps_skip_the_wrapper_forward(base, mode):
    model = tiny_model(base, mode)
    (ids, vals), *_ = prompts()
    wrapper_calls, lm_calls = [], []
    hooks = [
        model.register_forward_pre_hook(lambda m, args: wrapper_calls.append(1)),
        model.language_model.register_forward_pre_hook(lambda m, args: lm_calls.append(1)),
    ]
    try:
        out = generate(model, ids[None], vals[None], new=6, eos_token_id=None)
        uncached = generate(model, ids[None], vals[None], new=6, eos_token_id=None, use_cache=False)
    finally:
        for hook in hooks:
            hook.remove()
    assert out.sequences.shape[1] == ids.shape[0] + 6
    # Cached: the wrapper's forward at the prefill only, the LM at every step; uncached: the forward at every step.
    # (The one-token call of the LM that checks the hook on its decoder ran once, when the model was built.)
    assert len(wrapper_calls) == 1 + 6 and len(lm_calls) == 6 + 6
    assert torch.equal(out.sequences, uncached.sequences)


def test_the_wrapped_lm_keeps_only_the_hidden_states_asked_for(base):
    # The head reads the LM's last hidden state; no other layer's is kept unless the caller asks for it (at a long
    # prefill, each kept layer is a (batch, seq, d) tensor held until the forward returns).
    model = tiny_model(base)
    (ids, vals), *_ = prompts()
    kept = []

    def record(module, args, kwargs, output):
        states = output.hidden_states
        kept.append(
            (kwargs.get("output_hidden_states"), None if states is None else [h is not None for h in states])
        )

    hook = model.language_model.register_forward_hook(record, with_kwargs=True)
    try:
        with torch.no_grad():
            plain = model(input_ids=ids[None], number_values=vals[None])
            first = model(input_ids=ids[None], number_values=vals[None], output_hidden_states=[0])
            every = model(input_ids=ids[None], number_values=vals[None], output_hidden_states=True)
        out = generate(model, ids[None], vals[None], steps=(3,), new=5, eos_token_id=None)
    finally:
        hook.remove()
    layers = model.config.text_config.num_hidden_layers
    # When the model was built, a one-token call of the LM checked that a forward hook on the LM's decoder catches
    # the tensor its output head reads; so a forward that returns no hidden states asks the LM for none (the head's
    # input comes from that hook), and transformers installs no capture hook on its layers.
    assert kept[0] == (False, None) and plain.hidden_states is None
    assert kept[1] == ([-1, 0], [True] + [False] * (layers - 1) + [True])
    assert [h is not None for h in first.hidden_states] == [True] + [False] * layers  # as asked: layer 0 only
    assert kept[2] == (True, [True] * (layers + 1)) and len(every.hidden_states) == layers + 1
    torch.testing.assert_close(first.logits, plain.logits)
    torch.testing.assert_close(every.logits, plain.logits)
    # generate: neither the prefill (the forward) nor the cached decode steps (the LM itself) ask for hidden states.
    assert kept[3:] == [(False, None)] + [(None, None)] * 4
    decoder = model.language_model.get_decoder()
    assert decoder is not model.language_model and len(decoder._forward_hooks) == 1
    # ... and the head's values come out as with the hidden states asked for at every step (the forced number at
    # step 3, produced from the hook's tensor).
    asked = generate(
        model, ids[None], vals[None], steps=(3,), new=5, eos_token_id=None, output_hidden_states=True
    )
    assert torch.equal(out.sequences, asked.sequences)
    assert not out.number_values[0, -2].isnan()
    torch.testing.assert_close(out.number_values, asked.number_values, equal_nan=True)


def test_decode_steps_ask_for_the_last_hidden_state_when_the_decoder_hook_cannot_give_it(monkeypatch):
    # An LM whose `get_decoder()` is not the module that produces its last hidden state (here: a module it never
    # calls): the check when the model is built (a one-token call of the LM) sees that the hook caught nothing and
    # drops it, and every step asks the LM for `hidden_states[-1]` as before. Same values either way.
    from transformers import LlamaForCausalLM

    items = prompts()
    input_ids, number_values, attention_mask = left_pad(items)
    reference = generate(
        tiny_model("llama"), input_ids, number_values, attention_mask=attention_mask, eos_token_id=None
    )
    stray = torch.nn.Identity()
    monkeypatch.setattr(LlamaForCausalLM, "get_decoder", lambda self: stray)
    model = tiny_model("llama")
    asked = []
    hook = model.language_model.register_forward_hook(
        lambda module, args, kwargs, output: asked.append(kwargs.get("output_hidden_states")),
        with_kwargs=True,
    )
    try:
        out = generate(model, input_ids, number_values, attention_mask=attention_mask, eos_token_id=None)
    finally:
        hook.remove()
    assert asked == [[-1]] * 6 and not stray._forward_hooks
    assert torch.equal(out.sequences, reference.sequences)
    torch.testing.assert_close(out.number_values, reference.number_values, equal_nan=True)


# Not gpt2: its stock `generate` fails on a left-padded batch without a cache in transformers 5.27.1 (position -1).
@pytest.mark.parametrize("base", ["llama", "qwen2"])
def test_cached_decode_steps_are_prepared_by_the_wrapped_lms_own_preparation(base):
    # The prefill is DriveCode's (its values sliced to the prompt); every cached decode step after it is prepared
    # as the wrapped LM's own `generate` prepares it, so that transformers' remote-code `cache_position` shim (an
    # `inspect.signature(self.forward)` at every call on a class registered for the Auto classes) runs once, not
    # per step. The values fed are the loop's own (a number at steps 1, 3, 4), as with the forward at every step.
    model = tiny_model(base)
    items = prompts()
    input_ids, number_values, attention_mask = left_pad(items)
    forward_every_step = generate(
        model, input_ids, number_values, attention_mask=attention_mask, eos_token_id=None, use_cache=False
    )
    calls = {"drivecode": 0, "lm": 0, "is_remote_code": 0}

    def counted(name, function):
        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return function(*args, **kwargs)

        return wrapper

    model.prepare_inputs_for_generation = counted("drivecode", model.prepare_inputs_for_generation)
    lm = model.language_model
    lm.prepare_inputs_for_generation = counted("lm", lm.prepare_inputs_for_generation)
    model.is_remote_code = counted("is_remote_code", model.is_remote_code)
    assert type(model).is_remote_code()  # registered for the Auto classes: the shim's condition holds
    out = generate(model, input_ids, number_values, attention_mask=attention_mask, eos_token_id=None)
    new = out.sequences.shape[1] - input_ids.shape[1]
    assert calls["drivecode"] == 1 and calls["lm"] == new - 1, calls
    assert calls["is_remote_code"] <= 2, calls  # `generate`'s own checks and the prefill, not every step
    assert torch.equal(out.sequences, forward_every_step.sequences)
    torch.testing.assert_close(out.number_values, forward_every_step.number_values, equal_nan=True)


def test_decode_steps_run_the_forward_when_the_lms_preparation_forwards_a_wrapper_input():
    # `output_number_predictions` is read by DriveCode's forward only: the LM's own preparation forwards it, so the
    # loop sees it at the first decode step and runs every step through the forward. Same tokens and values.
    model = tiny_model("llama")
    input_ids, number_values, attention_mask = left_pad(prompts())
    reference = generate(model, input_ids, number_values, attention_mask=attention_mask, eos_token_id=None)
    forward_calls = []
    hook = model.register_forward_pre_hook(lambda module, args: forward_calls.append(1))
    try:
        out = generate(
            model,
            input_ids,
            number_values,
            attention_mask=attention_mask,
            eos_token_id=None,
            output_number_predictions=True,
        )
    finally:
        hook.remove()
    assert len(forward_calls) == out.sequences.shape[1] - input_ids.shape[1]  # the prefill and every step
    assert torch.equal(out.sequences, reference.sequences)
    torch.testing.assert_close(out.number_values, reference.number_values, equal_nan=True)


def _aten_ops_per_decode_step(generate_fn, new: int) -> float:
    """Aten ops a `generate_fn(n)` call issues per decode step (the prefill's ops cancel out)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        ops = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Count.ops += 1
            return func(*args, **(kwargs or {}))

    totals = []
    for n in (1, new):
        Count.ops = 0
        with Count():
            generate_fn(n)
        totals.append(Count.ops)
    return (totals[1] - totals[0]) / (new - 1)


@pytest.mark.parametrize("every", [None, 4])
def test_a_decode_step_issues_only_the_number_paths_ops_beyond_stock(every):
    # What a cached decode step costs beyond the base LM's stock step, in aten ops (deterministic, unlike time):
    # a word step reads its tokens and the stop flags in one copy (cat; `.tolist()` is not an op), where the stock
    # loop's stop check is max, eq and `.item()`, and keeps its values column for the end (no op); a number forced
    # every 4th step adds the projector at the step that feeds it and the head at the step that chose it.
    model = tiny_model("llama")
    lm = model.language_model
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    new = 17
    numbers = set(range(every - 1, new, every)) if every else set()
    words = set(range(new)) - numbers  # forced too: a random model emits `<number_token>` on its own

    def processors():
        return LogitsProcessorList(
            [ForceTokenAt(numbers, ids.shape[1]), ForceTokenAt(words, ids.shape[1], token_id=5)]
        )

    def ours(n):
        model.generate(input_ids=ids, number_values=vals, max_new_tokens=n, min_new_tokens=n,
                       do_sample=False, logits_processor=processors(), eos_token_id=None)  # fmt: skip

    def stock(n):
        lm.generate(input_ids=ids, max_new_tokens=n, min_new_tokens=n, do_sample=False,
                    logits_processor=processors(), eos_token_id=None)  # fmt: skip

    with torch.no_grad():
        extra = _aten_ops_per_decode_step(ours, new) - _aten_ops_per_decode_step(stock, new)
    # Measured -2 (word steps: fewer than stock) and 3.5 (a number every 4th step) on transformers 5.27.1 / torch
    # 2.13, of which 2 are the views that put each of a number's two GELUs on ATen's kernel (`gelu_native`: 4 views
    # a GELU, ~0.5 us each against ~8 us that oneDNN's call costs more); 6.5 when a step whose rows all feed a number
    # still embedded the word and picked with `where`, 6 and 12.5 when the flags took eq, any and stack and every
    # step extended the values (unsqueeze + cat). The projector or the head at every step would add ~10 more.
    assert extra <= (-1 if every is None else 4), extra


def _recorded_aten_ops_per_decode_step(generate_fn, new: int) -> float:
    """Aten ops the profiler records per decode step of `generate_fn(n)`: every call into the dispatcher, nested
    ones and those a dispatch mode does not see (a `to` that returns its input, a composite op's own entry)."""
    from torch.profiler import ProfilerActivity, profile

    totals = []
    for n in (1, new):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            generate_fn(n)
        totals.append(sum(event.name.startswith("aten::") for event in prof.events()))
    return (totals[1] - totals[0]) / (new - 1)


def test_a_number_issues_no_cast_that_returns_its_input():
    # The profiler's count (every dispatcher entry) of a number forced every 4th step, beyond the same steps with
    # words only: the head on the step that chose it and the projector on the next. Measured 65 a number on
    # transformers 5.27.1 / torch 2.13, 69 when the functional number path and the loop cast the head's input,
    # its value, the projector's input and its output to the dtype each already had (4 `to`s a number, ~1.4 us
    # each on this CPU, which `_aten_ops_per_decode_step`'s dispatch mode does not see).
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    new = 17

    def ours(every):
        numbers = set(range(every - 1, new, every)) if every else set()
        words = set(range(new)) - numbers

        def run(n):
            processors = LogitsProcessorList(
                [ForceTokenAt(numbers, ids.shape[1]), ForceTokenAt(words, ids.shape[1], token_id=5)]
            )
            model.generate(input_ids=ids, number_values=vals, max_new_tokens=n, min_new_tokens=n,
                           do_sample=False, logits_processor=processors, eos_token_id=None)  # fmt: skip

        return run

    with torch.no_grad():
        per_number = 4 * (
            _recorded_aten_ops_per_decode_step(ours(4), new)
            - _recorded_aten_ops_per_decode_step(ours(None), new)
        )
    assert per_number <= 65, per_number


def test_a_decode_step_embeds_its_word_without_the_module_call_unless_hooked():
    # A plain `nn.Embedding` (no hook, replaced `forward` or `max_norm`) embeds a decode step's word by
    # `torch.embedding` on its weight (`_word_embedding_function`): the prefill alone calls the module (in
    # `embed_inputs`). With a hook on it, every step calls the module, and the hook runs; the same tokens and values.
    import sys

    model = tiny_model("llama")
    embeddings = model.get_input_embeddings()
    input_ids, number_values, attention_mask = left_pad(prompts())
    module_forward = torch.nn.Embedding.forward.__code__

    def embedding_forwards(**kwargs):
        calls = []

        def profiler(frame, event, arg):
            if event == "call" and frame.f_code is module_forward:
                calls.append(1)

        sys.setprofile(profiler)
        try:
            out = generate(model, input_ids, number_values, attention_mask=attention_mask, eos_token_id=None)
        finally:
            sys.setprofile(None)
        return out, len(calls)

    fast, calls = embedding_forwards()
    assert calls == 1, calls  # the prefill's
    hooked = []
    hook = embeddings.register_forward_hook(lambda *args: hooked.append(1))
    try:
        slow, calls = embedding_forwards()
    finally:
        hook.remove()
    # The prefill and the two decode steps that feed a word (`generate` forces numbers at steps 1, 3 and 4 in every
    # row; a step that feeds them takes the projector's embedding alone).
    assert calls == len(hooked) == 3, (calls, hooked)
    assert torch.equal(fast.sequences, slow.sequences)
    assert torch.equal(fast.number_values.isnan(), slow.number_values.isnan())
    torch.testing.assert_close(fast.number_values, slow.number_values, equal_nan=True, rtol=0, atol=0)


def test_word_embedding_function_keeps_the_module_unless_it_runs_as_built():
    from torch.nn.modules.module import register_module_forward_hook

    from drivecode_hf.models.drivecode.generation_drivecode import _word_embedding_function

    class Scaled(torch.nn.Embedding):  # as Gemma's scaled word embeddings
        def forward(self, input_ids):
            return super().forward(input_ids) * 2.0

    ids = torch.tensor([[0, 3, 5]])
    plain = torch.nn.Embedding(8, 4, padding_idx=0)
    embed = _word_embedding_function(plain)
    assert embed is not plain and torch.equal(embed(ids), plain(ids))
    assert _word_embedding_function(Scaled(8, 4)).__class__ is Scaled
    assert isinstance(_word_embedding_function(torch.nn.Embedding(8, 4, max_norm=1.0)), torch.nn.Embedding)
    edits = {
        "a forward hook": lambda: plain.register_forward_hook(lambda *args: None).remove,
        "a pre-hook": lambda: plain.register_forward_pre_hook(lambda *args: None).remove,
        "a global hook": lambda: register_module_forward_hook(lambda *args: None).remove,
    }
    for what, edit in edits.items():
        undo = edit()
        assert _word_embedding_function(plain) is plain, what
        undo()
    plain.forward = lambda input_ids: input_ids  # as accelerate's device hooks replace `forward`
    assert _word_embedding_function(plain) is plain


def test_every_forward_carries_its_precomputed_signature():
    # `prepare_inputs_for_generation` reads `inspect.signature(self.forward)` at every decode step; the
    # precomputed one must be there on each class with its own forward, and equal the parsed one.
    import inspect

    from drivecode_hf import DriveCodeForCausalLM, DriveCodeVLMForConditionalGeneration

    for cls in (DriveCodeForCausalLM, DriveCodeVLMForConditionalGeneration):
        precomputed = vars(cls.forward).get("__signature__")
        assert precomputed is not None, cls.__name__
        assert precomputed == inspect.signature(inspect.unwrap(cls.forward)), cls.__name__
        assert "pixel_values" in precomputed.parameters


# (c) the value fed back is exactly the value the head predicted
def test_fed_back_value_is_the_head_prediction(base):
    model = tiny_model(base)
    (ids, vals), *_ = prompts()
    model(
        input_ids=ids[None], number_values=vals[None]
    )  # (the first forward's check of the decoder hook, done)
    head_out, projector_in, lm_embeds = [], [], []
    hooks = [
        # The prefill's head output is (batch, seq); a deferred decode step's is (batch,): keep the last position.
        model.number_head.register_forward_hook(
            lambda m, args, out: head_out.append(out.reshape(out.shape[0], -1)[:, -1].clone())
        ),
        model.number_projector.register_forward_hook(
            lambda m, args, out: projector_in.append(args[0].clone())
        ),
        # The LM always gets an embedding: a word step's is the word embedding, a number step's the projector's.
        model.language_model.register_forward_pre_hook(
            lambda m, args, kwargs: lm_embeds.append(kwargs["inputs_embeds"][:, -1].clone()), with_kwargs=True
        ),
    ]
    try:
        out = generate(model, ids[None], vals[None], steps=(0, 2, 3), new=5, eos_token_id=None)
    finally:
        for hook in hooks:
            hook.remove()
    # Call 0 is the prefill (the prompt's two numbers, 0 at the other positions, never NaN); decode call i feeds
    # the token generated at step i-1.
    assert torch.equal(projector_in[0][0], torch.where(vals.isnan(), 0.0, vals))
    generated = out.sequences[0, ids.shape[0] :]
    word = model.get_input_embeddings().weight
    number_calls = [call for call in range(1, 5) if generated[call - 1] == NUMBER_TOKEN_ID]
    assert number_calls == [1, 3, 4]
    # The projector runs at the prefill and at the decode steps that feed a number, not at the word steps (their
    # projector output would be thrown away); the word steps still get their own embedding, checked below.
    assert len(projector_in) == 1 + len(number_calls)
    # The head runs at the prefill (whose token 0 is a number) and after the decode steps that chose a number
    # (calls 2 and 3), not after the word steps: one value per generated number.
    assert len(head_out) == len(number_calls)
    for call in range(1, 5):
        if call in number_calls:
            fed_value = projector_in[1 + number_calls.index(call)].reshape(-1)
            head_value = head_out[number_calls.index(call)].float().reshape(-1)
            assert torch.equal(fed_value, head_value), call  # bit-identical
            with torch.no_grad():
                expected = model.number_projector(head_value)[0]
            assert torch.equal(lm_embeds[call][0], expected), call  # and it is what the LM received
        else:
            assert torch.equal(lm_embeds[call][0], word[generated[call - 1]]), call  # a word: its embedding
    values = out.number_values[0, ids.shape[0] :]
    assert torch.equal(values[[0, 2, 3]], torch.cat(head_out).float())
    assert values[[1, 4]].isnan().all()


# (d) teacher forcing over the generated sequence reproduces the generated numbers
@pytest.mark.parametrize("mode", HEAD_MODES)
def test_teacher_forced_forward_reproduces_generated_numbers(base, mode):
    model = tiny_model(base, mode)
    input_ids, mask, values = left_pad(prompts())
    out = generate(model, input_ids, values, attention_mask=mask, eos_token_id=None)
    full_mask = torch.cat([mask, torch.ones_like(out.sequences[:, input_ids.shape[1] :])], 1)
    position_ids = (full_mask.cumsum(-1) - 1).clamp(min=0)  # as generate builds them (GPT-2 is absolute)
    with torch.no_grad():
        forced = model(
            input_ids=out.sequences,
            attention_mask=full_mask,
            position_ids=position_ids,
            number_values=out.number_values,
        )
    start = input_ids.shape[1]
    is_number = out.sequences[:, start:] == NUMBER_TOKEN_ID  # (batch, new)
    assert is_number.sum() >= 9
    predicted = forced.number_predictions[:, start - 1 : -1][is_number]
    torch.testing.assert_close(predicted, out.number_values[:, start:][is_number], atol=1e-5, rtol=0)
    assert out.number_values[:, start:][~is_number].isnan().all()


# (e) text mode is the base LM's stock generate, token for token
@pytest.mark.parametrize(
    "kwargs",
    [
        dict(do_sample=False),
        dict(do_sample=False, repetition_penalty=1.3, no_repeat_ngram_size=2),
        dict(do_sample=True, top_k=20, top_p=0.9, temperature=0.8),
        dict(do_sample=False, num_beams=2),
    ],
)
def test_text_mode_is_stock_generate(base, kwargs):
    model = tiny_model(base, "text")
    input_ids, mask, _ = left_pad(prompts())
    outs = []
    for generator in (model, model.language_model):
        torch.manual_seed(0)
        outs.append(
            generator.generate(
                input_ids=input_ids, attention_mask=mask, max_new_tokens=8, **kwargs, pad_token_id=0
            )
        )
    assert torch.equal(outs[0], outs[1])
    out = model.generate(
        input_ids=input_ids, attention_mask=mask, max_new_tokens=3, return_dict_in_generate=True
    )
    assert type(out) is GenerateDecoderOnlyOutput  # the stock loop, not ours


# --------------------------------------------------------------------------------------------------------------
def test_restart_from_returned_cache(base):
    model = tiny_model(base)
    input_ids, mask, values = left_pad(prompts())
    force = (1, 3, 5, 6)
    whole = generate(model, input_ids, values, steps=force, new=8, attention_mask=mask, eos_token_id=None)
    first = generate(model, input_ids, values, steps=force, new=4, attention_mask=mask, eos_token_id=None)
    processors = LogitsProcessorList([ForceTokenAt(force, input_ids.shape[1])])
    second = model.generate(
        input_ids=first.sequences,
        attention_mask=torch.cat([mask, torch.ones_like(first.sequences[:, input_ids.shape[1] :])], 1),
        number_values=first.number_values,
        cache=first.cache,
        max_new_tokens=4,
        do_sample=False,
        return_dict_in_generate=True,
        logits_processor=processors,
        eos_token_id=None,
    )
    assert torch.equal(second.sequences, whole.sequences)
    torch.testing.assert_close(second.number_values, whole.number_values, atol=1e-5, rtol=0, equal_nan=True)


@pytest.mark.parametrize("base", ["gpt2", "llama"])
def test_the_default_length_stops_at_the_wrapped_lms_position_limit_as_its_stock_generate_does(base):
    # With neither max_new_tokens nor max_length set, stock `generate` adds 20 new tokens and caps the length at
    # `model.config.max_position_embeddings`, which DriveCode's composite config does not hold: a GPT-2 base refused
    # a prompt near its position table that its stock generate continues to the table's end ("lower max_new_tokens",
    # never given), and a rotary base ran 20 tokens past max_position_embeddings, where its stock generate stops.
    model = tiny_model(base)
    limit = model.language_model.config.max_position_embeddings
    input_ids = torch.randint(3, NUMBER_TOKEN_ID, (1, limit - 6), generator=torch.Generator().manual_seed(0))
    kwargs = dict(input_ids=input_ids, eos_token_id=None, suppress_tokens=[NUMBER_TOKEN_ID])
    stock = model.language_model.generate(**kwargs)
    out = model.generate(**kwargs)
    assert stock.shape == (1, limit) and torch.equal(out, stock)
    # Set lengths are the caller's, as in stock (the GPT-2 table is then checked against them).
    if base == "llama":
        assert model.generate(**kwargs, max_new_tokens=10).shape == (1, limit + 4)


@pytest.mark.parametrize("mode", ["drivecode", "text"])
def test_running_past_the_position_limit_warns_as_stock_generate_does(mode, caplog):
    # Stock MaxLengthCriteria warns once ("friendly reminder") past `model.config.max_position_embeddings`, which
    # DriveCode's composite config does not hold: a rotary base ran past its table without a word.
    from transformers.generation import stopping_criteria

    model = tiny_model("llama", number_mode=mode)
    limit = model.language_model.config.max_position_embeddings
    input_ids = torch.randint(3, NUMBER_TOKEN_ID, (1, limit - 6), generator=torch.Generator().manual_seed(0))
    kwargs = dict(input_ids=input_ids, eos_token_id=None, suppress_tokens=[NUMBER_TOKEN_ID])
    for generate, new, warns in ((model.generate, 6, False), (model.generate, 10, True),
                                 (model.language_model.generate, 10, True)):  # fmt: skip
        stopping_criteria.logger.warning_once.cache_clear()
        caplog.clear()
        generate(**kwargs, max_new_tokens=new)
        assert ("exceeded the model's predefined maximum length (256)" in caplog.text) is warns, (
            generate,
            new,
        )


def test_outputs_plain_tensor_and_dict_fields():
    model = tiny_model("llama")
    model.set_attn_implementation("eager")  # sdpa returns no attention weights
    (ids, vals), *_ = prompts()
    plain = model.generate(input_ids=ids[None], number_values=vals[None], max_new_tokens=3, eos_token_id=None)
    assert isinstance(plain, torch.Tensor) and plain.shape == (1, ids.shape[0] + 3)
    out = generate(
        model,
        ids[None],
        vals[None],
        new=3,
        eos_token_id=None,
        output_scores=True,
        output_logits=True,
        output_hidden_states=True,
        output_attentions=True,
    )
    assert isinstance(out, DriveCodeGenerateOutput) and isinstance(out, GenerateDecoderOnlyOutput)
    assert out.number_values.shape == out.sequences.shape and out.number_values.dtype == torch.float32
    assert len(out.scores) == len(out.logits) == len(out.hidden_states) == len(out.attentions) == 3
    assert out.scores[1].shape == (1, 100) and torch.isneginf(out.scores[1][0, :NUMBER_TOKEN_ID]).all()
    assert out.cache is not None
    torch.testing.assert_close(out.number_values[0, : ids.shape[0]], vals, equal_nan=True)
    # Asking for hidden states keeps the number head in the forward (no deferral): the same numbers either way, up
    # to the last bit (a deferred head's GELU runs on ATen's kernel, the forward's on oneDNN's: `gelu_native`).
    lean = generate(model, ids[None], vals[None], new=3, eos_token_id=None)
    assert torch.equal(lean.sequences, out.sequences)
    assert torch.equal(lean.number_values.isnan(), out.number_values.isnan())
    torch.testing.assert_close(lean.number_values, out.number_values, rtol=1e-6, atol=1e-6, equal_nan=True)


def test_eos_and_stopping_criteria_pad_finished_rows():
    model = tiny_model("qwen2")
    input_ids, mask, values = left_pad(prompts())

    class StopAfter(StoppingCriteria):
        def __call__(self, input_ids, scores, **kwargs):
            return torch.full(
                (input_ids.shape[0],), input_ids.shape[1] >= input_ids_len + 5, dtype=torch.bool
            )

    input_ids_len = input_ids.shape[1]
    # Rows 1 and 2 get a word at the other steps, so that no random weights make them end early with EOS.
    processors = LogitsProcessorList(
        [
            ForceTokenAt((0, 2), input_ids_len),
            ForceTokenAt((1,), input_ids_len, token_id=2, rows=[0]),
            ForceTokenAt((1, 3, 4), input_ids_len, token_id=7, rows=[1, 2]),
        ]
    )
    out = model.generate(
        input_ids=input_ids,
        attention_mask=mask,
        number_values=values,
        max_new_tokens=20,
        logits_processor=processors,
        stopping_criteria=StoppingCriteriaList([StopAfter()]),
        return_dict_in_generate=True,
        eos_token_id=2,
        pad_token_id=0,
    )
    new = out.sequences[:, input_ids_len:]
    assert new.shape[1] == 5  # the custom criterion stopped everyone
    assert new[0, 1] == 2 and (new[0, 2:] == 0).all()  # row 0 hit EOS: pad afterwards, even when forced
    assert out.number_values[0, input_ids_len + 2 :].isnan().all()
    assert (new[1:, [0, 2]] == NUMBER_TOKEN_ID).all() and out.number_values[
        1:, input_ids_len + 2
    ].isfinite().all()


def test_sampling_cache_equals_no_cache_and_return_sequences():
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    outs = []
    for use_cache in (True, False):
        torch.manual_seed(3)
        outs.append(
            model.generate(
                input_ids=ids[None],
                number_values=vals[None],
                do_sample=True,
                top_k=10,
                max_new_tokens=6,
                num_return_sequences=3,
                return_dict_in_generate=True,
                logits_processor=LogitsProcessorList([ForceTokenAt((2,), ids.shape[0])]),
                eos_token_id=None,
                use_cache=use_cache,
            )
        )
    assert outs[0].sequences.shape == (3, ids.shape[0] + 6)
    assert torch.equal(outs[0].sequences, outs[1].sequences)
    torch.testing.assert_close(
        outs[0].number_values, outs[1].number_values, atol=1e-5, rtol=0, equal_nan=True
    )
    assert outs[0].number_values[:, ids.shape[0] + 2].isfinite().all()


@pytest.mark.parametrize("warper", [dict(top_k=1), dict(top_p=0.9), dict(min_p=0.1)])
def test_variant2_samples_a_word_where_the_model_prefers_number_token(warper):
    # The warpers kept `<number_token>` alone, the ban after them left no token: NaN probabilities.
    model = tiny_model("llama", "variant2")
    (ids, vals), *_ = prompts()
    number = torch.tensor([NUMBER_TOKEN_ID])
    model.get_output_embeddings().register_forward_hook(
        lambda m, a, logits: logits.index_fill(-1, number, 100.0)
    )
    torch.manual_seed(0)
    out = model.generate(
        input_ids=ids[None],
        number_values=vals[None],
        max_new_tokens=3,
        do_sample=True,
        eos_token_id=None,
        **warper,
    )
    assert out.shape[1] == ids.shape[0] + 3 and not (out[0, ids.shape[0] :] == NUMBER_TOKEN_ID).any()


def test_variant2_never_emits_number_token():
    """variant2 has no number head: `<number_token>` is input-only, so the loop never picks it."""
    model = tiny_model("llama", "variant2")
    (ids, vals), *_ = prompts()

    class Boost(LogitsProcessor):
        def __call__(self, input_ids, scores):
            return scores + 100.0 * (torch.arange(scores.shape[-1]) == NUMBER_TOKEN_ID)

    out = model.generate(
        input_ids=ids[None],
        number_values=vals[None],
        max_new_tokens=5,
        logits_processor=LogitsProcessorList([Boost(), ForceTokenAt((1,), ids.shape[0])]),
        return_dict_in_generate=True,
        eos_token_id=None,
    )
    assert not (out.sequences[0, ids.shape[0] :] == NUMBER_TOKEN_ID).any()
    assert out.number_values[0, ids.shape[0] :].isnan().all()


def test_streamer_receives_tokens_and_values():
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()

    class Collect:
        accepts_number_values = True

        def __init__(self):
            self.puts, self.ended, self.prompt = [], False, None

        def set_prompt_number_values(self, values):
            self.prompt = values

        def put(self, value, number_values=None):
            self.puts.append((value.clone(), None if number_values is None else number_values.clone()))

        def end(self):
            self.ended = True

    streamer = Collect()
    out = generate(model, ids[None], vals[None], new=5, streamer=streamer, eos_token_id=None)
    assert streamer.ended and streamer.prompt is not None
    prompt_ids, prompt_values = streamer.puts[0]
    assert torch.equal(prompt_ids.reshape(-1), ids) and prompt_values is None
    tokens = torch.cat([p[0] for p in streamer.puts[1:]])
    values = torch.cat([p[1] for p in streamer.puts[1:]])
    assert torch.equal(tokens, out.sequences[0, ids.shape[0] :])
    torch.testing.assert_close(values, out.number_values[0, ids.shape[0] :], equal_nan=True)


# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_beams=2), "beam search"),
        (dict(num_beams=2, do_sample=True), "beam search"),
        (dict(prompt_lookup_num_tokens=2), "assisted decoding"),
        # Refused by DriveCode before transformers asks for trust_remote_code (which only led to this refusal).
        (dict(penalty_alpha=0.6, top_k=4), "contrastive search .* cannot feed the number head's values back"),
        (dict(dola_layers="high"), "dola generation .* cannot feed the number head's values back"),
        (dict(prefill_chunk_size=2), "prefill_chunk_size"),
    ],
)
def test_unsupported_decoding_raises_clearly(kwargs, match):
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    with pytest.raises(ValueError, match=match):
        model.generate(input_ids=ids[None], number_values=vals[None], max_new_tokens=3, **kwargs)


def test_classifier_free_guidance_is_refused_in_number_modes_only():
    # Its processor runs the model again on ids only: the unconditional branch's numbers would have no values.
    (ids, vals), *_ = prompts()
    with pytest.raises(ValueError, match=r"classifier-free guidance \(guidance_scale=1.5\) cannot feed"):
        tiny_model("llama").generate(
            input_ids=ids[None], number_values=vals[None], max_new_tokens=3, guidance_scale=1.5
        )
    tiny_model("llama", number_mode="text").generate(
        input_ids=ids[None], max_new_tokens=3, guidance_scale=1.5
    )


@pytest.mark.parametrize("mode", ["drivecode", "variant", "variant2"])
@pytest.mark.parametrize("entry", ["generate", "generate_batch", "init_continuous_batching"])
def test_continuous_batching_is_refused_in_number_modes_only(mode, entry, monkeypatch):
    # Continuous batching runs its own loop on token ids alone: a prompt's numbers failed the request in the manager's
    # thread (logged) and `generate(cache_implementation="paged")` returned the prompt with no new token; a generated
    # number had no value to feed back.
    from transformers.generation.continuous_batching.continuous_api import ContinuousMixin

    (ids, vals), *_ = prompts()
    calls = {
        "generate": lambda model: model.generate(
            input_ids=ids[None], number_values=vals[None], max_new_tokens=3, cache_implementation="paged"
        ),
        "generate_batch": lambda model: model.generate_batch(inputs=[ids.tolist()], max_new_tokens=3),
        "init_continuous_batching": lambda model: model.init_continuous_batching(),
    }
    with pytest.raises(ValueError, match=r"continuous batching .*cannot feed the number head's values back"):
        calls[entry](tiny_model("llama", mode))
    # In `text` mode it is stock (not run here: its manager takes about a minute to start on a CPU).
    started = []
    monkeypatch.setattr(
        ContinuousMixin, "init_continuous_batching", lambda self, *a, **k: started.append(1) or 1 / 0
    )
    with pytest.raises(ZeroDivisionError):
        tiny_model("llama", "text").init_continuous_batching()
    assert started == [1]


def test_token_healing_is_refused_in_number_modes_only():
    # Healing decodes the prompt without its special tokens and tokenizes that text again: every <number_token>
    # was dropped, so the prompt's numbers were lost (a shape error that did not name healing where number_values
    # was passed, silently where it was not, or where a batch's padded width came out the same).
    from _helpers_model import TINY_TEXT_CONFIGS
    from _helpers_processor import driving_tokenizer

    from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM, DriveCodeProcessor

    processor = DriveCodeProcessor(tokenizer=driving_tokenizer())
    tok = processor.tokenizer
    text_config = dict(
        TINY_TEXT_CONFIGS["llama"],
        vocab_size=len(tok),
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    prompt = "The ego vehicle drives at 12.5 m/s with an acc"
    models = {
        mode: DriveCodeForCausalLM(
            DriveCodeConfig(
                text_config=text_config, number_token_id=processor.number_token_id, number_mode=mode
            )
        ).eval()
        for mode in ("drivecode", "text")
    }
    inputs = processor(text=[prompt], return_tensors="pt")
    with pytest.raises(ValueError, match=r"token_healing=True .*drops every <number_token>"):
        models["drivecode"].generate(
            input_ids=inputs["input_ids"],
            number_values=inputs["number_values"],
            max_new_tokens=2,
            token_healing=True,
            tokenizer=tok,
        )
    ids = tok([prompt], return_tensors="pt").input_ids  # text mode: the numbers are digits, healing is stock
    assert (
        models["text"].generate(input_ids=ids, max_new_tokens=2, token_healing=True, tokenizer=tok).shape[0]
        == 1
    )


def test_a_logits_processor_that_calls_the_model_changes_neither_the_numbers_nor_its_own_checks():
    # The eager cached step takes the head's input from a hook on the decoder, and skips the forward's value checks:
    # a processor's own model call ran that hook again (the head read the processor's state) and went unchecked.
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    word = int(ids[ids != NUMBER_TOKEN_ID][0])

    class CallsTheModel(LogitsProcessor):
        def __init__(self, ids_to_run, values=None):
            self.ids_to_run, self.values = ids_to_run, values

        def __call__(self, input_ids, scores):
            model(input_ids=self.ids_to_run, number_values=self.values)
            return scores

    def run(*processors):
        return model.generate(
            input_ids=ids[None],
            number_values=vals[None],
            max_new_tokens=6,
            return_dict_in_generate=True,
            logits_processor=LogitsProcessorList([ForceTokenAt((1, 3, 4), ids.shape[0]), *processors]),
        )

    want = run()
    got = run(CallsTheModel(torch.tensor([[word, word]])))
    assert torch.equal(got.sequences, want.sequences)
    torch.testing.assert_close(got.number_values, want.number_values, equal_nan=True, rtol=0, atol=0)
    with pytest.raises(ValueError, match="but number_values is None"):
        run(CallsTheModel(torch.tensor([[word, NUMBER_TOKEN_ID]])))


def test_a_custom_generate_folder_is_refused_before_its_code_runs_and_a_folder_without_one_is_an_oserror(
    tmp_path,
):
    # `from_pretrained(..., trust_remote_code=True)` probes every checkpoint (a folder or a Hub repo id) for a
    # `custom_generate/` and goes on only on OSError: a Hub id without one was refused with ValueError before.
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    marker = tmp_path / "ran"
    (tmp_path / "custom_generate").mkdir()
    (tmp_path / "custom_generate" / "generate.py").write_text(
        f"open({str(marker)!r}, 'w').close()\n\ndef generate(model, **kwargs):\n    return None\n"
    )
    with pytest.raises(ValueError, match="custom_generate.* cannot feed the number head's values back"):
        model.generate(
            input_ids=ids[None],
            number_values=vals[None],
            max_new_tokens=2,
            custom_generate=str(tmp_path),
            trust_remote_code=True,
        )
    assert not marker.exists()
    empty = tmp_path / "no_custom_generate"
    empty.mkdir()
    with pytest.raises(OSError, match="does not contain a `custom_generate`"):
        model.load_custom_generate(str(empty), trust_remote_code=True)


def test_token_identity_penalties_warn_in_number_modes_only(caplog):
    # Every number is the one <number_token> id: n-gram blocking and repetition penalties see them all as one.
    from drivecode_hf.models.drivecode import generation_drivecode

    generation_drivecode.logger.warning_once.cache_clear()
    (ids, vals), *_ = prompts()
    for mode, warns in (("text", False), ("drivecode", True)):
        caplog.clear()
        tiny_model("llama", number_mode=mode).generate(
            input_ids=ids[None], number_values=vals[None], max_new_tokens=2, no_repeat_ngram_size=2
        )
        assert ("treats every number as the same token" in caplog.text) is warns, mode
    assert "no_repeat_ngram_size=2" in caplog.text


def test_ids_only_output_that_drops_generated_numbers_warns(caplog):
    # The stock text-generation pipeline asks for the ids only: before, the head's values were dropped silently.
    from drivecode_hf.models.drivecode import generation_drivecode

    class BanNumbers(LogitsProcessor):
        def __call__(self, input_ids, scores):
            return scores.index_fill(1, torch.tensor([NUMBER_TOKEN_ID]), -math.inf)

    (ids, vals), *_ = prompts()
    number_at_1, no_number = ForceTokenAt([1], ids.shape[0]), BanNumbers()
    cases = (
        ("drivecode", number_at_1, {}, True),
        ("drivecode", no_number, {}, False),  # no number generated: nothing is lost
        ("drivecode", number_at_1, {"return_dict_in_generate": True}, False),
        ("variant2", no_number, {}, False),  # a mode without a head
    )
    for mode, processor, kwargs, warns in cases:
        generation_drivecode.logger.warning_once.cache_clear()
        caplog.clear()
        tiny_model("llama", number_mode=mode).generate(
            input_ids=ids[None],
            number_values=vals[None],
            max_new_tokens=3,
            eos_token_id=None,
            logits_processor=LogitsProcessorList([processor]),
            **kwargs,
        )
        assert ("whose values (the number head's) are dropped" in caplog.text) is warns, (mode, kwargs)


def test_assistant_model_raises():
    model, assistant = tiny_model("llama"), tiny_model("llama", seed=1)
    (ids, vals), *_ = prompts()
    with pytest.raises(ValueError, match="assisted decoding"):
        model.generate(
            input_ids=ids[None], number_values=vals[None], max_new_tokens=3, assistant_model=assistant
        )


def test_bad_number_values_shape_raises():
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    with pytest.raises(ValueError, match="shaped like input_ids"):
        model.generate(input_ids=ids[None], number_values=vals[None, :-1], max_new_tokens=2)


def test_number_values_with_inputs_embeds_only_raises_clearly():
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    embeds = model.embed_inputs(ids[None], vals[None])
    with pytest.raises(ValueError, match=r"with inputs_embeds \(1, 7, 32\) and no input_ids.*embed_inputs"):
        model.generate(inputs_embeds=embeds, number_values=vals[None], max_new_tokens=2)
    # Embedded by the caller, without values, it generates (and feeds back) as usual.
    out = model.generate(
        inputs_embeds=embeds,
        max_new_tokens=4,
        do_sample=False,
        return_dict_in_generate=True,
        logits_processor=LogitsProcessorList([ForceTokenAt({1}, 0)]),
    )
    assert out.sequences[0, 1] == NUMBER_TOKEN_ID and torch.isfinite(out.number_values[0, 1])


def test_number_tokens_without_number_values_raises_clearly():
    model = tiny_model("llama")
    (ids, _), *_ = prompts()
    with pytest.raises(
        ValueError, match=r"row 0, position 1 \(2 in total\), but no number_values were passed"
    ):
        model.generate(input_ids=ids[None], max_new_tokens=2)


def test_step_number_values_fills_positions_a_foreign_loop_did_not_extend():
    values = torch.tensor([[1.0, NAN, 2.0]])
    assert step_number_values(values, 3, 1).data_ptr() == values[:, 2:].data_ptr()  # a view, no copy
    torch.testing.assert_close(
        step_number_values(values, 5, 3), torch.tensor([[2.0, NAN, NAN]]), equal_nan=True
    )
    with pytest.raises(ValueError, match="prefill_chunk_size"):
        step_number_values(values, 2, 2)


@pytest.mark.slow
def test_bench_generate_tiny_runs(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_generate.py"
    out = tmp_path / "bench.json"
    args = [sys.executable, str(script), "--tiny", "--repeats", "1", "--new-tokens", "4", "--json", str(out)]
    result = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "(ii) decode steps, driving answer" in result.stdout
    numbers = json.loads(out.read_text())
    assert numbers["answer"]["steps"]["drivecode"] < numbers["answer"]["steps"]["text"]


@pytest.mark.slow
def test_bench_decode_instructions_runs(tmp_path):
    import json
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    if shutil.which("valgrind") is None:
        pytest.skip("needs valgrind")
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_decode_instructions.py"
    out = tmp_path / "instructions.json"
    args = [sys.executable, str(script), "--batches", "1", "--settings", "dynamic", "--new-tokens", "4",
            "--json", str(out)]  # fmt: skip
    result = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = {row["number_every"]: row for row in json.loads(out.read_text())["rows"]}
    assert sorted(rows) == [0, 4] and "| 1     | eager, dynamic cache |" in result.stdout
    # DriveCode's loop does the stock step's work plus its own: more instructions per token, more with numbers.
    assert all(row["base_instructions_per_token"] > 1e6 for row in rows.values())
    assert 1.0 < rows[0]["ratio"] < rows[4]["ratio"]


def test_bench_step_split_times_the_steps_that_carry_a_number(monkeypatch):
    # `bench_generate.py --settings --step-split`: the durations it calls number steps are those in which the head
    # gives a chosen `<number_token>` its value and the projector feeds it back, and only those.
    from pathlib import Path

    from transformers import LogitsProcessorList

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_generate import ForceEvery, StepClock, number_steps, split_ratio

    model = tiny_model("llama")
    new = 12
    clock = StepClock()
    calls: dict[str, list[int]] = {"head": [], "projector": []}
    for name, module in (("head", model.number_head), ("projector", model.number_projector)):
        module.register_forward_hook(lambda *_, name=name: calls[name].append(len(clock.stamps) - 1))
    ids = torch.tensor([[5, 6, 7, 8]])
    out = model.generate(
        input_ids=ids,
        number_values=torch.full(ids.shape, float("nan")),
        max_new_tokens=new,
        min_new_tokens=new,
        do_sample=False,
        logits_processor=LogitsProcessorList([ForceEvery(NUMBER_TOKEN_ID, 4), clock]),
    )
    durations, flags = clock.step_seconds(), number_steps(out[:, -new:], NUMBER_TOKEN_ID)
    assert len(durations) == len(flags) == new - 1
    carried = [j for j, flag in enumerate(flags) if flag]
    assert {3, 7} <= set(carried) and len(carried) < len(flags)  # the forced numbers, and word steps too
    # The prefill runs both once, before the first reading (-1); afterwards they run only within the durations
    # counted as number steps: the projector in each, the head in each but the first (the prefill's head gave
    # token 0 its value) and once more after the last reading when the last token is a number.
    assert calls["projector"] == [-1, *carried]
    last = [new - 1] if out[0, -1] == NUMBER_TOKEN_ID else []
    assert calls["head"] == [-1, *[j for j in carried if j > 0], *last]

    base = [[1.0] * 8] * 3
    drivecode = [[1.0, 1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 3.0]] * 3
    every_4th = [[j % 4 == 3 for j in range(8)]] * 3
    assert split_ratio(drivecode, base, every_4th, numbers=True)[0] == 2.5
    assert split_ratio(drivecode, base, every_4th, numbers=False)[0] == 1.0
    assert split_ratio(drivecode, base, [[False] * 8] * 3, numbers=True) is None  # --number-every 0


# The decode loop's number path as functions (`_decode_number_path`), and when it must call the modules instead
def test_gelu_native_is_the_exact_gelu_in_the_input_shape():
    generator = torch.Generator().manual_seed(0)
    base = torch.randn(4, 6, 8, generator=generator) * 4
    cases = [
        base,
        base[0, 0],
        base[:1, :1, :1],
        base[0, :1, :3],
        base[:1, 0],
        base[..., :3],
        base.mT,
        base.double(),
    ]
    for x in cases + [base.bfloat16()]:
        out = gelu_native(x)
        assert out.shape == x.shape and out.dtype == x.dtype, tuple(x.shape)
        tolerance = (
            {"rtol": 1e-2, "atol": 1e-2} if x.dtype == torch.bfloat16 else {"rtol": 1e-6, "atol": 1e-6}
        )
        torch.testing.assert_close(out, torch.nn.functional.gelu(x), **tolerance)
    assert gelu_native(base).is_contiguous()


def test_decode_number_path_calls_the_modules_unless_they_run_as_built():
    from torch.nn.modules.module import register_module_forward_hook

    model = tiny_model("llama")
    head, projector = model.number_head, model.number_projector
    predict, project = model._decode_number_path("cpu")
    assert predict != model.predict_numbers and project != model.project_numbers  # as built: the functions
    x = torch.randn(3, head.linear_1.in_features)
    values = torch.randn(3)
    with torch.no_grad():
        torch.testing.assert_close(predict(x), model.predict_numbers(x), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(
            project(values, torch.float32), model.project_numbers(values, torch.float32)
        )
        torch.testing.assert_close(head.as_function()(x[:, None]), model.predict_numbers(x[:, None]))
        torch.testing.assert_close(
            projector.as_function()(values[:, None]), model.project_numbers(values[:, None], torch.float32)
        )

    def module_path() -> bool:
        predict, project = model._decode_number_path("cpu")
        return predict == model.predict_numbers and project == model.project_numbers

    class MyLayerNorm(torch.nn.LayerNorm):
        pass

    edits = {
        "a forward hook on a layer": lambda: head.linear_1.register_forward_hook(lambda *args: None).remove,
        "a pre-hook on the projector": lambda: projector.register_forward_pre_hook(lambda *args: None).remove,
        "a hook on the activation": lambda: projector.act.register_forward_hook(lambda *args: None).remove,
        "a global hook": lambda: register_module_forward_hook(lambda *args: None).remove,
    }
    for what, edit in edits.items():
        undo = edit()
        assert module_path(), what
        undo()
        assert not module_path(), what
    head.linear_2.forward = lambda hidden: hidden[..., :1]  # as accelerate's device hooks replace `forward`
    assert module_path()
    del head.linear_2.forward
    norm = head.norm
    # A layer of another class, as PEFT or quantisation put there.
    head.norm = MyLayerNorm(norm.normalized_shape)
    assert module_path()
    head.norm = norm
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert module_path()  # the modules keep the number path fp32 under autocast
    assert not module_path()


@pytest.mark.parametrize("base", ["llama", "gpt2"])
def test_functional_decode_path_generates_what_the_modules_do(base):
    model = tiny_model(base)
    input_ids, mask, values = left_pad(prompts())
    fast = generate(model, input_ids, values, attention_mask=mask, eos_token_id=None)
    calls = []
    hook = model.number_head.linear_1.register_forward_hook(lambda *args: calls.append(1))
    try:
        slow = generate(model, input_ids, values, attention_mask=mask, eos_token_id=None)
    finally:
        hook.remove()
    # The hook ran at the prefill and at each decode step that chose a number (steps 1, 3 and 4 are forced).
    assert len(calls) == 1 + 3
    assert torch.equal(fast.sequences, slow.sequences)
    assert torch.equal(fast.number_values.isnan(), slow.number_values.isnan())
    torch.testing.assert_close(fast.number_values, slow.number_values, rtol=1e-6, atol=1e-6, equal_nan=True)


@pytest.mark.parametrize("mode", HEAD_MODES)
def test_a_step_that_feeds_some_rows_a_number_embeds_as_the_forward_does(mode):
    """Numbers forced in row 0 only: the decode steps feed a number to one row and a word to the others. Asking for
    the hidden states makes every step run the forward (`embed_inputs`), the reference."""
    model = tiny_model("llama", mode)
    input_ids, mask, values = left_pad(prompts())

    def run(**kwargs):
        processors = LogitsProcessorList([ForceTokenAt((0, 2, 3), input_ids.shape[1], rows=[0])])
        return model.generate(input_ids=input_ids, number_values=values, attention_mask=mask, max_new_tokens=6,
                              do_sample=False, return_dict_in_generate=True, logits_processor=processors,
                              eos_token_id=None, **kwargs)  # fmt: skip

    direct, forward = run(), run(output_hidden_states=True)
    generated = direct.sequences[:, input_ids.shape[1] :] == NUMBER_TOKEN_ID
    assert generated[0, [0, 2, 3]].all() and not generated[1:].all()  # mixed steps happened
    assert torch.equal(direct.sequences, forward.sequences)
    torch.testing.assert_close(
        direct.number_values, forward.number_values, rtol=1e-6, atol=1e-6, equal_nan=True
    )
