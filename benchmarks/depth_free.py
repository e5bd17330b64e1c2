"""Issue 16's rows at one budget: ``python -m benchmarks.depth_free STEPS``.

Trains the synthetic CPU preset (``stage1_steps=STEPS``, no stage 2) on ``data/room`` (dense
depth; ``bin/make-scene data/room``) and twice on ``data/room_colmap`` (the same frames as a
COLMAP project with SfM points; ``bin/make-scene data/room_colmap --format colmap``): with the
SfM points as targets and with the reprojection loss alone. Evaluates each on the whole test
split and writes ``benchmarks/results/accuracy/issue16-STEPS.json``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from sgl_jax.runtime import configure_xla_for_cpu

ROWS = (
    ("depth", "data/room", ()),
    ("sfm-points", "data/room_colmap", ("loss.sparse_targets=true",)),
    ("reprojection-only", "data/room_colmap", ("loss.sparse_targets=false",)),
)


def main(argv: list[str] | None = None) -> int:
    steps = int((argv or sys.argv[1:])[0])
    configure_xla_for_cpu()
    from sgl_jax import config as config_lib
    from sgl_jax import evaluate, train
    from sgl_jax.data import open_scene

    out = {}
    for name, path, sets in ROWS:
        config = config_lib.override(
            config_lib.load_preset("synthetic", "cpu"),
            [f"train.stage1_steps={steps}", "train.stage2_steps=0", *sets],
        )
        scene = open_scene(path)
        workdir = Path(f"runs/i16-{name}-{steps}")
        started = time.perf_counter()
        result = train.train(config, scene, workdir, progress=False)
        train_s = time.perf_counter() - started
        rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
        last = [r for r in rows if r.get("event") == "train"][-1]
        summary = evaluate.evaluate_scene(result.state.params, scene, config, progress=False)
        out[name] = dict(
            train_s=train_s,
            coord_err_cm_median=last["coord_err_cm_median"],
            depth_frac=last["depth_frac"],
            **summary["summary"],
        )
        print(name, out[name], flush=True)
    finite = {
        row: {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in d.items()}
        for row, d in out.items()
    }
    path = Path(__file__).parent / "results" / "accuracy" / f"issue16-{steps}.json"
    path.write_text(json.dumps(finite, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
