"""DriveCode processor for a pretrained VLM: the VLM's own processor (image preprocessing, image-token expansion,
chat template) with DriveCode's numbers on top.

Owns `DriveCodeVLMProcessor`. Each sample is a plain prompt, a conversation in the VLM's message format
(`{"role": ..., "content": [{"type": "image"}, {"type": "text", "text": ...}]}`) or a LLaVA-style one
(`{"from": "human"|"gpt", "value": "<image>\\n..."}`, also `{"role", "content": str}`). Numbers in the text parts
become `<number_token>` (the arm's rules, `DriveCodeProcessor`'s scanner), the conversation is rendered with the
VLM's chat template, and the VLM's processor expands the images; `number_values` / `number_pair_ids` are then
placed at the `<number_token>` positions and assistant-only `labels` are mapped onto the expanded sequence.
It does not own number rules or decoding (the wrapped `DriveCodeProcessor`), nor image preprocessing (the VLM's).

This file travels with saved processors (remote code): it imports only transformers, torch and its siblings.
"""

from __future__ import annotations

import functools
import io
import math
from collections.abc import Sequence
from typing import Any

import transformers
from transformers import BatchFeature
from transformers.processing_utils import ProcessorMixin

from .configuration_drivecode import NUMBER_MODES
from .image_processing_drivecode import _is_image_list
from .processing_drivecode import (
    IGNORE_INDEX,
    DriveCodeProcessor,
    _check_number_mode,
    _shift_pairs,
    assistant_turn_spans,
    check_continue_final_message,
    final_message_span,
    in_spans,
    keeps_backend_state,
    mark_numbers,
    refuse_chat_template_inputs,
    rendered_number_order,
    require_processor_config,
    role_and_content,
)

try:
    import torch
except ImportError:  # pragma: no cover - torch is a hard dependency of the model, not of this file
    torch = None
try:
    from PIL import Image
except ImportError:  # pragma: no cover - the `vision` extra
    Image = None

# The LLaVA conversation format's image placeholder (DriveGPT4 / LLaVA data): split out into image parts.
LLAVA_IMAGE_PLACEHOLDER = "<image>"
# Keys of a VLM processor's `to_dict()` that are not its own init settings.
_NOT_SETTINGS = {
    "chat_template",
    "processor_class",
    "auto_map",
    "image_processor",
    "tokenizer",
    "video_processor",
}


def vlm_processor_settings(processor: ProcessorMixin) -> dict:
    """The init settings of a VLM processor (patch size, image token, ...), without its sub-processors."""
    return {k: v for k, v in processor.to_dict().items() if k not in _NOT_SETTINGS and not k.startswith("_")}


def _open_stored_image(image: Any) -> Any:
    """A `datasets` Image cell that was not decoded (`{"bytes": ..., "path": ...}`, e.g. from `to_list()`) -> PIL."""
    if not isinstance(image, dict) or Image is None:
        return image
    if image.get("bytes") is not None:
        return Image.open(io.BytesIO(image["bytes"]))
    if image.get("path") is not None:
        return Image.open(image["path"])
    raise ValueError(
        f"DriveCodeVLMProcessor: an image dict needs 'bytes' or 'path', got keys {sorted(image)}."
    )


def _text_of_message(message: dict) -> str:
    return "".join(part["text"] for part in message["content"] if part["type"] == "text")


def _marked(part: dict, marked: Any) -> dict:
    """A content part, a text part with the next of the `marked` texts (`mark_numbers`)."""
    return {**part, "text": next(marked)} if part["type"] == "text" else part


@functools.cache
def _generation_option_names() -> frozenset[str]:
    """`GenerationConfig`'s fields, less those a processor call could mean for itself (`max_length`, the
    special-token ids), which stay errors here."""
    options = transformers.GenerationConfig().to_dict()
    return frozenset(k for k in options if k != "max_length" and not k.endswith("token_id"))


