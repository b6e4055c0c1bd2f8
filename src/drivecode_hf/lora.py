"""LoRA (PEFT) for DriveCode models: adapters on the decoder, the number path and the new tokens fully trainable.

Not part of the remote-code set (needs the `lora` extra, `pip install drivecode_hf[lora]`). Works on any DriveCode
model (`wrap_pretrained_lm`, `wrap_pretrained_vlm`, a loaded folder):

  * LoRA on the decoder's linear layers only (attention and MLP; the VLM's vision tower, multimodal projector
    and the LM head stay frozen), rank `r`;
  * `number_projector` and `number_head` fully trained (`modules_to_save`): they are new, there is nothing
    pretrained for a low-rank update to adapt;
  * the embedding and LM-head rows of the tokens DriveCode added (`<number_token>`, and `<image>` when the
    wrapper added it) trained through PEFT's `trainable_token_indices`. Not with a tied head (GPT-2, SmolLM2):
    PEFT cannot see that tie through the wrapper, so those rows stay frozen (see `lora_config`).

`merge_and_unload()` gives back a plain DriveCode model that saves and loads like any other.
"""

from __future__ import annotations

import os

from torch import nn
from transformers.pytorch_utils import Conv1D
from transformers.utils import logging

try:
    from peft import LoraConfig, PeftModel, get_peft_model
except ImportError:  # pragma: no cover - the `lora` extra
    LoraConfig = PeftModel = get_peft_model = None

logger = logging.get_logger(__name__)

NUMBER_PATH_MODULES = ["number_projector", "number_head"]


def _require_peft() -> None:
    if get_peft_model is None:
        raise ImportError(
            "drivecode_hf.lora needs PEFT: pip install 'drivecode_hf[lora]' (or `pip install peft`)."
        )


def _module_name(model: nn.Module, module: nn.Module) -> str:
    return next(name for name, candidate in model.named_modules() if candidate is module)


def decoder_linear_names(model: nn.Module) -> list[str]:
    """Full names of the linear layers (`nn.Linear`, GPT-2's `Conv1D`) inside the decoder's blocks."""
    decoder = model.get_decoder()
    prefix = _module_name(model, decoder)
    return [
        f"{prefix}.{name}"
        for name, module in decoder.named_modules()
        if isinstance(module, (nn.Linear, Conv1D)) and name
    ]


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
            [`new_token_ids`] (untied heads only; a tied head logs a warning and keeps them frozen).
    """
    _require_peft()
    if not isinstance(r, int) or r <= 0:
        raise ValueError(f"lora_config: r must be a positive int, got {r!r}.")
    trainable_tokens = None
    embedding, head = model.get_input_embeddings(), model.get_output_embeddings()
    tied = head is not None and head.weight is embedding.weight
    if train_new_tokens and tied:
        # PEFT 0.22 reads the tie from the top-level config and `_tied_weights_keys`, which the DriveCode wrapper
        # does not carry (its child ties itself): the tied head would keep the old row while the merged model
        # got the new one, so unmerged and merged outputs would differ. Keep the rows frozen instead.
        logger.warning(
            "lora_config: the LM head is tied to the input embeddings; the new token rows are not trained."
        )
    elif train_new_tokens:
        ids = new_token_ids(model)
        trainable_tokens = {_module_name(model, embedding): ids}
        if head is not None:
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
        modules_to_save=list(NUMBER_PATH_MODULES),
        trainable_token_indices=trainable_tokens,
        task_type="CAUSAL_LM",
    )


def trainable_share(model: nn.Module) -> tuple[int, int, float]:
    """`(trainable, total, percent)` parameter counts; PEFT's copies of `modules_to_save` count once."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    return trainable, total, 100.0 * trainable / total


def apply_lora(model: nn.Module, r: int = 8, verbose: bool = True, **config_kwargs) -> PeftModel:
    """`get_peft_model(model, lora_config(model, r, ...))`, printing the trainable-parameter share."""
    peft_model = get_peft_model(model, lora_config(model, r, **config_kwargs))
    if verbose:
        trainable, total, percent = trainable_share(peft_model)
        print(f"LoRA r={r}: trainable params {trainable:,} of {total:,} ({percent:.2f}%)")
    return peft_model


def save_lora(peft_model: PeftModel, processor, save_directory: str | os.PathLike) -> None:
    """The adapters (safetensors) and the processor in one folder, for `load_lora`."""
    peft_model.save_pretrained(save_directory)
    processor.save_pretrained(save_directory)


def load_lora(
    base_model: nn.Module, adapter_directory: str | os.PathLike, is_trainable: bool = False
) -> PeftModel:
    """The base DriveCode model with the adapters of `adapter_directory` on it (`.merge_and_unload()` to merge)."""
    _require_peft()
    return PeftModel.from_pretrained(base_model, adapter_directory, is_trainable=is_trainable)


__all__ = [
    "NUMBER_PATH_MODULES",
    "apply_lora",
    "decoder_linear_names",
    "load_lora",
    "lora_config",
    "new_token_ids",
    "save_lora",
    "trainable_share",
]
