"""`DriveCodeTrainer` against the HF `Trainer`'s own contracts: gradient accumulation equals one big batch, the
logged loss parts add up to the loss, label smoothing is refused, and unparsed answers keep their metric keys."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from transformers import TrainingArguments
from transformers.trainer_callback import PrinterCallback

from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator
from drivecode_hf.models.drivecode.modeling_drivecode import count_loss_items
from drivecode_hf.training.experiment import (
    ModelSize,
    build_model,
    build_processor,
    build_tokenizer,
    encode_samples,
)
from drivecode_hf.training.trainer import DriveCodeTrainer

SIZE = ModelSize(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64)


def _sample(i: int, numbers: bool = True, waypoints: int = 3) -> dict:
    speed = 20.0 + i
    if numbers:
        prompt = (
            f"Speed history: {speed:.2f}, {speed + 0.1:.2f} m/s. Leader: gap {10 + 3 * i:.1f} m. Predict."
        )
        answer = f"Speed: {speed + 0.2:.2f} m/s. Steering: {0.3 * i - 0.5:.2f} degrees."
        if waypoints:
            points = ", ".join(f"({(k + 1) * 2.5 + i:.2f}, {0.1 * k - 0.2:.2f})" for k in range(waypoints))
            answer += f" Waypoints: {points}."
    else:
        prompt, answer = "Describe the scene. Predict.", "The car keeps its lane." + " It stays calm." * 3
    return {
        "conversations": [{"from": "human", "value": prompt}, {"from": "gpt", "value": answer}],
        "targets": {"speed": speed + 0.2, "steer": 0.3 * i - 0.5, "accel": 0.0, "waypoints": [[1.0, 0.0]] * 6,
                    "action": "keep", "justification": "clear road"},
    }  # fmt: skip


@pytest.fixture(scope="module")
def setup():
    # Micro-batches as unlike as can be: lengths, numbers or none, pairs or none.
    train = [_sample(0), _sample(1, numbers=False), _sample(2, waypoints=6), _sample(3, waypoints=0)]
    tokenizer = build_tokenizer([_sample(i) for i in range(16)] + train, vocab_size=300)
    processor = build_processor(tokenizer, "drivecode", [_sample(i) for i in range(16)])
    model = build_model(processor, "drivecode", SIZE, seed=0).train()
    return processor, model, encode_samples(processor, train)


def _args(tmp_path, **kwargs) -> TrainingArguments:
    defaults = dict(output_dir=str(tmp_path), max_steps=1, learning_rate=1.0, optim="sgd", lr_scheduler_type="constant",
                    max_grad_norm=0.0, weight_decay=0.0, report_to="none", use_cpu=True, remove_unused_columns=False,
                    logging_steps=1, disable_tqdm=True, save_strategy="no", seed=0)  # fmt: skip
    return TrainingArguments(**{**defaults, **kwargs})


def _one_step(setup, tmp_path, batch: int, accumulation: int):
    processor, model, features = setup
    model = copy.deepcopy(model)
    args = _args(tmp_path, per_device_train_batch_size=batch, gradient_accumulation_steps=accumulation)
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)
    trainer = DriveCodeTrainer(model=model, args=args, train_dataset=features, data_collator=collator)
    trainer.remove_callback(PrinterCallback)
    trainer.train()
    return model, trainer.state.log_history[0]


def test_gradient_accumulation_trains_as_one_big_batch(setup, tmp_path):
    """Batch 4 x accumulation 1 and batch 1 x accumulation 4 give the same loss and the same update, as
    transformers' `num_items_in_batch` gives a plain LM: the number loss's means are taken over the window too."""
    _, start, features = setup
    big_model, big_log = _one_step(setup, tmp_path / "big", batch=4, accumulation=1)
    small_model, small_log = _one_step(setup, tmp_path / "small", batch=1, accumulation=4)
    for key in ("loss", "lm_loss", "number_loss"):
        assert small_log[key] == pytest.approx(big_log[key], rel=1e-5), key
    big = torch.cat([(b - a).flatten() for a, b in zip(start.parameters(), big_model.parameters())])
    small = torch.cat([(b - a).flatten() for a, b in zip(start.parameters(), small_model.parameters())])
    assert big.norm() > 0 and (small - big).norm() / big.norm() < 1e-4
    # The window counts are those of the whole batch: one big batch's means are the model's own.
    collator = DriveCodeDataCollator(pad_token_id=setup[0].tokenizer.pad_token_id)
    batch = collator(features)
    with torch.no_grad():
        out = copy.deepcopy(start).eval()(**batch)
        counts = count_loss_items(batch["labels"], batch["number_pair_ids"], start.config.number_token_id)
        again = copy.deepcopy(start).eval()(**batch, loss_denominators=counts)
    assert counts["pairs"] == 3 + 6 and int(counts["scalars"]) > 0
    torch.testing.assert_close(again.loss, out.loss)


def test_eval_loss_parts_are_per_sample_means_that_add_up_and_do_not_leak(setup, tmp_path):
    processor, model, features = setup
    args = _args(tmp_path, per_device_eval_batch_size=3)  # 4 samples: batches of 3 and 1
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)
    trainer = DriveCodeTrainer(model=copy.deepcopy(model), args=args, data_collator=collator)
    trainer.predict(features[:1])  # a `predict` before must not reach the next evaluation's parts
    metrics = trainer.evaluate(features)
    weight = model.config.number_loss_weight
    assert metrics["eval_lm_loss"] + weight * metrics["eval_number_loss"] == pytest.approx(
        metrics["eval_loss"]
    )
    only_text = trainer.evaluate(features[1:2])  # the sample without numbers
    assert only_text["eval_number_loss"] == 0.0


def test_logged_loss_parts_of_a_streamed_dataset_add_up_across_its_passes(setup, tmp_path):
    """A dataset without a length that runs out in an epoch is asked for the rest of the epoch's windows, each
    empty: they were counted as optimiser steps, and a log spanning two passes divided the parts by 7 windows, not
    3 (lm_loss + number_loss 3.56 for a loss of 8.31)."""
    processor, model, features = setup

    class Stream(torch.utils.data.IterableDataset):
        def __iter__(self):
            return iter(features)  # 4 rows: 2 batches a pass

    args = _args(tmp_path, max_steps=6, logging_steps=3, per_device_train_batch_size=2, learning_rate=1e-2)
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)
    trainer = DriveCodeTrainer(
        model=copy.deepcopy(model), args=args, train_dataset=Stream(), data_collator=collator
    )
    trainer.remove_callback(PrinterCallback)
    trainer.train()
    logs = [entry for entry in trainer.state.log_history if "lm_loss" in entry]
    assert [entry["step"] for entry in logs] == [3, 6]
    weight = model.config.number_loss_weight
    for entry in logs:
        assert entry["lm_loss"] + weight * entry["number_loss"] == pytest.approx(entry["loss"], rel=1e-5)


def test_a_second_train_logs_only_its_own_loss_parts(setup, tmp_path):
    """The parts of a step an earlier `train` did not log (step 3 of 3, logging every 2) went into the next `train`'s
    first log (lm_loss + number_loss 7.01 beside a loss of 7.22)."""
    processor, model, features = setup
    args = _args(tmp_path, max_steps=3, logging_steps=2, per_device_train_batch_size=1, learning_rate=0.0)
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)
    trainer = DriveCodeTrainer(
        model=copy.deepcopy(model), args=args, train_dataset=features, data_collator=collator
    )
    trainer.remove_callback(PrinterCallback)
    weight = model.config.number_loss_weight
    for _ in range(2):
        trainer.train()
        (entry,) = [entry for entry in trainer.state.log_history if "lm_loss" in entry]
        assert entry["lm_loss"] + weight * entry["number_loss"] == pytest.approx(entry["loss"], rel=1e-5)


@pytest.mark.parametrize("given", ["processor", "processing_class"])
def test_without_a_data_collator_the_trainer_pads_with_the_drivecode_collator(setup, tmp_path, given):
    # The stock default collators cannot pad number_values / number_pair_ids / labels: the first batch failed with
    # "expected sequence of length 79 at dim 1 (got 90)" or "Unable to create tensor".
    processor, model, features = setup
    source = {"processor": processor} if given == "processor" else {"processing_class": processor.tokenizer}
    args = _args(tmp_path, per_device_train_batch_size=4)
    trainer = DriveCodeTrainer(model=copy.deepcopy(model), args=args, train_dataset=features, **source)
    trainer.remove_callback(PrinterCallback)
    trainer.train()
    want, _ = _one_step(setup, tmp_path / "with_collator", batch=4, accumulation=1)
    for (name, got), expected in zip(trainer.model.named_parameters(), want.parameters()):
        torch.testing.assert_close(got, expected, msg=name)


@pytest.mark.parametrize("arm", ["text", "xval", "variant2", "drivecode"])
def test_ddp_searches_unused_parameters_for_an_arm_that_never_runs_a_number_module(setup, tmp_path, arm):
    """With activation checkpointing the Trainer builds DDP with find_unused_parameters=False: under torchrun, the
    text arm's projector and head (never run, yet trainable) stopped the second step with "Expected to have
    finished reduction in the prior iteration". Arguments that set it keep their value."""
    processor, _, features = setup
    model = build_model(processor, arm, SIZE, seed=0)
    trainer = DriveCodeTrainer(
        model=model, args=_args(tmp_path, activation_checkpointing=True), train_dataset=features
    )
    assert trainer.accelerator.ddp_handler.find_unused_parameters is (arm != "drivecode")
    chosen = _args(tmp_path, activation_checkpointing=True, ddp_find_unused_parameters=False)
    trainer = DriveCodeTrainer(model=model, args=chosen, train_dataset=features)
    assert trainer.accelerator.ddp_handler.find_unused_parameters is False


