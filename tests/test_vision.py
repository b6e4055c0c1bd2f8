"""Contract of DriveCode's vision path (LLaVA-NeXT style) on a tiny random SigLIP.

AnyRes counts equal what the model scatters (and what transformers' LLaVA-NeXT packs), forward/backward reach
the tower, projector and newline, a batch with images equals one-by-one, cached generation with number feedback
equals no-cache, pixel_values enter at prefill only, a saved folder loads by remote code in a fresh process with
identical outputs, and bad inputs raise errors that name what was given and what was expected.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from _helpers_model import NUMBER_TOKEN_ID, TINY_TEXT_CONFIGS
from transformers import LogitsProcessor, LogitsProcessorList

from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM
from drivecode_hf.models.drivecode.image_processing_drivecode import (
    DriveCodeImageProcessor,
    anyres_num_image_tokens,
    expand_image_placeholders,
)

IMAGE_TOKEN_ID = 98
TINY_SIGLIP = dict(
    model_type="siglip_vision_model",
    hidden_size=16,
    intermediate_size=32,
    num_hidden_layers=2,
    num_attention_heads=2,
    image_size=32,
    patch_size=8,
)
NAN = float("nan")
# (height, width): wide, tall, square, tiny, very wide, odd sizes
IMAGE_SIZES = [(40, 80), (50, 30), (64, 64), (7, 9), (30, 100), (33, 65)]


def tiny_vision_model(base: str = "llama", seed: int = 0, **kwargs) -> DriveCodeForCausalLM:
    torch.manual_seed(seed)
    config = DriveCodeConfig(
        text_config=TINY_TEXT_CONFIGS[base],
        number_token_id=NUMBER_TOKEN_ID,
        vision_config=dict(TINY_SIGLIP),
        image_token_id=IMAGE_TOKEN_ID,
        **kwargs,
    )
    return DriveCodeForCausalLM(config).eval()


def image_processor(**kwargs) -> DriveCodeImageProcessor:
    return DriveCodeImageProcessor(size=32, patch_size=8, **kwargs)


def random_images(sizes, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes]


def sample_ids(n_image_tokens: list[int], seed: int = 0, number_at=(1,)):
    """`[text, <image>*n_0, text, <image>*n_1, ..., text, <number_token>, text]` with one value per number."""
    generator = torch.Generator().manual_seed(seed)
    ids = [int(t) for t in torch.randint(3, 90, (2,), generator=generator)]
    for n in n_image_tokens:
        ids += [IMAGE_TOKEN_ID] * n + [int(torch.randint(3, 90, (), generator=generator))]
    ids += [NUMBER_TOKEN_ID, 7, 8]
    values = [NAN] * len(ids)
    values[len(ids) - 3] = 2.5 + seed
    return torch.tensor(ids), torch.tensor(values)


@pytest.fixture(scope="module")
def model():
    return tiny_vision_model()


# -- AnyRes arithmetic ------------------------------------------------------------------------------------------


def test_config_defaults_pinpoints_to_paper_multiples_of_the_tile():
    config = tiny_vision_model().config
    assert config.image_grid_pinpoints == [[32, 64], [64, 32], [64, 64], [96, 32], [32, 96]]
    assert image_processor().image_grid_pinpoints == config.image_grid_pinpoints


@pytest.mark.parametrize("size", IMAGE_SIZES)
def test_anyres_token_count_equals_what_the_model_scatters(model, size):
    processor = image_processor()
    batch = processor(random_images([size]), return_tensors="pt")
    with torch.no_grad():
        (features,) = model.vision(batch["pixel_values"], batch["image_sizes"])
    assert features.shape == (processor.num_image_tokens(*size), model.config.text_config.hidden_size)


def test_packing_matches_transformers_llava_next(model):
    """Same features in, same sequence out as `LlavaNextModel.pack_image_features` (the reference)."""
    from transformers.models.llava_next.modeling_llava_next import LlavaNextModel

    sizes = torch.tensor(IMAGE_SIZES)
    tiles = model.vision.num_tiles(sizes)
    side, d = 4, model.config.text_config.hidden_size
    generator = torch.Generator().manual_seed(0)
    features = [torch.randn(n, side * side, d, generator=generator) for n in tiles]
    reference_self = SimpleNamespace(config=model.config)
    reference, lengths = LlavaNextModel.pack_image_features(
        reference_self, features, sizes, "full", image_newline=model.vision.image_newline.detach()
    )
    with torch.no_grad():
        ours = [model.vision.pack(f, s) for f, s in zip(features, IMAGE_SIZES)]
    for a, b in zip(ours, reference):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert lengths.tolist() == [
        anyres_num_image_tokens(s, model.config.image_grid_pinpoints, 32, 8) for s in IMAGE_SIZES
    ]


def test_newline_ends_every_feature_row(model):
    processor = image_processor()
    batch = processor(random_images([(40, 80)]), return_tensors="pt")
    with torch.no_grad():
        (features,) = model.vision(batch["pixel_values"], batch["image_sizes"])
    newline = model.vision.image_newline
    is_newline = (features == newline).all(-1)
    # 40x80 -> pinpoint 32x64 -> 1x2 tiles -> 4x8 patches, unpadded to 4 rows (aspect kept): 4 newlines, one per row
    assert int(is_newline.sum()) == 4
    assert (
        is_newline[-1] and not is_newline[:16].any()
    )  # the global view (16 vectors) comes first, no newline


def test_expand_image_placeholders():
    assert expand_image_placeholders("a<image>b<image>", "<image>", [2, 1]) == "a<image><image>b<image>"
    with pytest.raises(ValueError, match="2 <image> but 1 images"):
        expand_image_placeholders("a<image>b<image>", "<image>", [2])


# -- forward / backward -----------------------------------------------------------------------------------------


def test_forward_backward_reaches_tower_projector_and_newline():
    model = tiny_vision_model().train()
    processor = image_processor()
    batch = processor(random_images([(40, 80), (50, 30)]), return_tensors="pt")
    counts = [processor.num_image_tokens(*s) for s in batch["image_sizes"].tolist()]
    ids, values = sample_ids(counts)
    out = model(
        input_ids=ids[None],
        number_values=values[None],
        pixel_values=batch["pixel_values"],
        image_sizes=batch["image_sizes"],
        labels=ids[None],
    )
    assert torch.isfinite(out.loss) and out.number_loss > 0
    out.loss.backward()
    vision = model.vision
    for name, parameter in [
        ("patch_embedding", vision.vision_tower.embeddings.patch_embedding.weight),
        ("projector", vision.multi_modal_projector.linear_1.weight),
        ("newline", vision.image_newline),
    ]:
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_bfloat16_model_with_a_float32_tower_runs_forward_backward_and_generate():
    """`model.to(bfloat16)` and the vision tower kept in float32: its float32 features met the bfloat16 projector
    (RuntimeError: expected m1 and m2 to have the same dtype)."""
    reference = tiny_vision_model()
    model = tiny_vision_model().to(torch.bfloat16)
    model.vision.vision_tower.float()
    ids, values, pix = _probe(model)
    out = model(input_ids=ids, number_values=values, labels=ids, **pix)
    assert out.logits.dtype == torch.bfloat16 and torch.isfinite(out.loss)
    out.loss.backward()
    assert model.vision.vision_tower.embeddings.patch_embedding.weight.grad.dtype == torch.float32
    with torch.no_grad():
        expected = reference(input_ids=ids, number_values=values, **pix).logits
    torch.testing.assert_close(out.logits.float(), expected, atol=0.05, rtol=0.05)
    generated = model.generate(
        input_ids=ids, number_values=values, **pix, max_new_tokens=2, return_dict_in_generate=True
    )
    assert generated.sequences.shape == (1, ids.shape[1] + 2)


def test_images_change_the_output_and_text_only_path_skips_vision(model, monkeypatch):
    processor = image_processor()
    batch = processor(random_images([(40, 80)]), return_tensors="pt")
    ids, values = sample_ids([processor.num_image_tokens(40, 80)])
    with torch.no_grad():
        with_images = model(
            input_ids=ids[None],
            number_values=values[None],
            pixel_values=batch["pixel_values"],
            image_sizes=batch["image_sizes"],
        ).logits
        other = processor(random_images([(40, 80)], seed=1), return_tensors="pt")
        with_other = model(
            input_ids=ids[None],
            number_values=values[None],
            pixel_values=other["pixel_values"],
            image_sizes=other["image_sizes"],
        ).logits
        calls = []
        monkeypatch.setattr(model.vision, "forward", lambda *a, **k: calls.append(1))
        text_only = model(input_ids=ids[None], number_values=values[None]).logits
    assert not torch.allclose(with_images, with_other)
    assert not torch.allclose(with_images, text_only)
    assert calls == []


def test_text_only_config_has_no_vision_module():
    from _helpers_model import tiny_model

    assert tiny_model().vision is None


# -- batching ---------------------------------------------------------------------------------------------------


def _left_pad(rows):
    width = max(len(ids) for ids, _ in rows)
    input_ids = torch.zeros((len(rows), width), dtype=torch.long)
    values = torch.full((len(rows), width), NAN)
    mask = torch.zeros((len(rows), width), dtype=torch.long)
    for r, (ids, vals) in enumerate(rows):
        input_ids[r, width - len(ids) :], values[r, width - len(ids) :], mask[r, width - len(ids) :] = (
            ids,
            vals,
            1,
        )
    return input_ids, values, mask


def _batch_samples():
    """Sample 0: a 2-frame clip; sample 1: one image; different sizes, so different token counts and padding."""
    processor = image_processor()
    frames = [[(40, 80), (50, 30)], [(64, 64)]]
    samples = []
    for i, sizes in enumerate(frames):
        counts = [processor.num_image_tokens(*s) for s in sizes]
        ids, values = sample_ids(counts, seed=i)
        samples.append((ids, values, random_images(sizes, seed=i)))
    return processor, samples


def test_batch_with_images_equals_one_by_one(model):
    processor, samples = _batch_samples()
    singles = []
    with torch.no_grad():
        for ids, values, images in samples:
            pix = processor(images, return_tensors="pt")
            singles.append(model(input_ids=ids[None], number_values=values[None], **pix).logits[0])
        input_ids, values, mask = _left_pad([(ids, vals) for ids, vals, _ in samples])
        pix = processor([im for *_, images in samples for im in images], return_tensors="pt")
        position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
        batched = model(
            input_ids=input_ids, number_values=values, attention_mask=mask, position_ids=position_ids, **pix
        ).logits
    for row, single in enumerate(singles):
        torch.testing.assert_close(batched[row, -single.shape[0] :], single, rtol=1e-4, atol=1e-5)


# -- generation -------------------------------------------------------------------------------------------------


class ForceNumberAt(LogitsProcessor):
    """Forces `<number_token>` at the given decode steps, so that the number head's value is fed back."""

    def __init__(self, steps, prompt_length: int):
        self.steps, self.prompt_length = set(steps), prompt_length

    def __call__(self, input_ids, scores):
        if input_ids.shape[1] - self.prompt_length in self.steps:
            scores = torch.full_like(scores, -math.inf)
            scores[:, NUMBER_TOKEN_ID] = 0.0
        return scores


