"""DriveCode model: any decoder LM plus a number projector (numbers in) and a number head (numbers out).

Owns the number path of the paper (eqs. 2-8): `DriveCodeNumberProjector`, `DriveCodeNumberHead`, the
embedding swap at `<number_token>` positions, the joint loss, and number-aware generation. It does not own
text: finding, normalising and formatting numbers belongs to `DriveCodeProcessor`.

Tensors that travel with `input_ids` (same shape, padded on the same side):
  * `number_values`  float, the value at every `<number_token>`, NaN elsewhere;
  * `number_pair_ids` long, -1 outside (x, y) waypoint pairs, else the pair's index within its row.

This file travels with every saved checkpoint (remote code): it imports only torch, transformers and its
sibling `configuration_drivecode`.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F
from transformers import AutoModelForCausalLM, CompileConfig, PreTrainedModel
from transformers import initialization as init
from transformers.activations import ACT2FN, GELUActivation
from transformers.cache_utils import Cache
from transformers.utils import ModelOutput, logging
from transformers.utils.deprecation import deprecate_kwarg

from .configuration_drivecode import DriveCodeConfig, text_embedding_size
from .generation_drivecode import (
    _LAST_HIDDEN_STATE_SINK,
    LAST_HIDDEN_STATE,
    DriveCodeGenerationMixin,
    _keep_last_hidden_state,
    drop_foreign_compiled_call,
    last_hidden_state_request,
    number_values_need_checks,
    step_number_values,
)
from .vision_drivecode import DriveCodeVisionModule, scatter_image_features

logger = logging.get_logger(__name__)
_CODE_DIR = os.path.dirname(os.path.abspath(__file__))  # the package's (or a remote-code cache's) code files


def _hub_code_file(repo_id: str, filename: str) -> str | None:
    """`filename` of the Hub repo `repo_id` (from the Hub cache, else downloaded), at the commit this remote code was
    loaded from, or None. transformers loads a repo's remote code into a module-cache folder named by that commit
    and fetches only the files the model imports, so the pipeline code of a model loaded by repo id
    (`AutoModelForCausalLM.from_pretrained("user/name", trust_remote_code=True)`) is in neither place."""
    revision = os.path.basename(_CODE_DIR)
    if not re.fullmatch(r"[0-9a-f]{40}", revision):
        return None  # not remote code from the Hub (the package, or a local folder's code)
    try:
        from huggingface_hub import hf_hub_download

        return hf_hub_download(repo_id, filename, revision=revision)
    # (not in that repo, offline and not cached, no access: the caller drops the entry, with a warning)
    except Exception:
        return None


IGNORE_INDEX = -100
# Largest |value| the number path takes (model space). Far above any driving quantity (the processor keeps
# written numbers to float32's exact range, 2^24); it keeps the pair loss's squares, the projector's output and
# the LM's norms finite in float32 (a 2e19 waypoint made the loss inf and an optimiser step still ran).
MAX_NUMBER_VALUE = 1e12


def _drop_stale_weights(folder: str, variant: str | None) -> None:
    """After a save into `folder`: remove the weights file of an earlier save that this one did not write. transformers
    5.27.1 removes an earlier save's shards only, so a sharded save over a single-file one left `model.safetensors`
    beside the new shards, and `from_pretrained` loads that file first: the earlier weights. A single-file save over a
    sharded one leaves the index of shards that it removed."""
    suffix = "" if variant is None else f".{variant}"
    single = os.path.join(folder, f"model{suffix}.safetensors")
    index = os.path.join(folder, f"model.safetensors.index{suffix}.json")
    if not (os.path.isfile(single) and os.path.isfile(index)):
        return
    try:
        with open(index, encoding="utf-8") as handle:
            shards = set(json.load(handle)["weight_map"].values())
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return  # (not an index this save wrote: it writes a readable one)
    if (
        shards
        and os.path.basename(single) not in shards
        and all(os.path.isfile(os.path.join(folder, shard)) for shard in shards)
    ):
        os.remove(single)  # this save is sharded (it writes its index; an earlier index's shards it removes)
    elif not all(os.path.isfile(os.path.join(folder, shard)) for shard in shards):
        os.remove(index)  # this save wrote the single file and removed the earlier save's shards


def _text_hidden_size(config: DriveCodeConfig) -> int:
    return text_embedding_size(config.text_config)


def _embedding_scale(embeddings: nn.Module) -> float:
    """The factor an embedding layer multiplies its looked-up rows by: Gemma's `scalar_embed_scale` (sqrt(d); the
    `embed_scale` buffer holds it too), XGLM's or BioGPT's float `embed_scale`; 1.0 for a plain `nn.Embedding`."""
    scale = getattr(embeddings, "scalar_embed_scale", None)
    if scale is None:
        scale = getattr(embeddings, "embed_scale", None)
    return float(scale) if isinstance(scale, (int, float)) and not isinstance(scale, bool) else 1.0


# The causal LMs of transformers 5.27.1 that keep no attention cache (a state-space `cache_params`, RWKV's `state`, or
# none at all), with what they are.
_NO_ATTENTION_CACHE_MODEL_TYPES = {
    "mamba": "a state-space model",
    "mamba2": "a state-space model",
    "falcon_mamba": "a state-space model",
    "rwkv": "a recurrent model",
    "openai-gpt": "an LM without a cache",
    "xlm": "an LM without a cache",
}


# The encoders of transformers 5.27.1 whose causal-LM class (`BertLMHeadModel`, `RobertaForCausalLM`, ...) attends
# causally only with `config.is_decoder=True`: without it, it only warns "add `is_decoder=True`" and attends to every
# position, the later ones too.
_CAUSAL_ONLY_AS_DECODER_MODEL_TYPES = frozenset(
    ("bert", "bert-generation", "big_bird", "camembert", "data2vec-text", "electra", "ernie", "megatron-bert",
     "rembert", "roberta", "roberta-prelayernorm", "roc_bert", "roformer", "xlm-roberta", "xlm-roberta-xl", "xmod")
)  # fmt: skip


def check_supported_base(text_config, where: str) -> None:
    """Refuses a base LM that computes another function from `inputs_embeds` than from `input_ids` (DriveCode feeds
    it `inputs_embeds`, numbers in place); `where` names the caller in the message."""
    multiplier = getattr(text_config, "embedding_multiplier", 1.0)
    if getattr(text_config, "model_type", None) == "falcon_h1" and multiplier != 1.0:
        # transformers 5.27.1's FalconH1Model scales only the embeddings it looks up itself (from input_ids),
        # and the number path gives the LM inputs_embeds: the wrapped model would compute another function.
        raise ValueError(
            f"{where}: a Falcon-H1 base with embedding_multiplier={multiplier} is not supported: "
            "Falcon-H1 applies it only to the embeddings of input_ids, and DriveCode feeds the LM inputs_embeds "
            "(numbers in place), so the multiplier would be lost. Use another base."
        )
    model_type = getattr(text_config, "model_type", None)
    if model_type in _CAUSAL_ONLY_AS_DECODER_MODEL_TYPES and not getattr(text_config, "is_decoder", True):
        # (AutoModelForCausalLM loads a BERT checkpoint as it was trained, is_decoder=False: the wrap went through and
        # every position saw the tokens after it, the very targets the LM loss trains it to predict)
        raise ValueError(
            f"{where}: a {model_type} base with is_decoder=False is not supported: its layers then attend to every "
            "position, the later ones too, so a causal LM would see the tokens it is trained to predict. Load it as a "
            "decoder, AutoModelForCausalLM.from_pretrained(path, is_decoder=True), as transformers recommends (for "
            '`drivecode train --base FOLDER`: "is_decoder": true in its config.json).'
        )
    if model_type in _NO_ATTENTION_CACHE_MODEL_TYPES:
        # (their outputs carry `cache_params`, `state` or nothing, neither `cache` nor `attentions`: the forward
        # raised AttributeError)
        raise ValueError(
            f"{where}: a {model_type} base ({_NO_ATTENTION_CACHE_MODEL_TYPES[model_type]}) is not supported: "
            "DriveCode's forward and its number-feeding generation use the LM's attention cache, which it has none "
            "of. Use an attention LM."
        )
    if model_type == "cpmant":
        # (its forward takes no inputs_embeds, and slices the cached prefix off the full input_ids itself: the wrap
        # went through and every forward raised AttributeError "'NoneType' object has no attribute 'dtype'")
        raise ValueError(
            f"{where}: a cpmant base is not supported: its forward takes input_ids only (no inputs_embeds), and "
            "DriveCode feeds the LM inputs_embeds (numbers in place). Use another base."
        )
    hash_layers = [
        i for i, kind in enumerate(getattr(text_config, "mlp_layer_types", None) or ()) if kind == "hash_moe"
    ]
    if hash_layers:
        # (DeepSeek-V4's hash router indexes a token -> experts table with input_ids, None from inputs_embeds:
        # the forward raised AttributeError "'NoneType' object has no attribute 'reshape'")
        raise ValueError(
            f"{where}: a {model_type} base with hash-routed MoE layers (mlp_layer_types 'hash_moe' at layers "
            f"{hash_layers}) is not supported: they choose their experts from input_ids, and DriveCode feeds the LM "
            "inputs_embeds (numbers in place), where a number has no token id. Use another base."
        )
    if model_type == "mvp" and getattr(text_config, "scale_embedding", False):
        # transformers 5.27.1's MvpDecoder multiplies by sqrt(d_model) only the embeddings it looks up from input_ids
        # (Pegasus and Marian scale inputs_embeds too; BlenderbotSmall's decoder scales neither).
        raise ValueError(
            f"{where}: an mvp base with scale_embedding=True is not supported: its decoder scales by sqrt(d_model) "
            "only the embeddings of input_ids, and DriveCode feeds the LM inputs_embeds (numbers in place), so every "
            "word embedding would lose that factor. Use another base."
        )
    per_layer = getattr(text_config, "hidden_size_per_layer_input", None)
    if per_layer:
        # Gemma-3n and Gemma-4 look up per-layer embeddings from input_ids; from inputs_embeds alone they find each
        # row in the vocabulary (a (batch, seq, vocab, d) comparison), and a number's embedding is in none.
        raise ValueError(
            f"{where}: a {text_config.model_type} base with per-layer embeddings "
            f"(hidden_size_per_layer_input={per_layer}) is not supported: it looks them up from input_ids, and "
            "DriveCode feeds the LM inputs_embeds (numbers in place), which it can match to no token. Use another "
            "base."
        )


def _submodule(module: nn.Module, names: tuple[str, ...]) -> nn.Module | None:
    """The submodule of `module` at the attribute path `names` (`("model", "language_model")`), None where there is
    none."""
    for name in names:
        module = module._modules.get(name)
        if module is None:
            return None
    return module


def _fp32_number_path(device_type: str) -> contextlib.AbstractContextManager:
    """Autocast off around the number path (kept in fp32), entered only when autocast is on: an idle
    `torch.autocast` context costs about as much as one of the path's small ops at every decode step."""
    if torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()