def test_a_run_resumed_with_more_steps_trains_its_first_step_at_its_own_schedules_rate(setup, tmp_path):
    """The checkpoint's optimiser holds the rate of the schedule it was saved with, and a `LambdaLR`'s state holds no
    function: resumed with a larger max_steps (`drivecode train --resume --max-steps`), the first step trained at the
    old schedule's rate. From a finished 2-step cosine run that is 0: step 3 left the weights as they were."""
    processor, model, features = setup
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)

    def run(max_steps, resume=None):
        args = _args(tmp_path, max_steps=max_steps, per_device_train_batch_size=2, learning_rate=1e-2,
                     lr_scheduler_type="cosine", save_strategy="steps", save_steps=2)  # fmt: skip
        trainer = DriveCodeTrainer(
            model=copy.deepcopy(model), args=args, train_dataset=features, data_collator=collator
        )
        trainer.remove_callback(PrinterCallback)
        trainer.train(resume_from_checkpoint=resume)
        return trainer

    before = {k: v.clone() for k, v in run(2).model.state_dict().items()}
    resumed = run(3, resume=str(tmp_path / "checkpoint-2"))
    rates = {e["step"]: e["learning_rate"] for e in resumed.state.log_history if "learning_rate" in e}
    assert rates[3] == pytest.approx(
        1e-2 * 0.5 * (1 + math.cos(math.pi * 2 / 3))
    )  # (the 3-step cosine's, 1/4)
    assert any(not torch.equal(v, before[k]) for k, v in resumed.model.state_dict().items())


