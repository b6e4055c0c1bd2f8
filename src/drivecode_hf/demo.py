"""`drivecode demo`: the paper's comparison end to end on highway-env data, on a CPU.

Generates rule-based driving data, trains the `drivecode`, `text` and `xval` arms (same data, same model,
same initialisation, same optimiser and steps; only the number encoding differs), evaluates them on the
held-out episodes, and writes `results.json`, `results.md`, `trajectories.png` and `checkpoint/` (the
drivecode arm, ready for `pipeline(model=..., trust_remote_code=True)` and `push_to_hub`).

Arms are trained in parallel worker processes (`jobs`, one torch thread each: the stable setting on
these 2-core machines). Owns orchestration and reporting only: data, models, metrics live elsewhere.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .training.experiment import ModelSize, TrainSettings

ARMS_DEFAULT = ("drivecode", "text", "xval")
PAIRED_METRICS = ("speed", "steer", "waypoint")


@dataclass
class DemoSettings:
    """Everything the demo does, in one place (saved into `results.json`)."""

    n_episodes: int = 40
    steps_per_episode: int = 60
    scenarios: tuple[str, ...] = ("highway", "merge")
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

    @classmethod
    def tiny(cls) -> DemoSettings:
        """A smoke run (< 2 min on 2 cores): a handful of episodes, a 2-layer model, a few dozen steps."""
        return cls(
            n_episodes=4,
            steps_per_episode=16,
            vocab_size=400,
            size=ModelSize(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64),
            train=TrainSettings(max_steps=30, batch_size=8, learning_rate=3e-3, logging_steps=10),
            max_eval_samples=16,
            eval_batch_size=16,
            max_new_tokens=200,
            n_bootstrap=200,
        )

    def to_dict(self) -> dict:
        out = asdict(self)
        out["train"].pop("extra_args", None)
        return out


# ----------------------------------------------------------------------------------------------------------
# Worker: one arm, in its own process.
def _run_arm(arm: str, workdir: str, settings: DemoSettings) -> dict:
    import torch

    torch.set_num_threads(1)
    from transformers import PreTrainedTokenizerFast, TrainerCallback

    from .data import load_llava_json
    from .training.experiment import (
        build_model,
        build_processor,
        count_parameters,
        encode_samples,
        final_loss,
        generate_answers,
        train_arm,
    )

    work = Path(workdir)
    train = load_llava_json(work / "data" / "train.json")
    test = load_llava_json(work / "data" / "test.json")[: settings.max_eval_samples]
    tokenizer = PreTrainedTokenizerFast.from_pretrained(work / "tokenizer")
    processor = build_processor(tokenizer, arm, train)
    features = encode_samples(processor, train)
    model = build_model(processor, arm, settings.size, seed=settings.seed)

    class _Status(TrainerCallback):
        def on_log(self, args, state, control, logs=None, **kwargs):
            if logs and "loss" in logs:
                print(
                    f"  [{arm:9s}] step {state.global_step:4d}/{state.max_steps}  loss {float(logs['loss']):.3f}",
                    flush=True,
                )

    start = time.perf_counter()
    log = train_arm(
        model, processor, features, settings.train, work / "runs" / arm, progress=False, callbacks=[_Status()]
    )
    train_seconds = time.perf_counter() - start
    arm_dir = work / "arms" / arm
    model.save_pretrained(arm_dir)
    processor.save_pretrained(arm_dir)
    result = generate_answers(
        model,
        processor,
        test,
        batch_size=settings.eval_batch_size,
        max_new_tokens=settings.max_new_tokens,
        progress=False,
    )
    out = {
        "arm": arm,
        "texts": result.texts,
        "decode_steps": result.decode_steps,
        "generation_seconds": result.seconds,
        "train_seconds": train_seconds,
        "final_train_loss": final_loss(log),
        "log_history": log,
        "parameters": count_parameters(model),
        "mean_tokens_per_sample": float(np.mean([len(f["input_ids"]) for f in features])),
    }
    (work / "arms" / f"{arm}.json").write_text(json.dumps(out))
    print(f"  [{arm:9s}] done: train {train_seconds:.0f} s, eval {result.seconds:.1f} s", flush=True)
    return out


# ----------------------------------------------------------------------------------------------------------
# Reporting
def per_sample_errors(parsed: Sequence, targets: Sequence[dict]) -> dict[str, np.ndarray]:
    """Absolute speed / steering error and mean waypoint L2 per sample; NaN where that field did not parse."""
    n = len(targets)
    errors = {name: np.full(n, np.nan) for name in PAIRED_METRICS}
    for i, (answer, target) in enumerate(zip(parsed, targets)):
        # Each field on its own: an answer that lost its waypoints still has a speed error.
        if answer.speed is not None:
            errors["speed"][i] = abs(answer.speed - target["speed"])
        if answer.steer is not None:
            errors["steer"][i] = abs(answer.steer - target["steer"])
        if answer.waypoints is not None:
            pred = np.asarray(answer.waypoints, dtype=float)
            gt = np.asarray(target["waypoints"], dtype=float)
            errors["waypoint"][i] = float(np.linalg.norm(pred - gt, axis=-1).mean())
    return errors


def _rmse(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(errors))))


def paired_comparisons(
    errors: dict[str, dict[str, np.ndarray]], reference: str, n_bootstrap: int, seed: int
) -> dict:
    """Paired bootstrap of `reference` minus each other arm, on samples both arms parsed."""
    from .evaluation.metrics import paired_bootstrap

    out = {}
    for arm in errors:
        if arm == reference:
            continue
        out[f"{reference}_vs_{arm}"] = {}
        for metric in PAIRED_METRICS:
            a, b = errors[reference][metric], errors[arm][metric]
            both = np.isfinite(a) & np.isfinite(b)
            if both.sum() < 2:
                out[f"{reference}_vs_{arm}"][metric] = {
                    "n": int(both.sum()),
                    "error": "too few samples parsed by both",
                }
                continue
            stat = _rmse if metric in ("speed", "steer") else np.mean
            res = paired_bootstrap(a[both], b[both], stat=stat, n=n_bootstrap, seed=seed)
            res["n"] = int(both.sum())
            res["statistic"] = "rmse" if metric in ("speed", "steer") else "mean"
            out[f"{reference}_vs_{arm}"][metric] = res
    return out


def json_safe(value):
    """`value` with non-finite floats as `None`, so results.json stays standard JSON (bucket edges use inf)."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value


