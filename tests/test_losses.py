"""Stage-1 losses against independent NumPy loops; jit, vmap and gradient behaviour."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import geometry, losses
from sgl_jax.config import LossConfig

H, W = 3, 4  # patches; the image is 24 x 32 px
CFG = LossConfig(coord_clamp_m=0.5, repro_clamp_px=20.0, repro_soft_clamp_px=3.0, sigma_px=4.0)

# Jitted once per shape (one compile instead of op-by-op dispatch keeps the file fast).
coordinate_loss = jax.jit(losses.coordinate_loss, static_argnums=3)
reprojection_loss = jax.jit(losses.reprojection_loss, static_argnums=3)
confidence_loss = jax.jit(losses.confidence_loss, static_argnums=4)
stage1_loss = jax.jit(losses.stage1_loss, static_argnums=2)
nearest_target_error = jax.jit(losses.nearest_target_error)


def _rotation(rng, max_angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0, max_angle)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _camera(rng):
    K = np.array([[30.0, 0.0, 15.3], [0.0, 33.0, 11.7], [0.0, 0.0, 1.0]])
    R = _rotation(rng, 0.5)
    t = rng.normal(size=3)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return K, R, t, c2w


def _pixel_centres_np():
    centres = np.zeros((H, W, 64, 2))
    for v in range(H):
        for u in range(W):
            for k in range(64):
                centres[v, u, k] = (8 * u + k % 8 + 0.5, 8 * v + k // 8 + 0.5)
    return centres


def _soft_clamp_np(e, c):
    return e if e <= c else np.sqrt(c * e)


def _project_np(K, R, t, X):
    x = R @ X + t
    return (K @ (x / max(x[2], 1e-6)))[:2], x


def _scene_points(rng, K, R, t, noise_px, depth_range=(1.0, 4.0)):
    """World points that reproject near (noise_px) the centre of their patch."""
    pts = np.zeros((H, W, 3))
    for v in range(H):
        for u in range(W):
            pix = np.array([8 * u + 4.0, 8 * v + 4.0]) + rng.normal(scale=noise_px, size=2)
            z = rng.uniform(*depth_range)
            x_cam = np.linalg.inv(K) @ np.array([pix[0], pix[1], 1.0]) * z
            pts[v, u] = R.T @ (x_cam - t)
    return pts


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


def _numpy_reprojection_and_confidence(coords, conf, K, R, t, cfg):
    centres = _pixel_centres_np()
    repro, bce, nearest_all = [], [], np.zeros((H, W))
    for v in range(H):
        for u in range(W):
            p, x = _project_np(K, R, t, coords[v, u])
            r = np.linalg.norm(p[None] - centres[v, u], axis=-1)
            nearest = r.min()
            nearest_all[v, u] = nearest
            if cfg.min_depth_m <= x[2] <= cfg.max_depth_m and nearest < cfg.repro_clamp_px:
                repro.append(_soft_clamp_np(nearest, cfg.repro_soft_clamp_px))
            else:
                ray = np.linalg.inv(K) @ np.array([8 * u + 4.0, 8 * v + 4.0, 1.0])
                repro.append(np.abs(x - ray / ray[2] * cfg.target_depth_m).sum())
            target = np.exp(-((r / cfg.sigma_px) ** 2))
            p_c = np.clip(conf[v, u], cfg.confidence_eps, 1 - cfg.confidence_eps)
            bce.append(np.mean(-(target * np.log(p_c) + (1 - target) * np.log(1 - p_c))))
    return np.mean(repro), np.mean(bce), nearest_all


def _mixed_prediction(rng, K, R, t):
    """Points near their patch (valid), far off in the image, and behind the camera."""
    coords = _scene_points(rng, K, R, t, noise_px=6.0)
    coords[0, 1] = _scene_points(rng, K, R, t, noise_px=60.0)[0, 1]  # repro error > clamp
    coords[1, 2] = R.T @ (np.array([0.1, 0.2, -1.0]) - t)  # behind the camera
    coords[2, 3] = R.T @ (np.array([0.0, 0.0, 0.05]) - t)  # closer than min_depth
    return coords


def test_reprojection_and_confidence_losses_match_numpy():
    rng = np.random.default_rng(2)
    K, R, t, c2w = _camera(rng)
    coords = _mixed_prediction(rng, K, R, t)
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
    K, R, t, c2w = _camera(rng)
    cfg = dataclasses.replace(CFG, repro_clamp_px=1e4)
    centred = _scene_points(rng, K, R, t, noise_px=0.0)  # exactly on a pixel-corner point
    base = float(reprojection_loss(jnp.float32(centred), K, c2w, cfg))
    assert base < 0.75  # within half a pixel diagonal of some pixel centre
    values = []
    for shift in [0.0, 4.0, 8.0, 16.0]:
        pts = _scene_points(np.random.default_rng(3), K, R, t, noise_px=0.0)
        cam = (R @ pts.reshape(-1, 3).T).T + t
        cam[:, 0] += shift * cam[:, 2] / K[0, 0]  # moves every projection by `shift` px in x
        moved = (R.T @ (cam - t).T).T.reshape(H, W, 3)
        values.append(float(reprojection_loss(jnp.float32(moved), K, c2w, cfg)))
    assert values[0] < values[1] < values[2] < values[3]


def _batch(rng):
    K, R, t, c2w = _camera(rng)
    coords = np.stack([_mixed_prediction(rng, K, R, t), _scene_points(rng, K, R, t, 3.0)])
    coords_gt = coords[:, :, :, None, :] + rng.normal(scale=0.1, size=(2, H, W, 64, 3))
    valid = rng.random((2, H, W, 64)) < 0.5
    conf = rng.random((2, H, W, 64))
    batch = {
        "K": np.stack([K, K]).astype(np.float32),
        "cam_to_world": np.stack([c2w, c2w]).astype(np.float32),
        "coords": coords_gt.astype(np.float32),
        "valid": valid,
        "has_depth": np.array([False, True]),
    }
    return coords, conf, batch, (K, R, t)


def test_stage1_loss_combines_per_image_terms_and_metrics():
    rng = np.random.default_rng(4)
    coords, conf, batch, (K, R, t) = _batch(rng)
    pred = (jnp.float32(coords), jnp.float32(conf))
    loss, metrics = jax.jit(lambda p, b: stage1_loss(p, b, CFG))(pred, batch)
    repro0, bce0, _ = _numpy_reprojection_and_confidence(coords[0], conf[0], K, R, t, CFG)
    _, bce1, nearest1 = _numpy_reprojection_and_confidence(coords[1], conf[1], K, R, t, CFG)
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
    _, _, nearest0 = _numpy_reprojection_and_confidence(coords[0], conf[0], K, R, t, CFG)
    inliers = np.concatenate([nearest0.ravel(), nearest1.ravel()]) < CFG.metric_inlier_px
    np.testing.assert_allclose(metrics["repro_inlier_frac"], inliers.mean(), rtol=1e-6)
    assert float(metrics["depth_frac"]) == 0.5
    # The same loss with the mapping form of pred, and without depth everywhere.
    loss_map, _ = stage1_loss({"coords": pred[0], "conf": pred[1]}, batch, CFG)
    np.testing.assert_allclose(loss_map, loss, rtol=1e-6)
    no_depth = dataclasses.replace(CFG, use_depth=False)
    loss_nd, _ = stage1_loss(pred, batch, no_depth)
    repro1 = float(reprojection_loss(pred[0][1], batch["K"][1], batch["cam_to_world"][1], CFG))
    np.testing.assert_allclose(loss_nd, 0.5 * (repro0 + bce0 + repro1 + bce1), rtol=1e-4)


def test_stage1_gradient_is_finite_and_batch_helpers_average():
    rng = np.random.default_rng(5)
    coords, conf, batch, _ = _batch(rng)
    coords = coords.astype(np.float32)
    batch["coords"][batch["valid"] == 0] = np.nan
    grads = jax.jit(jax.grad(lambda c, f: stage1_loss((c, f), batch, CFG)[0], argnums=(0, 1)))(
        jnp.float32(coords), jnp.float32(conf)
    )
    assert all(np.all(np.isfinite(g)) and np.any(g != 0) for g in grads)
    per_image = [
        coordinate_loss(coords[i], batch["coords"][i], batch["valid"][i], CFG) for i in range(2)
    ]
    np.testing.assert_allclose(
        jax.jit(losses.batch_coordinate_loss, static_argnums=-1)(
            coords, batch["coords"], batch["valid"], CFG
        ),
        np.mean(per_image),
        rtol=1e-6,
    )
    args = (batch["K"], batch["cam_to_world"])
    per_image = [reprojection_loss(coords[i], args[0][i], args[1][i], CFG) for i in range(2)]
    np.testing.assert_allclose(
        jax.jit(losses.batch_reprojection_loss, static_argnums=-1)(coords, *args, CFG),
        np.mean(per_image),
        rtol=1e-6,
    )
    per_image = [confidence_loss(coords[i], conf[i], args[0][i], args[1][i], CFG) for i in range(2)]
    np.testing.assert_allclose(
        jax.jit(losses.batch_confidence_loss, static_argnums=-1)(coords, conf, *args, CFG),
        np.mean(per_image),
        rtol=1e-6,
    )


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