def test_a_resumed_runs_first_log_averages_the_steps_the_run_not_interrupted_averages(setup, tmp_path):
    """Logging every 2 steps, resumed from checkpoint-3: the Trainer started its log window at the checkpoint, and the
    entry at step 4 held step 4's loss (and parts) alone, where the run not interrupted logs the mean of steps 3-4.
    The checkpoint now keeps the steps since the last log (`LOG_WINDOW_NAME`)."""
    from transformers import TrainerCallback

    processor, model, features = setup
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)

    class KilledAfterSave(TrainerCallback):
        def on_save(self, args, state, control, **kwargs):
            raise KeyboardInterrupt

    def run(out, callbacks=None, resume=None):
        args = _args(out, max_steps=4, per_device_train_batch_size=1, gradient_accumulation_steps=2,
                     learning_rate=1e-2, logging_steps=2, save_strategy="steps", save_steps=3)  # fmt: skip
        trainer = DriveCodeTrainer(model=copy.deepcopy(model), args=args, train_dataset=features,
                                   data_collator=collator, callbacks=callbacks)  # fmt: skip
        trainer.remove_callback(PrinterCallback)
        try:
            trainer.train(resume_from_checkpoint=resume)
        except KeyboardInterrupt:
            pass
        return [{k: e[k] for k in ("step", "loss", "lm_loss", "number_loss")} for e in trainer.state.log_history
                if "loss" in e]  # fmt: skip

    whole = run(tmp_path / "whole")
    run(tmp_path / "cut", callbacks=[KilledAfterSave()])
    assert run(tmp_path / "cut", resume=str(tmp_path / "cut" / "checkpoint-3")) == whole


def test_label_smoothing_is_refused(setup, tmp_path):
    processor, model, features = setup
    with pytest.raises(ValueError, match=r"label_smoothing_factor=0.1 would replace the joint loss"):
        DriveCodeTrainer(
            model=model, args=_args(tmp_path, label_smoothing_factor=0.1), train_dataset=features
        )


