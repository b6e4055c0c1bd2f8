"""`decode_generated`: the one reading of a `generate` output shared by `generate_answers` and `ModelPolicy`."""

from __future__ import annotations

import math

import torch
from _helpers_processor import driving_tokenizer

from drivecode_hf import DriveCodeProcessor
from drivecode_hf.training.experiment import decode_generated


def test_decode_generated_cuts_at_eos_and_at_the_stopping_point():
    processor = DriveCodeProcessor(tokenizer=driving_tokenizer())
    tok = processor.tokenizer
    words = tok("Speed ", add_special_tokens=False)["input_ids"]
    num, eos = processor.number_token_id, tok.eos_token_id
    prompt = [tok.pad_token_id, words[0]]
    rows = [
        prompt + [*words, num, eos, *words],  # stops at its eos (included in the length)
        prompt + [*words, num, *words, num],  # no eos: every new token
    ]
    sequences = torch.tensor(rows)
    values = torch.full(sequences.shape, math.nan)
    values[:, len(prompt) + len(words)] = torch.tensor([12.5, 3.0])
    texts, lengths = decode_generated(processor, sequences, values, len(prompt))
    assert lengths == [len(words) + 2, 2 * len(words) + 2]
    assert texts[0] == "Speed 12.5"
    assert texts[1].startswith("Speed 3")
    texts, lengths = decode_generated(
        processor, sequences, values, len(prompt), stopped_at=[None, len(words) + 1]
    )
    assert lengths == [len(words) + 2, len(words) + 1] and texts[1] == "Speed 3"
