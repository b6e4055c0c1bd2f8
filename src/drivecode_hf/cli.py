"""The `drivecode` command: `data`, `train`, `eval`, `demo` (and `drive`, `dagger` for closed-loop driving).

Every sub-command prints what it does and shows progress bars on long work. `drivecode train` runs under
`torchrun` / `accelerate launch` unchanged (the HF `Trainer` picks the distributed set-up from the
environment).

This module imports only the standard library at module level (the `drivecode` launcher, `drivecode_hf_cli`,
builds this parser before importing the package); each command imports what it needs. User mistakes (a missing
path, a folder that holds someone else's files, a bad value, a malformed data file, an optional extra that is not
installed) end in one line on stderr and exit code 2, like argparse's own errors; `DRIVECODE_TRACEBACK=1` shows
the traceback instead.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import signal
import sys
import threading
from pathlib import Path

TRAIN_RECORD = (
    "drivecode_train.json"  # written by `drivecode train` into its output: marks the folder as its own
)
# Locked by the `drivecode train` writing the folder (`_hold_train_lock`). Under trainer/, which uploads leave out;
# not the record, which is replaced whole when rewritten (a lock stays with the file, not the name).
TRAIN_LOCK = "trainer/.drivecode_train.lock"


class CLIError(Exception):
    """A user mistake: printed as one line, exit code 2."""


def _offline_defaults() -> None:
    # For the processes the CLI starts (the demo's arm jobs), which never need the Hub: without these a failed
    # lookup costs ~48 s. Not for this process: `import drivecode_hf` (which the entry point and `python -m
    # drivecode_hf.cli` run first) has made huggingface_hub read them already, so a Hub id given as `--base` is
    # still downloaded here.
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    parts = []
    for name in ("drivecode_hf", "transformers", "torch"):
        try:
            parts.append(version(name))
        except PackageNotFoundError:
            parts.append("not installed")
    return f"drivecode_hf {parts[0]} (transformers {parts[1]}, torch {parts[2]})"


# ----------------------------------------------------------------------------------------------------------
# Argument types: checked while parsing, so mistakes fail at once (argparse prints usage and exits 2).
def _number(text: str, kind: type) -> int | float:
    try:
        return kind(text)
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _positive_int(text: str) -> int:
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _probability(text: str) -> float:
    value = _number(text, float)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def _fraction(text: str) -> float:
    value = _number(text, float)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {value}")
    return value


def _positive_float(text: str) -> float:
    value = _number(text, float)
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


DATA_HELP = (
    "a folder written by `drivecode data`, or of LLaVA `<split>.json` files, DriveGPT4 BDD-X label files "
    "(`BDD_X_training_label.json`, `BDD_X_testing_label.json`) or OmniDrive `path_data` files (docs/data.md)"
)


def _data_folder(text: str) -> str:
    path = Path(text).expanduser()
    if not path.exists():
        raise argparse.ArgumentTypeError(
            f"no such folder: {text} (make one with `drivecode data --output DIR`)"
        )
    if not path.is_dir():
        raise argparse.ArgumentTypeError(
            f"{text} is a file; expected a folder of split files (written by `drivecode data`, or holding LLaVA "
            "`<split>.json`, DriveGPT4 BDD-X or OmniDrive files)"
        )
    return str(path)


def _model_folder(text: str) -> str:
    path = Path(text).expanduser()
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"no such model folder: {text}")
    if not (path / "config.json").is_file():
        raise argparse.ArgumentTypeError(
            f"{text} is not a model folder (no config.json); `drivecode train --output` and "
            "`drivecode demo` (its checkpoint/ folder) write one"
        )
    return str(path)


def _param_digest(model) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().float().numpy().tobytes())
    return digest.hexdigest()


# ----------------------------------------------------------------------------------------------------------
# Commands
def _cmd_data(args: argparse.Namespace) -> int:
    from .data import generate_dataset
    from .data.highway import Interventions, episode_splits

    # generate_dataset checks the output folder (foreign files, writability) before the simulation starts.
    samples = generate_dataset(
        args.output,
        n_episodes=args.episodes,
        steps_per_episode=args.steps,
        scenarios=tuple(args.scenarios),
        seed=args.seed,
        test_fraction=args.test_fraction,
        render=args.render,
        overwrite=args.overwrite,
        interventions=Interventions(
            lead_fraction=args.lead_fraction,
            perturb_fraction=args.perturb_fraction,
            copy_fraction=args.copy_fraction,
        ),
    )
    n_test = sum(1 for s in samples if s["split"] == "test")
    split = episode_splits(args.episodes, tuple(args.scenarios), args.seed, args.test_fraction)
    test_eps = sum(1 for v in split.values() if v == "test")
    print(
        f"wrote {len(samples) - n_test} train / {n_test} test samples to {args.output} "
        f"({len(split) - test_eps} train / {test_eps} test episodes)"
    )
    note = _split_note(split, tuple(args.scenarios), args.test_fraction)
    if note:
        print(f"drivecode data: note: {note}", file=sys.stderr)
    return 0


def _split_note(split: dict[int, str], scenarios: tuple[str, ...], fraction: float) -> str | None:
    """Why the test split is not `--test-fraction` of the episodes, where it is not nearly (4 episodes and 0.2 had
    given half of them to test without a word), else None. None for an empty test split too (`generate_dataset`
    warns of that)."""
    per: dict[str, list[int]] = {}  # scenario -> [episodes, test episodes]
    for e, where in split.items():
        counts = per.setdefault(scenarios[e % len(scenarios)], [0, 0])
        counts[0] += 1
        counts[1] += where == "test"
    tests = sum(k for _, k in per.values())
    raised = [name for name, (n, k) in per.items() if k > round(fraction * n)]
    capped = [name for name, (n, k) in per.items() if k < round(fraction * n)]
    if tests == 0 or (not raised and not capped and abs(tests / len(split) - fraction) <= 0.05):
        return None
    why = "whole episodes go to test, per scenario, rounded"
    if raised:
        why += f"; a scenario of two or more episodes gets at least one ({', '.join(raised)})"
    if capped:
        why += f"; a scenario keeps at least one train episode ({', '.join(capped)})"
    return (
        f"--test-fraction {fraction} gave {tests} of {len(split)} episodes ({tests / len(split):.0%}) to test "
        f"({', '.join(f'{name} {k} of {n}' for name, (n, k) in per.items())}): {why}; more --episodes bring "
        "the split nearer the fraction"
    )


def _is_train_output(folder: Path) -> bool:
    return (folder / TRAIN_RECORD).is_file()


def _owned_by_train(folder: Path) -> bool:
    """A `drivecode train` output, or a folder holding only the lock of a `train` that ended before its first
    record (killed while it loaded the data): both may be trained into without `--overwrite`."""
    lock = folder / TRAIN_LOCK
    only_lock = [p.name for p in folder.iterdir()] == [lock.parent.name] and lock.parent.is_dir()
    return _is_train_output(folder) or (only_lock and [p.name for p in lock.parent.iterdir()] == [lock.name])


# What a resumed run must share with the run it continues (they build the model, tokenizer and processor).
RESUME_MUST_MATCH = ("arm", "lora", "base", "tokenizer", "vocab_size", "hidden_size", "layers", "heads",
                     "intermediate_size")  # fmt: skip
# The options a resumed run takes from the run it continues unless they are given again (given, they may differ:
# e.g. --max-steps to extend a run). `--data` is checked by digest; the rest are this call's own.
RESUME_NOT_TAKEN = ("data", "output", "overwrite", "resume", "write_param_digest")
# The options a resumed run cannot change, though it builds the same model: the Trainer restores what they set from
# the checkpoint, or the steps before it were trained with them, so the run would go on with the run's own, or be
# neither run, while its record and model card named the option given.
RESUME_KEPT_BY_CHECKPOINT = {
    "lr": "would not be used: the optimiser and schedule restored from its checkpoint keep their learning rate",
    "seed": "would make it neither run: the steps before its checkpoint drew their batches and random numbers with "
    "the run's seed, the steps after it with the one given",
    "batch_size": "would make it neither run: the Trainer skips the batches of the steps done, counted in the "
    "batches of the size given",
    "warmup_ratio": "would make it neither run: the steps before its checkpoint followed the run's warmup, the steps "
    "after it the schedule of the ratio given",
}


# The default of every option in `_given_options`' parse: not a string, which argparse would convert by the type.
_NOT_GIVEN = object()


def _option(key: str) -> str:
    return f"--{key.replace('_', '-')}"


def _given_options(argv: list[str] | None, args: argparse.Namespace) -> set[str]:
    """The options of `args`' command that `argv` gives (parsed again, each default a marker)."""
    dests = [key for key in vars(args) if key not in ("command", "func")]
    again = build_parser(suppress_defaults={args.command: dests}).parse_args(argv)
    return {key for key, value in vars(again).items() if key in dests and value is not _NOT_GIVEN}


def _resume_defaults(args: argparse.Namespace, given: set[str]) -> None:
    """`train --resume`: each option not given (but those of `RESUME_NOT_TAKEN`) takes the value of the run it
    continues, as recorded in its `drivecode_train.json`, so that the run goes on as it started. `_check_resume`
    refuses a given `RESUME_MUST_MATCH` one that differs, and an output that holds no readable record.

    Read with the train lock held (`_cmd_train`), as `_check_resume` reads it: another run cannot replace the
    record in between, so the values taken are those of the record the checks pass. (Under torchrun only rank 0
    locks; another rank reads either that record or the one rank 0 rewrites from it, with the values taken: both
    give the same values.)"""
    try:
        before = json.loads((Path(args.output).expanduser() / TRAIN_RECORD).read_text()).get("args", {})
    except (OSError, ValueError, AttributeError):
        return
    taken = []
    for key in vars(args):
        if key in RESUME_NOT_TAKEN or key in ("command", "func"):
            continue
        if key not in given and key in before and before[key] != getattr(args, key):
            setattr(args, key, before[key])
            taken.append(f"{_option(key)} {before[key]}")
    if taken and os.environ.get("RANK", "0") == "0":  # once under torchrun
        print(f"--resume: as the run in {args.output} started: {', '.join(taken)}")


