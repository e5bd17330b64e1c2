"""The benchmark cases. Each ``run_*`` function returns result dicts (see ``benchmarks.run``)
or raises :class:`Skip` when data it needs (the real 7-Scenes samples) is absent. sgl_jax's own
modules are imported plainly, so a broken import fails the run instead of skipping a case; only
the optional PyTorch twin may be missing (:func:`torch_or_skip` says so once)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks.timing import load_average, median, time_alternating, xla_flops
from sgl_jax import conv_ops, model
from sgl_jax.config import Config, ModelConfig, load_preset

PAPER_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])


class Skip(Exception):
    """The case cannot run here; the message says why (printed, and listed in the JSON)."""


@dataclasses.dataclass(frozen=True)
class Shape:
    """One benchmarked configuration: which net, image size and batch."""

    net: str  # "paper" (width 1.0) or "cpu" (the 7-Scenes cpu preset's net)
    height: int
    width: int
    batch: int = 1

    @property
    def tag(self) -> str:
        return f"{self.net}/{self.height}x{self.width}/b{self.batch}"


@dataclasses.dataclass
class Context:
    smoke: bool
    repeats: int
    peak_gflops: float | None
    use_torch: bool
    real_steps: bool = True  # also time sgl_jax.train's steps (not only the twin step)
    peak_size: int = 2048  # matmul timed in every alternation: the peak under the same load
    lead_in: bool = True  # an untimed call before each timed one (off in smoke runs)
    conv_ab: bool = False  # train and forward cases: also time them with SGL_CONV_REWRITES=off

    def alternate(self, fns: dict[str, Callable[[], object]]) -> dict[str, list[float]]:
        """:func:`time_alternating` of ``fns`` plus a fp32 NumPy matmul ("peak") in the loop."""
        rng = np.random.default_rng(0)
        a = rng.standard_normal((self.peak_size, self.peak_size), dtype=np.float32)
        return time_alternating({**fns, "peak": lambda: a @ a}, self.repeats, lead_in=self.lead_in)

    def peak_from(self, times: dict[str, list[float]]) -> float:
        """GFLOP/s of the matmul timed beside the case (best repeat, as ``matmul_peak``)."""
        return 2.0 * self.peak_size**3 / (min(times["peak"]) * 1e-3) / 1e9


def torch_or_skip(ctx: Context):
    """The ``torch`` module, or None where the context leaves it out or it is not installed
    (the optional extra ``bench``); the first time it is missing, stderr says so."""
    if not ctx.use_torch:
        return None
    try:
        import torch
    except ImportError as error:
        _say_once(f"  PyTorch twin not timed: torch not installed (extra 'bench'; {error})")
        return None
    return torch


@functools.cache
def _say_once(message: str) -> None:
    print(message, file=sys.stderr)


def model_config(net: str, smoke: bool) -> ModelConfig:
    if smoke:
        return ModelConfig(width=0.125, spatial_layers=2)
    if net == "paper":
        return load_preset("7scenes", "paper").model
    return load_preset("7scenes", "cpu").model


def random_params(config: ModelConfig, seed: int = 0) -> model.SGLParams:
    """He-normal weights of the right shapes drawn with NumPy, zero biases.

    Timings do not depend on the values, and ``model.init_params`` compiles its RNG graph for
    about 20 CPU-seconds even for a tiny net (docs/PERFORMANCE.md), too slow for smoke runs.
    """
    dummy = jnp.zeros((1, 16, 16, 3), jnp.float32)
    shapes = jax.eval_shape(model.SGLNet(config).init, jax.random.key(0), dummy)
    rng = np.random.default_rng(seed)

    def draw(leaf):
        if len(leaf.shape) < 2:
            return jnp.zeros(leaf.shape, leaf.dtype)
        fan_in = int(np.prod(leaf.shape[:-1]))
        return jnp.asarray(rng.normal(0.0, np.sqrt(2.0 / fan_in), leaf.shape).astype(leaf.dtype))

    variables = jax.tree.map(draw, flax.core.unfreeze(shapes))
    return model.SGLParams(variables=variables, scene_center=jnp.zeros(3), config=config)


def scaled_K(height: int, width: int) -> np.ndarray:
    """7-Scenes intrinsics scaled to ``height`` x ``width`` (K is never assumed centred)."""
    scale = np.diag([width / 640.0, height / 480.0, 1.0])
    return (scale @ PAPER_K).astype(np.float32)


def synthetic_batch(shape: Shape, seed: int = 0) -> dict[str, np.ndarray]:
    """A pipeline-shaped training batch of random images and depth targets in front of a
    camera at the origin (fixed seed)."""
    rng = np.random.default_rng(seed)
    b = shape.batch
    depth = rng.uniform(2.0, 4.0, (b, shape.height, shape.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0  # holes, as real depth has
    return {
        "image": rng.integers(0, 256, (b, shape.height, shape.width, 3), dtype=np.uint8),
        "K": np.broadcast_to(scaled_K(shape.height, shape.width), (b, 3, 3)).copy(),
        "cam_to_world": np.broadcast_to(np.eye(4, dtype=np.float32), (b, 4, 4)).copy(),
        "depth": depth,
        "has_depth": np.ones(b, bool),
        "index": np.arange(b, dtype=np.int32),
    }


def result(
    name: str,
    ctx: Context,
    jax_times: list[float],
    torch_times: list[float] | None,
    flops: float | None,
    *,
    items: int = 1,
    peak_gflops: float | None = None,
    **extra,
) -> dict:
    """One row of the table/JSON; ``items`` frames or images per timed call. ``peak_gflops``:
    the matmul peak timed alternately with this case (else the run's start-up peak)."""
    jax_ms = median(jax_times)
    torch_ms = median(torch_times) if torch_times else None
    gflops = flops / (jax_ms * 1e-3) / 1e9 if flops else None
    peak = peak_gflops or ctx.peak_gflops
    return {
        "name": name,
        "jax_ms": jax_ms,
        "torch_ms": torch_ms,
        "speedup_vs_torch": torch_ms / jax_ms if torch_ms else None,
        "flops": flops,
        "gflops_per_s": gflops,
        "fraction_of_matmul_peak": gflops / peak if gflops and peak else None,
        "matmul_peak_gflops": peak,
        "items_per_s": items * 1e3 / jax_ms,
        "jax_ms_min": min(jax_times),
        "jax_ms_max": max(jax_times),
        "torch_ms_min": min(torch_times) if torch_times else None,
        "torch_ms_max": max(torch_times) if torch_times else None,
        "jax_times_ms": list(jax_times),
        "torch_times_ms": list(torch_times) if torch_times else None,
        "repeats": len(jax_times),
        "load_avg_1min": load_average(),
        **extra,
    }


# --- PyTorch twin ------------------------------------------------------------------------


def _torch_inputs(torch, images: np.ndarray, config: ModelConfig):
    """uint8 NHWC -> normalised float NCHW view in channels_last memory (no copy of layout)."""
    x = torch.from_numpy(images).permute(0, 3, 1, 2)
    return ((x.float() / 255.0 - config.input_mean) / config.input_std).contiguous(
        memory_format=torch.channels_last
    )


def torch_forward_fn(torch, config: ModelConfig, images: np.ndarray) -> Callable[[], object]:
    from benchmarks import torch_twin

    torch.manual_seed(0)
    net = torch_twin.build(config).eval()
    raw = torch.from_numpy(images)

    def run():
        with torch.inference_mode():
            x = raw.permute(0, 3, 1, 2).float().div(255.0).sub(config.input_mean)
            x = x.div(config.input_std).contiguous(memory_format=torch.channels_last)
            return net(x)

    return run


def torch_train_fn(torch, config: ModelConfig, batch: dict) -> Callable[[], object]:
    """The twin step: forward, L1 coordinates + BCE confidence, backward, Adam."""
    from benchmarks import torch_twin

    torch.manual_seed(0)
    net = torch_twin.build(config).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    x = _torch_inputs(torch, batch["image"], config)
    h, w = batch["image"].shape[1] // 8, batch["image"].shape[2] // 8
    coord_target = torch.zeros(x.shape[0], 3, h, w).contiguous(memory_format=torch.channels_last)
    conf_target = torch.full((x.shape[0], 64, h, w), 0.5).contiguous(
        memory_format=torch.channels_last
    )

    def run():
        opt.zero_grad(set_to_none=True)
        coords, conf = net(x)
        loss = (coords - coord_target).abs().mean() + torch.nn.functional.binary_cross_entropy(
            conf.clamp(1e-6, 1 - 1e-6), conf_target
        )
        loss.backward()
        opt.step()
        return loss.item()

    return run


# --- JAX ---------------------------------------------------------------------------------


def twin_loss(variables, params: model.SGLParams, images):
    """The loss of the twin step (same in both frameworks): L1 + BCE against fixed targets."""
    coords, conf = model.apply(params.replace(variables=variables), images)
    conf = jnp.clip(conf, 1e-6, 1 - 1e-6)
    bce = -(0.5 * jnp.log(conf) + 0.5 * jnp.log1p(-conf))
    return jnp.mean(jnp.abs(coords)) + jnp.mean(bce)


def jax_twin_step(params: model.SGLParams, images: jax.Array, donate: bool = True):
    """A jitted, donated twin step and its initial carry ``(variables, opt_state)``."""
    opt = optax.adam(1e-4)

    def step(variables, opt_state, images):
        loss, grads = jax.value_and_grad(twin_loss)(variables, params, images)
        updates, opt_state = opt.update(grads, opt_state, variables)
        return optax.apply_updates(variables, updates), opt_state, loss

    jitted = jax.jit(step, donate_argnums=(0, 1) if donate else ())
    # A private copy: the step donates (frees) its input buffers, and ``params`` stays usable.
    variables = jax.tree.map(jnp.copy, params.variables)
    return jitted, (variables, opt.init(variables))


class Carry:
    """Calls a jitted step repeatedly, threading its (donated) state through the calls."""

    def __init__(self, compiled, state: tuple, *args):
        self.compiled, self.state, self.args = compiled, state, args

    def __call__(self):
        out = self.compiled(*self.state, *self.args)
        out = jax.block_until_ready(out)
        self.state = tuple(out[: len(self.state)])
        return out


def stage1_step(train, params: model.SGLParams, batch_np: dict):
    """``sgl_jax.train.train_step_stage1`` compiled for this batch, and a :class:`Carry` that
    runs it on a private copy of ``params`` (the step donates its state)."""
    config = dataclasses.replace(Config(), model=params.config)
    # All of params, scene_center included: the donated state owns every leaf, and a second
    # call on the same params (the --conv-ab pass) would find its scene_center deleted.
    own = jax.tree.map(jnp.copy, params)
    state = train.create_train_state(own, config.train, stage=1)
    batch = {k: jnp.asarray(v) for k, v in batch_np.items()}
    compiled = train.train_step_stage1.lower(state, batch, config).compile()
    return compiled, Carry(compiled, (state,), batch)


def default_train_step(params: model.SGLParams, shape: Shape):
    """``("train_stage1", step)``: the real stage-1 step as a :class:`Carry`."""
    from sgl_jax import train

    return "train_stage1", stage1_step(train, params, synthetic_batch(shape))[1]


@contextlib.contextmanager
def conv_rewrites(choice: str):
    """Traces inside use ``SGL_CONV_REWRITES=choice`` (``conv_ops.conv_rewrites``).

    jit caches traces, so the caches are cleared on entry and exit: functions compiled inside
    keep the choice, functions traced later get the previous setting again.
    """
    previous = os.environ.get(conv_ops.CONV_REWRITES_ENV)
    os.environ[conv_ops.CONV_REWRITES_ENV] = choice
    jax.clear_caches()
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(conv_ops.CONV_REWRITES_ENV)
        else:
            os.environ[conv_ops.CONV_REWRITES_ENV] = previous
        jax.clear_caches()


def run_forward(ctx: Context, shape: Shape) -> list[dict]:
    cfg = model_config(shape.net, ctx.smoke)
    params = random_params(cfg)
    images_np = synthetic_batch(shape)["image"]
    images = jnp.asarray(images_np)
    compiled = {"jax": jax.jit(model.apply).lower(params, images).compile()}
    if ctx.conv_ab:
        with conv_rewrites("off"):
            compiled["xla_convs"] = jax.jit(model.apply).lower(params, images).compile()
    fns = {
        name: functools.partial(lambda fn: jax.block_until_ready(fn(params, images)), fn)
        for name, fn in compiled.items()
    }
    torch = torch_or_skip(ctx)
    if torch is not None:
        fns["torch"] = torch_forward_fn(torch, cfg, images_np)
    times = ctx.alternate(fns)
    peak = ctx.peak_from(times)

    def row(variant: str, name: str, **extra) -> dict:
        return result(
            f"{name}/{shape.tag}",
            ctx,
            times[variant],
            times.get("torch"),
            xla_flops(compiled[variant]),
            items=shape.batch,
            peak_gflops=peak,
            unit="ms per batch",
            **extra,
        )

    rows = [row("jax", "forward")]
    if "xla_convs" in compiled:
        rows.append(
            row(
                "xla_convs",
                "forward_xla_convs",
                note="forward with SGL_CONV_REWRITES=off (XLA's own image-layer conv), "
                "in the same alternation",
                rewrites_speedup=median(times["xla_convs"]) / median(times["jax"]),
            )
        )
    return rows


def run_train(ctx: Context, shape: Shape) -> list[dict]:
    """The twin step (identical in JAX and PyTorch) and, unless ``ctx.real_steps`` is off,
    the real stage-1 step, timed alternately with the PyTorch twin step."""
    cfg = model_config(shape.net, ctx.smoke)
    params = random_params(cfg)
    batch_np = synthetic_batch(shape)
    images = jnp.asarray(batch_np["image"])
    step, carry = jax_twin_step(params, images)
    twin = step.lower(*carry, images).compile()
    fns = {"twin": Carry(twin, carry, images)}
    flops = {"twin": xla_flops(twin)}
    if ctx.real_steps:
        from sgl_jax import train

        stage1, fns["stage1"] = stage1_step(train, params, batch_np)
        flops["stage1"] = xla_flops(stage1)
    if ctx.conv_ab:
        with conv_rewrites("off"):
            step, carry = jax_twin_step(params, images)
            twin_xla = step.lower(*carry, images).compile()
            fns["twin_xla_grads"] = Carry(twin_xla, carry, images)
            flops["twin_xla_grads"] = xla_flops(twin_xla)
            if ctx.real_steps:
                stage1_xla, fns["stage1_xla_grads"] = stage1_step(train, params, batch_np)
                flops["stage1_xla_grads"] = xla_flops(stage1_xla)
    torch = torch_or_skip(ctx)
    if torch is not None:
        fns["torch"] = torch_train_fn(torch, cfg, batch_np)
    times = ctx.alternate(fns)
    peak = ctx.peak_from(times)
    rows = [
        result(
            f"train_twin/{shape.tag}",
            ctx,
            times["twin"],
            times.get("torch"),
            flops["twin"],
            items=shape.batch,
            peak_gflops=peak,
            unit="ms per step",
            note="forward + L1 coords + BCE conf + Adam, same step in both frameworks",
        )
    ]
    if "stage1" in fns:
        rows.append(
            result(
                f"train_stage1/{shape.tag}",
                ctx,
                times["stage1"],
                times.get("torch"),
                flops["stage1"],
                items=shape.batch,
                peak_gflops=peak,
                unit="ms per step",
                note="sgl_jax.train.train_step_stage1 (full stage-1 loss, clip + AdamW); "
                "torch column is the twin step",
            )
        )
    for kind in ("twin", "stage1"):
        if f"{kind}_xla_grads" in fns:
            rows.append(
                result(
                    f"train_{kind}_xla_grads/{shape.tag}",
                    ctx,
                    times[f"{kind}_xla_grads"],
                    times.get("torch"),
                    flops[f"{kind}_xla_grads"],
                    items=shape.batch,
                    peak_gflops=peak,
                    unit="ms per step",
                    note=f"train_{kind} with SGL_CONV_REWRITES=off (XLA's own conv gradients), "
                    "in the same alternation",
                    rewrites_speedup=median(times[f"{kind}_xla_grads"]) / median(times[kind]),
                )
            )
    return rows


def stage2_shape(smoke: bool) -> Shape:
    """The stage-2 case: the synthetic CPU preset's net, frame size and batch (smoke: tiny)."""
    if smoke:
        return Shape("cpu", 32, 48, 2)
    preset = load_preset("synthetic", "cpu")
    return Shape("cpu", preset.data.image_height, preset.data.image_width, preset.train.batch_size)


def stage2_config(shape: Shape, smoke: bool) -> Config:
    """The synthetic CPU preset at ``shape`` (net, size, batch), with a short stage 1 at a
    constant rate so that a few steps give RANSAC poses (as tests/test_train.py does)."""
    preset = load_preset("synthetic", "cpu")
    data = dataclasses.replace(
        preset.data, image_height=shape.height, image_width=shape.width, augment=False
    )
    train = dataclasses.replace(
        preset.train,
        batch_size=shape.batch,
        stage1_steps=STAGE2_WARM_STEPS,
        warmup_steps=0,
        stage2_warmup_steps=0,
    )
    bundle = dataclasses.replace(preset.bundle, min_matches=8) if smoke else preset.bundle
    model_cfg = model_config(shape.net, smoke)
    return dataclasses.replace(preset, model=model_cfg, data=data, train=train, bundle=bundle)


STAGE2_WARM_STEPS = 8  # stage-1 steps before the timed stage-2 steps
STAGE2_SCENE_FRAMES = 8  # training frames of the benchmark's synthetic scene


def run_train_stage2(ctx: Context, shape: Shape) -> list[dict]:
    """``sgl_jax.train.train_step_stage2`` on bundles of a synthetic scene rendered at
    ``shape``'s size into a temporary directory: bundle table (SIFT matches), ``BundleBatches``,
    a state after a few stage-1 steps (random coordinates give no RANSAC pose), then the
    timed step (forward, host RANSAC, loss/grad/update). No PyTorch counterpart."""
    import tempfile

    from sgl_jax import bundles, train
    from sgl_jax.data import bundle_batches, open_scene, pipeline, synthetic, targets

    config = stage2_config(shape, ctx.smoke)
    scene_config = synthetic.SyntheticSceneConfig(
        width=shape.width,
        height=shape.height,
        train_sequences=1,
        train_frames=STAGE2_SCENE_FRAMES,
        test_sequences=1,
        test_frames=1,
    )
    with tempfile.TemporaryDirectory(prefix="sgl-bench-stage2-") as root:
        synthetic.make_scene(f"{root}/scene", scene_config, seed=0, workers=1, progress=False)
        frames = open_scene(f"{root}/scene").split("train")
        table = bundles.build_bundle_table(
            frames, f"{root}/cache", config.bundle, config.train.bundle_size
        )
        batch_np = bundle_batches.BundleBatches(frames, table, config)(0)
        stage1_batch = pipeline.make_batch(frames, config.data, shape.batch, seed=0, step=0)
        center = targets.mean_scene_coordinate(frames)
    params = random_params(config.model).replace(scene_center=jnp.asarray(center, jnp.float32))
    state = train.create_train_state(params, config.train, stage=1)
    for _step in range(STAGE2_WARM_STEPS):
        state, _ = train.train_step_stage1(state, stage1_batch, config)
    state = train.start_stage(state, config.train, 2)
    batch = {k: jnp.asarray(v) for k, v in batch_np.items()}
    step = Carry(train.train_step_stage2, (state,), batch, config)
    last = {}

    def run():
        last["metrics"] = step()[1]

    times = ctx.alternate({"jax": run})
    bundle_size = batch_np["image"].shape[1]
    return [
        result(
            f"train_stage2/{shape.tag}/n{bundle_size}",
            ctx,
            times["jax"],
            None,
            None,
            items=shape.batch * bundle_size,
            peak_gflops=ctx.peak_from(times),
            unit="ms per step; items_per_s = images/s (batch x bundle size)",
            note="sgl_jax.train.train_step_stage2 on a synthetic scene's bundles, including "
            f"the host OpenCV PnP+RANSAC of every bundle image (stage2_pnp="
            f"{config.train.stage2_pnp!r}); no PyTorch counterpart",
            pnp_success_frac=float(last["metrics"]["pnp_success_frac"]),
            tracks_per_bundle=float((batch_np["track_mask"].sum(-1) >= 2).sum(-1).mean()),
        )
    ]


def pnp_problem(n: int, outlier_fraction: float, seed: int = 0):
    """``n`` correspondences of a known pose at 480x640 with a fraction of gross outliers."""
    rng = np.random.default_rng(seed)
    K = PAPER_K.astype(np.float64)
    pixels = np.stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)], -1)
    depth = rng.uniform(1.0, 5.0, n)
    rays = np.linalg.solve(K, np.concatenate([pixels, np.ones((n, 1))], 1).T).T
    cam = rays * depth[:, None]
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.1, -0.2, 0.5])
    world = (cam - t) @ R  # x_cam = R x_world + t
    bad = rng.random(n) < outlier_fraction
    world[bad] += rng.normal(0.0, 2.0, (bad.sum(), 3))
    pixels = pixels + rng.normal(0.0, 0.5, pixels.shape)
    return world.astype(np.float32), pixels.astype(np.float32), np.ones(n, bool), K


