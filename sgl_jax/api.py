"""The functional public API: ``sgl_jax.init``, ``sgl_jax.predict``, ``sgl_jax.load``.

Owns :class:`Prediction` and the single-image pipeline: validate the input, crop the image at
the bottom/right to a multiple of 8 (K unchanged, so keypoints stay in the original image's
pixel frame), run the network (:func:`sgl_jax.model.apply`), select keypoints
(:func:`sgl_jax.keypoints.select_keypoints`) and solve PnP + RANSAC
(:func:`sgl_jax.pnp.solve_pnp_ransac`). The post-network part is :func:`localize`, which works
on network outputs, so batched evaluation can run ``model.apply`` on a batch and
``jax.vmap(localize)`` on its outputs. ``predict`` and ``localize`` work under ``jax.jit``
(params are a pytree whose architecture is static; ``alpha`` may be traced; ``pnp_config`` is
static) and under ``jax.vmap`` over same-size images.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax import checkpoint, geometry
from sgl_jax.config import ModelConfig, PnPConfig, SelectionConfig
from sgl_jax.keypoints import NO_SHIFT, ViewShifts, check_shifts, grid_views, select_views
from sgl_jax.model import SGLParams, apply, init_params
from sgl_jax.pnp import solve_pnp_ransac


class Prediction(NamedTuple):
    """One image's pose and the correspondences behind it (N = h * w patches, row-major)."""

    R: jax.Array  # [3, 3] world-to-camera rotation
    t: jax.Array  # [3] world-to-camera translation (metres)
    cam_to_world: jax.Array  # [4, 4]
    success: jax.Array  # [] bool; False -> identity pose
    num_inliers: jax.Array  # [] int32
    pixels: jax.Array  # [N, 2] float32 (x, y) pixel centres of Fine_uv
    coordinates: jax.Array  # [N, 3] float32 predicted world coordinates
    confidence: jax.Array  # [N] float32 patch confidence c_uv
    mask: jax.Array  # [N] bool, c_uv >= Thresh (the correspondences given to PnP)
    inlier_mask: jax.Array  # [N] bool PnP inliers
    conf_map: jax.Array  # [h, w, 64] float32 Conf


def init(
    key: jax.Array, config: ModelConfig | None = None, scene_center: jax.Array | None = None
) -> SGLParams:
    """Randomly initialised params for ``config`` (the paper-size net by default)."""
    return init_params(key, config, scene_center)


def load(path: str | os.PathLike) -> SGLParams:
    """Params from a params directory or a training workdir (its newest complete step)."""
    return checkpoint.load_params(checkpoint.find_params_dir(path))


def crop_to_patches(image: jax.Array, patch_size: int = 8) -> jax.Array:
    """``image [H, W, ...]`` cropped at the bottom/right to multiples of ``patch_size``."""
    height, width = image.shape[0], image.shape[1]
    return image[: height - height % patch_size, : width - width % patch_size]


def localize(
    coords: jax.Array,
    conf: jax.Array,
    K: jax.Array,
    alpha: float | jax.Array,
    pnp_config: PnPConfig | None = None,
    view_shifts: ViewShifts = NO_SHIFT,
) -> Prediction:
    """Keypoint selection + PnP on one image's network outputs.

    ``coords [h, w, 3]`` world metres, ``conf [h, w, 64]``, ``K [3, 3]``; jit/vmap-able. With
    ``V`` test-time grid views (``view_shifts``, :func:`sgl_jax.keypoints.grid_views`) the
    outputs are ``[V, h, w, ...]`` and the patches of every view go to one PnP.
    """
    view_shifts = check_shifts(view_shifts)
    if coords.ndim == 3:
        coords, conf = coords[None], conf[None]
    chex.assert_rank([coords, conf, K], [4, 4, 2])
    views, grid_h, grid_w = conf.shape[:3]
    chex.assert_shape(coords, (len(view_shifts), grid_h, grid_w, 3))
    keypoints = select_views(conf, alpha, jnp.asarray(view_shifts, jnp.float32))
    points = coords.reshape(views * grid_h * grid_w, 3)
    pose = solve_pnp_ransac(points, keypoints.pixels, keypoints.mask, K, pnp_config)
    return Prediction(
        R=pose.R,
        t=pose.t,
        cam_to_world=pose.cam_to_world,
        success=pose.success,
        num_inliers=pose.num_inliers,
        pixels=keypoints.pixels,
        coordinates=points,
        confidence=keypoints.confidence,
        mask=keypoints.mask,
        inlier_mask=pose.inlier_mask,
        conf_map=conf[0],
    )


def _validate(image, K, alpha, patch_size: int) -> None:
    if not hasattr(image, "shape") or not hasattr(image, "dtype"):
        raise TypeError(f"image must be an array [H, W, 3] uint8, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must have shape [H, W, 3] (one RGB image), got {image.shape}")
    if image.dtype != jnp.uint8:
        raise TypeError(f"image must be uint8 RGB in [0, 255], got dtype {image.dtype}")
    if image.shape[0] < patch_size or image.shape[1] < patch_size:
        raise ValueError(
            f"image {image.shape[0]}x{image.shape[1]} is smaller than one "
            f"{patch_size}x{patch_size} patch"
        )
    if not hasattr(K, "shape") or tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be a [3, 3] intrinsics matrix, got shape {np.shape(K)}")
    if not isinstance(K, jax.core.Tracer):
        geometry.validate_intrinsics(np.asarray(K))
    if not isinstance(alpha, jax.core.Tracer) and not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {float(alpha)}")


def predict(
    params: SGLParams,
    image: jax.Array,
    K: jax.Array,
    *,
    alpha: float | jax.Array | None = None,
    pnp_config: PnPConfig | None = None,
    view_shifts: ViewShifts = NO_SHIFT,
) -> Prediction:
    """Camera pose of ``image [H, W, 3]`` uint8 RGB (any size >= 8x8) with intrinsics K [3, 3].

    ``alpha``: confidence ratio of the dynamic threshold (default ``SelectionConfig().alpha``).
    ``view_shifts``: test-time grid views (``SelectionConfig.view_shifts``; default the
    paper's single view), each view's patches pooled into the one PnP.
    Raises ``TypeError`` / ``ValueError`` for a non-uint8 image, a wrong rank, an image smaller
    than one patch, or K not a valid 3x3 pinhole matrix (checked when K is concrete).
    """
    alpha = SelectionConfig().alpha if alpha is None else alpha
    if isinstance(image, (list, tuple)):
        image = np.asarray(image)
    if isinstance(K, (list, tuple)):
        K = np.asarray(K, np.float64)
    patch = params.config.patch_size
    _validate(image, K, alpha, patch)
    view_shifts = check_shifts(view_shifts, patch)
    views = grid_views(crop_to_patches(jnp.asarray(image), patch)[None], view_shifts, patch)
    coords, conf = apply(params, views)
    K = jnp.asarray(K, jnp.float32)
    return localize(coords, conf, K, alpha, pnp_config, view_shifts)