def _data_digest(folder: str | os.PathLike) -> dict[str, str]:
    """sha256 of each split file of a data folder, by name (`split_file_digests`: the files training reads, not
    any other file there): a resumed run must read the data it started on."""
    from .data.dataset_io import split_file_digests

    return split_file_digests(folder)[0]


def _data_differences(folder: str, before: dict[str, str], now: dict[str, str]) -> list[str]:
    """What differs between the split files `before` (a run record's) and `now`, file by file."""
    from .data.dataset_io import split_file_digests

    # (Records of older versions hashed every top-level JSON file, a user's own beside the split files: in a
    # `drivecode data` folder, whose meta.json lists its split files, those are not the data.)
    generated = split_file_digests(folder)[1] if set(before) - set(now) else False
    return _file_differences(before, now, gone_ok=generated)


def _file_differences(before: dict[str, str], now: dict[str, str], gone_ok: bool = False) -> list[str]:
    """`name differs` / `name is new` / `name is gone` (unless `gone_ok`) for each file of two `{name: digest}`."""
    differences = []
    for name in sorted(set(before) | set(now)):
        if name not in now:
            if not gone_ok:
                differences.append(f"{name} is gone")
        elif name not in before:
            differences.append(f"{name} is new")
        elif before[name] != now[name]:
            differences.append(f"{name} differs")
    return differences


# The options that may name a model folder, compared on --resume by its files' digests (`_folder_digest`), not by
# path: the same folder moved is the same, another model at the same path is not.
FOLDER_OPTIONS = ("base", "tokenizer")
# A model's weight files (and shards), hashed only with --lora (`_folder_digest`).
_WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".ckpt", ".gguf", ".h5", ".msgpack", ".onnx")


def _folder_digest(folder: Path, weights: bool) -> dict[str, str]:
    """What a resumed run must find again in a `--base` / `--tokenizer` folder: the sha256 of each file directly in
    it, by name (config, tokenizer, chat template, processor and remote-code files), but no hidden file, no `*.md`
    (a model card says nothing the run builds) and no weight file unless `weights`. A resumed full training loads
    every weight from its checkpoint, so only what builds the model and its tokenizer must match (and gigabytes of
    weights are not hashed at every start); with `--lora` the checkpoint holds the adapters only, and the base's
    weights under them are hashed too."""
    from .data.dataset_io import _sha256

    return {
        path.name: _sha256(path)
        for path in sorted(folder.iterdir())
        if path.is_file()
        and not path.name.startswith(".")
        and path.suffix != ".md"
        and (weights or not path.name.endswith(_WEIGHT_SUFFIXES))
    }


def _folder_digests(args: argparse.Namespace) -> dict[str, dict[str, str]]:
    """`_folder_digest` of each of `FOLDER_OPTIONS` that names a local folder, by option."""
    return {
        key: _folder_digest(Path(value).expanduser(), weights=bool(args.lora))
        for key in FOLDER_OPTIONS
        if (value := getattr(args, key)) not in (None, "scratch", "smollm2")
        and Path(value).expanduser().is_dir()
    }


def _last_complete_checkpoint(trainer_dir: Path) -> tuple[Path | None, list[tuple[Path, str]]]:
    """The newest complete `checkpoint-N` (`training.trainer.checkpoint_problem`: a readable trainer_state.json,
    which the Trainer writes last, and no file shorter than it should be), and the newer ones cut short (an
    interrupt while saving), newest first, each with what it lacks. (Model weights are not asked for: a DeepSpeed or
    FSDP checkpoint may keep them in folders of its own.)"""
    from .training.trainer import last_complete_checkpoint

    found, skipped = last_complete_checkpoint(trainer_dir, weights=False)
    return (Path(found) if found else None), [(Path(path), why) for path, why in skipped]


def _check_resume(out: Path, args: argparse.Namespace, digests: dict) -> tuple[Path, list[tuple[Path, str]]]:
    """The checkpoint `--resume` continues from and the newer ones cut short, after checking that this run is the
    one that was interrupted (`digests`: this run's `data_sha256` and `folder_sha256`)."""
    record = _read_train_record(out, "--resume needs the arguments and data digest it records")
    before = record.get("args", {})
    _check_nothing_left(out, args, record)
    folders = record.get("folder_sha256") or {}
    for key in RESUME_MUST_MATCH:
        if key in folders:  # a folder: by its files, wherever it is now
            value = getattr(args, key)
            if key not in digests["folder_sha256"]:
                raise CLIError(
                    f"--resume: {_option(key)} {value} is not a folder; the run in {out} started on the folder "
                    f"{before.get(key)} ({TRAIN_RECORD}); give {_option(key)} with where that folder is now"
                )
            differences = _file_differences(folders[key], digests["folder_sha256"][key])
            if differences:
                raise CLIError(
                    f"--resume: {_option(key)} {value} is not the folder the run in {out} started on "
                    f"({', '.join(differences)}, against the digests in {TRAIN_RECORD}); resume with that folder, "
                    "or start over without --resume"
                )
        elif key in before and before[key] != getattr(args, key):
            raise CLIError(
                f"--resume: {_option(key)} {getattr(args, key)} differs from the run in {out} "
                f"({before[key]}, {TRAIN_RECORD}); resume with its arguments (or leave {_option(key)} out), or "
                "start over without --resume"
            )
    for key, why in RESUME_KEPT_BY_CHECKPOINT.items():
        if key in before and before[key] != getattr(args, key):
            raise CLIError(
                f"--resume: {_option(key)} {getattr(args, key)} differs from the run in {out} ({before[key]}, "
                f"{TRAIN_RECORD}), and {why}; resume without {_option(key)}, or start over without --resume"
            )
    differences = (
        _data_differences(args.data, record["data_sha256"], digests["data_sha256"])
        if "data_sha256" in record
        else []
    )
    if differences:
        raise CLIError(
            f"--resume: --data {args.data} is not the data the run in {out} started on ({', '.join(differences)}, "
            f"against the split files' digests in {TRAIN_RECORD}); resume with that data, or start over without "
            "--resume"
        )
    trainer_dir = out / "trainer"
    checkpoint, cut_short = _last_complete_checkpoint(trainer_dir) if trainer_dir.is_dir() else (None, [])
    if checkpoint is None:
        shortened = "; cut short: " + ", ".join(f"{path.name} ({why})" for path, why in cut_short)
        raise CLIError(
            f"--resume: no complete checkpoint under {trainer_dir} (checkpoints are saved every --save-steps "
            f"steps{shortened if cut_short else ''})"
        )
    # (The Trainer would train no step and save the model as it is; the record and card would claim --max-steps.)
    reached = _checkpoint_step(checkpoint)
    if args.max_steps < reached:
        raise CLIError(
            f"--resume: --max-steps {args.max_steps} is below the step {checkpoint} has reached (global_step "
            f"{reached} in its trainer_state.json); give --max-steps {reached} or more, or start over without --resume"
        )
    if args.max_steps == reached and args.deepspeed:
        # Its model is loaded from the checkpoint, not trained (`load_finished_checkpoint`): a DeepSpeed checkpoint's
        # model file may be 16-bit weights gathered from ZeRO-3, or missing, where the run would have saved its own.
        raise CLIError(
            f"--resume: {checkpoint} has reached --max-steps {reached}, and with --deepspeed {args.deepspeed} its "
            "model is not saved from a checkpoint; give a larger --max-steps to go on from it, or recover its "
            "weights with DeepSpeed's zero_to_fp32.py"
        )
    return checkpoint, cut_short


def _checkpoint_step(checkpoint: Path) -> int:
    """The step a complete checkpoint has reached (`global_step` in its trainer_state.json)."""
    return json.loads((checkpoint / "trainer_state.json").read_text()).get("global_step", 0)


def _finished_steps(record: dict) -> int | None:
    """The steps a finished run's model was trained for (its record's --max-steps; else the last step it logged),
    or None when the run did not finish."""
    if record.get("status") != "complete":
        return None
    steps = (record.get("args") or {}).get("max_steps")
    if isinstance(steps, int) and not isinstance(steps, bool):
        return steps
    logged = [e.get("step") for e in record.get("log_history") or [] if isinstance(e, dict)]
    return max((s for s in logged if isinstance(s, int)), default=None)


def _check_nothing_left(out: Path, args: argparse.Namespace, record: dict) -> None:
    """Refuse `--resume` on a finished run that this one would not take further: it would train the last
    checkpoint's steps again (or, from the checkpoint at the end, save that checkpoint's model again) and replace the
    finished model, its card and record with the result, recorded with this call's options (which the Trainer's
    restored optimiser may not even have used). A finished run goes on only with a larger --max-steps; trained again, it is
    replaced only with --overwrite, without --resume (from scratch)."""
    done = _finished_steps(record)
    if done is not None and args.max_steps <= done:
        raise CLIError(
            f"--resume: the run in {out} is finished ({done} steps; status complete in {TRAIN_RECORD}): "
            f"--max-steps {args.max_steps} leaves nothing to resume; give --max-steps above {done} to go on from "
            "it, or pass --overwrite without --resume to train it again from scratch (replacing it)"
        )


