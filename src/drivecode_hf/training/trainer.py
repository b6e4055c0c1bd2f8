"""The HF `Trainer`, extended the way trl's trainers are: loss parts logged, the paper's metrics at each evaluation.

Owns `DriveCodeTrainer` (a `Trainer` subclass; only `compute_loss`, `log` and `evaluation_loop` are extended, each
calling the parent) and `encode_dataset` (a `datasets.Dataset` of conversations -> training features with
`Dataset.map`). Building models, processors and settings lives in `experiment.py`; metric definitions in
`drivecode_hf.evaluation`.

* `lm_loss` and `number_loss` (the model output's parts of `loss`) are averaged over the steps since the last
  log and logged beside `loss` (train) and as `eval_lm_loss` / `eval_number_loss` (evaluation). Under
  multi-process training each process logs its own average (rank 0's reaches the loggers), like `loss` itself
  before transformers reduces it.
* At each evaluation (`eval_strategy="steps"`), besides `eval_loss`, greedy answers to `generation_samples`
  are generated and scored with `evaluate_predictions`: `eval_speed_rmse`, `eval_steer_rmse`, `eval_waypoint_l2`,
  `eval_parse_failures`, ... go into the same log entry (so `report_to` loggers, `metric_for_best_model` and
  `trainer_state.json` see them). The paper's metrics are on generated answers, which `compute_metrics` (teacher
  forced logits) cannot give.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

from transformers import Trainer

from ..models.drivecode.processing_drivecode import DriveCodeProcessor

FEATURE_KEYS = ("input_ids", "attention_mask", "number_values", "number_pair_ids", "labels")
LOSS_PARTS = ("lm_loss", "number_loss")


def encode_dataset(processor: DriveCodeProcessor, dataset: Any, batch_size: int = 256) -> Any:
    """Training features of a `datasets.Dataset` with a `conversations` column (other columns dropped)."""

    def encode(batch: dict) -> dict:
        encoded = processor(text=batch["conversations"], return_labels=True)
        return {key: encoded[key] for key in FEATURE_KEYS}

    return dataset.map(
        encode, batched=True, batch_size=batch_size, remove_columns=dataset.column_names, desc="encode"
    )


def _scalar_metrics(metrics: dict, prefix: str) -> dict[str, float]:
    out = {}
    for key, value in metrics.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue  # CIs, buckets
        if isinstance(value, float) and not math.isfinite(value):
            continue  # nothing parsed for that field: parse failures say so
        out[f"{prefix}_{key}"] = value
    return out


class DriveCodeTrainer(Trainer):
    """`Trainer` that logs `lm_loss` / `number_loss` and scores generated answers at each evaluation.

    Args:
        processor (`DriveCodeProcessor`, *optional*): needed with `generation_samples`.
        generation_samples (`Sequence[dict]`, *optional*): held-out samples (`conversations`, `targets`) answered
            and scored at every evaluation.
        generation_kwargs (`dict`, *optional*): passed to `generate_answers` (`batch_size`, `max_new_tokens`).
        *args, **kwargs: as for `Trainer`.
    """

    def __init__(
        self,
        *args: Any,
        processor: DriveCodeProcessor | None = None,
        generation_samples: Sequence[dict] | None = None,
        generation_kwargs: dict | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.generation_samples = list(generation_samples or [])
        if self.generation_samples and processor is None:
            raise ValueError(
                "DriveCodeTrainer: generation_samples need the DriveCodeProcessor (processor=...)"
            )
        self.processor = processor
        self.generation_kwargs = {"batch_size": 32, "max_new_tokens": 200, **(generation_kwargs or {})}
        self._loss_parts: dict[str, dict[str, list[float]]] = {
            "train": defaultdict(list),
            "eval": defaultdict(list),
        }

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        loss, outputs = super().compute_loss(
            model, inputs, return_outputs=True, num_items_in_batch=num_items_in_batch
        )
        parts = self._loss_parts["train" if model.training else "eval"]
        for key in LOSS_PARTS:
            value = outputs.get(key) if hasattr(outputs, "get") else None
            if value is not None:
                parts[key].append(float(value.detach().float().mean()))
        return (loss, outputs) if return_outputs else loss

    def log(self, logs: dict[str, float], start_time: float | None = None) -> None:
        for mode, loss_key, prefix in (("train", "loss", ""), ("eval", "eval_loss", "eval_")):
            if loss_key in logs:
                for key, values in self._loss_parts[mode].items():
                    if values:
                        logs[f"{prefix}{key}"] = sum(values) / len(values)
                self._loss_parts[mode].clear()
        super().log(logs, start_time)

    def evaluation_loop(self, dataloader, description, prediction_loss_only=None, ignore_keys=None, metric_key_prefix="eval"):  # fmt: skip
        output = super().evaluation_loop(
            dataloader, description, prediction_loss_only, ignore_keys, metric_key_prefix
        )
        if self.generation_samples and description == "Evaluation":
            output.metrics.update(self.generation_metrics(metric_key_prefix))
        return output

    def generation_metrics(self, prefix: str = "eval") -> dict[str, float]:
        """Greedy answers to `generation_samples`, scored like `drivecode eval` (finite scalar metrics)."""
        from ..evaluation.answers import parse_answers
        from ..evaluation.metrics import evaluate_predictions
        from .experiment import generate_answers

        model = self.accelerator.unwrap_model(self.model)
        was_training = model.training
        result = generate_answers(
            model, self.processor, self.generation_samples, progress=False, **self.generation_kwargs
        )
        model.train(was_training)
        metrics = evaluate_predictions(
            parse_answers(result.texts), [s["targets"] for s in self.generation_samples]
        )
        metrics["mean_decode_steps"] = result.summary()["mean_decode_steps"]
        return _scalar_metrics(metrics, prefix)


__all__ = ["FEATURE_KEYS", "LOSS_PARTS", "DriveCodeTrainer", "encode_dataset"]
