"""`drivecode drive`: closed-loop comparison of trained arms, the rule-based expert and a lane keeper.

`add_drive_parser(sub)` is called by `drivecode_hf.cli.build_parser`. `--checkpoint` takes a saved model folder
(model + processor, e.g. `drivecode train --output`), or a `drivecode demo --output` folder (every arm under
`work/arms/<arm>/`, the drivecode arm also as `checkpoint/`); `--model NAME=DIR` adds more (`--arm NAME=DIR`, its
earlier name, still works; in `drivecode train`, `--arm` is the number mode). A checkpoint's arm is named by its
number mode; when two share one, the later is named `<mode>-<its --checkpoint folder name>` (`collect_arms`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_SCENARIOS = ("highway", "merge", "dense", "merge3")
BASELINES = ("expert", "expert-plan", "constant")
DRIVE_OUTPUTS = frozenset({"results.json", "results.md", "episode.png", "latency.png"})
"""Everything `drivecode drive` writes into `--output`; a folder holding anything else is refused."""
# `drivecode drive`'s defaults: its episodes use env seeds DRIVE_SEED .. DRIVE_SEED + DRIVE_EPISODES - 1.
DRIVE_SEED, DRIVE_EPISODES = 10_000, 5


def check_device(text: str | None) -> None:
    """Refuses a `--device` this torch build cannot use, when a command starts (not while parsing, so that a
    documented `--device cuda` command parses on any machine): a malformed string (`nonsense`), a CUDA device
    on a build or machine without CUDA (or an index past the last GPU), an unavailable MPS / XPU device."""
    if text is None:
        return
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"--device {text!r}: not a torch device (e.g. cpu, cuda, cuda:1, mps)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {text!r}: CUDA is not available (torch {torch.__version__}, CUDA build: "
                f"{torch.version.cuda or 'none'}); use --device cpu"
            )
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"--device {text!r}: no such GPU, this machine has {count} (cuda:0..cuda:{count - 1})"
            )
    elif device.type != "cpu":
        backend = getattr(torch.backends, device.type, None) or getattr(torch, device.type, None)
        is_available = getattr(backend, "is_available", None)
        if callable(is_available) and not is_available():
            raise ValueError(f"--device {text!r}: {device.type} is not available here; use --device cpu")


def collect_arms(checkpoints: list[str], models: list[str]) -> dict[str, Path]:
    """Arm name -> model folder for `drive`'s `--checkpoint` and `--model NAME=DIR` options, nothing dropped.

    A `--checkpoint` arm is named by its number mode (see `resolve_checkpoints`). When that name is taken (two
    checkpoints of the same number mode, or a baseline's name), the arm is named `<mode>-<checkpoint folder
    name>` (then `-2`, `-3`, ... if that is taken as well). The same folder given twice as `--checkpoint` is driven
    once. A `--model` NAME must be new: a clash with another arm or a baseline is refused.

    Raises:
        `ValueError`: a malformed or clashing `--model NAME=DIR`.
        `FileNotFoundError`: a `--checkpoint` that holds no model folder.
    """
    arms: dict[str, Path] = {}
    origin: dict[str, str] = {}  # arm name -> the option that gave it, for the error messages
    for ckpt in checkpoints:
        for mode, folder in resolve_checkpoints(ckpt).items():
            if any(folder.resolve() == known.resolve() for known in arms.values()):
                continue
            name = mode
            if name in arms or name in BASELINES:
                base = f"{mode}-{Path(ckpt).expanduser().resolve().name}"
                name, k = base, 2
                while name in arms or name in BASELINES:
                    name, k = f"{base}-{k}", k + 1
                print(
                    f"drivecode drive: --checkpoint {ckpt}: the name {mode!r} is taken "
                    f"(by {origin.get(mode, 'a baseline')}); its {mode} arm is named {name!r} "
                    "(--model NAME=DIR chooses a name)",
                    file=sys.stderr,
                )
            arms[name], origin[name] = folder, f"--checkpoint {ckpt}"
    for spec in models:
        name, sep, folder = spec.partition("=")
        if not sep or not name or not folder:
            raise ValueError(f"--model expects NAME=DIR, got {spec!r}")
        if name in BASELINES:
            raise ValueError(
                f"--model {spec}: {name!r} is a baseline's name ({', '.join(BASELINES)}); choose another NAME"
            )
        if name in arms:
            raise ValueError(
                f"--model {spec}: the name {name!r} is taken by {origin[name]}; choose another NAME"
            )
        arms[name], origin[name] = Path(folder), f"--model {spec}"
    return arms


def is_drive_output(folder: str | Path) -> bool:
    """True when `folder` holds only what `drivecode drive` writes (`DRIVE_OUTPUTS`), with its results.json: one
    with drive's "policies" (not any file of that name: a demo's results.json and results.md kept aside, or a
    user's, had been taken for drive's and replaced)."""
    folder = Path(folder)
    if not all(e.name in DRIVE_OUTPUTS for e in folder.iterdir()):
        return False
    try:
        results = json.loads((folder / "results.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(results, dict) and isinstance(results.get("policies"), dict)


def check_drive_output(path: str | Path) -> Path:
    """Refuse an `--output` that is a file, a data folder, a model folder or a folder holding anything but an
    earlier `drivecode drive` output (`DRIVE_OUTPUTS`), and prove the place writable (`check_output_dir`). The
    temporary files of a drive killed while writing there are removed first (`atomic_file.remove_stale`).

    `drive` has no `--overwrite`: results go to an empty or new folder, or replace an earlier drive output.
    """
    from ..atomic_file import remove_stale
    from ..data.dataset_io import check_output_dir, is_driving_dataset

    path = Path(path).expanduser()
    if path.is_dir():
        # What a drive killed while writing left (`write_results`' temporary files, their writer gone): removed
        # (said on stderr), not taken for foreign files. A live writer's are kept, and refused below.
        for name in sorted(DRIVE_OUTPUTS):
            remove_stale(path, f".{name}.", ".tmp.png" if name.endswith(".png") else ".tmp")
        entries = sorted(e.name for e in path.iterdir())
        if is_driving_dataset(path):
            kind = "is a data folder (`drivecode data`)"
        elif (path / "config.json").is_file():
            kind = "is a model folder (config.json)"
        elif entries and not is_drive_output(path):
            foreign = [e for e in entries if e not in DRIVE_OUTPUTS] or entries  # or: no results.json
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            kind = f"already holds files `drivecode drive` did not write ({shown})"
        else:
            kind = None
        if kind:
            raise FileExistsError(
                f"--output {path} {kind}; choose an empty or new folder for results.json, results.md and the plots"
            )
    return check_output_dir(path, overwrite=False, owned=is_drive_output, what="--output")


def resolve_checkpoints(path: str | Path) -> dict[str, Path]:
    """Arm name -> model folder, for a model folder or a `drivecode demo` output folder.

    A model folder is named by its config's `number_mode`. In a demo folder, `work/arms/<arm>/` (or `arms/<arm>/`)
    gives every arm, each further training seed's by its folder's name (`drivecode-seed1`, ...), and
    `checkpoint/` stands in for its own arm when those lack it. A finished demo's `results.json` names its arms
    and seeds: the folders an earlier call with more seeds or other arms left in `work/arms/` are not driven.
    """
    from ..demo import current_arm_runs

    path = Path(path)
    if (path / "config.json").is_file():
        return {_number_mode(path): path}
    found: dict[str, Path] = {}
    current = current_arm_runs(path)
    for arms_dir in (path / "work" / "arms", path / "arms"):
        if arms_dir.is_dir():
            for sub in sorted(arms_dir.iterdir()):
                if current is not None and sub.name not in current and (sub / "config.json").is_file():
                    print(
                        f"--checkpoint {path}: left out {sub.name}, an arm run of an earlier call (not among the "
                        "arms and training seeds of its results.json; --model NAME=DIR drives it)",
                        file=sys.stderr,
                    )
                    continue
                if (sub / "config.json").is_file():
                    mode = _number_mode(sub)
                    found.setdefault(sub.name if sub.name.startswith(f"{mode}-") else mode, sub)
    if (path / "checkpoint" / "config.json").is_file():
        found.setdefault(_number_mode(path / "checkpoint"), path / "checkpoint")
    if not found:
        raise FileNotFoundError(
            f"--checkpoint {path}: neither a model folder (config.json) nor a `drivecode demo` output "
            "(checkpoint/, work/arms/<arm>/ or arms/<arm>/ with config.json)"
        )
    return found


def _number_mode(folder: Path) -> str:
    config = json.loads((folder / "config.json").read_text())
    return str(config.get("number_mode", folder.name))


def add_drive_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `drive` sub-command to `sub` (the `drivecode` sub-parsers)."""
    # `drivecode_hf.cli` is loaded already: its `build_parser` calls this.
    from ..cli import _non_negative_int, _positive_float, _positive_int

    p = sub.add_parser(
        "drive",
        help="closed-loop driving in highway-env: trained arms vs the expert and a lane keeper",
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "--checkpoint", action="append", default=[], help="model folder or demo output (repeatable)"
    )
    p.add_argument(
        "--model",
        "--arm",
        dest="models",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="another model folder by name (repeatable; --arm is the earlier spelling)",
    )
    p.add_argument(
        "--policies",
        nargs="+",
        default=None,
        help="policies to run (default: every arm found, plus expert, expert-plan and constant)",
    )
    p.add_argument(
        "--episodes", type=_positive_int, default=DRIVE_EPISODES, help="episodes per scenario and policy"
    )
    p.add_argument("--steps", type=_positive_int, default=40, help="policy steps (0.5 s) per episode at most")
    p.add_argument(
        "--scenario",
        "--scenarios",
        dest="scenarios",
        nargs="+",
        default=list(DEFAULT_SCENARIOS),
        help="scenarios to drive (keys of drivecode_hf.data.highway.SCENARIOS)",
    )
    p.add_argument(
        "--in-distribution",
        nargs="+",
        default=None,
        help="scenarios seen in training (default: highway merge)",
    )
    p.add_argument(
        "--seed", type=_non_negative_int, default=DRIVE_SEED, help="episode e uses env seed SEED + e"
    )
    p.add_argument(
        "--route-speed", type=_positive_float, default=15.0, help="route length = this x episode time (m/s)"
    )
    p.add_argument(
        "--steer-source",
        default="waypoints",
        choices=["waypoints", "steer", "blend"],
        help="lateral control from the waypoints (pure pursuit), the answer's steering number, or their average",
    )
    p.add_argument(
        "--max-new-tokens", type=_positive_int, default=200, help="generation budget per answer (tokens)"
    )
    p.add_argument(
        "--full-answers",
        action="store_true",
        help="generate every answer to its end (default: stop once speed, steering and waypoints are complete)",
    )
    p.add_argument(
        "--sequential",
        action="store_true",
        help="drive one episode after the other (default: a model arm's episodes in lock step, batched)",
    )
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads")
    p.add_argument(
        "--frames",
        default="auto",
        choices=["auto", "render", "none"],
        help="a rendered frame with every prompt: auto = for a VLM arm trained on `drivecode data --render` "
        "frames (its drivecode_train.json says so), render = for every arm (VLMs only), none = text prompts",
    )
    p.add_argument(
        "--device",
        type=str,
        default=None,
        help="torch device the arms' models run on (default: cpu)",
    )
    p.add_argument(
        "--dtype",
        default="auto",
        choices=["auto", "float32", "bfloat16", "float16"],
        help="the arms' weights dtype (the number path stays fp32)",
    )
    p.add_argument("--bootstrap", type=_positive_int, default=1000, help="bootstrap resamples for the CIs")
    p.add_argument("--no-plots", action="store_true", help="write no episode.png / latency.png")
    p.add_argument(
        "--output",
        default="drive_output",
        help="new or empty folder (or an earlier `drivecode drive` output) for results.json, results.md, *.png",
    )
    p.set_defaults(func=run_drive)
    return p


def check_scenario_names(scenarios: list[str], in_distribution: list[str] | None) -> None:
    """Refuses an unknown or repeated `--scenario` / `--in-distribution` name (ValueError), before any model loads:
    a repeated scenario would drive its episodes twice and count them as independent; a misspelt
    `--in-distribution` name would silently make every scenario out of distribution."""
    from ..data.highway import check_scenarios

    for option, names in (("--scenario", scenarios), ("--in-distribution", in_distribution)):
        if names:  # (no --in-distribution: the default split)
            check_scenarios(names, option)


def run_drive(args: argparse.Namespace) -> int:
    """The `drive` command: build the policies, run every episode, write and print the results."""
    check_drive_output(args.output)  # before anything long
    check_device(args.device)
    check_scenario_names(args.scenarios, args.in_distribution)
    import torch

    from .closed_loop import IN_DISTRIBUTION, EpisodeSettings, drive_arms, results_markdown, write_results
    from .controller import ControllerConfig

    torch.set_num_threads(args.threads)
    repeated = sorted({n for n in args.policies or [] if args.policies.count(n) > 1})
    if repeated:
        raise ValueError(f"--policies: {repeated} given more than once")
    arms = collect_arms(args.checkpoint, args.models)
    wanted = args.policies or [*arms, *BASELINES]
    unknown = [n for n in wanted if n not in arms and n not in BASELINES]
    if unknown:  # (a ValueError: one line `drivecode drive: error: ...`, exit 2, as every user mistake)
        raise ValueError(
            f"--policies: unknown policies {unknown}; arms found: {sorted(arms)}, baselines: {list(BASELINES)}"
        )
    controller = ControllerConfig(steer_source=args.steer_source)
    chosen = {name: arms[name] for name in wanted if name in arms}
    if args.frames == "render":  # before any arm loads, not when the first text arm does
        from ..pretrained_base import run_prompt_frames

        text_arms = [name for name, folder in chosen.items() if run_prompt_frames(folder)[0] is None]
        if text_arms:
            raise ValueError(
                f"--frames render: the arms {text_arms} are text models (they read no images); drive them with "
                "--frames auto or none, or leave them out with --policies"
            )
    for name, folder in chosen.items():
        print(f"arm {name!r}: {folder}", flush=True)
    settings = EpisodeSettings(n_steps=args.steps, route_speed=args.route_speed)
    print(
        f"driving {', '.join(wanted)} on {', '.join(args.scenarios)}: {args.episodes} episodes "
        f"x <= {args.steps} steps each (seeds {args.seed}..{args.seed + args.episodes - 1})",
        flush=True,
    )
    results, episodes = drive_arms(
        chosen,
        args.scenarios,
        args.episodes,
        seed=args.seed,
        settings=settings,
        anchors=[name for name in wanted if name in BASELINES],
        in_distribution=tuple(args.in_distribution or IN_DISTRIBUTION),
        controller=controller,
        max_new_tokens=args.max_new_tokens,
        stop_early=not args.full_answers,
        batch_episodes=not args.sequential,
        n_bootstrap=args.bootstrap,
        device=args.device,
        dtype=args.dtype,
        frames={"auto": None, "render": True, "none": False}[args.frames],
    )
    results["arguments"] = {k: v for k, v in vars(args).items() if k != "func"}
    files = write_results(Path(args.output).expanduser(), results, episodes, plots=not args.no_plots)
    print(results_markdown(results))
    print("wrote " + ", ".join(f for f in files.values() if f), flush=True)
    return 0


def add_dagger_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `dagger` sub-command to `sub` (the `drivecode` sub-parsers)."""
    from ..cli import (
        _non_negative_int,
        _positive_int,
    )  # loaded already: `drivecode_hf.cli.build_parser` calls this

    p = sub.add_parser(
        "dagger",
        help="a DAgger round: a trained arm drives, the expert labels its states; writes a new data folder",
        description="Roll out a trained arm in highway-env, label every state it visits with the rule-based "
        "expert, and write the rows with a source data folder's as a new data folder (docs/data.md).",
    )
    p.add_argument(
        "--checkpoint", required=True, help="model folder, or a `drivecode demo` output (its drivecode arm)"
    )
    p.add_argument("--data", required=True, help="source data folder (`drivecode data`): its rows are kept")
    p.add_argument("--output", required=True, help="the new data folder")
    p.add_argument("--episodes", type=_positive_int, default=12, help="episodes in all")
    p.add_argument("--steps", type=_positive_int, default=40, help="policy steps (0.5 s) per episode at most")
    p.add_argument("--scenario", "--scenarios", dest="scenarios", nargs="+", default=None,
                   help="default: the source data's scenarios")  # fmt: skip
    p.add_argument(
        "--seed",
        type=_non_negative_int,
        default=None,
        help="episode e uses env seed SEED + e (default: 40000)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an --output folder holding other files")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads")
    p.add_argument("--device", default=None, help="torch device of the model (default: cpu)")
    p.set_defaults(func=run_dagger)
    return p


def run_dagger(args: argparse.Namespace) -> int:
    """The `dagger` command (see `drivecode_hf.driving.dagger`)."""
    check_device(args.device)
    import torch

    from ..data.dataset_io import (
        GENERATOR,
        _read_meta,
        abandon_dataset_write,
        finish_dataset_write,
        is_dagger_dataset,
        read_dataset_rows,
        start_dataset_write,
    )
    from ..data.highway import situation_counts
    from .dagger import DAGGER_SEED, collect_dagger_samples
    from .policies import load_model_policy

    source = Path(args.data).expanduser()
    rows = {split: read_dataset_rows(source, split) for split in ("train", "test")}  # checked, validated
    meta = _read_meta(source)
    if meta is None or meta.get("generator") != GENERATOR:
        # (a plain LLaVA folder failed as "No such file or directory: .../meta.json"; one with a meta.json of its
        # own drove every episode and then failed with a KeyError on a row without an id)
        why = (
            "its meta.json was not written by `drivecode data`"
            if (source / "meta.json").exists()
            else "no meta.json"
        )
        raise ValueError(
            f"--data {source} is not a `drivecode data` folder ({why}): a DAgger round adds rows to one, keeping "
            "its settings and splits"
        )
    if (meta.get("settings") or {}).get("render"):
        raise ValueError(
            f"--data {source} holds rendered frames; DAgger rows have none (use a text-only data folder)"
        )
    if Path(args.output).expanduser().resolve() == source.resolve():
        raise ValueError(f"--output {args.output} is the --data folder; write the new data folder elsewhere")
    if args.scenarios:
        check_scenario_names(args.scenarios, None)  # before the model loads
    arms = resolve_checkpoints(args.checkpoint)
    folder = arms.get("drivecode") or next(iter(arms.values()))
    from ..pretrained_base import HIGHWAY_FRAMES, run_prompt_frames

    if run_prompt_frames(folder)[0] == HIGHWAY_FRAMES:
        raise ValueError(
            f"--checkpoint {folder} was trained on rendered frames (drivecode data --render); DAgger rows have "
            "none, and driven without them it would visit states it never would with them"
        )
    scenarios = args.scenarios or (meta.get("settings") or {}).get("scenarios") or ["highway", "merge"]
    seed = DAGGER_SEED if args.seed is None else args.seed
    # Refused before the model loads and drives (the id clash below was found only after every episode): the
    # source holds DAgger rows of an episode this round would drive (ids as `collect_dagger_samples` makes them).
    planned = tuple(f"{scenarios[e % len(scenarios)]}-s{seed}-e{e:05d}-t" for e in range(args.episodes))
    held = sorted(
        str(r.get("id")) for r in rows["train"] + rows["test"]
        if str(r.get("id")).endswith("-dagger") and str(r.get("id")).startswith(planned)
    )  # fmt: skip
    if held:
        raise ValueError(f"--data {source} already holds DAgger rows of these episodes ({held[0]}, ...); "
                         "pick another --seed")  # fmt: skip
    drive_seeds = range(DRIVE_SEED, DRIVE_SEED + DRIVE_EPISODES)
    if seed < drive_seeds.stop and drive_seeds.start < seed + args.episodes:
        print(f"drivecode dagger: warning: env seeds {seed}..{seed + args.episodes - 1} include `drivecode drive`'s "
              f"default evaluation seeds ({drive_seeds.start}..{drive_seeds.stop - 1}): a model trained on these "
              f"rows would be driven on states it was trained on; the default --seed is {DAGGER_SEED}",
              file=sys.stderr)  # fmt: skip
    # Checks the output folder (foreign files, writability) before the rollouts.
    # Only an earlier DAgger round is its own to replace: a plain data folder (another run's, a copy of the
    # source) takes --overwrite.
    staging = start_dataset_write(args.output, overwrite=args.overwrite, owned=is_dagger_dataset)
    try:
        torch.set_num_threads(args.threads)
        print(f"DAgger round: {folder} drives {args.episodes} episodes on {', '.join(scenarios)} "
              f"(env seeds {seed}..{seed + args.episodes - 1})", flush=True)  # fmt: skip
        policy = load_model_policy(folder, device=args.device, frames=False)  # (DAgger rows have no frames)
        new = collect_dagger_samples(policy, scenarios, args.episodes, seed=seed, n_steps=args.steps)
        clash = {r["id"] for r in rows["train"] + rows["test"]} & {r["id"] for r in new}
        if clash:
            raise ValueError(f"--data {source} already holds DAgger rows of these episodes ({sorted(clash)[0]}, ...); "
                             "pick another --seed")  # fmt: skip
        train = rows["train"] + new
        written = train + rows["test"]
        scenario_keys = [
            *((meta.get("counts") or {}).get("per_scenario") or {}),
            *(r["scenario"] for r in written),
        ]
        this_round = {
            "source": str(source),
            "checkpoint": str(folder),
            "episodes": args.episodes,
            "steps": args.steps,
            "scenarios": list(scenarios),
            "seed": seed,
            "rows": len(new),
        }
        # `dagger` is this round; `dagger_rounds` every round whose rows the folder holds, oldest first (a round
        # over an earlier round's folder replaced its record, and the earlier rows were left unaccounted for).
        earlier = meta.get("dagger_rounds") or ([meta["dagger"]] if meta.get("dagger") else [])
        out_meta = {
            **meta,
            "dagger": this_round,
            "dagger_rounds": [*earlier, this_round],
            "counts": {
                **(meta.get("counts") or {}),
                "train": len(train),
                "test": len(rows["test"]),
                "per_scenario": {
                    s: sum(1 for r in written if r["scenario"] == s) for s in dict.fromkeys(scenario_keys)
                },
                "situations": situation_counts(train),
            },
        }
        finish_dataset_write(staging, args.output, written, out_meta)
    except BaseException:
        abandon_dataset_write(staging)
        raise
    print(f"wrote {len(train)} train ({len(new)} from the DAgger round) / {len(rows['test'])} test samples "
          f"to {args.output}")  # fmt: skip
    return 0
