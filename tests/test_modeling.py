"""Core contract of DriveCodeForCausalLM: number path, loss formulas, modes, NaN safety, bad input."""

from __future__ import annotations

import math

import pytest
import torch
from _helpers_model import NUMBER_TOKEN_ID, TINY_TEXT_CONFIGS, VOCAB, number_batch, tiny_model
from torch.nn import functional as F

from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM

MODES = ["drivecode", "text", "xval", "variant", "variant2"]


def test_module_names_and_shapes(base):
    model = tiny_model(base)
    d = model.config.text_config.hidden_size
    proj, head = model.number_projector, model.number_head
    assert [type(m) for m in (proj.linear_1, proj.linear_2)] == [torch.nn.Linear] * 2
    assert (proj.linear_1.in_features, proj.linear_1.out_features, proj.linear_2.out_features) == (1, d, d)
    assert (head.linear_1.out_features, head.norm.normalized_shape, head.linear_2.out_features) == (
        d // 2,
        (d // 2,),
        1,
    )
    assert proj(torch.tensor([1.0, 2.0])).shape == (2, d)
    assert head(torch.randn(3, 5, d)).shape == (3, 5)


def test_forward_backward_reaches_number_path(base):
    model = tiny_model(base).train()
    input_ids, number_values = number_batch()
    out = model(input_ids=input_ids, number_values=number_values, labels=input_ids)
    assert out.loss is out[0] if isinstance(out, tuple) else list(out.keys())[0] == "loss"
    assert out.number_predictions.shape == input_ids.shape
    assert out.logits.shape == (*input_ids.shape, TINY_TEXT_CONFIGS[base]["vocab_size"])
    out.loss.backward()
    for module in (model.number_projector, model.number_head, model.get_input_embeddings()):
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)
        assert sum(float(g.abs().sum()) for g in grads) > 0


def test_projector_replaces_word_embedding_at_number_positions():
    model = tiny_model("llama")
    input_ids, number_values = number_batch()
    embeds = model.embed_inputs(input_ids, number_values)
    word = model.get_input_embeddings()(input_ids)
    mask = input_ids == NUMBER_TOKEN_ID
    expected = model.number_projector(number_values[mask])
    torch.testing.assert_close(embeds[mask], expected)
    torch.testing.assert_close(embeds[~mask], word[~mask])


def test_projector_starts_as_random_features_at_word_embedding_scale(tmp_path):
    """N(0, number_projector_init_std) first layer, a 1/sqrt(d)-scaled second: embeddings of a word's size whose
    direction changes with the value (what a pre-norm LM reads). 0.0 gives the generic init; loading keeps the
    saved weights."""
    model = tiny_model("llama")
    first = model.number_projector.linear_1
    assert 0.7 < first.weight.std().item() < 1.3 and 0.7 < first.bias.std().item() < 1.3
    embeds = model.number_projector(torch.linspace(-2.0, 2.0, 5)).detach()  # (5, d)
    words = model.get_input_embeddings().weight
    assert 0.3 < embeds.norm(dim=-1).mean() / words.norm(dim=-1).mean() < 3.0
    unit = embeds / embeds.norm(dim=-1, keepdim=True)
    assert (unit[0] @ unit[4]).item() < 0.5  # -2 and +2 point in clearly different directions, not opposite
    generic = tiny_model("llama", number_projector_init_std=0.0).number_projector
    assert generic.linear_1.weight.std().item() < 0.05
    assert torch.equal(generic.linear_1.bias, torch.zeros_like(generic.linear_1.bias))
    model.save_pretrained(tmp_path)
    loaded = DriveCodeForCausalLM.from_pretrained(tmp_path).number_projector
    for name, parameter in model.number_projector.named_parameters():
        assert torch.equal(loaded.get_parameter(name), parameter), name
    with pytest.raises(ValueError, match="number_projector_init_std"):
        tiny_model("llama", number_projector_init_std=-1.0)


def test_number_head_can_run_later_on_the_hidden_states():
    """`output_number_predictions=False` skips the head; `predict_numbers` on the last hidden state gives the same
    values (the eager decode loop runs the head only at number steps); with labels it refuses (no number loss)."""
    model = tiny_model("llama")
    input_ids, number_values = number_batch()
    with torch.no_grad():
        full = model(input_ids=input_ids, number_values=number_values)
        lazy = model(
            input_ids=input_ids,
            number_values=number_values,
            output_number_predictions=False,
            output_hidden_states=True,
        )
        later = model.predict_numbers(lazy.hidden_states[-1])
    assert lazy.number_predictions is None
    assert torch.equal(later, full.number_predictions)
    assert torch.equal(lazy.logits, full.logits)
    with pytest.raises(ValueError, match="output_number_predictions=False"):
        model(
            input_ids=input_ids,
            number_values=number_values,
            labels=input_ids,
            output_number_predictions=False,
        )


