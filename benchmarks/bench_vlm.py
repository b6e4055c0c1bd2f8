"""Speed of DriveCode on a pretrained LLaVA-NeXT against the stock LLaVA-NeXT, side by side in one run.

Both arms are the same random LLaVA-NeXT weights (CLIP tower, AnyRes projector, Llama decoder): the stock
`LlavaNextForConditionalGeneration`, and `DriveCodeVLMForConditionalGeneration` holding an identical copy plus the
number projector and head. Both get the same image (`pixel_values`, `image_sizes`) and the same prompt ids; the
prompt holds a few `<number_token>`s, which DriveCode embeds with the projector (`number_values`) and the stock
model reads as a plain token. Two measurements, the arms alternating over `--repeats` pairs after a warm-up (the
order swapped every other pair: A B, B A, ...) so that drift of a shared machine, and going first, hit both alike:

  * per-token generate: greedy, EOS off, `return_dict_in_generate=True` in both arms (ids only before; the dict is
    built once per call); (time of `1 + N` new tokens - time of 1 new token) / N, i.e. the decode
    steps only (prefill with the image excluded). `<number_token>` is forced at every 4th step in both arms
    (`--number-every`, as in `bench_generate.py`; 0 bans it, every step a word step): DriveCode's number head
    reads the step that chose it and its projector feeds the value back at the next, where the stock model reads
    a plain token. Before 2026-12-24 nothing was forced, and the random weights never chose `<number_token>`:
    the figures below from before then are word steps only (target <= 1.05x);
  * a train step: `zero_grad`, forward with labels (the image's tokens ignored), backward, `AdamW.step()`;
    DriveCode adds the projector, the head on every position and the L1 number loss (target <= 1.03x).

Two configs in one run: `tiny` (decoder hidden 64, 2 layers) and `small` (decoder hidden 256, 4 layers, vocab
8192, CLIP hidden 128 x 4 layers). The ms columns are medians; the ratio is the median of the per-pair ratios
(each pair measured seconds apart, so the drift of a shared machine cancels) with a 95% percentile-bootstrap
interval.

Run (from the repo root):
    python benchmarks/bench_vlm.py --tiny-only --repeats 3     # smoke run, seconds
    python benchmarks/bench_vlm.py                             # tiny + small, 1 thread, ~3 min on 2 cores
    python benchmarks/bench_vlm.py --device cuda               # both arms on a GPU (timings synchronised)
    python benchmarks/bench_vlm.py --tiny-only --op-diff       # and where the train step's extra time goes
Options: --repeats R (default 15), --new-tokens N (default 24), --threads T (default 1), --device D (default
cpu), --number-every K (default 4; 0 bans `<number_token>`), --json PATH, --op-diff (after each config's rows, the train steps profiled with `torch.profiler`, the arms
alternating: the ops and input shapes that DriveCode's step spends more self CPU time in; in the JSON as
"train step op diff").

At 610ac3c (2026-12-24: a decode step runs the number head and projector as two functions of their weights, the
GELU on ATen's kernel instead of oneDNN's) against c68648e, alternating, two runs each, nothing else running,
defaults (a number every 4th step, 15 pairs):
    config  measure               before (c68648e)                         after (610ac3c)                          target
    tiny    per-token generate    1.071x [1.051, 1.076], 1.068x [1.050, 1.078]   1.040x [1.029, 1.051], 1.034x [1.019, 1.041]   1.05x
    tiny    train step            1.088x [1.062, 1.112], 1.125x [1.083, 1.162]   1.129x [1.078, 1.156], 1.072x [1.025, 1.108]   1.03x
    small   per-token generate    1.015x [0.935, 1.060], 1.007x [0.950, 1.036]   0.995x [0.989, 1.045], 1.023x [0.974, 1.040]   1.05x
    small   train step            1.009x [1.004, 1.020], 1.020x [1.007, 1.025]   1.020x [1.012, 1.030], 1.016x [0.998, 1.046]   1.03x
Per-token generate now meets its target at the tiny size (one run's interval reaching 1.051x) and at the small
one; the train step is unchanged (the change is in `generate` only), at the small size within its target and at
the tiny size above it. The stock steps: tiny ~0.6 ms, small ~4.4 ms (11.5 ms at 0ac5499, below: this machine's
speed moves from day to day, the ratios less).

At 49b2fe5 (2026-12-24), `<number_token>` forced every 4th step in both arms (the default since this commit), nothing
else running, 1 thread, 15 pairs; then `--number-every 0` (word steps only) right after:
    config  measure               a number every 4th step   word steps only           target
    tiny    per-token generate    1.121x [1.063, 1.183]     1.016x [0.999, 1.020]     1.05x
    tiny    train step            1.091x [1.012, 1.196]     1.089x [1.061, 1.108]     1.03x
    small   per-token generate    1.062x [1.001, 1.080]     1.037x [1.000, 1.057]     1.05x
    small   train step            1.021x [0.985, 1.042]     1.022x [1.018, 1.047]     1.03x
With numbers fed back, per-token generate is above its target at the tiny size; at the small size its median is
above it and its interval holds it (inconclusive). Every figure below, from before the
forcing, times word steps only (the random weights never chose `<number_token>`).

Measured at 0ac5499 (2026-12-20) on this project's 2-core CPU machine, nothing else running, 1 thread, defaults:
    config  measure                  stock ms  DriveCode ms   ratio           95% CI  target
    tiny    per-token generate           1.95          2.12  1.092x [1.023, 1.121]   1.05x
    tiny    train step                  24.54         27.14  1.138x [1.097, 1.176]   1.03x
    small   per-token generate          11.51         12.58  1.052x [0.995, 1.342]   1.05x
    small   train step                 587.44        592.88  1.021x [0.924, 1.058]   1.03x
The small train step meets its target; per-token generate is at the target at the small size (its interval is
wide) and above it at the tiny size, where DriveCode's step is ~0.17 ms longer than a ~2 ms stock step. The
same script at b1c2378's parent (the VLM forward's signature parsed by `inspect` at every step) gave 1.156x for
tiny per-token generate. Four earlier runs (before the cached steps ran the VLM directly, and with the ratio of
medians) gave 0.97-1.11x for small per-token generate and 1.00-1.06x for the small train step.

At 4d412ad (the cached steps prepared by the VLM's own `prepare_inputs_for_generation`, so that transformers'
remote-code shim, an `inspect.signature` of the wrapper's long forward, no longer runs at every step), the code
before (75afdb8) and after, back to back, nothing else running:
    config  measure               before (75afdb8)          after (4d412ad)           target
    tiny    per-token generate    1.069x [1.056, 1.090]     1.039x [1.019, 1.057]     1.05x
    tiny    train step            1.102x [1.088, 1.118]     1.104x [1.083, 1.121]     1.03x
    small   per-token generate    0.987x [0.959, 1.004]     1.059x [1.046, 1.079]     1.05x
    small   train step            1.020x [0.986, 1.034]     1.011x [0.991, 1.035]     1.03x
The small per-token row moves by several % from run to run here (0.97-1.11x in the four earlier runs above), and
the change only removes per-step work; counted in instructions per decode token (callgrind, 32 new tokens, the same
builds), DriveCode's step went from 1.032x to 1.006x of the stock VLM's at the tiny config. The tiny train step is
op-bound: DriveCode's step issues 1553 aten ops against the stock 1323 (forward +60: projector, head, L1 loss and
the value checks; backward +70; AdamW +100, its CPU default running ~10 ops per parameter tensor and DriveCode
adding 10 tensors to 65), 1.17x the ops for 1.10x the time; at the small config, where the same extra ops sit next
to larger kernels, the step is 1.01-1.02x.

At 226ccd1 (the number loss without host reads and the decode fast path for number steps) against 39313b1, back
to back, nothing else running, defaults (15 pairs):
    config  measure               before (39313b1)          after (226ccd1)           target
    tiny    per-token generate    1.012x [1.004, 1.014]     0.995x [0.864, 1.022]     1.05x
    tiny    train step            1.107x [1.079, 1.137]     1.127x [1.041, 1.167]     1.03x
    small   per-token generate    0.997x [0.964, 1.000]     1.007x [0.979, 1.017]     1.05x
    small   train step            1.012x [0.985, 1.032]     1.011x [0.985, 1.051]     1.03x
Per-token generate now meets its target at both sizes, and the small train step too. The tiny train step stays
above it: DriveCode's step issues 1542 aten ops against the stock 1323 (forward +54, backward +65, AdamW +100), and
at hidden 64 those ops, not the FLOPs, set the time; the gap is the price of a projector and a head on every
position and of 10 more parameter tensors for AdamW, and it closes as the model grows (1.01x at the small config).

Where that time goes, by `--op-diff` (on top of dbc5d32, `src/` unchanged; tiny config; the rows above gave 1.016x
and 1.004x per-token generate, 1.101x [1.084, 1.121] and 1.095x [1.076, 1.144] for the train step, in the two
runs): the ops that only DriveCode's step runs take 1.2-1.4 ms a step under the profiler (two runs, 8 rounds of 3
steps an arm each), and the largest of them are the two exact (erf) GELUs, the projector's on every position
`(2, 118, 64)` and the head's `(2, 118, 32)`, with their backward: 0.3-0.4 ms together (the projector's GELU alone
takes ~38 us in a hot loop on this CPU, ~8x a ReLU of the same size). Then come the projector's and the head's
linears and the `where`s that keep the word embedding and mask the loss. AdamW's for-loop work on the 10 more
parameter tensors adds ~0.3 ms (the step's own Python and ~58 0-d scalar copies); AdamW with `foreach=True` or
`fused=True` in both arms, timed side by side (ad hoc, 15 pairs), left the ratio at 1.104x and 1.096x (for-loop
1.100x), as it shortens both steps. The paper's number path on every position, not per-step overhead of the
wrapper, is what the tiny step pays for.

At 7312b02 (2026-12-24), `--tiny-only --op-diff`, nothing else running: per-token generate 1.035x [1.026, 1.042],
train step 1.104x [1.093, 1.128] (stock 11.4 ms). The profiler put DriveCode's extra at 1409 us a step, 742 us of it
in ops the stock step never runs: the four GELU calls (forward and backward) 212 us, AdamW's `step` 140 us more.
The 1.03x target allows ~0.34 ms on this step.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from _args import check_device, non_negative_int, positive_int  # noqa: E402  (benchmarks/_args.py)
from _stats import median_with_ci  # noqa: E402  (benchmarks/_stats.py)
from bench_generate import ForceEvery  # noqa: E402  (the same forced schedule as the text benchmark)
from transformers import LlavaNextConfig, LlavaNextForConditionalGeneration, LogitsProcessorList  # noqa: E402

from drivecode_hf import DriveCodeVLMConfig, DriveCodeVLMForConditionalGeneration  # noqa: E402

CONFIGS = {
    "tiny": dict(hidden=64, layers=2, vocab=1024, vision_hidden=32, vision_layers=2, batch=2, text=48),
    "small": dict(hidden=256, layers=4, vocab=8192, vision_hidden=128, vision_layers=4, batch=4, text=128),
}
IMAGE_TOKEN_ID, NUMBER_TOKEN_ID = 5, 6
OP_DIFF_ROWS = 15  # the `--op-diff` rows printed and kept in the JSON


def build(
    spec: dict, device: str = "cpu"
) -> tuple[LlavaNextForConditionalGeneration, DriveCodeVLMForConditionalGeneration]:
    heads = max(2, spec["hidden"] // 32)
    config = LlavaNextConfig(
        text_config=dict(model_type="llama", vocab_size=spec["vocab"], hidden_size=spec["hidden"],
                         intermediate_size=4 * spec["hidden"], num_hidden_layers=spec["layers"],
                         num_attention_heads=heads, num_key_value_heads=heads, max_position_embeddings=1024,
                         pad_token_id=0, eos_token_id=2, bos_token_id=1),
        vision_config=dict(model_type="clip_vision_model", image_size=16, patch_size=4,
                           hidden_size=spec["vision_hidden"], intermediate_size=2 * spec["vision_hidden"],
                           num_hidden_layers=spec["vision_layers"], num_attention_heads=4, projection_dim=32),
        image_token_id=IMAGE_TOKEN_ID, image_grid_pinpoints=[[16, 32], [32, 16], [32, 32]],
        vision_feature_layer=-2, vision_feature_select_strategy="default",
    )  # fmt: skip
    torch.manual_seed(0)
    stock = LlavaNextForConditionalGeneration(config).eval()
    drivecode = DriveCodeVLMForConditionalGeneration(
        DriveCodeVLMConfig(vlm_config=copy.deepcopy(config), number_token_id=NUMBER_TOKEN_ID)
    ).eval()
    drivecode.language_model.load_state_dict(stock.state_dict())
    return stock.to(device), drivecode.to(device)


def image_tokens(stock, pixel_values, image_sizes) -> int:
    with torch.no_grad():
        features = stock.get_image_features(pixel_values=pixel_values, image_sizes=image_sizes).pooler_output
    return int(features[0].shape[0])


def make_inputs(stock, spec: dict) -> dict:
    """The batch on the models' device (drawn on the CPU, so every device gets the same numbers)."""
    generator = torch.Generator().manual_seed(0)
    batch = spec["batch"]
    pixel_values = torch.randn(batch, 5, 3, 16, 16, generator=generator)
    image_sizes = torch.tensor([[24, 30]] * batch)
    device = stock.device
    n_image = image_tokens(stock, pixel_values[:1].to(device), image_sizes[:1].to(device))
    text = torch.randint(10, spec["vocab"], (batch, spec["text"]), generator=generator)
    input_ids = torch.cat([text[:, :4], torch.full((batch, n_image), IMAGE_TOKEN_ID), text[:, 4:]], dim=1)
    number_values = torch.full(input_ids.shape, float("nan"))
    positions = torch.arange(4 + n_image + 3, input_ids.shape[1], 10)  # ~10% of the text as numbers
    input_ids[:, positions] = NUMBER_TOKEN_ID
    number_values[:, positions] = torch.randn(batch, len(positions), generator=generator)
    labels = input_ids.clone()
    labels[labels == IMAGE_TOKEN_ID] = -100
    inputs = {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "pixel_values": pixel_values,
        "image_sizes": image_sizes,
        "number_values": number_values,
        "labels": labels,
    }
    return {key: value.to(device) for key, value in inputs.items()}