def _generate(model, use_cache: bool):
    processor, samples = _batch_samples()
    input_ids, values, mask = _left_pad([(ids, vals) for ids, vals, _ in samples])
    pix = processor([im for *_, images in samples for im in images], return_tensors="pt")
    return model.generate(
        input_ids=input_ids,
        attention_mask=mask,
        number_values=values,
        **pix,
        max_new_tokens=6,
        do_sample=False,
        use_cache=use_cache,
        return_dict_in_generate=True,
        logits_processor=LogitsProcessorList([ForceNumberAt((1, 3), input_ids.shape[1])]),
        pad_token_id=0,
    )


def test_cached_generation_with_images_equals_no_cache_and_images_enter_at_prefill_only(model, monkeypatch):
    calls = []
    forward = model.vision.forward

    def counting_forward(pixel_values, image_sizes):
        calls.append(pixel_values.shape[0])
        return forward(pixel_values, image_sizes)

    monkeypatch.setattr(model.vision, "forward", counting_forward)
    with torch.no_grad():
        cached = _generate(model, use_cache=True)
        assert calls == [3], calls  # one prefill with all 3 images, no decode step sees pixel_values
        calls.clear()
        uncached = _generate(model, use_cache=False)
        assert len(calls) == 6  # without a cache every step recomputes the whole sequence, images included
    assert torch.equal(cached.sequences, uncached.sequences)
    torch.testing.assert_close(
        cached.number_values, uncached.number_values, equal_nan=True, rtol=1e-4, atol=1e-5
    )
    prompt = cached.sequences.shape[1] - 6
    generated = cached.number_values[:, prompt:]
    is_number = cached.sequences[:, prompt:] == NUMBER_TOKEN_ID
    assert is_number[:, [1, 3]].all()  # forced: the head's value must be recorded (and fed back) there
    assert torch.equal(torch.isfinite(generated), is_number)


# -- remote code ------------------------------------------------------------------------------------------------


