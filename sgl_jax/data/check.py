"""The dataset doctor behind ``bin/check-data``: load every frame of a scene and report.

``check_scene`` returns a JSON-ready dict: layout, frame counts, image size, K of the first
frame, the valid-depth fraction, the bounds of the training scene coordinates, the cross-view
consistency of depth + poses + intrinsics, where the colour edges lie against the depth edges
(registration), how far the test views lie from the training views (what the augmentation
must cover), and the bad frames.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from sgl_jax import geometry
from sgl_jax.config import DataConfig
from sgl_jax.data.records import DataError, Frame
from sgl_jax.data.scene import open_scene
from sgl_jax.data.targets import scene_coordinates
from sgl_jax.progress import progress_bar


def cross_view_distances(frame_a: Frame, frame_b: Frame) -> np.ndarray:
    """Distances [M] (metres) between A's scene coordinates and B's at the pixels they land on.

    A's valid points are projected into B with B's pose and K; B's scene coordinate of the
    pixel containing each projection (where valid) is compared with A's point.
    """
    points_a, valid_a = scene_coordinates(frame_a.depth, frame_a.K, frame_a.cam_to_world)
    points_b, valid_b = scene_coordinates(frame_b.depth, frame_b.K, frame_b.cam_to_world)
    world = points_a[valid_a].astype(np.float64)
    R, centre = frame_b.cam_to_world[:3, :3], frame_b.cam_to_world[:3, 3]
    camera = (world - centre) @ R
    front = camera[:, 2] > 1e-6
    pixels = camera[front] @ frame_b.K.T
    x = np.floor(pixels[:, 0] / pixels[:, 2]).astype(np.int64)
    y = np.floor(pixels[:, 1] / pixels[:, 2]).astype(np.int64)
    height, width = valid_b.shape
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    x, y, world = x[inside], y[inside], world[front][inside]
    seen = valid_b[y, x]
    return np.linalg.norm(world[seen] - points_b[y[seen], x[seen]], axis=1)


EDGE_BANDS_M = (1.5, 2.5)  # depth bands of depth_edge_offsets: near, middle, far
_DEPTH_JUMP = 0.05  # a depth discontinuity: neighbours whose depths differ by > 5 %


def _depth_edges(depth: np.ndarray) -> np.ndarray:
    """Depth [H, W] of the nearer side at each depth discontinuity (both pixels of a jump,
    each valid, marked with the occluding surface's depth), 0 elsewhere."""
    edges = np.zeros(depth.shape, np.float32)
    for axis in (0, 1):
        d = np.moveaxis(depth, axis, 0)
        out = np.moveaxis(edges, axis, 0)
        a, b = d[:-1], d[1:]
        near = np.where(
            (a > 0) & (b > 0) & (np.abs(a - b) > _DEPTH_JUMP * np.maximum(a, b)),
            np.minimum(a, b),
            0,
        )
        for side in (out[:-1], out[1:]):
            side[...] = np.where(near > 0, np.where(side > 0, np.minimum(side, near), near), side)
    return edges


def depth_edge_offsets(
    frames: Sequence[Frame], max_shift: int = 16, bands: Sequence[float] = EDGE_BANDS_M
) -> list[dict]:
    """Where each frame's colour edges lie against its depth edges, per depth band.

    For the depth discontinuities of each frame (:func:`_depth_edges`), grouped by the depth
    of their nearer side into the bands split at ``bands`` (metres), the colour image's
    gradient magnitude is averaged at the edge pixels shifted by every (dx, dy) in
    ``[-max_shift, max_shift]^2``, pooled over ``frames``; the
    best shift is where the colour edges lie (px, colour minus depth). Registered depth gives
    (0, 0) within a pixel or two; a colour camera beside the depth camera but treated as
    sharing its centre gives a shift that shrinks with depth (a parallax). Returns one dict per
    band: ``depth_m`` [lo, hi], ``dx``, ``dy``, ``edges`` (pixels pooled).
    """
    limits = [0.0, *bands, np.inf]
    size = 2 * max_shift + 1
    scores = np.zeros((len(limits) - 1, size, size))
    counts = np.zeros(len(limits) - 1, np.int64)
    for frame in frames:
        grey = cv2.GaussianBlur(cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY), (5, 5), 1.0)
        grey = grey.astype(np.float32)
        gradient = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
        gradient = np.pad(gradient, max_shift)
        edges = _depth_edges(frame.depth)
        ys, xs = np.nonzero(edges)
        band = np.searchsorted(limits, edges[ys, xs], side="right") - 1
        for k in range(len(counts)):
            y, x = ys[band == k] + max_shift, xs[band == k] + max_shift
            if not len(y):
                continue
            counts[k] += len(y)
            for i, dy in enumerate(range(-max_shift, max_shift + 1)):
                for j, dx in enumerate(range(-max_shift, max_shift + 1)):
                    scores[k, i, j] += gradient[y + dy, x + dx].sum()
    offsets = []
    for k, count in enumerate(counts):
        i, j = np.unravel_index(np.argmax(scores[k]), (size, size))
        offsets.append(
            {
                "depth_m": [limits[k], None if np.isinf(limits[k + 1]) else limits[k + 1]],
                "dx": int(j) - max_shift if count else None,
                "dy": int(i) - max_shift if count else None,
                "edges": int(count),
            }
        )
    return offsets


