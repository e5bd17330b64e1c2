"""Stage-1 losses against independent NumPy loops; jit, vmap and gradient behaviour."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import geometry, losses
from sgl_jax.pose import refine_pose

from helpers import (
    LOSS_CFG,
    LOSS_GRID,
    loss_batch,
    loss_camera,
    mixed_prediction,
    pixel_centres_np,
    project_np,
    random_rotation,
    scene_points,
)

H, W = LOSS_GRID
CFG = LOSS_CFG

# Jitted once per shape (one compile instead of op-by-op dispatch keeps the file fast).
coordinate_loss = jax.jit(losses.coordinate_loss, static_argnums=3)
reprojection_loss = jax.jit(losses.reprojection_loss, static_argnums=3)
confidence_loss = jax.jit(losses.confidence_loss, static_argnums=4)
stage1_loss = jax.jit(losses.stage1_loss, static_argnums=2)
nearest_target_error = jax.jit(losses.nearest_target_error)


def _soft_clamp_np(e, c):
    return e if e <= c else np.sqrt(c * e)


def test_coordinate_loss_matches_numpy_and_its_gradient():
    rng = np.random.default_rng(0)
    coords = rng.normal(size=(H, W, 3))
    coords_gt = coords[:, :, None, :] + rng.normal(scale=0.4, size=(H, W, 64, 3))
    valid = rng.random((H, W, 64)) < 0.3
    valid[0, 0] = False  # a patch without any target
    coords_gt[~valid] = np.nan  # invalid targets may hold garbage
    total, count, grad = 0.0, 0, np.zeros_like(coords)
    for v in range(H):
        for u in range(W):
            if not valid[v, u].any():
                continue
            d = [
                np.linalg.norm(coords[v, u] - coords_gt[v, u, k]) if valid[v, u, k] else np.inf
                for k in range(64)
            ]
            k = int(np.argmin(d))
            total += _soft_clamp_np(d[k], CFG.coord_clamp_m)
            count += 1
            slope = 1.0 if d[k] <= CFG.coord_clamp_m else 0.5 * np.sqrt(CFG.coord_clamp_m / d[k])
            grad[v, u] = slope * (coords[v, u] - coords_gt[v, u, k]) / d[k]
    args = (jnp.float32(coords), jnp.float32(coords_gt), jnp.asarray(valid))
    value, g = jax.jit(jax.value_and_grad(lambda c, *a: coordinate_loss(c, *a, CFG)))(*args)
    np.testing.assert_allclose(value, total / count, rtol=1e-5)
    np.testing.assert_allclose(g, grad / count, rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(g[0, 0]) == 0.0)


def test_coordinate_loss_exact_prediction_is_zero_with_finite_gradient():
    rng = np.random.default_rng(1)
    coords_gt = rng.normal(size=(H, W, 64, 3)).astype(np.float32)
    valid = np.ones((H, W, 64), bool)
    coords = coords_gt[:, :, 17]  # y equals one of its patch's targets exactly
    value, g = jax.jit(jax.value_and_grad(losses.coordinate_loss), static_argnums=3)(
        coords, coords_gt, valid, CFG
    )
    assert float(value) == 0.0
    assert np.all(np.isfinite(g))


def test_softmin_coordinate_loss_matches_numpy_and_spans_nearest_to_mean():
    rng = np.random.default_rng(7)
    coords = rng.normal(size=(H, W, 3))
    coords_gt = coords[:, :, None, :] + rng.normal(scale=0.3, size=(H, W, 64, 3))
    valid = rng.random((H, W, 64)) < 0.4
    valid[1, 1] = False
    coords_gt[~valid] = np.nan
    cfg = dataclasses.replace(CFG, coord_softmin_m=0.1)
    total, count, grad = 0.0, 0, np.zeros_like(coords)
    for v in range(H):
        for u in range(W):
            if not valid[v, u].any():
                continue
            ks = np.flatnonzero(valid[v, u])
            d = np.linalg.norm(coords[v, u] - coords_gt[v, u, ks], axis=-1)
            w = np.exp(-(d - d.min()) / cfg.coord_softmin_m)
            w /= w.sum()  # constant weights: no gradient through the softmax
            total += sum(
                wi * _soft_clamp_np(di, cfg.coord_clamp_m) for wi, di in zip(w, d, strict=True)
            )
            count += 1
            for wi, di, k in zip(w, d, ks, strict=True):
                slope = 1.0 if di <= cfg.coord_clamp_m else 0.5 * np.sqrt(cfg.coord_clamp_m / di)
                grad[v, u] += wi * slope * (coords[v, u] - coords_gt[v, u, k]) / di
    args = (jnp.float32(coords), jnp.float32(coords_gt), jnp.asarray(valid))
    value, g = jax.jit(jax.value_and_grad(lambda c, *a: coordinate_loss(c, *a, cfg)))(*args)
    np.testing.assert_allclose(value, total / count, rtol=1e-5)
    np.testing.assert_allclose(g, grad / count, rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(g[1, 1]) == 0.0)
    # A cold soft-min is the hard nearest target; a hot one the mean over the valid targets.
    cold = coordinate_loss(*args, dataclasses.replace(CFG, coord_softmin_m=1e-5))
    np.testing.assert_allclose(cold, coordinate_loss(*args, CFG), rtol=1e-5)
    hot = coordinate_loss(*args, dataclasses.replace(CFG, coord_softmin_m=1e4))
    d = np.linalg.norm(coords[:, :, None] - np.where(valid[..., None], coords_gt, 0), axis=-1)
    per_patch = np.where(d <= CFG.coord_clamp_m, d, np.sqrt(CFG.coord_clamp_m * d))
    mean = [
        per_patch[v, u][valid[v, u]].mean() for v in range(H) for u in range(W) if valid[v, u].any()
    ]
    np.testing.assert_allclose(hot, np.mean(mean), rtol=1e-4)


def _numpy_reprojection_and_confidence(coords, conf, K, R, t, cfg, point_factor=None):
    """``point_factor [H, W]``: the confidence target's per-patch factor (1 where None)."""
    centres = pixel_centres_np()
    repro, bce, nearest_all, keypoint_all = [], [], np.zeros((H, W)), np.zeros((H, W))
    for v in range(H):
        for u in range(W):
            p, x = project_np(K, R, t, coords[v, u])
            r = np.linalg.norm(p[None] - centres[v, u], axis=-1)
            nearest = r.min()
            nearest_all[v, u] = nearest
            keypoint_all[v, u] = r[np.argmax(conf[v, u])]
            if cfg.min_depth_m <= x[2] <= cfg.max_depth_m and nearest < cfg.repro_clamp_px:
                repro.append(_soft_clamp_np(nearest, cfg.repro_soft_clamp_px))
            else:
                ray = np.linalg.inv(K) @ np.array([8 * u + 4.0, 8 * v + 4.0, 1.0])
                repro.append(np.abs(x - ray / ray[2] * cfg.target_depth_m).sum())
            target = np.exp(-((r / cfg.sigma_px) ** 2))
            if point_factor is not None:
                target = target * point_factor[v, u]
            p_c = np.clip(conf[v, u], cfg.confidence_eps, 1 - cfg.confidence_eps)
            bce.append(np.mean(-(target * np.log(p_c) + (1 - target) * np.log(1 - p_c))))
    return np.mean(repro), np.mean(bce), (nearest_all, keypoint_all)


