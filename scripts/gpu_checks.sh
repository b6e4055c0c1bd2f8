#!/usr/bin/env bash
# The checks that need a GPU, in one go: the CUDA tests (tests/test_cuda.py), then the speed benchmarks with
# `--device cuda`. Each stage writes its output under OUT_DIR (default gpu_checks/) and the script goes on past
# a failed stage, so one run gives every figure it can; the exit code is the first failure's.
#
# Usage:  bash scripts/gpu_checks.sh [STAGE ...]      STAGE: tests, generate, vlm (default: all three)
#   OUT_DIR=dir      where the logs and JSON go
#   PYTHON=python3   the interpreter (with torch for CUDA; drivecode_hf installed or importable from src/)
#   WHEELS=dir       wheels to install first, offline, into a private folder (a machine without the package's
#                    requirements and no network: e.g. transformers==5.27.1, huggingface_hub, kernels)
#   QUICK=1          the benchmarks' short settings (--quick; 5 VLM pairs)
#   DEVICE=cuda:1    another GPU; DEVICE=cpu runs the same stages on the CPU (to check this script, slowly)
# Expect minutes, most of it inductor compiling the CUDA-graph decode steps (tiny and SmolLM2-size models).
set -uo pipefail
cd "$(dirname "$0")/.."

export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TOKENIZERS_PARALLELISM=false PYTHONUNBUFFERED=1
PYTHON="${PYTHON:-python3}"
OUT_DIR="${OUT_DIR:-gpu_checks}"
export DRIVECODE_TEST_DEVICE="${DEVICE:-cuda}"  # read by tests/test_cuda.py
mkdir -p "$OUT_DIR"
if [ -n "${WHEELS:-}" ]; then
    site="${TMPDIR:-/tmp}/drivecode_gpu_site"
    "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --upgrade --target "$site" "$WHEELS"/*.whl || exit 1
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"  # the checkout's code, installed or not

"$PYTHON" - <<'EOF' 2>&1 | tee "$OUT_DIR/environment.txt" || exit 1
import os, torch, transformers, drivecode_hf
device = torch.device(os.environ["DRIVECODE_TEST_DEVICE"])
if device.type == "cuda":
    assert torch.cuda.is_available(), f"gpu_checks.sh: DEVICE={device} but torch sees no CUDA device"
    name = torch.cuda.get_device_name(device)
else:
    name = f"{device} (no GPU)"
print(f"{name}; torch {torch.__version__}; transformers {transformers.__version__}; "
      f"drivecode_hf from {drivecode_hf.__file__}")
EOF

stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=(tests generate vlm)
quick=()
vlm_repeats=15
if [ -n "${QUICK:-}" ]; then quick=(--quick); vlm_repeats=5; fi
status=0
for stage in "${stages[@]}"; do
    echo "== $stage"
    case "$stage" in
        tests) "$PYTHON" -m pytest -q -rs -p no:cacheprovider tests/test_cuda.py 2>&1 | tee "$OUT_DIR/tests.txt" ;;
        generate)
            "$PYTHON" benchmarks/bench_generate.py --settings --device "$DRIVECODE_TEST_DEVICE" \
                --models tiny,small-random --step-split "${quick[@]}" \
                --json "$OUT_DIR/bench_generate_settings.json" 2>&1 \
                | tee "$OUT_DIR/bench_generate_settings.txt" ;;
        vlm)
            "$PYTHON" benchmarks/bench_vlm.py --device "$DRIVECODE_TEST_DEVICE" --repeats "$vlm_repeats" \
                --json "$OUT_DIR/bench_vlm.json" 2>&1 | tee "$OUT_DIR/bench_vlm.txt" ;;
        *) echo "gpu_checks.sh: unknown stage '$stage' (choose from tests, generate, vlm)"; false ;;
    esac
    code=$?
    [ "$code" -eq 0 ] || { echo "== $stage failed (exit $code)"; [ "$status" -ne 0 ] || status=$code; }
done
exit "$status"
