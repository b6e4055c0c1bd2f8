"""Instructions per decode token of DriveCode's `generate` against the base LM's stock `generate`, counted by
valgrind's callgrind, side by side in one run.

Why instructions: on a shared 2-core CPU the wall-clock ratios of `bench_generate.py --settings` move by a few
percent between runs, which is the size of what the number loop adds to a tiny model's step. An instruction count
repeats to within about 0.7% between runs (and a ratio within one run better), so it resolves what a change to the
loop saves; it does not see cache misses or memory stalls, so it complements the timed table and does not
replace it. The rows are those of
`bench_generate.py --settings`: the tiny (hidden 256) Llama, the base LM's stock `generate` against DriveCode
(`drivecode` mode, numbers fed back) under the same setting, eager with the dynamic cache, with the static cache,
and static + compiled (`bench_generate`'s CPU `CompileConfig`: inductor, `fullgraph=True`, `dynamic=False`), at
batch 1 (where the loop's per-step work weighs most; `--batches 1,16` adds 16), a `<number_token>` forced every
4th step and word steps only.

Per token is `(I(N + 1 new tokens) - I(1 new token)) / N`, so the prefill cancels out; each arm is warmed up first.
The script re-executes itself under `valgrind --tool=callgrind` with the counting off; after a first warm-up of
every arm (imports, building the models, compiling: ~10x faster uncounted) it turns counting on and reads the
counters with `callgrind_control` between the calls (`valgrind` is the Debian/Ubuntu package of that name).
Valgrind cannot run AVX-512 code, so the compiled rows' kernels are built for AVX2 (inductor's `cpp.simdlen=256`,
`cpp.march="x86-64-v3"`; eager ATen already picks AVX2 under valgrind), in both arms alike.

Run (from the repo root):
    python benchmarks/bench_decode_instructions.py               # batch 1, all three settings: ~10 min on 2 CPU cores
    python benchmarks/bench_decode_instructions.py --settings dynamic --new-tokens 8   # one setting, fewer tokens
Options: --settings (comma-separated, from dynamic, static, compiled), --batches 1,16 (batch 16 computes 16 rows
per step under valgrind: about an hour more), --new-tokens N (default 32), --json PATH (also writes the counts as
JSON).

Measured on this project's 2-core CPU (2026-12-20, torch 2.13, transformers 5.27.1), batch 1, in three steps of
the loop: 553f10e (every direct decode step asked the LM for `output_hidden_states=[-1]`), d36f0d3 (the head's
input taken by a forward hook on the LM's decoder, checked at the first step) and 4d412ad (the direct steps
prepared by the wrapped LM's own `prepare_inputs_for_generation`, so that transformers' remote-code
`cache_position` shim, an `inspect.signature(self.forward)` at every call of a class registered for the Auto
classes, runs at the prefill only):
    | setting              | numbers                 | 553f10e | d36f0d3 | 4d412ad |
    | eager, dynamic cache | a number every 4th step | 1.0744  | 1.0598  | 1.0434  |
    | eager, dynamic cache | word steps only         | 1.0508  | 1.0376  | 1.0209  |
    | static cache         | a number every 4th step | 1.0660  | 1.0528  | 1.0349  |
    | static cache         | word steps only         | 1.0491  | 1.0360  | 1.0182  |
(the base LM's step: 8.97-8.99 M instructions with the dynamic cache, 9.87-9.90 M with the static one). The
d36f0d3 column (run at 1d31755, which changed only this script) and the 4d412ad one are each a run of the
default, 566 s alone and 706 s with other work on the second core; the 553f10e column is from a `--batches 1,16`
run side by side with one of d36f0d3, stopped during batch 16, its batch-1 dumps read with `read_dumps`. At
5ecbf1f (the check for inputs only the wrapper reads made once per `generate`, not at every step) the default gave
1.0425 / 1.0201 / 1.0346 / 1.0171, in 1750 s with the main job and another valgrind run sharing the cores.
What a word step still added at 5ecbf1f (~0.18 M instructions, ~2.0% of this model's step) was DriveCode's bookkeeping:
mostly transformers' output-capture hooks, which DriveCode's forward installs on the LM's layers by asking for its
last hidden state at the prefill (inactive in the decode steps, but each hooked module takes the slow call path:
~72 of the ~82 Python calls a step adds, counted by cProfile; the stock LM with those hooks installed costs 1.013x
the instructions per word step of a copy without, 0.12 M of the 0.18 M), then the `<number_token>` flag folded into
the stop check's host sync and the values column. A number every 4th step adds ~2.2% more: the projector and the head,
~0.8 M instructions per number.

With the compiled setting (added at 7af9bea; before it callgrind could not run the AVX-512 kernels inductor builds
here), at 98b4191, at 038cf1b (the step's tokens and stop flags read in one host copy instead of eq, max, eq, any
and stack) and at f0bbec2 (the chosen values kept as columns, joined where a step runs the forward and at the end,
instead of a cat at every step), one run each, ~10 min alone (DriveCode's count per token, then the ratio):
    | setting              | numbers                 | 98b4191          | 038cf1b          | f0bbec2          |
    | eager, dynamic cache | a number every 4th step | 9.431 M  1.0424  | 9.425 M  1.0384  | 9.364 M  1.0366  |
    | eager, dynamic cache | word steps only         | 9.239 M  1.0184  | 9.229 M  1.0150  | 9.199 M  1.0176  |
    | static cache         | a number every 4th step | 10.324 M 1.0383  | 10.308 M 1.0349  | 10.237 M 1.0275  |
    | static cache         | word steps only         | 10.133 M 1.0177  | 10.120 M 1.0144  | 10.043 M 1.0115  |
    | static + compiled    | a number every 4th step | 5.955 M  1.0653  | 5.906 M  1.0562  | 5.869 M  1.0508  |
    | static + compiled    | word steps only         | 5.766 M  1.0286  | 5.713 M  1.0186  | 5.671 M  1.0132  |
(the base LM's step: 9.03-9.09 M dynamic, 9.93-9.98 M static, 5.59-5.61 M compiled; a count moves by up to ~0.5%
from one run to the next, the base arm's too: its dynamic word-steps count fell by 52 k between the last two runs,
which is why that ratio rose while DriveCode's count fell by 30 k; compare the ratios, both arms counted in the
same run, or DriveCode's own counts). The compiled LM step is ~5.6 M instructions, so the eager number path around
it (~0.76 M a number) weighs more there than next to the eager step. The static rows of the 98b4191 run are 0.4
points above the 5ecbf1f run's, the same code.

At 226ccd1 (a step whose every row feeds a number, i.e. every number step at batch 1, embedded by the projector
alone on the 2-D value column, and the head's values kept without the `where` that picks numbers out of words: 14
aten ops a number instead of 26) and at its parent 55efcf3, the two runs at the same time (with the main job on
the cores, ~23 min each):
    | setting              | numbers                 | 55efcf3          | 226ccd1          |
    | eager, dynamic cache | a number every 4th step | 9.372 M  1.0350  | 9.321 M  1.0283  |
    | eager, dynamic cache | word steps only         | 9.176 M  1.0123  | 9.178 M  1.0122  |
    | static cache         | a number every 4th step | 10.262 M 1.0330  | 10.208 M 1.0261  |
    | static cache         | word steps only         | 10.068 M 1.0123  | 10.069 M 1.0109  |
    | static + compiled    | a number every 4th step | 5.876 M  1.0530  | 5.824 M  1.0431  |
    | static + compiled    | word steps only         | 5.681 M  1.0142  | 5.690 M  1.0150  |
A number now costs ~0.53-0.57 M instructions (four times the gap between the two rows of a setting), ~0.78 M
before; the word rows moved within a run's spread. A second run of 226ccd1 right after, alone (976 s), gave
1.0288 / 1.0135, 1.0277 / 1.0128 and 1.0431 / 1.0144 (DriveCode 9.319 / 9.187, 10.202 / 10.069, 5.819 / 5.672 M).

At 2cc67f7 (a decode step runs the head and the projector as functions, the GELU on ATen's kernel instead of
oneDNN's) against c68648e, the two runs at the same time (557 s each); then 610ac3c (the two functions' weights
bound once per `generate`) with `--settings dynamic,compiled`, run beside a prototype:
    | setting              | numbers                 | c68648e          | 2cc67f7          | 610ac3c          |
    | eager, dynamic cache | a number every 4th step | 9.286 M  1.0275  | 9.253 M  1.0217  | 9.234 M  1.0202  |
    | eager, dynamic cache | word steps only         | 9.158 M  1.0114  | 9.174 M  1.0119  | 9.167 M  1.0120  |
    | static cache         | a number every 4th step | 10.174 M 1.0254  | 10.148 M 1.0217  |                  |
    | static cache         | word steps only         | 10.044 M 1.0120  | 10.054 M 1.0101  |                  |
    | static + compiled    | a number every 4th step | 5.801 M  1.0409  | 5.764 M  1.0329  | 5.734 M  1.0284  |
    | static + compiled    | word steps only         | 5.670 M  1.0134  | 5.672 M  1.0146  | 5.679 M  1.0150  |
A number costs ~0.27-0.30 M instructions at 610ac3c. The timed gain is larger than this count shows (callgrind does
not see cache misses): see docs/generation.md, "The number path as two functions".
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from _args import positive_int, positive_int_list  # noqa: E402  (benchmarks/_args.py, after the environment)

SETTINGS = {
    "dynamic": ("eager, dynamic cache", {}),
    "static": ("static cache", {"cache_implementation": "static", "disable_compile": True}),
    # + `compile_config` (bench_generate's CPU one), set in the child where transformers is imported.
    "compiled": ("static + compiled", {"cache_implementation": "static"}),
}
NUMBERS = {4: "a number every 4th step", 0: "word steps only"}
_CHILD = "--_callgrind-child"


def child(args) -> None:
    """Runs under callgrind: every arm's calls, with a counter dump (labelled `b{batch}-{setting}-every{k}-{arm}-{n}`)
    after each."""
    import torch
    import torch._inductor.config
    from bench_generate import ForceEvery, prompt, settings_lm  # benchmarks/bench_generate.py
    from transformers import CompileConfig, LogitsProcessorList

    from drivecode_hf import DriveCodeProcessor, wrap_pretrained_lm

    torch.set_num_threads(1)
    # Valgrind runs AVX2 but not AVX-512 (it hides it from ATen's CPU check, but inductor reads /proc/cpuinfo
    # and compiles with -march=native): the compiled kernels are built for AVX2, in both arms alike.
    torch._inductor.config.cpp.simdlen = 256
    torch._inductor.config.cpp.march = "x86-64-v3"
    compile_config = CompileConfig(fullgraph=True, dynamic=False, mode="default")
    compile_config._compile_all_devices = True  # the stock switch for compiling on CPU, as in bench_generate
    lm, tokenizer, _ = settings_lm("tiny", "")
    # DriveCode wraps its own copy of the LM, as in bench_generate (shared output-capture hooks would slow both).
    drivecode, tokenizer = wrap_pretrained_lm(copy.deepcopy(lm), tokenizer, number_mode="drivecode")
    lm.resize_token_embeddings(drivecode.get_input_embeddings().num_embeddings)
    drivecode.eval()
    processor = DriveCodeProcessor(tokenizer=tokenizer)
    number_token_id = drivecode.config.number_token_id

    def control(*command: str) -> None:
        # callgrind_control exits 0 even when it finds no such task; it reads a hint with "/" or "|" as one.
        result = subprocess.run(
            ["callgrind_control", *command, str(os.getpid())], capture_output=True, text=True
        )
        if result.returncode != 0 or "not detected" in result.stdout + result.stderr:
            raise RuntimeError(f"callgrind_control {' '.join(command)}: {result.stdout}{result.stderr}")

    def dump(label: str) -> None:
        control("-d", label)

    def instrument(state: str) -> None:
        control("-i", state)

    rows = []
    for batch in args.batches:
        enc = processor(
            text=[prompt(i) for i in range(batch)], return_tensors="pt", padding=True, padding_side="left"
        )
        enc = {k: enc[k] for k in ("input_ids", "attention_mask", "number_values")}
        for setting in args.settings:
            extra = dict(SETTINGS[setting][1])
            if "cache_implementation" in extra:
                extra["max_cache_len"] = enc["input_ids"].shape[1] + args.new_tokens + 8
            if setting == "compiled":
                extra["compile_config"] = compile_config
            for every in NUMBERS:

                def run(model, n, enc=enc, extra=extra, every=every):
                    inputs = (
                        enc if model is drivecode else {k: enc[k] for k in ("input_ids", "attention_mask")}
                    )
                    processors = LogitsProcessorList([ForceEvery(number_token_id, every)])
                    with torch.no_grad():
                        model.generate(
                            **inputs,
                            max_new_tokens=n,
                            min_new_tokens=n,
                            do_sample=False,
                            logits_processor=processors,
                            pad_token_id=tokenizer.pad_token_id,
                            **extra,
                        )

                rows.append((f"b{batch}-{setting}-every{every}", run, (batch, setting, every)))
    # Warm-up without counting (callgrind starts with its instrumentation off): imports, building the models and
    # compiling run ~10x faster than counted. A forced number is produced and fed back in each warm-up run.
    for _, run, _ in rows:
        for model in (lm, drivecode):
            run(model, 9)
    instrument("on")
    for row, run, (batch, setting, every) in rows:
        for arm, model in (("base", lm), ("drivecode", drivecode)):
            run(model, 9)  # warm-up, counted (dumped apart): the code paths the counted calls take
            dump(f"{row}-{arm}-warm")
            for n in (1, args.new_tokens + 1):
                run(model, n)
                dump(f"{row}-{arm}-{n}")
        print(f"  counted batch {batch}, {SETTINGS[setting][0]}, {NUMBERS[every]}", flush=True)


def read_dumps(prefix: str) -> dict[str, int]:
    """`{label: instructions}` from the callgrind dump files `prefix.1`, `prefix.2`, ..."""
    counts = {}
    for path in glob.glob(prefix + ".*"):
        if not path.rsplit(".", 1)[1].isdigit():
            continue
        with open(path) as handle:
            head = handle.read(8192)
        label = re.search(r"^desc: Trigger: dump (\S+)", head, re.MULTILINE)
        total = re.search(r"^summary: (\d+)", head, re.MULTILINE)
        if label and total:
            counts[label.group(1)] = int(total.group(1))
    return counts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--batches", type=positive_int_list, default=[1], help="comma-separated batch sizes (default 1)"
    )
    parser.add_argument(
        "--settings", default="dynamic,static,compiled", help=f"comma-separated, from {', '.join(SETTINGS)}"
    )
    parser.add_argument("--new-tokens", type=positive_int, default=32)
    parser.add_argument("--json", default=None, help="also write the counts to this JSON file")
    parser.add_argument(_CHILD, dest="child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.settings = args.settings.split(",")
    unknown = [s for s in args.settings if s not in SETTINGS]
    if unknown:
        parser.error(
            f"--settings: unknown {', '.join(map(repr, unknown))}; choose from {', '.join(SETTINGS)}"
        )
    if args.child:
        child(args)
        return
    if shutil.which("valgrind") is None or shutil.which("callgrind_control") is None:
        raise SystemExit("bench_decode_instructions: needs valgrind (`apt-get install valgrind`).")

    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        prefix = os.path.join(out, "callgrind.out")
        command = [
            "valgrind",
            "--tool=callgrind",
            "--instr-atstart=no",  # the child turns it on after its warm-up
            f"--callgrind-out-file={prefix}",
            sys.executable,
            os.path.abspath(__file__),
            _CHILD,
            "--batches",
            ",".join(map(str, args.batches)),
            "--settings",
            ",".join(args.settings),
            "--new-tokens",
            str(args.new_tokens),
        ]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (os.path.dirname(os.path.abspath(__file__)), env.get("PYTHONPATH")) if p
        )
        print("bench_decode_instructions: running under callgrind (~10 min at batch 1) ...", flush=True)
        # The child's progress lines come through; valgrind's own messages are shown only if it fails.
        result = subprocess.run(command, env=env, stderr=subprocess.PIPE, text=True)
        if result.returncode != 0:
            sys.stderr.write(result.stderr[-4000:])
            raise SystemExit(
                f"bench_decode_instructions: the callgrind run failed (exit {result.returncode})."
            )
        counts = read_dumps(prefix)

    n = args.new_tokens
    rows, results = [], []
    for batch in args.batches:
        for setting in args.settings:
            for every, numbers in NUMBERS.items():
                row = f"b{batch}-{setting}-every{every}"
                per_token = {
                    arm: (counts[f"{row}-{arm}-{n + 1}"] - counts[f"{row}-{arm}-1"]) / n
                    for arm in ("base", "drivecode")
                }
                ratio = per_token["drivecode"] / per_token["base"]
                rows.append(
                    (
                        str(batch),
                        SETTINGS[setting][0],
                        numbers,
                        f"{per_token['drivecode'] / 1e6:.3f} M",
                        f"{per_token['base'] / 1e6:.3f} M",
                        f"{ratio:.4f}",
                    )
                )
                results.append(
                    {
                        "batch": batch,
                        "setting": SETTINGS[setting][0],
                        "number_every": every,
                        "drivecode_instructions_per_token": per_token["drivecode"],
                        "base_instructions_per_token": per_token["base"],
                        "ratio": ratio,
                    }
                )

    import torch
    import transformers

    print(
        f"\nbench_decode_instructions: tiny random Llama (hidden 256, 4 layers), 1 thread; instructions per decode "
        f"token over {n} new tokens (callgrind), DriveCode `generate` (drivecode mode) vs the base LM's stock "
        f"`generate`, same setting; torch {torch.__version__}, transformers {transformers.__version__}; "
        f"{time.perf_counter() - started:.0f} s"
    )
    header = ("batch", "setting", "numbers", "drivecode", "base LM", "ratio")
    widths = [max(len(r[i]) for r in (*rows, header)) for i in range(len(header))]
    for line in (header, tuple("-" * w for w in widths), *rows):
        print("| " + " | ".join(c.ljust(w) for c, w in zip(line, widths)) + " |")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"new_tokens": n, "rows": results}, handle, indent=2)


if __name__ == "__main__":
    main()
