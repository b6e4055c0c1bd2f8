"""`drivecode demo --vision`: a small DriveCode vision arm trained on rendered highway-env clips, on a CPU.

Renders rule-based driving (`generate_dataset(..., render=True)`, `SDL_VIDEODRIVER=offscreen`), turns each
sample into a clip of the last `clip_frames` frames of its episode (one `<image>` per frame), trains a
from-scratch DriveCode model with a tiny random SigLIP tower (AnyRes tiles + global view, 2-layer projector,
learned newline) with the text arms' recipe (`train_arm`: the HF `Trainer` and `DriveCodeDataCollator`) and
evaluates it on the held-out episodes: parsed-answer metrics from greedy generation with number feedback, and
the test loss with the right frames against the same clips with the frames of another episode's clip (does the
model read the pictures?). Writes `results.json` and `checkpoint/` (model, processor and pipeline, loadable with
`trust_remote_code=True`, also as `pipeline(model=...)`).

    from drivecode_hf.vision_demo import run_vision_demo
    run_vision_demo("vision_demo_output", tiny=True)    # smoke run, ~1 min on 2 cores
    run_vision_demo("vision_demo_output", tiny=False)   # 8 episodes, 231 train clips, 400 steps: ~4-9 min

Measured (tiny=False, shared 2-core CPU, 2026-12-25): train loss 8.16 -> 0.117 in 239 s, 32/32 held-out answers
parse, speed RMSE 0.53 m/s, steering RMSE 1.67 deg, waypoint L2 0.77 m, and the same test loss (0.8398) with each
clip's own frames as with another episode's: the prompt already carries every kinematic number, so this arm
learns to ignore the pictures; with `hide_neighbours=True` too (32x32 tiles leave a car ~5x2 pixels; measured
with the earlier recipe, docs/vision.md). It shows
the vision path trains end to end, not that vision helps at this size.

Owns orchestration only: data, processor, model and metrics live elsewhere.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .atomic_file import write_text_atomic
from .training.experiment import ModelSize

IMAGE_TOKEN = "<image>"


@dataclass
class VisionDemoSettings:
    """Everything the vision demo does (saved into `results.json`)."""

    n_episodes: int = 8
    steps_per_episode: int = 40
    scenarios: tuple[str, ...] = ("highway", "merge")
    seed: int = 0
    test_fraction: float = 0.25
    clip_frames: int = 2
    vocab_size: int = 600
    size: ModelSize = field(default_factory=ModelSize)  # the text demo's Llama: hidden 128, 4 layers
    vision: dict = field(
        default_factory=lambda: dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
        )
    )
    max_steps: int = 400
    batch_size: int = 8
    learning_rate: float = 2e-3
    max_eval_samples: int = 32
    max_new_tokens: int = 160
    # Drop the nearby vehicles' positions and speeds from the prompt, so that only the frames show them.
    hide_neighbours: bool = False

    @classmethod
    def tiny(cls) -> VisionDemoSettings:
        """A smoke run: 3 short episodes, 2-frame clips, a 2-layer LM and a 1-layer tower, a dozen steps."""
        return cls(
            n_episodes=3,
            steps_per_episode=8,
            scenarios=("highway",),
            clip_frames=2,
            vocab_size=400,
            size=ModelSize(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64),
            vision=dict(
                hidden_size=16,
                intermediate_size=32,
                num_hidden_layers=1,
                num_attention_heads=2,
                image_size=32,
                patch_size=8,
            ),
            max_steps=12,
            batch_size=4,
            learning_rate=3e-3,
            max_eval_samples=4,
            max_new_tokens=120,
        )


_NEIGHBOURS = re.compile(r"(m/s\^2\.) .*? (Predict )")


def hide_neighbours(prompt: str) -> str:
    """The prompt without its "N vehicles nearby: ..." sentence (positions and speeds of the other cars)."""
    out, n = _NEIGHBOURS.subn(r"\1 \2", prompt, count=1)
    if n != 1:
        raise ValueError(f"hide_neighbours: cannot find the nearby-vehicles sentence in {prompt!r}.")
    return out


def build_clips(
    samples: Sequence[dict], data_dir: str | Path, clip_frames: int, hide_neighbour_numbers: bool = False
) -> list[dict]:
    """Samples whose episode has `clip_frames` frames up to their step, with those frames and one `<image>` each.

    The rendered sample's prompt starts with a single `<image>`; it becomes `clip_frames` placeholders, oldest
    frame first. Returns copies with `clip` (absolute frame paths). With `hide_neighbour_numbers`, the other
    vehicles' positions and speeds are removed from the prompt (only the frames show them).
    """
    if clip_frames < 1:
        raise ValueError(f"build_clips: clip_frames must be >= 1, got {clip_frames}.")
    data_dir = Path(data_dir)
    by_step = {(s["scenario"], s["episode"], s["step"]): s for s in samples}
    clips = []
    for sample in samples:
        if not sample.get("images"):
            raise ValueError(
                f"build_clips: sample {sample.get('id')!r} has no rendered frame (use render=True)."
            )
        history = [
            by_step.get((sample["scenario"], sample["episode"], sample["step"] - k))
            for k in range(clip_frames)
        ]
        if any(h is None for h in history):
            continue
        frames = [str(data_dir / h["images"][0]) for h in reversed(history)]
        human, *rest = sample["conversations"]
        prompt = human["value"]
        if not prompt.startswith(IMAGE_TOKEN):
            raise ValueError(
                f"build_clips: sample {sample['id']!r}'s prompt does not start with {IMAGE_TOKEN}."
            )
        prompt = IMAGE_TOKEN * clip_frames + prompt[len(IMAGE_TOKEN) :]
        if hide_neighbour_numbers:
            prompt = hide_neighbours(prompt)
        clips.append({**sample, "conversations": [{**human, "value": prompt}, *rest], "clip": frames})
    return clips


def load_frames(paths: Sequence[str]) -> list[np.ndarray]:
    from PIL import Image

    return [np.asarray(Image.open(p).convert("RGB")) for p in paths]


def _encode(processor, clip: dict, frames: list[np.ndarray] | None = None, prompt_only: bool = False) -> dict:
    """One clip as a feature for `DriveCodeDataCollator`: 1-D text tensors, `pixel_values` `(frames, tiles, C, H, W)`."""
    frames = load_frames(clip["clip"]) if frames is None else frames
    if prompt_only:
        out = processor(
            text=[clip["conversations"][:1]], images=[frames], add_generation_prompt=True, return_tensors="pt"
        )
    else:
        out = processor(
            text=[clip["conversations"]], images=[frames], return_labels=True, return_tensors="pt"
        )
    feature = {k: v[0] for k, v in out.items() if k not in ("pixel_values", "image_sizes")}
    feature["pixel_values"], feature["image_sizes"] = out["pixel_values"], out["image_sizes"]
    return feature


def _render_clips(
    settings: VisionDemoSettings, data_dir: Path, progress: bool
) -> tuple[list[dict], list[dict]]:
    """Rendered rule-based driving as (train clips, at most `max_eval_samples` test clips)."""
    from .data import generate_dataset

    samples = generate_dataset(
        data_dir,
        n_episodes=settings.n_episodes,
        steps_per_episode=settings.steps_per_episode,
        scenarios=settings.scenarios,
        seed=settings.seed,
        test_fraction=settings.test_fraction,
        render=True,
        progress=progress,
    )
    clips = build_clips(samples, data_dir, settings.clip_frames, settings.hide_neighbours)
    train = [c for c in clips if c["split"] == "train"]
    test = [c for c in clips if c["split"] == "test"][: settings.max_eval_samples]
    if not train or not test:
        raise ValueError(  # (the settings' mistake: one line from `drivecode demo --vision`, not a traceback)
            f"vision demo: {settings.n_episodes} episodes (--episodes) gave {len(train)} train and {len(test)} test "
            "clips; use more episodes (every scenario needs two or more for a test split)"
        )
    return train, test


def _build_vision_arm(settings: VisionDemoSettings, train: Sequence[dict]) -> tuple[Any, Any]:
    """The processor (z-score statistics of the train clips) and a from-scratch model with a SigLIP tower."""
    from .models.drivecode.image_processing_drivecode import DriveCodeImageProcessor
    from .models.drivecode.processing_drivecode import DriveCodeProcessor
    from .training.experiment import build_model, conversation_texts
    from .training.tokenizer import train_driving_tokenizer

    tokenizer = train_driving_tokenizer(
        conversation_texts(train), vocab_size=settings.vocab_size, extra_special_tokens=[IMAGE_TOKEN]
    )
    vision = settings.vision
    image_processor = DriveCodeImageProcessor(size=vision["image_size"], patch_size=vision["patch_size"])
    processor = DriveCodeProcessor(
        tokenizer=tokenizer, image_processor=image_processor, number_config={"normalization": "zscore"}
    )
    processor.fit_normalization([c["conversations"] for c in train])
    model = build_model(
        processor,
        "drivecode",
        settings.size,
        seed=settings.seed,
        vision_config=dict(model_type="siglip_vision_model", **vision),
        image_token_id=processor.image_token_id,
    )
    return processor, model


def _train(
    model, processor, features: list[dict], settings: VisionDemoSettings, run_dir: Path
) -> list[float]:
    """The text arms' recipe (`train_arm`: HF `Trainer`, AdamW, cosine, warmup, clipping); the loss of every step."""
    from .training.experiment import LossPrinter, TrainSettings, train_arm

    train_settings = TrainSettings(
        max_steps=settings.max_steps,
        batch_size=settings.batch_size,
        learning_rate=settings.learning_rate,
        seed=settings.seed,
        logging_steps=1,  # every step's loss: `first_loss` is the untrained model's
    )
    every = max(1, settings.max_steps // 5)
    log = train_arm(
        model,
        processor,
        features,
        train_settings,
        run_dir,
        progress=False,
        callbacks=[LossPrinter(every=every)],
    )
    return [float(entry["loss"]) for entry in log if "loss" in entry]


def other_clip(clips: Sequence[dict], index: int) -> int:
    """The clip whose frames stand in for clip `index`'s in the control: the first, from half the list away on
    (cycling), of another episode (scenario and episode differ); without one, the clip half the list away.

    Not the next clip: test clips are consecutive steps of one episode, whose 2-frame clips share a frame and differ
    by half a second."""
    n = len(clips)
    own = (clips[index].get("scenario"), clips[index].get("episode"))
    order = [(index + n // 2 + k) % n for k in range(n)]
    return next(
        (j for j in order if (clips[j].get("scenario"), clips[j].get("episode")) != own),
        (index + n // 2) % n,
    )


def _test_losses(model, processor, test: Sequence[dict], collate) -> tuple[float, float]:
    """Mean test loss with each clip's own frames, and with every clip's frames taken from a clip of another
    episode (`other_clip`)."""
    right = [_encode(processor, c) for c in test]
    wrong = [
        _encode(processor, c, load_frames(test[other_clip(test, i)]["clip"])) for i, c in enumerate(test)
    ]
    return tuple(float(np.mean([float(model(**collate([f])).loss) for f in fs])) for fs in (right, wrong))


def _answer(model, processor, test: Sequence[dict], collate, max_new_tokens: int) -> list[str]:
    """Greedy answers with number feedback, one clip at a time, decoded with the numbers written back."""
    texts = []
    for clip in test:
        inputs = collate([_encode(processor, clip, prompt_only=True)])
        inputs.pop("labels", None)
        inputs.pop("number_pair_ids", None)
        generated = model.generate(
            **inputs, max_new_tokens=max_new_tokens, do_sample=False, return_dict_in_generate=True
        )
        length = inputs["input_ids"].shape[1]
        texts.append(
            processor.decode(
                generated.sequences[0, length:],
                number_values=generated.number_values[0, length:],
                skip_special_tokens=True,
            ).strip()
        )
    return texts


def run_vision_demo(
    output_dir: str | os.PathLike,
    tiny: bool = True,
    settings: VisionDemoSettings | None = None,
    progress: bool = False,
    overwrite: bool = False,
    **overrides: Any,
) -> dict:
    r"""
    Trains and evaluates a small DriveCode vision arm on rendered highway-env clips.

    Args:
        output_dir (`str` or `os.PathLike`): where `results.json`, `checkpoint/` and `work/` (data, trainer run) go.
        tiny (`bool`, *optional*, defaults to `True`): the smoke-run settings ([`VisionDemoSettings.tiny`]).
        settings (`VisionDemoSettings`, *optional*): overrides `tiny`.
        progress (`bool`, *optional*, defaults to `False`): progress bars while generating data.
        overwrite (`bool`, *optional*, defaults to `False`): write into `output_dir` even if it holds other files
            or the results of an earlier demo (replacing them); without it, such a folder is refused
            (`FileExistsError`) before anything is written, as `drivecode demo --vision` refuses it.
        overrides: `VisionDemoSettings` fields to replace (`max_steps`, `n_episodes`, `seed`, ...; `None` ignored),
            e.g. from the CLI's `--steps` / `--episodes` / `--seed`.

    Returns:
        `dict`: the results written to `results.json`.
    """
    import torch

    from .cli import _is_demo_output, check_demo_rerun
    from .data.dataset_io import check_output_dir
    from .evaluation.answers import parse_answers
    from .evaluation.metrics import evaluate_predictions
    from .models.drivecode.collator_drivecode import DriveCodeDataCollator
    from .models.drivecode.pipeline_drivecode import save_drivecode_folder

    torch.set_num_threads(1)
    settings = settings or (VisionDemoSettings.tiny() if tiny else VisionDemoSettings())
    settings = replace(settings, **{k: v for k, v in overrides.items() if v is not None})
    # (the CLI checked already; a Python caller had replaced an earlier run's results and checkpoint unasked)
    check_output_dir(
        output_dir, overwrite=overwrite, owned=_is_demo_output, what="output_dir", flag="overwrite=True"
    )
    check_demo_rerun(output_dir, resume=False, overwrite=overwrite, flags=("", "overwrite=True"), vision=True)
    out = Path(output_dir)
    data_dir = out / "work" / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    print(f"[1/4] rendering {settings.n_episodes} episodes x {settings.steps_per_episode} steps", flush=True)
    train, test = _render_clips(settings, data_dir, progress)
    data_seconds = time.perf_counter() - t0

    print(
        f"[2/4] building the vision arm ({len(train)} train clips of {settings.clip_frames} frames)",
        flush=True,
    )
    processor, model = _build_vision_arm(settings, train)
    collate = DriveCodeDataCollator(pad_token_id=processor.tokenizer.pad_token_id)
    features = [_encode(processor, c) for c in train]

    print(f"[3/4] training {settings.max_steps} steps, batch {settings.batch_size}", flush=True)
    start = time.perf_counter()
    losses = _train(model, processor, features, settings, out / "work" / "run")
    train_seconds = time.perf_counter() - start

    print(f"[4/4] evaluating on {len(test)} held-out clips", flush=True)
    with torch.no_grad():
        right, wrong = _test_losses(model, processor, test, collate)
        gen_start = time.perf_counter()
        texts = _answer(model, processor, test, collate, settings.max_new_tokens)
        generation_seconds = time.perf_counter() - gen_start
    metrics = evaluate_predictions(
        parse_answers(texts), [c["targets"] for c in test], n_boot=200, seed=settings.seed
    )

    checkpoint = out / "checkpoint"
    # (the whole folder, as the text demo's: `pipeline(model=checkpoint, trust_remote_code=True)` loads it; with
    # `save_pretrained` alone it had no pipeline code, "cannot infer task")
    save_drivecode_folder(model, processor, checkpoint)
    results = {
        "settings": {**asdict(settings), "size": asdict(settings.size)},
        "data": {"n_train_clips": len(train), "n_eval_clips": len(test), "clip_frames": settings.clip_frames},
        "image_tokens_per_clip": int(
            (_encode(processor, test[0])["input_ids"] == processor.image_token_id).sum()
        ),
        "parameters": {
            "total": sum(p.numel() for p in model.parameters()),
            "vision": sum(p.numel() for p in model.vision.parameters()),
        },
        "train": {"first_loss": losses[0], "final_loss": losses[-1], "seconds": train_seconds},
        "test_loss": {"right_frames": right, "frames_of_other_clips": wrong},
        "metrics": {k: v for k, v in metrics.items() if isinstance(v, (int, float, str)) or v is None},
        "ms_per_answer": 1000 * generation_seconds / len(test),
        "examples": texts[:2],
        "reference_answers": [c["conversations"][1]["value"] for c in test[:2]],
        "timing": {"data_seconds": data_seconds, "total_seconds": time.perf_counter() - t0},
    }
    from .evaluation.report import json_safe

    # NaN (a field no answer parsed) as null: standard JSON, as the text demo writes it.
    write_text_atomic(out / "results.json", json.dumps(json_safe(results), indent=2, default=float))
    print(
        f"vision arm: train loss {losses[0]:.3f} -> {losses[-1]:.3f}; test loss {right:.3f} with its frames, "
        f"{wrong:.3f} with other clips' frames; parsed {metrics.get('n_evaluated')}/{metrics.get('n')}, "
        f"speed RMSE {metrics.get('speed_rmse')}; wrote {out / 'results.json'} and {checkpoint} in "
        f"{results['timing']['total_seconds']:.0f} s",
        flush=True,
    )
    return results


__all__ = ["VisionDemoSettings", "build_clips", "load_frames", "run_vision_demo"]
