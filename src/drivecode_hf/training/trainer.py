"""The HF `Trainer`, extended the way trl's trainers are: loss parts logged, the paper's metrics at each evaluation.

Owns `DriveCodeTrainer` (a `Trainer` subclass; `train`, `get_batch_samples`, `compute_loss`, `prediction_step`,
`log` and `evaluation_loop` are extended, each calling the parent, and `_load_from_checkpoint` / `_load_best_model`
replaced for full models) and `encode_dataset` (a `datasets.Dataset` of conversations -> training features with `Dataset.map`).
Building models, processors and settings lives in `experiment.py`; metric definitions in `drivecode_hf.evaluation`.

* Gradient accumulation trains as one big batch: each micro-batch's loss is divided by the counts of the whole
  accumulation window, over every process (LM target tokens, scalar number targets, (x, y) pairs; the model's
  `loss_denominators`), so that batch B x accumulation G gives the loss and update of batch B * G, as
  transformers' `num_items_in_batch` does for a plain LM's tokens (which the number loss's means would not see).
* Under DDP the window's counts are gathered at every window, with its number of micro-batches: processes whose
  streamed data runs out at different windows (unequal shards, one set per process) are refused there, together,
  instead of training on out of step (`_gather_window_counts`). A window whose processes hold different numbers
  of micro-batches, all at least one (the last window of streams that run out together but for a remainder),
  trains as one batch of all its micro-batches, as a single process's short last window does.
* Streamed data (an `IterableDataset`) under DDP with accelerate's default `dispatch_batches=True`: process 0
  reads `world_size` batches and concatenates them, which needs one padded width; batches of unlike widths stop
  at once with an error naming the remedies (`DriveCodeDataCollator(pad_to_multiple_of=...)` at least the longest
  row, which trains as the undispatched run does; `dispatch_batches=False` with equal shares; a `datasets.Dataset`).
  With `split_batches=True` process 0 splits each batch of `per_device_train_batch_size` rows between the processes
  (one process's gradient on that global batch, of any widths) and joins only a last batch the processes cannot
  share with rows of the first batch: of unlike widths, every process stops there with that split's remedies. A
  collator's own error (torch's same "Sizes of tensors must match", from joining unpadded rows) is left as it is.
* `lm_loss` and `number_loss` (the model output's parts of `loss`) are averaged over the optimiser steps since the
  last log and logged beside `loss` (train, summed over processes), and as `eval_lm_loss` / `eval_number_loss`
  (evaluation: averaged exactly as the parent averages `eval_loss`, so that
  `eval_lm_loss + number_loss_weight * eval_number_loss == eval_loss`, on any number of processes; not in the
  predictions `compute_metrics` gets, which are `(logits, number_predictions)` as for any causal LM). The parent's
  `eval_loss` is a mean of batch-mean losses, each batch weighted by `eval_batch_size`, with the copies that stand
  for a distributed sampler's repeated samples in the last batch dropped (`gather_for_metrics`); the parts are
  gathered the same way (`_gather_eval_parts`). Under DDP they are a single process's on the same rows only when
  the kept batches are its batches: a map-style eval set whose length is a multiple of the batch. Otherwise a
  warning says so, once, at the evaluation that differs (`_check_eval_weighting`): a padded last batch has its
  repeated rows inside its batch mean, and a stream's last rows, dispatched by process 0 in batches of fewer rows,
  are each counted `eval_batch_size` times with the copies past the rows read dropped (6 rows, 2 processes, batch 2:
  row 5 left out of `eval_loss`). The batch means carry no per-row sums to weight them as one process does.
* A resumed run's first log is the mean over the steps since the checkpoint's last log, as the run not interrupted
  logs it: the checkpoint keeps them (`LOG_WINDOW_NAME`, the loss and parts gathered over the processes), where the
  Trainer alone starts its log window at the checkpoint's step (logging every 2 steps, resumed from checkpoint-9:
  step 10's loss alone at step 10).
* A resumed run trains at its own schedule's learning rate from the checkpoint's step on, its first step too (the
  optimiser restored from the checkpoint holds the rate of the schedule it was saved with: another `max_steps`).
* A resumed run logs, evaluates and saves at the intervals of its own `TrainingArguments`
  (`StepsFromArguments`), not at those the checkpoint's `trainer_state.json` holds, which the Trainer restores.
* A resumed run, and `load_best_model_at_end`, read the checkpoint's weights back with `from_pretrained`
  (`load_full_checkpoint`), as `save_pretrained` wrote them: the Trainer's own loading matched the file's keys to
  the modules' as they are, and loaded none of a LLaVA-NeXT VLM's (saved under other names). A PEFT model's
  adapters are the Trainer's to load.
* `save_total_limit` rotates the complete checkpoints only (`checkpoint_problem`): one cut short while saving is
  neither counted nor deleted (the Trainer's, ordering by step number where the mtimes lie within a second, kept a
  cut-short checkpoint as the newest and deleted the complete ones, each new one right after its save).
* An arm that never runs its number projector or head (`unused_number_modules`: `text`, `xval`, `variant`,
  `variant2`) trains under DDP with `ddp_find_unused_parameters=True` unless the arguments say otherwise (the
  Trainer turns the search off with activation checkpointing, and DDP then fails at the second step).
* A user's `compute_loss_func` (a `Trainer` argument) replaces the joint loss; its loss is scaled by the parent
  alone (by the world size under `average_tokens_across_devices`): it is given `num_items_in_batch`, the parent's
  count of the window's label tokens (over every process with `average_tokens_across_devices`).
* Several GPUs in one process (`torch.nn.DataParallel`, the Trainer's choice without `torchrun`) are refused: its
  scatter and its mean over the replicas do not keep the window's loss counts. One process per GPU (DDP) is the way.
* Label smoothing (`label_smoothing_factor`) is refused: the Trainer would replace the joint loss with a
  smoothed cross-entropy on unshifted labels.
* At each evaluation (`eval_strategy="steps"`), besides `eval_loss`, greedy answers to `generation_samples`
  are generated and scored with `evaluate_predictions`: `eval_speed_rmse`, `eval_steer_rmse`, `eval_waypoint_l2`,
  `eval_parse_failures`, ... go into the same log entry (so `report_to` loggers, `metric_for_best_model` and
  `trainer_state.json` see them; a metric no answer parsed for is NaN, which never counts as a best). The
  paper's metrics are on generated answers, which `compute_metrics` (teacher forced logits) cannot give. With
  several named eval sets (a dict `eval_dataset`) they are generated once per evaluation, in an entry of their own
  under the plain prefix (`eval_speed_rmse`): they come from `generation_samples`, not from any of the sets.
  Under DDP each process answers its share of the samples (whole generation batches), and every process scores
  the answers gathered in the samples' order: the same metrics on every process (before, each answered all the
  samples, world_size times the work, and scored its own answers, which non-deterministic GPU kernels can make
  differ: `metric_for_best_model` could then pick different checkpoints on different processes).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import warnings
import zipfile
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from accelerate.data_loader import DataLoaderDispatcher
from accelerate.utils.operations import concatenate
from transformers import Trainer, TrainerCallback
from transformers.trainer_pt_utils import find_batch_size

from ..models.drivecode.collator_drivecode import DriveCodeDataCollator
from ..models.drivecode.modeling_drivecode import count_loss_items
from ..models.drivecode.processing_drivecode import DriveCodeProcessor

FEATURE_KEYS = ("input_ids", "attention_mask", "number_values", "number_pair_ids", "labels")
LOSS_PARTS = ("lm_loss", "number_loss")
IGNORE_INDEX = -100
# In a checkpoint folder (beside the optimiser's state): the losses of the steps since the last log.
LOG_WINDOW_NAME = "drivecode_log_window.json"


def check_labelled(labels: Sequence[Sequence[int]], conversations: Sequence[Any], name: Any) -> None:
    """Refuse a training row with no label (no assistant turn): it would train on nothing, silently, and a dataset
    of such rows trains at a loss of 0. `name(k)` says where row `k` is (`"sample 6"`)."""
    for k, row in enumerate(labels):
        if all(label == IGNORE_INDEX for label in reversed(row)):  # (from the end: where the answers are)
            roles = [
                t.get("from", t.get("role")) if isinstance(t, dict) else type(t).__name__
                for t in conversations[k]
            ]
            raise ValueError(
                f"{name(k)}: no assistant turn to train on (its turns: {roles}); a training conversation needs at "
                "least one answer ({'from': 'gpt', ...} or {'role': 'assistant', ...})"
            )


def encode_dataset(
    processor: DriveCodeProcessor, dataset: Any, batch_size: int = 256, require_answers: bool = True
) -> Any:
    """Training features of a `datasets.Dataset` with a `conversations` column (other columns dropped).

    A row the processor refuses, or (with `require_answers`) one without an assistant turn (no label: it would train
    on nothing), is named by its index in `dataset` (and its `id`), not by its place in the batch. Held-out rows
    scored on generated answers may be questions only (`require_answers=False`; their eval loss counts nothing).
    """

    def encode(batch: dict, indices: list[int]) -> dict:
        try:
            encoded = processor(text=batch["conversations"], return_labels=True)
        except (TypeError, ValueError):
            for k, conversation in enumerate(batch["conversations"]):  # which row: encode them one by one
                try:
                    processor(text=[conversation], return_labels=True)
                except (TypeError, ValueError) as err:
                    ident = batch["id"][k] if "id" in batch else None
                    where = f"row {indices[k]}" + ("" if ident is None else f" (id {ident!r})")
                    message = str(err).replace("sample 0, ", "", 1)  # (its place in this one-row batch)
                    raise type(err)(f"encode_dataset: {where} of the dataset: {message}") from err
            raise

        def where(k: int) -> str:
            ident = batch["id"][k] if "id" in batch else None
            return (
                f"encode_dataset: row {indices[k]}"
                + ("" if ident is None else f" (id {ident!r})")
                + " of the dataset"
            )

        if require_answers:
            check_labelled(encoded["labels"], batch["conversations"], where)
        return {key: encoded[key] for key in FEATURE_KEYS}

    return dataset.map(
        encode,
        batched=True,
        with_indices=True,
        batch_size=batch_size,
        remove_columns=dataset.column_names,
        desc="encode",
    )


def _raised_in(err: BaseException, function: Any) -> bool:
    """Whether the innermost Python frame of `err`'s traceback runs `function` (torch's C errors have none)."""
    tb = err.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and tb.tb_frame.f_code is function.__code__


def _scalar_metrics(metrics: dict, prefix: str) -> dict[str, float]:
    out = {}
    for key, value in metrics.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue  # CIs, buckets
        if isinstance(value, float) and not math.isfinite(value):
            # Nothing parsed for that field (parse failures say so): NaN keeps the key for metric_for_best_model.
            value = math.nan
        out[f"{prefix}_{key}"] = value
    return out


def _default_collator(processor: Any, processing_class: Any, model: Any) -> DriveCodeDataCollator | None:
    """`DriveCodeDataCollator` with the pad id of the processor's (or `processing_class`'s, or the model's) tokenizer."""
    for source in (processor, processing_class):
        tokenizer = getattr(source, "tokenizer", source)
        pad_token_id = getattr(tokenizer, "pad_token_id", None)
        if pad_token_id is not None:
            return DriveCodeDataCollator(pad_token_id=pad_token_id)
    config = getattr(model, "config", None)
    text_config = getattr(config, "text_config", None) or getattr(
        getattr(config, "vlm_config", None), "text_config", None
    )
    pad_token_id = getattr(text_config, "pad_token_id", None)
    if pad_token_id is not None:
        return DriveCodeDataCollator(pad_token_id=pad_token_id)
    return None  # (no pad id to pad with: the stock default, for data that needs no padding)


