"""DriveCode on a pretrained image-text-to-text model (LLaVA-NeXT, the paper's base; LLaVA).

Owns `DriveCodeVLMForConditionalGeneration`: `language_model` is the *whole* pretrained VLM (its vision tower,
projector, image newline, image-token scheme and LM head, weights as they were), and DriveCode adds only the
number projector and the number head. Everything else (the number-embedding swap, the joint loss, number-aware
generation, saving) is `DriveCodeForCausalLM`'s, unchanged; this class only

  * builds the VLM from `config.vlm_config` (`AutoModelForImageTextToText`), and
  * embeds images the VLM's way: its public `get_image_features`, scattered at its `image_token_id`
    positions, so that the decoder then runs on `inputs_embeds` with both numbers and images in place.

Images enter at prefill only (transformers drops `pixel_values` / `image_sizes` after the first step of a cached
`generate`), so the number feedback of the decode steps is `DriveCodeForCausalLM`'s, with the image in the cache.

This file travels with every saved checkpoint (remote code): it imports only torch, transformers and siblings.
"""

from __future__ import annotations

import torch
from transformers import AutoModelForImageTextToText

from .configuration_vlm_drivecode import DriveCodeVLMConfig
from .modeling_drivecode import (
    DriveCodeForCausalLM,
    DriveCodeNumberHead,
    DriveCodeNumberProjector,
    DriveCodePreTrainedModel,
)
from .vision_drivecode import scatter_image_features


class DriveCodeVLMForConditionalGeneration(DriveCodeForCausalLM):
    r"""
    A pretrained VLM with the DriveCode number path.

    `language_model` is the wrapped image-text-to-text model (built from `config.vlm_config`; its checkpoint's
    weights live under `language_model.*`), `number_projector` embeds each number's value, `number_head`
    regresses a number from the VLM decoder's last hidden state. Inputs are `DriveCodeForCausalLM`'s plus the
    VLM's image inputs (`pixel_values`, `image_sizes` for LLaVA-NeXT), as `DriveCodeVLMProcessor` returns them.
    """

    config_class = DriveCodeVLMConfig
    config: DriveCodeVLMConfig
    # "text" only (inherited): `generate` must not pre-encode images, `embed_inputs` embeds them at prefill.

    def __init__(self, config: DriveCodeVLMConfig):
        # Not `super().__init__`: that would also allocate a second, text-only LM from `text_config`.
        DriveCodePreTrainedModel.__init__(self, config)
        self.language_model = AutoModelForImageTextToText.from_config(config.vlm_config)
        self.number_projector = DriveCodeNumberProjector(config)
        self.number_head = DriveCodeNumberHead(config)
        self._no_split_modules = self.language_model._no_split_modules
        self.vision = None  # the VLM's own image path is used, not DriveCode's
        self.post_init()

    def save_pretrained(self, save_directory, *args, **kwargs):
        if self._auto_class is not None:
            auto_map = dict(getattr(self.config, "auto_map", None) or {})
            reference = f"{type(self).__module__.split('.')[-1]}.{type(self).__name__}"
            auto_map.setdefault("AutoModel", reference)
            auto_map.setdefault("AutoModelForImageTextToText", reference)
            self.config.auto_map = auto_map
        return super().save_pretrained(save_directory, *args, **kwargs)

    def embed_images(
        self,
        input_ids: torch.LongTensor,
        inputs_embeds: torch.FloatTensor,
        pixel_values: torch.FloatTensor,
        image_sizes: torch.LongTensor | None,
    ) -> torch.FloatTensor:
        """The VLM's image features (its tower, projector, AnyRes packing) at its `<image>` positions."""
        image_inputs = {"image_sizes": image_sizes}
        missing = [name for name in self.config.image_input_names if image_inputs.get(name) is None]
        if missing:
            raise ValueError(
                f"DriveCodeVLMForConditionalGeneration: pixel_values need {missing} for "
                f"{self.config.vlm_config.model_type!r} (as its processor returns them)."
            )
        kwargs = {name: image_inputs[name] for name in self.config.image_input_names}
        outputs = self.language_model.get_image_features(
            pixel_values=pixel_values, return_dict=True, **kwargs
        )
        features = outputs.pooler_output  # list of (n_tokens_i, d), or (num_images, n_tokens, d)
        if isinstance(features, torch.Tensor):
            features = [features.reshape(-1, features.shape[-1])]  # (num_images * n_tokens, d)
        image_token_id = self.config.vlm_config.image_token_id
        return scatter_image_features(input_ids, inputs_embeds, list(features), image_token_id)


__all__ = ["DriveCodeVLMForConditionalGeneration"]
