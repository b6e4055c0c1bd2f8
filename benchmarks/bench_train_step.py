"""Speed of one DriveCode training step against the bare base LM's, on the same batch, in one run.

Both arms are the same Llama (4 layers, hidden 256; DriveCode's `language_model` state dict is copied into the
bare `LlamaForCausalLM`), the same batch (8 x 256 tokens, ~10% of them `<number_token>`), the same optimiser
(AdamW) and a full step each: `zero_grad`, forward with labels, backward, `optimizer.step()`. DriveCode's step also
embeds the values with the projector, runs the number head on every position and adds the L1 number loss; the
bare LM sees the same token ids with its own loss. The arms alternate (A B A B ...) over `--repeats` pairs after
a warm-up, so drift of a shared machine hits both alike; the table gives medians, and the ratio: the median of
the per-pair ratios with a 95% bootstrap interval (target <= 1.03x; since 2026-12-24; before, the ratio of
medians was the headline), then the ratio of medians and of minimums.

Run (from the repo root):
    python benchmarks/bench_train_step.py --tiny       # smoke run: tiny model and batch, a few seconds (the
                                                       # target is for the default config: n/a here)
    python benchmarks/bench_train_step.py              # 4 layers, hidden 256, batch 8 x 256, 1 thread, ~2-4 min
Options: --repeats R, --warmup W, --threads T (default 1), --vocab V (default 8192), --batch B, --seq S,
--number-fraction F, --profile (also prints where DriveCode's extra time goes), --json PATH,
--only {drivecode,bare} (run one arm's steps only, for timing whole processes from outside, e.g. with
`/usr/bin/time -v`, one arm against the other).

At 49b2fe5 (2026-12-24), quiet, 1 thread, defaults (30 pairs):
    bare LlamaForCausalLM          961.3     933.0
    DriveCode                      977.7     945.4
    ratio (median of the 30 per-pair ratios) 1.014x [1.007, 1.019]   (target <= 1.03x)
      also: ratio of medians 1.017x, ratio of minimums 1.013x

Typical output before the paired headline (this project's 2-core CPU machine, quiet, 1 thread, `--repeats 20`;
2026-12-13):
    train step: Llama 4 layers, hidden 256, vocab 8192, batch 8 x 256, 10% numbers, AdamW, 1 thread(s), 20 pairs
    arm                        median ms    min ms
    bare LlamaForCausalLM         1420.4    1183.1
    DriveCode                     1429.4    1203.2
    ratio of medians 1.006x   ratio of minimums 1.017x   median pairwise ratio 0.990x   (target <= 1.03x)
Before the LM loss shifted the labels instead of slicing `logits[:, :-1]` (a copy of the step's largest tensor
and of its gradient), the same run gave 1.07-1.13x.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from _args import non_negative_int, positive_int, probability  # noqa: E402  (benchmarks/_args.py)
from _stats import median_with_ci  # noqa: E402  (benchmarks/_stats.py)
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402

from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM  # noqa: E402

TARGET = 1.03
"""The ratio's target, set for the default config (`DEFAULTS`' full sizes, 10% numbers, 1 thread) only: a smaller
model or batch (`--tiny`) spends a larger share of its step in the number path's fixed per-op costs."""
DEFAULTS = dict(repeats=(5, 30), warmup=(1, 3), vocab=(128, 8192), hidden=(64, 256), layers=(2, 4))
DEFAULTS.update(batch=(2, 8), seq=(32, 256))
"""Option -> (its `--tiny` default, its default)."""
SIZES = ("vocab", "hidden", "layers", "batch", "seq")
"""The options that make the config the target is set for (with --number-fraction and --threads)."""


def target_applies(args) -> bool:
    """Whether `args` is the config that `TARGET` is set for (any --repeats / --warmup)."""
    full = all(getattr(args, name) == DEFAULTS[name][1] for name in SIZES)
    return full and args.number_fraction == 0.1 and args.threads == 1


