#!/usr/bin/env bash
# GPU benchmark in under 5 minutes: forward fps and train img/s at 480x640, fp32 vs bf16,
# batch 1/4/8, device memory. Usage: benchmarks/gpu.sh [OUTPUT_DIR]   (default: $OUT or .)
# Writes OUTPUT_DIR/gpu_bench.json. Needs a CUDA-enabled jax in ${PYTHON:-python}.
set -euo pipefail
cd "$(dirname "$0")/.."
out_dir="${1:-${OUT:-.}}"
mkdir -p "$out_dir"
"${PYTHON:-python}" -c "import jax; print(jax.devices())"
timeout 290 "${PYTHON:-python}" -m benchmarks.gpu --json "$out_dir/gpu_bench.json" --budget-s 240