def _hidden_states_request(
    requested: bool | list[int] | None, last: bool | list[int] = LAST_HIDDEN_STATE
) -> bool | list[int]:
    """What to ask the wrapped LM for: what the caller asked for, plus the last hidden state (`last`: how this LM is
    asked for it, `last_hidden_state_request`).

    An index list selects layers in transformers' output capturing: the other layers' states are not kept, so a
    forward that returns no hidden states holds no layer's activations beyond the last (at a long prefill, one
    `(batch, seq, d)` tensor per layer). An LM with its own `output_hidden_states` handling reads a non-empty
    list as True and returns all of them, from which `_select_hidden_states` keeps the requested ones.
    """
    if requested is True or last is True:
        return True
    return sorted(set(requested or ()) | set(last))


def _select_hidden_states(hidden_states: tuple, requested: bool | list[int] | None) -> tuple | None:
    """The hidden states the caller asked for: all (`True`), none, or only the listed layer indices (others None).

    The wrapped LM was asked for these and the last one (`_hidden_states_request`), which the number head reads.
    """
    if not requested:
        return None
    if requested is True:
        return hidden_states
    kept = {index % len(hidden_states) for index in requested}
    return tuple(state if index in kept else None for index, state in enumerate(hidden_states))


def _random_state_kept(device: torch.device) -> contextlib.AbstractContextManager:
    """The random state of the CPU and of every device of `device`'s type restored on exit."""
    if device.type == "cpu":
        return torch.random.fork_rng(devices=[])
    count = getattr(torch, device.type).device_count()
    return torch.random.fork_rng(devices=list(range(count)), device_type=device.type)


def gelu_native(x: torch.Tensor) -> torch.Tensor:
    """The exact (erf) GELU, `F.gelu(x)`, computed on the CPU by ATen's own kernel rather than oneDNN's.

    For a contiguous float32 tensor on the CPU, `F.gelu` calls oneDNN, whose fixed cost per call (~5 us in a hot
    loop, ~20 us right after a decoder step, on this project's 2-core CPU) is several times ATen's kernel's at a
    decode step's size (~1 us hot; ~11 us after a decoder step with the views below). oneDNN takes
    contiguous tensors only (checked against torch 2.13), so a contiguous `x` goes in as a transposed two-row view
    of itself and comes back in its own shape. The values are GELU's; ATen's kernel and oneDNN's may differ in the
    last bit. Anywhere else (an accelerator, a compiled graph, an odd number of elements, or fewer than 4) it is
    `F.gelu(x)`. The decode loop uses it (`as_function`); training keeps `F.gelu`.
    """
    # (A non-contiguous tensor gets ATen's kernel already.)
    if (
        x.device.type != "cpu"
        or not x.is_contiguous()
        or x.numel() % 2
        or x.numel() < 4
        or torch.compiler.is_compiling()
    ):
        return F.gelu(x)
    return F.gelu(x.view(2, -1).mT).mT.reshape(x.shape)


def _flattens(x: torch.Tensor) -> bool:
    """Whether `F.linear` runs on `x` as one `addmm` over its flattened rows (a contiguous 3-D input, in torch 2.13's
    `linear`): the number path's modules then flatten once, the same kernel on the same rows, instead of a view in
    and out around each linear (and a backward node each)."""
    return x.dim() == 3 and x.is_contiguous()


