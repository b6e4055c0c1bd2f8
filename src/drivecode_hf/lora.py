"""LoRA (PEFT) for DriveCode models: adapters on the decoder, the number path and the new tokens fully trainable.

Not part of the remote-code set (needs the `lora` extra, `pip install drivecode_hf[lora]`). Works on any DriveCode
model (`wrap_pretrained_lm`, `wrap_pretrained_vlm`, a loaded folder):

  * LoRA on the decoder's linear layers only (attention and MLP; a wrapped VLM's vision tower, multimodal
    projector and the LM head stay frozen), rank `r`;
  * `number_projector` and `number_head` fully trained (`modules_to_save`): they are new, there is nothing
    pretrained for a low-rank update to adapt (an arm that never runs one, `idle_number_modules`, leaves it as it is,
    and the printed trainable share does not count it);
  * on DriveCode's own vision path (`wrap_pretrained_vision_lm`: a vision tower beside a decoder), its image
    projector `vision.multi_modal_projector` fully trained too, as LLaVA's LoRA recipe trains its projector: the
    wrapper builds it new (random), and frozen, every image would reach the LM through a random projection. Its
    `image_newline` (a bare parameter, which `modules_to_save` cannot name) and the tower stay as they are;
  * the embedding and LM-head rows of the tokens DriveCode added (`<number_token>`, and `<image>` when the
    wrapper added it) trained through PEFT's `trainable_token_indices`. With a tied head (GPT-2, SmolLM2) the
    rows are trained once and shared by both, as PEFT does for a plain tied model: `apply_lora` and `load_lora`
    show PEFT the tie the wrapper's child keeps (`peft_sees_tied_head`).

`merge_and_unload()` gives back a plain DriveCode model that saves and loads like any other.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from torch import nn
from transformers.pytorch_utils import Conv1D

try:
    from peft import LoraConfig, PeftModel, get_peft_model
except ImportError:  # pragma: no cover - the `lora` extra
    LoraConfig = PeftModel = get_peft_model = None

NUMBER_PATH_MODULES = ["number_projector", "number_head"]
# DriveCode's own vision path's image projector (`wrap_pretrained_vision_lm` builds it new): trained in full too.
VISION_PROJECTOR_MODULE = "vision.multi_modal_projector"


def _require_peft() -> None:
    if get_peft_model is None:
        raise ImportError(
            "drivecode_hf.lora needs PEFT: pip install 'drivecode_hf[lora]' (or `pip install peft`)."
        )


def _module_name(model: nn.Module, module: nn.Module) -> str:
    return next(name for name, candidate in model.named_modules() if candidate is module)


def decoder_linear_names(model: nn.Module) -> list[str]:
    """Full names of the linear layers (`nn.Linear`, GPT-2's `Conv1D`) inside the decoder's blocks.

    A linear layer that is the decoder's own child is no block's: OPT-350m's `project_in` / `project_out` (between
    its 512-wide embeddings and 1024-wide layers; `project_out` feeds the LM head and the number head) stay frozen, as
    the embeddings and the head do."""
    decoder = model.get_decoder()
    prefix = _module_name(model, decoder)
    return [
        f"{prefix}.{name}"
        for name, module in decoder.named_modules()
        if isinstance(module, (nn.Linear, Conv1D)) and "." in name
    ]


def _is_tied(model: nn.Module) -> bool:
    embedding, head = model.get_input_embeddings(), model.get_output_embeddings()
    return head is not None and head.weight is embedding.weight


_NOT_SET = object()


@contextlib.contextmanager
def peft_sees_tied_head(model: nn.Module) -> Iterator[nn.Module]:
    """Build PEFT layers on `model` inside this block when its LM head is tied to the input embeddings.

    PEFT 0.22 finds a tied head through the top-level model's `_tied_weights_keys` and
    `config.tie_word_embeddings`; a DriveCode model's decoder ties its own head. A DriveCode config now carries
    the wrapped model's flag (and the model class a `_tied_weights_keys` dict through which PEFT finds the
    decoder's), so a bare `get_peft_model` / `PeftModel.from_pretrained` sees the tie; this block is for a model
    whose top-level config does not say so (code from a folder saved before that, where `config.json` says
    `tie_word_embeddings: false`). Without the tie, PEFT would put trainable token rows on the embedding only, and
    the head would go on reading the old rows until `merge_and_unload` wrote the new ones into the shared matrix
    (unmerged and merged outputs would differ). Inside the block the tie is declared on this instance (the class
    and the saved config are not changed), so PEFT gives the head a tied adapter that shares the embedding's rows.
    Does nothing for an untied head. `apply_lora` and `load_lora` use it.
    """
    if not _is_tied(model):
        yield model
        return
    embedding, head = model.get_input_embeddings(), model.get_output_embeddings()
    keys, flag = model.__dict__.get("_tied_weights_keys", _NOT_SET), model.config.tie_word_embeddings
    model._tied_weights_keys = {
        f"{_module_name(model, head)}.weight": f"{_module_name(model, embedding)}.weight"
    }
    model.config.tie_word_embeddings = True
    try:
        yield model
    finally:
        model.config.tie_word_embeddings = flag
        if keys is _NOT_SET:
            del model._tied_weights_keys
        else:
            model._tied_weights_keys = keys


def new_token_ids(model: nn.Module) -> list[int]:
    """The token ids DriveCode added to a pretrained vocabulary: `<number_token>` (and DriveCode's own `<image>`)."""
    config = model.config
    ids = [config.number_token_id]
    if getattr(config, "vision_config", None) is not None and config.image_token_id is not None:
        ids.append(config.image_token_id)  # DriveCode's vision path adds `<image>`; a wrapped VLM has its own
    return [i for i in ids if i is not None]


def lora_config(
    model: nn.Module,
    r: int = 8,
    lora_alpha: int | None = None,
    lora_dropout: float = 0.0,
    target_modules: list[str] | str | None = None,
    train_new_tokens: bool = True,
) -> LoraConfig:
    r"""
    The DriveCode LoRA recipe for `model` (see the module docstring).

    Args:
        model (`DriveCodeForCausalLM`): the model the adapters go on.
        r (`int`, *optional*, defaults to 8): LoRA rank.
        lora_alpha (`int`, *optional*): defaults to `2 * r`.
        lora_dropout (`float`, *optional*, defaults to 0.0): dropout on the LoRA path.
        target_modules (`list[str]` or `str`, *optional*): defaults to every linear layer of the decoder blocks.
        train_new_tokens (`bool`, *optional*, defaults to `True`): train the embedding and LM-head rows of
            [`new_token_ids`]. With a tied head only the embedding is named: build the PEFT model inside
            [`peft_sees_tied_head`] (as `apply_lora` does), which gives the head the same rows.
    """
    _require_peft()
    if not isinstance(r, int) or r <= 0:
        raise ValueError(f"lora_config: r must be a positive int, got {r!r}.")
    trainable_tokens = None
    embedding, head = model.get_input_embeddings(), model.get_output_embeddings()
    if train_new_tokens:
        ids = new_token_ids(model)
        trainable_tokens = {_module_name(model, embedding): ids}
        if head is not None and not _is_tied(model):
            trainable_tokens[_module_name(model, head)] = ids
    targets = target_modules if target_modules is not None else decoder_linear_names(model)
    # GPT-2's Conv1D stores its weight transposed: PEFT needs to be told (it warns and flips it otherwise).
    modules = dict(model.named_modules())
    conv1d = isinstance(targets, list) and any(isinstance(modules.get(name), Conv1D) for name in targets)
    return LoraConfig(
        r=r,
        lora_alpha=2 * r if lora_alpha is None else lora_alpha,
        lora_dropout=lora_dropout,
        target_modules=targets,
        fan_in_fan_out=conv1d,
        modules_to_save=list(NUMBER_PATH_MODULES)
        + ([VISION_PROJECTOR_MODULE] if getattr(model, "vision", None) is not None else []),
        trainable_token_indices=trainable_tokens,
        task_type="CAUSAL_LM",
    )


def idle_number_modules(model: nn.Module) -> list[str]:
    """The modules of `NUMBER_PATH_MODULES` that `model`'s `number_mode` never runs: the projector of the `text`,
    `xval` and `variant` arms, the head of `text` and `variant2`. (`modules_to_save` keeps them all the same, so that
    every arm's adapters and optimiser state have the same parameters; they get no gradient and never change.)"""
    config = getattr(model, "config", None)
    idle = {
        "number_projector": getattr(config, "number_embedding", "projector") != "projector",
        "number_head": not getattr(config, "uses_number_head", True),
    }
    return [name for name in NUMBER_PATH_MODULES if idle[name]]


def trainable_share(model: nn.Module) -> tuple[int, int, float]:
    """`(trainable, total, percent)` parameter counts of the parameters that train (get a gradient); PEFT's copies of
    `modules_to_save` count once (the frozen `original_module` beside each trained copy is left out), and a number
    module the model's mode never runs (`idle_number_modules`) does not count as trainable."""
    idle = tuple(f".{name}." for name in idle_number_modules(model))
    named = [(name, p) for name, p in model.named_parameters() if ".original_module." not in f".{name}"]
    trainable = sum(
        p.numel() for name, p in named if p.requires_grad and not any(m in f".{name}" for m in idle)
    )
    total = sum(p.numel() for _, p in named)
    return trainable, total, 100.0 * trainable / total


def apply_lora(model: nn.Module, r: int = 8, verbose: bool = True, **config_kwargs) -> PeftModel:
    """`get_peft_model(model, lora_config(model, r, ...))` (inside `peft_sees_tied_head`), printing the
    trainable-parameter share."""
    config = lora_config(model, r, **config_kwargs)
    with peft_sees_tied_head(model):
        peft_model = get_peft_model(model, config)
    if verbose:
        trainable, total, percent = trainable_share(peft_model)
        print(f"LoRA r={r}: trainable params {trainable:,} of {total:,} ({percent:.2f}%)")
    return peft_model


def save_lora(peft_model: PeftModel, processor, save_directory: str | os.PathLike) -> None:
    """The adapters (safetensors) and the processor in one folder, for `load_lora`, with PEFT's model card
    (README.md) made valid Hub metadata (`_drop_unnamed_base_model`)."""
    peft_model.save_pretrained(save_directory)
    processor.save_pretrained(save_directory)
    config = peft_model.get_base_model().config
    vision = (
        getattr(config, "vlm_config", None) is not None or getattr(config, "vision_config", None) is not None
    )
    _mend_adapter_card(Path(save_directory) / "README.md", vision)


def _mend_adapter_card(readme: Path, vision: bool) -> None:
    """PEFT's card made valid Hub metadata for these adapters.

    PEFT declares the base's `_name_or_path` as `base_model` and tags `base_model:adapter:<it>`: `''` for a model
    built here (wrapped, or from a config), or a local folder's path, neither a Hub id; the Hub refuses a README
    whose `base_model` is empty ("base_model" is not allowed to be empty). Such a base is left out of both; a Hub
    id stays. And it says `pipeline_tag: text-generation` for a causal LM's adapters, a VLM's (`vision`) too,
    which the Hub then lists and serves as a text model: a VLM's card says `image-text-to-text`, as the merged
    model's does."""
    from huggingface_hub import ModelCard

    if not readme.is_file():
        return
    card = ModelCard.load(readme)
    base = card.data.get("base_model")
    tags = card.data.get("tags") or []
    kept = [
        t
        for t in tags
        if not (isinstance(t, str) and t.startswith(_ADAPTER_TAG) and not _is_hub_id(t[len(_ADAPTER_TAG) :]))
    ]
    drop_base = isinstance(base, str) and not _is_hub_id(base)  # (a list is not PEFT's)
    retag = vision and card.data.get("pipeline_tag") == "text-generation"
    if not drop_base and kept == tags and not retag:
        return
    if drop_base:
        card.data.pop("base_model")
    if retag:
        card.data.pipeline_tag = "image-text-to-text"
    card.data.tags = kept or None
    card.save(readme)


_ADAPTER_TAG = "base_model:adapter:"


def _is_hub_id(name: str) -> bool:
    """Whether `name` is a valid Hub repo id that names no local path."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(name)
    except HFValidationError:
        return False
    return not Path(name).expanduser().exists()


def load_lora(
    base_model: nn.Module, adapter_directory: str | os.PathLike, is_trainable: bool = False
) -> PeftModel:
    """The base DriveCode model with the adapters of `adapter_directory` on it (`.merge_and_unload()` to merge)."""
    _require_peft()
    with peft_sees_tied_head(base_model):
        return PeftModel.from_pretrained(base_model, adapter_directory, is_trainable=is_trainable)


__all__ = [
    "NUMBER_PATH_MODULES",
    "apply_lora",
    "decoder_linear_names",
    "idle_number_modules",
    "load_lora",
    "lora_config",
    "new_token_ids",
    "peft_sees_tied_head",
    "save_lora",
    "trainable_share",
]
