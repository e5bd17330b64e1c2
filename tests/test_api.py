"""sgl_jax.predict: jit on two sizes, vmap over a batch, consistency with the parts, bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sgl_jax
from sgl_jax import geometry
from sgl_jax.config import PnPConfig
from sgl_jax.keypoints import select_keypoints
from sgl_jax.model import apply
from sgl_jax.pnp import solve_pnp_ransac_host

from helpers import TINY_MODEL

K = geometry.intrinsics(40.0, 42.0, 23.5, 16.0)
PNP = dataclasses.replace(PnPConfig(), iterations=50)
_forward = jax.jit(apply)


@pytest.fixture(scope="module")
def params():
    return sgl_jax.init(jax.random.PRNGKey(0), TINY_MODEL, jnp.array([0.0, 0, 2]))


def _image(seed, h, w):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _predict_by_parts(params, image, alpha):
    """The pipeline re-assembled from model / keypoints / host PnP on NumPy arrays."""
    h, w = image.shape[0] // 8 * 8, image.shape[1] // 8 * 8
    coords, conf = _forward(params, jnp.asarray(image[None, :h, :w]))
    kp = select_keypoints(conf[0], alpha)
    points = np.asarray(coords[0]).reshape(-1, 3)
    pose = solve_pnp_ransac_host(points, np.asarray(kp.pixels), np.asarray(kp.mask), K, PNP)
    return coords[0], conf[0], kp, pose


@pytest.mark.parametrize("size", [(32, 48), (27, 44)])  # the second is cropped to 24x40
def test_predict_under_jit_matches_parts(params, size):
    image = _image(1, *size)
    predict = jax.jit(lambda p, x, k, a: sgl_jax.predict(p, x, k, alpha=a, pnp_config=PNP))
    out = predict(params, image, K, 0.6)
    coords, conf, kp, pose = _predict_by_parts(params, image, 0.6)
    h, w = size[0] // 8, size[1] // 8
    assert out.conf_map.shape == (h, w, 64) and out.pixels.shape == (h * w, 2)
    assert out.coordinates.shape == (h * w, 3) and out.inlier_mask.shape == (h * w,)
    np.testing.assert_allclose(out.coordinates, np.asarray(coords).reshape(-1, 3), atol=1e-5)
    np.testing.assert_allclose(out.conf_map, conf, atol=1e-5)
    np.testing.assert_array_equal(out.pixels, kp.pixels)
    np.testing.assert_array_equal(out.mask, kp.mask)
    # Pixels are the centres of the refined keypoints inside the cropped image.
    assert float(out.pixels[:, 0].max()) < w * 8 and float(out.pixels[:, 1].max()) < h * 8
    assert bool(out.success) == bool(pose.success)
    np.testing.assert_allclose(out.cam_to_world, pose.cam_to_world, atol=1e-4)


def test_vmap_over_batch(params):
    images = np.stack([_image(seed, 32, 48) for seed in range(3)])
    Ks = np.stack([K] * 3)
    batched = jax.jit(
        jax.vmap(lambda x, k: sgl_jax.predict(params, x, k, alpha=0.7, pnp_config=PNP))
    )(images, Ks)
    assert batched.R.shape == (3, 3, 3) and batched.mask.shape == (3, 24)
    for i in range(3):
        _, conf, kp, pose = _predict_by_parts(params, images[i], 0.7)
        np.testing.assert_allclose(batched.conf_map[i], conf, atol=1e-5)
        np.testing.assert_array_equal(batched.mask[i], kp.mask)
        assert bool(batched.success[i]) == bool(pose.success)


def test_localize_on_batched_forward(params):
    """The batched-eval recipe: one model.apply on a batch, then vmap(localize)."""
    images = jnp.asarray(np.stack([_image(seed, 32, 48) for seed in range(2)]))
    coords, conf = _forward(params, images)
    loc = jax.vmap(lambda c, f: sgl_jax.api.localize(c, f, jnp.asarray(K), 0.7, PNP))
    out = loc(coords, conf)
    single = sgl_jax.predict(params, np.asarray(images[1]), K, alpha=0.7, pnp_config=PNP)
    np.testing.assert_array_equal(out.mask[1], single.mask)
    np.testing.assert_allclose(out.coordinates[1], single.coordinates, atol=1e-5)


@pytest.mark.parametrize(
    "image, K_bad, error, match",
    [
        (np.zeros((32, 48), np.uint8), K, ValueError, "shape \\[H, W, 3\\]"),
        (np.zeros((2, 32, 48, 3), np.uint8), K, ValueError, "shape \\[H, W, 3\\]"),
        (np.zeros((32, 48, 4), np.uint8), K, ValueError, "shape \\[H, W, 3\\]"),
        (np.zeros((32, 48, 3), np.float32), K, TypeError, "uint8"),
        (np.zeros((7, 48, 3), np.uint8), K, ValueError, "smaller than one 8x8 patch"),
        (np.zeros((32, 48, 3), np.uint8), np.eye(3)[:2], ValueError, "\\[3, 3\\]"),
        (np.zeros((32, 48, 3), np.uint8), -K, ValueError, "positive focal"),
        (np.zeros((32, 48, 3), np.uint8), K * np.nan, ValueError, "non-finite"),
        ("image.png", K, TypeError, "must be an array"),
    ],
)
def test_bad_input(params, image, K_bad, error, match):
    with pytest.raises(error, match=match):
        sgl_jax.predict(params, image, K_bad)


def test_bad_alpha(params):
    with pytest.raises(ValueError, match="alpha"):
        sgl_jax.predict(params, np.zeros((32, 48, 3), np.uint8), K, alpha=1.5)


def test_load_round_trip(tmp_path, params):
    from sgl_jax.checkpoint import save_params

    save_params(tmp_path / "params", params)
    loaded = sgl_jax.load(tmp_path)  # a directory holding params/ is accepted too
    assert isinstance(loaded, sgl_jax.SGLParams) and loaded.config == params.config
    np.testing.assert_array_equal(loaded.scene_center, params.scene_center)


def test_localize_recovers_pose_from_exact_maps():
    """Maps built from a known pose: pixel-centre keypoints + PnP must give the pose back."""
    rng = np.random.default_rng(5)
    h, w = 6, 8
    channel = rng.integers(0, 64, (h, w))
    conf = rng.uniform(0.0, 0.2, (h, w, 64)).astype(np.float32)
    np.put_along_axis(conf, channel[..., None], rng.uniform(0.5, 0.9, (h, w, 1)), axis=-1)
    vs, us = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pixels = np.stack([8 * us + channel % 8, 8 * vs + channel // 8], -1) + 0.5
    depth = rng.uniform(2.0, 4.0, (h, w))
    cam = np.concatenate([(pixels - K[:2, 2]) / np.diag(K)[:2], np.ones((h, w, 1))], -1)
    cam *= depth[..., None]
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.2, -0.1, 0.5])
    coords = ((cam - t) @ R).astype(np.float32)  # R^T (x_cam - t)
    out = jax.jit(lambda c, f: sgl_jax.api.localize(c, f, jnp.asarray(K), 0.0))(coords, conf)
    assert bool(out.success) and int(out.num_inliers) == h * w
    np.testing.assert_allclose(out.R, R, atol=1e-4)
    np.testing.assert_allclose(out.t, t, atol=1e-4)
    np.testing.assert_allclose(out.pixels, pixels.reshape(-1, 2))


def test_predict_with_grid_views_is_one_pnp_over_every_views_patches(params):
    """The shifted, edge-padded images through the network, their keypoints moved by the
    shift, the patches past the image dropped, one dynamic threshold over the rest, one host
    PnP: the same pose and correspondences."""
    image, alpha, shifts = _image(2, 32, 48), 0.3, ((0, 0), (4, 4))
    out = jax.jit(
        lambda p, x: sgl_jax.predict(p, x, K, alpha=alpha, pnp_config=PNP, view_shifts=shifts)
    )(params, image)
    points, pixels, scores, inside = [], [], [], []
    for dx, dy in shifts:
        view = np.pad(image[dy:, dx:], ((0, dy), (0, dx), (0, 0)), mode="edge")
        coords, conf = _forward(params, jnp.asarray(view[None]))
        kp = select_keypoints(conf[0], 0.0)
        points.append(np.asarray(coords[0]).reshape(-1, 3))
        pixels.append(np.asarray(kp.pixels) + [dx, dy])
        scores.append(np.asarray(kp.confidence))
        origins = pixels[-1] - np.asarray(kp.offsets) - 0.5  # each patch's top-left pixel
        inside.append(np.all(origins + 8 <= [48, 32], axis=1))
    points, pixels, scores, inside = (np.concatenate(a) for a in (points, pixels, scores, inside))
    assert 0 < inside.sum() < len(inside)
    kept = scores[inside]
    mask = inside & (scores >= alpha * kept.max() + (1 - alpha) * kept.min())
    pose = solve_pnp_ransac_host(points, pixels, mask, K, PNP)
    assert out.pixels.shape == (2 * 4 * 6, 2) and out.conf_map.shape == (4, 6, 64)
    np.testing.assert_allclose(out.coordinates, points, atol=1e-5)
    np.testing.assert_array_equal(out.pixels, pixels)
    np.testing.assert_array_equal(out.mask, mask)
    assert bool(out.success) == bool(pose.success)
    np.testing.assert_allclose(out.cam_to_world, pose.cam_to_world, atol=1e-4)
