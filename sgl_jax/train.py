"""Training: the train state (params, optimiser and its state), one jit-compiled step per
stage, and :func:`run_stage`, the loop that :func:`train` runs once per stage (data parallel,
checkpointed, resumable, NaN-guarded).

Stage 1 trains scene coordinates and confidences (``losses.stage1_loss``). Stage 2 is the
paper's BA trainer: a jitted forward and keypoint selection, OpenCV PnP+RANSAC on the host for
the initial poses and inliers, then a jitted loss/grad step with the differentiable pose
(``pose.py``), L_angle + beta L_trans + gamma L_BA over bundles (``bundles.py``) and the stage-1
loss kept as a regulariser.

Randomness: the one random draw inside a step is stage 1's ``ModelConfig.feature_dropout``
mask, from a key that the step derives from (seed, step) itself. Everything else random in a
run is NumPy's, seeded by (seed, step): the data order and the augmentation
(:mod:`sgl_jax.data.pipeline`) and the stage-2 anchors
(:class:`~sgl_jax.data.bundle_batches.BundleBatches`); the initial weights come from
``PRNGKey(seed)``. So a resumed run reproduces an unbroken one. Checkpoints (orbax) are
written and read by :mod:`sgl_jax.checkpoint`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.experimental import multihost_utils

from sgl_jax import bundles, checkpoint, data, keypoints, losses, model, pnp, pose, track_filter
from sgl_jax import config as config_lib
from sgl_jax import sharding as sharding_lib
from sgl_jax.config import Config, TrainConfig
from sgl_jax.data import novel_views, pipeline, targets
from sgl_jax.data.bundle_batches import BundleBatches
from sgl_jax.progress import progress_bar

STAGES = (1, 2)
METRICS_FILE = "metrics.jsonl"  # one JSON row per log step and test evaluation


class TrainingDiverged(RuntimeError):
    """Loss or gradients became NaN/Inf; the message names the step and the stage."""


@flax.struct.dataclass
class TrainState:
    """``step`` [] int32 (global step over both stages), the params, the optimiser state, and
    (static, not saved) the stage's optimiser ``tx`` and ``schedule``, its learning rate as a
    function of the global step."""

    step: jax.Array
    params: model.SGLParams
    opt_state: optax.OptState
    tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)
    schedule: optax.Schedule = flax.struct.field(pytree_node=False)

    def apply_gradients(self, grads: dict) -> tuple[TrainState, dict[str, jax.Array]]:
        """One optimiser update of ``params.variables``; also returns the gradients' global
        norm and the learning rate of this step."""
        updates, opt_state = self.tx.update(grads, self.opt_state, self.params.variables)
        variables = optax.apply_updates(self.params.variables, updates)
        new_state = self.replace(
            step=self.step + 1, params=self.params.replace(variables=variables), opt_state=opt_state
        )
        return new_state, {
            "grad_norm": optax.tree.norm(grads),
            "learning_rate": self.schedule(self.step),
        }

    def averaged(self) -> TrainState:
        """This state with its params replaced by their moving average (``train.ema_decay``;
        the state itself where the optimiser keeps none)."""
        average = _params_average(self.opt_state)
        if average is None:
            return self
        average = jax.tree_util.tree_map(jnp.copy, average)  # unaliased, as in init
        return self.replace(params=self.params.replace(variables=average))


class ParamsAverage(NamedTuple):
    """State of :func:`params_average`: the moving average of the params (their tree)."""

    average: Any


def params_average(decay: float) -> optax.GradientTransformation:
    """Keeps ``average <- decay * average + (1 - decay) * (params + updates)`` after every
    update in its state and passes the updates through unchanged (Polyak averaging; the
    average starts at the initial params)."""

    def init(params):
        # A copy: the state must not alias the params, which the steps donate.
        return ParamsAverage(average=jax.tree_util.tree_map(jnp.copy, params))

    def update(updates, state, params):
        new_params = optax.apply_updates(params, updates)
        average = jax.tree_util.tree_map(
            lambda a, p: decay * a + (1.0 - decay) * p, state.average, new_params
        )
        return updates, ParamsAverage(average=average)

    return optax.GradientTransformation(init, update)


def _params_average(opt_state: optax.OptState) -> Any | None:
    if isinstance(opt_state, tuple) and opt_state and isinstance(opt_state[-1], ParamsAverage):
        return opt_state[-1].average
    return None


def stage_steps(config: TrainConfig, stage: int) -> int:
    """Number of steps of ``stage`` (1 or 2)."""
    if stage not in STAGES:
        raise ValueError(f"stage must be 1 or 2, got {stage}")
    return config.stage1_steps if stage == 1 else config.stage2_steps


def learning_rate_schedule(config: TrainConfig, stage: int) -> optax.Schedule:
    """Linear warmup then cosine decay to ``final_lr_fraction`` of the peak, over the stage
    (a function of the step within the stage).

    Warmup is capped at a quarter of the stage so tiny runs still decay; it starts at
    ``peak / warmup`` rather than 0 so that no step is wasted at a zero rate.
    """
    total = max(stage_steps(config, stage), 1)
    peak = config.learning_rate if stage == 1 else config.stage2_learning_rate
    warmup = config.warmup_steps if stage == 1 else config.stage2_warmup_steps
    warmup = min(warmup, total // 4)
    return optax.warmup_cosine_decay_schedule(
        init_value=peak / max(warmup, 1),
        peak_value=peak,
        warmup_steps=warmup,
        decay_steps=max(total, warmup + 1),
        end_value=peak * config.final_lr_fraction,
    )


@functools.cache
def make_optimizer(config: TrainConfig, stage: int) -> optax.GradientTransformation:
    """Global-norm clipping then AdamW on ``learning_rate_schedule(config, stage)``.

    Both stages use the same chain, so their optimiser states have one tree structure and a
    checkpoint of either stage restores into the same target. The chain runs on the params
    flattened into one vector (``optax.flatten``): one fused update instead of one per leaf,
    which measured 35% less XLA compile time of the whole stage-1 step on CPU. With
    ``ema_decay > 0`` a :func:`params_average` follows it. Cached: a train
    state holds its optimiser as static data, and one object per (config, stage) lets every
    state of that stage reuse the compiled steps.
    """
    chain = optax.chain(
        optax.clip_by_global_norm(config.grad_clip_norm),
        optax.adamw(learning_rate_schedule(config, stage), weight_decay=config.weight_decay),
    )
    if config.ema_decay <= 0.0:
        return optax.flatten(chain)
    # Outside the flattening so that the average is a params tree (TrainState.averaged).
    return optax.chain(optax.flatten(chain), params_average(config.ema_decay))


@functools.cache
def _global_schedule(config: TrainConfig, stage: int) -> optax.Schedule:
    """The learning rate of ``stage`` as a function of the global step (cached as above)."""
    schedule = learning_rate_schedule(config, stage)
    first = 0 if stage == 1 else config.stage1_steps
    return lambda step: schedule(step - first)


def create_train_state(params: model.SGLParams, config: TrainConfig, stage: int = 1) -> TrainState:
    """A fresh state at the start of ``stage``; the optimiser sees only ``params.variables``."""
    tx = make_optimizer(config, stage)
    return TrainState(
        step=jnp.asarray(0 if stage == 1 else config.stage1_steps, jnp.int32),
        params=params,
        opt_state=tx.init(params.variables),
        tx=tx,
        schedule=_global_schedule(config, stage),
    )


def start_stage(
    state: TrainState, config: TrainConfig, stage: int, *, fresh: bool = True
) -> TrainState:
    """``state`` with the optimiser of ``stage`` (its own rate and warmup), params kept; its
    optimiser state new (``fresh``: the stage starts) or kept (a run resumed inside it)."""
    tx = make_optimizer(config, stage)
    opt_state = tx.init(state.params.variables) if fresh else state.opt_state
    return state.replace(opt_state=opt_state, tx=tx, schedule=_global_schedule(config, stage))


# Folded into PRNGKey(seed) so the dropout masks never reuse the initial weights' key.
_DROPOUT_STREAM = 1


def _stage1_loss(
    variables: dict, params: model.SGLParams, batch: dict, config: Config, step: jax.Array
):
    dropout_key = jax.random.fold_in(
        jax.random.fold_in(jax.random.PRNGKey(config.train.seed), _DROPOUT_STREAM), step
    )
    pred = model.apply_pixel_points(
        params.replace(variables=variables), batch["image"], dropout_key
    )
    weight = losses.depth_repro_weight_at(config.loss, step, config.train.stage1_steps)
    batch = targets.batch_targets(batch, config.model.patch_size)
    loss, metrics = losses.stage1_loss(pred, batch, config.loss, weight)
    return loss, {**metrics, "depth_repro_weight": weight}


@functools.partial(jax.jit, static_argnames=("config",), donate_argnames=("state",))
def train_step_stage1(
    state: TrainState, batch: dict, config: Config
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One stage-1 step (scene coordinates + confidence); returns the new state and metrics
    (the loss terms, ``grad_norm`` and the step's ``learning_rate``), on the device.

    ``batch``: the pipeline's dict (image [B, H, W, 3] uint8, K [B, 3, 3], cam_to_world
    [B, 4, 4], depth [B, H, W], has_depth [B]; the step back-projects the depth into the
    targets); sharded along B it runs data parallel. ``state`` is donated.
    """
    grad_fn = jax.value_and_grad(_stage1_loss, has_aux=True)
    (loss, metrics), grads = grad_fn(
        state.params.variables, state.params, batch, config, state.step
    )
    state, update_metrics = state.apply_gradients(grads)
    return state, {**metrics, "loss": loss, **update_metrics}