def run_pnp(ctx: Context, outlier_fraction: float) -> list[dict]:
    """The default solve (RANSAC, LM over the inliers, the annealed LM passes of
    ``PnPConfig.refine_shrink``) timed alternately with the same problem solved with one LM
    pass and with none, so the refinement's share of the cost is measured in the same run."""
    from sgl_jax import pnp
    from sgl_jax.config import PnPConfig

    n = 300 if ctx.smoke else 4800
    points3d, points2d, mask, K = pnp_problem(n, outlier_fraction)
    variants = {
        "": PnPConfig(),
        "/one_lm_pass": PnPConfig(refine_shrink=()),
        "/no_refinement": PnPConfig(refine=False),
    }
    fns = {
        suffix: functools.partial(pnp.solve_pnp_ransac_host, points3d, points2d, mask, K, config)
        for suffix, config in variants.items()
    }
    times = time_alternating(fns, ctx.repeats)
    name = f"pnp_ransac/{n}pts/{round(outlier_fraction * 100)}pct_outliers"
    return [
        result(
            name + suffix, ctx, times[suffix], None, None, unit="ms per frame (OpenCV on the host)"
        )
        for suffix in variants
    ]


def run_predict(ctx: Context, shape: Shape) -> list[dict]:
    from sgl_jax import api

    cfg = model_config(shape.net, ctx.smoke)
    params = random_params(cfg)
    image = synthetic_batch(shape)["image"][0]
    K = scaled_K(shape.height, shape.width)
    fn = lambda: jax.block_until_ready(api.predict(params, image, K))  # noqa: E731
    times = time_alternating({"jax": fn}, ctx.repeats)
    return [
        result(
            f"predict/{shape.tag}",
            ctx,
            times["jax"],
            None,
            None,
            unit="ms per frame end to end (random weights)",
        )
    ]