def _check_train_output(args: argparse.Namespace) -> Path:
    """The output folder, checked for other files before anything long (its record is read under the lock), as an
    absolute path: the save replaces the folder, and `.` would then name the replaced one."""
    from .data.dataset_io import check_output_dir

    out = Path(args.output).expanduser()
    data = Path(args.data).expanduser().resolve()
    if data == out.resolve() or out.resolve() in data.parents:
        raise CLIError(
            f"--output {args.output} holds --data {args.data}: the run's model, card (README.md) and checkpoints "
            "would be written among the data's files (and --overwrite would replace them); give another --output"
        )
    _check_left_aside(args)
    if args.resume and not _is_train_output(out):
        raise CLIError(
            f"--resume: {args.output} is not the output of an earlier `drivecode train` (no {TRAIN_RECORD})"
        )
    # Not `overwrite=args.resume`: that would also apply the guard against `--overwrite` replacing the current or
    # home folder with the user's files in it; a resumed run's folder is its own (it holds the record).
    check_output_dir(out, overwrite=args.overwrite, owned=_owned_by_train, what="--output")
    # (`a/new/..` as the folder `a` the save writes, `save_drivecode_folder`'s realpath: `a/new` was created in it)
    return Path(os.path.realpath(out)) if ".." in out.parts else out.absolute()


def _check_left_aside(args: argparse.Namespace) -> None:
    """Refuse an `--output` without its run's record while a killed save left that run beside it (`_runs_left_aside`):
    a new run would start from scratch, and `--resume` find nothing to resume."""
    out = Path(args.output).expanduser()
    aside = [] if args.overwrite or _is_train_output(out) else _runs_left_aside(out)
    if aside:
        raise CLIError(
            f"--output {args.output}: a save killed midway left the run that was there in {aside[0]} (it holds "
            f"{' and '.join(n for n in (TRAIN_RECORD, 'trainer/') if (aside[0] / n.rstrip('/')).exists())}); move "
            f"that back into {out} and run again, or pass --overwrite to start over (it is left as it is)"
        )


def _runs_left_aside(out: Path) -> list[Path]:
    """The copies of `out` that `save_drivecode_folder` moved aside (`.NAME.old-*`) and a kill left there, holding a
    run's record or checkpoints: killed between its renames (`out` missing), or while it moved the run's entries
    into the new folder (`out` without its record)."""
    return sorted(
        path
        for path in out.parent.glob(f".{out.name}.old-*")
        if path.is_dir() and ((path / TRAIN_RECORD).is_file() or (path / "trainer").is_dir())
    )


def _check_train_record(
    out: Path, args: argparse.Namespace, digests: dict
) -> tuple[Path | None, list[tuple[Path, str]]]:
    """The checkpoint to resume from (None: a new run) and the newer ones cut short, once the record of the run in
    `out` allows this one. Called with the lock held: a run that finished since this one started is then refused,
    not replaced."""
    resumed = _check_resume(out, args, digests) if args.resume else (None, [])
    _check_finished_run(args)
    return resumed


def _resumed_schedules(out: Path, max_steps: int, step: int) -> list[dict] | None:
    """The --max-steps whose cosine schedule (and warmup) each span of a run's steps followed, as its record keeps them
    (`schedules`: `{"from_step", "max_steps"}` each), once a `--resume` from the checkpoint at `step` with another
    --max-steps has made them more than one; None while one. Steps up to `step` followed the run's, the later ones
    this call's: the record's --max-steps alone said an extended run followed one schedule of that many steps."""
    record = json.loads((out / TRAIN_RECORD).read_text(encoding="utf-8"))  # (read by `_check_resume` before)
    started = (record.get("args") or {}).get("max_steps")
    spans = record.get("schedules") or (
        [{"from_step": 0, "max_steps": started}] if isinstance(started, int) else []
    )
    spans = [span for span in spans if span["from_step"] < step] or [{"from_step": 0, "max_steps": max_steps}]
    if spans[-1]["max_steps"] != max_steps and step < max_steps:  # (at --max-steps: no step trained on it)
        spans.append({"from_step": step, "max_steps": max_steps})
    return spans if len(spans) > 1 or spans[0]["max_steps"] != max_steps else None


def _schedules_text(spans: list[dict], total: int) -> str:
    """` (steps 1-4 on the schedule of 4, 5-6 on that of 6: resumed with another --max-steps)`."""
    ends = [span["from_step"] for span in spans[1:]] + [total]
    parts = [f"{span['from_step'] + 1}-{end} on {'the schedule' if k == 0 else 'that'} of {span['max_steps']}"
             for k, (span, end) in enumerate(zip(spans, ends))]  # fmt: skip
    return f" (steps {', '.join(parts)}: resumed with another --max-steps)"


def _report_cut_short(cut_short: list[tuple[Path, str]], checkpoint: Path) -> None:
    """Say which checkpoints newer than `checkpoint` were cut short while saving, and that they are left as they
    are (the steps since `checkpoint` are trained again; a save at one's step replaces it). Before, they were
    deleted, with any whole weights in them, so that the Trainer's rotation would not keep them as the newest: the
    rotation now counts complete checkpoints only (`DriveCodeTrainer._rotate_checkpoints`)."""
    for path, why in cut_short:
        print(
            f"--resume: {path.name} was cut short ({why}): left it as it is, going on from {checkpoint.name}"
        )


def _read_train_record(out: Path, why: str) -> dict:
    """`out`'s record, or a `CLIError` naming it and what is wrong (`why`: what to do about it)."""
    path = out / TRAIN_RECORD
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise CLIError(f"{path} cannot be read ({err}); {why}") from None
    if not isinstance(record, dict) or record.get("command") != "drivecode train":
        raise CLIError(f"{path} is not the record `drivecode train` writes (a JSON object naming it); {why}")
    return record


def _check_finished_run(args: argparse.Namespace) -> None:
    """A finished run is a trained model: replacing it takes `--overwrite` (an interrupted one may be trained
    again; its checkpoints are replaced). So does a run whose record cannot be read: it may be a finished one."""
    out = Path(args.output).expanduser()
    if args.resume or args.overwrite or not _is_train_output(out):
        return
    record = _read_train_record(
        out, "the run there may be a finished one: restore the record, or pass --overwrite to replace the run"
    )
    if record.get("status") == "complete":
        done = record.get("args") if isinstance(record.get("args"), dict) else {}
        go_on = any((out / "trainer").glob("checkpoint-*"))
        raise CLIError(
            f"--output {args.output} holds a finished `drivecode train` run ({done.get('arm')} arm, "
            f"{done.get('max_steps')} steps); pass --overwrite to replace it"
            + (", or --resume (with a larger --max-steps) to go on from it" if go_on else "")
        )


# (The open lock file, the output folder when the lock created it, else None), held until the command ends.
_TRAIN_LOCK: list = []


