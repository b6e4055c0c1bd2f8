"""The `drivecode` command behaves like one: fast help, --version, defaults shown, one-line errors with exit 2,
output folders checked before any work, and `train` integrated with the Trainer (checkpoints, resume, eval,
loss parts, a model card)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers_data import write_speed_dataset
from _helpers_runs import as_killed as _as_killed
from _helpers_runs import comparable_record, folder_files, saved_files

from drivecode_hf.cli import main

TINY = ["--hidden-size", "32", "--layers", "1", "--heads", "2", "--intermediate-size", "64", "--vocab-size", "300",
        "--batch-size", "4"]  # fmt: skip
TINY_SHAPE = [option for option in TINY if option not in ("--vocab-size", "300")]  # (beside --tokenizer)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return write_speed_dataset(tmp_path_factory.mktemp("cli") / "data", n_train=12, n_test=4)


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def test_help_imports_neither_torch_nor_transformers():
    code = (
        "import sys, drivecode_hf_cli\n"
        "try:\n    drivecode_hf_cli.main(['train', '--help'])\nexcept SystemExit as e:\n    code = e.code\n"
        "print(code, sorted(m for m in ('torch', 'transformers', 'drivecode_hf', 'datasets') if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip().splitlines()[-1] == "0 []", proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "--max-steps" in proc.stdout and "(default: 500)" in proc.stdout  # defaults are shown


def test_a_refused_output_folder_is_reported_before_torch_is_imported(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    code = (
        "import sys, drivecode_hf_cli\n"
        f"rc = drivecode_hf_cli.main(['data', '--output', {str(tmp_path)!r}])\n"
        "print(rc, sorted(m for m in ('torch', 'transformers', 'numpy') if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip().splitlines()[-1] == "2 []", proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "notes.txt" in proc.stderr and "Traceback" not in proc.stderr


def test_resume_of_a_finished_run_is_refused_before_torch_is_imported(trained, data_dir, tmp_path):
    # Before, the launcher's check skipped `--resume`: a finished run was refused only once the command had imported
    # torch and taken the lock (under a launcher, in every process it started).
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume"]
    code = (
        "import sys, drivecode_hf_cli\n"
        f"rc = drivecode_hf_cli.main({argv!r})\n"
        "print(rc, sorted(m for m in ('torch', 'transformers', 'numpy') if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip().splitlines()[-1] == "2 []", proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"the run in {run} is finished (4 steps;" in proc.stderr and "Traceback" not in proc.stderr


def test_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert (
        capsys.readouterr().out.strip().startswith(f"drivecode_hf {version('drivecode_hf')} (transformers ")
    )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "--checkpoint", "/nonexistent", "--data", "."], "no such model folder: /nonexistent"),
        (["eval", "--checkpoint", ".", "--data", "."], "is not a model folder (no config.json)"),
        (["train", "--data", "/nonexistent", "--output", "x"], "no such folder: /nonexistent"),
        (["data", "--output", "x", "--episodes", "0"], "--episodes: must be >= 1, got 0"),
        (["data", "--output", "x", "--seed", "-1"], "--seed: must be >= 0, got -1"),
        (["train", "--data", ".", "--output", "x", "--seed", "-1"], "--seed: must be >= 0, got -1"),
        (["demo", "--seed", "-2"], "--seed: must be >= 0, got -2"),
        (["data", "--output", "x", "--test-fraction", "1.5"], "must be in [0, 1), got 1.5"),
        (["data", "--output", "x", "--copy-fraction", "1.5"], "--copy-fraction: must be in [0, 1], got 1.5"),
        (["train", "--data", ".", "--output", "x", "--lr", "nan"], "must be a finite number > 0"),
    ],
)
def test_bad_arguments_and_paths_exit_2_with_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert message in _error_line(capsys)


@pytest.mark.parametrize("cut", ["question only", "question after the answer"])
def test_train_refuses_a_row_ending_with_an_unanswered_question(tmp_path, cut, capsys):
    # Before, the row was trained on as nothing (its question unlabelled; a question-only row gave no label at all)
    # and the run succeeded without a word.
    from _helpers_data import speed_sample

    rows = [speed_sample(i, "train") for i in range(4)]
    turns = rows[2]["conversations"]
    rows[2]["conversations"] = (
        turns[:1] if cut == "question only" else [*turns, {"from": "human", "value": "Why?"}]
    )
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "train.json").write_text(json.dumps(rows))
    assert main(["train", "--data", str(tmp_path / "data"), "--output", str(tmp_path / "run"), *TINY]) == 2
    assert "train row 2 (id='highway-s0-e00002-t0000') ends with a human turn that no answer" in _error_line(
        capsys
    )
    assert not (tmp_path / "run" / "config.json").exists()


def test_train_checks_the_folder_a_dotted_output_names(data_dir, tmp_path, monkeypatch, capsys):
    # Before, `--output mine/new/..` passed the check (`mine/new` does not exist) and the run was saved into
    # mine, replacing its config.json, with a stray `new` folder left there.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "config.json").write_text('{"my": 1}')
    assert main(["train", "--data", str(data_dir), "--output", "mine/new/..", *TINY]) == 2
    assert "--output mine/new/.. already holds files this command did not write (config.json)" in _error_line(
        capsys
    )
    assert os.listdir(tmp_path / "mine") == ["config.json"]


def test_eval_probe_must_not_be_negative(trained, data_dir, capsys):
    with pytest.raises(SystemExit) as info:
        main(["eval", "--checkpoint", str(trained), "--data", str(data_dir), "--probe", "-3"])
    assert info.value.code == 2 and "--probe: must be >= 0, got -3" in _error_line(capsys)


def test_eval_refuses_a_device_this_machine_lacks_in_one_line(trained, data_dir, monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["eval", "--checkpoint", str(trained), "--data", str(data_dir), "--device", "cuda"]) == 2
    assert "drivecode eval: error: --device 'cuda': CUDA is not available" in _error_line(capsys)


def test_train_refuses_a_logger_that_is_not_installed(data_dir, tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a)
    )
    argv = ["train", "--data", str(data_dir), "--output", str(tmp_path / "run"), "--report-to", "wandb"]
    assert main(argv) == 2
    assert "--report-to wandb: wandb is not installed (pip install wandb)" in _error_line(capsys)
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_help_shows_defaults_of_zero(capsys):
    with pytest.raises(SystemExit):
        main(["data", "--help"])
    out = capsys.readouterr().out
    entries = re.split(r"\n  (?=-)", out[out.index("options:") :])  # one per option, its help text included
    for option in ("--seed", "--lead-fraction", "--perturb-fraction", "--copy-fraction"):
        (entry,) = [e for e in entries if e.startswith(f"{option} ")]
        assert re.search(r"\(default: 0(\.0)?\)", entry), entry


def test_data_refuses_a_foreign_folder_before_simulating(tmp_path, capsys):
    (tmp_path / "train.json").write_text("my own notes")
    assert main(["data", "--output", str(tmp_path), "--episodes", "1", "--steps", "1"]) == 2
    line = _error_line(capsys)
    assert line.startswith("drivecode data: error:") and "train.json" in line and "--overwrite" in line
    assert (tmp_path / "train.json").read_text() == "my own notes"


def test_data_writes_interventions_into_the_dataset_and_its_meta(tmp_path):
    pytest.importorskip("highway_env")
    out = tmp_path / "iv"
    argv = ["data", "--output", str(out), "--episodes", "2", "--steps", "8", "--scenarios", "highway"]
    assert main([*argv, "--perturb-fraction", "1", "--copy-fraction", "0.5"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["settings"]["interventions"]["copy_fraction"] == 0.5
    assert meta["settings"]["interventions"]["perturb_fraction"] == 1.0
    origins = meta["counts"]["situations"]["origin"]
    assert origins.get("pushed copy", 0) > 0 and origins.get("recovery", 0) > 0, origins


def test_data_says_what_split_it_made_where_it_is_not_the_fraction_asked(tmp_path, capsys):
    # Before, 4 episodes and --test-fraction 0.2 gave half of them to test (one per scenario), without a word.
    pytest.importorskip("highway_env")
    argv = [
        "data",
        "--output",
        str(tmp_path / "d"),
        "--episodes",
        "4",
        "--steps",
        "2",
        "--test-fraction",
        "0.2",
    ]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert "(2 train / 2 test episodes)" in out
    assert (
        "drivecode data: note: --test-fraction 0.2 gave 2 of 4 episodes (50%) to test (highway 1 of 2, merge 1 "
        "of 2)"
        in err
        and "a scenario of two or more episodes gets at least one (highway, merge)" in err
    )
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())["counts"]
    assert len(meta["test_episodes"]) == 2 and len(meta["train_episodes"]) == 2  # (the rule itself unchanged)
    # A split as asked says nothing more.
    argv = [
        "data",
        "--output",
        str(tmp_path / "e"),
        "--episodes",
        "10",
        "--steps",
        "1",
        "--scenarios",
        "highway",
    ]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert "(8 train / 2 test episodes)" in out and "note:" not in err


def test_eval_on_an_empty_split_fails_clearly(data_dir, tmp_path, capsys):
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "config.json").write_text("{}")
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "test.json").write_text("[]")
    assert main(["eval", "--checkpoint", str(tmp_path / "model"), "--data", str(folder)]) == 2
    line = _error_line(capsys)
    assert "--split test of" in line and "holds no samples" in line
    assert (
        main(["eval", "--checkpoint", str(tmp_path / "model"), "--data", str(data_dir), "--split", "val"])
        == 2
    )
    assert "no split 'val' in this `drivecode data` folder (meta.json lists ['test.json', 'train.json'])" in (
        _error_line(capsys)
    )


@pytest.fixture(scope="module")
def trained(data_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    argv = ["train", "--data", str(data_dir), "--output", str(out), "--max-steps", "4", "--save-steps", "2",
            "--eval-steps", "2", "--eval-samples", "2", *TINY]  # fmt: skip
    assert main(argv) == 0
    return out


def test_train_logs_loss_parts_and_evaluates_with_the_papers_metrics(trained):
    record = json.loads((trained / "drivecode_train.json").read_text())
    assert record["status"] == "complete"
    log = record["log_history"]
    train_logs = [e for e in log if "loss" in e]
    assert train_logs and all({"lm_loss", "number_loss"} <= set(e) for e in train_logs)
    weight = json.loads((trained / "config.json").read_text()).get("number_loss_weight", 1.0)
    for e in train_logs:  # the parts add up to the loss the Trainer logged (same steps averaged)
        assert e["lm_loss"] + weight * e["number_loss"] == pytest.approx(e["loss"], rel=1e-3)
    evals = [e for e in log if "eval_loss" in e]
    assert [e["step"] for e in evals] == [2, 4]
    for e in evals:
        assert {"eval_lm_loss", "eval_number_loss", "eval_parse_failures", "eval_n"} <= set(e)
        assert e["eval_n"] == 2


def test_resume_skips_a_checkpoint_cut_short_and_refuses_another_run(trained, data_dir, tmp_path, capsys):
    import shutil

    from safetensors.torch import load_file

    full = load_file(trained / "model.safetensors")
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    # Interrupted while saving step 4: the Trainer writes trainer_state.json last.
    (_as_killed(run, after=4) / "trainer" / "checkpoint-4" / "trainer_state.json").unlink()
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--max-steps", "4", "--save-steps", "2",
            "--eval-steps", "2", "--eval-samples", "2", "--resume", *TINY]  # fmt: skip
    assert main([*argv, "--arm", "text"]) == 2
    assert "--resume: --arm text differs from the run in" in _error_line(capsys)
    assert main([*argv, "--hidden-size", "64"]) == 2
    assert "--hidden-size 64 differs from the run in" in _error_line(capsys)
    other = write_speed_dataset(tmp_path / "other", n_train=11, n_test=4)  # one train row fewer
    assert main([*argv[:2], str(other), *argv[3:]]) == 2
    line = _error_line(capsys)
    assert "is not the data the run in" in line and "train.json differs" in line
    assert main(argv) == 0
    assert (
        "checkpoint-4 was cut short (no readable trainer_state.json): left it as it is, going on from checkpoint-2"
        in capsys.readouterr().out
    )
    resumed = load_file(run / "model.safetensors")
    assert all((full[k] == resumed[k]).all() for k in full)  # resumed from checkpoint-2, as far as before


def test_resume_goes_on_from_before_a_checkpoint_whose_weights_were_cut_short(
    trained, data_dir, tmp_path, capsys
):
    # Before, only a missing trainer_state.json counted as cut short: a checkpoint-4 whose model.safetensors lost its
    # second half (written back after its trainer_state.json: a machine lost before the disk had it all) stopped
    # --resume with safetensors' "incomplete metadata, file not fully covered".
    import shutil

    from safetensors.torch import load_file

    full = load_file(trained / "model.safetensors")
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    weights = _as_killed(run, after=4) / "trainer" / "checkpoint-4" / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume"]
    assert main(argv) == 0
    assert (
        f"checkpoint-4 was cut short (model.safetensors is cut short ({len(data) // 2} bytes of the {len(data)} its "
        "header lists)): left it as it is, going on from checkpoint-2" in capsys.readouterr().out
    )
    resumed = load_file(run / "model.safetensors")
    assert all((full[k] == resumed[k]).all() for k in full)


def test_resume_reads_only_the_split_files_of_the_data_folder(trained, data_dir, tmp_path, capsys):
    # Before, every top-level JSON file of --data was hashed into the record: a user's notes.json put beside the
    # split files afterwards (which training never reads) refused the resume as "its split files differ".
    import shutil

    run, data = tmp_path / "run", tmp_path / "data"
    shutil.copytree(trained, run)
    shutil.copytree(data_dir, data)
    _as_killed(run, after=2)
    (data / "notes.json").write_text('{"mine": true}')
    argv = ["train", "--data", str(data), "--output", str(run), "--resume"]
    assert main(argv) == 0
    assert json.loads((run / "drivecode_train.json").read_text())["status"] == "complete"


def test_resume_names_the_split_file_that_differs(tmp_path):
    # A folder of LLaVA split files (no meta.json): each `<split>.json` is the data; the error names the one.
    from drivecode_hf.cli import _data_differences, _data_digest

    folder = tmp_path / "llava"
    folder.mkdir()
    for split in ("train", "test"):
        (folder / f"{split}.json").write_text("[]")
    before = _data_digest(folder)
    assert sorted(before) == ["test.json", "train.json"]
    (folder / "test.json").unlink()
    (folder / "val.json").write_text("[]")
    assert _data_differences(str(folder), before, _data_digest(folder)) == [
        "test.json is gone",
        "val.json is new",
    ]


def test_resume_from_inside_the_run_folder(trained, data_dir, tmp_path, monkeypatch, capsys):
    # `cd runs/x && drivecode train --data D --output . --resume`. Before, it was refused as "--overwrite" into the
    # current folder, though --overwrite was not given; and a run into `.` failed once its save had replaced the
    # folder (the record and card were then written into the deleted one).
    import shutil

    from safetensors.torch import load_file

    full = load_file(trained / "model.safetensors")
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    _as_killed(run, after=2)
    monkeypatch.chdir(run)
    assert main(["train", "--data", str(data_dir), "--output", ".", "--resume"]) == 0
    assert f"note: {run} was replaced by a new folder" in capsys.readouterr().out
    monkeypatch.chdir(run)  # (the new folder)
    resumed = load_file(run / "model.safetensors")
    assert all((full[k] == resumed[k]).all() for k in full)
    assert json.loads((run / "drivecode_train.json").read_text())["status"] == "complete"
    # A real --overwrite there stays refused: it would replace the current folder, whatever it holds.
    assert main(["train", "--data", str(data_dir), "--output", ".", "--overwrite", *TINY]) == 2
    assert "contains the current folder; refusing --overwrite there" in _error_line(capsys)


def test_resume_saves_and_evaluates_at_the_intervals_given_again(trained, data_dir, tmp_path):
    # Before, the Trainer restored save_steps and eval_steps from the checkpoint's trainer_state.json: the run record
    # said --save-steps 1 --eval-steps 1, and the run went on saving and evaluating every 2 steps.
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    _as_killed(run, after=2)  # (saved every 2)
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume", "--max-steps", "5", "--save-steps",
            "1", "--eval-steps", "1", "--save-total-limit", "3"]  # fmt: skip
    assert main(argv) == 0
    record = json.loads((run / "drivecode_train.json").read_text())
    assert record["args"]["save_steps"] == 1
    assert sorted(p.name for p in (run / "trainer").glob("checkpoint-*")) == [
        f"checkpoint-{n}" for n in (3, 4, 5)
    ]
    assert [e["step"] for e in record["log_history"] if "eval_loss" in e] == [2, 3, 4, 5]


def test_a_run_a_killed_save_left_aside_is_named_not_orphaned(trained, data_dir, tmp_path, capsys):
    # The final save moves the run folder aside (`.NAME.old-*`), renames the new one in, then moves the run's
    # record and checkpoints over. Killed in between, the run lay hidden: `--resume` said "not the output of an
    # earlier `drivecode train`", and a new run started from scratch beside it.
    import shutil

    run = tmp_path / "run"
    aside = tmp_path / ".run.old-abcd1234"
    shutil.copytree(trained, aside)
    argv = ["train", "--data", str(data_dir), "--output", str(run)]
    assert main([*argv, "--resume"]) == 2
    line = _error_line(capsys)
    assert (
        f"a save killed midway left the run that was there in {aside} (it holds drivecode_train.json and"
        in line
    )
    run.mkdir()  # killed while moving the entries: the new model files are there, the record is not yet
    shutil.copy(trained / "config.json", run)
    assert main([*argv, "--max-steps", "1", *TINY]) == 2
    assert "a save killed midway left the run" in _error_line(capsys)
    from drivecode_hf.cli import build_parser, precheck

    assert precheck(build_parser().parse_args(argv)) == 2  # (the launcher's check, before torch is imported)
    assert "a save killed midway left the run" in _error_line(capsys)
    assert (aside / "drivecode_train.json").is_file()


def test_resume_refuses_a_max_steps_below_the_checkpoints_step(trained, data_dir, tmp_path, capsys):
    # Before, `--resume --max-steps 2` from checkpoint-4 trained nothing and saved the 4-step model with a record
    # and a model card that said 2 steps.
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    record = (_as_killed(run, after=4) / "drivecode_train.json").read_text()  # killed in its final save
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume", "--max-steps", "2"]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert (
        "--max-steps 2 is below the step" in line
        and "checkpoint-4" in line
        and "(global_step 4 in its" in line
    )
    assert (run / "drivecode_train.json").read_text() == record


def test_resume_of_a_run_killed_in_its_final_save_trains_no_step_past_max_steps(trained, data_dir, tmp_path,
                                                                                 capsys):  # fmt: skip
    # Killed after its checkpoint-4 (--max-steps 4) was complete, before the model, card and a complete record were
    # saved. Before, `--resume` went on from checkpoint-4 in the middle of an epoch (3 steps an epoch), where the
    # Trainer trains a step before it checks whether to stop: it trained a step 5 (and saved a checkpoint-5), and
    # saved that model with a record and card that said 4 steps.
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    checkpoints = folder_files(_as_killed(run, after=4) / "trainer")
    killed = folder_files(run)
    (tmp_path / "zero3.json").write_text('{"zero_optimization": {"stage": 3}}')
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume"]
    assert (
        main([*argv, "--deepspeed", str(tmp_path / "zero3.json")]) == 2
    )  # (its checkpoint may hold no model)
    assert (
        f"--resume: {run / 'trainer' / 'checkpoint-4'} has reached --max-steps 4, and with --deepspeed "
        in _error_line(capsys)
    )
    assert folder_files(run) == killed
    assert main(argv) == 0
    assert folder_files(run / "trainer") == checkpoints  # no step trained, nothing saved there
    # What the run would have left had it not been killed: the same model, processor, code and card, bit for bit,
    # and the same record (its log history the checkpoint's, without the Trainer's closing timing entry).
    assert saved_files(run) == saved_files(trained)
    record = json.loads((run / "drivecode_train.json").read_text())
    assert record["status"] == "complete" and record["args"]["max_steps"] == 4
    assert max(e["step"] for e in record["log_history"]) == 4
    assert comparable_record(run) == comparable_record(trained)
    assert "--resume: checkpoint-4 has reached --max-steps 4: saving its model, with no step trained" in (
        capsys.readouterr().out
    )


def test_resume_refuses_a_finished_run_it_would_not_take_further(trained, data_dir, tmp_path, capsys):
    # Before, `--resume` on a finished run went on from its last checkpoint: from checkpoint-4 it trained a step 5
    # past --max-steps 4, from checkpoint-2 (checkpoint-4 deleted) it trained steps 3-4 again, and either way it
    # replaced the finished model, card and record, the record and card with this call's --lr 0.5 (which the
    # restored optimiser did not use), with no --overwrite.
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    files = {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume"]
    from drivecode_hf.cli import build_parser, precheck

    for extra in ([], ["--lr", "0.5"], ["--max-steps", "4"], ["--max-steps", "3"], ["--overwrite"]):
        steps = extra[1] if extra[:1] == ["--max-steps"] else "4"
        refusal = (
            f"--resume: the run in {run} is finished (4 steps; status complete in drivecode_train.json): "
            f"--max-steps {steps} leaves nothing to resume; give --max-steps above 4 to go on from it, or pass "
            "--overwrite without --resume to train it again from scratch"
        )
        assert main([*argv, *extra]) == 2
        line = _error_line(capsys)
        assert {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()} == files
        assert refusal in line
        # The launcher's check, before torch is imported (before, only the command refused it, under the lock).
        assert precheck(build_parser().parse_args([*argv, *extra]), [*argv, *extra]) == 2
        assert refusal in _error_line(capsys)
    shutil.rmtree(run / "trainer" / "checkpoint-4")  # (a finished run's last checkpoint deleted by hand)
    files = {p: b for p, b in files.items() if "checkpoint-4" not in p.parts}
    assert main(argv) == 2 and "is finished (4 steps;" in _error_line(capsys)
    assert {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()} == files
    # With a larger --max-steps it goes on (from checkpoint-2, the last one left).
    assert (
        precheck(build_parser().parse_args([*argv, "--max-steps", "5"]), [*argv, "--max-steps", "5"]) is None
    )
    assert capsys.readouterr().out == ""  # (the command says which options it takes from the record, once)
    assert main([*argv, "--max-steps", "5"]) == 0
    record = json.loads((run / "drivecode_train.json").read_text())
    assert record["status"] == "complete" and record["args"]["max_steps"] == 5
    assert [e["step"] for e in record["log_history"] if "loss" in e] == [1, 2, 3, 4, 5]


def test_a_run_extended_by_resume_records_the_schedule_each_span_of_steps_followed(
    trained, data_dir, tmp_path
):
    # Steps 1-4 decayed on the 4-step cosine, steps 5-6 on the 6-step one; the record and card said only "6 steps".
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    assert main(["train", "--data", str(data_dir), "--output", str(run), "--resume", "--max-steps", "6"]) == 0
    record = json.loads((run / "drivecode_train.json").read_text())
    spans = [{"from_step": 0, "max_steps": 4}, {"from_step": 4, "max_steps": 6}]
    assert record["schedules"] == spans
    assert (
        "6 steps (steps 1-4 on the schedule of 4, 5-6 on that of 6: resumed with another --max-steps) of batch"
        in ((run / "README.md").read_text())
    )
    assert "schedules" not in json.loads((trained / "drivecode_train.json").read_text())  # (one schedule)
    # Killed after its checkpoint-6 and resumed again with the same --max-steps: the same spans.
    record.update(status="running")
    (run / "drivecode_train.json").write_text(json.dumps(record))
    assert main(["train", "--data", str(data_dir), "--output", str(run), "--resume"]) == 0
    assert json.loads((run / "drivecode_train.json").read_text())["schedules"] == spans


def test_eval_metrics_in_a_run_folder_are_moved_aside_by_the_run_that_replaces_its_model(trained, data_dir,
                                                                                          tmp_path, capsys):  # fmt: skip
    # Before, `drivecode eval --output RUN/metrics.json` followed by `drivecode train --output RUN --resume
    # --max-steps 5` (or a run with --overwrite) left metrics.json in the new folder, describing the old model.
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    evaluate = ["eval", "--checkpoint", str(run), "--data", str(data_dir), "--max-samples", "1", "--max-new-tokens",
                "4", "--output", str(run / "metrics.json")]  # fmt: skip
    assert main(evaluate) == 0
    measured = (run / "metrics.json").read_bytes()
    (run / "notes.json").write_text('{"mine": true}')  # (a user's file, not eval metrics: left as it is)
    capsys.readouterr()
    assert main(["train", "--data", str(data_dir), "--output", str(run), "--resume", "--max-steps", "5"]) == 0
    assert (
        f"note: {run / 'metrics.json'} (a `drivecode eval` output written before this run) describes the model this "
        "run replaces, not the one it saves: moved it to metrics.old-model.json" in capsys.readouterr().out
    )
    assert not (run / "metrics.json").exists() and (run / "metrics.old-model.json").read_bytes() == measured
    assert (run / "notes.json").read_text() == '{"mine": true}'
    assert main(evaluate) == 0
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--overwrite", "--max-steps", "1",
            "--save-steps", "0", "--eval-steps", "0", *TINY]  # fmt: skip
    assert main(argv) == 0
    assert sorted(p.name for p in run.glob("metrics*")) == [
        "metrics.old-model-2.json",
        "metrics.old-model.json",
    ]
    assert (run / "metrics.old-model.json").read_bytes() == measured


def test_resume_keeps_a_checkpoint_cut_short_and_the_rotation_keeps_a_complete_one(trained, data_dir, tmp_path,
                                                                                  monkeypatch, capsys):  # fmt: skip
    # A run extended to 8 steps was killed while saving step 8; it goes on from checkpoint-4, keeping one
    # checkpoint, and is killed again right after its next save (step 6). Before, the cut-short checkpoint-8 was
    # left there: the Trainer's rotation (by step number) kept it as the most recent and deleted the complete
    # checkpoint-4 and checkpoint-6, so that nothing was left to resume from. Then it was deleted (with any whole
    # weights in it); now it is left as it is, and the rotation counts the complete checkpoints only.
    import shutil

    import transformers.trainer
    from transformers import TrainerCallback

    import drivecode_hf.training.experiment as experiment
    from drivecode_hf.cli import _last_complete_checkpoint

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    shutil.copytree(run / "trainer" / "checkpoint-4", run / "trainer" / "checkpoint-8")
    (run / "trainer" / "checkpoint-8" / "trainer_state.json").unlink()
    record = json.loads(
        (run / "drivecode_train.json").read_text()
    )  # (the 4-step model stays: the save is at the end)
    extended = {**record, "status": "running", "args": {**record["args"], "max_steps": 8}}
    (run / "drivecode_train.json").write_text(json.dumps(extended))

    class KilledAfterSave(TrainerCallback):
        def on_save(self, args, state, control, **kwargs):
            raise KeyboardInterrupt

    real = experiment.train_arm
    monkeypatch.setattr(
        experiment, "train_arm", lambda *a, **kw: real(*a, **kw, callbacks=[KilledAfterSave()])
    )
    # The rotation orders by mtime, but by step number where the mtimes lie within a second (fast saves, a file
    # system with coarse or fake mtimes): here always by step number, so that the outcome does not hang on the clock.
    rotate = transformers.trainer.rotate_checkpoints
    monkeypatch.setattr(
        transformers.trainer, "rotate_checkpoints", lambda *a, **kw: rotate(*a, **{**kw, "use_mtime": False})
    )
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume", "--max-steps", "8",
            "--save-total-limit", "1"]  # fmt: skip
    assert main(argv) == 130
    cut = (run / "trainer" / "checkpoint-8", "no readable trainer_state.json")
    assert _last_complete_checkpoint(run / "trainer") == (run / "trainer" / "checkpoint-6", [cut])
    assert not (run / "trainer" / "checkpoint-4").exists()  # (rotated: one complete checkpoint kept)
    assert (
        "checkpoint-8 was cut short (no readable trainer_state.json): left it as it is, going on from checkpoint-4"
        in capsys.readouterr().out
    )


def test_eval_output_is_replaced_whole_or_not_at_all(trained, data_dir, tmp_path, file_size_limit, capsys):
    # Before, `--output` was rewritten in place: a write that failed part way (a full disk) left half a JSON where
    # the earlier metrics were, and the error ("File too large") named no file.
    metrics = tmp_path / "metrics.json"
    argv = ["eval", "--checkpoint", str(trained), "--data", str(data_dir), "--max-samples", "1",
            "--max-new-tokens", "4", "--output", str(metrics)]  # fmt: skip
    assert main(argv) == 0
    earlier = metrics.read_bytes()
    with file_size_limit(len(earlier) // 2):
        assert main(argv) == 2
    assert metrics.read_bytes() == earlier
    line = _error_line(capsys)
    assert f"cannot write {metrics}" in line and "File too large" in line
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no temporary file left beside it


def test_a_run_record_is_replaced_whole_or_not_at_all(trained, data_dir, tmp_path, file_size_limit):
    # Before, a failed rewrite of drivecode_train.json (its log history grows with the run) left it cut short: a
    # finished run that no longer read as one.
    import shutil

    from drivecode_hf.cli import _train_record, build_parser

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    earlier = (run / "drivecode_train.json").read_bytes()
    args = build_parser().parse_args(["train", "--data", str(data_dir), "--output", str(run)])
    with file_size_limit(len(earlier) // 2), pytest.raises(OSError) as failed:
        _train_record(run, args, "complete", log_history=json.loads(earlier)["log_history"])
    assert (run / "drivecode_train.json").read_bytes() == earlier
    assert f"cannot write {run / 'drivecode_train.json'}" in str(failed.value)


def test_eval_refuses_a_run_that_did_not_finish(trained, data_dir, tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    record = json.loads((run / "drivecode_train.json").read_text())
    (run / "drivecode_train.json").write_text(json.dumps({**record, "status": "running"}))
    assert main(["eval", "--checkpoint", str(run), "--data", str(data_dir), "--max-samples", "1"]) == 2
    assert "its `drivecode train` run has status 'running'" in _error_line(capsys)


def test_a_folder_without_its_chat_template_is_named(trained, data_dir, tmp_path, capsys):
    # Before: "DriveCodeProcessor: conversations need a chat template (set tokenizer.chat_template ...)", after the
    # model had loaded (eval) or the data had been read (train), naming neither the folder nor the file it lacks.
    import shutil

    from transformers import AutoTokenizer

    checkpoint = tmp_path / "checkpoint"
    shutil.copytree(trained, checkpoint, ignore=shutil.ignore_patterns("trainer"))
    (checkpoint / "chat_template.jinja").unlink()
    assert main(["eval", "--checkpoint", str(checkpoint), "--data", str(data_dir), "--max-samples", "1"]) == 2
    line = _error_line(capsys)
    assert f"--checkpoint {checkpoint}: no chat template" in line and "has no chat_template.jinja" in line
    # `drive` too (it had driven with the processor's error at the first prompt).
    argv = ["drive", "--checkpoint", str(checkpoint), "--output", str(tmp_path / "drive"), "--policies", "drivecode",
            "--scenario", "highway", "--episodes", "1", "--steps", "1", "--no-plots"]  # fmt: skip
    assert main(argv) == 2
    line = _error_line(capsys)
    assert f"{checkpoint}: no chat template" in line and "has no chat_template.jinja" in line
    assert not (tmp_path / "drive").exists()
    tokenizer = tmp_path / "tokenizer"
    AutoTokenizer.from_pretrained(trained).save_pretrained(tokenizer)
    (tokenizer / "chat_template.jinja").unlink()
    argv = [
        "train",
        "--data",
        str(data_dir),
        "--output",
        str(tmp_path / "run"),
        "--tokenizer",
        str(tokenizer),
        *TINY_SHAPE,
    ]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert f"--tokenizer {tokenizer}: no chat template" in line and "has no chat_template.jinja" in line


def test_eval_refuses_folders_that_are_not_drivecode_models(data_dir, tmp_path, capsys):
    from transformers import LlamaConfig, LlamaForCausalLM

    plain = tmp_path / "llama"
    LlamaForCausalLM(LlamaConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                 num_key_value_heads=2, vocab_size=64)).save_pretrained(plain)  # fmt: skip
    assert main(["eval", "--checkpoint", str(plain), "--data", str(data_dir)]) == 2
    assert "is not a DriveCode model folder: its config.json has model_type 'llama'" in _error_line(capsys)


def _eval_with_justifications(trained, data_dir, folder, justification_of) -> tuple[dict, int]:
    """`drivecode eval` on the test rows with `targets['justification']` of row k replaced by
    `justification_of(k, row's)`: (its metrics, the number of rows)."""
    rows = json.loads((data_dir / "test.json").read_text())
    rows = [
        {
            **r,
            "targets": {**r["targets"], "justification": justification_of(k, r["targets"]["justification"])},
        }
        for k, r in enumerate(rows)
    ]
    folder.mkdir()
    (folder / "test.json").write_text(json.dumps(rows))
    out = folder.parent / f"{folder.name}_metrics.json"
    argv = [
        "eval",
        "--checkpoint",
        str(trained),
        "--data",
        str(folder),
        "--max-new-tokens",
        "8",
        "--output",
        str(out),
    ]
    assert main(argv) == 0
    return json.loads(out.read_text()), len(rows)


def test_eval_scores_data_whose_targets_have_no_justification(trained, data_dir, tmp_path):
    # Loaders write null for targets a format lacks (OmniDrive paths have no justification).
    metrics, n = _eval_with_justifications(trained, data_dir, tmp_path / "paths", lambda k, j: None)
    assert metrics["text_metrics_n"] == 0 and "bleu4" not in metrics and metrics["n"] == n


def test_eval_leaves_out_justifications_without_a_word(trained, data_dir, tmp_path):
    # A reference of punctuation only ("...") is no reference: text_metrics refuses it, which had stopped eval after
    # every answer was made; the other samples' justifications are scored.
    metrics, n = _eval_with_justifications(
        trained, data_dir, tmp_path / "dots", lambda k, j: "..." if k == 0 else j
    )
    assert metrics["text_metrics_n"] == n - 1 and "bleu4" in metrics


def test_eval_says_which_device_and_dtype_it_ran_in(trained, data_dir, tmp_path, capsys):
    # Before, neither the metrics file nor the printed summary said so: a bfloat16 run's metrics (and its
    # ms_per_answer) read like a float32 run's.
    out = tmp_path / "metrics.json"
    argv = ["eval", "--checkpoint", str(trained), "--data", str(data_dir), "--max-samples", "1",
            "--max-new-tokens", "4", "--dtype", "bfloat16", "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    expected = {"device": "cpu", "dtype": "bfloat16", "number_path_dtype": "float32"}
    assert {k: json.loads(out.read_text())[k] for k in expected} == expected
    printed = capsys.readouterr().out
    assert '"device": "cpu"' in printed and '"dtype": "bfloat16"' in printed


def test_eval_answers_each_question_of_bddx_rows_that_asks_for_a_target(trained, tmp_path):
    from _helpers_data import BDDX_ROW

    folder = tmp_path / "bddx"  # the released label file as it is: loaded by its name
    folder.mkdir()
    (folder / "BDD_X_testing_label.json").write_text(
        json.dumps([{**BDDX_ROW, "id": f"{i}_3"} for i in range(3)])
    )
    out = tmp_path / "metrics.json"
    argv = ["eval", "--checkpoint", str(trained), "--data", str(folder), "--max-new-tokens", "8",
            "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    metrics = json.loads(out.read_text())
    # Three questions a row (action, why, speed and turning angle), each field read from its own answer.
    assert metrics["n"] == 3 and metrics["mean_decode_steps"] > 0
    for name in ("speed", "steer"):
        assert metrics["field_failures"][name] + metrics["field_evaluated"][name] == 3
    assert metrics["field_failures"]["accel"] == metrics["field_failures"]["waypoints"] == 0
    assert metrics["text_metrics_n"] == 3
    for reason in metrics["failure_reasons"].values():  # (a 4-step tiny model answers nothing readable)
        assert "(answer to turn" in reason and "accel" not in reason and "waypoints" not in reason


def test_eval_scores_omnidrive_scene_answers_as_text_unless_told_not_to(
    trained, tmp_path, capsys, monkeypatch
):
    folder = tmp_path / "omnidrive_json" / "path_data" / "text"
    folder.mkdir(parents=True)
    pt = "[PT, (1.00, 0.00), (2.00, 0.10), (3.00, 0.20), (4.00, 0.30), (5.00, 0.40), (6.00, 0.50)]"
    rows = [{"id": f"s{i}", "conversations": [
        {"from": "human", "value": "Describe the scene."}, {"from": "gpt", "value": "A junction with a truck ahead."},
        {"from": "human", "value": "Plan the ego trajectory."}, {"from": "gpt", "value": pt}]} for i in range(2)]  # fmt: skip
    (folder / "test.json").write_text(json.dumps(rows))
    out = tmp_path / "metrics.json"
    argv = ["eval", "--checkpoint", str(trained), "--data", str(folder), "--max-new-tokens", "4",
            "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    metrics = json.loads(out.read_text())
    assert metrics["answer_text_n"] == 2 and "answer_bleu4" in metrics and "answer_cider" in metrics
    assert '"answer_cider"' in capsys.readouterr().out  # (the printed summary shows them)
    assert metrics["field_failures"]["waypoints"] + metrics["field_evaluated"]["waypoints"] == 2
    assert main([*argv, "--no-text-answers"]) == 0
    metrics = json.loads(out.read_text())
    assert metrics["answer_text_n"] == 0 and "answer_bleu4" not in metrics
    # Without pycocoevalcap the questions scored as text are refused before any answer, unless skipped.
    import importlib.util

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "pycocoevalcap" else real_find_spec(name, *a),
    )
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "give no target" in line and "--no-text-answers" in line
    assert main([*argv, "--no-text-answers"]) == 0


def test_test_rows_the_evaluation_cannot_score_are_refused_before_training_or_answering(
    trained, data_dir, tmp_path, capsys
):
    # Before, a test row with 5 waypoints failed the evaluation at the end of training (before the final save:
    # the run was lost) and `eval` after generating every answer; `"targets": null` failed both with a TypeError.
    rows = json.loads((data_dir / "test.json").read_text())
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "train.json").write_text((data_dir / "train.json").read_text())
    bad = [dict(r) for r in rows]
    bad[1] = {**bad[1], "targets": {**bad[1]["targets"], "waypoints": bad[1]["targets"]["waypoints"][:5]}}
    (folder / "test.json").write_text(json.dumps(bad))
    out = tmp_path / "run"
    argv = [
        "train",
        "--data",
        str(folder),
        "--output",
        str(out),
        "--max-steps",
        "2",
        "--eval-samples",
        "2",
        *TINY,
    ]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "(test split, evaluated during training): sample 1 (id=" in line and "holds 5 points" in line
    assert not (out / "trainer").exists() or not any((out / "trainer").iterdir())
    assert main(["eval", "--checkpoint", str(trained), "--data", str(folder), "--max-samples", "2"]) == 2
    assert "(split test): sample 1" in _error_line(capsys)
    # Rows without targets are scored on no field.
    bad[1] = {**rows[1], "targets": None}
    (folder / "test.json").write_text(json.dumps(bad))
    metrics = tmp_path / "metrics.json"
    argv = ["eval", "--checkpoint", str(trained), "--data", str(folder), "--max-samples", "2",
            "--max-new-tokens", "8", "--output", str(metrics)]  # fmt: skip
    assert main(argv) == 0
    assert json.loads(metrics.read_text())["n"] == 2


def test_train_writes_a_valid_model_card(trained, data_dir):
    from _helpers_card import card_example_prompt
    from huggingface_hub import ModelCard

    from drivecode_hf.data import load_driving_dataset

    card = ModelCard.load(trained / "README.md")
    assert card.data.library_name == "transformers" and card.data.base_model is None  # trained from scratch
    assert "drivecode" in card.data.tags and "Measured during training at step 4" in card.text
    assert "null" not in str(card.data.to_dict())
    # The pipeline example asks the first held-out prompt of the training data, as valid Python.
    first_test_prompt = load_driving_dataset(data_dir)["test"][0]["conversations"][0]["value"]
    assert card_example_prompt(card.text) == first_test_prompt


def test_the_cards_example_prompt_is_the_one_the_model_was_trained_on():
    # Rendered data's prompts start with an `<image>` line. Before, such a prompt gave no example (the card fell
    # back to the generic highway prompt) for a VLM trained on the frames and for a text model trained on the text
    # alone; now the VLM's keeps its `<image>` (the card passes a frame) and the text model's is the text it read.
    from datasets import Dataset

    from drivecode_hf.cli import _example_prompt

    rows = Dataset.from_list([{"conversations": [{"from": "human", "value": "<image>\nSpeed: 3 m/s. Go?"},
                                                 {"from": "gpt", "value": "Speed: 4 m/s"}]}])  # fmt: skip
    assert _example_prompt(rows, images=True) == "<image>\nSpeed: 3 m/s. Go?"
    assert _example_prompt(rows) == "Speed: 3 m/s. Go?"
    assert _example_prompt(rows.select([])) is None


def test_resume_continues_to_the_same_weights(trained, data_dir, tmp_path, capsys):
    import shutil

    from safetensors.torch import load_file

    full = load_file(trained / "model.safetensors")
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    _as_killed(run, after=2)
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--max-steps", "4", "--save-steps", "2",
            "--eval-steps", "2", "--eval-samples", "2", "--resume", *TINY]  # fmt: skip
    assert main(argv) == 0
    resumed = load_file(run / "model.safetensors")
    assert all((full[k] == resumed[k]).all() for k in full)
    log = json.loads((run / "drivecode_train.json").read_text())["log_history"]
    # The history comes back from the checkpoint: had steps 1-2 been trained again they would appear twice.
    assert [e["step"] for e in log if "loss" in e] == [1, 2, 3, 4]


def test_resume_takes_the_runs_own_arguments_and_refuses_others(trained, data_dir, tmp_path, capsys):
    # `drivecode train --data D --output O --resume`, as documented: the options not given again come from the
    # run's record. Before, the defaults took over (--max-steps 500, --eval-samples 32) and the run went on silently.
    import shutil

    from safetensors.torch import load_file

    full = load_file(trained / "model.safetensors")
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    _as_killed(run, after=2)
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--resume"]
    assert main([*argv, "--layers", "2"]) == 2  # what builds the model must match
    assert "--resume: --layers 2 differs from the run in" in _error_line(capsys)
    # Before, --lr was taken, recorded and put in the model card, but the optimiser restored from the checkpoint kept
    # the run's learning rate (the weights came out the same as without it).
    assert main([*argv, "--lr", "0.5"]) == 2
    assert (
        f"--resume: --lr 0.5 differs from the run in {run} (0.002, drivecode_train.json), and would not be used"
        in _error_line(capsys)
    )
    # --seed too: resumed with another seed, the weights were those of neither seed's run (seen: unlike the run's).
    # --warmup-ratio too: the steps after the checkpoint followed the new ratio's schedule (from checkpoint-6 of an
    # 8-step run, --warmup-ratio 0.75 took steps 7-8 back up to the peak rate), the record naming it for all of them.
    for option, value, recorded in (
        ("--seed", "7", "0"),
        ("--batch-size", "3", "4"),
        ("--warmup-ratio", "0.5", "0.03"),
    ):
        assert main([*argv, option, value]) == 2
        assert f"--resume: {option} {value} differs from the run in {run} ({recorded}," in _error_line(capsys)
    assert main([*argv, "--threads", "1"]) == 0
    out = capsys.readouterr().out
    taken = out.split("--resume: as the run in")[1].splitlines()[0]
    assert "--max-steps 4" in taken and "--eval-samples 2" in taken and "--hidden-size 32" in taken
    resumed = load_file(run / "model.safetensors")
    assert all((full[k] == resumed[k]).all() for k in full)
    record = json.loads((run / "drivecode_train.json").read_text())
    assert record["args"]["max_steps"] == 4 and record["args"]["eval_samples"] == 2
    evals = [e for e in record["log_history"] if "eval_loss" in e]
    assert [e["step"] for e in evals] == [2, 4] and all(e["eval_n"] == 2 for e in evals)
    # Given again, an option that sets the run may change it: here the run is extended by two steps.
    assert main([*argv, "--max-steps", "6"]) == 0
    record = json.loads((run / "drivecode_train.json").read_text())
    assert (
        record["args"]["max_steps"] == 6
        and [e["step"] for e in record["log_history"] if "loss" in e][-1] == 6
    )


def test_resume_takes_its_arguments_from_the_record_read_under_the_lock(trained, data_dir, tmp_path, monkeypatch,
                                                                        capsys):  # fmt: skip
    # Before, `--resume` took the options not given from the record as read before the train lock: a run that
    # replaced the record meanwhile (here: its --eval-samples 1) was checked under the lock, but the values the
    # resumed run took and recorded were the replaced record's.
    import shutil

    import drivecode_hf.cli as cli

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    _as_killed(run, after=2)
    record = json.loads((run / "drivecode_train.json").read_text())
    real = cli._hold_train_lock

    def record_replaced_then_lock(out):
        replaced = {**record, "status": "running", "args": {**record["args"], "eval_samples": 1}}
        (run / "drivecode_train.json").write_text(json.dumps(replaced))
        real(out)

    monkeypatch.setattr(cli, "_hold_train_lock", record_replaced_then_lock)
    assert main(["train", "--data", str(data_dir), "--output", str(run), "--resume"]) == 0
    assert "--eval-samples 1" in capsys.readouterr().out
    assert json.loads((run / "drivecode_train.json").read_text())["args"]["eval_samples"] == 1


def test_resume_compares_a_tokenizer_folder_by_its_files_not_its_path(trained, data_dir, tmp_path, capsys):
    # Before, --tokenizer (and --base) folders were compared by path: the same folder moved was refused, and another
    # tokenizer saved at the same path went on silently.

    from transformers import AutoTokenizer

    tokenizer = tmp_path / "tokenizer"
    AutoTokenizer.from_pretrained(trained).save_pretrained(tokenizer)
    (tokenizer / "README.md").write_text("notes")  # (not what builds the tokenizer: may change)
    run = tmp_path / "run"
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--max-steps", "2", "--save-steps", "1",
            "--eval-steps", "0", "--tokenizer", str(tokenizer), *TINY_SHAPE]  # fmt: skip
    assert main(argv) == 0
    _as_killed(run, after=1)
    moved = tmp_path / "moved"
    tokenizer.rename(moved)
    resume = ["train", "--data", str(data_dir), "--output", str(run), "--resume"]
    assert main(resume) == 2  # the recorded path is gone
    line = _error_line(capsys)
    assert (
        f"--tokenizer {tokenizer} is not a folder; the run in" in line and "where that folder is now" in line
    )
    config = (moved / "tokenizer_config.json").read_text()
    (moved / "tokenizer_config.json").write_text(json.dumps({**json.loads(config), "model_max_length": 7}))
    (moved / "README.md").write_text("other notes")
    assert main([*resume, "--tokenizer", str(moved)]) == 2
    line = _error_line(capsys)
    assert (
        f"--tokenizer {moved} is not the folder the run in" in line
        and "(tokenizer_config.json differs," in line
    )
    (moved / "tokenizer_config.json").write_text(config)
    assert main([*resume, "--tokenizer", str(moved)]) == 0
    record = json.loads((run / "drivecode_train.json").read_text())
    assert (
        record["args"]["tokenizer"] == str(moved)
        and "tokenizer_config.json" in record["folder_sha256"]["tokenizer"]
    )


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--hidden-size", "32", "--heads", "3"], "--hidden-size 32 must be a multiple of --heads 3"),
        (["--hidden-size", "30", "--heads", "2"], "= 15 per head, which must be even"),
        (
            ["--tokenizer", "/nonexistent/tok"],
            "--tokenizer /nonexistent/tok: not a tokenizer folder or a reachable",
        ),
        (["--vocab-size", "1"], "vocab_size 1 is below 263, the 256 byte symbols and 7 special tokens"),
    ],
)
def test_train_names_a_bad_model_size_or_tokenizer_option(data_dir, tmp_path, options, message, capsys):
    # Before: a config validation traceback after the tokenizer was trained; a Hub repo-id error for --tokenizer.
    tiny = TINY_SHAPE if "--tokenizer" in options else TINY
    argv = ["train", "--data", str(data_dir), "--output", str(tmp_path / "run"), *tiny, *options]
    assert main(argv) == 2
    assert message in _error_line(capsys)


def test_train_refuses_options_it_cannot_use_before_any_work(data_dir, tmp_path, monkeypatch, capsys):
    # Before, each surfaced only once the data was encoded and the model built: a missing DeepSpeed (whatever the
    # config) as a PackageNotFoundError traceback, exit 1; a misspelt logger as the Trainer's error, naming no option;
    # a malformed --dataset-id after the last step, the model saved but not its card and complete record; --lora
    # without PEFT once the base was loaded.
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name in ("deepspeed", "peft") else real(name, *a),
    )
    (tmp_path / "zero2.json").write_text('{"zero_optimization": {"stage": 2}}')
    (tmp_path / "list.json").write_text("[]")
    refusals = [
        (
            ["--deepspeed", str(tmp_path / "zero2.json")],
            "zero2.json: DeepSpeed is not installed (pip install deepspeed)",
        ),
        (
            ["--deepspeed", str(tmp_path / "nope.json")],
            "nope.json: no such file; give a DeepSpeed JSON config",
        ),
        (
            ["--deepspeed", str(tmp_path / "list.json")],
            "list.json: a DeepSpeed config is a JSON object, got list",
        ),
        (["--report-to", "tensorbord"], "--report-to tensorbord: not a Trainer logger (known: "),
        (["--report-to", "none", "mlflow"], "--report-to none mlflow: none is given alone, not beside other"),
        (["--dataset-id", "my data!"], "--dataset-id my data!: not a Hub id (Repo id must use alphanumeric"),
        (["--lora", "2"], '--lora 2: PEFT is not installed (pip install "drivecode_hf[lora]")'),
    ]
    for options, message in refusals:
        argv = ["train", "--data", str(data_dir), "--output", str(tmp_path / "run"), *TINY, *options]
        assert main(argv) == 2
        assert message in _error_line(capsys)
        assert not (tmp_path / "run").exists()  # refused before anything was written


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--tokenizer", "{tok}"], "--tokenizer {tok} is for --base scratch; --base {llama} uses its own"),
        (
            ["--vocab-size", "500", "--layers", "8"],
            "--vocab-size 500, --layers 8: for --base scratch; --base {llama} brings its own tokenizer and model",
        ),
        (["--hidden-size", "128"], "--hidden-size 128: for --base scratch; --base {llama} brings its own"),
        (
            ["--base", "scratch", "--tokenizer", "{tok}", "--vocab-size", "300"],
            "--vocab-size 300 is the size of the tokenizer trained on the data; --tokenizer {tok} brings its own",
        ),
    ],
)
def test_train_refuses_options_a_pretrained_base_would_ignore(data_dir, tmp_path, options, message, capsys):
    # Before, --tokenizer, --vocab-size and the from-scratch shape options were ignored without a word with any
    # --base but scratch: the run trained and saved the base's tokenizer and shape (and recorded the options given).
    # (Given with its default value too: --hidden-size 128.) So was --vocab-size beside --tokenizer.
    from _helpers_processor import driving_tokenizer
    from transformers import LlamaConfig, LlamaForCausalLM

    tokenizer = driving_tokenizer()
    config = LlamaConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, pad_token_id=tokenizer.pad_token_id)  # fmt: skip
    LlamaForCausalLM(config).save_pretrained(tmp_path / "llama")
    tokenizer.save_pretrained(tmp_path / "llama")
    driving_tokenizer(400).save_pretrained(tmp_path / "tok")
    names = {"tok": tmp_path / "tok", "llama": tmp_path / "llama"}
    argv = ["train", "--data", str(data_dir), "--output", str(tmp_path / "run"), "--base", str(tmp_path / "llama"),
            *(option.format(**names) for option in options), "--max-steps", "1", "--batch-size", "4",
            "--eval-steps", "0", "--save-steps", "0"]  # fmt: skip
    assert main(argv) == 2
    assert message.format(**names) in _error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_a_finished_run_is_replaced_only_with_overwrite_and_a_running_one_never(data_dir, tmp_path, capsys):
    # Before, a second `train` into a finished run's folder deleted its checkpoints and record at the start (a
    # crash then left neither run usable), and one into a folder another `train` was writing deleted that run's
    # checkpoints while it wrote them.
    import fcntl

    from drivecode_hf.cli import TRAIN_LOCK

    out = tmp_path / "run"
    argv = ["train", "--data", str(data_dir), "--output", str(out), "--max-steps", "1", "--save-steps", "0",
            "--eval-steps", "0", *TINY]  # fmt: skip
    assert main(argv) == 0
    record = (out / "drivecode_train.json").read_text()
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "holds a finished `drivecode train` run (drivecode arm, 1 steps); pass --overwrite" in line
    assert "--resume" not in line  # (saved without checkpoints: there is nothing to go on from)
    from drivecode_hf.cli import build_parser, precheck

    assert precheck(build_parser().parse_args(argv)) == 2  # the launcher refuses it before importing torch
    assert "holds a finished" in _error_line(capsys)
    assert (out / "drivecode_train.json").read_text() == record
    with open(out / TRAIN_LOCK) as handle:  # another process writing the run
        fcntl.flock(handle, fcntl.LOCK_EX)
        assert main([*argv, "--overwrite"]) == 2
        assert "another `drivecode train` is writing there now" in _error_line(capsys)
    assert (out / "drivecode_train.json").read_text() == record
    assert main([*argv, "--overwrite"]) == 0


def test_a_run_that_finishes_while_another_starts_is_refused_not_replaced(trained, data_dir, tmp_path, monkeypatch,
                                                                          capsys):  # fmt: skip
    # Before, a second `train` read the record ("running": no --overwrite needed) well before it took the lock,
    # after its data loading and encoding; had the first run finished meanwhile, the second deleted its
    # checkpoints and replaced its model. Here the first run finishes just before the second takes the lock.
    import shutil

    import drivecode_hf.cli as cli

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    finished = (run / "drivecode_train.json").read_text()
    (run / "drivecode_train.json").write_text(json.dumps({**json.loads(finished), "status": "running"}))
    weights = (run / "model.safetensors").read_bytes()
    checkpoints = sorted(p.name for p in (run / "trainer").glob("checkpoint-*"))
    real = cli._hold_train_lock

    def first_run_ends_then_lock(out):
        (run / "drivecode_train.json").write_text(finished)
        real(out)

    monkeypatch.setattr(cli, "_hold_train_lock", first_run_ends_then_lock)
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--max-steps", "1", "--save-steps", "0",
            "--eval-steps", "0", *TINY]  # fmt: skip
    assert main(argv) == 2
    assert "holds a finished `drivecode train` run (drivecode arm, 4 steps); pass --overwrite" in _error_line(
        capsys
    )
    assert (run / "drivecode_train.json").read_text() == finished
    assert (run / "model.safetensors").read_bytes() == weights
    assert sorted(p.name for p in (run / "trainer").glob("checkpoint-*")) == checkpoints


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda text: text[: len(text) // 2], "drivecode_train.json cannot be read ("),  # a write cut short
        (lambda text: "", "drivecode_train.json cannot be read ("),
        (lambda text: "[]", "drivecode_train.json is not the record `drivecode train` writes"),
    ],
    ids=["cut-short", "empty", "not-an-object"],
)
def test_a_run_whose_record_cannot_be_read_is_replaced_only_with_overwrite(trained, data_dir, tmp_path, damage,
                                                                           message, capsys):  # fmt: skip
    # Before, an unreadable record counted as an interrupted run: a plain rerun deleted the checkpoints and the model
    # of what may have been a finished run.
    import shutil

    from drivecode_hf.cli import build_parser, precheck

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / "drivecode_train.json").write_text(damage((run / "drivecode_train.json").read_text()))
    weights = (run / "model.safetensors").read_bytes()
    checkpoints = sorted(p.name for p in (run / "trainer").glob("checkpoint-*"))
    argv = ["train", "--data", str(data_dir), "--output", str(run), "--max-steps", "1", "--save-steps", "0",
            "--eval-steps", "0", *TINY]  # fmt: skip
    refusals = [
        (lambda: main(argv), "pass --overwrite to replace the run"),
        (
            lambda: precheck(build_parser().parse_args(argv)),
            "pass --overwrite to replace the run",
        ),  # (the launcher's)
        (lambda: main([*argv, "--resume"]), "--resume needs the arguments"),
    ]
    for refused, what_to_do in refusals:
        assert refused() == 2
        line = _error_line(capsys)
        assert str(run / "drivecode_train.json") in line and message in line and what_to_do in line
    assert (run / "model.safetensors").read_bytes() == weights
    assert sorted(p.name for p in (run / "trainer").glob("checkpoint-*")) == checkpoints
    assert main([*argv, "--overwrite"]) == 0
    assert json.loads((run / "drivecode_train.json").read_text())["status"] == "complete"


def test_a_refused_train_leaves_no_folder_behind(data_dir, tmp_path, capsys):
    # The lock is taken before the record is read and the data loaded; a refusal, or data found unusable after it,
    # must not leave the folder it made for it.
    assert main(["train", "--data", str(data_dir), "--output", str(tmp_path / "new"), "--resume"]) == 2
    assert "not the output of an earlier `drivecode train`" in _error_line(capsys)
    assert not (tmp_path / "new").exists()
    no_train = write_speed_dataset(tmp_path / "no_train", n_train=0, n_test=2)
    assert main(["train", "--data", str(no_train), "--output", str(tmp_path / "new"), *TINY]) == 2
    assert "no training samples" in _error_line(capsys)
    assert not (tmp_path / "new").exists()
    # A folder that holds only such a lock (its run was killed before it wrote anything) is a train output.
    (tmp_path / "killed" / "trainer").mkdir(parents=True)
    (tmp_path / "killed" / "trainer" / ".drivecode_train.lock").touch()
    argv = ["train", "--data", str(data_dir), "--output", str(tmp_path / "killed"), "--max-steps", "1",
            "--save-steps", "0", "--eval-steps", "0", *TINY]  # fmt: skip
    assert main(argv) == 0


def test_train_refuses_foreign_output_and_resume_without_checkpoints(data_dir, tmp_path, capsys):
    (tmp_path / "config.json").write_text('{"mine": true}')
    assert main(["train", "--data", str(data_dir), "--output", str(tmp_path), *TINY]) == 2
    assert "config.json" in _error_line(capsys)
    assert (tmp_path / "config.json").read_text() == '{"mine": true}'
    assert main(["train", "--data", str(data_dir), "--output", str(tmp_path / "new"), "--resume"]) == 2
    assert "not the output of an earlier `drivecode train`" in _error_line(capsys)


def test_train_refuses_an_output_that_holds_its_data(data_dir, capsys):
    # Before, --output DATA --overwrite trained, then wrote the model card over the data folder's README.md.
    before = {p.name: p.read_bytes() for p in data_dir.iterdir() if p.is_file()}
    for output in (data_dir, data_dir.parent):
        assert main(["train", "--data", str(data_dir), "--output", str(output), "--overwrite", *TINY]) == 2
        assert f"--output {output} holds --data {data_dir}" in _error_line(capsys)
    assert {p.name: p.read_bytes() for p in data_dir.iterdir() if p.is_file()} == before


def test_a_missing_extra_is_one_line_and_eval_checks_before_answering(
    trained, data_dir, tmp_path, monkeypatch, capsys
):
    # Before, the simulator's ImportError was a traceback with exit 1, and `eval` found pycocoevalcap missing
    # only after it had generated every answer, writing nothing.
    import importlib.util

    import drivecode_hf.data.highway as highway
    import drivecode_hf.pretrained_base as pretrained_base

    def no_sim():
        raise ImportError(highway.SIM_EXTRA_HINT)

    monkeypatch.setattr(highway, "_import_sim", no_sim)
    assert main(["data", "--output", str(tmp_path / "d"), "--episodes", "1", "--steps", "2"]) == 2
    assert _error_line(capsys).endswith('highway-env is not installed: pip install "drivecode_hf[sim]"')

    real_find_spec = importlib.util.find_spec
    missing = set()
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name in missing else real_find_spec(name, *a)
    )
    monkeypatch.setattr(
        pretrained_base, "load_checkpoint", lambda *a: pytest.fail("loaded before the extras check")
    )
    argv = [
        "eval",
        "--checkpoint",
        str(trained),
        "--data",
        str(data_dir),
        "--output",
        str(tmp_path / "m.json"),
    ]
    missing.add("pycocoevalcap")
    assert main(argv) == 2
    assert (
        'justifications are scored with BLEU / CIDEr, which need pycocoevalcap: pip install "drivecode_hf[metrics]"'
        in (_error_line(capsys))
    )
    missing.clear()
    missing.add("highway_env")
    assert main([*argv, "--probe", "2"]) == 2
    assert _error_line(capsys).endswith(
        '--probe 2 drives highway-env scenes: pip install "drivecode_hf[sim]"'
    )
    assert not (tmp_path / "m.json").exists()


def test_an_import_error_without_an_install_hint_keeps_its_traceback(monkeypatch):
    # A broken install or version skew is no user mistake: only missing-package hints become one-line errors.
    import drivecode_hf.cli as cli

    def broken(args):
        raise ImportError("cannot import name 'Thing' from 'transformers'")

    monkeypatch.setattr(cli, "_cmd_data", broken)
    with pytest.raises(ImportError, match="cannot import name 'Thing'"):
        main(["data", "--output", "somewhere"])


def test_report_to_and_extra_args_do_not_collide():
    from drivecode_hf.training.experiment import TrainSettings

    args = TrainSettings(report_to=["none"], extra_args={"report_to": "none", "save_total_limit": 1})
    ta = args.training_arguments("/tmp/unused")
    assert ta.report_to == [] or ta.report_to == ["none"] or ta.report_to == "none"
    assert ta.save_total_limit == 1 and ta.save_strategy == "no" and ta.eval_strategy == "no"
    ta = TrainSettings(save_steps=5, eval_steps=3).training_arguments("/tmp/unused")
    assert (ta.save_strategy, ta.save_steps, ta.eval_strategy, ta.eval_steps) == ("steps", 5, "steps", 3)


def test_drive_takes_model_folders_by_name_and_keeps_the_arm_spelling():
    from drivecode_hf.cli import build_parser

    args = build_parser().parse_args(["drive", "--model", "dc=runs/dc", "--arm", "text=runs/text"])
    assert args.models == ["dc=runs/dc", "text=runs/text"]
    # In `train`, --arm is the number mode, not a folder.
    assert build_parser().parse_args(["train", "--data", ".", "--output", "o", "--arm", "xval"]).arm == "xval"


def test_demo_takes_training_seeds_closed_loop_episodes_and_resume(monkeypatch):
    import drivecode_hf.demo as demo

    seen = {}
    monkeypatch.setattr(
        demo,
        "run_demo",
        lambda out, settings, resume=False, overwrite=False, reuse_other_code=False: seen.update(
            s=settings, r=resume, o=reuse_other_code
        ),
    )
    argv = ["demo", "--tiny", "--train-seeds", "3", "--drive-episodes", "0", "--resume", "--output", "o"]
    assert main(argv) == 0
    assert (seen["s"].train_seeds, seen["s"].closed_loop_episodes, seen["r"], seen["o"]) == (
        3,
        0,
        True,
        False,
    )
    assert main([*argv, "--reuse-other-code"]) == 0 and seen["o"] is True


def test_demo_help_states_the_closed_loop_episodes_each_job_drives(capsys):
    # Before, it said "default 3", and `demo --tiny` drives 2.
    from drivecode_hf.demo import DemoSettings

    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    entry = out[out.index("--drive-episodes DRIVE_EPISODES") :].split(" --extra-data")[0]
    main_job, tiny = DemoSettings().closed_loop_episodes, DemoSettings.tiny().closed_loop_episodes
    assert f"default: {main_job}, {tiny} with --tiny)" in entry, entry


def test_demo_with_too_few_episodes_for_a_test_split_is_one_line(tmp_path, capsys, monkeypatch):
    # Before: a RuntimeError traceback, exit 1, once the data was generated ("use more episodes"); then a line,
    # still after the data was generated (work/data written). Now refused from highway.episode_splits first.
    import drivecode_hf.data

    def generate(*args, **kwargs):
        raise AssertionError("the data was generated before the refusal")

    monkeypatch.setattr(drivecode_hf.data, "generate_dataset", generate)
    assert main(["demo", "--tiny", "--episodes", "2", "--output", str(tmp_path / "demo")]) == 2
    line = _error_line(capsys)
    assert "demo: 2 episodes (--episodes) over 2 scenarios give 2 train and 0 test episodes" in line
    assert not (tmp_path / "demo" / "work").exists()


def test_demo_refuses_to_train_again_over_finished_arm_runs_without_resume_or_overwrite(
    monkeypatch, tmp_path, capsys
):
    # Before, `drivecode demo --output DIR` without --resume on an earlier output trained every arm again and
    # replaced its saved runs without a word (hours of the main job's), while `train` asks --overwrite.
    import drivecode_hf.demo as demo
    from drivecode_hf.cli import build_parser, precheck

    ran = []
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, **kwargs: ran.append(kwargs))
    out = tmp_path / "out"
    (out / "work" / "arms" / "text").mkdir(parents=True)
    (out / "work" / "arms" / "drivecode").mkdir()
    (out / "work" / "arms" / "drivecode.json").write_text("{}")  # a finished run: its result and its weights
    (out / "work" / "arms" / "text.json").write_text("{}")
    (out / "results.json").write_text('{"settings": {}, "arms": {}}')
    argv = ["demo", "--tiny", "--output", str(out)]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert f"demo: {out} holds 2 arm run(s) an earlier call finished" in line and "drivecode, text" in line
    assert "pass --resume to reuse" in line and "or --overwrite to train them all again" in line
    assert precheck(build_parser().parse_args(argv), argv) == 2  # the launcher's check, before torch
    assert "holds 2 arm run(s)" in _error_line(capsys)
    assert not ran
    for extra in (["--resume"], ["--overwrite"]):
        assert precheck(build_parser().parse_args(argv + extra), argv + extra) is None
        assert main(argv + extra) == 0
    assert [(k["resume"], k["overwrite"]) for k in ran] == [(True, False), (False, True)]
    # Nor does the vision demo write its results.json and checkpoint/ over them unasked (it did).
    import drivecode_hf.vision_demo as vision_demo

    monkeypatch.setattr(vision_demo, "run_vision_demo", lambda out, **kwargs: ran.append(out))
    assert main(["demo", "--tiny", "--vision", "--output", str(out)]) == 2
    assert "holds the results of an earlier `drivecode demo`" in _error_line(capsys)
    assert main(["demo", "--tiny", "--vision", "--output", str(out), "--overwrite"]) == 0
    # Runs without weights (a crash between) are no finished runs.
    for name in ("drivecode", "text"):
        (out / "work" / "arms" / name).rmdir()
    assert main(argv) == 0 and len(ran) == 4


def test_demo_refuses_to_replace_the_results_of_an_earlier_vision_or_text_demo_without_overwrite(
    monkeypatch, tmp_path, capsys
):
    # Before, `drivecode demo --vision` over a finished --vision output (the default vision_demo_output too) trained
    # again and wrote its results.json and checkpoint/ over the earlier run's without a word, and either demo wrote
    # over the other's results; `run_vision_demo` did not check its folder at all.
    import drivecode_hf.demo as demo
    import drivecode_hf.vision_demo as vision_demo
    from drivecode_hf.cli import build_parser, precheck

    ran = []
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, **kwargs: ran.append(("text", kwargs)))
    monkeypatch.setattr(vision_demo, "run_vision_demo", lambda out, **kwargs: ran.append(("vision", kwargs)))
    vision = tmp_path / "vision"
    (vision / "checkpoint").mkdir(parents=True)
    finished = '{"settings": {"max_steps": 400}, "test_loss": {"right_frames": 0.84}}'
    (vision / "results.json").write_text(finished)
    monkeypatch.chdir(tmp_path)
    for argv, message in [
        (["demo", "--vision", "--output", str(vision)], "demo --vision: "),
        (
            ["demo", "--vision", "--output", "demo_output"],
            "demo --vision: vision_demo_output ",
        ),  # the default
        (["demo", "--tiny", "--output", str(vision)], "demo: "),
        (["demo", "--tiny", "--output", str(vision), "--resume"], "demo: "),  # (it reuses no vision run)
    ]:
        if "vision_demo_output" in message:
            (tmp_path / "vision_demo_output").mkdir(exist_ok=True)
            (tmp_path / "vision_demo_output" / "results.json").write_text(finished)
        assert precheck(build_parser().parse_args(argv), argv) == 2  # the launcher's check, before torch
        assert message in _error_line(capsys)
        assert main(argv) == 2
        line = _error_line(capsys)
        assert (
            line.startswith(f"drivecode demo: error: {message}")
            and "an earlier `drivecode demo --vision`" in line
        )
        assert "(results.json, checkpoint/); pass --overwrite to " in line
        assert main([*argv, "--overwrite"]) == 0
    assert (vision / "results.json").read_text() == finished
    assert [kind for kind, _ in ran] == ["vision", "vision", "text", "text"]
    assert ran[0][1]["overwrite"] is True
    (vision / "results.json").unlink()
    (vision / "checkpoint").rmdir()
    assert main(["demo", "--vision", "--output", str(vision)]) == 0  # an empty folder, as before
    assert ran[-1][1]["overwrite"] is False


def test_run_vision_demo_refuses_a_finished_output_before_it_renders_anything(tmp_path, monkeypatch):
    import drivecode_hf.vision_demo as vision_demo

    def render(*args, **kwargs):
        raise AssertionError("rendered before the refusal")

    monkeypatch.setattr(vision_demo, "_render_clips", render)
    (tmp_path / "results.json").write_text('{"settings": {}, "test_loss": {}}')
    with pytest.raises(FileExistsError, match=r"demo --vision: .* pass overwrite=True to train it again"):
        vision_demo.run_vision_demo(tmp_path, tiny=True)
    (tmp_path / "results.json").unlink()
    (tmp_path / "mine.txt").write_text("a user's file")
    with pytest.raises(FileExistsError, match=r"already holds files .*mine.txt.* pass overwrite=True"):
        vision_demo.run_vision_demo(tmp_path, tiny=True)
    with pytest.raises(AssertionError, match="rendered before the refusal"):
        vision_demo.run_vision_demo(tmp_path, tiny=True, overwrite=True)


def test_demo_refuses_a_folder_of_other_files(monkeypatch, tmp_path, capsys):
    # Before, `drivecode demo --output DIR` (and `--vision`) wrote over a user's results.md / results.json there.
    import signal

    import drivecode_hf.demo as demo
    import drivecode_hf.vision_demo as vision_demo
    from drivecode_hf.cli import _on_sigterm

    ran = []

    def fake_demo(out, settings, resume=False, overwrite=False, reuse_other_code=False):
        # SIGTERM is left alone here: the arms train in spawned processes it does not reach.
        assert signal.getsignal(signal.SIGTERM) is not _on_sigterm
        ran.append(out)

    monkeypatch.setattr(demo, "run_demo", fake_demo)
    monkeypatch.setattr(vision_demo, "run_vision_demo", lambda out, **kwargs: ran.append(out))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "results.md").write_text("my own results")
    for extra in ([], ["--vision"]):
        assert main(["demo", "--tiny", *extra, "--output", str(mine)]) == 2
        assert "already holds files this command did not write (results.md)" in _error_line(capsys)
    assert (mine / "results.md").read_text() == "my own results" and not ran
    assert main(["demo", "--tiny", "--output", str(mine), "--overwrite"]) == 0
    (tmp_path / "project" / "work").mkdir(parents=True)  # a user's own work/ is no demo output
    assert main(["demo", "--tiny", "--output", str(tmp_path / "project")]) == 2
    assert "already holds files this command did not write (work)" in _error_line(capsys)
    earlier = (
        tmp_path / "earlier"
    )  # an earlier demo's output is no folder of other files (--overwrite: replaced)
    earlier.mkdir()
    (earlier / "results.json").write_text('{"settings": {}, "arms": {}}')
    assert main(["demo", "--tiny", "--vision", "--output", str(earlier)]) == 2
    assert "already holds files" not in _error_line(capsys)
    assert main(["demo", "--tiny", "--vision", "--output", str(earlier), "--overwrite"]) == 0
    assert ran == [str(mine), str(earlier)]
    # Any other results.json (a `drivecode drive` output, a user's) is no demo output; nor may --resume write
    # into a folder of other files. Before, both were replaced.
    drive_output = tmp_path / "drive"
    drive_output.mkdir()
    (drive_output / "results.json").write_text('{"policies": {}}')
    for extra in ([], ["--resume"]):
        assert main(["demo", "--tiny", *extra, "--output", str(drive_output)]) == 2
        assert "already holds files this command did not write (results.json)" in _error_line(capsys)
    assert ran == [str(mine), str(earlier)]
    # The vision demo trains one arm once: the text demo's options are named, not ignored.
    assert main(["demo", "--tiny", "--vision", "--train-seeds", "3", "--output", str(tmp_path / "v")]) == 2
    assert "--train-seeds: options of the text demo" in _error_line(capsys)
    assert main(["demo", "--tiny", "--vision", "--drive-episodes", "0", "--output", str(tmp_path / "v")]) == 2
    assert "--drive-episodes: options of the text demo" in _error_line(capsys)


def test_eval_output_is_never_written_into_the_data_or_checkpoint_folder(trained, data_dir, capsys):
    # Before, `--output DATA/train.json` overwrote the split and corrupted the data folder (meta.json digest).
    before = (data_dir / "train.json").read_bytes(), (trained / "config.json").read_bytes()
    argv = ["eval", "--checkpoint", str(trained), "--data", str(data_dir), "--output"]
    for target in (data_dir / "m.json", data_dir / "train.json"):
        assert main([*argv, str(target)]) == 2
        assert "is inside the --data folder" in _error_line(capsys)
    assert main([*argv, str(trained / "config.json")]) == 2
    assert "would replace a file of the --checkpoint folder" in _error_line(capsys)
    assert main([*argv, str(trained / "metrics.json"), "--max-samples", "1", "--max-new-tokens", "2"]) == 0
    assert (
        main([*argv, str(trained / "metrics.json"), "--max-samples", "1", "--max-new-tokens", "2"]) == 0
    )  # again
    assert ((data_dir / "train.json").read_bytes(), (trained / "config.json").read_bytes()) == before
    assert not (data_dir / "m.json").exists()
    # Any other existing file (another dataset's split, another checkpoint's config): refused unless --overwrite.
    # Before, it was replaced silently.
    other = trained.parent / "other.json"
    other.write_text('{"mine": true}')
    assert main([*argv, str(other), "--max-samples", "1", "--max-new-tokens", "2"]) == 2
    assert "exists and is not an earlier `drivecode eval` metrics file" in _error_line(capsys)
    assert other.read_text() == '{"mine": true}'
    assert main([*argv, str(other), "--max-samples", "1", "--max-new-tokens", "2", "--overwrite"]) == 0
    assert "parse_failures" in json.loads(other.read_text())
    assert main([*argv, str(trained.parent), "--max-samples", "1"]) == 2
    assert "is a folder; give a file name" in _error_line(capsys)


def test_text_only_rows_lose_their_frames_and_image_placeholders(tmp_path):
    # Before, a text arm trained (and was evaluated) on rendered data with a literal "<image>\n" at the head of
    # every prompt, which the closed loop, rendering no frame for it, never writes.
    from PIL import Image

    from drivecode_hf.cli import _text_only
    from drivecode_hf.data import load_driving_dataset

    (tmp_path / "images").mkdir()
    rows = []
    for i in range(2):
        Image.new("RGB", (8, 4)).save(tmp_path / "images" / f"{i}.png")
        turns = [{"from": "human", "value": "<image>\nSpeed 3 m/s. Next?"}, {"from": "gpt", "value": "Go."}]
        rows.append({"id": str(i), "conversations": turns, "images": [f"images/{i}.png"]})
    (tmp_path / "train.json").write_text(json.dumps(rows))
    text = _text_only(load_driving_dataset(tmp_path, split="train"))
    assert "images" not in text.column_names
    assert [c[0]["value"] for c in text["conversations"]] == ["Speed 3 m/s. Next?"] * 2
    plain = load_driving_dataset(tmp_path / "train.json").remove_columns(["images"])
    assert _text_only(plain) is plain  # nothing to drop
    # eval drops them only once the model is known to read text only (a vision checkpoint keeps them)
    kept = _text_only(load_driving_dataset(tmp_path, split="train"), drop_placeholders=False)
    assert kept["conversations"][0][0]["value"].startswith("<image>\n")


def test_train_evaluates_on_held_out_questions_without_answers(tmp_path):
    """A test split of questions with targets (scored on generated answers only) is not training data: its rows may
    lack an answer, which the training features refuse."""
    from _helpers_data import speed_sample

    from drivecode_hf.data.dataset_io import finish_dataset_write, start_dataset_write

    samples = [speed_sample(i, "train") for i in range(8)]
    samples += [{**speed_sample(i, "test"), "conversations": speed_sample(i, "test")["conversations"][:1]}
                for i in range(8, 10)]  # fmt: skip
    meta = {
        "generator": "drivecode_hf.data.highway.generate_dataset",
        "settings": {},
        "counts": {"train": 8, "test": 2},
    }
    finish_dataset_write(start_dataset_write(tmp_path / "data"), tmp_path / "data", samples, meta)
    argv = ["train", "--data", str(tmp_path / "data"), "--output", str(tmp_path / "run"), "--max-steps", "1",
            "--eval-steps", "1", "--eval-samples", "2", *TINY]  # fmt: skip
    assert main(argv) == 0
    record = json.loads((tmp_path / "run" / "drivecode_train.json").read_text())
    assert any("eval_parse_failures" in entry for entry in record["log_history"])