def _anchored_target_np(coords_gt, valid, anchor):
    """Per patch: the valid pixel nearest (image distance, ties: lowest channel) to ``anchor``."""
    chosen = np.full(valid.shape[:2], -1)
    for v in range(valid.shape[0]):
        for u in range(valid.shape[1]):
            ax, ay = anchor[v, u] % 8, anchor[v, u] // 8
            best = None
            for k in range(64):
                if valid[v, u, k]:
                    gap = (k % 8 - ax) ** 2 + (k // 8 - ay) ** 2
                    if best is None or gap < best[0]:
                        best = (gap, k)
            if best is not None:
                chosen[v, u] = best[1]
    return chosen


@pytest.mark.parametrize("rule", ["centre", "confidence"])
def test_anchored_coordinate_loss_matches_numpy_and_its_gradient(rule):
    rng = np.random.default_rng(10)
    coords = rng.normal(size=(H, W, 3))
    coords_gt = coords[:, :, None, :] + rng.normal(scale=0.4, size=(H, W, 64, 3))
    valid = rng.random((H, W, 64)) < 0.6
    valid[0, 0] = False  # a patch without any target
    valid[1, 1] = False
    valid[1, 1, 0] = True  # only the far corner has depth: it stands in for the anchor
    coords_gt[~valid] = np.nan
    conf = rng.random((H, W, 64))
    anchor = (
        np.full((H, W), losses.CENTRE_CHANNEL) if rule == "centre" else np.argmax(conf, axis=-1)
    )
    chosen = _anchored_target_np(coords_gt, valid, anchor)
    assert chosen[1, 1] == 0 and chosen[0, 0] == -1
    total, count, grad = 0.0, 0, np.zeros_like(coords)
    for v in range(H):
        for u in range(W):
            k = chosen[v, u]
            if k < 0:
                continue
            diff = coords[v, u] - coords_gt[v, u, k]
            d = np.linalg.norm(diff)
            total += _soft_clamp_np(d, CFG.coord_clamp_m)
            count += 1
            slope = 1.0 if d <= CFG.coord_clamp_m else 0.5 * np.sqrt(CFG.coord_clamp_m / d)
            grad[v, u] = slope * diff / d
    cfg = dataclasses.replace(CFG, coord_target=rule)

    def loss(c, cf):
        return losses._coordinate_terms(
            c, jnp.float32(coords_gt), jnp.asarray(valid), cfg, losses.anchor_channels(rule, cf)
        )[0]

    value, (g, g_conf) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(
        jnp.float32(coords), jnp.float32(conf)
    )
    np.testing.assert_allclose(value, total / count, rtol=1e-5)
    np.testing.assert_allclose(g, grad / count, rtol=1e-4, atol=1e-6)
    assert np.all(np.asarray(g_conf) == 0.0)  # the anchor is a stop-gradient choice
    _, _, channel = jax.jit(losses.anchored_target_error)(
        jnp.float32(coords), jnp.float32(coords_gt), jnp.asarray(valid), jnp.asarray(anchor)
    )
    has = chosen >= 0
    np.testing.assert_array_equal(np.asarray(channel)[has], chosen[has])


def test_centre_channel_is_the_pixel_next_to_the_patch_centre():
    x, y = np.asarray(geometry.patch_pixel_offsets(8))[losses.CENTRE_CHANNEL] + 0.5
    assert np.hypot(x - 4.0, y - 4.0) == pytest.approx(np.sqrt(0.5))


def test_anchored_reprojection_loss_targets_the_anchor_pixel():
    rng = np.random.default_rng(11)
    K, R, t, c2w = loss_camera(rng)
    cfg = dataclasses.replace(CFG, repro_clamp_px=1e4, repro_soft_clamp_px=1e4)
    # Every point reprojects exactly onto the centre of its patch's pixel (row 1, column 6).
    pts = np.zeros((H, W, 3))
    for v in range(H):
        for u in range(W):
            pix = np.array([8 * u + 6.5, 8 * v + 1.5])
            pts[v, u] = R.T @ (np.linalg.inv(K) @ np.r_[pix, 1.0] * 2.0 - t)
    args = (jnp.float32(pts), jnp.float32(K), jnp.float32(c2w), cfg)
    nearest = float(losses._reprojection_terms(*args)[0])
    centre = jnp.full((H, W), losses.CENTRE_CHANNEL)
    to_centre = float(losses._reprojection_terms(*args, centre)[0])
    on_pixel = float(losses._reprojection_terms(*args, jnp.full((H, W), 1 * 8 + 6))[0])
    assert nearest < 1e-3 and on_pixel < 1e-3
    np.testing.assert_allclose(to_centre, np.hypot(6 - 4, 1 - 4), rtol=1e-4)


def test_reprojection_and_confidence_losses_match_numpy():
    rng = np.random.default_rng(2)
    K, R, t, c2w = loss_camera(rng)
    coords = mixed_prediction(rng, K, R, t)
    conf = rng.random((H, W, 64))
    conf[0, 0, :5] = 0.0  # exactly at BReLU's floor
    repro_np, bce_np, _ = _numpy_reprojection_and_confidence(coords, conf, K, R, t, CFG)
    f32 = [jnp.float32(a) for a in (coords, conf, K, c2w)]
    repro = jax.jit(lambda c, k, p: reprojection_loss(c, k, p, CFG))(f32[0], *f32[2:])
    bce = jax.jit(lambda *a: confidence_loss(*a, CFG))(*f32)
    np.testing.assert_allclose(repro, repro_np, rtol=1e-4)
    np.testing.assert_allclose(bce, bce_np, rtol=1e-4)
    # The straight-through clip keeps a gradient at conf == 0 (pushing conf up where k is close).
    g = jax.jit(jax.grad(losses.confidence_loss, argnums=1), static_argnums=4)(*f32, CFG)
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g[0, 0, :5]) != 0.0)
    # ... and no gradient of the confidence loss reaches the coordinates (stop-gradient target).
    g_coords = jax.jit(jax.grad(losses.confidence_loss), static_argnums=4)(*f32, CFG)
    assert np.all(np.asarray(g_coords) == 0.0)