def test_save_fresh_process_remote_code_load_equal_outputs(tmp_path, vision_processor):
    """Model + processor saved in one folder; a Python without drivecode_hf processes the same raw frames and
    text and gets identical inputs, logits, number predictions and generated tokens."""
    import json

    from _helpers_subprocess import assert_same_outputs, run_without_drivecode

    model = _vision_model_for(vision_processor)
    frames = np.stack(random_images([(150, 600), (150, 600)]))
    text = "<image><image>\nThe ego drives at 12.5 m/s with a gap of 30 m."
    inputs = vision_processor(text=text, images=list(frames), return_tensors="pt")
    with torch.no_grad():
        expected = model(**inputs)
        sequences = model.generate(**inputs, max_new_tokens=4, do_sample=False)
    folder = tmp_path / "model"
    model.save_pretrained(folder)
    vision_processor.save_pretrained(folder)
    np.save(tmp_path / "frames.npy", frames)
    files = {p.name for p in folder.iterdir()}
    assert {"vision_drivecode.py", "image_processing_drivecode.py", "modeling_drivecode.py"} <= files
    auto_map = json.loads((folder / "config.json").read_text())["auto_map"]
    assert auto_map["AutoModelForImageTextToText"] == "modeling_drivecode.DriveCodeForCausalLM"
    code = f"""
        import numpy as np, torch, transformers
        folder = {str(folder)!r}
        frames = list(np.load({str(tmp_path / "frames.npy")!r}))
        processor = transformers.AutoProcessor.from_pretrained(folder, trust_remote_code=True)
        model = transformers.AutoModelForImageTextToText.from_pretrained(folder, trust_remote_code=True).eval()
        assert type(model).__module__.startswith("transformers_modules"), type(model).__module__
        print("loaded", type(processor).__name__, type(processor.image_processor).__name__, type(model).__name__)
        inputs = processor(text={text!r}, images=frames, return_tensors="pt")
        with torch.no_grad():
            out = model(**inputs)
            sequences = model.generate(**inputs, max_new_tokens=4, do_sample=False)
        torch.save({{"inputs": dict(inputs), "logits": out.logits, "number_predictions": out.number_predictions,
                     "sequences": sequences}}, folder + "/out.pt")
    """
    proc = run_without_drivecode(code)
    assert "loaded DriveCodeProcessor DriveCodeImageProcessor DriveCodeForCausalLM" in proc.stdout
    got = torch.load(folder / "out.pt")
    for key, value in inputs.items():
        torch.testing.assert_close(got["inputs"][key], value, rtol=0, atol=0, equal_nan=True, msg=key)
    assert_same_outputs(got["logits"], expected.logits, "logits")
    assert_same_outputs(got["number_predictions"], expected.number_predictions, "number_predictions")
    assert torch.equal(got["sequences"], sequences)


# -- bad input --------------------------------------------------------------------------------------------------


def _probe(model, sizes=((40, 80),), extra_tokens: int = 0):
    processor = image_processor()
    pix = processor(random_images(list(sizes)), return_tensors="pt")
    counts = [processor.num_image_tokens(*s) for s in sizes]
    counts[0] += extra_tokens
    ids, values = sample_ids(counts)
    return ids[None], values[None], pix


def test_placeholder_feature_count_mismatch_is_a_clear_error(model):
    ids, values, pix = _probe(model, extra_tokens=1)
    with pytest.raises(ValueError, match=r"hold 53 <image> tokens .* give 52 feature vectors"):
        model(input_ids=ids, number_values=values, **pix)
    ids, values, pix = _probe(model, sizes=((40, 80), (50, 30)))
    with pytest.raises(ValueError, match=r"1 images give 52 feature vectors"):
        model(
            input_ids=ids,
            number_values=values,
            pixel_values=pix["pixel_values"][:1],
            image_sizes=pix["image_sizes"][:1],
        )


@pytest.mark.parametrize(
    "mutate, message",
    [
        (
            lambda p: {**p, "pixel_values": p["pixel_values"][:, :, :1]},
            r"has 1 channels but the vision tower expects 3",
        ),
        (
            lambda p: {**p, "pixel_values": torch.nn.functional.pad(p["pixel_values"], (0, 8, 0, 8))},
            r"tiles are 40x40 but the vision tower expects 32x32",
        ),
        (
            lambda p: {**p, "pixel_values": p["pixel_values"][:0], "image_sizes": p["image_sizes"][:0]},
            r"holds no image",
        ),
        (
            lambda p: {**p, "pixel_values": p["pixel_values"][:, 0]},
            r"must be \(num_images, num_tiles, 3, 32, 32\)",
        ),
        (lambda p: {**p, "image_sizes": None}, r"needs image_sizes"),
        (lambda p: {**p, "image_sizes": torch.tensor([[200, 80]])}, r"needs 4 tiles .* pixel_values has 3"),
    ],
    ids=["channels", "size", "empty", "four-dims", "no-sizes", "pinpoints"],
)
def test_bad_pixel_values_are_clear_errors(model, mutate, message):
    ids, values, pix = _probe(model)
    with pytest.raises(ValueError, match=message):
        model(input_ids=ids, number_values=values, **mutate(dict(pix)))


def test_pixel_values_without_vision_tower_is_a_clear_error():
    from _helpers_model import tiny_model

    ids, values, pix = _probe(None)
    with pytest.raises(ValueError, match="no vision tower"):
        tiny_model()(input_ids=ids, number_values=values, **pix)


@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((10, 10, 4), dtype=np.uint8), r"shape \(10, 10, 4\).*channel axis of size 1 or 3"),
        (np.zeros((0, 10, 3), dtype=np.uint8), r"image 0 is empty"),
        (np.zeros((2, 10, 10, 3), dtype=np.uint8), r"shape \(2, 10, 10, 3\); expected"),
    ],
    ids=["rgba", "empty", "4d"],
)
def test_image_processor_rejects_bad_images(image, message):
    with pytest.raises(ValueError, match=message):
        image_processor()([image], return_tensors="pt")
    with pytest.raises(ValueError, match="no images"):
        image_processor()([], return_tensors="pt")


def test_config_rejects_bad_vision_fields():
    base = dict(
        text_config=TINY_TEXT_CONFIGS["llama"], number_token_id=NUMBER_TOKEN_ID, vision_config=TINY_SIGLIP
    )
    with pytest.raises(
        ValueError, match=r"\[\[30, 64\]\] are not positive \[height, width\] multiples of the tile"
    ):
        DriveCodeConfig(**base, image_grid_pinpoints=[[30, 64]])
    with pytest.raises(ValueError, match="vision_feature_select_strategy='cls'"):
        DriveCodeConfig(**base, vision_feature_select_strategy="cls")
    with pytest.raises(ValueError, match="image_token_id=500 is outside the vocabulary"):
        DriveCodeConfig(**base, image_token_id=500)
    with pytest.raises(ValueError, match="both 99"):
        DriveCodeConfig(**base, image_token_id=NUMBER_TOKEN_ID)
    # Checked here, not as an IndexError in the first forward with images.
    depth = TINY_SIGLIP["num_hidden_layers"]
    for layer in (depth + 1, -(depth + 2), [], [-1, "2"]):
        with pytest.raises(ValueError, match=r"vision_feature_layer=.* must be an int or a non-empty list"):
            DriveCodeConfig(**base, vision_feature_layer=layer)
    DriveCodeConfig(**base, vision_feature_layer=[-(depth + 1), depth])  # the embeddings and the last layer
    assert DriveCodeConfig(**base, vision_feature_layer=(-2, -1)).vision_feature_layer == [
        -2,
        -1,
    ]  # as pinpoints
    with pytest.raises(ValueError, match="image_grid_pinpoints is empty"):
        DriveCodeConfig(**base, image_grid_pinpoints=[])
    with pytest.raises(ValueError, match="image_grid_pinpoints is empty"):
        image_processor(image_grid_pinpoints=[])


