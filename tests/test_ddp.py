"""Two CPU processes (gloo) under torchrun: `drivecode train`'s replicas must stay in sync, and the evaluation's
loss parts must add up to `eval_loss` however the distributed sampler pads the last batch."""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _torchrun(*args: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={_free_port()}",
            "--master_addr=127.0.0.1", "--no-python", sys.executable, *args]  # fmt: skip


# What every worker below starts with (`_worker_script`): its imports, the run's folder and pad token id (its
# arguments), one thread, and the features the test wrote.
_WORKER_PREAMBLE = """
import json, sys, warnings
import datasets
import torch
from transformers import TrainerCallback, TrainingArguments
from drivecode_hf import DriveCodeForCausalLM
from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator
from drivecode_hf.training.trainer import DriveCodeTrainer

folder, pad_token_id = sys.argv[1], int(sys.argv[2])
torch.set_num_threads(1)
features = json.loads(open(f"{folder}/features.json").read())
"""


def _worker_script(folder: Path, worker_source: str) -> Path:
    """`worker_source` after `_WORKER_PREAMBLE`, written to `folder / "worker.py"`."""
    worker = folder / "worker.py"
    worker.write_text(textwrap.dedent(_WORKER_PREAMBLE) + textwrap.dedent(worker_source))
    return worker


def _assert_same_gradients(got: list, expected: list, what) -> None:
    """A worker's gradients (flat lists, None for a parameter the loss does not use) equal `expected`'s."""
    import torch
    from _helpers_subprocess import CROSS_PROCESS_TOLERANCE

    assert [g is None for g in got] == [e is None for e in expected], what
    for k, (g, e) in enumerate(zip(got, expected)):
        if e is not None:
            torch.testing.assert_close(
                torch.tensor(g), e.flatten(), **CROSS_PROCESS_TOLERANCE, msg=f"{what}: {k}"
            )


