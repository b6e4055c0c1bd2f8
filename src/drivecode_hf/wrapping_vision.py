"""Turn a pretrained decoder LM and a pretrained vision encoder (folders or loaded models) into a DriveCode VLM.

Not part of the remote-code set: it is what a user runs once, before training. The text side is
`wrap_pretrained_lm` (adds `<number_token>`, fresh number projector and head); this adds `<image>`, the
pretrained vision tower, a fresh 2-layer projector and newline, and a matching `DriveCodeProcessor` with a
`DriveCodeImageProcessor` (tile size, patch size and normalisation taken from the vision encoder).
"""

from __future__ import annotations

import os
from types import SimpleNamespace

from transformers import AutoConfig, AutoModel, PreTrainedModel, PreTrainedTokenizerBase
from transformers.image_processing_utils import ImageProcessingMixin
from transformers.utils import logging

from .models.drivecode.configuration_drivecode import DriveCodeConfig
from .models.drivecode.image_processing_drivecode import IMAGE_TOKEN, DriveCodeImageProcessor, add_image_token
from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
from .models.drivecode.processing_drivecode import DriveCodeProcessor
from .models.drivecode.vision_drivecode import DriveCodeVisionModule
from .wrapping import check_wrap_arguments, init_new_token_row, wrap_pretrained_lm


def load_vision_tower(vision_model: str | os.PathLike | PreTrainedModel) -> PreTrainedModel:
    """A vision encoder from a folder: the vision half of a dual encoder (SigLIP, CLIP) or a vision model as is."""
    if isinstance(vision_model, PreTrainedModel):
        tower = vision_model
        if hasattr(tower.config, "vision_config") and hasattr(tower, "vision_model"):
            # A loaded dual encoder: rebuild its vision half as a standalone model with the same weights.
            standalone = AutoModel.from_config(tower.config.vision_config)
            prefix = "vision_model."
            state = {k[len(prefix) :]: v for k, v in tower.state_dict().items() if k.startswith(prefix)}
            missing, unexpected = standalone.load_state_dict(state, strict=False)
            if unexpected or [k for k in missing if "position_ids" not in k]:
                raise ValueError(
                    f"load_vision_tower: cannot map {type(tower).__name__}'s vision weights "
                    f"(missing {missing[:3]}, unexpected {unexpected[:3]}); pass the folder instead."
                )
            tower = standalone
        return tower
    config = AutoConfig.from_pretrained(vision_model)
    vision_config = getattr(config, "vision_config", None)
    if vision_config is not None:
        # SigLIP / CLIP folder: the vision model class loads the `vision_model.*` half and ignores the text half.
        vision_class = type(AutoModel.from_config(vision_config))
        # The text half's weights are expected to be left out: keep the load report quiet about them.
        verbosity = logging.get_verbosity()
        logging.set_verbosity_error()
        try:
            return vision_class.from_pretrained(vision_model, config=vision_config)
        finally:
            logging.set_verbosity(verbosity)
    return AutoModel.from_pretrained(vision_model)


def _image_statistics(vision_model, tower: PreTrainedModel) -> dict:
    """`image_mean` / `image_std` / `resample` from the vision encoder's `preprocessor_config.json`: in its folder (or
    Hub repo), or in the one a loaded encoder came from (`name_or_path`).

    Without one, `DriveCodeImageProcessor` normalises with SigLIP's statistics (mean = std = 0.5), right for a
    SigLIP tower only: another tower (CLIP's mean is 0.48, 0.46, 0.41) would see every image shifted and scaled,
    with no error, so it is refused.
    """
    source = vision_model if isinstance(vision_model, (str, os.PathLike)) else vision_model.name_or_path
    try:
        data, _ = ImageProcessingMixin.get_image_processor_dict(os.fspath(source)) if source else ({}, None)
    except OSError:
        data = {}
    found = {k: data[k] for k in ("image_mean", "image_std", "resample") if k in data}
    model_type = tower.config.model_type
    if "image_mean" not in found and not model_type.startswith("siglip"):
        raise ValueError(
            f"wrap_pretrained_vision_lm: no preprocessor_config.json with image_mean / image_std for the "
            f"{model_type!r} vision tower ({f'none in {source}' if source else 'a loaded model without name_or_path'});"
            " the images would be normalised with SigLIP's mean = std = 0.5. Pass the encoder's folder (or Hub id) "
            "holding its image processor's preprocessor_config.json (save the image processor there first)."
        )
    return found