def _fmt(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _ci(metrics: dict, key: str, digits: int = 3) -> str:
    ci = metrics.get(f"{key}_ci")
    value = _fmt(metrics.get(key), digits)
    if not ci or ci[0] is None:
        return value
    return f"{value} [{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def _accuracies(metrics: dict, prefix: str) -> str:
    return " | ".join(_fmt(metrics.get(f"{prefix}_acc_{d}"), 1) for d in ("0.1", "0.5", "1", "5"))


def results_markdown(results: dict) -> str:
    arms = results["arms"]
    lines = ["# DriveCode demo results", ""]
    data = results["data"]
    lines += [
        f"Data: highway-env, rule-based IDM/MOBIL ego; {data['n_train']} train / {data['n_test']} test samples "
        f"({data['n_eval']} evaluated), split by episode; scenarios {', '.join(data['scenarios'])}.",
        f"Model: Llama from scratch, {results['parameters']:,} parameters, same initialisation and "
        f"{results['settings']['train']['max_steps']} AdamW steps (batch {results['settings']['train']['batch_size']}) per arm.",
        "Brackets: bootstrap 95 % CI over test samples.",
        "",
        "## Control signals (paper Table I)",
        "",
        "| arm | speed RMSE (m/s) | speed A0.1 | A0.5 | A1.0 | A5.0 | steer RMSE (deg) | steer A0.1 | A0.5 | A1.0 | A5.0 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        lines.append(
            f"| {arm} | {_ci(m, 'speed_rmse')} | {_accuracies(m, 'speed')} | {_ci(m, 'steer_rmse')} | "
            f"{_accuracies(m, 'steer')} |"
        )
    lines += [
        "",
        "## Trajectory (paper Tables III, A1)",
        "",
        "| arm | waypoint L2 (m) | heading error (deg) | accel RMSE | speed ‖e‖₂/N | waypoint ‖e‖₂/N | parse failures |",
        "|---|---|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        lines.append(
            f"| {arm} | {_ci(m, 'waypoint_l2')} | {_ci(m, 'heading_error')} | {_fmt(m.get('accel_rmse'))} | "
            f"{_fmt(m.get('speed_norm_l2'), 4)} | {_fmt(m.get('waypoint_norm_l2'), 4)} | {m.get('parse_failures')} / {m.get('n')} |"
        )
    lines += ["", "## Paired bootstrap (drivecode minus other arm; negative = drivecode better)", ""]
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
                f"| {name} | {metric} {r['statistic']} | {_fmt(r['diff'])} | [{_fmt(low)}, {_fmt(high)}] | "
                f"{'yes' if high < 0 or low > 0 else 'no'} | {r['n']} |"
            )
    lines += ["", "## Efficiency and text", ""]
    lines += [
        "| arm | decode steps / answer | ms / answer | train s | BLEU-4 | CIDEr |",
        "|---|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        lines.append(
            f"| {arm} | {_fmt(m.get('mean_decode_steps'), 1)} | {_fmt(m.get('ms_per_answer'), 1)} | "
            f"{_fmt(m.get('train_seconds'), 0)} | {_fmt(m.get('bleu4'), 2)} | {_fmt(m.get('cider'), 3)} |"
        )
    lines += ["", "See `results.json` for every metric, bucket and interval.", ""]
    return "\n".join(lines)