def _hold_train_lock(out: Path) -> None:
    """Lock `out`'s `TRAIN_LOCK` (`fcntl.flock`; not on Windows) for this process, or refuse: another `drivecode
    train` is writing into the same folder (it would delete this run's checkpoints, and the last writer win).
    Taken before the run's record is read, so that what the checks read stays true until this run ends."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        return
    created = not out.exists()
    (out / TRAIN_LOCK).parent.mkdir(parents=True, exist_ok=True)
    handle = open(out / TRAIN_LOCK, "a")  # (never written: its lock is what counts)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise CLIError(
            f"--output {out}: another `drivecode train` is writing there now ({TRAIN_LOCK} is locked); wait for "
            "it to end or choose another folder"
        ) from None
    except OSError as err:  # a file system without locks (some NFS, FUSE): go on unguarded, and say so
        print(f"drivecode train: warning: cannot lock {out / TRAIN_LOCK} ({err}); nothing stops another run "
              "from writing into the same folder", file=sys.stderr)  # fmt: skip
    _TRAIN_LOCK.append((handle, out if created else None))


def _release_train_lock() -> None:
    """End the lock; a folder the lock created for a run that wrote nothing (refused, or failed while it loaded
    the data) is removed with it."""
    while _TRAIN_LOCK:
        handle, created = _TRAIN_LOCK.pop()
        if created is not None and not _is_train_output(created):
            try:
                (created / TRAIN_LOCK).unlink()
                (created / TRAIN_LOCK).parent.rmdir()  # (rmdir: only when nothing else was written there)
                created.rmdir()
            except OSError:
                pass
        handle.close()


def _train_record(out: Path, args: argparse.Namespace, status: str, **extra) -> None:
    record = {
        "command": "drivecode train",
        "status": status,
        "args": {k: v for k, v in vars(args).items() if k != "func"},
        **extra,
    }
    out.mkdir(parents=True, exist_ok=True)
    from .atomic_file import write_text_atomic
    from .evaluation.report import json_safe

    # NaN / inf (a metric no answer parsed for) as null: standard JSON. Whole or not at all: a damaged record
    # would leave a finished run unrecognised.
    write_text_atomic(out / TRAIN_RECORD, json.dumps(json_safe(record), indent=1, default=str))


def _without_image_placeholders(conversations: list[dict]) -> list[dict]:
    return [{**t, "value": t["value"].replace("<image>\n", "").replace("<image>", "")} for t in conversations]


def _check_answered(train, data: str) -> None:
    """Refuse a train row whose last turn is a question that no answer follows: training labels only the
    answers, so the question (a whole row, when it has no answer) was trained on as nothing, without a word. (The
    loaders accept such a row: evaluation answers a row's last question, and scores it by its targets.)"""
    for i, conversation in enumerate(train["conversations"]):
        if conversation[-1]["from"] != "gpt":
            rid = train[i]["id"] if "id" in train.column_names else None
            raise CLIError(
                f"--data {data}: train row {i}{'' if rid is None else f' (id={rid!r})'} ends with a human turn "
                f"that no answer follows ({conversation[-1]['value']!r:.60}); training learns only the answers: "
                "give it its gpt answer, or remove the turn"
            )


def _text_only(dataset, drop_placeholders: bool = True):
    """The rows without their frames, for a model that reads text only: the Image column dropped (not decoded)
    and, on rendered data (`drop_placeholders`), the `<image>` placeholders taken out of the turns, so that the
    prompts are the ones the closed loop writes (it renders no frame for such a model); they would be read as
    text."""
    if "images" not in dataset.column_names:
        return dataset
    dataset = dataset.remove_columns(["images"])
    if drop_placeholders and any("<image>" in t["value"] for conv in dataset["conversations"] for t in conv):
        dataset = dataset.map(
            lambda row: {"conversations": _without_image_placeholders(row["conversations"])},
            desc="a text-only copy of the rows (<image> dropped)",  # (a VLM base still trains on the frames)
        )
    return dataset


# Where `--report-to` sends the logs -> the modules one of which must be installed.
_LOGGER_MODULES = {"tensorboard": ("tensorboard", "tensorboardX"), "wandb": ("wandb",), "mlflow": ("mlflow",),
                   "trackio": ("trackio",), "comet_ml": ("comet_ml",), "clearml": ("clearml",)}  # fmt: skip


def _check_report_to(report_to: list[str]) -> None:
    """Each `--report-to` name a logger the Trainer knows and installed (or `all` / `none`, alone), checked before
    any work (the Trainer refuses a misspelt one, or `none` beside another, only once the data is encoded and the
    model built)."""
    from importlib.util import find_spec

    # The names `TrainingArguments(report_to=...)` takes (checked against transformers 5.27.1's `integrations`).
    from transformers.integrations import INTEGRATION_TO_CALLBACK

    alone = [name for name in ("all", "none") if name in report_to]
    if alone and len(report_to) > 1:  # (the Trainer takes either only as the one value)
        raise CLIError(
            f"--report-to {' '.join(report_to)}: {alone[0]} is given alone, not beside other loggers"
        )
    for name in report_to:
        if name not in INTEGRATION_TO_CALLBACK and name not in ("all", "none"):
            known = ", ".join([*INTEGRATION_TO_CALLBACK, "all", "none"])
            raise CLIError(f"--report-to {name}: not a Trainer logger (known: {known})")
        if name in _LOGGER_MODULES and not any(find_spec(module) for module in _LOGGER_MODULES[name]):
            raise CLIError(
                f"--report-to {name}: {name} is not installed (pip install {_LOGGER_MODULES[name][0]})"
            )


def _check_deepspeed(config: str | None) -> None:
    """`--deepspeed`: an existing DeepSpeed JSON config (or the base64 text of one, which the Trainer also takes)
    and DeepSpeed installed, checked before any work (the Trainer finds either only once the data is encoded and the
    model built, and a missing DeepSpeed ended in a traceback)."""
    if config is None:
        return
    import base64
    import binascii
    from importlib.util import find_spec

    path = Path(config).expanduser()
    try:
        text = (
            path.read_text(encoding="utf-8")
            if path.is_file()
            else base64.urlsafe_b64decode(config).decode("utf-8")
        )
        settings = json.loads(text)
    except (OSError, ValueError, binascii.Error) as err:
        what = f"cannot be read as JSON ({err})" if path.is_file() else "no such file"
        raise CLIError(
            f"--deepspeed {config}: {what}; give a DeepSpeed JSON config, e.g. examples/configs/deepspeed_zero2.json"
        ) from None
    if not isinstance(settings, dict):
        raise CLIError(
            f"--deepspeed {config}: a DeepSpeed config is a JSON object, got {type(settings).__name__}"
        )
    if find_spec("deepspeed") is None:
        raise CLIError(f"--deepspeed {config}: DeepSpeed is not installed (pip install deepspeed)")


def _check_dataset_id(dataset_id: str | None) -> None:
    """`--dataset-id` a well-formed Hub id, checked before any work: the model card that declares it is built after
    the last step, where a malformed one was refused with the run trained and saved but its card and record not."""
    if dataset_id is None:
        return
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    try:
        validate_repo_id(dataset_id)
    except HFValidationError as err:
        raise CLIError(f"--dataset-id {dataset_id}: not a Hub id ({err})") from None


def _check_lora(rank: int | None) -> None:
    """`--lora` needs PEFT, checked before any work (`apply_lora` found it missing only once the base was loaded)."""
    from importlib.util import find_spec

    if rank is not None and find_spec("peft") is None:
        raise CLIError(f'--lora {rank}: PEFT is not installed (pip install "drivecode_hf[lora]")')


def _check_tokenizer_base(args: argparse.Namespace, given: set[str] | None = None) -> None:
    """Options the run would ignore, refused. `--tokenizer` builds a from-scratch model's tokenizer; a pretrained
    `--base` brings its own, and the option was ignored without a word (the run trained and saved the base's
    tokenizer). So were `--vocab-size` and the from-scratch shape options with a pretrained `--base` (the run
    trained the base's shape), and `--vocab-size` beside `--tokenizer`. `given` (`_given_options`): the options the
    command line gave (None: those are not checked). Not checked on `--resume`, whose options must match the run's
    anyway."""
    if args.resume:
        return
    if args.tokenizer and args.base != "scratch":
        raise CLIError(
            f"--tokenizer {args.tokenizer} is for --base scratch; --base {args.base} uses its own tokenizer (leave "
            "--tokenizer out)"
        )
    shape = ("vocab_size", "hidden_size", "layers", "heads", "intermediate_size")
    shaped = [f"{_option(key)} {getattr(args, key)}" for key in shape if key in (given or ())]
    if shaped and args.base != "scratch":
        raise CLIError(
            f"{', '.join(shaped)}: for --base scratch; --base {args.base} brings its own tokenizer and model shape "
            "(leave them out)"
        )
    if args.tokenizer and "vocab_size" in (given or ()):
        raise CLIError(
            f"--vocab-size {args.vocab_size} is the size of the tokenizer trained on the data; --tokenizer "
            f"{args.tokenizer} brings its own (leave --vocab-size out)"
        )


def _check_model_size(args: argparse.Namespace) -> None:
    """A from-scratch Llama's shape options, checked before any work (the config would refuse them later, with a
    traceback that names no option)."""
    if args.base != "scratch":
        return
    if args.hidden_size % args.heads:
        raise CLIError(f"--hidden-size {args.hidden_size} must be a multiple of --heads {args.heads}")
    if (args.hidden_size // args.heads) % 2:
        raise CLIError(
            f"--hidden-size {args.hidden_size} / --heads {args.heads} = {args.hidden_size // args.heads} per head, "
            "which must be even (rotary position embeddings)"
        )


def _check_chat_template(processor, option: str, source: str) -> None:
    """Refuse a processor without a chat template (`pretrained_base.missing_chat_template`), naming the option."""
    from .pretrained_base import missing_chat_template

    problem = missing_chat_template(processor, source)
    if problem:
        raise CLIError(f"{option} {problem}")


def _cmd_train(args: argparse.Namespace, given: set[str] | None = None) -> int:
    """`drivecode train`. `given` (`_given_options`): the options the command line gave; with `--resume`, the
    others are taken from the run's record (None: none are, and no option is refused as one the run ignores)."""
    out = _check_train_output(args)  # before anything long
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    if rank == 0:
        _hold_train_lock(out)  # before the record is read: no other run can finish or start there meanwhile
    if args.resume and given is not None:
        _resume_defaults(args, given)
    _check_tokenizer_base(args, given)
    _check_model_size(args)
    _check_report_to(args.report_to)
    _check_dataset_id(args.dataset_id)
    _check_lora(args.lora)
    # Read once: checked on --resume, kept in the record.
    digests = {"data_sha256": _data_digest(args.data), "folder_sha256": _folder_digests(args)}
    checkpoint, cut_short = _check_train_record(out, args, digests)
    # (After the record's checks: a --resume from the checkpoint at --max-steps refuses --deepspeed itself.)
    _check_deepspeed(args.deepspeed)
    import torch
    from transformers import AutoTokenizer

    from .atomic_file import write_text_atomic
    from .data import load_driving_dataset
    from .model_card import (
        base_license,
        base_license_terms,
        build_model_card,
        hub_base_model,
        local_base_description,
        results_table,
    )
    from .models.drivecode.pipeline_drivecode import save_drivecode_folder
    from .training.experiment import (
        ModelSize,
        TrainSettings,
        build_model,
        build_processor,
        build_tokenizer,
        count_parameters,
        train_arm,
    )
    from .training.trainer import encode_dataset

    torch.set_num_threads(args.threads)
    data = load_driving_dataset(args.data)
    if "train" not in data or len(data["train"]) == 0:
        raise CLIError(
            f"--data {args.data}: no training samples (a train split is needed; found {sorted(data)})"
        )
    _check_answered(data["train"], args.data)
    train_ds = _text_only(data["train"])
    train = [{"conversations": conv} for conv in train_ds["conversations"]]
    if args.base == "smollm2":
        from .training.smollm2 import load_smollm2
        from .wrapping import wrap_pretrained_lm

        language_model, tokenizer = load_smollm2()
        # (wrapped before the processor adds `<number_token>`, which the wrapper initialises only when new)
        model, tokenizer = wrap_pretrained_lm(language_model, tokenizer, number_mode=args.arm)
        processor = build_processor(tokenizer, args.arm, train)
    elif args.base != "scratch":  # a folder or Hub id: any causal LM or a supported VLM (pretrained_base.py)
        from .pretrained_base import load_training_base

        model, processor = load_training_base(args.base, args.arm, train, seed=args.seed)
    else:
        if args.tokenizer:
            try:
                tokenizer = AutoTokenizer.from_pretrained(args.tokenizer)
            except (OSError, ValueError) as err:  # (huggingface_hub's id errors are ValueErrors)
                raise CLIError(
                    f"--tokenizer {args.tokenizer}: not a tokenizer folder or a reachable Hub id ({err})"
                ) from None
        else:
            tokenizer = build_tokenizer(train, args.vocab_size)
        processor = build_processor(tokenizer, args.arm, train)
        size = ModelSize(hidden_size=args.hidden_size, num_hidden_layers=args.layers, num_attention_heads=args.heads,
                         intermediate_size=args.intermediate_size)  # fmt: skip
        model = build_model(processor, args.arm, size, seed=args.seed)
    if args.base != "scratch" or args.tokenizer:  # (a tokenizer trained here has the package's template)
        _check_chat_template(
            processor, *(("--base", args.base) if args.base != "scratch" else ("--tokenizer", args.tokenizer))
        )
    if args.lora:
        from .pretrained_base import lora_for_training

        model = lora_for_training(model, args.lora)
    # A VLM base on rendered frames keeps the images (raw rows, batched by its processor); else text features.
    from .pretrained_base import DriveCodeVLMCollator, image_training_data, training_prompt_frames

    collator = None
    features = image_training_data(processor, data["train"])
    if features is not None:
        # (training rows checked above, by index; the held-out rows may be questions only)
        collator = DriveCodeVLMCollator(processor, require_answers=False)
    else:
        features = encode_dataset(processor, train_ds)
    # Recorded: `drivecode drive` gives a model trained on rendered frames the same frames (pretrained_base).
    prompt_frames = training_prompt_frames(args.data, with_images=collator is not None)
    test = data.get("test")
    eval_steps = (
        args.eval_steps if args.eval_steps is not None else args.max_steps
    )  # default: once, at the end
    eval_features = generation_samples = None
    if eval_steps and test is not None and len(test) > 0:
        held_out = _text_only(test.select(range(min(args.eval_samples, len(test)))))
        eval_features = (
            encode_dataset(processor, held_out, require_answers=False)  # (scored on generated answers)
            if collator is None
            else image_training_data(processor, test.select(range(len(held_out))), require_answers=False)
        )
        generation_samples = (held_out if collator is None else test.select(range(len(held_out)))).to_list()
        # Before training: a sample the evaluation at the end could not score would fail it after all the steps.
        from .evaluation.metrics import check_scoring_targets

        try:
            check_scoring_targets(
                generation_samples, f"--data {args.data} (test split, evaluated during training)"
            )
        except ValueError as err:
            raise CLIError(f"{err} (--eval-steps 0 trains without evaluating)") from None
    elif eval_steps:
        print(f"no test split in {args.data}: training without evaluation")
        eval_steps = 0
    extra = {}
    if args.deepspeed:
        extra["deepspeed"] = args.deepspeed
    if args.activation_checkpointing:
        extra["activation_checkpointing"] = True
    settings = TrainSettings(max_steps=args.max_steps, batch_size=args.batch_size, learning_rate=args.lr,
                             warmup_ratio=args.warmup_ratio, seed=args.seed, bf16=args.bf16,
                             logging_steps=max(1, args.max_steps // 10), report_to=args.report_to,
                             save_steps=args.save_steps, save_total_limit=args.save_total_limit,
                             eval_steps=eval_steps, extra_args=extra)  # fmt: skip
    spans = _resumed_schedules(out, args.max_steps, _checkpoint_step(checkpoint)) if checkpoint else None
    schedules = {"schedules": spans} if spans else {}  # (in the record: the steps before followed the run's)
    if rank == 0:
        if not args.resume and (out / "trainer").is_dir() and _is_train_output(out):
            import shutil

            for path in (out / "trainer").iterdir():  # checkpoints of the earlier run this one replaces
                if path == out / TRAIN_LOCK:
                    continue
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path)
                else:
                    path.unlink()
        if cut_short:
            _report_cut_short(cut_short, checkpoint)
        _train_record(out, args, "running", **digests, prompt_frames=prompt_frames, **schedules)
    initial_digest = _param_digest(model) if args.write_param_digest else None
    if checkpoint is not None and _checkpoint_step(checkpoint) == args.max_steps and rank == 0:
        # (Killed after its last checkpoint, in its final save: `train_arm` loads that checkpoint's model.)
        print(f"--resume: {checkpoint.name} has reached --max-steps {args.max_steps}: saving its model, with no "
              "step trained")  # fmt: skip
    log = train_arm(model, processor, features, settings, out / "trainer", progress=True,
                    eval_features=eval_features, generation_samples=generation_samples,
                    resume_from_checkpoint=str(checkpoint) if checkpoint else None,
                    data_collator=collator)  # fmt: skip
    if args.write_param_digest:  # used by the DDP test: replicas must end bit-identical
        text = f"world_size={world} initial={initial_digest} final={_param_digest(model)}"
        (out / f"param_digest_rank{rank}.txt").write_text(text)
    if rank == 0:
        _move_eval_metrics_aside(out)
        if args.lora:  # adapters + processor in out/lora_adapter/, the merged model in out/
            from .pretrained_base import finish_lora

            model = finish_lora(model, processor, out)
        elif (out / "lora_adapter").is_dir():  # an earlier --lora run's adapters would pass for this run's
            import shutil

            shutil.rmtree(out / "lora_adapter")
        in_it = out.resolve() == Path.cwd()
        save_drivecode_folder(model, processor, out)
        evals = [e for e in log if "eval_loss" in e]
        final = {  # the last evaluation's finite metrics (NaN: no answer parsed for that field)
            k.removeprefix("eval_"): v
            for k, v in (evals[-1] if evals else {}).items()
            if not (isinstance(v, float) and not math.isfinite(v))
        }
        section = (
            f"Measured during training at step {evals[-1]['step']} on {len(generation_samples)} held-out samples "
            f"(greedy answers; n/a: no answer parsed):\n\n" + results_table({args.arm: final})
            if evals
            else "Not evaluated during training: run `drivecode eval --checkpoint THIS_FOLDER --data DATA`."
        )
        training = (
            f"`drivecode train --arm {args.arm} --base {_shown_base(args.base)}"
            + (
                f" --lora {args.lora}`: LoRA adapters of rank {args.lora} (PEFT), merged into these weights (the "
                "adapters alone: `lora_adapter/`); "
                if args.lora
                else "`: "
            )
            + f"AdamW, lr {args.lr}, cosine schedule, warmup "
            f"{args.warmup_ratio:.0%}, {args.max_steps} steps"
            f"{_schedules_text(spans, args.max_steps) if spans else ''} of batch {args.batch_size} per device on "
            f"{world} process(es), seed {args.seed}."
        )
        scenarios = sorted(set(train_ds["scenario"])) if "scenario" in train_ds.column_names else ["unknown"]
        card = build_model_card(number_mode=args.arm, metrics=final, results_section=section, training=training,
                                parameters=count_parameters(model), n_train=len(train_ds), scenarios=scenarios,
                                base_model=(hub_id := hub_base_model(args.base)), dataset_id=args.dataset_id,
                                base_description=None if hub_id else local_base_description(args.base),
                                vision=hasattr(processor, "vlm_processor"),
                                license=(license_ := base_license(args.base)),
                                license_terms=base_license_terms(args.base),
                                example_prompt=_example_prompt(test if test is not None else data["train"],
                                                               images=collator is not None))  # fmt: skip
        write_text_atomic(out / "README.md", str(card))  # (what `card.save` writes, whole or not at all)
        if license_ is None:
            print(f"note: the model card declares no license: the weights carry {args.base}'s; add its `license` "
                  f"to {out / 'README.md'} before pushing to the Hub")  # fmt: skip
        _train_record(out, args, "complete", **digests, prompt_frames=prompt_frames, final_eval=final,
                      log_history=log, **schedules)  # fmt: skip
        print(f"saved the {args.arm} arm to {out} (model card: {out / 'README.md'})")
        if in_it:  # (the process's own current folder is the deleted one now)
            print(
                f"note: {out} was replaced by a new folder: a shell in it sees the old, deleted one; cd to it again"
            )
    _leave_process_group()
    return 0


def _move_eval_metrics_aside(out: Path) -> None:
    """Rename each `drivecode eval` metrics file in `out` (`drivecode eval --output RUN/metrics.json`) to
    `NAME.old-model.json` (`-2`, ... if taken), with a note, before this run saves its model there: the save carries
    the folder's files that are no part of a checkpoint over into the new folder, where those would pass for the new
    model's metrics. Kept, not deleted (they are the user's); before the save, so that a save that fails leaves
    them renamed beside the model they describe rather than beside one they do not. (Those an earlier run moved
    aside already say so in their names.)"""
    import re

    for path in sorted(out.iterdir()):
        if re.search(r"\.old-model(-\d+)?$", path.stem) or path.name == TRAIN_RECORD:
            continue
        if not path.is_file() or not _is_eval_metrics(path):
            continue
        stem, suffix = path.stem, path.suffix
        aside = next(
            candidate
            for n in range(1, 10_000)
            if not (candidate := out / f"{stem}.old-model{'' if n == 1 else f'-{n}'}{suffix}").exists()
        )
        path.rename(aside)
        print(f"note: {path} (a `drivecode eval` output written before this run) describes the model this run "
              f"replaces, not the one it saves: moved it to {aside.name}")  # fmt: skip


def _leave_process_group() -> None:
    """Under torchrun: every process waits for rank 0's save, then leaves the process group. (A process that exits
    with gloo's threads still running may abort, "terminate called without an active exception", and torchrun
    then reports the finished run as failed.)"""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def _shown_base(base: str) -> str:
    """`--base` as the model card shows it: a local folder by its name (its path is the user's machine's)."""
    path = Path(base).expanduser()
    return path.resolve().name if base not in ("scratch", "smollm2") and path.exists() else base


def _example_prompt(dataset, images: bool = False) -> str | None:
    """The first human turn of `dataset` (LLaVA-format rows), for the model card's pipeline example, as the model
    was trained on it: with its `<image>` placeholders for a VLM trained on the frames (`images`; the example then
    passes one image each), without them for a model that read the text alone (`_text_only`); None when there is
    none."""
    if dataset is None or len(dataset) == 0 or "conversations" not in dataset.column_names:
        return None
    turn = next((t for t in dataset[0]["conversations"] if t.get("from") == "human"), None)
    value = turn.get("value") if turn else None
    if not isinstance(value, str):
        return None
    return (value if images else _without_image_placeholders([turn])[0]["value"]) or None


def _check_eval_extras(args: argparse.Namespace, samples: list[dict]) -> None:
    """The optional packages `eval` will need for these samples and options, checked before any answer is made."""
    from importlib.util import find_spec

    if find_spec("pycocoevalcap") is None:
        from .evaluation.answers import scored_turns

        if any((s["targets"] or {}).get("justification") for s in samples):
            raise CLIError(
                f"--data {args.data}: the {args.split} split's justifications are scored with BLEU / CIDEr, which "
                'need pycocoevalcap: pip install "drivecode_hf[metrics]"'
            )
        # (the questions scored as text, found here only without the package: `answer_samples` finds them again)
        plans = (scored_turns(s["conversations"], s["targets"], text_answers=True) for s in samples)
        if args.text_answers and any(turn.reference is not None for plan in plans for turn in plan):
            raise CLIError(
                f"--data {args.data}: the {args.split} split has questions that give no target, whose answers are "
                'scored as text with BLEU / CIDEr, which need pycocoevalcap: pip install "drivecode_hf[metrics]" '
                "(or pass --no-text-answers)"
            )
    if args.probe and find_spec("highway_env") is None:
        raise CLIError(f'--probe {args.probe} drives highway-env scenes: pip install "drivecode_hf[sim]"')


def _is_eval_metrics(path: Path) -> bool:
    """Whether `path` holds what `drivecode eval --output` writes (a JSON object with its counts), which a new
    evaluation may replace."""
    try:
        if path.stat().st_size > 1 << 20:  # (a metrics file is a few KiB; a data split may be GiBs)
            return False
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(metrics, dict) and {"n", "n_evaluated", "parse_failures"} <= set(metrics)


def _cmd_eval(args: argparse.Namespace) -> int:
    from .driving.cli import check_device

    check_device(args.device)
    if args.output:
        parent = Path(args.output).expanduser().parent
        if not parent.is_dir():
            raise CLIError(f"--output {args.output}: folder {parent} does not exist")
        written = Path(args.output).expanduser().resolve()
        if Path(args.data).expanduser().resolve() in written.parents:  # (a split there would be corrupted)
            raise CLIError(
                f"--output {args.output} is inside the --data folder {args.data}; write the metrics elsewhere"
            )
        from .models.drivecode.pipeline_drivecode import _is_checkpoint_part

        in_checkpoint = Path(args.checkpoint).expanduser().resolve() == written.parent
        if in_checkpoint and (
            _is_checkpoint_part(written.name) or written.name in ("README.md", TRAIN_RECORD)
        ):
            raise CLIError(
                f"--output {args.output} would replace a file of the --checkpoint folder {args.checkpoint}; choose "
                "another name (e.g. metrics.json there) or another folder"
            )
        if written.is_dir():
            raise CLIError(f"--output {args.output} is a folder; give a file name (e.g. metrics.json)")
        if written.is_file() and not args.overwrite and not _is_eval_metrics(written):
            raise CLIError(
                f"--output {args.output} exists and is not an earlier `drivecode eval` metrics file; choose "
                "another name, or pass --overwrite to replace it"
            )
        if not os.access(parent, os.W_OK):
            raise CLIError(f"--output {args.output}: cannot write in {parent}")
    from .data import load_driving_dataset
    from .evaluation.answers import parse_answers
    from .evaluation.metrics import check_scoring_targets, evaluate_predictions, text_metrics, tokenize
    from .training.experiment import answer_samples, generate_answers

    raw_split = load_driving_dataset(args.data, split=args.split)
    split = _text_only(raw_split, drop_placeholders=False)  # (whether to drop them depends on the model)
    if len(split) == 0:
        raise CLIError(f"--split {args.split} of {args.data} holds no samples: nothing to evaluate")
    if "targets" not in split.column_names:
        raise CLIError(
            f"--split {args.split} of {args.data}: rows have no 'targets' to score answers against"
        )
    samples = split.select(range(min(len(split), args.max_samples or len(split)))).to_list()
    check_scoring_targets(samples, f"--data {args.data} (split {args.split})")
    _check_eval_extras(args, samples)  # before the model loads and answers
    from .pretrained_base import load_checkpoint, ran_in

    model, processor = load_checkpoint(args.checkpoint, args.device, args.dtype)
    _check_chat_template(processor, "--checkpoint", args.checkpoint)
    # A wrapped pretrained VLM answers with the frames; a text-only model on rendered rows reads the prompts
    # without their `<image>` placeholders, as it was trained (a model with its own vision path keeps them).
    if hasattr(processor, "vlm_processor") and "images" in raw_split.column_names:
        samples = raw_split.select(range(len(samples))).to_list()
    elif getattr(processor, "image_processor", None) is None:
        samples = [{**s, "conversations": _without_image_placeholders(s["conversations"])} for s in samples]
    # Each field from the answer to the question that asks for it (one question per generated row; a BDD-X row's
    # action, why and speed / turning-angle questions in turn, each after the turns before it).
    # With --text-answers (default), every other question with a reference answer too (OmniDrive's scene questions:
    # Table II's text answering), scored as text.
    answers = answer_samples(
        model, processor, samples, text_answers=args.text_answers, batch_size=args.batch_size,
        max_new_tokens=args.max_new_tokens,
    )  # fmt: skip
    parsed, result = answers.parsed, answers.result
    targets = [s["targets"] or {} for s in samples]  # (a row without targets is scored on no field)
    metrics = evaluate_predictions(parsed, targets)
    # Text metrics on the samples whose target has a justification (loaders write null where a format has none),
    # one with a word: text_metrics refuses a reference of punctuation only ("..."), after every answer was made.
    scored = [
        (p.justification or "", t["justification"])
        for p, t in zip(parsed, targets)
        if t.get("justification") and tokenize(t["justification"])
    ]
    if scored:
        metrics.update(text_metrics([answer for answer, _ in scored], [target for _, target in scored]))
    metrics["text_metrics_n"] = len(scored)
    text_answers = [
        (generated, reference) for generated, reference in answers.text_answers if tokenize(reference)
    ]
    if text_answers:
        scores = text_metrics([g for g, _ in text_answers], [r for _, r in text_answers])
        metrics.update(answer_bleu4=scores["bleu4"], answer_cider=scores["cider"])
    metrics["answer_text_n"] = len(text_answers)
    metrics.update(result.summary())
    # What it ran in (`--dtype auto` is the checkpoint's): accuracy and ms_per_answer depend on both.
    metrics.update(ran_in(model))
    if args.probe:
        from .data.highway import sensitivity_probe_scenes
        from .evaluation.probe import probe_responses, probe_samples

        rows = sensitivity_probe_scenes(args.probe)
        answers = generate_answers(
            model,
            processor,
            probe_samples(rows),
            batch_size=args.batch_size,
            max_new_tokens=args.max_new_tokens,
            desc="probe",
        )
        metrics["probe"] = probe_responses(rows, parse_answers(answers.texts))
    from .evaluation.report import json_safe

    metrics = json_safe(metrics)
    text = json.dumps(metrics, indent=2, allow_nan=False)
    if args.output:
        from .atomic_file import write_text_atomic

        write_text_atomic(Path(args.output).expanduser(), text)  # (a failed write keeps the earlier metrics)
    keys = (
        "speed_rmse",
        "steer_rmse",
        "waypoint_l2",
        "heading_error",
        "parse_failures",
        "n",
        "mean_decode_steps",
        "device",
        "dtype",
    )
    summary = {k: metrics.get(k) for k in keys}
    # The text metrics where there were texts to score (justifications; questions scored as text).
    summary.update(
        {k: metrics[k] for k in ("bleu4", "cider", "answer_bleu4", "answer_cider") if k in metrics}
    )
    if "probe" in metrics:
        summary["probe_ratio_to_expert"] = {f: r["ratio"] for f, r in metrics["probe"].items()}
    print(json.dumps(summary, indent=2))
    return 0


def _demo_output(args: argparse.Namespace) -> str:
    return "vision_demo_output" if args.vision and args.output == "demo_output" else args.output


def _demo_results_kind(folder: Path) -> str | None:
    """Which demo's results lie in `folder`: "text" (`drivecode demo`'s `results.json`: the demo's `settings` and
    its "arms"), "vision" (`--vision`'s: "test_loss"), None for none (not any `results.json`: `drivecode drive`
    writes one too)."""
    try:
        results = json.loads((folder / "results.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(results, dict) or not isinstance(results.get("settings"), dict):
        return None
    return "text" if "arms" in results else "vision" if "test_loss" in results else None


def _is_demo_output(folder: Path) -> bool:
    """An earlier `drivecode demo` (or `--vision`) output: its results (`_demo_results_kind`), or the work a
    crashed one left."""
    return (folder / "work" / "arms").is_dir() or _demo_results_kind(folder) is not None


def saved_arm_runs(folder: str | os.PathLike) -> list[str]:
    """The arm runs an earlier `drivecode demo` saved in `folder/work/arms/` (a `NAME.json` result beside its
    `NAME/` weights, as `demo._run_arm` leaves a finished one): what `--resume` may reuse."""
    arms = Path(folder) / "work" / "arms"
    try:
        return sorted(p.stem for p in arms.glob("*.json") if (arms / p.stem).is_dir())
    except OSError:
        return []


def check_demo_rerun(
    folder: str | os.PathLike,
    resume: bool,
    overwrite: bool,
    flags: tuple[str, str] = ("--resume", "--overwrite"),
    vision: bool = False,
) -> None:
    """A demo output holding arm runs an earlier call finished is trained into again only with `--resume` (reuse
    those that match) or `--overwrite` (train them all again, replacing them): without either, a call that forgot
    `--resume` replaced hours of trained arms without a word (as `train` asks `--overwrite` for a finished run).
    The results of the other kind of demo (`vision`: this call is `--vision`'s), and for `--vision` (which has no
    `--resume`) those of an earlier `--vision` call, are replaced only with `--overwrite`: each writes its own
    `results.json` and `checkpoint/` over them.
    `flags`: the names of the two options in the message (`run_demo`'s parameters for a Python caller)."""
    if overwrite:
        return
    kind = _demo_results_kind(Path(folder))
    if kind == "vision" or (vision and kind == "text"):
        earlier = "`drivecode demo --vision`" if kind == "vision" else "`drivecode demo`"
        again = "train it again (replacing them)" if vision and kind == "vision" else "replace them"
        raise FileExistsError(
            f"demo{' --vision' if vision else ''}: {folder} holds the results of an earlier {earlier} "
            f"(results.json, checkpoint/); pass {flags[1]} to {again}, or give another output folder"
        )
    if resume or vision:
        return
    runs = saved_arm_runs(folder)
    if runs:
        shown = ", ".join(runs[:6]) + (", ..." if len(runs) > 6 else "")
        raise FileExistsError(
            f"demo: {folder} holds {len(runs)} arm run(s) an earlier call finished ({Path(folder) / 'work' / 'arms'}:"
            f" {shown}); pass {flags[0]} to reuse those made with this call's settings, data and code (and train "
            f"the rest), or {flags[1]} to train them all again (replacing them)"
        )


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.vision and args.extra_data:
        raise CLIError("--extra-data adds rows to the text demo's data; the --vision demo does not take it")
    if args.vision:
        # (the vision demo trains one arm once, with its own closed loop: these options are the text demo's)
        text_only = ("train_seeds", "jobs", "drive_episodes", "resume", "reuse_other_code")
        given = [f"--{n.replace('_', '-')}" for n in text_only
                 if getattr(args, n) is not None and getattr(args, n) is not False]  # fmt: skip
        if given:
            raise CLIError(
                f"{', '.join(given)}: options of the text demo; the --vision demo does not take them"
            )
    if args.reuse_other_code and not args.resume and not args.vision:
        raise CLIError("--reuse-other-code reuses the arm runs of an earlier call: it needs --resume")
    # With --resume too: the folder must be an earlier demo output (or new), never one of other files.
    # (The launcher's `precheck` did it already; `python -m drivecode_hf.cli` did not.)
    from .data.dataset_io import check_output_dir

    check_output_dir(_demo_output(args), overwrite=args.overwrite, owned=_is_demo_output, what="--output")
    check_demo_rerun(_demo_output(args), resume=args.resume, overwrite=args.overwrite, vision=args.vision)
    if args.vision:
        from .vision_demo import run_vision_demo

        run_vision_demo(
            _demo_output(args),
            tiny=args.tiny,
            overwrite=args.overwrite,
            max_steps=args.steps,
            n_episodes=args.episodes,
            seed=args.seed,
        )
        return 0
    from .demo import DemoSettings, run_demo, with_overrides

    settings = DemoSettings.tiny() if args.tiny else DemoSettings()
    settings = with_overrides(
        settings,
        jobs=args.jobs,
        seed=args.seed,
        n_episodes=args.episodes,
        train_seeds=args.train_seeds,
        closed_loop_episodes=args.drive_episodes,
        extra_train_data=str(Path(args.extra_data).resolve()) if args.extra_data else None,
    )
    if args.steps is not None:
        from dataclasses import replace

        settings = replace(settings, train=replace(settings.train, max_steps=args.steps))
    run_demo(
        args.output,
        settings,
        resume=args.resume,
        overwrite=args.overwrite,
        reuse_other_code=args.reuse_other_code,
    )
    return 0


# ----------------------------------------------------------------------------------------------------------
class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none to show (required options, flags, None)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        # `is`, not `in`: a default of 0 or 0.0 equals False and must still be shown.
        if action.required or any(action.default is v for v in (None, False, argparse.SUPPRESS)):
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """Every parser of the command shows defaults in `--help`."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser(suppress_defaults: dict[str, list[str]] | None = None) -> argparse.ArgumentParser:
    """The `drivecode` parser. `suppress_defaults` (`{command: [dest, ...]}`): those options of those commands get
    a marker for a default instead, so that a parse shows which were given (`_given_options`)."""
    parser = _Parser(prog="drivecode", description=__doc__.splitlines()[0])

    def suppressed(command: str) -> dict[str, object]:
        return dict.fromkeys((suppress_defaults or {}).get(command, ()), _NOT_GIVEN)

    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("data", help="generate rule-based driving data with highway-env")
    p.add_argument(
        "--output",
        required=True,
        help="new or empty folder (or an earlier `drivecode data` output) for train.json, test.json, README.md, "
        "meta.json",
    )
    p.add_argument("--overwrite", action="store_true", help="replace --output even if it holds other files")
    p.add_argument("--episodes", type=_positive_int, default=40, help="episodes over all scenarios")
    p.add_argument("--steps", type=_positive_int, default=60, help="policy steps per episode (0.5 s each)")
    p.add_argument(
        "--scenarios", nargs="+", default=["highway", "merge"], help="keys of drivecode_hf.data.SCENARIOS"
    )
    p.add_argument(
        "--seed", type=_non_negative_int, default=0, help="base seed (env seed = seed * 1000003 + episode)"
    )
    p.add_argument(
        "--test-fraction", type=_fraction, default=0.2, help="fraction of episodes in the test split"
    )
    p.add_argument("--render", action="store_true", help="also save camera-like frames (for the vision arm)")
    g = p.add_argument_group(
        "interventions (DART-style, labelled by the clean expert; `drivecode demo` uses what DemoSettings says)"
    )
    g.add_argument(
        "--lead-fraction",
        type=_probability,
        default=0.0,
        help="probability per 6 s segment of a car placed ahead in the ego's lane (gap U(6, 60) m)",
    )
    g.add_argument(
        "--perturb-fraction",
        type=_probability,
        default=0.0,
        help="probability per 6 s segment of pushing the ego off its lane centre (offset N(0, 0.7 m), "
        "heading N(0, 2 deg))",
    )
    g.add_argument(
        "--copy-fraction",
        type=_probability,
        default=0.0,
        help="probability per train state of one more sample from a copy of the scene with the ego pushed",
    )
    p.set_defaults(func=_cmd_data, **suppressed("data"))

    p = sub.add_parser("train", help="train one arm with the HF Trainer (works under torchrun / accelerate)")
    p.add_argument("--data", required=True, type=_data_folder, help=DATA_HELP)
    p.add_argument(
        "--output", required=True, help="new or empty folder (or an earlier `drivecode train` output)"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="write into --output even if it holds other files or a finished run (which it replaces)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --output from its last complete checkpoint, with its data and the arguments it "
        "started with unless given again (those that build the model must match); a finished run only with a "
        "larger --max-steps",
    )
    p.add_argument("--arm", default="drivecode", choices=["drivecode", "text", "xval", "variant", "variant2"],
                   help="number mode")  # fmt: skip
    p.add_argument(
        "--base",
        default="scratch",
        help="scratch, smollm2, or a folder / Hub id of any causal LM or a supported VLM (LLaVA-NeXT)",
    )
    p.add_argument(
        "--lora",
        type=_positive_int,
        default=None,
        metavar="R",
        help="train LoRA adapters of rank R (PEFT; number path and new tokens fully trained)",
    )
    p.add_argument(
        "--tokenizer",
        default=None,
        help="--base scratch: a tokenizer folder (default: train one on the data)",
    )
    p.add_argument(
        "--vocab-size", type=_positive_int, default=768, help="vocabulary of the trained tokenizer"
    )
    p.add_argument("--hidden-size", type=_positive_int, default=128, help="from-scratch Llama: hidden size")
    p.add_argument("--layers", type=_positive_int, default=4, help="from-scratch Llama: layers")
    p.add_argument("--heads", type=_positive_int, default=4, help="from-scratch Llama: attention heads")
    p.add_argument(
        "--intermediate-size", type=_positive_int, default=384, help="from-scratch Llama: MLP size"
    )
    p.add_argument("--max-steps", type=_positive_int, default=500, help="optimiser steps")
    p.add_argument("--batch-size", type=_positive_int, default=16, help="per-device batch size")
    p.add_argument("--lr", type=_positive_float, default=2e-3, help="peak learning rate (AdamW, cosine)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="initialisation and data-order seed")
    p.add_argument("--warmup-ratio", type=_fraction, default=0.03, help="warmup as a fraction of --max-steps")
    p.add_argument("--save-steps", type=_non_negative_int, default=500,
                   help="save a resumable checkpoint under OUTPUT/trainer every N steps (0: never)")  # fmt: skip
    p.add_argument("--save-total-limit", type=_positive_int, default=2, help="checkpoints kept")
    p.add_argument("--eval-steps", type=_non_negative_int, default=None,
                   help="evaluate on the test split every N steps: eval loss and the paper's metrics on generated "
                   "answers (default: once, at the end; 0: never)")  # fmt: skip
    p.add_argument(
        "--eval-samples", type=_positive_int, default=32, help="test samples used at each evaluation"
    )
    p.add_argument("--report-to", nargs="+", default=["none"],
                   help="Trainer loggers: tensorboard, wandb, mlflow, trackio, all, none (each must be installed)")  # fmt: skip
    p.add_argument("--dataset-id", default=None,
                   help="Hub id of the training data (after pushing it), declared in the model card")  # fmt: skip
    p.add_argument("--bf16", action="store_true", help="bf16 mixed precision (the number path stays fp32)")
    p.add_argument("--activation-checkpointing", action="store_true", help="gradient checkpointing in the LM")
    p.add_argument(
        "--deepspeed", default=None, help="a DeepSpeed config, e.g. examples/configs/deepspeed_zero2.json"
    )
    p.add_argument("--threads", type=_positive_int, default=1, help="torch CPU threads")
    p.add_argument("--write-param-digest", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_train, **suppressed("train"))

    p = sub.add_parser("eval", help="evaluate a checkpoint folder on a data split")
    p.add_argument("--checkpoint", required=True, type=_model_folder, help="a saved model folder")
    p.add_argument("--data", required=True, type=_data_folder, help=DATA_HELP)
    p.add_argument("--split", default="test", help="split to evaluate")
    p.add_argument("--max-samples", type=_positive_int, default=None, help="first N samples (default: all)")
    p.add_argument(
        "--text-answers",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also answer the questions that give no target (an OmniDrive scene question), scored against their "
        "reference answers with BLEU-4 / CIDEr (answer_bleu4, answer_cider; the paper's Table II text answering)",
    )
    p.add_argument("--batch-size", type=_positive_int, default=64, help="prompts generated together")
    p.add_argument("--max-new-tokens", type=_positive_int, default=200, help="answer length limit")
    p.add_argument("--output", default=None, help="write all metrics to this JSON file")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="let --output replace an existing file that is not an earlier `drivecode eval` metrics file",
    )
    p.add_argument("--device", default=None, help="torch device to evaluate on (default: cpu)")
    p.add_argument(
        "--dtype",
        default="auto",
        choices=["auto", "float32", "bfloat16", "float16"],
        help="weights dtype (the number path stays fp32)",
    )
    p.add_argument(
        "--probe",
        type=_non_negative_int,
        default=0,
        metavar="SCENES",
        help="also run the number-sensitivity probe on this many simulator scenes (needs the sim extra; "
        "0 skips it): how the predicted speed moves with the leader's gap and closing speed, and the plan with "
        "the ego's offset and heading, next to the expert's response on the same scenes",
    )
    p.set_defaults(func=_cmd_eval, **suppressed("eval"))

    p = sub.add_parser(
        "demo", help="the paper's comparison end to end: data, 3 arms, tables, plot, checkpoint"
    )
    p.add_argument("--tiny", action="store_true", help="a < 2 min smoke run")
    p.add_argument(
        "--vision",
        action="store_true",
        help="instead: train a small vision arm (tiny SigLIP from scratch) on rendered highway-env clips",
    )
    p.add_argument(
        "--output",
        default="demo_output",
        help="new or empty folder, or an earlier demo's output (default for --vision: vision_demo_output)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="write into --output even if it holds other files; without --resume: train the arm runs an earlier "
        "call finished there again, replacing them (a folder holding such runs takes --resume or --overwrite); "
        "the results of an earlier --vision call (for --vision: of any earlier demo) are replaced only with it",
    )
    p.add_argument(
        "--jobs",
        type=_positive_int,
        default=None,
        help="arms trained in parallel processes (default: one per arm)",
    )
    # Their defaults are the job's (the main job, --tiny, --vision); results.json's "settings" has the values used.
    job_default = " (default: the job's own, as results.json's settings record)"
    p.add_argument("--steps", type=_positive_int, default=None, help="training steps per arm" + job_default)
    p.add_argument(
        "--episodes", type=_positive_int, default=None, help="episodes of generated data" + job_default
    )
    p.add_argument(
        "--seed", type=_non_negative_int, default=None, help="seed of data and initialisation" + job_default
    )
    p.add_argument(
        "--train-seeds",
        type=_positive_int,
        default=None,
        help="train every arm N times (seeds 0..N-1): means, t-intervals over seeds, paired differences "
        "(default: 1)",
    )
    p.add_argument(
        "--drive-episodes",
        type=_non_negative_int,
        default=None,
        help="closed-loop episodes per scenario and training seed (0 skips the closed loop; default: 3, 2 with "
        "--tiny)",
    )
    p.add_argument(
        "--extra-data",
        type=_data_folder,
        default=None,
        help="a data folder whose train rows (those the generated data lacks) join the train split, "
        "e.g. a `drivecode dagger` output",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="reuse the arm runs a previous call with the same settings and data finished in --output "
        "(OUTPUT/work/arms/*.json), train the rest; a run that differs only in the closed-loop settings "
        "(--drive-episodes) keeps its weights and is driven again. Only runs made by the same code (this "
        "package's version and source, torch, transformers, highway-env): one made by other code is refused, "
        "naming what changed; so is a finished run that it would train again (other settings or data), naming "
        "each setting old -> new (with --overwrite too: those are trained again, replacing them)",
    )
    p.add_argument(
        "--reuse-other-code",
        action="store_true",
        help="with --resume: reuse the saved arm runs made by other code all the same (results.json's "
        "reused_other_code and results.md name them)",
    )
    p.set_defaults(func=_cmd_demo, **suppressed("demo"))

    from .driving.cli import add_dagger_parser, add_drive_parser  # highway-env is imported when they run

    add_drive_parser(sub)
    add_dagger_parser(sub)
    return parser


def _user_error(args: argparse.Namespace, err: BaseException) -> int:
    # Missing or unwritable paths, folders holding other files, bad values, malformed data files, a missing
    # optional extra: the messages name the value and the place (or the extra); a traceback would only hide them.
    if os.environ.get("DRIVECODE_TRACEBACK") == "1":
        raise err
    message = " ".join(str(err).split()) or type(err).__name__
    print(f"drivecode {args.command}: error: {message}", file=sys.stderr)
    return 2


def precheck(args: argparse.Namespace, argv: list[str] | None = None) -> int | None:
    """The output-folder checks of `data` and `train`, which need only the standard library: the launcher runs
    them before importing the package, so a refused folder is reported at once. Returns 2 on a refusal.

    `argv`: the command line `args` was parsed from; with it, `train --resume` is checked too (`_precheck_resume`).
    """
    try:
        if args.command == "train" and args.resume and argv is not None:
            _precheck_resume(args, argv)
        if args.command == "demo" or (
            args.command in ("data", "train") and not getattr(args, "resume", False)
        ):
            from .data.dataset_io import check_output_dir, check_unedited, is_driving_dataset

            if args.command == "train":
                _check_left_aside(args)

            owned = {
                "data": lambda folder: is_driving_dataset(folder) and check_unedited(folder),
                "train": _owned_by_train,
                "demo": _is_demo_output,
            }[args.command]
            what = "data folder" if args.command == "data" else "--output"
            output = _demo_output(args) if args.command == "demo" else args.output
            check_output_dir(output, overwrite=args.overwrite, owned=owned, what=what)
            if args.command == "train":
                _check_finished_run(args)
            if args.command == "demo":
                check_demo_rerun(output, resume=args.resume, overwrite=args.overwrite, vision=args.vision)
    except (CLIError, OSError, ValueError) as err:
        return _user_error(args, err)
    return None


def _precheck_resume(args: argparse.Namespace, argv: list[str]) -> None:
    """`train --resume`'s output checks and its refusal of a finished run that it would not take further
    (`_check_nothing_left`), with the options the command would take from the run's record. Read without the train
    lock: `_cmd_train` checks the record again under it."""
    import contextlib
    import io

    out = _check_train_output(args)
    record = _read_train_record(out, "--resume needs the arguments and data digest it records")
    resumed = argparse.Namespace(**vars(args))
    with contextlib.redirect_stdout(io.StringIO()):  # (the command says which options it takes)
        _resume_defaults(resumed, _given_options(argv, args))
    _check_nothing_left(out, resumed, record)


class _Terminated(BaseException):
    """SIGTERM (a `kill`, a scheduler) raised in `data` / `dagger`, so that their cleanup runs as on Ctrl-C: the
    hidden staging folder is removed."""


def _on_sigterm(signum, frame):
    raise _Terminated


def main(argv: list[str] | None = None) -> int:
    _offline_defaults()
    parser = build_parser()
    args = parser.parse_args(argv)
    # For the commands that write a data folder through a hidden staging folder. Not `demo`: its arms train in
    # spawned processes, which the signal does not reach, and leaving the pool would wait for them all.
    handles = args.command in ("data", "dagger") and threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if handles else None
    try:
        if args.command == "train":  # (with --resume, what was not given comes from the run's record)
            return _cmd_train(args, given=_given_options(argv, args))
        return args.func(args)
    except (CLIError, OSError, ValueError) as err:
        return _user_error(args, err)
    except ImportError as err:
        if "pip install" not in str(err):  # not a missing optional package (its hint says what to install)
            raise
        return _user_error(args, err)
    except KeyboardInterrupt:
        print(f"drivecode {args.command}: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print(f"drivecode {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        _release_train_lock()  # a train run's lock ends with the command (the process may run another)
        if handles:  # (None: the handler was not Python's; the default's)
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


if __name__ == "__main__":
    sys.exit(main())