def test_loss_matches_hand_computation():
    """Text CE + L1 on scalars + non-squared L2 on pairs, the number at t regressed from the state at t-1."""
    model = tiny_model("llama", number_loss_weight=0.7, waypoint_loss_weight=1.3)
    ids = torch.randint(3, NUMBER_TOKEN_ID, (2, 12), generator=torch.Generator().manual_seed(1))
    values = torch.full(ids.shape, float("nan"))
    pair_ids = torch.full(ids.shape, -1)
    # row 0: a scalar at 2, a pair (5, 7), a scalar at 9; row 1: a pair (3, 4), a scalar at 10 (prompt, ignored)
    for row, pos, value, pair in [(0, 2, 1.5, -1), (0, 5, -2.0, 0), (0, 7, 4.0, 0), (0, 9, 0.5, -1),
                                  (1, 3, 3.0, 0), (1, 4, -1.0, 0), (1, 10, 9.0, -1)]:  # fmt: skip
        ids[row, pos], values[row, pos], pair_ids[row, pos] = NUMBER_TOKEN_ID, value, pair
    labels = ids.clone()
    labels[1, 8:] = -100  # row 1's tail (and its number at 10) is not a target
    labels[0, :2] = -100

    out = model(input_ids=ids, number_values=values, number_pair_ids=pair_ids, labels=labels)
    pred = out.number_predictions.detach()
    logits = out.logits.detach()

    ce = [
        F.cross_entropy(logits[b, t - 1], labels[b, t])
        for b in range(2)
        for t in range(1, 12)
        if labels[b, t] >= 0
    ]
    lm_loss = torch.stack(ce).mean()
    scalar = [abs(pred[0, 1] - 1.5), abs(pred[0, 8] - 0.5)]
    pairs = [
        math.hypot(pred[0, 4] + 2.0, pred[0, 6] - 4.0),
        math.hypot(pred[1, 2] - 3.0, pred[1, 3] + 1.0),
    ]
    number_loss = torch.stack(scalar).mean() + 1.3 * sum(pairs) / 2
    torch.testing.assert_close(out.lm_loss.detach(), lm_loss)
    torch.testing.assert_close(out.number_loss.detach(), number_loss.float())
    torch.testing.assert_close(out.loss.detach(), lm_loss + 0.7 * number_loss.float())

    # Without pair ids every number is a scalar (L1).
    out = model(input_ids=ids, number_values=values, labels=labels)
    l1 = [abs(pred[0, 1] - 1.5), abs(pred[0, 4] + 2), abs(pred[0, 6] - 4), abs(pred[0, 8] - 0.5),
          abs(pred[1, 2] - 3), abs(pred[1, 3] + 1)]  # fmt: skip
    torch.testing.assert_close(out.number_loss.detach(), torch.stack(l1).mean())


def test_number_loss_exactly_zero_without_number_targets():
    model = tiny_model("llama").train()
    ids, values = number_batch()
    labels = torch.full_like(ids, -100)
    labels[:, -3:] = ids[:, -3:]  # only plain tokens are targets
    out = model(input_ids=ids, number_values=values, labels=labels)
    assert out.number_loss.item() == 0.0
    assert out.loss.item() == out.lm_loss.item()
    out.loss.backward()  # the head stays in the graph (DDP needs every parameter used)
    assert all(p.grad is not None for p in model.number_head.parameters())


def _aten_ops(fn) -> int:
    """Aten ops `fn()` runs, those that others call inside them included (`torch.profiler`'s events; deterministic,
    unlike time): a cast or a copy inside an op counts too."""
    from torch.profiler import profile

    with profile() as prof:
        fn()
    return sum(event.name.startswith("aten::") for event in prof.events())


