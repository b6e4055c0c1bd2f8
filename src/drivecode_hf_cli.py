"""Console entry point of `drivecode`: parse the command line before `import drivecode_hf`.

`import drivecode_hf` imports torch and transformers and registers the Auto classes (~4 s on a laptop CPU),
and Python runs a package's `__init__` before any of its modules, so an entry point inside the package pays
that on every `drivecode --help`. Here `drivecode_hf/cli.py` (whose module level imports only the standard
library) is first loaded under a bare stand-in for the package: `--help`, `--version` and argument errors
return at once. For a real command the stand-in is dropped and `drivecode_hf.cli.main` runs with the real
package, exactly as `python -m drivecode_hf.cli` does.
"""

from __future__ import annotations

import importlib.util
import sys
import types

# The packages of the modules the parser and `precheck` use (their `__init__`s are not run here); the data
# loaders read `NUMBER_TOKEN` from the remote-code `number_text_drivecode` (standard library only).
_PACKAGES = (
    "drivecode_hf",
    "drivecode_hf.driving",
    "drivecode_hf.data",
    "drivecode_hf.models",
    "drivecode_hf.models.drivecode",
)


def _parse_only(argv: list[str]) -> int | None:
    """Build the parser from the package's files without executing its `__init__`s, parse `argv` (argparse
    exits here for `--help`, `--version` and bad arguments) and run `precheck` (2 when it refuses)."""
    spec = importlib.util.find_spec("drivecode_hf")
    if spec is None or not spec.submodule_search_locations:
        return None
    root = list(spec.submodule_search_locations)
    for name in _PACKAGES:
        stand_in = types.ModuleType(name)
        stand_in.__path__ = (
            [f"{p}/{name.split('.', 1)[1].replace('.', '/')}" for p in root] if "." in name else root
        )
        stand_in.__package__ = name
        sys.modules[name] = stand_in
    try:
        from drivecode_hf.cli import build_parser, precheck

        return precheck(build_parser().parse_args(argv), argv)
    finally:
        for name in [n for n in sys.modules if n == "drivecode_hf" or n.startswith("drivecode_hf.")]:
            del sys.modules[name]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "drivecode_hf" not in sys.modules:
        refused = _parse_only(argv)
        if refused is not None:
            return refused
    from drivecode_hf.cli import main as run

    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
