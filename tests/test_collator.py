"""DriveCodeDataCollator keeps number_values and pair ids aligned with input_ids on either padding side."""

from __future__ import annotations

import math

import pytest
import torch

from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator

FEATURES = [
    {"input_ids": [5, 99, 6], "attention_mask": [1, 1, 1], "number_values": [math.nan, 2.5, math.nan],
     "number_pair_ids": [-1, -1, -1], "labels": [-100, 99, 6]},
    {"input_ids": [7, 99, 99, 8, 9], "attention_mask": [1] * 5, "number_values": [math.nan, 1.0, -1.0, math.nan, math.nan],
     "number_pair_ids": [-1, 0, 0, -1, -1], "labels": [7, 99, 99, 8, 9]},
]  # fmt: skip


@pytest.mark.parametrize("side", ["right", "left"])
def test_padding_keeps_values_under_their_tokens(side):
    batch = DriveCodeDataCollator(pad_token_id=0, padding_side=side)(FEATURES)
    assert batch["input_ids"].shape == batch["number_values"].shape == (2, 5)
    assert batch["number_values"].dtype == torch.float32 and batch["number_pair_ids"].dtype == torch.long
    row0 = slice(0, 3) if side == "right" else slice(2, 5)
    pad0 = slice(3, 5) if side == "right" else slice(0, 2)
    assert batch["input_ids"][0, row0].tolist() == [5, 99, 6]
    assert batch["input_ids"][0, pad0].tolist() == [0, 0]
    assert batch["attention_mask"][0, pad0].tolist() == [0, 0]
    assert batch["labels"][0, pad0].tolist() == [-100, -100]
    assert batch["number_pair_ids"][0, pad0].tolist() == [-1, -1]
    assert torch.isnan(batch["number_values"][0, pad0]).all()
    mask = batch["input_ids"] == 99
    assert batch["number_values"][mask].tolist() == [2.5, 1.0, -1.0]
    assert batch["number_pair_ids"][mask].tolist() == [-1, 0, 0]


def test_pad_to_multiple_of():
    batch = DriveCodeDataCollator(pad_token_id=0, pad_to_multiple_of=8)(FEATURES)
    assert batch["input_ids"].shape == (2, 8)
    # Before, -8 gave rows of width 0 (torch: "The expanded size of the tensor (0) must match ..."), 8.0 and "8"
    # TypeErrors from torch.full and //, at the first batch.
    for bad in (-8, 0, 8.0, "8", True):
        with pytest.raises(
            ValueError, match=rf"pad_to_multiple_of must be a positive int or None, got {bad!r}"
        ):
            DriveCodeDataCollator(pad_token_id=0, pad_to_multiple_of=bad)


def test_misaligned_feature_is_named():
    bad = [dict(FEATURES[0]), dict(FEATURES[1], number_values=[1.0, 2.0])]
    with pytest.raises(ValueError, match="feature 1 has number_values of length 2 but input_ids of length 5"):
        DriveCodeDataCollator(pad_token_id=0)(bad)


def test_attention_mask_is_built_when_absent():
    features = [{"input_ids": [1, 2]}, {"input_ids": [3]}]
    batch = DriveCodeDataCollator(pad_token_id=0, padding_side="left")(features)
    assert batch["attention_mask"].tolist() == [[1, 1], [0, 1]]


def test_a_missing_pad_token_and_keys_only_later_features_have_are_named():
    with pytest.raises(
        ValueError, match=r"pad_token_id must be an int \(the tokenizer's pad_token_id\), got None"
    ):
        DriveCodeDataCollator(pad_token_id=None)
    # The batch's keys come from feature 0: labels that only feature 1 has would be dropped without a word.
    features = [{"input_ids": [1, 2]}, {"input_ids": [3], "labels": [3]}]
    with pytest.raises(ValueError, match=r"feature 0 lacks 'labels' \(feature 1 has it\)"):
        DriveCodeDataCollator(pad_token_id=0)(features)


@pytest.mark.parametrize("batched", ["tensor", "list"])
def test_a_batched_feature_is_named_with_its_shape(batched):
    """Features from processor(text, return_tensors="pt") are (1, n): the length check read len() == 1 and passed,
    and torch then failed with an opaque RuntimeError about expanded sizes."""
    row = {"input_ids": [5, 6, 7], "attention_mask": [1, 1, 1], "number_values": [math.nan, 1.0, math.nan]}
    if batched == "tensor":
        bad = {key: torch.tensor([value]) for key, value in row.items()}
    else:
        bad = {key: [value] for key, value in row.items()}
    collator = DriveCodeDataCollator(pad_token_id=0)
    with pytest.raises(ValueError, match=r"feature 1 has input_ids of shape \(1, 3\).*un-batched row"):
        collator([row, bad])
    assert collator([row, {key: value[0] for key, value in bad.items()}])["input_ids"].shape == (2, 3)