def plot_trajectories(
    path: Path, targets: Sequence[dict], parsed: dict[str, Sequence], n: int = 4
) -> Path | None:
    """Ground-truth waypoints against each arm's, for `n` test samples (the paper's qualitative figure)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is optional
        return None
    # Samples at spread quantiles of lateral motion: a straight one, a drift, a lane change, an extreme one.
    order = sorted(range(len(targets)), key=lambda i: abs(targets[i]["waypoints"][-1][1]))
    quantiles = np.linspace(0.5, 0.99, n) if len(order) > n else np.linspace(0, 1, len(order))
    chosen = sorted({order[int(q * (len(order) - 1))] for q in quantiles})
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 4.2), squeeze=False)
    styles = {"drivecode": ("tab:red", "o"), "text": ("tab:blue", "s"), "xval": ("tab:green", "^")}
    for ax, index in zip(axes[0], chosen):
        gt = np.asarray(targets[index]["waypoints"])
        ax.plot(gt[:, 1], gt[:, 0], "k-", marker="*", ms=9, lw=2, label="ground truth")
        for arm, answers in parsed.items():
            answer = answers[index]
            color, marker = styles.get(arm, ("tab:gray", "x"))
            if answer.waypoints is not None:
                pred = np.asarray(answer.waypoints)
                ax.plot(pred[:, 1], pred[:, 0], color=color, marker=marker, lw=1.2, alpha=0.85, label=arm)
        # At least a lane's width either side, so centimetre wiggles of a straight drive do not fill the panel.
        lateral = max([2.0] + [abs(y) * 1.1 for line in ax.get_lines() for y in line.get_xdata()])
        ax.set_xlim(-lateral, lateral)
        ax.set_title(f"test sample {index}", fontsize=9)
        ax.set_xlabel("y, right of ego (m)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("x, ahead of ego (m)")
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.suptitle("Predicted 3 s trajectories (ego frame) on held-out episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def print_tables(results: dict) -> None:
    print()
    print(results_markdown(results))


# ----------------------------------------------------------------------------------------------------------
def run_demo(
    output_dir: str | os.PathLike, settings: DemoSettings | None = None, progress: bool = True
) -> dict:
    """Runs the whole comparison and writes the artefacts into `output_dir`; returns the results dict."""
    from .data import generate_dataset
    from .evaluation.answers import parse_answers
    from .evaluation.metrics import bootstrap_ci, evaluate_predictions, text_metrics
    from .training.experiment import build_tokenizer

    settings = settings or DemoSettings()
    out = Path(output_dir)
    work = out / "work"
    (work / "data").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    print(
        f"[1/4] generating data: {settings.n_episodes} episodes x {settings.steps_per_episode} steps",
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
    )
    train = [s for s in samples if s["split"] == "train"]
    test = [s for s in samples if s["split"] == "test"][: settings.max_eval_samples]
    if not train or not test:
        raise RuntimeError(f"demo: got {len(train)} train and {len(test)} test samples; use more episodes.")
    tokenizer = build_tokenizer(train, settings.vocab_size)
    tokenizer.save_pretrained(work / "tokenizer")
    data_seconds = time.perf_counter() - t0

    print(f"[2/4] training arms {', '.join(settings.arms)} ({settings.jobs} parallel jobs)", flush=True)
    arm_outputs: dict[str, dict] = {}
    if settings.jobs > 1:
        with ProcessPoolExecutor(max_workers=settings.jobs, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(_run_arm, arm, str(work), settings): arm for arm in settings.arms}
            for future in as_completed(futures):
                arm_outputs[futures[future]] = future.result()
    else:
        for arm in settings.arms:
            arm_outputs[arm] = _run_arm(arm, str(work), settings)

    print("[3/4] evaluating", flush=True)
    targets = [s["targets"] for s in test]
    parsed, errors, metrics = {}, {}, {}
    for arm in settings.arms:
        res = arm_outputs[arm]
        parsed[arm] = parse_answers(res["texts"])
        m = evaluate_predictions(parsed[arm], targets)
        m.update(
            text_metrics([p.justification or "" for p in parsed[arm]], [t["justification"] for t in targets])
        )
        m["mean_decode_steps"] = float(np.mean(res["decode_steps"]))
        m["ms_per_answer"] = 1000.0 * res["generation_seconds"] / len(test)
        m["train_seconds"] = res["train_seconds"]
        m["final_train_loss"] = res["final_train_loss"]
        m["mean_tokens_per_sample"] = res["mean_tokens_per_sample"]
        errors[arm] = per_sample_errors(parsed[arm], targets)
        for name in ("speed", "steer"):  # the paper reports RMSE: give it a CI too
            finite = errors[arm][name][np.isfinite(errors[arm][name])]
            m[f"{name}_rmse_ci"] = list(
                bootstrap_ci(finite, stat=_rmse, n=settings.n_bootstrap, seed=settings.seed)
            )
        metrics[arm] = m
    reference = "drivecode" if "drivecode" in settings.arms else settings.arms[0]
    results = {
        "arms": metrics,
        "paired": paired_comparisons(errors, reference, settings.n_bootstrap, settings.seed),
        "settings": settings.to_dict(),
        "data": {
            "n_train": len(train),
            "n_test": sum(1 for s in samples if s["split"] == "test"),
            "n_eval": len(test),
            "scenarios": list(settings.scenarios),
        },
        "parameters": arm_outputs[reference]["parameters"],
        "timing": {"data_seconds": data_seconds, "total_seconds": None},
        "examples": {arm: arm_outputs[arm]["texts"][:3] for arm in settings.arms},
        "reference_answers": [s["conversations"][1]["value"] for s in test[:3]],
    }

    print("[4/4] writing results and checkpoint", flush=True)
    plot_trajectories(out / "trajectories.png", targets, parsed)
    _write_checkpoint(work / "arms" / reference, out / "checkpoint", results)
    results["timing"]["total_seconds"] = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(json_safe(results), indent=2, allow_nan=False))
    (out / "results.md").write_text(results_markdown(results))
    print_tables(results)
    print(
        f"Wrote {out / 'results.json'}, {out / 'results.md'}, {out / 'trajectories.png'}, {out / 'checkpoint'} "
        f"in {results['timing']['total_seconds']:.0f} s",
        flush=True,
    )
    return results


def _write_checkpoint(arm_dir: Path, checkpoint: Path, results: dict) -> None:
    """The reference arm's folder with everything `pipeline(model=..., trust_remote_code=True)` needs."""
    from .model_card import write_model_card
    from .models.drivecode.modeling_drivecode import DriveCodeForCausalLM
    from .models.drivecode.pipeline_drivecode import save_drivecode_folder
    from .models.drivecode.processing_drivecode import DriveCodeProcessor

    model = DriveCodeForCausalLM.from_pretrained(arm_dir)
    processor = DriveCodeProcessor.from_pretrained(arm_dir)
    save_drivecode_folder(model, processor, checkpoint)
    write_model_card(checkpoint, results)


__all__ = ["DemoSettings", "paired_comparisons", "per_sample_errors", "results_markdown", "run_demo"]


def with_overrides(settings: DemoSettings, **overrides) -> DemoSettings:
    """`settings` with top-level fields replaced (None values ignored)."""
    return replace(settings, **{k: v for k, v in overrides.items() if v is not None})
