"""What the benchmarks' option parsers share: value types and checks whose failures end in argparse's usage line
and exit code 2, naming the option and the bad value, instead of a traceback from deep inside a run (often after
the models are built).

The types (`positive_int`, ...) are the `drivecode` CLI's own and run while parsing, so argparse names the option;
`check_device` and `check_scenario` run right after parsing and report through `parser.error`.
"""

from __future__ import annotations

import argparse

# The package's own option types (`drivecode`'s CLI), under the names the benchmarks use.
from drivecode_hf.cli import _non_negative_int as non_negative_int
from drivecode_hf.cli import _positive_int as positive_int
from drivecode_hf.cli import _probability as probability

__all__ = [
    "check_device",
    "check_scenario",
    "non_negative_int",
    "positive_int",
    "positive_int_list",
    "probability",
]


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