def test_reprojection_loss_is_zero_inside_the_patch_and_grows_outside():
    rng = np.random.default_rng(3)
    K, R, t, c2w = loss_camera(rng)
    cfg = dataclasses.replace(CFG, repro_clamp_px=1e4)
    centred = scene_points(rng, K, R, t, noise_px=0.0)  # exactly on a pixel-corner point
    base = float(reprojection_loss(jnp.float32(centred), K, c2w, cfg))
    assert base < 0.75  # within half a pixel diagonal of some pixel centre
    values = []
    for shift in [0.0, 4.0, 8.0, 16.0]:
        pts = scene_points(np.random.default_rng(3), K, R, t, noise_px=0.0)
        cam = (R @ pts.reshape(-1, 3).T).T + t
        cam[:, 0] += shift * cam[:, 2] / K[0, 0]  # moves every projection by `shift` px in x
        moved = (R.T @ (cam - t).T).T.reshape(H, W, 3)
        values.append(float(reprojection_loss(jnp.float32(moved), K, c2w, cfg)))
    assert values[0] < values[1] < values[2] < values[3]


def test_stage1_loss_combines_per_image_terms_and_metrics():
    rng = np.random.default_rng(4)
    coords, conf, batch, (K, R, t) = loss_batch(rng)
    pred = (jnp.float32(coords), jnp.float32(conf))
    loss, metrics = jax.jit(lambda p, b: stage1_loss(p, b, CFG))(pred, batch)
    repro0, bce0, _ = _numpy_reprojection_and_confidence(coords[0], conf[0], K, R, t, CFG)
    _, bce1, (nearest1, keypoint1) = _numpy_reprojection_and_confidence(
        coords[1], conf[1], K, R, t, CFG
    )
    coord1 = float(coordinate_loss(pred[0][1], batch["coords"][1], batch["valid"][1], CFG))
    expected = 0.5 * (repro0 + CFG.confidence_weight * bce0 + coord1 + bce1)
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    np.testing.assert_allclose(metrics["repro_loss"], repro0, rtol=1e-4)
    np.testing.assert_allclose(metrics["coord_loss"], coord1, rtol=1e-5)
    np.testing.assert_allclose(metrics["conf_loss"], 0.5 * (bce0 + bce1), rtol=1e-4)
    # Error metrics over image 1's patches with a target (image 0 has no depth).
    err, has = nearest_target_error(pred[0][1], batch["coords"][1], batch["valid"][1])
    err = np.asarray(err)[np.asarray(has)]
    np.testing.assert_allclose(metrics["coord_err_cm_mean"], 100 * err.mean(), rtol=1e-5)
    lower_median = np.sort(err)[(len(err) - 1) // 2]
    np.testing.assert_allclose(metrics["coord_err_cm_median"], 100 * lower_median, rtol=1e-5)
    _, _, (nearest0, keypoint0) = _numpy_reprojection_and_confidence(
        coords[0], conf[0], K, R, t, CFG
    )
    nearest = np.concatenate([nearest0.ravel(), nearest1.ravel()])
    inliers = nearest < CFG.metric_inlier_px
    np.testing.assert_allclose(metrics["repro_inlier_frac"], inliers.mean(), rtol=1e-6)
    # The keypoint metrics: error at the argmax-confidence pixel, and its excess over the
    # nearest pixel, as lower medians over the inlier patches.
    keypoint = np.concatenate([keypoint0.ravel(), keypoint1.ravel()])
    for key, values in (
        ("keypoint_px_median", keypoint),
        ("keypoint_gap_px_median", keypoint - nearest),
    ):
        expected_median = np.sort(values[inliers])[(inliers.sum() - 1) // 2]
        np.testing.assert_allclose(metrics[key], expected_median, rtol=1e-4, atol=1e-5)
    assert float(metrics["depth_frac"]) == 0.5
    # The same loss with the mapping form of pred, and without depth everywhere.
    loss_map, _ = stage1_loss({"coords": pred[0], "conf": pred[1]}, batch, CFG)
    np.testing.assert_allclose(loss_map, loss, rtol=1e-6)
    no_depth = dataclasses.replace(CFG, use_depth=False)
    loss_nd, _ = stage1_loss(pred, batch, no_depth)
    repro1 = float(reprojection_loss(pred[0][1], batch["K"][1], batch["cam_to_world"][1], CFG))
    np.testing.assert_allclose(loss_nd, 0.5 * (repro0 + bce0 + repro1 + bce1), rtol=1e-4)
    # depth_repro_weight adds the reprojection loss (NumPy reference) to the depth image only.
    repro1_np, _, _ = _numpy_reprojection_and_confidence(coords[1], conf[1], K, R, t, CFG)
    both = dataclasses.replace(CFG, depth_repro_weight=0.03)
    loss_both, _ = stage1_loss(pred, batch, both)
    np.testing.assert_allclose(loss_both, expected + 0.5 * 0.03 * repro1_np, rtol=1e-4)
    # A traced weight (the training ramp's) overrides the config's.
    traced = jax.jit(lambda p, b, w: losses.stage1_loss(p, b, both, w)[0])(pred, batch, 0.2)
    np.testing.assert_allclose(traced, expected + 0.5 * 0.2 * repro1_np, rtol=1e-4)


def test_confidence_target_carries_the_points_3d_error_on_depth_frames():
    rng = np.random.default_rng(12)
    coords, conf, batch, (K, R, t) = loss_batch(rng)
    cfg = dataclasses.replace(CFG, coord_target="centre", confidence_sigma_m=0.05)
    batch["valid"][1, 0, 0] = False  # a patch without any target keeps the 2D-only target
    pred = (jnp.float32(coords), jnp.float32(conf))
    _, metrics = jax.jit(lambda p, b: stage1_loss(p, b, cfg))(pred, batch)
    channel = _anchored_target_np(batch["coords"][1], batch["valid"][1], np.full((H, W), 36))
    factor = np.ones((H, W))
    for v, u in np.ndindex(H, W):
        if channel[v, u] >= 0:
            d = np.linalg.norm(coords[1, v, u] - batch["coords"][1, v, u, channel[v, u]])
            factor[v, u] = np.exp(-((d / 0.05) ** 2))
    assert factor[0, 0] == 1.0 and 0.0 < factor.min() < 0.5  # the factor is not trivial here
    _, bce0, _ = _numpy_reprojection_and_confidence(coords[0], conf[0], K, R, t, cfg)  # no depth
    _, bce1, _ = _numpy_reprojection_and_confidence(coords[1], conf[1], K, R, t, cfg, factor)
    np.testing.assert_allclose(metrics["conf_loss"], 0.5 * (bce0 + bce1), rtol=1e-4)
    # Off (the default), the same batch gives the 2D-only target on both images.
    _, plain = jax.jit(
        lambda p, b: stage1_loss(p, b, dataclasses.replace(cfg, confidence_sigma_m=0.0))
    )(pred, batch)
    _, bce1_plain, _ = _numpy_reprojection_and_confidence(coords[1], conf[1], K, R, t, cfg)
    np.testing.assert_allclose(plain["conf_loss"], 0.5 * (bce0 + bce1_plain), rtol=1e-4)
    assert abs(bce1 - bce1_plain) > 1e-3
    with pytest.raises(ValueError, match="confidence_sigma_m"):
        dataclasses.replace(cfg, confidence_sigma_m=-0.05)


def test_depth_repro_weight_ramp_matches_numpy_interpolation():
    ramp = dataclasses.replace(
        CFG, depth_repro_weight=0.03, depth_repro_weight_late=0.3, depth_repro_ramp=(0.5, 0.75)
    )
    steps = np.array([0, 100, 2999, 3000, 3001, 3600, 4499, 4500, 6000, 6030])
    weight_at = jax.jit(jax.vmap(lambda s: losses.depth_repro_weight_at(ramp, s, 6000)))
    expected = np.interp(steps, [3000, 4500], [0.03, 0.3])
    np.testing.assert_allclose(weight_at(jnp.asarray(steps)), expected, rtol=1e-6)
    constant = dataclasses.replace(ramp, depth_repro_weight_late=None)
    assert float(losses.depth_repro_weight_at(constant, 5000, 6000)) == pytest.approx(0.03)
    jump = dataclasses.replace(ramp, depth_repro_ramp=(0.5, 0.5))  # a switch, DSAC*'s form
    assert [float(losses.depth_repro_weight_at(jump, s, 6000)) for s in (2999, 3000)] == (
        pytest.approx([0.03, 0.3])
    )
    with pytest.raises(ValueError, match="depth_repro_ramp"):
        dataclasses.replace(ramp, depth_repro_ramp=(0.8, 0.5))


def test_stage1_gradient_is_finite():
    rng = np.random.default_rng(5)
    coords, conf, batch, _ = loss_batch(rng)
    coords = coords.astype(np.float32)
    batch["coords"][batch["valid"] == 0] = np.nan
    grads = jax.jit(jax.grad(lambda c, f: stage1_loss((c, f), batch, CFG)[0], argnums=(0, 1)))(
        jnp.float32(coords), jnp.float32(conf)
    )
    assert all(np.all(np.isfinite(g)) and np.any(g != 0) for g in grads)


@pytest.mark.parametrize("count", [0, 1, 4, 7])
def test_masked_median_matches_numpy(count):
    rng = np.random.default_rng(count)
    values = rng.normal(size=7)
    mask = np.arange(7) < count
    rng.shuffle(mask)
    expected = np.sort(values[mask])[(count - 1) // 2] if count else 0.0
    np.testing.assert_allclose(losses.masked_median(jnp.asarray(values), mask), expected)


def test_geometry_of_patch_errors_follows_channel_convention():
    # A point projecting exactly onto pixel (col 8u + 3, row 8v + 5) has r_k = 0 at k = 5*8+3.
    K = geometry.intrinsics(30.0, 33.0, 15.3, 11.7)
    pix = np.array([8 * 2 + 3.5, 8 * 1 + 5.5, 1.0])
    coords = np.zeros((H, W, 3), np.float32)
    coords[1, 2] = np.linalg.inv(K) @ pix * 2.0
    errors, _ = losses.patch_reprojection_errors(jnp.asarray(coords), K, np.eye(4))
    assert int(np.argmin(np.asarray(errors[1, 2]))) == 5 * 8 + 3
    assert float(errors[1, 2, 5 * 8 + 3]) < 1e-4


# ----------------------------------------------------------------------------- stage 2


def test_angle_and_translation_losses_match_numpy_with_finite_gradients():
    rng = np.random.default_rng(8)
    for max_angle in [0.01, 1.0, 3.0]:
        R_gt, R = random_rotation(rng, np.pi), random_rotation(rng, max_angle)
        R = R @ R_gt
        cos = np.clip((np.trace(R_gt.T @ R) - 1) / 2, -1, 1)
        np.testing.assert_allclose(
            losses.angle_loss(jnp.float32(R_gt), jnp.float32(R)),
            np.arccos(cos) / np.pi,
            atol=2e-5,
        )
    t_gt, t = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(losses.translation_loss(t_gt, t), np.linalg.norm(t_gt - t), 1e-6)
    R_gt = jnp.float32(random_rotation(rng, np.pi))
    g_angle = jax.grad(losses.angle_loss, argnums=1)(R_gt, R_gt)
    g_trans = jax.grad(losses.translation_loss, argnums=1)(jnp.float32(t), jnp.float32(t))
    assert np.all(np.isfinite(g_angle)) and np.all(np.isfinite(g_trans))


def _two_view_bundle():
    """Two cameras over a wall 3 m away; tracks through patch keypoints of image 0 whose exact
    projections fall inside image 1 (one track per patch of image 1)."""
    K = np.array([[30.0, 0.0, 15.3], [0.0, 33.0, 11.7], [0.0, 0.0, 1.0]])
    R = np.stack([np.eye(3), random_rotation(np.random.default_rng(9), 0.05)])
    t = np.array([[0.0, 0.0, 0.0], [-0.3, 0.1, 0.05]])
    coords = np.full((2, H, W, 3), 5.0)
    tracks, pixels, seen = [], [], set()
    for v in range(H):
        for u in range(W):
            p0 = np.array([8 * u + 2.5, 8 * v + 5.5])
            X = np.linalg.inv(K) @ np.array([*p0, 1.0]) * 3.0  # camera 0 is the world frame
            p1, _ = project_np(K, R[1], t[1], X)
            u1, v1 = int(p1[0] // 8), int(p1[1] // 8)
            if not (0 <= u1 < W and 0 <= v1 < H) or (v1, u1) in seen:
                continue
            seen.add((v1, u1))
            coords[0, v, u], coords[1, v1, u1] = X, X
            tracks.append([v * W + u, v1 * W + u1])
            pixels.append([p0, p1])
    T = len(tracks)
    return (
        coords,
        R,
        t,
        np.stack([K, K]),
        np.array(tracks, np.int32),
        np.array(pixels),
        np.ones((T, 2), bool),
    )


ba_loss = jax.jit(losses.bundle_adjustment_loss, static_argnums=7)
ba_terms = jax.jit(losses.bundle_adjustment_terms, static_argnums=7)


def test_bundle_adjustment_loss_is_zero_for_exact_predictions_and_grows():
    coords, R, t, K, tracks, pixels, mask = _two_view_bundle()
    assert len(tracks) >= 6
    f32 = [np.float32(a) for a in (R, t, K)]
    direction = np.random.default_rng(10).normal(size=coords.shape)
    values = []
    for scale in [0.0, 0.003, 0.01, 0.03, 0.1]:
        moved = np.float32(coords + scale * direction)
        values.append(float(ba_loss(moved, *f32, tracks, np.float32(pixels), mask, CFG)))
    assert values[0] < 1e-5
    assert all(a < b for a, b in zip(values, values[1:], strict=False))
    terms = ba_terms(np.float32(coords), *f32, tracks, np.float32(pixels), mask, CFG)
    assert int(terms["observations"]) == 2 * len(tracks)
    assert max(float(terms[k]) for k in ("own", "cross", "consistency")) < 1e-5


def _numpy_ba(coords, R, t, K, tracks, pixels, mask, posed, cfg):
    n, h, w = coords.shape[:3]
    own, cross, spread = [], [], []
    for T in range(tracks.shape[0]):
        obs = [i for i in range(n) if mask[T, i] and 0 <= tracks[T, i] < h * w]
        ys = {j: coords[j].reshape(-1, 3)[tracks[T, j]] for j in obs}
        for i in obs:
            if not posed[i]:
                continue
            for j in obs:
                p, x = project_np(K[i], R[i], t[i], ys[j])
                if x[2] < cfg.min_depth_m:
                    continue
                cost = _soft_clamp_np(np.linalg.norm(p - pixels[T, i]), cfg.repro_soft_clamp_px)
                (own if i == j else cross).append(cost)
        if len(obs) >= 2:
            mean = np.mean([ys[j] for j in obs], axis=0)
            spread += [_soft_clamp_np(np.linalg.norm(mean - ys[i]), cfg.coord_clamp_m) for i in obs]
    parts = [np.mean(x) if x else 0.0 for x in (own, cross, spread)]
    return parts[0] + parts[1] + cfg.ba_consistency_weight * parts[2], parts


def test_bundle_adjustment_loss_matches_a_numpy_loop():
    rng = np.random.default_rng(11)
    n, T = 3, 7
    K = np.stack([loss_camera(rng)[0]] * n)
    R = np.stack([random_rotation(rng, 0.2) for _ in range(n)])
    t = rng.normal(scale=0.2, size=(n, 3))
    coords = rng.normal(scale=0.5, size=(n, H, W, 3)) + np.array([0.0, 0.0, 3.0])
    coords[1, 0, 0] = [0.0, 0.0, -2.0]  # behind every camera
    tracks = rng.integers(0, H * W, size=(T, n)).astype(np.int32)
    tracks[0, 0] = 0
    tracks[0, 1] = 0
    tracks[2, 2] = -1  # absent despite the mask
    mask = rng.random((T, n)) < 0.75
    mask[0] = True
    mask[3, 1:] = False  # a track seen once
    pixels = rng.uniform(0, 32, size=(T, n, 2))
    posed = np.array([True, True, False])
    cfg = dataclasses.replace(CFG, ba_consistency_weight=2.0, coord_clamp_m=0.3)
    expected, parts = _numpy_ba(coords, R, t, K, tracks, pixels, mask, posed, cfg)
    args = [np.float32(a) for a in (coords, R, t, K)] + [tracks, np.float32(pixels), mask]
    terms = jax.jit(losses.bundle_adjustment_terms, static_argnums=7)(*args, cfg, posed)
    np.testing.assert_allclose(
        [terms["own"], terms["cross"], terms["consistency"]], parts, rtol=2e-5
    )
    value = jax.jit(losses.bundle_adjustment_loss, static_argnums=7)(*args, cfg, posed)
    np.testing.assert_allclose(value, expected, rtol=2e-5)


def test_bundle_loss_through_the_differentiable_pose_has_finite_nonzero_gradient():
    coords, R, t, K, tracks, pixels, mask = _two_view_bundle()
    cam_to_world = np.stack([np.asarray(geometry.cam_to_world_matrix(R[i], t[i])) for i in (0, 1)])
    # 2D side of each image's pose problem: where its exact patch points project.
    targets = np.stack(
        [[project_np(K[i], R[i], t[i], X)[0] for X in coords[i].reshape(-1, 3)] for i in (0, 1)]
    )
    noisy = coords + np.random.default_rng(12).normal(scale=0.01, size=coords.shape)
    R, t, K, cam_to_world, targets, pixels = map(
        np.float32, (R, t, K, cam_to_world, targets, pixels)
    )
    refine_all = jax.vmap(lambda *a: refine_pose(*a, CFG))

    def loss(c):
        weights = jnp.ones(targets.shape[:2])
        Rs, ts = refine_all(c.reshape(2, -1, 3), targets, weights, K, R, t)
        return losses.bundle_loss(c, Rs, ts, K, cam_to_world, tracks, pixels, mask, CFG)

    (value, metrics), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(np.float32(noisy))
    assert np.isfinite(float(value)) and np.all(np.isfinite(grad))
    assert np.abs(np.asarray(grad)).max() > 0 and float(metrics["l_trans"]) > 0
    np.testing.assert_allclose(
        value,
        metrics["l_angle"] + CFG.beta * metrics["l_trans"] + CFG.gamma * metrics["l_ba"],
        rtol=1e-6,
    )


def _pixel_points_np(points, conf, coords_gt, valid, K, R, t, has_depth, cfg):
    """Per-image stage-1 loss of pixel points [H, W, 64, 3], one pixel at a time."""
    centres = pixel_centres_np()
    coord, repro, bce = [], [], []
    for v in range(H):
        for u in range(W):
            r, agreement = np.zeros(64), np.ones(64)
            for k in range(64):
                p, x = project_np(K, R, t, points[v, u, k])
                r[k] = np.linalg.norm(p - centres[v, u, k])
                if valid[v, u, k]:
                    dist = np.linalg.norm(points[v, u, k] - coords_gt[v, u, k])
                    coord.append(_soft_clamp_np(dist, cfg.coord_clamp_m))
                    if has_depth and cfg.confidence_sigma_m > 0:
                        agreement[k] = np.exp(-((dist / cfg.confidence_sigma_m) ** 2))
                if cfg.min_depth_m <= x[2] <= cfg.max_depth_m and r[k] < cfg.repro_clamp_px:
                    repro.append(_soft_clamp_np(r[k], cfg.repro_soft_clamp_px))
                else:
                    ray = np.linalg.inv(K) @ np.array([*centres[v, u, k], 1.0])
                    repro.append(np.abs(x - ray / ray[2] * cfg.target_depth_m).sum())
            target = np.exp(-((r / cfg.sigma_px) ** 2)) * agreement
            p_c = np.clip(conf[v, u], cfg.confidence_eps, 1 - cfg.confidence_eps)
            bce.append(np.mean(-(target * np.log(p_c) + (1 - target) * np.log(1 - p_c))))
    scene = np.mean(coord) if has_depth else np.mean(repro)
    return scene + cfg.confidence_weight * np.mean(bce)


# 0.05 m: the confidence target also carries each pixel point's 3D error on the depth image.
@pytest.mark.parametrize("confidence_sigma_m", [0.0, 0.05])
def test_pixel_points_train_every_pixel_for_its_own_pixel_and_report_the_chosen_one(
    confidence_sigma_m,
):
    rng = np.random.default_rng(7)
    coords, conf, batch, (K, R, t) = loss_batch(rng)
    # Pixel points: each patch's point plus a per-pixel jitter, so the 64 points differ.
    points = coords[:, :, :, None, :] + rng.normal(scale=0.05, size=(2, H, W, 64, 3))
    pred = (jnp.float32(points), jnp.float32(conf))
    cfg = dataclasses.replace(CFG, confidence_sigma_m=confidence_sigma_m)
    loss, metrics = jax.jit(lambda p, b: stage1_loss(p, b, cfg))(pred, batch)
    expected = np.mean(
        [
            _pixel_points_np(
                points[i],
                conf[i],
                batch["coords"][i],
                batch["valid"][i],
                K,
                R,
                t,
                batch["has_depth"][i],
                cfg,
            )
            for i in range(2)
        ]
    )
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    # The metrics are those of the point at each patch's confidence argmax.
    chosen = np.take_along_axis(points, conf.argmax(-1)[..., None, None], axis=-2)[..., 0, :]
    _, chosen_metrics = stage1_loss((jnp.float32(chosen), pred[1]), batch, CFG)
    for key in ("coord_err_cm_median", "keypoint_px_median", "repro_inlier_frac"):
        np.testing.assert_allclose(metrics[key], chosen_metrics[key], rtol=1e-5)
    # One point per patch in the [B, h, w, 1, 3] form is the plain per-patch loss.
    single, _ = stage1_loss((jnp.float32(coords[:, :, :, None]), pred[1]), batch, CFG)
    plain, _ = stage1_loss((jnp.float32(coords), pred[1]), batch, CFG)
    np.testing.assert_allclose(single, plain, rtol=1e-6)
    grads = jax.grad(lambda p: stage1_loss((p, pred[1]), batch, CFG)[0])(pred[0])
    # Every pixel's point learns: image 0 (no depth) from its reprojection, image 1 where its
    # pixel has a depth target (the confidence's target is constant).
    moved = np.any(np.asarray(grads) != 0, axis=-1)
    assert np.all(np.isfinite(grads))
    np.testing.assert_array_equal(moved[1], batch["valid"][1])
    assert moved[0].all()
