"""Where a trained model's pose error comes from: the confidence's pixel choice or the points.

SGL's pose rests on two predictions per patch: the 3D point y (Coord) and the pixel it is
said to stand for (the argmax of Conf, Fine_uv). :func:`diagnose_frames` localizes each frame
three ways with the same kept patches and the same OpenCV PnP+RANSAC, so the two error sources
separate:

- ``sgl``: y at the confidence's pixel (what ``predict`` does);
- ``nearest_pixel``: y at the pixel centre it reprojects nearest to under the ground-truth
  pose (an oracle for the pixel choice: what a perfect confidence head would pick);
- ``true_points`` (frames with depth): the ground-truth scene coordinate of the confidence's
  pixel at that pixel (an oracle for the points: what perfect coordinates would give).

Per frame it also reports the median reprojection error (px, ground-truth pose) of y to the
chosen pixel (``keypoint_px``), to its nearest pixel (``nearest_px``) and, with depth, the
median distance of y to the nearest ground-truth point of its patch (``coord_error_cm``); the
share of kept patches whose y lands within ``pnp.inlier_threshold_px`` of the chosen pixel
(``inlier_frac``: the true inliers, what RANSAC has to find), the number of inliers of the
``sgl`` pose (``ransac_inliers``) and how alike neighbouring inliers' residuals are
(:func:`neighbour_residual_correlation`): PnP averages independent point errors away but not
errors that whole regions share, so two nets with the same median point and inlier share can
localize differently (docs/ACCURACY.md, session 25).
:func:`pixel_choice` measures where the chosen pixel lies against the point's projection, next
to the centre pixel, a soft-argmax and the nearest pixel; :func:`kept_point_curve` how good the
points are that each alpha keeps. Every frame is first brought to the training size
(``pipeline.network_frame``), as evaluation does. Host-side NumPy/OpenCV around one jitted
network call per frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax import geometry, keypoints, losses, metrics, model, pnp
from sgl_jax.config import Config
from sgl_jax.data.pipeline import network_frame
from sgl_jax.data.targets import patch_targets
from sgl_jax.model import SGLParams
from sgl_jax.progress import progress_bar

WAYS = ("sgl", "nearest_pixel", "true_points")
# Per-frame figures that :func:`diagnose_frames` ranks against the frame's SGL pose error.
_PER_FRAME_CAUSES = ("inlier_frac", "ransac_inliers", "residual_neighbour_corr")


@jax.jit
def _predict(params: SGLParams, image: jax.Array, K: jax.Array, cam_to_world: jax.Array, alpha):
    coords, conf = model.apply(params, image[None])
    coords, conf = coords[0], conf[0]
    kp = keypoints.select_keypoints(conf, alpha)
    errors, points_cam = losses.patch_reprojection_errors(coords, K, cam_to_world)
    projected = geometry.project(K, points_cam)
    return coords, jnp.argmax(conf, axis=-1), jnp.argmin(errors, axis=-1), errors, projected, kp


def neighbour_residual_correlation(residuals: np.ndarray, inliers: np.ndarray) -> float:
    """How alike the reprojection residuals of neighbouring patches are.

    ``residuals`` [h, w, 2] (px): each patch's projected point minus its chosen pixel under
    the ground-truth pose; ``inliers`` [h, w] bool: the patches to count. The inliers' mean
    residual (a shift of the whole image, which the pose absorbs) is taken out first; then,
    over every pair of 4-neighbour patches that are both inliers, ``sum(r_a . r_b) /
    sqrt(sum |r_a|^2 sum |r_b|^2)``: 0 for independent errors, 1 where neighbours err alike.
    PnP's least squares averages independent errors away, not errors that a region shares.
    NaN without a neighbouring pair.
    """
    residuals = np.asarray(residuals, np.float64)
    inliers = np.asarray(inliers, bool)
    if not inliers.any():
        return float("nan")
    centred = residuals - residuals[inliers].mean(axis=0)
    dot = first = second = 0.0
    for a, b, both in (
        (centred[:, :-1], centred[:, 1:], inliers[:, :-1] & inliers[:, 1:]),
        (centred[:-1], centred[1:], inliers[:-1] & inliers[1:]),
    ):
        dot += float(np.sum(a[both] * b[both]))
        first += float(np.sum(a[both] ** 2))
        second += float(np.sum(b[both] ** 2))
    if first == 0.0 or second == 0.0:
        return float("nan")
    return dot / np.sqrt(first * second)


def _localize(points3d, points2d, mask, frame, config: Config) -> tuple[tuple[float, float], int]:
    """(translation cm, rotation deg) of the PnP+RANSAC pose and its number of inliers."""
    result = pnp.solve_pnp_ransac_host(points3d, points2d, mask, frame.K, config.pnp)
    if not result.success:
        return (float("inf"), float("inf")), 0
    errors = metrics.pose_errors(frame.cam_to_world, np.asarray(result.cam_to_world))
    return errors, int(result.num_inliers)


def diagnose_frame(params: SGLParams, frame: Any, config: Config, alpha: float) -> dict:
    """The three poses and the per-patch medians of one frame (see the module docstring).

    ``frame``: a ``data.Frame`` at the network's size (:func:`diagnose_frames` passes each
    through ``pipeline.network_frame``); its image (and depth) are cropped at the bottom/right
    to whole 8x8 patches, as evaluation does (K unchanged).
    """
    patch = params.config.patch_size
    height = frame.image.shape[0] // patch * patch
    width = frame.image.shape[1] // patch * patch
    frame = dataclasses.replace(
        frame,
        image=frame.image[:height, :width],
        depth=None if frame.depth is None else frame.depth[:height, :width],
    )
    coords, chosen, nearest, errors, projected, kp = jax.device_get(
        _predict(
            params,
            jnp.asarray(frame.image),
            jnp.asarray(frame.K, jnp.float32),
            jnp.asarray(frame.cam_to_world, jnp.float32),
            jnp.float32(alpha),
        )
    )
    grid_h, grid_w = coords.shape[:2]
    n = grid_h * grid_w
    centres = np.asarray(geometry.patch_pixel_centers(grid_h, grid_w)).reshape(n, -1, 2)
    rows = np.arange(n)
    chosen, nearest = chosen.reshape(n), nearest.reshape(n)
    points = coords.reshape(n, 3)
    errors = errors.reshape(n, -1)
    mask = np.asarray(kp.mask)
    chosen_px = errors[rows, chosen]
    keypoint_px = chosen_px[mask]
    inliers = mask & (chosen_px < config.pnp.inlier_threshold_px)
    residuals = projected.reshape(n, 2) - centres[rows, chosen]
    sgl_pose, ransac_inliers = _localize(points, centres[rows, chosen], mask, frame, config)
    record = {
        "name": frame.name,
        "kept": int(mask.sum()),
        "keypoint_px": float(np.median(keypoint_px)),
        "nearest_px": float(np.median(errors[rows, nearest][mask])),
        "inlier_frac": float(inliers.sum() / max(mask.sum(), 1)),
        "ransac_inliers": ransac_inliers,
        "residual_neighbour_corr": neighbour_residual_correlation(
            residuals.reshape(grid_h, grid_w, 2), inliers.reshape(grid_h, grid_w)
        ),
        "sgl": sgl_pose,
        "nearest_pixel": _localize(points, centres[rows, nearest], mask, frame, config)[0],
        "true_points": None,
        "coord_error_cm": None,
    }
    if frame.depth is not None:
        targets, valid = patch_targets(frame.depth, frame.K, frame.cam_to_world)
        targets, valid = targets.reshape(n, -1, 3), valid.reshape(n, -1)
        distance = np.linalg.norm(points[:, None] - targets, axis=-1)
        has_target = valid.any(axis=1)
        closest = np.where(valid, distance, np.inf).min(axis=1)
        record["coord_error_cm"] = float(100 * np.median(closest[has_target]))
        truth_ok = mask & valid[rows, chosen]
        record["true_points"] = _localize(
            targets[rows, chosen], centres[rows, chosen], truth_ok, frame, config
        )[0]
    return record


def diagnose_frames(
    params: SGLParams,
    frames: Sequence,
    config: Config,
    *,
    alpha: float | None = None,
    every: int = 1,
    progress: bool = True,
) -> dict:
    """:func:`diagnose_frame` on every ``every``-th frame; returns ``{"alpha", "frames":
    [records], "summary": {way: {"median_translation_cm", "median_rotation_deg"} for each way
    measured, "keypoint_px", "nearest_px", "coord_error_cm", "inlier_frac", "ransac_inliers",
    "residual_neighbour_corr": medians over frames (the finite ones), and for the last three
    "<key>_spearman": their rank correlation over frames with the ``sgl`` translation error
    (None for one frame or where a frame's figure is NaN)}}``."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    alpha = config.selection.alpha if alpha is None else float(alpha)
    indices = range(0, len(frames), every)
    patch = params.config.patch_size
    records = [
        diagnose_frame(params, network_frame(frames[i], config.data, patch), config, alpha)
        for i in progress_bar(indices, desc="diagnose", unit="frame", disable=not progress)
    ]
    summary: dict[str, Any] = {}
    for way in WAYS:
        poses = [r[way] for r in records if r[way] is not None]
        if poses:
            t_cm, r_deg = np.asarray(poses, np.float64).T
            summary[way] = {
                "median_translation_cm": float(np.median(t_cm)),
                "median_rotation_deg": float(np.median(r_deg)),
            }
    for key in ("keypoint_px", "nearest_px", "coord_error_cm", *_PER_FRAME_CAUSES):
        values = [r[key] for r in records if r[key] is not None and np.isfinite(r[key])]
        summary[key] = float(np.median(values)) if values else None
    sgl_cm = [r["sgl"][0] for r in records]
    for key in _PER_FRAME_CAUSES:  # which of them goes with the frame's pose error
        values = [r[key] for r in records]
        usable = len(records) > 1 and bool(np.all(np.isfinite(values)))
        summary[f"{key}_spearman"] = metrics.rank_correlation(values, sgl_cm) if usable else None
    return {"alpha": alpha, "frames": records, "summary": summary}


@jax.jit
def _network_and_errors(params: SGLParams, image: jax.Array, K: jax.Array, cam_to_world):
    coords, conf = model.apply(params, image[None])
    errors, _ = losses.patch_reprojection_errors(coords[0], K, cam_to_world)
    return coords[0], conf[0], errors


@jax.jit
def _select_alphas(conf: jax.Array, alphas: jax.Array) -> keypoints.Keypoints:
    """``keypoints.select_alphas`` of one image's ``conf [h, w, 64]``: fields ``[A, ...]``."""
    return jax.tree_util.tree_map(lambda x: x[:, 0], keypoints.select_alphas(conf[None], alphas))


def kept_point_curve(
    params: SGLParams,
    frames: Sequence,
    config: Config,
    alphas: Sequence[float],
    *,
    every: int = 1,
    progress: bool = True,
) -> list[dict]:
    """How good the points are that each alpha keeps: "confidence means reliability".

    For every ``every``-th frame and each alpha, the kept patches' points are compared, at the
    pixel the confidence picks, with the truth: their reprojection error under the
    ground-truth pose (px, any frame) and their distance to the ground-truth scene coordinate
    of that pixel (cm, where the frame has depth there). Errors are pooled over the frames;
    returns one row per alpha: ``alpha``, ``kept_frac``, ``median_px``, ``median_cm``
    (None without depth) and ``change_px_interval`` / ``change_cm_interval``, the 90 %
    frame-bootstrap interval of the change of the median from the first alpha's
    (:func:`median_change_interval`), and ``step_change_cm_interval``, that of the change from
    the alpha before (None in the first row and without depth). With depth also
    ``median_depth_m``, the kept true
    points' median depth in the camera, and ``median_cm_per_m`` (with its
    ``change_cm_per_m_interval``), the 3D error over that depth: a pixel of error costs
    more centimetres the farther its point, so a confidence that rates the image-plane error
    (as the reprojection target trains it to) can keep farther points as alpha rises and
    raise the 3D median while the depth-relative error falls.
    """
    alpha_array = jnp.asarray(np.asarray(alphas, np.float32))
    pooled_px: list[list[np.ndarray]] = [[] for _ in alphas]
    pooled_cm: list[list[np.ndarray]] = [[] for _ in alphas]
    pooled_depth: list[list[np.ndarray]] = [[] for _ in alphas]
    kept, total = np.zeros(len(alphas)), 0
    patch = params.config.patch_size
    for index in progress_bar(
        range(0, len(frames), every), desc="kept points", disable=not progress
    ):
        frame = network_frame(frames[index], config.data, patch)
        height = frame.image.shape[0] // patch * patch
        width = frame.image.shape[1] // patch * patch
        coords, conf, errors = _network_and_errors(
            params,
            jnp.asarray(frame.image[:height, :width]),
            jnp.asarray(frame.K, jnp.float32),
            jnp.asarray(frame.cam_to_world, jnp.float32),
        )
        kps = jax.device_get(_select_alphas(conf, alpha_array))
        n = coords.shape[0] * coords.shape[1]
        points = np.asarray(coords).reshape(n, 3)
        chosen = np.asarray(jnp.argmax(conf, axis=-1)).reshape(n)
        px = np.asarray(errors).reshape(n, -1)[np.arange(n), chosen]
        cm = None
        if frame.depth is not None:
            targets, valid = patch_targets(
                frame.depth[:height, :width], frame.K, frame.cam_to_world
            )
            target = targets.reshape(n, -1, 3)[np.arange(n), chosen]
            has = valid.reshape(n, -1)[np.arange(n), chosen]
            cm = np.where(has, 100.0 * np.linalg.norm(points - target, axis=-1), np.nan)
            world_to_cam = np.linalg.inv(np.asarray(frame.cam_to_world, np.float64))
            depth = np.where(has, target @ world_to_cam[2, :3] + world_to_cam[2, 3], np.nan)
        total += n
        for a in range(len(alphas)):
            mask = kps.mask[a]
            kept[a] += mask.sum()
            pooled_px[a].append(px[mask])
            if cm is not None:
                pooled_cm[a].append(cm[mask])
                pooled_depth[a].append(depth[mask])
    pooled_cm_per_m = [
        [cm / depth for cm, depth in zip(row_cm, row_depth, strict=True)]
        for row_cm, row_depth in zip(pooled_cm, pooled_depth, strict=True)
    ]
    no_depth = [None] * len(alphas)
    change_cm = median_change_interval(pooled_cm) if pooled_cm[0] else no_depth
    change_cm_per_m = median_change_interval(pooled_cm_per_m) if pooled_cm[0] else no_depth
    change_px = median_change_interval(pooled_px)
    # Each alpha against the one before it: where the curve wiggles, whether the frames
    # resolve a rise ("falls, or at least does not rise") or only noise.
    step_cm = [None] + [
        median_change_interval(pooled_cm[a - 1 : a + 1])[1] if pooled_cm[0] else None
        for a in range(1, len(alphas))
    ]
    rows = []
    for a, alpha in enumerate(alphas):
        rows.append(
            {
                "alpha": float(alpha),
                "kept_frac": float(kept[a] / max(total, 1)),
                "median_px": float(np.median(np.concatenate(pooled_px[a]))),
                "median_cm": _finite_median(pooled_cm[a]),
                "median_depth_m": _finite_median(pooled_depth[a]),
                "median_cm_per_m": _finite_median(pooled_cm_per_m[a]),
                "change_px_interval": change_px[a],
                "change_cm_interval": change_cm[a],
                "step_change_cm_interval": step_cm[a],
                "change_cm_per_m_interval": change_cm_per_m[a],
            }
        )
    return rows


def _finite_median(per_frame: Sequence[np.ndarray]) -> float | None:
    """Median of the finite values pooled over the frames; None where there are none."""
    values = np.concatenate(per_frame) if per_frame else np.array([])
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


def median_change_interval(
    per_frame: Sequence[Sequence[np.ndarray]],
    *,
    draws: int = 500,
    level: float = 0.9,
    seed: int = 0,
) -> list[list[float] | None]:
    """Frame-bootstrap interval of each row's pooled median minus row 0's.

    ``per_frame[a][f]``: the values (1-D, NaN ignored) row ``a`` pools from frame ``f``, the
    same frames in every row. Frames are drawn with replacement (``draws`` times, seeded) and
    every row's pooled median taken over the same draw, so the interval is of the paired
    change: an interval that holds 0 is a change the test frames do not resolve. Returns
    ``[low, high]`` at ``level`` per row (None where a draw left the row empty).
    """
    frames = len(per_frame[0])
    cleaned = [[v[np.isfinite(v)] for v in row] for row in per_frame]
    picks = np.random.default_rng(seed).integers(0, frames, size=(draws, frames))
    changes = np.full((len(cleaned), draws), np.nan)
    for d, pick in enumerate(picks):
        medians = [np.concatenate([row[f] for f in pick]) for row in cleaned]
        if medians[0].size:
            base = np.median(medians[0])
            for a, values in enumerate(medians):
                if values.size:
                    changes[a, d] = np.median(values) - base
    tail = 100.0 * (1.0 - level) / 2.0
    return [
        None
        if np.isnan(row).any()
        else [float(np.percentile(row, tail)), float(np.percentile(row, 100.0 - tail))]
        for row in changes
    ]


@jax.jit
def _projected_pixels(params: SGLParams, image: jax.Array, K: jax.Array, cam_to_world):
    coords, conf = model.apply(params, image[None])
    R, t = geometry.world_to_cam_from_matrix(cam_to_world)
    pixels = geometry.project(K, geometry.transform(R, t, coords[0]))
    return conf[0], pixels


def pixel_choice(
    params: SGLParams,
    frames: Sequence,
    config: Config,
    *,
    every: int = 1,
    temperatures: Sequence[float] = (0.1, 1.0),
    progress: bool = True,
) -> dict:
    """Which pixel of its patch the confidence pairs each point with, against alternatives.

    For every ``every``-th frame, each patch's point is projected with the ground-truth pose
    and its distance (px) is measured to: the confidence's argmax pixel (what SGL pairs it
    with), the centre pixel (channel ``losses.CENTRE_CHANNEL``, DSAC*'s pairing), the exact
    patch centre, a soft-argmax of the confidence (``softmax(conf / T)``-weighted mean of the
    64 pixel centres, per temperature T) and the nearest pixel centre. Patches whose point
    projects farther than ``loss.metric_inlier_px`` from every pixel of its patch are left out.
    Returns the pooled medians (keys ``argmax``, ``centre_pixel``, ``patch_centre``,
    ``soft_argmax_T``, ``nearest``) and ``argmax_is_centre_pixel`` (share of those patches).
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    patch = params.config.patch_size
    offsets = np.asarray(geometry.patch_pixel_offsets(patch), np.float64)  # [64, 2]
    pooled: dict[str, list[np.ndarray]] = {}
    at_centre = []
    for index in progress_bar(
        range(0, len(frames), every), desc="pixel choice", disable=not progress
    ):
        frame = network_frame(frames[index], config.data, patch)
        height = frame.image.shape[0] // patch * patch
        width = frame.image.shape[1] // patch * patch
        conf, pixels = jax.device_get(
            _projected_pixels(
                params,
                jnp.asarray(frame.image[:height, :width]),
                jnp.asarray(frame.K, jnp.float32),
                jnp.asarray(frame.cam_to_world, jnp.float32),
            )
        )
        grid_h, grid_w = conf.shape[:2]
        centres = np.asarray(geometry.patch_pixel_centers(grid_h, grid_w, patch), np.float64)
        conf = conf.reshape(-1, conf.shape[-1]).astype(np.float64)
        centres = centres.reshape(-1, conf.shape[-1], 2)
        pixels = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
        to_pixel = np.linalg.norm(centres - pixels, axis=-1)  # [N, 64]
        keep = to_pixel.min(axis=-1) < config.loss.metric_inlier_px
        rows = np.arange(conf.shape[0])
        best = conf.argmax(axis=-1)
        origin = centres[:, 0] - geometry.PIXEL_CENTER_OFFSET  # top-left corner of the patch
        candidates = {
            "argmax": to_pixel[rows, best],
            "centre_pixel": to_pixel[:, losses.CENTRE_CHANNEL],
            "patch_centre": np.linalg.norm(origin + patch / 2.0 - pixels[:, 0], axis=-1),
            "nearest": to_pixel.min(axis=-1),
        }
        for temperature in temperatures:
            weights = np.exp((conf - conf.max(axis=-1, keepdims=True)) / temperature)
            weights /= weights.sum(axis=-1, keepdims=True)
            soft = origin + (weights @ offsets) + geometry.PIXEL_CENTER_OFFSET
            candidates[f"soft_argmax_{temperature:g}"] = np.linalg.norm(
                soft - pixels[:, 0], axis=-1
            )
        for key, values in candidates.items():
            pooled.setdefault(key, []).append(values[keep])
        at_centre.append(best[keep] == losses.CENTRE_CHANNEL)
    result = {key: float(np.median(np.concatenate(v))) for key, v in pooled.items()}
    result["argmax_is_centre_pixel"] = float(np.mean(np.concatenate(at_centre)))
    return result


def format_kept_points(name: str, rows: Sequence[dict]) -> str:
    """A short Markdown table of :func:`kept_point_curve`'s rows."""

    def change(interval: list[float] | None) -> str:
        return "-" if interval is None else f"{interval[0]:+.2f} .. {interval[1]:+.2f}"

    lines = [
        f"{name}: the kept patches' points at the confidence's pixel, against the truth "
        f"(change from alpha {rows[0]['alpha']:g}: 90 % frame-bootstrap interval)",
        "| alpha | kept % | median px | change px | median cm | change cm | from the alpha "
        "before, cm | depth m | cm per m | change cm per m |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def value(row: dict, key: str) -> str:
        return "-" if row.get(key) is None else f"{row[key]:.2f}"

    for row in rows:
        lines.append(
            f"| {row['alpha']:g} | {100.0 * row['kept_frac']:.1f} | {row['median_px']:.2f} | "
            f"{change(row['change_px_interval'])} | {value(row, 'median_cm')} | "
            f"{change(row['change_cm_interval'])} | "
            f"{change(row.get('step_change_cm_interval'))} | {value(row, 'median_depth_m')} | "
            f"{value(row, 'median_cm_per_m')} | {change(row.get('change_cm_per_m_interval'))} |"
        )
    return "\n".join(lines) + "\n"


def format_diagnosis(name: str, split: str, diagnosis: dict) -> str:
    """A short Markdown table of :func:`diagnose_frames`' summary."""
    summary = diagnosis["summary"]
    lines = [
        f"{name} ({split}, {len(diagnosis['frames'])} frames, alpha {diagnosis['alpha']:g}):",
        "| localized with | median cm | median deg |",
        "|---|---:|---:|",
    ]
    labels = {
        "sgl": "predicted points at the confidence's pixel (SGL)",
        "nearest_pixel": "predicted points at their nearest pixel (perfect confidence)",
        "true_points": "true points at the confidence's pixel (perfect coordinates)",
    }
    for way in WAYS:
        if way in summary:
            row = summary[way]
            lines.append(
                f"| {labels[way]} | {row['median_translation_cm']:.2f} | "
                f"{row['median_rotation_deg']:.2f} |"
            )
    lines.append(
        f"reprojection of the points (px, median): {summary['keypoint_px']:.2f} at the "
        f"confidence's pixel, {summary['nearest_px']:.2f} at the nearest pixel"
    )
    causes = {
        "inlier_frac": ("kept patches within the inlier threshold (true inliers)", 100.0, "%"),
        "ransac_inliers": ("inliers of the SGL pose", 1.0, ""),
        "residual_neighbour_corr": ("neighbouring inliers' residual correlation", 1.0, ""),
    }
    lines += ["", "| per frame | median | Spearman with SGL cm |", "|---|---:|---:|"]
    for key, (label, scale, unit) in causes.items():
        median, rank = summary[key], summary[f"{key}_spearman"]
        median = "-" if median is None else f"{scale * median:.3g}{unit}"
        lines.append(f"| {label} | {median} | {'-' if rank is None else f'{rank:.2f}'} |")
    if summary["coord_error_cm"] is not None:
        lines.append(
            f"distance to the nearest true point of the patch: {summary['coord_error_cm']:.2f} cm"
        )
    return "\n".join(lines) + "\n"
