"""Two CPU processes (gloo) train through `drivecode train` under torchrun; the replicas must stay in sync."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("highway_env", reason="the sim extra (highway-env) generates the training data")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_process_ddp_replicas_stay_in_sync(tmp_path: Path):
    from drivecode_hf.data import generate_dataset

    data = tmp_path / "data"
    generate_dataset(data, n_episodes=2, steps_per_episode=10, seed=3, test_fraction=0.5, progress=False)
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={_free_port()}", "--master_addr=127.0.0.1", "--no-python",
        sys.executable, "-m", "drivecode_hf.cli", "train", "--data", str(data), "--output", str(out),
        "--max-steps", "3", "--batch-size", "2", "--hidden-size", "32", "--layers", "1", "--heads", "2",
        "--intermediate-size", "64", "--vocab-size", "300", "--write-param-digest",
    ]  # fmt: skip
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
    import json

    from drivecode_hf.cli import TRAIN_RECORD

    logged = [e for e in json.loads((out / TRAIN_RECORD).read_text())["log_history"] if "lm_loss" in e]
    assert logged
    for entry in logged:
        assert entry["lm_loss"] + entry["number_loss"] == pytest.approx(entry["loss"], rel=1e-3), entry
