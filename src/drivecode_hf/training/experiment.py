"""One experiment = the paper's arms trained and evaluated on identical data (Tables I, III, A5, A6).

Owns: building the tokenizer, the per-arm processor and model (same architecture, same initialisation,
only `number_mode` differs), encoding conversations into features, training with the HF `Trainer`, and
generating + parsing answers for evaluation. It does not own the data (`drivecode_hf.data`) or the metric
definitions (`drivecode_hf.evaluation`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm
from transformers import LlamaConfig, PreTrainedTokenizerBase, TrainerCallback, TrainingArguments
from transformers.trainer_callback import PrinterCallback

from ..evaluation.answers import ParsedAnswer, combine_turn_answers, scored_turns
from ..models.drivecode.collator_drivecode import DriveCodeDataCollator
from ..models.drivecode.configuration_drivecode import NUMBER_MODES, DriveCodeConfig
from ..models.drivecode.modeling_drivecode import DriveCodeForCausalLM
from ..models.drivecode.processing_drivecode import DriveCodeProcessor
from .tokenizer import train_driving_tokenizer
from .trainer import (
    DriveCodeTrainer,
    check_labelled,
    is_peft_model,
    load_full_checkpoint,
    resume_checkpoint,
)

# Arms whose `<number_token>` carries a value (in or out) see normalised values: the paper's Table A1, and a small
# CPU prototype where raw 0-48 m/s values made the farthest waypoint worse than text. The `text` arm writes digits.
DEFAULT_NORMALIZATION = {
    arm: "zscore" if mode.numbers_in or mode.numbers_out else "raw" for arm, mode in NUMBER_MODES.items()
}
# The z-scored arms squash the lateral quantities with an asinh of their robust z-score
# (`NumberTextConfig.normalization_transforms`): steering, the ego's heading and the waypoints' y. Each lies mostly
# within a degree or half a metre while lane changes reach 25 degrees and 15 m, so a plain z-score (std several
# times the robust scale) leaves the lane-keeping corrections near 0 in model space.
# * Steering first: on screening data (data seed 1, closed-loop seeds 30000+, two training seeds) it raised the
#   drivecode arm's driving score from 0.72 / 0.68 to 0.96 / 0.85 and its steering A0.1 from 30 % to 69 %, while its
#   steering RMSE, which a few lane-change commands dominate, rose from 3.32 to 3.68.
# * Then heading and waypoint y: on an AVX2-only machine, where the main job's drivecode arm drifted out of its lane
#   (a counterfactual prompt showed its waypoints barely moving with the heading), they took the arm's screening driving score
#   (data seed 0, closed-loop seeds 30000+, three training seeds) from 0.85 / 0.62 to 1.00 / 0.97, and the episodes
#   that did not finish cleanly from 14 of 36 to 2; on other data (data seed 1) from 0.96 / 0.62 to 1.00 / 0.71,
#   while that data's open-loop speed and waypoint errors rose (README, "What the demo measures").
DEFAULT_NORMALIZATION_TRANSFORMS = {
    "angle@steering": "asinh",
    "angle@heading": "asinh",
    "coordinate.y@waypoints": "asinh",
}


@dataclass
class ModelSize:
    """A small Llama trained from scratch (the CPU-sized stand-in for the paper's 7B backbone)."""

    hidden_size: int = 128
    num_hidden_layers: int = 4
    num_attention_heads: int = 4
    intermediate_size: int = 384
    max_position_embeddings: int = 512

    def text_config(self, tokenizer: PreTrainedTokenizerBase) -> LlamaConfig:
        return LlamaConfig(
            vocab_size=len(tokenizer),
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_hidden_layers,
            num_attention_heads=self.num_attention_heads,
            num_key_value_heads=self.num_attention_heads,
            max_position_embeddings=self.max_position_embeddings,
            bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
            pad_token_id=tokenizer.pad_token_id,
            tie_word_embeddings=True,
        )


@dataclass
class TrainSettings:
    """Optimisation settings shared by every arm (the paper: AdamW, cosine schedule, warmup 3%).

    `save_steps` / `eval_steps` of 0 turn checkpointing / evaluation off; `extra_args` are any other
    `TrainingArguments` fields and win over the ones set here (e.g. `{"report_to": ["tensorboard"]}`).
    """

    max_steps: int = 900
    batch_size: int = 32
    learning_rate: float = 2e-3
    weight_decay: float = 0.01
    warmup_ratio: float = 0.03
    seed: int = 0
    logging_steps: int = 50
    bf16: bool = False
    report_to: str | list[str] = "none"
    save_steps: int = 0
    save_total_limit: int | None = 2
    eval_steps: int = 0
    eval_batch_size: int = 32
    extra_args: dict = field(default_factory=dict)

    def training_arguments(self, output_dir: str | Path, progress: bool = True) -> TrainingArguments:
        kwargs = dict(
            output_dir=str(output_dir),
            max_steps=self.max_steps,
            per_device_train_batch_size=self.batch_size,
            per_device_eval_batch_size=self.eval_batch_size,
            learning_rate=self.learning_rate,
            weight_decay=self.weight_decay,
            lr_scheduler_type="cosine",
            warmup_steps=self.warmup_ratio,  # a float < 1 is a ratio of max_steps in transformers 5.x
            optim="adamw_torch",
            logging_steps=self.logging_steps,
            save_strategy="steps" if self.save_steps > 0 else "no",
            save_steps=max(self.save_steps, 1),
            save_total_limit=self.save_total_limit,
            eval_strategy="steps" if self.eval_steps > 0 else "no",
            eval_steps=max(self.eval_steps, 1),
            report_to=self.report_to,
            seed=self.seed,
            data_seed=self.seed,
            bf16=self.bf16,
            remove_unused_columns=False,  # our collator reads number_values / number_pair_ids
            dataloader_num_workers=0,
            dataloader_pin_memory=torch.cuda.is_available(),
            # On a CPU-only machine accelerate only sets up multi-process (gloo) DDP under torchrun with use_cpu.
            use_cpu=not torch.cuda.is_available(),
            disable_tqdm=not progress,
        )
        kwargs.update(self.extra_args)
        return TrainingArguments(**kwargs)


def conversation_texts(samples: Sequence[dict]) -> list[str]:
    return [turn["value"] for sample in samples for turn in sample["conversations"]]


def build_tokenizer(samples: Sequence[dict], vocab_size: int = 1024) -> PreTrainedTokenizerBase:
    """A byte-level BPE (digits one per token) trained on the training conversations."""
    return train_driving_tokenizer(conversation_texts(samples), vocab_size=vocab_size)


def default_number_config(
    arm: str, normalization: str | None = None, normalization_transforms: dict[str, str] | None = None
) -> dict:
    """The arm's `number_config`: its default normalisation and, for z-scored arms, the transforms (`None`:
    `DEFAULT_NORMALIZATION_TRANSFORMS`, `{}`: plain z-scores)."""
    normalization = normalization or DEFAULT_NORMALIZATION[arm]
    if normalization_transforms is None:
        normalization_transforms = DEFAULT_NORMALIZATION_TRANSFORMS
    number_config = {"normalization": normalization}
    if normalization_transforms and normalization == "zscore":
        number_config["normalization_transforms"] = dict(normalization_transforms)
    return number_config


def build_processor(
    tokenizer: PreTrainedTokenizerBase,
    arm: str,
    train_samples: Sequence[dict],
    normalization: str | None = None,
    normalization_transforms: dict[str, str] | None = None,
) -> DriveCodeProcessor:
    """The arm's processor, with normalisation statistics fitted on the training split only.

    `normalization_transforms` (see `NumberTextConfig`; `None`: `DEFAULT_NORMALIZATION_TRANSFORMS`, `{}`: plain
    z-scores) apply to z-scored arms; an arm whose numbers stay raw text ignores them."""
    if arm not in NUMBER_MODES:
        raise ValueError(f"build_processor: unknown arm {arm!r}; expected one of {sorted(NUMBER_MODES)}.")
    number_config = default_number_config(arm, normalization, normalization_transforms)
    processor = DriveCodeProcessor(tokenizer=tokenizer, number_mode=arm, number_config=number_config)
    if number_config["normalization"] in ("zscore", "minmax"):
        processor.fit_normalization([sample["conversations"] for sample in train_samples])
    return processor


def build_model(
    processor: DriveCodeProcessor, arm: str, size: ModelSize | None = None, seed: int = 0, **config_kwargs
) -> DriveCodeForCausalLM:
    """A from-scratch model; the same `seed` gives every arm the same initial weights."""
    size = size or ModelSize()
    config = DriveCodeConfig(
        text_config=size.text_config(processor.tokenizer),
        number_token_id=processor.number_token_id,
        number_mode=arm,
        **config_kwargs,
    )
    torch.manual_seed(seed)
    model = DriveCodeForCausalLM(config)
    model.generation_config.pad_token_id = processor.tokenizer.pad_token_id
    model.generation_config.eos_token_id = processor.tokenizer.eos_token_id
    model.generation_config.bos_token_id = processor.tokenizer.bos_token_id
    return model


def encode_samples(
    processor: DriveCodeProcessor,
    samples: Sequence[dict],
    batch_size: int = 256,
    require_answers: bool = True,
) -> list[dict]:
    """Training features (lists) for each conversation: input ids, values, pair ids and assistant-only labels.

    A sample the processor refuses, or (with `require_answers`) one without an assistant turn (no label: it would
    train on nothing), is named by its index in `samples`, not by its place in the batch. Held-out samples scored on
    generated answers may be questions only (`require_answers=False`; their eval loss counts nothing)."""
    features = []
    for start in range(0, len(samples), batch_size):
        chunk = [sample["conversations"] for sample in samples[start : start + batch_size]]
        try:
            encoded = processor(text=chunk, return_labels=True)
        except (TypeError, ValueError):
            for k, conversation in enumerate(chunk):  # which sample: encode them one by one
                try:
                    processor(text=[conversation], return_labels=True)
                except (TypeError, ValueError) as err:
                    message = str(err).replace("sample 0, ", "", 1)  # (its place in this one-sample batch)
                    raise type(err)(f"encode_samples: sample {start + k}: {message}") from err
            raise
        if require_answers:
            check_labelled(
                encoded["labels"], chunk, lambda k, start=start: f"encode_samples: sample {start + k}"
            )
        keys = ("input_ids", "attention_mask", "number_values", "number_pair_ids", "labels")
        for row in range(len(chunk)):
            features.append({key: encoded[key][row] for key in keys})
    return features


class _FeatureDataset(torch.utils.data.Dataset):
    def __init__(self, features: list[dict]):
        self.features = features

    def __len__(self) -> int:
        return len(self.features)

    def __getitem__(self, index: int) -> dict:
        return self.features[index]


def _as_dataset(features: list[dict] | Any) -> Any:
    return _FeatureDataset(features) if isinstance(features, list) else features


class LossPrinter(TrainerCallback):
    """Prints the logged training loss, as `  [label] step N/M  loss L`, at every `every`-th step and the last one.

    Args:
        label (`str`, *optional*): the arm's name, written padded to 15 characters; none without it.
        every (`int`, *optional*, defaults to `1`): print at steps 1, 1 + every, 1 + 2 * every, ... (of the logged ones).
    """

    def __init__(self, label: str | None = None, every: int = 1) -> None:
        self.prefix = f"[{label:15s}] " if label is not None else ""
        self.every = every

    def on_log(
        self, args: TrainingArguments, state: Any, control: Any, logs: dict | None = None, **kwargs: Any
    ):
        step = state.global_step
        if logs and "loss" in logs and ((step - 1) % self.every == 0 or step == state.max_steps):
            print(
                f"  {self.prefix}step {step:4d}/{state.max_steps}  loss {float(logs['loss']):.3f}", flush=True
            )


def train_arm(
    model: DriveCodeForCausalLM,
    processor: DriveCodeProcessor,
    features: list[dict] | Any,
    settings: TrainSettings,
    output_dir: str | Path,
    progress: bool = True,
    callbacks: list | None = None,
    eval_features: list[dict] | Any | None = None,
    generation_samples: Sequence[dict] | None = None,
    resume_from_checkpoint: str | bool | None = None,
    data_collator: Any = None,
) -> list[dict]:
    """Trains `model` in place with `DriveCodeTrainer`; returns the log history.

    `features` / `eval_features`: lists of feature dicts (`encode_samples`) or `datasets.Dataset`s
    (`training.trainer.encode_dataset`). With `settings.eval_steps > 0`, `eval_features` give `eval_loss` and
    `generation_samples` the paper's metrics on generated answers at each evaluation. `resume_from_checkpoint`
    (a checkpoint folder, or True for the newest complete one under `output_dir`, skipping with a warning, and
    leaving there, any newer one cut short while saving: `_resume_checkpoint`) continues an interrupted run; from a
    checkpoint that has reached `settings.max_steps` it trains nothing and loads that checkpoint's model
    (`load_finished_checkpoint`).
    `data_collator` replaces the default `DriveCodeDataCollator` (e.g. `DriveCodeVLMCollator` on raw image rows).
    """
    if settings.eval_steps > 0 and eval_features is None:
        raise ValueError(f"train_arm: eval_steps={settings.eval_steps} needs eval_features (held-out data)")
    collator = data_collator or DriveCodeDataCollator(
        pad_token_id=processor.tokenizer.pad_token_id, padding_side="right"
    )
    trainer = DriveCodeTrainer(
        model=model,
        args=settings.training_arguments(output_dir, progress=progress),
        train_dataset=_as_dataset(features),
        eval_dataset=_as_dataset(eval_features) if settings.eval_steps > 0 else None,
        data_collator=collator,
        processing_class=processor.tokenizer,
        callbacks=callbacks,
        processor=processor,
        generation_samples=generation_samples if settings.eval_steps > 0 else None,
    )
    if not progress:  # without a progress bar, Trainer prints raw log dicts; the callbacks report instead
        trainer.remove_callback(PrinterCallback)
    checkpoint = _resume_checkpoint(
        resume_from_checkpoint,
        output_dir,
        weights=not (trainer.is_deepspeed_enabled or trainer.is_fsdp_enabled),
    )
    reached = _checkpoint_step(checkpoint) if checkpoint else 0
    if reached > settings.max_steps:
        raise ValueError(
            f"train_arm: {checkpoint} has reached step {reached}, past max_steps={settings.max_steps}"
        )
    # From the checkpoint at the end, no step: the Trainer would train one past it inside an epoch. (The Trainer is
    # built all the same: it sets the model up as a run leaves it, e.g. `config.use_cache`.)
    if reached == settings.max_steps:
        if trainer.is_deepspeed_enabled or trainer.is_fsdp_enabled:
            raise ValueError(
                f"train_arm: {checkpoint} has reached max_steps={reached}; under DeepSpeed or FSDP its model is not "
                "loaded from the checkpoint without training (its weights may be sharded or 16-bit)"
            )
        return load_finished_checkpoint(model, checkpoint)
    trainer.train(resume_from_checkpoint=checkpoint)
    model.eval()
    return trainer.state.log_history


def _resume_checkpoint(resume: str | Path | bool | None, output_dir: str | Path, weights: bool) -> str | None:
    """The checkpoint `train_arm` resumes from (None: none): `resume_checkpoint`'s."""
    hint = "every TrainSettings.save_steps steps, none with save_steps=0"
    return resume_checkpoint(resume, output_dir, weights, where="train_arm", save_hint=hint, stacklevel=4)


def _checkpoint_step(checkpoint: str | Path) -> int:
    """The step a Trainer checkpoint has reached (`global_step` in its trainer_state.json)."""
    return json.loads((Path(checkpoint) / "trainer_state.json").read_text()).get("global_step", 0)


def load_finished_checkpoint(model: torch.nn.Module, checkpoint: str | Path) -> list[dict]:
    """Loads into `model` the weights of a Trainer checkpoint that has reached its run's `max_steps`, with no step
    trained, and returns the checkpoint's log history: `model` as `train_arm` would leave it at the end of that run
    (in eval mode), but for the Trainer's closing timing entry (`train_runtime`, ...), which the run never logged.

    For a run killed after its last checkpoint, before its final save: `train_arm(resume_from_checkpoint=...)` would
    train a step past `max_steps` when the checkpoint falls inside an epoch (transformers 5.27.1 checks whether to
    stop only after an optimiser step). Loads a PEFT model's adapters (and its `modules_to_save`) with PEFT's
    `load_adapter`, as the Trainer's resume does, and any other model with `load_full_checkpoint`.
    """
    checkpoint = Path(checkpoint)
    if is_peft_model(model):
        result = model.load_adapter(str(checkpoint), adapter_name=model.active_adapter, is_trainable=True)
        if result.unexpected_keys:
            raise ValueError(f"{checkpoint}: adapter weights that {type(model.base_model.model).__name__} does not "
                             f"have: {sorted(result.unexpected_keys)[:5]}")  # fmt: skip
    else:
        load_full_checkpoint(model, checkpoint)
    model.eval()
    return json.loads((checkpoint / "trainer_state.json").read_text())["log_history"]


@dataclass
class GenerationResult:
    texts: list[str]
    decode_steps: list[int]
    seconds: float
    n_samples: int
    finished: list[bool] = field(default_factory=list)  # answer ended with end-of-sequence (not cut off)

    @property
    def ms_per_answer(self) -> float:
        return 1000.0 * self.seconds / max(self.n_samples, 1)

    def summary(self) -> dict:
        return {
            "mean_decode_steps": sum(self.decode_steps) / max(len(self.decode_steps), 1),
            "ms_per_answer": self.ms_per_answer,
            "seconds": self.seconds,
        }


def decode_generated(
    processor: DriveCodeProcessor,
    sequences: torch.Tensor,
    number_values: torch.Tensor | None,
    prompt_len: int,
    stopped_at: Sequence[int | None] | None = None,
    stop_ids: Sequence[int] | None = None,
) -> tuple[list[str], list[int]]:
    """The answers of a `generate` output: each row's new tokens up to and including its first stop token (or up
    to `stopped_at[row]` when a stopping criterion cut it earlier), decoded with the numbers written back; and
    their lengths in decode steps. `sequences` / `number_values`: `(batch, prompt_len + new)`. `stop_ids`: the
    ids `generate` stopped at (`_stop_ids`: the tokenizer's eos and the generation config's); by default the
    tokenizer's eos."""
    stops = torch.tensor(
        [processor.tokenizer.eos_token_id] if stop_ids is None else list(stop_ids), device=sequences.device
    )
    texts, lengths = [], []
    for row in range(sequences.shape[0]):
        ids = sequences[row, prompt_len:]
        finished = torch.isin(ids, stops).nonzero()
        length = int(finished[0]) + 1 if len(finished) else int(ids.shape[0])
        if stopped_at is not None and stopped_at[row] is not None:
            length = min(length, stopped_at[row])
        lengths.append(length)
        values = number_values[row, prompt_len : prompt_len + length] if number_values is not None else None
        texts.append(processor.decode(ids[:length], number_values=values, skip_special_tokens=True).strip())
    return texts, lengths


def _stop_ids(model: torch.nn.Module, processor: DriveCodeProcessor) -> list[int]:
    """The tokenizer's end-of-sequence id and any the model's generation config stops at (a chat model's
    `<|im_end|>`)."""
    stops = getattr(getattr(model, "generation_config", None), "eos_token_id", None)
    stops = stops if isinstance(stops, list | tuple) else [stops]
    return sorted({processor.tokenizer.eos_token_id, *stops} - {None})


def _up_to_last_question(conversations: Sequence[dict]) -> list[dict]:
    last = max((k for k, turn in enumerate(conversations) if turn.get("from") == "human"), default=None)
    if last is None:
        raise ValueError(
            f"a sample to answer has no human turn (its turns: {[t.get('from', sorted(t)) for t in conversations]}; "
            "evaluation reads LLaVA turns, {'from': 'human' or 'gpt', 'value': ...})"
        )
    return list(conversations[: last + 1])


@torch.inference_mode()
def generate_answers(
    model: DriveCodeForCausalLM,
    processor: DriveCodeProcessor,
    samples: Sequence[dict],
    batch_size: int = 64,
    max_new_tokens: int = 160,
    progress: bool = True,
    desc: str = "generate",
) -> GenerationResult:
    """Greedy answers to each sample's last human turn, the turns before it as the prompt's history (a
    generated row, one question and its answer: its question alone), decoded with the numbers written back."""
    model.eval()
    eos_ids = _stop_ids(model, processor)
    texts, steps, finished = [], [], []
    start = time.perf_counter()
    batches = range(0, len(samples), batch_size)
    for begin in tqdm(batches, desc=desc, disable=not progress, unit="batch"):
        chunk = samples[begin : begin + batch_size]
        prompts = [_up_to_last_question(sample["conversations"]) for sample in chunk]
        # A wrapped pretrained VLM (DriveCodeVLMProcessor) answers with the samples' frames when they have them.
        frames = [list(sample.get("images") or []) for sample in chunk]
        with_images = hasattr(processor, "vlm_processor") and any(frames)
        inputs = processor(
            text=prompts, add_generation_prompt=True, padding=True, padding_side="left", return_tensors="pt",
            **({"images": frames} if with_images else {}),
        )  # fmt: skip
        image_inputs = {k: v for k, v in inputs.items() if with_images and k.startswith(("pixel_", "image_"))}
        out = model.generate(
            **image_inputs,
            input_ids=inputs["input_ids"],
            attention_mask=inputs["attention_mask"],
            number_values=inputs["number_values"],
            max_new_tokens=max_new_tokens,
            do_sample=False,
            return_dict_in_generate=True,
        )
        chunk_texts, lengths = decode_generated(
            processor,
            out.sequences,
            getattr(out, "number_values", None),
            inputs["input_ids"].shape[1],
            stop_ids=eos_ids,  # a row that stopped at a generation-config stop is padded after it, not ended by eos
        )
        texts += chunk_texts
        steps += lengths
        # Ended with end-of-sequence: the tokenizer's or any the generation config stops at (a chat model's
        # `<|im_end|>`), not cut off by `max_new_tokens`.
        new_tokens = out.sequences[:, inputs["input_ids"].shape[1] :]
        finished += (
            torch.isin(new_tokens, torch.tensor(eos_ids, device=new_tokens.device)).any(dim=1).tolist()
        )
    seconds = time.perf_counter() - start
    return GenerationResult(
        texts=texts, decode_steps=steps, seconds=seconds, n_samples=len(samples), finished=finished
    )


@dataclass
class SampleAnswers:
    """What `answer_samples` returns: one `ParsedAnswer` per sample, the `GenerationResult` of every question
    answered, and `(generated, reference)` for each question scored as text only (`text_answers=True`)."""

    parsed: list[ParsedAnswer]
    result: GenerationResult
    text_answers: list[tuple[str, str]] = field(default_factory=list)


def answer_samples(
    model: DriveCodeForCausalLM,
    processor: DriveCodeProcessor,
    samples: Sequence[dict],
    text_answers: bool = False,
    **generate_kwargs,
) -> SampleAnswers:
    """Answer and parse `samples` the way evaluation scores them: each question `scored_turns` names for a
    sample (one for a generated row; a DriveGPT4 BDD-X row's action, why and speed/turning-angle questions, each
    with the turns before it as history) answered by `generate_answers`, and each sample's answers combined into
    one `ParsedAnswer` (`combine_turn_answers`). With `text_answers`, also every other question with a reference
    answer (an OmniDrive scene question), kept as `(generated, reference)` for the text metrics. `generate_kwargs`
    go to `generate_answers`.
    """
    plans = [scored_turns(s["conversations"], s.get("targets"), text_answers=text_answers) for s in samples]
    questions = [
        {**sample, "conversations": list(sample["conversations"][: turn.turn + 1])}
        for sample, plan in zip(samples, plans)
        for turn in plan
    ]
    result = generate_answers(model, processor, questions, **generate_kwargs)
    answers = iter(zip(result.texts, result.finished))
    parsed, scored_as_text = [], []
    for plan in plans:
        texts, numeric, complete = [], [], []
        for turn in plan:
            text, finished = next(answers)
            if turn.reference is not None:
                scored_as_text.append((text, turn.reference))
            else:
                texts.append(text)
                numeric.append(turn)
                # An answer that ended with end-of-sequence is read to its end (a number may close it: "...,
                # Turning angle: -2.5"), except for a generated row's (its reference in `format_answer`'s layout
                # ends with a sentence, so one ending in a number is read as before: as possibly cut off).
                complete.append(finished and not turn.labelled)
        parsed.append(
            combine_turn_answers(texts, numeric, complete=complete) if numeric else ParsedAnswer(ok=True)
        )
    return SampleAnswers(parsed, result, scored_as_text)


def check_answerable(samples: Sequence[dict], source: str) -> None:
    """Refuse, before any answer is generated, samples `answer_samples` could not prompt with: each question it
    would ask needs a human turn (LLaVA turns, `{"from": "human", "value": ...}`), named by `source`, index and id."""
    for i, sample in enumerate(samples):
        conversations = sample.get("conversations") or []
        try:
            for turn in scored_turns(conversations, sample.get("targets")) or [None]:
                _up_to_last_question(conversations if turn is None else conversations[: turn.turn + 1])
        except (AttributeError, TypeError, ValueError) as err:
            raise ValueError(f"{source}: sample {i} (id={sample.get('id')!r}): {err}") from None


def count_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def final_loss(log_history: list[dict]) -> float:
    losses = [entry["loss"] for entry in log_history if "loss" in entry]
    return losses[-1] if losses else math.nan


__all__ = [
    "DEFAULT_NORMALIZATION",
    "DEFAULT_NORMALIZATION_TRANSFORMS",
    "default_number_config",
    "GenerationResult",
    "LossPrinter",
    "ModelSize",
    "TrainSettings",
    "build_model",
    "build_processor",
    "SampleAnswers",
    "answer_samples",
    "build_tokenizer",
    "check_answerable",
    "count_parameters",
    "decode_generated",
    "encode_samples",
    "final_loss",
    "generate_answers",
    "load_finished_checkpoint",
    "train_arm",
]
