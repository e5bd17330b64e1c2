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

Test-time grid views (:func:`grid_views`, ``SelectionConfig.view_shifts``): the image is also
run with its patch grid moved by a few pixels, and the patches of every view become one
image's keypoints (``N = V * h * w``, view-major, one dynamic threshold over them all; the
patches a shift pushes past the image are never kept), so one PnP sees every view's
correspondences (docs/DESIGN.md, "Grid views").
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from sgl_jax import geometry

ViewShifts = tuple[tuple[int, int], ...]  # (dx, dy) pixels per grid view
NO_SHIFT: ViewShifts = ((0, 0),)  # the paper's single view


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
    return select_views(conf[None], alpha, jnp.zeros((1, 2), jnp.float32))


def select_views(conf: jax.Array, alpha: float | jax.Array, shifts: jax.Array) -> Keypoints:
    """Keypoints of one image seen as ``V`` grid views: ``conf [V, h, w, P*P]``, view ``v``'s
    patch grid starting at pixel ``shifts[v]`` (x, y) of the image (``shifts [V, 2]``, each in
    ``[0, P)``). Fields are ``[V * h * w, ...]``, view-major. A shifted view's last patch
    column (row) reaches past the image (:func:`grid_views` pads it) and is never kept; the
    threshold is taken over every view's other patches."""
    chex.assert_rank([conf, shifts], [4, 2])
    views, grid_h, grid_w, channels = conf.shape
    chex.assert_shape(shifts, (views, 2))
    patch = int(round(channels**0.5))
    if patch * patch != channels:
        raise ValueError(f"conf must have P*P channels (64 for 8x8 patches), got {conf.shape}")
    flat = conf.reshape(views * grid_h * grid_w, channels).astype(jnp.float32)
    best = jnp.argmax(flat, axis=-1)
    confidence = jnp.max(flat, axis=-1)
    offsets = geometry.patch_pixel_offsets(patch)[best].astype(jnp.int32)
    shifts = jnp.asarray(shifts, jnp.float32)
    centers = geometry.patch_pixel_centers(grid_h, grid_w, patch)[None]
    centers = (centers + shifts[:, None, None, None, :]).reshape(-1, channels, 2)
    pixels = jnp.take_along_axis(centers, best[:, None, None], axis=1)[:, 0]
    rows, cols = jnp.meshgrid(jnp.arange(grid_h), jnp.arange(grid_w), indexing="ij")
    inside = (cols[None] < grid_w - (shifts[:, 0, None, None] > 0)) & (
        rows[None] < grid_h - (shifts[:, 1, None, None] > 0)
    )
    inside = inside.reshape(-1)
    alpha = jnp.asarray(alpha, jnp.float32)
    highest = jnp.max(jnp.where(inside, confidence, -jnp.inf))
    lowest = jnp.min(jnp.where(inside, confidence, jnp.inf))
    threshold = alpha * highest + (1.0 - alpha) * lowest
    return Keypoints(
        pixels=pixels,
        confidence=confidence,
        mask=inside & (confidence >= threshold),
        offsets=offsets,
        threshold=threshold,
    )


def select_batch(conf: jax.Array, alpha: float | jax.Array) -> Keypoints:
    """:func:`select_keypoints` of every image of ``conf [B, h, w, P*P]`` at one ``alpha``;
    every field gets the leading axis B."""
    chex.assert_rank(conf, 4)
    return jax.vmap(select_keypoints, in_axes=(0, None))(conf, alpha)


def select_alphas(conf: jax.Array, alphas: jax.Array, shifts: ViewShifts = NO_SHIFT) -> Keypoints:
    """Keypoints of ``conf [V * B, h, w, P*P]`` (the network's output on :func:`grid_views`
    of ``B`` images; ``V = len(shifts)``, 1 by default) at every alpha of ``alphas [A]`` (the
    alpha sweep: one network output, every threshold); fields get leading axes ``[A, B]`` and
    ``N = V * h * w`` patches per image."""
    chex.assert_rank(alphas, 1)
    by_image = jnp.swapaxes(split_views(conf, len(shifts)), 0, 1)  # [B, V, h, w, C]
    origins = jnp.asarray(shifts, jnp.float32)
    per_image = jax.vmap(select_views, in_axes=(0, None, None))
    return jax.vmap(per_image, in_axes=(None, 0, None))(by_image, alphas, origins)


# ----------------------------------------------------------------------------- grid views


def check_shifts(shifts: ViewShifts, patch_size: int = 8) -> ViewShifts:
    """``shifts`` as a tuple of (dx, dy) int pairs in ``[0, patch_size)``; ValueError if not."""
    shifts = tuple((int(dx), int(dy)) for dx, dy in shifts)
    if not shifts or len(set(shifts)) != len(shifts):
        raise ValueError(f"view shifts must be distinct (dx, dy) pairs, got {shifts}")
    if any(not (0 <= d < patch_size) for shift in shifts for d in shift):
        raise ValueError(f"view shifts must lie in [0, {patch_size}) pixels, got {shifts}")
    return shifts


def grid_views(images: jax.Array, shifts: ViewShifts, patch_size: int = 8) -> jax.Array:
    """The network inputs of :func:`select_alphas`: ``images [B, H, W, 3]`` (H, W multiples of
    ``patch_size``) as ``[V * B, H, W, 3]``, view-major: view ``v`` is every image moved up
    and left by ``shifts[v]`` = (dx, dy) pixels, its bottom/right edge repeated into the gap,
    so that its patch grid starts at pixel (dx, dy) of the image. The default single
    unshifted view is the images themselves."""
    chex.assert_rank(images, 4)
    shifts = check_shifts(shifts, patch_size)
    if shifts == NO_SHIFT:
        return images
    images = jnp.asarray(images)
    views = [
        jnp.pad(images[:, dy:, dx:], ((0, 0), (0, dy), (0, dx), (0, 0)), mode="edge")
        for dx, dy in shifts
    ]
    return jnp.concatenate(views, axis=0)


def split_views(outputs: jax.Array, num_views: int) -> jax.Array:
    """A network output ``[V * B, ...]`` on :func:`grid_views` as ``[V, B, ...]``."""
    return outputs.reshape(num_views, outputs.shape[0] // num_views, *outputs.shape[1:])


def view_points(coords: jax.Array, num_views: int) -> jax.Array:
    """Scene coordinates ``[V * B, h, w, 3]`` as each image's points ``[B, V * h * w, 3]``, in
    the order of :func:`select_alphas`'s patches."""
    by_image = jnp.swapaxes(split_views(coords, num_views), 0, 1)
    return by_image.reshape(by_image.shape[0], -1, 3)
