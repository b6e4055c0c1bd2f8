"""Turn a pretrained image-text-to-text model (LLaVA-NeXT, Idefics3; a folder, Hub id or loaded model) into DriveCode.

Not part of the remote-code set: it is what a user runs once, before training. Unlike `wrap_pretrained_vision_lm`
(a decoder plus a vision encoder, with a *fresh* projector), the VLM is kept whole: its vision tower, projector,
image newline, image tokens, processor and chat template, weights unchanged. Only `<number_token>` (one new
embedding row and LM-head row), the number projector and the number head are added.
"""

from __future__ import annotations

import os

from transformers import AutoModelForImageTextToText, AutoProcessor, PreTrainedModel
from transformers.processing_utils import ProcessorMixin

from .models.drivecode.configuration_vlm_drivecode import (
    SUPPORTED_VLM_FAMILIES,
    UNSUPPORTED_VLM_FAMILIES,
    DriveCodeVLMConfig,
)
from .models.drivecode.modeling_drivecode import check_supported_base
from .models.drivecode.modeling_vlm_drivecode import DriveCodeVLMForConditionalGeneration
from .models.drivecode.number_text_drivecode import NUMBER_TOKEN
from .models.drivecode.processing_vlm_drivecode import DriveCodeVLMProcessor, vlm_processor_settings
from .wrapping import (
    build_around,
    check_embedding_width,
    check_head_rows,
    check_wrap_arguments,
    init_new_token_row,
    kernel_implementations,
)


def _check_family(vlm: PreTrainedModel) -> None:
    family = getattr(vlm.config, "model_type", None)
    if family in SUPPORTED_VLM_FAMILIES:
        missing = [
            name
            for name, ok in (
                ("get_image_features", hasattr(vlm, "get_image_features")),
                ("config.image_token_id", getattr(vlm.config, "image_token_id", None) is not None),
                ("get_text_config()", hasattr(vlm.config, "get_text_config")),
            )
            if not ok
        ]
        if not missing:
            return
        reason = f"the model lacks {missing}"
    else:
        reason = UNSUPPORTED_VLM_FAMILIES.get(family, "no DriveCode image path for this family")
    raise ValueError(
        f"wrap_pretrained_vlm: {type(vlm).__name__} (model_type={family!r}) is not supported: {reason}. Supported "
        f"families: {sorted(SUPPORTED_VLM_FAMILIES)}; for a text-only causal LM use wrap_pretrained_lm."
    )


