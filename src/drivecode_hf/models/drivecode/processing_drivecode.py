"""DriveCode processor: raw driving text (or conversations) -> `input_ids` + aligned `number_values`, and back.

Owns `DriveCodeProcessor`: it finds the quantities in the text with `number_text.NumberScanner` (the
paper's preprocessing), replaces them by `<number_token>` according to the arm (`number_mode`), tokenises,
pads and truncates while keeping each value under its token, builds assistant-only training labels for
multi-turn conversations, and writes numbers back into decoded text. It does not own the number rules
themselves (`number_text_drivecode.py`), the model, or image preprocessing (the image-processor slot is for the
vision processor).

This file travels with saved processors (remote code): it imports only its flat siblings, transformers and
torch.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import dataclasses
import functools
import math
import numbers
import operator
import os
import re
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from transformers import BatchFeature
from transformers.processing_utils import ProcessorMixin
from transformers.utils import logging

from .configuration_drivecode import NUMBER_MODES
from .image_processing_drivecode import (
    IMAGE_TOKEN,
    add_image_token,
    check_image_token_counts,
    prepare_image_inputs,
)
from .number_text_drivecode import (
    CANONICAL_UNITS,
    FLOAT32_MAX,
    NUMBER_SCANNER_VERSION,
    NUMBER_TOKEN,
    NumberScanner,
    NumberSpan,
    NumberTextConfig,
    add_special_token,
    float32_holds,
    splice_numbers,
)

try:
    import torch
except ImportError:  # pragma: no cover - torch is a hard dependency of the model, not of this file
    torch = None

logger = logging.get_logger(__name__)

_ROLE_ALIASES = {
    "human": "user",
    "user": "user",
    "gpt": "assistant",
    "assistant": "assistant",
    "system": "system",
}
IGNORE_INDEX = -100


# ------------------------------------------------------------------------------------------------------------------
# ProcessorMixin internals (checked on transformers 5.27.1), for an optional image processor: `ProcessorMixin`
# infers the sub-processors from the `__init__` parameter names and requires every one (`image_processor=None`
# raises TypeError), and `from_pretrained` loads every one that `get_attributes()` names. `_SubProcessorNames`
# (the class's `get_attributes`) and `_TEXT_ONLY_LOAD` (set by the `_resolve_subprocessors` override while a
# text-only folder loads) are the only places this module relies on them.
_TEXT_ONLY_LOAD: contextvars.ContextVar[bool] = contextvars.ContextVar(
    "drivecode_text_only_load", default=False
)


class _SubProcessorNames:
    """`get_attributes` of `DriveCodeProcessor`: the sub-processors that are actually present.

    `ProcessorMixin` infers sub-processors from the `__init__` parameter names and then insists that every
    one of them is given (an `image_processor=None` raises TypeError). Here the list depends on the instance:
    `["tokenizer"]` for a text-only processor, `["tokenizer", "image_processor"]` once an image processor is
    set. At class level it lists both, except while `from_pretrained` loads a folder that holds no image
    processor (see `DriveCodeProcessor._resolve_subprocessors`).
    """

    def __get__(self, obj, objtype=None):
        def get_attributes() -> list[str]:
            if obj is not None:
                return (
                    ["tokenizer", "image_processor"]
                    if obj.__dict__.get("_has_image_processor")
                    else ["tokenizer"]
                )
            return ["tokenizer"] if _TEXT_ONLY_LOAD.get() else ["tokenizer", "image_processor"]

        return get_attributes


# ------------------------------------------------------------------------------------------------------------------


def role_and_content(message: dict, owner: str, sample: int, turn: int) -> tuple[str, Any]:
    """A LLaVA (`from` / `value`) or chat (`role` / `content`) message -> (`user` / `assistant` / `system`, content)."""
    if "from" in message:
        role, content = message["from"], message.get("value")
    else:
        role, content = message.get("role"), message.get("content")
    if role not in _ROLE_ALIASES:
        raise ValueError(
            f"{owner}: sample {sample}, turn {turn}: unknown role {role!r}; expected one of {sorted(_ROLE_ALIASES)}."
        )
    return _ROLE_ALIASES[role], content


def _check_number_mode(mode: str, owner: str) -> None:
    if mode not in NUMBER_MODES:
        raise ValueError(f"{owner}: unknown number_mode={mode!r}; expected one of {tuple(NUMBER_MODES)}.")


def _check_scanner_version(saved: Any) -> None:
    """Warns when a processor was saved by another version of the number scanner (`None`: saved before the field)."""
    if saved is None or saved == NUMBER_SCANNER_VERSION:
        return
    if isinstance(saved, bool) or not isinstance(saved, int):
        raise ValueError(f"DriveCodeProcessor: number_scanner_version must be a whole number, got {saved!r}.")
    logger.warning(
        f"DriveCodeProcessor: processor_config.json was saved with number scanner version {saved}, this code's is "
        f"{NUMBER_SCANNER_VERSION}: some text may be read differently from how the model was trained "
        f"(docs/processor.md, 'Saving, loading'). Load the folder's own code (trust_remote_code=True where "
        f"drivecode_hf is not installed) or check the encodings of your data."
    )


def refuse_chat_template_inputs(owner: str, conversation: Any, why: str, takes: str, **options: Any) -> None:
    """The checks both processors' `apply_chat_template` make first: each option given (`options`, truthy) is not
    supported (`why` says why), and a string is not a conversation (`processor(text=...)` takes `takes`)."""
    for name, value in options.items():
        if value:
            raise ValueError(f"{owner}.apply_chat_template: {name}={value!r:.60} is not supported {why}.")
    if isinstance(conversation, str) or (
        isinstance(conversation, (list, tuple)) and any(isinstance(sample, str) for sample in conversation)
    ):
        raise TypeError(
            f"{owner}.apply_chat_template: give a conversation (a list of message dicts) or a list of them, not a "
            f"string; processor(text=...) takes {takes}."
        )


def _renumber_pairs(pairs: list[int]) -> list[int]:
    """Pair ids renumbered 0, 1, ... in order; an id that lost its partner (truncation) becomes -1."""
    counts: dict[int, int] = {}
    for p in pairs:
        if p >= 0:
            counts[p] = counts.get(p, 0) + 1
    mapping = {p: k for k, p in enumerate(sorted(p for p, c in counts.items() if c == 2))}
    return [mapping.get(p, -1) for p in pairs]


def _shift_pairs(pairs: list[int], offset: int) -> tuple[list[int], int]:
    """One turn's pair ids (they restart at 0 in each turn) shifted by `offset`, so that they are unique within
    the row -> (shifted ids, the offset for the next turn)."""
    valid = [p for p in pairs if p >= 0]
    return [p + offset if p >= 0 else -1 for p in pairs], offset + (max(valid) + 1 if valid else 0)


def _check_row_counts(n_rows: int, n_values: int, method: str) -> None:
    """Refuses `number_values` with another number of rows than the sequences (zip would drop the extra rows)."""
    if n_rows != n_values:
        raise ValueError(
            f"DriveCodeProcessor.{method}: {n_rows} sequences but number_values has {n_values} rows; give one row "
            f"of values per sequence."
        )


def _check_side(value: Any, name: str) -> None:
    if value is not None and value not in ("left", "right"):
        raise ValueError(f"DriveCodeProcessor: {name} must be 'left' or 'right', got {value!r}.")


def require_processor_config(folder: Any, owner: str) -> None:
    """Refuses a local folder without `processor_config.json`, naming it.

    That file holds the number mode and normalisation statistics (and, for a VLM, its image processor's
    settings); without it transformers would build a default processor, or name another file in its error.
    """
    if isinstance(folder, (str, os.PathLike)) and os.path.isdir(folder):
        if not os.path.isfile(os.path.join(folder, "processor_config.json")):
            raise ValueError(
                f"{owner}.from_pretrained: {os.fspath(folder)} lacks processor_config.json (the number mode and "
                f"normalisation statistics); save the processor with processor.save_pretrained or "
                f"save_drivecode_folder"
            )


def _typed_messages(conversation: Any) -> bool:
    """Whether a conversation (or a batch of them) holds message objects or typed content parts (lists of
    `{"type": ...}`), which `ProcessorMixin.apply_chat_template` renders and `__call__` does not take."""
    samples = conversation if conversation and isinstance(conversation[0], (list, tuple)) else [conversation]
    for sample in samples:
        for message in sample if isinstance(sample, (list, tuple)) else []:
            content = (
                message.get("content") if isinstance(message, dict) else getattr(message, "content", None)
            )
            if not isinstance(message, dict) or isinstance(content, (list, tuple)):
                return True
    return False


def _as_list(x: Any) -> list:
    if torch is not None and isinstance(x, torch.Tensor):
        return x.tolist()
    if hasattr(x, "tolist"):
        return x.tolist()
    return list(x)


def check_continue_final_message(
    continue_final: Any, add_generation_prompt: bool, all_chats: bool, owner: str
) -> None:
    """`continue_final_message` takes conversations and excludes `add_generation_prompt` (as in transformers)."""
    if not isinstance(
        continue_final, bool
    ):  # (transformers also takes a message field's name; not supported)
        raise ValueError(
            f"{owner}: continue_final_message must be True or False, got {continue_final!r:.60}."
        )
    if continue_final and add_generation_prompt:
        raise ValueError(
            f"{owner}: continue_final_message=True leaves the final message open, add_generation_prompt=True "
            "starts a new one; give one of them."
        )
    if continue_final and not all_chats:
        raise ValueError(f"{owner}: continue_final_message=True needs conversations, not plain text.")


def final_message_span(full: str, content: str, sample: int, owner: str) -> tuple[int, int]:
    """Where the final message's text sits in a chat rendered with `continue_final_message=True`, which the
    template's rendering ends with (transformers cuts the rendering right after it, its text stripped)."""
    start = full.rfind(content.strip()) if content.strip() else len(full)
    if start < 0:
        raise ValueError(
            f"{owner}: sample {sample}: cannot locate the final message in the rendered chat template."
        )
    return start, len(full)


