"""Depth-free frames learning from their SfM points (issue 16): the mixed-supervision loss
against a NumPy loop, its gradient, jit/vmap, the observations' path through augmentation, and
a tiny real-format Cambridge scene through loader, batches and training steps."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import losses, train
from sgl_jax.cli import train as train_cli
from sgl_jax.config import DataConfig, load_preset, override
from sgl_jax.data import augment, open_scene, pipeline
from sgl_jax.data.records import Frame

from helpers import (
    LOSS_CFG,
    LOSS_GRID,
    example_targets,
    loss_batch,
    loss_camera,
    mixed_prediction,
    pixel_centres_np,
    project_np,
    write_cambridge,
)

H, W = LOSS_GRID
CFG = LOSS_CFG

SPARSE = dataclasses.replace(CFG, sparse_targets=True, sparse_weight=7.0)


def _soft_clamp(e, c):
    return e if e <= c else np.sqrt(c * e)


def _numpy_repro_patch(point, v, u, K, R, t, cfg):
    """The DSAC*-style reprojection cost (px, or the fallback's L1 metres) of one patch."""
    p, x = project_np(K, R, t, point)
    nearest = np.linalg.norm(p[None] - pixel_centres_np()[v, u], axis=-1).min()
    if cfg.min_depth_m <= x[2] <= cfg.max_depth_m and nearest < cfg.repro_clamp_px:
        return _soft_clamp(nearest, cfg.repro_soft_clamp_px)
    ray = np.linalg.inv(K) @ np.array([8 * u + 4.0, 8 * v + 4.0, 1.0])
    return np.abs(x - ray / ray[2] * cfg.target_depth_m).sum()


def _numpy_sparse_loss(coords, coords_gt, valid, K, R, t, cfg):
    """Mean over patches: weight x soft-clamped distance to the nearest point where the patch
    has one (and, with a switch distance, is still farther than it), else reprojection."""
    total = 0.0
    for v in range(H):
        for u in range(W):
            points = coords_gt[v, u][valid[v, u]]
            if len(points):
                d = np.linalg.norm(points - coords[v, u], axis=-1).min()
                if cfg.sparse_switch_m <= 0 or d > cfg.sparse_switch_m:
                    total += cfg.sparse_weight * _soft_clamp(d, cfg.coord_clamp_m)
                    continue
            total += _numpy_repro_patch(coords[v, u], v, u, K, R, t, cfg)
    return total / (H * W)


def _sparse_targets(rng, coords):
    """1-2 SfM points in about half the patches of ``coords`` [H, W, 3], 0.05-1 m off."""
    coords_gt = np.zeros((H, W, 64, 3))
    valid = np.zeros((H, W, 64), bool)
    for v in range(H):
        for u in range(W):
            if rng.random() < 0.5:
                for k in rng.choice(64, size=rng.integers(1, 3), replace=False):
                    offset = rng.normal(size=3)
                    offset *= rng.uniform(0.05, 1.0) / np.linalg.norm(offset)
                    coords_gt[v, u, k] = coords[v, u] + offset
                    valid[v, u, k] = True
    coords_gt[~valid] = np.nan  # invalid targets may hold anything
    return coords_gt, valid


def _sparse_image(rng):
    """A prediction (near, far off and behind the camera), its SfM points, the camera."""
    K, R, t, c2w = loss_camera(rng)
    coords = mixed_prediction(rng, K, R, t)
    return (coords, *_sparse_targets(rng, coords), (K, R, t, c2w))


def _repro_patch(coords, K, c2w, cfg):
    """The per-patch reprojection cost as the library computes it (checked against NumPy)."""
    return losses._reprojection_terms(coords, K, c2w, cfg)[4]


@pytest.mark.parametrize("switch_m", [0.0, 0.4])
def test_sparse_loss_matches_numpy(switch_m):
    rng = np.random.default_rng(11)
    coords, coords_gt, valid, (K, R, t, c2w) = _sparse_image(rng)
    cfg = dataclasses.replace(SPARSE, sparse_switch_m=switch_m)
    f32 = [jnp.float32(a) for a in (coords, coords_gt, K, c2w)]
    fn = jax.jit(losses.sparse_coordinate_terms, static_argnums=4)
    repro = jax.jit(_repro_patch, static_argnums=3)(f32[0], f32[2], f32[3], cfg)
    for v in range(H):
        for u in range(W):
            expected = _numpy_repro_patch(coords[v, u], v, u, K, R, t, cfg)
            np.testing.assert_allclose(repro[v, u], expected, rtol=1e-4)
    loss, err, has_target = fn(f32[0], f32[1], jnp.asarray(valid), repro, cfg)
    expected = _numpy_sparse_loss(coords, coords_gt, valid, K, R, t, cfg)
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    np.testing.assert_array_equal(has_target, valid.any(-1))
    assert np.all(np.isfinite(np.asarray(err)))
    if switch_m > 0:  # the switch moved some patches back to reprojection
        assert np.any(has_target & (np.asarray(err) <= switch_m))


def test_sparse_loss_gradient_pulls_each_patch_towards_its_point():
    rng = np.random.default_rng(12)
    coords, coords_gt, valid, (K, R, t, c2w) = _sparse_image(rng)
    cfg = SPARSE
    f32 = [jnp.float32(a) for a in (coords, coords_gt, K, c2w)]

    def loss(c):
        repro = _repro_patch(c, f32[2], f32[3], cfg)
        return losses.sparse_coordinate_terms(c, f32[1], jnp.asarray(valid), repro, cfg)[0]

    grad = np.asarray(jax.jit(jax.grad(loss))(f32[0]))
    assert np.all(np.isfinite(grad))
    for v in range(H):
        for u in range(W):
            points = coords_gt[v, u][valid[v, u]]
            if not len(points):
                continue
            diff = coords[v, u] - points[np.argmin(np.linalg.norm(points - coords[v, u], axis=1))]
            d = np.linalg.norm(diff)
            slope = 1.0 if d <= cfg.coord_clamp_m else 0.5 * np.sqrt(cfg.coord_clamp_m / d)
            expected = cfg.sparse_weight * slope * diff / d / (H * W)
            np.testing.assert_allclose(grad[v, u], expected, rtol=2e-3, atol=1e-7)


def test_stage1_loss_uses_sparse_targets_only_without_depth_and_vmaps():
    rng = np.random.default_rng(13)
    coords, conf, batch, (K, R, t) = loss_batch(rng)  # image 0 without depth, image 1 with
    c2w = batch["cam_to_world"][0].astype(np.float64)
    targets = [_sparse_targets(rng, coords[i]) for i in range(2)]
    coords_gt = np.stack([g for g, _ in targets])
    valid = np.stack([v for _, v in targets])
    batch = dict(batch, coords=coords_gt.astype(np.float32), valid=valid)
    pred = (jnp.float32(coords), jnp.float32(conf))
    stage1 = jax.jit(losses.stage1_loss, static_argnums=2)
    loss_on, metrics_on = stage1(pred, batch, SPARSE)
    loss_off, metrics_off = stage1(pred, batch, dataclasses.replace(SPARSE, sparse_targets=False))
    sparse0 = _numpy_sparse_loss(coords[0], coords_gt[0], valid[0], K, R, t, SPARSE)
    repro0 = float(metrics_off["repro_loss"])  # image 0 is the only depth-free image
    # Only image 0's scene term changes (the depth image 1 keeps its coordinate loss).
    np.testing.assert_allclose(loss_on - loss_off, 0.5 * (sparse0 - repro0), rtol=1e-4, atol=1e-6)
    # With sparse targets the coordinate-error metrics cover image 0's points as well.
    err = np.stack(
        [
            losses.nearest_target_error(
                jnp.float32(coords[i]), jnp.float32(coords_gt[i]), valid[i]
            )[0]
            for i in range(2)
        ]
    )
    expected = 100 * err[valid.any(-1)].mean()
    np.testing.assert_allclose(metrics_on["coord_err_cm_mean"], expected, rtol=1e-5)
    # vmap over images agrees with one image at a time.
    K32, c2w32 = jnp.float32(K), jnp.float32(c2w)
    repro = jax.vmap(lambda c: _repro_patch(c, K32, c2w32, SPARSE))(pred[0])
    batched = jax.vmap(lambda *a: losses.sparse_coordinate_terms(*a, SPARSE)[0])(
        pred[0], jnp.float32(coords_gt), jnp.asarray(valid), repro
    )
    for i in range(2):
        single = losses.sparse_coordinate_terms(
            pred[0][i], jnp.float32(coords_gt[i]), jnp.asarray(valid[i]), repro[i], SPARSE
        )[0]
        np.testing.assert_allclose(batched[i], single, rtol=1e-6)


# ----------------------------------------------------------------------------- data path


def _sparse_frame(rng, size=(64, 48), count=200):
    """A frame with ``count`` SfM observations at random pixels, at depths 1-5 m."""
    K = np.array([[50.0, 0.0, 31.0], [0.0, 52.0, 25.0], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.2, 0.1]
    pixels = rng.uniform([0, 0], size, (count, 2)).astype(np.float32)
    depth = rng.uniform(1.0, 5.0, count)
    rays = np.concatenate([pixels, np.ones((count, 1))], axis=1) @ np.linalg.inv(K).T
    points = rays * depth[:, None] @ pose[:3, :3].T + pose[:3, 3]
    image = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    return Frame(image, K, pose, None, "f", sparse_pixels=pixels, sparse_points=points)


def test_observations_follow_the_augmentation_warp_and_survive_shrinking():
    rng = np.random.default_rng(5)
    frame = _sparse_frame(rng)
    config = DataConfig(
        image_height=24, image_width=32, aug_scale_min=0.8, aug_scale_max=1.2, aug_rotation_deg=30
    )
    seed = 7
    example = pipeline.frame_example(frame, config, np.random.default_rng(seed))
    coords, valid = example_targets(example)
    # The same draw as augment_frame makes, for its affine (independent of warp_pixels).
    warp = augment.sample_warp(
        np.random.default_rng(seed), frame.K, frame.cam_to_world, (64, 48), (32, 24), config
    )
    moved = frame.sparse_pixels @ warp.affine[:, :2].T + warp.affine[:, 2]
    np.testing.assert_allclose(
        augment.warp_pixels(
            frame.sparse_pixels, frame.K, frame.cam_to_world, warp.K, warp.cam_to_world
        ),
        moved,
        atol=1e-3,
    )
    cells = np.floor(moved).astype(int)
    inside = np.all((cells >= 0) & (cells < [32, 24]), axis=1)
    # Every observation inside the output becomes a target (collisions share one pixel); a
    # nearest warp of the splatted map would have kept about 1/4 of them at half scale.
    assert valid.sum() == len({tuple(c) for c in cells[inside]})
    assert valid.sum() > 0.6 * inside.sum()
    # ... each at its pixel's centre ray, at the point's depth in the new camera.
    pose = example["cam_to_world"].astype(np.float64)
    cam = (coords[valid] - pose[:3, 3]) @ pose[:3, :3]
    projected = cam @ example["K"].astype(np.float64).T
    v, u, k = np.nonzero(valid)
    centres = np.stack([8 * u + k % 8, 8 * v + k // 8], axis=1) + 0.5
    np.testing.assert_allclose(projected[:, :2] / projected[:, 2:], centres, atol=1e-3)


# ----------------------------------------------------------------------------- Cambridge


@pytest.fixture
def cambridge(tmp_path):
    write_cambridge(tmp_path / "KingsCollege", size=(64, 48), images=3)
    return tmp_path


def _tiny_cambridge_config():
    config = load_preset("cambridge", "cpu")
    return override(
        config,
        [
            "data.image_height=24",
            "data.image_width=32",
            "data.cambridge_short_side=24",
            "model.width=0.125",
            "model.spatial_layers=2",
            "train.stage1_steps=3",
            "train.stage2_steps=0",
            "train.log_every=1",
            "train.warmup_steps=0",
        ],
    )


@pytest.mark.slow
def test_cambridge_preset_trains_from_the_nvm_points(cambridge, tmp_path):
    assert load_preset("cambridge", "cpu").loss.sparse_targets
    assert load_preset("cambridge", "paper").loss.sparse_targets
    config = _tiny_cambridge_config()
    scene = open_scene("KingsCollege", cambridge, config=config.data)
    assert train_cli.dataset_of("KingsCollege", scene) == "cambridge"
    frames = scene.split("train")
    batch = pipeline.make_batch(frames, config.data, 2, seed=0, step=0, augment=False)
    cells = [{tuple(p) for p in np.floor(frames[i].sparse_pixels).astype(int)} for i in (0, 1)]
    seen = sum(len(c) for c in cells)
    assert not batch["has_depth"].any() and (batch["depth"] > 0).sum() == seen > 10
    result = train.train(config, scene, tmp_path / "run", progress=False)
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    assert [r["step"] for r in rows] == [1, 2, 3]
    for row in rows:  # depth-free, yet the coordinate error is measured at the SfM points
        assert row["depth_frac"] == 0.0 and np.isfinite(row["coord_err_cm_median"])
        assert row["coord_err_cm_median"] > 0.0
    assert int(result.state.step) == 3
