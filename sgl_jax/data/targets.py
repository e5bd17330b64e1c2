"""Ground-truth scene coordinates from depth and pose, arranged per network patch.

``patch_targets`` gives, for output cell (v, u) and confidence channel k, the world point seen
by the centre of pixel (x, y) = (8u + k % 8, 8v + k // 8) — the channel order of
``sgl_jax.geometry``. Functions accept NumPy arrays (host pipeline) or JAX arrays (then they
trace: jit/vmap-able).
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax.geometry import PIXEL_CENTER_OFFSET


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def scene_coordinates(depth, K, cam_to_world):
    """World points [H, W, 3] float32 and validity [H, W] bool of a depth map.

    depth [H, W] metres (0 = invalid) in the camera of ``K`` [3, 3] (the pinhole form
    ``geometry.validate_intrinsics`` accepts: last row [0, 0, 1], K[1, 0] = 0, skew allowed);
    cam_to_world [4, 4]. Each pixel is back-projected through its centre (x + 0.5, y + 0.5).
    """
    chex.assert_rank(depth, 2)
    chex.assert_shape(K, (3, 3))
    chex.assert_shape(cam_to_world, (4, 4))
    xp = _xp(depth, K, cam_to_world)
    height, width = depth.shape
    K = xp.asarray(K).astype(xp.float32)
    pose = xp.asarray(cam_to_world).astype(xp.float32)
    offset = xp.float32(PIXEL_CENTER_OFFSET)
    # The ray through each pixel at unit depth, K^-1 p written out elementwise: the same
    # float32 arithmetic on the host and in the jitted step, with no matrix product that a GPU
    # would round to TF32 (1e-3 relative: millimetres at a few metres).
    y_cam = (xp.arange(height, dtype=xp.float32)[:, None] + offset - K[1, 2]) / K[1, 1]
    x_cam = xp.arange(width, dtype=xp.float32)[None, :] + offset - K[0, 2] - K[0, 1] * y_cam
    x_cam = x_cam / K[0, 0]
    z = depth.astype(xp.float32)
    R, centre = pose[:3, :3], pose[:3, 3]
    points = xp.stack(
        [(R[i, 0] * x_cam + R[i, 1] * y_cam + R[i, 2]) * z + centre[i] for i in range(3)],
        axis=-1,
    )
    valid = depth > 0
    return xp.where(valid[..., None], points, xp.float32(0.0)), valid


def to_patches(array, patch_size: int = 8):
    """[H, W, ...] -> [H/P, W/P, P*P, ...] in channel order (k = row * P + col in the patch).

    Rows/columns beyond the last whole patch are cropped (bottom/right).
    """
    grid_h, grid_w = array.shape[0] // patch_size, array.shape[1] // patch_size
    rest = array.shape[2:]
    cropped = array[: grid_h * patch_size, : grid_w * patch_size]
    blocks = cropped.reshape((grid_h, patch_size, grid_w, patch_size) + rest)
    order = (0, 2, 1, 3) + tuple(range(4, 4 + len(rest)))
    return blocks.transpose(order).reshape((grid_h, grid_w, patch_size * patch_size) + rest)


def patch_targets(depth, K, cam_to_world, patch_size: int = 8):
    """(coords [h, w, P*P, 3] float32 world, valid [h, w, P*P] bool) of a depth map.

    depth [H, W] float32 metres in the colour camera (0 = invalid); K [3, 3]; cam_to_world
    [4, 4]; h = H // P, w = W // P. Invalid targets hold 0 and valid False.
    """
    points, valid = scene_coordinates(depth, K, cam_to_world)
    return to_patches(points, patch_size), to_patches(valid, patch_size)


def batch_targets(batch: dict, patch_size: int = 8) -> dict:
    """``batch`` with the patch targets of its depth maps added (JAX, jit/vmap-able).

    batch: "depth" [..., H, W] float32 (0 = no target), "K" [..., 3, 3], "cam_to_world"
    [..., 4, 4] over any leading axes; adds "coords" [..., h, w, P*P, 3] float32 and "valid"
    [..., h, w, P*P] bool. Training batches carry depth (4 bytes a pixel, not 12 + 1) and the
    jitted steps back-project it: the host's batch assembly shares the cores with the step.
    """
    depth = jnp.asarray(batch["depth"])
    lead, (height, width) = depth.shape[:-2], depth.shape[-2:]
    per_image = jax.vmap(functools.partial(patch_targets, patch_size=patch_size))
    coords, valid = per_image(
        depth.reshape(-1, height, width),
        jnp.reshape(batch["K"], (-1, 3, 3)),
        jnp.reshape(batch["cam_to_world"], (-1, 4, 4)),
    )
    unflat = lambda a: a.reshape(lead + a.shape[1:])  # noqa: E731
    return {**batch, "coords": unflat(coords), "valid": unflat(valid)}


def splat_nearest(x: np.ndarray, y: np.ndarray, z: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Depth map [H, W] float32 (0 = empty) of points at integer pixels (x, y) with depth z.

    Points outside the image are dropped; where several share a pixel the nearest wins.
    """
    width, height = size
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height) & (z > 0)
    out = np.full(height * width, np.inf)
    np.minimum.at(out, y[inside] * width + x[inside], z[inside])
    out[np.isinf(out)] = 0.0
    return out.reshape(height, width).astype(np.float32)


def sparse_depth(
    pixels: np.ndarray, points: np.ndarray, cam_to_world: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    """Depth [H, W] float32 of SfM points [M, 3] measured at pixels [M, 2] (x, y), 0 elsewhere.

    Each point's camera depth goes to the pixel containing its measurement, so the target
    derived from it back-projects through that pixel's centre (within half a pixel of the
    measurement).
    """
    R, centre = cam_to_world[:3, :3], cam_to_world[:3, 3]
    z = (np.asarray(points, np.float64) - centre) @ R[:, 2]
    cells = np.floor(np.asarray(pixels, np.float64)).astype(np.int64)
    return splat_nearest(cells[:, 0], cells[:, 1], z, size)


def mean_scene_coordinate(frames, max_frames: int = 50) -> np.ndarray:
    """Mean [3] float64 of the valid scene coordinates of up to ``max_frames`` evenly spaced
    frames of a FrameList (dense depth, else sparse points): the network's ``scene_center``."""
    indices = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).astype(int))
    total, count = np.zeros(3), 0
    for index in indices:
        frame = frames[index]
        if frame.depth is not None:
            points, valid = scene_coordinates(frame.depth, frame.K, frame.cam_to_world)
            selected = points[valid].astype(np.float64)
        elif frame.sparse_points is not None:
            selected = frame.sparse_points
        else:
            continue
        total += selected.sum(axis=0)
        count += len(selected)
    if count == 0:
        raise ValueError(
            "no valid scene coordinates in the sampled frames (no depth, no SfM points)"
        )
    return total / count
