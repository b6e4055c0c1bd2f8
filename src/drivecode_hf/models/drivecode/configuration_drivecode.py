"""DriveCode model configuration.

Owns `DriveCodeConfig`: which decoder LM (and, optionally, which vision tower) is wrapped, which token id
is `<number_token>`, how numbers enter and leave the model (`number_mode`, the paper's arms) and the
number path's hyper-parameters. It knows nothing about text or tokenizers.

This file travels with every saved checkpoint (remote code): it imports only transformers and huggingface_hub (a
dependency of transformers, whose own configs take `strict` from it).
"""

import math
from typing import NamedTuple

from huggingface_hub.dataclasses import strict
from transformers import AutoConfig, PreTrainedConfig
from transformers.configuration_utils import SubConfigSpec
from transformers.utils import logging

logger = logging.get_logger(__name__)


class NumberMode(NamedTuple):
    """One arm of the paper: how numbers enter and leave the model. The one table of modes is `NUMBER_MODES`."""

    # How a `<number_token>` is embedded:
    #   "projector": the number projector's embedding replaces the word embedding (paper eqs. 3-4)
    #   "xval":      the word embedding of `<number_token>` scaled by the value (Golkar et al., 2023)
    #   "token":     the plain word embedding of `<number_token>` (the value does not enter the model)
    embedding: str
    # Whether numbers leave through the number head (trained and decoded) and the processor writes the
    # assistant's numbers as `<number_token>`; otherwise the answer's numbers stay text.
    numbers_out: bool

    @property
    def numbers_in(self) -> bool:
        """Whether the processor writes the prompt's numbers as `<number_token>` (the value enters the model)."""
        return self.embedding != "token"


# number_mode -> NumberMode: read by the config, the model, generation, the processors, the CLI and the experiments.
NUMBER_MODES: dict[str, NumberMode] = {
    "drivecode": NumberMode("projector", True),  # projector in, number head out (the paper's method)
    "text": NumberMode("token", False),  # numbers stay text tokens (DriveGPT4 baseline); number path unused
    "xval": NumberMode("xval", True),  # xVal baseline: scaled `[NUM]` embedding in, number head out
    "variant": NumberMode("token", True),  # ablation: numbers as text in the prompt, number head out
    "variant2": NumberMode("projector", False),  # ablation: projector in, numbers as text in the answer
}


def default_grid_pinpoints(tile_size: int) -> list[list[int]]:
    """The paper's pinpoints for a tile size `s`: (s, 2s), (2s, s), (2s, 2s), (3s, s), (s, 3s) as `[height, width]`."""
    s = int(tile_size)
    return [[s, 2 * s], [2 * s, s], [2 * s, 2 * s], [3 * s, s], [s, 3 * s]]


# A deliberately tiny default so that a config built without `text_config` can never allocate a
# full-size LM (transformers' own default for a missing sub-config is a ~7B Llama).
_TINY_TEXT_DEFAULTS = {
    "vocab_size": 1024,
    "hidden_size": 64,
    "intermediate_size": 128,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 4,
    "max_position_embeddings": 2048,
}


