"""Bundles for the BA trainer: cached SIFT matches between co-visible training images and the
fixed-shape match tables (tracks) that L_BA consumes.

Owns: the per-scene match cache (:func:`build_bundle_table`: one threaded pass over the frames
for retrieval geometry and OpenCV SIFT, exact mutual nearest neighbours with Lowe's ratio test
as one matmul per pair, USAC_MAGSAC fundamental-matrix verification with a homography fallback
for planar pairs, pairs matched by a thread pool, one ``.npz`` per scene and settings), the
matches' error under ground-truth poses and depth (:func:`ground_truth_errors`), the
paper's one-match-per-8x8-patch downsampling and track building (:func:`bundle_tracks`,
:func:`bundle_batch`). All host-side NumPy/OpenCV: the train-time pixel-wise adjustment the
jitted step applies to these tables is :mod:`sgl_jax.track_filter`, and which images form a
bundle is :mod:`sgl_jax.retrieval`'s job.

Pixels follow :mod:`sgl_jax.geometry`: continuous, pixel centres at +0.5. OpenCV puts pixel
centres at integers, so SIFT keypoints get +0.5 when read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import chex
import cv2
import numpy as np

from sgl_jax import geometry
from sgl_jax.config import PAPER_PATCH_SIZE, BundleConfig
from sgl_jax.progress import progress_bar
from sgl_jax.retrieval import (
    CoVisibilityRetrieval,
    Retrieval,
    frame_names,
    frame_view,
    stack_views,
)

# 2: SIFT on frames resized by sift_scale, descriptors stored as uint8.
CACHE_VERSION = 2
# Settings that change the cached matches (the rest of BundleConfig acts at batch time).
MATCH_FIELDS = (
    "sift_features",
    "sift_scale",
    "sift_contrast_threshold",
    "ratio",
    "fundamental_threshold_px",
    "fundamental_confidence",
    "fundamental_iterations",
    "homography_threshold_px",
    "planar_inlier_ratio",
    "min_matches",
)
_MIN_FUNDAMENTAL_POINTS = 8
_GROUND_TRUTH_FRAMES = 64  # frames ground_truth_errors keeps loaded
Features = tuple[np.ndarray, np.ndarray]  # pixels [F, 2] float32, descriptors [F, 128] uint8


@dataclasses.dataclass(frozen=True)
class BundleTable:
    """A scene's bundles: neighbours and verified matches of every (image, neighbour) pair.

    names: N frame names. neighbours [N, k] int32 (-1: none). image_hw [N, 2] int64 (H, W) of
    the images the matches were found in. pairs [P, 2] int32 unordered pairs (i < j), sorted.
    Matches of pair p are rows ``offsets[p]:offsets[p + 1]`` of pixels_a [M, 2] float32 (in
    image ``pairs[p, 0]``), pixels_b [M, 2] float32 (in ``pairs[p, 1]``) and ratio [M] float32
    (Lowe ratio: best / second-best descriptor distance; lower is better).
    """

    names: tuple[str, ...]
    neighbours: np.ndarray
    image_hw: np.ndarray
    pairs: np.ndarray
    offsets: np.ndarray
    pixels_a: np.ndarray
    pixels_b: np.ndarray
    ratio: np.ndarray

    def __post_init__(self) -> None:
        n, p, m = len(self.names), len(self.pairs), len(self.ratio)
        chex.assert_shape(self.neighbours, (n, None))
        chex.assert_shape(self.image_hw, (n, 2))
        chex.assert_shape(self.pairs, (p, 2))
        chex.assert_shape(self.offsets, (p + 1,))
        chex.assert_shape([self.pixels_a, self.pixels_b], (m, 2))

    @property
    def bundle_size(self) -> int:
        """n: the query plus its k neighbours."""
        return self.neighbours.shape[1] + 1

    def pair_matches(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Matches of images a and b: pixels in a [m, 2], pixels in b [m, 2], ratio [m]."""
        n = len(self.names)
        lo, hi = min(a, b), max(a, b)
        keys = self.pairs[:, 0].astype(np.int64) * n + self.pairs[:, 1]
        p = int(np.searchsorted(keys, lo * n + hi))
        if p == len(keys) or keys[p] != lo * n + hi:
            empty = np.zeros((0, 2), np.float32)
            return empty, empty, np.zeros(0, np.float32)
        rows = slice(self.offsets[p], self.offsets[p + 1])
        pa, pb = self.pixels_a[rows], self.pixels_b[rows]
        return (pa, pb, self.ratio[rows]) if a < b else (pb, pa, self.ratio[rows])


