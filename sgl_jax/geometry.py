"""Geometry conventions and the small camera maths every other module uses.

Conventions (stated here once; every module follows them):

* **Poses.** A pose ``(R, t)`` is **world-to-camera**: ``x_cam = R @ x_world + t``. The
  **camera-to-world** 4x4 matrix ``T = [[R^T, -R^T t], [0, 1]]`` is what 7-Scenes stores; its
  last column is the camera centre ``c = -R^T t`` in world coordinates. Data records carry
  camera-to-world matrices (``cam_to_world``, ``[4, 4]`` float64); PnP returns both forms.
* **Camera frame.** OpenCV: x right, y down, z forward (points in front have z > 0).
* **Pixels.** Image coordinates are continuous with the top-left *corner* of the image at
  (0, 0), x to the right (column), y down (row). The **centre** of pixel (column i, row j) is
  at ``(i + 0.5, j + 0.5)``. ``K`` maps camera points to these continuous coordinates (a 640 px
  wide image with cx = 320 has its principal point on the image's centre line). Every 2D point
  given to PnP, and every reprojection error in the losses, uses pixel centres.
* **Patches.** Output cell (v, u) (row v, column u) of the network covers pixels
  ``[8u, 8u + 8) x [8v, 8v + 8)``. Its confidence channel ``k`` (0..63) is the pixel at row
  ``k // 8`` and column ``k % 8`` inside the patch (row-major), i.e. offset
  ``(x, y) = (k % 8, k // 8)``. See :func:`patch_pixel_offsets`.
* **Quaternions** are ``(w, x, y, z)``, unit norm, Hamilton convention.
* **Units**: metres for scene coordinates and translations; errors are reported in cm / deg.

Functions take and return ``jax.numpy`` arrays and are jit/vmap/grad friendly; they also accept
NumPy inputs.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

PIXEL_CENTER_OFFSET = 0.5  # centre of pixel index i is at coordinate i + 0.5


def patch_pixel_offsets(patch_size: int = 8) -> jnp.ndarray:
    """Offsets ``[P*P, 2]`` (x, y) of each confidence channel's pixel inside its patch."""
    k = jnp.arange(patch_size * patch_size)
    return jnp.stack([k % patch_size, k // patch_size], axis=-1)


def patch_origins(grid_h: int, grid_w: int, patch_size: int = 8) -> jnp.ndarray:
    """Top-left pixel ``[grid_h, grid_w, 2]`` (x, y) of each patch (the paper's Coarse_uv)."""
    ys, xs = jnp.meshgrid(jnp.arange(grid_h), jnp.arange(grid_w), indexing="ij")
    return jnp.stack([xs, ys], axis=-1) * patch_size


def patch_pixel_centers(grid_h: int, grid_w: int, patch_size: int = 8) -> jnp.ndarray:
    """Centres ``[grid_h, grid_w, P*P, 2]`` (x, y) of every pixel of every patch, channel order."""
    origins = patch_origins(grid_h, grid_w, patch_size)[:, :, None, :]
    return (origins + patch_pixel_offsets(patch_size)[None, None]).astype(
        jnp.float32
    ) + PIXEL_CENTER_OFFSET


def pixel_centers(height: int, width: int) -> jnp.ndarray:
    """Centres ``[H, W, 2]`` (x, y) of all pixels of an image."""
    ys, xs = jnp.meshgrid(jnp.arange(height), jnp.arange(width), indexing="ij")
    return jnp.stack([xs, ys], axis=-1).astype(jnp.float32) + PIXEL_CENTER_OFFSET


def transform(R: jnp.ndarray, t: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """``R @ p + t`` for points ``[..., 3]``; R ``[3, 3]``, t ``[3]``."""
    return jnp.einsum("ij,...j->...i", R, points) + t


def project(K: jnp.ndarray, points_cam: jnp.ndarray, min_depth: float = 1e-6) -> jnp.ndarray:
    """Pixel coordinates ``[..., 2]`` of camera-frame points ``[..., 3]`` (depth clamped)."""
    z = jnp.maximum(points_cam[..., 2:3], min_depth)
    uvw = jnp.einsum("ij,...j->...i", K, points_cam / z)
    return uvw[..., :2]


def backproject(K: jnp.ndarray, pixels: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
    """Camera-frame points ``[..., 3]`` of pixels ``[..., 2]`` at z-depth ``[...]``."""
    ones = jnp.ones_like(pixels[..., :1])
    rays = jnp.einsum("ij,...j->...i", jnp.linalg.inv(K), jnp.concatenate([pixels, ones], -1))
    return rays * depth[..., None]


def world_to_cam_from_matrix(cam_to_world: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """World-to-camera ``(R [3, 3], t [3])`` of a camera-to-world ``[4, 4]`` matrix."""
    R = cam_to_world[:3, :3].T
    t = -R @ cam_to_world[:3, 3]
    return R, t


def cam_to_world_matrix(R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
    """Camera-to-world ``[4, 4]`` of a world-to-camera pose."""
    top = jnp.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype)], axis=0)


def camera_center(R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
    """Camera centre ``[3]`` in world coordinates of a world-to-camera pose."""
    return -R.T @ t


def quaternion_to_rotation(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation ``[3, 3]`` of a quaternion ``[4]`` (w, x, y, z); normalised first."""
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def skew(v: jnp.ndarray) -> jnp.ndarray:
    """The cross-product matrix ``[3, 3]`` of ``v [3]``."""
    zero = jnp.zeros_like(v[0])
    return jnp.array([[zero, -v[2], v[1]], [v[2], zero, -v[0]], [-v[1], v[0], zero]])


def so3_exp(omega: jnp.ndarray) -> jnp.ndarray:
    """Rotation ``[3, 3]`` of an axis-angle vector ``[3]`` (Rodrigues), smooth at zero."""
    theta_sq = jnp.sum(omega * omega)
    small = theta_sq < 1e-8
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    a = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta_sq / 24.0, (1.0 - jnp.cos(theta)) / safe_sq)
    W = skew(omega)
    return jnp.eye(3, dtype=omega.dtype) + a * W + b * (W @ W)


def rotation_angle(R_a: jnp.ndarray, R_b: jnp.ndarray) -> jnp.ndarray:
    """Angle (radians) of ``R_a^T R_b``: arccos((trace - 1) / 2), stable near 0 and pi.

    Computed as atan2(|axis part|, trace part), which equals the arccos form but has finite
    gradients at zero error (arccos' derivative is infinite at 1).
    """
    D = R_a.T @ R_b
    cos_part = (jnp.trace(D) - 1.0) / 2.0
    axis = jnp.stack([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 2.0
    sin_sq = jnp.sum(axis * axis)
    sin_part = jnp.sqrt(jnp.where(sin_sq > 1e-20, sin_sq, 1e-20))
    return jnp.arctan2(sin_part, cos_part)


def rotation_error_deg(R_gt: jnp.ndarray, R: jnp.ndarray) -> jnp.ndarray:
    """Rotation error in degrees between two rotations (either convention, same for both)."""
    return jnp.degrees(rotation_angle(R_gt, R))


def optical_axis_twist_deg(R: jnp.ndarray) -> jnp.ndarray:
    """The twist (degrees, in (-180, 180]) of rotation ``R`` [3, 3] about the camera's z axis.

    The swing-twist split ``R = swing @ twist``, twist about z and swing about an axis in the
    x-y plane, read from the quaternion: twist = 2 atan2(q_z, q_w) = 2 atan2(R[1, 0] -
    R[0, 1], 1 + trace R). It is the in-plane ("roll") part of a relative camera rotation, the
    part an image rotation (the training augmentation) reproduces.
    """
    return jnp.degrees(2.0 * jnp.arctan2(R[1, 0] - R[0, 1], 1.0 + jnp.trace(R)))


def validate_intrinsics(K: np.ndarray) -> None:
    """Raises ``ValueError`` unless ``K`` is a finite 3x3 pinhole matrix with positive focals."""
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("K has non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise ValueError(f"K's last row must be [0, 0, 1] and K[1, 0] zero, got\n{K}")


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The ``[3, 3]`` float64 pinhole matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
