"""Bundle preparation by phase: ``python -m benchmarks.bundle_phases N [--json FILE]``.

Builds the bundle table (``bundles.build_bundle_table``, empty cache) of the first N training
frames of the real 7-Scenes dev scene with the 7-Scenes CPU preset's ``BundleConfig`` and
prints one JSON object: pairs, CPU s (``time.process_time``, all threads) and wall s of the
build and of its two threaded phases (``scan_frames``: frames, retrieval geometry and SIFT;
``compute_matches``), CPU ms per pair, the 2-core upper bound ``2 / CPU s per pair``, the load
average at start and end, and the match statistics of the ``bundle_prep`` case computed over
every pair (verified matches per pair, patch-level matches at the preset's training
resolution, epipolar and depth-transfer errors under ground truth). For profiling a subset of
the scene (issue 14); the ``benchmarks.run`` case ``bundle_prep*`` is the reference figure.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.cases import BUNDLE_SCENE, shared_7scenes
from sgl_jax import bundles
from sgl_jax.config import load_preset
from sgl_jax.data import open_scene


def measure(num_frames: int) -> dict:
    config = load_preset("7scenes", "cpu")
    root = shared_7scenes()
    if not (root / BUNDLE_SCENE).is_dir():
        raise SystemExit(f"7-Scenes scene {BUNDLE_SCENE} not found at {root}")
    frames = open_scene(BUNDLE_SCENE, root, config=config.data).split("train")
    frames = frames.subset(range(min(num_frames, len(frames))))
    phases: dict[str, list[float]] = {}
    originals = {"scan": bundles.scan_frames, "match": bundles.compute_matches}

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            cpu, wall = time.process_time(), time.perf_counter()
            out = fn(*args, **kwargs)
            phases[name] = [time.process_time() - cpu, time.perf_counter() - wall]
            return out

        return wrapper

    load_start = os.getloadavg()[0]
    bundles.scan_frames = timed("scan", originals["scan"])
    bundles.compute_matches = timed("match", originals["match"])
    try:
        cpu, wall = time.process_time(), time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="sgl-bench-bundles-") as cache:
            table = bundles.build_bundle_table(
                frames, cache, config.bundle, config.train.bundle_size
            )
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    finally:
        bundles.scan_frames, bundles.compute_matches = originals["scan"], originals["match"]
    load_end = os.getloadavg()[0]
    pairs = len(table.pairs)
    counts = np.diff(table.offsets)
    hw = (config.data.image_height, config.data.image_width)
    scale = (hw[1] / table.image_hw[0, 1], hw[0] / table.image_hw[0, 0])
    raw = bundles.ground_truth_errors(table, frames)
    patch = bundles.ground_truth_errors(table, frames, None, hw, scale)
    patch_counts = np.bincount(patch["pair"], minlength=pairs)
    finite = np.isfinite(patch["transfer"])
    return dict(
        N=len(frames),
        pairs=pairs,
        cpu_s=cpu,
        wall_s=wall,
        cpu_ms_per_pair=1e3 * cpu / pairs,
        pairs_per_s_wall=pairs / wall,
        ub_pairs_per_s=2 / (cpu / pairs),
        load=(load_start, load_end),
        phases={name: [round(v, 2) for v in values] for name, values in phases.items()},
        matches_med=float(np.median(counts)),
        matches_p10=float(np.percentile(counts, 10)),
        patch_med=float(np.median(patch_counts)),
        patch_mean=float(patch_counts.mean()),
        raw_epi_med=float(np.nanmedian(raw["epipolar"])),
        raw_tr_med=float(np.nanmedian(raw["transfer"])),
        raw_tr_over8=float(100 * np.nanmean(raw["transfer"] > 8)),
        patch_epi_med=float(np.nanmedian(patch["epipolar"])),
        patch_tr_med=float(np.nanmedian(patch["transfer"])),
        patch_tr_over4=float(100 * np.mean(patch["transfer"][finite] > 4)),
    )


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("frames", type=int, help="first N training frames of the dev scene")
    parser.add_argument("--json", type=Path, help="also write the result to this file")
    args = parser.parse_args(argv)
    result = measure(args.frames)
    print(json.dumps(result))
    if args.json is not None:
        args.json.write_text(json.dumps({"result": result}, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