def run_evaluate(ctx: Context, shape: Shape, frames: int) -> list[dict]:
    from sgl_jax import evaluate
    from sgl_jax.data import Frame

    cfg = model_config(shape.net, ctx.smoke)
    params = random_params(cfg)
    images = synthetic_batch(dataclasses.replace(shape, batch=frames))["image"]
    K = scaled_K(shape.height, shape.width).astype(np.float64)
    scene = [
        Frame(image=img, K=K, cam_to_world=np.eye(4), depth=None, name=f"bench/frame-{i:06d}")
        for i, img in enumerate(images)
    ]
    config = dataclasses.replace(Config(), model=cfg)
    run = lambda: evaluate.evaluate_scene(  # noqa: E731
        params, scene, config, batch_size=shape.batch, progress=False
    )
    times = time_alternating({"jax": run}, ctx.repeats)
    return [
        result(
            f"evaluate/{shape.tag}/{frames}frames",
            ctx,
            times["jax"],
            None,
            None,
            items=frames,
            unit="ms per evaluate_scene call; items_per_s = frames/s",
        )
    ]


def shared_7scenes() -> Path:
    """The real 7-Scenes samples beside the checkout (as tests/conftest.py finds them)."""
    default = Path(__file__).resolve().parents[2] / "shared" / "data"
    return Path(os.environ.get("SGL_SHARED_DATA", default)) / "7scenes"