def wrap_pretrained_vision_lm(
    language_model: str | os.PathLike | PreTrainedModel,
    vision_model: str | os.PathLike | PreTrainedModel,
    tokenizer: str | os.PathLike | PreTrainedTokenizerBase | None = None,
    *,
    number_mode: str = "drivecode",
    image_grid_pinpoints: list[list[int]] | None = None,
    vision_feature_layer: int | list[int] = -1,
    vision_feature_select_strategy: str = "full",
    **config_kwargs,
) -> tuple[DriveCodeForCausalLM, DriveCodeProcessor]:
    r"""
    Wrap a pretrained decoder LM and a pretrained vision encoder into a [`DriveCodeForCausalLM`] with vision.

    Args:
        language_model (`str`, `os.PathLike` or `PreTrainedModel`):
            Folder of a causal LM, or a loaded one.
        vision_model (`str`, `os.PathLike` or `PreTrainedModel`):
            Folder of a vision encoder (a SigLIP / CLIP dual encoder, whose vision half is used, or any model
            `AutoModel` loads whose config has `image_size` and `patch_size`), or a loaded one. Its image
            processor's `preprocessor_config.json` (in that folder, or the one a loaded model came from) gives the
            images' `image_mean` / `image_std` / `resample`; only a SigLIP tower may go without (its 0.5 / 0.5).
        tokenizer (`str`, `os.PathLike` or `PreTrainedTokenizerBase`, *optional*):
            Defaults to the LM folder's. `<number_token>` and `<image>` are added (embeddings resized).
        number_mode (`str`, *optional*, defaults to `"drivecode"`):
            One of the arms in `DriveCodeConfig.number_mode`.
        image_grid_pinpoints (`list[list[int]]`, *optional*):
            AnyRes resolutions; defaults to the paper's multiples of the encoder's `image_size`.
        vision_feature_layer, vision_feature_select_strategy:
            See [`DriveCodeConfig`].
        config_kwargs:
            Further `DriveCodeConfig` fields; another name is refused.

    Returns:
        `(model, processor)`: the model (the LM's device and dtype, the vision tower's too; projector and newline
        freshly initialised) and a `DriveCodeProcessor` whose image processor matches the tower.
    """
    check_wrap_arguments("wrap_pretrained_vision_lm", language_model, number_mode, config_kwargs)
    tower = load_vision_tower(vision_model)
    # (before the tokenizer is changed: it may refuse the tower)
    statistics = _image_statistics(vision_model, tower)
    # The vision fields too, as the config checks them below (a bad one was refused only after the tokenizer and the
    # LM had taken <number_token> and <image>)
    DriveCodeConfig.validate_vision_path(
        SimpleNamespace(
            vision_config=tower.config,
            image_grid_pinpoints=image_grid_pinpoints,
            vision_feature_layer=vision_feature_layer,
            vision_feature_select_strategy=vision_feature_select_strategy,
            text_config=None,
            image_token_id=None,
            number_token_id=None,
        )
    )
    model, tokenizer = wrap_pretrained_lm(language_model, tokenizer, number_mode=number_mode, **config_kwargs)
    vision_config = tower.config

    tokenizer_size = len(tokenizer)
    image_token_id = add_image_token(tokenizer)
    init_new_token_row(model.language_model, tokenizer, image_token_id, tokenizer_size)
    model.config.text_config = model.language_model.config

    config = model.config
    config.vision_config = vision_config
    config.image_token_id = image_token_id
    config.image_grid_pinpoints = image_grid_pinpoints
    config.vision_feature_layer = vision_feature_layer
    config.vision_feature_select_strategy = vision_feature_select_strategy
    config.validate_vision_path()

    parameter = next(model.language_model.parameters())
    vision = DriveCodeVisionModule(config, vision_tower=tower)
    for module in vision.multi_modal_projector.modules():
        model._init_weights(module)
    vision.multi_modal_projector.to(device=parameter.device, dtype=parameter.dtype)
    vision.image_newline.data = vision.image_newline.data.to(device=parameter.device, dtype=parameter.dtype)
    # The LM's dtype too, as the saved folder loads it (its config's one `dtype`): a float32 SigLIP beside a bfloat16
    # LM would otherwise feed float32 features to the bfloat16 projector (a dtype error at every image).
    vision.vision_tower.to(device=parameter.device, dtype=parameter.dtype)
    model.vision = vision
    tower_no_split = getattr(tower, "_no_split_modules", None) or []
    model._no_split_modules = list(model._no_split_modules or []) + list(tower_no_split)

    image_processor = DriveCodeImageProcessor(
        size={"height": vision_config.image_size, "width": vision_config.image_size},
        patch_size=vision_config.patch_size,
        image_grid_pinpoints=config.image_grid_pinpoints,
        **statistics,
    )
    processor = DriveCodeProcessor(
        tokenizer=tokenizer, image_processor=image_processor, number_mode=number_mode
    )
    return model, processor


__all__ = ["IMAGE_TOKEN", "add_image_token", "load_vision_tower", "wrap_pretrained_vision_lm"]