def _synchronize() -> None:
    """Wait for the current GPU's queued work (`main` makes `--device` current), so that a timing covers the
    kernels and not only their launch."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def timed(fn) -> float:
    _synchronize()
    start = time.perf_counter()
    fn()
    _synchronize()
    return time.perf_counter() - start


def generate_seconds(model, inputs: dict, new_tokens: int, numbers: bool, number_every: int = 4) -> float:
    keys = ["input_ids", "attention_mask", "pixel_values", "image_sizes"] + (
        ["number_values"] if numbers else []
    )
    kwargs = {k: inputs[k] for k in keys}
    # `return_dict_in_generate` in both arms: DriveCode's output then keeps the values of the numbers it generated
    # (as a user asks for them; with ids only it drops them and warns), the stock one wraps its ids alike.
    common = dict(do_sample=False, eos_token_id=None, pad_token_id=0, return_dict_in_generate=True)

    def run(n: int):  # a fresh schedule per call: its steps count from this call's first new token
        force = LogitsProcessorList([ForceEvery(NUMBER_TOKEN_ID, number_every)])
        return model.generate(**kwargs, max_new_tokens=n, min_new_tokens=n, logits_processor=force, **common)

    with torch.no_grad():
        one = timed(lambda: run(1))
        many = timed(lambda: run(1 + new_tokens))
    return (many - one) / new_tokens


def train_step_fn(model, inputs: dict, numbers: bool):
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    keys = ["input_ids", "attention_mask", "pixel_values", "image_sizes", "labels"] + (
        ["number_values"] if numbers else []
    )
    kwargs = {k: inputs[k] for k in keys}

    def step():
        optimizer.zero_grad(set_to_none=True)
        model(**kwargs).loss.backward()
        optimizer.step()

    return step


def alternate(fn_a, fn_b, repeats: int, warmup: int = 1) -> tuple[list[float], list[float]]:
    """`repeats` pairs of timings, the order swapped every other pair (A B, B A, ...)."""
    for _ in range(warmup):
        fn_a(), fn_b()
    a, b = [], []
    for pair in range(repeats):
        if pair % 2:
            b.append(fn_b())
            a.append(fn_a())
        else:
            a.append(fn_a())
            b.append(fn_b())
    return a, b


def op_diff(
    stock, drivecode, inputs: dict, rounds: int = 8, steps: int = 3, top: int = OP_DIFF_ROWS
) -> list[dict]:
    """Where DriveCode's train step spends its extra time: self CPU time per step by aten op and input shapes
    (`torch.profiler`), DriveCode minus stock, the arms alternating for `rounds` rounds of `steps` steps each.
    The profiler's own overhead inflates every op alike; the ranking, not the absolute time, is the finding. Prints
    the `top` rows; returns all, the largest extra time first."""
    from torch.profiler import profile

    step_fns = {
        "stock": train_step_fn(stock, inputs, False),
        "drivecode": train_step_fn(drivecode, inputs, True),
    }
    totals = {arm: {} for arm in step_fns}  # arm -> (op, shapes) -> [calls, self us]
    for _ in range(rounds):
        for arm, step in step_fns.items():
            step()  # warm (a first call of each round allocates)
            with profile(record_shapes=True) as prof:
                for _ in range(steps):
                    step()
                    _synchronize()
            for event in prof.key_averages(group_by_input_shape=True):
                slot = totals[arm].setdefault((event.key, str(event.input_shapes)), [0, 0.0])
                slot[0] += event.count
                slot[1] += event.self_cpu_time_total
    per_step = rounds * steps
    rows = []
    for key in totals["stock"].keys() | totals["drivecode"].keys():
        stock_calls, stock_us = totals["stock"].get(key, (0, 0.0))
        ours_calls, ours_us = totals["drivecode"].get(key, (0, 0.0))
        rows.append({"op": key[0], "input_shapes": key[1], "extra_calls": (ours_calls - stock_calls) / per_step,
                     "stock_us": stock_us / per_step, "drivecode_us": ours_us / per_step,
                     "extra_us": (ours_us - stock_us) / per_step})  # fmt: skip
    rows.sort(key=lambda row: -row["extra_us"])
    extra = sum(row["extra_us"] for row in rows)
    # Time in the ops the stock step never runs (the number path's own).
    only_ours = sum(row["drivecode_us"] for row in rows if row["stock_us"] == 0)
    print(f"\nDriveCode's extra self CPU time per train step, by op and input shapes ({per_step} steps an arm, "
          f"under the profiler): {extra:.0f} us in all, {only_ours:.0f} us in ops the stock step never runs; "
          f"the top {top}:")  # fmt: skip
    print(f"{'extra us':>9} {'calls':>6} {'stock us':>9} {'DriveCode us':>13}  op  input shapes")
    for row in rows[:top]:
        print(f"{row['extra_us']:9.1f} {row['extra_calls']:+6.1f} {row['stock_us']:9.1f} {row['drivecode_us']:13.1f}  "
              f"{row['op']}  {row['input_shapes']}")  # fmt: skip
    return rows


def run_config(name: str, args) -> dict:
    spec = CONFIGS[name]
    stock, drivecode = build(spec, args.device)
    inputs = make_inputs(stock, spec)
    gen_stock, gen_ours = alternate(
        lambda: generate_seconds(
            stock, inputs, args.new_tokens, numbers=False, number_every=args.number_every
        ),
        lambda: generate_seconds(
            drivecode, inputs, args.new_tokens, numbers=True, number_every=args.number_every
        ),
        args.repeats,
    )
    stock.train(), drivecode.train()
    step_stock, step_ours = train_step_fn(stock, inputs, False), train_step_fn(drivecode, inputs, True)
    train_stock, train_ours = alternate(lambda: timed(step_stock), lambda: timed(step_ours), args.repeats)
    rows = [("per-token generate", gen_stock, gen_ours, 1.05), ("train step", train_stock, train_ours, 1.03)]
    out = {}
    for what, ref, ours, target in rows:
        ref_ms, ours_ms = statistics.median(ref) * 1e3, statistics.median(ours) * 1e3
        # The ratio within each pair (measured seconds apart), then its median: drift of a shared machine cancels.
        ratio, low, high = median_with_ci([b / a for a, b in zip(ref, ours)])
        out[what] = {"stock_ms": ref_ms, "drivecode_ms": ours_ms, "ratio": ratio, "ratio_ci95": [low, high],
                     "target": target, "batch_x_seq": list(inputs["input_ids"].shape),
                     "device": args.device}  # fmt: skip
        # A per-token time t(1 + N) - t(1) at or under 0 in a repeat (a few decode steps within the noise): the
        # row's ratios mean nothing, and it says so.
        invalid = any(t <= 0 for t in ref + ours)
        if invalid:
            out[what]["invalid"] = "a decode time <= 0: more --new-tokens"
        print(f"{name:7} {what:22} {ref_ms:10.2f} {ours_ms:13.2f} {ratio:6.3f}x [{low:.3f}, {high:.3f}] "
              f"{target:6.2f}x" + ("  (meaningless: a decode time <= 0; more --new-tokens)" if invalid else ""),
              flush=True)  # fmt: skip
    if args.op_diff:
        out["train step op diff"] = op_diff(stock, drivecode, inputs)[:OP_DIFF_ROWS]
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=positive_int, default=15)
    parser.add_argument("--new-tokens", type=positive_int, default=24)
    parser.add_argument(
        "--number-every",
        type=non_negative_int,
        default=4,
        help="force <number_token> every N-th new token (0: ban it)",
    )
    parser.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")
    parser.add_argument("--device", default="cpu", help="where both arms run: cpu, cuda, cuda:1, ...")
    parser.add_argument("--tiny-only", action="store_true", help="only the tiny config (smoke run)")
    parser.add_argument("--json", default=None)
    parser.add_argument(
        "--op-diff",
        action="store_true",
        help="after each config's rows, profile the train steps and print the ops that DriveCode's step adds time to",
    )
    args = parser.parse_args(argv)
    check_device(parser, args.device)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # so that `synchronize` waits for this device (`--device cuda:1`)
    results = {}
    print(
        f"DriveCode on LLaVA-NeXT vs stock LLaVA-NeXT on {args.device}, {args.threads} CPU thread(s), "
        f"{args.repeats} pairs; ms: medians; ratio: median of the per-pair ratios, with a 95% bootstrap interval"
    )
    print(
        f"{'config':7} {'measure':22} {'stock ms':>10} {'DriveCode ms':>13} {'ratio':>7} {'95% CI':>16} {'target':>7}"
    )
    for name in ["tiny"] if args.tiny_only else ["tiny", "small"]:
        results[name] = run_config(name, args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
