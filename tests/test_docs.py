"""The Python in the README and docs/ is valid Python: a reader copies it as it is written."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def python_blocks(text: str) -> list[str]:
    return BLOCK.findall(text)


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
    assert len(pipeline_out["numbers"]) == 1
