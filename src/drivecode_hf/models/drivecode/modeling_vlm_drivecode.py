"""DriveCode on a pretrained image-text-to-text model (LLaVA-NeXT, the paper's base; Idefics3).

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
from transformers.cache_utils import Cache
from transformers.utils.deprecation import deprecate_kwarg

from .configuration_vlm_drivecode import DriveCodeVLMConfig
from .modeling_drivecode import (
    DriveCodeForCausalLM,
    DriveCodeNumberHead,
    DriveCodeNumberProjector,
    DriveCodePreTrainedModel,
    check_supported_base,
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
        if config.vlm_config is None:
            raise ValueError(
                "DriveCodeVLMForConditionalGeneration: config.vlm_config is None; build the model with "
                "`drivecode_hf.wrap_pretrained_vlm` (or give the config of the image-text-to-text model)."
            )
        # (the VLM's decoder is fed inputs_embeds too: before, a base the text model refuses was built and wrapped)
        check_supported_base(config.vlm_config.get_text_config(), type(self).__name__)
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

    def set_attn_implementation(self, attn_implementation, *args, **kwargs):
        # The VLM's flat `{"text_config": ..., "vision_config": ...}` under `vlm_config`, as `from_pretrained` takes it.
        attn_implementation = self.config.nest_attn_implementation(attn_implementation)
        return super().set_attn_implementation(attn_implementation, *args, **kwargs)

    @deprecate_kwarg("past_key_values", "5.40.0", new_name="cache")  # as the parent's forward
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        number_values: torch.FloatTensor | None = None,
        number_pair_ids: torch.LongTensor | None = None,
        labels: torch.LongTensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        image_sizes: torch.LongTensor | None = None,
        pixel_attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Cache | None = None,
        inputs_embeds: torch.FloatTensor | None = None,
        use_cache: bool | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | list[int] | None = None,
        return_dict: bool | None = None,
        logits_to_keep: int | torch.Tensor = 0,
        **kwargs,
    ):
        r"""
        [`DriveCodeForCausalLM.forward`], plus the image inputs of the VLM families that need more than
        `pixel_values` / `image_sizes`:

        pixel_attention_mask (`torch.Tensor` of shape `(batch_size, num_images, height, width)`, *optional*):
            Idefics3 / SmolVLM: which pixels of each (padded) image are real, as their processor returns it.
        """
        # Named here so that `generate` and `Trainer` pass it; read by `embed_images` within this call.
        self._extra_image_inputs = {"pixel_attention_mask": pixel_attention_mask}
        try:
            return super().forward(
                input_ids=input_ids,
                attention_mask=attention_mask,
                number_values=number_values,
                number_pair_ids=number_pair_ids,
                labels=labels,
                pixel_values=pixel_values,
                image_sizes=image_sizes,
                position_ids=position_ids,
                cache=cache,
                inputs_embeds=inputs_embeds,
                use_cache=use_cache,
                output_attentions=output_attentions,
                output_hidden_states=output_hidden_states,
                return_dict=return_dict,
                logits_to_keep=logits_to_keep,
                **kwargs,
            )
        finally:
            self._extra_image_inputs = {}

    def _expand_inputs_for_generation(
        self,
        expand_size: int = 1,
        is_encoder_decoder: bool = False,
        input_ids: torch.LongTensor | None = None,
        **model_kwargs,
    ):
        # transformers 5.27.1 repeats every generate input along dim 0; its image pre-encoding, which keeps each
        # row's images together, is off here. LLaVA-NeXT's `pixel_values` / `image_sizes` hold one entry per image
        # (Idefics3's one per row): when a row holds several images, each copy of the row must get all of them.
        names = ("pixel_values", "image_sizes")
        if expand_size > 1 and input_ids is not None and all(model_kwargs.get(k) is not None for k in names):
            index = self._image_index_per_row(
                input_ids, model_kwargs["pixel_values"], model_kwargs["image_sizes"]
            )
            if index is not None:
                images = {k: model_kwargs.pop(k) for k in names}
                input_ids, model_kwargs = super()._expand_inputs_for_generation(
                    expand_size=expand_size,
                    is_encoder_decoder=is_encoder_decoder,
                    input_ids=input_ids,
                    **model_kwargs,
                )
                order = [image for row in index for _ in range(expand_size) for image in row]
                order = torch.tensor(order, dtype=torch.long, device=images["pixel_values"].device)
                model_kwargs.update({k: v[order.to(v.device)] for k, v in images.items()})
                return input_ids, model_kwargs
        return super()._expand_inputs_for_generation(
            expand_size=expand_size,
            is_encoder_decoder=is_encoder_decoder,
            input_ids=input_ids,
            **model_kwargs,
        )

    def _image_index_per_row(
        self, input_ids: torch.LongTensor, pixel_values: torch.FloatTensor, image_sizes: torch.LongTensor
    ) -> list[list[int]] | None:
        """The images of each row, in order; `None` when every row holds at most one (dim 0 is then per row)."""
        tokens = (input_ids == self.config.vlm_config.image_token_id).sum(-1).tolist()  # per row
        if sum(n > 0 for n in tokens) == pixel_values.shape[0]:
            return None
        # How many tokens each image fills depends on its size (AnyRes): ask the VLM, as its own generate does.
        features = self.language_model.get_image_features(
            pixel_values=pixel_values, image_sizes=image_sizes, return_dict=True
        ).pooler_output
        lengths, index, image = [len(f) for f in features], [], 0
        for row, n in enumerate(tokens):
            index.append([])
            while n > 0 and image < len(lengths):
                index[-1].append(image)
                n, image = n - lengths[image], image + 1
            if n != 0:
                raise ValueError(
                    f"{type(self).__name__}.generate: row {row} holds {tokens[row]} image tokens, which the images "
                    f"given ({len(lengths)}, {lengths} tokens each, in order) do not fill."
                )
        return index

    def embed_images(
        self,
        input_ids: torch.LongTensor,
        inputs_embeds: torch.FloatTensor,
        pixel_values: torch.FloatTensor,
        image_sizes: torch.LongTensor | None,
    ) -> torch.FloatTensor:
        """The VLM's image features (its tower, projector, AnyRes packing) at its `<image>` positions."""
        image_inputs = {"image_sizes": image_sizes, **getattr(self, "_extra_image_inputs", {})}
        # LLaVA-NeXT cannot unpad its tiles without the sizes; Idefics3 treats a missing pixel mask as all real.
        if "image_sizes" in self.config.image_input_names and image_sizes is None:
            raise ValueError(
                f"DriveCodeVLMForConditionalGeneration: pixel_values need image_sizes for "
                f"{self.config.vlm_config.model_type!r} (as its processor returns them)."
            )
        names = self.config.image_input_names
        kwargs = {name: image_inputs[name] for name in names if image_inputs.get(name) is not None}
        outputs = self.language_model.get_image_features(
            pixel_values=pixel_values, return_dict=True, **kwargs
        )
        features = outputs.pooler_output  # list of (n_tokens_i, d), or (num_images, n_tokens, d)
        if isinstance(features, torch.Tensor):
            features = [features.reshape(-1, features.shape[-1])]  # (num_images * n_tokens, d)
        image_token_id = self.config.vlm_config.image_token_id
        return scatter_image_features(
            input_ids, inputs_embeds, list(features), image_token_id, owner=type(self).__name__
        )


__all__ = ["DriveCodeVLMForConditionalGeneration"]
