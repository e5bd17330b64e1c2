"""Keypoint selection vs a NumPy transcription of the paper's equations; jit and vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import keypoints
from sgl_jax.keypoints import select_keypoints


def _reference(conf: np.ndarray, alpha: float):
    """Loops over patches: B_uv = argmax, Fine = Coarse + B (+0.5 centre), dynamic Thresh."""
    h, w, _ = conf.shape
    pixels, scores, offsets = [], [], []
    for v in range(h):
        for u in range(w):
            k = int(np.argmax(conf[v, u]))
            row, col = divmod(k, 8)
            offsets.append((col, row))
            pixels.append((8 * u + col + 0.5, 8 * v + row + 0.5))
            scores.append(conf[v, u, k])
    scores = np.array(scores)
    thresh = alpha * scores.max() + (1 - alpha) * scores.min()
    return np.array(pixels), scores, scores >= thresh, np.array(offsets), thresh


@pytest.mark.parametrize("alpha", [0.0, 0.5, 0.8, 1.0])
def test_matches_numpy_reference(alpha):
    conf = np.random.default_rng(0).uniform(0, 1, (4, 6, 64)).astype(np.float32)
    kp = jax.jit(select_keypoints)(jnp.asarray(conf), alpha)
    pixels, scores, mask, offsets, thresh = _reference(conf, alpha)
    np.testing.assert_allclose(kp.pixels, pixels)
    np.testing.assert_allclose(kp.confidence, scores)
    np.testing.assert_array_equal(kp.mask, mask)
    np.testing.assert_array_equal(kp.offsets, offsets)
    np.testing.assert_allclose(kp.threshold, thresh, rtol=1e-6)
    assert kp.pixels.dtype == jnp.float32 and kp.offsets.dtype == jnp.int32
    if alpha == 1.0:
        assert int(kp.mask.sum()) == 1  # only the most confident patch survives
    if alpha == 0.0:
        assert bool(kp.mask.all())


def test_known_channel_position():
    conf = np.zeros((2, 3, 64), np.float32)
    conf[1, 2, 8 * 5 + 3] = 0.9  # patch (row 1, col 2), pixel row 5, column 3
    kp = select_keypoints(jnp.asarray(conf), 0.5)
    np.testing.assert_allclose(kp.pixels[1 * 3 + 2], [16 + 3 + 0.5, 8 + 5 + 0.5])
    np.testing.assert_array_equal(kp.offsets[1 * 3 + 2], [3, 5])
    np.testing.assert_array_equal(kp.mask, np.arange(6) == 5)


def test_vmap_over_images_and_alphas():
    conf = np.random.default_rng(1).uniform(0, 1, (3, 2, 4, 64)).astype(np.float32)
    alphas = np.array([0.2, 0.7, 0.9], np.float32)
    kp = jax.jit(jax.vmap(select_keypoints))(jnp.asarray(conf), jnp.asarray(alphas))
    assert kp.pixels.shape == (3, 8, 2) and kp.mask.shape == (3, 8)
    for i in range(3):
        _, scores, mask, _, thresh = _reference(conf[i], float(alphas[i]))
        np.testing.assert_array_equal(kp.mask[i], mask)
        np.testing.assert_allclose(kp.threshold[i], thresh, rtol=1e-6)


def test_rejects_non_square_channels():
    with pytest.raises(ValueError, match="P\\*P channels"):
        select_keypoints(jnp.zeros((2, 2, 60)), 0.5)


def test_select_batch_is_select_keypoints_per_image_and_vmaps_over_alphas():
    conf = np.random.default_rng(3).random((3, 2, 4, 64)).astype(np.float32)
    batch = keypoints.select_batch(conf, 0.5)
    for i in range(3):
        one = keypoints.select_keypoints(conf[i], 0.5)
        for got, want in zip(batch, one, strict=True):
            np.testing.assert_array_equal(got[i], want)
    alphas = jnp.array([0.0, 0.5, 1.0])
    swept = keypoints.select_alphas(conf, alphas)
    assert swept.mask.shape == (3, 3, 8)
    np.testing.assert_array_equal(swept.mask[1], batch.mask)


# ----------------------------------------------------------------------------- grid views

SHIFTS = ((0, 0), (4, 0), (0, 4), (4, 4))


def test_grid_views_are_the_shifted_images_view_major_edge_padded():
    images = np.random.default_rng(3).integers(0, 256, (2, 24, 32, 3), dtype=np.uint8)
    views = np.asarray(jax.jit(keypoints.grid_views, static_argnums=1)(images, SHIFTS))
    assert views.shape == (4 * 2, 24, 32, 3)
    for v, (dx, dy) in enumerate(SHIFTS):
        for b in range(2):
            want = np.pad(images[b, dy:, dx:], ((0, dy), (0, dx), (0, 0)), mode="edge")
            np.testing.assert_array_equal(views[v * 2 + b], want)
    assert keypoints.grid_views(images, keypoints.NO_SHIFT) is images  # the paper's one view


@pytest.mark.parametrize("shifts", [(), ((0, 0), (0, 0)), ((8, 0),), ((0, -1),)])
def test_grid_views_reject_bad_shifts(shifts):
    with pytest.raises(ValueError, match="shifts"):
        keypoints.grid_views(np.zeros((1, 16, 16, 3), np.uint8), shifts)


@pytest.mark.parametrize("alpha", [0.0, 0.6])
def test_selected_views_pool_the_shifted_keypoints_under_one_threshold(alpha):
    """Each view's reference keypoints moved by its shift; a shifted view's last column (dx >
    0) or row (dy > 0) of patches, which reaches past the image, never kept; one threshold
    over the other patches of all views."""
    h, w = 3, 5
    conf = np.random.default_rng(4).uniform(0, 1, (2 * 4, h, w, 64)).astype(np.float32)
    kp = jax.jit(keypoints.select_alphas, static_argnums=2)(
        jnp.asarray(conf), jnp.asarray([alpha]), SHIFTS
    )
    assert kp.pixels.shape == (1, 2, 4 * h * w, 2)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    inside = np.concatenate(
        [((cols < w - (dx > 0)) & (rows < h - (dy > 0))).ravel() for dx, dy in SHIFTS]
    )
    for b in range(2):
        per_view = [_reference(conf[v * 2 + b], alpha) for v in range(4)]
        pixels = np.concatenate([r[0] + shift for r, shift in zip(per_view, SHIFTS, strict=True)])
        scores = np.concatenate([ref[1] for ref in per_view])
        thresh = alpha * scores[inside].max() + (1 - alpha) * scores[inside].min()
        np.testing.assert_allclose(kp.pixels[0, b], pixels)
        np.testing.assert_allclose(kp.confidence[0, b], scores)
        np.testing.assert_array_equal(kp.mask[0, b], inside & (scores >= thresh))
        np.testing.assert_allclose(kp.threshold[0, b], thresh, rtol=1e-6)
        kept = np.asarray(kp.pixels[0, b])[np.asarray(kp.mask[0, b])]
        assert np.all(kept < [8 * w, 8 * h])  # every kept keypoint lies in the image
    coords = np.random.default_rng(5).normal(size=(2 * 4, h, w, 3)).astype(np.float32)
    points = np.asarray(keypoints.view_points(jnp.asarray(coords), 4))
    np.testing.assert_array_equal(points[1], coords[1::2].reshape(-1, 3))  # image 1, views 0-3
