#!/usr/bin/env bash
# CI: the package as a user gets it. Build the wheel, install it into a fresh virtual
# environment outside the clone, and from a directory outside the clone run every entry
# point's --help, load every preset, then a tiny train + eval on a tiny synthetic scene.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

python3 -m pip wheel --quiet --no-deps --wheel-dir "$work/dist" "$repo"
python3 -m venv "$work/venv"
"$work/venv/bin/python" -m pip install --quiet "$work"/dist/sgl_jax-*.whl
bin="$work/venv/bin"

cd "$work"
for tool in sgl-train sgl-eval sgl-check-data sgl-make-scene sgl-import-colmap sgl-plot-run \
    sgl-reproduce sgl-show-bundles sgl-localize sgl-export; do
    "$bin/$tool" --help >/dev/null
    echo "$tool --help: ok"
done

# The installed copy, not the clone, and every preset from it.
"$bin/python" - "$repo" <<'PY'
import sys
from pathlib import Path

import sgl_jax
import sgl_jax_configs
from sgl_jax import config

repo = Path(sys.argv[1]).resolve()
for module in (sgl_jax, sgl_jax_configs):
    where = Path(module.__file__).resolve()
    assert repo not in where.parents, f"{module.__name__} imported from the clone: {where}"
for dataset in config.PRESET_MODULES:
    for preset in ("cpu", "paper"):
        assert config.load_preset(dataset, preset).dataset == dataset
print(f"presets load from {Path(sgl_jax_configs.__file__).parent}")
PY

"$bin/sgl-make-scene" data/tiny --train-frames 6 --test-frames 2 >/dev/null
tiny=(
    --set model.width=0.125 --set model.spatial_layers=2
    --set data.image_height=48 --set data.image_width=64 --set data.augment=false
    --set bundle.max_tracks=64 --set bundle.min_matches=8
    --set train.batch_size=2 --set train.bundle_size=2 --set train.log_every=1
    --set eval.batch_size=2
)
"$bin/sgl-train" --scene tiny --data-root data --workdir runs/tiny --steps 6 "${tiny[@]}"
"$bin/sgl-eval" --scene tiny --workdir runs/tiny --data-root data --quiet >/dev/null
test -s runs/tiny/eval/tiny.json
test -s runs/tiny/eval_test.json
echo "wheel smoke test: ok"
