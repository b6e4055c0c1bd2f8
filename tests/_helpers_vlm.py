"""Tiny random pretrained-VLM stand-ins (built as transformers' own tests build them; nothing is downloaded).

`tiny_llava_next()` gives a `LlavaNextForConditionalGeneration` (CLIP tower, 16 px tiles of 4 px patches, AnyRes
pinpoints up to 32 px, a 2-layer hidden-32 Llama) and its `LlavaNextProcessor` (the PIL image processor, the
session's driving tokenizer plus `<image>`, a vicuna-like chat template over typed content parts), saved once per
session in a folder like a llava-hf checkpoint.
"""

from __future__ import annotations

import atexit
import copy
import functools
import shutil
import tempfile

import numpy as np
import torch
from _helpers_processor import driving_tokenizer

# A llava-hf style template: typed parts, images first in a user turn, as the LLaVA-NeXT checkpoints ship.
VLM_CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{% if message['role'] == 'system' %}{{ message['content'][0]['text'] + '\\n' }}{% endif %}"
    "{% if message['role'] == 'user' %}{{ 'USER: ' }}{% endif %}"
    "{% if message['role'] == 'assistant' %}{{ 'ASSISTANT: ' }}{% endif %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'image') %}{{ '<image>\\n' }}{% endfor %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'text') %}{{ content['text'] }}{% endfor %}"
    "{% if message['role'] == 'assistant' %}{{ eos_token }}{% endif %}{{ '\\n' }}"
    "{% endfor %}{% if add_generation_prompt %}{{ 'ASSISTANT: ' }}{% endif %}"
)
PINPOINTS = [[16, 32], [32, 16], [32, 32]]


def tiny_llava_next(seed: int = 0, hidden: int = 32, layers: int = 2, tokenizer=None):
    """`(vlm, processor)`: a random tiny LLaVA-NeXT and its processor (fresh tokenizer copy each call, or
    `tokenizer`, which must hold `<image>`)."""
    from transformers import LlavaNextConfig, LlavaNextForConditionalGeneration, LlavaNextProcessor
    from transformers.models.llava_next.image_processing_pil_llava_next import LlavaNextImageProcessorPil

    if tokenizer is None:
        tokenizer = copy.deepcopy(driving_tokenizer())
        tokenizer.add_special_tokens(
            {"extra_special_tokens": ["<image>"]}, replace_extra_special_tokens=False
        )
    config = LlavaNextConfig(
        text_config={
            "model_type": "llama",
            "vocab_size": len(tokenizer),
            "hidden_size": hidden,
            "intermediate_size": 2 * hidden,
            "num_hidden_layers": layers,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "max_position_embeddings": 512,
            "pad_token_id": tokenizer.pad_token_id,
        },
        vision_config={
            "model_type": "clip_vision_model",
            "image_size": 16,
            "patch_size": 4,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "projection_dim": 32,
        },
        image_token_id=tokenizer.convert_tokens_to_ids("<image>"),
        image_grid_pinpoints=PINPOINTS,
        vision_feature_layer=-2,
        vision_feature_select_strategy="default",
    )
    torch.manual_seed(seed)
    vlm = LlavaNextForConditionalGeneration(config).eval()
    image_processor = LlavaNextImageProcessorPil(
        size={"shortest_edge": 16}, crop_size={"height": 16, "width": 16}, image_grid_pinpoints=PINPOINTS
    )
    processor = LlavaNextProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        patch_size=4,
        vision_feature_select_strategy="default",
        num_additional_image_tokens=1,  # CLIP's CLS token, dropped by the "default" strategy
        chat_template=VLM_CHAT_TEMPLATE,
    )
    return vlm, processor


@functools.cache
def tiny_llava_next_folder() -> str:
    """A folder holding `tiny_llava_next()` saved like a llava-hf checkpoint (once per session, removed at exit)."""
    folder = tempfile.mkdtemp(prefix="tiny_llava_next_")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    vlm, processor = tiny_llava_next()
    vlm.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


def random_image(height: int = 20, width: int = 30, seed: int = 0) -> np.ndarray:
    return np.random.RandomState(seed).randint(0, 256, (height, width, 3), dtype=np.uint8)


def driving_conversation(speed: str = "12.5", answer: str = "13.1", with_image: bool = True) -> list[dict]:
    """A VLM-format driving conversation: image + numbers in the prompt, numbers in the answer."""
    user = [{"type": "image"}] if with_image else []
    user.append({"type": "text", "text": f"The ego car drives at {speed} m/s. Predict the speed in 2 s."})
    return [
        {"role": "user", "content": user},
        {"role": "assistant", "content": [{"type": "text", "text": f"The speed will be {answer} m/s."}]},
    ]


def tiny_idefics3(seed: int = 0, hidden: int = 32):
    """`(vlm, processor)`: a random tiny Idefics3 (SmolVLM's architecture) and its processor.

    A different image-token scheme from LLaVA-NeXT: a 32 px image is split into 16 px tiles plus a global view,
    each a run of 16 `<image>` tokens (8x8 patch grid, pixel shuffle 2) framed by `<fake_token_around_image>` and
    `<row_r_col_c>` / `<global-img>` text, with `pixel_attention_mask` beside `pixel_values`.
    """
    from transformers import Idefics3Config, Idefics3ForConditionalGeneration, Idefics3Processor
    from transformers.models.idefics3.image_processing_pil_idefics3 import Idefics3ImageProcessorPil

    tokenizer = copy.deepcopy(driving_tokenizer())
    image_processor = Idefics3ImageProcessorPil(
        size={"longest_edge": 32}, max_image_size={"longest_edge": 16}, do_image_splitting=True
    )
    processor = Idefics3Processor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        image_seq_len=16,
        chat_template=VLM_CHAT_TEMPLATE,
    )
    config = Idefics3Config(
        text_config={
            "model_type": "llama",
            "vocab_size": len(tokenizer),
            "hidden_size": hidden,
            "intermediate_size": 2 * hidden,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "max_position_embeddings": 512,
            "pad_token_id": tokenizer.pad_token_id,
        },
        vision_config={
            "image_size": 16,
            "patch_size": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
        },
        image_token_id=processor.image_token_id,
        scale_factor=2,
    )
    torch.manual_seed(seed)
    return Idefics3ForConditionalGeneration(config).eval(), processor


def word_level_tokenizer():
    """A tiny whitespace word-level tokenizer WITHOUT `<number_token>` (as a llava-hf checkpoint's tokenizer)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = ["<unk>", "<pad>", "</s>", "<image>", "USER:", "ASSISTANT:", "\n", "The", "ego", "car", "drives", "at",
             "m/s.", "Predict", "the", "speed", "in", "s.", "will", "be", "Describe", "road."]  # fmt: skip
    backend = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend, unk_token="<unk>", pad_token="<pad>", eos_token="</s>"
    )
    tokenizer.add_special_tokens({"extra_special_tokens": ["<image>"]}, replace_extra_special_tokens=False)
    return tokenizer
