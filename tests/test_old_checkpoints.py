"""A folder saved by the package as it was before the layout move (issue 14) still loads, with equal outputs.

The old package is taken from git history (`PRE_MOVE`, the commit before `src/drivecode_hf/models/drivecode/`
existed: remote code flat in `src/drivecode_hf/`, `number_text.py` without the suffix). A child process imports
that old tree, builds a tiny model, saves it and writes its outputs; this process loads the folder with today's
classes and, in a fresh process without `drivecode_hf`, through its own remote code. Skipped where the clone has
no history (a shallow checkout) or no git.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import textwrap
from pathlib import Path

import pytest
import torch
from _helpers_subprocess import CROSS_PROCESS_TOLERANCE, run_without_drivecode

REPO = Path(__file__).resolve().parents[1]
PRE_MOVE = "ff02d0a~1"

_SAVE_WITH_OLD_PACKAGE = """
import sys, torch
from safetensors.torch import save_file
import drivecode_hf
from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM
assert drivecode_hf.__file__.startswith(sys.argv[1]), drivecode_hf.__file__  # the old tree, not the install
torch.manual_seed(0)
text = dict(model_type="llama", vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
            num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=64)
model = DriveCodeForCausalLM(DriveCodeConfig(text_config=text, number_token_id=63)).eval()
ids = torch.tensor([[5, 63, 9, 12, 63, 7, 3, 63]])
values = torch.tensor([[float("nan"), 2.5, float("nan"), float("nan"), -1.25, float("nan"), float("nan"), 0.5]])
with torch.no_grad():
    out = model(input_ids=ids, number_values=values)
model.save_pretrained(sys.argv[2])
save_file({"ids": ids, "values": values, "logits": out.logits, "numbers": out.number_predictions},
          sys.argv[2] + "/expected.safetensors")
"""


@pytest.fixture(scope="module")
def old_folder(tmp_path_factory) -> Path:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    probe = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", "-q", f"{PRE_MOVE}^{{commit}}"],
                           capture_output=True, text=True)  # fmt: skip
    if probe.returncode != 0:
        pytest.skip(f"{PRE_MOVE} is not in this clone's history (shallow checkout?)")
    root = tmp_path_factory.mktemp("old")
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", PRE_MOVE, "src"], capture_output=True, check=True
    )
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(root / "tree", filter="data")
    old_src = root / "tree" / "src"
    assert (old_src / "drivecode_hf" / "number_text.py").is_file()  # really the pre-move layout
    folder = root / "checkpoint"
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_SAVE_WITH_OLD_PACKAGE), str(old_src), str(folder)],
        capture_output=True, text=True, timeout=300, cwd=root,
        env={**os.environ, "PYTHONPATH": str(old_src), "HF_HUB_OFFLINE": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return folder


def _expected(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(folder / "expected.safetensors")


def test_old_folder_carries_its_own_older_remote_code(old_folder: Path):
    config = json.loads((old_folder / "config.json").read_text())
    assert config["auto_map"]["AutoModelForCausalLM"] == "modeling_drivecode.DriveCodeForCausalLM"
    today = REPO / "src" / "drivecode_hf" / "models" / "drivecode" / "modeling_drivecode.py"
    assert (old_folder / "modeling_drivecode.py").read_bytes() != today.read_bytes()  # the pre-move file


def test_old_folder_loads_with_todays_classes_and_equal_outputs(old_folder: Path):
    from drivecode_hf import DriveCodeForCausalLM

    exp = _expected(old_folder)
    model = DriveCodeForCausalLM.from_pretrained(old_folder).eval()
    with torch.no_grad():
        out = model(input_ids=exp["ids"], number_values=exp["values"])
    # Equal up to float rounding, not bit for bit: today's projector runs on every position (a graph-safe
    # `where`), the old one on the gathered numbers only, and on some CPUs (seen on an AMD EPYC) the two GEMM
    # shapes round the last bit differently (7e-8 here).
    torch.testing.assert_close(out.logits, exp["logits"], rtol=0, atol=1e-6)
    torch.testing.assert_close(out.number_predictions, exp["numbers"], rtol=0, atol=1e-6)


def test_old_folder_loads_by_its_own_remote_code_without_the_package(old_folder: Path):
    code = f"""
    import torch
    from safetensors.torch import load_file
    from transformers import AutoModelForCausalLM
    exp = load_file({str(old_folder / "expected.safetensors")!r})
    model = AutoModelForCausalLM.from_pretrained({str(old_folder)!r}, trust_remote_code=True).eval()
    with torch.no_grad():
        out = model(input_ids=exp["ids"], number_values=exp["values"])
    tol = dict(rtol={CROSS_PROCESS_TOLERANCE["rtol"]}, atol={CROSS_PROCESS_TOLERANCE["atol"]})
    print(type(model).__module__, torch.allclose(out.logits, exp["logits"], **tol),
          torch.allclose(out.number_predictions, exp["numbers"], **tol))
    """
    stdout = run_without_drivecode(code).stdout.split()
    assert stdout[-2:] == ["True", "True"], stdout
    assert not stdout[-3].startswith("drivecode_hf"), stdout  # the folder's own modeling file ran
