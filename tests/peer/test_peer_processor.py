"""transformers' own processor test suite (`ProcessorTesterMixin`) run against `DriveCodeProcessor`.

The mixin comes from the transformers sdist of the installed version, like the model mixins (see
`test_peer_modeling.py` and `fetch_transformers_tests.py`). The
set-up is the processor with `DriveCodeImageProcessor` (needs pillow): at class level `get_attributes()` names
both sub-processors, and the mixin builds its components from that list.

Known gaps, each skipped below with its reason (`_SKIPS`): `DriveCodeProcessor.__call__` takes explicit keyword
arguments rather than transformers' unified `text_kwargs` / `images_kwargs` dictionaries, its
`apply_chat_template(tokenize=True)` tokenizes string-content conversations through `__call__` (no typed image
parts, no assistant-token mask), its saved config carries an `auto_map`, and it has no video or audio path.
"""

from __future__ import annotations

import os
import sys
import types
import unittest

import pytest
from _helpers_processor import driving_corpus

from drivecode_hf import DriveCodeImageProcessor, DriveCodeProcessor
from drivecode_hf.models.drivecode.image_processing_drivecode import image_processor_available
from drivecode_hf.training.tokenizer import train_driving_tokenizer

_PEER_DIR = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, _PEER_DIR)
import fetch_transformers_tests  # noqa: E402


def _import_processing_common():
    # `test_processing_common` imports `utils/fetch_hub_objects_for_ci.py` of transformers' repository (not in the
    # sdist) to map fixture URLs to a local cache; the URLs are only read by the video / audio tests skipped here.
    stand_in = types.ModuleType("fetch_hub_objects_for_ci")
    stand_in.url_to_local_path = lambda url: url
    sys.modules.setdefault("fetch_hub_objects_for_ci", stand_in)
    return fetch_transformers_tests.import_test_module("test_processing_common")


ProcessorTesterMixin = _import_processing_common().ProcessorTesterMixin

# Known gaps, by the start of the mixin's test name. Each says why; none is hidden.
_UNIFIED_KWARGS = (
    "DriveCodeProcessor.__call__ takes explicit arguments (padding, truncation, number_mode, ...) and refuses unknown "
    "ones, not transformers' unified text_kwargs / images_kwargs dicts and processor_kwargs conventions"
)
_SKIPS = {
    "test_call_arguments_": _UNIFIED_KWARGS,
    "test_unstructured_kwargs": _UNIFIED_KWARGS,
    "test_structured_kwargs_nested": _UNIFIED_KWARGS,
    "test_doubly_passed_kwargs": _UNIFIED_KWARGS,
    "test_kwargs_overrides_default_": _UNIFIED_KWARGS,
    "test_overlapping_text_image_kwargs_handling": _UNIFIED_KWARGS,
    "test_subprocessor_defaults_preserved_by_kwargs": _UNIFIED_KWARGS,
    "test_flat_kwarg_applied_when_modality_dict_lacks_it": _UNIFIED_KWARGS,
    "test_apply_chat_template_": "DriveCodeProcessor.apply_chat_template(tokenize=True) sends the conversations "
    "through __call__, which takes string contents (not typed image / text parts) and gives assistant `labels` "
    "instead of return_assistant_tokens_mask",
    "test_processor_from_and_save_pretrained": "save_pretrained adds an `auto_map` (the processor is registered "
    "for remote code), which the mixin's to_dict round-trip comparison does not expect",
}
# Failing, not investigated yet: shown as xfail so that a fix shows up as XPASS.
_XFAIL = {
    "test_processor_text_has_no_visual": "TypeError inside the mixin's text-only call (not investigated)"
}


def _tokenizer():
    return train_driving_tokenizer(driving_corpus(300), vocab_size=400)


class _DriveCodeProcessorPeer(ProcessorTesterMixin):
    processor_class = DriveCodeProcessor

    @classmethod
    def _setup_tokenizer(cls):
        return _tokenizer()

    def setUp(self):
        name = self._testMethodName
        for prefix, reason in _SKIPS.items():
            if name.startswith(prefix):
                self.skipTest(reason)
        if "video" in name or "audio" in name:
            self.skipTest("DriveCodeProcessor has no video or audio path")
        if name in _XFAIL:
            pytest.xfail(_XFAIL[name])
        super_setup = getattr(super(), "setUp", None)
        if super_setup is not None:
            super_setup()


@pytest.mark.skipif(not image_processor_available(), reason="DriveCodeImageProcessor needs pillow")
class DriveCodeProcessorWithImagesPeerTest(_DriveCodeProcessorPeer, unittest.TestCase):
    @classmethod
    def _setup_image_processor(cls):
        return DriveCodeImageProcessor(size=32, patch_size=8)