def run_pipeline(ctx: Context) -> list[dict]:
    """``make_batch`` frames/s on the real redkitchen sample (PNG decode, depth registration,
    targets, augmentation) with the 7-Scenes paper preset's data config."""
    from sgl_jax.data import open_scene, pipeline

    root = shared_7scenes()
    if not (root / "redkitchen-sample").is_dir():
        raise Skip(f"real 7-Scenes samples not found at {root}")
    config = load_preset("7scenes", "paper")
    frames = open_scene("redkitchen-sample", root, config=config.data).split("train")
    batch = 2 if ctx.smoke else config.train.batch_size
    steps = iter(range(10**6))
    fn = lambda: pipeline.make_batch(frames, config.data, batch, 0, next(steps))  # noqa: E731
    times = time_alternating({"jax": fn}, ctx.repeats)
    return [
        result(
            f"data_pipeline/7scenes-redkitchen/b{batch}",
            ctx,
            times["jax"],
            None,
            None,
            items=batch,
            unit="ms per make_batch (single thread); items_per_s = frames/s",
        )
    ]


def run_peak_rss(ctx: Context, shape: Shape, steps: int) -> list[dict]:
    """Peak RSS of a child process that builds the net and runs ``steps`` training steps
    (the child reports its own ``getrusage`` maximum, so nothing else in this run counts)."""
    command = [sys.executable, "-m", "benchmarks.rss_probe", "--net", shape.net]
    command += ["--height", str(shape.height), "--width", str(shape.width)]
    command += ["--batch", str(shape.batch), "--steps", str(steps)]
    command += ["--smoke"] if ctx.smoke else []
    start = time.perf_counter()
    out = subprocess.run(command, capture_output=True, text=True, env=dict(os.environ))
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{out.stderr[-2000:]}")
    report = json.loads(out.stdout.strip().splitlines()[-1])
    return [
        {
            "name": f"peak_rss/{report['step']}/{shape.tag}",
            "jax_ms": (time.perf_counter() - start) * 1e3,
            "torch_ms": None,
            "speedup_vs_torch": None,
            "flops": None,
            "gflops_per_s": None,
            "fraction_of_matmul_peak": None,
            "peak_rss_mib": report["peak_rss_mib"],
            "unit": f"ms for the whole child process ({steps} steps incl. compile)",
            "load_avg_1min": load_average(),
        }
    ]