@pytest.mark.parametrize("pairs", [False, True])
def test_a_train_step_issues_only_the_number_paths_ops_beyond_stock(pairs):
    # Forward with labels and backward, against the wrapped LM's own (its loss, the same labels): the extra ops are
    # the number path's (projector, head, the joint loss and its eager value checks), not casts or copies around
    # it. (The loss's values: test_loss_matches_hand_computation; its graph: test_compile.py.)
    model = tiny_model("llama").train()
    ids, values = number_batch(batch=2, seq=16, positions=((3, 5, 9), (2, 7, 8)))
    pair_ids = None
    if pairs:  # each row: one (x, y) pair and a scalar
        pair_ids = torch.where(ids == NUMBER_TOKEN_ID, 0, -1)
        pair_ids[0, 9] = pair_ids[1, 2] = -1
    batch = dict(input_ids=ids, number_values=values, number_pair_ids=pair_ids, labels=ids)
    model(**batch)  # (a warm-up: what a first call sets up is not counted)
    ours = _aten_ops(lambda: model(**batch).loss.backward())
    stock = _aten_ops(lambda: model.language_model(input_ids=ids, labels=ids).loss.backward())
    # Measured 278 (scalars) and 404 (pairs) on transformers 5.27.1 / torch 2.13; 294 and 420 when the projector's
    # and the head's linears each viewed their input to rows and back (a backward node each); 332 and 478 when also
    # each mean divided by a long count (a cast in the division and one in its backward), the counts were `sum`s of
    # bool masks (a cast to long inside), the weights of 1 multiplied (a cast and a backward node), the shifted
    # labels were copied to a contiguous tensor and the head read an alias of the last hidden state.
    assert ours - stock <= (278 if not pairs else 404), ours - stock


def test_the_forward_takes_the_last_hidden_state_from_a_hook_on_the_decoder(base):
    # transformers 5.27.1 captures `output_hidden_states` with a forward hook on every decoder layer and attention
    # module, installed for good at the first request, which every later call of the LM runs (the stock LM, never
    # asked, has none). The forward asked for `[-1]` at every call; it now reads the decoder's `last_hidden_state`
    # from one hook on the decoder, checked once by a one-token call that leaves the random state as it was.
    model = tiny_model(
        base
    ).train()  # (GPT-2's dropout on: the same masks below only if the check kept the state)
    ids, values = number_batch()
    batch = dict(input_ids=ids, number_values=values, labels=ids)
    torch.manual_seed(0)
    first = model(**batch)
    torch.manual_seed(0)
    again = model(**batch)
    assert torch.equal(first.loss, again.loss) and torch.equal(
        first.number_predictions, again.number_predictions
    )
    hooked = [module for module in model.language_model.modules() if module._forward_hooks]
    assert hooked == [model.get_decoder()]
    model.eval()
    with torch.no_grad():
        plain = model(**batch)
        asked = model(**batch, output_hidden_states=[-1])
    assert plain.hidden_states is None
    assert torch.equal(plain.number_predictions, model.predict_numbers(asked.hidden_states[-1]))
    assert torch.equal(plain.number_predictions, asked.number_predictions) and torch.equal(
        plain.loss, asked.loss
    )


def test_output_flags_follow_either_config_and_an_explicit_false():
    # A stock composite model (LLaVA-NeXT) returns what its decoder's `text_config` asks for; this model also reads
    # its own config. The decoder's config gave the attentions but not the hidden states (asked as False), and an
    # explicit `output_attentions=False` still returned them. Now both flags: the argument, else either config.
    model = tiny_model("llama")
    model.set_attn_implementation("eager")
    ids, values = number_batch()
    layers = model.config.text_config.num_hidden_layers
    with torch.no_grad():
        for where in (model.config.text_config, model.config):
            where.output_hidden_states = where.output_attentions = True
            out = model(input_ids=ids, number_values=values)
            assert len(out.hidden_states) == layers + 1 and len(out.attentions) == layers, where.model_type
            off = model(
                input_ids=ids, number_values=values, output_hidden_states=False, output_attentions=False
            )
            assert off.hidden_states is None and off.attentions is None, where.model_type
            assert torch.equal(off.number_predictions, out.number_predictions)
            assert torch.equal(out.number_predictions, model.predict_numbers(out.hidden_states[-1]))
            where.output_hidden_states = where.output_attentions = False