@pytest.mark.parametrize(
    ("size", "message"),
    [
        (
            {"height": 32, "width": 48},
            r"size \{'height': 32, 'width': 48\} is not a square tile; give its side, e\.g\. size=32",
        ),
        ({"longest_edge": 32}, r"size \{'longest_edge': 32\} is not a square tile"),
    ],
)
def test_image_processor_refuses_a_size_that_is_not_a_square_tile(size, message):
    """Before, {height: 32, width: 48} made 32x48 tiles (and counted tokens for 32x32 ones) that the model refused
    only once given them; {longest_edge: 32} failed with a TypeError naming nothing. A square size, an int or a
    shortest_edge are the tile side."""
    with pytest.raises(ValueError, match=message):
        DriveCodeImageProcessor(size=size, patch_size=8)
    for square in (32, {"height": 32, "width": 32}, {"shortest_edge": 32}):
        assert DriveCodeImageProcessor(size=square, patch_size=8).tile_size == 32


def test_image_processor_takes_2d_grayscale_frames_and_names_what_is_not_an_image():
    gray = np.random.RandomState(0).randint(0, 256, (20, 30), dtype=np.uint8)
    as_2d = image_processor()([gray], return_tensors="pt")
    as_3d = image_processor()([gray[..., None]], return_tensors="pt")
    torch.testing.assert_close(as_2d["pixel_values"], as_3d["pixel_values"])
    torch.testing.assert_close(image_processor()([torch.from_numpy(gray)], return_tensors="pt")["pixel_values"],
                               as_3d["pixel_values"])  # fmt: skip
    for bad in ("frame.png", None):
        with pytest.raises(
            TypeError, match=rf"image 0 is a {type(bad).__name__} .*expected a PIL image or an"
        ):
            image_processor()([bad], return_tensors="pt")


def _pil_reference(image: np.ndarray):
    from PIL import Image

    return image_processor()([Image.fromarray(image)], return_tensors="pt")


