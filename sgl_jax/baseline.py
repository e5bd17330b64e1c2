"""The classical side-by-side: SIFT features lifted to 3D, matched per test frame, PnP + RANSAC.

Owns the SIFT map of a scene (:class:`SiftMap`, :func:`build_map`: SIFT keypoints of every
``BaselineConfig.train_every``-th training frame, each lifted to a world point with the frame's
depth, or with its SfM points where it has no depth), the per-frame localization
(:func:`localize`: 2D-3D matches, then ``pnp.solve_pnp_ransac_host``) and the scene evaluation
(:func:`evaluate_baseline`), whose result has exactly the layout of
:func:`sgl_jax.evaluate.evaluate_scene` (per-frame records, summary, Table-1 row), so
``bin/eval --merge`` tabulates SGL and the baseline together.

SIFT detection and pairwise matching are :mod:`sgl_jax.bundles`' (``sift_features``,
``match_features``: mutual nearest neighbours, Lowe's ratio, fundamental-matrix verification),
with the ``bundle`` config section's settings. Two ways to match a test frame (``matching``):

- ``"retrieval"``: the ``retrieval_k`` map frames most similar in appearance (normalised grey
  thumbnails, :func:`global_descriptor`), each matched pairwise and verified;
- ``"all"`` (the default): one nearest-neighbour search over the lifted descriptors of every
  map frame (Lowe's ratio against the nearest descriptor of a *different* world point; no
  pairwise geometry, PnP's RANSAC is the only verification).

Pixels follow :mod:`sgl_jax.geometry` (centres at +0.5; ``sift_features`` already shifts
OpenCV's keypoints); a keypoint takes the depth of the pixel that contains it and is
back-projected through its own sub-pixel position.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import chex
import cv2
import numpy as np
from tqdm.auto import tqdm

from sgl_jax import evaluate, geometry, pnp
from sgl_jax.bundles import match_features, sift_features
from sgl_jax.config import Config

METHODS = ("sift",)  # bin/eval --baseline choices
MATCHING = ("retrieval", "all")
_ALL_NEIGHBOURS = 8  # "all": neighbours searched for a second one of a different point
_SAME_POINT_M = 0.05  # map points closer than this count as one scene point


class BaselineError(evaluate.EvaluationError):
    """A scene the baseline cannot map or localize in; the message names the frame and why."""


@dataclasses.dataclass(frozen=True)
class SiftMap:
    """SIFT keypoints of the map frames with their world points.

    names: K map frame names (training frames). indices [K] int64: their index in the split.
    thumbnails [K, D] float32: unit-norm global descriptors (:func:`global_descriptor`).
    Frame k's keypoints are rows ``offsets[k]:offsets[k + 1]`` of pixels [F, 2] float32
    (geometry's pixel convention), descriptors [F, 128] float32 and points [F, 3] float64
    (world; NaN where the keypoint has no depth / SfM point).
    """

    names: tuple[str, ...]
    indices: np.ndarray
    thumbnails: np.ndarray
    offsets: np.ndarray
    pixels: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray

    def __post_init__(self) -> None:
        k, f = len(self.names), len(self.pixels)
        chex.assert_shape(self.indices, (k,))
        chex.assert_shape(self.thumbnails, (k, None))
        chex.assert_shape(self.offsets, (k + 1,))
        chex.assert_shape(self.pixels, (f, 2))
        chex.assert_shape(self.descriptors, (f, 128))
        chex.assert_shape(self.points, (f, 3))

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pixels [F_k, 2], descriptors [F_k, 128], points [F_k, 3]) of map frame k."""
        rows = slice(self.offsets[k], self.offsets[k + 1])
        return self.pixels[rows], self.descriptors[rows], self.points[rows]

    @property
    def lifted(self) -> int:
        """Keypoints with a world point."""
        return int(np.all(np.isfinite(self.points), axis=1).sum())


def _detection(config: Config) -> Any:
    """The bundle section's SIFT settings at the baseline's own detection scale."""
    return dataclasses.replace(config.bundle, sift_scale=config.baseline.sift_scale)


def global_descriptor(image: np.ndarray, width: int) -> np.ndarray:
    """Unit-norm, zero-mean grey thumbnail ``[D]`` float32 of an image ``[H, W, 3]`` uint8.

    The thumbnail is ``width`` wide with the image's aspect ratio (area-averaged), so the dot
    product of two descriptors is their normalised cross-correlation.
    """
    gray = cv2.cvtColor(np.asarray(image), cv2.COLOR_RGB2GRAY)
    height = max(1, round(width * gray.shape[0] / gray.shape[1]))
    small = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    small = small.reshape(-1) - small.mean()
    return small / max(float(np.linalg.norm(small)), 1e-6)


def lift_keypoints(pixels: np.ndarray, frame: Any, sparse_radius_px: float) -> np.ndarray:
    """World points ``[F, 3]`` float64 of keypoints ``pixels [F, 2]`` of a ``data.Frame``.

    With depth: the z-depth of the pixel containing the keypoint (0 = invalid gives NaN),
    back-projected through the keypoint's own position. Without depth: the SfM point
    (``frame.sparse_points``) whose observation lies nearest, if within ``sparse_radius_px``.
    A frame with neither raises :class:`BaselineError`.
    """
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    points = np.full((len(pixels), 3), np.nan)
    if not len(pixels):
        return points
    R, t = geometry.world_to_cam_from_matrix(np.asarray(frame.cam_to_world, np.float64))
    if frame.depth is not None:
        height, width = frame.depth.shape
        cols = np.clip(np.floor(pixels[:, 0]).astype(int), 0, width - 1)
        rows = np.clip(np.floor(pixels[:, 1]).astype(int), 0, height - 1)
        depth = frame.depth[rows, cols].astype(np.float64)
        valid = np.isfinite(depth) & (depth > 0)
        # geometry.backproject's formula in float64 NumPy (JAX would compute it in float32).
        rays = np.linalg.solve(
            np.asarray(frame.K, np.float64), np.c_[pixels, np.ones(len(pixels))].T
        )
        world = (rays.T * depth[:, None] - t) @ R  # R^T (x - t), row-wise
        points[valid] = world[valid]
        return points
    if frame.sparse_pixels is None:
        raise BaselineError(
            f"training frame {frame.name} has neither depth nor SfM points to lift SIFT "
            "keypoints to 3D"
        )
    seen = np.asarray(frame.sparse_pixels, np.float64)
    if not len(seen):
        return points
    # OpenCV's brute-force matcher on 2-vectors: nearest observation without an [F, M] matrix.
    nearest = cv2.BFMatcher(cv2.NORM_L2).match(
        np.ascontiguousarray(pixels, np.float32), np.ascontiguousarray(seen, np.float32)
    )
    index = np.array([m.trainIdx for m in nearest])
    close = np.array([m.distance for m in nearest]) <= sparse_radius_px
    points[close] = np.asarray(frame.sparse_points, np.float64)[index[close]]
    return points


def map_indices(num_frames: int, every: int) -> np.ndarray:
    """Indices ``[K]`` of the training frames kept in the map: 0, every, 2 * every, ..."""
    if every < 1:
        raise ValueError(f"baseline.train_every must be >= 1, got {every}")
    return np.arange(0, num_frames, every)


def build_map(
    frames: Sequence,
    config: Config,
    *,
    skip_bad_frames: bool = False,
    skipped: list[dict] | None = None,
    progress: bool = True,
) -> SiftMap:
    """The SIFT map of every ``config.baseline.train_every``-th frame of a training split.

    A frame that cannot be loaded raises :class:`BaselineError` naming it, or with
    ``skip_bad_frames`` is left out of the map (and appended to ``skipped``).
    """
    skipped = [] if skipped is None else skipped
    settings = config.baseline
    names, kept, thumbs, pixels, descriptors, points = [], [], [], [], [], []
    for index in tqdm(
        map_indices(len(frames), settings.train_every).tolist(),
        desc="baseline: SIFT map",
        unit="frame",
        disable=not progress,
    ):
        frame, bad = _load(frames, index)
        if bad is not None:
            if not skip_bad_frames:
                raise BaselineError(
                    f"training frame {index} ({bad['name']}) cannot be used: {bad['error']} "
                    "(pass --skip-bad-frames to leave such frames out of the map)"
                )
            skipped.append(bad)
            continue
        px, desc = sift_features(frame.image, _detection(config))
        names.append(frame.name)
        kept.append(index)
        thumbs.append(global_descriptor(frame.image, settings.thumbnail_width))
        pixels.append(px)
        descriptors.append(desc)
        points.append(lift_keypoints(px, frame, settings.sparse_radius_px))
    if not names:
        raise BaselineError(f"no training frame of {len(frames)} could be loaded for the map")
    return SiftMap(
        names=tuple(names),
        indices=np.asarray(kept, np.int64),
        thumbnails=np.stack(thumbs).astype(np.float32),
        offsets=np.cumsum([0] + [len(p) for p in pixels]).astype(np.int64),
        pixels=np.concatenate(pixels).astype(np.float32).reshape(-1, 2),
        descriptors=np.concatenate(descriptors).astype(np.float32).reshape(-1, 128),
        points=np.concatenate(points).reshape(-1, 3),
    )


def _matches_by_retrieval(
    features: tuple[np.ndarray, np.ndarray], thumbnail: np.ndarray, sift_map: SiftMap, config
) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D matches with the ``retrieval_k`` most similar map frames, verified pairwise."""
    order = np.argsort(-(sift_map.thumbnails @ thumbnail), kind="stable")
    found_2d, found_3d = [], []
    for k in order[: config.baseline.retrieval_k].tolist():
        map_pixels, map_desc, map_points = sift_map.frame(k)
        query_px, map_px, _ = match_features(features, (map_pixels, map_desc), config.bundle)
        if not len(map_px):
            continue
        # match_features returns pixels; SIFT repeats a position once per orientation, and
        # all copies of a position share one depth lookup, so any row with it is its point.
        lookup = {tuple(p): i for i, p in enumerate(map_pixels.tolist())}
        rows = np.array([lookup[tuple(p)] for p in map_px.tolist()])
        found_2d.append(query_px)
        found_3d.append(map_points[rows])
    if not found_2d:
        return np.zeros((0, 2)), np.zeros((0, 3))
    return np.concatenate(found_2d), np.concatenate(found_3d)


def _matches_to_all(
    features: tuple[np.ndarray, np.ndarray], sift_map: SiftMap, matcher: Any, ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D matches against every lifted map descriptor (``matcher`` holds them)."""
    pixels, desc = features
    lifted = np.flatnonzero(np.all(np.isfinite(sift_map.points), axis=1))
    empty = np.zeros((0, 2)), np.zeros((0, 3))
    if len(desc) < 1 or len(lifted) < 2:
        return empty
    k = min(_ALL_NEIGHBOURS, len(lifted))
    query = np.ascontiguousarray(desc, np.float32)  # FLANN's KD-tree is float32 only
    found = [m for m in matcher.knnMatch(query, k=k) if len(m) == k]
    if not found:
        return empty
    query = np.array([m[0].queryIdx for m in found])
    target = lifted[np.array([[n.trainIdx for n in m] for m in found])]  # [Q, k] map rows
    distance = np.array([[n.distance for n in m] for m in found])  # [Q, k], ascending
    # Several map frames see the same scene point, with near-identical descriptors; Lowe's
    # second neighbour must therefore be a different point, not another view of the first.
    points = sift_map.points[target]  # [Q, k, 3]
    other = np.linalg.norm(points - points[:, :1], axis=-1) > _SAME_POINT_M
    other[:, 0] = False
    # Where all k neighbours are views of one point, the nearest other point is farther than
    # the k-th: its distance bounds the ratio from below.
    second = np.where(
        other.any(axis=1),
        distance[np.arange(len(found)), other.argmax(axis=1)],
        distance[:, -1],
    )
    keep = distance[:, 0] < ratio * second
    return pixels[query[keep]], points[keep, 0]


def make_matcher(sift_map: SiftMap) -> Any:
    """An OpenCV FLANN matcher trained on the map's lifted descriptors (``matching="all"``)."""
    lifted = np.all(np.isfinite(sift_map.points), axis=1)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    matcher.add([np.ascontiguousarray(sift_map.descriptors[lifted], np.float32)])
    matcher.train()
    return matcher


class Localization(NamedTuple):
    """One image localized against a map."""

    result: pnp.PnPResult  # of config.baseline.pnp
    matches: int  # 2D-3D matches given to PnP
    match_ms: float  # SIFT, retrieval and matching
    pnp_ms: float


def localize(
    image: np.ndarray,
    K: np.ndarray,
    sift_map: SiftMap,
    config: Config,
    matcher: Any = None,
) -> Localization:
    """Pose of one image ``[H, W, 3]`` uint8 with intrinsics ``K [3, 3]`` against a map.

    ``matcher`` (:func:`make_matcher`) is needed for ``matching="all"``.
    """
    settings = _checked(config)
    chex.assert_shape(K, (3, 3))
    start = time.perf_counter()
    features = sift_features(image, _detection(config))
    if settings.matching == "retrieval":
        thumbnail = global_descriptor(image, settings.thumbnail_width)
        points2d, points3d = _matches_by_retrieval(features, thumbnail, sift_map, config)
    else:
        if matcher is None:
            raise ValueError('baseline.matching="all" needs the matcher of make_matcher(map)')
        points2d, points3d = _matches_to_all(features, sift_map, matcher, config.bundle.ratio)
    mask = np.all(np.isfinite(points3d), axis=1)
    matched = time.perf_counter()
    result = pnp.solve_pnp_ransac_host(points3d, points2d, mask, K, settings.pnp)
    return Localization(
        result,
        int(mask.sum()),
        1000.0 * (matched - start),
        1000.0 * (time.perf_counter() - matched),
    )


def _checked(config: Config) -> Any:
    """``config.baseline``, or a ValueError naming the bad setting."""
    settings = config.baseline
    if settings.matching not in MATCHING:
        raise ValueError(f"baseline.matching={settings.matching!r}; use one of {MATCHING}")
    map_indices(1, settings.train_every)
    return settings


def _load(frames: Sequence, index: int) -> tuple[Any, dict | None]:
    """``(frames[index], None)``, or ``(None, {"index", "name", "error"})`` where it fails."""
    try:
        return frames[index], None
    except Exception as error:  # noqa: BLE001 - every load failure is reported by name
        name = evaluate._frame_name(frames, index)
        return None, {"index": index, "name": name, "error": str(error)}


def evaluate_baseline(
    scene: Any,
    config: Config | None = None,
    *,
    method: str = "sift",
    skip_bad_frames: bool = False,
    name: str | None = None,
    progress: bool = True,
) -> dict:
    """Maps the training split of ``scene`` (a ``data.Scene``) and localizes its test split.

    Returns an :func:`sgl_jax.evaluate.evaluate_scene`-style dict (``alpha`` None) plus
    ``"method"`` and ``"map"`` (frames, keypoints, lifted keypoints, seconds). Per frame,
    ``kept`` is the number of 2D-3D matches and ``network_ms`` the time before PnP (SIFT,
    retrieval and matching); ``frames_per_second`` covers localization only, not the map.
    """
    config = config or Config()
    if method not in METHODS:
        raise ValueError(f"unknown baseline {method!r}; use one of {METHODS}")
    _checked(config)
    try:
        train = scene.split("train")
    except KeyError as error:
        raise BaselineError(f"scene {scene.name!r} has no training split to map") from error
    test = evaluate._frames_of(scene)
    start = time.perf_counter()
    map_skipped: list[dict] = []
    sift_map = build_map(
        train, config, skip_bad_frames=skip_bad_frames, skipped=map_skipped, progress=progress
    )
    map_seconds = time.perf_counter() - start
    matcher = make_matcher(sift_map) if config.baseline.matching == "all" else None
    records, skipped = [], []
    start = time.perf_counter()
    for index in tqdm(range(len(test)), desc="baseline: localize", disable=not progress):
        frame, bad = _load(test, index)
        if bad is not None:
            # As in evaluate_scene: a failure naming the problem, or left out when skipping.
            if skip_bad_frames:
                skipped.append(bad)
            else:
                records.append(evaluate._unusable_record(test, bad))
            continue
        found = localize(frame.image, frame.K, sift_map, config, matcher)
        records.append(
            evaluate.frame_record(
                frame.name,
                index,
                frame.cam_to_world,
                found.result,
                found.matches,
                found.match_ms,
                found.pnp_ms,
            )
        )
    elapsed = time.perf_counter() - start
    if not any("error" not in r for r in records):
        raise BaselineError(f"no test frame of {len(test)} could be loaded: {skipped[:3]}")
    output = evaluate.scene_result(
        name or scene.name, None, records, skipped, elapsed, config, batch_size=1
    )
    output["method"] = method
    output["map"] = {
        "frames": len(sift_map.names),
        "keypoints": len(sift_map.pixels),
        "lifted": sift_map.lifted,
        "seconds": map_seconds,
        "matching": config.baseline.matching,
        "skipped": map_skipped,
    }
    return output
