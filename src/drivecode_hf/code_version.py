"""What code made a result: this package's version and source digest and the versions of the libraries that shape
results. `drivecode demo --resume` compares it before it reuses a saved arm run (`demo._arm_runs`)."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

# The installed distributions whose code trains, generates, drives or scores (besides this package's source).
LIBRARIES = ("torch", "transformers", "highway-env")


def source_digest(root: str | Path | None = None) -> str:
    """SHA-256 over every `*.py` file under `root` (default: this package), each as its path relative to `root`
    (POSIX form) and its bytes, in sorted path order: the same for the same code on any machine."""
    root = Path(root) if root is not None else Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for rel in sorted(p.relative_to(root).as_posix() for p in root.rglob("*.py")):
        data = (root / rel).read_bytes()
        digest.update(f"{rel}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def _installed(name: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return None


@lru_cache(maxsize=1)
def code_fingerprint() -> dict:
    """`{"drivecode_hf": version, "source_sha256": source_digest(), "torch": version, ...}` of this process (a
    library that is not installed: None). Cached: the code does not change under a running process."""
    from . import __version__

    out = {"drivecode_hf": __version__, "source_sha256": source_digest()}
    out.update({name: _installed(name) for name in LIBRARIES})
    return out


def code_differences(saved: dict | None, now: dict) -> list[str]:
    """How the code recorded in `saved` differs from `now` (`code_fingerprint()` dicts), one phrase per field, e.g.
    `"transformers 5.26.0 -> 5.27.1"`; `["code not recorded (saved before results recorded it)"]` for None."""
    if not isinstance(saved, dict):
        return ["code not recorded (saved before results recorded it)"]

    def show(code: dict, key: str) -> str:
        if key not in code:
            return "not recorded"
        if code[key] is None:
            return "not installed"
        return str(code[key])[:12] if key == "source_sha256" else str(code[key])

    out = []
    for key in dict.fromkeys([*now, *saved]):
        if key in saved and key in now and saved[key] == now[key]:
            continue
        name, digest = (
            ("drivecode_hf source", " (sha256 of its *.py files)") if key == "source_sha256" else (key, "")
        )
        out.append(f"{name} {show(saved, key)} -> {show(now, key)}{digest}")
    return out


__all__ = ["LIBRARIES", "code_differences", "code_fingerprint", "source_digest"]
