"""Vision prefill cost against the number of frames per clip (0, 1, 2, 4, 8), printed as a table.

    python benchmarks/bench_vision.py              # small SigLIP + small Llama, 150x600 highway-sized frames
    python benchmarks/bench_vision.py --tiny       # a smoke run (tiny configs, 1 repeat; a few seconds)
    python benchmarks/bench_vision.py --device cuda --preset siglip-so400m   # the paper's tower size, on a GPU

One sample = F frames, each one `<image>` expanded to its AnyRes features, then a short driving prompt with
numbers. "prefill" is one forward pass over the whole prompt (vision tower on every tile, projector, AnyRes
packing, scatter, LM) with `use_cache=True`, i.e. what `generate` does before its first token.

Time: one model, every frame count run once per round, `--repeats` rounds after a warm-up round (the machines
are noisy: interleaving makes noise hit every row alike); min and median, one torch thread on CPU. Memory: the peak
activation memory of one prefill per frame count: on CUDA `torch.cuda.max_memory_allocated` above what was
allocated before it; on CPU the peak bytes of live tensors created during the forward (tracked exactly with a
`TorchDispatchMode`; weights and inputs not counted).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from _args import check_device, non_negative_int, positive_int  # noqa: E402  (benchmarks/_args.py, after the environment)

PRESETS = {
    # (vision config, text config)
    "tiny": (
        dict(
            hidden_size=16,
            intermediate_size=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
        ),
        dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
        ),
    ),
    "small": (
        dict(
            hidden_size=128,
            intermediate_size=512,
            num_hidden_layers=4,
            num_attention_heads=4,
            image_size=64,
            patch_size=8,
        ),
        dict(
            hidden_size=256,
            intermediate_size=768,
            num_hidden_layers=4,
            num_attention_heads=4,
            num_key_value_heads=4,
        ),
    ),
    # SigLIP-so400m-patch14-384 tower shape (random weights) + a SmolLM2-135M-shaped LM.
    "siglip-so400m": (
        dict(
            hidden_size=1152,
            intermediate_size=4304,
            num_hidden_layers=27,
            num_attention_heads=16,
            image_size=384,
            patch_size=14,
        ),
        dict(
            hidden_size=576,
            intermediate_size=1536,
            num_hidden_layers=30,
            num_attention_heads=9,
            num_key_value_heads=3,
        ),
    ),
}
FRAME_COUNTS = (0, 1, 2, 4, 8)  # 0: the same text prompt without images (the text-only path)
NUMBER_TOKEN_ID, IMAGE_TOKEN_ID, VOCAB = 999, 998, 1000


def default_pinpoints(tile: int) -> list[list[int]]:
    from drivecode_hf.models.drivecode.image_processing_drivecode import default_grid_pinpoints

    return default_grid_pinpoints(tile)


def _build(preset: str, device: str):
    import torch

    from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM
    from drivecode_hf.models.drivecode.image_processing_drivecode import DriveCodeImageProcessor

    vision, text = PRESETS[preset]
    config = DriveCodeConfig(
        text_config=dict(model_type="llama", vocab_size=VOCAB, max_position_embeddings=32768, **text),
        vision_config=dict(model_type="siglip_vision_model", **vision),
        number_token_id=NUMBER_TOKEN_ID,
        image_token_id=IMAGE_TOKEN_ID,
    )
    torch.manual_seed(0)
    dtype = torch.bfloat16 if _is_cuda(device) else torch.float32
    model = DriveCodeForCausalLM(config).to(device=device, dtype=dtype).eval()
    processor = DriveCodeImageProcessor(size=vision["image_size"], patch_size=vision["patch_size"])
    return model, processor, dtype


def _inputs(model, processor, dtype, frames: int, frame_hw: tuple[int, int], device: str) -> dict:
    """One sample: `frames` x `<image>` (expanded) + ~40 prompt tokens with 12 numbers."""
    import numpy as np
    import torch

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (*frame_hw, 3), dtype=np.uint8) for _ in range(frames)]
    n_image = sum(processor.num_image_tokens(*frame_hw) for _ in range(frames))
    text_ids = [5, 6, NUMBER_TOKEN_ID, 7, 8, NUMBER_TOKEN_ID, 9] * 6
    ids = torch.tensor([[1] + [IMAGE_TOKEN_ID] * n_image + text_ids], device=device)
    values = torch.full(ids.shape, float("nan"), device=device)
    values[ids == NUMBER_TOKEN_ID] = 1.5
    inputs = {"input_ids": ids, "number_values": values, "use_cache": True}
    if frames:  # 0 frames: the text-only path, no pixel_values at all
        pix = processor(images, return_tensors="pt")
        inputs["pixel_values"] = pix["pixel_values"].to(device=device, dtype=dtype)
        inputs["image_sizes"] = pix["image_sizes"].to(device)
    return inputs


def _time_all(preset: str, frame_counts, frame_hw, repeats: int, device: str):
    """Prefill seconds per frame count, interleaved round by round on one model (noise hits every row alike),
    then the peak activation memory of one prefill per frame count."""
    import torch

    torch.set_num_threads(1)
    model, processor, dtype = _build(preset, device)
    inputs = {f: _inputs(model, processor, dtype, f, frame_hw, device) for f in frame_counts}
    times: dict[int, list[float]] = {f: [] for f in frame_counts}
    cuda = _is_cuda(device)
    with torch.inference_mode():
        for round_ in range(repeats + 1):
            for f in frame_counts:
                if cuda:
                    torch.cuda.synchronize(device)
                start = time.perf_counter()
                out = model(**inputs[f])
                if cuda:
                    torch.cuda.synchronize(device)
                if round_:  # round 0 is the warm-up
                    times[f].append(time.perf_counter() - start)
                del out
    peaks = {f: _peak_memory_mib(model, inputs[f], device) for f in frame_counts}
    return times, peaks


class _PeakTensorMemory:
    """Peak bytes of the tensors created inside the block (activations; the weights and inputs made before it
    are not counted). A `TorchDispatchMode` sees every op's outputs; a storage counts until it is freed."""

    def __enter__(self):
        import weakref

        import torch
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils._pytree import tree_flatten

        tracker = self
        self.live = self.peak = 0
        self._seen: set[int] = set()

        def free(key: int, n: int) -> None:
            tracker._seen.discard(key)
            tracker.live -= n

        class _Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                out = func(*args, **(kwargs or {}))
                for t in tree_flatten(out)[0]:
                    if isinstance(t, torch.Tensor) and t.device.type != "meta":
                        storage = t.untyped_storage()
                        key, n = storage.data_ptr(), storage.nbytes()
                        if n and key not in tracker._seen:
                            tracker._seen.add(key)
                            tracker.live += n
                            tracker.peak = max(tracker.peak, tracker.live)
                            weakref.finalize(storage, free, key, n)
                return out

        self._mode = _Mode()
        self._mode.__enter__()
        return self

    def __exit__(self, *exc):
        self._mode.__exit__(*exc)