def sift_features(image: np.ndarray, config: BundleConfig) -> Features:
    """SIFT keypoints of an image [H, W, 3] uint8 RGB or [H, W] uint8, detected on the image
    resized by ``config.sift_scale`` (area interpolation).

    Returns pixels [F, 2] float32 (x, y in the given image; pixel centres at +0.5) and
    descriptors [F, 128] uint8 (OpenCV rounds SIFT descriptors to 0..255 and stores them as
    float32, so the cast is exact and quarters the memory a scene's features take).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(
            f"image must be [H, W, 3] or [H, W] uint8, got {image.shape} {image.dtype}"
        )
    if not 0.0 < config.sift_scale <= 1.0:
        raise ValueError(f"sift_scale must be in (0, 1], got {config.sift_scale}")
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    scale = config.sift_scale
    if scale != 1.0:
        size = (round(gray.shape[1] * scale), round(gray.shape[0] * scale))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(
        nfeatures=config.sift_features, contrastThreshold=config.sift_contrast_threshold
    )
    keypoints, descriptors = sift.detectAndCompute(gray, None)
    if descriptors is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    pixels = np.array([kp.pt for kp in keypoints], np.float32) + geometry.PIXEL_CENTER_OFFSET
    # Continuous pixel-centre coordinates scale with the image (cv2.resize keeps centres).
    factors = np.array([image.shape[1] / gray.shape[1], image.shape[0] / gray.shape[0]])
    pixels = (pixels.reshape(-1, 2) * factors).astype(np.float32)
    return pixels, descriptors.astype(np.uint8)


def mutual_nearest_neighbours(
    desc_a: np.ndarray, desc_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact L2 nearest neighbours of descriptors [Fa, D] in [Fb, D] (Fb >= 2) kept where
    mutual: indices qa [m] into a, tb [m] into b and Lowe ratio [m] float32 (best / second-best
    distance of a's row).

    One float32 matrix product of augmented descriptors gives ``s = 2 a . b - |a|^2 - |b|^2
    = -d^2`` for every pair; its row maxima are a's nearest neighbours, its column maxima b's
    (the first index wins ties, as ``np.argmax``). With integer descriptors (SIFT's uint8,
    |d|^2 about 2^18) every value is an integer below 2^24, exact in float32, so the result
    equals brute force. The product is
    ``cv2.gemm`` (single-threaded, so pairs on a thread pool do not contend for BLAS
    threads) and the column arg-maxima come from the column maxima (a contiguous pass)
    instead of a strided ``argmax`` over axis 0.
    """
    a = np.asarray(desc_a, np.float32)
    b = np.asarray(desc_b, np.float32)
    norm_a, norm_b = np.sum(a * a, 1), np.sum(b * b, 1)
    ones_a, ones_b = np.ones((len(a), 1), np.float32), np.ones((len(b), 1), np.float32)
    lhs = np.ascontiguousarray(np.c_[2 * a, -norm_a, ones_a])
    rhs = np.ascontiguousarray(np.c_[b, ones_b, -norm_b])
    scores = cv2.gemm(lhs, rhs, 1.0, None, 0.0, flags=cv2.GEMM_2_T)  # [Fa, Fb] = -d^2
    rows = np.arange(len(a))
    best = np.argmax(scores, 1)
    top = scores[rows, best]
    # b's nearest neighbour in a: the row holding its column maximum, the first where tied.
    column_max = np.max(scores, 0)
    tied = np.count_nonzero(scores == column_max, axis=0) > 1
    back = np.full(len(b), -1)
    unique = (top == column_max[best]) & ~tied[best]
    back[best[unique]] = rows[unique]
    if tied.any():
        back[tied] = np.argmax(scores[:, tied], 0)
    d1 = -top
    scores[rows, best] = -np.inf
    d2 = -np.max(scores, 1)
    # Exact for integer descriptors; the clip only guards float descriptors against rounding.
    ratio = np.sqrt(np.maximum(d1, 0) / np.maximum(d2, 1e-12)).astype(np.float32)
    mutual = back[best] == rows
    return rows[mutual], best[mutual], ratio[mutual]


