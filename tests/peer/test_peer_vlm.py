"""transformers' own model test suite (`ModelTesterMixin`, `ConfigTester`) on `DriveCodeVLMForConditionalGeneration`
over a tiny LLaVA-NeXT (the paper's base), with images and numbers in every input.

The mixins come from the transformers sdist (see `test_peer_modeling.py`, whose loader this file reuses). Every row
holds one image (a 16x16 image on 8 px tiles: 24 `<image>` tokens) and two `<number_token>`s, so each mixin test
that runs a forward runs the VLM's vision tower, projector and AnyRes packing and DriveCode's number path.
Skips say why, one by one.
"""

from __future__ import annotations

import json
import os
import sys
import unittest
from contextlib import contextmanager
from unittest import mock

import pytest
import torch
from transformers import LlavaNextConfig

from drivecode_hf import DriveCodeVLMConfig, DriveCodeVLMForConditionalGeneration

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import test_peer_modeling as peer  # noqa: E402  (the mixin loader; its test classes stay in its own module)

# ~95 s on this 2-core machine (the mixin runs every test on a VLM): kept out of the default run.
pytestmark = pytest.mark.slow

NUMBER_TOKEN_ID = 7
IMAGE_TOKEN_ID = 3


def _vlm_config() -> LlavaNextConfig:
    return LlavaNextConfig(
        text_config=dict(peer.TEXT_CONFIGS["llama"]),
        vision_config={
            "model_type": "clip_vision_model",
            "image_size": 8,
            "patch_size": 4,
            "hidden_size": 32,
            "intermediate_size": 37,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "projection_dim": 32,
        },
        image_token_id=IMAGE_TOKEN_ID,
        image_grid_pinpoints=[[16, 16]],
        vision_feature_layer=-2,
        vision_feature_select_strategy="default",
    )


# A 16x16 image on the [[16, 16]] pinpoint: the 2x2 global view, then the 4x4 local map with a newline per row.
IMAGE_TOKENS = 2 * 2 + 4 * (4 + 1)


class DriveCodeVLMModelTester:
    def __init__(self, parent, batch_size: int = 3, seq_length: int = 34, is_training: bool = True):
        self.parent = parent
        self.batch_size = batch_size
        self.seq_length = seq_length
        self.is_training = is_training
        self.vocab_size = peer.TEXT_CONFIGS["llama"]["vocab_size"]
        self.hidden_size = 32
        self.num_hidden_layers = 2
        self.num_attention_heads = 4
        self.with_numbers = True

    def get_config(self) -> DriveCodeVLMConfig:
        return DriveCodeVLMConfig(vlm_config=_vlm_config(), number_token_id=NUMBER_TOKEN_ID)

    def prepare_config_and_inputs_for_common(self):
        input_ids = peer.ids_tensor([self.batch_size, self.seq_length], self.vocab_size - 8) + 8
        input_ids[:, 1 : 1 + IMAGE_TOKENS] = IMAGE_TOKEN_ID  # one image per row, after the first token
        attention_mask = torch.ones_like(input_ids)
        attention_mask[0, 0] = 0  # a padded first position in one row
        inputs = {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "pixel_values": peer._modeling_common.floats_tensor([self.batch_size, 5, 3, 8, 8]),
            "image_sizes": torch.tensor([[16, 16]] * self.batch_size),
        }
        if self.with_numbers:
            number_values = torch.full(input_ids.shape, float("nan"))
            for row in range(self.batch_size):
                for position in (IMAGE_TOKENS + 2, IMAGE_TOKENS + 3 + row):
                    input_ids[row, position] = NUMBER_TOKEN_ID
                    number_values[row, position] = (row + 1) * 1.5 - position * 0.25
            inputs["number_values"] = number_values
        return self.get_config(), inputs


