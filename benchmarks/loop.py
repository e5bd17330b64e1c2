"""Does the training loop run at the step's speed? (issue 14, point 4)

:func:`run_loop` runs the real loop (``sgl_jax.train.train``, the code ``bin/train`` runs) on a
small synthetic scene rendered at the synthetic CPU preset's size, stage 1 then a few stage-2
steps, and then the isolated jitted steps (``train_step_stage1`` / ``train_step_stage2``) of
the same config on batches of the same shapes, starting from the loop's final state. Per
stage it reports the loop's steps/s (the ``steps_per_second`` of the stage's last
``metrics.jsonl`` row: since the stage's first, compiling step, up to a fetch of the metrics,
so neither the final checkpoint nor the bundle-table build counts), the isolated steps/s
(``steps`` back-to-back calls, each waited for, as ``benchmarks.cases.Carry`` times them) and
their ratio (target >= 0.9).

Where the loop's time goes: :class:`LoopTimers` wraps, for the duration of the run only, the
functions the loop calls (nothing in ``sgl_jax`` changes): ``next()`` of the stage-1 batch
iterator (waiting for the prefetch thread), ``shard_batch`` (host -> device copy), the step
call (dispatch; it returns before the step ends where XLA runs asynchronously), the metrics
fetch at log steps (waits for the step), checkpoint saves, and, in the producer threads,
``make_batch`` / ``BundleBatches`` (the batch assembly and augmentation that shares the cores
with the step). The process CPU time over the loop says how many cores the run kept busy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import load_average

LOOP_SCENE_FRAMES = 24  # training frames of the rendered scene (one sequence)
LOOP_STAGE1_STEPS = 300
LOOP_STAGE2_STEPS = 20
ISOLATED_STEPS = {1: 150, 2: 20}


class LoopTimers:
    """Seconds spent in the functions the training loop calls, per stage, while active.

    ``patch()`` is a context manager that replaces the module attributes the loop looks up
    (``sgl_jax.train``'s step functions and ``_finite_or_raise``, ``sgl_jax.checkpoint``'s
    ``save_checkpoint``, the sharding module's ``shard_batch``, the pipeline's
    ``BatchIterator.__next__`` and ``make_batch``, ``BundleBatches.__call__``) with timed
    wrappers and restores them on exit.
    """

    def __init__(self) -> None:
        self.seconds: dict[int, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.calls: dict[int, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.stage = 1

    def add(self, name: str, seconds: float, stage: int | None = None) -> None:
        stage = self.stage if stage is None else stage
        self.seconds[stage][name] += seconds
        self.calls[stage][name] += 1

    def timed(self, name: str, fn, stage: int | None = None, first: str | None = None):
        """``fn`` timed under ``name``; its first call in a stage under ``first`` if given (the
        compiling step call, and the metrics fetch that waits for that step)."""

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            where = self.stage if stage is None else stage
            seen = self.calls[where][name] + self.calls[where].get(first, 0)
            label = first if first is not None and seen == 0 else name
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.add(label, time.perf_counter() - start, where)

        return wrapper

    def staged_step(self, stage: int, fn):
        timed = self.timed("step_call", fn, stage, first="first_step_call")

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            self.stage = stage
            return timed(*args, **kwargs)

        return wrapper

    @contextlib.contextmanager
    def patch(self):
        from sgl_jax import checkpoint, sharding
        from sgl_jax import train as train_lib
        from sgl_jax.data import bundle_batches, pipeline

        replaced = [
            (train_lib, "train_step_stage1", self.staged_step(1, train_lib.train_step_stage1)),
            (train_lib, "train_step_stage2", self.staged_step(2, train_lib.train_step_stage2)),
            (
                train_lib,
                "_finite_or_raise",
                self.timed(
                    "metrics_fetch", train_lib._finite_or_raise, first="first_metrics_fetch"
                ),
            ),
            (checkpoint, "save_checkpoint", self.timed("checkpoint", checkpoint.save_checkpoint)),
            (sharding, "shard_batch", self.timed("shard_batch", sharding.shard_batch)),
            (
                pipeline.BatchIterator,
                "__next__",
                self.timed("batch_wait", pipeline.BatchIterator.__next__, 1),
            ),
            (pipeline, "make_batch", self.timed("producer_make_batch", pipeline.make_batch, 1)),
            (
                bundle_batches.BundleBatches,
                "__call__",
                self.timed("producer_bundle_batch", bundle_batches.BundleBatches.__call__, 2),
            ),
        ]
        saved = [(owner, name, getattr(owner, name)) for owner, name, _ in replaced]
        for owner, name, new in replaced:
            setattr(owner, name, new)
        try:
            yield self
        finally:
            for owner, name, old in saved:
                setattr(owner, name, old)

    def per_step_ms(self, stage: int, steps: int) -> dict[str, float]:
        """Milliseconds per step of each timed function in ``stage`` (``first_*``: the first
        call's milliseconds, not spread over the steps)."""
        return {
            k: 1e3 * v / (1 if k.startswith("first_") else max(steps, 1))
            for k, v in sorted(self.seconds[stage].items())
        }


def loop_config(smoke: bool, stage1_steps: int, stage2_steps: int):
    """The synthetic CPU preset (the main job's), shortened: ``stage1_steps`` + ``stage2_steps``
    steps, no test evaluations, no checkpoint before a stage's end. Smoke: a tiny net at 32x48."""
    from benchmarks import cases
    from sgl_jax.config import load_preset

    preset = load_preset("synthetic", "cpu")
    train = dataclasses.replace(
        preset.train,
        stage1_steps=stage1_steps,
        stage2_steps=stage2_steps,
        eval_every=0,
        checkpoint_every=10**9,
        log_every=min(preset.train.log_every, max(stage1_steps // 2, 1)),
    )
    config = dataclasses.replace(preset, train=train)
    if smoke:
        data = dataclasses.replace(preset.data, image_height=32, image_width=48)
        bundle = dataclasses.replace(preset.bundle, min_matches=8)
        config = dataclasses.replace(
            config, model=cases.model_config("cpu", True), data=data, bundle=bundle
        )
    return config


def _isolated(step_fn, state, batch_np: dict, config, steps: int) -> tuple[list[float], object]:
    """Wall ms of ``steps`` back-to-back calls of ``step_fn`` (each waited for) on one batch,
    after one untimed (compiling) call; returns the times and the last state."""
    from sgl_jax import sharding

    # Placed as the loop places them, so that the loop's compiled step is reused.
    mesh = sharding.make_mesh()
    batch = sharding.shard_batch(batch_np, mesh)
    state = sharding.replicate(state, mesh)
    state, metrics = step_fn(state, batch, config)
    jax.block_until_ready((state, metrics))
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        state, metrics = step_fn(state, batch, config)
        jax.block_until_ready((state, metrics))
        times.append((time.perf_counter() - start) * 1e3)
    return times, state


def _stage_rows(metrics_file: Path) -> dict[int, dict]:
    """The last training row of each stage in ``metrics.jsonl``."""
    last = {}
    for line in metrics_file.read_text().splitlines():
        row = json.loads(line)
        if row.get("event", "train") == "train":
            last[row["stage"]] = row
    return last


def run_loop(
    smoke: bool = False,
    stage1_steps: int = LOOP_STAGE1_STEPS,
    stage2_steps: int = LOOP_STAGE2_STEPS,
    isolated_steps: dict[int, int] | None = None,
    scene_frames: int = LOOP_SCENE_FRAMES,
) -> list[dict]:
    """One loop run and the isolated steps after it: a row per stage (see the module doc)."""
    from sgl_jax import train as train_lib
    from sgl_jax.data import bundle_batches, open_scene, pipeline, synthetic

    isolated_steps = isolated_steps or ISOLATED_STEPS
    config = loop_config(smoke, stage1_steps, stage2_steps)
    scene_config = synthetic.SyntheticSceneConfig(
        width=config.data.image_width,
        height=config.data.image_height,
        train_sequences=1,
        train_frames=scene_frames,
        test_sequences=1,
        test_frames=1,
    )
    timers = LoopTimers()
    with tempfile.TemporaryDirectory(prefix="sgl-bench-loop-") as root:
        synthetic.make_scene(f"{root}/scene", scene_config, seed=0, workers=1, progress=False)
        scene = open_scene(f"{root}/scene")
        load_before = load_average()
        cpu, wall = time.process_time(), time.perf_counter()
        with timers.patch():
            result = train_lib.train(config, scene, f"{root}/run", progress=False)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        load_loop = load_average()
        last = _stage_rows(Path(root) / "run" / train_lib.METRICS_FILE)
        frames = scene.split("train")
        table = train_lib.bundles.build_bundle_table(
            frames, f"{root}/run/bundles", config.bundle, config.train.bundle_size
        )
        batches = {
            1: pipeline.make_batch(
                frames, config.data, config.train.batch_size, config.train.seed, stage1_steps
            ),
            2: bundle_batches.BundleBatches(frames, table, config)(stage1_steps),
        }
        state = result.state
        isolated = {}
        # Each step donates its state: every isolated run gets its own copy of the params.
        own = lambda: jax.tree.map(jnp.copy, state.params)  # noqa: E731
        state1 = train_lib.create_train_state(own(), config.train, stage=1)
        isolated[1], _ = _isolated(
            train_lib.train_step_stage1, state1, batches[1], config, isolated_steps[1]
        )
        if stage2_steps:
            state2 = train_lib.create_train_state(own(), config.train, stage=2)
            isolated[2], _ = _isolated(
                train_lib.train_step_stage2, state2, batches[2], config, isolated_steps[2]
            )
    load_after = load_average()
    rows = []
    for stage, times in isolated.items():
        steps = (stage1_steps if stage == 1 else stage2_steps) - 1  # the compiling step is out
        loop_rate = last[stage]["steps_per_second"]
        isolated_mean_ms = float(np.mean(times))
        isolated_rate = 1e3 / isolated_mean_ms
        shape = batches[stage]["image"].shape
        rows.append(
            {
                "name": f"loop_vs_step/stage{stage}/synthetic-cpu/"
                f"{config.data.image_height}x{config.data.image_width}/b{config.train.batch_size}",
                "stage": stage,
                "batch_image_shape": list(shape),
                "loop_steps": steps + 1,
                "loop_steps_per_s": loop_rate,
                "loop_ms_per_step": 1e3 / loop_rate if loop_rate else None,
                "isolated_steps": len(times),
                "isolated_steps_per_s": isolated_rate,
                "isolated_ms_mean": isolated_mean_ms,
                "isolated_ms_median": float(np.median(times)),
                "isolated_ms_min": float(np.min(times)),
                "isolated_ms_max": float(np.max(times)),
                "loop_over_isolated": loop_rate / isolated_rate if loop_rate else None,
                "target": 0.9,
                "loop_ms_per_step_in": timers.per_step_ms(stage, steps),
                "calls": dict(timers.calls[stage]),
                "loop_wall_s": wall,
                "loop_cpu_s": cpu,
                "loop_cores_busy": cpu / wall if wall else None,
                "load_avg_loop": {"before": load_before, "after": load_loop},
                "load_avg_1min": load_after,
                "unit": "steps/s; loop rate = steps_per_second of the stage's last metrics row "
                "(compile step excluded); isolated = mean of back-to-back blocked calls",
            }
        )
    return rows


SMOKE = dict(stage1_steps=6, stage2_steps=2, isolated_steps={1: 3, 2: 2}, scene_frames=8)


def run_case(ctx) -> list[dict]:
    """The ``benchmarks.run`` case ``loop_vs_step``: :func:`run_loop`'s rows with the table's
    columns (``jax_ms`` = the loop's ms per step, ``items_per_s`` = its steps/s)."""
    rows = run_loop(ctx.smoke, **(SMOKE if ctx.smoke else {}))
    for row in rows:
        row.update(
            jax_ms=row["loop_ms_per_step"],
            torch_ms=None,
            speedup_vs_torch=None,
            flops=None,
            gflops_per_s=None,
            fraction_of_matmul_peak=None,
            items_per_s=row["loop_steps_per_s"],
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    import argparse

    from sgl_jax.runtime import configure_xla_for_cpu

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--stage1-steps", type=int, default=LOOP_STAGE1_STEPS)
    parser.add_argument("--stage2-steps", type=int, default=LOOP_STAGE2_STEPS)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    configure_xla_for_cpu()
    rows = run_loop(args.smoke, args.stage1_steps, args.stage2_steps)
    for row in rows:
        print(
            f"{row['name']}: loop {row['loop_steps_per_s']:.2f} steps/s, isolated "
            f"{row['isolated_steps_per_s']:.2f} steps/s, ratio {row['loop_over_isolated']:.2f}"
        )
        print("  ms per step in: " + json.dumps(row["loop_ms_per_step_in"]))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