def heads_for(hidden: int) -> int:
    return max(1, hidden // 32)


def build_models(args) -> tuple[DriveCodeForCausalLM, LlamaForCausalLM]:
    text_config = dict(
        model_type="llama",
        vocab_size=args.vocab,
        hidden_size=args.hidden,
        intermediate_size=args.hidden * 4,
        num_hidden_layers=args.layers,
        num_attention_heads=heads_for(args.hidden),
        num_key_value_heads=heads_for(args.hidden),
        max_position_embeddings=max(256, args.seq),
        tie_word_embeddings=False,
    )
    torch.manual_seed(0)
    drivecode = DriveCodeForCausalLM(DriveCodeConfig(text_config=text_config, number_token_id=args.vocab - 1))
    bare = LlamaForCausalLM(LlamaConfig(**{k: v for k, v in text_config.items() if k != "model_type"}))
    bare.load_state_dict(drivecode.language_model.state_dict())
    impl = (drivecode.language_model.config._attn_implementation, bare.config._attn_implementation)
    if impl[0] != impl[1]:
        raise RuntimeError(f"bench_train_step: attention implementations differ (drivecode, bare) = {impl}.")
    return drivecode.train(), bare.train()


def build_batch(args, number_token_id: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    input_ids = torch.randint(3, number_token_id, (args.batch, args.seq), generator=generator)
    is_number = torch.rand(args.batch, args.seq, generator=generator) < args.number_fraction
    input_ids[is_number] = number_token_id
    number_values = torch.full(input_ids.shape, float("nan"))
    number_values[is_number] = torch.randn(int(is_number.sum()), generator=generator) * 5
    return {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "number_values": number_values,
        "labels": input_ids.clone(),
    }


def make_step(model, optimizer, inputs):
    def step() -> float:
        optimizer.zero_grad(set_to_none=True)
        loss = model(**inputs).loss
        loss.backward()
        optimizer.step()
        return loss.item()

    return step


def timed(step) -> float:
    start = time.perf_counter()
    step()
    return time.perf_counter() - start


def profile_drivecode(drivecode: DriveCodeForCausalLM, batch: dict, repeats: int) -> list[tuple[str, float]]:
    """Median forward+backward ms of DriveCode's pieces, each measured in isolation on the same batch."""
    input_ids, values, labels = batch["input_ids"], batch["number_values"], batch["labels"]
    hidden = torch.randn(*input_ids.shape, drivecode.config.text_config.hidden_size, requires_grad=True)
    vocab = drivecode.config.text_config.vocab_size
    logits = torch.randn(*input_ids.shape, vocab, requires_grad=True)
    embeddings = drivecode.get_input_embeddings()

    def embed_plain():
        embeddings(input_ids).sum().backward()

    def embed_numbers():
        drivecode.embed_inputs(input_ids, values).sum().backward()

    def number_head():
        drivecode.number_head(hidden).sum().backward()

    def number_loss():
        predictions = drivecode.number_head(hidden)
        drivecode.compute_number_loss(predictions, labels, values).backward()

    def drivecode_ce():  # the loss as DriveCode computes it: the labels shifted (padded), the logits a view
        shift_labels = torch.nn.functional.pad(labels, (0, 1), value=-100)[:, 1:]
        torch.nn.functional.cross_entropy(
            logits.float().reshape(-1, vocab), shift_labels.reshape(-1), ignore_index=-100, reduction="sum"
        ).div((shift_labels != -100).sum()).backward()

    def stock_ce():  # transformers' ForCausalLMLoss: pads the labels instead of slicing the logits
        drivecode.language_model.loss_function(logits, labels, vocab_size=vocab).backward()

    def lm_hidden_states():
        with torch.no_grad():
            drivecode.language_model(input_ids=input_ids, output_hidden_states=True)

    def lm_plain():
        with torch.no_grad():
            drivecode.language_model(input_ids=input_ids)

    pieces = [
        ("word embedding", embed_plain),
        ("embed_inputs (projector + masked_scatter)", embed_numbers),
        ("number head, all positions", number_head),
        ("number head + number loss", number_loss),
        ("CE, DriveCode's (shifted labels)", drivecode_ce),
        ("CE, transformers' ForCausalLMLoss", stock_ce),
        ("LM forward, no grad, output_hidden_states=False", lm_plain),
        ("LM forward, no grad, output_hidden_states=True", lm_hidden_states),
    ]
    rows = []
    for name, fn in pieces:
        fn()
        times = [timed(fn) for _ in range(repeats)]
        rows.append((name, 1000 * statistics.median(times)))
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="tiny model and batch: a quick smoke run")
    parser.add_argument(
        "--repeats", type=positive_int, default=None, help="A/B pairs timed (default 30, --tiny 5)"
    )
    parser.add_argument(
        "--warmup", type=non_negative_int, default=None, help="untimed pairs first (default 3, --tiny 1)"
    )
    parser.add_argument("--threads", type=positive_int, default=1, help="torch.set_num_threads (default 1)")
    parser.add_argument(
        "--vocab", type=positive_int, default=None, help="vocabulary size (default 8192, --tiny 128)"
    )
    parser.add_argument(
        "--hidden", type=positive_int, default=None, help="hidden size (default 256, --tiny 64)"
    )
    parser.add_argument(
        "--layers", type=positive_int, default=None, help="decoder layers (default 4, --tiny 2)"
    )
    parser.add_argument("--batch", type=positive_int, default=None, help="batch size (default 8, --tiny 2)")
    parser.add_argument(
        "--seq", type=positive_int, default=None, help="tokens per row (default 256, --tiny 32)"
    )
    parser.add_argument(
        "--number-fraction", type=probability, default=0.1, help="share of <number_token> positions"
    )
    parser.add_argument("--profile", action="store_true", help="also time DriveCode's pieces in isolation")
    parser.add_argument("--json", help="also write the numbers to this JSON file")
    parser.add_argument(
        "--only",
        choices=["drivecode", "bare"],
        help="build both arms but run only this one, --repeats steps, untimed (for an external whole-process timer)",
    )
    args = parser.parse_args(argv)
    for name, (tiny, full) in DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, tiny if args.tiny else full)
    if args.vocab < 5:
        # (the ids are drawn from 3 up to the number token, the last id, exclusive)
        parser.error(f"--vocab must be >= 5, got {args.vocab}")
    heads = heads_for(args.hidden)
    if args.hidden % heads or (args.hidden // heads) % 2:
        parser.error(
            f"--hidden {args.hidden}: must split into {heads} attention head(s) (one per 32) of an even size; "
            "try a multiple of 32, or an even number below 64"
        )
    torch.set_num_threads(args.threads)

    drivecode, bare = build_models(args)
    batch = build_batch(args, drivecode.config.number_token_id)
    bare_inputs = {k: v for k, v in batch.items() if k != "number_values"}
    steps = {
        "DriveCode": make_step(drivecode, torch.optim.AdamW(drivecode.parameters(), lr=1e-4), batch),
        "bare LlamaForCausalLM": make_step(bare, torch.optim.AdamW(bare.parameters(), lr=1e-4), bare_inputs),
    }
    if args.only:
        step = steps["DriveCode" if args.only == "drivecode" else "bare LlamaForCausalLM"]
        for _ in range(args.repeats):
            step()
        return {}
    for _ in range(args.warmup):
        for step in steps.values():
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    for i in range(args.repeats):
        # Alternate which arm goes first, so neither always runs right after the other's allocations.
        order = list(steps) if i % 2 == 0 else list(reversed(steps))
        for name in order:
            times[name].append(timed(steps[name]))

    a, b = times["DriveCode"], times["bare LlamaForCausalLM"]
    result = {
        "config": {k: getattr(args, k) for k in (*DEFAULTS, "threads", "number_fraction")},
        "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}",
        "median_ms": {name: 1000 * statistics.median(t) for name, t in times.items()},
        "min_ms": {name: 1000 * min(t) for name, t in times.items()},
        "ratio_of_medians": statistics.median(a) / statistics.median(b),
        "ratio_of_minimums": min(a) / min(b),
        "median_pairwise_ratio": statistics.median(x / y for x, y in zip(a, b)),
    }
    # The headline: the median of the per-pair ratios (each pair seconds apart) with its 95% bootstrap interval.
    ratio, low, high = median_with_ci([x / y for x, y in zip(a, b)])
    result["ratio"], result["ratio_ci95"] = ratio, [low, high]
    # None: the target is not set for this config (a smoke run's ratio says nothing about it)
    result["target"] = TARGET if target_applies(args) else None
    c = result["config"]
    print(
        f"train step: Llama {c['layers']} layers, hidden {c['hidden']}, vocab {c['vocab']}, batch {c['batch']} x "
        f"{c['seq']}, {c['number_fraction']:.0%} numbers, AdamW, {c['threads']} thread(s), {c['repeats']} pairs"
    )
    print(f"{'arm':<24}{'median ms':>12}{'min ms':>10}")
    for name in ("bare LlamaForCausalLM", "DriveCode"):
        print(f"{name:<24}{result['median_ms'][name]:>12.1f}{result['min_ms'][name]:>10.1f}")
    verdict = (
        f"(target <= {TARGET:.2f}x)"
        if result["target"]
        else f"(target: n/a, the {TARGET:.2f}x target is set for the default config only)"
    )
    print(
        f"ratio (median of the {len(a)} per-pair ratios) {ratio:.3f}x [{low:.3f}, {high:.3f}]   {verdict}"
        f"\n  also: ratio of medians {result['ratio_of_medians']:.3f}x, ratio of minimums "
        f"{result['ratio_of_minimums']:.3f}x"
    )
    if args.profile:
        rows = profile_drivecode(drivecode, batch, max(3, args.repeats // 3))
        result["profile_ms"] = dict(rows)
        print("\nDriveCode pieces, forward + backward unless noted (median ms):")
        for name, ms in rows:
            print(f"  {name:<50}{ms:>9.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
