"""Compiled and exported number-aware decoding: the stock compile path of `generate`, `fullgraph`, `torch.export`.

The default-suite tests compile with `backend="aot_eager"` (Dynamo + AOT tracing, the part that breaks on a
data-dependent branch or a host sync; no C++ build), on a tiny Llama; the inductor run is `slow`. Numbers are
forced with `ForceTokenAt`, so the compiled decode step really embeds fed-back values.
"""

from __future__ import annotations

import copy

import pytest
import torch
from _helpers_model import NUMBER_TOKEN_ID, number_batch, tiny_model
from test_generation import generate, prompts
from torch import nn
from transformers import CompileConfig, StaticCache
from transformers.configuration_utils import get_head_shapes

NEW = 6
FORCED = (1, 3, 4)


def compile_config(backend: str) -> CompileConfig:
    config = CompileConfig(fullgraph=True, dynamic=False, backend=backend, mode="default")
    config._compile_all_devices = True  # the stock switch that lets `generate` compile on CPU
    return config


def assert_same_generation(out, ref, number_token_id: int = NUMBER_TOKEN_ID):
    assert (ref.sequences[:, -NEW:] == number_token_id).sum() >= len(FORCED)
    assert torch.equal(out.sequences, ref.sequences)
    torch.testing.assert_close(out.number_values, ref.number_values, atol=1e-5, rtol=0, equal_nan=True)


@pytest.fixture
def dynamo_counters():
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    yield counters
    torch._dynamo.reset()


def test_can_compile_fullgraph_is_the_wrapped_lm_flag(monkeypatch):
    from transformers import LlamaForCausalLM

    model = tiny_model("llama")
    assert type(model)._can_compile_fullgraph
    assert model._can_compile_fullgraph is model.language_model._can_compile_fullgraph is True
    monkeypatch.setattr(LlamaForCausalLM, "_can_compile_fullgraph", False)  # an LM that cannot: nor can we
    assert tiny_model("llama")._can_compile_fullgraph is False


@pytest.mark.parametrize("mode", ["drivecode", "xval"])
def test_generate_compiles_the_decode_step_like_stock(mode, dynamo_counters):
    model = tiny_model("llama", mode)
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    eager = generate(model, ids, vals, steps=FORCED, new=NEW, eos_token_id=None)
    static = generate(
        model, ids, vals, steps=FORCED, new=NEW, eos_token_id=None, cache_implementation="static"
    )
    assert not hasattr(model, "_compiled_call") and not hasattr(model.language_model, "_compiled_call")
    compiled = generate(
        model,
        ids,
        vals,
        steps=FORCED,
        new=NEW,
        eos_token_id=None,
        cache_implementation="static",
        compile_config=compile_config("aot_eager"),
    )
    # `get_compiled_call` was taken, the wrapped LM's: a cached decode step runs the LM on `inputs_embeds`, with
    # the number path outside its graph.
    assert hasattr(model.language_model, "_compiled_call") and not hasattr(model, "_compiled_call")
    # One graph for every decode step (word or number fed; no recompilation as the sequence grows), no graph break.
    assert dynamo_counters["stats"]["unique_graphs"] == 1, dict(dynamo_counters["stats"])
    assert not dynamo_counters["graph_break"], dict(dynamo_counters["graph_break"])
    assert_same_generation(static, eager)
    assert_same_generation(compiled, eager)


def test_compiled_steps_that_return_hidden_states_compile_the_whole_forward(dynamo_counters):
    # Asked for hidden states, the steps run the forward (the head in its graph), compiled as one graph.
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    kwargs = dict(steps=FORCED, new=NEW, eos_token_id=None, output_hidden_states=True)
    eager = generate(model, ids, vals, **kwargs)
    compiled = generate(
        model, ids, vals, **kwargs, cache_implementation="static", compile_config=compile_config("aot_eager")
    )
    assert hasattr(model, "_compiled_call") and not hasattr(model.language_model, "_compiled_call")
    assert dynamo_counters["stats"]["unique_graphs"] == 1, dict(dynamo_counters["stats"])
    assert_same_generation(compiled, eager)
    assert len(compiled.hidden_states) == NEW
    for got, ref in zip(compiled.hidden_states, eager.hidden_states):
        torch.testing.assert_close(got[-1], ref[-1], atol=1e-5, rtol=1e-5)


