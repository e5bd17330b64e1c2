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
