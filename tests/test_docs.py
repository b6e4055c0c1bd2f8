"""The README and docs/ show what works: their Python parses, their `drivecode` commands parse, the quickstart runs."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])


def fenced_blocks(text: str, languages: tuple[str, ...]) -> list[str]:
    """The bodies of a page's fenced code blocks whose language is one of `languages` ("" for unlabelled)."""
    blocks, current, language = [], None, ""
    for line in text.splitlines():
        if line.startswith("```"):
            if current is None:
                current, language = [], line[3:].strip()
            else:
                if language in languages:
                    blocks.append("\n".join(current) + "\n")
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def python_blocks(text: str) -> list[str]:
    return fenced_blocks(text, ("python",))


def test_the_pages_hold_python_to_check():
    assert len(PAGES) >= 5 and sum(len(python_blocks(page.read_text())) for page in PAGES) >= 15


@pytest.mark.parametrize("page", PAGES, ids=lambda page: page.name)
def test_every_python_block_parses(page: Path):
    for number, block in enumerate(python_blocks(page.read_text()), start=1):
        try:
            ast.parse(block)
        except SyntaxError as error:
            line = block.splitlines()[error.lineno - 1] if error.lineno else ""
            pytest.fail(
                f"{page.name}: python block {number}, line {error.lineno}: {error.msg}: {line.strip()!r}"
            )


def test_the_check_catches_an_elision_inside_a_call():
    (block,) = python_blocks("```python\nconfig = dict(a=1, ...)\n```\n")
    with pytest.raises(SyntaxError):
        ast.parse(block)


def test_the_names_the_python_blocks_import_exist():
    # A block copied as it stands fails at its first line when a name it imports from this package or
    # transformers was renamed or moved (parsing alone does not see it).
    import importlib

    checked, missing = 0, []
    for page in PAGES:
        for block in python_blocks(page.read_text()):
            for node in ast.walk(ast.parse(block)):
                if not (isinstance(node, ast.ImportFrom) and node.module):
                    continue
                if node.module.split(".")[0] not in ("drivecode_hf", "transformers"):
                    continue
                module = importlib.import_module(node.module)
                for alias in node.names:
                    checked += 1
                    if not hasattr(module, alias.name):
                        missing.append(f"{page.name}: from {node.module} import {alias.name}")
    assert checked >= 30 and not missing, missing


def test_the_quickstart_script_runs_and_its_pipeline_answers_as_generate_does():
    # examples/quickstart.py is the README's quickstart as a script; --tiny trains a random Llama (~15 s).
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py"), "--tiny"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = dict(line.split(":", 1) for line in proc.stdout.splitlines() if ":" in line)
    generated = lines["generated"].strip()
    pipeline_out = ast.literal_eval(lines["pipeline"].strip())
    assert generated.startswith("Speed:") and pipeline_out["generated_text"] == generated
    # Trained on "Speed: 22.2 m/s.", the number head says it back (22.15 on this project's machines).
    (speed,) = pipeline_out["numbers"]
    assert abs(speed - 22.2) < 1.0, generated


FOLDER_OPTIONS = ("--data", "--extra-data", "--checkpoint", "--model")


def shell_blocks(text: str) -> list[str]:
    """The ```bash (or unlabelled) blocks of a page, continuation lines joined."""
    return [re.sub(r"\\\n\s*", " ", block) for block in fenced_blocks(text, ("bash", "sh", ""))]


def documented_commands() -> list[tuple[str, str]]:
    """`(page, command)` for each `drivecode ...` line of the pages' shell blocks, without its comment; the lines
    that show optional flags in brackets or elide with `...` are left out."""
    found = []
    for page in PAGES:
        for block in shell_blocks(page.read_text()):
            for line in block.splitlines():
                match = re.search(r"(?:^|&&\s*)(drivecode\s+[a-z][^#&]*)", line.strip())
                if match and "[" not in match.group(1) and "..." not in match.group(1):
                    found.append((page.name, match.group(1).strip()))
    return found


def test_the_pages_show_drivecode_commands():
    commands = documented_commands()
    assert len(commands) >= 15 and {"README.md", "pretrained_vlm.md"} <= {page for page, _ in commands}


@pytest.mark.parametrize(("page", "command"), documented_commands(), ids=lambda v: v[:60])
def test_every_documented_drivecode_command_parses(page: str, command: str, tmp_path, monkeypatch):
    # The command's flags and values are what `drivecode` accepts (parsed, not run); the folders it reads are
    # made first, as the page's earlier commands would have.
    import shlex

    from drivecode_hf.cli import build_parser

    monkeypatch.chdir(tmp_path)
    argv = shlex.split(command)[1:]
    for option, value in zip(argv, argv[1:]):
        if option in FOLDER_OPTIONS:
            folder = tmp_path / value.split("=", 1)[-1]
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "config.json").write_text("{}")
    try:
        build_parser().parse_args(argv)
    except SystemExit as error:
        pytest.fail(f"{page}: `{command}` does not parse (exit {error.code})")