class DriveCodeVLMProcessor(ProcessorMixin):
    r"""
    The VLM's processor plus DriveCode numbers: returns the VLM's image inputs, `input_ids`, `attention_mask`,
    `number_values` (NaN where the token is not `<number_token>`), `number_pair_ids` and, for conversations,
    assistant-only `labels`.

    Args:
        image_processor (`ImageProcessingMixin`):
            The VLM's image processor.
        tokenizer (`PreTrainedTokenizerBase`):
            The VLM's tokenizer; `<number_token>` is added when missing (resize the model's embeddings).
        vlm_processor_class (`str`):
            Name of the VLM's processor class in `transformers` (e.g. `"LlavaNextProcessor"`).
        vlm_processor_kwargs (`dict`, *optional*):
            Its settings (`patch_size`, `vision_feature_select_strategy`, `num_additional_image_tokens`, ...).
        number_config (`dict`, *optional*):
            Number rules, as for [`DriveCodeProcessor`].
        number_mode (`str`, *optional*, defaults to `"drivecode"`):
            The arm, as for [`DriveCodeProcessor`].
        chat_template (`str`, *optional*):
            The VLM's chat template (typed content parts).
        number_scanner_version (`int`, *optional*):
            As for [`DriveCodeProcessor`]: the scanner version of the code that saved `processor_config.json`.
    """

    def __init__(
        self,
        image_processor=None,
        tokenizer=None,
        vlm_processor_class: str | None = None,
        vlm_processor_kwargs: dict | None = None,
        number_config: dict | None = None,
        number_mode: str = "drivecode",
        chat_template: str | None = None,
        number_scanner_version: int | None = None,
        **kwargs,
    ):
        if vlm_processor_class is None or not hasattr(transformers, vlm_processor_class):
            raise ValueError(
                f"DriveCodeVLMProcessor: vlm_processor_class={vlm_processor_class!r} is not a transformers processor "
                f"class (e.g. 'LlavaNextProcessor')."
            )
        super().__init__(image_processor, tokenizer, chat_template=chat_template, **kwargs)
        self.vlm_processor_class = vlm_processor_class
        self.vlm_processor_kwargs = dict(vlm_processor_kwargs or {})
        # Number rules, `<number_token>` and decoding are the text processor's, on the same tokenizer.
        self._numbers = DriveCodeProcessor(
            tokenizer=tokenizer,
            number_config=number_config,
            number_mode=number_mode,
            number_scanner_version=number_scanner_version,
        )
        self.number_scanner_version = self._numbers.number_scanner_version
        self.number_config = self._numbers.number_config
        self.number_mode = number_mode
        self.number_token = self._numbers.number_token
        self.number_token_id = self._numbers.number_token_id
        self.vlm_processor = getattr(transformers, vlm_processor_class)(
            image_processor=image_processor,
            tokenizer=tokenizer,
            chat_template=chat_template,
            **self.vlm_processor_kwargs,
        )
        self.image_token_id = self.vlm_processor.image_token_id

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, *args, **kwargs):
        """Stock `from_pretrained`; a local folder without `processor_config.json` gets an error that names it."""
        require_processor_config(pretrained_model_name_or_path, cls.__name__)
        return super().from_pretrained(pretrained_model_name_or_path, *args, **kwargs)

    def to_dict(self) -> dict[str, Any]:
        # The wrapped processors hold the tokenizer: keep them out of the deep copy `to_dict` makes.
        hidden = {k: self.__dict__.pop(k) for k in ("vlm_processor", "_numbers") if k in self.__dict__}
        try:
            return super().to_dict()
        finally:
            self.__dict__.update(hidden)

    @property
    def model_input_names(self) -> list[str]:
        names = ["input_ids", "attention_mask", "number_values", "number_pair_ids"]
        return names + [n for n in self.image_processor.model_input_names if n not in names]

    # -- numbers: the text processor's ------------------------------------------------------------------------
    def extract_numbers(self, text: str):
        return self._numbers.extract_numbers(text)

    def decode(
        self, token_ids: Any, number_values: Any = None, skip_special_tokens: bool = False, **kwargs
    ) -> str:
        """[`DriveCodeProcessor.decode`]: text with each `<number_token>` written back as its number."""
        return self._numbers.decode(
            token_ids, number_values, skip_special_tokens=skip_special_tokens, **kwargs
        )

    def batch_decode(
        self, sequences: Any, number_values: Any = None, skip_special_tokens: bool = False, **kwargs
    ) -> list[str]:
        return self._numbers.batch_decode(
            sequences, number_values, skip_special_tokens=skip_special_tokens, **kwargs
        )

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "number_config" and "_numbers" in self.__dict__:
            # One config for both: the text processor applies it (and checks it) at its next use.
            self._numbers.number_config = value
            value = self._numbers.number_config  # (a NumberTextConfig is held as its dict)
        super().__setattr__(name, value)

    def postprocess_numbers(
        self, token_ids: Any, number_values: Any, to_canonical: bool = False, context: str = ""
    ):
        return self._numbers.postprocess_numbers(token_ids, number_values, to_canonical, context=context)

    def fit_normalization(self, data, number_values=None) -> dict:
        """[`DriveCodeProcessor.fit_normalization`] on texts or conversations in any accepted format (typed parts or
        LLaVA-style strings; each text part is read as its own turn, images hold no numbers); saved in
        `number_config`."""
        texts_only = [
            item
            if isinstance(item, str)
            else [
                {"role": message["role"], "content": part["text"]}
                for message in self._to_messages(item, i, check_text=False)
                for part in message["content"]
                if part["type"] == "text"
            ]
            for i, item in enumerate(data)
        ]
        # (it updates the shared number_config)
        return self._numbers.fit_normalization(texts_only, number_values)

    # -- inputs -----------------------------------------------------------------------------------------------
    @staticmethod
    def _split_llava_text(text: str) -> list[dict]:
        parts = []
        for k, piece in enumerate(text.split(LLAVA_IMAGE_PLACEHOLDER)):
            if k:
                parts.append({"type": "image"})
            piece = piece.lstrip("\n") if k else piece  # LLaVA writes "<image>\n"; the template adds its own
            if piece:
                parts.append({"type": "text", "text": piece})
        return parts

    def _to_messages(self, conversation: Sequence[dict], sample: int, check_text: bool) -> list[dict]:
        """Any accepted conversation -> the VLM's message format (typed content parts), roles normalised.

        With `check_text`, every text part is refused if it spells a special token (the image token included:
        images are parts, or `<image>` in LLaVA-style string content) or is not valid Unicode."""
        messages = []
        for turn, message in enumerate(conversation):
            role, content = role_and_content(message, "DriveCodeVLMProcessor", sample, turn)
            if isinstance(content, str):
                parts = self._split_llava_text(content)
            elif isinstance(content, (list, tuple)):
                parts = [dict(part) if isinstance(part, dict) else part for part in content]
                for k, part in enumerate(parts):
                    if not isinstance(part, dict) or part.get("type") not in ("image", "text"):
                        got = part.get("type") if isinstance(part, dict) else part
                        raise ValueError(
                            f"DriveCodeVLMProcessor: sample {sample}, turn {turn}: content part type {got!r:.60} "
                            f"(part {k}) is not supported; expected a dict with type 'image' or 'text'."
                        )
                    if part["type"] == "text" and not isinstance(part.get("text"), str):
                        raise TypeError(
                            f"DriveCodeVLMProcessor: sample {sample}, turn {turn}: content part {k} is a text part "
                            f"without a string 'text' (got {type(part.get('text')).__name__})."
                        )
            else:
                raise TypeError(
                    f"DriveCodeVLMProcessor: sample {sample}, turn {turn}: content must be a string or a list of "
                    f"parts, got {type(content).__name__}."
                )
            if role == "assistant" and any(p["type"] == "image" for p in parts):
                raise ValueError(
                    f"DriveCodeVLMProcessor: sample {sample}, turn {turn}: an assistant turn holds an image."
                )
            if check_text:
                for part in parts:
                    if part["type"] == "text":
                        self._numbers._check_user_text(
                            part["text"], sample, turn, owner="DriveCodeVLMProcessor"
                        )
            messages.append({"role": role, "content": parts})
        return messages

    def _render(self, messages: list[dict], add_generation_prompt: bool) -> str:
        return self.vlm_processor.apply_chat_template(
            messages,
            tokenize=False,
            add_generation_prompt=add_generation_prompt,
            chat_template=self.chat_template,
        )

    def _prepare_conversation(
        self,
        conversation: Sequence[dict],
        explicit: list[float] | None,
        mode: str,
        add_generation_prompt: bool,
        i: int,
        check_text: bool,
        continue_final_message: bool = False,
        labels: bool = True,
    ) -> tuple[str, list[float], list[int], list[tuple[int, int]], list]:
        """-> (rendered text, values, pair ids, assistant character spans (only with `labels`, which need them),
        inline images)."""
        prompt_ph, answer_ph = NUMBER_MODES[mode].numbers_in, NUMBER_MODES[mode].numbers_out
        messages = self._to_messages(conversation, i, check_text)
        texts = [p for m in messages for p in m["content"] if p["type"] == "text"]
        if explicit is not None:
            explicit = self._numbers._check_values(
                explicit, sum(p["text"].count(self.number_token) for p in texts), i
            )
        values, pairs, used, pair_offset, images = [], [], 0, 0, []
        for message in messages:
            to_ph = answer_ph if message["role"] == "assistant" else prompt_ph
            for part in message["content"]:
                if part["type"] == "image":
                    if part.get("image") is not None:
                        images.append(part.pop("image"))
                    continue
                n = part["text"].count(self.number_token)
                chunk = None if explicit is None else explicit[used : used + n]
                used += n
                part["text"], vals, prs = self._numbers._convert_segment(part["text"], to_ph, chunk, i)
                values += vals
                prs, pair_offset = _shift_pairs(prs, pair_offset)
                pairs += prs

        def whole(msgs: list[dict]) -> str:
            if not continue_final_message:
                return self._render(msgs, add_generation_prompt)
            # The final message left open (a prefill), rendered by the VLM's processor as transformers renders it;
            # the assistant turns before it located as below.
            return self.vlm_processor.apply_chat_template(
                msgs, tokenize=False, continue_final_message=True, chat_template=self.chat_template
            )

        full = whole(messages)
        head, final = (messages[:-1], messages[-1]) if continue_final_message else (messages, None)
        if values:  # (placed in the order the template writes them)
            marked = iter(
                mark_numbers([p["text"] for m in messages for p in m["content"] if p["type"] == "text"])
            )
            order = rendered_number_order(
                whole([{**m, "content": [_marked(p, marked) for p in m["content"]]} for m in messages]),
                full,
                [
                    f"turn {turn} ({m['role']})" + (f" part {k}" if len(m["content"]) > 1 else "")
                    for turn, m in enumerate(messages)
                    for k, p in enumerate(m["content"])
                    for _ in range(p["text"].count(self.number_token) if p["type"] == "text" else 0)
                ],
                i,
                "DriveCodeVLMProcessor",
            )
            if order is not None:
                values, pairs = [values[k] for k in order], [pairs[k] for k in order]
        self._check_numbers_written(full, messages, len(values), i)
        if not labels:
            return full, values, pairs, [], images
        # The text processor's rules (an assistant turn holds text parts only, written one after the other).
        spans = assistant_turn_spans(
            head,
            full,
            self._render,
            i,
            "DriveCodeVLMProcessor",
            text_of=_text_of_message,
            specials=self._numbers._special_token_strings(),
        )
        if final is not None and final["role"] == "assistant":
            texts = [p["text"] for p in final["content"] if p["type"] == "text"]
            end = final_message_span(full, texts[-1] if texts else "", i, "DriveCodeVLMProcessor")[1]
            start = final_message_span(full, texts[0], i, "DriveCodeVLMProcessor")[0] if texts else end
            spans.append((start, end))
        return full, values, pairs, spans, images

    def _check_numbers_written(self, rendered: str, messages: list[dict], n_values: int, i: int) -> None:
        """Refuses a rendering that does not write each `<number_token>` of the messages once: the values follow the
        text parts, so a template writing a part twice (LLaVA-NeXT's vicuna template writes a system message's text
        twice) or leaving one out gives no place for them."""
        written = rendered.count(self.number_token)
        if written == n_values:
            return
        odd = [
            f"turn {turn} ({message['role']}) written {rendered.count(part['text'])} times"
            for turn, message in enumerate(messages)
            for part in message["content"]
            if part["type"] == "text"
            and self.number_token in part["text"]
            and rendered.count(part["text"]) != 1
        ]
        raise ValueError(
            f"DriveCodeVLMProcessor: sample {i}: the chat template writes {written} {self.number_token} for the "
            f"{n_values} numbers of the messages: it writes a text part holding numbers other than once"
            + (f": {', '.join(odd)}" if odd else "")
            + ", so the numbers cannot be placed; keep numbers out of that message or pass a chat_template that "
            "writes each text part once (LLaVA-NeXT's vicuna template writes a system message's text twice)."
        )

    def _label_row(
        self, text: str, spans: list[tuple[int, int]], ids: list[int], add_special_tokens: bool
    ) -> list[int]:
        """Assistant-only labels for `ids` (the VLM processor's expanded row, no padding).

        `text` is tokenised without the image expansion (offsets give the assistant tokens); its pieces between
        image tokens appear unchanged, in order, in `ids`, with the expansion between them.
        """
        encoded = self.tokenizer(text, add_special_tokens=add_special_tokens, return_offsets_mapping=True)
        plain, offsets = encoded["input_ids"], encoded["offset_mapping"]
        # A token overlapping an assistant turn is its (a generation prompt ending with a space glues it to the
        # first answer word), as in `DriveCodeProcessor`.
        is_label = in_spans(offsets, spans)
        segments, start = [], 0
        for j, token in enumerate(plain + [self.image_token_id]):
            if token == self.image_token_id:
                if j > start:
                    segments.append((start, j))
                start = j + 1
        labels = [IGNORE_INDEX] * len(ids)
        position = 0
        for k, (a, b) in enumerate(segments):
            piece, width = plain[a:b], b - a
            if k == len(segments) - 1 and b == len(plain):
                found = len(ids) - width if ids[len(ids) - width :] == piece else -1
            else:
                found = next(
                    (j for j in range(position, len(ids) - width + 1) if ids[j : j + width] == piece), -1
                )
            if found < position:
                raise ValueError(
                    "DriveCodeVLMProcessor: cannot align the tokens of the rendered conversation with the VLM "
                    "processor's output (its image expansion changed the text tokens)."
                )
            for offset in range(width):
                if is_label[a + offset]:
                    labels[found + offset] = ids[found + offset]
            position = found + width
        return labels

    def _prompt_special_tokens(self, is_conv: list[bool]) -> tuple[list[int], list[int]]:
        """The ids the tokenizer adds before and after a text, for the prompts of a batch that also holds
        conversations; such a batch is refused, naming the samples, where they are not a fixed head and tail around
        the text (the probe of `DriveCodeProcessor._added_special_tokens` does not find them)."""
        head, tail = self._numbers._added_special_tokens()
        probe = self.tokenizer.encode("a", add_special_tokens=False)
        if head + probe + tail != self.tokenizer.encode("a", add_special_tokens=True):
            prompts = [i for i, conv in enumerate(is_conv) if not conv]
            conversations = [i for i, conv in enumerate(is_conv) if conv]
            raise ValueError(
                f"DriveCodeVLMProcessor: the batch mixes prompts (samples {prompts}) and conversations (samples "
                f"{conversations}), which take different special tokens (add_special_tokens True and False), and "
                f"this tokenizer's special tokens are not a fixed head and tail around a text that could be added to "
                f"the prompts; encode them in separate calls, or pass add_special_tokens explicitly."
            )
        return head, tail

    def _add_special_tokens(
        self,
        encoded: BatchFeature,
        flags: list[bool],
        added: tuple[list[int], list[int]],
        padding: bool | str,
        padding_side: str | None,
    ) -> None:
        """Puts the tokenizer's special tokens (`added`: head, tail) around each row of `encoded` (the VLM
        processor's batch, encoded without) whose flag is set, in place, and pads the rows again: each row is then
        the VLM processor's row for its sample alone. The inputs shaped as `input_ids` (its mask, a family's token
        types) are per token: the special tokens get mask 1 and type 0."""
        ids = encoded["input_ids"]
        kept = encoded["attention_mask"].bool()  # (batch, seq): each row without its padding
        keys = [k for k, v in encoded.items() if isinstance(v, torch.Tensor) and v.shape == ids.shape]

        def around(key: str, row: torch.Tensor) -> torch.Tensor:
            dtype = encoded[key].dtype
            if key == "input_ids":
                head, tail = (torch.tensor(tokens, dtype=dtype) for tokens in added)
            else:
                head, tail = (torch.full((len(t),), int(key == "attention_mask"), dtype=dtype) for t in added)
            return torch.cat([head, row, tail])

        rows = [{k: encoded[k][i][kept[i]] for k in keys} for i in range(len(flags))]
        rows = [{k: around(k, v) for k, v in row.items()} if flag else row for row, flag in zip(rows, flags)]
        lengths = [len(row["input_ids"]) for row in rows]
        width = max(ids.shape[1], *lengths)
        if padding in (False, None, "do_not_pad") and min(lengths) < width:
            raise ValueError(
                f"DriveCodeVLMProcessor: padding={padding!r}, but the rows have {sorted(set(lengths))} tokens once "
                f"the prompts (samples {[i for i, flag in enumerate(flags) if flag]}) have their special tokens; "
                f"pass padding=True."
            )
        side = padding_side or getattr(self.tokenizer, "padding_side", "right")
        for key in keys:
            fill = self.tokenizer.pad_token_id if key == "input_ids" else 0
            padded = torch.full((len(rows), width), fill, dtype=encoded[key].dtype)
            for i, row in enumerate(rows):
                n = len(row[key])
                if side == "left":
                    padded[i, width - n :] = row[key]
                else:
                    padded[i, :n] = row[key]
            encoded[key] = padded

    @keeps_backend_state
    def __call__(
        self,
        text: str | list[str] | Sequence[dict] | list[Sequence[dict]] | None = None,
        images: Any = None,
        number_values: Sequence[Sequence[float]] | None = None,
        number_mode: str | None = None,
        return_labels: bool | None = None,
        add_generation_prompt: bool = False,
        continue_final_message: bool = False,
        padding: bool | str = True,
        padding_side: str | None = None,
        add_special_tokens: bool | None = None,
        return_tensors: str | None = "pt",
        allow_special_tokens: bool = False,
        videos: Any = None,
        audio: Any = None,
        **kwargs,
    ) -> BatchFeature:
        r"""
        Builds model inputs from prompts or conversations, with images.

        Args:
            text: a prompt (`str`, the VLM's image token written in it), a conversation, or a list of either.
            images (*optional*): the images in placeholder order over the batch (a flat list), one list per
                sample, or `None` when the conversations carry them inline (`{"type": "image", "image": img}`,
                or `url` / `path` / `base64`, loaded as `ProcessorMixin.apply_chat_template` loads them).
            number_values (`list[list[float]]`, *optional*): explicit values for text that already holds
                `<number_token>` (one list per sample).
            number_mode (`str`, *optional*): overrides the processor's arm for this call.
            return_labels (`bool`, *optional*): assistant-only `labels`; defaults to `True` for conversations
                without `add_generation_prompt`.
            add_generation_prompt (`bool`, *optional*, defaults to `False`): append the assistant header.
            continue_final_message (`bool`, *optional*, defaults to `False`): leave the final assistant message
                open for the model to continue (a prefill), as `DriveCodeProcessor.__call__` does.
            padding (`bool` or `str`, *optional*, defaults to `True`), padding_side (`str`, *optional*): as for
                tokenizers (use `padding_side="left"` for batched generation).
            add_special_tokens (`bool`, *optional*): defaults, per sample, to `True` for prompts and `False` for
                conversations (the template writes its own), also in a batch mixing both.
            return_tensors (`str`, *optional*, defaults to `"pt"`): `"pt"`, or `None` for unpadded lists per
                sample (text-only samples: the `datasets.map` / collator path of training).
            allow_special_tokens (`bool`, *optional*, defaults to `False`): by default a prompt or text part that
                spells a special token (`</s>`, `<|im_end|>`, ...; a prompt may hold the VLM's image token) is
                refused, as by `DriveCodeProcessor`; `True` lets already-rendered text through unchanged.
            videos, audio: only `None` (`ProcessorMixin.apply_chat_template`, behind the stock
                `image-text-to-text` pipeline, passes both); the wrapped VLM reads images only.
        """
        if videos is not None or audio is not None:
            raise ValueError(
                f"DriveCodeVLMProcessor: got {'videos' if videos is not None else 'audio'}; DriveCode's VLM path "
                "reads images only (give video frames as images)."
            )
        # The stock `image-text-to-text` pipeline hands its generation options (`do_sample`, ...) to the processor
        # too, as every processor gets them there; as a stock processor does, they are ignored, with a warning.
        generation_options = sorted(k for k in kwargs if k in _generation_option_names())
        if generation_options:
            transformers.utils.logging.get_logger(__name__).warning_once(
                f"DriveCodeVLMProcessor.__call__: ignoring the generation options {generation_options} (they are "
                "`generate`'s)."
            )
            kwargs = {k: v for k, v in kwargs.items() if k not in generation_options}
        if kwargs:
            raise TypeError(f"DriveCodeVLMProcessor.__call__ got unexpected arguments {sorted(kwargs)}.")
        if return_tensors is None:
            return self._as_lists(text, images, number_values, number_mode, return_labels, add_generation_prompt,
                                  add_special_tokens, allow_special_tokens, continue_final_message)  # fmt: skip
        if return_tensors != "pt":
            raise ValueError(
                f"DriveCodeVLMProcessor: return_tensors={return_tensors!r}; only 'pt' or None is supported."
            )
        mode = number_mode or self.number_mode
        _check_number_mode(mode, "DriveCodeVLMProcessor")
        batch, single = DriveCodeProcessor._as_batch(text, "DriveCodeVLMProcessor")
        if (
            single
            and number_values is not None
            and (not number_values or not isinstance(number_values[0], (list, tuple)))
        ):
            number_values = [number_values]
        if number_values is not None and len(number_values) != len(batch):
            raise ValueError(
                f"DriveCodeVLMProcessor: {len(batch)} samples but number_values has {len(number_values)} lists."
            )
        is_conv = [not isinstance(s, str) for s in batch]
        check_continue_final_message(
            continue_final_message, add_generation_prompt, all(is_conv), "DriveCodeVLMProcessor"
        )
        if return_labels is None:
            return_labels = all(is_conv) and not add_generation_prompt and not continue_final_message
        elif return_labels and not all(is_conv):
            raise ValueError(
                "DriveCodeVLMProcessor: return_labels=True needs conversations (assistant turns)."
            )
        # Per sample by default, as in `DriveCodeProcessor`: True for a prompt, False for a conversation (its
        # template writes them), also in a batch mixing both.
        flags = (
            [not conv for conv in is_conv]
            if add_special_tokens is None
            else [add_special_tokens] * len(batch)
        )
        mixed = len(set(flags)) > 1
        added = self._prompt_special_tokens(is_conv) if mixed else None

        rendered, values, pairs, spans, inline = [], [], [], [], []
        prompt_ph = NUMBER_MODES[mode].numbers_in
        for i, sample in enumerate(batch):
            explicit = None if number_values is None else list(number_values[i])
            if isinstance(sample, str):
                if not allow_special_tokens:
                    image_token = (self.vlm_processor.image_token,)  # placed by the VLM's processor
                    self._numbers._check_user_text(
                        sample, i, owner="DriveCodeVLMProcessor", allowed=image_token
                    )
                if explicit is not None:
                    explicit = self._numbers._check_values(explicit, sample.count(self.number_token), i)
                t, v, p = self._numbers._convert_segment(sample, prompt_ph, explicit, i)
                s, imgs = [], []
            else:
                t, v, p, s, imgs = self._prepare_conversation(
                    self._load_image_parts(sample),
                    explicit,
                    mode,
                    add_generation_prompt,
                    i,
                    check_text=not allow_special_tokens,
                    continue_final_message=continue_final_message,
                    labels=return_labels,
                )
            rendered.append(t)
            values.append(v)
            pairs.append(p)
            spans.append(s)
            inline += imgs
        if inline:
            if images is not None:
                raise ValueError(
                    "DriveCodeVLMProcessor: images were given both inline in the messages and as images=."
                )
            images = inline
        if images is not None:
            images = self._images_per_sample(rendered, images)
            images = images if any(images) else None  # `[]` / `[[], []]` for image-less samples: no images

        call_kwargs = {
            "padding": padding,
            "add_special_tokens": False if mixed else flags[0],
            "return_tensors": "pt",
        }
        if padding_side is not None:
            call_kwargs["padding_side"] = padding_side
        encoded = self.vlm_processor(text=rendered, images=images, **call_kwargs)
        if mixed:
            # The VLM's processor takes one add_special_tokens for the batch: it encoded the batch without, and the
            # prompts get the tokenizer's here (the image inputs and the expanded image tokens are its own).
            self._add_special_tokens(encoded, flags, added, padding, padding_side)
        input_ids, attention_mask = encoded["input_ids"], encoded["attention_mask"]

        number_values_out = torch.full(input_ids.shape, math.nan, dtype=torch.float32)
        pair_ids_out = torch.full(input_ids.shape, -1, dtype=torch.long)
        labels_out = torch.full(input_ids.shape, IGNORE_INDEX, dtype=torch.long) if return_labels else None
        for i in range(len(batch)):
            positions = (input_ids[i] == self.number_token_id).nonzero().flatten()
            if len(positions) != len(values[i]):
                raise ValueError(
                    f"DriveCodeVLMProcessor: sample {i}: {len(positions)} {self.number_token} tokens after the VLM "
                    f"processor but {len(values[i])} values (does the text contain a literal {self.number_token}?)."
                )
            if len(positions):
                number_values_out[i, positions] = torch.tensor(values[i], dtype=torch.float32)
                pair_ids_out[i, positions] = torch.tensor(pairs[i] or [-1] * len(values[i]), dtype=torch.long)
            if labels_out is not None:
                kept = attention_mask[i].bool()  # the row without its padding (either side)
                row = self._label_row(rendered[i], spans[i], input_ids[i][kept].tolist(), flags[i])
                labels_out[i, kept] = torch.tensor(row, dtype=torch.long)

        data = {k: v for k, v in encoded.items() if k not in ("token_type_ids", "offset_mapping")}
        data.update(number_values=number_values_out, number_pair_ids=pair_ids_out)
        if labels_out is not None:
            data["labels"] = labels_out
        return BatchFeature(data=data)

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
        `ProcessorMixin.apply_chat_template`, except with `tokenize=True`: the conversations themselves then go
        through `__call__`, as in `DriveCodeProcessor.apply_chat_template`.

        `ProcessorMixin`'s version renders the chat and calls `processor(text=rendered)`, so the whole rendered
        prompt was scanned at once (the role header text joined a number's label, "USER: Speed:"): a number got
        another model-space value than `processor(conversation)` gives it, the value it was trained with. With
        `tokenize=True` the message images (`{"type": "image", "image": ...}`, or `url` / `path` / `base64`,
        loaded as `ProcessorMixin` loads them) are the call's images; `processor_kwargs` and the other keyword
        arguments (`padding`, `number_values`, ...) go to `__call__`; the result is the `BatchFeature` with
        `return_dict=True`, else its `input_ids`. `tools`, `documents`, `return_assistant_tokens_mask`,
        `load_audio_from_video` and a `chat_template` other than the processor's are not supported then (a
        `ValueError` names the one given). `tokenize=False` renders the text as `ProcessorMixin` does, LLaVA-style
        messages (`from` / `value`, or a string `content`) first written as the typed parts `__call__` renders.
        """
        if not tokenize:
            return super().apply_chat_template(
                self._typed_parts(conversation),
                chat_template=chat_template,
                tools=tools,
                documents=documents,
                add_generation_prompt=add_generation_prompt,
                continue_final_message=continue_final_message,
                return_assistant_tokens_mask=return_assistant_tokens_mask,
                tokenize=False,
                return_tensors=return_tensors,
                return_dict=return_dict,
                load_audio_from_video=load_audio_from_video,
                processor_kwargs=processor_kwargs,
                sanitize_control_tokens=sanitize_control_tokens,
                **kwargs,
            )
        # `sanitize_control_tokens` has nothing to do: `__call__` refuses text that spells a special token.
        del sanitize_control_tokens
        refuse_chat_template_inputs(
            "DriveCodeVLMProcessor",
            conversation,
            "with tokenize=True (the conversation goes through processor(conversation), with the processor's chat "
            "template)",
            "prompts",
            tools=tools,
            documents=documents,
            return_assistant_tokens_mask=return_assistant_tokens_mask,
            load_audio_from_video=load_audio_from_video,
            chat_template=chat_template if chat_template not in (None, self.chat_template) else None,
        )
        batch, single = DriveCodeProcessor._as_batch(
            conversation, "DriveCodeVLMProcessor.apply_chat_template"
        )
        call_kwargs = {**(processor_kwargs or {}), **kwargs}
        if return_tensors != "auto":
            call_kwargs["return_tensors"] = return_tensors
        out = self(
            text=batch[0] if single else batch,
            add_generation_prompt=add_generation_prompt,
            continue_final_message=continue_final_message,
            **call_kwargs,
        )
        return out if return_dict else out["input_ids"]

    def _typed_parts(self, conversation: Any, sample: int = 0) -> Any:
        """`conversation` (or a batch of them) with its LLaVA-style messages (`from` / `value`, or a string
        `content`) in the VLM's message format, as `__call__` reads them (`ProcessorMixin` renders a string content
        as no parts); other messages as given."""
        if (
            isinstance(conversation, (list, tuple))
            and conversation
            and isinstance(conversation[0], (list, tuple))
        ):
            return [self._typed_parts(conv, i) for i, conv in enumerate(conversation)]
        if not isinstance(conversation, (list, tuple)):
            return conversation
        messages = []
        for turn, message in enumerate(conversation):
            if isinstance(message, dict) and ("from" in message or isinstance(message.get("content"), str)):
                role, content = role_and_content(
                    message, "DriveCodeVLMProcessor.apply_chat_template", sample, turn
                )
                if isinstance(content, str):
                    rest = {k: v for k, v in message.items() if k not in ("from", "value", "role", "content")}
                    message = {**rest, "role": role, "content": self._split_llava_text(content)}
            messages.append(message)
        return messages

    @staticmethod
    def _load_image_parts(conversation: Sequence[dict]) -> list:
        """A copy of `conversation` whose image parts given by `url` / `path` / `base64` hold the loaded image
        (as `ProcessorMixin.apply_chat_template` loads them), for `_prepare_conversation`, which reads `image`."""
        from transformers.image_utils import load_image

        messages = []
        for message in conversation:
            content = message.get("content") if isinstance(message, dict) else None
            if isinstance(content, (list, tuple)):
                parts = []
                for part in content:
                    if isinstance(part, dict) and part.get("type") == "image" and part.get("image") is None:
                        source = next((part[k] for k in ("url", "path", "base64") if part.get(k)), None)
                        if source is not None:
                            part = {"type": "image", "image": load_image(source)}
                    parts.append(part)
                message = {**message, "content": parts}
            messages.append(message)
        return messages

    def _images_per_sample(self, rendered: list[str], images: Any) -> list[list]:
        """Images (one, a flat list in placeholder order, or per-sample lists) -> one list per sample."""
        token = self.vlm_processor.image_token
        counts = [text.count(token) for text in rendered]
        if isinstance(images, (list, tuple)) and images and all(_is_image_list(x) for x in images):
            if len(images) != len(rendered):
                raise ValueError(
                    f"DriveCodeVLMProcessor: images has {len(images)} per-sample lists but there are "
                    f"{len(rendered)} samples; give one list of images per sample (empty for a sample without)."
                )
            for i, (frames, n) in enumerate(zip(images, counts)):
                if len(frames) != n:
                    raise ValueError(
                        f"DriveCodeVLMProcessor: sample {i} has {len(frames)} images but its text holds {n} image places "
                        f"(image parts / {token}); give one image per image part / {token}."
                    )
            flat = [image for frames in images for image in frames]
        else:
            flat = list(images) if _is_image_list(images) else [images]
        if sum(counts) != len(flat):
            raise ValueError(
                f"DriveCodeVLMProcessor: {len(flat)} images were given but the samples hold {sum(counts)} images "
                f"(per sample {counts}); give one image per image part / {token}."
            )
        starts = [sum(counts[:i]) for i in range(len(counts))]
        flat = [_open_stored_image(image) for image in flat]
        return [flat[start : start + n] for start, n in zip(starts, counts)]

    def _as_lists(self, text, images, number_values, number_mode, return_labels, add_generation_prompt,
                  add_special_tokens, allow_special_tokens, continue_final_message) -> BatchFeature:  # fmt: skip
        if images is not None:
            raise ValueError(
                "DriveCodeVLMProcessor: return_tensors=None is for text-only samples; pass images with 'pt'."
            )
        encoded = self(text=text, number_values=number_values, number_mode=number_mode, return_labels=return_labels,
                       add_generation_prompt=add_generation_prompt, add_special_tokens=add_special_tokens,
                       allow_special_tokens=allow_special_tokens, continue_final_message=continue_final_message,
                       padding=True, return_tensors="pt")  # fmt: skip
        image_inputs = sorted(set(encoded) & set(self.image_processor.model_input_names))
        if image_inputs:
            raise ValueError(
                f"DriveCodeVLMProcessor: return_tensors=None is for text-only samples, but the messages hold images "
                f"(inline image parts, giving {image_inputs}); pass return_tensors='pt'."
            )
        kept = encoded["attention_mask"].bool()  # (batch, seq): each row without its padding
        data = {key: [row[mask].tolist() for row, mask in zip(value, kept)] for key, value in encoded.items()}
        _, single = DriveCodeProcessor._as_batch(text, "DriveCodeVLMProcessor")
        return BatchFeature(data={key: rows[0] for key, rows in data.items()} if single else data)


def register_vlm_processor() -> None:
    """Marks `DriveCodeVLMProcessor` for remote code (its folder's `processor_config.json` gets an `auto_map`)."""
    DriveCodeVLMProcessor.register_for_auto_class("AutoProcessor")


__all__ = ["DriveCodeVLMProcessor", "register_vlm_processor", "vlm_processor_settings"]