def test_several_gpus_in_one_process_are_refused(setup, tmp_path):
    # The Trainer would wrap the model in DataParallel: its scatter cannot split the window's 0-d loss counts, and its
    # mean over the replicas would train on 1 / n_gpu of the loss. (No GPU here: the argument's count is set.)
    processor, model, features = setup
    args = _args(tmp_path)
    _ = args._setup_devices
    args._n_gpu = 2
    with pytest.raises(
        ValueError, match=r"2 GPUs in one process \(torch.nn.DataParallel\).*--nproc_per_node 2"
    ):
        DriveCodeTrainer(model=model, args=args, train_dataset=features)


def test_a_collators_own_size_error_is_not_taken_for_the_dispatchers_width_error(setup, tmp_path):
    """Under DDP, process 0 joins a stream's batches (accelerate's `concatenate`): a width error raised there names
    the padding remedies (`_dispatch_width_error`). The same torch message from a user's collator, which joins rows
    of unlike lengths itself (it fails on one process too), was reported as the dispatcher's (could not be joined,
    pad_to_multiple_of=N): now it is left as the collator raised it."""
    from accelerate.utils.operations import concatenate

    processor, model, features = setup
    trainer = DriveCodeTrainer(model=model, args=_args(tmp_path), train_dataset=features)

    def own_collator(rows):  # (forgot to pad)
        return {"input_ids": torch.cat([torch.tensor(row["input_ids"])[None] for row in rows])}

    loader = torch.utils.data.DataLoader(features, batch_size=2, collate_fn=own_collator)
    with pytest.raises(RuntimeError, match="Sizes of tensors must match") as own:
        next(iter(loader))
    assert trainer._dispatch_width_error(own.value) is None

    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)
    with pytest.raises(RuntimeError, match="Sizes of tensors must match") as joined:
        concatenate([collator(features[:1]), collator(features[1:2])])  # (batches of unlike widths)
    for err in (joined.value, RuntimeError("... `dispatch_batches=True` ...")):
        if err is not joined.value:
            err.__cause__ = joined.value  # (accelerate's message, raised from the join's)
        error = trainer._dispatch_width_error(err)
        assert error is not None and "pad_to_multiple_of=N" in str(error), err


def test_metrics_of_answers_that_did_not_parse_are_nan_not_missing(setup, tmp_path):
    """`metric_for_best_model="speed_rmse"` must find its key before the model writes parseable answers."""
    processor, model, features = setup
    args = _args(tmp_path, per_device_eval_batch_size=4)
    trainer = DriveCodeTrainer(
        model=copy.deepcopy(model).eval(),
        args=args,
        data_collator=DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id),
        processor=processor,
        generation_samples=[_sample(0)],
        generation_kwargs={"max_new_tokens": 2},  # too short for an answer to parse
    )
    metrics = trainer.evaluate(features)
    assert math.isnan(metrics["eval_speed_rmse"]) and metrics["eval_parse_failures"] == 1


def _three_waypoints(sample):
    sample["targets"]["waypoints"] = [[1.0, 0.0]] * 3


def _role_content_turns(sample):
    sample["conversations"] = [{"role": "user", "content": t["value"]} for t in sample["conversations"][:1]]


@pytest.mark.parametrize(
    "spoil, message",
    [
        # A target with 3 waypoints (answers give 6).
        (_three_waypoints, r"targets\['waypoints'\] holds 3"),
        # The processor trains on role/content messages, but evaluation prompts with LLaVA turns.
        (_role_content_turns, r"a sample to answer has no human turn"),
    ],
)
def test_generation_samples_that_evaluation_cannot_use_are_refused_at_init(setup, tmp_path, spoil, message):
    # Before, such a sample failed only at the first evaluation, hours into training.
    processor, model, features = setup
    bad = _sample(0)
    spoil(bad)
    with pytest.raises(ValueError, match=r"generation_samples: sample 1 \(id=None\): " + message):
        DriveCodeTrainer(
            model=model, args=_args(tmp_path), train_dataset=features, processor=processor,
            generation_samples=[_sample(1), bad],
        )  # fmt: skip


def test_a_batch_whose_labels_are_all_ignored_counts_nothing():
    labels = torch.full((2, 5), -100)
    counts = count_loss_items(labels, None, 99)
    assert {k: int(v) for k, v in counts.items()} == {"tokens": 0, "scalars": 0, "pairs": 0}