NEAREST_VIEW_SCALE = (0.05, 5.0)  # metres, degrees: the 5 cm / 5 deg pose-error scale


def nearest_views(
    train_cam_to_world: np.ndarray, test_cam_to_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each test view's nearest training view, by distance / 5 cm + angle / 5 deg.

    ``*_cam_to_world``: [N, 4, 4] / [M, 4, 4] poses; a training pose that is not finite (one
    the dataset could not give) is never chosen. Returns the training index [M] int, the
    camera distance [M] (metres) and the relative rotation [M] (degrees) of each pair.
    """
    train = np.asarray(train_cam_to_world, np.float64)
    test = np.asarray(test_cam_to_world, np.float64)
    trace = np.einsum("nij,mij->mn", train[:, :3, :3], test[:, :3, :3])  # tr(R_train^T R_test)
    cos = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    distance = np.linalg.norm(train[None, :, :3, 3] - test[:, None, :3, 3], axis=-1)
    metres, degrees = NEAREST_VIEW_SCALE
    score = np.where(
        np.isfinite(train).all(axis=(1, 2)), distance / metres + angle / degrees, np.inf
    )
    best = np.argmin(score, axis=1)
    rows = np.arange(len(test))
    return best, distance[rows, best], angle[rows, best]


def viewpoint_coverage(
    train_cam_to_world: np.ndarray,
    test_cam_to_world: np.ndarray,
    test_points: Sequence[np.ndarray | None] | None = None,
    train_K: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
) -> dict | None:
    """How far each test view lies from the training views: what augmentation must cover.

    ``*_cam_to_world``: [N, 4, 4] / [M, 4, 4] poses. Each test frame is paired with the
    training frame that minimises distance / 5 cm + angle / 5 deg (:data:`NEAREST_VIEW_SCALE`);
    for those pairs the report gives the camera distance (cm), the relative rotation (deg) and
    its in-plane part (|twist| about the optical axis, :func:`geometry.optical_axis_twist_deg`;
    what the rotation augmentation reproduces), as median / p90 / max. With ``test_points``
    (per test frame, [P, 3] world points it sees, or None), ``train_K`` [N, 3, 3] and
    ``image_size`` (W, H) of the training frames, also the scale at which the pair sees the
    same surface: the median of test depth / training depth over the test frame's points that
    project into the training image (what the scale augmentation reproduces: > 1 when the test
    view stands farther back), as p10 / median / p90 over frames. ``None`` without both splits.
    """
    if not len(train_cam_to_world) or not len(test_cam_to_world):
        return None
    train_R = np.asarray(train_cam_to_world, np.float64)[:, :3, :3]
    train_c = np.asarray(train_cam_to_world, np.float64)[:, :3, 3]
    metres, degrees = NEAREST_VIEW_SCALE
    nearest, distances, angles = nearest_views(train_cam_to_world, test_cam_to_world)
    rows = []
    for index, pose in enumerate(np.asarray(test_cam_to_world, np.float64)):
        best = int(nearest[index])
        relative = train_R[best].T @ pose[:3, :3]  # test camera -> training
        twist = abs(float(geometry.optical_axis_twist_deg(relative)))
        points = None if test_points is None else test_points[index]
        scale = np.nan
        if points is not None and len(points) and train_K is not None and image_size:
            at_test = (np.asarray(points, np.float64) - pose[:3, 3]) @ pose[:3, :3]
            at_train = (np.asarray(points, np.float64) - train_c[best]) @ train_R[best]
            front = (at_test[:, 2] > 0) & (at_train[:, 2] > 0)
            pixels = at_train[front] @ np.asarray(train_K[best], np.float64).T
            x, y = pixels[:, 0] / pixels[:, 2], pixels[:, 1] / pixels[:, 2]
            seen = (x >= 0) & (x < image_size[0]) & (y >= 0) & (y < image_size[1])
            if np.any(seen):
                scale = float(np.median(at_test[front][seen, 2] / at_train[front][seen, 2]))
        rows.append((100.0 * distances[index], angles[index], twist, scale))
    table = np.asarray(rows)

    def spread(values: np.ndarray) -> dict:
        return {
            "median": float(np.median(values)),
            "p90": float(np.percentile(values, 90)),
            "max": float(values.max()),
        }

    scales = table[:, 3][np.isfinite(table[:, 3])]
    return {
        "nearest_by": f"distance / {metres * 100:g} cm + angle / {degrees:g} deg",
        "frames": len(table),
        "distance_cm": spread(table[:, 0]),
        "angle_deg": spread(table[:, 1]),
        "roll_deg": spread(table[:, 2]),
        "depth_ratio": None
        if not len(scales)
        else dict(
            zip(("p10", "median", "p90"), np.percentile(scales, [10, 50, 90]).tolist(), strict=True)
        ),
    }


def _seen_points(frame: Frame, rng: np.random.Generator, count: int) -> np.ndarray | None:
    """Up to ``count`` world points [P, 3] the frame sees: from its depth, else its SfM points."""
    if frame.depth is not None:
        points, valid = scene_coordinates(frame.depth, frame.K, frame.cam_to_world)
        points = points[valid]
    elif frame.sparse_points is not None:
        points = np.asarray(frame.sparse_points)
    else:
        return None
    points = np.asarray(points)[rng.choice(len(points), min(count, len(points)), replace=False)]
    return points.astype(np.float64)


_FRAME_SUFFIX = re.compile(r"^(.*?)[/_-]?frame[-_]?\d+$", re.IGNORECASE)


def sequence_of(name: str) -> str:
    """The sequence of a frame name: ``seq-01`` for ``seq-01/frame-000000`` (7-Scenes) and
    ``seq-01-frame-000000`` (DSAC*/ACE), ``seq1`` for ``seq1/frame00001`` (Cambridge); else the
    name's folder (all of a flat folder is one sequence)."""
    match = _FRAME_SUFFIX.match(name)
    return match.group(1) if match else str(PurePosixPath(name).parent)


def neighbour_pairs(names: list[str], gap: int, max_pairs: int) -> list[tuple[int, int]]:
    """Pairs (i, j) of frames ``gap`` apart in one sequence (less in short sequences), at most
    ``max_pairs``, evenly spread. Adjacent 30 Hz frames barely move, which hides intrinsics or
    registration errors; a third of a second apart they show."""
    sequences: dict[str, list[int]] = {}
    for index, frame_name in enumerate(names):
        sequences.setdefault(sequence_of(frame_name), []).append(index)
    pairs = []
    for members in sequences.values():
        step = min(gap, len(members) - 1)
        pairs += [(members[k], members[k + step]) for k in range(len(members) - step) if step > 0]
    if len(pairs) > max_pairs:
        pairs = [pairs[int(k)] for k in np.linspace(0, len(pairs) - 1, max_pairs)]
    return pairs


def _loadable(frames, indices) -> list[Frame]:
    """The frames at ``indices`` that load (bad ones are listed by the frame pass)."""
    loaded = []
    for index in indices:
        try:
            loaded.append(frames[int(index)])
        except DataError:
            continue
    return loaded


def check_scene(
    name: str,
    data_root: str | Path | None = None,
    *,
    depth_dir: str | Path | None = None,
    calibration: str = "none",
    max_pairs: int = 20,
    pair_gap: int = 10,
    points_per_frame: int = 2000,
    edge_frames: int = 20,
    progress: bool = True,
) -> dict:
    """Loads every frame of scene ``name`` and returns the report (see module doc).

    Bad frames are listed, not raised. ``cross_view_depth_error_cm``: median of
    :func:`cross_view_distances` pooled over up to ``max_pairs`` pairs of training frames
    ``pair_gap`` apart in one sequence (:func:`neighbour_pairs`), in cm; ``None`` without
    dense depth. ``scene_bounds`` uses up to ``points_per_frame`` random
    valid points per training frame (fixed seed). ``depth_edge_offsets_px``:
    :func:`depth_edge_offsets` of ``edge_frames`` evenly spaced training frames (``None``
    without dense depth). ``test_viewpoints``: :func:`viewpoint_coverage` of the frames that
    load, each test frame's points sampled as ``scene_bounds``' (a quarter as many).
    ``calibration``: the 7-Scenes depth-to-colour calibration
    (``DataConfig.seven_scenes_calibration``).
    """
    scene = open_scene(
        name,
        data_root,
        config=DataConfig(seven_scenes_calibration=calibration),
        skip_bad_frames=True,
        depth_dir=depth_dir,
    )
    bad = [dict(file=path, problem=problem) for path, problem in scene.bad_frames]
    train, test = scene.split("train"), scene.split("test")
    rng = np.random.default_rng(0)
    valid_fractions, bound_points, distances = [], [], []
    poses: dict[str, list[np.ndarray]] = {"train": [], "test": []}
    train_K, test_points = [], []
    total = len(train) + len(test)
    with progress_bar(
        total=total, disable=not progress, desc=f"checking {name}", unit="frame"
    ) as bar:
        for which, frames in (("train", train), ("test", test)):
            for index in range(len(frames)):
                bar.update(1)
                try:
                    frame = frames[index]
                except DataError as error:
                    bad.append(dict(file=error.path, problem=error.problem))
                    continue
                if frame.depth is not None:
                    valid_fractions.append(float(np.mean(frame.depth > 0)))
                poses[which].append(frame.cam_to_world)
                if which != "train":
                    test_points.append(_seen_points(frame, rng, points_per_frame // 4))
                    continue
                train_K.append(frame.K)
                points = _seen_points(frame, rng, points_per_frame)
                if points is not None and len(points):
                    bound_points.append(points)
    if train.has_depth:
        for a, b in progress_bar(
            neighbour_pairs(train.names, pair_gap, max_pairs),
            disable=not progress,
            desc="cross-view check",
            unit="pair",
        ):
            try:
                distances.append(cross_view_distances(train[a], train[b]))
            except DataError:
                continue  # already listed as bad
    edges = None
    if train.has_depth:
        picks = np.unique(np.linspace(0, len(train) - 1, edge_frames).astype(int))
        edges = depth_edge_offsets(_loadable(train, picks))
    first = train.K(0)
    bounds = np.concatenate(bound_points) if bound_points else None
    cross = np.concatenate(distances) if distances else np.zeros(0)
    return {
        "layout": scene.layout,
        "train_frames": len(train),
        "test_frames": len(test),
        "image_size": list(train.image_size),
        "K": first.tolist(),
        "valid_depth_fraction": float(np.mean(valid_fractions)) if valid_fractions else None,
        "scene_bounds": None
        if bounds is None
        else {"min": bounds.min(axis=0).tolist(), "max": bounds.max(axis=0).tolist()},
        "cross_view_depth_error_cm": float(np.median(cross) * 100.0) if len(cross) else None,
        "depth_edge_offsets_px": edges,
        "test_viewpoints": viewpoint_coverage(
            np.asarray(poses["train"]).reshape(-1, 4, 4),
            np.asarray(poses["test"]).reshape(-1, 4, 4),
            test_points,
            np.asarray(train_K).reshape(-1, 3, 3),
            tuple(train.image_size),
        ),
        "bad_frames": bad,
    }