_RGB_4x80 = np.random.RandomState(1).randint(0, 256, (4, 80, 3), dtype=np.uint8)
_RGB_3x80 = np.random.RandomState(2).randint(0, 256, (3, 80, 3), dtype=np.uint8)
_RGB_40x80 = np.random.RandomState(3).randint(0, 256, (40, 80, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    "image, kwargs, reference",
    [
        (_RGB_4x80, {}, _RGB_4x80),  # transformers read a 4-high (H, W, 3) frame as (C=4, H, W)
        (_RGB_3x80[..., 0], {}, _RGB_3x80[..., 0]),  # 2-D gray, 3 high: was a 3-channel 80 x 1 image
        (_RGB_4x80[..., 0], {}, _RGB_4x80[..., 0]),
        (_RGB_3x80, {"input_data_format": "channels_last"}, _RGB_3x80),
        (torch.from_numpy(_RGB_40x80).permute(2, 0, 1).float().requires_grad_(), {}, _RGB_40x80),
        (torch.from_numpy(_RGB_40x80).permute(2, 0, 1).to(torch.bfloat16), {}, _RGB_40x80),
    ],
    ids=[
        "hwc-4-high",
        "gray-3-high",
        "gray-4-high",
        "hwc-3-high-told",
        "tensor-requires-grad",
        "tensor-bf16",
    ],
)
def test_image_processor_reads_arrays_and_tensors_as_the_same_pil_image(image, kwargs, reference):
    ours = image_processor()([image], return_tensors="pt", **kwargs)
    pil = _pil_reference(reference)
    assert ours["image_sizes"].tolist() == pil["image_sizes"].tolist() == [list(reference.shape[:2])]
    torch.testing.assert_close(ours["pixel_values"], pil["pixel_values"], rtol=0, atol=0)


def _pil(array):
    from PIL import Image

    return Image.fromarray(array)


@pytest.mark.parametrize(
    "image, message",
    [
        (_RGB_40x80 / 255.0, r"image 0 \(a float64 array\) has values in \[0, 1\], already scaled"),
        (torch.from_numpy(_RGB_40x80).permute(2, 0, 1) / 255.0, r"torch.float32 tensor\) .* already scaled"),
        (_pil(_RGB_40x80[..., 0].astype(np.float32) / 255), r"PIL mode 'F'\) .* already scaled"),
        (
            _pil(_RGB_40x80[..., 0].astype(np.uint16) * 257),
            r"PIL mode 'I;16'\) has values in \[0, 65535\], outside",
        ),
        (
            _RGB_40x80.astype(np.uint16) * 257,
            r"a uint16 array\) has values in \[0, 65535\], outside the 8-bit",
        ),
        (_RGB_40x80 > 127, r"image 0 is a bool array"),
        (np.where(_RGB_40x80 > 250, np.nan, 1.0 * _RGB_40x80), r"holds NaN or infinite values"),
        (_RGB_3x80, r"shape \(3, 80, 3\): its channel axis could be the first or the last"),
    ],
    ids=["float-01", "tensor-01", "pil-f-01", "pil-i16", "uint16", "bool", "nan", "ambiguous"],
)
def test_image_processor_refuses_values_it_would_turn_into_other_pixels(image, message):
    """Before, each of these gave pixel_values silently: [0, 1] floats divided by 255 again (a black frame), 16-bit
    frames clipped at 255 (white), an ambiguous (H, W, 3) frame read as (C, H, W) (other image sizes)."""
    with pytest.raises(ValueError, match=message):
        image_processor()([image], return_tensors="pt")


@pytest.mark.parametrize(("mode", "dtype"), [("I;16", "<u2"), ("I;16L", "<u2"), ("I;16B", ">u2")])
def test_image_processor_reads_16_bit_pil_images_in_either_byte_order(mode, dtype):
    """Before, 'I;16L' and 'I;16B' (what a big-endian 16-bit PNG opens as) were refused as 'expected RGB', though
    'I;16' was read; now each is read as the 8-bit 'L' image of the same values, and refused above 255 as 'I;16'."""
    from PIL import Image

    gray = _RGB_40x80[..., 0]
    ours = image_processor()(
        [Image.frombytes(mode, (80, 40), gray.astype(dtype).tobytes())], return_tensors="pt"
    )
    torch.testing.assert_close(ours["pixel_values"], _pil_reference(gray)["pixel_values"], rtol=0, atol=0)
    wide = Image.frombytes(mode, (80, 40), (gray.astype(np.uint32) * 257).astype(dtype).tobytes())
    with pytest.raises(ValueError, match=rf"PIL mode '{mode}'\) has values in \[0, 65535\], outside"):
        image_processor()([wide], return_tensors="pt")


def test_image_processor_names_the_pil_modes_it_reads():
    # Before: "has PIL mode 'CMYK'; expected RGB", though L, RGBA, P, I, I;16 and F images are read too.
    from PIL import Image

    with pytest.raises(
        ValueError, match=r"image 0 has PIL mode 'CMYK'; expected RGB, RGBA, L, LA, P, I, I;16 or F "
    ):
        image_processor()([Image.new("CMYK", (80, 40))])


# -- wrapping pretrained folders ------------------------------------------------------------------------------


def test_wrap_pretrained_lm_and_siglip_folders(tmp_path):
    from _helpers_processor import driving_tokenizer
    from transformers import LlamaConfig, LlamaForCausalLM, SiglipConfig, SiglipModel

    from drivecode_hf.wrapping_vision import wrap_pretrained_vision_lm

    tokenizer = driving_tokenizer()
    torch.manual_seed(0)
    lm_config = dict(TINY_TEXT_CONFIGS["llama"], vocab_size=len(tokenizer))
    lm_config.pop("model_type")
    LlamaForCausalLM(LlamaConfig(**lm_config)).save_pretrained(tmp_path / "lm")
    tokenizer.save_pretrained(tmp_path / "lm")
    text = dict(
        hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, vocab_size=50
    )
    vision = {k: v for k, v in TINY_SIGLIP.items() if k != "model_type"}
    siglip = SiglipModel(SiglipConfig(vision_config=vision, text_config=text))
    siglip.save_pretrained(tmp_path / "siglip")

    model, processor = wrap_pretrained_vision_lm(tmp_path / "lm", tmp_path / "siglip")
    model.eval()
    # the tower carries the pretrained SigLIP vision weights
    torch.testing.assert_close(
        model.vision.vision_tower.embeddings.patch_embedding.weight,
        siglip.vision_model.embeddings.patch_embedding.weight,
    )
    assert model.config.image_token_id == processor.tokenizer.convert_tokens_to_ids("<image>")
    assert model.get_input_embeddings().num_embeddings >= len(processor.tokenizer)
    assert processor.image_processor.num_image_tokens(40, 80) == 52
    pix = processor.image_processor(random_images([(40, 80)]), return_tensors="pt")
    ids = torch.tensor([[20] + [model.config.image_token_id] * 52 + [21]])
    assert model.config.number_token_id not in (20, 21)
    with torch.no_grad():
        out = model(input_ids=ids, **pix)
    assert out.logits.shape == (1, 54, model.get_input_embeddings().num_embeddings)


def _save_tiny_siglip(folder) -> None:
    """A tiny random SigLIP (its vision tower `TINY_SIGLIP`) saved to `folder`, as `wrap_pretrained_vision_lm` loads it."""
    from transformers import SiglipConfig, SiglipModel

    text = dict(
        hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, vocab_size=50
    )
    vision = {k: v for k, v in TINY_SIGLIP.items() if k != "model_type"}
    SiglipModel(SiglipConfig(vision_config=vision, text_config=text)).save_pretrained(folder)


def test_wrap_pretrained_vision_lm_puts_the_tower_in_the_lms_dtype(tmp_path):
    # A bfloat16 LM (as most Hub LMs load) with a float32 SigLIP: before, the tower stayed float32 while the
    # projector took the LM's bfloat16, and every forward with an image raised "expected m1 and m2 to have the same
    # dtype"; the saved folder loaded in bfloat16 throughout (its config's dtype), another model than the wrapped one.
    from _helpers_processor import driving_tokenizer
    from transformers import LlamaConfig, LlamaForCausalLM

    from drivecode_hf.wrapping_vision import wrap_pretrained_vision_lm

    tokenizer = driving_tokenizer()
    torch.manual_seed(0)
    lm_config = {k: v for k, v in TINY_TEXT_CONFIGS["llama"].items() if k != "model_type"}
    lm_config["vocab_size"] = len(tokenizer)
    LlamaForCausalLM(LlamaConfig(**lm_config)).to(torch.bfloat16).save_pretrained(tmp_path / "lm")
    tokenizer.save_pretrained(tmp_path / "lm")
    _save_tiny_siglip(tmp_path / "siglip")

    model, processor = wrap_pretrained_vision_lm(tmp_path / "lm", tmp_path / "siglip")
    model.eval()
    assert {p.dtype for p in model.vision.parameters()} == {torch.bfloat16}
    assert model.number_head.linear_1.weight.dtype == torch.float32
    pix = processor.image_processor(random_images([(40, 80)]), return_tensors="pt")
    ids = torch.tensor([[20] + [model.config.image_token_id] * 52 + [21]])
    with torch.no_grad():
        expected = model(input_ids=ids, **pix).logits
    model.save_pretrained(tmp_path / "drivecode")
    loaded = DriveCodeForCausalLM.from_pretrained(tmp_path / "drivecode").eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(input_ids=ids, **pix).logits, expected, rtol=0, atol=0)


def test_wrap_pretrained_vision_lm_takes_a_clip_towers_own_image_statistics(tmp_path):
    """A CLIP tower normalises with CLIP's statistics, from its folder or the folder a loaded tower came from; one
    with none is refused (before, a loaded CLIP silently got SigLIP's 0.5 / 0.5), and the tokenizer is untouched."""
    import copy

    from _helpers_processor import driving_tokenizer
    from transformers import CLIPVisionConfig, CLIPVisionModel, LlamaConfig, LlamaForCausalLM
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    from drivecode_hf.wrapping_vision import wrap_pretrained_vision_lm

    tokenizer = copy.deepcopy(driving_tokenizer())
    lm_config = dict(TINY_TEXT_CONFIGS["llama"], vocab_size=len(tokenizer))
    lm_config.pop("model_type")
    LlamaForCausalLM(LlamaConfig(**lm_config)).save_pretrained(tmp_path / "lm")
    tokenizer.save_pretrained(tmp_path / "lm")
    clip = CLIPVisionModel(CLIPVisionConfig(image_size=16, patch_size=4, hidden_size=32, intermediate_size=64,
                                            num_hidden_layers=2, num_attention_heads=4))  # fmt: skip
    clip.save_pretrained(tmp_path / "clip")
    clip_stats = CLIPImageProcessorPil()
    clip_stats.save_pretrained(tmp_path / "clip")
    for tower in (tmp_path / "clip", CLIPVisionModel.from_pretrained(tmp_path / "clip")):
        _, processor = wrap_pretrained_vision_lm(
            tmp_path / "lm", tower, vision_feature_select_strategy="default"
        )
        assert list(processor.image_processor.image_mean) == pytest.approx(clip_stats.image_mean)
        assert list(processor.image_processor.image_std) == pytest.approx(clip_stats.image_std)
    size = len(tokenizer)
    with pytest.raises(ValueError, match=r"no preprocessor_config.json .* 'clip_vision_model' vision tower"):
        wrap_pretrained_vision_lm(tmp_path / "lm", clip, tokenizer, vision_feature_select_strategy="default")
    assert len(tokenizer) == size


