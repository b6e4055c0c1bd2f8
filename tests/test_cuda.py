"""The number-aware loop on a GPU: the paths the CPU suite tests, run on the device and checked against the CPU.

Skipped without CUDA. `DRIVECODE_TEST_DEVICE` names another device (`cuda:1`, or `cpu` to check these tests
themselves on a machine without a GPU). `bash scripts/gpu_checks.sh` runs them, then the benchmarks on the GPU.

Each device run is fed the reference run's tokens (`ForceTokens`), so that the two see the same sequence even
where a near-tie of two random logits would let a kernel's rounding pick another token; what is compared is what
the number path computes along it: the values the head feeds back and the logits that follow them.
"""

from __future__ import annotations

import copy
import os

import pytest
import torch
from _helpers_model import NUMBER_TOKEN_ID, tiny_model
from test_generation import ForceTokenAt, left_pad, prompts
from transformers import CompileConfig, LogitsProcessor, LogitsProcessorList

DEVICE = torch.device(os.environ.get("DRIVECODE_TEST_DEVICE", "cuda"))
pytestmark = pytest.mark.skipif(
    DEVICE.type == "cuda" and not torch.cuda.is_available(),
    reason="needs a CUDA GPU (or DRIVECODE_TEST_DEVICE=cpu to run these checks on the CPU)",
)

NEW = 6
FORCED = (1, 3, 4)  # decode steps that must emit <number_token> in the reference run
ATOL = 1e-4  # fp32 on two devices: the same math, other kernels (seen: ~1e-6)
BF16_ATOL = 0.02  # the head's values (|v| <= ~2) and the logits in bf16 (seen on the CPU: 6e-4 and 2e-3)


class ForceTokens(LogitsProcessor):
    """Forces, at each decode step, the token a reference run chose there (row by row)."""

    def __init__(self, sequences: torch.Tensor, prompt_length: int):
        self.sequences, self.prompt_length = sequences, prompt_length

    def __call__(self, input_ids, scores):
        step = input_ids.shape[1] - self.prompt_length
        tokens = self.sequences[:, self.prompt_length + step].to(scores.device)
        forced = torch.full_like(scores, -torch.inf)
        forced.scatter_(1, tokens[:, None], 0.0)
        return forced


def batch() -> dict:
    """Three left-padded prompts of different lengths, each holding numbers."""
    input_ids, attention_mask, number_values = left_pad(prompts())
    return {"input_ids": input_ids, "attention_mask": attention_mask, "number_values": number_values}


def cpu_reference(model, inputs: dict, number_token_id: int = NUMBER_TOKEN_ID, **kwargs):
    """`model.generate` as given (on the CPU), `<number_token>` forced at the `FORCED` steps."""
    force = ForceTokenAt(FORCED, inputs["input_ids"].shape[1], token_id=number_token_id)
    return _generate(model, inputs, force, **kwargs)


def follow(model, reference, inputs: dict, **kwargs):
    """`model.generate` on its device, fed `reference`'s tokens."""
    out = _generate(model, inputs, ForceTokens(reference.sequences, inputs["input_ids"].shape[1]), **kwargs)
    assert out.sequences.device == model.device and out.number_values.device == model.device
    return out


def _generate(model, inputs: dict, force: LogitsProcessor, **kwargs):
    return model.generate(
        **{key: value.to(model.device) for key, value in inputs.items()},
        max_new_tokens=NEW,
        do_sample=False,
        eos_token_id=None,
        return_dict_in_generate=True,
        output_logits=True,
        logits_processor=LogitsProcessorList([force]),
        **kwargs,
    )


def assert_follows(out, reference, atol: float = ATOL, number_token_id: int = NUMBER_TOKEN_ID):
    new_numbers = reference.sequences[:, -NEW:] == number_token_id
    assert new_numbers.sum() >= len(FORCED)  # the feedback path really ran
    assert torch.equal(out.sequences.cpu(), reference.sequences)
    values = out.number_values.float().cpu()
    assert torch.isfinite(values[:, -NEW:][new_numbers]).all()
    torch.testing.assert_close(values, reference.number_values, atol=atol, rtol=0, equal_nan=True)
    # Every step, so also the steps after a fed-back number.
    for got, ref in zip(out.logits, reference.logits):
        torch.testing.assert_close(got.float().cpu(), ref, atol=atol, rtol=0)


