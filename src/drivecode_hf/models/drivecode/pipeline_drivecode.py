"""The `drivecode` pipeline: driving text (or chat messages) with plain numbers in, text and numbers out.

Owns `DriveCodePipeline`, its registration with transformers (`register_pipeline`) and
`save_drivecode_folder`, which writes one folder that `pipeline(model=dir, trust_remote_code=True)` loads in
a Python without `drivecode_hf`. It does not own number extraction or formatting (the processor) nor the
decoding loop (`generation_drivecode.py`): it chains processor -> `generate` -> processor.

This file travels with every saved pipeline folder (remote code): it imports only torch and transformers.
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import re
import shutil
import socket
import stat
import sys
import tempfile
from typing import Any

import torch
from torch.utils.data import DataLoader
from transformers import AutoModelForCausalLM, GenerationConfig, Pipeline
from transformers.dynamic_module_utils import custom_object_save
from transformers.pipelines import PIPELINE_REGISTRY
from transformers.pipelines.pt_utils import PipelineDataset, PipelineIterator

__all__ = [
    "DriveCodePipeline",
    "check_drivecode_folder",
    "check_drivecode_parts",
    "register_pipeline",
    "save_drivecode_folder",
]

TASK = "drivecode"
# The stock text-generation pipeline's own options (transformers 5.27.1) that this one does not take.
_TEXT_GENERATION_ONLY = frozenset(
    {"return_full_text", "return_text", "return_tensors", "prefix", "clean_up_tokenization_spaces",
     "truncation", "handle_long_generation", "tokenizer_encode_kwargs"}
)  # fmt: skip


class DriveCodePipeline(Pipeline):
    r"""
    Generates a driving answer and returns its text with the numbers written in, and the numbers themselves.

    Input: a string, a list of chat messages (`{"role": ..., "content": ...}`, or the data's LLaVA turns
    `{"from": "human", "value": ...}`), or a list of either (a batch).
    Numbers are written plainly (`"speed 12.5 m/s"`); the processor turns each quantity into `<number_token>`
    with its value. Output per input: `{"generated_text": str, "numbers": [float, ...]}` (a list of such dicts
    with `num_return_sequences > 1`). `numbers` are the answer's quantities in their written units: the number
    head's values in the number-head modes (none for an answer without `<number_token>`, even one that writes digits),
    the numbers read back from the text in `text` / `variant2`; a `<number_token>` left without a value (it stays so
    in the text) is none in either.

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

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        if self.processor is not None:
            check_drivecode_parts(self.model, self.processor)  # where a model and a processor meet

    def save_pretrained(self, save_directory: str | os.PathLike, **kwargs: Any) -> None:
        """Stock `Pipeline.save_pretrained` (the model, its tokenizer, this code), then the processor, which it leaves
        out: without `processor_config.json` (number mode, statistics) and the processing code that the tokenizer's
        config names, `pipeline(model=save_directory, trust_remote_code=True)` could not load the folder.
        (`save_drivecode_folder` is the atomic, checked save.)"""
        super().save_pretrained(save_directory, **kwargs)
        if self.processor is not None:
            if getattr(type(self.processor), "_auto_class", None) is None:
                type(self.processor).register_for_auto_class("AutoProcessor")
            self.processor.save_pretrained(save_directory, **kwargs)

    def __call__(self, inputs: Any = None, **kwargs: Any):
        if isinstance(inputs, (list, tuple)) and not inputs:
            raise ValueError(
                "DriveCodePipeline: the input is an empty list; give a string, a chat, or a non-empty list of them."
            )
        if isinstance(inputs, (list, tuple)) and _is_llava_turn(inputs[0]):
            # One conversation in the data's LLaVA format, which transformers (it knows `role` / `content` chats only)
            # would take for a batch of dicts, each refused alone ("got dict"); a batch of them worked.
            inputs = [_as_chat_message(turn) for turn in inputs]
        for key in ("images", "image"):
            if key in kwargs:  # it would reach `generate` as an unknown kwarg, or be taken for every input
                raise ValueError(
                    f"DriveCodePipeline: images go with their input, not as `{key}=`: "
                    '`pipe({"text": text_or_chat, "images": [image, ...]})` (one `<image>` or image part each).'
                )
        return super().__call__(inputs, **kwargs)

    def _sanitize_parameters(
        self,
        add_generation_prompt: bool | None = None,
        continue_final_message: bool | None = None,
        skip_special_tokens: bool | None = None,
        stop_sequence: str | list[str] | None = None,
        **generate_kwargs: Any,
    ):
        stock_only = sorted(set(generate_kwargs) & _TEXT_GENERATION_ONLY)
        if stock_only:  # they would reach `generate` and be named there as unused model kwargs
            raise ValueError(
                f"DriveCodePipeline: {', '.join(stock_only)}: text-generation pipeline option(s) this pipeline does "
                "not take; it returns the answer alone ('generated_text', without the prompt) and its numbers."
            )
        preprocess_params, forward_params, postprocess_params = {}, {}, {}
        if continue_final_message is not None:
            preprocess_params["continue_final_message"] = continue_final_message
        if stop_sequence is not None:  # as the stock text-generation pipeline: `generate`'s `stop_strings`
            generate_kwargs["stop_strings"] = (
                [stop_sequence] if isinstance(stop_sequence, str) else stop_sequence
            )
        if add_generation_prompt is not None:
            preprocess_params["add_generation_prompt"] = add_generation_prompt
        if skip_special_tokens is not None:
            postprocess_params["skip_special_tokens"] = skip_special_tokens
        forward_params["generate_kwargs"] = generate_kwargs
        return preprocess_params, forward_params, postprocess_params

    # ----------------------------------------------------------------------------------------------------------
    def preprocess(
        self,
        inputs: Any,
        add_generation_prompt: bool | None = None,
        continue_final_message: bool | None = None,
    ) -> dict[str, torch.Tensor]:
        if self.processor is None:
            raise ValueError(
                "DriveCodePipeline needs a DriveCodeProcessor: pass processor=... to pipeline()."
            )
        # `{"text": str or messages, "images": [image or frame, ...]}`: one `<image>` per image in the text.
        images = None
        if isinstance(inputs, dict) and "text" in inputs and "role" not in inputs:
            unknown = sorted(set(inputs) - {"text", "images"})
            if unknown:
                raise ValueError(
                    f"DriveCodePipeline: an input dict takes 'text' and 'images', got {unknown} as well"
                    + (" (write 'images', a list)" if "image" in unknown else "")
                )
            images = inputs.get("images")
            inputs = inputs["text"]
        messages = getattr(inputs, "messages", None)  # a `Chat` from `Pipeline.__call__`
        if messages is None and isinstance(inputs, (list, tuple)) and inputs and isinstance(inputs[0], dict):
            messages = list(inputs)  # a conversation inside a batch that mixes strings and chats
        if messages is not None:
            if continue_final_message is None:
                # As the stock text-generation pipeline: a chat that ends with an assistant message is a prefill
                # to continue, not a turn to close and answer (unless add_generation_prompt was given).
                last = messages[-1] if messages and isinstance(messages[-1], dict) else {}
                ends_with_answer = (last.get("role") or last.get("from")) in ("assistant", "gpt")
                continue_final_message = add_generation_prompt is None and ends_with_answer
            if add_generation_prompt is None:
                add_generation_prompt = not continue_final_message
            encoded = self.processor(
                text=messages,
                images=images,
                add_generation_prompt=add_generation_prompt,
                continue_final_message=continue_final_message,
                return_tensors="pt",
            )
        elif isinstance(inputs, str):
            encoded = self.processor(text=inputs, images=images, return_tensors="pt")
        elif isinstance(inputs, dict):  # (a message without `role` and `content` is no chat to transformers)
            if {"role", "content"} <= set(inputs) or {"from", "value"} <= set(inputs):
                raise ValueError(
                    "DriveCodePipeline: got one chat message alone; a chat is a list of messages: pass [message]."
                )
            raise ValueError(
                f"DriveCodePipeline: an input dict is a chat message (`role` and `content`, or `from` and `value`) "
                f"or {{'text': ..., 'images': [...]}}; got one with keys {sorted(inputs)}."
            )
        else:
            raise TypeError(
                f"DriveCodePipeline: an input must be a string or a list of chat messages, got {type(inputs).__name__}."
            )
        image_keys = ("pixel_values", "image_sizes", "pixel_attention_mask")  # the last: Idefics3 / SmolVLM
        keys = ("input_ids", "attention_mask", "number_values", *image_keys)
        out = {key: encoded[key] for key in keys if key in encoded}
        # The continued message's text, as `decode`'s context: the answer's first numbers take their kind and
        # label from it ("Speed: " + "<number_token> m/s"), as they were trained; a list, one per row, to batch.
        out["prefill"] = [
            _message_text(messages[-1]) if messages is not None and continue_final_message else ""
        ]
        return out

    def _forward(self, model_inputs: dict[str, torch.Tensor], generate_kwargs: dict | None = None) -> dict:
        model_inputs = dict(model_inputs)
        prefill = model_inputs.pop("prefill", None)
        generate_kwargs = dict(generate_kwargs or {})
        tokenizer = (
            self.tokenizer if self.tokenizer is not None else getattr(self.processor, "tokenizer", None)
        )
        # What this call's `generate` will use: the call's parameters (or its `generation_config`, which replaces
        # those given at construction), then the model's generation config (transformers 5.27.1's pipeline helpers).
        in_effect = (
            generate_kwargs
            if "generation_config" in generate_kwargs
            else {**self._generate_kwargs, **generate_kwargs}
        )
        set_params = self._get_set_generation_params(in_effect)
        overrides = {"return_dict_in_generate": True, "output_scores": False}
        if set_params.get("pad_token_id") is None and tokenizer is not None:
            overrides["pad_token_id"] = tokenizer.pad_token_id
        # The overrides go into a copy of a given `generation_config`, not beside it (which generate deprecates).
        generate_kwargs = self._prepare_generate_kwargs(generate_kwargs, **overrides)
        if set_params.get("stop_strings") and "tokenizer" not in generate_kwargs and tokenizer is not None:
            # `generate` matches stop strings on the tokenizer's pieces (a `generate` argument, not a parameter).
            generate_kwargs["tokenizer"] = tokenizer
        streamer = generate_kwargs.get("streamer")
        if prefill and prefill[0] and hasattr(streamer, "set_context"):
            # A `DriveCodeTextStreamer`: it reads the answer's first numbers after the prefill, as `postprocess` does.
            streamer.set_context(prefill[0])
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
            "prefill": prefill if prefill is not None else [""] * batch,
        }

    def postprocess(self, model_outputs: dict, skip_special_tokens: bool = True) -> dict | list[dict]:
        results = []
        # One row's: a list when unbatched, its item when the pipeline unbatched a batch.
        prefill = model_outputs.get("prefill") or ""
        prefill = prefill[0] if isinstance(prefill, list) else prefill
        # (only when there is one: a processor saved before `context` existed decodes the rest as before)
        context = {"context": prefill} if prefill else {}
        for ids, values in zip(model_outputs["generated_ids"][0], model_outputs["generated_values"][0]):
            ids, values = ids.tolist(), values.tolist()
            text = self.processor.decode(
                ids, number_values=values, skip_special_tokens=skip_special_tokens, **context
            )
            results.append({"generated_text": text, "numbers": self._numbers(ids, values, text, context)})
        return results[0] if len(results) == 1 else results

    def _numbers(
        self, ids: list[int], values: list[float], text: str, context: dict | None = None
    ) -> list[float]:
        # The head's values only, never digits the answer wrote as text. Read from the whole answer, as the text
        # was decoded (a number's kind comes from its context, `<number_token>`s left unread included); the ones
        # the text leaves `<number_token>` (NaN: no value, or a head output out of its normalisation's range) are
        # none.
        if self.model.config.uses_number_head:
            numbers = self.processor.postprocess_numbers(ids, values, **(context or {}))
            return [float(v) for v in numbers if not math.isnan(v)]
        # Numbers written as text (text / variant2 arms): read them back the way the processor reads prompts. A
        # `<number_token>` the text kept (no value: `text` does not ban it) is no number, as in the head modes.
        return [
            float(span.value)
            for span in self.processor.extract_numbers(text)
            if span.is_quantity and span.reason == "quantity"
        ]

    # ----------------------------------------------------------------------------------------------------------
    # Batching: the stock collate pads every unknown key with 0 on the tokenizer's side; generation needs left
    # padding and NaN where there is no number.
    def _collate(self, items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        pad_token_id = self.tokenizer.pad_token_id if self.tokenizer is not None else None
        if pad_token_id is None:
            raise ValueError(
                "DriveCodePipeline: batching needs tokenizer.pad_token_id (it is None); set a pad token first, e.g. "
                "`pipe.tokenizer.pad_token = pipe.tokenizer.eos_token`, or pass batch_size=1."
            )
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
        # Every image input of the batch in sample order, each padded with zeros to the largest along every axis
        # but the first: LLaVA-NeXT's tile axis of `pixel_values` (num_images, tiles, C, H, W), Idefics3's image
        # axis of `pixel_values` / `pixel_attention_mask` (1, num_images, ...), whose all-zero images it drops.
        for key in ("pixel_values", "image_sizes", "pixel_attention_mask"):
            tensors = [item[key] for item in items if key in item]
            if tensors:
                batch[key] = _pad_and_concatenate(tensors)
        batch["prefill"] = [text for item in items for text in item.get("prefill", [""])]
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


def _pad_and_concatenate(tensors: list[torch.Tensor]) -> torch.Tensor:
    """`torch.cat` along dim 0 after zero-padding every other axis to the largest size among `tensors`."""
    sizes = [max(t.shape[d] for t in tensors) for d in range(1, tensors[0].dim())]
    padded = []
    for t in tensors:
        pad: list[int] = []
        for d in reversed(range(1, t.dim())):
            pad += [0, sizes[d - 1] - t.shape[d]]
        padded.append(torch.nn.functional.pad(t, pad) if any(pad) else t)
    return torch.cat(padded)


def _message_text(message: Any) -> str:
    """A chat message's text (`content` or LLaVA's `value`; the text parts of typed content)."""
    if not isinstance(message, dict):
        return ""
    content = message.get("content", message.get("value", ""))
    if isinstance(content, str):
        return content
    if isinstance(content, list):
        return "".join(p.get("text", "") for p in content if isinstance(p, dict) and p.get("type") == "text")
    return ""


def _is_llava_turn(message: Any) -> bool:
    return isinstance(message, dict) and "from" in message and "role" not in message


def _as_chat_message(message: Any) -> Any:
    """A LLaVA turn (`{"from": "human", "value": ...}`) as a chat message (`role` / `content`; the processor reads
    `human` / `gpt` as `user` / `assistant`); anything else as it is."""
    if not _is_llava_turn(message):
        return message
    rest = {key: value for key, value in message.items() if key not in ("from", "value")}
    return {"role": message["from"], "content": message.get("value"), **rest}


def _first_item(items: list) -> Any:
    return items[0]


def register_pipeline() -> None:
    """Registers the `drivecode` task with transformers' `pipeline()`."""
    PIPELINE_REGISTRY.register_pipeline(TASK, pipeline_class=DriveCodePipeline, pt_model=AutoModelForCausalLM)


# Names that the model and processor `save_pretrained` write: parts of the checkpoint, never carried from the
# folder a save replaces (a stale shard or tokenizer file beside new ones would load as a mix).
_CHECKPOINT_PART_PATTERNS = (
    "config.json",
    "generation_config.json",
    "model*.safetensors",
    "model.safetensors.index.json",
    "pytorch_model*.bin",
    "pytorch_model.bin.index.json",
    "tokenizer*.json",
    "tokenizer.model",
    "special_tokens_map.json",
    "added_tokens.json",
    "vocab.json",
    "vocab.txt",
    "merges.txt",
    "processor_config.json",
    "preprocessor_config.json",
    "image_processor_config.json",
    "chat_template.json",
    "chat_template.jinja",
    "additional_chat_templates",
    "*_drivecode.py",  # this package's remote code (a user's own scripts beside a checkpoint are kept)
    # A PEFT adapter beside full weights: transformers' `from_pretrained` would apply it to them again.
    "adapter_config.json",
    "adapter_model*.safetensors",
    "adapter_model*.bin",
)


def _is_checkpoint_part(name: str) -> bool:
    return any(fnmatch.fnmatchcase(name, pattern) for pattern in _CHECKPOINT_PART_PATTERNS)


# How each number mode writes the numbers of its inputs (`drivecode` and `xval` alike: both embed every quantity's
# value at its token; the difference is in the model).
_WRITES_NUMBERS = {
    "drivecode": "every quantity as <number_token>",
    "xval": "every quantity as <number_token>",
    "text": "every number as text",
    "variant": "prompt numbers as text and answer numbers as <number_token>",
    "variant2": "prompt numbers as <number_token> and answer numbers as text",
}


def check_drivecode_parts(model, processor) -> None:
    """Raises `ValueError` when a model and a processor do not belong together (they meet in a pipeline or a save).

    Checks that the processor writes numbers as the model's `number_mode` reads them, that
    `processor.number_token_id` is `model.config.number_token_id` (otherwise every input number is
    ignored and every generated one lost), that the model's vocabulary holds every token id of the processor's
    tokenizer, that the `<image>` ids agree when both have one, and that the number path's weights are finite.
    """
    config = model.config
    mode, model_mode = getattr(processor, "number_mode", None), getattr(config, "number_mode", None)
    if (
        mode in _WRITES_NUMBERS
        and model_mode in _WRITES_NUMBERS
        and _WRITES_NUMBERS[mode] != _WRITES_NUMBERS[model_mode]
    ):
        raise ValueError(
            f"DriveCode: processor.number_mode={mode!r} writes {_WRITES_NUMBERS[mode]}, but the model is "
            f"number_mode={model_mode!r}, which reads {_WRITES_NUMBERS[model_mode]}; its numbers would be lost "
            f"(build the processor with number_mode={model_mode!r})."
        )
    if processor.number_token_id != config.number_token_id:
        raise ValueError(
            f"DriveCode: processor.number_token_id={processor.number_token_id} but "
            f"model.config.number_token_id={config.number_token_id}; they must be the same token (was the processor "
            f"saved from another tokenizer, or the model's embeddings not resized?)."
        )
    image_token_id = getattr(processor, "image_token_id", None)
    if image_token_id is not None and getattr(config, "image_token_id", None) not in (None, image_token_id):
        raise ValueError(
            f"DriveCode: processor.image_token_id={image_token_id} but model.config.image_token_id="
            f"{config.image_token_id}; they must be the same token."
        )
    embeddings = model.get_input_embeddings()
    vocab = getattr(embeddings, "num_embeddings", None)
    tokenizer = getattr(processor, "tokenizer", None)
    if vocab is not None and tokenizer is not None and len(tokenizer) > vocab:
        raise ValueError(
            f"DriveCode: the processor's tokenizer has {len(tokenizer)} tokens but the model embeds only {vocab}; "
            f"resize the model's embeddings (model.resize_token_embeddings(len(processor.tokenizer)))."
        )
    check = getattr(model, "check_number_path_finite", None)
    if check is not None:
        check()


def check_drivecode_folder(folder: str | os.PathLike) -> list[str]:
    """What a folder lacks to load with `pipeline(model=folder, trust_remote_code=True)`; `[]` when complete.

    Looks for `config.json` with `auto_map` and `custom_pipelines`, the weights (safetensors; a sharded save's
    index and every shard it names), the tokenizer (`tokenizer.json`), `processor_config.json` with its
    `auto_map`, and the remote-code files they name.
    """
    folder = os.fspath(folder)
    missing: list[str] = []

    def read_json(name: str) -> dict | None:
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            missing.append(f"{name} (file missing)")
            return None
        try:
            with open(path, encoding="utf-8") as handle:
                return json.load(handle)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            missing.append(f"{name} (unreadable: {err})")
            return None

    if not os.path.isdir(folder):
        return [f"{folder} (no such folder)"]
    config = read_json("config.json")
    code_files = set()
    if config is not None:
        for key in ("auto_map", "custom_pipelines"):
            if not config.get(key):
                missing.append(f"config.json['{key}'] (save with save_drivecode_folder)")
        code_files |= {
            ref.split(".")[0] for ref in (config.get("auto_map") or {}).values() if isinstance(ref, str)
        }
        for entry in (config.get("custom_pipelines") or {}).values():
            if isinstance(entry, dict) and isinstance(entry.get("impl"), str):
                code_files.add(entry["impl"].split(".")[0])
    names = set(os.listdir(folder))
    weights = [name for name in names if fnmatch.fnmatchcase(name, "model*.safetensors")]
    indexes = sorted(name for name in names if re.fullmatch(r"model\.safetensors\.index(.*)\.json", name))
    if not weights:
        missing.append("model.safetensors (weights missing)")
    elif not indexes and all(re.search(r"-\d+-of-\d+\.safetensors$", name) for name in weights):
        missing.append("model.safetensors.index.json (file missing; the shards cannot load without it)")
    for index in indexes:  # a sharded save loads only if every shard its index names is there
        if re.sub(r"\.safetensors\.index(.*)\.json", r"\1.safetensors", index) in names:
            continue  # (transformers loads the single file first: model.safetensors, model.<variant>.safetensors)
        index_json = read_json(index)
        weight_map = index_json.get("weight_map") if isinstance(index_json, dict) else None
        if index_json is not None and not isinstance(weight_map, dict):
            missing.append(f"{index}['weight_map'] (missing or not a mapping)")
        elif weight_map is not None:
            shards = {shard for shard in weight_map.values() if isinstance(shard, str)}
            missing += [
                f"{shard} (weight shard missing; {index} names it)" for shard in sorted(shards - names)
            ]
    if not names & {"tokenizer.json", "tokenizer.model", "vocab.json"}:  # (the last two: slow tokenizers)
        missing.append("tokenizer.json (file missing)")
    processor_config = read_json("processor_config.json")
    if processor_config is not None:
        if not processor_config.get("auto_map"):
            missing.append("processor_config.json['auto_map'] (save with save_drivecode_folder)")
        code_files |= {
            ref.split(".")[0]
            for ref in (processor_config.get("auto_map") or {}).values()
            if isinstance(ref, str)
        }
    missing += [
        f"{module}.py (remote code missing)" for module in sorted(code_files) if f"{module}.py" not in names
    ]
    return missing


def save_drivecode_folder(model, processor, save_directory: str | os.PathLike, **kwargs: Any) -> None:
    r"""
    Writes everything `pipeline(model=save_directory, trust_remote_code=True)` needs into one folder, atomically.

    The folder holds the model (weights, config with `auto_map` and `custom_pipelines`, the modeling,
    configuration and generation code), the processor (tokenizer, `processor_config.json` with its `auto_map`,
    the processing code) and this pipeline's code. It then loads where `drivecode_hf` is not installed.

    The checkpoint is written to a temporary folder beside `save_directory`, checked for completeness
    ([`check_drivecode_folder`]), and renamed into place; a save that fails or is killed midway leaves a
    previous checkpoint there whole (at worst, killed between the two renames, the folder is missing and the
    previous checkpoint sits beside it as `.<name>.old-*`). A save killed outright (`kill -9`, the OOM killer) leaves
    its temporary folder `.<name>.tmp-<PID>@<HOST>.*`: the next save into the same place removes it, saying so on
    stderr, once that process no longer runs. Entries of the replaced folder that are not parts of
    a checkpoint (a README, logs, `checkpoint-*` folders) are moved into the new one; a PEFT adapter saved there
    (`adapter_config.json`, `adapter_model.safetensors`) is a part, since loading would apply it to the new weights.
    A process saving into its current folder (`"."`) is in the new folder afterwards.

    Args:
        model (`DriveCodeForCausalLM`):
            The model to save.
        processor (`DriveCodeProcessor`):
            Its processor (checked with [`check_drivecode_parts`]: same `<number_token>` id, a vocabulary that
            holds the tokenizer, a finite number path).
        save_directory (`str` or `os.PathLike`):
            Created if missing; its parent must exist or be creatable.
        kwargs:
            Passed to `model.save_pretrained` (e.g. `max_shard_size`), except the Hub ones: with `push_to_hub=True`
            the folder, once written whole, is uploaded (`huggingface_hub.HfApi.upload_folder`) to `repo_id`
            (default: the folder's name), with `private`, `token`, `commit_message`, `create_pr` and `revision`
            as in `push_to_hub` (a `revision` `"refs/pr/N"` is that pull request: the folder is committed onto it,
            `create_pr` or not); its `trainer/` and `checkpoint-*` entries stay local. The folder's model card
            (`README.md`, as `drivecode train` writes it) has its example load the repo: its `PATH_OR_REPO` becomes the
            repo id, in the folder too.
    """
    hub = {key: kwargs.pop(key) for key in _HUB_KWARGS if key in kwargs}
    # The default repo: the folder's name as it was given (a symlink's, not its target's; "." the current folder's).
    repo_name = os.path.basename(os.path.abspath(os.fspath(save_directory)))
    if hasattr(model, "peft_config") and hasattr(
        model, "merge_and_unload"
    ):  # a PEFT wrapper saves adapters only
        raise ValueError(
            f"save_drivecode_folder: got a PEFT model ({type(model).__name__}), whose save holds its adapters only; "
            "save `model.merge_and_unload()` for a full folder, or the adapters with `drivecode_hf.lora.save_lora`."
        )
    check_drivecode_parts(model, processor)
    target = os.path.realpath(os.fspath(save_directory))  # through a symlink: replace the folder it names
    if os.path.exists(target) and not os.path.isdir(target):
        raise ValueError(f"save_drivecode_folder: {target} exists and is not a folder.")
    parent, name = os.path.split(target)
    os.makedirs(parent, exist_ok=True)
    _remove_killed_saves(parent, name)
    staging = tempfile.mkdtemp(prefix=f".{name}.tmp-{_writer_tag()}.", dir=parent)
    lock = None
    try:
        # Held while it is written: `_remove_killed_saves` leaves a locked folder alone.
        lock = _lock(staging)
        # mkdtemp makes it 0700: keep the replaced folder's mode, else an ordinary folder's (the umask's).
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(staging, stat.S_IMODE(os.stat(target).st_mode) if os.path.isdir(target) else 0o777 & ~mask)
        _write_drivecode_folder(model, processor, staging, **kwargs)
        missing = check_drivecode_folder(staging)
        if missing:
            raise RuntimeError(f"save_drivecode_folder: the written checkpoint lacks {missing}.")
        _fsync_tree(staging)
        if not os.path.isdir(target):
            os.replace(staging, target)
        else:
            backup = tempfile.mkdtemp(prefix=f".{name}.old-", dir=parent)
            os.rmdir(backup)  # only the unique name is wanted
            inside = os.path.samefile(
                os.curdir, target
            )  # (saved into "."; a folder inside moves with its entry)
            os.replace(target, backup)
            os.replace(staging, target)
            if inside:  # the process would stay in the replaced folder, deleted below
                os.chdir(target)
            for entry in sorted(os.listdir(backup)):
                if not _is_checkpoint_part(entry) and not os.path.exists(os.path.join(target, entry)):
                    os.replace(os.path.join(backup, entry), os.path.join(target, entry))
            shutil.rmtree(backup)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        if lock is not None:
            os.close(lock)
    if hub.pop("push_to_hub", False):
        _upload_folder(target, repo_name, **hub)


def _writer_tag() -> str:
    """`PID@HOST` of this process (the host name sanitised) for the staging folder's name: the format of
    `drivecode_hf.atomic_file.writer_tag`, whose `remove_stale` reads it as `_remove_killed_saves` does."""
    return f"{os.getpid()}@{re.sub(r'[^A-Za-z0-9-]', '-', socket.gethostname())[:63] or 'localhost'}"


def _lock(path: str) -> int | None:
    """An open descriptor of `path` holding an exclusive `flock` (released when closed or when the process ends),
    or None: another holds it, or there are no locks here (Windows, some network file systems)."""
    try:
        import fcntl
    except ImportError:  # Windows
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _remove_killed_saves(parent: str, name: str) -> None:
    """Remove the staging folders that saves into `parent/name` killed outright (`kill -9`, the OOM killer) left:
    those named by a process of this host that no longer runs, and locked by none (a lock guards a writer of another
    process space under the same host name). Each removal is reported on stderr; anything else is left alone.
    (`drivecode_hf.atomic_file.remove_stale`'s rule, written out here for a Python without `drivecode_hf`.)"""
    if os.name != "posix":
        return  # (no PIDs to ask, no flock)
    pattern = re.compile(re.escape(f".{name}.tmp-") + r"(\d+)@([A-Za-z0-9-]+)\.\w{8}\Z")
    host = _writer_tag().split("@", 1)[1]
    for entry in sorted(os.listdir(parent)):
        match = pattern.match(entry)
        if match is None or match[2] != host or int(match[1]) == os.getpid():
            continue
        try:
            os.kill(int(match[1]), 0)
            continue  # it runs (perhaps another process that took the number since: never a guess)
        except ProcessLookupError:
            pass
        except OSError:  # (PermissionError: another user's running process)
            continue
        path = os.path.join(parent, entry)
        try:
            lock = _lock(path)
        except OSError:  # (gone meanwhile)
            continue
        if lock is None:
            continue
        os.close(lock)
        shutil.rmtree(path, ignore_errors=True)  # (what is left of it: tried again by the next save)
        if not os.path.lexists(path):
            print(f"note: {path}: left by process {match[1]} of this host, which no longer runs (a save killed "
                  "midway); removed it", file=sys.stderr)  # fmt: skip


# `save_pretrained`'s Hub arguments: passed to it, it would upload its own part of the folder from the temporary one
# (under that folder's name), before the processor is written.
_HUB_KWARGS = ("push_to_hub", "repo_id", "private", "token", "commit_message", "create_pr", "revision")


def _upload_folder(folder: str, name: str, repo_id: str | None = None, private: bool | None = None,
                   token: str | bool | None = None, commit_message: str | None = None, create_pr: bool = False,
                   revision: str | None = None) -> None:  # fmt: skip
    from huggingface_hub import HfApi

    api = HfApi(token=token)
    repo_id = api.create_repo(repo_id or name, private=private, exist_ok=True).repo_id
    if create_pr and revision is not None and revision.startswith("refs/pr/"):
        # An open pull request's ref: commit onto that PR, as `upload_folder(revision="refs/pr/N")` does. With
        # `create_pr` it went to `create_commit` as a new PR opened from a PR ref (not a branch: refused by the Hub,
        # after the whole save).
        create_pr = False
    if revision is not None and not revision.startswith("refs/pr"):
        # As `push_to_hub` does: the branch is created first, since a commit goes to an existing branch only, and a
        # pull request opens against one only (without it, a 404 after the whole save). A pull request to a repo
        # one cannot write to cannot create it (403): it must exist, as the commit then checks.
        from huggingface_hub.errors import HfHubHTTPError

        try:
            api.create_branch(repo_id=repo_id, branch=revision, exist_ok=True)
        except HfHubHTTPError as err:
            if not (create_pr and getattr(err.response, "status_code", None) == 403):
                raise
    _name_repo_in_card(os.path.join(folder, "README.md"), repo_id)
    commit_message = commit_message or "Upload DriveCode model, processor and pipeline"
    ignore = ["trainer/*", "checkpoint-*"]
    if create_pr and revision not in (None, "main"):
        # A pull request against another branch, as `push_to_hub` opens it: through `create_commit`, since
        # `upload_folder` (huggingface_hub 2.8) opens pull requests against the default branch only (a ValueError
        # after the whole save).
        from huggingface_hub import CommitOperationAdd
        from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

        files = sorted(
            os.path.relpath(os.path.join(root, name), folder).replace(os.sep, "/")
            for root, _, names in os.walk(folder)
            for name in names
        )
        files = filter_repo_objects(files, ignore_patterns=[*ignore, *DEFAULT_IGNORE_PATTERNS])
        operations = [
            CommitOperationAdd(path_in_repo=f, path_or_fileobj=os.path.join(folder, f)) for f in files
        ]
        api.create_commit(
            repo_id=repo_id,
            operations=operations,
            commit_message=commit_message,
            create_pr=True,
            revision=revision,
        )
        return
    api.upload_folder(
        repo_id=repo_id,
        folder_path=folder,
        commit_message=commit_message,
        create_pr=create_pr,
        revision=revision,
        ignore_patterns=ignore,
    )


# The model card's example (drivecode_hf's `model_cards/drivecode_template.md`) before it knows where the model is.
_CARD_PLACEHOLDER = 'pipeline(model="PATH_OR_REPO"'
# The line above it that tells a reader what to put there (dropped once the repo is named).
_CARD_PLACEHOLDER_NOTE = (
    '# PATH_OR_REPO: this model\'s folder, or the Hub repo id ("user/name") it was uploaded to.\n'
)


def _name_repo_in_card(readme: str, repo_id: str) -> None:
    """The card's example loads the pushed repo: its `PATH_OR_REPO` becomes `repo_id`, and the comment saying what to
    put there goes (in place, whole or not at all); a card without it (or no card) is left as it is."""
    try:
        with open(readme, encoding="utf-8") as handle:
            text = handle.read()
    except (FileNotFoundError, UnicodeDecodeError):
        return
    if _CARD_PLACEHOLDER not in text:
        return
    text = text.replace(_CARD_PLACEHOLDER_NOTE, "").replace(
        _CARD_PLACEHOLDER, f"pipeline(model={json.dumps(repo_id)}"
    )
    fd, tmp = tempfile.mkstemp(prefix=".README.md.", dir=os.path.dirname(readme))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.chmod(tmp, stat.S_IMODE(os.stat(readme).st_mode))
        os.replace(tmp, readme)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _write_drivecode_folder(model, processor, folder: str, **kwargs: Any) -> None:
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
        model.save_pretrained(folder, **kwargs)
    finally:
        if previous is None:
            del model.config.custom_pipelines
        else:
            model.config.custom_pipelines = previous
    if getattr(type(processor), "_auto_class", None) is None:
        type(processor).register_for_auto_class("AutoProcessor")
    processor.save_pretrained(folder)
    custom_object_save(DriveCodePipeline, folder)


def _fsync_tree(folder: str) -> None:
    """Flush every file of `folder` to disk before the rename publishes it (a power cut cannot publish holes)."""
    for root, _, files in os.walk(folder):
        for file in files:
            with open(os.path.join(root, file), "rb") as handle:
                os.fsync(handle.fileno())
        _fsync_dir(root)


def _fsync_dir(folder: str) -> None:
    if os.name != "posix":
        return  # directories cannot be opened for fsync elsewhere
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