def test_a_decoder_replaced_after_the_first_forward_is_hooked_in_its_place(base):
    # The hook was checked once per wrapped LM: a decoder put in the old one's place made the next forward raise
    # RuntimeError ("the hook on the wrapped LM's decoder caught no last_hidden_state"), and the old decoder kept the
    # hook. Now the forward sees the new decoder, hooks and checks it, and takes the hook off the old one.
    from transformers import AutoModel

    model = tiny_model(base)
    ids, values = number_batch()
    with torch.no_grad():
        model(input_ids=ids, number_values=values)
    old = model.get_decoder()
    name = next(name for name, module in model.language_model.named_children() if module is old)
    torch.manual_seed(1)
    new = AutoModel.from_config(model.config.text_config).eval()
    setattr(model.language_model, name, new)
    with torch.no_grad():
        plain = model(input_ids=ids, number_values=values)
        assert not old._forward_hooks
        assert [module for module in model.language_model.modules() if module._forward_hooks] == [new]
        asked = model(input_ids=ids, number_values=values, output_hidden_states=[-1])
    assert torch.equal(plain.number_predictions, model.predict_numbers(asked.hidden_states[-1]))


def test_exact_waypoint_hit_has_finite_gradient():
    model = tiny_model("llama").train()
    ids, _ = number_batch(batch=1, positions=((4, 6),))
    with torch.no_grad():
        pred = model(
            input_ids=ids, number_values=torch.where(ids == NUMBER_TOKEN_ID, 0.0, float("nan"))
        ).number_predictions
    values = torch.full(ids.shape, float("nan"))
    values[0, 4], values[0, 6] = pred[0, 3], pred[0, 5]  # the targets equal the predictions exactly
    pair_ids = torch.where(ids == NUMBER_TOKEN_ID, 0, -1)
    # The embedding of the values is the same as what produced `pred` only up to the pair input: recompute.
    out = model(input_ids=ids, number_values=values, number_pair_ids=pair_ids, labels=ids)
    out.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_nan_elsewhere_never_leaks(base):
    model = tiny_model(base)  # eval: no dropout, so the two forwards are comparable bit for bit
    ids, values = number_batch()
    clean = torch.where(ids == NUMBER_TOKEN_ID, values, torch.zeros_like(values))
    out_nan = model(input_ids=ids, number_values=values, labels=ids)
    out_zero = model(input_ids=ids, number_values=clean, labels=ids)
    torch.testing.assert_close(out_nan.logits, out_zero.logits, rtol=0, atol=0)
    assert torch.isfinite(out_nan.number_predictions).all() and torch.isfinite(out_nan.loss)
    out_nan.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("mode", MODES)
def test_each_mode_uses_the_number_path_as_specified(mode):
    model = tiny_model("llama", number_mode=mode)
    ids, values = number_batch()
    mask = ids == NUMBER_TOKEN_ID
    word = model.get_input_embeddings()(ids)
    embeds = model.embed_inputs(ids, values)
    if mode in ("drivecode", "variant2"):
        torch.testing.assert_close(embeds[mask], model.number_projector(values[mask]))
    elif mode == "xval":
        torch.testing.assert_close(embeds[mask], word[mask] * values[mask].unsqueeze(-1))
    else:  # text, variant: the plain token embedding, the value does not enter
        torch.testing.assert_close(embeds, word)
        torch.testing.assert_close(model.embed_inputs(ids, values * 10), word)
    out = model(input_ids=ids, number_values=values, labels=ids)
    if mode in ("drivecode", "xval", "variant"):
        assert out.number_predictions is not None and out.number_loss.item() > 0
        assert out.loss.item() == pytest.approx(out.lm_loss.item() + out.number_loss.item(), rel=1e-6)
    else:
        assert out.number_predictions is None
        assert out.number_loss.item() == 0.0 and out.loss.item() == out.lm_loss.item()


def test_text_mode_is_the_base_lm():
    model = tiny_model("llama", number_mode="text")
    ids, _ = number_batch()
    torch.testing.assert_close(model(input_ids=ids).logits, model.language_model(input_ids=ids).logits)


@pytest.mark.parametrize("base_name", ["llama", "gpt2"])
def test_eager_and_sdpa_agree(base_name):
    ids, values = number_batch()
    outs = []
    for impl in ("eager", "sdpa"):
        torch.manual_seed(0)
        config = DriveCodeConfig(text_config=TINY_TEXT_CONFIGS[base_name], number_token_id=NUMBER_TOKEN_ID)
        model = DriveCodeForCausalLM._from_config(config, attn_implementation=impl).eval()
        assert model.language_model.config._attn_implementation == impl
        outs.append(model(input_ids=ids, number_values=values, attention_mask=torch.ones_like(ids)))
    torch.testing.assert_close(outs[0].logits, outs[1].logits, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(outs[0].number_predictions, outs[1].number_predictions, rtol=1e-4, atol=1e-5)


def test_gradient_checkpointing_matches_plain_backward(base):
    ids, values = number_batch()
    grads = []
    for checkpointing in (False, True):
        model = tiny_model(
            base,
            text_overrides={"attn_pdrop": 0.0, "resid_pdrop": 0.0, "embd_pdrop": 0.0}
            if base == "gpt2"
            else {},
        ).train()
        if checkpointing:
            model.activation_checkpointing_enable()
            assert model.language_model.is_activation_checkpointing
        model(input_ids=ids, number_values=values, labels=ids).loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1])


