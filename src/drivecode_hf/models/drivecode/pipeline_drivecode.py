"""The `drivecode` pipeline: driving text (or chat messages) with plain numbers in, text and numbers out.

Owns `DriveCodePipeline`, its registration with transformers (`register_pipeline`) and
`save_drivecode_folder`, which writes one folder that `pipeline(model=dir, trust_remote_code=True)` loads in
a Python without `drivecode_hf`. It does not own number extraction or formatting (the processor) nor the
decoding loop (`generation_drivecode.py`): it chains processor -> `generate` -> processor.

This file travels with every saved pipeline folder (remote code): it imports only torch and transformers.
"""

from __future__ import annotations

import math
import os
from typing import Any

import torch
from torch.utils.data import DataLoader
from transformers import AutoModelForCausalLM, GenerationConfig, Pipeline
from transformers.dynamic_module_utils import custom_object_save
from transformers.pipelines import PIPELINE_REGISTRY
from transformers.pipelines.pt_utils import PipelineDataset, PipelineIterator

__all__ = ["DriveCodePipeline", "register_pipeline", "save_drivecode_folder"]

TASK = "drivecode"


class DriveCodePipeline(Pipeline):
    r"""
    Generates a driving answer and returns its text with the numbers written in, and the numbers themselves.

    Input: a string, a list of chat messages (`{"role": ..., "content": ...}`), or a list of either (a batch).
    Numbers are written plainly (`"speed 12.5 m/s"`); the processor turns each quantity into `<number_token>`
    with its value. Output per input: `{"generated_text": str, "numbers": [float, ...]}` (a list of such dicts
    with `num_return_sequences > 1`). `numbers` are the answer's quantities in their written units: the number
    head's values in the number-head modes, the numbers read back from the text in `text` / `variant2`.

    Every generation parameter (`max_new_tokens`, `do_sample`, `temperature`, `eos_token_id`, ...) passes through
    to `model.generate`, at construction or per call. Batches (`batch_size=`) are left-padded here, whatever
    the tokenizer's padding side, with `number_values` padded with NaN.

    Example:

    ```python
    >>> pipe = pipeline("drivecode", model=model, processor=processor)
    >>> pipe("The ego car drives at 12.5 m/s. Predict the speed in 2 s.", max_new_tokens=32)
    {'generated_text': '... 13.1 m/s ...', 'numbers': [13.1]}
    ```
    """

    _load_processor = True
    _load_tokenizer = False
    _load_image_processor = False
    _load_feature_extractor = False
    _load_video_processor = False
    _pipeline_calls_generate = True
    _default_generation_config = GenerationConfig(max_new_tokens=256)

    def _sanitize_parameters(
        self,
        add_generation_prompt: bool | None = None,
        skip_special_tokens: bool | None = None,
        **generate_kwargs: Any,
    ):
        preprocess_params, forward_params, postprocess_params = {}, {}, {}
        if add_generation_prompt is not None:
            preprocess_params["add_generation_prompt"] = add_generation_prompt
        if skip_special_tokens is not None:
            postprocess_params["skip_special_tokens"] = skip_special_tokens
        forward_params["generate_kwargs"] = generate_kwargs
        return preprocess_params, forward_params, postprocess_params

    # ----------------------------------------------------------------------------------------------------------
    def preprocess(self, inputs: Any, add_generation_prompt: bool = True) -> dict[str, torch.Tensor]:
        if self.processor is None:
            raise ValueError(
                "DriveCodePipeline needs a DriveCodeProcessor: pass processor=... to pipeline()."
            )
        # `{"text": str or messages, "images": [image or frame, ...]}`: one `<image>` per image in the text.
        images = None
        if isinstance(inputs, dict) and "text" in inputs and "role" not in inputs:
            images = inputs.get("images")
            inputs = inputs["text"]
        messages = getattr(inputs, "messages", None)  # a `Chat` from `Pipeline.__call__`
        if messages is None and isinstance(inputs, (list, tuple)) and inputs and isinstance(inputs[0], dict):
            messages = list(inputs)  # a conversation inside a batch that mixes strings and chats
        if messages is not None:
            encoded = self.processor(
                text=messages, images=images, add_generation_prompt=add_generation_prompt, return_tensors="pt"
            )
        elif isinstance(inputs, str):
            encoded = self.processor(text=inputs, images=images, return_tensors="pt")
        else:
            raise TypeError(
                f"DriveCodePipeline: an input must be a string or a list of chat messages, got {type(inputs).__name__}."
            )
        keys = ("input_ids", "attention_mask", "number_values", "pixel_values", "image_sizes")
        return {key: encoded[key] for key in keys if key in encoded}

    def _forward(self, model_inputs: dict[str, torch.Tensor], generate_kwargs: dict | None = None) -> dict:
        generate_kwargs = self._prepare_generate_kwargs(
            dict(generate_kwargs or {}), return_dict_in_generate=True, output_scores=False
        )
        if "pad_token_id" not in generate_kwargs and self.tokenizer is not None:
            generate_kwargs["pad_token_id"] = self.tokenizer.pad_token_id
        input_ids = model_inputs["input_ids"]
        out = self.model.generate(**model_inputs, **generate_kwargs)
        prompt_length = input_ids.shape[1]
        sequences = out.sequences[:, prompt_length:]  # (batch * n, new)
        values = getattr(out, "number_values", None)  # None in `text` mode (the stock loop)
        if values is None:
            values = torch.full(sequences.shape, math.nan)
        else:
            values = values[:, prompt_length:]
        batch = input_ids.shape[0]
        # (batch * n, new) -> (batch, n, new): the pipeline unbatches along dim 0.
        return {
            "generated_ids": sequences.reshape(batch, -1, sequences.shape[-1]),
            "generated_values": values.reshape(batch, -1, values.shape[-1]),
        }

    def postprocess(self, model_outputs: dict, skip_special_tokens: bool = True) -> dict | list[dict]:
        results = []
        for ids, values in zip(model_outputs["generated_ids"][0], model_outputs["generated_values"][0]):
            ids, values = ids.tolist(), values.tolist()
            text = self.processor.decode(ids, number_values=values, skip_special_tokens=skip_special_tokens)
            results.append({"generated_text": text, "numbers": self._numbers(ids, values, text)})
        return results[0] if len(results) == 1 else results

    def _numbers(self, ids: list[int], values: list[float], text: str) -> list[float]:
        number_token_id = self.processor.number_token_id
        if self.model.config.uses_number_head and number_token_id in ids:
            kept = [(t, v) for t, v in zip(ids, values) if t != number_token_id or math.isfinite(v)]
            return [
                float(v)
                for v in self.processor.postprocess_numbers([t for t, _ in kept], [v for _, v in kept])
            ]
        # Numbers written as text (text / variant2 arms): read them back the way the processor reads prompts.
        return [float(span.value) for span in self.processor.extract_numbers(text) if span.is_quantity]

    # ----------------------------------------------------------------------------------------------------------
    # Batching: the stock collate pads every unknown key with 0 on the tokenizer's side; generation needs left
    # padding and NaN where there is no number.
    def _collate(self, items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        pad_token_id = self.tokenizer.pad_token_id if self.tokenizer is not None else None
        if pad_token_id is None:
            raise ValueError("DriveCodePipeline: batching needs tokenizer.pad_token_id (set a pad token).")
        width = max(item["input_ids"].shape[1] for item in items)
        input_ids = torch.full((len(items), width), pad_token_id, dtype=torch.long)
        attention_mask = torch.zeros((len(items), width), dtype=torch.long)
        number_values = torch.full((len(items), width), math.nan, dtype=torch.float32)
        for row, item in enumerate(items):
            length = item["input_ids"].shape[1]
            input_ids[row, width - length :] = item["input_ids"][0]
            attention_mask[row, width - length :] = item["attention_mask"][0]
            number_values[row, width - length :] = item["number_values"][0]
        batch = {"input_ids": input_ids, "attention_mask": attention_mask, "number_values": number_values}
        with_images = [item for item in items if "pixel_values" in item]
        if with_images:
            # All images of the batch in sample order; the tile axis zero-padded to the longest.
            tiles = max(item["pixel_values"].shape[1] for item in with_images)
            batch["pixel_values"] = torch.cat(
                [
                    torch.nn.functional.pad(
                        item["pixel_values"], (0, 0, 0, 0, 0, 0, 0, tiles - item["pixel_values"].shape[1])
                    )
                    for item in with_images
                ]
            )
            batch["image_sizes"] = torch.cat([item["image_sizes"] for item in with_images])
        return batch

    def get_iterator(
        self, inputs, num_workers: int, batch_size: int, preprocess_params, forward_params, postprocess_params
    ):
        if num_workers > 1:
            num_workers = 1  # the processor is not meant to be copied into workers
        dataset = (
            PipelineDataset(inputs, self.preprocess, preprocess_params)
            if hasattr(inputs, "__len__")
            else PipelineIterator(inputs, self.preprocess, preprocess_params)
        )
        collate_fn = _first_item if batch_size == 1 else self._collate
        dataloader = DataLoader(
            dataset, num_workers=num_workers, batch_size=batch_size, collate_fn=collate_fn
        )
        model_iterator = PipelineIterator(
            dataloader, self.forward, forward_params, loader_batch_size=batch_size
        )
        return PipelineIterator(model_iterator, self.postprocess, postprocess_params)


def _first_item(items: list) -> Any:
    return items[0]


def register_pipeline() -> None:
    """Registers the `drivecode` task with transformers' `pipeline()`."""
    PIPELINE_REGISTRY.register_pipeline(TASK, pipeline_class=DriveCodePipeline, pt_model=AutoModelForCausalLM)


def save_drivecode_folder(model, processor, save_directory: str | os.PathLike, **kwargs: Any) -> None:
    r"""
    Writes everything `pipeline(model=save_directory, trust_remote_code=True)` needs into one folder.

    The folder holds the model (weights, config with `auto_map` and `custom_pipelines`, the modeling,
    configuration and generation code), the processor (tokenizer, `processor_config.json` with its `auto_map`,
    the processing code) and this pipeline's code. It then loads where `drivecode_hf` is not installed.

    Args:
        model (`DriveCodeForCausalLM`):
            The model to save.
        processor (`DriveCodeProcessor`):
            Its processor (the tokenizer's `<number_token>` id must be `model.config.number_token_id`).
        save_directory (`str` or `os.PathLike`):
            Created if missing.
        kwargs:
            Passed to `model.save_pretrained` (e.g. `safe_serialization`).
    """
    if processor.number_token_id != model.config.number_token_id:
        raise ValueError(
            f"save_drivecode_folder: processor.number_token_id={processor.number_token_id} but "
            f"model.config.number_token_id={model.config.number_token_id}; they must be the same token."
        )
    os.makedirs(save_directory, exist_ok=True)
    # `Pipeline.save_pretrained` would write this entry but not the processor; write both ourselves.
    previous = getattr(model.config, "custom_pipelines", None)
    model.config.custom_pipelines = {
        TASK: {
            "impl": f"{__name__.split('.')[-1]}.{DriveCodePipeline.__name__}",
            "pt": ["AutoModelForCausalLM"],
            "type": "text",
        }
    }
    try:
        model.save_pretrained(save_directory, **kwargs)
    finally:
        if previous is None:
            del model.config.custom_pipelines
        else:
            model.config.custom_pipelines = previous
    if getattr(type(processor), "_auto_class", None) is None:
        type(processor).register_for_auto_class("AutoProcessor")
    processor.save_pretrained(save_directory)
    custom_object_save(DriveCodePipeline, save_directory)
