"""transformers' own model test suite (`ModelTesterMixin`, `ConfigTester`) run against `DriveCodeForCausalLM`.

The mixins come from the transformers sdist of the installed version, extracted by
`tests/peer/fetch_transformers_tests.py` into `tests/peer/_transformers_tests/` (git-ignored). A missing tree
is fetched once per session; when that is impossible (no index, no pip) the tests fail with the command to run,
they never pass silently.

Two bases, Llama (untied head) and GPT-2 (tied head), tiny configs. The inputs hold `<number_token>` positions
with their `number_values`, so every mixin test that runs a forward also runs the number projector and head;
only the mixin's `test_inputs_embeds` runs on plain text (see its override for why).

Known gaps: the sdist ships neither `GenerationTesterMixin` nor the export mixin (see the fetch script), and the
mixin's `@slow` tests (flash attention, torch.compile) are deselected with the project's `slow` marker.
"""

from __future__ import annotations

import copy
import json
import os
import resource
import sys
import tempfile
import unittest
from contextlib import contextmanager
from unittest import mock

import pytest
import torch

from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM

_PEER_DIR = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, _PEER_DIR)
import fetch_transformers_tests  # noqa: E402


def _import_mixins():
    modeling_common = fetch_transformers_tests.import_test_module("test_modeling_common")
    configuration_common = fetch_transformers_tests.import_test_module("test_configuration_common")
    return modeling_common, configuration_common


_modeling_common, _configuration_common = _import_mixins()
ModelTesterMixin = _modeling_common.ModelTesterMixin
ids_tensor = _modeling_common.ids_tensor
random_attention_mask = _modeling_common.random_attention_mask
ConfigTester = _configuration_common.ConfigTester

# Small enough for `ConfigTester`'s reload with `text_config={"vocab_size": 20}`, and below every id the
# mixins write into `input_ids` themselves (e.g. clamping to `vocab_size - 16` when shrinking the vocabulary).
NUMBER_TOKEN_ID = 7

TEXT_CONFIGS = {
    "llama": dict(
        model_type="llama",
        vocab_size=99,
        hidden_size=32,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=64,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
        tie_word_embeddings=False,
    ),
    "gpt2": dict(
        model_type="gpt2",
        vocab_size=99,
        n_embd=32,
        n_layer=2,
        n_head=4,
        n_positions=64,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
        tie_word_embeddings=True,
    ),
}


class DriveCodeModelTester:
    """Builds tiny DriveCode configs and inputs with a few `<number_token>` positions per row."""

    def __init__(self, parent, base: str, batch_size: int = 3, seq_length: int = 9, is_training: bool = True):
        self.parent = parent
        self.base = base
        self.batch_size = batch_size
        self.seq_length = seq_length
        self.is_training = is_training
        self.text_config = dict(TEXT_CONFIGS[base])
        self.vocab_size = self.text_config["vocab_size"]
        self.hidden_size = 32
        self.num_hidden_layers = 2
        self.num_attention_heads = 4
        # Switched off by `test_inputs_embeds` (see its override).
        self.with_numbers = True

    def get_config(self) -> DriveCodeConfig:
        return DriveCodeConfig(
            text_config=copy.deepcopy(self.text_config),
            number_token_id=NUMBER_TOKEN_ID,
            number_mode="drivecode",
        )

    def prepare_config_and_inputs(self):
        # Ids from 8 upwards so that the only `<number_token>`s are the ones placed below.
        input_ids = ids_tensor([self.batch_size, self.seq_length], self.vocab_size - NUMBER_TOKEN_ID - 1)
        input_ids = input_ids + NUMBER_TOKEN_ID + 1
        attention_mask = random_attention_mask([self.batch_size, self.seq_length])
        number_values = torch.full((self.batch_size, self.seq_length), float("nan"))
        if self.with_numbers:
            for row in range(self.batch_size):
                # Row r holds numbers at positions 2 and r + 5: a different place in every row.
                for position in {2, min(self.seq_length - 1, 2 + row + 3)}:
                    input_ids[row, position] = NUMBER_TOKEN_ID
                    number_values[row, position] = (row + 1) * 1.5 - position * 0.25
        return self.get_config(), input_ids, attention_mask, number_values

    def prepare_config_and_inputs_for_common(self):
        config, input_ids, attention_mask, number_values = self.prepare_config_and_inputs()
        inputs_dict = {"input_ids": input_ids, "attention_mask": attention_mask}
        if self.with_numbers:
            inputs_dict["number_values"] = number_values
        return config, inputs_dict