def test_gradient_checkpointing_is_refused_where_the_wrapped_lm_refuses_it():
    # DriveCode said supports_gradient_checkpointing=True whatever it wrapped: JetMoe's LM says False (and refuses,
    # `JetMoeForCausalLM does not support activation checkpointing`), yet wrapped, its layers were checkpointed
    # without a word. Now the flag is the wrapped LM's and the call names it.
    from transformers import AutoConfig

    text_config = AutoConfig.for_model(
        "jetmoe", vocab_size=VOCAB, hidden_size=32, num_hidden_layers=2, num_key_value_heads=2, kv_channels=8,
        intermediate_size=64, num_local_experts=2, num_experts_per_tok=1,
    )  # fmt: skip
    model = DriveCodeForCausalLM(
        DriveCodeConfig(text_config=text_config.to_dict(), number_token_id=NUMBER_TOKEN_ID)
    )
    assert model.supports_gradient_checkpointing is False
    with pytest.raises(ValueError, match="not supported by the wrapped JetMoeForCausalLM"):
        model.activation_checkpointing_enable()
    with pytest.raises(ValueError, match="not supported by the wrapped JetMoeForCausalLM"):
        with pytest.warns(FutureWarning, match="gradient_checkpointing_enable` is deprecated"):
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    assert not model.is_activation_checkpointing
    assert not any(getattr(module, "gradient_checkpointing", False) for module in model.modules())
    assert tiny_model("llama").supports_gradient_checkpointing is True


def test_bf16_autocast_keeps_number_path_fp32():
    model = tiny_model("llama").train()
    ids, values = number_batch()
    seen = {}
    model.number_projector.register_forward_hook(lambda m, i, o: seen.update(proj=o.dtype) and None)
    model.number_head.register_forward_hook(lambda m, i, o: seen.update(head=o.dtype) and None)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(input_ids=ids, number_values=values, labels=ids)
    assert seen == {"proj": torch.float32, "head": torch.float32}
    assert out.number_predictions.dtype == torch.float32 and out.logits.dtype == torch.bfloat16
    out.loss.backward()
    assert model.number_head.linear_2.weight.grad.dtype == torch.float32


def test_xval_scales_in_fp32_in_a_bf16_model():
    # Before, the value was cast to the embeddings' bf16 before the multiply (8 bits: 20.97 became 21.0), so 20.97
    # and 21.0 gave the same embedding; now the product is taken in fp32 and cast after, as the projector's path.
    ids = torch.tensor([[5, NUMBER_TOKEN_ID, 6, NUMBER_TOKEN_ID]])
    values = torch.tensor([[float("nan"), 20.97, float("nan"), 21.0]])
    for dtype in (torch.float32, torch.bfloat16):
        model = tiny_model("llama", number_mode="xval").to(dtype)
        word = model.get_input_embeddings().weight[NUMBER_TOKEN_ID].detach()
        embeds = model.embed_inputs(ids, values).detach()
        for position, value in ((1, 20.97), (3, 21.0)):  # (fp32: the same product as before, bit for bit)
            assert torch.equal(embeds[0, position], (word.float() * torch.tensor(value)).to(dtype))
        assert torch.equal(
            embeds[0, 0], model.get_input_embeddings().weight[5].detach()
        )  # (a word: as it is)
    assert not torch.equal(embeds[0, 1], embeds[0, 3])  # (bf16)


def test_bf16_load_keeps_number_path_fp32(tmp_path):
    tiny_model("llama").save_pretrained(tmp_path)
    model = DriveCodeForCausalLM.from_pretrained(tmp_path, dtype=torch.bfloat16)
    assert model.language_model.model.embed_tokens.weight.dtype == torch.bfloat16
    assert model.number_projector.linear_1.weight.dtype == torch.float32
    assert model.number_head.linear_1.weight.dtype == torch.float32
    ids, values = number_batch()
    assert model(input_ids=ids, number_values=values).number_predictions.dtype == torch.float32