# ----------------------------------------------------------------------------- stage 2


class InitialPoses(NamedTuple):
    """Host RANSAC results per bundle image, all ``[B, n, ...]``: R [3, 3], t [3]
    (world-to-camera start of the differentiable pose), inliers [N] bool, success bool."""

    R: jax.Array
    t: jax.Array
    inliers: jax.Array
    success: jax.Array


def _flat_images(batch: dict) -> jax.Array:
    images = batch["image"]
    return images.reshape(-1, *images.shape[2:])


def _select(conf: jax.Array, config: Config) -> keypoints.Keypoints:
    """Keypoints of every image of ``conf [M, h, w, 64]`` (constant: selection is discrete)."""
    alpha = jnp.asarray(config.selection.alpha, jnp.float32)
    return keypoints.select_batch(jax.lax.stop_gradient(conf), alpha)


@functools.partial(jax.jit, static_argnames=("config",))
def stage2_forward(
    params: model.SGLParams, batch: dict, config: Config
) -> tuple[jax.Array, keypoints.Keypoints]:
    """Part (a) of the stage-2 step: flat points ``[B*n, N, 3]`` and keypoints of every bundle
    image (``batch["image"]`` is ``[B, n, H, W, 3]``), for the host RANSAC."""
    coords, conf = model.apply(params, _flat_images(batch))
    return coords.reshape(coords.shape[0], -1, 3), _select(conf, config)