def wrap_pretrained_vlm(
    model_or_folder: str | os.PathLike | PreTrainedModel,
    processor: str | os.PathLike | ProcessorMixin | None = None,
    number_mode: str = "drivecode",
    *,
    number_config: dict | None = None,
    pad_to_multiple_of: int | None = None,
    **config_kwargs,
) -> tuple[DriveCodeVLMForConditionalGeneration, DriveCodeVLMProcessor]:
    r"""
    Wrap a pretrained image-text-to-text model into a [`DriveCodeVLMForConditionalGeneration`].

    Args:
        model_or_folder (`str`, `os.PathLike` or `PreTrainedModel`):
            A folder or Hub id of an image-text-to-text checkpoint (e.g. a llava-hf LLaVA-NeXT), or the loaded
            model (`LlavaNextForConditionalGeneration`, ...).
        processor (`str`, `os.PathLike` or `ProcessorMixin`, *optional*):
            The VLM's processor (or its folder); defaults to the one in `model_or_folder`. Its tokenizer gets
            `<number_token>`. A [`DriveCodeVLMProcessor`] gives its VLM processor and, without `number_config`,
            its number rules (its `number_mode` must be `number_mode`).
        number_mode (`str`, *optional*, defaults to `"drivecode"`):
            One of the arms in `DriveCodeConfig.number_mode`.
        number_config (`dict`, *optional*):
            Number rules for the processor ([`NumberTextConfig`] fields).
        pad_to_multiple_of (`int`, *optional*):
            Passed to `resize_token_embeddings`.
        config_kwargs:
            Further `DriveCodeConfig` fields (loss weights, ...); another name is refused.

    Returns:
        `(model, processor)`: the model (the VLM's device and dtype; number path fresh, in fp32) and a
        [`DriveCodeVLMProcessor`] around the VLM's processor.
    """
    if processor is None:
        if not isinstance(model_or_folder, (str, os.PathLike)):
            raise ValueError(
                "wrap_pretrained_vlm: pass `processor` when `model_or_folder` is a loaded model."
            )
        processor = model_or_folder
    if isinstance(processor, (str, os.PathLike)):
        processor = AutoProcessor.from_pretrained(processor)
    drivecode_given = processor if isinstance(processor, DriveCodeVLMProcessor) else None
    if drivecode_given is not None:
        processor = processor.vlm_processor
    vlm = model_or_folder
    if isinstance(vlm, (str, os.PathLike)):
        vlm = AutoModelForImageTextToText.from_pretrained(vlm)
    set_here = {"text_config": "from the VLM", "vlm_config": "from the VLM", "number_token_id": "from the tokenizer",
                "tie_word_embeddings": "from the VLM"}  # fmt: skip
    check_wrap_arguments("wrap_pretrained_vlm", vlm, number_mode, config_kwargs, DriveCodeVLMConfig, set_here)
    _check_family(vlm)
    check_supported_base(vlm.config.get_text_config(), "wrap_pretrained_vlm")
    check_embedding_width("wrap_pretrained_vlm", vlm, vlm.config.get_text_config())
    if drivecode_given is not None:
        # Its VLM processor is wrapped again, with its number rules (a fitted normalization) unless others are given.
        if drivecode_given.number_mode != number_mode:
            raise ValueError(
                f"wrap_pretrained_vlm: the DriveCodeVLMProcessor passed has number_mode="
                f"{drivecode_given.number_mode!r} but number_mode={number_mode!r}; pass number_mode="
                f"{drivecode_given.number_mode!r} (or its VLM processor, processor.vlm_processor, for another arm)."
            )
        if number_config is None:
            number_config = drivecode_given.number_config
    extra = sorted(set(processor.get_attributes()) - {"image_processor", "tokenizer"})
    if extra:
        raise ValueError(
            f"wrap_pretrained_vlm: {type(processor).__name__} has sub-processors {extra} that DriveCodeVLMProcessor "
            f"does not carry (only image_processor and tokenizer)."
        )

    # (before the tokenizer gets `<number_token>`: each raised after it had, the second with IndexError)
    image_token_id = getattr(processor, "image_token_id", None)
    if image_token_id is not None and image_token_id != vlm.config.image_token_id:
        raise ValueError(
            f"wrap_pretrained_vlm: the processor's image token id {image_token_id} is not the model's "
            f"config.image_token_id={vlm.config.image_token_id}; pass the model's own processor."
        )
    tokenizer = processor.tokenizer
    check_head_rows("wrap_pretrained_vlm", vlm, tokenizer.get_vocab().get(NUMBER_TOKEN, len(tokenizer)))

    tokenizer_size = len(processor.tokenizer)
    drivecode_processor = DriveCodeVLMProcessor(
        image_processor=processor.image_processor,
        tokenizer=processor.tokenizer,
        vlm_processor_class=type(processor).__name__,
        vlm_processor_kwargs=vlm_processor_settings(processor),
        number_config=number_config,
        number_mode=number_mode,
        chat_template=processor.chat_template,
    )
    if drivecode_processor.image_token_id != vlm.config.image_token_id:
        raise ValueError(
            f"wrap_pretrained_vlm: the processor's image token id {drivecode_processor.image_token_id} is not the "
            f"model's config.image_token_id={vlm.config.image_token_id}; pass the model's own processor."
        )
    number_token_id = drivecode_processor.number_token_id
    init_new_token_row(vlm, processor.tokenizer, number_token_id, tokenizer_size, pad_to_multiple_of)

    implementations = kernel_implementations(vlm)
    config = DriveCodeVLMConfig(
        vlm_config=vlm.config, number_token_id=number_token_id, number_mode=number_mode, **config_kwargs
    )
    model = build_around(DriveCodeVLMForConditionalGeneration, config, vlm, implementations)
    model.config.vlm_config = vlm.config
    model.config.text_config = vlm.config.get_text_config()
    model._no_split_modules = vlm._no_split_modules
    model.tie_weights()
    return model, drivecode_processor


__all__ = ["wrap_pretrained_vlm"]