def in_spans(offsets: Sequence[tuple[int, int]], spans: Sequence[tuple[int, int]]) -> list[bool]:
    """Whether each token (its character `offsets`) overlaps one of the character `spans` (the assistant turns).

    A token of blanks that the tokenizer's post-processor trimmed to no characters (`ByteLevel(trim_offsets=True)`,
    RoBERTa's: `(b, b)` for the blank before a `<number_token>`) is the character before `b`; a special token the
    tokenizer added (`(0, 0)`) overlaps none."""
    out = []
    for a, b in offsets:
        if a == b:
            a = b - 1
        out.append(any(a < hi and b > lo for lo, hi in spans))
    return out


_CONTENT_MARK = "\ue003"  # (a private-use character: in no template or message)


def _content_start(
    messages: list[dict], i: int, upto: str, content: str, render: Callable[[list[dict], bool], str]
) -> int:
    """Where the text of assistant turn `i` starts in `upto` (the chat rendered up to it): after what the template
    writes before a turn with a marker for its text, when `upto` has the text there; else its last occurrence
    (a template that rewrites the text). Searching from the end alone found a short answer inside what closes it
    ("end" in `<|im_end|>`)."""
    message = messages[i]
    text = _CONTENT_MARK if isinstance(message["content"], str) else [{"type": "text", "text": _CONTENT_MARK}]
    try:
        probe = render([*messages[:i], {**message, "content": text}], False)
    except Exception:  # (a template that refuses the marker: the search below, as before)
        probe = ""
    head = probe[: probe.find(_CONTENT_MARK)] if _CONTENT_MARK in probe else None
    if head is not None and upto.startswith(head) and upto.startswith(content, len(head)):
        return len(head)
    return upto.rfind(content)


_NUMBER_MARK = re.compile("\ue004([0-9]+)\ue005")  # (private-use characters, as `_CONTENT_MARK`)


def mark_numbers(texts: Sequence[str]) -> list[str]:
    """`texts` with their `<number_token>`s written as marks of their numbers, 0, 1, ... across the texts."""
    marked, first = [], 0
    for text in texts:
        pieces = text.split(NUMBER_TOKEN)
        marked.append(
            "".join(f"{piece}\ue004{first + k}\ue005" for k, piece in enumerate(pieces[:-1])) + pieces[-1]
        )
        first += len(pieces) - 1
    return marked


def rendered_number_order(
    marked: str, full: str, places: Sequence[str], sample: int, owner: str
) -> list[int] | None:
    """The numbers of a chat (0, 1, ... in message order; `places[k]` names number k's message) in the order that
    `full`, the rendered chat, writes their `<number_token>`s, from `marked`, the chat rendered with the numbers
    marked (`mark_numbers`); the values follow the messages, so a template that writes them in another order (a
    system message last, content parts reversed) would give each `<number_token>` another's value. None when the
    order is the messages', or when the template reads the text (`marked`, marks as `<number_token>`, is not
    `full`). A number written other than once (a message left out or written twice) is a `ValueError` naming it."""
    order = [int(k) for k in _NUMBER_MARK.findall(marked)]
    if order == list(range(len(places))) or _NUMBER_MARK.sub(NUMBER_TOKEN, marked) != full:
        return None
    if sorted(order) == list(range(len(places))):
        return order
    odd = dict.fromkeys(
        f"{place} written {order.count(k)} times" for k, place in enumerate(places) if order.count(k) != 1
    )
    raise ValueError(
        f"{owner}: sample {sample}: the chat template writes {len(order)} {NUMBER_TOKEN} for the {len(places)} "
        f"numbers of the messages: it writes a text part holding numbers other than once: {', '.join(odd)}, so "
        f"the numbers cannot be placed; keep numbers out of that message or pass a chat_template that writes each "
        f"text part once."
    )


def _without_chat_end(upto: str, full: str, specials: Sequence[str]) -> str:
    """`upto` (the chat rendered up to a turn) without the special tokens that the template writes only after a
    whole chat (Phi-3's `<|endoftext|>` after the last `<|end|>\n`), dropped from its end while `full` does not
    start with it; `upto` itself when `full` starts with it or dropping them does not make it so."""
    text = upto
    while not full.startswith(text):
        ends = [s for s in specials if s and text.endswith(s)]
        if not ends:
            return upto
        text = text[: -len(max(ends, key=len))]
    return text


def assistant_turn_spans(
    messages: list[dict],
    full: str,
    render: Callable[[list[dict], bool], str],
    sample: int,
    owner: str,
    text_of: Callable[[dict], str] = operator.itemgetter("content"),
    specials: Sequence[str] = (),
) -> list[tuple[int, int]]:
    """The character spans of the assistant turns of `messages` in `full`, the chat rendered whole (with a
    generation prompt or a prefill, or not). `render(messages, add_generation_prompt)` renders part of the chat,
    `text_of(message)` is a turn's text as the template writes it, `specials` the tokenizer's special tokens.

    A turn runs from the end of the chat before it with a generation prompt to the end of the chat up to it, where
    the template is prefix-stable; otherwise it is found by its text (and what closes it), in order. A template
    that writes no generation prompt writes the turn's header in the turn (`<|im_start|>assistant\n`), which is
    not the turn's: the turn starts at its text. The chat up to a turn ends without the special tokens written
    only after a whole chat (Phi-3's end of text), which an earlier turn does not have in `full`. A turn that
    cannot be located is a `ValueError` naming it. Shared by `DriveCodeProcessor` and `DriveCodeVLMProcessor`."""
    spans = []
    for i, message in enumerate(messages):
        if message["role"] != "assistant":
            continue
        upto = _without_chat_end(render(messages[: i + 1], False), full, specials)
        prefix = render(messages[:i], True) if i else ""
        content = text_of(message)
        if i and upto.startswith(prefix) and full.startswith(upto):
            start = len(prefix)
            if not (content and upto.startswith(content, start)) and prefix == render(messages[:i], False):
                # (no generation prompt: the header the turn writes before its text is not labelled)
                start = max(start, _content_start(messages, i, upto, content, render))
            spans.append((start, len(upto)))
            continue
        # Templates that are not prefix-stable (e.g. a default system prompt): find the content instead.
        at = _content_start(messages, i, upto, content, render)
        if at >= 0 and full.startswith(upto):
            spans.append((at, len(upto)))
            continue
        # A template that renders the last assistant turn otherwise (Qwen3's `<think>` block after the last
        # user message): the turn is its content and what closes it (`upto`'s end after the content), found
        # in the whole chat from where the chat up to this turn stops matching it (past the turns before: a
        # user message with the same text is not the answer); an empty answer cannot be told apart.
        closing = upto[at + len(content) :] if at >= 0 and content else None
        begin = max(len(os.path.commonprefix([prefix, full])), spans[-1][1] if spans else 0)
        start = full.find(content, begin) if closing is not None else -1
        end = start + len(content) + len(closing or "")
        if start < 0 or full[start + len(content) : end] != closing:
            raise ValueError(
                f"{owner}: sample {sample}, turn {i}: cannot locate the assistant turn in the rendered chat "
                f"template."
            )
        spans.append((start, end))
    return spans


@contextlib.contextmanager
def backend_state_kept(tokenizer: Any):
    """Puts the padding and truncation of `tokenizer`'s backend (`tokenizers.Tokenizer`) back as they were.

    Each transformers tokenizer call sets them on the backend for itself and leaves them there (`padding=True,
    padding_side="left"`: left padding on), and `save_pretrained` writes them into `tokenizer.json`, where
    `tokenizers.Tokenizer.from_file` (a Rust server) then pads every encoding and a reloaded tokenizer takes its
    `padding_side` from them. transformers users see no difference: every call sets its own.
    """
    backend = getattr(tokenizer, "backend_tokenizer", None)  # a slow (Python) tokenizer has none
    if backend is None:
        yield
        return
    padding, truncation = backend.padding, backend.truncation
    try:
        yield
    finally:
        if padding is None:
            backend.no_padding()
        else:
            backend.enable_padding(**padding)
        if truncation is None:
            backend.no_truncation()
        else:
            backend.enable_truncation(**truncation)