@pytest.mark.parametrize("cast", ["to_bf16", "half", "to_device_and_dtype"])
def test_a_cast_after_loading_keeps_the_number_paths_fp32_values(cast):
    # Before, `.to(bf16)` / `.half()` cast the number path and then back to fp32: its dtype was fp32 but its values
    # were rounded to bf16's 8 bits (5 of its 10 tensors changed, by up to 7e-3), unlike `from_pretrained(dtype=)`.
    model = tiny_model("llama")
    with torch.no_grad():
        model.number_head.linear_1.bias.normal_()  # (the initial zero biases and LayerNorm ones round to themselves)
    before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("number_")}
    casts = {
        "to_bf16": lambda m: m.to(torch.bfloat16),
        "half": lambda m: m.half(),
        "to_device_and_dtype": lambda m: m.to("cpu", torch.bfloat16),
    }
    cast_model = casts[cast](model)
    assert cast_model is model
    assert model.language_model.model.embed_tokens.weight.dtype != torch.float32
    after = model.state_dict()
    for key, tensor in before.items():
        assert after[key].dtype == torch.float32 and torch.equal(after[key], tensor), key
    ids, values = number_batch()
    with torch.no_grad():
        assert model(input_ids=ids, number_values=values).number_predictions.dtype == torch.float32
    model.number_head.half()  # a number path cast on its own is brought back to fp32 by the next cast
    model.to(torch.bfloat16)
    assert model.number_head.linear_1.weight.dtype == torch.float32


# ---------------------------------------------------------------------------------------------------------------
# Config validation
def test_config_round_trip_and_validation():
    config = DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["gpt2"], number_token_id=99, number_mode="xval")
    again = DriveCodeConfig.from_dict(config.to_dict())
    assert (
        again.number_mode == "xval"
        and again.text_config.model_type == "gpt2"
        and again.text_config.n_embd == 32
    )
    with pytest.raises(ValueError, match="number_mode='digits'"):
        DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["llama"], number_mode="digits")
    with pytest.raises(ValueError, match="number_token_id=100 is outside the vocabulary.*vocab_size=100"):
        DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["llama"], number_token_id=100)
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="number_loss_weight must be a finite number >= 0"):
            DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["llama"], number_loss_weight=bad)


@pytest.mark.parametrize("base", ["llama", "gpt2"])
def test_config_max_position_embeddings_is_the_wrapped_lms_and_is_never_saved_at_the_top(base, tmp_path):
    # Stock generate caps its default length and MaxLengthCriteria warns at the top-level
    # `config.max_position_embeddings`: the wrapper's is the wrapped LM's (GPT-2's through its `n_positions` alias),
    # read and set there, as on the LM's own config, and never stored (so never saved) on the wrapper's config.
    import json

    model = tiny_model(base)
    config = model.config
    assert config.max_position_embeddings == model.language_model.config.max_position_embeddings == 256
    assert "max_position_embeddings" not in config.to_dict()
    assert "max_position_embeddings" not in json.loads(config.to_json_string(use_diff=False))
    config.save_pretrained(tmp_path)
    assert "max_position_embeddings" not in json.loads((tmp_path / "config.json").read_text())
    again = DriveCodeConfig.from_pretrained(tmp_path)
    assert again.max_position_embeddings == 256 and again.to_diff_dict() == config.to_diff_dict()
    assert DriveCodeConfig.from_dict(config.to_dict()).max_position_embeddings == 256
    overridden = DriveCodeConfig.from_pretrained(tmp_path, max_position_embeddings=128)
    built = DriveCodeConfig(text_config=TINY_TEXT_CONFIGS[base], max_position_embeddings=128)
    for changed in (overridden, built):
        assert changed.text_config.max_position_embeddings == 128 and "max_position_embeddings" not in vars(
            changed
        )
    config.max_position_embeddings = 200
    assert (
        model.language_model.config.max_position_embeddings == 200
        and "max_position_embeddings" not in vars(config)
    )
    if (
        base == "llama"
    ):  # (a load-time override was a TypeError of the model's __init__; a stock Llama takes it)
        model.config.max_position_embeddings = 256
        model.save_pretrained(tmp_path / "model")
        loaded = DriveCodeForCausalLM.from_pretrained(tmp_path / "model", max_position_embeddings=128)
        assert loaded.language_model.config.max_position_embeddings == 128
    # A wrapped LM without the field: none here either, as on its own config.
    mamba = DriveCodeConfig(
        text_config=dict(
            model_type="mamba", vocab_size=100, hidden_size=16, state_size=4, num_hidden_layers=1
        )
    )
    assert not hasattr(mamba.text_config, "max_position_embeddings") and not hasattr(
        mamba, "max_position_embeddings"
    )