class DriveCodeVLMPeerTest(peer.ModelTesterMixin, unittest.TestCase):
    all_model_classes = (DriveCodeVLMForConditionalGeneration,)
    test_missing_keys = False  # as for the text models: a bare VLM folder has no DriveCode config
    additional_model_inputs = ["number_values", "pixel_values", "image_sizes"]
    _is_composite = True
    test_can_init_all_missing_weights_before_2023 = True

    def setUp(self):
        patcher = mock.patch.dict(
            peer._modeling_common.MODEL_FOR_CAUSAL_LM_MAPPING_NAMES,
            {"drivecode_vlm": "DriveCodeVLMForConditionalGeneration"},
        )
        patcher.start()
        self.addCleanup(patcher.stop)
        self.model_tester = DriveCodeVLMModelTester(self)
        serialised = json.loads(self.model_tester.get_config().to_json_string())
        self.config_tester = peer.ConfigTester(
            self,
            config_class=DriveCodeVLMConfig,
            has_text_modality=False,
            common_properties=["number_token_id", "number_mode", "vlm_config"],
            vlm_config=serialised["vlm_config"],
            number_token_id=NUMBER_TOKEN_ID,
            number_mode="xval",
        )

    def _prepare_for_class(self, inputs_dict, model_class, return_labels=False):
        inputs_dict = super()._prepare_for_class(inputs_dict, model_class, return_labels=return_labels)
        if return_labels:
            labels = inputs_dict["input_ids"].clone()
            labels[labels == IMAGE_TOKEN_ID] = -100
            labels[inputs_dict["attention_mask"] == 0] = -100
            inputs_dict["labels"] = labels
        return inputs_dict

    @contextmanager
    def _plain_text_inputs(self):
        self.model_tester.with_numbers = False
        try:
            yield
        finally:
            self.model_tester.with_numbers = True

    def test_config(self):
        self.config_tester.run_common_tests()

    def test_inputs_embeds(self):
        # `inputs_embeds` carry no token ids: the model cannot place numbers nor images there and refuses them
        # (`DriveCodeForCausalLM.forward`); the mixin's test runs on text-only rows, which still go through the VLM.
        with self._plain_text_inputs():
            original = self.model_tester.prepare_config_and_inputs_for_common

            def text_only():
                config, inputs = original()
                inputs["input_ids"][inputs["input_ids"] == IMAGE_TOKEN_ID] = 9
                return config, {k: v for k, v in inputs.items() if k not in ("pixel_values", "image_sizes")}

            with mock.patch.object(self.model_tester, "prepare_config_and_inputs_for_common", text_only):
                super().test_inputs_embeds()

    def test_images_and_numbers_reach_the_output(self):
        config, inputs = self.model_tester.prepare_config_and_inputs_for_common()
        model = DriveCodeVLMForConditionalGeneration(config).eval()
        with torch.no_grad():
            reference = model(**inputs).logits
            other_pixels = model(**{**inputs, "pixel_values": inputs["pixel_values"] + 1}).logits
            other_numbers = model(**{**inputs, "number_values": inputs["number_values"] * 3}).logits
        self.assertFalse(torch.allclose(reference, other_pixels))
        self.assertFalse(torch.allclose(reference, other_numbers))

    def test_eager_matches_sdpa_on_images_and_numbers(self):
        # The mixin's eager-vs-SDPA test rewrites every integer input of shape (batch, n) into token ids, which
        # turns `image_sizes` into [0, 3]-like sizes the AnyRes packing cannot divide by; the same check here.
        config, inputs = self.model_tester.prepare_config_and_inputs_for_common()
        outputs = {}
        for implementation in ("eager", "sdpa"):
            torch.manual_seed(0)
            model = DriveCodeVLMForConditionalGeneration(config).eval()
            model.set_attn_implementation(implementation)
            with torch.no_grad():
                outputs[implementation] = model(**inputs)
        real = inputs["attention_mask"].bool()  # a fully masked (padded) position has no defined output
        for name in ("logits", "number_predictions"):
            eager, sdpa = getattr(outputs["eager"], name)[real], getattr(outputs["sdpa"], name)[real]
            torch.testing.assert_close(eager, sdpa, rtol=1e-4, atol=1e-5)

    def _skip_training_gradient_checkpointing(self):
        self.skipTest(
            reason="the CLIP tower's last layer and post_layernorm are not read at vision_feature_layer=-2 (as in the "
            "llava-hf CLIP checkpoints), so they get no gradient; the stock LLaVA-NeXT has the same unused weights"
        )

    test_training_gradient_checkpointing = _skip_training_gradient_checkpointing
    test_training_gradient_checkpointing_use_reentrant_true = _skip_training_gradient_checkpointing
    test_training_gradient_checkpointing_use_reentrant_false = _skip_training_gradient_checkpointing

    def test_tied_weights_keys(self):
        self.skipTest(
            reason="tying is the wrapped VLM's own (vlm_config.tie_word_embeddings); the mixin sets it on the DriveCode "
            "wrapper's config, which the VLM does not read"
        )

    def test_can_set_attention_dynamically_composite_model(self):
        self.skipTest(
            reason="config.text_config is the VLM's own text config object (one object, so that resizing the VLM "
            "updates both), so the sub-config graph is not the tree this test walks"
        )

    def test_causal_lm_loss_honors_shift_labels(self):
        self.skipTest(
            reason="DriveCode refuses `shift_labels` with a clear error (see test_peer_modeling.py)"
        )

    def test_generation_tester_mixin_inheritance(self):
        self.skipTest(reason="transformers' GenerationTesterMixin is not shipped in the sdist")


def _skip_eager_matches_sdpa(self, *args, **kwargs):
    self.skipTest(
        reason="see test_eager_matches_sdpa_on_images_and_numbers (the mixin rewrites image_sizes as ids)"
    )


for _name in dir(peer.ModelTesterMixin):
    if _name.startswith("test_eager_matches_sdpa_inference_"):  # the mixin's parameterized expansions
        setattr(DriveCodeVLMPeerTest, _name, _skip_eager_matches_sdpa)