def host_initial_poses(
    points: np.ndarray, kps: keypoints.Keypoints, K: np.ndarray, config: Config
) -> InitialPoses:
    """Part (b): OpenCV PnP+RANSAC of every image on the host (``pnp.solve_batch_host``, the
    driver the callback of ``stage2_pnp="callback"`` uses too).

    ``points [M, N, 3]``, keypoints with leading axis M, ``K [M, 3, 3]``; returns numpy arrays
    with leading axis M (reshape to [B, n] before the update).
    """
    points, pixels, mask = (np.asarray(a) for a in (points, kps.pixels, kps.mask))
    result, _ = pnp.solve_batch_host(points, pixels, mask, np.asarray(K, np.float64), config.pnp)
    return InitialPoses(
        R=result.R.astype(np.float32),
        t=result.t.astype(np.float32),
        inliers=result.inlier_mask.astype(bool),
        success=result.success.astype(bool),
    )


def _callback_initial_poses(points, kps, K, config: Config) -> InitialPoses:
    solve = jax.vmap(lambda p, x, m, k: pnp.solve_pnp_ransac(p, x, m, k, config.pnp))
    result = solve(jax.lax.stop_gradient(points), kps.pixels, kps.mask, K)
    return InitialPoses(result.R, result.t, result.inlier_mask, result.success)