@strict
class DriveCodeConfig(PreTrainedConfig):
    r"""
    Configuration of a [`DriveCodeForCausalLM`]: any decoder-only causal LM plus the DriveCode number path.

    Args:
        text_config (`dict` or `PreTrainedConfig`, *optional*):
            Config of the wrapped decoder LM (llama, qwen2, gpt2, ...). A `dict` must carry `model_type`
            (defaults to `"llama"`). When omitted, a *tiny* random Llama (hidden 64, 2 layers) is used and a
            warning is logged: never the full-size default.
        vision_config (`dict` or `PreTrainedConfig`, *optional*):
            Config of an optional vision tower (SigLIP or any encoder that `AutoModel.from_config` builds).
        number_token_id (`int`, *optional*):
            Id of `<number_token>` in the tokenizer. Required by every mode but `text`; must lie inside
            `text_config.vocab_size`.
        number_mode (`str`, *optional*, defaults to `"drivecode"`):
            How numbers enter and leave the model, one of the paper's arms: `"drivecode"` (projector in,
            number head out), `"text"` (numbers stay text tokens), `"xval"` (scaled number-token embedding in,
            number head out), `"variant"` (text in, number head out), `"variant2"` (projector in, text out).
            Every arm with a number head uses DriveCode's head and loss, xVal too (its own paper trains an MSE
            loss on a Linear-GELU-Linear head), so that the arms differ only in how numbers are written and read.
        number_loss_weight (`float`, *optional*, defaults to 1.0):
            `loss = lm_loss + number_loss_weight * number_loss`. `lm_loss` is the mean cross-entropy over the
            target tokens (the paper's eq. 5 writes a sum; the mean, as in LLaVA's and transformers' losses,
            keeps the balance with the number loss's means independent of the answer's length).
        waypoint_loss_weight (`float`, *optional*, defaults to 1.0):
            `number_loss = scalar_l1 + waypoint_loss_weight * waypoint_l2`, where `waypoint_l2` is the mean
            non-squared L2 distance over (x, y) pairs (paper eq. 8) and `scalar_l1` the mean L1 over the
            other numbers (paper eq. 7).
        number_hidden_act (`str`, *optional*, defaults to `"gelu"`):
            Activation of the number projector and number head (the paper uses GELU).
        number_head_layer_norm_eps (`float`, *optional*, defaults to 1e-5):
            Epsilon of the number head's LayerNorm.
        initializer_range (`float`, *optional*, defaults to 0.02):
            Std of the normal init of the number path's linear layers (but the projector's first, see below).
        number_projector_init_std (`float`, *optional*, defaults to 1.0):
            Std of the normal init of the number projector's first layer, weights and biases: random features
            whose GELU kinks spread over the normalised values (z-scores); the second layer then starts at std
            `initializer_range / sqrt(d)`, so a number's embedding has a word embedding's scale. The value changes
            the embedding's direction from the first step. With `0.0` both layers get the generic init
            (`initializer_range`, zero biases), as before this field existed: a near-linear map whose output
            mostly changes length with the value, which the LM's pre-norm normalises away (the arm then reads
            little more than a number's sign). Only initialisation reads it; loaded weights are kept.
        image_token_id (`int`, *optional*):
            Id of `<image>` when a vision tower is configured.
        image_grid_pinpoints (`list[list[int]]`, *optional*):
            AnyRes candidate `[height, width]` resolutions, multiples of `vision_config.image_size`. Defaults to
            the paper's (s, 2s), (2s, s), (2s, 2s), (3s, s), (s, 3s) for the tile size s. Must match the image
            processor's.
        vision_feature_layer (`int` or `list[int]`, *optional*, defaults to -1):
            Hidden state(s) of the vision tower fed to the projector (a list is concatenated). -1 (the last
            encoder layer, before SigLIP's post-layernorm) as in the SigLIP LLaVA-NeXT/OneVision models; the CLIP
            LLaVA-NeXT models use -2.
        vision_feature_select_strategy (`str`, *optional*, defaults to `"full"`):
            `"full"` keeps every token of a tile (SigLIP has no CLS); `"default"` drops the first (CLS) token.
        projector_hidden_act (`str`, *optional*, defaults to `"gelu"`):
            Activation of the 2-layer multimodal projector.
        multimodal_projector_bias (`bool`, *optional*, defaults to `True`):
            Whether the projector's linear layers have biases.
        max_position_embeddings (`int`, *optional*):
            Not a field of its own: the wrapped model's (`text_config.max_position_embeddings`, or `vlm_config`'s),
            read and set through this name, where stock `generate` looks for it.
        tie_word_embeddings (`bool`, *optional*):
            Not an input: always the wrapped LM's (or VLM's) own `tie_word_embeddings`, which decides the tie.
    """

    model_type = "drivecode"
    sub_configs_defaults = {
        "text_config": SubConfigSpec(
            config_class=AutoConfig, model_type="llama", init_kwargs=_TINY_TEXT_DEFAULTS
        ),
        "vision_config": SubConfigSpec(
            config_class=AutoConfig, model_type="siglip_vision_model", optional=True
        ),
    }

    text_config: dict | PreTrainedConfig | None = None
    vision_config: dict | PreTrainedConfig | None = None
    number_token_id: int | None = None
    number_mode: str = "drivecode"
    number_loss_weight: float | int = 1.0
    waypoint_loss_weight: float | int = 1.0
    number_hidden_act: str = "gelu"
    number_head_layer_norm_eps: float | int = 1e-5
    initializer_range: float | int = 0.02
    number_projector_init_std: float | int = 1.0
    image_token_id: int | None = None
    image_grid_pinpoints: list | tuple | None = None
    vision_feature_layer: int | list | tuple = -1
    vision_feature_select_strategy: str = "full"
    projector_hidden_act: str = "gelu"
    multimodal_projector_bias: bool = True
    tie_word_embeddings: bool = False

    def __post_init__(self, **kwargs):
        if self.text_config is None:
            logger.warning(
                "DriveCodeConfig: no `text_config` given; using a tiny random Llama (hidden 64, 2 layers). "
                "Pass the config of the decoder you want to wrap."
            )
        super().__post_init__(**kwargs)
        # The wrapped model ties its own head (by its config's flag and its class's `_tied_weights_keys`); the top
        # level says the same, for tools that read only the top-level config: PEFT's trainable tokens
        # (`trainable_token_indices`) otherwise give a tied head no adapter, and the head reads the old rows.
        wrapped = getattr(self, "vlm_config", None) or self.text_config
        self.tie_word_embeddings = bool(getattr(wrapped, "tie_word_embeddings", False))
        self.validate_number_path()
        self.validate_vision_path()

    @classmethod
    def from_dict(cls, config_dict: dict, **kwargs) -> "DriveCodeConfig | tuple[DriveCodeConfig, dict]":
        """Stock `from_dict`; the number and vision paths are checked again after its keyword overrides, which it
        sets one by one after `__init__` (`from_pretrained(folder, number_mode="xVal")` would pass unchecked)."""
        loaded = super().from_dict(config_dict, **kwargs)
        config = loaded[0] if isinstance(loaded, tuple) else loaded
        # The tie is the wrapped model's, also after an override (`text_config={"tie_word_embeddings": False}`)
        wrapped = getattr(config, "vlm_config", None) or config.text_config
        tied = bool(getattr(wrapped, "tie_word_embeddings", False))
        if "tie_word_embeddings" in kwargs and bool(kwargs["tie_word_embeddings"]) != tied:
            # (set on the top level only, it left the wrapped model tied as before and the config saying otherwise)
            sub = "vlm_config" if getattr(config, "vlm_config", None) is not None else "text_config"
            raise ValueError(
                f"{cls.__name__}: tie_word_embeddings={kwargs['tie_word_embeddings']!r} is not an input: the tie is "
                f"the wrapped model's ({sub}.tie_word_embeddings={tied}); pass "
                f'{sub}={{"tie_word_embeddings": {bool(kwargs["tie_word_embeddings"])}}} to change it.'
            )
        config.tie_word_embeddings = tied
        config.validate_number_path()
        config.validate_vision_path()
        return loaded

    def to_diff_dict(self) -> dict:
        """Stock `to_diff_dict` (what `save_pretrained` writes), without the wrapped configs' `_name_or_path`: the
        stock one drops only the top level's, so a model wrapped from a local folder wrote that folder's path
        (`text_config` / `vlm_config._name_or_path = "/home/..."`) into config.json, and onto the Hub with it."""
        return _without_name_or_path(super().to_diff_dict())

    # Stock `generate` (5.27.1) caps its default length (20 new tokens) at the top-level
    # `config.max_position_embeddings` and its `MaxLengthCriteria` warns past it. The wrapper has no positions of
    # its own: the field is the wrapped model's top-level one (the LM's; the VLM's, which LLaVA-NeXT and Idefics3
    # do not have), read and set there, so generate stops and warns where the wrapped model's own does. It is never
    # stored on this config, so never saved at its top level.
    @property
    def max_position_embeddings(self):
        """The wrapped model's `max_position_embeddings` (an `AttributeError` where it has none, as on its own)."""
        return (getattr(self, "vlm_config", None) or self.text_config).max_position_embeddings

    @max_position_embeddings.setter
    def max_position_embeddings(self, value):
        (getattr(self, "vlm_config", None) or self.text_config).max_position_embeddings = value

    @property
    def number_embedding(self) -> str:
        """How a `<number_token>` is embedded in this mode: `"projector"`, `"xval"` or `"token"`."""
        return NUMBER_MODES[self.number_mode].embedding

    @property
    def uses_number_head(self) -> bool:
        """Whether this mode trains the number head and decodes numbers with it."""
        return NUMBER_MODES[self.number_mode].numbers_out

    @property
    def uses_number_path(self) -> bool:
        """Whether `<number_token>` carries a value in or out (every mode but `text`)."""
        mode = NUMBER_MODES[self.number_mode]
        return mode.numbers_in or mode.numbers_out

    def validate_number_path(self) -> None:
        if self.number_mode not in NUMBER_MODES:
            raise ValueError(
                f"DriveCodeConfig: unknown number_mode={self.number_mode!r}; expected one of {sorted(NUMBER_MODES)}."
            )
        vocab_size = getattr(self.text_config, "vocab_size", None)
        if self.number_token_id is not None:
            if isinstance(self.number_token_id, bool) or not isinstance(self.number_token_id, int):
                raise ValueError(
                    f"DriveCodeConfig: number_token_id must be an int, got {self.number_token_id!r}."
                )
            if vocab_size is not None and not 0 <= self.number_token_id < vocab_size:
                raise ValueError(
                    f"DriveCodeConfig: number_token_id={self.number_token_id} is outside the vocabulary "
                    f"(text_config.vocab_size={vocab_size}); add `<number_token>` to the tokenizer and resize."
                )
        elif self.uses_number_path:
            # A config that is only being instantiated for its defaults (save/diff machinery) has no id yet;
            # the model refuses to run a number path without one.
            logger.info(
                "DriveCodeConfig: number_token_id is not set; the number path is inactive until it is."
            )
        for name in ("number_loss_weight", "waypoint_loss_weight", "number_projector_init_std"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < math.inf:
                raise ValueError(f"DriveCodeConfig: {name} must be a finite number >= 0, got {value!r}.")
        if self.text_config is not None and getattr(self.text_config, "is_encoder_decoder", False):
            raise ValueError(
                f"DriveCodeConfig: text_config must be a decoder-only LM, got model_type="
                f"{self.text_config.model_type!r} (encoder-decoder)."
            )

    def validate_vision_path(self) -> None:
        """Fills the default AnyRes pinpoints and checks the vision fields (only when a vision tower is set)."""
        if self.vision_config is None:
            return
        tile = getattr(self.vision_config, "image_size", None)
        if not isinstance(tile, int) or getattr(self.vision_config, "patch_size", None) is None:
            raise ValueError(
                f"DriveCodeConfig: vision_config ({self.vision_config.model_type!r}) needs an int `image_size` and a "
                f"`patch_size` (the AnyRes tile and patch sizes), got image_size={tile!r}."
            )
        if self.image_grid_pinpoints is None:
            self.image_grid_pinpoints = default_grid_pinpoints(tile)
        pinpoints = [list(p) for p in self.image_grid_pinpoints]
        if not pinpoints:
            raise ValueError(
                "DriveCodeConfig: image_grid_pinpoints is empty; give at least one [height, width]."
            )
        bad = [p for p in pinpoints if len(p) != 2 or p[0] % tile or p[1] % tile or min(p) <= 0]
        if bad:
            raise ValueError(
                f"DriveCodeConfig: image_grid_pinpoints {bad} are not positive [height, width] multiples of the tile "
                f"size vision_config.image_size={tile}."
            )
        self.image_grid_pinpoints = pinpoints
        # A sequence of layers is stored as a list, as the pinpoints are.
        if isinstance(self.vision_feature_layer, tuple):
            self.vision_feature_layer = list(self.vision_feature_layer)
        layers = (
            self.vision_feature_layer
            if isinstance(self.vision_feature_layer, list)
            else [self.vision_feature_layer]
        )
        depth = getattr(self.vision_config, "num_hidden_layers", None)
        # hidden_states holds the embeddings and one state per layer: indices -(depth + 1) .. depth.
        bad = [
            k
            for k in layers
            if not isinstance(k, int) or (depth is not None and not -(depth + 1) <= k <= depth)
        ]
        if not layers or bad:
            raise ValueError(
                f"DriveCodeConfig: vision_feature_layer={self.vision_feature_layer!r} must be an int or a non-empty list "
                f"of ints indexing the tower's hidden states ({depth} layers: -{(depth or 0) + 1}..{depth})."
            )
        if self.vision_feature_select_strategy not in ("default", "full"):
            raise ValueError(
                f"DriveCodeConfig: vision_feature_select_strategy={self.vision_feature_select_strategy!r}; expected "
                f"'default' (drop CLS) or 'full'."
            )
        vocab_size = getattr(self.text_config, "vocab_size", None)
        if self.image_token_id is not None:
            if vocab_size is not None and not 0 <= self.image_token_id < vocab_size:
                raise ValueError(
                    f"DriveCodeConfig: image_token_id={self.image_token_id} is outside the vocabulary "
                    f"(text_config.vocab_size={vocab_size}); add `<image>` to the tokenizer and resize."
                )
            if self.image_token_id == self.number_token_id:
                raise ValueError(
                    f"DriveCodeConfig: image_token_id and number_token_id are both {self.image_token_id}."
                )


def text_embedding_size(text_config) -> int:
    """The width of a text config's input embeddings and last hidden states, which the number and image paths write
    and read: `hidden_size`, or OPT's `word_embed_proj_dim` where it differs (OPT-350m's 1024-wide layers project
    512-wide embeddings in and out)."""
    return getattr(text_config, "word_embed_proj_dim", None) or text_config.hidden_size


def _without_name_or_path(config_dict: dict) -> dict:
    """`config_dict` with the `_name_or_path` of every nested config dict removed (the top level's is kept)."""

    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k != "_name_or_path"}
        return value

    return {key: strip(value) for key, value in config_dict.items()}


__all__ = ["DriveCodeConfig", "NUMBER_MODES", "NumberMode", "default_grid_pinpoints", "text_embedding_size"]