def test_wrap_pretrained_vision_lm_refuses_bad_vision_fields_before_the_tokenizer_or_lm_changes():
    # A bad strategy, pinpoint or feature layer was refused by the config built after wrap_pretrained_lm had added
    # <number_token> and <image> to the tokenizer and resized the LM's embeddings.
    import copy

    from _helpers_processor import driving_tokenizer
    from transformers import LlamaConfig, LlamaForCausalLM, SiglipVisionConfig, SiglipVisionModel

    from drivecode_hf.wrapping_vision import wrap_pretrained_vision_lm

    tokenizer = copy.deepcopy(driving_tokenizer())
    lm_config = dict(TINY_TEXT_CONFIGS["llama"], vocab_size=len(tokenizer))
    lm_config.pop("model_type")
    lm = LlamaForCausalLM(LlamaConfig(**lm_config))
    tower = SiglipVisionModel(SiglipVisionConfig(image_size=16, patch_size=4, hidden_size=32, intermediate_size=64,
                                                 num_hidden_layers=2, num_attention_heads=4))  # fmt: skip
    size, rows = len(tokenizer), lm.get_input_embeddings().num_embeddings
    for bad, message in (
        (dict(vision_feature_select_strategy="cls"), "vision_feature_select_strategy='cls'"),
        (dict(image_grid_pinpoints=[[30, 64]]), r"image_grid_pinpoints \[\[30, 64\]\] are not positive"),
        (dict(vision_feature_layer=7), "vision_feature_layer=7 must be an int"),
    ):
        with pytest.raises(ValueError, match=message):
            wrap_pretrained_vision_lm(lm, tower, tokenizer, **bad)
        assert len(tokenizer) == size and lm.get_input_embeddings().num_embeddings == rows
    model, _ = wrap_pretrained_vision_lm(lm, tower, tokenizer, image_grid_pinpoints=[[16, 32]])
    assert model.config.image_grid_pinpoints == [[16, 32]]


# -- processor: <image> expansion -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vision_processor():
    import copy

    from _helpers_processor import driving_tokenizer

    from drivecode_hf import DriveCodeProcessor

    # A copy: the processor adds `<image>` to its tokenizer, and the cached one is shared with other tests.
    return DriveCodeProcessor(tokenizer=copy.deepcopy(driving_tokenizer()), image_processor=image_processor())


def test_processor_expands_each_image_to_its_feature_count(vision_processor):
    proc = vision_processor
    sizes = [(40, 80), (50, 30)]
    out = proc(
        text="<image><image>\nThe ego drives at 12.5 m/s.", images=random_images(sizes), return_tensors="pt"
    )
    n_image = int((out["input_ids"] == proc.image_token_id).sum())
    assert n_image == sum(proc.image_processor.num_image_tokens(*s) for s in sizes) == 52 + 46
    assert out["pixel_values"].shape[:2] == (2, 3) and out["image_sizes"].tolist() == [list(s) for s in sizes]
    assert int(torch.isfinite(out["number_values"]).sum()) == 1  # the image tokens carry no number


def test_processor_clips_per_sample_and_model_accepts_them(vision_processor):
    proc = vision_processor
    convs = [
        [
            {"from": "human", "value": "<image><image>\nSpeed 3.5 m/s."},
            {"from": "gpt", "value": "Speed 4 m/s."},
        ],
        [{"from": "human", "value": "<image>\nSpeed 7 m/s."}, {"from": "gpt", "value": "Speed 8.5 m/s."}],
    ]
    clips = [random_images([(150, 600), (150, 600)]), random_images([(150, 600)], seed=1)]
    out = proc(text=convs, images=clips, padding=True, return_tensors="pt")
    per_row = (out["input_ids"] == proc.image_token_id).sum(-1).tolist()
    frame = proc.image_processor.num_image_tokens(150, 600)
    assert per_row == [2 * frame, frame]
    assert (out["labels"][out["input_ids"] == proc.image_token_id] == -100).all()
    torch.manual_seed(0)
    config = DriveCodeConfig(
        text_config=dict(TINY_TEXT_CONFIGS["llama"], vocab_size=len(proc.tokenizer)),
        number_token_id=proc.number_token_id,
        vision_config=dict(TINY_SIGLIP),
        image_token_id=proc.image_token_id,
    )
    model = DriveCodeForCausalLM(config).eval()
    with torch.no_grad():
        result = model(**out)
    assert torch.isfinite(result.loss)


def test_processor_never_labels_image_tokens_in_an_assistant_turn(vision_processor):
    """An image in an answer is input: its 46 tokens were labels, trained to be predicted."""
    proc = vision_processor
    conv = [
        {"role": "user", "content": "<image>\nSpeed 3.5 m/s."},
        {"role": "assistant", "content": "<image> Speed 4 m/s."},
    ]
    out = proc(text=[conv], images=random_images([(40, 80), (50, 30)]), return_tensors="pt")
    is_image = out["input_ids"] == proc.image_token_id
    assert int(is_image.sum()) == 52 + 46
    assert (out["labels"][is_image] == -100).all()
    assert (out["labels"] != -100).sum() > 0  # the answer's text is still labelled


def test_processor_reads_a_4d_array_or_tensor_as_its_frames(vision_processor):
    """A clip as one (T, H, W, 3) array, or the batch's frames as one array / (N, C, H, W) tensor, counted as one
    image each (it was counted as one image: '2 images were given but the text holds 3 <image>')."""
    proc = vision_processor
    clip = np.stack(random_images([(40, 80), (40, 80)]))
    text = ["<image><image>\nSpeed 3.5 m/s.", "<image>\nSpeed 7 m/s."]
    expected = proc(text=text, images=[list(clip), [clip[0]]], padding=True, return_tensors="pt")
    stacked = np.concatenate([clip, clip[:1]])
    for images in ([clip, [clip[0]]], stacked, torch.from_numpy(stacked).permute(0, 3, 1, 2)):
        out = proc(text=text, images=images, padding=True, return_tensors="pt")
        for key in ("input_ids", "pixel_values", "image_sizes"):
            torch.testing.assert_close(out[key], expected[key], rtol=0, atol=0)


@pytest.mark.parametrize(
    "text, images, message",
    [
        ("<image><image> go", "one", r"1 images were given but the text holds 2 <image>"),
        ("<image> go", None, r"holds 1 <image> .* but images=None"),
        (
            ["<image> a", "<image> b"],
            [["one"], []],
            r"sample 1 has an empty clip \(0 frames\) but its text holds 1",
        ),
        (
            ["<image> a", "<image> b"],
            [["one", "one"], ["one"]],
            r"sample 0 has 2 images \(frames\) but its text holds 1",
        ),
        (["<image> a", "b"], [["one"]], r"1 per-sample lists \(clips\) but there are 2 samples"),
    ],
    ids=["too-few-placeholders", "no-images", "empty-clip", "clip-vs-placeholders", "clips-vs-samples"],
)
def test_processor_image_placeholder_mismatch_errors(vision_processor, text, images, message):
    image = random_images([(40, 80)])[0]

    def real(x):
        if x == "one":
            return image
        return [real(i) for i in x] if isinstance(x, list) else x

    with pytest.raises(ValueError, match=message):
        vision_processor(text=text, images=real(images))