def _tiny_run(
    tmp_path: Path,
    worker_source: str,
    no_numbers: tuple[int, ...],
    import_tests: bool = False,
    must_succeed: bool = True,
    save_processor: bool = False,
) -> tuple[list, int]:
    """Six samples of unlike lengths (those in `no_numbers` without number targets), a tiny drivecode model saved to
    `tmp_path / "model"` (`save_processor`: with its processor) and their features in `features.json`;
    `worker_source` run there by 2 processes (`import_tests`: with this folder on its path), which must exit with 0
    (unless `must_succeed` is False). Returns `(features, pad_token_id)`."""
    from drivecode_hf.training.experiment import (
        ModelSize,
        build_model,
        build_processor,
        build_tokenizer,
        encode_samples,
    )

    def sample(i: int) -> dict:
        answer = f"Speed: {20.2 + i:.2f} m/s." + f" Steering: {0.3 * i - 0.5:.2f} degrees." * (i % 3)
        if i in no_numbers:
            answer = "The car keeps its lane. It stays calm."
        question = f"Speed history: {20.0 + i:.2f}, {20.1 + i:.2f} m/s. Predict."
        return {"conversations": [{"from": "human", "value": question}, {"from": "gpt", "value": answer}]}

    samples = [sample(i) for i in range(6)]
    processor = build_processor(build_tokenizer(samples, vocab_size=300), "drivecode", samples)
    size = ModelSize(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64)
    build_model(processor, "drivecode", size, seed=0).save_pretrained(tmp_path / "model")
    if save_processor:
        processor.save_pretrained(tmp_path / "model")
    features = encode_samples(processor, samples)
    (tmp_path / "features.json").write_text(json.dumps(features))
    worker = _worker_script(tmp_path, worker_source)
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    if import_tests:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    pad_token_id = processor.tokenizer.pad_token_id
    proc = subprocess.run(
        _torchrun(str(worker), str(tmp_path), str(pad_token_id)),
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0 or not must_succeed, proc.stdout[-3000:] + proc.stderr[-3000:]
    return features, pad_token_id


def test_two_process_ddp_replicas_stay_in_sync(tmp_path: Path):
    pytest.importorskip("highway_env", reason="the sim extra (highway-env) generates the training data")
    from drivecode_hf.data import generate_dataset

    data = tmp_path / "data"
    generate_dataset(data, n_episodes=2, steps_per_episode=10, seed=3, test_fraction=0.5, progress=False)
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    cmd = _torchrun(
        "-m", "drivecode_hf.cli", "train", "--data", str(data), "--output", str(out),
        "--max-steps", "3", "--batch-size", "2", "--hidden-size", "32", "--layers", "1", "--heads", "2",
        "--intermediate-size", "64", "--vocab-size", "300", "--write-param-digest",
    )  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reports = [
        dict(kv.split("=") for kv in (out / f"param_digest_rank{r}.txt").read_text().split()) for r in (0, 1)
    ]
    assert [r["world_size"] for r in reports] == ["2", "2"]
    assert reports[0]["initial"] == reports[1]["initial"]  # same initialisation on both ranks
    assert reports[0]["final"] != reports[0]["initial"]  # training moved the weights
    assert reports[0]["final"] == reports[1]["final"], "the two DDP replicas diverged"
    # Rank 0 saved a complete folder holding the synced weights.
    from drivecode_hf import DriveCodeForCausalLM
    from drivecode_hf.cli import _param_digest

    assert _param_digest(DriveCodeForCausalLM.from_pretrained(out)) == reports[0]["final"]
    # The logged parts add up to the logged loss (number_loss_weight 1): each process's part is its share of the
    # global mean, and they were logged unsummed, at ~1/world_size of the loss.
    from drivecode_hf.cli import TRAIN_RECORD

    logged = [e for e in json.loads((out / TRAIN_RECORD).read_text())["log_history"] if "lm_loss" in e]
    assert logged
    for entry in logged:
        assert entry["lm_loss"] + entry["number_loss"] == pytest.approx(entry["loss"], rel=1e-3), entry


_EVAL_WORKER = """
width = max(len(f["input_ids"]) for f in features)
args = TrainingArguments(output_dir=f"{folder}/out", per_device_eval_batch_size=2, report_to="none", use_cpu=True,
                         remove_unused_columns=False, disable_tqdm=True, save_strategy="no")
trainer = DriveCodeTrainer(model=DriveCodeForCausalLM.from_pretrained(f"{folder}/model"), args=args,
                           data_collator=DriveCodeDataCollator(pad_token_id=pad_token_id))
assert trainer.args.world_size == 2
metrics = {n: trainer.evaluate(features[:n]) for n in (5, 6)}


def rows(n):
    yield from features[:n]


# (name, eval set, collator's pad_to_multiple_of: a stream is dispatched by process 0, in batches of one width)
sets = [("dataset 6", datasets.Dataset.from_list(features[:6]), None),
        ("dataset 5", datasets.Dataset.from_list(features[:5]), None),
        ("dataset 5 again", datasets.Dataset.from_list(features[:5]), None),
        ("stream 6", datasets.IterableDataset.from_generator(rows, gen_kwargs={"n": 6}), width),
        ("stream 5", datasets.IterableDataset.from_generator(rows, gen_kwargs={"n": 5}), width)]
for name, data, multiple in sets:
    trainer.data_collator = DriveCodeDataCollator(pad_token_id=pad_token_id, pad_to_multiple_of=multiple)
    if name != "dataset 5 again":  # (it warns once per trainer: here once per set, but for the repeat)
        trainer._warned_eval_weighting = False
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        metrics[name] = trainer.evaluate(data)
    metrics[name]["warned"] = [str(w.message) for w in caught if "not what one process gives" in str(w.message)]
# split_batches: each process evaluates its half of each batch of 2 rows (its mean counted twice, no row left out)
split = TrainingArguments(output_dir=f"{folder}/out", per_device_eval_batch_size=2, report_to="none", use_cpu=True,
                          remove_unused_columns=False, disable_tqdm=True, save_strategy="no",
                          accelerator_config={"split_batches": True})
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    metrics["split 6"] = DriveCodeTrainer(model=trainer.model, args=split,
                                          data_collator=DriveCodeDataCollator(pad_token_id=pad_token_id)).evaluate(
        datasets.Dataset.from_list(features[:6]))
metrics["split 6"]["warned"] = [str(w.message) for w in caught if "not what one process gives" in str(w.message)]
with open(f"{folder}/metrics_rank{trainer.args.process_index}.json", "w") as f:
    json.dump(metrics, f)
torch.distributed.barrier()
# Last (it stops process 0, and process 1 with it): a stream padded batch by batch, which process 0 cannot join.
trainer.data_collator = DriveCodeDataCollator(pad_token_id=pad_token_id)
try:
    trainer.evaluate(datasets.IterableDataset.from_generator(rows, gen_kwargs={"n": 6}))
except ValueError as err:
    with open(f"{folder}/error_rank{trainer.args.process_index}.txt", "w") as f:
        f.write(str(err))
    raise
"""


def test_two_process_eval_loss_parts_add_up_with_a_padded_last_batch(tmp_path: Path):
    """2 processes x batch 2 on 5 and 6 samples: the distributed sampler pads the last batch with repeated samples,
    whose copies the parent drops from `eval_loss` (`gather_for_metrics`); the parts must drop the same ones.

    6 samples: rank 1's whole last batch is repeats, so the 2-process evaluation averages the single process's
    batches and must give its numbers. 5 samples: rank 0's last batch is [4, 0] (sample 0 repeated inside it) and
    counts once, rank 1's [1, 2] not at all: the parent's `eval_loss` is then not the single process's either, and
    the parts are checked against that weighting, computed here batch by batch.

    And where the 2-process eval loss is not one process's on the same rows (that padded batch; a stream's last rows
    dispatched in smaller batches, which left row 5 out), a warning says so, once, naming the remedy; a stream that
    process 0 cannot dispatch (batches of unlike widths) stops with the remedies, as in training. With
    `split_batches=True` (each process evaluates its half of each batch) the warning says so, not that rows were
    left out.
    """
    import torch
    from _helpers_subprocess import CROSS_PROCESS_TOLERANCE
    from transformers import TrainingArguments

    from drivecode_hf import DriveCodeForCausalLM
    from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator
    from drivecode_hf.training.trainer import DriveCodeTrainer

    # unlike lengths; sample 3 has no number targets
    features, pad_token_id = _tiny_run(tmp_path, _EVAL_WORKER, no_numbers=(3,), must_succeed=False)
    # A stream of batches padded each to its own width stops process 0 with the remedies (it raised accelerate's
    # error, which names dispatch_batches=False and split_batches=True, not the padding).
    error = (tmp_path / "error_rank0.txt").read_text()
    assert error.startswith("DriveCodeTrainer: evaluating, the eval batches that process 0 reads"), error
    assert "pad_to_multiple_of=N" in error and "or evaluate a datasets.Dataset" in error, error
    keys = ("eval_loss", "eval_lm_loss", "eval_number_loss")
    ranks = [json.loads((tmp_path / f"metrics_rank{r}.json").read_text()) for r in (0, 1)]
    for n in ("5", "6"):  # every process holds the same gathered means
        assert [ranks[0][n][k] for k in keys] == [ranks[1][n][k] for k in keys], n

    model = DriveCodeForCausalLM.from_pretrained(tmp_path / "model").eval()
    weight = model.config.number_loss_weight
    collator = DriveCodeDataCollator(pad_token_id=pad_token_id)
    for n, metrics in ranks[0].items():
        assert metrics["eval_lm_loss"] + weight * metrics["eval_number_loss"] == pytest.approx(
            metrics["eval_loss"], rel=1e-6, abs=1e-7
        ), n
    args = TrainingArguments(output_dir=str(tmp_path / "single"), per_device_eval_batch_size=2, report_to="none",
                             use_cpu=True, remove_unused_columns=False, disable_tqdm=True, save_strategy="no")  # fmt: skip
    single = DriveCodeTrainer(model=model, args=args, data_collator=collator).evaluate(features[:6])
    got = torch.tensor([ranks[0]["6"][k] for k in keys], dtype=torch.float64)
    torch.testing.assert_close(
        got, torch.tensor([single[k] for k in keys], dtype=torch.float64), **CROSS_PROCESS_TOLERANCE
    )

    def batch_means(rows: list[int]) -> torch.Tensor:
        with torch.no_grad():
            out = model(**collator([features[i] for i in rows]))
        return torch.stack([out.loss, out.lm_loss, out.number_loss]).double()

    # The 2-process batches of 5 samples that the parent keeps, and how many copies of each (eval_batch_size, and
    # one for the padded [4, 0]: the remainder 5 % (2 * 2)).
    expected = (2 * batch_means([0, 1]) + 2 * batch_means([2, 3]) + batch_means([4, 0])) / 5
    got = torch.tensor([ranks[0]["5"][k] for k in keys], dtype=torch.float64)
    torch.testing.assert_close(got, expected, **CROSS_PROCESS_TOLERANCE)

    # Where the 2-process eval loss is one process's on the same rows, and where it is not: a warning says so (on
    # process 0), naming the batches and the remedy. 6 rows of a datasets.Dataset: one process's batches. 5: its
    # last batch [4, 0]. A stream of 6, padded to one width and dispatched by process 0: its last 2 rows go out as
    # batches of 1 row, each counted twice and row 5's copies dropped (it gave the loss without row 5, silently).
    # A stream of 5: its last row alone, counted once, as one process counts it.
    tolerance = dict(rel=1e-5, abs=1e-6)
    for name, n, exact in (("dataset 6", 6, True), ("dataset 5", 5, False), ("stream 6", 6, False),
                           ("stream 5", 5, True)):  # fmt: skip
        reference = DriveCodeTrainer(model=model, args=args, data_collator=collator).evaluate(features[:n])
        metrics = ranks[0][name]
        same = all(metrics[k] == pytest.approx(reference[k], **tolerance) for k in keys)
        assert same == exact, (name, metrics, reference)
        assert bool(metrics["warned"]) == (not exact), (name, metrics["warned"])
        assert ranks[1][name]["warned"] == [], name  # (process 0 warns)
    warned = ranks[0]["stream 6"]["warned"][0]
    assert (
        "batches of [1] rows (1 of its rows left out)" in warned and "map-style datasets.Dataset" in warned
    ), warned
    warned = ranks[0]["dataset 5"]["warned"][0]
    assert "batches of [2] rows (1 repeated rows (padding) counted)" in warned, warned
    assert ranks[0]["dataset 5 again"]["warned"] == []  # (once)
    # split_batches=True: batches of 1 row per process, each counted twice; the warning said "2 of its rows left out".
    warned = ranks[0]["split 6"]["warned"]
    assert len(warned) == 1 and "batches of [1, 1] rows (split_batches=True: each batch split" in warned[0], (
        warned
    )
    assert "left out" not in warned[0].split(". The parent")[0], warned


_GENERATION_WORKER = """
from drivecode_hf.models.drivecode.processing_drivecode import DriveCodeProcessor
from drivecode_hf.training import experiment
from test_ddp import answering_from_references

samples = json.loads(open(f"{folder}/samples.json").read())
answered = []  # (this process's samples answered, at each evaluation)
real = experiment.answer_samples
experiment.answer_samples = lambda m, p, s, **k: answered.append(len(s)) or real(m, p, s, **k)
processor = DriveCodeProcessor.from_pretrained(f"{folder}/model")
args = TrainingArguments(output_dir=f"{folder}/out", per_device_eval_batch_size=2, report_to="none", use_cpu=True,
                         remove_unused_columns=False, disable_tqdm=True, save_strategy="no")
results = {}
for batch in (2, 8):  # 3 generation batches of 5 samples: 1 on process 0, 2 on process 1; 1 batch: process 1's
    trainer = DriveCodeTrainer(model=DriveCodeForCausalLM.from_pretrained(f"{folder}/model"), args=args,
                               data_collator=DriveCodeDataCollator(pad_token_id=pad_token_id), processor=processor,
                               generation_samples=samples, generation_kwargs={"batch_size": batch, "max_new_tokens": 8})
    assert trainer.args.world_size == 2
    results[f"generated {batch}"] = trainer.evaluate(features[:4])
    with answering_from_references(samples):  # (answers that parse: scored against the targets, in order)
        results[f"references {batch}"] = trainer.evaluate(features[:4])
results["answered"] = answered
with open(f"{folder}/generation_rank{trainer.args.process_index}.json", "w") as f:
    json.dump(results, f)
torch.distributed.barrier()
torch.distributed.destroy_process_group()
"""


def answering_from_references(samples: list):
    """`generate_answers` patched to answer each question with its sample's reference answer (numbers that parse,
    a metric that depends on which target each answer is scored against)."""
    from unittest import mock

    from drivecode_hf.training import experiment

    answers = {s["conversations"][0]["value"]: s["conversations"][1]["value"] for s in samples}

    def generate(model, processor, questions, **kwargs):
        texts = [answers[q["conversations"][-1]["value"]] for q in questions]
        return experiment.GenerationResult(
            texts, [len(t) for t in texts], 0.0, len(texts), [True] * len(texts)
        )

    return mock.patch.object(experiment, "generate_answers", generate)


def test_two_process_generation_metrics_are_one_process_s_on_every_process(tmp_path: Path):
    """The paper's metrics at each evaluation (`generation_samples`) under DDP: each process answered every sample
    (twice the work) and scored its own answers, never synchronised, so processes whose kernels answer differently
    (a GPU's non-deterministic ones) returned other metrics, and `metric_for_best_model` could load different best
    checkpoints. Now each process answers its share of whole generation batches, and every process scores the
    answers gathered in the samples' order: one process's metrics, on every process. With one generation batch,
    process 1 answers all and process 0 none."""
    from _helpers_subprocess import CROSS_PROCESS_TOLERANCE
    from transformers import TrainingArguments

    from drivecode_hf import DriveCodeForCausalLM
    from drivecode_hf.models.drivecode.processing_drivecode import DriveCodeProcessor
    from drivecode_hf.training.trainer import DriveCodeTrainer

    def sample(i: int) -> dict:
        speed = 20.0 + i
        return {
            "conversations": [
                {"from": "human", "value": f"Speed history: {speed:.2f}, {speed + 0.1:.2f} m/s. Predict."},
                {
                    "from": "gpt",
                    "value": f"Speed: {speed + 0.2 * i:.2f} m/s. Steering: {0.3 * i:.2f} degrees.",
                },
            ],
            "targets": {"speed": speed + 0.5, "steer": 0.3 * i - 0.5 * i * i, "waypoints": [[1.0, 0.0]] * 6},
        }

    samples = [sample(i) for i in range(5)]
    (tmp_path / "samples.json").write_text(json.dumps(samples))
    _tiny_run(tmp_path, _GENERATION_WORKER, no_numbers=(), import_tests=True, save_processor=True)
    ranks = [json.loads((tmp_path / f"generation_rank{r}.json").read_text()) for r in (0, 1)]
    # Each process answered its share only (before: all 5, at each of the 4 evaluations).
    assert ranks[0]["answered"] == [2, 2, 0, 0] and ranks[1]["answered"] == [3, 3, 5, 5], ranks

    model = DriveCodeForCausalLM.from_pretrained(tmp_path / "model")
    processor = DriveCodeProcessor.from_pretrained(tmp_path / "model")
    args = TrainingArguments(output_dir=str(tmp_path / "single"), report_to="none", use_cpu=True, disable_tqdm=True,
                             save_strategy="no")  # fmt: skip
    for batch in (2, 8):
        single = DriveCodeTrainer(model=model, args=args, processor=processor, generation_samples=samples,
                                  generation_kwargs={"batch_size": batch, "max_new_tokens": 8})  # fmt: skip
        for name, answering in (
            ("generated", contextlib.nullcontext),
            ("references", answering_from_references),
        ):
            with answering(samples):
                expected = single.generation_metrics()
            if name == "references":
                assert math.isfinite(expected["eval_speed_rmse"]), expected
            for rank in ranks:
                got = rank[f"{name} {batch}"]
                assert got.keys() >= expected.keys(), (name, batch)
                for key, value in expected.items():  # (NaN: a field no answer gave)
                    assert (math.isnan(got[key]) and math.isnan(value)) or got[key] == pytest.approx(
                        value, rel=CROSS_PROCESS_TOLERANCE["rtol"], abs=CROSS_PROCESS_TOLERANCE["atol"]
                    ), (name, batch, key)
            # every process returns the same metrics (all of them: eval_loss too, but the timings)
            same = [{k: v for k, v in r[f"{name} {batch}"].items() if not k.endswith(("_runtime", "_second",
                     "_time"))} for r in ranks]  # fmt: skip
            assert json.dumps(same[0], sort_keys=True) == json.dumps(same[1], sort_keys=True), (name, batch)


_GRAD_WORKER = """
from test_ddp import lm_loss_func

grads = {}


class Grads(TrainerCallback):
    def on_pre_optimizer_step(self, args, state, control, model=None, **kwargs):
        grads[run] = [None if p.grad is None else p.grad.flatten().tolist() for p in model.parameters()]


# (name, rows in sampler order, per-device batch, accumulation, compute_loss_func)
runs = [("joint", [0, 3, 2, 5], 1, 2, None), ("custom", [0, 1, 2, 3], 2, 1, lm_loss_func)]
for run, rows, batch, accumulation, loss_func in runs:
    args = TrainingArguments(output_dir=f"{folder}/out", per_device_train_batch_size=batch,
                             gradient_accumulation_steps=accumulation, max_steps=1, learning_rate=0.0,
                             max_grad_norm=0.0, train_sampling_strategy="sequential", report_to="none", use_cpu=True,
                             remove_unused_columns=False, disable_tqdm=True, save_strategy="no")
    trainer = DriveCodeTrainer(model=DriveCodeForCausalLM.from_pretrained(f"{folder}/model"), args=args,
                               data_collator=DriveCodeDataCollator(pad_token_id=pad_token_id),
                               train_dataset=[features[i] for i in rows], compute_loss_func=loss_func,
                               callbacks=[Grads()])
    assert trainer.args.world_size == 2
    trainer.train()
if trainer.args.process_index == 0:
    with open(f"{folder}/grads.json", "w") as f:
        json.dump(grads, f)
torch.distributed.barrier()
torch.distributed.destroy_process_group()
"""


def lm_loss_func(outputs, labels, num_items_in_batch=None):
    """A user's `compute_loss_func`: the summed next-token cross-entropy over the window's label tokens."""
    import torch

    logits = outputs.logits[:, :-1].float()
    total = torch.nn.functional.cross_entropy(
        logits.reshape(-1, logits.shape[-1]), labels[:, 1:].reshape(-1), ignore_index=-100, reduction="sum"
    )
    return total / num_items_in_batch


def test_two_process_gradients_equal_one_process_on_the_global_batch(tmp_path: Path):
    """One step of 2 processes gives the gradient of one process on the whole global batch: the joint loss with
    accumulation 2 and a window in which rank 1 has no number targets (rows 3 and 5), and a user's
    `compute_loss_func`, which the parent scales by the world size (it was scaled twice: 2x the gradient)."""

    from drivecode_hf import DriveCodeForCausalLM
    from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator

    # rows 3 and 5 have no number targets
    features, pad_token_id = _tiny_run(tmp_path, _GRAD_WORKER, no_numbers=(3, 5), import_tests=True)
    got = json.loads((tmp_path / "grads.json").read_text())

    collator = DriveCodeDataCollator(pad_token_id=pad_token_id)
    for run, rows in (("joint", [0, 3, 2, 5]), ("custom", [0, 1, 2, 3])):
        model = DriveCodeForCausalLM.from_pretrained(tmp_path / "model").train()
        batch = collator([features[i] for i in rows])
        if run == "joint":
            loss = model(**batch).loss  # the whole global batch at once
        else:
            labels = batch.pop("labels")
            loss = lm_loss_func(model(**batch), labels, (labels[:, 1:] != -100).sum())
        loss.backward()
        expected = [p.grad for p in model.parameters()]
        _assert_same_gradients(got[run], expected, run)
        assert any(g is not None for g in got[run]), run


_DISPATCH_WORKER = """
width = max(len(f["input_ids"]) for f in features)
grads = {}


class Grads(TrainerCallback):
    def on_pre_optimizer_step(self, args, state, control, model=None, **kwargs):
        grads.setdefault(run, []).append([None if p.grad is None else p.grad.flatten().tolist()
                                          for p in model.parameters()])


def rows(shards):
    for shard in shards:
        yield from (features[i] for i in shard)


# (name, shards, per-device batch, accumulation, max_steps, accelerator_config, pad_to_multiple_of). One shard:
# process 0 reads the batches and dispatches them (accelerate's default for an IterableDataset); with split_batches
# it splits each batch of 2 rows between the processes, and joins a last batch of 1 row with rows of the first
# ("split short": of unlike widths, which stops every process there). "unpadded" stops process 0, last.
split = {"accelerator_config": {"split_batches": True}}
runs = [("dispatched", [[0, 3, 2, 5]], 1, 2, 1, {}, width),
        ("uneven", [[0, 1, 2], [3, 4]], 1, 3, 2, {"accelerator_config": {"dispatch_batches": False}}, None),
        ("split", [[0, 3, 2, 5]], 2, 2, 1, split, None),
        ("split short", [[0, 3, 2, 5, 4]], 2, 3, 1, split, None),
        ("unpadded", [[0, 3, 2, 5]], 1, 2, 1, {}, None)]
for run, shards, batch, accumulation, steps, config, multiple in runs:
    stream = datasets.IterableDataset.from_generator(rows, gen_kwargs={"shards": shards})
    args = TrainingArguments(output_dir=f"{folder}/out", per_device_train_batch_size=batch,
                             gradient_accumulation_steps=accumulation, max_steps=steps, learning_rate=0.0,
                             max_grad_norm=0.0, report_to="none", use_cpu=True, remove_unused_columns=False,
                             disable_tqdm=True, save_strategy="no", **config)
    collator = DriveCodeDataCollator(pad_token_id=pad_token_id, pad_to_multiple_of=multiple)
    trainer = DriveCodeTrainer(model=DriveCodeForCausalLM.from_pretrained(f"{folder}/model"), args=args,
                               data_collator=collator, train_dataset=stream, callbacks=[Grads()])
    assert trainer.args.world_size == 2
    if run == "unpadded":
        if trainer.args.process_index == 0:
            with open(f"{folder}/grads.json", "w") as f:
                json.dump(grads, f)
        try:
            trainer.train()  # (process 1 waits for process 0's batches until torchrun stops it)
        except ValueError as err:
            with open(f"{folder}/error_rank{trainer.args.process_index}.txt", "w") as f:
                f.write(str(err))
            raise
    if run == "split short":
        try:
            trainer.train()
        except ValueError as err:  # (on every process: each joins the last batch with the first batch's rows)
            with open(f"{folder}/error_split_rank{trainer.args.process_index}.txt", "w") as f:
                f.write(str(err))
        continue
    trainer.train()
    assert trainer.state.global_step == steps
"""


def test_two_process_streamed_data_dispatched_by_process_0(tmp_path: Path):
    """A streamed dataset under DDP, read by process 0 and dispatched (accelerate's default for it): batches padded
    to one width (`pad_to_multiple_of` at least the longest row) train to the gradient of one process on the whole
    global batch (accumulation 2; rows 3 and 5 without number targets); batches of unlike widths, which process 0
    cannot concatenate, stop it with an error naming the remedies (it raised accelerate's, which names
    `dispatch_batches=False` and `split_batches=True`, neither the padding). And with each process reading its own
    shard, a window of 3 micro-batches on one process and 2 on the other (the streams' last) trains as one batch of
    the 5, at every epoch (accumulation 3, 2 steps). With `split_batches=True` (process 0 splits each batch of 2
    rows) batches of unlike widths train to one process's gradient; a last batch of 1 row, joined with the first
    batch's rows, stops every process with the remedies for that split (they described the dispatch of one batch per
    process)."""

    from drivecode_hf import DriveCodeForCausalLM
    from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator

    # rows 3 and 5 have no number targets
    features, pad_token_id = _tiny_run(tmp_path, _DISPATCH_WORKER, no_numbers=(3, 5), must_succeed=False)
    error = (tmp_path / "error_rank0.txt").read_text()
    assert "optimiser step 0" in error and "Sizes of tensors must match" in error, error
    assert "pad_to_multiple_of=N" in error and "'dispatch_batches': False" in error, error
    # With split_batches only a last batch the processes cannot share is joined (with the first batch's rows): the
    # error said that process 0 concatenates one batch per process, which it does not there.
    for rank in (0, 1):
        error = (tmp_path / f"error_split_rank{rank}.txt").read_text()
        assert "optimiser step 0" in error and "split_batches=True, process 0 reads each batch" in error, (
            error
        )
        assert (
            "pad_to_multiple_of=N" in error and "'split_batches': True, 'dispatch_batches': False" in error
        ), error
    got = json.loads((tmp_path / "grads.json").read_text())
    assert [len(got[run]) for run in ("dispatched", "uneven", "split")] == [1, 2, 1], {
        k: len(v) for k, v in got.items()
    }

    collator = DriveCodeDataCollator(pad_token_id=pad_token_id)
    for run, rows in (("dispatched", [0, 3, 2, 5]), ("uneven", [0, 1, 2, 3, 4]), ("split", [0, 3, 2, 5])):
        model = DriveCodeForCausalLM.from_pretrained(tmp_path / "model").train()
        model(**collator([features[i] for i in rows])).loss.backward()  # the whole global batch at once
        expected = [p.grad for p in model.parameters()]
        for step, grads in enumerate(got[run]):
            _assert_same_gradients(grads, expected, f"{run} {step}")


_STREAM_WORKER = """


def rows(shards):
    for shard in shards:
        yield from (features[i] for i in shard)


results = {}
for name, shards in (("equal", [[0, 1], [2, 3]]), ("unequal", [[0, 1, 2], [3]])):
    # Two shards: accelerate gives each process its own (`datasets.IterableDataset.shard`, dispatch_batches=False).
    stream = datasets.IterableDataset.from_generator(rows, gen_kwargs={"shards": shards})
    args = TrainingArguments(output_dir=f"{folder}/out", per_device_train_batch_size=1, max_steps=3,
                             accelerator_config={"dispatch_batches": False}, report_to="none", use_cpu=True,
                             remove_unused_columns=False, disable_tqdm=True, save_strategy="no")
    trainer = DriveCodeTrainer(model=DriveCodeForCausalLM.from_pretrained(f"{folder}/model"), args=args,
                               data_collator=DriveCodeDataCollator(pad_token_id=pad_token_id), train_dataset=stream)
    try:
        trainer.train()
        results[name] = trainer.state.global_step
    except ValueError as err:
        results[name] = str(err)
with open(f"{folder}/stream_rank{trainer.args.process_index}.json", "w") as f:
    json.dump(results, f)
torch.distributed.barrier()
torch.distributed.destroy_process_group()
"""


def test_two_process_streams_of_unequal_lengths_are_refused_at_the_first_uneven_window(tmp_path: Path):
    """A streamed dataset whose shards accelerate splits between the processes: with unequal shards, process 1 ran
    out first and went on with empty windows and epochs of its own, its collectives out of step with process 0's
    (it trained on, or with an epoch-end log paired with the loss counts' gather: counts of 1e14, then a crash).
    Now both processes stop at the first window one of them has no batch for; equal shards train."""
    from drivecode_hf.training.experiment import (
        ModelSize,
        build_model,
        build_processor,
        build_tokenizer,
        encode_samples,
    )

    samples = [
        {"conversations": [{"from": "human", "value": f"Speed {20.0 + i:.2f} m/s. Predict."},
                           {"from": "gpt", "value": f"Speed: {20.2 + i:.2f} m/s."}]}
        for i in range(4)
    ]  # fmt: skip
    processor = build_processor(build_tokenizer(samples, vocab_size=300), "drivecode", samples)
    size = ModelSize(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64)
    build_model(processor, "drivecode", size, seed=0).save_pretrained(tmp_path / "model")
    (tmp_path / "features.json").write_text(json.dumps(encode_samples(processor, samples)))
    worker = _worker_script(tmp_path, _STREAM_WORKER)
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    proc = subprocess.run(
        _torchrun(str(worker), str(tmp_path), str(processor.tokenizer.pad_token_id)),
        env=env,
        capture_output=True,
        text=True,
        timeout=240,  # (a hang fails here)
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for rank in (0, 1):
        results = json.loads((tmp_path / f"stream_rank{rank}.json").read_text())
        assert results["equal"] == 3, results
        assert isinstance(results["unequal"], str), results
        assert "optimiser step 1" in results["unequal"] and "[1, 0] micro-batches" in results["unequal"], (
            results
        )
        # (the dispatch it suggests needs batches of one width: it names the padding that gives them)
        assert "pad_to_multiple_of=N" in results["unequal"], results