def test_dynamic_cache_is_not_compiled_as_in_stock(dynamo_counters):
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    generate(model, ids[None], vals[None], new=3, compile_config=compile_config("aot_eager"))
    assert not hasattr(model, "_compiled_call") and not hasattr(model.language_model, "_compiled_call")
    assert not dynamo_counters["stats"]


def test_forward_compiles_fullgraph_with_numbers(dynamo_counters):
    model = tiny_model("llama")
    input_ids, number_values = number_batch()
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    with torch.no_grad():
        ref = model(input_ids=input_ids, number_values=number_values, use_cache=False)
        out = compiled(input_ids=input_ids, number_values=number_values, use_cache=False)
    torch.testing.assert_close(out.logits, ref.logits)
    torch.testing.assert_close(out.number_predictions, ref.number_predictions)


@pytest.mark.parametrize(
    "built_by", ["config", "from_pretrained", "wrap_pretrained_lm", "wrap_pretrained_vlm"]
)
def test_forward_compiles_fullgraph_as_a_fresh_models_first_call(built_by, tmp_path, dynamo_counters):
    """`torch.compile(model, fullgraph=True)` as the very first call of a model just built, loaded or wrapped: the
    hook that gives the number head its input is set up with the model, not at its first (here: compiled) forward,
    where the set-up would ask the LM for its hidden states and transformers 5.27.1 installs its capture hooks
    under a lock (Dynamo: "Unsupported context manager")."""
    from transformers import LlamaForCausalLM

    from drivecode_hf import DriveCodeForCausalLM

    model = tiny_model("llama")
    if built_by == "from_pretrained":
        model.save_pretrained(tmp_path)
        model = DriveCodeForCausalLM.from_pretrained(tmp_path).eval()
    elif built_by == "wrap_pretrained_lm":
        from _helpers_processor import driving_tokenizer

        from drivecode_hf import wrap_pretrained_lm

        tokenizer = copy.deepcopy(driving_tokenizer())
        base = LlamaForCausalLM(model.config.text_config.__class__(**model.config.text_config.to_dict()))
        base.resize_token_embeddings(len(tokenizer))
        model, tokenizer = wrap_pretrained_lm(base.eval(), tokenizer)
    elif built_by == "wrap_pretrained_vlm":
        from _helpers_vlm import tiny_llava_next

        from drivecode_hf import wrap_pretrained_vlm

        model, _ = wrap_pretrained_vlm(*tiny_llava_next())
        model.eval()
    number_token_id = model.config.number_token_id
    input_ids, number_values = number_batch()
    # (no stray <number_token> or <image> where the batch has no value or image; then the batch's numbers)
    image_token_id = getattr(getattr(model.config, "vlm_config", None), "image_token_id", -1)
    stray = (input_ids == number_token_id) | (input_ids == image_token_id)
    input_ids = torch.where(number_values.isnan(), torch.where(stray, 3, input_ids), number_token_id)
    reference = copy.deepcopy(model)  # (never called before the compiled model)
    with torch.no_grad():
        out = torch.compile(model, fullgraph=True, backend="aot_eager")(
            input_ids=input_ids, number_values=number_values, use_cache=False
        )
        ref = reference(input_ids=input_ids, number_values=number_values, use_cache=False)
    assert not dynamo_counters["graph_break"]
    torch.testing.assert_close(out.logits, ref.logits)
    torch.testing.assert_close(out.number_predictions, ref.number_predictions)


