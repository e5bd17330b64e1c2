"""Batch-evaluation throughput of a trained run: ``python -m benchmarks.eval_throughput WORKDIR
[--scene synthetic] [--repeats 3] [--alphas 0.7] [--json FILE]``.

Loads the run's params and config (``evaluate.load_run``), opens the scene's test split
(``evaluate.open_test_frames``) once, then calls ``evaluate.evaluate_scene`` (or
``evaluate.sweep_alpha`` with several ``--alphas``) ``--repeats`` times and prints one JSON
object: frames/s of each call (the evaluation's own steady-state figure, after its warm-up
compile), min / median / max, the summary of the last call (so two checkouts can be compared
for identical results as well as speed), the commit, the CPU and the load average. Run it
from two checkouts one after another (``PYTHONPATH=<checkout>``) to compare code paths
(docs/PERFORMANCE.md, issue 13).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path

from benchmarks import timing
from sgl_jax import evaluate


def measure(workdir: str, scene: str, data_root: str, alphas: list[float], repeats: int) -> dict:
    params, config = evaluate.load_run(workdir)
    _, frames = evaluate.open_test_frames(scene, data_root, config, skip_bad_frames=False)
    rates, summaries = [], []
    for _ in range(repeats):
        if len(alphas) == 1:
            results = [
                evaluate.evaluate_scene(params, frames, config, alpha=alphas[0], progress=False)
            ]
        else:
            results = evaluate.sweep_alpha(params, frames, alphas, config, progress=False)[
                "results"
            ]
        rates.append(results[0]["summary"]["frames_per_second"])
        summaries.append([r["summary"] for r in results])
    return {
        "workdir": workdir,
        "scene": scene,
        "alphas": alphas,
        "frames": len(frames),
        "frames_per_second": rates,
        "frames_per_second_min_median_max": [min(rates), statistics.median(rates), max(rates)],
        "summaries": summaries[-1],
        "meta": {"cpu": timing.cpu_info(), "load_average": os.getloadavg()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("workdir")
    parser.add_argument("--scene", default="synthetic")
    parser.add_argument("--data-root", default="data")
    parser.add_argument("--alphas", default="0.7", help="comma-separated; several = a sweep")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="also write the result here")
    args = parser.parse_args()
    alphas = [float(a) for a in args.alphas.split(",")]
    result = measure(args.workdir, args.scene, args.data_root, alphas, args.repeats)
    text = json.dumps(result, indent=2, default=float)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
