"""Turn a pretrained decoder LM (a folder or a loaded model) and its tokenizer into a DriveCode model.

Not part of the remote-code set: it is what a user runs once, before training.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import weakref
from typing import Any

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, PreTrainedModel, PreTrainedTokenizerBase

from .models.drivecode.configuration_drivecode import NUMBER_MODES, DriveCodeConfig, text_embedding_size
from .models.drivecode.configuration_vlm_drivecode import SUPPORTED_VLM_FAMILIES
from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM, check_supported_base
from .models.drivecode.number_text_drivecode import NUMBER_TOKEN, add_special_token


def add_number_token(tokenizer: PreTrainedTokenizerBase, number_token: str = NUMBER_TOKEN) -> int:
    """Add `number_token` as a special token (keeping the tokenizer's existing extra special tokens).

    Returns its id. A tokenizer that already has it is left unchanged.
    """
    return add_special_token(tokenizer, number_token)


# The models whose rows `init_new_token_row` set, by token id: wrapping such a model again in this process
# (`wrap_pretrained_lm(model.language_model, tokenizer)`) meets the token added here, and its row is trained since.
_ROWS_SET: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def added_after_loading(tokenizer: PreTrainedTokenizerBase, token_id: int) -> bool:
    """Whether the token `token_id` of a tokenizer loaded from a folder was added to it since (by
    `DriveCodeProcessor(tokenizer=...)`, `add_number_token`): neither the folder's vocabulary nor its added tokens
    (`init_kwargs["added_tokens_decoder"]`) hold it. `False` for a tokenizer built in memory (no such record)."""
    loaded = tokenizer.init_kwargs.get("added_tokens_decoder")
    if loaded is None or token_id < tokenizer.vocab_size:
        return False
    token = tokenizer.convert_ids_to_tokens(token_id)
    return all(getattr(added, "content", added) != token for added in loaded.values())


def init_new_token_row(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    token_id: int,
    tokenizer_size: int,
    pad_to_multiple_of: int | None = None,
) -> None:
    """Give a token added to `tokenizer` (`<number_token>`, `<image>`; the tokenizer held `tokenizer_size` tokens
    before) an input-embedding and an LM-head row that start like the existing ones.

    An id beyond the embeddings resizes them to the tokenizer (transformers' mean resizing: new rows at the mean of
    the old ones; the old rows copied unchanged). A checkpoint whose vocabulary is padded past its tokenizer
    (Qwen2, many llava-hf models) already has a row at that id, one no token ever trained: it is set to the mean
    of the tokenizer's other rows (the LM head's row and bias too), as resizing would have started it.

    A token the tokenizer held already (`token_id < tokenizer_size`) keeps its row as trained, unless it was added
    to a tokenizer loaded without it (`added_after_loading`: a `DriveCodeProcessor` built before the wrap) and no
    earlier call set this model's row for it: then it is a new token too. A saved DriveCode folder's tokenizer
    holds the token as loaded, so wrapping that model's `language_model` again keeps the trained row.
    """
    embeddings = model.get_input_embeddings()
    if token_id >= embeddings.num_embeddings:
        model.resize_token_embeddings(len(tokenizer), pad_to_multiple_of=pad_to_multiple_of)
        _ROWS_SET.setdefault(model, set()).add(token_id)
        return
    if token_id < tokenizer_size and (
        token_id in _ROWS_SET.get(model, ()) or not added_after_loading(tokenizer, token_id)
    ):
        return  # the tokenizer had the token already: its row is trained
    others = torch.arange(tokenizer_size) != token_id  # (the tokenizer's rows but this token's)
    with torch.no_grad():
        for layer in {embeddings, model.get_output_embeddings()} - {None}:
            for tensor in (layer.weight, getattr(layer, "bias", None)):
                if tensor is not None:
                    mean = tensor[:tokenizer_size][others.to(tensor.device)].float().mean(0)
                    tensor[token_id] = mean.to(tensor.dtype)
    _ROWS_SET.setdefault(model, set()).add(token_id)


# The `DriveCodeConfig` fields `wrap_pretrained_lm` sets itself (refused in its `config_kwargs`), and where they come from.
LM_WRAP_SETS = {
    "text_config": "from the wrapped LM",
    "number_token_id": "from the tokenizer",
    "tie_word_embeddings": "from the wrapped LM",
    # (`DriveCodeForCausalLM` would build a vision module that nothing allocates or loads: meta tensors)
    "vision_config": "for a vision tower use wrap_pretrained_vision_lm",
    "image_token_id": "for a vision tower use wrap_pretrained_vision_lm",
}


def check_wrap_arguments(
    function: str,
    model: Any,
    number_mode: str,
    config_kwargs: dict,
    config_class: type = DriveCodeConfig,
    set_here: dict[str, str] = LM_WRAP_SETS,
) -> None:
    """Refuses, before the tokenizer or the model is changed, a model that is DriveCode already, an unknown
    `number_mode`, and `config_kwargs` that are not `config_class` fields or are in `set_here` (field -> where
    the wrapper takes it from).

    A config takes any keyword (transformers keeps an unknown one as an attribute), so a misspelt field
    (`number_loss_wieght=0.5`) would be stored, never read, and the default used without a word.
    """
    config = getattr(model, "config", None)
    if getattr(config, "model_type", None) in ("drivecode", "drivecode_vlm") or hasattr(
        model, "number_projector"
    ):
        raise ValueError(
            f"{function}: {type(model).__name__} is already a DriveCode model (number_mode="
            f"{getattr(config, 'number_mode', None)!r}); train or save it as it is, or wrap the model it holds as "
            "`language_model` for a fresh number path."
        )
    if number_mode not in NUMBER_MODES:
        raise ValueError(
            f"{function}: unknown number_mode={number_mode!r}; expected one of {sorted(NUMBER_MODES)}."
        )
    fields = {field.name for field in dataclasses.fields(config_class)} - set(set_here)
    bad = []
    for key in sorted(config_kwargs):
        if key in set_here:
            bad.append(f"{key} (set by {function}, {set_here[key]})")
        elif key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            bad.append(f"{key} (did you mean {close[0]}?)" if close else key)
    if bad:
        raise ValueError(
            f"{function}: {', '.join(bad)}: not a {config_class.__name__} field that it takes; those are "
            f"{', '.join(sorted(fields))}."
        )


# The attention and experts (MoE) implementations a config holds, as the attributes transformers 5.27.1 stores them in.
_IMPLEMENTATIONS = ("_attn_implementation_internal", "_experts_implementation_internal")


def kernel_implementations(model: PreTrainedModel) -> list[tuple[Any, dict[str, str | None]]]:
    """Every config in `model` (each sub-model's and their sub-configs) with the attention and experts implementations
    it runs, for `build_around` to give back. Taken before a DriveCode config is built around `model.config`:
    transformers 5.27.1 hands the new config's implementations, unset, down to its sub-configs, and building the
    wrapper then sets the defaults (an LM loaded with `attn_implementation="eager"` ran SDPA once wrapped, without
    attention maps; a MoE loaded with `experts_implementation="batched_mm"` ran "auto")."""
    configs, pending = (
        {},
        [module.config for module in model.modules() if isinstance(module, PreTrainedModel)],
    )
    while pending:
        config = pending.pop()
        if id(config) not in configs:
            configs[id(config)] = config
            pending.extend(
                getattr(config, key) for key in config.sub_configs if getattr(config, key) is not None
            )
    return [
        (config, {name: getattr(config, name, None) for name in _IMPLEMENTATIONS})
        for config in configs.values()
    ]


def build_around(
    model_class: type[PreTrainedModel],
    config: Any,
    pretrained: PreTrainedModel,
    implementations: list[tuple[Any, dict[str, str | None]]],
) -> PreTrainedModel:
    """`model_class(config)` around `pretrained` (its `language_model`), without allocating a second random copy:
    built on the meta device, then only the number projector and head are allocated (on `pretrained`'s device) and
    initialised. `pretrained` keeps its attention and experts `implementations` (`kernel_implementations`, taken
    before `config` was built), which the top level reports too. The generation config is `pretrained`'s. The caller
    ties the weights once its config is set."""
    with torch.device("meta"):
        model = model_class(config)
    model.language_model = pretrained
    # (the internal attributes: the public setters would hand one value down to every sub-config)
    for sub_config, values in implementations:
        for name, value in values.items():
            setattr(sub_config, name, value)
    for name in _IMPLEMENTATIONS:
        setattr(model.config, name, getattr(pretrained.config, name, None))
    parameter = next(pretrained.parameters())
    for module in (model.number_projector, model.number_head):
        module.to_empty(device=parameter.device)
        for submodule in module.modules():
            submodule._is_hf_initialized = False
            model._init_weights(submodule)
    if pretrained.generation_config is not None:
        model.generation_config = pretrained.generation_config
    model._set_up_decoder_hook()  # (built on the meta device: not done by `post_init`)
    return model


def check_embedding_width(function: str, model: PreTrainedModel, text_config) -> None:
    """Refuses a model whose input embeddings are not as wide as its text decoder's last hidden states."""
    width = getattr(model.get_input_embeddings(), "embedding_dim", None)
    if width is not None and width != text_embedding_size(text_config):
        # (ELECTRA's embeddings are `embedding_size` wide and projected to `hidden_size` inside the model, with no
        # projection back: the number projector writes, and the head reads, one width; the first number raised a
        # size mismatch)
        raise ValueError(
            f"{function}: {type(model).__name__} (text model_type={text_config.model_type!r}) has {width}-wide "
            f"input embeddings and {text_embedding_size(text_config)}-wide last hidden states; DriveCode's number "
            "projector writes, and its number head reads, one width (OPT's word_embed_proj_dim, projected in and "
            "out, is that case). Use another base."
        )


def check_head_rows(function: str, model: PreTrainedModel, token_id: int) -> None:
    """Refuses, before the tokenizer or the model is changed, an LM whose head has no row for `token_id` although its
    input embeddings have one (so no resize would add it): Moshi's embeddings hold one row more than its head (its
    initial token), Inkling-2's head is `unpadded_vocab_size` wide. The new token's row was set in the embeddings, then
    the head's raised IndexError, with the token already added to the tokenizer."""
    embeddings = model.get_input_embeddings()
    head = model.get_output_embeddings()
    rows = getattr(embeddings, "num_embeddings", None)
    head_rows = getattr(head, "out_features", None)
    if rows is not None and head_rows is not None and head_rows <= token_id < rows:
        raise ValueError(
            f"{function}: {type(model).__name__} (model_type={model.config.model_type!r}) has {rows} input-embedding "
            f"rows but an LM head of {head_rows}; <number_token> would take id {token_id}, which the head has no row "
            "for (it could never be generated), and resizing would not add one. Use another base."
        )


def wrap_pretrained_lm(
    language_model: str | os.PathLike | PreTrainedModel,
    tokenizer: str | os.PathLike | PreTrainedTokenizerBase | None = None,
    *,
    number_mode: str = "drivecode",
    pad_to_multiple_of: int | None = None,
    **config_kwargs,
) -> tuple[DriveCodeForCausalLM, PreTrainedTokenizerBase]:
    r"""
    Wrap a pretrained decoder LM into a [`DriveCodeForCausalLM`] with a fresh number projector and head.

    Args:
        language_model (`str`, `os.PathLike` or `PreTrainedModel`):
            A folder (or Hub id, when online) of a causal LM, or an already loaded causal LM.
        tokenizer (`str`, `os.PathLike` or `PreTrainedTokenizerBase`, *optional*):
            Its tokenizer; defaults to the one in the `language_model` folder. `<number_token>` is added to it
            (existing special tokens kept) and the embeddings are resized, tied or untied alike.
        number_mode (`str`, *optional*, defaults to `"drivecode"`):
            One of the arms in `DriveCodeConfig.number_mode`.
        pad_to_multiple_of (`int`, *optional*):
            Passed to `resize_token_embeddings`.
        config_kwargs:
            Further `DriveCodeConfig` fields (loss weights, ...); another name is refused.

    Returns:
        `(model, tokenizer)`: the DriveCode model (same device and dtype as the LM) and the updated tokenizer.
    """
    if tokenizer is None:
        if not isinstance(language_model, (str, os.PathLike)):
            raise ValueError("wrap_pretrained_lm: pass `tokenizer` when `language_model` is a loaded model.")
        tokenizer = language_model
    if isinstance(tokenizer, (str, os.PathLike)):
        tokenizer = AutoTokenizer.from_pretrained(tokenizer)
    if isinstance(language_model, (str, os.PathLike)):
        language_model = AutoModelForCausalLM.from_pretrained(language_model)
    check_wrap_arguments("wrap_pretrained_lm", language_model, number_mode, config_kwargs)
    if language_model.config.is_encoder_decoder:
        raise ValueError(
            f"wrap_pretrained_lm: {type(language_model).__name__} is an encoder-decoder; DriveCode wraps decoder-only LMs."
        )
    if not language_model.can_generate():
        # (a bare decoder, `AutoModel`'s LlamaModel, has no LM head; an encoder's masked-LM head cannot generate)
        raise ValueError(
            f"wrap_pretrained_lm: {type(language_model).__name__} is not a causal LM with an LM head (it cannot "
            "generate); load it with AutoModelForCausalLM."
        )
    text_config = language_model.config.get_text_config()
    if text_config is not language_model.config:
        # (Gemma-3, Gemma-3n, Gemma-4, Mllama, ...: AutoModelForCausalLM loads them whole, their decoder's config
        # under `text_config`; the wrap changed the tokenizer and embeddings, then raised AttributeError on
        # `hidden_size`)
        raise ValueError(
            f"wrap_pretrained_lm: {type(language_model).__name__} (model_type="
            f"{language_model.config.model_type!r}) is a multimodal model, its decoder ({text_config.model_type!r}) "
            "under config.text_config; DriveCode wraps a decoder-only causal LM, or with wrap_pretrained_vlm an "
            f"image-text-to-text model of the families {sorted(SUPPORTED_VLM_FAMILIES)}."
        )
    check_supported_base(language_model.config, "wrap_pretrained_lm")
    check_embedding_width("wrap_pretrained_lm", language_model, language_model.config)

    check_head_rows(
        "wrap_pretrained_lm", language_model, tokenizer.get_vocab().get(NUMBER_TOKEN, len(tokenizer))
    )

    tokenizer_size = len(tokenizer)
    number_token_id = add_number_token(tokenizer)
    init_new_token_row(language_model, tokenizer, number_token_id, tokenizer_size, pad_to_multiple_of)

    implementations = kernel_implementations(language_model)
    config = DriveCodeConfig(
        text_config=language_model.config,
        number_token_id=number_token_id,
        number_mode=number_mode,
        **config_kwargs,
    )
    model = build_around(DriveCodeForCausalLM, config, language_model, implementations)
    model.config.text_config = language_model.config
    model.tie_weights()
    return model, tokenizer


__all__ = [
    "NUMBER_TOKEN",
    "add_number_token",
    "added_after_loading",
    "check_wrap_arguments",
    "init_new_token_row",
    "wrap_pretrained_lm",
]
