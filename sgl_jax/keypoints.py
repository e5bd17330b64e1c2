"""Keypoint refinement and the dynamic threshold (paper Eqs. B_uv, Thresh and Fine_uv).

Owns :class:`Keypoints`, :func:`select_keypoints`, :func:`select_batch` (the one batched
selection: training, evaluation, localization and the tools call it) and :func:`select_alphas`
(the same at several alphas: evaluation's sweep, the diagnosis): from the confidence map
``[h, w, 64]``
of one image, every patch gets its refined 2D position Fine_uv = Coarse_uv + B_uv (B_uv the
argmax channel as an (x, y) offset inside the 8x8 patch, reported as that pixel's *centre*, see
:mod:`sgl_jax.geometry`), its confidence c_uv = max over the 64 channels, and a keep flag
c_uv >= Thresh with Thresh = alpha * max(c) + (1 - alpha) * min(c) over the image. Outputs have
fixed shapes (all ``N = h * w`` patches, row-major, plus a mask) so they jit and vmap.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from sgl_jax import geometry


class Keypoints(NamedTuple):
    """One image's patches, row-major (index ``v * w + u``)."""

    pixels: jax.Array  # [N, 2] float32 (x, y) pixel centre of Fine_uv
    confidence: jax.Array  # [N] float32 c_uv
    mask: jax.Array  # [N] bool, c_uv >= threshold
    offsets: jax.Array  # [N, 2] int32 B_uv as (x, y) in [0, 8)
    threshold: jax.Array  # [] float32


def select_keypoints(conf: jax.Array, alpha: float | jax.Array) -> Keypoints:
    """Keypoints of one confidence map ``conf [h, w, P*P]``; ``alpha`` in [0, 1] (traceable)."""
    chex.assert_rank(conf, 3)
    grid_h, grid_w, channels = conf.shape
    patch = int(round(channels**0.5))
    if patch * patch != channels:
        raise ValueError(f"conf must have P*P channels (64 for 8x8 patches), got {conf.shape}")
    flat = conf.reshape(grid_h * grid_w, channels).astype(jnp.float32)
    best = jnp.argmax(flat, axis=-1)
    confidence = jnp.max(flat, axis=-1)
    offsets = geometry.patch_pixel_offsets(patch)[best].astype(jnp.int32)
    centers = geometry.patch_pixel_centers(grid_h, grid_w, patch).reshape(-1, channels, 2)
    pixels = jnp.take_along_axis(centers, best[:, None, None], axis=1)[:, 0]
    alpha = jnp.asarray(alpha, jnp.float32)
    threshold = alpha * jnp.max(confidence) + (1.0 - alpha) * jnp.min(confidence)
    return Keypoints(
        pixels=pixels,
        confidence=confidence,
        mask=confidence >= threshold,
        offsets=offsets,
        threshold=threshold,
    )


def select_batch(conf: jax.Array, alpha: float | jax.Array) -> Keypoints:
    """:func:`select_keypoints` of every image of ``conf [B, h, w, P*P]`` at one ``alpha``;
    every field gets the leading axis B."""
    chex.assert_rank(conf, 4)
    return jax.vmap(select_keypoints, in_axes=(0, None))(conf, alpha)


def select_alphas(conf: jax.Array, alphas: jax.Array) -> Keypoints:
    """:func:`select_batch` of ``conf [B, h, w, P*P]`` at every alpha of ``alphas [A]`` (the
    alpha sweep: one network output, every threshold); fields get leading axes ``[A, B]``."""
    chex.assert_rank(alphas, 1)
    return jax.vmap(select_batch, in_axes=(None, 0))(conf, alphas)
