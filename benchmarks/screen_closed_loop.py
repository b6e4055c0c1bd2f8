"""Screen a change to the main job on closed-loop seeds that the evaluation never uses.

The main job and `bench_seeds.py` drive episodes whose env seeds start at 10000 (`DemoSettings.closed_loop_seed`).
Deciding a setting by looking at those episodes would tune on the evaluation. This script runs the same job with
the closed loop on seeds 30000+ (and, by default, only the `drivecode` arm), then prints every episode that did not
finish cleanly with where the ego left its lane:

    python benchmarks/screen_closed_loop.py --output /tmp/screen --seeds 3              # ~12 min on 2 CPU cores
    python benchmarks/screen_closed_loop.py --output /tmp/screen --arms drivecode text  # two arms
    python benchmarks/screen_closed_loop.py --output /tmp/screen --arms drivecode text --data-seed 1 \
        --drive-episodes 0                                                          # open loop, other data

Settings are the main job's (`DemoSettings()`), with the overrides given on the command line. The open-loop
metrics it prints come from the same held-out test split as the main job unless `--data-seed` moves the data
to other episodes: read them, do not tune on them.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")

SCREEN_SEED = 30_000


def failures(results_dir: Path) -> list[str]:
    """One line per arm episode of this run (its results.json's arms and training seeds: `work/arms/` keeps an
    earlier call's further seeds) that collided, left the road, stalled or fell back."""
    from drivecode_hf.demo import current_arm_runs

    arms = results_dir / "work" / "arms"
    names = current_arm_runs(results_dir)
    paths = sorted(arms.glob("*.json")) if names is None else [arms / f"{name}.json" for name in names]
    lines = []
    for path in paths:
        run = json.loads(path.read_text())
        for e in run.get("closed_loop_episodes") or []:
            if e["success"]:
                continue
            ys = [p[1] for p in e["trajectory"]]
            lines.append(
                f"{path.stem:16s} {e['scenario']:8s} seed {e['seed']}: {e['end_reason']:15s} DS {e['driving_score']:.2f}"
                f"  y start {ys[0]:6.2f} end {ys[-1]:6.2f} (min {min(ys):6.2f}, max {max(ys):6.2f}), "
                f"{e['steps']} steps, fallbacks {e['fallbacks']}"
            )
    return lines


def main() -> None:
    from drivecode_hf.demo import DemoSettings, run_demo, with_overrides

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--output", default="screen_out")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds (default 3)")
    parser.add_argument("--arms", nargs="+", default=["drivecode"])
    parser.add_argument(
        "--steps", type=int, default=None, help="training steps per arm (default: the main job's)"
    )
    parser.add_argument("--jobs", type=int, default=None)
    parser.add_argument(
        "--drive-episodes", type=int, default=None, help="per scenario and seed (0: no closed loop)"
    )
    parser.add_argument(
        "--data-seed",
        type=int,
        default=None,
        help="base seed of the data and the initialisation (default: the main job's, 0); another one screens "
        "the open-loop metrics on episodes the evaluation never sees",
    )
    parser.add_argument(
        "--extra-data",
        default=None,
        help="train rows of this data folder join the train split (`drivecode dagger`)",
    )
    parser.add_argument(
        "--normalization-transforms",
        nargs="+",
        default=None,
        metavar="GROUP=TRANSFORM",
        help="e.g. angle@steering=asinh: the z-scored arms map that statistics group through the transform "
        "(NumberTextConfig.normalization_transforms); `none`: plain z-scores (default: the main job's)",
    )
    parser.add_argument("--resume", action="store_true")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="write into --output even if it holds other files; without --resume: train the arm runs an earlier "
        "call finished there again (replacing them)",
    )
    parser.add_argument(
        "--reuse-other-code",
        action="store_true",
        help="with --resume: reuse arm runs that other code made (as `drivecode demo --reuse-other-code`)",
    )
    args = parser.parse_args()
    if args.reuse_other_code and not args.resume:
        parser.error("--reuse-other-code reuses saved arm runs: it needs --resume")

    overrides = {"train_seeds": args.seeds, "arms": tuple(args.arms), "closed_loop_seed": SCREEN_SEED}
    if args.steps is not None:
        overrides["train"] = replace(DemoSettings().train, max_steps=args.steps)
    if args.extra_data is not None:
        overrides["extra_train_data"] = str(Path(args.extra_data).resolve())
    if args.data_seed is not None:
        overrides["seed"] = args.data_seed
    if args.jobs is not None:
        overrides["jobs"] = args.jobs
    if args.drive_episodes is not None:
        overrides["closed_loop_episodes"] = args.drive_episodes
    if args.normalization_transforms == ["none"]:
        overrides["normalization_transforms"] = {}
    elif args.normalization_transforms:
        pairs = [item.partition("=") for item in args.normalization_transforms]
        if any(not group or not transform for group, _, transform in pairs):
            parser.error(
                f"--normalization-transforms: expected GROUP=TRANSFORM, got {args.normalization_transforms}"
            )
        overrides["normalization_transforms"] = {group: transform for group, _, transform in pairs}
    settings = with_overrides(DemoSettings(), **overrides)
    run_demo(
        args.output,
        settings,
        resume=args.resume,
        overwrite=args.overwrite,
        reuse_other_code=args.reuse_other_code,
    )
    print("\nEpisodes that did not finish cleanly (screening seeds):")
    print("\n".join(failures(Path(args.output))) or "  none")


if __name__ == "__main__":
    main()