def test_processor_refuses_truncation_inside_an_image(vision_processor):
    with pytest.raises(ValueError, match=r"holds 10 image tokens .* but its images need 52"):
        vision_processor(text="<image> go", images=random_images([(40, 80)]), truncation=True, max_length=11)


# -- demo helpers -----------------------------------------------------------------------------------------------


def test_build_clips_takes_the_last_frames_of_the_same_episode(tmp_path):
    from drivecode_hf.vision_demo import build_clips

    def sample(episode, step):
        return {
            "id": f"e{episode}t{step}",
            "scenario": "highway",
            "episode": episode,
            "step": step,
            "split": "train",
            "images": [f"images/e{episode}t{step}.png"],
            "conversations": [
                {"from": "human", "value": "<image>\nSpeed 3 m/s."},
                {"from": "gpt", "value": "ok"},
            ],
        }

    samples = [sample(0, 0), sample(0, 1), sample(0, 2), sample(1, 0), sample(1, 1)]
    clips = build_clips(samples, tmp_path, clip_frames=2)
    assert [c["id"] for c in clips] == ["e0t1", "e0t2", "e1t1"]
    assert clips[1]["clip"] == [str(tmp_path / "images/e0t1.png"), str(tmp_path / "images/e0t2.png")]
    assert clips[0]["conversations"][0]["value"] == "<image><image>\nSpeed 3 m/s."
    with pytest.raises(ValueError, match="clip_frames must be >= 1"):
        build_clips(samples, tmp_path, clip_frames=0)


def test_the_control_takes_frames_of_another_episode():
    # The test clips are consecutive steps of one episode: the next clip's frames (the control before) shared a frame
    # with the clip's own and differed by half a second.
    from drivecode_hf.vision_demo import other_clip

    clips = [{"scenario": "highway", "episode": e, "step": t} for e in (3, 4) for t in range(3)]
    picks = [other_clip(clips, i) for i in range(len(clips))]
    assert all(clips[j]["episode"] != clips[i]["episode"] for i, j in enumerate(picks))
    assert picks == [3, 4, 5, 0, 1, 2]  # half the list away
    one_episode = clips[:3]
    assert [other_clip(one_episode, i) for i in range(3)] == [1, 2, 0]  # no other episode: half the list away


def test_hide_neighbours_drops_only_the_other_vehicles_numbers():
    from drivecode_hf.vision_demo import hide_neighbours

    prompt = (
        "<image>\nLane 3 of 3, limit 30 m/s. Speed history: 23.71, 22.53 m/s. Acceleration: -0.64 m/s^2. "
        "2 vehicles nearby: left lane (38.7, -4.0) m, -1.9 m/s; same lane (67.4, 0.0) m, -1.8 m/s. Predict speed."
    )
    assert hide_neighbours(prompt) == (
        "<image>\nLane 3 of 3, limit 30 m/s. Speed history: 23.71, 22.53 m/s. Acceleration: -0.64 m/s^2. Predict speed."
    )
    with pytest.raises(ValueError, match="cannot find the nearby-vehicles sentence"):
        hide_neighbours("no such sentence")


def test_collator_pads_tiles_and_keeps_frame_order(vision_processor):
    # The shared collator (Trainer, vision demo) batches clips: frames in sample order, tiles zero-padded.
    from drivecode_hf.models.drivecode.collator_drivecode import DriveCodeDataCollator

    features = []
    for sizes in ([(150, 600), (150, 600)], [(64, 64)]):
        text = "<image>" * len(sizes) + " Speed 3 m/s."
        out = vision_processor(text=text, images=random_images(sizes), return_tensors="pt")
        feature = {k: v[0] for k, v in out.items() if k not in ("pixel_values", "image_sizes")}
        feature["pixel_values"], feature["image_sizes"] = out["pixel_values"], out["image_sizes"]
        features.append(feature)
    batch = DriveCodeDataCollator(pad_token_id=vision_processor.tokenizer.pad_token_id)(features)
    assert batch["pixel_values"].shape[:2] == (3, 5)  # 150x600 -> 1x3 tiles + global; 64x64 -> 2x2 + global
    assert batch["image_sizes"].tolist() == [[150, 600], [150, 600], [64, 64]]
    torch.testing.assert_close(batch["pixel_values"][2], features[1]["pixel_values"][0])
    # The same features as lists (the processor without return_tensors, a `datasets.map` column) batch alike.
    as_lists = [{k: v.tolist() for k, v in feature.items()} for feature in features]
    from_lists = DriveCodeDataCollator(pad_token_id=vision_processor.tokenizer.pad_token_id)(as_lists)
    for key, value in batch.items():
        torch.testing.assert_close(from_lists[key], value, equal_nan=True)


@pytest.mark.slow
def test_vision_demo_tiny_runs_end_to_end(tmp_path):
    from drivecode_hf.vision_demo import run_vision_demo

    results = run_vision_demo(tmp_path, tiny=True)
    assert results["train"]["final_loss"] < results["train"]["first_loss"]

    def not_json(constant):  # NaN / Infinity: Python writes them, standard JSON has none
        raise AssertionError(f"results.json holds {constant}")

    json.loads((tmp_path / "results.json").read_text(), parse_constant=not_json)
    assert results["image_tokens_per_clip"] == 2 * image_processor().num_image_tokens(150, 600)
    assert (tmp_path / "checkpoint" / "vision_drivecode.py").exists()
    # The whole folder, as the text demo's: the pipeline loads it (it had been model + processor only).
    from transformers import pipeline

    from drivecode_hf.models.drivecode.pipeline_drivecode import check_drivecode_folder

    assert check_drivecode_folder(tmp_path / "checkpoint") == []
    driver = pipeline(model=str(tmp_path / "checkpoint"), trust_remote_code=True)
    assert type(driver).__name__ == "DriveCodePipeline"


# -- pipeline ---------------------------------------------------------------------------------------------------


def _vision_model_for(proc) -> DriveCodeForCausalLM:
    tok = proc.tokenizer
    torch.manual_seed(0)
    config = DriveCodeConfig(
        text_config=dict(
            TINY_TEXT_CONFIGS["llama"],
            vocab_size=len(tok),
            pad_token_id=tok.pad_token_id,
            bos_token_id=tok.bos_token_id,
            eos_token_id=tok.eos_token_id,
        ),
        number_token_id=proc.number_token_id,
        vision_config=dict(TINY_SIGLIP),
        image_token_id=proc.image_token_id,
    )
    model = DriveCodeForCausalLM(config).eval()
    model.generation_config.pad_token_id = tok.pad_token_id
    return model


