#!/usr/bin/env bash
# GPU benchmark in under 5 minutes: forward fps and train img/s at 480x640, fp32 vs bf16,
# batch 1/4/8, device memory (benchmarks.gpu, ~2 min), then a short paper-preset stage 1 on
# the synthetic full scene with test evaluations every 250 steps (benchmarks.gpu_train,
# ~2.5 min). Usage: benchmarks/gpu.sh [OUTPUT_DIR]   (default: $OUT or .)
# Writes OUTPUT_DIR/gpu_bench.json (microbenchmarks + "stage1_run"); the scene and run
# live in a temporary folder.
# Needs a CUDA-enabled jax in ${PYTHON:-python}; docs/PERFORMANCE.md says how to read it.
set -euo pipefail
cd "$(dirname "$0")/.."
out_dir="${1:-${OUT:-.}}"
mkdir -p "$out_dir"
"${PYTHON:-python}" -c "import jax; print(jax.devices())"
# The training run goes on even if the microbenchmarks fail (it merges into the same JSON).
timeout 140 "${PYTHON:-python}" -m benchmarks.gpu --json "$out_dir/gpu_bench.json" \
  --budget-s 110 || echo "benchmarks.gpu exited with status $?" >&2
timeout 150 "${PYTHON:-python}" -m benchmarks.gpu_train --json "$out_dir/gpu_bench.json" \
  --budget-s 140