def test_count_loss_items_counts_distinct_pairs_per_row():
    """Pairs are (row, pair id): the same id in two rows is two pairs, a pair's two members one; scalars are the
    number targets outside pairs; an id out of the row's range is left to the forward's check, which names it."""
    n = 7  # <number_token>
    labels = torch.tensor([[1, n, n, n, n, 2], [1, n, n, n, 2, -100]])
    pair_ids = torch.tensor([[-1, 0, 0, 1, 1, -1], [-1, 0, 0, -1, -1, -1]])
    counts = count_loss_items(labels, pair_ids, n)
    assert (int(counts["tokens"]), int(counts["scalars"]), int(counts["pairs"])) == (9, 1, 3)
    pair_ids[1, 1:3] = 9  # >= the shifted width (5)
    assert int(count_loss_items(labels, pair_ids, n)["pairs"]) == 2


def test_encode_dataset_names_the_refused_row_by_its_index_in_the_dataset():
    # Before, a bad row 260 was "sample 4" (its place in the second 256-row batch), with no id.
    import datasets
    from _helpers_processor import driving_tokenizer

    from drivecode_hf import DriveCodeProcessor
    from drivecode_hf.training.trainer import encode_dataset

    rows = [{"id": f"r{i}", "conversations": [{"from": "human", "value": "Speed 3 m/s"},
                                              {"from": "gpt", "value": "Speed: 4 m/s."}]} for i in range(300)]  # fmt: skip
    processor = DriveCodeProcessor(tokenizer=driving_tokenizer())
    assert len(encode_dataset(processor, datasets.Dataset.from_list(rows))) == 300
    rows[260]["conversations"][0]["value"] = f"Speed {processor.tokenizer.eos_token} 3 m/s"
    with pytest.raises(
        ValueError, match=r"encode_dataset: row 260 \(id 'r260'\) of the dataset: DriveCodeProcessor: turn 0"
    ):
        encode_dataset(processor, datasets.Dataset.from_list(rows))


def test_load_best_model_at_end_loads_a_wrapped_vlms_best_checkpoint(tmp_path):
    """A LLaVA-NeXT is saved under other key names than its modules' (`language_model.model.*` for
    `model.language_model.*`): before, the Trainer loaded the best checkpoint's file as it is (strict=False), and the
    model ended with its last weights but the number path's (a mix of two checkpoints), with only a warning."""
    from _helpers_vlm import random_image, tiny_llava_next

    from drivecode_hf import wrap_pretrained_vlm
    from drivecode_hf.pretrained_base import DriveCodeVLMCollator

    torch.manual_seed(0)
    model, processor = wrap_pretrained_vlm(*tiny_llava_next())
    rows = [{"conversations": [{"from": "human", "value": f"<image>\nThe ego car drives at {10 + i} m/s."},
                               {"from": "gpt", "value": f"The speed will be {11 + i} m/s."}],
             "images": [random_image(20 + i, 30, i)]} for i in range(2)]  # fmt: skip
    # The higher eval loss is the "best": the first checkpoint, not the last.
    args = _args(tmp_path, max_steps=2, per_device_train_batch_size=2, per_device_eval_batch_size=2,
                 learning_rate=5e-2, optim="adamw_torch", eval_strategy="steps", eval_steps=1, save_strategy="steps",
                 save_steps=1, load_best_model_at_end=True, metric_for_best_model="loss",
                 greater_is_better=True)  # fmt: skip
    trainer = DriveCodeTrainer(
        model=model,
        args=args,
        train_dataset=rows,
        eval_dataset=rows,
        data_collator=DriveCodeVLMCollator(processor),
    )
    trainer.remove_callback(PrinterCallback)
    trainer.train()
    assert trainer.state.best_model_checkpoint.endswith("checkpoint-1")
    best = type(model).from_pretrained(trainer.state.best_model_checkpoint).state_dict()
    differ = [key for key, value in model.state_dict().items() if not torch.equal(value, best[key])]
    assert not differ, differ[:3]


def test_encode_samples_names_the_refused_sample_by_its_index_in_the_list():
    # Before, sample 6 was "sample 2" (its place in the second batch of 4).
    from _helpers_processor import driving_tokenizer

    from drivecode_hf import DriveCodeProcessor

    processor = DriveCodeProcessor(tokenizer=driving_tokenizer())
    samples = [{"conversations": [{"from": "human", "value": "Speed 3 m/s"},
                                  {"from": "gpt", "value": "Speed: 4 m/s."}]} for _ in range(10)]  # fmt: skip
    assert len(encode_samples(processor, samples, batch_size=4)) == 10
    samples[6] = {
        "conversations": [{"from": "human", "value": f"Speed {processor.tokenizer.eos_token} 3 m/s"}]
    }
    with pytest.raises(
        ValueError, match=r"^encode_samples: sample 6: DriveCodeProcessor: turn 0: the text spells"
    ):
        encode_samples(processor, samples, batch_size=4)