def _mutual_nearest_neighbours_reference(
    desc_a: np.ndarray, desc_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`mutual_nearest_neighbours` by two NumPy products and arg-maxima (for tests)."""
    a = np.asarray(desc_a, np.float32)
    b = np.asarray(desc_b, np.float32)
    half_a, half_b = 0.5 * np.sum(a * a, 1), 0.5 * np.sum(b * b, 1)
    ones_a, ones_b = np.ones((len(a), 1), np.float32), np.ones((len(b), 1), np.float32)
    forward = np.c_[a, ones_a] @ np.c_[b, -half_b].T  # (|a_i|^2 - d_ij^2) / 2
    backward = np.c_[b, ones_b] @ np.c_[a, -half_a].T
    rows = np.arange(len(a))
    best = np.argmax(forward, 1)
    d1 = half_a - forward[rows, best]
    forward[rows, best] = -np.inf
    d2 = half_a - np.max(forward, 1)
    ratio = np.sqrt(np.maximum(d1, 0) / np.maximum(d2, 1e-12)).astype(np.float32)
    mutual = np.argmax(backward, 1)[best] == rows
    return rows[mutual], best[mutual], ratio[mutual]


def match_features(
    features_a: Features, features_b: Features, config: BundleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Verified matches of two :func:`sift_features` results.

    Mutual nearest neighbours (L2) passing Lowe's ratio test, then :func:`verify_matches`.
    Returns pixels in a [M, 2], pixels in b [M, 2] float32 and ratio [M] float32 (empty when
    fewer than ``config.min_matches`` survive).
    """
    (pixels_a, desc_a), (pixels_b, desc_b) = features_a, features_b
    empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    if len(desc_a) < 2 or len(desc_b) < 2:
        return empty
    qa, tb, ratio = mutual_nearest_neighbours(desc_a, desc_b)
    keep = ratio < config.ratio
    if keep.sum() < max(config.min_matches, _MIN_FUNDAMENTAL_POINTS):
        return empty
    return verify_matches(pixels_a[qa[keep]], pixels_b[tb[keep]], ratio[keep], config)


def verify_matches(
    pixels_a: np.ndarray, pixels_b: np.ndarray, ratio: np.ndarray, config: BundleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geometric verification of putative matches pixels_a [M, 2] <-> pixels_b [M, 2].

    Identical matches (SIFT repeats a keypoint once per dominant orientation) are merged,
    keeping the best ratio, since duplicates make USAC's minimal samples degenerate. Then the
    inliers of a USAC_MAGSAC fundamental matrix, or of a USAC_MAGSAC homography where it
    explains at least ``planar_inlier_ratio`` as many matches or F fails (planes and pure
    rotations make F degenerate; COLMAP's rule). Returns the kept rows of the three inputs;
    empty when fewer than ``config.min_matches`` survive.
    """
    empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    rows = np.c_[pixels_a, pixels_b].astype(np.float32)
    order = np.lexsort((ratio, *rows.T[::-1]))
    first = np.ones(len(order), bool)
    first[1:] = np.any(rows[order][1:] != rows[order][:-1], axis=1)
    unique = np.sort(order[first])
    pa, pb = rows[unique, :2], rows[unique, 2:]
    ratio = np.asarray(ratio, np.float32)[unique]
    if len(unique) < max(config.min_matches, _MIN_FUNDAMENTAL_POINTS):
        return empty
    # Epipolar and transfer distances are unchanged by shifting both images' coordinates by
    # +0.5, so verifying in the +0.5 convention keeps exactly OpenCV-convention inliers.
    points = (pa.astype(np.float64), pb.astype(np.float64))
    confidence, iterations = config.fundamental_confidence, config.fundamental_iterations
    _, f_mask = _usac(
        cv2.findFundamentalMat,
        *points,
        cv2.USAC_MAGSAC,
        config.fundamental_threshold_px,
        confidence,
        iterations,
    )
    _, h_mask = _usac(
        cv2.findHomography,
        *points,
        cv2.USAC_MAGSAC,
        config.homography_threshold_px,
        maxIters=iterations,
        confidence=confidence,
    )
    f_inliers = np.zeros(len(pa), bool) if f_mask is None else f_mask.ravel().astype(bool)
    h_inliers = np.zeros(len(pa), bool) if h_mask is None else h_mask.ravel().astype(bool)
    planar = h_inliers.sum() >= max(config.planar_inlier_ratio * f_inliers.sum(), 1)
    inliers = h_inliers if planar else f_inliers
    if inliers.sum() < config.min_matches:
        return empty
    return pa[inliers], pb[inliers], ratio[inliers]


def _usac(estimator: Any, *args: Any, **kwargs: Any) -> tuple[Any, Any]:
    """``(model, inlier mask)`` of an OpenCV USAC estimator; ``(None, None)`` where it fails.

    OpenCV's USAC raises ``cv2.error`` (``!model.empty()``) on some degenerate samples instead
    of returning no model; for verification both mean "no geometry found".
    """
    try:
        return estimator(*args, **kwargs)
    except cv2.error:
        return None, None


def neighbour_pairs(neighbours: np.ndarray) -> np.ndarray:
    """Unordered pairs [P, 2] int32 (i < j, sorted) of every image and each of its neighbours."""
    n, k = neighbours.shape
    queries = np.repeat(np.arange(n), k)
    others = neighbours.reshape(-1)
    valid = others >= 0
    pairs = np.sort(np.stack([queries[valid], others[valid]], -1), axis=1)
    return np.unique(pairs, axis=0).astype(np.int32).reshape(-1, 2)


def _workers(config: BundleConfig) -> int:
    return config.workers if config.workers > 0 else os.cpu_count() or 1


def scan_frames(frames: Any, config: BundleConfig) -> tuple[Any, list[Features]]:
    """Loads every frame once, on ``config.workers`` threads (OpenCV and NumPy release the
    GIL; progress bar), for its retrieval geometry and SIFT features: ``(ViewGeometry, [N]
    features)``. ``frames``: as :func:`sgl_jax.retrieval.view_geometry`."""
    if len(frames) == 0:
        raise ValueError("view_geometry: frames is empty")

    def scan(i: int) -> tuple[Any, Features]:
        frame = frames[i]
        return frame_view(frame, config), sift_features(frame.image, config)

    with ThreadPoolExecutor(_workers(config)) as pool:
        scanned = list(
            progress_bar(
                pool.map(scan, range(len(frames))),
                total=len(frames),
                desc="bundles: frames and SIFT",
                leave=False,
            )
        )
    return stack_views([v for v, _ in scanned], config), [f for _, f in scanned]


def compute_matches(
    features: Sequence[Features], pairs: np.ndarray, config: BundleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Matches of every pair [P, 2] of per-frame :func:`sift_features`, on ``config.workers``
    threads (progress bar): offsets [P + 1] int64, then pixels_a [M, 2], pixels_b [M, 2],
    ratio [M] as in :class:`BundleTable`. Each pair's result depends on that pair alone
    (USAC seeds its own generator), so the thread count does not change it."""
    with ThreadPoolExecutor(_workers(config)) as pool:
        chunks = list(
            progress_bar(
                pool.map(
                    lambda ab: match_features(features[ab[0]], features[ab[1]], config),
                    pairs.tolist(),
                ),
                total=len(pairs),
                desc="bundles: SIFT matches",
                leave=False,
            )
        )
    offsets = np.cumsum([0] + [len(chunk[2]) for chunk in chunks]).astype(np.int64)

    def stack(column: int, shape: tuple[int, ...]) -> np.ndarray:
        parts = [chunk[column] for chunk in chunks]
        return np.concatenate(parts).astype(np.float32) if parts else np.zeros(shape, np.float32)

    return offsets, stack(0, (0, 2)), stack(1, (0, 2)), stack(2, (0,))


def cache_key(names: tuple[str, ...], k: int, config: BundleConfig, retrieval: Any) -> str:
    """The JSON text whose hash names a scene's cache file (frames, k, settings, versions)."""
    name = getattr(retrieval, "__qualname__", type(retrieval).__qualname__)
    retrieval_key = getattr(retrieval, "cache_key", None) or f"{retrieval.__module__}.{name}"
    settings = {
        "version": CACHE_VERSION,
        "opencv": cv2.__version__,
        "frames": hashlib.sha256("\n".join(names).encode()).hexdigest(),
        "num_frames": len(names),
        "k": k,
        "retrieval": retrieval_key,
        "matching": {name: getattr(config, name) for name in MATCH_FIELDS},
    }
    return json.dumps(settings, sort_keys=True)


def cache_path(cache_dir: str | Path, key: str) -> Path:
    """``<cache_dir>/bundles-<first 16 hex digits of sha256(key)>.npz``."""
    return Path(cache_dir) / f"bundles-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"


def _load_table(path: Path, key: str, names: tuple[str, ...]) -> BundleTable | None:
    """The cached table at ``path`` if it is readable and made with ``key``, else None."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or tuple(data["names"].tolist()) != names:
                return None
            fields = [f.name for f in dataclasses.fields(BundleTable)][1:]
            return BundleTable(names, *(data[name] for name in fields))
    except (OSError, KeyError, ValueError):
        return None


def _save_table(path: Path, key: str, table: BundleTable) -> None:
    """Writes the table atomically (temporary file, then rename) so readers never see half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f.name: getattr(table, f.name) for f in dataclasses.fields(BundleTable)}
    arrays["names"] = np.array(table.names, dtype=str)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            np.savez(file, key=np.array(key), **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def build_bundle_table(
    frames: Any,
    cache_dir: str | Path,
    config: BundleConfig,
    k: int,
    retrieval: Retrieval | None = None,
) -> BundleTable:
    """The scene's :class:`BundleTable`, from ``cache_dir`` when cached, else computed and saved.

    ``frames``: the training FrameList (or any sequence of Frames; ``.names`` is read first so a
    cached scene loads no image). ``k``: neighbours per image (``TrainConfig.bundle_size``).
    ``retrieval``: defaults to :class:`~sgl_jax.retrieval.CoVisibilityRetrieval` (config).
    """
    retrieval = CoVisibilityRetrieval(config) if retrieval is None else retrieval
    names = frame_names(frames)
    key = cache_key(names, k, config, retrieval)
    path = cache_path(cache_dir, key)
    if path.exists():
        table = _load_table(path, key, names)
        if table is not None:
            return table
    views, features = scan_frames(frames, config)
    neighbours = np.asarray(retrieval(views, k), np.int32)
    if neighbours.shape != (len(names), k) or neighbours.max(initial=-1) >= len(names):
        raise ValueError(
            f"retrieval {retrieval!r} returned {neighbours.shape} (max {neighbours.max()}), "
            f"expected [{len(names)}, {k}] indices below {len(names)} or -1"
        )
    if np.any(neighbours == np.arange(len(names))[:, None]):
        raise ValueError(f"retrieval {retrieval!r} returned an image as its own neighbour")
    pairs = neighbour_pairs(neighbours)
    offsets, pixels_a, pixels_b, ratio = compute_matches(features, pairs, config)
    table = BundleTable(
        names, neighbours, views.image_hw, pairs, offsets, pixels_a, pixels_b, ratio
    )
    _save_table(path, key, table)
    return table


def ground_truth_errors(
    table: BundleTable,
    frames: Any,
    pair_ids: np.ndarray | None = None,
    image_hw: tuple[int, int] | None = None,
    pixel_scale: tuple[float, float] = (1.0, 1.0),
) -> dict[str, np.ndarray]:
    """Errors of cached matches under the frames' ground truth (poses, K, depth), host NumPy.

    ``pair_ids`` [P'] rows of ``table.pairs`` (default all). With ``image_hw`` the matches are
    first reduced to one per patch of the network image (:func:`downsample_to_patches`, the
    bundle loss's inputs) and errors are in its pixels, else in the cached images' pixels.
    Returns per match: ``pair`` [M] int64 (row of table.pairs), ``epipolar`` [M] (distance of
    the pixel in b to the ground-truth epipolar line of its match in a) and ``transfer`` [M]
    (distance between the pixel in b and a's pixel back-projected at a's depth and projected
    into b: the bundle-loss residual of ground-truth points; NaN where a has no depth).
    """
    pair_ids = np.arange(len(table.pairs)) if pair_ids is None else np.asarray(pair_ids)
    scale = np.asarray(pixel_scale, np.float64)
    loaded: dict[int, Any] = {}
    out: dict[str, list[np.ndarray]] = {"pair": [], "epipolar": [], "transfer": []}
    for p in pair_ids.tolist():
        a, b = (int(v) for v in table.pairs[p])
        pa, pb, ratio = table.pair_matches(a, b)
        if image_hw is not None:
            _, _, pa, pb, _ = downsample_to_patches(pa, pb, ratio, image_hw, pixel_scale)
            pa, pb = pa / scale, pb / scale
        for i in (a, b):
            if i not in loaded:
                loaded[i] = frames[i]
                if len(loaded) > _GROUND_TRUTH_FRAMES:  # pairs are sorted: evict the oldest
                    loaded.pop(next(iter(loaded)))
        fa, fb = loaded[a], loaded[b]
        Ra, ta = geometry.world_to_cam_from_matrix(np.asarray(fa.cam_to_world, np.float64))
        Rb, tb = geometry.world_to_cam_from_matrix(np.asarray(fb.cam_to_world, np.float64))
        R, t = Rb @ Ra.T, tb - Rb @ Ra.T @ ta  # camera a -> camera b
        Ka_inv = np.linalg.inv(np.asarray(fa.K, np.float64))
        F = (
            np.linalg.inv(np.asarray(fb.K, np.float64)).T
            @ np.asarray(geometry.skew(t))
            @ R
            @ Ka_inv
        )
        ha = np.c_[pa, np.ones(len(pa))].astype(np.float64)
        hb = np.c_[pb, np.ones(len(pb))].astype(np.float64)
        lines = ha @ F.T
        epipolar = np.abs(np.sum(lines * hb, 1)) / np.hypot(lines[:, 0], lines[:, 1])
        transfer = np.full(len(pa), np.nan)
        if fa.depth is not None:
            height, width = fa.depth.shape
            col = np.clip(np.floor(pa[:, 0]).astype(np.int64), 0, width - 1)
            row = np.clip(np.floor(pa[:, 1]).astype(np.int64), 0, height - 1)
            z = fa.depth[row, col].astype(np.float64)
            in_b = (ha @ Ka_inv.T * z[:, None]) @ R.T + t
            projected = in_b @ np.asarray(fb.K, np.float64).T
            projected = projected[:, :2] / np.where(projected[:, 2:] > 0, projected[:, 2:], np.nan)
            transfer = np.where(z > 0, np.linalg.norm(projected - pb, axis=1), np.nan)
        factor = 1.0 if image_hw is None else float(np.sqrt(np.prod(scale)))
        out["pair"].append(np.full(len(pa), p, np.int64))
        out["epipolar"].append(epipolar * factor)
        out["transfer"].append(transfer * factor)
    return {name: np.concatenate(parts) if parts else np.zeros(0) for name, parts in out.items()}


def _run_starts(sorted_values: np.ndarray) -> np.ndarray:
    """[M] bool: True at the first element of each run of equal values (also when M = 0)."""
    starts = np.ones(len(sorted_values), bool)
    starts[1:] = sorted_values[1:] != sorted_values[:-1]
    return starts


def downsample_to_patches(
    pixels_a: np.ndarray,
    pixels_b: np.ndarray,
    ratio: np.ndarray,
    image_hw: tuple[int, int],
    pixel_scale: tuple[float, float] = (1.0, 1.0),
    pixel_offset: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """At most one match per 8x8 patch of either image (the lowest ratio wins).

    Pixels [M, 2] are mapped into the network's image of size ``image_hw`` (H, W, multiples of
    8) as ``p * pixel_scale - pixel_offset`` ((sx, sy), (ox, oy); continuous pixel-centre
    coordinates, so a resize by s followed by a crop of o pixels); matches falling outside it
    are dropped. Returns
    patch_a [m], patch_b [m] int64 (row-major over the (H/8) x (W/8) patches), pixels_a
    [m, 2], pixels_b [m, 2] float32 (scaled) and ratio [m].
    """
    height, width = image_hw
    if height % PAPER_PATCH_SIZE or width % PAPER_PATCH_SIZE:
        raise ValueError(f"image_hw must be multiples of {PAPER_PATCH_SIZE}, got {image_hw}")
    scale, offset = np.asarray(pixel_scale, np.float32), np.asarray(pixel_offset, np.float32)
    pa, pb = pixels_a * scale - offset, pixels_b * scale - offset

    def patch_of(p: np.ndarray) -> np.ndarray:
        cells = np.floor(p / PAPER_PATCH_SIZE).astype(np.int64)
        return cells[:, 1] * (width // PAPER_PATCH_SIZE) + cells[:, 0]

    inside = np.all((pa >= 0) & (pa < (width, height)) & (pb >= 0) & (pb < (width, height)), 1)
    pa, pb, ratio = pa[inside], pb[inside], ratio[inside]
    patch_a, patch_b = patch_of(pa), patch_of(pb)
    keep = np.arange(len(ratio))
    for patch in (patch_a, patch_b):
        order = keep[np.lexsort((ratio[keep], patch[keep]))]
        keep = np.sort(order[_run_starts(patch[order])])
    return patch_a[keep], patch_b[keep], pa[keep], pb[keep], ratio[keep]


def _components(edges: np.ndarray, num_nodes: int) -> np.ndarray:
    """Connected-component label [num_nodes] (the smallest node id) of an edge list [E, 2]."""
    labels = np.arange(num_nodes)
    while True:
        low = np.minimum(labels[edges[:, 0]], labels[edges[:, 1]])
        new = labels.copy()
        np.minimum.at(new, edges[:, 0], low)
        np.minimum.at(new, edges[:, 1], low)
        new = new[new]  # pointer jumping: a label's label lies in the same component
        if np.array_equal(new, labels):
            return labels
        labels = new


def bundle_tracks(
    table: BundleTable,
    query: int,
    image_hw: tuple[int, int],
    config: BundleConfig,
    pixel_scale: tuple[float, float] = (1.0, 1.0),
    pixel_offset: tuple[float, float] = (0.0, 0.0),
) -> dict[str, np.ndarray]:
    """The fixed-shape match table of the bundle of frame ``query`` (host NumPy).

    Bundle slot 0 is the query, slots 1..k its neighbours best first; a missing neighbour
    repeats the query with ``bundle_valid`` False. Tracks join patch-level matches of every
    cached pair inside the bundle (query-neighbour and neighbour-neighbour); a track that would
    hold two patches of one image is dropped, and tracks need two observations. Longer tracks
    come first (ties in a fixed order seeded by ``query``); T = ``config.max_tracks`` rows.

    Returns bundle_index [n] int32, bundle_valid [n] bool, tracks [T, n] int32 (patch index,
    0 where unobserved), track_pixels [T, n, 2] float32 (matched pixel in the network image),
    track_mask [T, n] bool.
    """
    n, num_tracks = table.bundle_size, config.max_tracks
    if not 0 <= query < len(table.names):
        raise IndexError(f"query {query} outside the {len(table.names)} frames of the table")
    neighbours = table.neighbours[query]
    bundle_index = np.r_[query, np.where(neighbours >= 0, neighbours, query)].astype(np.int32)
    bundle_valid = np.r_[True, neighbours >= 0]
    patches = (image_hw[0] // PAPER_PATCH_SIZE) * (image_hw[1] // PAPER_PATCH_SIZE)
    ends, pixels, ratios = [], [], []
    for s in range(n):
        for r in range(s + 1, n):
            if not (bundle_valid[s] and bundle_valid[r]):
                continue
            matches = table.pair_matches(int(bundle_index[s]), int(bundle_index[r]))
            patch_s, patch_r, px_s, px_r, ratio = downsample_to_patches(
                *matches, image_hw, pixel_scale, pixel_offset
            )
            ends.append(np.stack([s * patches + patch_s, r * patches + patch_r], -1))
            pixels.append(np.stack([px_s, px_r], 1))
            ratios.append(ratio)
    tracks = np.zeros((num_tracks, n), np.int32)
    track_pixels = np.zeros((num_tracks, n, 2), np.float32)
    track_mask = np.zeros((num_tracks, n), bool)
    out = dict(bundle_index=bundle_index, bundle_valid=bundle_valid, tracks=tracks)
    out.update(track_pixels=track_pixels, track_mask=track_mask)
    if not ends or not sum(len(r) for r in ratios):
        return out
    ends, pixels = np.concatenate(ends), np.concatenate(pixels).reshape(-1, 2)
    ratios = np.repeat(np.concatenate(ratios), 2)
    nodes, local = np.unique(ends.reshape(-1), return_inverse=True)
    labels = _components(local.reshape(-1, 2), len(nodes))
    # A patch matched in several pairs keeps the pixel of its best-ratio match.
    order = np.lexsort((ratios, local))
    best = order[_run_starts(local[order])]
    node_pixels = np.zeros((len(nodes), 2), np.float32)
    node_pixels[local[best]] = pixels[best]
    slot = nodes // patches
    component, component_of = np.unique(labels, return_inverse=True)
    size = np.bincount(component_of)
    slots_seen = np.bincount(np.unique(component_of * n + slot) // n, minlength=len(component))
    usable = (size == slots_seen) & (size >= 2)
    tie_break = np.random.default_rng(query).permutation(len(component))
    ranked = np.lexsort((tie_break, -size))
    ranked = ranked[usable[ranked]][:num_tracks]
    row_of = np.full(len(component), -1)
    row_of[ranked] = np.arange(len(ranked))
    rows = row_of[component_of]
    kept = rows >= 0
    tracks[rows[kept], slot[kept]] = nodes[kept] % patches
    track_pixels[rows[kept], slot[kept]] = node_pixels[kept]
    track_mask[rows[kept], slot[kept]] = True
    return out


def bundle_batch(
    frame_indices: np.ndarray,
    table: BundleTable,
    image_hw: tuple[int, int],
    config: BundleConfig,
    pixel_scale: tuple[float, float] = (1.0, 1.0),
    pixel_offset: tuple[float, float] = (0.0, 0.0),
) -> dict[str, np.ndarray]:
    """:func:`bundle_tracks` of each query in ``frame_indices [B]``, stacked: bundle_index
    [B, n] int32, bundle_valid [B, n] bool, tracks [B, T, n] int32, track_pixels [B, T, n, 2]
    float32, track_mask [B, T, n] bool. Gather images/poses/K of ``bundle_index`` from the
    data pipeline; ``pixel_scale`` and ``pixel_offset`` map the cached images' pixels to the
    network's (:func:`downsample_to_patches`)."""
    indices = np.asarray(frame_indices).reshape(-1)
    per_query = [
        bundle_tracks(table, int(i), image_hw, config, pixel_scale, pixel_offset)
        for i in indices.tolist()
    ]
    return {name: np.stack([b[name] for b in per_query]) for name in per_query[0]}


def table_stats(
    table: BundleTable,
    image_hw: tuple[int, int],
    config: BundleConfig,
    pixel_scale: tuple[float, float] = (1.0, 1.0),
    pixel_offset: tuple[float, float] = (0.0, 0.0),
) -> dict[str, float]:
    """Summary numbers of a scene's bundles (for logs and docs; builds every bundle once)."""
    counts = np.diff(table.offsets)
    indices = np.arange(len(table.names))
    batch = bundle_batch(indices, table, image_hw, config, pixel_scale, pixel_offset)
    lengths = batch["track_mask"].sum(-1)  # [N, T]
    tracks = (lengths >= 2).sum(-1)
    return {
        "frames": len(table.names),
        "pairs": len(table.pairs),
        "missing_neighbours": int((table.neighbours < 0).sum()),
        "matches_per_pair_median": float(np.median(counts)) if len(counts) else 0.0,
        "matches_per_pair_p10": float(np.percentile(counts, 10)) if len(counts) else 0.0,
        "pairs_without_matches": int((counts == 0).sum()),
        "tracks_per_bundle_median": float(np.median(tracks)),
        "tracks_per_bundle_max": int(tracks.max()),
        "observations_per_track_mean": float(lengths[lengths >= 2].mean()) if tracks.any() else 0.0,
    }
