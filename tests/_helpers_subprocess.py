"""Run Python code in a fresh process where `drivecode_hf` cannot be imported (remote-code tests).

`run_without_drivecode(code)` starts `sys.executable -c code` with a `sitecustomize.py` on `PYTHONPATH` that
installs a meta-path finder refusing `drivecode_hf` and its submodules: the editable install's path entry or
import hook is still there, but the import fails with `ModuleNotFoundError`, as where the package is not
installed. The child first asserts that it really cannot import `drivecode_hf`. Remote-code modules go to a
private `HF_MODULES_CACHE`, so nothing is shared with other runs; the Hub stays offline.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import torch

BLOCKED = "drivecode_hf"

CROSS_PROCESS_TOLERANCE = {"rtol": 1e-6, "atol": 1e-6}
"""Outputs computed in two processes by the same code and weights: equal up to float rounding. Bit equality does
not hold across processes on every CPU: on this project's AMD EPYC machines one logit in a few hundred differs
in the last bit (1.9e-9) between the test process and a fresh one (seen with the same code at a9db50c)."""


def assert_same_outputs(got: torch.Tensor, expected: torch.Tensor, name: str = "") -> None:
    """`got` (from another process) equals `expected` up to float rounding (`CROSS_PROCESS_TOLERANCE`)."""
    torch.testing.assert_close(got, expected, **CROSS_PROCESS_TOLERANCE, msg=name or None)


_SITECUSTOMIZE = f'''
import sys


class _BlockDriveCode:
    """Refuses `{BLOCKED}` so that the process behaves as if the package were not installed."""

    def find_spec(self, name, path=None, target=None):
        if name == "{BLOCKED}" or name.startswith("{BLOCKED}."):
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked for a remote-code test)", name=name)
        return None


sys.meta_path.insert(0, _BlockDriveCode())
'''

_PREAMBLE = f"""
try:
    import {BLOCKED}  # noqa: F401
except ModuleNotFoundError:
    pass
else:
    raise SystemExit("FRESH-PROCESS SETUP BROKEN: {BLOCKED} is importable")
"""


def run_without_drivecode(
    code: str, cwd: str | os.PathLike | None = None, timeout: float = 300, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Runs `code` in a fresh Python where `import drivecode_hf` fails; raises with its output if it fails.

    Args:
        code: Python source (dedented automatically). Print what the test should check; stdout is returned.
        cwd: Working directory of the child (defaults to a new temporary directory, never the repo root).
        timeout: Seconds before the child is killed.
        env: Extra environment variables.

    Returns:
        The `CompletedProcess` (text mode) of a child that exited with 0.
    """
    with tempfile.TemporaryDirectory(prefix="no_drivecode_") as tmp:
        tmp_path = Path(tmp)
        site_dir = tmp_path / "site"
        site_dir.mkdir()
        (site_dir / "sitecustomize.py").write_text(_SITECUSTOMIZE)
        child_env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([str(site_dir), *filter(None, [os.environ.get("PYTHONPATH")])]),
            "HF_MODULES_CACHE": str(tmp_path / "modules"),
            "HF_HUB_OFFLINE": "1",
            "HF_DATASETS_OFFLINE": "1",
            "TOKENIZERS_PARALLELISM": "false",
            "OMP_NUM_THREADS": "1",
            **(env or {}),
        }
        source = _PREAMBLE + "\nimport torch\ntorch.set_num_threads(1)\n" + textwrap.dedent(code)
        result = subprocess.run(
            [sys.executable, "-c", source],
            cwd=str(cwd) if cwd is not None else tmp,
            env=child_env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    if result.returncode != 0:
        raise AssertionError(
            f"fresh process failed with exit code {result.returncode}\n--- stdout ---\n{result.stdout}\n"
            f"--- stderr ---\n{result.stderr[-6000:]}"
        )
    return result