def test_a_training_conversation_without_an_assistant_turn_is_refused_by_name():
    """Such a row encoded to labels that are all -100: it trained on nothing, silently, and a dataset of them trained
    at a loss of 0. (A prompt for generation, `add_generation_prompt=True`, is the processor's and stays allowed.)"""
    import datasets
    from _helpers_processor import driving_tokenizer

    from drivecode_hf import DriveCodeProcessor
    from drivecode_hf.training.trainer import encode_dataset

    processor = DriveCodeProcessor(tokenizer=driving_tokenizer())
    answered = [{"from": "human", "value": "Speed 3 m/s"}, {"from": "gpt", "value": "Speed: 4 m/s."}]
    question = [{"from": "human", "value": "Speed 3 m/s"}]
    with pytest.raises(
        ValueError,
        match=r"^encode_samples: sample 5: no assistant turn to train on \(its turns: \['human'\]\)",
    ):
        encode_samples(
            processor, [{"conversations": answered}] * 5 + [{"conversations": question}], batch_size=4
        )
    rows = [{"id": "a", "conversations": answered}, {"id": "q", "conversations": question}]
    with pytest.raises(
        ValueError, match=r"^encode_dataset: row 1 \(id 'q'\) of the dataset: no assistant turn"
    ):
        encode_dataset(processor, datasets.Dataset.from_list(rows))
    assert processor(text=[question], add_generation_prompt=True)["input_ids"]
    # Held-out rows scored on generated answers may be questions only (`drivecode train`'s eval features).
    assert len(encode_samples(processor, [{"conversations": question}], require_answers=False)) == 1
    assert len(encode_dataset(processor, datasets.Dataset.from_list(rows), require_answers=False)) == 2


def test_a_dict_of_eval_sets_generates_the_answers_once_under_the_plain_prefix(setup, tmp_path, monkeypatch):
    """The parent evaluates each named set in turn: each generated the same `generation_samples` answers again (twice
    the work for two sets) under its own prefix (`eval_a_speed_rmse` == `eval_b_speed_rmse`), and
    `metric_for_best_model="speed_rmse"` was not found."""
    from drivecode_hf.training import experiment

    processor, model, features = setup
    calls = []
    answer_samples = experiment.answer_samples
    monkeypatch.setattr(
        experiment, "answer_samples", lambda *a, **k: calls.append(1) or answer_samples(*a, **k)
    )
    args = _args(tmp_path, per_device_train_batch_size=2, per_device_eval_batch_size=2, eval_strategy="steps",
                 eval_steps=1, metric_for_best_model="speed_rmse", greater_is_better=False)  # fmt: skip
    trainer = DriveCodeTrainer(
        model=copy.deepcopy(model),
        args=args,
        train_dataset=features,
        eval_dataset={"a": features[:2], "b": features[2:]},
        data_collator=DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id),
        processor=processor,
        generation_samples=[_sample(5), _sample(6)],
        generation_kwargs={"max_new_tokens": 2},
    )
    trainer.remove_callback(PrinterCallback)
    trainer.train()
    assert len(calls) == 1
    (entry,) = [e for e in trainer.state.log_history if "eval_parse_failures" in e]
    assert entry["eval_parse_failures"] == 2 and math.isnan(entry["eval_speed_rmse"]) and entry["step"] == 1
    assert not [
        key for e in trainer.state.log_history for key in e if key.startswith(("eval_a_speed", "eval_b_p"))
    ]
    assert {"eval_a_loss", "eval_b_lm_loss"} <= {key for e in trainer.state.log_history for key in e}