def test_config_checks_hold_for_overrides_assignments_and_saves(tmp_path):
    # As transformers' own (`@strict`) configs: a value set after `__init__` is checked too, so that a folder
    # never saves with a config that cannot load, and a load-time override never reaches the forward unchecked.
    from huggingface_hub.errors import (
        StrictDataclassClassValidationError,
        StrictDataclassFieldValidationError,
    )

    config = DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["llama"], number_token_id=99, number_loss_weight=1)
    config.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="number_mode='xVal'"):
        DriveCodeConfig.from_pretrained(tmp_path, number_mode="xVal")
    with pytest.raises(ValueError, match="number_token_id=500 is outside the vocabulary"):
        DriveCodeConfig.from_pretrained(tmp_path, number_token_id=500)
    assert DriveCodeConfig.from_pretrained(tmp_path, number_mode="xval").number_mode == "xval"
    with pytest.raises(StrictDataclassFieldValidationError, match="number_token_id"):
        config.number_token_id = "99"
    config.number_mode = "xVal"
    with pytest.raises(StrictDataclassClassValidationError, match="number_mode='xVal'"):
        config.save_pretrained(tmp_path / "bad")
    with pytest.raises(ValueError, match="number_mode='xVal'"):  # nor does a model build on it
        DriveCodeForCausalLM(config)


def test_missing_text_config_is_tiny_not_full_size():
    config = DriveCodeConfig()
    assert config.text_config.model_type == "llama"
    assert config.text_config.hidden_size <= 64 and config.text_config.num_hidden_layers <= 2


# ---------------------------------------------------------------------------------------------------------------
# Bad input
def test_resize_that_would_cut_the_number_token_is_refused_before_anything_changes():
    # It cut the embeddings (and set vocab_size below number_token_id); only a later save refused, naming the config.
    model = tiny_model()
    weight = model.get_input_embeddings().weight.detach().clone()
    for size, pad in ((NUMBER_TOKEN_ID, None), (NUMBER_TOKEN_ID - 20, None), (NUMBER_TOKEN_ID - 3, 2)):
        with pytest.raises(
            ValueError, match=rf"resize_token_embeddings\({size}\).*cut number_token_id={NUMBER_TOKEN_ID}"
        ):
            model.resize_token_embeddings(size, pad_to_multiple_of=pad)
    assert torch.equal(model.get_input_embeddings().weight, weight)
    assert model.config.text_config.vocab_size == NUMBER_TOKEN_ID + 1
    # Padding rounds up: a size below the id that pads past it is fine, as is the id's own minimum.
    assert model.resize_token_embeddings(NUMBER_TOKEN_ID, pad_to_multiple_of=8).num_embeddings == 104
    assert model.resize_token_embeddings(NUMBER_TOKEN_ID + 1).num_embeddings == NUMBER_TOKEN_ID + 1
    assert model.resize_token_embeddings() is model.get_input_embeddings()


def test_number_values_shape_mismatch_names_both_shapes():
    model = tiny_model("llama")
    ids, values = number_batch()
    with pytest.raises(ValueError, match=r"number_values \(2, 11\) and input_ids \(2, 12\)"):
        model(input_ids=ids, number_values=values[:, :-1])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_number_names_row_and_position(bad):
    model = tiny_model("llama")
    ids, values = number_batch()
    values[1, 7] = bad
    with pytest.raises(ValueError, match=r"number_values\[1, 7\] = .*finite"):
        model(input_ids=ids, number_values=values)


@pytest.mark.parametrize("mode", ["drivecode", "xval", "variant2"])
def test_number_token_without_values_names_position(mode):
    model = tiny_model("llama", number_mode=mode)
    ids, _ = number_batch()
    with pytest.raises(ValueError, match=r"row 0, position 3.*number_values is None"):
        model(input_ids=ids)


