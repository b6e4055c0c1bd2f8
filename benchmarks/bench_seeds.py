"""The main job over several training seeds: is drivecode better than text and xVal, beyond seed-to-seed noise?

Runs `drivecode demo` with `--train-seeds N` (default 3: every arm trained three times, seeds 0-2, same data and
same closed-loop episodes) and prints tables of ratios and differences, drivecode against each other arm:
each ratio with the per-seed ratios and a 95 % t-interval over the seeds of their mean (cut at 0: a ratio of
errors cannot be negative; `seed_interval`), the closed loop's
driving-score differences with their bootstrap CIs over episodes (each resampled with all its training seeds):

    python benchmarks/bench_seeds.py --output bench_seeds_out            # ~40 min on 2 idle CPU cores
    python benchmarks/bench_seeds.py --tiny --seeds 2 --output /tmp/b    # ~3 min smoke run

Ratios < 1 mean drivecode has the smaller error; driving-score differences > 0 mean drivecode drives better.
Everything else (per-seed tables, probe, closed loop, bootstrap CIs over test samples and episodes) is in
`OUTPUT/results.md` and `OUTPUT/results.json`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")

from _args import positive_int  # noqa: E402  (benchmarks/_args.py)

from drivecode_hf.evaluation.comparison import NON_NEGATIVE, finite_mean, seed_interval  # noqa: E402
from drivecode_hf.evaluation.report import finite_number, fmt  # noqa: E402


def _fmt(v, digits=3) -> str:
    return fmt(v, digits, numbers_only=True)  # None (a null in results.json), NaN, inf: "n/a"


def _ratio(a, b) -> float:
    """`a / b`; NaN where either is missing (None, NaN) or `b` is 0 (a 0.0 numerator is a ratio of 0)."""
    a, b = finite_number(a), finite_number(b)
    return a / b if a is not None and b else math.nan


def _interval(values, digits=3, bounds=None) -> str:
    """The mean of the finite `values` and its 95 % t-interval over seeds, `mean [low, high]`, cut at `bounds`
    (`seed_interval`)."""
    values = [finite_number(v) for v in values]
    low, high = seed_interval(values, bounds)
    mean = finite_mean(values)
    return f"{_fmt(mean, digits)} [{_fmt(low, digits)}, {_fmt(high, digits)}]"


def ratio_table(results: dict) -> str:
    arms, per_seed = results["arms"], results.get("per_seed") or {a: [m] for a, m in results["arms"].items()}
    lines = [
        "| metric | drivecode | other | other arm | ratio (drivecode / other) | per-seed ratios "
        "| mean of per-seed ratios [95 % t-interval over seeds, cut at 0] |",
        "|---|---|---|---|---|---|---|",
    ]
    for other in (a for a in arms if a != "drivecode"):
        for key in ("speed_rmse", "waypoint_l2", "steer_rmse"):
            ratios = [_ratio(d.get(key), o.get(key)) for d, o in zip(per_seed["drivecode"], per_seed[other])]
            lines.append(
                f"| {key} | {_fmt(arms['drivecode'].get(key))} | {_fmt(arms[other].get(key))} | {other} | "
                f"{_fmt(_ratio(arms['drivecode'].get(key), arms[other].get(key)))} | "
                f"{', '.join(_fmt(r) for r in ratios)} | {_interval(ratios, bounds=NON_NEGATIVE)} |"
            )
    # The probe in a table of its own: its rows had stood under the ratio table's header, the arm's name in the
    # "drivecode" column and its response / the expert's in "ratio (drivecode / other)".
    probe = results.get("probe") or {}
    rows = [
        f"| {family} | {arm} | {', '.join(_fmt(x, 2) for x in ratios)} | {_interval(ratios, 2)} |"
        for family in ("gap", "offset_left", "offset_right", "heading")
        for arm, families in probe.items()
        if family in (families or {})
        for ratios in [families[family].get("ratio_seeds") or [families[family].get("ratio")]]
    ]
    if rows:
        lines += [
            "",
            "| probe | arm | per-seed ratios (arm's response / expert's) | mean [95 % t-interval over seeds] |",
            "|---|---|---|---|",
            *rows,
        ]
    closed = results.get("closed_loop") or {}
    lines += ["", "| closed loop | split | driving score difference (drivecode - other) | 95 % CI | pairs |"]
    lines += ["|---|---|---|---|---|"]
    for name, comparison in (closed.get("paired") or {}).items():
        for split, r in comparison.items():
            low, high = r.get("ci") or (None, None)
            lines.append(
                f"| {name} | {split} | {_fmt(r.get('diff'))} | [{_fmt(low)}, {_fmt(high)}] | {r.get('n')} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=positive_int, default=3, help="training seeds per arm (default 3)")
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--output", default="bench_seeds_out")
    parser.add_argument(
        "--resume", action="store_true", help="reuse the arm runs an interrupted run finished in --output"
    )
    parser.add_argument(
        "--reuse-other-code",
        action="store_true",
        help="with --resume: reuse arm runs that other code made (as `drivecode demo --reuse-other-code`)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace --output even if it holds other files than a demo's"
    )
    parser.add_argument(
        "--from-results", default=None, help="only print the table of an existing results.json"
    )
    args = parser.parse_args(argv)
    if args.reuse_other_code and not args.resume:
        parser.error("--reuse-other-code reuses saved arm runs: it needs --resume")
    if args.from_results:
        try:
            results = json.loads(Path(args.from_results).read_text())
        except (OSError, ValueError) as err:
            parser.error(f"--from-results {args.from_results}: {err}")
        if not isinstance(results, dict) or "arms" not in results:
            parser.error(
                f'--from-results {args.from_results}: not a `drivecode demo` results.json (no "arms")'
            )
    else:
        from drivecode_hf.cli import _is_demo_output, check_demo_rerun
        from drivecode_hf.data.dataset_io import check_output_dir
        from drivecode_hf.demo import DemoSettings, run_demo

        try:  # (run_demo checks it too, naming its own parameter)
            check_output_dir(
                args.output,
                overwrite=args.overwrite,
                owned=_is_demo_output,
                what="--output",
                flag="--overwrite",
            )
            check_demo_rerun(args.output, resume=args.resume, overwrite=args.overwrite)
        except FileExistsError as err:
            parser.error(str(err))
        settings = DemoSettings.tiny() if args.tiny else DemoSettings()
        results = run_demo(
            args.output,
            replace(settings, train_seeds=args.seeds),
            resume=args.resume,
            overwrite=args.overwrite,
            reuse_other_code=args.reuse_other_code,
        )
    print()
    print(f"## drivecode against the other arms over {results['settings']['train_seeds']} training seeds")
    print()
    print(ratio_table(results))


if __name__ == "__main__":
    main()
