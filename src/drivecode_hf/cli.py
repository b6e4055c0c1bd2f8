"""The `drivecode` command: `data`, `train`, `eval`, `demo` (and `drive` for closed-loop driving).

Every sub-command prints what it does and shows progress bars on long work. `drivecode train` runs under
`torchrun` / `accelerate launch` unchanged (the HF `Trainer` picks the distributed set-up from the
environment).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path


def _offline_defaults() -> None:
    # Nothing here ever needs the Hub; without these a failed lookup costs ~48 s.
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _cmd_data(args: argparse.Namespace) -> int:
    from .data import generate_dataset

    samples = generate_dataset(
        args.output,
        n_episodes=args.episodes,
        steps_per_episode=args.steps,
        scenarios=tuple(args.scenarios),
        seed=args.seed,
        test_fraction=args.test_fraction,
        render=args.render,
    )
    n_test = sum(1 for s in samples if s["split"] == "test")
    print(f"wrote {len(samples) - n_test} train / {n_test} test samples to {args.output}")
    return 0


def _param_digest(model) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().float().numpy().tobytes())
    return digest.hexdigest()


def _cmd_train(args: argparse.Namespace) -> int:
    import torch
    from transformers import AutoTokenizer

    from .data import load_llava_json
    from .models.drivecode.pipeline_drivecode import save_drivecode_folder
    from .training.experiment import (
        ModelSize,
        TrainSettings,
        build_model,
        build_processor,
        build_tokenizer,
        encode_samples,
        train_arm,
    )

    torch.set_num_threads(args.threads)
    train = load_llava_json(Path(args.data) / "train.json")
    if args.base == "smollm2":
        from .training.smollm2 import load_smollm2
        from .wrapping import wrap_pretrained_lm

        language_model, tokenizer = load_smollm2()
        processor = build_processor(tokenizer, args.arm, train)
        model, _ = wrap_pretrained_lm(language_model, processor.tokenizer, number_mode=args.arm)
    else:
        tokenizer = (
            AutoTokenizer.from_pretrained(args.tokenizer)
            if args.tokenizer
            else build_tokenizer(train, args.vocab_size)
        )
        processor = build_processor(tokenizer, args.arm, train)
        size = ModelSize(hidden_size=args.hidden_size, num_hidden_layers=args.layers, num_attention_heads=args.heads,
                         intermediate_size=args.intermediate_size)  # fmt: skip
        model = build_model(processor, args.arm, size, seed=args.seed)
    features = encode_samples(processor, train)
    extra = {}
    if args.deepspeed:
        extra["deepspeed"] = args.deepspeed
    if args.activation_checkpointing:
        extra["activation_checkpointing"] = True
    settings = TrainSettings(max_steps=args.max_steps, batch_size=args.batch_size, learning_rate=args.lr,
                             warmup_ratio=args.warmup_ratio, seed=args.seed, bf16=args.bf16,
                             logging_steps=max(1, args.max_steps // 10), extra_args=extra)  # fmt: skip
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    initial_digest = _param_digest(model) if args.write_param_digest else None
    train_arm(model, processor, features, settings, Path(args.output) / "trainer", progress=True)
    if args.write_param_digest:  # used by the DDP test: replicas must end bit-identical
        Path(args.output).mkdir(parents=True, exist_ok=True)
        text = f"world_size={world} initial={initial_digest} final={_param_digest(model)}"
        (Path(args.output) / f"param_digest_rank{rank}.txt").write_text(text)
    if rank == 0:
        save_drivecode_folder(model, processor, args.output)
        print(f"saved the {args.arm} arm to {args.output}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .data import load_llava_json
    from .evaluation.answers import parse_answers
    from .evaluation.metrics import evaluate_predictions, text_metrics
    from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
    from .models.drivecode.processing_drivecode import DriveCodeProcessor
    from .training.experiment import generate_answers

    model = DriveCodeForCausalLM.from_pretrained(args.checkpoint)
    processor = DriveCodeProcessor.from_pretrained(args.checkpoint)
    samples = load_llava_json(Path(args.data) / f"{args.split}.json")[: args.max_samples]
    result = generate_answers(
        model, processor, samples, batch_size=args.batch_size, max_new_tokens=args.max_new_tokens
    )
    parsed = parse_answers(result.texts)
    targets = [s["targets"] for s in samples]
    metrics = evaluate_predictions(parsed, targets)
    metrics.update(
        text_metrics([p.justification or "" for p in parsed], [t["justification"] for t in targets])
    )
    metrics.update(result.summary())
    from .demo import json_safe

    metrics = json_safe(metrics)
    text = json.dumps(metrics, indent=2, allow_nan=False)
    if args.output:
        Path(args.output).write_text(text)
    keys = (
        "speed_rmse",
        "steer_rmse",
        "waypoint_l2",
        "heading_error",
        "parse_failures",
        "n",
        "mean_decode_steps",
    )
    print(json.dumps({k: metrics.get(k) for k in keys}, indent=2))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.vision:
        from .vision_demo import run_vision_demo

        output = args.output if args.output != "demo_output" else "vision_demo_output"
        run_vision_demo(
            output, tiny=args.tiny, max_steps=args.steps, n_episodes=args.episodes, seed=args.seed
        )
        return 0
    from .demo import DemoSettings, run_demo, with_overrides

    settings = DemoSettings.tiny() if args.tiny else DemoSettings()
    settings = with_overrides(settings, jobs=args.jobs, seed=args.seed, n_episodes=args.episodes)
    if args.steps is not None:
        from dataclasses import replace

        settings = replace(settings, train=replace(settings.train, max_steps=args.steps))
    run_demo(args.output, settings)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivecode", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("data", help="generate rule-based driving data with highway-env")
    p.add_argument("--output", required=True, help="folder for train.json, test.json, meta.json")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--steps", type=int, default=60, help="policy steps per episode (0.5 s each)")
    p.add_argument("--scenarios", nargs="+", default=["highway", "merge"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-fraction", type=float, default=0.2)
    p.add_argument("--render", action="store_true", help="also save camera-like frames (for the vision arm)")
    p.set_defaults(func=_cmd_data)

    p = sub.add_parser("train", help="train one arm with the HF Trainer (works under torchrun / accelerate)")
    p.add_argument("--data", required=True, help="a folder written by `drivecode data`")
    p.add_argument("--output", required=True)
    p.add_argument("--arm", default="drivecode", choices=["drivecode", "text", "xval", "variant", "variant2"])
    p.add_argument("--base", default="scratch", choices=["scratch", "smollm2"])
    p.add_argument("--tokenizer", default=None, help="tokenizer folder (default: train one on the data)")
    p.add_argument("--vocab-size", type=int, default=768)
    p.add_argument("--hidden-size", type=int, default=128)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--intermediate-size", type=int, default=384)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup-ratio", type=float, default=0.03)
    p.add_argument("--bf16", action="store_true", help="bf16 mixed precision (the number path stays fp32)")
    p.add_argument("--activation-checkpointing", action="store_true", help="gradient checkpointing in the LM")
    p.add_argument(
        "--deepspeed", default=None, help="a DeepSpeed config, e.g. examples/configs/deepspeed_zero2.json"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--write-param-digest", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint folder on a data split")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--max-new-tokens", type=int, default=200)
    p.add_argument("--output", default=None, help="write all metrics to this JSON file")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser(
        "demo", help="the paper's comparison end to end: data, 3 arms, tables, plot, checkpoint"
    )
    p.add_argument("--tiny", action="store_true", help="a < 2 min smoke run")
    p.add_argument(
        "--vision",
        action="store_true",
        help="instead: train a small vision arm (tiny SigLIP from scratch) on rendered highway-env clips",
    )
    p.add_argument("--output", default="demo_output")
    p.add_argument(
        "--jobs", type=int, default=None, help="arms trained in parallel processes (default: one per arm)"
    )
    p.add_argument("--steps", type=int, default=None, help="training steps per arm")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.set_defaults(func=_cmd_demo)

    from .driving.cli import add_drive_parser  # highway-env is imported only when `drive` runs

    add_drive_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    _offline_defaults()
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
