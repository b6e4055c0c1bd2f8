"""One table of number modes: `NUMBER_MODES` in the configuration decides what the processor, the model, generation,
the CLI and the experiments do for each arm."""

from __future__ import annotations

import pytest
from _helpers_processor import driving_tokenizer

from drivecode_hf import NUMBER_MODES, DriveCodeConfig, DriveCodeForCausalLM, DriveCodeProcessor
from drivecode_hf.cli import build_parser
from drivecode_hf.training.experiment import DEFAULT_NORMALIZATION

CONVERSATION = [
    {"from": "human", "value": "The ego vehicle drives at 12.5 m/s. Predict the speed."},
    {"from": "gpt", "value": "Speed: 13.25 m/s."},
]


def test_the_table_holds_the_papers_arms():
    assert {
        name: (mode.embedding, mode.numbers_in, mode.numbers_out) for name, mode in NUMBER_MODES.items()
    } == {
        "drivecode": ("projector", True, True),
        "text": ("token", False, False),
        "xval": ("xval", True, True),
        "variant": ("token", False, True),
        "variant2": ("projector", True, False),
    }


def test_cli_and_experiments_offer_exactly_the_tables_modes():
    # The parser is built before the package is imported (fast `--help`), so it writes the names out: keep equal.
    train = build_parser()._subparsers._group_actions[0].choices["train"]
    (arm,) = [a for a in train._actions if "--arm" in a.option_strings]
    assert list(arm.choices) == list(NUMBER_MODES)
    assert set(DEFAULT_NORMALIZATION) == set(NUMBER_MODES)


@pytest.mark.parametrize("mode", list(NUMBER_MODES))
def test_the_processor_places_number_tokens_as_the_table_says(mode):
    processor = DriveCodeProcessor(tokenizer=driving_tokenizer(), number_mode=mode)
    out = processor(CONVERSATION)
    ids, labels = out["input_ids"], out["labels"]
    answer = [t for t, label in zip(ids, labels) if label != -100]
    prompt = [t for t, label in zip(ids, labels) if label == -100]
    nid = processor.number_token_id
    assert (nid in prompt) == NUMBER_MODES[mode].numbers_in
    assert (nid in answer) == NUMBER_MODES[mode].numbers_out


@pytest.mark.parametrize("mode", list(NUMBER_MODES))
def test_config_and_generation_read_the_table(mode):
    config = DriveCodeConfig(
        text_config={"model_type": "llama", "vocab_size": 64, "hidden_size": 16, "intermediate_size": 32,
                     "num_hidden_layers": 1, "num_attention_heads": 2, "num_key_value_heads": 2},
        number_token_id=5, number_mode=mode,
    )  # fmt: skip
    assert config.number_embedding == NUMBER_MODES[mode].embedding
    assert config.uses_number_head == NUMBER_MODES[mode].numbers_out
    model = DriveCodeForCausalLM(config)
    assert model._has_number_loop() == (NUMBER_MODES[mode].numbers_in or NUMBER_MODES[mode].numbers_out)
