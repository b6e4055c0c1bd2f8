"""`drivecode train` output folders as a kill leaves them, and what two runs of the same settings share."""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def as_killed(run: Path, after: int) -> Path:
    """`run` (a copy of a finished run) as a run killed right after its step-`after` checkpoint leaves its folder: the
    checkpoints after it gone, the record `running` (no final evaluation or log yet), and no final save (the model,
    card and code are written only once training ends): only the record and `trainer/` are left."""
    for path in run.iterdir():
        if path.name not in ("drivecode_train.json", "trainer"):
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    for path in (run / "trainer").glob("checkpoint-*"):
        if int(path.name.removeprefix("checkpoint-")) > after:
            shutil.rmtree(path)
    record = json.loads((run / "drivecode_train.json").read_text())
    record = {k: v for k, v in record.items() if k not in ("final_eval", "log_history")}
    (run / "drivecode_train.json").write_text(json.dumps({**record, "status": "running"}))
    return run


def folder_files(folder: Path) -> dict[str, bytes]:
    """Every file under `folder`, by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def saved_files(run: Path) -> dict[str, bytes]:
    """What a run saved in `run` (its model, processor, code, card, adapters and checkpoints), without its record
    and lock, and each `tokenizer.json` without its `padding`: the `tokenizers` backend's padding as the last call
    left it (a LoRA VLM's evaluation leaves left padding on; transformers sets it again at each call)."""
    files = folder_files(run)
    for name in ("drivecode_train.json", "trainer/.drivecode_train.lock"):
        files.pop(name, None)
    for name in files:
        if Path(name).name == "tokenizer.json":
            files[name] = json.dumps({**json.loads(files[name]), "padding": None}).encode()
    return files


def comparable_record(run: Path) -> dict:
    """`run`'s record without what two runs of the same settings do not share: the Trainer's closing timing entry,
    and `--output`, `--resume`."""
    record = json.loads((run / "drivecode_train.json").read_text())
    args = {k: v for k, v in record["args"].items() if k not in ("output", "resume")}
    return {
        **record,
        "args": args,
        "log_history": [e for e in record["log_history"] if "train_runtime" not in e],
    }