def test_image_training_rows_without_an_assistant_turn_are_refused_by_index():
    # `drivecode train --base <VLM>` on rendered frames: such a row reached the collator and trained on nothing.
    import datasets
    from _helpers_vlm import random_image, tiny_llava_next

    from drivecode_hf import wrap_pretrained_vlm
    from drivecode_hf.pretrained_base import image_training_data

    _, processor = wrap_pretrained_vlm(*tiny_llava_next())
    question = {"from": "human", "value": "<image>\nThe ego car drives at 10 m/s."}
    rows = [{"conversations": [question, {"from": "gpt", "value": "11 m/s."}], "images": [random_image(20, 30, 0)]},
            {"conversations": [question], "images": [random_image(20, 30, 1)]}]  # fmt: skip
    assert len(image_training_data(processor, datasets.Dataset.from_list(rows[:1]))) == 1
    with pytest.raises(
        ValueError, match=r"^image_training_data: row 1 of the dataset: no assistant turn .*\['user'\]"
    ):
        image_training_data(processor, datasets.Dataset.from_list(rows))
    assert len(image_training_data(processor, datasets.Dataset.from_list(rows), require_answers=False)) == 2


def test_vlm_collator_refuses_a_training_row_with_nothing_to_train_on(tmp_path):
    # The docs' recipe (`DriveCodeVLMCollator` on raw rows, no `image_training_data`): rows without an answer
    # trained silently at loss 0 (grad_norm 0), step after step.
    from _helpers_vlm import random_image, tiny_llava_next

    from drivecode_hf import wrap_pretrained_vlm
    from drivecode_hf.pretrained_base import DriveCodeVLMCollator

    model, processor = wrap_pretrained_vlm(*tiny_llava_next())
    question = {"from": "human", "value": "<image>\nThe ego car drives at 10 m/s."}
    rows = [{"conversations": [question, {"from": "gpt", "value": "11 m/s."}], "images": [random_image(20, 30, 0)]},
            {"id": "ep3_t7", "conversations": [question], "images": [random_image(20, 30, 1)]}]  # fmt: skip
    assert (DriveCodeVLMCollator(processor)(rows[:1])["labels"] != -100).any()
    trainer = DriveCodeTrainer(model=model, args=_args(tmp_path, per_device_train_batch_size=2), train_dataset=rows,
                               data_collator=DriveCodeVLMCollator(processor))  # fmt: skip
    with pytest.raises(
        ValueError, match=r"^DriveCodeVLMCollator: row 1 of the batch \(id 'ep3_t7'\) has nothing"
    ):
        trainer.train()
    # Questions only, for an evaluation scored on generated answers (as `drivecode train`'s held-out rows):
    batch = DriveCodeVLMCollator(processor, require_answers=False)(rows[1:])
    assert (batch["labels"] == -100).all()


def _spoil_state(checkpoint):
    (checkpoint / "trainer_state.json").unlink()


def _spoil_weights(checkpoint):
    (checkpoint / "model.safetensors").unlink()


