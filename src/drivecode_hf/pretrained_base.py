"""Pretrained bases for the command line: `drivecode train --base FOLDER_OR_HUB_ID [--lora R]`, and loading any
saved DriveCode folder (text or VLM) on a chosen device and dtype for `eval` / `drive`.

Not part of the remote-code set. `cli.py` parses the options and calls these; the logic lives here.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from transformers import AutoConfig

from .models.drivecode.configuration_vlm_drivecode import SUPPORTED_VLM_FAMILIES, UNSUPPORTED_VLM_FAMILIES

DTYPES = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16,
          "float16": torch.float16, "fp16": torch.float16}  # fmt: skip


def parse_dtype(name: str | None) -> torch.dtype | None:
    """`--dtype` text -> `torch.dtype` (`None` or `"auto"`: the checkpoint's / default dtype)."""
    if name in (None, "auto"):
        return None
    if name not in DTYPES:
        raise ValueError(f"--dtype {name!r}: expected one of auto, {', '.join(DTYPES)}")
    return DTYPES[name]


def _causal_lm_takes_text_config(config: Any) -> bool:
    """Whether `AutoModelForCausalLM` builds a multimodal `config`'s decoder alone, from its `text_config` (Qwen3.5's
    `Qwen3_5ForCausalLM`), rather than the whole model (Gemma-3's `Gemma3ForConditionalGeneration`): transformers
    5.27.1 takes the text config when the class's `config_class` is that sub-config's."""
    from transformers.models.auto.modeling_auto import MODEL_FOR_CAUSAL_LM_MAPPING

    try:
        model_class = MODEL_FOR_CAUSAL_LM_MAPPING[type(config)]
    except KeyError:
        return True  # (not a causal LM at all: AutoModelForCausalLM says so itself)
    text_config_class = config.sub_configs.get("text_config")
    return text_config_class is not None and getattr(model_class, "config_class", None) is text_config_class


def base_kind(base: str | os.PathLike) -> str:
    """`"vlm"` or `"lm"` for a folder / Hub id, from its config (a clear error for VLM families that cannot work)."""
    try:
        config = AutoConfig.from_pretrained(base)
    except (OSError, ValueError) as error:
        raise ValueError(f"--base {base}: not a model folder or reachable Hub id ({error})") from error
    model_type = getattr(config, "model_type", None)
    if model_type in SUPPORTED_VLM_FAMILIES:
        return "vlm"
    if model_type in UNSUPPORTED_VLM_FAMILIES:
        raise ValueError(
            f"--base {base}: model_type={model_type!r} is not supported ({UNSUPPORTED_VLM_FAMILIES[model_type]}); "
            f"supported image-text-to-text families: {sorted(SUPPORTED_VLM_FAMILIES)}"
        )
    if getattr(config, "is_encoder_decoder", False):
        raise ValueError(
            f"--base {base}: {model_type!r} is an encoder-decoder; DriveCode wraps decoder-only LMs"
        )
    text_config = config.get_text_config()
    if text_config is not config and not _causal_lm_takes_text_config(config):
        # (AutoModelForCausalLM would load the whole model, gigabytes perhaps, for `wrap_pretrained_lm` to refuse)
        raise ValueError(
            f"--base {base}: model_type={model_type!r} is a multimodal model, its decoder ({text_config.model_type!r}) "
            "under text_config; DriveCode wraps a decoder-only causal LM, or an image-text-to-text model of the "
            f"families {sorted(SUPPORTED_VLM_FAMILIES)}"
        )
    return "lm"


def load_training_base(
    base: str | os.PathLike,
    arm: str,
    train_samples: Sequence[dict],
    dtype: torch.dtype | None = None,
    seed: int = 0,
) -> tuple[Any, Any]:
    """`(model, processor)` for `drivecode train --base FOLDER_OR_HUB_ID`: a causal LM or a supported VLM, wrapped.

    The processor's number normalisation is fitted on `train_samples` (`conversations`) as for the other bases.
    `seed` fixes the fresh number path's initialisation (the same on every DDP rank).
    """
    from .training.experiment import build_processor, default_number_config

    kind = base_kind(base)
    torch.manual_seed(seed)
    if kind == "lm":
        from transformers import AutoModelForCausalLM, AutoTokenizer

        from .wrapping import wrap_pretrained_lm

        tokenizer = AutoTokenizer.from_pretrained(base)
        if tokenizer.pad_token is None:
            # (GPT-2's and many Llama checkpoints' tokenizers: training's collator refused it once the model had loaded)
            raise ValueError(
                f"--base {base}: its tokenizer has no pad token, which training pads batches with; give it one in the "
                "model's folder (a local copy, for a Hub id): `tokenizer = AutoTokenizer.from_pretrained(FOLDER); "
                "tokenizer.pad_token = tokenizer.eos_token; tokenizer.save_pretrained(FOLDER)`, then --base FOLDER "
                "(padded positions get attention mask 0 and label -100 whatever the token)"
            )
        language_model = AutoModelForCausalLM.from_pretrained(base, dtype=dtype)
        # Wrapped before the processor adds `<number_token>`: the wrapper initialises only a token new to the
        # tokenizer (a spare row of a padded vocabulary is set to the mean of the tokenizer's rows).
        model, tokenizer = wrap_pretrained_lm(language_model, tokenizer, number_mode=arm)
        return model, build_processor(tokenizer, arm, train_samples)

    from transformers import AutoModelForImageTextToText

    from .wrapping_vlm import wrap_pretrained_vlm

    vlm = AutoModelForImageTextToText.from_pretrained(base, dtype=dtype)
    number_config = default_number_config(arm)
    model, processor = wrap_pretrained_vlm(vlm, base, number_mode=arm, number_config=number_config)
    if number_config["normalization"] in ("zscore", "minmax"):
        processor.fit_normalization([sample["conversations"] for sample in train_samples])
    return model, processor


def _check_finished_training(path: Path) -> None:
    """Refuses a `drivecode train` output whose run has not finished: its model files, if any, are an earlier
    run's (a fresh run replaces them only at its end) or none at all."""
    from .cli import TRAIN_RECORD

    record = path / TRAIN_RECORD
    if not record.is_file():
        return  # not a `drivecode train` output (a demo checkpoint, a saved folder)
    try:
        status = json.loads(record.read_text()).get("status")
    except (OSError, ValueError, AttributeError) as err:
        raise ValueError(f"{record}: cannot read the training record ({err})") from None
    if status != "complete":
        raise ValueError(
            f"{path}: its `drivecode train` run has status {status!r} ({TRAIN_RECORD}): still running, or "
            f"interrupted (finish it with `drivecode train ... --output {path} --resume`); the model files there are "
            f"not that run's."
        )


def missing_chat_template(processor: Any, source: str | os.PathLike) -> str | None:
    """What is missing when `processor` (loaded from the folder or Hub id `source`) has no chat template, its own or
    its tokenizer's, which renders every conversation (the processor's own error names neither); None when it has
    one."""
    tokenizer = getattr(processor, "tokenizer", None)
    if getattr(processor, "chat_template", None) or getattr(tokenizer, "chat_template", None):
        return None
    where = f"the folder {source} has" if Path(source).expanduser().is_dir() else f"{source} has"
    return (
        f"{source}: no chat template, which renders every conversation: {where} no chat_template.jinja "
        "(nor a chat_template in its tokenizer_config.json or processor_config.json); put the template of the "
        "model or tokenizer it came from there as chat_template.jinja"
    )


def load_checkpoint(
    folder: str | os.PathLike, device: str | None = None, dtype: torch.dtype | str | None = None
) -> tuple[Any, Any]:
    """`(model, processor)` of a saved DriveCode folder (text or VLM), on `device` in `dtype` (eval mode).

    The number path stays fp32 whatever `dtype` (`_keep_in_fp32_modules_strict`).
    """
    from .models.drivecode.configuration_drivecode import DriveCodeConfig
    from .models.drivecode.configuration_vlm_drivecode import DriveCodeVLMConfig
    from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
    from .models.drivecode.modeling_vlm_drivecode import DriveCodeVLMForConditionalGeneration
    from .models.drivecode.processing_drivecode import DriveCodeProcessor
    from .models.drivecode.processing_vlm_drivecode import DriveCodeVLMProcessor

    if isinstance(dtype, str):
        dtype = parse_dtype(dtype)
    path = Path(folder)
    _check_finished_training(path)
    config = AutoConfig.from_pretrained(path)
    if not isinstance(config, DriveCodeConfig):
        raise ValueError(
            f"{path} is not a DriveCode model folder: its config.json has model_type {config.model_type!r} "
            f"(expected {DriveCodeConfig.model_type!r} or {DriveCodeVLMConfig.model_type!r}); wrap a plain LM or VLM "
            f"first (`wrap_pretrained_lm`, `wrap_pretrained_vlm`, or `drivecode train --base {path}`)."
        )
    if isinstance(config, DriveCodeVLMConfig):
        model_class, processor_class = DriveCodeVLMForConditionalGeneration, DriveCodeVLMProcessor
    else:
        model_class, processor_class = DriveCodeForCausalLM, DriveCodeProcessor
    from safetensors import SafetensorError

    from .models.drivecode.modeling_drivecode import missing_number_path

    try:
        model, info = model_class.from_pretrained(path, dtype=dtype, output_loading_info=True)
    except SafetensorError as err:
        raise ValueError(
            f"{path}: the weights cannot be read ({err}); the file is truncated or corrupt"
        ) from None
    except ValueError as err:
        # The model's own load check (NaN/inf number weights, named) does not know the folder; `drive` loads
        # several checkpoints, and the message must say which one is refused.
        if str(path) in str(err):
            raise
        raise ValueError(f"{path}: {err}") from None
    missing = missing_number_path(info.get("missing_keys", ()))
    if missing:
        raise ValueError(
            f"{path}: the checkpoint has no {', '.join(missing)}; it would run with a random number path (was it "
            "saved by something other than `save_pretrained` / `save_drivecode_folder`, or edited?)"
        )
    if device is not None:
        model = model.to(device)
    processor = processor_class.from_pretrained(path)
    from .models.drivecode.pipeline_drivecode import check_drivecode_parts

    try:  # a processor saved from another tokenizer or mode would lose every number silently
        check_drivecode_parts(model, processor)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return model.eval(), processor


def ran_in(model: Any) -> dict[str, str]:
    """Where and in which dtype a loaded DriveCode model runs, for a run's record (`eval`'s metrics, `drive`'s
    results): `device`, `dtype` (the weights'; `--dtype auto` is the checkpoint's) and `number_path_dtype` (fp32
    whatever `dtype`). Accuracy and latency depend on all three."""
    return {
        "device": str(model.device),
        "dtype": str(model.get_input_embeddings().weight.dtype).removeprefix("torch."),
        "number_path_dtype": str(model.number_head.linear_1.weight.dtype).removeprefix("torch."),
    }


def lora_for_training(model: Any, r: int) -> Any:
    """The PEFT model `drivecode train --lora R` trains (trainable-parameter share printed)."""
    from .lora import apply_lora

    return apply_lora(model, r=r)


def finish_lora(peft_model: Any, processor: Any, output_dir: str | os.PathLike) -> Any:
    """Saves the adapters with the processor in `output_dir/lora_adapter/` and returns the merged model."""
    from .lora import save_lora

    save_lora(peft_model, processor, Path(output_dir) / "lora_adapter")
    return peft_model.merge_and_unload()


class DriveCodeVLMCollator:
    r"""
    `Trainer` collator for image + conversation rows (`drivecode data --render`, LLaVA-format data): each batch goes
    through [`DriveCodeVLMProcessor`] at once (the VLM's image preprocessing, padding, numbers, assistant labels).

    Rows are dicts with `conversations` (LLaVA `from`/`value` or `role`/`content` messages, `<image>` where the
    image goes) and `images` (a list of PIL images or arrays, one per `<image>`). Use with
    `TrainingArguments(remove_unused_columns=False)`, so that Trainer hands the raw columns to the collator.

    With `require_answers` (the default), a row that has nothing to train on (its labels all -100: no assistant
    turn, or none left after truncation) is refused when its batch is collated, by its place in the batch (and its
    `id`): a training set of such rows trained silently at a loss of 0. Evaluation rows scored on generated answers
    only may be questions: `require_answers=False` (their eval loss counts nothing), as `drivecode train` does, which
    checks its training rows by index beforehand (`image_training_data`).
    """

    def __init__(self, processor: Any, require_answers: bool = True):
        self.processor = processor
        self.require_answers = require_answers

    def __call__(self, rows: Sequence[dict]) -> dict:
        images = [list(row.get("images") or []) for row in rows]
        encoded = self.processor(
            text=[row["conversations"] for row in rows], images=images if any(images) else None, padding=True
        )
        labels = encoded.get("labels") if self.require_answers else None
        if labels is not None:
            for k in (~torch.as_tensor(labels).ne(-100).any(dim=-1)).nonzero().flatten().tolist():
                row = rows[k]
                ident = "" if row.get("id") is None else f" (id {row['id']!r})"
                roles = [
                    t.get("from", t.get("role")) if isinstance(t, dict) else type(t).__name__
                    for t in row["conversations"]
                ]
                raise ValueError(
                    f"DriveCodeVLMCollator: row {k} of the batch{ident} has nothing to train on (its labels are all "
                    f"-100; its turns: {roles}): a training row needs an assistant answer ({{'from': 'gpt', ...}} "
                    "or {'role': 'assistant', ...}) that truncation leaves in; for rows that are questions only "
                    "(evaluation scored on generated answers), DriveCodeVLMCollator(processor, require_answers=False)"
                )
        return dict(encoded)


def image_training_data(processor: Any, dataset: Any, require_answers: bool = True) -> Any | None:
    """The raw `conversations` + `images` rows of `dataset` for a VLM processor on image data, else `None`.

    `drivecode train --base <VLM>` on `drivecode data --render` output trains on the frames through
    [`DriveCodeVLMCollator`]; text bases and image-less data keep the
    encoded text features. With `require_answers`, a row without an assistant turn is refused, by its index (it would
    train on nothing: its labels all -100), as `encode_dataset` refuses it from the text features.
    """
    from .models.drivecode.processing_drivecode import role_and_content
    from .models.drivecode.processing_vlm_drivecode import DriveCodeVLMProcessor

    if not isinstance(processor, DriveCodeVLMProcessor) or "images" not in dataset.column_names:
        return None
    # `load_driving_dataset` gives every row an `images` list, empty on image-less data: no frame, no image rows
    # (counted in Arrow, without decoding a frame)
    import pyarrow as pa
    import pyarrow.compute as pc

    try:
        most_frames = pc.max(pc.list_value_length(dataset.with_format("arrow")["images"])).as_py()
    except (
        pa.ArrowInvalid,
        pa.ArrowNotImplementedError,
        TypeError,
    ):  # (not a list column: left to the collator)
        most_frames = 1
    if not most_frames:
        return None
    owner = "image_training_data"
    for i, conversation in enumerate(dataset["conversations"]) if require_answers else ():
        roles = [role_and_content(message, owner, i, k)[0] for k, message in enumerate(conversation)]
        if "assistant" not in roles:
            raise ValueError(
                f"{owner}: row {i} of the dataset: no assistant turn to train on (its turns: {roles}); a training "
                "conversation needs at least one answer ({'from': 'gpt', ...} or {'role': 'assistant', ...})"
            )
    return dataset.select_columns(["conversations", "images"])


HIGHWAY_FRAMES = "highway_render"
"""`prompt_frames` of a run trained on `drivecode data --render` frames: one highway-env frame per prompt, its
`<image>` line first (`drivecode_hf.data.highway.generate_dataset(render=True)`), which the closed loop renders
alike (`ModelPolicy(frames=True)`)."""


def _highway_frames(data_dir: str | os.PathLike) -> str | None:
    """`HIGHWAY_FRAMES` / `None` for a `drivecode data` folder with / without rendered frames, `"other"` for any
    other data (LLaVA JSON, BDD-X, ...)."""
    from .data.dataset_io import GENERATOR

    try:
        meta = json.loads((Path(data_dir) / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "other"
    if not isinstance(meta, dict) or meta.get("generator") != GENERATOR:
        return "other"
    return HIGHWAY_FRAMES if (meta.get("settings") or {}).get("render") else None


def training_prompt_frames(data_dir: str | os.PathLike, with_images: bool) -> str | None:
    """What the prompts of a `drivecode train` run held besides their text, for its record (`prompt_frames`):
    `None` (text only: a text model, or image-less data), `HIGHWAY_FRAMES` (`drivecode data --render` frames) or
    `"other"` (frames of other data, e.g. LLaVA JSON, that the closed loop cannot render)."""
    return (_highway_frames(data_dir) or "other") if with_images else None


def run_prompt_frames(folder: str | os.PathLike) -> tuple[str | None, str]:
    """`(prompt_frames, how it is known)` of the saved model in `folder`: what its training prompts held besides
    text (see `training_prompt_frames`), or `"unknown"` for a VLM folder whose training left no record of it.

    Read from the folder's `drivecode train` record; a record written before it kept `prompt_frames` gives it from
    its `--data` folder's `meta.json` when that is still there. A text model (not a VLM) never reads frames.
    """
    from .cli import TRAIN_RECORD
    from .models.drivecode.configuration_vlm_drivecode import DriveCodeVLMConfig

    path = Path(folder)
    if not isinstance(AutoConfig.from_pretrained(path), DriveCodeVLMConfig):
        return None, "a text model"
    record_path = path / TRAIN_RECORD
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "unknown", f"no readable {TRAIN_RECORD} in {path}"
    if "prompt_frames" in record:
        return record["prompt_frames"], f"{record_path}: prompt_frames"
    data = (record.get("args") or {}).get("data")
    if data and (Path(data) / "meta.json").is_file():
        frames = _highway_frames(data)  # (image-less highway data: text prompts; other data: either)
        return frames if frames != "other" else "unknown", f"{record_path}: --data {data}"
    return "unknown", f"{record_path} has no prompt_frames and its --data {data} is gone"


__all__ = [
    "DriveCodeVLMCollator",
    "HIGHWAY_FRAMES",
    "image_training_data",
    "run_prompt_frames",
    "training_prompt_frames",
    "base_kind",
    "finish_lora",
    "load_checkpoint",
    "load_training_base",
    "lora_for_training",
    "missing_chat_template",
    "parse_dtype",
    "ran_in",
]
