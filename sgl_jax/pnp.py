"""Camera pose from 2D-3D correspondences: OpenCV PnP + RANSAC on the host.

Owns :class:`PnPResult`, :func:`solve_pnp_ransac_host` (NumPy in, NumPy out, never raises on
bad correspondences), :func:`solve_batch_host` (the same over a batch of problems, on a thread
pool: the one host driver every batched caller uses) and :func:`solve_pnp_ransac`, its traced
twin that reaches the host through ``jax.pure_callback`` (works under ``jax.jit``; under
``jax.vmap`` one host call solves the whole batch with :func:`solve_batch_host`).

Steps: ``cv2.solvePnPRansac`` with the minimal solver named by ``PnPConfig.ransac_method``,
then ``cv2.solvePnPRefineLM`` on the RANSAC inliers and again on the correspondences within
each ``PnPConfig.refine_shrink`` fraction of the threshold in turn, then the inlier mask
recomputed from the refined pose (reprojection error below the threshold and in front of the
camera) over all valid correspondences. Too few valid points, a degenerate set or an OpenCV
failure gives ``success = False``, the identity pose and an empty inlier mask. Poses are world-
to-camera (see :mod:`sgl_jax.geometry`); 2D points are pixel-centre coordinates, as
:func:`sgl_jax.keypoints.select_keypoints` returns them.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax.config import PnPConfig

DEFAULT_WORKERS = 4  # host threads of a batched solve (OpenCV releases the GIL)
RANSAC_METHODS = {
    "p3p": cv2.SOLVEPNP_P3P,
    "ap3p": cv2.SOLVEPNP_AP3P,
    "sqpnp": cv2.SOLVEPNP_SQPNP,
    "epnp": cv2.SOLVEPNP_EPNP,
}


class PnPResult(NamedTuple):
    """A pose estimate; identity pose with ``success = False`` when PnP failed."""

    R: jax.Array | np.ndarray  # [3, 3] world-to-camera rotation
    t: jax.Array | np.ndarray  # [3] world-to-camera translation (metres)
    cam_to_world: jax.Array | np.ndarray  # [4, 4]
    inlier_mask: jax.Array | np.ndarray  # [N] bool
    num_inliers: jax.Array | np.ndarray  # [] int32
    success: jax.Array | np.ndarray  # [] bool


def _failure(n: int, dtype=np.float64) -> PnPResult:
    return PnPResult(
        R=np.eye(3, dtype=dtype),
        t=np.zeros(3, dtype),
        cam_to_world=np.eye(4, dtype=dtype),
        inlier_mask=np.zeros(n, bool),
        num_inliers=np.int32(0),
        success=np.bool_(False),
    )


def _reprojection_inliers(points3d, points2d, valid, K, rvec, tvec, threshold):
    R, _ = cv2.Rodrigues(rvec)
    cam = points3d @ R.T + tvec.reshape(1, 3)
    in_front = cam[:, 2] > 1e-6
    z = np.where(in_front, cam[:, 2], 1.0)
    uv = (cam[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
    error = np.linalg.norm(uv - points2d, axis=1)
    return valid & in_front & (error < threshold)


def solve_pnp_ransac_host(
    points3d: np.ndarray,
    points2d: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    config: PnPConfig | None = None,
) -> PnPResult:
    """World-to-camera pose of ``points3d [N, 3]`` seen at ``points2d [N, 2]`` (pixels).

    ``mask [N]`` bool selects the correspondences to use; ``K [3, 3]``. NumPy float64 out.
    """
    config = config or PnPConfig()
    points3d = np.asarray(points3d, np.float64).reshape(-1, 3)
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    mask = np.asarray(mask, bool).reshape(-1)
    K = np.asarray(K, np.float64).reshape(3, 3)
    n = points3d.shape[0]
    if points2d.shape[0] != n or mask.shape[0] != n:
        raise ValueError(
            f"points3d {points3d.shape}, points2d {points2d.shape} and mask {mask.shape} "
            "must have the same length"
        )
    if config.ransac_method not in RANSAC_METHODS:
        raise ValueError(
            f"PnPConfig.ransac_method={config.ransac_method!r}; use one of {sorted(RANSAC_METHODS)}"
        )
    valid = mask & np.all(np.isfinite(points3d), 1) & np.all(np.isfinite(points2d), 1)
    valid &= bool(np.all(np.isfinite(K)))
    index = np.flatnonzero(valid)
    if index.size < max(config.min_points, 4):
        return _failure(n)
    obj, img = points3d[index], points2d[index]
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj,
            img,
            K,
            None,
            iterationsCount=config.iterations,
            reprojectionError=config.inlier_threshold_px,
            confidence=config.confidence,
            flags=RANSAC_METHODS[config.ransac_method],
        )
        if not ok or inliers is None or len(inliers) < config.min_points:
            return _failure(n)
        if config.refine:
            inl = inliers.reshape(-1)
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
            everywhere = np.ones(len(obj), bool)
            for fraction in config.refine_shrink:
                threshold = fraction * config.inlier_threshold_px
                keep = _reprojection_inliers(obj, img, everywhere, K, rvec, tvec, threshold)
                if keep.sum() < config.min_points:
                    break
                rvec, tvec = cv2.solvePnPRefineLM(obj[keep], img[keep], K, None, rvec, tvec)
    except cv2.error:
        return _failure(n)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return _failure(n)
    inlier_mask = _reprojection_inliers(
        points3d, points2d, valid, K, rvec, tvec, config.inlier_threshold_px
    )
    num_inliers = int(inlier_mask.sum())
    if num_inliers < config.min_points:
        return _failure(n)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = R.T
    cam_to_world[:3, 3] = -R.T @ t
    return PnPResult(
        R=R,
        t=t,
        cam_to_world=cam_to_world,
        inlier_mask=inlier_mask,
        num_inliers=np.int32(num_inliers),
        success=np.bool_(True),
    )


def solve_batch_host(
    points3d: np.ndarray,
    points2d: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    config: PnPConfig | None = None,
    workers: int = DEFAULT_WORKERS,
) -> tuple[PnPResult, np.ndarray]:
    """:func:`solve_pnp_ransac_host` over any leading batch shape ``S``, on a thread pool.

    ``points3d [*S, N, 3]``, ``points2d [*S, N, 2]``, ``mask [*S, N]``, ``K [*S, 3, 3]``;
    returns a :class:`PnPResult` of float64 arrays with leading shape ``S`` and each problem's
    solve time in ms ``[*S]``. OpenCV releases the GIL, so ``workers`` threads solve in
    parallel; the results do not depend on their number or order (RANSAC is seeded per call).
    """
    config = config or PnPConfig()
    points3d, points2d = np.asarray(points3d), np.asarray(points2d)
    mask, K = np.asarray(mask), np.asarray(K)
    shape = points3d.shape[:-2]
    n = points3d.shape[-2]
    if points2d.shape[:-1] != shape + (n,) or mask.shape != shape + (n,):
        raise ValueError(
            f"points3d {points3d.shape}, points2d {points2d.shape} and mask {mask.shape} "
            "must share the batch shape and N"
        )
    K = np.broadcast_to(K, shape + (3, 3))
    problems = (
        points3d.reshape(-1, n, 3),
        points2d.reshape(-1, n, 2),
        mask.reshape(-1, n),
        K.reshape(-1, 3, 3),
    )

    def timed(index: int) -> tuple[PnPResult, float]:
        start = time.perf_counter()
        result = solve_pnp_ransac_host(*(a[index] for a in problems), config)
        return result, 1000.0 * (time.perf_counter() - start)

    count = problems[0].shape[0]
    if workers <= 1 or count <= 1:
        solved = [timed(i) for i in range(count)]
    else:
        with ThreadPoolExecutor(max_workers=min(workers, count)) as pool:
            solved = list(pool.map(timed, range(count)))
    if not solved:  # an empty batch: arrays of the right shapes and dtypes, no rows
        template = _failure(n)
        empty = [np.zeros(shape + np.shape(f), np.asarray(f).dtype) for f in template]
        return PnPResult(*empty), np.zeros(shape)
    results = [result for result, _ in solved]
    fields = [
        np.stack(values).reshape(shape + np.shape(values[0]))
        for values in zip(*results, strict=True)
    ]
    return PnPResult(*fields), np.asarray([ms for _, ms in solved]).reshape(shape)


def solve_pnp_ransac_timed(
    points3d: jax.Array,
    points2d: jax.Array,
    mask: jax.Array,
    K: jax.Array,
    config: PnPConfig | None = None,
    workers: int = DEFAULT_WORKERS,
) -> tuple[PnPResult, jax.Array, jax.Array]:
    """:func:`solve_pnp_ransac` that also returns each problem's solve time in ms ``[]`` and
    the wall time of the host call that solved it ``[]`` (the same for all problems of a
    batch), for evaluation's timings."""
    config = config or PnPConfig()
    chex.assert_rank([points3d, points2d, mask, K], [2, 2, 1, 2])
    chex.assert_shape(K, (3, 3))
    n = points3d.shape[0]
    chex.assert_shape([points3d, points2d, mask], [(n, 3), (n, 2), (n,)])

    # The traced result's dtypes, one per PnPResult field, and its per-problem shapes.
    dtypes = PnPResult(np.float32, np.float32, np.float32, np.bool_, np.int32, np.bool_)
    field_shapes = PnPResult((3, 3), (3,), (4, 4), (n,), (), ())

    def host(p3, p2, m, k):
        start = time.perf_counter()
        result, solve_ms = solve_batch_host(p3, p2, m, k, config, workers)
        call_ms = np.full(solve_ms.shape, 1000.0 * (time.perf_counter() - start), np.float32)
        cast = PnPResult(*(np.asarray(f, d) for f, d in zip(result, dtypes, strict=True)))
        return cast, np.asarray(solve_ms, np.float32), call_ms

    timing = jax.ShapeDtypeStruct((), jnp.float32)
    shapes = (
        PnPResult(*(jax.ShapeDtypeStruct(s, d) for s, d in zip(field_shapes, dtypes, strict=True))),
        timing,
        timing,
    )
    # broadcast_all: under vmap the host gets the whole batch at once (every argument with
    # the full batch shape) and solves it on its thread pool.
    return jax.pure_callback(
        host,
        shapes,
        points3d.astype(jnp.float32),
        points2d.astype(jnp.float32),
        mask.astype(jnp.bool_),
        K.astype(jnp.float32),
        vmap_method="broadcast_all",
    )


def solve_pnp_ransac(
    points3d: jax.Array,
    points2d: jax.Array,
    mask: jax.Array,
    K: jax.Array,
    config: PnPConfig | None = None,
    workers: int = DEFAULT_WORKERS,
) -> PnPResult:
    """:func:`solve_pnp_ransac_host` callable from traced code; float32 pose, fixed shapes.

    ``points3d [N, 3]``, ``points2d [N, 2]``, ``mask [N]`` bool, ``K [3, 3]``; ``config`` and
    ``workers`` are static. Under ``jax.vmap`` (any number of times) one host call receives
    the whole batch and solves it with :func:`solve_batch_host` on ``workers`` threads.
    """
    return solve_pnp_ransac_timed(points3d, points2d, mask, K, config, workers)[0]
