"""The dataset doctor behind ``bin/check-data``: load every frame of a scene and report.

``check_scene`` returns a JSON-ready dict: layout, frame counts, image size, K of the first
frame, the valid-depth fraction, the bounds of the training scene coordinates, the cross-view
consistency of depth + poses + intrinsics, where the colour edges lie against the depth edges
(registration), and the bad frames.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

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
    without dense depth). ``calibration``: the 7-Scenes depth-to-colour calibration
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
                if which != "train":
                    continue
                if frame.depth is not None:
                    points, valid = scene_coordinates(frame.depth, frame.K, frame.cam_to_world)
                    points = points[valid]
                else:
                    points = frame.sparse_points if frame.sparse_points is not None else None
                if points is not None and len(points):
                    take = rng.choice(len(points), min(points_per_frame, len(points)), False)
                    bound_points.append(np.asarray(points)[take])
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
        "bad_frames": bad,
    }