def keeps_backend_state(method: Callable) -> Callable:
    """A processor method that leaves its tokenizer's backend padding and truncation as it found them."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with backend_state_kept(self.tokenizer):
            return method(self, *args, **kwargs)

    return wrapper


def _as_floats(x: Any) -> list[float]:
    """A row of explicit number values as floats. A string or a bool is refused (a `TypeError` naming it):
    `float("3")` and `float(True)` would pass, but such a row is text or flags, not measured values."""
    values = _as_list(x)
    for v in values:
        # (numpy's bool is `numpy.bool` in 2.x, `numpy.bool_` before; neither subclasses `bool`)
        if isinstance(v, (str, bytes)) or type(v).__name__ in ("bool", "bool_"):
            raise TypeError(f"{v!r} is a {type(v).__name__}, not a number")
    return [float(v) for v in values]


class DriveCodeProcessor(ProcessorMixin):
    r"""
    Turns driving text into DriveCode model inputs: each physical quantity becomes one `<number_token>` whose
    float value sits in `number_values` at the same position (NaN elsewhere); counts, identifiers, list markers,
    dates and versions stay text (rules: [`NumberTextConfig`], documented in `docs/processor.md`).

    Text-only use needs no image processor. `ProcessorMixin` infers sub-processors from `__init__` parameter
    names and would require `image_processor`; this class overrides `get_attributes` per instance, so a
    processor built without an image processor has only the `tokenizer` sub-processor, saves no image
    processor and reloads (also through `AutoProcessor` and remote code) without one. Passing an
    `ImageProcessingMixin` adds it back as a regular sub-processor (saved, reloaded, type-checked).

    Args:
        tokenizer (`PreTrainedTokenizerBase`):
            Any tokenizer. `<number_token>` is added as a special token when missing (this mutates the
            tokenizer: resize the model's embeddings to `len(tokenizer)`).
        image_processor (`ImageProcessingMixin`, *optional*):
            Slot for the vision processor; `None` for text-only use.
        number_config (`dict` or `NumberTextConfig`, *optional*):
            Extraction, unit, precision and normalisation rules. Saved in `processor_config.json`.
        number_mode (`str`, *optional*, defaults to `"drivecode"`):
            The arm the inputs are built for: `"drivecode"` / `"xval"` (every quantity is a token), `"text"`
            (no quantity is a token; numbers are rewritten as `decode` writes them), `"variant"` (prompt numbers
            text, assistant numbers tokens), `"variant2"` (the reverse). Plain-text input counts as prompt.
        chat_template (`str`, *optional*):
            Jinja chat template for conversations; defaults to the tokenizer's.
        number_scanner_version (`int`, *optional*):
            The `NUMBER_SCANNER_VERSION` of the code that saved `processor_config.json`, given by `from_pretrained`: a
            version other than this code's is warned about (the text may be read differently from how the model
            was trained). A folder saved without it loads without a warning. The processor always saves its own.

    Model inputs (`__call__`): `input_ids`, `attention_mask`, `number_values` (float32, model space, NaN
    where the token is not `<number_token>`), `number_pair_ids` (int64, pair index within the row for both
    members of an (x, y) pair, -1 elsewhere; always present) and, for conversations with `return_labels=True`,
    `labels` (-100 outside assistant turns and on padding). Per-number metadata (kind, unit, original text)
    comes from [`~DriveCodeProcessor.extract_numbers`] / [`~DriveCodeProcessor.encode_numbers`], never from
    the model inputs.
    """

    get_attributes = _SubProcessorNames()

    def __init__(
        self,
        tokenizer=None,
        image_processor=None,
        number_config: dict | NumberTextConfig | None = None,
        number_mode: str = "drivecode",
        chat_template: str | None = None,
        number_scanner_version: int | None = None,
        **kwargs,
    ):
        if tokenizer is None:
            raise ValueError("DriveCodeProcessor needs a tokenizer (tokenizer=None was given).")
        _check_number_mode(number_mode, "DriveCodeProcessor")
        _check_scanner_version(number_scanner_version)
        self._has_image_processor = image_processor is not None
        subs = {"tokenizer": tokenizer}
        if image_processor is not None:
            subs["image_processor"] = image_processor
        super().__init__(chat_template=chat_template, **subs, **kwargs)
        # A copy: the processor fills in the defaults and may be edited later, neither of which reaches the caller's.
        self.number_config = (
            copy.deepcopy(number_config) if isinstance(number_config, dict) else number_config
        )
        self._build_scanner()
        self.number_mode = number_mode
        self.number_scanner_version = NUMBER_SCANNER_VERSION
        self.number_token = NUMBER_TOKEN
        with backend_state_kept(tokenizer):  # (the checks encode probes)
            self.number_token_id = self._ensure_number_token(tokenizer)
            # With an image processor, `<image>` is a special token too (resize the model's embeddings).
            self.image_token = IMAGE_TOKEN
            self.image_token_id = add_image_token(tokenizer) if image_processor is not None else None

    # -- setup -------------------------------------------------------------------------------------------

    @staticmethod
    def _ensure_number_token(tokenizer) -> int:
        missing = NUMBER_TOKEN not in tokenizer.get_vocab()
        token_id = add_special_token(tokenizer, NUMBER_TOKEN)
        if missing:
            logger.info(
                f"DriveCodeProcessor: added {NUMBER_TOKEN} to the tokenizer (id {token_id}); resize the model's "
                f"embeddings to {len(tokenizer)}."
            )
        encoded = tokenizer.encode(f"a {NUMBER_TOKEN} b", add_special_tokens=False)
        if encoded.count(token_id) != 1:
            raise ValueError(
                f"DriveCodeProcessor: the tokenizer does not encode {NUMBER_TOKEN} as the single token {token_id} "
                f"(got {encoded}); add it as a special token."
            )
        return token_id

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, *args, **kwargs):
        """Stock `from_pretrained`; a local folder that lacks a processor file gets an error that names it.

        Without `processor_config.json` transformers would build a default processor from the tokenizer alone
        (`drivecode` mode, no normalisation statistics): numbers would then be embedded and decoded wrongly.
        """
        require_processor_config(pretrained_model_name_or_path, cls.__name__)
        folder = (
            os.fspath(pretrained_model_name_or_path)
            if isinstance(pretrained_model_name_or_path, (str, os.PathLike))
            else ""
        )
        tokenizer_folder = os.path.join(folder, kwargs.get("subfolder") or "")
        if (
            folder
            and "tokenizer" not in kwargs  # (a tokenizer given: the folder need not hold one)
            and os.path.isdir(tokenizer_folder)
            and not os.path.isfile(os.path.join(tokenizer_folder, "tokenizer_config.json"))
        ):
            # The tokenizer would load without its special tokens (pad, bos, eos: None) and fail later, unclearly.
            raise ValueError(
                f"{cls.__name__}.from_pretrained: {tokenizer_folder} lacks tokenizer_config.json; save the processor "
                "with processor.save_pretrained or save_drivecode_folder"
            )
        try:
            return super().from_pretrained(pretrained_model_name_or_path, *args, **kwargs)
        except (OSError, ValueError, TypeError) as err:
            if not folder or not os.path.isdir(folder):
                raise
            names = ("tokenizer.json", "tokenizer_config.json")  # (processor_config.json: checked above)
            missing = [name for name in names if not os.path.isfile(os.path.join(folder, name))]
            if not missing:
                raise
            raise ValueError(
                f"DriveCodeProcessor.from_pretrained: {folder} lacks {', '.join(missing)}; save the processor with "
                f"processor.save_pretrained or save_drivecode_folder (transformers said: {str(err)[:200]})"
            ) from err

    @classmethod
    def _resolve_subprocessors(cls, pretrained_model_name_or_path, processor_dict, **kwargs):
        # ProcessorMixin internals (see `_SubProcessorNames`): a folder saved from a text-only processor has no
        # image processor, so `get_attributes()` must not name one while it loads.
        has_image = kwargs.get("image_processor") is not None or isinstance(
            processor_dict.get("image_processor"), dict
        )
        token = _TEXT_ONLY_LOAD.set(not has_image)
        try:
            return super()._resolve_subprocessors(pretrained_model_name_or_path, processor_dict, **kwargs)
        finally:
            _TEXT_ONLY_LOAD.reset(token)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "number_config":  # always held as a dict, updated in place (a VLM processor shares it)
            value = {} if value is None else value.to_dict() if isinstance(value, NumberTextConfig) else value
        super().__setattr__(name, value)

    @property
    def scanner(self) -> NumberScanner:
        """The [`NumberScanner`] applying `number_config`: rebuilt (and the config checked) when `number_config` was
        edited or replaced since, so that encoding, decoding and `save_pretrained` always agree."""
        if self.number_config != self._scanner_source:
            self._build_scanner()
        return self._scanner

    def _build_scanner(self) -> None:
        """The scanner from `number_config` (partial: the defaults for the rest), which is then the full, checked
        config."""
        if not isinstance(
            self.number_config, dict
        ):  # (`__setattr__` makes None and a NumberTextConfig dicts)
            raise TypeError(
                f"DriveCodeProcessor: number_config must be a dict or a NumberTextConfig, got "
                f"{type(self.number_config).__name__}."
            )
        self._scanner = NumberScanner(NumberTextConfig.from_dict(self.number_config))
        self._adopt_scanner_config()

    def _adopt_scanner_config(self) -> None:
        """`number_config` := the scanner's config, updated in place (a `DriveCodeVLMProcessor` holds the same dict),
        and the copy `scanner` compares it with."""
        full = self._scanner.config.to_dict()
        self.number_config.clear()
        self.number_config.update(full)
        self._scanner_source = copy.deepcopy(full)

    @property
    def model_input_names(self) -> list[str]:
        names = ["input_ids", "attention_mask", "number_values", "number_pair_ids"]
        if self._has_image_processor:
            names += [n for n in getattr(self.image_processor, "model_input_names", []) if n not in names]
        return names

    # -- numbers -----------------------------------------------------------------------------------------

    def extract_numbers(self, text: str) -> list[NumberSpan]:
        """Every standalone number in `text` with `is_quantity`, `reason`, `kind`, `unit`, pair and value."""
        return self.scanner.scan(text)

    def encode_numbers(
        self, text: str, to_placeholder: bool = True
    ) -> tuple[str, list[float], list[NumberSpan]]:
        """`(placeholder_text, model_space_values, quantity_spans)` for a raw text (see `NumberScanner.replace`)."""
        return self.scanner.replace(text, to_placeholder=to_placeholder)

    def fit_normalization(
        self, data: Iterable[str | Sequence[dict]], number_values: Sequence[Sequence[float]] | None = None
    ) -> dict[str, dict[str, float]]:
        """Fits the per-kind statistics on training texts or conversations and stores them in `number_config`.

        With `number_values` (one list per item), the items are pre-placeholdered and those values are used;
        without, an item holding `<number_token>` is refused (as by `__call__`), and the statistics stay as they were.
        Only `normalization="zscore"` / `"minmax"` read the statistics; they are saved with the processor.
        """

        def items():
            for i, item in enumerate(data):
                values = None if number_values is None else number_values[i]
                contents = (
                    [item]
                    if isinstance(item, str)
                    else [m["content"] for m in self._normalize_conversation(item, i)]
                )
                n = sum(c.count(NUMBER_TOKEN) for c in contents)
                if values is None:
                    if n:  # nothing to fit for them: the statistics would be replaced by those of the rest
                        raise ValueError(
                            f"DriveCodeProcessor.fit_normalization: item {i} has {n} {NUMBER_TOKEN} but no "
                            f"number_values were given; pass number_values=[[...], ...] for pre-placeholdered data."
                        )
                    yield from contents
                    continue
                values = self._check_values(values, n, i)
                used = 0
                for content in contents:
                    n = content.count(NUMBER_TOKEN)
                    yield content, values[used : used + n]
                    used += n

        stats = self.scanner.fit_normalization(items())
        self._adopt_scanner_config()
        return stats

    # -- inputs ------------------------------------------------------------------------------------------

    @staticmethod
    def _normalize_conversation(conversation: Sequence[dict], sample: int) -> list[dict]:
        messages = []
        for turn, message in enumerate(conversation):
            role, content = role_and_content(message, "DriveCodeProcessor", sample, turn)
            if not isinstance(content, str):
                raise TypeError(
                    f"DriveCodeProcessor: sample {sample}, turn {turn}: content must be a string, got "
                    f"{type(content).__name__}."
                )
            messages.append({"role": role, "content": content})
        return messages

    def _convert_segment(
        self, text: str, to_placeholder: bool, explicit: list[float] | None, sample: int
    ) -> tuple[str, list[float], list[int]]:
        """One prompt / turn -> (text to tokenise, model-space values, pair index per value)."""
        sc = self.scanner
        if explicit is None:
            if NUMBER_TOKEN in text:
                raise ValueError(
                    f"DriveCodeProcessor: sample {sample}: the text has {text.count(NUMBER_TOKEN)} {NUMBER_TOKEN} "
                    f"but no number_values were given (0 values); pass number_values=[[...], ...] for "
                    f"pre-placeholdered text."
                )
            spans = [sp for sp in sc.scan(text) if sp.reason == "quantity"]
            self._check_canonical(spans, [sp.value for sp in spans], sample)
            new_text, values, spans = sc.replace(text, to_placeholder=to_placeholder, spans=spans)
            pairs = [sp.pair_index for sp in spans] if to_placeholder else []
            return new_text, values, pairs
        spans = sc.placeholder_spans(text)
        self._check_canonical(spans, explicit, sample)
        if to_placeholder:
            values = [sc.encode_value(v, sp) for v, sp in zip(explicit, spans)]
            return text, values, [sp.pair_index for sp in spans]
        # Adjacent placeholders get a blank between their numbers, as decode (`NumberScanner.fill`) writes them.
        written = [sc.format_as_decoded(v, sp) for v, sp in zip(explicit, spans)]
        return splice_numbers(text, spans, written), [], []

    def _check_canonical(self, spans: list[NumberSpan], written: list[float], sample: int) -> None:
        """Refuses a quantity that float32 holds as written but not in its canonical unit (`convert_units`:
        "2^127 km", written out in digits, is 1.7e41 m), in every arm: the number path cannot hold it, decode could
        not write it back (symlog encoded it, then decoded a perfect prediction as `<number_token>`; the text arm
        failed in decoding), and no normalisation statistic is to blame."""
        sc = self.scanner
        if not sc.config.convert_units:
            return
        for sp, value in zip(spans, written):
            canonical = sc.to_canonical(value, sp.unit)
            if not abs(canonical) <= FLOAT32_MAX:
                raise ValueError(
                    f"DriveCodeProcessor: sample {sample}: the quantity {value!r} {sp.unit} is {canonical:.4g} "
                    f"{CANONICAL_UNITS.get(sp.kind, '')} once converted to its canonical unit (convert_units=True), "
                    f"beyond the float32 number path (|value| <= {FLOAT32_MAX:.4g})."
                )

    def _check_values(self, values: Any, n_placeholders: int, sample: int) -> list[float]:
        try:
            values = _as_floats(values)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"DriveCodeProcessor: sample {sample}: number_values[{sample}] must be a list of numbers, got "
                f"{values!r:.80} ({err})."
            ) from None
        if len(values) != n_placeholders:
            raise ValueError(
                f"DriveCodeProcessor: sample {sample}: the text has {n_placeholders} {NUMBER_TOKEN} but "
                f"number_values[{sample}] has {len(values)} values."
            )
        precision = self.scanner._max_precision  # (one config check per call, not per value)
        for j, v in enumerate(values):
            if not math.isfinite(v):
                raise ValueError(
                    f"DriveCodeProcessor: sample {sample}: number_values[{sample}][{j}] = {v} is not finite."
                )
            # Explicit values cannot stay text: refuse what the float32 number path would change.
            if not float32_holds(v, precision):
                raise ValueError(
                    f"DriveCodeProcessor: sample {sample}: number_values[{sample}][{j}] = {v!r} cannot be held "
                    f"by the float32 number path ({'beyond its range' if abs(v) > FLOAT32_MAX else 'digits lost'}"
                    f"); write it as text (identifiers, timestamps) or in a larger unit."
                )
        return values

    def _special_token_strings(self) -> tuple[str, ...]:
        """The tokenizer's special-token strings that user text may not hold (cached per vocabulary size).

        `<number_token>` is not listed (a raw text holding it is refused by `_convert_segment`; with
        `number_values` it is the placeholder), nor `<image>` when an image processor places images.
        """
        tokenizer = self.tokenizer
        cached = self.__dict__.get("_special_strings_cache")
        if cached is not None and cached[0] == len(tokenizer):
            return cached[1]
        strings = set(getattr(tokenizer, "all_special_tokens", None) or [])
        for added in (getattr(tokenizer, "added_tokens_decoder", None) or {}).values():
            if getattr(added, "special", False):
                strings.add(str(added))
        strings.discard(NUMBER_TOKEN)
        if self._has_image_processor:
            strings.discard(self.image_token)
        result = tuple(sorted(s for s in strings if s))
        self._special_strings_cache = (len(tokenizer), result)
        return result

    def _check_user_text(
        self,
        text: str,
        sample: int,
        turn: int | None = None,
        owner: str = "DriveCodeProcessor",
        allowed: tuple[str, ...] = (),
    ) -> None:
        """Refuses user text that is not valid Unicode or spells a special token (it would become the token).

        `allowed`: special tokens the caller places itself (a VLM's image token in a prompt)."""
        where = f"sample {sample}" + (f", turn {turn}" if turn is not None else "")
        if not isinstance(text, str):
            raise TypeError(f"{owner}: {where}: the text must be a string, got {type(text).__name__}.")
        if not text.isascii():
            try:
                text.encode("utf-8")
            except UnicodeEncodeError as err:
                raise ValueError(
                    f"{owner}: {where}: the text holds {text[err.start]!r} at position {err.start}, "
                    f"a lone surrogate (not valid Unicode); decode the source with errors='replace'."
                ) from None
        for token in self._special_token_strings():
            position = -1 if token in allowed else text.find(token)
            if position >= 0:
                raise ValueError(
                    f"{owner}: {where}: the text spells the special token {token!r} at position "
                    f"{position}; user text cannot hold special tokens (the tokenizer would read the real token). "
                    f"Remove it, or pass allow_special_tokens=True for text that is already rendered."
                )

    def _chat_template(self, chat_template: str | None = None) -> str:
        """The template conversations are rendered with: `chat_template`, else the processor's, else the
        tokenizer's."""
        template = chat_template or self.chat_template or getattr(self.tokenizer, "chat_template", None)
        if template is None:
            raise ValueError(
                "DriveCodeProcessor: conversations need a chat template (set tokenizer.chat_template or pass "
                "chat_template= to the processor)."
            )
        return template

    def _render_whole(
        self, messages: list[dict], add_generation_prompt: bool, continue_final_message: bool, template: str
    ) -> str:
        return self.tokenizer.apply_chat_template(
            messages,
            tokenize=False,
            add_generation_prompt=add_generation_prompt,
            continue_final_message=continue_final_message,
            chat_template=template,
        )

    def _render_conversation(
        self,
        messages: list[dict],
        add_generation_prompt: bool,
        sample: int,
        chat_template: str | None = None,
        continue_final_message: bool = False,
        labels: bool = True,
    ) -> tuple[str, list[tuple[int, int]]]:
        """-> (the rendered chat, the character spans of its assistant turns: only with `labels`, which need them; a
        prompt for inference renders with a template whose earlier answers cannot be located)."""
        template = self._chat_template(chat_template)

        def render(msgs: list[dict], gen: bool) -> str:
            return self.tokenizer.apply_chat_template(
                msgs, tokenize=False, add_generation_prompt=gen, chat_template=template
            )

        if continue_final_message:
            # The final message left open (a prefill), rendered by the template as transformers renders it.
            full = self._render_whole(messages, False, True, template)
            if not labels:
                return full, []
            head, final = messages[:-1], messages[-1]
            spans = self._render_conversation(head, True, sample, chat_template)[1] if head else []
            if final["role"] == "assistant":
                spans.append(final_message_span(full, final["content"], sample, "DriveCodeProcessor"))
            return full, spans
        full = render(messages, add_generation_prompt)
        if not labels:
            return full, []
        return full, assistant_turn_spans(
            messages, full, render, sample, "DriveCodeProcessor", specials=self._special_token_strings()
        )

    def _prepare(
        self,
        sample_input: str | Sequence[dict],
        explicit: list[float] | None,
        mode: str,
        add_generation_prompt: bool,
        sample: int,
        check_text: bool = True,
        chat_template: str | None = None,
        continue_final_message: bool = False,
        labels: bool = True,
    ) -> tuple[str, list[float], list[int], list[tuple[int, int]] | None]:
        prompt_ph, answer_ph = NUMBER_MODES[mode].numbers_in, NUMBER_MODES[mode].numbers_out
        if isinstance(sample_input, str):
            if check_text:
                self._check_user_text(sample_input, sample)
            if explicit is not None:
                explicit = self._check_values(explicit, sample_input.count(NUMBER_TOKEN), sample)
            text, values, pairs = self._convert_segment(sample_input, prompt_ph, explicit, sample)
            return text, values, pairs, None
        messages = self._normalize_conversation(sample_input, sample)
        if check_text:
            for turn, message in enumerate(messages):
                self._check_user_text(message["content"], sample, turn)
        if explicit is not None:
            explicit = self._check_values(
                explicit, sum(m["content"].count(NUMBER_TOKEN) for m in messages), sample
            )
        values, pairs, out_messages, used, pair_offset = [], [], [], 0, 0
        for message in messages:
            n = message["content"].count(NUMBER_TOKEN)
            chunk = None if explicit is None else explicit[used : used + n]
            used += n
            to_ph = answer_ph if message["role"] == "assistant" else prompt_ph
            text, vals, prs = self._convert_segment(message["content"], to_ph, chunk, sample)
            values += vals
            prs, pair_offset = _shift_pairs(prs, pair_offset)
            pairs += prs
            out_messages.append({"role": message["role"], "content": text})
        text, spans = self._render_conversation(
            out_messages, add_generation_prompt, sample, chat_template, continue_final_message, labels
        )
        if values:  # (placed in the order the template writes them)
            contents = mark_numbers([m["content"] for m in out_messages])
            marked = [{**m, "content": c} for m, c in zip(out_messages, contents)]
            places = [
                f"turn {turn} ({m['role']})"
                for turn, m in enumerate(out_messages)
                for _ in range(m["content"].count(NUMBER_TOKEN))
            ]
            rendered = self._render_whole(
                marked, add_generation_prompt, continue_final_message, self._chat_template(chat_template)
            )
            order = rendered_number_order(rendered, text, places, sample, "DriveCodeProcessor")
            if order is not None:
                values, pairs = [values[k] for k in order], [pairs[k] for k in order]
        return text, values, pairs, spans

    @keeps_backend_state
    def __call__(
        self,
        text: str | list[str] | Sequence[dict] | list[Sequence[dict]] | None = None,
        images: Any = None,
        number_values: Sequence[Sequence[float]] | Sequence[float] | None = None,
        number_mode: str | None = None,
        return_labels: bool | None = None,
        add_generation_prompt: bool = False,
        continue_final_message: bool = False,
        padding: bool | str = False,
        truncation: bool | str | None = None,
        max_length: int | None = None,
        pad_to_multiple_of: int | None = None,
        padding_side: str | None = None,
        truncation_side: str | None = None,
        add_special_tokens: bool | None = None,
        return_tensors: str | None = None,
        allow_special_tokens: bool = False,
        chat_template: str | None = None,
        **kwargs,
    ) -> BatchFeature:
        r"""
        Builds model inputs from raw text, pre-placeholdered text with explicit values, or conversations.

        Args:
            text (`str`, `list[str]`, a conversation or a list of conversations):
                Raw driving text(s), or conversations as lists of `{"from": "human"|"gpt"|"system", "value": ...}`
                (LLaVA) or `{"role": ..., "content": ...}` messages, rendered with the chat template.
            images (*optional*):
                Needs an image processor. One image, a flat list (filling the `<image>` placeholders of the whole
                batch in order), or one list per sample (a clip: its frames fill that sample's placeholders in
                order). Write one `<image>` per image or frame; each is expanded to as many tokens as the vision
                path scatters for it (`image_processor.num_image_tokens`), and every mismatch is an error.
            number_values (`list[list[float]]`, *optional*):
                Explicit values, one list per sample, for text that already contains `<number_token>` (the
                released DriveCode data format). Values are in the written unit; the processor converts and
                normalises them like extracted ones. When given, no number extraction is done.
            number_mode (`str`, *optional*):
                Overrides the processor's arm for this call.
            return_labels (`bool`, *optional*):
                Return `labels` (assistant turns only, -100 elsewhere). Defaults to `True` for conversations
                without `add_generation_prompt`, and is not available for plain text.
            add_generation_prompt (`bool`, *optional*, defaults to `False`):
                Append the assistant header (inference on a conversation that ends with a user turn).
            continue_final_message (`bool`, *optional*, defaults to `False`):
                Leave the final message (an assistant one, usually) open for the model to continue (a prefill such
                as `"Speed:"`), rendered as the tokenizer's `apply_chat_template(..., continue_final_message=True)`
                renders it. Conversations only; not with `add_generation_prompt`. No labels by default.
            padding (`bool` or `str`, *optional*, defaults to `False`):
                `True` / `"longest"`, `"max_length"` or `False` / `"do_not_pad"`.
            truncation (`bool`, *optional*):
                Truncate to `max_length` (or the tokenizer's `model_max_length`) on `truncation_side`; a `max_length`
                without `truncation` or `padding` truncates too, as for tokenizers.
                Values stay under their tokens; a pair cut in half loses its pair id. The special tokens the
                tokenizer added (`<|bos|>`, ...) are kept, as its own truncation keeps them.
            max_length, pad_to_multiple_of, padding_side, truncation_side, add_special_tokens, return_tensors:
                As for tokenizers (`padding_side` / `truncation_side` default to the tokenizer's;
                `add_special_tokens` defaults, per sample, to `True` for plain text and `False` for conversations,
                whose template writes its own special tokens).
            allow_special_tokens (`bool`, *optional*, defaults to `False`):
                By default a text or message that spells a special token (`</s>`, `<|im_end|>`, ...) is refused,
                since the tokenizer would read it as the real token (user text forging structure). `True` lets
                already-rendered text through unchanged.
            chat_template (`str`, *optional*):
                Renders the conversations with this Jinja template instead of the processor's (or tokenizer's).

        Returns:
            [`BatchFeature`]: `input_ids`, `attention_mask`, `number_values`, `number_pair_ids` (and `labels`,
            image-processor outputs when applicable).
        """
        if kwargs:
            raise TypeError(f"DriveCodeProcessor.__call__ got unexpected arguments {sorted(kwargs)}.")
        _check_side(padding_side, "padding_side")
        _check_side(truncation_side, "truncation_side")
        if truncation not in (None, True, False, "longest_first", "only_first", "do_not_truncate"):
            raise ValueError(
                f"DriveCodeProcessor: truncation must be True, False, 'longest_first', 'only_first' or "
                f"'do_not_truncate' (each sample is one sequence), got {truncation!r}."
            )
        if max_length is not None and (
            isinstance(max_length, bool) or not isinstance(max_length, numbers.Integral) or max_length < 1
        ):
            raise ValueError(
                f"DriveCodeProcessor: max_length must be a positive int or None, got {max_length!r}."
            )
        multiple = pad_to_multiple_of
        if multiple is not None and (
            isinstance(multiple, bool) or not isinstance(multiple, numbers.Integral) or multiple < 1
        ):
            raise ValueError(
                f"DriveCodeProcessor: pad_to_multiple_of must be a positive int or None, got {multiple!r}."
            )
        if (
            multiple
            and truncation not in (None, False, "do_not_truncate")
            and padding not in (False, None, "do_not_pad")
            and self._truncation_limit(max_length) % multiple
        ):
            # (the tokenizer's rule: the padded rows would be longer than max_length)
            raise ValueError(
                f"DriveCodeProcessor: truncation to max_length={self._truncation_limit(max_length)} and padding to "
                f"a multiple of pad_to_multiple_of={multiple} would give rows longer than max_length; make "
                f"max_length a multiple of pad_to_multiple_of."
            )
        mode = number_mode or self.number_mode
        _check_number_mode(mode, "DriveCodeProcessor")
        batch, single = self._as_batch(text)
        is_conv = [not isinstance(s, str) for s in batch]
        # Images: each `<image>` becomes as many tokens as its image has AnyRes features (count-checked below).
        image_inputs, image_tokens = {}, None
        if images is not None and not self._has_image_processor:
            raise ValueError(
                "DriveCodeProcessor: images were given but this processor has no image processor."
            )
        if self._has_image_processor:
            batch, image_inputs, image_tokens = prepare_image_inputs(
                self.image_processor, batch, images, self.image_token, return_tensors
            )
        number_values = self._values_per_sample(number_values, single, len(batch))
        check_continue_final_message(
            continue_final_message, add_generation_prompt, all(is_conv), "DriveCodeProcessor"
        )
        if return_labels is None:
            return_labels = all(is_conv) and not add_generation_prompt and not continue_final_message
        elif return_labels and not all(is_conv):
            raise ValueError("DriveCodeProcessor: return_labels=True needs conversations (assistant turns).")
        texts, values, pairs, spans = self._prepare_batch(
            batch,
            number_values,
            mode,
            add_generation_prompt,
            not allow_special_tokens,
            chat_template,
            continue_final_message,
            return_labels,
        )
        if add_special_tokens is None:
            # Per sample: a plain text gets the tokenizer's special tokens, a conversation not (its template
            # writes them), also in a batch mixing both.
            add_special_tokens = [not conv for conv in is_conv]
        all_ids, labels = self._tokenize(texts, values, add_special_tokens, spans if return_labels else None)
        truncation_side = truncation_side or getattr(self.tokenizer, "truncation_side", "right")
        if truncation is None and max_length is not None and padding is False:
            truncation = True  # (a max_length alone truncates, as for tokenizers)
        if truncation and truncation != "do_not_truncate":
            self._truncate(
                all_ids,
                values,
                pairs,
                labels,
                self._truncation_limit(max_length),
                truncation_side,
                add_special_tokens,
            )
        if image_tokens is not None:
            check_image_token_counts(all_ids, self.image_token_id, image_tokens)
        target = self._padding_target([len(ids) for ids in all_ids], padding, max_length, pad_to_multiple_of)
        data = self._pad(all_ids, values, pairs, labels, target, padding_side)
        if return_tensors is not None:
            if len(set(len(r) for r in data["input_ids"])) > 1:
                raise ValueError(
                    "DriveCodeProcessor: samples have different lengths; use padding=True to return tensors."
                )
            data = self._to_tensors(data, return_tensors)
        elif single:
            data = {k: v[0] for k, v in data.items()}
        result = BatchFeature(data=data)
        result.update(image_inputs)
        return result

    @keeps_backend_state
    def apply_chat_template(
        self,
        conversation: Sequence[dict] | Sequence[Sequence[dict]],
        chat_template: str | None = None,
        tools: list[dict] | None = None,
        documents: list[dict] | None = None,
        add_generation_prompt: bool = False,
        continue_final_message: bool = False,
        return_assistant_tokens_mask: bool = False,
        tokenize: bool = False,
        return_tensors: str | None = "auto",
        return_dict: bool = False,
        load_audio_from_video: bool = False,
        processor_kwargs: dict | None = None,
        sanitize_control_tokens: bool | None = None,
        **kwargs,
    ) -> str | list[str] | Any:
        r"""
        Renders a conversation (or a list of them) with the chat template that `__call__` uses: `chat_template`,
        else the processor's, else the tokenizer's (`ProcessorMixin`'s version knew only the processor's and passed
        video and audio arguments to `__call__`).

        Messages are LLaVA turns (`from` / `value`) or `role` / `content` messages with string contents, as for
        `__call__`. With `tokenize=False` (the default) the rendered text is returned, numbers as written (one
        string per conversation for a list). With `tokenize=True` the conversations themselves go through `__call__`
        (numbers become `<number_token>` and values, labels cover the assistant turns): the `BatchFeature` with
        `return_dict=True`, else its `input_ids`. `processor_kwargs` and the other keyword arguments (`padding`,
        `number_values`, `number_mode`, ...) go to `__call__` then; with `tokenize=False` the keyword arguments are
        template variables; messages with typed content parts or message objects, which `__call__` does not take,
        are rendered there as `ProcessorMixin` renders them. `continue_final_message` leaves a final assistant
        message open (see `__call__`). `tools`, `documents` and
        `return_assistant_tokens_mask` are not supported (a `ValueError` names the one given), nor is
        `load_audio_from_video` (no audio path). `sanitize_control_tokens` is accepted and has nothing to do:
        `__call__` refuses message text that spells a special token (unless `allow_special_tokens=True`), whatever
        its value.
        """
        del sanitize_control_tokens  # see above
        refuse_chat_template_inputs(
            "DriveCodeProcessor",
            conversation,
            "(the processor renders plain conversations; assistant labels come with processor(conversation))",
            "plain text",
            tools=tools,
            documents=documents,
            return_assistant_tokens_mask=return_assistant_tokens_mask,
            load_audio_from_video=load_audio_from_video,
        )
        template = self._chat_template(chat_template)
        if not tokenize:
            if processor_kwargs:
                raise ValueError(
                    f"DriveCodeProcessor.apply_chat_template: processor_kwargs {sorted(processor_kwargs)} need "
                    f"tokenize=True."
                )
            if _typed_messages(conversation):
                # Typed content parts or message objects, which only `__call__` refuses: render them as
                # `ProcessorMixin` does, with the same template.
                return super().apply_chat_template(
                    conversation,
                    chat_template=template,
                    add_generation_prompt=add_generation_prompt,
                    continue_final_message=continue_final_message,
                    tokenize=False,
                    **kwargs,
                )
            batch, single = self._as_batch(conversation, "DriveCodeProcessor.apply_chat_template")
            normalized = [self._normalize_conversation(sample, i) for i, sample in enumerate(batch)]
            rendered = [
                self.tokenizer.apply_chat_template(
                    sample,
                    tokenize=False,
                    add_generation_prompt=add_generation_prompt,
                    continue_final_message=continue_final_message,
                    chat_template=template,
                    **kwargs,
                )
                for sample in normalized
            ]
            return rendered[0] if single else rendered
        batch, single = self._as_batch(conversation, "DriveCodeProcessor.apply_chat_template")
        call_kwargs = {**(processor_kwargs or {}), **kwargs}
        if return_tensors != "auto":
            call_kwargs["return_tensors"] = return_tensors
        out = self(
            text=batch[0] if single else batch,
            add_generation_prompt=add_generation_prompt,
            continue_final_message=continue_final_message,
            chat_template=template,
            **call_kwargs,
        )
        return out if return_dict else out["input_ids"]

    # The steps of `__call__`, in order. Rows are plain lists until `_to_tensors`; `values[i]` / `pairs[i]` hold
    # one entry per `<number_token>` of row i, in order, until `_pad` places them under their tokens.

    @staticmethod
    def _as_batch(text: Any, owner: str = "DriveCodeProcessor") -> tuple[list, bool]:
        """`text` -> (a batch of samples, each a str or a conversation; whether one sample was given)."""
        if text is None:
            raise ValueError(f"{owner}: text is required.")
        if isinstance(text, str):
            return [text], True
        if not isinstance(text, (list, tuple)):
            raise TypeError(
                f"{owner}: text must be a string, a conversation or a list of them, got "
                f"{type(text).__name__} {text!r:.60}."
            )
        if not text:
            raise ValueError(f"{owner}: text is an empty list; give at least one text or conversation.")
        batch, single = ([text], True) if isinstance(text[0], dict) else (list(text), False)
        for i, sample_input in enumerate(batch):
            if not isinstance(sample_input, str) and not (
                isinstance(sample_input, (list, tuple))
                and sample_input
                and all(isinstance(message, dict) for message in sample_input)
            ):
                raise TypeError(
                    f"{owner}: text[{i}] must be a string or a conversation (a non-empty list of "
                    f"message dicts), got {type(sample_input).__name__} {sample_input!r:.60}."
                )
        return batch, single

    @staticmethod
    def _values_per_sample(number_values: Any, single: bool, n_samples: int) -> list | None:
        """Explicit `number_values` -> one list per sample (a flat list is the single sample's)."""
        if number_values is None:
            return None
        number_values = _as_list(number_values)
        if single and (not number_values or not isinstance(number_values[0], (list, tuple))):
            number_values = [number_values]
        if len(number_values) != n_samples:
            raise ValueError(
                f"DriveCodeProcessor: {n_samples} samples but number_values has {len(number_values)} lists."
            )
        return number_values

    def _prepare_batch(
        self,
        batch: list,
        number_values: list | None,
        mode: str,
        add_generation_prompt: bool,
        check_text: bool,
        chat_template: str | None = None,
        continue_final_message: bool = False,
        labels: bool = True,
    ) -> tuple[list[str], list[list[float]], list[list[int]], list]:
        """[`_prepare`] on each sample -> (texts, values, pair ids, assistant spans), values checked for float32."""
        texts, values, pairs, spans = [], [], [], []
        for i, sample_input in enumerate(batch):
            explicit = None if number_values is None else number_values[i]
            t, v, p, s = self._prepare(
                sample_input,
                explicit,
                mode,
                add_generation_prompt,
                i,
                check_text,
                chat_template,
                continue_final_message,
                labels,
            )
            for j, value in enumerate(v):
                if not abs(value) <= FLOAT32_MAX:  # e.g. z-score with a tiny std
                    raise ValueError(
                        f"DriveCodeProcessor: sample {i}: number {j} is {value!r} in model space, beyond float32 "
                        f"(|value| <= {FLOAT32_MAX:.4g}); check the normalisation statistics."
                    )
            texts.append(t)
            values.append(v)
            pairs.append(p)
            spans.append(s)
        return texts, values, pairs, spans

    def _tokenize(
        self,
        texts: list[str],
        values: list[list[float]],
        add_special_tokens: bool | list[bool],
        spans: list | None,
    ) -> tuple[list[list[int]], list[list[int]] | None]:
        """Token ids per text (one `<number_token>` id per value, checked) and, given the assistant character
        spans, labels: the ids of the tokens that overlap an assistant turn, -100 elsewhere. (Overlap, not start:
        after a generation prompt that ends with a space, "Assistant: " + "Go", the first answer token " Go" starts
        at the prompt's space, and the model has to generate it.)

        `add_special_tokens`: one flag for all texts, or one per text (the texts of each flag are tokenised
        together)."""
        flags = (
            add_special_tokens if isinstance(add_special_tokens, list) else [add_special_tokens] * len(texts)
        )
        encoded = {"input_ids": [None] * len(texts), "offset_mapping": [None] * len(texts)}
        for flag in sorted(set(flags)):
            rows = [i for i, f in enumerate(flags) if f == flag]
            part = self.tokenizer(
                [texts[i] for i in rows],
                add_special_tokens=flag,
                return_attention_mask=False,
                return_token_type_ids=False,
                return_offsets_mapping=spans is not None,
            )
            for k, i in enumerate(rows):
                encoded["input_ids"][i] = part["input_ids"][k]
                if spans is not None:
                    encoded["offset_mapping"][i] = part["offset_mapping"][k]
        all_ids = encoded["input_ids"]
        for i, ids in enumerate(all_ids):
            n = ids.count(self.number_token_id)
            if n != len(values[i]):
                raise ValueError(
                    f"DriveCodeProcessor: sample {i}: {n} {NUMBER_TOKEN} tokens after tokenisation but "
                    f"{len(values[i])} values (does the text contain a literal {NUMBER_TOKEN} or split it?)."
                )
        if spans is None:
            return all_ids, None
        labels, image_id = (
            [],
            self.image_token_id,
        )  # an `<image>` in an assistant turn is input, never a label
        for ids, offsets, sp in zip(all_ids, encoded["offset_mapping"], spans):
            keep = in_spans(offsets, sp)
            labels.append([t if k and t != image_id else IGNORE_INDEX for t, k in zip(ids, keep)])
        return all_ids, labels

    def _truncation_limit(self, max_length: int | None) -> int:
        limit = max_length if max_length is not None else getattr(self.tokenizer, "model_max_length", None)
        if limit is None or limit > 10**8:
            raise ValueError("DriveCodeProcessor: truncation needs max_length (the tokenizer has no limit).")
        return limit

    def _added_special_tokens(self) -> tuple[list[int], list[int]]:
        """The ids the tokenizer adds before and after a text (`add_special_tokens=True`), found on a probe text:
        `([bos], [])` for a BOS-only tokenizer. `([], [])` when the probe's plain ids are not inside its ids with
        special tokens (nothing is then kept by `_truncate`)."""
        plain = self.tokenizer.encode("a", add_special_tokens=False)
        full = self.tokenizer.encode("a", add_special_tokens=True)
        for start in range(len(full) - len(plain) + 1):
            if full[start : start + len(plain)] == plain:
                return full[:start], full[start + len(plain) :]
        return [], []

    def _truncate(
        self,
        all_ids: list[list[int]],
        values: list[list[float]],
        pairs: list[list[int]],
        labels: list[list[int]] | None,
        limit: int,
        side: str,
        add_special_tokens: bool | list[bool] = False,
    ) -> None:
        """Cuts each row longer than `limit` on `side`, in place; values (and pair ids) are cut with their tokens,
        and a pair cut in half loses its pair id.

        The special tokens the tokenizer added to a row (`add_special_tokens`, one flag or one per row) are kept,
        as the tokenizer's own truncation keeps them: a left-truncated row still starts with `<|bos|>`. A row whose
        every label is cut (the answers lie beyond `limit`) is warned about: it would train on nothing."""
        nid = self.number_token_id
        unlabelled = []
        flags = (
            add_special_tokens
            if isinstance(add_special_tokens, list)
            else [add_special_tokens] * len(all_ids)
        )
        added = self._added_special_tokens() if any(flags) else ([], [])
        for i, ids in enumerate(all_ids):
            if len(ids) <= limit:
                continue
            lead, trail = 0, 0
            head, tail = added
            if (
                flags[i]
                and len(head) + len(tail) <= limit
                and ids[: len(head)] == head
                and ids[len(ids) - len(tail) :] == tail
            ):
                lead, trail = len(head), len(tail)
            # The tokens ids[a:b] are cut: the start of the text (left) or its end (right), specials kept.
            excess = len(ids) - limit
            a = lead if side == "left" else len(ids) - trail - excess
            b = a + excess
            before, cut = ids[:a].count(nid), ids[a:b].count(nid)
            all_ids[i] = ids[:a] + ids[b:]
            values[i] = values[i][:before] + values[i][before + cut :]
            pairs[i] = _renumber_pairs(pairs[i][:before] + pairs[i][before + cut :])
            if labels is not None:
                had_labels = any(label != IGNORE_INDEX for label in labels[i])
                labels[i] = labels[i][:a] + labels[i][b:]
                if had_labels and all(label == IGNORE_INDEX for label in labels[i]):
                    unlabelled.append(i)
        if unlabelled:
            logger.warning(
                f"DriveCodeProcessor: truncation to max_length={limit} on the {side} cut every assistant token of "
                f"samples {unlabelled}: their labels are all -100 (they train on nothing); raise max_length or "
                f"truncate on the other side."
            )

    @staticmethod
    def _padding_target(
        lengths: list[int], padding: bool | str, max_length: int | None, pad_to_multiple_of: int | None
    ) -> int | None:
        """The padded row length, or None for no padding (tokenizer semantics)."""
        if padding is True or padding == "longest":
            target = max(lengths) if lengths else 0
        elif padding == "max_length":
            if max_length is None:
                raise ValueError("DriveCodeProcessor: padding='max_length' needs max_length.")
            target = max(max_length, max(lengths, default=0))
        elif padding in (False, None, "do_not_pad"):
            return None
        else:
            raise ValueError(f"DriveCodeProcessor: unknown padding={padding!r}.")
        if pad_to_multiple_of:
            target = -(-target // pad_to_multiple_of) * pad_to_multiple_of
        return target

    def _pad(
        self,
        all_ids: list[list[int]],
        values: list[list[float]],
        pairs: list[list[int]],
        labels: list[list[int]] | None,
        target: int | None,
        padding_side: str | None,
    ) -> dict[str, list[list]]:
        """The model inputs as rows: each value and pair id under its `<number_token>` (NaN / -1 elsewhere), every
        row padded to `target` on `padding_side` (pad id, mask 0, NaN, -1, -100)."""
        side = padding_side or getattr(self.tokenizer, "padding_side", "right")
        pad_id = self.tokenizer.pad_token_id
        if target is not None and pad_id is None and any(len(ids) < target for ids in all_ids):
            raise ValueError(
                "DriveCodeProcessor: padding needs tokenizer.pad_token (it is None); set one first, e.g. "
                "`processor.tokenizer.pad_token = processor.tokenizer.eos_token` (padded positions get attention "
                "mask 0 and label -100 whatever the token)."
            )

        def pad(row: list, fill: Any, n: int) -> list:
            return [fill] * n + row if side == "left" else row + [fill] * n

        data = {"input_ids": [], "attention_mask": [], "number_values": [], "number_pair_ids": []}
        if labels is not None:
            data["labels"] = []
        for i, ids in enumerate(all_ids):
            vals, prs = [math.nan] * len(ids), [-1] * len(ids)
            pos = -1
            for v, p in zip(values[i], pairs[i] or [-1] * len(values[i])):
                pos = ids.index(self.number_token_id, pos + 1)
                vals[pos], prs[pos] = v, p
            n = target - len(ids) if target is not None else 0
            data["input_ids"].append(pad(ids, pad_id, n))
            data["attention_mask"].append(pad([1] * len(ids), 0, n))
            data["number_values"].append(pad(vals, math.nan, n))
            data["number_pair_ids"].append(pad(prs, -1, n))
            if labels is not None:
                data["labels"].append(pad(labels[i], IGNORE_INDEX, n))
        return data

    @staticmethod
    def _to_tensors(data: dict[str, list], return_tensors: str) -> dict[str, Any]:
        if return_tensors == "pt":
            if torch is None:
                raise ImportError("DriveCodeProcessor: return_tensors='pt' needs torch.")
            return {
                k: torch.tensor(v, dtype=torch.float32 if k == "number_values" else torch.long)
                for k, v in data.items()
            }
        if return_tensors == "np":
            import numpy as np

            return {
                k: np.asarray(v, dtype=np.float32 if k == "number_values" else np.int64)
                for k, v in data.items()
            }
        raise ValueError(
            f"DriveCodeProcessor: return_tensors={return_tensors!r} is not supported ('pt' or 'np')."
        )

    # -- outputs -----------------------------------------------------------------------------------------

    def _split_values(self, ids: list[int], number_values: Any) -> list[float]:
        """The model-space value of each `<number_token>` in `ids`, in order (aligned or compact input)."""
        n = ids.count(self.number_token_id)
        if number_values is None:
            return [math.nan] * n
        vals = [float(v) for v in _as_list(number_values)]
        if len(vals) == len(ids):  # aligned with the ids (NaN elsewhere)
            return [v for t, v in zip(ids, vals) if t == self.number_token_id]
        if len(vals) != n:
            raise ValueError(
                f"DriveCodeProcessor.decode: {n} {NUMBER_TOKEN} in the ids but {len(vals)} values (expected either "
                f"{n} values in order or {len(ids)} values aligned with the ids)."
            )
        return vals

    def _decode_placeholder_text(self, ids: list[int], skip_special_tokens: bool, **kwargs) -> str:
        return self._join_runs(ids, skip_special_tokens, **kwargs)[0]  # (no values: no kinds to read)

    def _decode_with_placeholders(
        self, ids: list[int], skip_special_tokens: bool, context: str = "", **kwargs
    ) -> tuple[str, list[NumberSpan]]:
        """Decoded text and the spans of its real `<number_token>`s (kind, unit and pair from context).

        Ordinary tokens can spell `<number_token>` too; only the number-token ids get values, so a value
        never lands on such a look-alike. `context`: text read before the decoded one for the kinds and labels
        only (see `decode`). The kinds are read from the text with its special tokens, whatever
        `skip_special_tokens`: a special token the model wrote between a keyword and a number ("Speed:<|eos|>
        <number_token> m/s") separates them as in `postprocess_numbers`, so that the text and the values agree.
        """
        text, starts = self._join_runs(ids, skip_special_tokens, **kwargs)
        if not starts:
            return text, []
        # The kinds and labels are read with each special token's text as a line break of the same length: at
        # encoding each message was scanned on its own and without the tokenizer's tokens, so "<|bos|>Speed:" or
        # "<s>Speed:" (or left padding) must label the number "speed", not "bos speed" (a group never fitted,
        # which de-normalised it with its kind's statistics instead of speed@speed's).
        kept, kept_starts = (
            (text, starts) if not skip_special_tokens else self._join_runs(ids, False, **kwargs)
        )
        scan_text = self._mask_template_headers(self._mask_special_tokens(kept))
        n = len(context)
        if context:  # scanned after the context, the spans moved back to the decoded text's positions
            scan_text = self._mask_template_headers(self._mask_special_tokens(context)) + scan_text
        spans = [sp for sp in self.scanner.placeholder_spans(scan_text) if sp.start - n in kept_starts]
        if skip_special_tokens:  # each number's reading, at its place in the text without special tokens
            at = sorted(starts)
            return text, [
                dataclasses.replace(
                    sp, start=s, end=s + sp.end - sp.start, unit_end=s + sp.unit_end - sp.start
                )
                for sp, s in zip(spans, at)
            ]
        moved = [
            dataclasses.replace(sp, start=sp.start - n, end=sp.end - n, unit_end=max(sp.unit_end - n, -1))
            for sp in spans
        ]
        return text, moved

    def _join_runs(self, ids: list[int], skip_special_tokens: bool, **kwargs) -> tuple[str, set[int]]:
        """The text of `ids` with each number-token id written `<number_token>`, and where those start."""
        nid = self.number_token_id
        kwargs.setdefault("clean_up_tokenization_spaces", False)
        decode = functools.partial(self.tokenizer.decode, skip_special_tokens=skip_special_tokens, **kwargs)
        # A run after a number is decoded behind a sentinel token, whose text `prefix` is cut off (`_decode_run`).
        sentinel = self._decode_sentinel() if nid in ids else None
        prefix = decode([sentinel]) if sentinel is not None else ""
        pieces, run, starts, length = [], [], set(), 0
        for t in ids:
            if t == nid:
                piece = self._decode_run(decode, run, sentinel if starts else None, prefix)
                pieces.append(piece)
                length += len(piece)
                starts.add(length)
                pieces.append(NUMBER_TOKEN)
                length += len(NUMBER_TOKEN)
                run = []
            else:
                run.append(t)
        pieces.append(self._decode_run(decode, run, sentinel if starts else None, prefix))
        return "".join(pieces), starts

    def _template_headers(self) -> tuple[str, ...]:
        """The plain text the chat template writes on a message's own line (role headers such as `USER:`,
        `ASSISTANT:`, `[INST]`), found by rendering a probe chat; cached per template. Empty without a template,
        for one that cannot render the probe, and for headers on a line of their own (`<|im_start|>user` + a line
        break): those never share a line with a number."""
        template = self.chat_template or getattr(self.tokenizer, "chat_template", None)
        cached = self.__dict__.get("_template_headers_cache")
        if cached is not None and cached[0] == template:
            return cached[1]
        headers: set[str] = set()
        markers = ("\ue000", "\ue001", "\ue002")  # (private-use characters: in no template)
        full = ""
        for typed in (False, True) if template else ():  # string contents, else text parts (a VLM's template)
            probe = [
                {"role": role, "content": [{"type": "text", "text": marker}] if typed else marker}
                for role, marker in zip(("user", "assistant", "user"), markers)
            ]
            try:
                full = self.tokenizer.apply_chat_template(
                    probe, tokenize=False, add_generation_prompt=True, chat_template=template
                )
            except Exception:  # (a template that insists on a system turn, say: decoding is as before)
                full = ""
            if all(m in full for m in markers):
                break
        if all(m in full for m in markers):
            specials = "|".join(
                re.escape(t) for t in sorted(self._special_token_strings(), key=len, reverse=True)
            )
            pieces = re.split("[\ue000-\ue002]", full)
            for k, piece in enumerate(pieces):
                lines = re.split(f"{specials}|\n" if specials else "\n", piece)
                # The piece's end shares a line with the next message, its start with the message before.
                for line in {lines[-1] if k < len(pieces) - 1 else "", lines[0] if k else ""}:
                    if re.search("[A-Za-z]", line):
                        headers.add(line.strip())
        result = tuple(sorted(headers, key=lambda h: (-len(h), h)))  # (longest first: one inside another)
        self._template_headers_cache = (template, result)
        return result

    def _mask_template_headers(self, text: str) -> str:
        """`text` with the chat template's same-line headers (`_template_headers`) written as a line break and
        blanks of the same length: a number's kind and label are read from its own message, as at encoding
        ("USER: The ego drives at <number_token> m/s" is labelled `at`, as the user message alone, not `user`).
        A header is masked only where it does not go on from a word ("A:" of a Q/A template, not in "ETA:")."""
        headers = self._template_headers()
        if not headers:
            return text
        pattern = self.__dict__.get("_template_headers_re")
        if pattern is None or pattern[0] != headers:
            alternatives = "|".join(re.escape(h) for h in headers)  # (longest first, as listed)
            pattern = (headers, re.compile(rf"(?<!\w)(?:{alternatives})"))
            self._template_headers_re = pattern
        return pattern[1].sub(lambda m: "\n" + " " * (len(m.group()) - 1), text)

    def _mask_special_tokens(self, text: str) -> str:
        """`text` with each special-token string (but `<number_token>`) written as a newline and blanks of the
        same length, so that span positions stay those of `text`."""
        for token in sorted(self._special_token_strings(), key=len, reverse=True):
            if token in text:
                text = text.replace(token, "\n" + " " * (len(token) - 1))
        return text

    @staticmethod
    def _decode_run(decode, run: list[int], sentinel: int | None, prefix: str) -> str:
        """The text of the tokens `run` between two `<number_token>`s (or before the first, after the last).

        A run that follows a number (`sentinel` given; `prefix` its text) is decoded behind the sentinel token,
        whose text is then cut off: SentencePiece-style decoders (Llama-2, Mistral: Metaspace, or a `Strip` of one
        leading space) drop the leading space of each decode call, which is the space after the number ("5 m/s" had
        decoded as "5m/s"). Byte-level BPE decodes each token's bytes as they are, so the sentinel changes nothing
        there.
        """
        if run and sentinel is not None and prefix:
            full = decode([sentinel, *run])
            if full.startswith(prefix):
                return full[len(prefix) :]
        return decode(run)

    def _decode_sentinel(self) -> int | None:
        """An ordinary (not special) token that decodes to a short ASCII word on its own, or None (cached per
        vocabulary size)."""
        tokenizer = self.tokenizer
        cached = self.__dict__.get("_decode_sentinel_cache")
        if cached is not None and cached[0] == len(tokenizer):
            return cached[1]
        special = set(getattr(tokenizer, "all_special_ids", None) or [])
        sentinel = None
        for word in ("a", "x", "the", "A"):
            ids = tokenizer.encode(word, add_special_tokens=False)
            if len(ids) == 1 and ids[0] not in special and tokenizer.decode(ids).strip() == word:
                sentinel = ids[0]
                break
        self._decode_sentinel_cache = (len(tokenizer), sentinel)
        return sentinel

    @keeps_backend_state
    def decode(
        self,
        token_ids: Any,
        number_values: Any = None,
        skip_special_tokens: bool = False,
        context: str = "",
        **kwargs,
    ) -> str:
        r"""
        Decodes one sequence and writes each `<number_token>` back as a number.

        The values are in model space (normalised); each is de-normalised with the kind inferred from its
        context in the decoded text (the unit written after it, a `(x, y)` pair, or a keyword before it: the
        same rules that assigned the kind at encoding), converted back to the written unit when
        `convert_units`, and written at the kind's precision. `number_values` is either aligned with
        `token_ids` (NaN elsewhere, as the processor and `generate` return it) or the compact list of values in
        order. A `<number_token>` whose value is NaN (or without values) stays `<number_token>`.

        `context` is the text that came before `token_ids` in the same message, read for the numbers' kinds and
        labels only, not returned: an assistant prefill that generation continued (`continue_final_message`), so
        that `Speed: ` + generated `<number_token> m/s` is de-normalised as the speed it was trained as.
        """
        ids = [int(t) for t in _as_list(token_ids)]
        if number_values is None:
            return self._decode_placeholder_text(ids, skip_special_tokens, **kwargs)
        text, spans = self._decode_with_placeholders(ids, skip_special_tokens, context=context, **kwargs)
        if not spans:
            return text
        return self.scanner.fill(text, self._split_values(ids, number_values), spans)

    def batch_decode(
        self, sequences: Any, number_values: Any = None, skip_special_tokens: bool = False, **kwargs
    ) -> list[str]:
        """[`~DriveCodeProcessor.decode`] for each row (`number_values` aligned row by row, or `None`)."""
        rows = _as_list(sequences)
        vals = _as_list(number_values) if number_values is not None else [None] * len(rows)
        _check_row_counts(len(rows), len(vals), "batch_decode")
        return [
            self.decode(r, v, skip_special_tokens=skip_special_tokens, **kwargs) for r, v in zip(rows, vals)
        ]

    @keeps_backend_state
    def postprocess_numbers(
        self, token_ids: Any, number_values: Any, to_canonical: bool = False, context: str = ""
    ) -> list[float] | list[list[float]]:
        r"""
        The de-normalised values of the `<number_token>`s, in order, without rounding or parsing text.

        Kinds and units are inferred from the decoded context as in [`~DriveCodeProcessor.decode`]. Values are
        in the unit written after each token, or in the kind's canonical unit with `to_canonical=True` (only
        differs when `convert_units`). One value per `<number_token>`: NaN where `decode` leaves it
        `<number_token>` (a NaN value, or a head output out of its normalisation's range, such as symlog beyond
        +-88.72), never an error. A 2-D input gives one list per row; `context` as in `decode` (for every row of
        a 2-D input, as `batch_decode` reads it).
        """
        rows = _as_list(token_ids)
        if rows and isinstance(rows[0], list):
            vals = _as_list(number_values)
            _check_row_counts(len(rows), len(vals), "postprocess_numbers")
            return [self.postprocess_numbers(r, v, to_canonical, context) for r, v in zip(rows, vals)]
        ids = [int(t) for t in rows]
        _, spans = self._decode_with_placeholders(ids, skip_special_tokens=False, context=context)
        values = self._split_values(ids, number_values)
        return [self.scanner.read_value(v, sp, canonical=to_canonical) for v, sp in zip(values, spans)]


def register_processor() -> None:
    """Registers `DriveCodeProcessor` with `AutoProcessor` (for `DriveCodeConfig`) and for remote code."""
    from transformers import AutoProcessor

    from .configuration_drivecode import DriveCodeConfig

    AutoProcessor.register(DriveCodeConfig, DriveCodeProcessor, exist_ok=True)
    DriveCodeProcessor.register_for_auto_class("AutoProcessor")


__all__ = ["DriveCodeProcessor", "register_processor"]
