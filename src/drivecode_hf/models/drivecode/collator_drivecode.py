"""Batch padding for DriveCode features: the stock collators cannot pad `number_values` or pair ids."""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

# key -> padding value; `input_ids` is padded with the tokenizer's pad id. `token_type_ids` (which DriveCode's processor
# does not return) are padded as the stock `DataCollatorWithPadding` pads them: with the tokenizer's pad_token_type_id, 0.
PAD_VALUES: dict[str, float | int] = {
    "attention_mask": 0,
    "labels": -100,
    "number_values": math.nan,
    "number_pair_ids": -1,
    "token_type_ids": 0,
}
FLOAT_KEYS = {"number_values"}
IMAGE_KEYS = ("pixel_values", "image_sizes")
KNOWN_KEYS = ("input_ids", *PAD_VALUES, *IMAGE_KEYS)


def _shape(value) -> tuple[int, ...]:
    """The shape of a tensor, array or (nested) list: `(n,)` for a row."""
    shape = getattr(value, "shape", None)
    if shape is not None:
        return tuple(int(n) for n in shape)
    shape = []
    while isinstance(value, (list, tuple)):
        shape.append(len(value))
        if not value:
            break
        value = value[0]
    return tuple(shape)


@dataclass
class DriveCodeDataCollator:
    r"""
    Pads a list of features (each a dict of equal-length lists or 1-D tensors) into a batch of tensors.

    Keys: `input_ids`, `attention_mask`, `labels`, `number_values`, `number_pair_ids`, `token_type_ids` (padded with 0,
    as `DataCollatorWithPadding` pads them), and `pixel_values` with `image_sizes`; any other key is refused by name
    (it would leave the batch without a word).

    Args:
        pad_token_id (`int`):
            Padding id for `input_ids`.
        padding_side (`str`, *optional*, defaults to `"right"`):
            `"right"` for training, `"left"` for batched generation. Every key is padded on the same side, so
            `number_values` stays aligned with `input_ids`.
        pad_to_multiple_of (`int`, *optional*):
            Round the padded length up to a multiple of this.
    """

    pad_token_id: int
    padding_side: str = "right"
    pad_to_multiple_of: int | None = None

    def __post_init__(self):
        try:
            operator.index(self.pad_token_id)
        except TypeError:
            raise ValueError(
                f"DriveCodeDataCollator: pad_token_id must be an int (the tokenizer's pad_token_id), got "
                f"{self.pad_token_id!r}; give the tokenizer a pad token first (e.g. `tokenizer.pad_token = tokenizer.eos_token`)."
            ) from None
        multiple = self.pad_to_multiple_of
        if multiple is not None and (
            isinstance(multiple, bool) or not hasattr(multiple, "__index__") or operator.index(multiple) < 1
        ):
            raise ValueError(
                f"DriveCodeDataCollator: pad_to_multiple_of must be a positive int or None, got {multiple!r}."
            )
        if self.padding_side not in ("left", "right"):
            raise ValueError(
                f"DriveCodeDataCollator: padding_side must be 'left' or 'right', got {self.padding_side!r}."
            )

    def __call__(self, features: Sequence[dict]) -> dict[str, torch.Tensor]:
        if not features:
            raise ValueError("DriveCodeDataCollator: got an empty list of features.")
        if "input_ids" not in features[0]:
            raise ValueError(
                f"DriveCodeDataCollator: feature 0 has no 'input_ids' (it has {sorted(features[0])}); each feature "
                f"is one processor output row: input_ids with number_values and the other keys beside them."
            )
        for index, feature in enumerate(features):
            unknown = [key for key in feature if key not in KNOWN_KEYS]
            if unknown:  # (it would be dropped from the batch without a word)
                raise ValueError(
                    f"DriveCodeDataCollator: feature {index} has {unknown[0]!r}, a key this collator does not pad; "
                    f"it batches {', '.join(KNOWN_KEYS)}. Remove the others from the features (a VLM's own image "
                    f"inputs: batch raw rows with drivecode_hf.pretrained_base.DriveCodeVLMCollator)."
                )
            if feature.get("image_sizes") is not None and feature.get("pixel_values") is None:
                raise ValueError(
                    f"DriveCodeDataCollator: feature {index} has image_sizes but no pixel_values; give both (as "
                    f"the processor returns them for one sample) or neither."
                )
        keys = [key for key in features[0] if key == "input_ids" or key in PAD_VALUES]
        for index, feature in enumerate(features):
            extra = [key for key in feature if key in PAD_VALUES and key not in keys]
            if extra:  # the batch's keys come from feature 0: a key only later features have would be dropped
                raise ValueError(
                    f"DriveCodeDataCollator: feature 0 lacks {extra[0]!r} (feature {index} has it)."
                )
        for index, feature in enumerate(features):
            for key in keys:
                if key not in feature:
                    raise ValueError(
                        f"DriveCodeDataCollator: feature {index} lacks {key!r} (feature 0 has it)."
                    )
                shape = _shape(feature[key])
                if len(shape) != 1:
                    raise ValueError(
                        f"DriveCodeDataCollator: feature {index} has {key} of shape {shape}; each feature must be "
                        f"one un-batched row (a 1-D list or tensor): build it with processor(text) without "
                        f"return_tensors, or take row 0 of a batch of one."
                    )
        lengths = [len(feature["input_ids"]) for feature in features]
        for index, feature in enumerate(features):
            for key in keys:
                if len(feature[key]) != lengths[index]:
                    raise ValueError(
                        f"DriveCodeDataCollator: feature {index} has {key} of length {len(feature[key])} but "
                        f"input_ids of length {lengths[index]}."
                    )
        width = max(lengths)
        if self.pad_to_multiple_of:
            width = -(-width // self.pad_to_multiple_of) * self.pad_to_multiple_of
        batch = {}
        for key in keys:
            pad = self.pad_token_id if key == "input_ids" else PAD_VALUES[key]
            dtype = torch.float32 if key in FLOAT_KEYS else torch.long
            out = torch.full((len(features), width), pad, dtype=dtype)
            for row, feature in enumerate(features):
                values = feature[key]
                if key in FLOAT_KEYS and isinstance(values, (list, tuple)):
                    # JSON has no NaN: `Dataset.to_json` writes a non-number position as null, read back as None.
                    values = [math.nan if value is None else value for value in values]
                try:
                    values = torch.as_tensor(values, dtype=dtype)
                except (TypeError, ValueError) as err:
                    raise ValueError(
                        f"DriveCodeDataCollator: feature {row} has {key} that is not a row of numbers ({err})."
                    ) from None
                if self.padding_side == "right":
                    out[row, : len(values)] = values
                else:
                    out[row, width - len(values) :] = values
            batch[key] = out
        with_images = [(i, f) for i, f in enumerate(features) if f.get("pixel_values") is not None]
        if with_images:
            # Images (frames) of the whole batch in sample order, `(sum of frames, max_tiles, C, H, W)`; each
            # feature's `pixel_values` is `(frames, tiles, C, H, W)`, zero-padded here along the tile axis.
            # Tensors, or nested lists (the processor without return_tensors, a `datasets.map` column).
            pixels, sizes = [], []
            for index, f in with_images:
                p = f["pixel_values"]
                p = p if torch.is_tensor(p) else torch.from_numpy(np.asarray(p, dtype=np.float32))
                size = None if f.get("image_sizes") is None else torch.as_tensor(f["image_sizes"])
                if p.dim() != 5 or size is None or tuple(size.shape) != (p.shape[0], 2):
                    # (row 0 of a one-sample batch's pixel_values is one image's tiles: cat mixed up the axes)
                    raise ValueError(
                        f"DriveCodeDataCollator: feature {index} has pixel_values of shape {tuple(p.shape)} and "
                        f"image_sizes of shape {None if size is None else tuple(size.shape)}; a feature's images "
                        f"are (images, tiles, channels, height, width) with image_sizes (images, 2), as the "
                        f"processor returns them for one sample: keep both whole (not row 0)."
                    )
                pixels.append(p)
                sizes.append(size)
            tiles = max(p.shape[1] for p in pixels)
            batch["pixel_values"] = torch.cat(
                [torch.nn.functional.pad(p, (0, 0, 0, 0, 0, 0, 0, tiles - p.shape[1])) for p in pixels]
            )
            batch["image_sizes"] = torch.cat(sizes)
        if "attention_mask" not in batch:
            batch["attention_mask"] = torch.zeros((len(features), width), dtype=torch.long)
            for row, length in enumerate(lengths):
                span = slice(0, length) if self.padding_side == "right" else slice(width - length, width)
                batch["attention_mask"][row, span] = 1
        return batch


__all__ = ["DriveCodeDataCollator"]
