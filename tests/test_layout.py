"""The remote-code folder holds exactly the files that travel inside checkpoints, and they import only what a
Python without drivecode_hf has: the standard library, numpy, torch, transformers (pillow inside `try:`) and
each other as `from .sibling import X` (the only relative form `save_pretrained` follows and copies)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REMOTE_DIR = Path(__file__).resolve().parents[1] / "src" / "drivecode_hf" / "models" / "drivecode"
REMOTE_FILES = sorted(p for p in REMOTE_DIR.glob("*.py") if p.name != "__init__.py")
# huggingface_hub: a dependency of transformers (its own configs import `strict` from it).
ALLOWED_TOP = {"huggingface_hub", "numpy", "torch", "transformers"}
OPTIONAL_IN_TRY = {"PIL"}


def _import_violations(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    siblings = {p.stem for p in REMOTE_FILES}
    in_try: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try):
            for child in node.body:
                for sub in ast.walk(child):
                    in_try.add(id(sub))
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # Only `from .sibling import X` is copied into checkpoints; `from . import x` and
                # `from .pkg.mod import X` are silently not copied or fail to load.
                if node.level != 1 or node.module not in siblings:
                    bad.append(
                        f"{path.name}:{node.lineno}: relative import {'.' * node.level}{node.module or ''}"
                    )
                continue
            names = [node.module or ""]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            if top in sys.stdlib_module_names or top in ALLOWED_TOP or top == "__future__":
                continue
            if top in OPTIONAL_IN_TRY and id(node) in in_try:
                continue
            bad.append(f"{path.name}:{node.lineno}: imports {name}")
    return bad


def test_remote_folder_lists_the_remote_code_set():
    assert {p.name for p in REMOTE_FILES} == {
        "collator_drivecode.py",
        "configuration_drivecode.py",
        "configuration_vlm_drivecode.py",
        "generation_drivecode.py",
        "image_processing_drivecode.py",
        "modeling_drivecode.py",
        "modeling_vlm_drivecode.py",
        "number_text_drivecode.py",
        "pipeline_drivecode.py",
        "processing_drivecode.py",
        "processing_vlm_drivecode.py",
        "vision_drivecode.py",
    }


@pytest.mark.parametrize("path", REMOTE_FILES, ids=lambda p: p.name)
def test_remote_file_imports_only_what_a_checkpoint_folder_has(path):
    assert _import_violations(path) == []


def test_the_import_check_catches_a_package_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        "import drivecode_hf\nfrom .sub.mod import X\ntry:\n    import PIL\nexcept ImportError:\n    pass\n"
    )
    found = _import_violations(bad)
    assert len(found) == 2 and "drivecode_hf" in found[0] and "relative" in found[1]


# The public API (DESIGN §2): these names stay importable from `drivecode_hf` and listed in its `__all__`.
PUBLIC_NAMES = {
    "NUMBER_MODES", "DriveCodeCausalLMOutputWithPast", "DriveCodeConfig", "DriveCodeForCausalLM",
    "DriveCodeGenerateOutput", "DriveCodeImageProcessor", "DriveCodeMultiModalProjector", "DriveCodeNumberHead",
    "DriveCodeNumberProjector", "DriveCodePipeline", "DriveCodePreTrainedModel", "DriveCodeProcessor",
    "DriveCodeTextStreamer", "DriveCodeVLMConfig", "DriveCodeVLMForConditionalGeneration", "DriveCodeVLMProcessor",
    "DriveCodeVisionModule", "NumberSpan", "NumberTextConfig", "extract_numbers", "save_drivecode_folder",
    "wrap_pretrained_lm", "wrap_pretrained_vision_lm", "wrap_pretrained_vlm",
}  # fmt: skip


def test_the_public_names_stay_importable_from_the_package():
    import drivecode_hf
    from drivecode_hf.models import drivecode as remote

    assert PUBLIC_NAMES <= set(drivecode_hf.__all__)
    assert all(getattr(drivecode_hf, name) is not None for name in drivecode_hf.__all__)
    # The remote-code set's names are listed once, in its `__init__`; the package adds only the wrappers.
    assert set(drivecode_hf.__all__) - set(remote.__all__) == {
        n for n in PUBLIC_NAMES if n.startswith("wrap_")
    }
