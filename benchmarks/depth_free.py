"""Issue 16's rows at one budget: ``python -m benchmarks.depth_free STEPS [ROW ...]``.

Trains the synthetic CPU preset (``stage1_steps=STEPS``, no stage 2) on ``data/room`` (dense
depth; ``bin/make-scene data/room``) and on ``data/room_colmap`` (the same frames as a COLMAP
project with SfM points; ``bin/make-scene data/room_colmap --format colmap``): with the SfM
points as targets (at two weights) and with the reprojection loss alone. ROW names pick rows
(default: all of :data:`ROWS`, one after the other). Evaluates each on the whole test split and
writes ``benchmarks/results/accuracy/issue16-STEPS-ROW.json`` per row (so rows can run side by
side).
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
    # LossConfig's sparse_weight (100 per metre: 1 cm of point error on the scale of 1 px of
    # the reprojection terms; a pixel is 1.5 cm at 2 m for the 160x120 frames) and the first
    # default, 1 per metre.
    (
        "sfm-points-w100",
        "data/room_colmap",
        ("loss.sparse_targets=true", "loss.sparse_weight=100"),
    ),
    ("sfm-points", "data/room_colmap", ("loss.sparse_targets=true", "loss.sparse_weight=1")),
    ("reprojection-only", "data/room_colmap", ("loss.sparse_targets=false",)),
)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    steps, chosen = int(argv[0]), set(argv[1:])
    unknown = chosen - {name for name, _, _ in ROWS}
    if unknown:
        raise SystemExit(f"unknown rows {sorted(unknown)}; rows: {[r[0] for r in ROWS]}")
    configure_xla_for_cpu()
    from sgl_jax import config as config_lib
    from sgl_jax import evaluate, train
    from sgl_jax.data import open_scene

    for name, path, sets in ROWS:
        if chosen and name not in chosen:
            continue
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
        row = dict(
            scene=path,
            overrides=list(sets),
            train_s=train_s,
            coord_err_cm_median=last["coord_err_cm_median"],
            depth_frac=last["depth_frac"],
            **summary["summary"],
        )
        print(name, row, flush=True)
        finite = {
            k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()
        }
        out = Path(__file__).parent / "results" / "accuracy" / f"issue16-{steps}-{name}.json"
        out.write_text(json.dumps(finite, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
