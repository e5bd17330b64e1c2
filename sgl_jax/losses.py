"""Training losses: stage 1 (scene coordinates and confidence) and stage 2 (L_angle, L_trans,
L_BA, L_all of the paper's section "Bundle Adjustment Training").

Every function is pure, jit- and vmap-able and works on fixed shapes with masks. Per-image
functions take one image's arrays; :func:`stage1_loss` vmaps them over a batch and averages
over images. Interpretations of the paper are listed in ``docs/DESIGN.md``.

Shapes (one image, ``h = H / 8``, ``w = W / 8``): ``coords [h, w, 3]`` predicted world point per
patch, ``conf [h, w, 64]`` per-pixel confidence, ``coords_gt [h, w, 64, 3]`` and
``valid [h, w, 64]`` depth targets, ``K [3, 3]``, ``cam_to_world [4, 4]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import chex
import jax
import jax.numpy as jnp

from sgl_jax import geometry
from sgl_jax.config import PAPER_PATCH_SIZE, LossConfig

Array = jax.Array
DEFAULT_CONFIG = LossConfig()


# ----------------------------------------------------------------------------- robust helpers


def safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm over ``axis`` whose gradient is 0 (not NaN) at the zero vector."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def soft_clamp(err: Array, clamp: float) -> Array:
    """``err`` below ``clamp``, ``sqrt(clamp * err)`` above (DSAC*'s robust tail).

    Continuous at ``clamp`` and still growing, so far-off predictions keep a (shrinking)
    gradient instead of none as with a hard clamp.
    """
    return jnp.where(err <= clamp, err, jnp.sqrt(clamp * jnp.maximum(err, clamp)))


def masked_mean(values: Array, mask: Array) -> Array:
    """Mean of ``values`` where ``mask``; 0 when the mask is empty."""
    mask = mask.astype(values.dtype)
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def masked_median(values: Array, mask: Array) -> Array:
    """Lower median of ``values`` where ``mask``; 0 if the mask is empty.

    Fixed shape: masked-out entries are sorted to the end rather than removed.
    """
    flat = jnp.where(mask, values, jnp.inf).ravel()
    count = jnp.sum(mask)
    middle = jnp.sort(flat)[jnp.maximum(count - 1, 0) // 2]
    return jnp.where(count > 0, middle, 0.0)


def _take_channel(values: Array, index: Array) -> Array:
    """``values[..., index]`` for ``values [h, w, C]`` and ``index [h, w]``."""
    return jnp.take_along_axis(values, index[..., None], axis=-1)[..., 0]


# ----------------------------------------------------------------------------- per-patch errors


def nearest_target_error(coords: Array, coords_gt: Array, valid: Array) -> tuple[Array, Array]:
    """Distance (m) from each patch's point to the nearest valid target of its patch.

    Args:
        coords: [h, w, 3] predicted world points.
        coords_gt: [h, w, 64, 3] target world point of every pixel.
        valid: [h, w, 64] bool, pixels with a target.
    Returns:
        err [h, w] (differentiable w.r.t. ``coords``; the choice of target is constant) and
        has_target [h, w] bool (patches with at least one valid pixel).
    """
    coords = jnp.asarray(coords)
    chex.assert_rank([coords, coords_gt, valid], [3, 4, 3])
    # Invalid targets may hold anything (NaN included); zero them so no NaN reaches a gradient.
    targets = jnp.where(valid[..., None], coords_gt, 0.0)
    dist = safe_norm(coords[:, :, None, :] - targets)
    choice = jnp.argmin(jnp.where(valid, jax.lax.stop_gradient(dist), jnp.inf), axis=-1)
    return _take_channel(dist, choice), jnp.any(valid, axis=-1)


# The 8x8 patch has no centre pixel; channel 36 (row 4, column 4) is the pixel just below and
# right of the patch centre, the one whose centre is 0.71 px from it.
CENTRE_CHANNEL = (PAPER_PATCH_SIZE // 2) * PAPER_PATCH_SIZE + PAPER_PATCH_SIZE // 2


def anchor_channels(rule: str, conf: Array) -> Array | None:
    """The pixel (channel index ``[h, w]`` int32) each patch's point is trained to stand for.

    ``rule``: ``"nearest"`` (no anchor: :func:`nearest_target_error`'s choice, returns None),
    ``"centre"`` (channel :data:`CENTRE_CHANNEL`, DSAC*'s patch-centre target) or
    ``"confidence"`` (the confidence's argmax B_uv, under stop-gradient: the point is trained
    to be the scene point at Fine_uv). ``conf [h, w, 64]``.
    """
    if rule == "nearest":
        return None
    if rule == "centre":
        return jnp.full(conf.shape[:2], CENTRE_CHANNEL, jnp.int32)
    if rule == "confidence":
        return jnp.argmax(jax.lax.stop_gradient(conf), axis=-1).astype(jnp.int32)
    raise ValueError(f"coord_target must be 'nearest', 'centre' or 'confidence', got {rule!r}")


def anchored_target_error(
    coords: Array, coords_gt: Array, valid: Array, anchor: Array
) -> tuple[Array, Array, Array]:
    """Distance (m) from each patch's point to the target of its anchor pixel.

    Where the anchor pixel has no target (a depth hole), the valid pixel of the patch nearest
    to it in the image stands in (ties: lowest channel).

    Args:
        coords: [h, w, 3]; coords_gt: [h, w, 64, 3]; valid: [h, w, 64] bool (as in
            :func:`nearest_target_error`); anchor: [h, w] int channel of each patch.
    Returns:
        err [h, w] (differentiable w.r.t. ``coords``), has_target [h, w] bool and the channel
        [h, w] int32 whose target was used.
    """
    coords = jnp.asarray(coords)
    chex.assert_rank([coords, coords_gt, valid, anchor], [3, 4, 3, 2])
    offsets = geometry.patch_pixel_offsets(PAPER_PATCH_SIZE).astype(coords.dtype)  # [64, 2]
    pixel_gap = jnp.sum(jnp.square(offsets - offsets[anchor][..., None, :]), axis=-1)
    channel = jnp.argmin(jnp.where(valid, pixel_gap, jnp.inf), axis=-1).astype(jnp.int32)
    targets = jnp.where(valid[..., None], coords_gt, 0.0)
    target = jnp.take_along_axis(targets, channel[..., None, None], axis=-2)[..., 0, :]
    return safe_norm(coords - target), jnp.any(valid, axis=-1), channel


def patch_reprojection_errors(coords: Array, K: Array, cam_to_world: Array) -> tuple[Array, Array]:
    """Reprojection errors (px) of each patch's point to each of its 64 pixel centres.

    Args:
        coords: [h, w, 3] predicted world points.
        K: [3, 3] intrinsics; cam_to_world: [4, 4] ground-truth pose.
    Returns:
        errors [h, w, 64] (channel k = pixel (row k // 8, col k % 8) of the patch) and the
        camera-frame points [h, w, 3] under the ground-truth pose.
    """
    coords = jnp.asarray(coords)
    chex.assert_shape(K, (3, 3))
    chex.assert_shape(cam_to_world, (4, 4))
    R, t = geometry.world_to_cam_from_matrix(jnp.asarray(cam_to_world, coords.dtype))
    points_cam = geometry.transform(R, t, coords)
    pixels = geometry.project(K, points_cam)
    h, w = coords.shape[:2]
    centers = geometry.patch_pixel_centers(h, w, PAPER_PATCH_SIZE).astype(coords.dtype)
    return safe_norm(pixels[:, :, None, :] - centers), points_cam


# ----------------------------------------------------------------------------- stage-1 terms


def softmin_target_loss(
    coords: Array, coords_gt: Array, valid: Array, temperature_m: float, clamp_m: float
) -> Array:
    """Per-patch loss [h, w]: soft-clamped distances to the patch's valid targets, averaged
    with constant weights softmax(-d_k / temperature_m) (a soft-min; shapes as in
    :func:`nearest_target_error`). Patches without a target give 0."""
    targets = jnp.where(valid[..., None], coords_gt, 0.0)
    dist = safe_norm(coords[:, :, None, :] - targets)
    logits = jnp.where(valid, -jax.lax.stop_gradient(dist) / temperature_m, -jnp.inf)
    weights = jax.nn.softmax(jnp.where(jnp.any(valid, -1, keepdims=True), logits, 0.0), axis=-1)
    return jnp.sum(jnp.where(valid, weights * soft_clamp(dist, clamp_m), 0.0), axis=-1)


def _coordinate_terms(coords, coords_gt, valid, config: LossConfig, anchor=None):
    if anchor is not None:
        err, has_target, _ = anchored_target_error(coords, coords_gt, valid, anchor)
        per_patch = soft_clamp(err, config.coord_clamp_m)
        return masked_mean(per_patch, has_target), err, has_target
    err, has_target = nearest_target_error(coords, coords_gt, valid)
    if config.coord_softmin_m > 0:
        per_patch = softmin_target_loss(
            coords, coords_gt, valid, config.coord_softmin_m, config.coord_clamp_m
        )
    else:
        per_patch = soft_clamp(err, config.coord_clamp_m)
    return masked_mean(per_patch, has_target), err, has_target


def _dsac_reprojection_cost(points_cam, err_px, fallback_pixels, K, config: LossConfig):
    """DSAC*'s per-point depth-free cost and validity (shapes ``[...]``): the soft-clamped
    reprojection error ``err_px`` where the camera-frame point ``points_cam [..., 3]`` is
    valid, else the L1 distance (m) to the point at target_depth_m on the ray through
    ``fallback_pixels [..., 2]``."""
    depth = points_cam[..., 2]
    ok = (
        (depth >= config.min_depth_m)
        & (depth <= config.max_depth_m)
        & (err_px < config.repro_clamp_px)
    )
    fallback = geometry.backproject(
        jnp.asarray(K, points_cam.dtype),
        fallback_pixels,
        jnp.full(fallback_pixels.shape[:-1], config.target_depth_m, points_cam.dtype),
    )
    pull = jnp.sum(jnp.abs(points_cam - fallback), axis=-1)
    return jnp.where(ok, soft_clamp(err_px, config.repro_soft_clamp_px), pull), ok


def _sparse_mix(err, has_target, repro_cost, config: LossConfig):
    """Mean of ``sparse_weight`` x the soft-clamped point distance ``err`` where a target
    exists (and, with ``sparse_switch_m``, is still farther than it), else ``repro_cost``."""
    use_point = has_target
    if config.sparse_switch_m > 0:
        use_point = has_target & (jax.lax.stop_gradient(err) > config.sparse_switch_m)
    point_cost = config.sparse_weight * soft_clamp(err, config.coord_clamp_m)
    return jnp.mean(jnp.where(use_point, point_cost, repro_cost))


def _reprojection_terms(coords, K, cam_to_world, config: LossConfig, anchor=None):
    coords = jnp.asarray(coords)
    errors, points_cam = patch_reprojection_errors(coords, K, cam_to_world)
    nearest = _take_channel(errors, jnp.argmin(jax.lax.stop_gradient(errors), axis=-1))
    # With an anchor the point must reproject onto its anchor pixel, not anywhere in the patch.
    target_err = nearest if anchor is None else _take_channel(errors, anchor)
    h, w = coords.shape[:2]
    half = PAPER_PATCH_SIZE / 2.0
    centre = (geometry.patch_origins(h, w, PAPER_PATCH_SIZE) + half).astype(coords.dtype)
    per_patch, ok = _dsac_reprojection_cost(points_cam, target_err, centre, K, config)
    return jnp.mean(per_patch), errors, nearest, ok, per_patch


def sparse_coordinate_terms(
    coords: Array,
    coords_gt: Array,
    valid: Array,
    repro_per_patch: Array,
    config: LossConfig = DEFAULT_CONFIG,
) -> tuple[Array, Array, Array]:
    """Mixed supervision of a depth-free image whose targets are its SfM points (issue 16).

    A patch holding an observation (``valid``, the pipeline's sparse targets) pays
    ``sparse_weight`` x the soft-clamped distance (m) to its nearest point; every other patch
    keeps its reprojection cost ``repro_per_patch`` [h, w] (px, :func:`reprojection_loss`'s
    per-patch term). With ``sparse_switch_m > 0`` (DSAC*'s rule) a patch already within that
    distance of its point pays the reprojection cost instead. Shapes as in
    :func:`nearest_target_error`.

    Returns:
        (loss [] mean over all patches, err [h, w] distance to the nearest point, has_target
        [h, w] bool).
    """
    chex.assert_equal_shape_prefix([coords, coords_gt, valid, repro_per_patch], 2)
    err, has_target = nearest_target_error(coords, coords_gt, valid)
    return _sparse_mix(err, has_target, repro_per_patch, config), err, has_target


def _confidence_terms(conf, errors, config: LossConfig, point_err=None, point_known=None):
    """BCE of ``conf [h, w, 64]`` against exp(-(r_k / sigma_px)^2), ``errors`` = r_k. With
    ``confidence_sigma_m`` > 0 the target also carries exp(-(d / sigma_m)^2) of the point's
    3D error d (m): ``point_err`` ``[h, w]`` (one per patch, broadcast over its pixels) or
    ``[h, w, 64]``, used where ``point_known`` (same shape, bool)."""
    target = jnp.exp(-jnp.square(jax.lax.stop_gradient(errors) / config.sigma_px))
    if config.confidence_sigma_m > 0:
        agreement = jnp.exp(
            -jnp.square(jax.lax.stop_gradient(point_err) / config.confidence_sigma_m)
        )
        agreement = jnp.where(point_known, agreement, 1.0)
        target = target * (agreement[..., None] if agreement.ndim == 2 else agreement)
    eps = config.confidence_eps
    # Straight-through clip: the value is clipped for the logs, the gradient still reaches
    # conf at 0 (where the model's BReLU-1 sits) instead of being cut by the clip.
    prob = conf + jax.lax.stop_gradient(jnp.clip(conf, eps, 1.0 - eps) - conf)
    bce = -(target * jnp.log(prob) + (1.0 - target) * jnp.log1p(-prob))
    return jnp.mean(bce)


def coordinate_loss(
    coords: Array, coords_gt: Array, valid: Array, config: LossConfig = DEFAULT_CONFIG
) -> Array:
    """Depth-supervised loss []: mean over patches with a target of the soft-clamped distance
    (m) to the nearest valid target pixel of the patch. Shapes as in the module docstring."""
    return _coordinate_terms(coords, coords_gt, valid, config)[0]


def reprojection_loss(
    coords: Array, K: Array, cam_to_world: Array, config: LossConfig = DEFAULT_CONFIG
) -> Array:
    """Depth-free loss [] (DSAC*-style), mean over all patches.

    A patch's point is *valid* when its ground-truth-camera depth lies in
    [min_depth_m, max_depth_m] and its reprojection error to the nearest pixel centre of its
    patch is below repro_clamp_px; valid points pay the soft-clamped error (px), invalid ones
    the L1 distance (m, camera frame) to the point at target_depth_m on the patch-centre ray.
    """
    return _reprojection_terms(coords, K, cam_to_world, config)[0]


def confidence_loss(
    coords: Array, conf: Array, K: Array, cam_to_world: Array, config: LossConfig = DEFAULT_CONFIG
) -> Array:
    """Binary cross-entropy [] of ``conf [h, w, 64]`` against exp(-(r_k / sigma_px)^2), r_k the
    reprojection error (px, constant) of the patch's point to its pixel k; mean over patches
    and channels (unweighted; :func:`stage1_loss` applies confidence_weight)."""
    chex.assert_equal_shape_prefix([coords, conf], 2)
    chex.assert_axis_dimension(conf, 2, PAPER_PATCH_SIZE * PAPER_PATCH_SIZE)
    errors, _ = patch_reprojection_errors(coords, K, cam_to_world)
    return _confidence_terms(conf, errors, config)


def depth_repro_weight_at(config: LossConfig, step: Array | int, stage1_steps: int) -> Array:
    """The weight [] of the reprojection term of frames with depth at global ``step``:
    ``depth_repro_weight``, then (with ``depth_repro_weight_late``) a linear ramp to that
    between the fractions ``depth_repro_ramp`` of ``stage1_steps``, held after it (stage 2)."""
    early = jnp.float32(config.depth_repro_weight)
    if config.depth_repro_weight_late is None:
        return early
    start, end = (fraction * stage1_steps for fraction in config.depth_repro_ramp)
    step = jnp.asarray(step, jnp.float32)
    if end > start:
        progress = jnp.clip((step - start) / (end - start), 0.0, 1.0)
    else:  # a switch at start
        progress = (step >= start).astype(jnp.float32)
    return early + (config.depth_repro_weight_late - early) * progress


def _stage1_image(
    coords, conf, coords_gt, valid, K, cam_to_world, has_depth, config, depth_repro_weight
):
    anchor = anchor_channels(config.coord_target, conf)
    coord_loss, coord_err, has_target = _coordinate_terms(coords, coords_gt, valid, config, anchor)
    repro_loss, errors, nearest, repro_ok, repro_patch = _reprojection_terms(
        coords, K, cam_to_world, config, anchor
    )
    use_depth = jnp.logical_and(has_depth, config.use_depth)
    conf_loss = _confidence_terms(conf, errors, config, coord_err, has_target & use_depth)
    keypoint_err = _take_channel(errors, jnp.argmax(conf, axis=-1))
    depth_free_loss = repro_loss
    if config.sparse_targets:  # frames without depth learn from their SfM points (issue 16)
        depth_free_loss, _, _ = sparse_coordinate_terms(
            coords, coords_gt, valid, repro_patch, config
        )
    depth_loss = coord_loss + depth_repro_weight * repro_loss
    scene_loss = jnp.where(use_depth, depth_loss, depth_free_loss)
    return {
        "loss": scene_loss + config.confidence_weight * conf_loss,
        "coord_loss": coord_loss,
        "repro_loss": repro_loss,
        "conf_loss": conf_loss,
        "use_depth": use_depth,
        "coord_err": coord_err
        if anchor is None
        else nearest_target_error(coords, coords_gt, valid)[0],
        "coord_target_err": coord_err,
        "coord_mask": jnp.logical_and(has_target, has_depth | config.sparse_targets),
        "repro_inlier": nearest < config.metric_inlier_px,
        "repro_valid": repro_ok,
        "keypoint_px": keypoint_err,
        "keypoint_gap_px": keypoint_err - nearest,
    }


def _pixel_point_terms(points, coords_gt, valid, K, cam_to_world, config: LossConfig):
    """Per-pixel losses of pixel points ``[h, w, 64, 3]``: each point is trained as the scene
    point of its own pixel (depth), to reproject onto it (depth-free) and rates it (conf)."""
    targets = jnp.where(valid[..., None], coords_gt, 0.0)
    err = safe_norm(points - targets)  # [h, w, 64]
    coord_loss = masked_mean(soft_clamp(err, config.coord_clamp_m), valid)
    R, t = geometry.world_to_cam_from_matrix(jnp.asarray(cam_to_world, points.dtype))
    points_cam = geometry.transform(R, t, points)
    h, w = points.shape[:2]
    centers = geometry.patch_pixel_centers(h, w, PAPER_PATCH_SIZE).astype(points.dtype)
    own_pixel_err = safe_norm(geometry.project(K, points_cam) - centers)  # [h, w, 64]
    repro_pixel, _ = _dsac_reprojection_cost(points_cam, own_pixel_err, centers, K, config)
    depth_free = jnp.mean(repro_pixel)
    if config.sparse_targets:  # SfM observations are targets of the pixel they fall on
        depth_free = _sparse_mix(err, valid, repro_pixel, config)
    return coord_loss, jnp.mean(repro_pixel), depth_free, own_pixel_err, err


def _stage1_pixel_image(
    points, conf, coords_gt, valid, K, cam_to_world, has_depth, config, depth_repro_weight
):
    """:func:`_stage1_image` for pixel points ``[h, w, 64, 3]``: the metrics are those of the
    point at Fine_uv, the losses cover every pixel's point (without the depth frames'
    reprojection term: each pixel's point has its own pixel already)."""
    choice = jnp.argmax(jax.lax.stop_gradient(conf), axis=-1)
    chosen = jnp.take_along_axis(points, choice[..., None, None], axis=-2)[..., 0, :]
    terms = _stage1_image(
        chosen, conf, coords_gt, valid, K, cam_to_world, has_depth, config, depth_repro_weight
    )
    coord_loss, repro_loss, depth_free, own_pixel_err, point_err = _pixel_point_terms(
        points, coords_gt, valid, K, cam_to_world, config
    )
    conf_loss = _confidence_terms(
        conf, own_pixel_err, config, point_err, valid & terms["use_depth"]
    )
    scene_loss = jnp.where(terms["use_depth"], coord_loss, depth_free)
    return {
        **terms,
        "loss": scene_loss + config.confidence_weight * conf_loss,
        "coord_loss": coord_loss,
        "repro_loss": repro_loss,
        "conf_loss": conf_loss,
    }


def stage1_loss(
    pred: Any,
    batch: Mapping[str, Array],
    config: LossConfig = DEFAULT_CONFIG,
    depth_repro_weight: Array | float | None = None,
) -> tuple[Array, dict[str, Array]]:
    """The stage-1 training loss and logging metrics of a batch.

    Args:
        pred: ``(coords, conf [B, h, w, 64])`` with coords ``[B, h, w, 3]`` as returned by
            ``model.apply``, or all points ``[B, h, w, P, 3]`` as ``model.apply_pixel_points``
            returns them (P = 1: the same as ``[B, h, w, 3]``; P = 64: pixel points, each
            trained for its own pixel); a mapping with keys "coords" and "conf" works too.
        batch: the pipeline's dict with its targets (``targets.batch_targets``); uses "K"
            [B, 3, 3], "cam_to_world" [B, 4, 4], "coords" [B, h, w, 64, 3], "valid"
            [B, h, w, 64], "has_depth" [B] bool.
        config: the LossConfig.
        depth_repro_weight: the weight [] of the reprojection term of frames with depth (a
            traced value works: training passes :func:`depth_repro_weight_at` of its step);
            None: ``config.depth_repro_weight``.
    Returns:
        (loss [], metrics): per image the coordinate loss (+ depth_repro_weight x the
        reprojection loss) where it has depth (and config.use_depth), else the reprojection
        loss, plus confidence_weight x the confidence
        loss; mean over images. Metrics (scalars): loss, coord_loss / repro_loss (means over
        the images that use them), conf_loss, coord_err_cm_mean / coord_err_cm_median (over
        patches with a depth target), repro_inlier_frac (patches whose point reprojects within
        metric_inlier_px of its patch), repro_valid_frac (DSAC* validity), depth_frac,
        keypoint_px_median (reprojection error, px, of each point to the pixel its confidence
        argmax picks) and keypoint_gap_px_median (that minus the error to its nearest pixel),
        both lower medians over the metric_inlier_px patches.
    """
    if isinstance(pred, Mapping):
        coords, conf = pred["coords"], pred["conf"]
    else:
        coords, conf = pred
    image_terms = _stage1_image
    if coords.ndim == 5 and coords.shape[-2] == 1:
        coords = coords[..., 0, :]
    elif coords.ndim == 5:
        chex.assert_axis_dimension(coords, 3, PAPER_PATCH_SIZE * PAPER_PATCH_SIZE)
        image_terms = _stage1_pixel_image
    chex.assert_rank(conf, 4)
    chex.assert_equal_shape_prefix([coords, conf, batch["coords"], batch["valid"]], 3)
    chex.assert_shape(batch["K"], (coords.shape[0], 3, 3))
    chex.assert_shape(batch["cam_to_world"], (coords.shape[0], 4, 4))
    dtype = coords.dtype
    if depth_repro_weight is None:
        depth_repro_weight = config.depth_repro_weight
    depth_repro_weight = jnp.asarray(depth_repro_weight, dtype)
    terms = jax.vmap(lambda *a: image_terms(*a, config, depth_repro_weight))(
        coords,
        conf,
        jnp.asarray(batch["coords"], dtype),
        jnp.asarray(batch["valid"], bool),
        jnp.asarray(batch["K"], dtype),
        jnp.asarray(batch["cam_to_world"], dtype),
        jnp.asarray(batch["has_depth"], bool),
    )
    loss = jnp.mean(terms["loss"])
    use_depth = terms["use_depth"]
    metrics = {
        "loss": loss,
        "coord_loss": masked_mean(terms["coord_loss"], use_depth),
        "repro_loss": masked_mean(terms["repro_loss"], ~use_depth),
        "conf_loss": jnp.mean(terms["conf_loss"]),
        "coord_err_cm_mean": 100.0 * masked_mean(terms["coord_err"], terms["coord_mask"]),
        "coord_err_cm_median": 100.0 * masked_median(terms["coord_err"], terms["coord_mask"]),
        "coord_target_cm_median": 100.0
        * masked_median(terms["coord_target_err"], terms["coord_mask"]),
        "repro_inlier_frac": jnp.mean(terms["repro_inlier"].astype(dtype)),
        "repro_valid_frac": jnp.mean(terms["repro_valid"].astype(dtype)),
        "depth_frac": jnp.mean(use_depth.astype(dtype)),
        "keypoint_px_median": masked_median(terms["keypoint_px"], terms["repro_inlier"]),
        "keypoint_gap_px_median": masked_median(terms["keypoint_gap_px"], terms["repro_inlier"]),
    }
    return loss, metrics


# ----------------------------------------------------------------------------- stage-2 terms


def angle_loss(R_gt: Array, R: Array) -> Array:
    """L_angle [] = arccos((trace(R_gt^T R) - 1) / 2) / pi, in [0, 1]; R_gt, R [3, 3].

    Evaluated through ``geometry.rotation_angle`` (an atan2 form), whose gradient stays finite
    at zero error where arccos' does not.
    """
    chex.assert_shape([R_gt, R], (3, 3))
    return geometry.rotation_angle(R_gt, R) / jnp.pi


def translation_loss(t_gt: Array, t: Array) -> Array:
    """L_trans [] = ||t_gt - t||_2 (metres) of world-to-camera translations t_gt, t [3]."""
    chex.assert_shape([t_gt, t], (3,))
    return safe_norm(t_gt - t)


def bundle_adjustment_terms(
    coords: Array,
    R: Array,
    t: Array,
    K: Array,
    tracks: Array,
    track_pixels: Array,
    track_mask: Array,
    config: LossConfig = DEFAULT_CONFIG,
    pose_mask: Array | None = None,
) -> dict[str, Array]:
    """The three parts of L_BA for one bundle of n images, each a masked mean.

    Args:
        coords: [n, h, w, 3] predicted world points of the bundle's images.
        R, t: [n, 3, 3], [n, 3] world-to-camera SGL poses (differentiable).
        K: [n, 3, 3] intrinsics.
        tracks: [T, n] int32 row-major patch index (v * w + u) of track T's observation in
            image i; entries outside [0, h * w) count as absent.
        track_pixels: [T, n, 2] the matched pixel centres (x, y).
        track_mask: [T, n] bool, observation present (and its patch above the threshold).
        config: LossConfig (repro_soft_clamp_px, coord_clamp_m, min_depth_m).
        pose_mask: [n] bool, images whose pose is usable (e.g. PnP success); default all.
    Returns:
        {"own": mean soft-clamped px error ||p_i - pi(K_i (R_i y_i + t_i))|| over observations,
         "cross": the same for the track's points y_j of the other images j != i projected into
         image i at p_i, over (i, j) pairs, "consistency": mean soft-clamped
         ||mean_j y_j - y_i|| (m) over observations of tracks seen at least twice,
         "observations": number of observations used by "own"}.
        A projection counts only where the point's depth in camera i is >= min_depth_m.
    """
    n, h, w = coords.shape[:3]
    chex.assert_shape(coords, (n, h, w, 3))
    chex.assert_shape(R, (n, 3, 3))
    chex.assert_shape([t], (n, 3))
    chex.assert_shape(K, (n, 3, 3))
    chex.assert_rank([tracks, track_pixels, track_mask], [2, 3, 2])
    chex.assert_equal_shape([tracks, track_mask])
    chex.assert_axis_dimension(tracks, 1, n)
    chex.assert_shape(track_pixels, (*tracks.shape, 2))
    dtype = coords.dtype
    in_range = (tracks >= 0) & (tracks < h * w)
    observed = jnp.asarray(track_mask, bool) & in_range
    if pose_mask is not None:
        chex.assert_shape(pose_mask, (n,))
        posed = jnp.asarray(pose_mask, bool)
    else:
        posed = jnp.ones((n,), bool)
    index = jnp.where(in_range, tracks, 0)
    points = coords.reshape(n, h * w, 3)[jnp.arange(n)[None, :], index]  # [T, n, 3]
    images = jnp.arange(n)

    def into_image(R_i, t_i, K_i, pixels_i, observed_i, posed_i, i):
        cam = geometry.transform(R_i, t_i, points)  # every track point of every image, [T, n, 3]
        err = safe_norm(geometry.project(K_i, cam) - pixels_i[:, None, :])
        cost = soft_clamp(err, config.repro_soft_clamp_px)
        usable = observed_i[:, None] & observed & (cam[..., 2] >= config.min_depth_m) & posed_i
        own = usable & (images == i)[None, :]
        cross = usable & (images != i)[None, :]
        return (
            jnp.sum(jnp.where(own, cost, 0.0)),
            jnp.sum(own),
            jnp.sum(jnp.where(cross, cost, 0.0)),
            jnp.sum(cross),
        )

    own_sum, own_count, cross_sum, cross_count = jax.vmap(into_image)(
        R,
        t,
        jnp.asarray(K, dtype),
        jnp.asarray(track_pixels, dtype).swapaxes(0, 1),
        observed.T,
        posed,
        images,
    )
    weight = observed.astype(dtype)
    seen = jnp.sum(weight, axis=1)  # [T]
    mean_point = jnp.sum(points * weight[..., None], axis=1) / jnp.maximum(seen, 1.0)[:, None]
    spread = soft_clamp(safe_norm(mean_point[:, None, :] - points), config.coord_clamp_m)
    consistent = observed & (seen >= 2)[:, None]

    def ratio(total, count):
        return jnp.sum(total) / jnp.maximum(jnp.sum(count), 1).astype(dtype)

    return {
        "own": ratio(own_sum, own_count),
        "cross": ratio(cross_sum, cross_count),
        "consistency": masked_mean(spread, consistent),
        "observations": jnp.sum(own_count),
    }


def bundle_adjustment_loss(
    coords: Array,
    R: Array,
    t: Array,
    K: Array,
    tracks: Array,
    track_pixels: Array,
    track_mask: Array,
    config: LossConfig = DEFAULT_CONFIG,
    pose_mask: Array | None = None,
) -> Array:
    """L_BA [] of one bundle = own + cross + ba_consistency_weight * consistency (see
    :func:`bundle_adjustment_terms` for the arguments and each term)."""
    terms = bundle_adjustment_terms(
        coords, R, t, K, tracks, track_pixels, track_mask, config, pose_mask
    )
    return _combine_ba(terms, config)


def _combine_ba(terms: dict[str, Array], config: LossConfig) -> Array:
    return terms["own"] + terms["cross"] + config.ba_consistency_weight * terms["consistency"]


def total_loss(
    l_angle: Array, l_trans: Array, l_ba: Array, config: LossConfig = DEFAULT_CONFIG
) -> Array:
    """L_all = L_angle + beta * L_trans + gamma * L_BA (the paper's weights in config)."""
    return l_angle + config.beta * l_trans + config.gamma * l_ba


def bundle_loss(
    coords: Array,
    R: Array,
    t: Array,
    K: Array,
    cam_to_world: Array,
    tracks: Array,
    track_pixels: Array,
    track_mask: Array,
    config: LossConfig = DEFAULT_CONFIG,
    pose_mask: Array | None = None,
) -> tuple[Array, dict[str, Array]]:
    """L_all of one bundle and its parts.

    Args: as :func:`bundle_adjustment_terms`, plus cam_to_world [n, 4, 4] ground-truth poses.
    Returns:
        (L_all [], metrics) with L_angle and L_trans averaged over the images with a usable
        pose (pose_mask), L_BA over the bundle; metrics: l_all, l_angle, l_trans, l_ba, ba_own,
        ba_cross, ba_consistency, rot_err_deg, t_err_cm (||t_gt - t||) and center_err_cm
        (camera-centre distance), the last three means over posed images.
        vmap it over bundles (and average) for a batch.
    """
    n = coords.shape[0]
    chex.assert_shape(cam_to_world, (n, 4, 4))
    posed = jnp.ones((n,), bool) if pose_mask is None else jnp.asarray(pose_mask, bool)
    R_gt, t_gt = jax.vmap(geometry.world_to_cam_from_matrix)(
        jnp.asarray(cam_to_world, coords.dtype)
    )
    angles = jax.vmap(angle_loss)(R_gt, R)
    centers = jax.vmap(geometry.camera_center)(R, t)
    centers_gt = jax.vmap(geometry.camera_center)(R_gt, t_gt)
    trans = jax.vmap(translation_loss)(t_gt, t)
    terms = bundle_adjustment_terms(
        coords, R, t, K, tracks, track_pixels, track_mask, config, posed
    )
    l_ba = _combine_ba(terms, config)
    l_angle, l_trans = masked_mean(angles, posed), masked_mean(trans, posed)
    l_all = total_loss(l_angle, l_trans, l_ba, config)
    metrics = {
        "l_all": l_all,
        "l_angle": l_angle,
        "l_trans": l_trans,
        "l_ba": l_ba,
        "ba_own": terms["own"],
        "ba_cross": terms["cross"],
        "ba_consistency": terms["consistency"],
        "rot_err_deg": 180.0 * l_angle,
        "t_err_cm": 100.0 * l_trans,
        "center_err_cm": 100.0 * masked_mean(safe_norm(centers - centers_gt), posed),
    }
    return l_all, metrics