def test_train_forward_compiles_fullgraph_with_the_number_loss(dynamo_counters):
    """The joint loss (L1 scalars, pairs) has no data-dependent branch or host read: a training forward with labels
    and pair ids compiles whole, and its loss and gradients equal eager mode's."""
    model = tiny_model("llama", waypoint_loss_weight=1.3).train()
    input_ids, number_values = number_batch(positions=((2, 4, 6), (3, 5, 7)))
    pair_ids = torch.full_like(input_ids, -1)
    pair_ids[0, 4] = pair_ids[0, 6] = 0  # row 0: a scalar at 2 and a pair; row 1: a pair and a scalar
    pair_ids[1, 3] = pair_ids[1, 5] = 0
    batch = dict(input_ids=input_ids, number_values=number_values, number_pair_ids=pair_ids, labels=input_ids)
    ref = model(**batch)
    ref.loss.backward()
    ref_grads = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
    model.zero_grad(set_to_none=True)
    out = torch.compile(model, fullgraph=True, backend="aot_eager")(**batch)
    out.loss.backward()
    assert ref.number_loss > 0 and not dynamo_counters["graph_break"]
    torch.testing.assert_close(out.loss, ref.loss)
    torch.testing.assert_close(out.number_loss, ref.number_loss)
    for name, p in model.named_parameters():
        if name in ref_grads:
            torch.testing.assert_close(p.grad, ref_grads[name], msg=name)


def test_eager_forward_outside_the_loop_still_checks_values():
    model = tiny_model("llama")
    input_ids, number_values = number_batch()
    number_values[0, 3] = float("nan")
    with pytest.raises(ValueError, match=r"number_values\[0, 3\] = nan"):
        model(input_ids=input_ids, number_values=number_values)


def test_export_forward_for_a_fixed_shape():
    model = tiny_model("llama")
    input_ids, number_values = number_batch()
    kwargs = dict(input_ids=input_ids, number_values=number_values, use_cache=False)
    with torch.no_grad():
        program = torch.export.export(model, (), kwargs)
        ref = model(**kwargs)
        out = program.module()(**kwargs)
    torch.testing.assert_close(out.logits, ref.logits)
    torch.testing.assert_close(out.number_predictions, ref.number_predictions)


class DecodeStep(nn.Module):
    """One cached decode step, `(ids, values, position) -> (logits, number predictions)`, with the static cache
    held as buffers: transformers' `TorchExportableModuleWithStaticCache` recipe plus `number_values`."""

    def __init__(self, model, batch_size: int, max_cache_len: int):
        super().__init__()
        self.model = model
        config = model.config.get_text_config()
        self.cache = StaticCache(config=config, max_cache_len=max_cache_len)
        num_heads, head_dim = get_head_shapes(config)
        self.cache.early_initialization(batch_size, num_heads, head_dim, model.dtype, model.device)
        for i, layer in enumerate(self.cache.layers):
            self.register_buffer(f"key_cache_{i}", layer.keys, persistent=False)
            self.register_buffer(f"value_cache_{i}", layer.values, persistent=False)
            self.register_buffer(f"cumulative_length_{i}", layer.cumulative_length, persistent=False)

    def forward(self, input_ids, number_values, position):
        for layer in self.cache.layers:
            layer.cumulative_length.copy_(position[0])
        out = self.model(input_ids=input_ids, number_values=number_values, cache=self.cache, use_cache=True)
        return out.logits[:, -1], out.number_predictions[:, -1]


