"""A small byte-level BPE tokenizer for driving text (tests, tiny training runs).

Owns `train_driving_tokenizer`: trains a byte-level BPE with `tokenizers` in well under a second on a few
thousand sentences, splits digits one per token (as Qwen2 / SmolLM2 do, so the `text` arm sees digits),
sets `<|bos|>` / `<|eos|>` / `<|pad|>`, adds `<number_token>` as a special token and installs a small
ChatML-like chat template. It does not own the number rules (`number_text_drivecode.py`).
"""

from __future__ import annotations

from collections.abc import Iterable

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import PreTrainedTokenizerFast

from ..models.drivecode.number_text_drivecode import NUMBER_TOKEN

BOS, EOS, PAD = "<|bos|>", "<|eos|>", "<|pad|>"
ROLE_TOKENS = ("<|system|>", "<|user|>", "<|assistant|>")

# Each turn is "<|role|>\n{content}<|eos|>\n"; the generation prompt is "<|assistant|>\n". Rendering the
# first i turns is a prefix of rendering i+1 turns, which the processor relies on to find assistant spans.
CHAT_TEMPLATE = (
    "{{ bos_token }}"
    "{% for message in messages %}"
    "{{ '<|' + message['role'] + '|>\n' + message['content'] + eos_token + '\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|assistant|>\n' }}{% endif %}"
)


def train_driving_tokenizer(
    texts: Iterable[str],
    vocab_size: int = 2000,
    min_frequency: int = 2,
    extra_special_tokens: Iterable[str] = (),
) -> PreTrainedTokenizerFast:
    r"""
    Trains a byte-level BPE tokenizer on `texts`.

    Args:
        texts (`Iterable[str]`):
            Training sentences (a few thousand short driving prompts are plenty).
        vocab_size (`int`, *optional*, defaults to 2000):
            Target vocabulary size, special tokens and the 256 byte symbols included.
        min_frequency (`int`, *optional*, defaults to 2):
            Minimum pair frequency for a merge.
        extra_special_tokens (`Iterable[str]`, *optional*):
            More special tokens (e.g. `"<image>"`), added after `<number_token>`.

    Returns:
        [`PreTrainedTokenizerFast`]: with `bos_token`, `eos_token`, `pad_token`, `<number_token>` (a special
        token, one id), a chat template for `system` / `user` / `assistant` messages, and a post-processor that
        prepends `<|bos|>` when `add_special_tokens=True`.
    """
    specials = [PAD, BOS, EOS, *ROLE_TOKENS, NUMBER_TOKEN, *extra_special_tokens]
    n_special = len(dict.fromkeys(specials))  # (an extra token may repeat a built-in one)
    floor = 256 + n_special  # the byte alphabet and the special tokens come before any merge
    if vocab_size < floor:
        raise ValueError(
            f"train_driving_tokenizer: vocab_size {vocab_size} is below {floor}, the 256 byte symbols and "
            f"{n_special} special tokens every vocabulary holds (the tokenizer would have {floor} anyway)"
        )
    tok = Tokenizer(models.BPE())
    # Digits first (one token each), then GPT-2's byte-level split.
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=min_frequency,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer=trainer)
    bos_id = tok.token_to_id(BOS)
    tok.post_processor = processors.TemplateProcessing(
        single=f"{BOS} $A", pair=f"{BOS} $A {BOS} $B", special_tokens=[(BOS, bos_id)]
    )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token=BOS,
        eos_token=EOS,
        pad_token=PAD,
        extra_special_tokens=[*ROLE_TOKENS, NUMBER_TOKEN, *extra_special_tokens],
        clean_up_tokenization_spaces=False,
    )
    fast.chat_template = CHAT_TEMPLATE
    return fast


__all__ = ["CHAT_TEMPLATE", "train_driving_tokenizer"]
