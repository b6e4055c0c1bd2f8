"""Turn a pretrained decoder LM (a folder or a loaded model) and its tokenizer into a DriveCode model.

Not part of the remote-code set: it is what a user runs once, before training.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, PreTrainedModel, PreTrainedTokenizerBase

from .models.drivecode.configuration_drivecode import DriveCodeConfig
from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
from .models.drivecode.number_text_drivecode import NUMBER_TOKEN, add_special_token


def add_number_token(tokenizer: PreTrainedTokenizerBase, number_token: str = NUMBER_TOKEN) -> int:
    """Add `number_token` as a special token (keeping the tokenizer's existing extra special tokens).

    Returns its id. A tokenizer that already has it is left unchanged.
    """
    return add_special_token(tokenizer, number_token)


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
    of the tokenizer's rows (the LM head's row and bias too), as resizing would have started it.
    """
    embeddings = model.get_input_embeddings()
    if token_id >= embeddings.num_embeddings:
        model.resize_token_embeddings(len(tokenizer), pad_to_multiple_of=pad_to_multiple_of)
        return
    if token_id < tokenizer_size:
        return  # the tokenizer had the token already: its row is trained
    with torch.no_grad():
        for layer in {embeddings, model.get_output_embeddings()} - {None}:
            for tensor in (layer.weight, getattr(layer, "bias", None)):
                if tensor is not None:
                    tensor[token_id] = tensor[:tokenizer_size].float().mean(0).to(tensor.dtype)


def build_around(
    model_class: type[PreTrainedModel], config: Any, pretrained: PreTrainedModel
) -> PreTrainedModel:
    """`model_class(config)` around `pretrained` (its `language_model`), without allocating a second random copy:
    built on the meta device, then only the number projector and head are allocated (on `pretrained`'s device) and
    initialised. The generation config is `pretrained`'s. The caller ties the weights once its config is set."""
    with torch.device("meta"):
        model = model_class(config)
    model.language_model = pretrained
    parameter = next(pretrained.parameters())
    for module in (model.number_projector, model.number_head):
        module.to_empty(device=parameter.device)
        for submodule in module.modules():
            submodule._is_hf_initialized = False
            model._init_weights(submodule)
    if pretrained.generation_config is not None:
        model.generation_config = pretrained.generation_config
    return model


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
            Further `DriveCodeConfig` fields (loss weights, ...).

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
    if language_model.config.is_encoder_decoder:
        raise ValueError(
            f"wrap_pretrained_lm: {type(language_model).__name__} is an encoder-decoder; DriveCode wraps decoder-only LMs."
        )

    tokenizer_size = len(tokenizer)
    number_token_id = add_number_token(tokenizer)
    init_new_token_row(language_model, tokenizer, number_token_id, tokenizer_size, pad_to_multiple_of)

    config = DriveCodeConfig(
        text_config=language_model.config,
        number_token_id=number_token_id,
        number_mode=number_mode,
        **config_kwargs,
    )
    model = build_around(DriveCodeForCausalLM, config, language_model)
    model.config.text_config = language_model.config
    model.tie_weights()
    return model, tokenizer


__all__ = ["NUMBER_TOKEN", "add_number_token", "init_new_token_row", "wrap_pretrained_lm"]
