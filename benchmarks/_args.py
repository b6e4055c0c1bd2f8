"""What the benchmarks' option parsers share: value types and checks whose failures end in argparse's usage line
and exit code 2, naming the option and the bad value, instead of a traceback from deep inside a run (often after
the models are built).

The types (`positive_int`, ...) run while parsing, so argparse names the option; `check_device` and
`check_scenario` run right after parsing (they import torch or the package) and report through `parser.error`.
"""

from __future__ import annotations

import argparse


def _number(text: str, kind: type) -> int | float:
    try:
        return kind(text)
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def positive_int(text: str) -> int:
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def probability(text: str) -> float:
    value = _number(text, float)
    # (NaN fails both comparisons, so it is refused too)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def positive_int_list(text: str) -> list[int]:
    """A comma-separated list of whole numbers >= 1 (`1,4,8`)."""
    values = []
    for part in text.split(","):
        try:
            values.append(positive_int(part.strip()))
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentTypeError(f"{text!r}: {err}") from None
    return values


def check_device(parser: argparse.ArgumentParser, text: str, option: str = "--device") -> None:
    """`parser.error` for a `--device` this torch cannot use: a malformed string, CUDA (or an index past the last
    GPU) where there is none, an unavailable MPS / XPU device; the same check as `drivecode drive`'s."""
    from drivecode_hf.driving.cli import check_device as _check

    try:
        _check(text)
    except ValueError as err:
        parser.error(str(err).replace("--device", option, 1))


def check_scenario(parser: argparse.ArgumentParser, name: str, option: str = "--scenario") -> None:
    """`parser.error` for a scenario name that is not one of the data's (the message lists the known ones)."""
    from drivecode_hf.data.highway import check_scenarios

    try:
        check_scenarios([name], option)
    except ValueError as err:
        parser.error(str(err))