def is_peft_model(model: Any) -> bool:
    try:
        from peft import PeftModel
    except ImportError:  # (the `lora` extra; without it there is no PEFT model)
        return False
    return isinstance(model, PeftModel)


def load_full_checkpoint(model: torch.nn.Module, checkpoint: str | os.PathLike) -> None:
    """Loads the weights of a checkpoint folder (`save_pretrained` of `model`'s class: `model.safetensors` or its
    shards) into `model`, in place, with `from_pretrained`: it reads the keys back as `save_pretrained` wrote them
    (a LLaVA-NeXT's under `language_model.model.*`, not its modules' `model.language_model.*`; a tied head left
    out), which a plain `load_state_dict` of the file would not match."""
    saved = type(model).from_pretrained(checkpoint)
    model.load_state_dict(saved.state_dict())


# The files a Trainer checkpoint's model may be in (a PEFT model's adapters; `model.safetensors` or its shards).
_WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json",
                 "adapter_model.safetensors", "adapter_model.bin")  # fmt: skip
# The `torch.save` files a checkpoint may hold beside its model (zip archives: a cut-short one has no end record).
_STATE_FILES = ("optimizer.pt", "scheduler.pt", "scaler.pt", "rng_state.pth")


def _safetensors_problem(path: str) -> str | None:
    """Why a `.safetensors` file is not whole (its header unreadable, or the file shorter or longer than the tensors
    its header lists), or None."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as handle:
            head = handle.read(8)
            length = int.from_bytes(head, "little") if len(head) == 8 else -1
            if not 0 < length <= size - 8:
                return f"{os.path.basename(path)} is cut short ({size} bytes, no whole header)"
            header = json.loads(handle.read(length))
        end = max((t["data_offsets"][1] for k, t in header.items() if k != "__metadata__"), default=0)
    except (OSError, ValueError, TypeError, KeyError, IndexError) as err:
        return f"{os.path.basename(path)} cannot be read ({err})"
    if size != 8 + length + end:
        return (
            f"{os.path.basename(path)} is cut short ({size} bytes of the {8 + length + end} its header lists)"
        )
    return None


def checkpoint_problem(checkpoint: str | os.PathLike, weights: bool = True) -> str | None:
    """Why a Trainer checkpoint folder cannot be resumed from, or None: a save cut short (killed, a full disk, a lost
    machine) leaves no readable trainer_state.json (the Trainer writes it last), a safetensors file or an optimiser,
    scheduler or RNG state shorter than it should be, or (with `weights`) no model or adapter weights; checked from
    the files' headers, in milliseconds. `weights=False` for DeepSpeed or FSDP checkpoints, whose model may be in
    their own folders only."""
    folder = os.fspath(checkpoint)
    try:
        with open(os.path.join(folder, "trainer_state.json"), encoding="utf-8") as handle:
            state = json.load(handle)
        if not isinstance(state, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as err:
        return "no readable trainer_state.json" + ("" if isinstance(err, FileNotFoundError) else f" ({err})")
    names = set(os.listdir(folder))
    subfolders = [os.path.join(folder, n) for n in sorted(names) if os.path.isdir(os.path.join(folder, n))]
    if weights and not names & set(_WEIGHT_FILES):
        # (several PEFT adapters are saved each in a folder of its own)
        if not any(os.path.isfile(os.path.join(sub, n)) for sub in subfolders for n in _WEIGHT_FILES):
            return f"no model weights ({' / '.join(_WEIGHT_FILES[:2])})"
    for name in sorted(names):
        path = os.path.join(folder, name)
        if name.endswith(".safetensors") and os.path.isfile(path):
            problem = _safetensors_problem(path)
            if problem:
                return problem
        if (name in _STATE_FILES or (name.startswith("rng_state_") and name.endswith(".pth"))) and not (
            zipfile.is_zipfile(path)
        ):
            return f"{name} is cut short (not a whole torch.save archive)"
    return None


def last_complete_checkpoint(
    folder: str | os.PathLike, weights: bool = True
) -> tuple[str | None, list[tuple[str, str]]]:
    """The newest `checkpoint-N` under `folder` that `checkpoint_problem` finds whole (None: none), and the newer
    ones it skipped, newest first, each with why (a save cut short)."""
    folder = os.fspath(folder)
    numbered = [n for n in os.listdir(folder) if re.fullmatch(r"checkpoint-[0-9]+", n)]
    skipped = []
    for name in sorted(numbered, key=lambda n: int(n.split("-")[1]), reverse=True):
        path = os.path.join(folder, name)
        if not os.path.isdir(path):
            continue
        problem = checkpoint_problem(path, weights=weights)
        if problem is None:
            return path, skipped
        skipped.append((path, problem))
    return None, skipped


def resume_checkpoint(
    resume: str | os.PathLike | bool | None,
    output_dir: str | os.PathLike,
    weights: bool = True,
    where: str = "DriveCodeTrainer.train",
    save_hint: str = "at the TrainingArguments' save_strategy / save_steps",
    stacklevel: int = 3,
) -> str | None:
    """The checkpoint a run resumes from (None: none) for a `resume_from_checkpoint` (`where` names the caller).
    `True`: the newest complete one under `output_dir`, with a warning naming each newer one cut short while saving
    (`checkpoint_problem`), left as it is: the run goes on as it would have from there. A folder named: it, or a ValueError naming what it lacks and the newest
    complete checkpoint beside it. (The Trainer's `get_last_checkpoint` takes the highest step number, whole or not:
    a save cut short stopped the resume with a bare FileNotFoundError on its trainer_state.json, or an error of
    safetensors or torch.load.)"""
    if resume is None or resume is False:
        return None
    if resume is True:
        found, skipped = (
            last_complete_checkpoint(output_dir, weights) if Path(output_dir).is_dir() else (None, [])
        )
        cut = "; ".join(f"{path} ({why})" for path, why in skipped)
        if found is None:
            raise ValueError(
                f"{where}: resume_from_checkpoint=True, but no complete checkpoint under {output_dir}"
                + (f": cut short while saving: {cut}" if skipped else f" (no checkpoint-N folder: checkpoints are "
                   f"saved {save_hint})")
                + "; start without resume_from_checkpoint"
            )  # fmt: skip
        for path, why in skipped:
            warnings.warn(
                f"{where}: skipping {path}, cut short while saving ({why}); resuming from {found}, the newest "
                "complete checkpoint (the steps since are trained again; the folder is left as it is, but for a "
                "save of this run at its step, which replaces it)",
                stacklevel=stacklevel,
            )
        return found
    path = str(resume)
    if not Path(path).is_dir():
        raise ValueError(f"{where}: resume_from_checkpoint={path!r} is not a folder (a checkpoint-N folder)")
    problem = checkpoint_problem(path, weights)
    if problem is not None:
        parent = Path(path).resolve().parent
        older, _ = last_complete_checkpoint(parent, weights)
        then = (f"resume from {older!r}, the newest complete checkpoint beside it "
                f"(resume_from_checkpoint={older!r}, or resume_from_checkpoint=True to take it)"
                if older else "there is no complete checkpoint beside it: start without resume_from_checkpoint")  # fmt: skip
        raise ValueError(f"{where}: {path} cannot be resumed from: {problem} (a save cut short); {then}")
    return path


def unused_number_modules(model: Any) -> list[str]:
    """The number-path modules that `model`'s mode never runs but that would be trained (`requires_grad`): the
    projector of the `text` / `xval` / `variant` arms, the head of `text` / `variant2`."""
    config = getattr(model, "config", None)
    unused = []
    if getattr(config, "number_embedding", "projector") != "projector":
        unused.append("number_projector")
    if not getattr(config, "uses_number_head", True):
        unused.append("number_head")
    return [
        name
        for name in unused
        if isinstance(getattr(model, name, None), torch.nn.Module)
        and any(p.requires_grad for p in getattr(model, name).parameters())
    ]


class StepsFromArguments(TrainerCallback):
    """Sets the state's `logging_steps`, `eval_steps` and `save_steps` from the run's `TrainingArguments` when
    training begins. On a resumed run the Trainer replaces the state it filled from the arguments with the
    checkpoint's `trainer_state.json` (transformers 5.27: `_init_training_state` loads it after
    `TrainerState.compute_steps`, and only warns that the values differ), and `DefaultFlowCallback` reads the
    intervals from the state: without this, `drivecode train --resume --save-steps N` would record N and save at
    the interval the run started with."""

    def on_train_begin(self, args, state, control, **kwargs):
        state.compute_steps(args, state.max_steps)


class _RestoreLogWindow(TrainerCallback):
    """Hands the checkpoint's log window back to its trainer when training begins (`_restore_log_window`): after the
    Trainer has set its loss accumulator and last logged step to the checkpoint's step."""

    def __init__(self, trainer: DriveCodeTrainer) -> None:
        self.trainer = trainer

    def on_train_begin(self, args, state, control, **kwargs):
        self.trainer._restore_log_window()