@pytest.mark.parametrize("mode", ["drivecode", "xval", "variant", "variant2"])
def test_number_values_without_a_number_token_id_are_refused(mode):
    """A config without `number_token_id` finds no `<number_token>`: the processor's values were dropped in silence
    (the values never entered, the number loss was 0) and the model trained as text. Now refused, with inputs_embeds
    too; the text mode, which reads no value, still ignores them."""
    torch.manual_seed(0)
    model = DriveCodeForCausalLM(
        DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["llama"], number_mode=mode)
    ).eval()
    ids, values = number_batch()
    with pytest.raises(ValueError, match=r"number_values were given but config.number_token_id is None"):
        model(input_ids=ids, number_values=values, labels=ids)
    with pytest.raises(ValueError, match=r"config.number_token_id is None"):
        model.embed_inputs(ids, values)
    if mode == "variant":  # (the modes that embed a value refuse inputs_embeds with values already)
        with pytest.raises(ValueError, match=r"config.number_token_id is None"):
            model(inputs_embeds=model.get_input_embeddings()(ids), number_values=values, labels=ids)
    assert model(input_ids=ids).logits.shape[:2] == ids.shape  # no values, no number path: as before
    text = DriveCodeForCausalLM(DriveCodeConfig(text_config=TINY_TEXT_CONFIGS["llama"], number_mode="text"))
    assert text(input_ids=ids, number_values=values, labels=ids).number_loss.item() == 0.0


def test_modes_without_value_input_accept_missing_values():
    ids, _ = number_batch()
    for mode in ("text", "variant"):
        assert tiny_model("llama", number_mode=mode)(input_ids=ids).logits.shape[:2] == ids.shape


def test_return_dict_false_gives_tuple_with_loss_first():
    model = tiny_model("llama")
    ids, values = number_batch()
    out = model(input_ids=ids, number_values=values, labels=ids, return_dict=False)
    assert isinstance(out, tuple)
    torch.testing.assert_close(out[0], model(input_ids=ids, number_values=values, labels=ids).loss)


def test_config_use_cache_is_honoured_as_transformers_composite_models_honour_it():
    # `Trainer` sets `model.config.use_cache = TrainingArguments.use_cache` (False by default) and training recipes
    # set it by hand; transformers' composite models (LLaVA-NeXT: `merge_with_config_defaults`) read it at the top
    # level. The wrapper ignored it: every forward built a cache. (A saved folder drops it on loading, as
    # transformers drops every generation parameter of a config that does not declare it: LLaVA-NeXT's too.)
    model = tiny_model("llama")
    ids, values = number_batch()
    assert (
        model(input_ids=ids, number_values=values).cache is not None
    )  # (unset: the wrapped LM's own default)
    model.config.use_cache = False
    assert model(input_ids=ids, number_values=values).cache is None
    assert model(input_ids=ids, number_values=values, use_cache=True).cache is not None  # (the argument wins)
    prompt = {
        "input_ids": ids[:1, :5],
        "number_values": values[:1, :5],
        "max_new_tokens": 4,
        "do_sample": False,
    }
    without = model.generate(**prompt)
    model.config.use_cache = True
    assert torch.equal(without, model.generate(**prompt))  # (generate passes its own `use_cache`)


def test_set_decoder_replaces_the_decoder_and_keeps_the_lm_head(base):
    # The stock `set_decoder` set `language_model`, the whole wrapped LM, to the bare decoder: the head was lost and
    # the next forward raised AttributeError ('BaseModelOutputWithPast' object has no attribute 'logits'). Now the
    # decoder takes the old one's place in the LM (transformers' own `set_decoder` is a no-op for Llama and GPT-2).
    import copy

    model = tiny_model(base)
    ids, values = number_batch()
    head, kind = model.get_output_embeddings(), type(model.language_model)
    new = copy.deepcopy(model.get_decoder())
    with torch.no_grad():
        for layer in new.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.mul_(2)
    model.set_decoder(new)
    assert type(model.language_model) is kind and model.get_output_embeddings() is head
    assert model.get_decoder() is new
    with torch.no_grad():
        out = model(input_ids=ids, number_values=values)
        asked = model(input_ids=ids, number_values=values, output_hidden_states=[-1])
    assert out.logits.shape == (*ids.shape, model.config.text_config.vocab_size)
    assert torch.equal(out.number_predictions, model.predict_numbers(asked.hidden_states[-1]))
    assert torch.equal(
        asked.hidden_states[-1], new(inputs_embeds=model.embed_inputs(ids, values)).last_hidden_state
    )
