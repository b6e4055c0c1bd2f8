"""Fetch transformers' own model test mixins (`ModelTesterMixin`, `ConfigTester`) for the peer test suite.

The mixins ship in the transformers **sdist** under `tests/` (not in the wheel). This script downloads the
sdist of the *installed* transformers version with pip and extracts its top-level `tests/` files into
`tests/peer/_transformers_tests/tests/` (git-ignored, ruff-excluded), so that `import tests.test_modeling_common`
works once `tests/peer/_transformers_tests` is on `sys.path`. Nothing from transformers is vendored.

The sdist omits three sub-packages that `test_modeling_common.py` / `test_configuration_common.py` import;
the script writes minimal stand-ins for them, each saying so in its docstring:

* `tests/exporters/test_export.py::ExportTesterMixin` -> an empty mixin (the export tests are not shipped);
* `tests/generation/test_utils.py::GenerationTesterMixin` -> an empty mixin (the generation tests are not shipped);
* `tests/utils/test_configuration_utils.py::config_common_kwargs` -> the dict from transformers' repository
  (only read by `ConfigTester.check_config_arguments_init`, which returns early for composite configs).

Idempotent and offline-safe: when the tree for this transformers version is already extracted, it does nothing.

    python tests/peer/fetch_transformers_tests.py            # fetch if missing (~10 s, needs the package index)
    python tests/peer/fetch_transformers_tests.py --force    # re-download
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

PEER_DIR = Path(__file__).resolve().parent
TREE_ROOT = PEER_DIR / "_transformers_tests"  # goes on sys.path; holds the `tests` package
PACKAGE_DIR = TREE_ROOT / "tests"
MARKER = TREE_ROOT / "TRANSFORMERS_VERSION"
REQUIRED_FILES = ("test_modeling_common.py", "test_configuration_common.py")

_SHIM_HEADER = (
    '"""Stand-in written by drivecode_hf\'s tests/peer/fetch_transformers_tests.py: the transformers sdist\n'
    "does not ship `tests/{path}`, which `{importer}` imports. {why}\n"
    '"""\n\n'
)
SHIMS: dict[str, tuple[str, str, str]] = {
    # path inside the `tests` package -> (importer, why, body)
    "exporters/test_export.py": (
        "test_modeling_common.py",
        "An empty mixin: the export tests are not run.",
        "class ExportTesterMixin:\n    pass\n",
    ),
    "generation/test_utils.py": (
        "test_modeling_common.py",
        "An empty mixin: the generation tests are not run (drivecode_hf tests generation itself).",
        "class GenerationTesterMixin:\n    pass\n",
    ),
    "utils/test_configuration_utils.py": (
        "test_configuration_common.py",
        "`config_common_kwargs` as defined in transformers' tests/utils/test_configuration_utils.py.",
        "config_common_kwargs = {\n"
        '    "return_dict": False,\n'
        '    "output_hidden_states": True,\n'
        '    "output_attentions": True,\n'
        '    "dtype": "float16",\n'
        '    "chunk_size_feed_forward": 5,\n'
        '    "architectures": ["BertModel"],\n'
        '    "id2label": {0: "label"},\n'
        '    "label2id": {"label": "0"},\n'
        '    "problem_type": "regression",\n'
        "}\n",
    ),
}


def installed_transformers_version() -> str:
    import transformers

    return transformers.__version__


def is_extracted(version: str) -> bool:
    """Whether the `tests` tree for `version` is complete on disk."""
    return (
        MARKER.is_file()
        and MARKER.read_text().strip() == version
        and all((PACKAGE_DIR / name).is_file() for name in REQUIRED_FILES)
    )


def _download_sdist(version: str, dest: Path) -> Path:
    command = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-binary",
        ":all:",
        "--no-deps",
        "--quiet",
        f"transformers=={version}",
        "-d",
        str(dest),
    ]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(
            f"fetch_transformers_tests: `{' '.join(command)}` failed (exit {result.returncode}); the peer tests "
            f"need the transformers=={version} sdist from the package index.\n{result.stderr[-2000:]}"
        )
    archives = sorted(dest.glob(f"transformers-{version}.tar.gz"))
    if not archives:
        raise RuntimeError(f"fetch_transformers_tests: pip saved no transformers-{version}.tar.gz in {dest}.")
    return archives[0]