def test_number_values_read_back_from_json_have_none_for_nan():
    """JSON has no NaN: features written with `Dataset.to_json` read back with None at every non-number position.
    Before, torch failed with "must be real number, not NoneType", naming neither the key nor the feature."""
    reloaded = [dict(FEATURES[0], number_values=[None, 2.5, None]), FEATURES[1]]
    batch = DriveCodeDataCollator(pad_token_id=0)(reloaded)
    assert torch.isnan(batch["number_values"][0, [0, 2]]).all() and batch["number_values"][0, 1] == 2.5
    with pytest.raises(ValueError, match=r"feature 1 has labels that is not a row of numbers"):
        DriveCodeDataCollator(pad_token_id=0)([FEATURES[0], dict(FEATURES[1], labels=[7, None, 99, 8, 9])])


def test_image_features_of_the_wrong_shape_are_named():
    """Row 0 of a one-sample batch taken for every key (as for the ids) leaves pixel_values (tiles, C, H, W) and
    image_sizes (2,): the batch came back as (sum of tiles, C, H, W) with image_sizes [h0, w0, h1, w1], and a
    feature without image_sizes raised a bare KeyError."""
    row = {
        "input_ids": [5, 6],
        "pixel_values": torch.zeros(1, 3, 3, 4, 4),
        "image_sizes": torch.tensor([[4, 8]]),
    }
    collator = DriveCodeDataCollator(pad_token_id=0)
    assert collator([row, row])["pixel_values"].shape == (2, 3, 3, 4, 4)
    bad = {**row, "pixel_values": row["pixel_values"][0], "image_sizes": row["image_sizes"][0]}
    match = r"feature 1 has pixel_values of shape \(3, 3, 4, 4\) and image_sizes of shape \(2,\); .*not row 0"
    with pytest.raises(ValueError, match=match):
        collator([row, bad])
    no_sizes = {key: value for key, value in row.items() if key != "image_sizes"}
    with pytest.raises(
        ValueError,
        match=r"feature 0 has pixel_values of shape \(1, 3, 3, 4, 4\) and image_sizes of shape None",
    ):
        collator([no_sizes, row])


def test_a_feature_without_input_ids_is_named_with_its_keys():
    """Feature 0 without input_ids raised a bare KeyError 'input_ids'."""
    features = [
        {"attention_mask": [1, 1], "number_values": [math.nan, 1.0]},
        {"input_ids": [3], "attention_mask": [1]},
    ]
    with pytest.raises(
        ValueError, match=r"feature 0 has no 'input_ids' \(it has \['attention_mask', 'number_values'\]\)"
    ):
        DriveCodeDataCollator(pad_token_id=0)(features)


@pytest.mark.parametrize("side", ["right", "left"])
def test_token_type_ids_are_padded_as_the_stock_collator_pads_them(side):
    """token_type_ids were dropped from the batch without a word; DataCollatorWithPadding pads them with the
    tokenizer's pad_token_type_id (0) on the padding side, and so does this collator now."""
    features = [
        dict(FEATURES[0], token_type_ids=[1, 1, 1]),
        dict(FEATURES[1], token_type_ids=[0, 1, 1, 1, 1]),
    ]
    batch = DriveCodeDataCollator(pad_token_id=0, padding_side=side)(features)
    row0 = [1, 1, 1, 0, 0] if side == "right" else [0, 0, 1, 1, 1]
    assert batch["token_type_ids"].tolist() == [row0, [0, 1, 1, 1, 1]]
    assert batch["token_type_ids"].dtype == torch.long
    with pytest.raises(
        ValueError, match=r"feature 1 has token_type_ids of length 2 but input_ids of length 5"
    ):
        DriveCodeDataCollator(pad_token_id=0)([features[0], dict(features[1], token_type_ids=[0, 1])])


def test_keys_the_collator_does_not_batch_are_refused_by_name():
    """Any other key (position_ids, an `id` column, a VLM's pixel_attention_mask) and image_sizes without
    pixel_values were dropped from the batch without a word."""
    collator = DriveCodeDataCollator(pad_token_id=0)
    for key, value in (("position_ids", [0, 1, 2, 3, 4]), ("id", "ep0_t3"), ("pixel_attention_mask", [[1]])):
        with pytest.raises(
            ValueError, match=rf"feature 1 has '{key}', a key this collator does not pad; .*Remove"
        ):
            collator([FEATURES[0], dict(FEATURES[1], **{key: value})])
    with pytest.raises(ValueError, match=r"feature 0 has image_sizes but no pixel_values"):
        collator([dict(FEATURES[0], image_sizes=[[4, 8]]), FEATURES[1]])
    # (text-only rows of an image dataset, a `datasets` column of None, batch as before)
    batch = collator([dict(FEATURES[0], pixel_values=None, image_sizes=None), FEATURES[1]])
    assert "pixel_values" not in batch and batch["input_ids"].shape == (2, 5)