def test_pipeline_accepts_images_and_batches_clips_like_one_by_one(vision_processor):
    from transformers import pipeline

    model = _vision_model_for(vision_processor)
    pipe = pipeline("drivecode", model=model, processor=vision_processor)
    frames = random_images([(150, 600), (150, 600), (40, 80)])
    inputs = [
        {"text": "<image><image>\nThe ego drives at 12.5 m/s.", "images": frames[:2]},
        {"text": [{"role": "user", "content": "<image>\nSpeed 7 m/s."}], "images": frames[2:]},
    ]
    singles = [pipe(x, max_new_tokens=5, do_sample=False) for x in inputs]
    batched = pipe(inputs, batch_size=2, max_new_tokens=5, do_sample=False)
    assert [r["generated_text"] for r in batched] == [r["generated_text"] for r in singles]
    with pytest.raises(ValueError, match="1 images were given but the text holds 2 <image>"):
        pipe({"text": "<image><image>\nSpeed 3 m/s.", "images": frames[:1]}, max_new_tokens=2)
    # Images go with their input: a call keyword or an 'image' key would be dropped or reach `generate`.
    with pytest.raises(ValueError, match=r"images go with their input, not as `images=`"):
        pipe("<image>\nSpeed 3 m/s.", images=frames[:1], max_new_tokens=2)
    with pytest.raises(ValueError, match=r"takes 'text' and 'images', got \['image'\] as well"):
        pipe({"text": "Speed 3 m/s.", "image": frames[0]}, max_new_tokens=2)


def test_package_imports_without_pillow():
    """pillow is the optional `vision` extra: text-only users must be able to import drivecode_hf without it."""
    import subprocess
    import sys

    code = """
import sys
class _NoPIL:
    def find_spec(self, name, path=None, target=None):
        if name == "PIL" or name.startswith("PIL."):
            raise ModuleNotFoundError(name)
sys.meta_path.insert(0, _NoPIL())
import drivecode_hf
from drivecode_hf.models.drivecode.image_processing_drivecode import anyres_num_image_tokens, default_grid_pinpoints
assert anyres_num_image_tokens((150, 600), default_grid_pinpoints(32), 32, 8) == 68
try:
    drivecode_hf.DriveCodeImageProcessor(size=32)
except ImportError as err:
    print("refused:", err)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "refused: DriveCodeImageProcessor needs pillow" in result.stdout


def test_num_return_sequences_keeps_each_rows_frames(model):
    """`generate` repeats every input along dim 0; images (several per row) must be regrouped per row first."""
    processor, samples = _batch_samples()  # row 0: a 2-frame clip, row 1: one image
    input_ids, values, mask = _left_pad([(ids, vals) for ids, vals, _ in samples])
    pix = processor([im for *_, images in samples for im in images], return_tensors="pt")
    expanded_ids, kwargs = model._expand_inputs_for_generation(
        expand_size=2, input_ids=input_ids, attention_mask=mask, number_values=values, **pix
    )
    assert kwargs["image_sizes"].tolist() == [[40, 80], [50, 30], [40, 80], [50, 30], [64, 64], [64, 64]]
    position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
    with torch.no_grad():
        reference = model(
            input_ids=input_ids, attention_mask=mask, number_values=values, position_ids=position_ids, **pix
        ).logits
        expanded = model(
            input_ids=expanded_ids, position_ids=position_ids.repeat_interleave(2, 0), **kwargs
        ).logits
    torch.testing.assert_close(expanded, reference.repeat_interleave(2, 0))
    torch.manual_seed(0)
    out = _generate_sampled(model, input_ids, mask, values, pix)
    assert out.shape == (4, input_ids.shape[1] + 3)


def _generate_sampled(model, input_ids, mask, values, pix):
    return model.generate(
        input_ids=input_ids,
        attention_mask=mask,
        number_values=values,
        **pix,
        do_sample=True,
        num_return_sequences=2,
        max_new_tokens=3,
        pad_token_id=0,
    )


@pytest.mark.slow
def test_bench_vision_tiny_runs(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_vision.py"
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [sys.executable, str(script), "--tiny", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| frames | tiles | image tokens |" in result.stdout
    rows = json.loads(out.read_text())["rows"]
    assert [r["frames"] for r in rows] == [0, 1, 2, 4, 8]
    assert [r["image_tokens"] for r in rows] == [0, 68, 136, 272, 544]


def test_an_opt_base_with_narrower_embeddings_gets_image_features_of_their_width(tmp_path):
    # OPT-350m's embeddings (word_embed_proj_dim 512) are narrower than its layers (hidden_size 1024): the multimodal
    # projector and the newline were hidden_size wide, and `masked_scatter` silently took the first elements of the
    # features (each <image> position got part of a feature vector, the positions shifted). Now they are the
    # embeddings' width, and features of another width are refused by name.
    from _helpers_processor import driving_tokenizer
    from transformers import OPTConfig, OPTForCausalLM

    from drivecode_hf.models.drivecode.vision_drivecode import scatter_image_features
    from drivecode_hf.wrapping_vision import wrap_pretrained_vision_lm

    tokenizer = driving_tokenizer()
    torch.manual_seed(0)
    config = OPTConfig(vocab_size=len(tokenizer), hidden_size=32, word_embed_proj_dim=16, ffn_dim=64,
                       num_hidden_layers=1, num_attention_heads=4, max_position_embeddings=128, pad_token_id=0)  # fmt: skip
    OPTForCausalLM(config).save_pretrained(tmp_path / "lm")
    tokenizer.save_pretrained(tmp_path / "lm")
    _save_tiny_siglip(tmp_path / "siglip")
    model, processor = wrap_pretrained_vision_lm(tmp_path / "lm", tmp_path / "siglip")
    model.eval()
    assert (
        model.vision.multi_modal_projector.linear_2.out_features == model.vision.image_newline.shape[0] == 16
    )
    pix = processor.image_processor(random_images([(40, 80)]), return_tensors="pt")
    ids = torch.tensor([[20] + [model.config.image_token_id] * 52 + [21]])
    with torch.no_grad():
        features = model.vision(pix["pixel_values"], pix.get("image_sizes"))
        embeds = model.embed_inputs(ids, pixel_values=pix["pixel_values"], image_sizes=pix.get("image_sizes"))
        out = model(input_ids=ids, **pix)
    torch.testing.assert_close(embeds[0, 1:-1], features[0], rtol=0, atol=0)
    assert out.logits.shape == (1, 54, model.get_input_embeddings().num_embeddings)
    with pytest.raises(ValueError, match="the image features are 32 wide but the LM's embeddings 16"):
        scatter_image_features(ids, embeds, [torch.zeros(52, 32)], model.config.image_token_id)
