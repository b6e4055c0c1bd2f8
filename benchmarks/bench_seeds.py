"""The main job over several training seeds: is drivecode better than text and xVal, beyond seed-to-seed noise?

Runs `drivecode demo` with `--train-seeds N` (default 3: every arm trained three times, seeds 0-2, same data and
same closed-loop episodes) and prints one table of ratios and differences, drivecode against each other arm,
with 95 % t-intervals over the seeds:

    python benchmarks/bench_seeds.py --output bench_seeds_out            # ~40 min on 2 idle CPU cores
    python benchmarks/bench_seeds.py --tiny --seeds 2 --output /tmp/b    # ~3 min smoke run

Ratios < 1 mean drivecode has the smaller error; driving-score differences > 0 mean drivecode drives better.
Everything else (per-seed tables, probe, closed loop, CIs over pooled samples and episodes) is in
`OUTPUT/results.md` and `OUTPUT/results.json`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import replace

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("MPLBACKEND", "Agg")


def _fmt(v, digits=3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def ratio_table(results: dict) -> str:
    arms, per_seed = results["arms"], results.get("per_seed") or {a: [m] for a, m in results["arms"].items()}
    lines = [
        "| metric | drivecode | other | other arm | ratio (drivecode / other) | per-seed ratios |",
        "|---|---|---|---|---|---|",
    ]
    for other in (a for a in arms if a != "drivecode"):
        for key in ("speed_rmse", "waypoint_l2", "steer_rmse"):
            ratios = [
                d[key] / o[key] if d.get(key) and o.get(key) else math.nan
                for d, o in zip(per_seed["drivecode"], per_seed[other])
            ]
            lines.append(
                f"| {key} | {_fmt(arms['drivecode'].get(key))} | {_fmt(arms[other].get(key))} | {other} | "
                f"{_fmt(arms['drivecode'].get(key) / arms[other].get(key) if arms[other].get(key) else math.nan)} | "
                f"{', '.join(_fmt(r) for r in ratios)} |"
            )
    probe = results.get("probe") or {}
    for family in ("gap", "offset_left", "offset_right", "heading"):
        for arm, families in probe.items():
            if family not in families:
                continue
            r = families[family]
            lines.append(
                f"| {family} response / expert's | {arm} | | | {_fmt(r['ratio'], 2)} | "
                f"{', '.join(_fmt(x, 2) for x in r.get('ratio_seeds', []))} |"
            )
    closed = results.get("closed_loop") or {}
    lines += ["", "| closed loop | split | driving score difference (drivecode - other) | 95 % CI | pairs |"]
    lines += ["|---|---|---|---|---|"]
    for name, comparison in (closed.get("paired") or {}).items():
        for split, r in comparison.items():
            lines.append(
                f"| {name} | {split} | {_fmt(r['diff'])} | [{_fmt(r['ci'][0])}, {_fmt(r['ci'][1])}] | {r['n']} |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--tiny", action="store_true")
    parser.add_argument("--output", default="bench_seeds_out")
    parser.add_argument(
        "--resume", action="store_true", help="reuse the arm runs an interrupted run finished in --output"
    )
    parser.add_argument(
        "--from-results", default=None, help="only print the table of an existing results.json"
    )
    args = parser.parse_args()
    if args.from_results:
        results = json.loads(open(args.from_results).read())
    else:
        from drivecode_hf.demo import DemoSettings, run_demo

        settings = DemoSettings.tiny() if args.tiny else DemoSettings()
        results = run_demo(args.output, replace(settings, train_seeds=args.seeds), resume=args.resume)
    print()
    print(f"## drivecode against the other arms over {results['settings']['train_seeds']} training seeds")
    print()
    print(ratio_table(results))


if __name__ == "__main__":
    main()