def test_export_decode_step_reproduces_the_full_forward():
    model = tiny_model("llama")
    input_ids, number_values = number_batch(batch=1, seq=10, positions=((2, 5, 6),))
    step = DecodeStep(model, batch_size=1, max_cache_len=16)
    example = (input_ids[:, :1], number_values[:, :1], torch.tensor([0]))
    with torch.no_grad():
        program = torch.export.export(step, example).module()
        ref = model(input_ids=input_ids, number_values=number_values, use_cache=False)
        for pos in range(input_ids.shape[1]):  # token by token through the exported cache
            logits, predicted = program(
                input_ids[:, pos : pos + 1], number_values[:, pos : pos + 1], torch.tensor([pos])
            )
            torch.testing.assert_close(logits, ref.logits[:, pos], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(predicted, ref.number_predictions[:, pos], atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_generate_compiled_with_inductor_equals_eager():
    model = tiny_model("llama")
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    eager = generate(model, ids, vals, steps=FORCED, new=NEW, eos_token_id=None)
    compiled = generate(
        model,
        ids,
        vals,
        steps=FORCED,
        new=NEW,
        eos_token_id=None,
        cache_implementation="static",
        compile_config=compile_config("inductor"),
    )
    assert_same_generation(compiled, eager)


@pytest.mark.slow
def test_bench_generate_settings_table_runs(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_generate.py"
    out = tmp_path / "settings.json"
    args = [
        sys.executable,
        str(script),
        "--settings",
        "--models",
        "tiny",
        "--new-tokens",
        "3",
        "--repeats",
        "1",
    ]
    result = subprocess.run([*args, "--json", str(out)], capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert [(row["batch"], row["setting"]) for row in rows] == [
        (batch, setting)
        for batch in (1, 16)
        for setting in ("eager, dynamic cache", "static cache", "static + compiled")
    ]
    # Only the compiled setting goes through `get_compiled_call`, in both arms.
    assert [row["compiled"] for row in rows] == [[row["setting"] == "static + compiled"] * 2 for row in rows]


def test_vlm_wrapper_decode_step_compiles_too(dynamo_counters):
    from _helpers_vlm import tiny_llava_next
    from test_generation import ForceTokenAt
    from transformers import LogitsProcessorList

    from drivecode_hf import wrap_pretrained_vlm

    model, _ = wrap_pretrained_vlm(*tiny_llava_next())
    model.eval()
    assert model._can_compile_fullgraph  # LLaVA-NeXT's flag, and the claim holds:
    number_token_id = model.config.number_token_id
    ids = torch.tensor([[1, 3, 4, 8, number_token_id, 10, 11, 12]])
    vals = torch.where(ids == number_token_id, 1.25, float("nan"))

    def run(**kwargs):
        force = LogitsProcessorList([ForceTokenAt(FORCED, ids.shape[1], token_id=number_token_id)])
        return model.generate(
            input_ids=ids,
            number_values=vals,
            max_new_tokens=NEW,
            do_sample=False,
            return_dict_in_generate=True,
            eos_token_id=None,
            logits_processor=force,
            **kwargs,
        )

    eager = run()
    compiled = run(cache_implementation="static", compile_config=compile_config("aot_eager"))
    assert hasattr(model.language_model, "_compiled_call")  # the VLM's own compiled call
    assert dynamo_counters["stats"]["unique_graphs"] == 1 and not dynamo_counters["graph_break"]
    assert_same_generation(compiled, eager, number_token_id)


@pytest.mark.parametrize("mode", ["drivecode", "text"])
def test_a_deep_copy_compiles_its_own_decode_step(mode, dynamo_counters):
    """transformers caches a model's compiled call, and `copy.deepcopy` shares it: a copy of a model that had
    compiled must not run the original's compiled step (its weights) but compile its own."""
    model = tiny_model("llama", mode)
    (ids, vals), *_ = prompts()
    ids, vals = ids[None], vals[None]
    kwargs = dict(steps=FORCED, new=NEW, eos_token_id=None, cache_implementation="static", output_logits=True)
    compiled = dict(kwargs, compile_config=compile_config("aot_eager"))
    original = generate(model, ids, vals, **compiled)
    twin = copy.deepcopy(model)
    with torch.no_grad():
        for parameter in twin.language_model.parameters():
            parameter.mul_(1.5)
    twin_eager = generate(twin, ids, vals, **kwargs)
    assert not torch.allclose(twin_eager.logits[-1], original.logits[-1])  # the copy computes something else
    twin_compiled = generate(twin, ids, vals, **compiled)
    torch.testing.assert_close(torch.stack(twin_compiled.logits), torch.stack(twin_eager.logits))
    assert torch.equal(twin_compiled.sequences, twin_eager.sequences)
    if mode == "drivecode":
        assert_same_generation(twin_compiled, twin_eager)
    # The original keeps its own compiled step.
    again = generate(model, ids, vals, **compiled)
    torch.testing.assert_close(torch.stack(again.logits), torch.stack(original.logits))