class DriveCodeNumberProjector(nn.Module):
    """`g_phi`: R -> R^d, Linear(1, d) -> GELU -> Linear(d, d) (paper eq. 3).

    Initialised as random features (`config.number_projector_init_std`): the value then changes the direction
    of its embedding, not only its length, which the LM's pre-norm (RMSNorm / LayerNorm) would normalise away.
    """

    def __init__(self, config: DriveCodeConfig):
        super().__init__()
        hidden_size = _text_hidden_size(config)
        # fp32 whatever the default dtype at construction (`_keep_in_fp32_modules_strict` only acts on loading).
        self.linear_1 = nn.Linear(1, hidden_size, dtype=torch.float32)
        self.act = ACT2FN[config.number_hidden_act]
        self.linear_2 = nn.Linear(hidden_size, hidden_size, dtype=torch.float32)

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        # values: (...,) -> (..., 1) -> (..., d)
        hidden = values.unsqueeze(-1).to(self.linear_1.weight.dtype)
        if _flattens(hidden):
            rows = self.linear_2(self.act(self.linear_1(hidden.view(-1, 1))))
            return rows.view(*hidden.shape[:-1], -1)
        return self.linear_2(self.act(self.linear_1(hidden)))

    def as_function(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """`forward` as one function of this module's weights, bound now: the same ops without the four module calls
        and the attribute lookups, and the exact GELU by `gelu_native` (the same values up to the last bit). For the
        decode loop, and only for a module `_runs_as_built` (no hook, wrapper or replaced layer that the module calls
        would run)."""
        weight_1, bias_1 = self.linear_1.weight, self.linear_1.bias
        weight_2, bias_2 = self.linear_2.weight, self.linear_2.bias
        act = _activation_function(self.act)
        dtype = weight_1.dtype

        def projector(values: torch.Tensor) -> torch.Tensor:
            hidden = values.unsqueeze(-1)
            # (`to` only where it casts: in the same dtype it returns `hidden` itself, one call and op later)
            if hidden.dtype != dtype:
                hidden = hidden.to(dtype)
            return F.linear(act(F.linear(hidden, weight_1, bias_1)), weight_2, bias_2)

        return projector


class DriveCodeNumberHead(nn.Module):
    """`r_psi`: R^d -> R, Linear(d, d/2) -> LayerNorm -> GELU -> Linear(d/2, 1) (paper § Number head)."""

    def __init__(self, config: DriveCodeConfig):
        super().__init__()
        hidden_size = _text_hidden_size(config)
        self.linear_1 = nn.Linear(hidden_size, hidden_size // 2, dtype=torch.float32)
        self.norm = nn.LayerNorm(hidden_size // 2, eps=config.number_head_layer_norm_eps, dtype=torch.float32)
        self.act = ACT2FN[config.number_hidden_act]
        self.linear_2 = nn.Linear(hidden_size // 2, 1, dtype=torch.float32)

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        # hidden_states: (..., d) -> (..., 1) -> (...,)
        hidden = hidden_states.to(self.linear_1.weight.dtype)
        if _flattens(hidden):
            rows = self.linear_2(self.act(self.norm(self.linear_1(hidden.view(-1, hidden.shape[-1])))))
            return rows.view(hidden.shape[:-1])
        return self.linear_2(self.act(self.norm(self.linear_1(hidden)))).squeeze(-1)

    def as_function(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """`forward` as one function of this module's weights, bound now (see `DriveCodeNumberProjector.as_function`)."""
        weight_1, bias_1 = self.linear_1.weight, self.linear_1.bias
        norm_shape, norm_weight, norm_bias, norm_eps = (
            self.norm.normalized_shape,
            self.norm.weight,
            self.norm.bias,
            self.norm.eps,
        )
        weight_2, bias_2 = self.linear_2.weight, self.linear_2.bias
        act = _activation_function(self.act)
        dtype = weight_1.dtype

        def head(hidden_states: torch.Tensor) -> torch.Tensor:
            if hidden_states.dtype != dtype:  # (a half-precision LM's state; see the projector's)
                hidden_states = hidden_states.to(dtype)
            hidden = F.linear(hidden_states, weight_1, bias_1)
            hidden = torch.layer_norm(hidden, norm_shape, norm_weight, norm_bias, norm_eps)
            return F.linear(act(hidden), weight_2, bias_2).squeeze(-1)

        return head


def _activation_function(act: nn.Module):
    """`gelu_native` for transformers' exact GELU (`ACT2FN["gelu"]`), or the module itself for any other activation."""
    return gelu_native if type(act) is GELUActivation and act.act is F.gelu else act


# The layer classes whose functional ops `as_function` uses (its activation, of any class, is called as a
# module unless it is the exact GELU). `_runs_as_built` reads torch's hook registries (attributes of
# `nn.Module`, checked against torch 2.13): a hook, a replaced `forward` (accelerate's device hooks), a PEFT wrapper
# or layer, a quantised or parametrised layer all make the module calls do something else, and the decode loop
# then calls the modules.
_AS_BUILT_LAYERS = (nn.Linear, nn.LayerNorm)


def _runs_as_built(module: nn.Module) -> bool:
    """Whether calling `module` (a number head or projector) runs exactly its `as_function()`."""
    from torch.nn.modules import module as torch_module

    if type(module) not in (DriveCodeNumberHead, DriveCodeNumberProjector):
        return False
    if torch_module._global_forward_hooks or torch_module._global_forward_pre_hooks:
        return False
    for name, child in [("", module), *module.named_children()]:
        if name not in ("", "act") and type(child) not in _AS_BUILT_LAYERS:
            return False
        if child._forward_hooks or child._forward_pre_hooks or "forward" in vars(child):
            return False
    return True


def _keep_fp32(fn: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
    """`fn` (an `nn.Module._apply` conversion) that leaves an fp32 tensor's values and dtype as they are and only
    moves it to the device `fn` would (a tensor `fn` keeps in fp32, and any other, is `fn`'s)."""

    def apply(tensor: torch.Tensor) -> torch.Tensor:
        applied = fn(tensor)
        if tensor.dtype == torch.float32 and applied.is_floating_point() and applied.dtype != torch.float32:
            return tensor.to(device=applied.device)
        return applied

    return apply


def missing_number_path(missing_keys) -> list[str]:
    """The number projector's and head's weights among a load's `missing_keys`."""
    return sorted(key for key in missing_keys if key.split(".")[0] in ("number_projector", "number_head"))


def count_loss_items(
    labels: torch.LongTensor, number_pair_ids: torch.LongTensor | None, number_token_id: int | None
) -> dict[str, torch.Tensor]:
    """The counts the joint loss's means divide by in a batch: LM target `tokens` (after the shift), `scalars`
    (number targets outside pairs) and `pairs` (distinct (row, pair id) targets). Sums over batches give a
    window's `loss_denominators`."""
    targets = labels[:, 1:]  # (batch, seq-1): what position t-1 predicts
    is_number = (
        targets == number_token_id if number_token_id is not None else torch.zeros_like(targets).bool()
    )
    counts = {"tokens": (targets != IGNORE_INDEX).sum()}
    if number_pair_ids is None:
        counts.update(scalars=is_number.sum(), pairs=targets.new_zeros(()))
        return counts
    pair_ids = number_pair_ids[:, 1:].to(targets.device)
    counts["scalars"] = (is_number & (pair_ids < 0)).sum()
    # The pairs as `compute_number_loss` counts them, without a host sync (a pair index out of the row's range is
    # not counted here: the forward's check names it).
    in_pair = is_number & (pair_ids >= 0) & (pair_ids < pair_ids.shape[1])
    counts["pairs"] = (_pair_slots(in_pair, pair_ids)[1] > 0).sum()
    return counts


def _mean(total: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """`total / max(count, 1)` for a loss's sum and its count. An integer count is cast to `total`'s dtype first, as
    the division would cast it (the same value), so that the division's backward has no cast of its own."""
    count = count.clamp(min=1)
    return total / (count if count.is_floating_point() else count.to(total.dtype))


def _weighted(weight: float, term: torch.Tensor) -> torch.Tensor:
    """`weight * term`; `term` itself at weight 1 (the same values and gradient, without the op and its backward)."""
    return term if weight == 1 else weight * term


def _pair_slots(
    is_pair: torch.BoolTensor, pair_ids: torch.LongTensor
) -> tuple[torch.LongTensor, torch.LongTensor]:
    """One slot per (row, pair index), `row * width + pair index` (a pair's index is below its row's width):
    each position's slot `(batch * width,)` (0 where `is_pair` is False) and each slot's member count."""
    batch, width = pair_ids.shape
    rows = torch.arange(batch, device=pair_ids.device).unsqueeze(-1)  # (batch, 1)
    slots = torch.where(is_pair, rows * width + pair_ids, 0).reshape(-1)
    members = torch.zeros(batch * width, dtype=torch.long, device=slots.device).index_add(
        0, slots, is_pair.reshape(-1).long()
    )
    return slots, members


@dataclass
class DriveCodeCausalLMOutputWithPast(ModelOutput):
    r"""
    loss (`torch.FloatTensor` of shape `()`, *optional*, returned when `labels` is given):
        `lm_loss + config.number_loss_weight * number_loss`.
    lm_loss (`torch.FloatTensor` of shape `()`, *optional*):
        Mean next-token cross-entropy over the positions whose label is not -100.
    number_loss (`torch.FloatTensor` of shape `()`, *optional*):
        Unweighted number loss: mean L1 over scalar targets + `waypoint_loss_weight` x mean non-squared L2
        over (x, y) pairs. Exactly 0 when no target token is `<number_token>`.
    logits (`torch.FloatTensor` of shape `(batch_size, sequence_length, vocab_size)`):
        LM-head scores.
    number_predictions (`torch.FloatTensor` of shape `(batch_size, sequence_length)`, *optional*):
        The number head's value at every position: the number that the *next* token would carry if it is
        `<number_token>`. `None` in modes without a number head (`text`, `variant2`).
    cache (`Cache`, *optional*):
        The key/value cache, as returned by the wrapped LM.
    hidden_states (`tuple(torch.FloatTensor)`, *optional*):
        Hidden states of the wrapped LM when `output_hidden_states=True`.
    attentions (`tuple(torch.FloatTensor)`, *optional*):
        Attention weights of the wrapped LM when `output_attentions=True`.
    """

    loss: torch.FloatTensor | None = None
    lm_loss: torch.FloatTensor | None = None
    number_loss: torch.FloatTensor | None = None
    logits: torch.FloatTensor | None = None
    number_predictions: torch.FloatTensor | None = None
    cache: Cache | None = None
    hidden_states: tuple[torch.FloatTensor, ...] | None = None
    attentions: tuple[torch.FloatTensor, ...] | None = None


class DriveCodePreTrainedModel(PreTrainedModel):
    config: DriveCodeConfig
    config_class = DriveCodeConfig
    base_model_prefix = "language_model"
    input_modalities = ("text",)
    supports_gradient_checkpointing = True
    _supports_flash_attn = True
    _supports_sdpa = True
    _supports_flex_attn = True
    _supports_attention_backend = True
    # The forward is graph-safe (no data-dependent branch once `number_values_need_checks()` is off); each
    # instance narrows this to what its wrapped model (and vision tower) can do, see `post_init`.
    _can_compile_fullgraph = True
    # The number path is tiny and numerically sensitive: keep it in fp32 whatever dtype the LM is loaded in.
    _keep_in_fp32_modules_strict = ["number_projector", "number_head"]
    # No tie of its own: the wrapped model ties its head (its own `_tied_weights_keys`). A dict, not None, so that
    # PEFT collects the wrapped model's mapping (with `config.tie_word_embeddings`, mirrored from it).
    _tied_weights_keys: dict[str, str] = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # transformers 5.27.1's `prepare_inputs_for_generation` calls `inspect.signature(self.forward)` at every
        # call on a remote-code model (to look for a legacy `cache_position`); a precomputed signature, identical
        # to the parsed one, makes that ~5x cheaper (~40 us on a small CPU, ~100 us for the VLM wrapper's longer
        # forward). The DriveCode loop's cached decode steps are prepared by the wrapped LM itself, so this is
        # paid at the prefill, and at steps that run this forward. Every subclass's own forward gets one.
        forward = cls.__dict__.get("forward")
        if forward is not None and "__signature__" not in vars(forward):
            forward.__signature__ = inspect.signature(forward)

    def __init__(self, config: DriveCodeConfig, *args, **kwargs):
        # A config edited after its construction (`config.number_mode = "xVal"`, `config.update(...)`) is checked
        # again here, not at the first forward (a KeyError there).
        if isinstance(config, DriveCodeConfig):
            config.validate_number_path()
            config.validate_vision_path()
        super().__init__(config, *args, **kwargs)

    def post_init(self) -> None:
        # What the wrapped model (and vision tower) can do, as their own flags say: checkpointing before the stock
        # post_init, which may enable it (a config's legacy `gradient_checkpointing`).
        self.supports_gradient_checkpointing = not self._parts_without("supports_gradient_checkpointing")
        super().post_init()
        self._can_compile_fullgraph = not self._parts_without("_can_compile_fullgraph")

    def _parts_without(self, flag: str) -> list[nn.Module]:
        """The wrapped model and the vision tower (where there is one) whose `flag` is not true."""
        vision = getattr(self, "vision", None)
        parts = [getattr(self, "language_model", None), *([] if vision is None else [vision.vision_tower])]
        return [part for part in parts if not getattr(part, flag, False)]

    def activation_checkpointing_enable(self, *args, **kwargs):
        # (JetMoe's LM refuses checkpointing; wrapped, the flag was True and its layers were checkpointed anyway)
        unsupported = self._parts_without("supports_gradient_checkpointing")
        if unsupported:
            raise ValueError(
                f"{type(self).__name__}: activation (gradient) checkpointing is not supported by the wrapped "
                f"{', '.join(type(part).__name__ for part in unsupported)} (its supports_gradient_checkpointing is "
                "False); train without it."
            )
        return super().activation_checkpointing_enable(*args, **kwargs)

    def _init_weights(self, module: nn.Module) -> None:
        super()._init_weights(module)
        # The projector as random features (`config.number_projector_init_std`): its first layer `Linear(1, d)`
        # with N(0, std) weights and biases, its second scaled by 1 / sqrt(d) so that a number's embedding starts
        # at a word embedding's scale. Matched here, on the linear layers themselves: transformers 5.27.1 does not
        # call `_init_weights` on a container without parameters of its own (the projector) in remote code.
        projector = getattr(self, "number_projector", None)
        std = self.config.number_projector_init_std
        if projector is not None and std > 0:
            if module is projector.linear_1:
                init.normal_(module.weight, mean=0.0, std=std)
                init.normal_(module.bias, mean=0.0, std=std)
            elif module is projector.linear_2:
                # (times the factor by which the LM's embedding layer scales the rows it looks up, Gemma's sqrt(d):
                # the projector's output takes the place of those scaled rows and is not scaled itself)
                scale = _embedding_scale(self.get_input_embeddings())
                init.normal_(
                    module.weight,
                    mean=0.0,
                    std=self.config.initializer_range * scale / module.in_features**0.5,
                )
        if isinstance(module, DriveCodeVisionModule):
            module.reset_image_newline()  # a bare nn.Parameter, which the generic init does not reach


class DriveCodeForCausalLM(DriveCodePreTrainedModel, DriveCodeGenerationMixin):
    r"""
    A decoder-only LM with the DriveCode number path.

    `language_model` is the wrapped causal LM (built from `config.text_config`; a plain checkpoint of that LM
    loads into `language_model.*`), `number_projector` embeds each number's value, `number_head` regresses a
    number from every hidden state.
    """

    # Our loss is a per-token / per-number mean, normalised over a whole accumulation window by `DriveCodeTrainer`
    # (`loss_denominators`); the stock Trainer must not pass `num_items_in_batch`, a count of label tokens only.
    accepts_loss_kwargs = False

    def __init__(self, config: DriveCodeConfig):
        super().__init__(config)
        text_config = config.text_config
        check_supported_base(text_config, type(self).__name__)
        self.language_model = AutoModelForCausalLM.from_config(text_config)
        self.number_projector = DriveCodeNumberProjector(config)
        self.number_head = DriveCodeNumberHead(config)
        self._no_split_modules = self.language_model._no_split_modules
        # Vision path (tower + projector + newline), only when a vision tower is configured.
        self.vision = DriveCodeVisionModule(config) if config.vision_config is not None else None
        if self.vision is not None:
            tower_no_split = getattr(self.vision.vision_tower, "_no_split_modules", None) or []
            self._no_split_modules = list(self._no_split_modules or []) + list(tower_no_split)
        self.post_init()

    def post_init(self) -> None:
        super().post_init()
        self._set_up_decoder_hook()

    # ----------------------------------------------------------------------------------------------------------
    # Embedding plumbing: everything is the wrapped LM's.
    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def set_input_embeddings(self, value: nn.Module) -> None:
        self.language_model.set_input_embeddings(value)

    def get_output_embeddings(self) -> nn.Module | None:
        return self.language_model.get_output_embeddings()

    def set_output_embeddings(self, new_embeddings: nn.Module) -> None:
        self.language_model.set_output_embeddings(new_embeddings)

    def get_decoder(self) -> nn.Module:
        return self.language_model.get_decoder()

    def set_decoder(self, decoder: nn.Module) -> None:
        """Puts `decoder` in the place of the wrapped LM's decoder (`get_decoder`), its LM head kept. (The stock
        `set_decoder` replaced `language_model`, the whole LM with its head, by the bare decoder: the next forward
        raised AttributeError on `logits`.) The wrapped LM's own `set_decoder` is asked first; where that leaves the
        old decoder (transformers 5.27.1's is a no-op for `LlamaForCausalLM` and the like), the new one takes its
        attribute in the LM."""
        language_model = self.language_model
        old = language_model.get_decoder()
        language_model.set_decoder(decoder)
        if language_model.get_decoder() is decoder or old is language_model:
            return
        for name, module in language_model.named_modules():
            if module is old and name:
                parent, _, attribute = name.rpartition(".")
                setattr(language_model.get_submodule(parent), attribute, decoder)
                return

    def resize_token_embeddings(self, new_num_tokens=None, pad_to_multiple_of=None, mean_resizing=True):
        """Stock `resize_token_embeddings`, refused before anything changes when the new size would cut the row of
        `<number_token>` or `<image>` (their ids must stay below the vocabulary size, or the model cannot be saved)."""
        if isinstance(new_num_tokens, int) and not isinstance(new_num_tokens, bool):
            size = new_num_tokens
            if isinstance(pad_to_multiple_of, int) and pad_to_multiple_of > 0:
                size = -(-size // pad_to_multiple_of) * pad_to_multiple_of  # rounded up, as transformers pads
            vlm_config = getattr(self.config, "vlm_config", None)  # a wrapped VLM's `<image>` is its config's
            image_token_id = getattr(
                self.config if vlm_config is None else vlm_config, "image_token_id", None
            )
            for name, token_id in (
                ("number_token_id", self.config.number_token_id),
                ("image_token_id", image_token_id),
            ):
                if token_id is not None and token_id >= size:
                    raise ValueError(
                        f"{type(self).__name__}.resize_token_embeddings({new_num_tokens}): {size} rows would cut "
                        f"{name}={token_id} (it needs at least {token_id + 1}); resize to len(tokenizer)."
                    )
        return super().resize_token_embeddings(new_num_tokens, pad_to_multiple_of, mean_resizing)

    def get_compiled_call(self, compile_config: CompileConfig | None) -> Callable:
        """Stock [`~PreTrainedModel.get_compiled_call`], compiled for this very model: a `copy.deepcopy` of a model that
        had compiled would otherwise run the original's compiled call, and so its weights
        (`drop_foreign_compiled_call`)."""
        drop_foreign_compiled_call(self)
        return super().get_compiled_call(compile_config)

    def initialize_weights(self) -> None:
        # transformers hands the outer model's `is_custom_code()` down to built-in sub-models (LM, vision tower),
        # whose containers then skip their own inits (GPT-2's scaled `c_proj`): let each initialise itself as it
        # would alone, then the rest (number path) as usual. Already-initialised modules are skipped.
        for module in self.modules():
            if module is not self and isinstance(module, PreTrainedModel) and not module.is_custom_code():
                module.initialize_weights()
        super().initialize_weights()

    def save_pretrained(self, save_directory, *args, **kwargs):
        # `register_for_auto_class` records a single Auto class per model class; the checkpoint must also
        # resolve through `AutoModel`, so add that entry before transformers writes config.json.
        if self._auto_class is not None:
            auto_map = dict(getattr(self.config, "auto_map", None) or {})
            auto_map.setdefault("AutoModel", f"{type(self).__module__.split('.')[-1]}.{type(self).__name__}")
            if self.config.vision_config is not None:
                auto_map.setdefault("AutoModelForImageTextToText", auto_map["AutoModel"])
            self.config.auto_map = auto_map
        result = super().save_pretrained(save_directory, *args, **kwargs)
        if kwargs.get("is_main_process", True) and not getattr(self, "_hf_peft_config_loaded", False):
            _drop_stale_weights(os.fspath(save_directory), kwargs.get("variant"))
        self._save_pipeline_code(os.fspath(save_directory))
        return result

    def _upload_modified_files(self, working_dir, *args, **kwargs):
        # `save_pretrained(push_to_hub=True)` uploads from inside the stock save (transformers 5.27.1,
        # `PushToHubMixin._upload_modified_files`): write the pipeline code first, so that it goes up too.
        self._save_pipeline_code(os.fspath(working_dir))
        return super()._upload_modified_files(working_dir, *args, **kwargs)

    def _save_pipeline_code(self, save_directory: str) -> None:
        """A loaded checkpoint keeps config.json's `custom_pipelines`: write the pipeline code it names beside the
        weights (it sits next to this file in the package; an older save's file there is replaced), or, where it is
        not here (remote code without the package), drop the entry, so that a folder never names a file it lacks
        (`save_drivecode_folder` writes both). Remote code from a Hub repo takes the file from that repo, at the
        revision it was loaded from (`_hub_code_file`)."""
        # The code beside this file, else the folder the model was loaded from (remote code's module cache holds
        # only the model's own imports, not the pipeline's).
        loaded_from = str(getattr(self.config, "_name_or_path", "") or "")
        here = [_CODE_DIR, *([loaded_from] if os.path.isdir(loaded_from) else [])]
        missing = []
        for entry in (getattr(self.config, "custom_pipelines", None) or {}).values():
            module = str(entry.get("impl", "")).split(".")[0] if isinstance(entry, dict) else ""
            if not module:
                continue
            target = os.path.join(save_directory, f"{module}.py")
            sources = [os.path.join(folder, f"{module}.py") for folder in here]
            source = next((path for path in sources if os.path.isfile(path)), None)
            if source is None and loaded_from and not os.path.isdir(loaded_from):
                source = _hub_code_file(loaded_from, f"{module}.py")
            if source is not None:
                # (rewritten as transformers rewrites the model's code: an older save's file there is replaced)
                if not (os.path.exists(target) and os.path.samefile(source, target)):
                    shutil.copyfile(source, target)
            elif not os.path.exists(target):
                missing.append(f"{module}.py")
        if missing:
            path = os.path.join(save_directory, "config.json")
            with open(path, encoding="utf-8") as handle:
                config = json.load(handle)
            if config.pop("custom_pipelines", None) is None:
                return  # dropped already (a push wrote the code before the save returned)
            with open(path, "w", encoding="utf-8") as handle:
                json.dump(config, handle, indent=2, sort_keys=True)
            logger.warning(
                f"{type(self).__name__}.save_pretrained: {', '.join(missing)} is not available here, so the folder "
                "does not declare the `drivecode` pipeline; for it, save with `drivecode_hf`'s `save_drivecode_folder`, "
                "or copy that file from the folder or Hub repo the model came from beside the weights and add its "
                "`custom_pipelines` entry back to config.json."
            )

    # ----------------------------------------------------------------------------------------------------------
    # Number-path guards (load and cast time; separate from the forward and the generation loop).
    @classmethod
    def from_pretrained(cls, *args, **kwargs):
        """Stock `from_pretrained`, then [`check_number_path_finite`]: NaN/inf number weights are refused. A
        checkpoint without the number projector's or head's weights loads with them newly initialised, as
        transformers does, with a warning that names them (`load_checkpoint`, behind `drivecode eval` and
        `drive`, refuses such a checkpoint)."""
        wants_info = kwargs.pop("output_loading_info", False)
        model, info = super().from_pretrained(*args, output_loading_info=True, **kwargs)
        model.check_number_path_finite()
        model._set_up_decoder_hook()  # (built on the meta device: not done by `post_init`)
        missing = missing_number_path(info.get("missing_keys", ()))
        if missing:
            logger.warning(
                f"{cls.__name__}.from_pretrained: the checkpoint has no {', '.join(missing)}: the number path is "
                "newly initialised, so the model cannot read or write numbers until it is trained."
            )
        return (model, info) if wants_info else model

    def check_number_path_finite(self) -> None:
        """Raises `ValueError` naming each number projector / head tensor that holds NaN or inf.

        Such a checkpoint would embed every input number as NaN and decode every generated number to nothing.
        """
        bad = []
        for prefix in ("number_projector", "number_head"):
            for name, tensor in getattr(self, prefix).state_dict().items():
                if tensor.device.type == "meta" or not tensor.is_floating_point():
                    continue  # (offloaded / not yet materialised: nothing to read)
                if tensor.numel() and not bool(torch.isfinite(tensor).all()):
                    count = int((~torch.isfinite(tensor)).sum())
                    bad.append(f"{prefix}.{name} ({count} of {tensor.numel()} values NaN/inf)")
        if bad:
            raise ValueError(
                f"{type(self).__name__}: the number path's weights are not finite: {', '.join(bad)}; the checkpoint "
                f"is corrupt (or was trained to divergence) and cannot read or write numbers."
            )

    def _apply(self, fn, recurse=True):
        # `.half()`, `.bfloat16()` and `.to(dtype)` cast every parameter; the number path must stay fp32 (as
        # `from_pretrained(dtype=...)` keeps it, `_keep_in_fp32_modules_strict`): in bf16, 20.97 and 21.0 are the
        # same value, and fp16 losses overflow. Its fp32 tensors only move device (`_keep_fp32`): cast and cast back,
        # they would hold bf16's rounded values. Device moves pass through unchanged.
        if not recurse:
            return super()._apply(fn, recurse=False)
        number_path = [getattr(self, name, None) for name in ("number_projector", "number_head")]
        number_path = [module for module in number_path if module is not None]
        for child in self.children():
            child._apply(_keep_fp32(fn) if any(child is module for module in number_path) else fn)
        super()._apply(fn, recurse=False)
        for module in number_path:  # (a number path cast on its own before: back to fp32)
            if any(p.is_floating_point() and p.dtype != torch.float32 for p in module.parameters()):
                module.float()
        return self

    def learned_position_limit(self) -> int | None:
        """Positions a learned position table holds (GPT-2's `n_positions`), `None` for rotary or unknown ones."""
        text_config = self.config.text_config
        limit = getattr(text_config, "max_position_embeddings", None)
        rotary = any(getattr(text_config, key, None) is not None for key in ("rope_parameters", "rope_theta"))
        return None if rotary else limit  # rotary positions have no table to run out of

    def _check_input_shape(self, tensor: torch.Tensor, cache: Cache | None) -> None:
        """Clear errors for an empty input and for more positions than a learned position table holds."""
        if tensor.dim() < 2 or tensor.shape[1] == 0:
            raise ValueError(
                f"{type(self).__name__}: the input has shape {tuple(tensor.shape)}; it needs at least one token per row "
                f"(an empty prompt cannot be continued: start it with the BOS token)."
            )
        limit = self.learned_position_limit()
        if limit is None:
            return
        text_config = self.config.text_config
        past = cache.get_seq_length() if cache is not None else 0
        if past + tensor.shape[1] > limit:
            raise ValueError(
                f"{type(self).__name__}: {past + tensor.shape[1]} positions ({past} cached + {tensor.shape[1]} new) "
                f"but the wrapped {text_config.model_type} has {limit} (max_position_embeddings); truncate the prompt "
                f"(processor(..., truncation=True, max_length={limit})) or lower max_new_tokens."
            )

    # ----------------------------------------------------------------------------------------------------------
    def _require_number_token_id(self, number_values: torch.Tensor | None) -> None:
        """Refuses `number_values` in a mode with a number path when `config.number_token_id` is not set: no position
        could be found to embed a value at or regress one to, so the values would be dropped without a word."""
        if number_values is not None and self.config.number_token_id is None and self.config.uses_number_path:
            raise ValueError(
                f"{type(self).__name__}: number_values were given but config.number_token_id is None, so no "
                f"<number_token> position can carry them (number_mode={self.config.number_mode!r}); set "
                "number_token_id to the tokenizer's id of <number_token> (processor.number_token_id)."
            )

    def get_number_mask(self, input_ids: torch.LongTensor) -> torch.BoolTensor | None:
        """`(batch, seq)` mask of the `<number_token>` positions, or `None` when no number token id is set."""
        number_token_id = self.config.number_token_id
        if number_token_id is None:
            return None
        return input_ids == number_token_id

    def _check_number_values(
        self, input_ids: torch.LongTensor, number_values: torch.Tensor | None, number_mask: torch.BoolTensor
    ) -> None:
        """Validate `number_values` against `input_ids` once, at the model boundary."""
        if number_values is None:
            if number_mask.any():
                row, pos = (int(i) for i in number_mask.nonzero()[0])
                raise ValueError(
                    f"{type(self).__name__}: input_ids hold <number_token> (id {self.config.number_token_id}) at "
                    f"row {row}, position {pos}, but number_values is None; number_mode="
                    f"{self.config.number_mode!r} needs the value of every number token (use DriveCodeProcessor)."
                )
            return
        if not isinstance(number_values, torch.Tensor):
            raise TypeError(
                f"{type(self).__name__}: number_values must be a torch.Tensor shaped like input_ids (the processor "
                f"returns one with return_tensors='pt'), got {type(number_values).__name__}."
            )
        if number_values.shape != input_ids.shape:
            raise ValueError(
                f"{type(self).__name__}: number_values must be shaped like input_ids, got number_values "
                f"{tuple(number_values.shape)} and input_ids {tuple(input_ids.shape)}."
            )
        bad = number_mask & ~(number_values.abs() <= MAX_NUMBER_VALUE)  # also NaN and inf
        if bad.any():
            row, pos = (int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"{type(self).__name__}: number_values[{row}, {pos}] = {number_values[row, pos].item()} at a "
                f"<number_token> position; every number must be finite with |value| <= {MAX_NUMBER_VALUE:g} "
                f"({int(bad.sum())} out of range in total)."
            )

    def embed_inputs(
        self,
        input_ids: torch.LongTensor,
        number_values: torch.Tensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        image_sizes: torch.LongTensor | None = None,
    ) -> torch.FloatTensor:
        """Input embeddings with the number path applied (paper eq. 4): `(batch, seq) -> (batch, seq, d)`.

        With `pixel_values`, the image features replace the `<image>` embeddings first (paper eq. 4). The values
        are checked here in eager mode (see `number_values_need_checks`); the embedding itself is graph-safe and
        sync-free: the projector runs at every position on a NaN-free copy of the values and `torch.where`
        keeps the word embedding where the token is not `<number_token>`.
        """
        self._require_number_token_id(number_values)
        inputs_embeds = self.get_input_embeddings()(input_ids)
        if pixel_values is not None:
            inputs_embeds = self.embed_images(input_ids, inputs_embeds, pixel_values, image_sizes)
        embedding = self.config.number_embedding
        checks = number_values_need_checks()
        if embedding == "token" or (number_values is None and not checks):
            return inputs_embeds  # (a trusted decode step that feeds no number: nothing to embed or check)
        number_mask = self.get_number_mask(input_ids)
        if number_mask is None:
            return inputs_embeds
        if checks:
            self._check_number_values(input_ids, number_values, number_mask)
        if number_values is None:
            return inputs_embeds
        return self._place_numbers(inputs_embeds, number_mask, number_values, self.project_numbers)

    def _place_numbers(
        self,
        inputs_embeds: torch.FloatTensor,
        number_mask: torch.BoolTensor,
        number_values: torch.Tensor,
        project_numbers: Callable[[torch.Tensor, torch.dtype], torch.FloatTensor],
    ) -> torch.FloatTensor:
        """The word embeddings `(batch, seq, d)` with each `<number_token>` position's (`number_mask`) replaced by its
        value's embedding: `project_numbers(values, dtype)` (`project_numbers`, or the decode loop's function of
        the same weights), or in xVal the token's own embedding scaled by its value."""
        # NaN (non-number positions) never reaches the projector nor, through `where`, a gradient.
        values = torch.where(number_mask, number_values, 0.0).float()  # (batch, seq)
        mask_3d = number_mask.unsqueeze(-1)  # (batch, seq, 1)
        if self.config.number_embedding == "projector":
            number_embeds = project_numbers(values, inputs_embeds.dtype)  # (batch, seq, d)
            return torch.where(mask_3d, number_embeds, inputs_embeds)
        # xVal: the number token's own embedding scaled by its value, multiplied in fp32 and cast after, as the
        # projector's path: a value cast to bf16 first keeps 8 bits (20.97 and 21.0 gave the same embedding).
        scaled = (inputs_embeds.float() * values.unsqueeze(-1)).to(inputs_embeds.dtype)  # (batch, seq, d)
        return torch.where(mask_3d, scaled, inputs_embeds)

    def project_numbers(self, values: torch.Tensor, dtype: torch.dtype) -> torch.FloatTensor:
        """The number projector's embedding of `values` `(...,) -> (..., d)`, computed in fp32 (autocast off) and
        returned in `dtype` (the word embeddings'): what `embed_inputs` puts at a `<number_token>` position."""
        with _fp32_number_path(values.device.type):
            return self.number_projector(values).to(dtype)

    def embed_images(
        self,
        input_ids: torch.LongTensor,
        inputs_embeds: torch.FloatTensor,
        pixel_values: torch.FloatTensor,
        image_sizes: torch.LongTensor | None,
    ) -> torch.FloatTensor:
        """Scatter the AnyRes features of every image at the `<image>` positions (count-checked)."""
        if self.vision is None:
            raise ValueError(
                f"{type(self).__name__}: pixel_values were given but this model has no vision tower "
                "(config.vision_config is None)."
            )
        if self.config.image_token_id is None:
            raise ValueError(
                f"{type(self).__name__}: pixel_values need config.image_token_id (id of `<image>`)."
            )
        image_features = self.vision(pixel_values, image_sizes)  # per image (n_tokens_i, d)
        return scatter_image_features(input_ids, inputs_embeds, image_features, self.config.image_token_id)

    def _expand_inputs_for_generation(
        self,
        expand_size: int = 1,
        is_encoder_decoder: bool = False,
        input_ids: torch.LongTensor | None = None,
        **model_kwargs,
    ):
        # transformers 5.27.1 repeats every generate input along dim 0; images are placeholder-ordered (several
        # frames per row, or none), so they are regrouped per row first.
        pixel_values = model_kwargs.get("pixel_values")
        if expand_size == 1 or pixel_values is None or input_ids is None or self.vision is None:
            return super()._expand_inputs_for_generation(
                expand_size=expand_size,
                is_encoder_decoder=is_encoder_decoder,
                input_ids=input_ids,
                **model_kwargs,
            )
        model_kwargs.pop("pixel_values")
        pixel_values, image_sizes = self.vision.expand_for_rows(
            input_ids, pixel_values, model_kwargs.pop("image_sizes"), self.config.image_token_id, expand_size
        )
        input_ids, model_kwargs = super()._expand_inputs_for_generation(
            expand_size=expand_size,
            is_encoder_decoder=is_encoder_decoder,
            input_ids=input_ids,
            **model_kwargs,
        )
        model_kwargs["pixel_values"], model_kwargs["image_sizes"] = pixel_values, image_sizes
        return input_ids, model_kwargs

    def compute_number_loss(
        self,
        number_predictions: torch.Tensor,
        labels: torch.LongTensor,
        number_values: torch.Tensor | None,
        number_pair_ids: torch.LongTensor | None = None,
        loss_denominators: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Unweighted number loss (paper eqs. 6-8); `loss_denominators` as in `forward`.

        The number carried by the target token at t is regressed from the hidden state at t-1, so predictions
        `[:, :-1]` are matched with the values of `labels[:, 1:] == <number_token>`.

        Graph-safe and sync-free: each term is a masked sum over `(batch, seq-1)` divided by its count, and the
        pairs are summed into one slot per (row, pair index), so the same code runs eagerly, under `torch.compile`
        and on a GPU without waiting for the device. Only the value check (eager mode, as in `embed_inputs`)
        reads one flag back. Every position stays in the graph (`where` gives it an exact zero gradient), so the
        head's parameters always get a gradient, as DDP needs, and the loss is an exact 0 without number targets.
        """
        predictions = number_predictions[:, :-1]  # (batch, seq-1): the state at t-1 predicts the number at t
        if self.config.number_token_id is None:
            return predictions.sum() * 0.0
        # On the head's device (the LM's last, when it is split over devices); a no-op otherwise.
        device = predictions.device
        target_mask = labels[:, 1:].to(device) == self.config.number_token_id  # (batch, seq-1)
        checks = number_values_need_checks()
        if number_values is None:
            if checks and target_mask.any():
                raise ValueError(
                    f"{type(self).__name__}: labels contain <number_token> targets but number_values is None."
                )
            return predictions.sum() * 0.0
        values = number_values[:, 1:].to(device)  # (batch, seq-1)
        pair_ids = None if number_pair_ids is None else number_pair_ids[:, 1:].to(device)
        zero = predictions.new_zeros(())
        # NaN (non-number positions) never reaches the errors' values nor, through `where`, a gradient.
        values = torch.where(target_mask, values, zero)  # 0 where the target is not a number
        if checks:
            self._check_number_targets(target_mask, values, pair_ids)
        errors = predictions - values.float()  # (batch, seq-1)
        is_scalar = target_mask if pair_ids is None else target_mask & (pair_ids < 0)
        # L1 over the scalars (eq. 7); 0 / 1 without any.
        denominators = loss_denominators or {}
        n_scalars = denominators.get("scalars")
        if n_scalars is None:
            n_scalars = torch.count_nonzero(is_scalar)
        loss = _mean(torch.where(is_scalar, errors.abs(), zero).sum(), n_scalars)
        if pair_ids is None:
            return loss
        # Non-squared L2 over the (x, y) pairs (eq. 8): squared errors summed per pair, in slot row * width +
        # pair index (a pair's index within its row is below the row's width: checked above), then sqrt.
        is_pair = target_mask & (pair_ids >= 0)
        slots, members = _pair_slots(is_pair, pair_ids)
        squared = errors.new_zeros(members.shape[0]).index_add(
            0, slots, torch.where(is_pair, errors.square(), zero).reshape(-1)
        )  # (batch * width,): one pair per used slot
        # sqrt with a zero gradient at an exact hit (and at an unused slot) instead of inf.
        positive = squared > 0
        distance = torch.where(positive, squared, torch.ones_like(squared)).sqrt() * positive
        n_pairs = denominators.get("pairs")
        if n_pairs is None:
            n_pairs = torch.count_nonzero(members)  # the used slots
        return loss + _weighted(self.config.waypoint_loss_weight, _mean(distance.sum(), n_pairs))

    def _check_number_targets(
        self, target_mask: torch.BoolTensor, values: torch.Tensor, pair_ids: torch.LongTensor | None
    ) -> None:
        """Eager-mode check of the number targets (`values`, `pair_ids` already shifted to `target_mask`'s
        `(batch, seq-1)`, `values` 0 outside the targets): every target finite and bounded, every pair index below
        the row's width; one host read."""
        bad_value = ~(values.abs() <= MAX_NUMBER_VALUE)  # also NaN and inf (at a target: 0 elsewhere)
        bad_pair = None if pair_ids is None else target_mask & (pair_ids >= pair_ids.shape[1])
        bad = bad_value if bad_pair is None else bad_value | bad_pair
        if not bad.any():
            return
        if bad_value.any():
            row, pos = (int(i) for i in bad_value.nonzero()[0])
            raise ValueError(
                f"{type(self).__name__}: number_values[{row}, {pos + 1}] = {values[row, pos].item()} at a "
                f"<number_token> target; targets must be finite with |value| <= {MAX_NUMBER_VALUE:g}."
            )
        row, pos = (int(i) for i in bad_pair.nonzero()[0])
        raise ValueError(
            f"{type(self).__name__}: number_pair_ids[{row}, {pos + 1}] = {int(pair_ids[row, pos])} at a "
            f"<number_token> target; a pair id is the pair's index within its row (0, 1, ...), below "
            f"{pair_ids.shape[1]} for rows of {pair_ids.shape[1] + 1} tokens."
        )

    @deprecate_kwarg("past_key_values", "5.40.0", new_name="cache")
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        number_values: torch.FloatTensor | None = None,
        number_pair_ids: torch.LongTensor | None = None,
        labels: torch.LongTensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        image_sizes: torch.LongTensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Cache | None = None,
        inputs_embeds: torch.FloatTensor | None = None,
        use_cache: bool | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | list[int] | None = None,
        return_dict: bool | None = None,
        logits_to_keep: int | torch.Tensor = 0,
        output_number_predictions: bool = True,
        loss_denominators: dict[str, torch.Tensor] | None = None,
        **kwargs,
    ) -> DriveCodeCausalLMOutputWithPast | tuple:
        r"""
        input_ids (`torch.LongTensor` of shape `(batch_size, sequence_length)`):
            Token ids; `<number_token>` marks a number.
        number_values (`torch.FloatTensor` of shape `(batch_size, sequence_length)`, *optional*):
            The value at every `<number_token>` position, NaN elsewhere. Required when `input_ids` hold number
            tokens and the mode embeds values (`drivecode`, `xval`, `variant2`), and as regression targets.
        number_pair_ids (`torch.LongTensor` of shape `(batch_size, sequence_length)`, *optional*):
            -1 outside (x, y) pairs, else the pair's index within its row. Without it every number is a scalar.
        labels (`torch.LongTensor` of shape `(batch_size, sequence_length)`, *optional*):
            Next-token labels, not shifted (the model shifts), -100 to ignore.
        pixel_values (`torch.FloatTensor` of shape `(num_images, max_tiles, channels, height, width)`, *optional*):
            AnyRes tiles of every image (frame) in the batch, in placeholder order (`DriveCodeImageProcessor`).
            Read at prefill only: generation drops it after the first step when the cache is used.
        image_sizes (`torch.LongTensor` of shape `(num_images, 2)`, *optional*):
            Original `(height, width)` of each image.
        logits_to_keep (`int` or `torch.Tensor`, *optional*, defaults to 0):
            As in transformers' causal LMs; also limits `number_predictions` to the same positions.
        output_number_predictions (`bool`, *optional*, defaults to `True`):
            Whether to run the number head. With `False` (refused with `labels`), `number_predictions` is `None`;
            `predict_numbers(outputs.hidden_states[-1])` gives the same values later (pass `output_hidden_states=[-1]`
            to get the last layer only). The decode loop does this on a step that runs the forward, to run the head
            only after a row chose `<number_token>`.
        loss_denominators (`dict[str, torch.Tensor]`, *optional*):
            What the loss's three means divide by, `{"tokens", "scalars", "pairs"}` (see `count_loss_items`);
            by default this batch's counts. `DriveCodeTrainer` passes the counts of the whole gradient-accumulation
            window (over every process), so that the micro-batches' losses add up to the window's: batch B x
            accumulation G then trains as batch B * G does.
        """
        if (input_ids is None) == (inputs_embeds is None):
            raise ValueError(f"{type(self).__name__}: pass exactly one of input_ids or inputs_embeds.")
        if number_values_need_checks():
            self._check_input_shape(input_ids if input_ids is not None else inputs_embeds, cache)
        if kwargs.get("shift_labels") is not None:
            raise ValueError(
                f"{type(self).__name__}: `shift_labels` (pre-shifted targets for sequence/context parallelism) is not "
                "supported: the number loss needs the value of the token after each position, which a sharded "
                "sequence does not hold. Pass `labels` (unshifted) and `number_values`."
            )
        if labels is not None and not output_number_predictions and self.config.uses_number_head:
            raise ValueError(
                f"{type(self).__name__}: labels with output_number_predictions=False would train without the number "
                "loss; keep output_number_predictions=True when passing labels."
            )
        return_dict = return_dict if return_dict is not None else self.config.return_dict
        # Unset, either config asks: this model's (`from_pretrained(..., output_hidden_states=True)`) or the wrapped
        # decoder's `text_config`, which decides in a stock composite model (LLaVA-NeXT's decoder reads its own
        # config). Before, the decoder's config gave the attentions but not the hidden states (asked as False).
        text_config = self.config.text_config
        if output_hidden_states is None:
            output_hidden_states = self.config.output_hidden_states or text_config.output_hidden_states
        if output_attentions is None:
            output_attentions = self.config.output_attentions or text_config.output_attentions
        # The top-level `config.use_cache` (`Trainer` sets it from `TrainingArguments.use_cache`), as transformers'
        # composite models read it (`merge_with_config_defaults`); unset, the wrapped LM's own config decides.
        if use_cache is None:
            use_cache = getattr(self.config, "use_cache", None)
        if inputs_embeds is None:
            inputs_embeds = self.embed_inputs(input_ids, number_values, pixel_values, image_sizes)
        elif pixel_values is not None:
            raise ValueError(
                f"{type(self).__name__}: pixel_values with inputs_embeds cannot be placed; pass input_ids so the <image> "
                "positions are known, or embed the images yourself with `embed_inputs`."
            )
        elif number_values is not None and self.config.number_embedding != "token":
            raise ValueError(
                f"{type(self).__name__}: number_values with inputs_embeds cannot be placed; pass input_ids so the "
                "<number_token> positions are known, or embed the numbers yourself with `embed_inputs`."
            )
        else:
            self._require_number_token_id(number_values)  # (the targets of a mode that embeds no value)

        # (An explicit False is passed too where the decoder's config would ask; else nothing, as before.)
        if output_attentions or text_config.output_attentions:
            kwargs["output_attentions"] = bool(output_attentions)
        # The number head's input, the LM's last hidden state: from the hook on its decoder when it has one (eager
        # calls that return no hidden states), else asked for (`_hooked_decoder`). The DriveCode loop's prefill
        # takes it from the loop's sink.
        compiling = torch.compiler.is_compiling()
        hooked = (
            not output_hidden_states
            and self._hooked_decoder(None if compiling else inputs_embeds) is not None
        )
        outer_sink = _LAST_HIDDEN_STATE_SINK.get()  # (a DriveCode loop's, if one runs this call)
        if hooked:
            sink = [None]
            sink_token = _LAST_HIDDEN_STATE_SINK.set(sink)
        try:
            outputs = self.language_model(
                inputs_embeds=inputs_embeds,
                attention_mask=attention_mask,
                position_ids=position_ids,
                cache=cache,
                use_cache=use_cache,
                output_hidden_states=False
                if hooked
                else _hidden_states_request(
                    output_hidden_states, last_hidden_state_request(self.config.text_config)
                ),
                logits_to_keep=logits_to_keep,
                return_dict=True,
                **kwargs,
            )
        finally:
            if hooked:
                _LAST_HIDDEN_STATE_SINK.reset(sink_token)
        logits = outputs.logits
        if hooked:
            last_hidden = sink[0]  # (batch, seq, d), after the LM's final norm
            if last_hidden is None:  # (its decoder's hook removed since: checked again at the next call)
                _, decoder, _, handle = self.__dict__.pop("_decoder_hook")
                handle.remove()
                raise RuntimeError(
                    f"{type(self).__name__}: the hook on the wrapped LM's decoder ({type(decoder).__name__}) caught no "
                    "last_hidden_state for the number head (was its hook removed, or does the LM no longer run it?). "
                    "The next call checks the LM's decoder again."
                )
        else:
            last_hidden = outputs.hidden_states[-1]  # (batch, seq, d), after the LM's final norm
            if last_hidden is None:
                # (an LM whose output capture counts other layer calls than it makes, as Dory's looped layers do; see
                # `last_hidden_state_request`: a TypeError in the number head before)
                raise ValueError(
                    f"{type(self).__name__}: the wrapped {type(self.language_model).__name__} (model_type="
                    f"{self.config.text_config.model_type!r}) returned no last hidden state for output_hidden_states="
                    f"{last_hidden_state_request(self.config.text_config)} (its output capture counts other layers "
                    "than it runs); the number head reads that state, so this base is not supported."
                )
        if outer_sink is not None:
            outer_sink[0] = last_hidden
        slice_indices = slice(-logits_to_keep, None) if isinstance(logits_to_keep, int) else logits_to_keep

        number_predictions = None
        if self.config.uses_number_head and output_number_predictions:
            # (`logits_to_keep=0` keeps every position: the state itself, not an alias of it)
            keep_all = isinstance(logits_to_keep, int) and logits_to_keep == 0
            kept = last_hidden if keep_all else last_hidden[:, slice_indices]
            number_predictions = self.predict_numbers(kept)  # (batch, kept), fp32

        loss = lm_loss = number_loss = None
        if labels is not None:
            # Shift the labels, not the logits: slicing `logits[:, :-1]` copies the largest tensor of the step
            # (and its gradient), ~10% of a small model's train step. The last position gets IGNORE_INDEX;
            # `.float()` is a no-op in fp32 and the one upcast copy in half precision. (Padded after the slice: a
            # contiguous tensor, which `reshape` then views instead of copying.)
            shift_labels = F.pad(labels[:, 1:], (0, 1), value=IGNORE_INDEX).to(logits.device)  # (batch, seq)
            token_losses = F.cross_entropy(
                logits.float().reshape(-1, logits.shape[-1]),  # (batch * seq, vocab), a view
                shift_labels.reshape(-1),
                ignore_index=IGNORE_INDEX,
                reduction="sum",
            )
            n_tokens = (loss_denominators or {}).get("tokens")
            if n_tokens is None:
                n_tokens = torch.count_nonzero(shift_labels != IGNORE_INDEX)
            lm_loss = _mean(token_losses, n_tokens)
            if number_predictions is not None:
                number_loss = self.compute_number_loss(
                    number_predictions, labels, number_values, number_pair_ids, loss_denominators
                )
                loss = lm_loss + _weighted(self.config.number_loss_weight, number_loss)
            else:
                number_loss = torch.zeros((), device=lm_loss.device)
                loss = lm_loss

        output = DriveCodeCausalLMOutputWithPast(
            loss=loss,
            lm_loss=lm_loss,
            number_loss=number_loss,
            logits=logits,
            number_predictions=number_predictions,
            # (RecurrentGemma returns none: its attention layers fill the cache passed in, its recurrent layers
            # keep their state on the modules; an AttributeError before)
            cache=outputs.get("cache"),
            hidden_states=_select_hidden_states(outputs.hidden_states, output_hidden_states),
            attentions=outputs.get("attentions"),
        )
        return output if return_dict else output.to_tuple()

    def _set_up_decoder_hook(self) -> None:
        """Sets up the hook on the wrapped LM's decoder that gives the number head its input (`_hooked_decoder`) now,
        where the weights are real, instead of at the first eager forward: at the end of `__init__` (not on the meta
        device), of `from_pretrained` and of the wrapping functions. A first call under `torch.compile(fullgraph=True)`
        cannot run the set-up's check (the forward would ask the LM for its hidden states instead, and transformers
        5.27.1 installs its capture hooks under a lock that Dynamo cannot trace), so it must find the hook set up."""
        embeddings = self.get_input_embeddings()
        weight = getattr(embeddings, "weight", None)
        if not isinstance(weight, torch.Tensor) or weight.is_meta or weight.ndim != 2 or weight.numel() == 0:
            return  # (meta, or parameters partitioned away as by DeepSpeed ZeRO-3: set up at the first forward)
        with torch.no_grad():
            probe_like = embeddings(torch.zeros(1, 1, dtype=torch.long, device=weight.device))
        self._hooked_decoder(probe_like)

    def _hooked_decoder(self, probe_like: torch.Tensor | None = None) -> nn.Module | None:
        """The wrapped LM's decoder when a forward hook on it gives the number head its input (the decoder's
        `last_hidden_state`: the LM's last hidden state, after its final norm, which transformers' output capture
        returns as `hidden_states[-1]`), else None, and the forward asks the LM for `output_hidden_states`. In
        transformers 5.27.1 the first such request installs a capture hook on every layer and attention module of
        the LM for good, which every later call of the LM runs (train steps, decode steps; the stock LM has none).

        Set up once per wrapped LM, when the model is built (`_set_up_decoder_hook`), else at its first eager forward
        (`probe_like`: the embedding of a token, or that forward's `inputs_embeds`): the
        hook is registered, and a one-token call of the LM (no gradient, no cache, the random state restored)
        checks that it catches the very tensor the LM's output head reads; if not, the hook is removed. A decoder
        (or LM) replaced since is set up again at the next eager forward, the old one's hook removed.
        """
        language_model = self.language_model
        known = self.__dict__.get("_decoder_hook")  # (a plain attribute: a module here would be a submodule)
        if known is not None:
            held, checked, names, handle = known
            # (`names` None: a decoder that is no submodule of the LM, which the LM cannot have replaced)
            if held is language_model and (
                checked is None or names is None or _submodule(language_model, names) is checked
            ):
                return checked
            if probe_like is None:
                return None
            # (replaced: before, the next forward raised RuntimeError, and the old decoder kept its hook)
            if handle is not None:
                handle.remove()
            del self.__dict__["_decoder_hook"]
        if probe_like is None:
            return None
        decoder, head = language_model.get_decoder(), language_model.get_output_embeddings()
        checked = names = hook = None
        if isinstance(decoder, nn.Module) and decoder is not language_model and head is not None:
            hook = decoder.register_forward_hook(_keep_last_hidden_state)
            read, sink = [], [None]
            head_hook = head.register_forward_pre_hook(
                lambda module, args: read.append(args[0] if args else None)
            )
            sink_token = _LAST_HIDDEN_STATE_SINK.set(sink)
            try:
                with torch.no_grad(), _random_state_kept(probe_like.device):
                    language_model(
                        inputs_embeds=probe_like[:1, :1].detach(), use_cache=False, return_dict=True
                    )
            except Exception:  # (an LM that cannot run the probe is asked instead, as before)
                sink[0] = None
            finally:
                _LAST_HIDDEN_STATE_SINK.reset(sink_token)
                head_hook.remove()
            caught = sink[0]
            same = (
                len(read) == 1
                and isinstance(read[0], torch.Tensor)
                and isinstance(caught, torch.Tensor)
                and caught.shape[:2] == (1, 1)
                and read[0].untyped_storage().data_ptr() == caught.untyped_storage().data_ptr()
            )
            if same:
                checked = decoder
                # (where it sits in the LM, to see at each call that it is still there)
                names = next(
                    (
                        tuple(name.split("."))
                        for name, module in language_model.named_modules()
                        if module is decoder
                    ),
                    None,
                )
            else:
                hook.remove()
                hook = None
        self.__dict__["_decoder_hook"] = (language_model, checked, names, hook)
        return checked

    def predict_numbers(self, hidden_states: torch.Tensor) -> torch.Tensor:
        """The number head's value at each position of `hidden_states` `(..., d)` (the LM's last layer, after its
        final norm, as `forward` reads it): `(...,)`, fp32, autocast off."""
        with _fp32_number_path(hidden_states.device.type):
            return self.number_head(hidden_states)

    def _decode_number_path(self, device_type: str) -> tuple:
        """`(predict_numbers, project_numbers)` for one `generate` call: these methods, or, when the head and the
        projector run as built (`_runs_as_built`) and autocast is off, the two as functions of their weights
        (`as_function`): no module call or attribute lookup a number, and ATen's own GELU kernel on the CPU
        (`gelu_native`). The same values up to the last bit."""
        head, projector = self.number_head, self.number_projector
        if torch.is_autocast_enabled(device_type) or not (_runs_as_built(head) and _runs_as_built(projector)):
            return self.predict_numbers, self.project_numbers
        projector_function = projector.as_function()

        def project_numbers(values: torch.Tensor, dtype: torch.dtype) -> torch.FloatTensor:
            embeds = projector_function(values)  # fp32: `to` casts only a half-precision LM's
            return embeds if embeds.dtype == dtype else embeds.to(dtype)

        return head.as_function(), project_numbers

    # ----------------------------------------------------------------------------------------------------------
    # Generation
    def prepare_inputs_for_generation(
        self,
        input_ids: torch.LongTensor,
        next_sequence_length: int | None = None,
        cache: Cache | None = None,
        attention_mask: torch.LongTensor | None = None,
        inputs_embeds: torch.FloatTensor | None = None,
        is_first_iteration: bool | None = False,
        number_values: torch.FloatTensor | None = None,
        **kwargs,
    ) -> dict:
        """Stock preparation, plus `number_values` sliced to the positions this step feeds.

        `number_values` in the generation kwargs spans the full `input_ids` (prompt + generated: the DriveCode loop
        extends it every step). Modes that embed `<number_token>` as a plain word never read it, so it is dropped.
        """
        model_inputs = super().prepare_inputs_for_generation(
            input_ids,
            next_sequence_length=next_sequence_length,
            cache=cache,
            attention_mask=attention_mask,
            inputs_embeds=inputs_embeds,
            is_first_iteration=is_first_iteration,
            **kwargs,
        )
        model_inputs.pop("number_pair_ids", None)  # a training-only input
        step_ids = model_inputs.get("input_ids")
        if number_values is not None and step_ids is not None and self.config.number_embedding != "token":
            # A copy with the step's own strides (as the stock preparation does for the ids): a view into the
            # growing tensor changes stride every step, which would recompile a compiled decode step.
            model_inputs["number_values"] = step_number_values(
                number_values, input_ids.shape[1], step_ids.shape[1]
            ).clone(memory_format=torch.contiguous_format)
        return model_inputs


__all__ = [
    "DriveCodeCausalLMOutputWithPast",
    "DriveCodeForCausalLM",
    "DriveCodeNumberHead",
    "DriveCodeNumberProjector",
    "DriveCodePreTrainedModel",
]