class _DriveCodePeerTests(ModelTesterMixin):
    """The mixin's tests for one base; concrete classes below pick the base."""

    base: str = "llama"
    all_model_classes = (DriveCodeForCausalLM,)
    # The mixin's version saves the wrapped LM alone and loads it back *without* a config, which cannot give a
    # DriveCode config (a plain LM folder has a `llama`/`gpt2` config.json and no number token id);
    # `test_correct_missing_keys` below does it with the DriveCode config instead.
    test_missing_keys = False
    additional_model_inputs = ["number_values"]
    _is_composite = False
    # The mixin skips this for configs whose file carries no copyright year >= 2023 (ours carries none).
    test_can_init_all_missing_weights_before_2023 = True

    def setUp(self):
        # `DriveCodeForCausalLM` is registered with `AutoModelForCausalLM` (at runtime, not in transformers'
        # name table): let the mixin see it as the causal-LM head it is, so its causal-LM tests run on it.
        patcher = mock.patch.dict(
            _modeling_common.MODEL_FOR_CAUSAL_LM_MAPPING_NAMES, {"drivecode": "DriveCodeForCausalLM"}
        )
        patcher.start()
        self.addCleanup(patcher.stop)
        self.model_tester = DriveCodeModelTester(self, base=self.base)
        # `ConfigTester` compares each input with its JSON serialisation, so the text config is given in its
        # serialised form (what `to_json_string` writes for this sub-config): the round trip must be a fixed point.
        serialised_text_config = json.loads(self.model_tester.get_config().to_json_string())["text_config"]
        self.config_tester = ConfigTester(
            self,
            config_class=DriveCodeConfig,
            has_text_modality=False,
            common_properties=["number_token_id", "number_mode", "text_config"],
            text_config=serialised_text_config,
            number_token_id=NUMBER_TOKEN_ID,
            number_mode="xval",
            number_loss_weight=0.5,
        )

    def _prepare_for_class(self, inputs_dict, model_class, return_labels=False):
        inputs_dict = super()._prepare_for_class(inputs_dict, model_class, return_labels=return_labels)
        if return_labels:
            # Causal-LM labels (the model shifts); they include `<number_token>` targets, so the number
            # loss (L1 on the values) is part of every training test.
            labels = inputs_dict["input_ids"].clone()
            if "attention_mask" in inputs_dict:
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
        # `inputs_embeds` carry no token ids, so the model cannot place `number_values` and refuses them
        # (by design, see `DriveCodeForCausalLM.forward`); the mixin's test runs on text inputs, and the
        # number path with embeddings is checked in `test_inputs_embeds_matches_input_ids`.
        with self._plain_text_inputs():
            super().test_inputs_embeds()

    def test_inputs_embeds_matches_input_ids(self):
        # The mixin only runs this for base models (MODEL_MAPPING_NAMES), so for a head model it would pass
        # without checking anything. Check it here, with numbers embedded through `embed_inputs`.
        config, inputs_dict = self.model_tester.prepare_config_and_inputs_for_common()
        model = DriveCodeForCausalLM(config).eval()
        inputs = self._prepare_for_class(inputs_dict, DriveCodeForCausalLM)
        input_ids = inputs.pop("input_ids")
        number_values = inputs.pop("number_values")
        with torch.no_grad():
            out_ids = model(input_ids=input_ids, number_values=number_values, **inputs)
            embeds = model.embed_inputs(input_ids, number_values)
            out_embeds = model(inputs_embeds=embeds, **inputs)
        torch.testing.assert_close(out_embeds.logits, out_ids.logits)
        torch.testing.assert_close(out_embeds.number_predictions, out_ids.number_predictions)
        # And the number path is live: the same ids without the projector's embeddings differ.
        with torch.no_grad():
            out_plain = model(inputs_embeds=model.get_input_embeddings()(input_ids), **inputs)
        self.assertFalse(torch.allclose(out_plain.logits, out_ids.logits))

    def test_correct_missing_keys(self):
        # A plain LM checkpoint loads into `language_model.*` with the DriveCode config given; exactly the number
        # path is reported missing (and freshly initialised), every LM weight is loaded.
        config, _ = self.model_tester.prepare_config_and_inputs_for_common()
        model = DriveCodeForCausalLM(config)
        with tempfile.TemporaryDirectory() as tmp:
            model.language_model.save_pretrained(tmp)
            loaded, info = DriveCodeForCausalLM.from_pretrained(tmp, config=config, output_loading_info=True)
        number_path = {
            name for name in model.state_dict() if name.startswith(("number_projector.", "number_head."))
        }
        self.assertEqual(set(info["missing_keys"]), number_path)
        self.assertFalse(info["unexpected_keys"] or info["mismatched_keys"])
        for name, tensor in model.language_model.state_dict().items():
            torch.testing.assert_close(loaded.language_model.state_dict()[name], tensor, rtol=0, atol=0)

    def test_causal_lm_loss_honors_shift_labels(self):
        # `shift_labels` (pre-shifted targets for sequence/context parallelism) cannot carry the number targets:
        # the value of the token after a shard's last position lives in the next shard. If the model refuses
        # `shift_labels` with a clear error, the feature is genuinely absent; if it accepts them, the mixin's
        # check that the loss really uses them must pass.
        config, inputs_dict = self.model_tester.prepare_config_and_inputs_for_common()
        model = DriveCodeForCausalLM(config).eval()
        inputs = self._prepare_for_class(inputs_dict, DriveCodeForCausalLM, return_labels=True)
        try:
            with torch.no_grad():
                model(**inputs, shift_labels=inputs["labels"])
        except ValueError as error:
            if "shift_labels" in str(error):
                self.skipTest(reason=f"DriveCode does not support pre-shifted labels: {error}")
            raise
        super().test_causal_lm_loss_honors_shift_labels()

    def test_sdpa_can_dispatch_composite_models(self):
        # (The mixin's own skip message here says "does not support SDPA", which is not the reason.)
        self.skipTest(
            reason="composite-model variant (vision + text sub-models); these text-only testers set "
            "`_is_composite = False`, so `test_sdpa_can_dispatch_non_composite_models` runs instead"
        )

    def test_generation_tester_mixin_inheritance(self):
        self.skipTest(
            reason="transformers' GenerationTesterMixin (tests/generation/) is not shipped in the sdist, so there is "
            "no generation suite to inherit; DriveCode's number-aware generation has its own tests."
        )


class DriveCodeLlamaModelTest(_DriveCodePeerTests, unittest.TestCase):
    base = "llama"


class DriveCodeGPT2ModelTest(_DriveCodePeerTests, unittest.TestCase):
    base = "gpt2"


# A memory cap: these tests must only ever build tiny models. A config that silently fell back to a full-size
# default (transformers' default text config is a ~7B Llama) would show up here long before it exhausts the machine.
_MEMORY_CAP_BYTES = 2 * 1024**3
_PEAK_RSS_AT_IMPORT = (
    resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
)  # ru_maxrss is in KiB on Linux


@pytest.fixture(autouse=True)
def _memory_cap(request):
    yield
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - _PEAK_RSS_AT_IMPORT
    assert grown < _MEMORY_CAP_BYTES, (
        f"{request.node.nodeid}: peak memory grew by {grown / 1024**3:.2f} GiB during the peer tests "
        f"(cap {_MEMORY_CAP_BYTES / 1024**3:.0f} GiB); a tiny config must have fallen back to a full-size default."
    )
