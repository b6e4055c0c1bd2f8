"""Shared test set-up: offline Hub, one torch thread, the `base` fixture over every tested decoder."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest  # noqa: E402
import torch  # noqa: E402
from _helpers_model import TINY_TEXT_CONFIGS  # noqa: E402
from hypothesis import settings  # noqa: E402

torch.set_num_threads(1)

# Property tests (tests/test_fuzz_scanner.py, tests/test_processor.py) draw the same examples at every run, so that
# the suite passes or fails the same way on every clean checkout; `HYPOTHESIS_PROFILE=explore` draws new ones (and
# keeps failures in `.hypothesis/` to replay), to hunt for bugs. A failure found so is pinned with `@example`.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


@pytest.fixture(params=sorted(TINY_TEXT_CONFIGS))
def base(request) -> str:
    return request.param


@pytest.fixture
def file_size_limit():
    """`with file_size_limit(n):` a write past byte `n` of any file fails with EFBIG, as on a full disk (POSIX:
    RLIMIT_FSIZE, with SIGXFSZ ignored so that the write fails instead of killing the process)."""
    resource = pytest.importorskip("resource")
    import contextlib
    import signal

    @contextlib.contextmanager
    def limit(n: int):
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, hard))
        try:
            yield
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, previous)

    return limit