def _is_cuda(device: str) -> bool:
    """`cuda`, `cuda:1`, ...: the timings synchronise with that device, bf16 and the allocator's peak apply."""
    import torch

    return torch.device(device).type == "cuda"


def _peak_memory_mib(model, inputs: dict, device: str) -> float:
    """Peak activation memory of one prefill: CUDA allocator peak on GPU, live tensor bytes on CPU."""
    import torch

    with torch.inference_mode():
        if _is_cuda(device):
            torch.cuda.synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            del model(**inputs).logits
            torch.cuda.synchronize(device)
            return (torch.cuda.max_memory_allocated(device) - base) / 2**20
        with _PeakTensorMemory() as tracker:
            del model(**inputs).logits
        return tracker.peak / 2**20


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tiny", action="store_true", help="tiny configs, 1 repeat (smoke run)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=positive_int, default=None)
    parser.add_argument(
        "--frame-height", type=positive_int, default=150, help="highway-env renders 150x600 frames"
    )
    parser.add_argument("--frame-width", type=positive_int, default=600)
    parser.add_argument(
        "--frames",
        type=non_negative_int,
        nargs="+",
        default=list(FRAME_COUNTS),
        help="0 = the text-only prompt (no vision)",
    )
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    args = parser.parse_args(argv)
    check_device(parser, args.device)
    repeated = sorted({f for f in args.frames if args.frames.count(f) > 1})
    if repeated:
        # (one row per frame count: a repeated one would be timed twice into the same row)
        parser.error(f"--frames: {', '.join(map(str, repeated))} given more than once")
    preset = args.preset or ("tiny" if args.tiny else "small")
    repeats = args.repeats or (1 if args.tiny else 5)

    frame_hw = (args.frame_height, args.frame_width)
    times, peaks = _time_all(preset, args.frames, frame_hw, repeats, args.device)
    from drivecode_hf.models.drivecode.image_processing_drivecode import (
        anyres_num_image_tokens,
        anyres_num_tiles,
    )

    vision = PRESETS[preset][0]
    pins = default_pinpoints(vision["image_size"])
    rows = []
    for frames in args.frames:
        tokens = frames * anyres_num_image_tokens(frame_hw, pins, vision["image_size"], vision["patch_size"])
        rows.append(
            {
                "frames": frames,
                "tiles": frames * anyres_num_tiles(frame_hw, pins, vision["image_size"]),
                "image_tokens": tokens,
                "seq_len": 1 + tokens + 42,
                "prefill_ms_min": 1000 * min(times[frames]),
                "prefill_ms": 1000 * statistics.median(times[frames]),
                "peak_mib": peaks[frames],
            }
        )

    base = next((row for row in rows if row["frames"] == 1), rows[0])
    memory = "peak CUDA alloc MiB" if _is_cuda(args.device) else "peak activations MiB"
    print(
        f"\nvision prefill, preset={preset}, device={args.device}, frame {args.frame_height}x{args.frame_width}, "
        f"median of {repeats}"
    )
    header = (
        f"| frames | tiles | image tokens | seq len | prefill ms (min) | prefill ms (median) | x 1 frame (min) "
        f"| {memory} | x 1 frame |"
    )
    print(header)
    print("|" + "|".join("---" for _ in range(9)) + "|")
    for row in rows:
        print(
            f"| {row['frames']} | {row['tiles']} | {row['image_tokens']} | {row['seq_len']} | "
            f"{row['prefill_ms_min']:.1f} | {row['prefill_ms']:.1f} | "
            f"{row['prefill_ms_min'] / base['prefill_ms_min']:.2f} | {row['peak_mib']:.1f} | "
            f"{row['peak_mib'] / base['peak_mib'] if base['peak_mib'] > 0 else float('nan'):.2f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"preset": preset, "device": args.device, "repeats": repeats, "rows": rows}, f, indent=2
            )


if __name__ == "__main__":
    main()