def _extract_tests(archive: Path, version: str, package_dir: Path) -> int:
    """Extract the sdist's top-level `tests/*.py` into `package_dir`; returns the number of files written."""
    prefix = f"transformers-{version}/tests/"
    written = 0
    with tarfile.open(archive, "r:gz") as tar:
        for member in tar.getmembers():
            if not member.isfile() or not member.name.startswith(prefix):
                continue
            relative = Path(member.name[len(prefix) :])
            if relative.is_absolute() or ".." in relative.parts:
                raise RuntimeError(f"fetch_transformers_tests: unsafe path {member.name!r} in {archive}.")
            target = package_dir / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            with tar.extractfile(member) as source:
                target.write_bytes(source.read())
            written += 1
    missing = [name for name in REQUIRED_FILES if not (package_dir / name).is_file()]
    if missing:
        raise RuntimeError(f"fetch_transformers_tests: {archive.name} has no tests/{missing[0]}.")
    return written


def _write_package_files(package_dir: Path) -> None:
    # `tests` must be a regular package: the mixins use relative imports, and `test_configuration_common`
    # calls `direct_transformers_import(tests/)`, which executes `tests/__init__.py` (empty upstream too).
    for directory in [package_dir, *(package_dir / Path(p).parent for p in SHIMS)]:
        directory.mkdir(parents=True, exist_ok=True)
        init = directory / "__init__.py"
        if not init.exists():
            init.write_text("")
    for path, (importer, why, body) in SHIMS.items():
        target = package_dir / path
        if target.exists():  # a later sdist that ships the real file wins
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(_SHIM_HEADER.format(path=path, importer=importer, why=why) + body)


def fetch(version: str | None = None, force: bool = False) -> Path:
    """Make `tests/peer/_transformers_tests/tests` hold the mixins of transformers `version` (default: installed).

    Returns the directory to put on `sys.path`. Does nothing when already extracted (unless `force`).
    """
    version = version or installed_transformers_version()
    if is_extracted(version) and not force:
        return TREE_ROOT
    with tempfile.TemporaryDirectory(prefix="transformers_sdist_") as tmp:
        archive = _download_sdist(version, Path(tmp))
        staging = Path(tmp) / "tree" / "tests"
        staging.mkdir(parents=True)
        _extract_tests(archive, version, staging)
        _write_package_files(staging)
        # Swap in the complete tree at once, so an interrupted fetch never leaves a half tree that looks done.
        if TREE_ROOT.exists():
            shutil.rmtree(TREE_ROOT)
        TREE_ROOT.mkdir(parents=True)
        shutil.move(str(staging), PACKAGE_DIR)
        MARKER.write_text(version + "\n")
    return TREE_ROOT


def import_test_module(name: str):
    """transformers' own `tests.<name>` (e.g. `test_modeling_common`) for the installed version, fetched first
    when missing; fails with the command to run when it cannot be fetched (never skips silently)."""
    import importlib
    import os

    version = installed_transformers_version()
    if not is_extracted(version):
        try:
            fetch(version)
        except Exception as error:  # no index / no pip: say how to get the tree
            raise RuntimeError(
                f"The peer tests need transformers {version}'s test mixins in {TREE_ROOT}; fetching them failed "
                f"({error}). Run `python tests/peer/fetch_transformers_tests.py` with access to the package index."
            ) from error
    if str(TREE_ROOT) not in sys.path:
        sys.path.insert(0, str(TREE_ROOT))
    loaded = sys.modules.get("tests")
    if loaded is not None and os.path.dirname(getattr(loaded, "__file__", "") or "") != str(
        TREE_ROOT / "tests"
    ):
        # Something else (e.g. a namespace package of our own tests/ dir) took the name `tests`.
        del sys.modules["tests"]
    return importlib.import_module(f"tests.{name}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--version", help="transformers version (default: the installed one)")
    parser.add_argument("--force", action="store_true", help="download again even if already extracted")
    args = parser.parse_args(argv)
    version = args.version or installed_transformers_version()
    if is_extracted(version) and not args.force:
        print(f"transformers {version} test mixins already in {PACKAGE_DIR}")
        return 0
    fetch(version, force=True)
    count = sum(1 for _ in PACKAGE_DIR.rglob("*.py"))
    print(f"extracted transformers {version} test mixins into {PACKAGE_DIR} ({count} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