def _stage2_loss(variables, params, batch, init, config: Config, step: jax.Array):
    """L_all over the bundles of the batch + the stage-1 regulariser on all bundle images."""
    B, n = batch["image"].shape[:2]
    all_points, conf = model.apply_pixel_points(
        params.replace(variables=variables), _flat_images(batch)
    )
    coords = model.point_at_keypoint(all_points, conf)
    h, w = coords.shape[1:3]
    kps = _select(conf, config)
    points = coords.reshape(B * n, h * w, 3)
    K = batch["K"].reshape(B * n, 3, 3)
    if init is None:
        init = _callback_initial_poses(points, kps, K, config)
    else:
        init = jax.tree_util.tree_map(lambda a: a.reshape(B * n, *a.shape[2:]), init)
    # RANSAC's start pose and inlier set are constants; the confidences weight the inliers.
    weights = jax.lax.stop_gradient(kps.confidence * init.inliers)
    refine = jax.vmap(lambda p, x, wt, k, r, t: pose.refine_pose(p, x, wt, k, r, t, config.loss))
    R, t = refine(points, kps.pixels, weights, K, init.R, init.t)

    def per_bundle(
        coords_b, R_b, t_b, K_b, pose_b, tracks, track_pixels, track_mask, kmask, kpixels, posed
    ):
        pixels, mask = track_filter.filter_tracks(
            tracks, track_pixels, track_mask, kmask, kpixels, config.bundle.snap_to_keypoints
        )
        return losses.bundle_loss(
            coords_b, R_b, t_b, K_b, pose_b, tracks, pixels, mask, config.loss, posed
        )

    split = lambda a: a.reshape(B, n, *a.shape[1:])  # noqa: E731
    posed = init.success.reshape(B, n) & batch["bundle_valid"]
    l_all, ba_metrics = jax.vmap(per_bundle)(
        coords.reshape(B, n, h, w, 3),
        split(R),
        split(t),
        batch["K"],
        batch["cam_to_world"],
        batch["tracks"],
        batch["track_pixels"],
        batch["track_mask"],
        split(kps.mask),
        split(kps.pixels),
        posed,
    )
    flat = {k: batch[k].reshape(B * n, *batch[k].shape[2:]) for k in _STAGE1_KEYS}
    flat = targets.batch_targets(flat, config.model.patch_size)
    weight = losses.depth_repro_weight_at(config.loss, step, config.train.stage1_steps)
    reg, reg_metrics = losses.stage1_loss((all_points, conf), flat, config.loss, weight)
    loss = jnp.mean(l_all) + config.train.stage2_regularizer_weight * reg
    metrics = {k: jnp.mean(v) for k, v in ba_metrics.items()}
    metrics.update(
        stage1_loss=reg,
        coord_err_cm_median=reg_metrics["coord_err_cm_median"],
        pnp_success_frac=jnp.mean(posed.astype(jnp.float32)),
        inliers_mean=jnp.mean(jnp.sum(init.inliers, axis=-1).astype(jnp.float32)),
    )
    return loss, metrics


_STAGE1_KEYS = ("K", "cam_to_world", "depth", "has_depth")


@functools.partial(jax.jit, static_argnames=("config",), donate_argnames=("state",))
def stage2_update(
    state: TrainState, batch: dict, init: InitialPoses | None, config: Config
) -> tuple[TrainState, dict[str, jax.Array]]:
    """Part (c): loss, gradients and update of one stage-2 step; ``init`` from the host RANSAC
    (``None``: RANSAC runs inside through ``jax.pure_callback``). ``state`` is donated."""
    grad_fn = jax.value_and_grad(_stage2_loss, has_aux=True)
    (loss, metrics), grads = grad_fn(
        state.params.variables, state.params, batch, init, config, state.step
    )
    state, update_metrics = state.apply_gradients(grads)
    return state, {**metrics, "loss": loss, **update_metrics}