BUNDLE_SCENE = "redkitchen-dev"  # real 7-Scenes frames beside the checkout (400 training)
BUNDLE_SMOKE_SCENE = "redkitchen-sample"
BUNDLE_SMOKE_FRAMES = 6
BUNDLE_ERROR_PAIRS = 100  # pairs drawn (fixed seed) for the ground-truth match errors


def _error_summary(errors: dict[str, np.ndarray], prefix: str) -> dict[str, float]:
    """Median and tail fractions (percent) of :func:`bundles.ground_truth_errors`."""
    epipolar, transfer = errors["epipolar"], errors["transfer"]
    transfer = transfer[np.isfinite(transfer)]
    out = {}
    for name, values, tails in (("epipolar", epipolar, (4,)), ("transfer", transfer, (4, 8))):
        out[f"{prefix}{name}_px_median"] = float(np.median(values)) if len(values) else None
        for tail in tails:
            share = 100.0 * float(np.mean(values > tail)) if len(values) else None
            out[f"{prefix}{name}_over_{tail}px_pct"] = share
    return out


def run_bundle_prep(ctx: Context) -> list[dict]:
    """``bundles.build_bundle_table`` from scratch (empty cache) on the training frames of the
    real 7-Scenes dev scene with the 7-Scenes CPU preset's bundle settings: pairs/s end to end
    (frame loading, co-visibility, SIFT, matching, verification, saving), verified matches per
    pair and, on a fixed sample of pairs, their error under the ground-truth poses and depth
    (raw, and one match per patch at the preset's training resolution: the bundle loss's
    inputs). Smoke: the first frames of the redkitchen sample, one repeat."""
    import tempfile

    from sgl_jax import bundles
    from sgl_jax.data import open_scene

    root = shared_7scenes()
    name = BUNDLE_SMOKE_SCENE if ctx.smoke else BUNDLE_SCENE
    if not (root / name).is_dir():
        raise Skip(f"7-Scenes scene {name} not found at {root}")
    config = load_preset("7scenes", "cpu")
    frames = open_scene(name, root, config=config.data).split("train")
    if ctx.smoke:
        frames = [frames[i] for i in range(BUNDLE_SMOKE_FRAMES)]
    k = 2 if ctx.smoke else config.train.bundle_size
    tables, cpu_s = [], []

    def build():
        cpu = time.process_time()  # all threads of this process: robust to other processes
        with tempfile.TemporaryDirectory(prefix="sgl-bench-bundles-") as cache:
            tables.append(bundles.build_bundle_table(frames, cache, config.bundle, k))
        cpu_s.append(time.process_time() - cpu)

    # A build takes about a minute: at most three repeats (min/median/max reported).
    times = time_alternating({"jax": build}, min(ctx.repeats, 3), warmup=0)["jax"]
    table = tables[-1]
    pairs = len(table.pairs)
    counts = np.diff(table.offsets)
    sample = np.random.default_rng(0).choice(pairs, min(pairs, BUNDLE_ERROR_PAIRS), replace=False)
    sample.sort()
    hw = (config.data.image_height, config.data.image_width)
    scale = (hw[1] / table.image_hw[0, 1], hw[0] / table.image_hw[0, 0])
    raw = bundles.ground_truth_errors(table, frames, sample)
    patches = bundles.ground_truth_errors(table, frames, sample, hw, scale)
    patch_counts = np.bincount(np.searchsorted(sample, patches["pair"]), minlength=len(sample))
    row = result(
        f"bundle_prep/7scenes-{name}/{len(frames)}frames/k{k}",
        ctx,
        times,
        None,
        None,
        items=pairs,
        unit="ms per build_bundle_table from scratch; items_per_s = pairs/s",
        note=f"BundleConfig of the 7scenes cpu preset (sift_scale={config.bundle.sift_scale}, "
        f"workers={config.bundle.workers or os.cpu_count()}); errors on {len(sample)} pairs",
        jax_ms_max=max(times),
        pairs=pairs,
        cpu_s_median=median(cpu_s),
        cpu_ms_per_pair=1e3 * median(cpu_s) / max(pairs, 1),
        matches_per_pair_median=float(np.median(counts)),
        matches_per_pair_p10=float(np.percentile(counts, 10)),
        pairs_without_matches=int((counts == 0).sum()),
        patch_matches_per_pair_median=float(np.median(patch_counts)),
        patch_resolution=f"{hw[0]}x{hw[1]}",
        **_error_summary(raw, "raw_"),
        **_error_summary(patches, "patch_"),
    )
    return [row]
