"""The benchmark scripts' options: a bad value ends in argparse's one-line error (exit code 2) that names the option
and the value, before any model is built; and what their tables claim."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module


@pytest.mark.parametrize(
    "script, argv, expected",
    [
        ("bench_seeds", ["--seeds", "0"], ["argument --seeds", "got 0"]),
        (
            "bench_seeds",
            ["--from-results", "/no/such/results.json"],
            ["--from-results", "/no/such/results.json"],
        ),
        (
            "trace_episode",
            ["--checkpoint", "/no/such/arm", "--scenario", "hiway"],
            ["--scenario", "'hiway'", "'highway'", "'merge3'"],
        ),
        ("trace_episode", ["--checkpoint", "/no/such/arm"], ["--checkpoint /no/such/arm", "config.json"]),
        ("trace_episode", ["--checkpoint", "/no/such/arm", "--steps", "0"], ["argument --steps", "got 0"]),
        ("bench_train_step", ["--tiny", "--vocab", "4"], ["--vocab", "got 4"]),
        ("bench_train_step", ["--tiny", "--hidden", "100"], ["--hidden 100", "3 attention head"]),
        ("bench_train_step", ["--tiny", "--number-fraction", "2"], ["argument --number-fraction", "got 2"]),
        ("bench_train_step", ["--tiny", "--repeats", "0"], ["argument --repeats", "got 0"]),
        ("bench_generate", ["--device", "bogus"], ["--device 'bogus'", "not a torch device"]),
        ("bench_generate", ["--settings", "--models", "tiny,foo"], ["--models", "'foo'", "small-random"]),
        ("bench_generate", ["--number-every", "-1"], ["argument --number-every", "got -1"]),
        ("bench_vlm", ["--new-tokens", "0"], ["argument --new-tokens", "got 0"]),
        ("bench_vlm", ["--device", "nonsense"], ["--device 'nonsense'"]),
        ("bench_vision", ["--tiny", "--frames", "1", "1"], ["--frames", "1 given more than once"]),
        ("bench_vision", ["--tiny", "--frame-width", "0"], ["argument --frame-width", "got 0"]),
        ("bench_decode_instructions", ["--batches", "1,x"], ["argument --batches", "'x'"]),
        ("bench_processor", ["--n", "0"], ["argument --n", "got 0"]),
    ],
)
def test_bad_option_values_are_argparse_errors(bench, capsys, script, argv, expected):
    with pytest.raises(SystemExit) as exit_info:
        bench(script).main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err, err
    for text in expected:
        assert text in err, (text, err)