def inline_command_flags(text: str) -> list[tuple[str, str, str]]:
    """`(command, flag, span)` for each `--flag` of an inline code span that names a `drivecode` command in the
    prose (`drivecode eval --probe 16`, `demo --extra-data FOLDER`); the shell blocks are parsed whole above."""
    found = []
    for match in re.finditer(r"`(?:drivecode\s+)?(data|train|eval|demo|drive|dagger)\s+(--[^`]*)`", text):
        for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", match.group(2)):
            found.append((match.group(1), flag, match.group(0)))
    return found


def test_every_flag_the_prose_gives_a_command_is_one_of_its_flags():
    # The prose names flags in inline spans too (`drivecode train --dataset-id ...`, `eval --output`), which the
    # command check above does not see: each must be a flag of that very subcommand.
    import argparse

    from drivecode_hf.cli import build_parser

    (subparsers,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    flags = {name: set(p._option_string_actions) for name, p in subparsers.choices.items()}
    found = [(page.name, *item) for page in PAGES for item in inline_command_flags(page.read_text())]
    assert len(found) >= 25
    assert not [f for f in found if f[2] not in flags[f[1]]], [f for f in found if f[2] not in flags[f[1]]]
    # The scan finds a flag of another command, written across a line break too.
    assert inline_command_flags("`drivecode eval --steps 3\n--probe 2`, `drive --frames`") == [
        ("eval", "--steps", "`drivecode eval --steps 3\n--probe 2`"),
        ("eval", "--probe", "`drivecode eval --steps 3\n--probe 2`"),
        ("drive", "--frames", "`drive --frames`"),
    ]


def test_a_documented_dagger_round_extends_the_data_of_the_demo_it_feeds():
    # `demo --extra-data` adds the rows its generated data lacks: a DAgger folder made from another data folder
    # (the README had `dagger --data data/`) brings that folder's rows too, not only the DAgger round's.
    import shlex

    def option(argv: list[str], name: str) -> str | None:
        return argv[argv.index(name) + 1].rstrip("/") if name in argv else None

    checked = 0
    for page in {page for page, _ in documented_commands()}:
        argvs = [shlex.split(command)[1:] for p, command in documented_commands() if p == page]
        dagger_data = {option(a, "--output"): option(a, "--data") for a in argvs if a[0] == "dagger"}
        for argv in argvs:
            extra = option(argv, "--extra-data") if argv[0] == "demo" else None
            if extra in dagger_data:
                assert dagger_data[extra].endswith("work/data"), (page, dagger_data[extra])
                checked += 1
    assert checked >= 2  # README.md and data.md


# The DeepSpeed keys whose "auto" the HF Trainer fills (transformers 5.27.1, integrations/deepspeed.py,
# `HfTrainerDeepSpeedConfig.trainer_config_process` / `trainer_config_finalize`); DeepSpeed rejects any other "auto".
TRAINER_FILLED_AUTO = {
    "train_micro_batch_size_per_gpu", "gradient_accumulation_steps", "train_batch_size", "gradient_clipping",
    "optimizer.params.lr", "optimizer.params.betas", "optimizer.params.eps", "optimizer.params.weight_decay",
    "scheduler.params.warmup_min_lr", "scheduler.params.warmup_max_lr", "scheduler.params.total_num_steps",
    "scheduler.params.warmup_num_steps", "fp16.enabled", "bf16.enabled", "zero_optimization.reduce_bucket_size",
    "zero_optimization.stage3_prefetch_bucket_size", "zero_optimization.stage3_param_persistence_threshold",
}  # fmt: skip


def _auto_keys(config: dict, prefix: str = "") -> set[str]:
    keys = set()
    for key, value in config.items():
        if isinstance(value, dict):
            keys |= _auto_keys(value, f"{prefix}{key}.")
        elif value == "auto":
            keys.add(prefix + key)
    return keys


def test_the_launch_configs_the_docs_name_exist_and_leave_the_trainer_only_values_it_fills():
    import json

    import yaml

    named = set()
    for page in PAGES:
        named |= set(re.findall(r"examples/configs/[\w.-]+", page.read_text()))
    assert {"examples/configs/deepspeed_zero2.json", "examples/configs/accelerate_ddp_bf16.yaml"} <= named
    assert all((ROOT / path).is_file() for path in named), sorted(
        p for p in named if not (ROOT / p).is_file()
    )
    zero2 = json.loads((ROOT / "examples/configs/deepspeed_zero2.json").read_text())
    assert zero2["zero_optimization"]["stage"] == 2
    assert _auto_keys(zero2) <= TRAINER_FILLED_AUTO, _auto_keys(zero2) - TRAINER_FILLED_AUTO
    assert _auto_keys({"a": {"b": "auto"}, "c": 1}) == {"a.b"}  # the walk finds nested "auto"s
    launch = yaml.safe_load((ROOT / "examples/configs/accelerate_ddp_bf16.yaml").read_text())
    assert launch["distributed_type"] == "MULTI_GPU" and launch["mixed_precision"] == "bf16"
