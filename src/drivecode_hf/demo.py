"""`drivecode demo`: the paper's comparison end to end on highway-env data, on a CPU.

Generates rule-based driving data (with placed leaders, pushed egos and pushed copies of the scene, DART-style,
so that the numbers in the prompt decide the answer and the data shows recoveries), trains the `drivecode`, `text` and `xval` arms (same
data, same model, same initialisation, same optimiser and steps; only the number encoding differs) once per
training seed, and for every arm and seed: evaluates it on the held-out episodes, probes how its answer moves
with the leader's gap, closing speed and the ego's offset next to the expert's own response, and drives it in
closed loop (with the expert and a constant-speed lane keeper as anchors). Writes `results.json`, `results.md`,
`trajectories.png`, `episodes.png` and `checkpoint/` (the drivecode arm of the first seed, ready for
`pipeline(model=..., trust_remote_code=True)` and `push_to_hub`).

With several training seeds every headline number is the mean over seeds, with a 95 % t-interval over seeds
(`*_seed_ci`) and a bootstrap interval over test samples, each resampled with all its seeds' errors, or over
the pooled episodes (`*_ci`); paired differences (drivecode minus each other arm) are given both ways too.

Arms are trained in parallel worker processes (`jobs`, one torch thread each: the stable setting on
these 2-core machines). Owns orchestration and reporting only: data, models, metrics live elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .atomic_file import write_text_atomic
from .data.highway import Interventions
from .evaluation.comparison import (
    PAIRED_METRICS,
    aggregate_probe,
    aggregate_seeds,
    errors_by_group,
    finite_mean,
    paired_comparisons,
    paired_over_seeds,
    per_sample_errors,
    rmse_cis,
    seed_interval,
)
from .evaluation.report import finite_number, fmt, json_safe, metric_with_ci
from .training.experiment import DEFAULT_NORMALIZATION_TRANSFORMS, ModelSize, TrainSettings

ARMS_DEFAULT = ("drivecode", "text", "xval")


@dataclass
class DemoSettings:
    """Everything the demo does, in one place (saved into `results.json`)."""

    n_episodes: int = 48
    steps_per_episode: int = 60
    scenarios: tuple[str, ...] = ("highway", "merge")
    # Half the 6 s segments get a placed leader (gap U(6, 60) m, relative speed U(-6, 3) m/s), half a pushed ego
    # (offset N(0, 0.7 m), heading N(0, 2 deg)), independently; and half the train states one more sample from a
    # pushed copy of the scene: see `Interventions` and docs/data.md.
    interventions: Interventions = field(
        default_factory=lambda: Interventions(lead_fraction=0.5, perturb_fraction=0.5, copy_fraction=0.5)
    )
    train_seeds: int = 1
    seed: int = 0
    test_fraction: float = 0.2
    vocab_size: int = 768
    arms: tuple[str, ...] = ARMS_DEFAULT
    size: ModelSize = field(default_factory=ModelSize)
    train: TrainSettings = field(default_factory=lambda: TrainSettings(max_steps=500, batch_size=16))
    max_eval_samples: int = 400
    eval_batch_size: int = 64
    max_new_tokens: int = 200
    jobs: int = 3  # one process per arm, one torch thread each (the OS shares the cores)
    n_bootstrap: int = 1000
    probe_scenes: int = 16
    closed_loop_episodes: int = 3  # per scenario and training seed
    closed_loop_steps: int = 40
    closed_loop_scenarios: tuple[str, ...] = ("highway", "merge", "dense", "merge3")
    closed_loop_seed: int = 10_000
    # A data folder whose train rows (those not already generated) join the train split, e.g. `drivecode dagger`.
    extra_train_data: str | None = None
    # Per statistics group, a transform of the z-scored arms' numbers (`NumberTextConfig.normalization_transforms`;
    # default: steering, heading and waypoint y through asinh, see `DEFAULT_NORMALIZATION_TRANSFORMS`); empty:
    # plain z-scores.
    normalization_transforms: dict[str, str] = field(
        default_factory=lambda: dict(DEFAULT_NORMALIZATION_TRANSFORMS)
    )

    @classmethod
    def tiny(cls) -> DemoSettings:
        """A smoke run (< 2 min on 2 cores): a handful of episodes, a 2-layer model, 320 steps, a short drive."""
        return cls(
            n_episodes=6,
            steps_per_episode=24,
            vocab_size=400,
            size=ModelSize(hidden_size=64, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128),
            # Enough steps that every arm's answers parse (the tables then hold numbers, not n/a).
            train=TrainSettings(max_steps=320, batch_size=8, learning_rate=4e-3, logging_steps=50),
            max_eval_samples=16,
            eval_batch_size=16,
            max_new_tokens=200,
            n_bootstrap=200,
            probe_scenes=2,
            closed_loop_episodes=2,
            closed_loop_steps=8,
            closed_loop_scenarios=("highway", "dense"),
        )

    def to_dict(self) -> dict:
        out = asdict(self)
        out["train"].pop("extra_args", None)
        return out


# ----------------------------------------------------------------------------------------------------------
# Worker: one arm, in its own process.
def arm_dir_name(arm: str, train_seed: int) -> str:
    """Folder (under `work/arms/`) of one trained arm: `drivecode`, then `drivecode-seed1`, `drivecode-seed2`..."""
    return arm if train_seed == 0 else f"{arm}-seed{train_seed}"


def current_arm_runs(output_dir: str | os.PathLike) -> list[str] | None:
    """The `work/arms/` names of the arm runs of the demo whose `results.json` lies in `output_dir` (its arms x
    training seeds), or None without a readable demo `results.json`.

    `work/arms/` keeps the runs of an earlier call with more training seeds or other arms (a later `--resume` may
    reuse them), so a reader of a finished output takes only these: the others are not this run's."""
    try:
        settings = json.loads((Path(output_dir) / "results.json").read_text(encoding="utf-8"))["settings"]
        arms, seeds = list(settings["arms"]), int(settings["train_seeds"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return [arm_dir_name(arm, k) for k in range(seeds) for arm in arms]


# The settings only an arm run's closed loop reads: a change re-drives the trained arm, it does not retrain it.
CLOSED_LOOP_SETTINGS = (
    "closed_loop_episodes",
    "closed_loop_steps",
    "closed_loop_scenarios",
    "closed_loop_seed",
)


def arm_run_fingerprint(
    settings: DemoSettings, data_files: dict, arm: str, train_seed: int, closed_loop: bool = True
) -> str:
    """What one arm run depends on (its settings, arm, seed and the data files' digests), as a SHA-256: a saved
    run is reused by `--resume` only when this matches. Parallelism, the number of seeds and the bootstrap
    size do not enter it. `closed_loop=False`: what its weights, answers and probe depend on (without the
    `CLOSED_LOOP_SETTINGS`): a saved run that matches only this one is driven again, not trained again."""
    return _fingerprint_of(settings.to_dict(), data_files, arm, train_seed, closed_loop)


def _fingerprint_settings(settings: dict, closed_loop: bool = True) -> dict:
    """The part of `settings` (`DemoSettings.to_dict()`, or a results.json's "settings") an arm run's fingerprint
    holds (`arm_run_fingerprint`)."""
    left_out = ("jobs", "train_seeds", "arms", "n_bootstrap", *(() if closed_loop else CLOSED_LOOP_SETTINGS))
    relevant = {k: v for k, v in settings.items() if k not in left_out}
    # (runs saved before the field existed keep their fingerprint)
    if not relevant.get("normalization_transforms"):
        relevant.pop("normalization_transforms", None)
    return json_safe(relevant)


def _fingerprint_of(
    settings: dict, data_files: dict, arm: str, train_seed: int, closed_loop: bool = True
) -> str:
    relevant = _fingerprint_settings(settings, closed_loop)
    blob = json.dumps(
        {"settings": relevant, "data": data_files, "arm": arm, "train_seed": train_seed}, sort_keys=True
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _saved_arm_run(
    work: Path, arm: str, train_seed: int, fingerprint: str, train_fingerprint: str | None = None
) -> dict | None:
    """The result of a finished earlier run of this arm and seed with the same fingerprint (or, given, the same
    `train_fingerprint`: trained alike, driven otherwise), else `None`."""
    path = work / "arms" / f"{arm_dir_name(arm, train_seed)}.json"
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    same = saved.get("fingerprint") == fingerprint or (
        train_fingerprint is not None and saved.get("train_fingerprint") == train_fingerprint
    )
    if not same or not (work / "arms" / arm_dir_name(arm, train_seed)).is_dir():
        return None
    return saved


def _write_arm_result(work: Path, name: str, out: dict) -> None:
    # Atomically: a run that dies earlier leaves no result that `--resume` would trust.
    write_text_atomic(work / "arms" / f"{name}.json", json.dumps(json_safe(out)))


def _drive_arm(model, processor, arm: str, settings: DemoSettings) -> list[dict] | None:
    """One trained arm's closed-loop episodes (as dicts), None when the settings drive none."""
    if settings.closed_loop_episodes <= 0:
        return None
    from .driving.policies import ModelPolicy

    policy = ModelPolicy(model, processor, name=arm, max_new_tokens=settings.max_new_tokens)
    return [e.to_dict() for e in _drive([policy], settings)]


def _redrive_arm(
    arm: str, workdir: str, settings: DemoSettings, train_seed: int, fingerprint: str, train_fingerprint: str
) -> dict:
    """A saved arm run trained with these settings but driven with other closed-loop settings: its saved weights
    drive the closed loop again; its answers, probe and training record are kept."""
    import torch

    torch.set_num_threads(1)
    from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
    from .models.drivecode.processing_drivecode import DriveCodeProcessor

    work = Path(workdir)
    name = arm_dir_name(arm, train_seed)
    out = json.loads((work / "arms" / f"{name}.json").read_text())
    model = DriveCodeForCausalLM.from_pretrained(work / "arms" / name).eval()
    processor = DriveCodeProcessor.from_pretrained(work / "arms" / name)
    start = time.perf_counter()
    out["closed_loop_episodes"] = _drive_arm(model, processor, arm, settings)
    out["fingerprint"], out["train_fingerprint"] = fingerprint, train_fingerprint
    out["settings"] = _fingerprint_settings(settings.to_dict())
    # (an interruption before this leaves the earlier result, which still describes these weights; "code" stays
    # the code that trained it: driven again by other code (--reuse-other-code), the run is still not all this
    # code's, and the next --resume says so again)
    _write_arm_result(work, name, out)
    print(f"  [{name:15s}] driven again: {time.perf_counter() - start:.0f} s", flush=True)
    return out


def _run_arm(
    arm: str,
    workdir: str,
    settings: DemoSettings,
    train_seed: int = 0,
    fingerprint: str | None = None,
    train_fingerprint: str | None = None,
) -> dict:
    import torch

    torch.set_num_threads(1)
    from transformers import PreTrainedTokenizerFast

    from .code_version import code_fingerprint
    from .data import load_driving_dataset
    from .evaluation.probe import probe_samples
    from .training.experiment import (
        LossPrinter,
        build_model,
        build_processor,
        count_parameters,
        encode_samples,
        final_loss,
        generate_answers,
        train_arm,
    )

    code = code_fingerprint()  # (at the start: files changed while it trains are not the code it runs)
    work = Path(workdir)
    name = arm_dir_name(arm, train_seed)
    # An earlier run's result goes before this run writes its weights over that run's: an interruption in
    # between must not leave it beside weights it does not describe (which `--resume` would reuse).
    (work / "arms" / f"{name}.json").unlink(missing_ok=True)
    data = load_driving_dataset(work / "data")  # a DatasetDict, checked against meta.json
    train = data["train"].to_list()
    test = data["test"].select(range(min(len(data["test"]), settings.max_eval_samples))).to_list()
    tokenizer = PreTrainedTokenizerFast.from_pretrained(work / "tokenizer")
    processor = build_processor(
        tokenizer, arm, train, normalization_transforms=settings.normalization_transforms
    )
    features = encode_samples(processor, train)
    # Seed k: a different initialisation and data order, the same for every arm.
    model = build_model(processor, arm, settings.size, seed=settings.seed + train_seed)
    train_settings = replace(settings.train, seed=settings.train.seed + train_seed)

    start = time.perf_counter()
    log = train_arm(
        model,
        processor,
        features,
        train_settings,
        work / "runs" / name,
        progress=False,
        callbacks=[LossPrinter(name)],
    )
    train_seconds = time.perf_counter() - start
    arm_dir = work / "arms" / name
    model.save_pretrained(arm_dir)
    processor.save_pretrained(arm_dir)
    gen = {
        "batch_size": settings.eval_batch_size,
        "max_new_tokens": settings.max_new_tokens,
        "progress": False,
    }
    result = generate_answers(model, processor, test, **gen)
    probe_json = (work / "probe.json").read_bytes()
    probe_rows = json.loads(probe_json)
    probe = generate_answers(model, processor, probe_samples(probe_rows), **gen) if probe_rows else None
    closed_loop = _drive_arm(model, processor, arm, settings)
    out = {
        "arm": arm,
        "train_seed": train_seed,
        "texts": result.texts,
        "probe_texts": probe.texts if probe is not None else [],
        "closed_loop_episodes": closed_loop,
        "decode_steps": result.decode_steps,
        "generation_seconds": result.seconds,
        "train_seconds": train_seconds,
        "final_train_loss": final_loss(log),
        "log_history": log,
        "parameters": count_parameters(model),
        "mean_tokens_per_sample": float(np.mean([len(f["input_ids"]) for f in features])),
        "fingerprint": fingerprint,
        "train_fingerprint": train_fingerprint,
        # what the fingerprints hold: `--resume` names what differs before it would train this run again
        "settings": _fingerprint_settings(settings.to_dict()),
        "data_files": json.loads((work / "data" / "meta.json").read_text(encoding="utf-8"))["files"],
        # the probe its probe_texts answer: `--resume` does not pair them with other probe rows
        "probe_sha256": hashlib.sha256(probe_json).hexdigest(),
        "code": code,  # what made it: `--resume` reuses it only with the same code
    }
    _write_arm_result(work, name, out)  # last
    print(f"  [{name:15s}] done: train {train_seconds:.0f} s, eval {result.seconds:.1f} s", flush=True)
    return out


def _drive(policies: Sequence, settings: DemoSettings, progress: bool = False) -> list:
    """Every policy's episodes on the demo's closed-loop scenarios and seeds (the same seeds for every arm and
    seed); `summarize_closed_loop` summarises them over all training seeds."""
    from .driving.closed_loop import EpisodeSettings, drive_episodes

    return drive_episodes(
        policies,
        settings.closed_loop_scenarios,
        settings.closed_loop_episodes,
        seed=settings.closed_loop_seed,
        settings=EpisodeSettings(n_steps=settings.closed_loop_steps),
        progress=progress,
    )


# ----------------------------------------------------------------------------------------------------------
# Reporting
def _count(value) -> str:
    """A count, or a mean count over seeds (one decimal)."""
    if isinstance(value, float) and not value.is_integer():
        return fmt(value, 1)
    return "n/a" if value is None else str(int(value))


def _x100(value):
    """A 0-1 score (BLEU-4) on the paper's 0-100 scale (Table II: 27.37), so that 2 decimals keep its differences
    (0.2669 and 0.2737 were both "0.27"); None stays None."""
    return None if value is None else 100.0 * value


def _accuracies(metrics: dict, prefix: str) -> str:
    return " | ".join(fmt(metrics.get(f"{prefix}_acc_{d}"), 1) for d in ("0.1", "0.5", "1", "5"))


def _headline(metrics: dict, key: str) -> str:
    """`metric_with_ci` of a headline metric, and with several training seeds of which fewer than all have it (a
    seed whose answers gave no such field), how many do: the value is the mean over those, its t-interval over
    those too, and with one of them no interval (the bootstrap CI over test samples, which `metric_with_ci`
    falls back to, had stood in the brackets that results.md says are t-intervals over the seeds)."""
    seeds = metrics.get(f"{key}_seeds")
    if not seeds or len(seeds) < 2:
        return metric_with_ci(metrics, key)
    finite = sum(finite_number(v) is not None for v in seeds)
    if finite == len(seeds):
        return metric_with_ci(metrics, key)
    cell = metric_with_ci(metrics, key) if finite > 1 else fmt(metrics.get(key))
    return f"{cell} ({finite} of {len(seeds)} seeds)"


def _parsed_counts_note(arms: dict, fields: tuple[str, str], figures: str, why: str) -> list[str]:
    """results.md's note that `figures` ("... is" / "... are") are over each arm's parsed samples of `fields`, with the counts, where the
    arms' counts differ (`[]` where they are equal)."""
    counts = {arm: tuple((m.get("field_evaluated") or {}).get(k) for k in fields) for arm, m in arms.items()}
    if len(set(counts.values())) <= 1:
        return []
    listed = ", ".join(f"{arm} {_count(a)} / {_count(b)}" for arm, (a, b) in counts.items())
    return ["", f"{figures} over each arm's parsed samples (N for {' / '.join(fields)}: {listed}): {why}"]


def results_markdown(results: dict) -> str:
    arms = results["arms"]
    lines = ["# DriveCode demo results", ""]
    data = results["data"]
    lines += [
        f"Data: highway-env, rule-based IDM/MOBIL ego; {data['n_train']} train / {data['n_test']} test samples "
        f"({data['n_eval']} evaluated), split by episode; scenarios {', '.join(data['scenarios'])}.",
        f"Model: Llama from scratch, {results['parameters']:,} parameters, same initialisation and "
        f"{results['settings']['train']['max_steps']} AdamW steps (batch {results['settings']['train']['batch_size']}) per arm.",
        (
            f"Brackets: 95 % t-interval over {results['settings']['train_seeds']} training seeds (values are means "
            "over seeds; results.json also has bootstrap CIs over test samples, each with all its seeds, for the "
            "RMSEs and the waypoint L2). A "
            "t-interval over few seeds can pass a bound of its metric: it is cut there (errors at 0, the driving "
            "score at 0 and 1), which keeps its 95 %."
            if results["settings"].get("train_seeds", 1) > 1
            else "Brackets: bootstrap 95 % CI over test samples (one training seed: `--train-seeds N` for more)."
        ),
    ]
    if results.get("reused_other_code"):
        lines += [
            "",
            "**Mixed code:** arm runs made by other code than the rest of these results (the anchors, the "
            f"evaluation), reused with `--reuse-other-code`: {_other_code_message(results['reused_other_code'])}.",
        ]
    lines += [
        "",
        "## Control signals (paper Table I)",
        "",
        "| arm | speed RMSE (m/s) | speed A0.1 | A0.5 | A1.0 | A5.0 | steer RMSE (deg) | steer A0.1 | A0.5 | A1.0 | A5.0 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        lines.append(
            f"| {arm} | {_headline(m, 'speed_rmse')} | {_accuracies(m, 'speed')} | {_headline(m, 'steer_rmse')} | "
            f"{_accuracies(m, 'steer')} |"
        )
    # Each arm's RMSE and A_delta leave out the samples it did not answer (as the paper's N per arm do): an arm that
    # failed on a hard sample (a lane change's 25 degrees) looks better for it, so say where the counts differ.
    lines += _parsed_counts_note(
        arms,
        ("speed", "steer"),
        "RMSE and A_δ are",
        "a sample an arm did not answer is left out of its figures, so the arms are compared on the same samples "
        "only in the paired bootstrap below.",
    )
    lines += [
        "",
        "## Trajectory (paper Table II L2; ‖e‖₂/N as in Tables III, A6 and A1's DriveGPT4-V2 rows)",
        "",
        "| arm | waypoint L2 (m) | heading error (deg) | accel RMSE | speed ‖e‖₂/N | waypoint ‖e‖₂/N | parse failures |",
        "|---|---|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        lines.append(
            f"| {arm} | {_headline(m, 'waypoint_l2')} | {_headline(m, 'heading_error')} | {fmt(m.get('accel_rmse'))} | "
            f"{fmt(m.get('speed_norm_l2'), 4)} | {fmt(m.get('waypoint_norm_l2'), 4)} | {_count(m.get('parse_failures'))} / {m.get('n')} |"
        )
    # ||e||_2 / N is over each arm's parsed samples: the same errors give a larger value at a smaller N (1 / sqrt(N)),
    # so an arm that parsed fewer samples would look worse on it for that reason alone.
    lines += _parsed_counts_note(
        arms,
        ("speed", "waypoints"),
        "‖e‖₂/N is",
        "for the same errors it is larger at a smaller N, so it compares arms only at equal N.",
    )
    several = results["settings"].get("train_seeds", 1) > 1
    over = (
        "over test samples, each with all its seeds; n: samples x seeds" if several else "over test samples"
    )
    # The arm the comparisons subtract from, as `run_demo` picks it (its keys read "<reference>_vs_<arm>").
    ref = "drivecode" if "drivecode" in arms else next(iter(arms))
    lines += [
        "",
        f"## Paired bootstrap ({ref} minus other arm; negative = {ref} better; {over})",
        "",
    ]
    lines += [
        "| comparison | metric | difference | 95 % CI | CI excludes 0 | n |",
        "|---|---|---|---|---|---|",
    ]
    for name, comparison in results["paired"].items():
        for metric, r in comparison.items():
            if "error" in r:
                lines.append(f"| {name} | {metric} | n/a | n/a | n/a | {r['n']} |")
                continue
            low, high = r["ci"]
            lines.append(
                f"| {name} | {metric} {r['statistic']} | {fmt(r['diff'])} | [{fmt(low)}, {fmt(high)}] | "
                f"{'yes' if high < 0 or low > 0 else 'no'} | {r['n']} |"
            )
    if results.get("paired_seeds"):
        lines += ["", f"## Paired over training seeds ({ref} minus other arm, per seed; t-interval)", ""]
        lines += ["| comparison | metric | per-seed differences | mean | 95 % CI |", "|---|---|---|---|---|"]
        for name, comparison in results["paired_seeds"].items():
            for metric, r in comparison.items():
                diffs = ", ".join(fmt(d) for d in r["diffs"])
                lines.append(
                    f"| {name} | {metric} | {diffs} | {fmt(r['mean'])} | [{fmt(r['ci'][0])}, {fmt(r['ci'][1])}] |"
                )
    lines += _by_origin_markdown(results.get("by_origin"), several)
    lines += _probe_markdown(results.get("probe"))
    lines += _closed_loop_markdown(results.get("closed_loop"), several)
    situations = results["data"].get("situations")
    if situations:
        lines += ["", "## Training data mix", ""]
        lines.append(
            "Origin: "
            + ", ".join(f"{k} {v}" for k, v in situations["origin"].items())
            + ". Labelled action: "
            + ", ".join(f"{k} {v}" for k, v in situations["action"].items())
            + "."
        )
    lines += ["", "## Efficiency and text", ""]
    lines += [
        "| arm | decode steps / answer | ms / answer | train s | BLEU-4 (x100) | CIDEr |",
        "|---|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        lines.append(
            f"| {arm} | {fmt(m.get('mean_decode_steps'), 1)} | {fmt(m.get('ms_per_answer'), 1)} | "
            f"{fmt(m.get('train_seconds'), 0)} | {fmt(_x100(m.get('bleu4')), 2)} | {fmt(m.get('cider'), 3)} |"
        )
    tokenizers = sorted({str(m.get("text_tokenizer")) for m in arms.values() if m.get("text_tokenizer")})
    if tokenizers:
        lines += [
            "",
            f"BLEU-4 / CIDEr: pycocoevalcap, tokenised with {', '.join(tokenizers)} (PTB needs Java).",
        ]
    lines += ["", "See `results.json` for every metric, bucket and interval.", ""]
    return "\n".join(lines)


def _by_origin_markdown(by_origin: dict | None, several_seeds: bool = True) -> list[str]:
    if not by_origin:
        return []
    lines = [
        "",
        "## Errors by situation (test samples grouped by origin)",
        "",
        "`expert`: the plain expert; `lead`: a leader placed ahead; `recovery`: the ego pushed off its lane centre; "
        "`lead+recovery`: both (docs/data.md). "
        + ("Means over training seeds. " if several_seeds else "")
        + "A lane change's first steering command (up to ~25 degrees) weighs heavily on the steering RMSE of the "
        "group it falls in.",
        "",
        "| arm | origin | n | speed RMSE | steer RMSE | waypoint L2 |",
        "|---|---|---|---|---|---|",
    ]
    for arm, groups in by_origin.items():
        for origin, m in groups.items():
            lines.append(
                f"| {arm} | {origin} | {m['n']} | {_by_origin_cell(m, 'speed_rmse')} | "
                f"{_by_origin_cell(m, 'steer_rmse')} | {_by_origin_cell(m, 'waypoint_l2')} |"
            )
    return lines


def _by_origin_cell(m: dict, key: str) -> str:
    """A group's mean over seeds, and, where fewer seeds than all have it (one parsed no such field in the group),
    how many, as the headline tables say (it had read as the mean over every seed)."""
    seeds = m.get(f"{key}_seeds")
    finite = sum(finite_number(v) is not None for v in seeds or [])
    if not seeds or len(seeds) < 2 or finite == len(seeds):
        return fmt(m[key])
    return f"{fmt(m[key])} ({finite} of {len(seeds)} seeds)"


def _probe_markdown(probe: dict | None) -> list[str]:
    if not probe:
        return []
    lines = [
        "",
        "## Number sensitivity (how the answer moves when one number of the prompt moves)",
        "",
        "Per probe scene, the slope of the answer against the varied number; mean over scenes. The expert is the "
        "rule-based driver on the very same scenes. Ratio 1.0 = reacts as strongly as the expert.",
        "",
        "| arm | probe | response | expert | ratio to expert | scenes |",
        "|---|---|---|---|---|---|",
    ]
    for arm, families in probe.items():
        for family, r in families.items():
            ci = r.get("ratio_seed_ci")
            ratio = fmt(r["ratio"], 2)
            if ci and ci[0] is not None and math.isfinite(ci[0]):
                ratio += f" [{fmt(ci[0], 2)}, {fmt(ci[1], 2)}]"
            lines.append(
                f"| {arm} | {family} ({r['unit']}) | {fmt(r['model'])} | {fmt(r['expert'])} | {ratio} | "
                f"{_probe_scenes(r)} |"
            )
    return lines


def _probe_scenes(r: dict) -> str:
    """The probe's scene count, or its range over the seeds where they measured different scenes."""
    seeds = r.get("n_scenes_seeds")
    return str(r["n_scenes"]) if not seeds else f"{min(seeds)}-{max(seeds)} (by seed)"


def _closed_loop_markdown(closed: dict | None, several_seeds: bool = True) -> list[str]:
    if not closed:
        return []
    lines = [
        "",
        "## Closed loop (highway-env; same episode seeds for every policy and training seed)",
        "",
        "fallback: the fraction of an episode's steps whose answer the controller could not use (it then follows"
        " the lane centre and brakes gently; docs/driving.md), averaged over episodes. Brackets: bootstrap 95 % CI"
        " over episodes"
        + (
            " (all training seeds pooled, an episode resampled with all its seeds); seed CI: t-interval over seeds,"
            " cut at 0 and 1 (the range of the score)."
            " episodes.png draws the arms of training seed 0 only."
            if several_seeds
            else " (one training seed: no seed CI)."
        ),
        "",
        "| policy | split | episodes | driving score | seed CI | route completion | collision | success | fallback |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, summary in closed.items():
        if name == "paired":
            continue
        for split in ("in_distribution", "out_of_distribution"):
            s = summary.get(split)
            if not s:
                continue
            seed_ci = s.get("driving_score_seed_ci")
            seed_txt = (
                f"[{fmt(seed_ci[0], 2)}, {fmt(seed_ci[1], 2)}]"
                if seed_ci and seed_ci[0] is not None and math.isfinite(seed_ci[0])
                else "–"
            )
            lines.append(
                f"| {name} | {split.replace('_', ' ')} | {s['n_episodes']} | "
                f"{metric_with_ci(s, 'driving_score', 2, over_seeds=False)} | "
                f"{seed_txt} | {fmt(s['route_completion'], 2)} | {fmt(s['collision'], 2)} | "
                f"{fmt(s['success'], 2)} | {fmt(s.get('fallback_rate'), 2)} |"
            )
    paired = closed.get("paired") or {}
    if paired:
        lines += [
            "",
            "| comparison | split | driving-score difference | 95 % CI | pairs |",
            "|---|---|---|---|---|",
        ]
        for name, comparison in paired.items():
            for split, r in comparison.items():
                ci = r["ci"]
                lines.append(
                    f"| {name} | {split.replace('_', ' ')} | {fmt(r['diff'], 3)} | "
                    f"[{fmt(ci[0], 3)}, {fmt(ci[1], 3)}] | {r['n']} |"
                )
    return lines


_ARM_STYLES = {
    "drivecode": ("tab:red", "o"),
    "text": ("tab:blue", "s"),
    "xval": ("tab:green", "^"),
    "variant": ("tab:orange", "D"),
    "variant2": ("tab:purple", "v"),
}
_SPARE_STYLES = [("tab:brown", "P"), ("tab:pink", "X"), ("tab:olive", "<"), ("tab:cyan", ">")]


def _arm_styles(arms) -> dict[str, tuple[str, str]]:
    """A colour and marker per arm, no two alike (`variant` and `variant2` had both been grey crosses)."""
    others = [arm for arm in arms if arm not in _ARM_STYLES]
    spare = {
        arm: _SPARE_STYLES[k] if k < len(_SPARE_STYLES) else ("tab:gray", f"${k}$")
        for k, arm in enumerate(others)
    }
    return {arm: _ARM_STYLES.get(arm) or spare[arm] for arm in arms}


def plot_trajectories(
    path: Path, targets: Sequence[dict], parsed: dict[str, Sequence], n: int = 4
) -> Path | None:
    """Ground-truth waypoints against each arm's, for `n` test samples (the paper's qualitative figure)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.lines import Line2D
    except ImportError:  # plotting is optional
        return None
    # Samples at spread quantiles of lateral motion: a straight one, a drift, a lane change, an extreme one.
    order = sorted(range(len(targets)), key=lambda i: abs(targets[i]["waypoints"][-1][1]))
    quantiles = np.linspace(0.5, 0.99, n) if len(order) > n else np.linspace(0, 1, len(order))
    chosen = sorted({order[int(q * (len(order) - 1))] for q in quantiles})
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 4.2), squeeze=False)
    styles = _arm_styles(parsed)
    for ax, index in zip(axes[0], chosen):
        gt = np.asarray(targets[index]["waypoints"])
        ax.plot(gt[:, 1], gt[:, 0], "k-", marker="*", ms=9, lw=2, label="ground truth")
        missing = []
        for arm, answers in parsed.items():
            answer = answers[index]
            color, marker = styles[arm]
            if answer.waypoints is None:
                missing.append(arm)
                continue
            pred = np.asarray(answer.waypoints)
            ax.plot(pred[:, 1], pred[:, 0], color=color, marker=marker, lw=1.2, alpha=0.85, label=arm)
        if missing:  # an arm whose answer had no parsable waypoints is named, not silently left out
            ax.text(0.02, 0.02, "no waypoints: " + ", ".join(missing), transform=ax.transAxes, fontsize=7)
        # At least a lane's width either side, so centimetre wiggles of a straight drive do not fill the panel.
        lateral = max([2.0] + [abs(y) * 1.1 for line in ax.get_lines() for y in line.get_xdata()])
        ax.set_xlim(-lateral, lateral)
        ax.set_title(f"test sample {index}", fontsize=9)
        ax.set_xlabel("y, right of ego (m)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("x, ahead of ego (m)")
    # One legend for every arm, whichever panel it appears in.
    handles = [Line2D([], [], color="k", marker="*", ms=9, lw=2, label="ground truth")]
    for arm in parsed:
        color, marker = styles[arm]
        handles.append(Line2D([], [], color=color, marker=marker, lw=1.2, label=arm))
    axes[0][0].legend(handles=handles, fontsize=8, loc="upper left")
    fig.suptitle("Predicted 3 s trajectories (ego frame) on held-out episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_closed_loop(path: Path, episodes: Sequence, settings: DemoSettings) -> Path | None:
    """`episodes.png`: the first closed-loop episode of each scenario, every arm of training seed 0 and the anchors
    (one seed keeps the lines apart; with several, the figure says which seed it draws)."""
    from .driving.closed_loop import plot_episodes

    note = None
    if settings.train_seeds > 1:
        note = (
            f"arms of training seed 0 (of {settings.train_seeds}); results.md averages the closed loop over "
            "every seed"
        )
    return plot_episodes(
        path,
        [e for e in episodes if e.train_seed == 0],
        policies=[*settings.arms, "expert", "constant"],
        note=note,
    )


def print_tables(results: dict) -> None:
    print()
    print(results_markdown(results))


# ----------------------------------------------------------------------------------------------------------
def summarize_closed_loop(episodes: Sequence, seeds_of: dict[str, list[int]], settings: DemoSettings) -> dict:
    """Per policy: episode means with bootstrap CIs over all its episodes (all seeds pooled; an episode is
    resampled with all its training seeds), in and out of distribution (in: the training `scenarios`), plus the per-seed driving scores with a
    t-interval over seeds; and paired reference-minus-other driving-score differences over matching (training
    seed, scenario, episode) triples, resampled the same way (the reference arm as `run_demo` picks it: drivecode,
    or the first arm of a run without it)."""
    from .driving.closed_loop import seed_grid, summarize
    from .evaluation.comparison import seeds_bootstrap_ci, seeds_statistic

    out: dict = {}
    for name in dict.fromkeys(e.policy for e in episodes):
        mine = [e for e in episodes if e.policy == name]
        summary = summarize(mine, n_bootstrap=settings.n_bootstrap, seed=0)
        for split, keep in (("in_distribution", True), ("out_of_distribution", False)):
            part = [e for e in mine if (e.scenario in settings.scenarios) == keep]
            summary[split] = summarize(part, settings.n_bootstrap, 0) if part else None
            if part and name in seeds_of:
                per_seed = [
                    finite_mean([e.driving_score for e in part if e.train_seed == k]) for k in seeds_of[name]
                ]
                summary[split]["driving_score_seeds"] = per_seed
                summary[split]["driving_score_seed_ci"] = seed_interval(per_seed, (0.0, 1.0))
        out[name] = summary
    paired = {}
    # (a run without a drivecode arm had been compared against it: "drivecode_vs_<arm>", NaN on 0 pairs each)
    reference = "drivecode" if "drivecode" in settings.arms else settings.arms[0]
    ref = {(e.train_seed, e.scenario, e.seed): e.driving_score for e in episodes if e.policy == reference}
    for other in out:
        if other == reference or other not in seeds_of:
            continue
        comparison = {}
        for split, keep in (("in_distribution", True), ("out_of_distribution", False)):
            pairs = [
                (e, ref[key] - e.driving_score)
                for e in episodes
                if e.policy == other
                and (e.scenario in settings.scenarios) == keep
                and (key := (e.train_seed, e.scenario, e.seed)) in ref
            ]
            grid = seed_grid([e for e, _ in pairs], [d for _, d in pairs])
            comparison[split] = {
                "diff": seeds_statistic(grid),
                "ci": seeds_bootstrap_ci(grid, n_bootstrap=settings.n_bootstrap, seed=0),
                "n": len(pairs),
            }
        paired[f"{reference}_vs_{other}"] = comparison
    out["paired"] = paired
    return out


def _other_code_message(other: dict[str, list[str]]) -> str:
    """`name (difference; ...), ...` of the saved arm runs `other` (name -> `code_differences`), runs that differ
    alike grouped."""
    groups: dict[tuple[str, ...], list[str]] = {}
    for name, changed in other.items():
        groups.setdefault(tuple(changed), []).append(name)
    return "; ".join(f"{', '.join(names)} ({'; '.join(changed)})" for changed, names in groups.items())


def _saved_arm_runs(
    work: Path,
    settings: DemoSettings,
    tasks: list[tuple[str, int]],
    data_files: dict,
    code: dict,
    probe_sha256: str | None = None,
) -> tuple[dict, list, dict[str, list[str]]]:
    """The saved runs `--resume` would take for `tasks` with these data files' digests: those to reuse
    (task -> result), those to drive again (trained alike, other closed-loop settings) and, of both, those made by
    other code than `code` (name -> `code_differences`). Given `probe_sha256` (of `work/probe.json`), a run whose
    probe answers are to another probe (other code's probe scenes, recorded since runs record it) is none of
    them: trained again, as a run on other data is (its answers had been paired with these probe rows)."""
    from .code_version import code_differences

    runs: dict[tuple[str, int], dict] = {}
    redrive: list[tuple[str, int]] = []
    other_code: dict[str, list[str]] = {}
    for task in tasks:
        fingerprint = arm_run_fingerprint(settings, data_files, *task)
        saved = _saved_arm_run(
            work, *task, fingerprint, arm_run_fingerprint(settings, data_files, *task, closed_loop=False)
        )
        if saved is None:
            continue
        if probe_sha256 is not None and saved.get("probe_sha256") not in (None, probe_sha256):
            continue
        changed = code_differences(saved.get("code"), code)
        if changed:
            other_code[arm_dir_name(*task)] = changed
        if saved.get("fingerprint") == fingerprint:
            runs[task] = saved
        else:  # trained with these settings, driven with other closed-loop settings
            redrive.append(task)
    return runs, redrive, other_code


def _other_code_error(work: Path, other_code: dict[str, list[str]]) -> ValueError:
    return ValueError(
        f"demo --resume: {len(other_code)} saved arm run(s) in {work / 'arms'} were made by other code than "
        f"this call's: {_other_code_message(other_code)}. Reusing them would put figures of different code "
        "into one table. Run again with --overwrite instead of --resume (run_demo(..., overwrite=True)) to train "
        "them again (replacing them), or add "
        "--reuse-other-code (run_demo(..., reuse_other_code=True)) to reuse them anyway; results.json and "
        "results.md then name them"
    )


# The settings the `drivecode demo` command line sets, by their options' names in `--resume`'s messages.
_SETTING_OPTIONS = {
    "train.max_steps": "--steps",
    "n_episodes": "--episodes",
    "seed": "--seed",
    "extra_train_data": "--extra-data",
}


def _flat_settings(settings: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in settings.items():
        if isinstance(value, dict) and value:
            flat.update(_flat_settings(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _setting_differences(before: dict, now: dict) -> list[str]:
    """`option old -> new` for each training setting (not the closed loop's) that differs."""
    old = _flat_settings(_fingerprint_settings(before, closed_loop=False))
    new = _flat_settings(_fingerprint_settings(now, closed_loop=False))
    return [
        f"{_SETTING_OPTIONS.get(key, key)} {old.get(key, '(none)')} -> {new.get(key, '(none)')}"
        for key in sorted(set(old) | set(new))
        if old.get(key, "(none)") != new.get(key, "(none)")
    ]


def _replaced_arm_runs(
    work: Path,
    settings: DemoSettings,
    tasks: list[tuple[str, int]],
    data_files: dict,
    probe_sha256: str | None = None,
    results_settings: dict | None = None,
) -> dict[str, list[str]]:
    """The finished saved runs of `tasks` that `--resume` would not reuse (nor drive again) and so would train
    again, replacing them: name -> what differs (each setting `old -> new`, the data files, the probe), read from
    what the run records, else from `results_settings` (the output's results.json's) where they reproduce its
    fingerprint (runs saved before runs recorded their settings)."""
    now = settings.to_dict()
    replaced: dict[str, list[str]] = {}
    for task in tasks:
        name = arm_dir_name(*task)
        path = work / "arms" / f"{name}.json"
        try:
            saved = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(saved, dict) or not (work / "arms" / name).is_dir():
            continue  # no finished run (a crash between its weights and its result): nothing to lose
        train = arm_run_fingerprint(settings, data_files, *task, closed_loop=False)
        if saved.get("fingerprint") == arm_run_fingerprint(settings, data_files, *task) or (
            saved.get("train_fingerprint") == train
        ):
            if probe_sha256 is None or saved.get("probe_sha256") in (None, probe_sha256):
                continue  # reused, or driven again
            replaced[name] = ["its probe answers are to other probe scenes than work/probe.json"]
            continue
        why: list[str] = []
        if isinstance(saved.get("settings"), dict):
            why += _setting_differences(saved["settings"], now)
            if isinstance(saved.get("data_files"), dict) and saved["data_files"] != data_files:
                files = sorted(set(saved["data_files"]) | set(data_files))
                changed = [f for f in files if saved["data_files"].get(f) != data_files.get(f)]
                why.append(f"the data ({', '.join(changed)} in work/data)")
        elif results_settings is not None and saved.get("train_fingerprint") == _fingerprint_of(
            results_settings, data_files, *task, closed_loop=False
        ):
            why += _setting_differences(results_settings, now)
        replaced[name] = why or ["other settings or data (which, the run does not record)"]
    return replaced


def _replaced_error(work: Path, replaced: dict[str, list[str]]) -> ValueError:
    return ValueError(
        f"demo --resume: {len(replaced)} finished arm run(s) in {work / 'arms'} were made with other settings or "
        f"data than this call's, so resuming would train them again and replace them: "
        f"{_other_code_message(replaced)}. Run with the settings they were made with to reuse them, or add "
        "--overwrite (run_demo(..., overwrite=True)) to train them again, replacing them (the runs that match "
        "are reused all the same)"
    )


def _results_settings(work: Path) -> dict | None:
    """The "settings" of the demo results.json beside `work` (the output's last finished call), else None."""
    try:
        settings = json.loads((work.parent / "results.json").read_text(encoding="utf-8"))["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return settings if isinstance(settings, dict) else None


def _refuse_other_code_first(
    work: Path,
    settings: DemoSettings,
    tasks: list[tuple[str, int]],
    code: dict,
    reuse_other_code: bool = False,
    overwrite: bool = False,
) -> None:
    """`--resume` over saved arm runs made by other code (unless `reuse_other_code`), or over finished ones that
    it would train again with other settings (unless `overwrite`), is refused before the data is generated again
    (a minute of the full demo's, which then rewrote `work/data`, the probe and the tokenizer, to refuse all the
    same): the runs checked are those that match the data already in `work/data` (whose digests they were trained
    on). `_arm_runs` checks again on the data generated now."""
    try:
        data_files = json.loads((work / "data" / "meta.json").read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # no earlier data: no saved run can match it
    other_code = _saved_arm_runs(work, settings, tasks, data_files, code)[2]
    if other_code and not reuse_other_code:
        raise _other_code_error(work, other_code)
    replaced = _replaced_arm_runs(work, settings, tasks, data_files, results_settings=_results_settings(work))
    if replaced and not overwrite:
        raise _replaced_error(work, replaced)


def _arm_runs(
    work: Path,
    settings: DemoSettings,
    tasks: list[tuple[str, int]],
    resume: bool,
    reuse_other_code: bool = False,
    overwrite: bool = False,
) -> dict:
    """Every `(arm, training seed)` run, in `tasks` order: reused from `work/arms/` with `resume` when an earlier
    call finished it with the same fingerprint, else trained, evaluated, probed and driven in worker processes.
    With `resume`, a finished saved run that would be trained again (other settings, data or probe) is refused
    (`ValueError` naming each run and what differs), unless `overwrite`: then each is named as it is replaced.

    A saved run made by other code (`code_version.code_fingerprint`: this package's version and source, torch,
    transformers, highway-env), or by a version that did not record its code, is not reused: `ValueError` naming
    the runs and what changed, before anything is trained; `reuse_other_code=True` reuses it all the same, said on
    stderr (`run_demo` names such runs in results.json and results.md)."""
    from .code_version import code_fingerprint

    code = code_fingerprint()
    data_files = json.loads((work / "data" / "meta.json").read_text())["files"]
    fingerprints = {(arm, k): arm_run_fingerprint(settings, data_files, arm, k) for arm, k in tasks}
    train_fingerprints = {
        (arm, k): arm_run_fingerprint(settings, data_files, arm, k, closed_loop=False) for arm, k in tasks
    }
    runs: dict[tuple[str, int], dict] = {}
    redrive: list[tuple[str, int]] = []
    if resume:
        try:
            probe = hashlib.sha256((work / "probe.json").read_bytes()).hexdigest()
        except FileNotFoundError:
            probe = None
        runs, redrive, other_code = _saved_arm_runs(work, settings, tasks, data_files, code, probe)
        if other_code and not reuse_other_code:
            raise _other_code_error(work, other_code)
        replaced = _replaced_arm_runs(work, settings, tasks, data_files, probe, _results_settings(work))
        if replaced and not overwrite:
            raise _replaced_error(work, replaced)
        for name, why in replaced.items():
            print(f"      replacing the finished arm run {name} (--overwrite): {'; '.join(why)}", flush=True)
        if other_code:
            print(
                f"demo --resume: reusing {len(other_code)} arm run(s) made by other code than this call's "
                f"(--reuse-other-code): {_other_code_message(other_code)}",
                file=sys.stderr,
                flush=True,
            )
        if runs:
            names = ", ".join(arm_dir_name(*task) for task in runs)
            print(f"      reusing {len(runs)} finished arm run(s) from {work / 'arms'}: {names}", flush=True)
        if redrive:
            names = ", ".join(arm_dir_name(*task) for task in redrive)
            print(
                f"      reusing the weights, answers and probe of {len(redrive)} arm run(s) whose closed-loop "
                f"settings differ, to drive again: {names}",
                flush=True,
            )
    todo = [task for task in tasks if task not in runs and task not in redrive]
    print(
        f"[2/5] training, evaluating, probing and driving {len(todo)} arm runs ({', '.join(settings.arms)} x "
        f"{settings.train_seeds} training seed(s); {settings.jobs} parallel jobs)"
        + (f"; driving {len(redrive)} trained arm run(s) again" if redrive else ""),
        flush=True,
    )
    calls = [(_run_arm if task in todo else _redrive_arm, task) for task in tasks if task not in runs]

    def args(task: tuple[str, int]) -> tuple:
        return task[0], str(work), settings, task[1], fingerprints[task], train_fingerprints[task]

    if settings.jobs > 1 and calls:
        with ProcessPoolExecutor(max_workers=settings.jobs, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(fn, *args(task)): task for fn, task in calls}
            for future in as_completed(futures):
                runs[futures[future]] = future.result()
    else:
        for fn, task in calls:
            runs[task] = fn(*args(task))
    # Arm order, not finishing order: the tables do not depend on which worker finished first.
    runs = {task: runs[task] for task in tasks}
    return runs


# A generated sample id: `{scenario}-s{seed}-e{episode}-t{step}{suffix}` (suffix `-dagger` for DAgger rows).
_SAMPLE_ID_RE = re.compile(r"((.+)-s(-?\d+)-e(\d+))-t\d+")


def _env_episode(sample_id: str) -> tuple[str, int] | None:
    """`(scenario, env seed)` of the episode a sample id names: `seed * 1_000_003 + episode` for a generated row
    (`generate_dataset`), `seed + episode` for a DAgger row (`...-dagger`, as the closed loop seeds its
    episodes); None for another id."""
    match = _SAMPLE_ID_RE.match(sample_id)
    if match is None:
        return None
    seed, episode = int(match.group(3)), int(match.group(4))
    env_seed = seed + episode if sample_id.endswith("-dagger") else seed * 1_000_003 + episode
    return match.group(2), env_seed


def _add_train_rows(
    data_dir: Path, samples: list[dict], extra: str | os.PathLike, driven: set[tuple[str, int]] = frozenset()
) -> list[dict]:
    """`samples` plus the train rows of the data folder `extra` whose ids they lack, rewritten into `data_dir`.

    A `drivecode dagger` folder made from the demo's own data thus adds exactly its DAgger rows. The folder is
    checked as `load_driving_dataset` checks it (meta.json digests); its test rows are never used, nor may a row
    come from a test episode or from a DAgger episode the closed loop drives (`driven`: `(scenario, env seed)`)."""
    from .data.dataset_io import finish_dataset_write, read_dataset_rows, start_dataset_write
    from .data.highway import situation_counts

    extra = Path(extra).expanduser()
    rows = read_dataset_rows(extra, "train")
    no_id = next((i for i, r in enumerate(rows) if r.get("id") is None), None)
    if no_id is not None:  # the test-episode check below reads each row's episode from its id
        raise ValueError(f"demo: extra_train_data {extra}/train.json: row {no_id} has no 'id'")
    rows = [{**r, "id": str(r["id"])} for r in rows]  # ids may be ints in LLaVA files
    known = {s["id"] for s in samples}
    added = [{**r, "split": "train"} for r in rows if r["id"] not in known]
    if not added:
        raise ValueError(f"demo: extra_train_data {extra} adds no train row the generated data lacks")
    # A folder of other settings (e.g. longer episodes from the same env seeds) can hold more states of an
    # episode the demo tests on: training on them would leak the test split.
    # Compared by the simulator episode (scenario, env seed), as ids of DAgger rows and generated rows of other
    # seeds spell the same episode differently (DAgger episode 0 on seed 4 is generated episode 4 of seed 0).
    test_episodes = {_env_episode(s["id"]) for s in samples if s["split"] == "test"} - {None}
    leaked = [r["id"] for r in added if _env_episode(r["id"]) in test_episodes]
    if leaked:
        raise ValueError(
            f"demo: extra_train_data {extra} holds {len(leaked)} rows of episodes the demo tests on (first: "
            f"{leaked[0]}); make it from the demo's own data (`drivecode dagger --data OUTPUT/work/data`)"
        )
    # DAgger rows (`{scenario}-s{seed}-e{episode}-t{step}-dagger`) come from env seed `seed + episode`, as the
    # closed loop's episodes do: one labelled on a seed the closed loop drives would be its own evaluation.
    dagger = [(r["id"], _env_episode(r["id"])) for r in added if r["id"].endswith("-dagger")]
    on_driven = [rid for rid, key in dagger if key is not None and key in driven]
    if on_driven:
        raise ValueError(
            f"demo: extra_train_data {extra} holds {len(on_driven)} DAgger rows of episodes the closed loop drives "
            f"(first: {on_driven[0]}); collect them on other seeds (`drivecode dagger` defaults to 40000)"
        )
    samples = samples + added
    meta = json.loads((data_dir / "meta.json").read_text(encoding="utf-8"))
    train = [s for s in samples if s["split"] == "train"]
    meta["extra_train"] = {"source": str(extra), "rows": len(added)}
    meta["counts"] = {**meta["counts"], "train": len(train), "situations": situation_counts(train)}
    finish_dataset_write(start_dataset_write(data_dir, overwrite=True), data_dir, samples, meta)
    print(f"      + {len(added)} train rows from {extra}", flush=True)
    return samples


def run_demo(
    output_dir: str | os.PathLike,
    settings: DemoSettings | None = None,
    progress: bool = True,
    resume: bool = False,
    overwrite: bool = False,
    reuse_other_code: bool = False,
) -> dict:
    """Runs the whole comparison and writes the artefacts into `output_dir`; returns the results dict.

    `output_dir` must be new, empty or an earlier demo output (`overwrite=True`: any folder), checked first.
    With `resume=True`, an arm run that an earlier call finished in the same `output_dir` with the same settings
    and data (`arm_run_fingerprint`) is reused instead of trained again: a crash after hours of training (in
    the closed loop, the tables, a full disk) costs only the part that had not finished. One that differs only in
    the `CLOSED_LOOP_SETTINGS` keeps its weights, answers and probe, and its saved weights drive the closed loop.
    A saved run made by other code (results.json's `code`: this package's version and source digest, torch,
    transformers, highway-env) or that does not say (saved before runs recorded it) is refused with a `ValueError`
    naming it and what changed, unless `reuse_other_code=True`: then it is reused, and results.json
    (`reused_other_code`) and results.md name it. A finished saved run that `resume=True` would train again (other
    settings, data or probe) is refused too, naming each setting that differs, unless `overwrite=True` (then it is
    trained again and named as it is replaced; the runs that match are reused all the same).

    `results.json` is written before the checkpoint and the plots are put in place (written into a hidden folder and
    drawn into hidden temporary files first; a plot that fails to draw is a `RuntimeWarning`, not the loss of the
    results), then `results.md`: an interruption leaves no checkpoint or plot beside results that do not describe
    it. With `resume=True`, saved runs made by other code are refused before the data is generated again.
    """
    from .cli import _is_demo_output, check_demo_rerun
    from .data.dataset_io import check_output_dir
    from .data.highway import episode_splits

    settings = settings or DemoSettings()
    # Refused before anything is written or generated (it had been refused once the data was generated).
    splits = episode_splits(settings.n_episodes, settings.scenarios, settings.seed, settings.test_fraction)
    if not {"train", "test"} <= set(splits.values()):
        raise ValueError(
            f"demo: {settings.n_episodes} episodes (--episodes) over {len(settings.scenarios)} scenarios give "
            f"{list(splits.values()).count('train')} train and {list(splits.values()).count('test')} test "
            "episodes; use more episodes (every scenario needs two or more for a test split)"
        )
    # (the CLI checked already; the benchmarks that call this did not)
    check_output_dir(
        output_dir, overwrite=overwrite, owned=_is_demo_output, what="output_dir", flag="overwrite=True"
    )
    check_demo_rerun(output_dir, resume=resume, overwrite=overwrite, flags=("resume=True", "overwrite=True"))
    from .code_version import code_differences, code_fingerprint
    from .data import generate_dataset
    from .data.highway import sensitivity_probe_scenes, situation_counts
    from .evaluation.answers import parse_answers
    from .evaluation.metrics import evaluate_predictions, text_metrics
    from .evaluation.probe import probe_responses
    from .training.experiment import build_tokenizer

    if settings.train_seeds < 1:
        raise ValueError(f"demo: train_seeds must be >= 1, got {settings.train_seeds}")
    if reuse_other_code and not resume:
        raise ValueError(
            "demo: reuse_other_code (--reuse-other-code) reuses saved arm runs: it needs resume (--resume)"
        )
    code = code_fingerprint()  # (the code this call runs, read before it trains)
    out = Path(output_dir)
    work = out / "work"
    (work / "arms").mkdir(parents=True, exist_ok=True)
    seeds = list(range(settings.train_seeds))
    tasks = [(arm, k) for k in seeds for arm in settings.arms]
    if resume:
        _refuse_other_code_first(work, settings, tasks, code, reuse_other_code, overwrite)
    t0 = time.perf_counter()

    print(
        f"[1/5] generating data: {settings.n_episodes} episodes x {settings.steps_per_episode} steps "
        f"(placed leaders {settings.interventions.lead_fraction:.0%}, pushed egos "
        f"{settings.interventions.perturb_fraction:.0%} of 6 s segments, pushed copies of "
        f"{settings.interventions.copy_fraction:.0%} of train states) and {settings.probe_scenes} probe scenes",
        flush=True,
    )
    samples = generate_dataset(
        work / "data",
        n_episodes=settings.n_episodes,
        steps_per_episode=settings.steps_per_episode,
        scenarios=settings.scenarios,
        seed=settings.seed,
        test_fraction=settings.test_fraction,
        progress=progress,
        overwrite=True,
        interventions=settings.interventions,
    )
    if settings.extra_train_data:
        driven = {
            (scenario, settings.closed_loop_seed + e)
            for scenario in settings.closed_loop_scenarios
            for e in range(settings.closed_loop_episodes)
        }
        samples = _add_train_rows(work / "data", samples, settings.extra_train_data, driven)
    train = [s for s in samples if s["split"] == "train"]
    test = [s for s in samples if s["split"] == "test"][: settings.max_eval_samples]
    if not train or not test:
        # (A ValueError: the settings' mistake, one line from `drivecode demo`; a RuntimeError was a traceback.)
        raise ValueError(
            f"demo: {settings.n_episodes} episodes (--episodes) over {len(settings.scenarios)} scenarios gave "
            f"{len(train)} train and {len(test)} test samples; use more episodes (every scenario needs two or "
            "more for a test split)"
        )
    probe_rows = sensitivity_probe_scenes(settings.probe_scenes) if settings.probe_scenes > 0 else []
    write_text_atomic(work / "probe.json", json.dumps(probe_rows))
    tokenizer = build_tokenizer(train, settings.vocab_size)
    tokenizer.save_pretrained(work / "tokenizer")
    data_seconds = time.perf_counter() - t0

    runs = _arm_runs(work, settings, tasks, resume, reuse_other_code, overwrite)
    other_code = {
        arm_dir_name(*task): changed
        for task, res in runs.items()
        if (changed := code_differences(res.get("code"), code))
    }

    print("[3/5] evaluating", flush=True)
    targets = [s["targets"] for s in test]
    parsed, errors, per_seed, probes = {}, {}, {}, {}
    for arm in settings.arms:
        per_seed[arm], errors[arm], probes[arm] = [], [], []
        for k in seeds:
            res = runs[(arm, k)]
            answers = parse_answers(res["texts"])
            if k == 0:
                parsed[arm] = answers
            m = evaluate_predictions(answers, targets, n_boot=settings.n_bootstrap, seed=settings.seed)
            m.update(
                text_metrics([p.justification or "" for p in answers], [t["justification"] for t in targets])
            )
            m["mean_decode_steps"] = float(np.mean(res["decode_steps"]))
            m["ms_per_answer"] = 1000.0 * res["generation_seconds"] / len(test)
            m["train_seconds"] = res["train_seconds"]
            m["final_train_loss"] = res["final_train_loss"]
            m["mean_tokens_per_sample"] = res["mean_tokens_per_sample"]
            err = per_sample_errors(answers, targets)
            m.update(rmse_cis(err, settings.n_bootstrap, settings.seed))  # the paper reports RMSE: a CI too
            per_seed[arm].append(m)
            errors[arm].append(err)
            if probe_rows:
                probes[arm].append(
                    probe_responses(probe_rows, parse_answers(res["probe_texts"]), settings.n_bootstrap)
                )
    # (seeds, samples) per metric: the bootstraps resample test samples, each with all its seeds' errors.
    pooled = {arm: {n: np.stack([e[n] for e in errors[arm]]) for n in PAIRED_METRICS} for arm in errors}
    metrics = {
        arm: aggregate_seeds(per_seed[arm], pooled[arm], settings.n_bootstrap, settings.seed)
        for arm in settings.arms
    }
    reference = "drivecode" if "drivecode" in settings.arms else settings.arms[0]
    paired_seeds = paired_over_seeds(per_seed, reference)
    results = {
        "arms": metrics,
        "per_seed": per_seed if len(seeds) > 1 else None,
        "paired": paired_comparisons(pooled, reference, settings.n_bootstrap, settings.seed),
        "paired_seeds": paired_seeds if len(seeds) > 1 else None,
        "probe": {arm: aggregate_probe(probes[arm]) for arm in settings.arms} if probe_rows else None,
        # Where each arm's errors come from: test samples grouped by how their segment was made.
        "by_origin": {
            arm: errors_by_group(errors[arm], [s.get("origin", "expert") for s in test])
            for arm in settings.arms
        },
        "settings": settings.to_dict(),
        "code": code,
        # Arm runs made by other code, reused with `--reuse-other-code` (name -> what differs); None: every figure
        # is this code's.
        "reused_other_code": other_code or None,
        "data": {
            "n_train": len(train),
            "n_test": sum(1 for s in samples if s["split"] == "test"),
            "n_eval": len(test),
            "scenarios": list(settings.scenarios),
            "situations": situation_counts(train),
            "n_probe_prompts": len(probe_rows),
        },
        "parameters": runs[(reference, 0)]["parameters"],
        "timing": {"data_seconds": data_seconds, "total_seconds": None},
        "examples": {arm: runs[(arm, 0)]["texts"][:3] for arm in settings.arms},
        "reference_answers": [s["conversations"][1]["value"] for s in test[:3]],
        "example_prompt": test[0]["conversations"][0]["value"],  # the model card's "Use" example
        "closed_loop": None,
    }

    episodes = []
    if settings.closed_loop_episodes > 0:
        print("[4/5] closed loop: anchors (expert, constant-speed lane keeper)", flush=True)
        from .driving.closed_loop import episodes_from_results
        from .driving.policies import ConstantSpeedPolicy, ExpertPolicy

        for (_arm, k), res in runs.items():
            for e in episodes_from_results({"episodes": res["closed_loop_episodes"]}):
                e.train_seed = k
                episodes.append(e)
        for e in _drive([ExpertPolicy(), ConstantSpeedPolicy()], settings):
            e.train_seed = 0
            episodes.append(e)
        results["closed_loop"] = summarize_closed_loop(
            episodes, {arm: seeds for arm in settings.arms}, settings
        )

    print("[5/5] writing results and checkpoint", flush=True)
    plots = [("trajectories.png", lambda path: plot_trajectories(path, targets, parsed))]
    if episodes:
        plots.append(("episodes.png", lambda path: plot_closed_loop(path, episodes, settings)))
    drawn = _write_results(
        out,
        results,
        plots,
        lambda staged: _write_checkpoint(work / "arms" / reference, staged, results),
        t0,
    )
    print_tables(results)
    written = ["results.json", "results.md", *drawn, "checkpoint"]
    print(
        f"Wrote {', '.join(str(out / name) for name in written)} in {results['timing']['total_seconds']:.0f} s",
        flush=True,
    )
    return results


# Every plot the demo may draw: one this call does not draw is removed, lest an earlier run's pass for this one's.
DEMO_PLOTS = ("trajectories.png", "episodes.png")


def _write_results(out: Path, results: dict, plots: list, write_checkpoint, t0: float) -> list[str]:
    """The plots (`(name, draw(path) -> path or None)`) drawn into hidden temporary files and the checkpoint
    (`write_checkpoint(folder)`, its model card too) into a hidden folder, then `results.json`, the checkpoint and
    the plots put in place, an earlier run's plot not drawn now removed, and `results.md` (as
    `driving.closed_loop.write_results` does): an interruption leaves no checkpoint or plot beside results that do
    not describe it (the checkpoint had been replaced in place before results.json: an interruption between left
    the earlier run's results.json, results.md and plots beside this run's checkpoint and model card), and a plot
    that fails to draw is a `RuntimeWarning`, the results are written. Returns the plots' names drawn."""
    import secrets
    import shutil

    from .atomic_file import draw_staged, remove_stale, writer_tag

    staged: dict[str, Path] = {}  # final name -> the temporary file it was drawn into
    # (through a symlink: staged beside the folder it names, so that the rename stays on its file system)
    checkpoint = Path(os.path.realpath(out / "checkpoint"))
    remove_stale(checkpoint.parent, f".{checkpoint.name}.", ".tmp")  # what a killed call staged
    staged_checkpoint = checkpoint.with_name(f".{checkpoint.name}.{writer_tag()}.{secrets.token_hex(4)}.tmp")
    try:
        for name, draw in plots:
            tmp = draw_staged(out, name, draw, "demo")
            if tmp is not None:
                staged[name] = tmp
        write_checkpoint(staged_checkpoint)
        results["timing"]["total_seconds"] = time.perf_counter() - t0
        write_text_atomic(out / "results.json", json.dumps(json_safe(results), indent=2, allow_nan=False))
        if staged_checkpoint.is_dir():
            _put_in_place(staged_checkpoint, checkpoint)
        for name, tmp in staged.items():
            os.replace(tmp, out / name)
        drawn = list(staged)
        staged.clear()
    finally:
        for tmp in staged.values():
            tmp.unlink(missing_ok=True)
        shutil.rmtree(staged_checkpoint, ignore_errors=True)
    for name in DEMO_PLOTS:
        if name not in drawn:  # an earlier run's plot in this folder would pass for this run's
            (out / name).unlink(missing_ok=True)
    write_text_atomic(out / "results.md", results_markdown(results))
    return drawn


def _put_in_place(staged: Path, target: Path) -> None:
    """The folder `staged` renamed to `target`; the entries of a replaced `target` that are no part of a checkpoint
    and that `staged` lacks (a user's notes) are moved into it, as `save_drivecode_folder` does (killed between the
    two renames, `target` is missing and the replaced folder sits beside it as `.<name>.old-*`)."""
    import secrets
    import shutil

    from .models.drivecode.pipeline_drivecode import _is_checkpoint_part

    if not target.is_dir():
        os.replace(staged, target)
        return
    backup = target.with_name(f".{target.name}.old-{secrets.token_hex(4)}")
    os.replace(target, backup)
    os.replace(staged, target)
    for entry in sorted(backup.iterdir()):
        if not _is_checkpoint_part(entry.name) and not (target / entry.name).exists():
            os.replace(entry, target / entry.name)
    shutil.rmtree(backup)


def _write_checkpoint(arm_dir: Path, checkpoint: Path, results: dict) -> None:
    """The reference arm's folder with everything `pipeline(model=..., trust_remote_code=True)` needs."""
    from .model_card import write_model_card
    from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
    from .models.drivecode.pipeline_drivecode import save_drivecode_folder
    from .models.drivecode.processing_drivecode import DriveCodeProcessor

    model = DriveCodeForCausalLM.from_pretrained(arm_dir)
    processor = DriveCodeProcessor.from_pretrained(arm_dir)
    save_drivecode_folder(model, processor, checkpoint)
    # The card of the arm saved (`drivecode` unless the run has no such arm), with that arm's own figures.
    write_model_card(checkpoint, results, number_mode=model.config.number_mode)


__all__ = [
    "DemoSettings",
    "current_arm_runs",
    "paired_comparisons",
    "per_sample_errors",
    "results_markdown",
    "run_demo",
]


def with_overrides(settings: DemoSettings, **overrides) -> DemoSettings:
    """`settings` with top-level fields replaced (None values ignored)."""
    return replace(settings, **{k: v for k, v in overrides.items() if v is not None})