@pytest.mark.parametrize("mode", ["drivecode", "xval"])
@pytest.mark.parametrize("cache", ["dynamic", "static"])
def test_eager_generate_on_the_device_equals_the_cpu(mode, cache):
    model = tiny_model("llama", mode)
    inputs = batch()
    reference = cpu_reference(model, inputs)
    # `disable_compile`: on a GPU a static cache alone meets the stock auto-compile criteria.
    kwargs = {"cache_implementation": "static", "disable_compile": True} if cache == "static" else {}
    on_device = copy.deepcopy(model).to(DEVICE)
    out = follow(on_device, reference, inputs, **kwargs)
    assert not hasattr(on_device.language_model, "_compiled_call")
    assert_follows(out, reference)


def test_compiled_decode_steps_on_the_device_equal_eager():
    # A static cache on a GPU: the stock auto-compile path, the wrapped LM's compiled call (inductor, CUDA graphs
    # with `reduce-overhead`), one graph for word and number steps.
    from torch._dynamo.utils import counters

    model = tiny_model("llama").to(DEVICE)
    inputs = batch()
    reference = cpu_reference(copy.deepcopy(model).cpu(), inputs)
    if DEVICE.type == "cuda":
        config = CompileConfig(fullgraph=True, dynamic=False)  # the stock default mode: reduce-overhead
    else:
        config = CompileConfig(fullgraph=True, dynamic=False, mode="default")
        config._compile_all_devices = True  # the stock switch for compiling on a CPU
    torch._dynamo.reset()
    counters.clear()
    try:
        kwargs = dict(cache_implementation="static", compile_config=config)
        out = follow(model, reference, inputs, **kwargs)
        again = follow(model, reference, inputs, **kwargs)
        assert hasattr(model.language_model, "_compiled_call") and not hasattr(model, "_compiled_call")
        assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
        assert not counters["graph_break"], dict(counters["graph_break"])
    finally:
        torch._dynamo.reset()
    assert_follows(out, reference)
    # A second call replays the same graph (and, on CUDA, the graphs it captured).
    assert_follows(again, reference)


@pytest.mark.parametrize("how", ["bf16 weights", "autocast"])
def test_half_precision_on_the_device_keeps_the_number_path_fp32(how):
    model = tiny_model("llama")
    inputs = batch()
    reference = cpu_reference(model, inputs)
    on_device = copy.deepcopy(model).to(DEVICE)
    if how == "bf16 weights":
        on_device = on_device.to(torch.bfloat16)
        assert on_device.language_model.lm_head.weight.dtype == torch.bfloat16
    ids = torch.tensor([[5, NUMBER_TOKEN_ID]], device=DEVICE)
    with torch.autocast(DEVICE.type, dtype=torch.bfloat16, enabled=how == "autocast"):
        out = follow(on_device, reference, inputs)
        # In bf16, 20.97 and 21.0 are the same number: the projector must see them in fp32.
        near = [
            on_device.embed_inputs(ids, torch.tensor([[torch.nan, v]], device=DEVICE)) for v in (20.97, 21.0)
        ]
    assert not torch.equal(*near)
    for module in (on_device.number_projector, on_device.number_head):
        assert all(p.dtype == torch.float32 for p in module.parameters())
    assert out.number_values.dtype == torch.float32
    # A head run in bf16 would give only values that bf16 holds exactly (8 significant bits).
    fed = out.number_values[:, -NEW:][reference.sequences[:, -NEW:].to(DEVICE) == NUMBER_TOKEN_ID]
    assert (fed != fed.bfloat16().float()).any(), fed
    assert_follows(out, reference, atol=BF16_ATOL)


def test_vlm_generate_with_an_image_on_the_device_equals_the_cpu():
    from _helpers_vlm import driving_conversation, random_image, tiny_llava_next

    from drivecode_hf import wrap_pretrained_vlm

    model, processor = wrap_pretrained_vlm(*tiny_llava_next())
    model.eval()
    conversations = [driving_conversation("12.5")[:1], driving_conversation("3")[:1]]
    images = [random_image(20, 30, 0), random_image(32, 16, 1)]
    inputs = dict(
        processor(text=conversations, images=images, add_generation_prompt=True, padding_side="left")
    )
    number_token_id, pad = processor.number_token_id, processor.tokenizer.pad_token_id
    reference = cpu_reference(model, inputs, number_token_id, pad_token_id=pad)
    out = follow(copy.deepcopy(model).to(DEVICE), reference, inputs, pad_token_id=pad)
    assert_follows(out, reference, number_token_id=number_token_id)
