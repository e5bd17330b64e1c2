"""The paper's train-time pixel-wise adjustment of a bundle's match table (traced, jit/vmap-able).

Owns :func:`filter_tracks`, the one piece of the BA trainer's match handling that runs inside
the jitted stage-2 step: it takes the fixed-shape tables of :mod:`sgl_jax.bundles` (built on the
host) and SGL's current keypoints, and returns the observations L_BA uses. Pure ``jax.numpy``;
nothing here reads files or calls OpenCV.
"""

from __future__ import annotations

import chex
import jax.numpy as jnp


def filter_tracks(
    track_patch: jnp.ndarray,
    track_pixels: jnp.ndarray,
    track_mask: jnp.ndarray,
    keypoint_mask: jnp.ndarray,
    keypoint_pixels: jnp.ndarray,
    snap: bool = True,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The paper's pixel-wise adjustment of a bundle's match table, at train time (jit-able).

    track_patch [T, n] int32, track_pixels [T, n, 2] float32, track_mask [T, n] bool (one
    bundle, :func:`sgl_jax.bundles.bundle_tracks`); keypoint_mask [n, h*w] bool (SGL's
    c_uv >= Thresh) and keypoint_pixels [n, h*w, 2] float32 (SGL's Fine_uv) of the bundle's
    images.

    An observation whose patch is below the confidence threshold is dropped, and a track left
    with fewer than two observations is dropped whole (no match remains). With ``snap`` (the
    paper's pixel-wise match) a kept observation sits at SGL's keypoint pixel of its patch;
    without, at the SIFT pixel (patch-wise match). Returns pixels [T, n, 2], mask [T, n].
    """
    num_tracks, n = track_patch.shape
    chex.assert_shape(track_pixels, (num_tracks, n, 2))
    chex.assert_shape(track_mask, (num_tracks, n))
    chex.assert_shape(keypoint_mask, (n, None))
    chex.assert_shape(keypoint_pixels, (n, keypoint_mask.shape[1], 2))
    slots = jnp.arange(n)[None, :]
    mask = track_mask & keypoint_mask[slots, track_patch]
    mask = mask & (jnp.sum(mask, axis=1, keepdims=True) >= 2)
    pixels = keypoint_pixels[slots, track_patch] if snap else track_pixels
    return jnp.where(mask[..., None], pixels, 0.0).astype(jnp.float32), mask