def _halve(name):
    def spoil(checkpoint):
        data = (checkpoint / name).read_bytes()
        (checkpoint / name).write_bytes(data[: len(data) // 2])

    return spoil


def _train_arm_run(setup, out, max_steps, **kwargs):
    from drivecode_hf.training.experiment import TrainSettings, train_arm

    processor, model, features = setup
    model = copy.deepcopy(model)
    settings = TrainSettings(max_steps=max_steps, batch_size=2, logging_steps=1, save_steps=kwargs.pop("save_steps", 2),
                             save_total_limit=kwargs.pop("save_total_limit", None))  # fmt: skip
    train_arm(model, processor, features, settings, out, progress=False, **kwargs)
    return model


@pytest.mark.parametrize(
    "spoil, why",
    [
        (_spoil_state, "no readable trainer_state.json"),
        (_spoil_weights, "no model weights"),
        (_halve("model.safetensors"), "model.safetensors is cut short"),
        (_halve("optimizer.pt"), "optimizer.pt is cut short"),
    ],
)
def test_resume_from_the_last_checkpoint_skips_one_cut_short_while_saving(setup, tmp_path, spoil, why):
    """Before, `train_arm(resume_from_checkpoint=True)` took the highest checkpoint-N, whole or not (the Trainer's
    `get_last_checkpoint`): a save cut short stopped the resume with a FileNotFoundError on its trainer_state.json,
    a safetensors or torch.load error. Now it goes on from the newest complete one, with a warning naming the folder
    skipped and why, and leaves that folder there: as far as the run not interrupted, to the same weights."""
    whole = _train_arm_run(setup, tmp_path / "whole", 4).state_dict()
    _train_arm_run(setup, tmp_path / "cut", 4)
    cut = tmp_path / "cut" / "checkpoint-4"
    spoil(cut)
    with pytest.warns(UserWarning, match="cut short while saving") as caught:
        resumed = _train_arm_run(setup, tmp_path / "cut", 4, resume_from_checkpoint=True)
    message = str(caught[0].message)
    assert f"skipping {cut}" in message and why in message and str(cut.parent / "checkpoint-2") in message
    assert all(torch.equal(value, resumed.state_dict()[key]) for key, value in whole.items())
    assert cut.is_dir()


def test_resume_from_a_checkpoint_cut_short_names_what_it_lacks_and_the_one_to_resume_from(setup, tmp_path):
    from drivecode_hf.training.experiment import TrainSettings, train_arm

    _train_arm_run(setup, tmp_path, 4)
    _spoil_state(tmp_path / "checkpoint-4")
    older = str(tmp_path / "checkpoint-2")
    with pytest.raises(ValueError) as raised:
        _train_arm_run(setup, tmp_path, 4, resume_from_checkpoint=str(tmp_path / "checkpoint-4"))
    message = str(raised.value)
    assert f"{tmp_path / 'checkpoint-4'} cannot be resumed from: no readable trainer_state.json" in message
    assert f"resume_from_checkpoint={older!r}" in message
    assert (tmp_path / "checkpoint-4").is_dir()
    processor, model, features = setup
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(
        ValueError, match="no checkpoint-N folder: checkpoints are saved every TrainSettings.save_steps"
    ):
        train_arm(copy.deepcopy(model), processor, features, TrainSettings(max_steps=1), empty, progress=False,
                  resume_from_checkpoint=True)  # fmt: skip


def test_the_rotation_keeps_a_complete_checkpoint_beside_one_cut_short(setup, tmp_path, monkeypatch):
    """Resumed from checkpoint-2 beside a cut-short checkpoint-8 with `save_total_limit=1`: the Trainer's rotation,
    ordering by step number (where the folders' mtimes lie within a second: fast saves, a file system with coarse or
    fake mtimes), kept checkpoint-8 as the newest and deleted checkpoint-2 and each checkpoint it saved: killed
    then, nothing was left to resume from. Now cut-short folders are neither counted nor deleted."""
    import shutil

    import transformers.trainer_utils
    from transformers import TrainerCallback

    _train_arm_run(setup, tmp_path, 2)
    shutil.copytree(tmp_path / "checkpoint-2", tmp_path / "checkpoint-8")
    _spoil_state(tmp_path / "checkpoint-8")
    order = transformers.trainer_utils.sort_checkpoints

    def by_step(output_dir, checkpoint_prefix="checkpoint", use_mtime=False, best_model_checkpoint=None):
        return order(output_dir, checkpoint_prefix, False, best_model_checkpoint)

    monkeypatch.setattr(transformers.trainer_utils, "sort_checkpoints", by_step)

    class KilledAfterSave(TrainerCallback):
        def on_save(self, args, state, control, **kwargs):
            if state.global_step == 4:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _train_arm_run(setup, tmp_path, 8, save_steps=1, save_total_limit=1, callbacks=[KilledAfterSave()],
                       resume_from_checkpoint=str(tmp_path / "checkpoint-2"))  # fmt: skip
    assert sorted(p.name for p in tmp_path.glob("checkpoint-*")) == ["checkpoint-4", "checkpoint-8"]
    assert (tmp_path / "checkpoint-4" / "trainer_state.json").is_file()


def test_the_trainers_own_resume_from_the_last_checkpoint_skips_one_cut_short(setup, tmp_path):
    """`DriveCodeTrainer.train(resume_from_checkpoint=True)` took the parent's `get_last_checkpoint` (the highest
    checkpoint-N, whole or not): a FileNotFoundError on the cut-short folder's trainer_state.json."""
    processor, model, features = setup
    collator = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)

    def run(out, resume=None):
        args = _args(out, max_steps=4, per_device_train_batch_size=2, learning_rate=1e-2, save_strategy="steps",
                     save_steps=2)  # fmt: skip
        trainer = DriveCodeTrainer(
            model=copy.deepcopy(model), args=args, train_dataset=features, data_collator=collator
        )
        trainer.remove_callback(PrinterCallback)
        trainer.train(resume_from_checkpoint=resume)
        return trainer.model.state_dict()

    whole = run(tmp_path / "whole")
    run(tmp_path / "cut")
    _spoil_state(tmp_path / "cut" / "checkpoint-4")
    with pytest.warns(
        UserWarning, match=r"DriveCodeTrainer.train: skipping .*checkpoint-4, cut short while saving"
    ):
        resumed = run(tmp_path / "cut", resume=True)
    assert all(torch.equal(value, resumed[key]) for key, value in whole.items())
    assert (tmp_path / "cut" / "checkpoint-4").is_dir()