def train_step_stage2(
    state: TrainState, batch: dict, config: Config
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One BA-trainer step on a bundle batch (:class:`~sgl_jax.data.bundle_batches.BundleBatches`;
    arrays ``[B, n, ...]``); returns the new state and metrics, on the device.

    ``config.train.stage2_pnp == "host"``: (a) :func:`stage2_forward`, (b) OpenCV RANSAC on
    the host, (c) :func:`stage2_update`; ``"callback"``: (c) alone with RANSAC inside it
    through ``jax.pure_callback`` (one forward pass fewer; the device waits while the host
    solves). Both solve the batch's images with ``pnp.solve_batch_host``. ``state`` is
    donated.
    """
    mode = config.train.stage2_pnp
    if mode == "callback":
        return stage2_update(state, batch, None, config)
    if mode != "host":
        raise ValueError(f"train.stage2_pnp must be 'host' or 'callback', got {mode!r}")
    points, kps = stage2_forward(state.params, batch, config)
    B, n = batch["image"].shape[:2]
    K = _to_host(batch["K"]).reshape(B * n, 3, 3)
    init = host_initial_poses(_to_host(points), jax.tree_util.tree_map(_to_host, kps), K, config)
    init = {k: a.reshape(B, n, *a.shape[1:]) for k, a in init._asdict().items()}
    image_sharding = getattr(batch["image"], "sharding", None)
    if isinstance(image_sharding, jax.sharding.NamedSharding):
        init = sharding_lib.shard_batch(init, image_sharding.mesh)
    return stage2_update(state, batch, InitialPoses(**init), config)


def _to_host(x: jax.Array | np.ndarray) -> np.ndarray:
    """The whole (global) array on this host; gathered from all hosts in multi-host runs."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


# ----------------------------------------------------------------------------- resuming


def resume_stages(done: TrainConfig, requested: TrainConfig, step: int) -> tuple[TrainConfig, str]:
    """Stage lengths of a run resumed at global ``step``: ``requested`` with its finished
    stages kept as ``done`` (the checkpoint's config) ran them, and one line saying so.

    The requested total (``stage1_steps + stage2_steps``) is kept. A checkpoint inside stage 1
    takes the requested split (stage 1 ending no earlier than ``step``); once stage 1 is
    finished (``step >= done.stage1_steps``) it keeps its length and stage 2 takes the rest.
    A run never goes back to an earlier stage. Raises ``ValueError`` if ``step`` is past the
    requested total.
    """
    total = requested.stage1_steps + requested.stage2_steps
    if step > total:
        raise ValueError(
            f"the checkpoint is at step {step}, past the requested {total} steps; ask for at "
            f"least {step} (--steps) or start a new workdir"
        )
    if step < done.stage1_steps:
        stage1 = max(requested.stage1_steps, step)
        where = f"in stage 1 (was {done.stage1_steps} steps)"
    else:
        stage1 = done.stage1_steps
        where = f"after stage 1 (finished at step {stage1}, kept)"
    stage2 = total - stage1
    plan = dataclasses.replace(requested, stage1_steps=stage1, stage2_steps=stage2)
    if step == total:
        what = "nothing left to train"
    elif step < stage1:
        what = f"stage 1 runs to step {stage1}, then stage 2 for {stage2} steps"
    else:
        what = f"stage 2 runs to step {total} ({stage2} steps in all)"
    return plan, f"resuming at step {step} {where}: {what}"


# ----------------------------------------------------------------------------- the loop


class MetricsLog:
    """Appends one JSON object per line to ``<workdir>/metrics.jsonl`` (process 0 only)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.enabled = jax.process_index() == 0

    def write(self, record: dict[str, Any]) -> None:
        if self.enabled:
            with self.path.open("a") as file:
                # Strict JSON has no Infinity/NaN (a median over failed frames is infinite).
                clean = {
                    k: None if isinstance(v, float) and not math.isfinite(v) else v
                    for k, v in record.items()
                }
                file.write(json.dumps(clean, sort_keys=True) + "\n")


@dataclasses.dataclass
class RunClock:
    """Seconds since the run (this process) began: ``wall_s`` in all, ``train_s`` without the
    time spent in test evaluations."""

    started: float = dataclasses.field(default_factory=time.perf_counter)
    excluded_s: float = 0.0

    def elapsed(self) -> dict[str, float]:
        wall = time.perf_counter() - self.started
        return {"wall_s": wall, "train_s": wall - self.excluded_s}


class TestProbe:
    """The test-split evaluation of ``train.eval_every``: ``train.eval_frames`` evenly spaced
    test frames (all when 0), loaded once, localized with the run's own config."""

    def __init__(self, scene: Any, config: Config) -> None:
        from sgl_jax import evaluate  # evaluation is the outer ring; train() needs it only here

        self._evaluate = evaluate.evaluate_scene
        frames = scene.split("test")
        count = config.train.eval_frames or len(frames)
        indices = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round())
        self.frames = [frames[int(i)] for i in indices]
        self.config = config

    def evaluate(self, params: model.SGLParams) -> dict[str, float]:
        """One row of test metrics (``test_*``: medians in cm / deg, percentages)."""
        summary = self._evaluate(params, self.frames, self.config, progress=False)["summary"]
        return {
            "alpha": self.config.selection.alpha,
            "test_frames": summary["frames"],
            "test_failures": summary["failures"],
            "test_median_cm": summary["median_translation_cm"],
            "test_median_deg": summary["median_rotation_deg"],
            "test_within_5cm_5deg": summary["within_5cm_5deg"],
            "test_within_2cm_2deg": summary["within_2cm_2deg"],
        }


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` ends with: the final state, where it is saved, the step rates and
    the config it ran."""

    state: TrainState
    workdir: Path
    last_checkpoint: int | None
    steps_per_second: dict[int, float]
    resumed_from: int | None
    config: Config  # the run's config; a resume may have changed its stage lengths


def _finite_or_raise(metrics: dict, step: int, stage: int, manager) -> dict[str, float]:
    """``metrics`` fetched to the host (waits for the step) and checked for NaN/Inf."""
    values = {k: float(v) for k, v in metrics.items()}
    if not (math.isfinite(values["loss"]) and math.isfinite(values["grad_norm"])):
        good = manager.latest_step()
        where = f"checkpoint {good} in {manager.directory}" if good is not None else "none yet"
        raise TrainingDiverged(
            f"training diverged at or before step {step} (stage {stage}): loss={values['loss']}, "
            f"grad_norm={values['grad_norm']}; stopped without saving. Last good checkpoint: "
            f"{where} (metrics are checked at log and checkpoint steps). Fix the cause (e.g. a "
            "lower learning rate via --set) and run with --resume."
        )
    return values


@dataclasses.dataclass
class RunLoop:
    """What the stages of one :func:`train` call share: the config, the mesh, the checkpoint
    manager, the metrics log, the test probe, the progress bar and the run's clock.

    ``first_step`` is the global step this process started at (its first step is always
    logged); ``last_checkpoint`` the newest saved step.
    """

    config: Config
    mesh: jax.sharding.Mesh
    manager: Any  # orbax CheckpointManager (sgl_jax.checkpoint.checkpoint_manager)
    log: MetricsLog
    probe: TestProbe | None
    bar: Any
    clock: RunClock
    first_step: int
    last_checkpoint: int | None = None


def run_stage(
    step_fn: Callable,
    batches: Iterator[dict[str, np.ndarray]],
    state: TrainState,
    num_steps: int,
    stage: int,
    run: RunLoop,
) -> tuple[TrainState, float]:
    """Runs ``num_steps`` steps of ``stage`` from ``state`` (global step ``state.step``) on
    host batches from ``batches``; returns the state and the stage's steps/s.

    Per step: the host batch placed on the mesh, ``step_fn(state, batch, config)``. The
    metrics stay on the device except at log steps (every ``log_every``, the run's first step,
    the stage's last step and every checkpoint step): there they are fetched, checked for
    NaN/Inf (:class:`TrainingDiverged`) and written to ``metrics.jsonl``, so every checkpoint
    is finite. Checkpoints every ``checkpoint_every`` steps and at the stage's end, where the
    params become their moving average if the optimiser keeps one (``train.ema_decay``; test
    evaluations use the average too); test evaluations every ``eval_every`` steps and at the
    run's last step. The rate counts from the
    end of the stage's first (compiling) step and leaves out the test evaluations.
    """
    tcfg = run.config.train
    total = tcfg.stage1_steps + tcfg.stage2_steps
    stage_end = tcfg.stage1_steps if stage == 1 else total
    first = int(state.step)
    clock = (first, time.perf_counter())
    run.bar.set_description(f"stage {stage}")
    for step in range(first + 1, first + num_steps + 1):  # the global step after this one
        batch = sharding_lib.shard_batch(next(batches), run.mesh)
        state, metrics = step_fn(state, batch, run.config)
        if step == first + 1:
            clock = (step, time.perf_counter())
        run.bar.update(1)
        if step == stage_end:  # the stage ends on its averaged params (train.ema_decay)
            state = state.averaged()
        save = step % tcfg.checkpoint_every == 0 or step == stage_end
        if step % tcfg.log_every == 0 or step == run.first_step + 1 or save:
            values = _finite_or_raise(metrics, step - 1, stage, run.manager)
            run.bar.set_postfix(loss=f"{values['loss']:.4g}", refresh=False)
            head = dict(event="train", step=step, stage=stage, time=time.time())
            rate = {"steps_per_second": _rate(clock, step)}
            run.log.write(head | run.clock.elapsed() | values | rate)
        if save:
            run.last_checkpoint = checkpoint.save_checkpoint(run.manager, state, run.config)
        if run.probe is not None and (step % tcfg.eval_every == 0 or step == total):
            evaluated = time.perf_counter()
            row = run.probe.evaluate(state.averaged().params)
            spent = time.perf_counter() - evaluated
            run.clock.excluded_s += spent  # time-to-accuracy counts training only
            clock = (clock[0], clock[1] + spent)
            head = dict(event="eval", step=step, stage=stage, time=time.time())
            run.log.write(head | run.clock.elapsed() | row)
    return state, _rate(clock, first + num_steps)


def train(
    config: Config,
    scene: Any,
    workdir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_at: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
) -> TrainResult:
    """Trains both stages on ``scene``'s training split; checkpoints into ``workdir``.

    ``scene``: a :class:`~sgl_jax.data.Scene` (or anything with ``.split("train")``).
    ``resume``: continue from the newest good checkpoint in ``workdir`` (a fresh start if there
    is none). ``stop_at``: stop once this many global steps are done, without a final save,
    as a kill would (tests and schedulers). ``mesh``: the data-parallel mesh (default: all
    devices). Raises :class:`TrainingDiverged` on a NaN/Inf loss or gradient.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = sharding_lib.make_mesh() if mesh is None else mesh
    frames = pipeline.CachedFrames(
        data.drop_bad_frames(scene.split("train"), config.data), config.data.frame_cache_mb << 20
    )

    # Stage 1 also samples the rendered views; the bundles of stage 2 match real frames only.
    stage1_frames = novel_views.with_novel_views(frames, config.data, config.train.seed)

    center = targets.mean_scene_coordinate(frames)
    params = model.init_params(jax.random.PRNGKey(config.train.seed), config.model, center)
    state = create_train_state(params, config.train)
    manager = checkpoint.checkpoint_manager(workdir, config.train)
    resumed_from = None
    if resume:
        restored = checkpoint.restore_checkpoint(manager, state)
        if restored is None:
            print(f"no usable checkpoint in {manager.directory}; starting at step 0")
        else:
            state, resumed_from = restored
            done = checkpoint.checkpoint_train_config(manager, resumed_from) or config.train
            stages, note = resume_stages(done, config.train, resumed_from)
            config = dataclasses.replace(config, train=stages)
            print(note, flush=True)
    tcfg = config.train
    total = tcfg.stage1_steps + tcfg.stage2_steps
    if jax.process_index() == 0:
        config_lib.save_json(config, workdir / checkpoint.RUN_CONFIG_FILE)
    start = int(state.step)
    stop = total if stop_at is None else max(start, min(total, stop_at))
    bar = progress_bar(
        total=total, initial=start, disable=not progress, unit="step", dynamic_ncols=True
    )
    run = RunLoop(
        config=config,
        mesh=mesh,
        manager=manager,
        log=MetricsLog(workdir / METRICS_FILE),
        probe=TestProbe(scene, config) if tcfg.eval_every > 0 else None,
        bar=bar,
        clock=RunClock(),
        first_step=start,
        last_checkpoint=manager.latest_step(),
    )
    rates: dict[int, float] = {}
    step = start
    state = sharding_lib.replicate(state, mesh)
    try:
        if step < min(tcfg.stage1_steps, stop):
            num_steps = min(tcfg.stage1_steps, stop) - step
            with pipeline.BatchIterator(
                stage1_frames, config.data, tcfg.batch_size, tcfg.seed, start_step=step
            ) as batches:
                state, rates[1] = run_stage(train_step_stage1, batches, state, num_steps, 1, run)
            step += num_steps
        if step < stop:
            table = bundles.build_bundle_table(
                frames, workdir / "bundles", config.bundle, tcfg.bundle_size
            )
            # Placed like the step's outputs, or the second stage-2 step recompiles.
            fresh = step == tcfg.stage1_steps
            state = sharding_lib.replicate(start_stage(state, tcfg, 2, fresh=fresh), mesh)
            make = BundleBatches(frames, table, config)
            batches = pipeline.prefetch(map(make, range(step, stop)), depth=1)
            with contextlib.closing(batches):
                state, rates[2] = run_stage(train_step_stage2, batches, state, stop - step, 2, run)
    finally:
        bar.close()
        manager.close()
    return TrainResult(state, workdir, run.last_checkpoint, rates, resumed_from, config)


def _rate(clock: tuple[int, float], step: int) -> float:
    first, started = clock
    elapsed = time.perf_counter() - started
    return (step - first) / elapsed if elapsed > 0 and step > first else 0.0