class DriveCodeTrainer(Trainer):
    """`Trainer` that logs `lm_loss` / `number_loss` and scores generated answers at each evaluation.

    Args:
        processor (`DriveCodeProcessor`, *optional*): needed with `generation_samples`.
        generation_samples (`Sequence[dict]`, *optional*): held-out samples (`conversations`, `targets`) answered
            and scored at every evaluation.
        generation_kwargs (`dict`, *optional*): passed to `generate_answers` (`batch_size`, `max_new_tokens`).
        *args, **kwargs: as for `Trainer`. Without a `data_collator`, a `DriveCodeDataCollator` (right padding) with
            the pad id of `processor`'s tokenizer, `processing_class` or the model's text config.
    """

    # `compute_loss` divides by the whole accumulation window's counts (`loss_denominators`): no further scaling.
    loss_is_scaled_for_ga = True

    def __init__(
        self,
        *args: Any,
        processor: DriveCodeProcessor | None = None,
        generation_samples: Sequence[dict] | None = None,
        generation_kwargs: dict | None = None,
        **kwargs: Any,
    ) -> None:
        model = kwargs.get("model", args[0] if args else None)
        if kwargs.get("data_collator") is None and len(args) < 3:
            # The stock default collators cannot pad `number_values`, `number_pair_ids` and `labels`.
            kwargs["data_collator"] = _default_collator(processor, kwargs.get("processing_class"), model)
        training_args = kwargs.get("args", args[1] if len(args) > 1 else None)
        if (
            training_args is not None
            and training_args.ddp_find_unused_parameters is None
            and unused_number_modules(model)
        ):
            # The Trainer turns DDP's unused-parameter search off for a model with activation checkpointing: then
            # the number modules this arm never runs stop the second step ("Expected to have finished reduction in
            # the prior iteration"). (Set on the arguments given, where the Trainer reads it.)
            training_args.ddp_find_unused_parameters = True
        super().__init__(*args, **kwargs)
        self.add_callback(StepsFromArguments())
        self.add_callback(_RestoreLogWindow(self))
        if self.args.label_smoothing_factor:
            raise ValueError(
                f"DriveCodeTrainer: label_smoothing_factor={self.args.label_smoothing_factor} would replace the joint "
                "loss (cross-entropy + number loss) with a smoothed cross-entropy on unshifted labels; set it to 0."
            )
        if self.args.n_gpu > 1 and not (
            getattr(self.model, "is_loaded_in_8bit", False) or getattr(self.model, "is_loaded_in_4bit", False)
        ):
            # The Trainer would wrap the model in `torch.nn.DataParallel` (transformers 5.27.1: `_wrap_model`), whose
            # scatter cannot split the window's 0-d loss counts, and whose mean over the replicas of losses already
            # divided by the whole window's counts would train on 1 / n_gpu of the loss.
            raise ValueError(
                f"DriveCodeTrainer: {self.args.n_gpu} GPUs in one process (torch.nn.DataParallel) are not supported: "
                "the joint loss divides each micro-batch by the counts of the whole accumulation window. Launch one "
                f"process per GPU (`torchrun --nproc_per_node {self.args.n_gpu} ...` or `accelerate launch`), or make "
                "one GPU visible (CUDA_VISIBLE_DEVICES=0)."
            )
        self.generation_samples = list(generation_samples or [])
        if self.generation_samples and processor is None:
            raise ValueError(
                "DriveCodeTrainer: generation_samples need the DriveCodeProcessor (processor=...)"
            )
        if self.generation_samples:  # now, not at the first evaluation, hours into training
            from ..evaluation.metrics import check_scoring_targets
            from .experiment import check_answerable

            check_scoring_targets(self.generation_samples, "DriveCodeTrainer: generation_samples")
            check_answerable(self.generation_samples, "DriveCodeTrainer: generation_samples")
        self.processor = processor
        self.generation_kwargs = {"batch_size": 32, "max_new_tokens": 200, **(generation_kwargs or {})}
        # train: each part's value per micro-batch, and the windows (optimiser steps) since the last log; eval:
        # each batch's gathered rows (`_gather_eval_parts`), only inside `evaluation_loop` (None outside it).
        self._train_parts: dict[str, list[torch.Tensor]] = defaultdict(list)
        self._train_windows = 0
        self._eval_rows: list[torch.Tensor] | None = None
        self._warned_eval_weighting = False  # (`_check_eval_weighting`: once per trainer)
        self._window_denominators: dict[str, torch.Tensor] | None = None
        self._train_dispatched = False  # (set by `get_train_dataloader`)
        # The steps since the last log as a checkpoint saves them (`_save_checkpoint`) and a resumed run reads them.
        self._saved_log_window: dict | None = None
        self._restored_log_window: dict | None = None
        self._generate_in_loop = (
            True  # (False while `evaluate` runs a dict of eval sets: it generates once itself)
        )

    def _load_from_checkpoint(self, resume_from_checkpoint: str, model: Any = None) -> None:
        """A resumed run's weights, read back as `save_pretrained` wrote them (`load_full_checkpoint`).

        Overrides a Trainer internal (checked on transformers 5.27.1: `train` calls it to load the checkpoint before
        `accelerator.prepare`, unless under DeepSpeed or FSDP, which pass `model` or load otherwise). The parent loads
        the file's keys as they are into the modules' `state_dict` with `strict=False`: a model saved under other key
        names (a LLaVA-NeXT VLM's `language_model.model.*` for its modules' `model.language_model.*`) resumed with
        none of its trained weights, only a warning listing them as missing. PEFT models (adapters) and the other
        cases are left to the parent."""
        if model is not None or self.is_fsdp_enabled or is_peft_model(self.model):
            return super()._load_from_checkpoint(resume_from_checkpoint, model)
        load_full_checkpoint(self.model, resume_from_checkpoint)

    def _load_optimizer_and_scheduler(self, checkpoint: str | None) -> None:
        """The parent's, then each optimiser group's learning rate set to this run's schedule at the checkpoint's step.

        Overrides a Trainer internal (checked on transformers 5.27.1: `train` calls it after building this run's
        optimiser and schedule). The checkpoint's optimiser holds the rate its own schedule gave for the next step,
        and loading a `LambdaLR`'s state restores its step and base rates, not its function: a run resumed with a
        larger `max_steps` (`drivecode train --resume --max-steps`) trained its first step at the old schedule's
        rate, then followed the new one. Going on from a finished 4-step cosine run, step 5 trained at rate 0 (the
        weights did not move) where the 5-step schedule gives 0.15 of the peak. With the run's own schedule the rate
        is the one restored, bit for bit (the same `base_lr * lr_lambda(step)` the scheduler computed)."""
        super()._load_optimizer_and_scheduler(checkpoint)
        window = None if checkpoint is None else os.path.join(checkpoint, LOG_WINDOW_NAME)
        if window is not None and os.path.isfile(window):  # (checkpoints saved before it have none)
            with open(window, encoding="utf-8") as handle:
                self._restored_log_window = json.load(handle)
        scheduler = getattr(self.lr_scheduler, "scheduler", self.lr_scheduler)  # (accelerate's wrapper's)
        if checkpoint is None or not isinstance(scheduler, torch.optim.lr_scheduler.LambdaLR):
            return
        rates = [
            base * rate(scheduler.last_epoch) for base, rate in zip(scheduler.base_lrs, scheduler.lr_lambdas)
        ]
        for group, lr in zip(scheduler.optimizer.param_groups, rates):
            if isinstance(group["lr"], torch.Tensor):
                group["lr"].fill_(lr)
            else:
                group["lr"] = lr
        scheduler._last_lr = [group["lr"] for group in scheduler.optimizer.param_groups]  # (the rate logged)

    def _save_checkpoint(self, model: Any, trial: Any) -> None:
        """The parent's, with the losses of the steps since the last log saved beside the optimiser's state
        (`LOG_WINDOW_NAME`), for the resumed run's first log (`_restore_log_window`).

        The Trainer logs the mean loss of the steps since its last log, but a resumed run starts its window at the
        checkpoint's step: resumed from checkpoint-9 and logging every 2 steps, the entry at step 10 was step 10's
        loss alone (and `lm_loss`, `number_loss` with it), where the run not interrupted logs the mean of steps 9
        and 10. Overrides a Trainer internal (checked on transformers 5.27.1; the loss accumulator `_tr_loss`, the
        step last logged `_globalstep_last_logged`, gathered over the processes as `_maybe_log_save_evaluate` does:
        a collective, run on every process at each save as the parent's barrier is)."""
        from transformers.trainer_pt_utils import nested_gather

        steps = self.state.global_step - self._globalstep_last_logged
        loss = nested_gather(self._tr_loss.detach(), self.args.parallel_mode).mean().item()
        keys = [key for key in LOSS_PARTS if self._train_parts.get(key)]
        if (
            self.args.world_size <= 1
        ):  # each micro-batch's: summed at the log as the run not interrupted sums them
            parts = {key: torch.stack(self._train_parts[key]).tolist() for key in keys}
        else:  # summed over the processes, as `log` sums them (the same keys on every process: a collective)
            sums = torch.stack([torch.stack(self._train_parts[key]).sum() for key in keys]) if keys else None
            totals = [] if sums is None else self._sum_over_processes(sums).tolist()
            parts = {key: [total] for key, total in zip(keys, totals)}
        self._saved_log_window = {
            "steps": steps,
            "loss": loss,
            "windows": self._train_windows,
            "parts": parts,
        }
        limit = self.args.save_total_limit
        self.args.save_total_limit = None  # (the parent's rotation off: `_rotate_checkpoints` instead)
        try:
            super()._save_checkpoint(model, trial)
        finally:
            self._saved_log_window = None
            self.args.save_total_limit = limit
        if self.args.should_save:
            self._rotate_checkpoints(self._get_output_dir(trial=trial))

    def _rotate_checkpoints(self, run_dir: str) -> None:
        """The Trainer's rotation (`save_total_limit`: transformers' `rotate_checkpoints`, the newest and the best
        kept), over the complete checkpoints only: one cut short while saving (`checkpoint_problem`) is neither
        counted nor deleted. The Trainer counted it and, ordering by step number (where the folders' mtimes lie
        within a second: fast saves, a file system with coarse or fake mtimes), kept a cut-short checkpoint-8 as the
        newest: a run resumed from checkpoint-2 with `save_total_limit=1` deleted checkpoint-2 and each checkpoint it
        saved, and left nothing to resume from."""
        from transformers.trainer_utils import sort_checkpoints

        limit = self.args.save_total_limit
        if limit is None or limit <= 0:
            return
        weights = not (self.is_deepspeed_enabled or self.is_fsdp_enabled)
        # (The one this save wrote counts as whole: under DDP the other processes may still be writing their RNG
        # states into it.)
        saved = str(Path(run_dir) / f"checkpoint-{self.state.global_step}")
        ordered = sort_checkpoints(run_dir, use_mtime=True)
        complete = [
            path for path in ordered if path == saved or checkpoint_problem(path, weights=weights) is None
        ]
        if len(complete) <= limit:
            return
        protected = {complete[-1], saved}
        if self.state.best_model_checkpoint is not None:
            protected.add(str(Path(self.state.best_model_checkpoint)))
        remaining = len(complete)
        for path in complete:
            if remaining <= max(limit, len(protected)):
                break
            if path not in protected:
                shutil.rmtree(path, ignore_errors=True)
                remaining -= 1

    def _save_optimizer_and_scheduler(self, output_dir: str) -> None:
        """The parent's, and the log window `_save_checkpoint` took (before the Trainer's state, which it writes
        last: a checkpoint without that is cut short)."""
        super()._save_optimizer_and_scheduler(output_dir)
        if self._saved_log_window is not None and self.args.should_save:
            with open(os.path.join(output_dir, LOG_WINDOW_NAME), "w", encoding="utf-8") as handle:
                json.dump(self._saved_log_window, handle)

    def _restore_log_window(self) -> None:
        """The checkpoint's steps since its last log, back in the Trainer's loss accumulator and in the loss parts, so
        that the resumed run's first log is the mean over the same steps as the run not interrupted logs (the
        Trainer's `train_loss`, the mean over this call's steps, left as it is)."""
        window, self._restored_log_window = self._restored_log_window, None
        if not window or not 0 < int(window.get("steps", 0)) <= self.state.global_step:
            return
        self._tr_loss.fill_(float(window["loss"]))  # (in place: the training loop holds this tensor)
        self._total_loss_scalar -= float(window["loss"])  # (`train_loss`: this call's steps only, as before)
        self._globalstep_last_logged = self.state.global_step - int(window["steps"])
        self._train_windows += int(window.get("windows", 0))
        for key, values in (window.get("parts") or {}).items():
            # (each process's shares are summed at the log: the saved sums once, on process 0)
            scale = 1.0 if self.args.process_index == 0 else 0.0
            self._train_parts[key] += [torch.tensor(v * scale, device=self.args.device) for v in values]

    def _load_best_model(self) -> None:
        """The best checkpoint's weights (`load_best_model_at_end`), read back as `save_pretrained` wrote them.

        Overrides a Trainer internal (checked on transformers 5.27.1: `train` calls it at the end of training). The
        parent loads the file into the modules' `state_dict` with `strict=False`, as it did on resume: a LLaVA-NeXT
        VLM kept its last weights, but for the number path's, whose names match (a mix of two checkpoints), with
        only a warning. PEFT models (adapters), DeepSpeed and FSDP are left to the parent."""
        if self.is_deepspeed_enabled or self.is_fsdp_enabled or is_peft_model(self.model):
            return super()._load_best_model()
        load_full_checkpoint(self.model, self.state.best_model_checkpoint)

    def train(self, *args: Any, **kwargs: Any):
        """The parent's, resuming (`resume_from_checkpoint=True`) from the newest complete checkpoint, with a warning
        naming each newer one cut short while saving (`resume_checkpoint`; the parent's `get_last_checkpoint` took the
        highest step number, whole or not, and stopped at its missing trainer_state.json or weights)."""
        # The parts of the windows an earlier `train` did not log (after its last logging step) are not this run's.
        self._train_parts.clear()
        self._train_windows = 0
        resume = kwargs.get("resume_from_checkpoint", args[0] if args else None)
        if resume is not None and resume is not False:
            weights = not (self.is_deepspeed_enabled or self.is_fsdp_enabled)
            resume = resume_checkpoint(resume, self.args.output_dir, weights)
            if args:
                args = (resume, *args[1:])
            else:
                kwargs["resume_from_checkpoint"] = resume
        return super().train(*args, **kwargs)

    def get_train_dataloader(self):
        dataloader = super().get_train_dataloader()
        # (Whether process 0 reads the batches and dispatches them: `get_batch_samples` names its width error.)
        self._train_dispatched = isinstance(dataloader, DataLoaderDispatcher) and self.args.world_size > 1
        return dataloader

    def get_batch_samples(self, epoch_iterator, num_batches, device):
        """The parent's window of micro-batches, and its loss counts (over every process) for `compute_loss`."""
        try:
            batch_samples, num_items_in_batch = super().get_batch_samples(epoch_iterator, num_batches, device)
        except RuntimeError as err:
            error = self._dispatch_width_error(err) if self._train_dispatched else None
            if error is None:
                raise
            raise error from err
        number_token_id = getattr(self.accelerator.unwrap_model(self.model).config, "number_token_id", None)
        totals = None
        for batch in batch_samples:
            if "labels" not in batch:
                totals = None
                break
            counts = count_loss_items(batch["labels"], batch.get("number_pair_ids"), number_token_id)
            counts = torch.stack([counts[k] for k in ("tokens", "scalars", "pairs")]).to(device)
            totals = counts if totals is None else totals + counts
        if self.args.world_size > 1:
            totals = self._gather_window_counts(batch_samples, totals, device)
        self._window_denominators = (
            None if totals is None else dict(zip(("tokens", "scalars", "pairs"), totals.unbind()))
        )
        # An optimiser step each, but for an empty window: a dataset without a length (streamed) that has run out in
        # an epoch gets asked for the rest of the epoch's windows (transformers 5.27.1), each empty.
        self._train_windows += bool(batch_samples)
        return batch_samples, num_items_in_batch

    def _dispatch_width_error(self, err: RuntimeError, evaluating: bool = False) -> ValueError | None:
        """The error naming the remedies when `err` is a dispatcher's failure to join batches of unlike widths, else
        `None` (`evaluating`: the eval batches', in `evaluation_loop`). accelerate's `DataLoaderDispatcher` (its
        default for an `IterableDataset` under DDP, `dispatch_batches` unset) concatenates `world_size` batches on process 0 (accelerate 1.16.0: a RuntimeError
        naming `dispatch_batches`, on process 0 alone, from the first window on), and at the end of the data a short
        last batch with rows of the first batch (torch's "Sizes of tensors must match", on every process). Only an
        error raised in that join is: the same torch message from inside the data loader (a user's collator that
        joins rows of unlike lengths, which fails on one process too) is the collator's own, left as it is."""
        cause = err.__cause__ if isinstance(err.__cause__, RuntimeError) else err
        if not _raised_in(cause, concatenate):
            return None
        where = (
            "evaluating, the eval batches"
            if evaluating
            else f"at optimiser step {self.state.global_step}, the training batches"
        )
        if self.accelerator.split_batches:
            # (process 0 splits each batch it reads: only a short last batch is joined, with the first batch's rows)
            how = (
                "With streamed data (an IterableDataset) under DDP and split_batches=True, process 0 reads each batch "
                "and splits it between the processes, but completes a last batch that the processes cannot share "
                "equally with rows of the first batch, which needs the two padded to one width"
            )
            own_share = (
                "accelerator_config={'split_batches': True, 'dispatch_batches': False}: each process reads the "
                "stream and collates its own part of each batch"
            )
        else:
            how = (
                "With streamed data (an IterableDataset) under DDP, accelerate's default (dispatch_batches=True) has "
                "process 0 read one batch per process and concatenate them, which needs every batch padded to one width"
            )
            own_share = (
                "accelerator_config={'dispatch_batches': False}, every process given the same number of rows: e.g. a "
                "datasets.IterableDataset of equal shards, as many as the processes or a multiple"
            )
        return ValueError(
            f"DriveCodeTrainer: {where} that process 0 "
            f"reads for the {self.args.world_size} processes could not be joined ({str(cause).splitlines()[0]}). "
            f"{how}; the collator pads each batch to its own longest row. Pad every batch to one width "
            "(data_collator=DriveCodeDataCollator(pad_token_id=..., pad_to_multiple_of=N), N at least the longest "
            "row: the padding is masked, the loss and gradients are the same), or let each process read its own "
            f"share (TrainingArguments({own_share}), or {'evaluate' if evaluating else 'train on'} a datasets.Dataset "
            "(it has a length: a distributed sampler, no dispatch)."
        )

    def _gather_window_counts(
        self, batch_samples: list, totals: torch.Tensor | None, device: Any
    ) -> torch.Tensor | None:
        """The window's loss counts summed over every process (`None` unless every process has labels to count).

        A collective at every window, an empty one too, with the window's number of micro-batches: processes that
        read streams of unequal lengths (a `datasets.IterableDataset` whose shards accelerate hands one set per
        process, with `dispatch_batches=False`) run out at different windows, and the one that ran out goes on
        with empty windows and a new epoch of its own while the others train. Before, its empty windows skipped
        this gather: its collectives then paired with other ones of the other processes (an epoch end's log with
        this gather: loss counts of 1e14, then a crash), or waited for ever. Now every process stops here, at the
        first such window, with the same error."""
        row = torch.zeros(5, dtype=torch.long, device=device)
        row[0] = len(batch_samples)
        if totals is not None:
            row[1], row[2:] = 1, totals.to(device=device, dtype=torch.long)
        rows = self.accelerator.gather(row.unsqueeze(0))
        sizes = rows[:, 0].tolist()
        if 0 in sizes and any(sizes):
            raise ValueError(
                f"DriveCodeTrainer: at optimiser step {self.state.global_step}, the processes' training data gave "
                f"{sizes} micro-batches (process 0, 1, ...): process {sizes.index(0)} has run out of its epoch while "
                "others have not. The processes read streams of unequal lengths (e.g. a datasets.IterableDataset "
                "whose shards accelerate splits between the processes with accelerator_config "
                "dispatch_batches=False); they would train on in different epochs, their collectives out of step "
                "(wrong loss counts, a hang). Let process 0 read and dispatch the batches (dispatch_batches left "
                "unset, the default for an IterableDataset; it needs every batch padded to one width: "
                "DriveCodeDataCollator(pad_token_id=..., pad_to_multiple_of=N), N at least the longest row), give "
                "every process the same number of rows, or use a dataset with a length."
            )
        return rows[:, 2:].sum(0) if bool(rows[:, 1].all()) else None

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        # A user's `compute_loss_func` gets the outputs without labels (no joint loss, no parts) and the parent's
        # `num_items_in_batch`; the parent scales its loss (by the world size under `average_tokens_across_devices`,
        # never for gradient accumulation) as for any model: no scaling of ours on top.
        custom = self.compute_loss_func is not None
        training = model.training and self._window_denominators is not None and not custom
        if training:
            inputs = {**inputs, "loss_denominators": self._window_denominators}
        loss, outputs = super().compute_loss(
            model, inputs, return_outputs=True, num_items_in_batch=num_items_in_batch
        )
        if model.training and self._window_denominators is None and not custom:
            loss = loss / self.current_gradient_accumulation_steps  # no labels to count: the parent's scaling
        if training and self.args.world_size > 1:
            loss = loss * self.args.world_size  # DDP averages the processes' gradients; the counts are global
        eval_parts = {}
        for key in LOSS_PARTS:
            value = outputs.get(key) if hasattr(outputs, "get") else None
            if value is None:
                continue
            # Kept on the device until logged, as the parent keeps its loss: a `float` here would make the host
            # wait for every micro-batch's forward before it can queue the backward.
            value = value.detach().float().mean()
            if model.training:
                self._train_parts[key].append(value)  # a window's micro-batch parts add up to the window's
            else:
                eval_parts[key] = value
        if eval_parts and self._eval_rows is not None and loss is not None:
            self._eval_rows.append(self._gather_eval_parts(loss, eval_parts, find_batch_size(inputs)))
        return (loss, outputs) if return_outputs else loss

    def prediction_step(self, model, inputs, prediction_loss_only, ignore_keys=None):
        """The parent's, with `lm_loss` / `number_loss` left out of the predictions (they are `eval_lm_loss` /
        `eval_number_loss`): the parent keeps every output but `loss` and the config's `keys_to_ignore_at_inference`,
        so with labels `EvalPrediction.predictions` began with the two per-batch scalars, the logits third, and
        without labels the logits first. Now `predictions` is `(logits, number_predictions)` either way."""
        if ignore_keys is None:  # (the parent's default, transformers 5.27.1)
            config = getattr(self.model, "config", None)
            ignore_keys = [] if config is None else getattr(config, "keys_to_ignore_at_inference", ["cache"])
        return super().prediction_step(
            model, inputs, prediction_loss_only, ignore_keys=[*ignore_keys, *LOSS_PARTS]
        )

    def _gather_eval_parts(
        self, loss: torch.Tensor, parts: dict[str, torch.Tensor], batch_rows: int
    ) -> torch.Tensor:
        """This batch's `(loss, *LOSS_PARTS, batch_rows)` (NaN for a part the model did not return), repeated and
        gathered over every process exactly as the parent's `evaluation_loop` gathers the batch's loss for
        `eval_loss`.

        A collective, called (from `compute_loss`, inside `evaluation_loop` only) on every process at each batch,
        just before the parent's own gather of the same batch, so that `gather_for_metrics` sees the same
        end-of-dataloader state and drops the same copies. Mirrors transformers' `Trainer.evaluation_loop` as of
        transformers 5.27.1: `self.gather_function(losses.repeat(batch_size))` with `losses` the batch's mean loss
        and `batch_size = args.eval_batch_size` (each batch counts `eval_batch_size` times, whatever its size; at the
        last batch, when `len(dataset) % (world_size * batch)` is not 0, `gather_for_metrics` keeps only that many
        copies, rank 0's first), then the mean of the kept copies with non-finite losses dropped
        (`logging_nan_inf_filter`, in `evaluation_loop` below). Should the parent change how it weights or gathers
        its losses, change it here.
        """
        # (its last column, for `_check_eval_weighting`)
        rows = torch.tensor(float(batch_rows), device=loss.device)
        row = torch.stack(
            [loss.detach().float().mean()]
            + [parts.get(key, torch.tensor(math.nan, device=loss.device)) for key in LOSS_PARTS]
            + [rows]
        )
        return self.accelerator.gather_for_metrics(row.unsqueeze(0).repeat(self.args.eval_batch_size, 1))

    def _check_eval_weighting(self, steps: list[torch.Tensor], prefix: str) -> None:
        """Warns (once, on process 0) when the DDP evaluation's `eval_loss` is not the single process's on the same
        rows. One process weights each batch's mean loss by its rows (the last, short batch's copies cut to its
        rows by `gather_for_metrics`); under DDP a batch's copies stand for the rows it holds only when every kept
        batch holds as many rows as copies of it are kept (copy `j` of a step is batch `j // eval_batch_size`'s).
        Otherwise the last batches are weighted unlike one process's: a map-style eval set whose length is not a
        multiple of the batch (its last batch padded with repeated rows, inside its mean), or a stream whose last
        rows process 0 dispatches as batches of fewer rows (each counted `eval_batch_size` times, and the copies
        past the rows read dropped: later rows left out). With `split_batches=True` each process's part of a batch
        counts as a whole batch (no row left out, as the warning said before). The batch means carry no per-row sums
        to re-weight, so the value stays the parent's; the warning names it."""
        if self.args.world_size <= 1 or self._warned_eval_weighting:
            return
        batch = self.args.eval_batch_size
        for step, rows in enumerate(steps):
            kept = torch.arange(rows.shape[0]) // batch * batch  # each copy's batch's first copy
            if bool((rows[:, -1] == (rows.shape[0] - kept).clamp(max=batch)).all()):
                continue
            self._warned_eval_weighting = True
            if self.is_world_process_zero():
                sizes = rows[::batch, -1].long().tolist()  # (the kept batches')
                # (copies: the rows the step read; those past them were dropped)
                held, copies = sum(sizes), rows.shape[0]
                what = (
                    # (each process's part of a split batch, its mean counted as a whole batch: no row left out)
                    f"split_batches=True: each batch split between the processes, each part's mean counted {batch} "
                    "times"
                    if self.accelerator.split_batches
                    else f"{copies - held} of its rows left out"
                    if held < copies
                    else f"{held - copies} repeated rows (padding) counted"
                    if held > copies
                    else "its batches weighted unlike one process's"
                )
                warnings.warn(
                    f"DriveCodeTrainer: {prefix}_loss (and {prefix}_lm_loss / {prefix}_number_loss) on "
                    f"{self.args.world_size} processes is not what one process gives on the same rows: at evaluation "
                    f"step {step} (per_device_eval_batch_size={batch}), the {copies} copies of batch mean losses "
                    f"kept stand for batches of {sizes} rows ({what}). The parent averages batch means, each counted "
                    "per_device_eval_batch_size times, with the copies past the eval set's rows dropped: a last batch "
                    "padded with repeated rows (a dataset whose length is not a multiple of the batch) counts them in "
                    "its mean, and a stream's last rows, dispatched by process 0 in smaller batches, are weighted "
                    "unlike one process's or left out. For the single process's value, evaluate a map-style "
                    "datasets.Dataset whose length is a multiple of per_device_eval_batch_size (its batches are one "
                    "process's) without split_batches, or evaluate on one process.",
                    stacklevel=2,
                )
            return

    def _sum_over_processes(self, values: torch.Tensor) -> torch.Tensor:
        """`values` summed over every process (each holds its share of the global means); itself on one process.
        A collective: `log` runs on every process together, as the parent's gathers do."""
        if self.args.world_size <= 1:
            return values
        return self.accelerator.gather(values.to(self.args.device).unsqueeze(0)).sum(0)

    def log(self, logs: dict[str, float], start_time: float | None = None) -> None:
        if "loss" in logs and self._train_windows:
            # Each micro-batch's part is divided by the window's counts over every process (as its loss is): the
            # processes' shares add up to the window's part, as their losses (x world size) average to `loss`.
            keys = [key for key in LOSS_PARTS if self._train_parts.get(key)]
            if keys:
                sums = torch.stack([torch.stack(self._train_parts[key]).sum() for key in keys])
                for key, total in zip(keys, self._sum_over_processes(sums).tolist()):
                    logs[key] = total / self._train_windows
            self._train_parts.clear()
            self._train_windows = 0
        super().log(logs, start_time)

    def evaluation_loop(self, dataloader, description, prediction_loss_only=None, ignore_keys=None, metric_key_prefix="eval"):  # fmt: skip
        self._eval_rows = []  # only this loop's batches (a `predict` before must not leak in)
        try:
            output = super().evaluation_loop(
                dataloader, description, prediction_loss_only, ignore_keys, metric_key_prefix
            )
            rows = self._eval_rows
        except RuntimeError as err:
            # A stream's eval batches under DDP are dispatched by process 0 as the training batches are: the same
            # width error, which accelerate's own message does not remedy (it names no padding).
            dispatched = isinstance(dataloader, DataLoaderDispatcher) and self.args.world_size > 1
            error = self._dispatch_width_error(err, evaluating=True) if dispatched else None
            if error is None:
                raise
            raise error from err
        finally:
            self._eval_rows = None
        if rows:
            # The mean of the kept copies, as `eval_loss` (see `_gather_eval_parts`); every process holds them all.
            rows = [step.cpu().double() for step in rows]  # (on the CPU: an Apple GPU has no float64)
            self._check_eval_weighting(rows, metric_key_prefix)
            rows = torch.cat(rows)
            finite = rows[:, 0].isfinite()
            if self.args.logging_nan_inf_filter and finite.any():
                rows = rows[finite]
            for key, value in zip(LOSS_PARTS, rows[:, 1:-1].nanmean(0).tolist()):
                if not math.isnan(value):  # (NaN: a part no batch returned)
                    output.metrics[f"{metric_key_prefix}_{key}"] = value
        if self.generation_samples and description == "Evaluation" and self._generate_in_loop:
            output.metrics.update(self.generation_metrics(metric_key_prefix))
        return output

    def evaluate(self, eval_dataset=None, ignore_keys=None, metric_key_prefix="eval"):
        """The parent's; with a dict of eval sets and `generation_samples`, the answers generated once, not once per
        set: the parent evaluates each set in turn, and each generated the same answers again (N times the work) under
        that set's prefix (`eval_a_speed_rmse`, equal to `eval_b_speed_rmse`), as if they came from it."""
        sets = self.eval_dataset if eval_dataset is None else eval_dataset
        if not (self.generation_samples and isinstance(sets, dict)):
            return super().evaluate(eval_dataset, ignore_keys, metric_key_prefix)
        self._generate_in_loop = False
        try:
            metrics = super().evaluate(eval_dataset, ignore_keys, metric_key_prefix)
        finally:
            self._generate_in_loop = True
        generated = self.generation_metrics(metric_key_prefix)
        self.log(generated)  # (the parent logs each set's entry and calls `on_evaluate` with it: so here)
        self.control = self.callback_handler.on_evaluate(self.args, self.state, self.control, generated)
        return {**metrics, **generated}

    def _answers_all(self) -> bool:
        """Whether every process answers all `generation_samples`: one process, or DeepSpeed / FSDP, whose `generate`
        runs collectives at every step (`synced_gpus`), which processes with unlike shares would hang."""
        return self.accelerator.num_processes <= 1 or self.is_deepspeed_enabled or self.is_fsdp_enabled

    def _generation_share(self) -> tuple[int, int]:
        """The `generation_samples[start:end]` this process answers: under DDP a contiguous run of whole batches of
        `generation_kwargs["batch_size"]` samples (the batches one process forms; fewer batches than processes leave
        some with none), all of them where every process answers all (`_answers_all`)."""
        n, world = len(self.generation_samples), self.accelerator.num_processes
        if self._answers_all():
            return 0, n
        batch = max(int(self.generation_kwargs.get("batch_size", 32)), 1)
        batches, rank = -(-n // batch), self.accelerator.process_index
        return min(n, rank * batches // world * batch), min(n, (rank + 1) * batches // world * batch)

    def generation_metrics(self, prefix: str = "eval") -> dict[str, float]:
        """Greedy answers to `generation_samples`, scored like `drivecode eval` (finite scalar metrics).

        Under DDP each process answers its share (`_generation_share`); the answers are gathered, in the samples'
        order, and every process scores the same full list: the same metrics on every process (for
        `metric_for_best_model`, which picks the checkpoint `load_best_model_at_end` loads on each). Where every
        process answers all (DeepSpeed, FSDP), process 0's answers are the ones scored. A collective: called on every
        process together, as `evaluation_loop` is."""
        from accelerate.utils import gather_object

        from ..evaluation.metrics import evaluate_predictions
        from .experiment import answer_samples

        model = self.accelerator.unwrap_model(self.model)
        was_training = model.training
        start, end = self._generation_share()
        answers = answer_samples(
            model,
            self.processor,
            self.generation_samples[start:end],
            progress=False,
            **self.generation_kwargs,
        )
        model.train(was_training)
        parsed, steps = answers.parsed, answers.result.decode_steps
        if self.accelerator.num_processes > 1:
            shares = gather_object(
                [(parsed, steps)]
            )  # (one per process, in process order: the samples' order)
            if self._answers_all():  # (each answered all: process 0's)
                shares = shares[:1]
            parsed = [answer for share, _ in shares for answer in share]
            steps = [step for _, share in shares for step in share]
        metrics = evaluate_predictions(parsed, [s.get("targets") for s in self.generation_samples])
        metrics["mean_decode_steps"] = sum(steps) / max(len(steps), 1)  # (`GenerationResult.summary`'s)
        return _scalar_metrics(metrics, prefix)


__all__ = [
    "FEATURE_KEYS",
    "LOSS_PARTS",
    "DriveCodeTrainer",
    "StepsFromArguments",
    "encode_dataset",
    "unused_number_modules",
]
