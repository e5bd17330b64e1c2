"""Augmentation: random scale, in-plane rotation and colour jitter with consistent geometry.

A scale s and an in-plane rotation theta make a new pinhole camera: the same centre, rotated
by theta about its optical axis (pose ``cam_to_world @ Rz^T``), with focals scaled by s and
the principal point where the source image centre lands (plus a random crop offset). The image
map is then the affine ``p' = K' Rz K^-1 p`` (pixel-centre coordinates). Depth is warped with
nearest sampling (z-depth is unchanged by a rotation about the optical axis), and targets are
recomputed from it with the new K and pose, so every target reprojects exactly onto its pixel
centre. The output has a fixed size (crop/pad; padding is invalid).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from sgl_jax.config import DataConfig
from sgl_jax.geometry import PIXEL_CENTER_OFFSET, intrinsics


@dataclasses.dataclass(frozen=True)
class Warp:
    """A camera change: ``affine`` [2, 3] maps source to output pixel coordinates (centre
    convention); ``K`` [3, 3] and ``cam_to_world`` [4, 4] float64 describe the new camera."""

    affine: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    scale: float
    size: tuple[int, int]


def output_size(config: DataConfig, patch_size: int = 8) -> tuple[int, int]:
    """(W, H) of training images: the configured size cropped to whole patches."""
    width = config.image_width // patch_size * patch_size
    height = config.image_height // patch_size * patch_size
    if width == 0 or height == 0:
        raise ValueError(f"image size {config.image_width}x{config.image_height} < one patch")
    return width, height


def sample_warp(
    rng: np.random.Generator | None,
    K: np.ndarray,
    cam_to_world: np.ndarray,
    in_size: tuple[int, int],
    out_size: tuple[int, int],
    config: DataConfig,
) -> Warp:
    """The camera change for one frame; ``rng=None`` gives the plain resize + centre crop.

    The base scale fills the output with the source (aspect kept); augmentation multiplies it
    by a log-uniform factor in [aug_scale_min, aug_scale_max], rotates by up to
    +-aug_rotation_deg and shifts the crop uniformly within the overhang.
    """
    base = max(out_size[0] / in_size[0], out_size[1] / in_size[1])
    scale, theta, shift = base, 0.0, np.zeros(2)
    if rng is not None:
        low, high = np.log(config.aug_scale_min), np.log(config.aug_scale_max)
        scale = base * float(np.exp(rng.uniform(low, high)))
        theta = float(np.radians(rng.uniform(-config.aug_rotation_deg, config.aug_rotation_deg)))
        overhang = np.maximum(scale * np.asarray(in_size, float) - np.asarray(out_size, float), 0)
        shift = rng.uniform(-0.5, 0.5, size=2) * overhang
    c, s = np.cos(theta), np.sin(theta)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if K[0, 1] != 0:
        raise ValueError("augmentation needs K without skew (K[0, 1] == 0)")
    # p' = K' Rz K^-1 p = M (p - c) + c' with M = diag(s fx, s fy) Rot(theta) diag(1/fx, 1/fy)
    M = np.array([[scale * c, -scale * s * fx / fy], [scale * s * fy / fx, scale * c]])
    source_centre = np.asarray(in_size, float) / 2.0
    new_centre = np.asarray(out_size, float) / 2.0 + shift - M @ (source_centre - [cx, cy])
    affine = np.concatenate([M, (new_centre - M @ [cx, cy])[:, None]], axis=1)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    new_pose = cam_to_world.copy()
    new_pose[:3, :3] = cam_to_world[:3, :3] @ Rz.T
    new_K = intrinsics(scale * fx, scale * fy, new_centre[0], new_centre[1])
    return Warp(affine=affine, K=new_K, cam_to_world=new_pose, scale=scale, size=tuple(out_size))


def _index_affine(affine: np.ndarray) -> np.ndarray:
    """The affine in OpenCV's convention, where pixel (i, j) has its centre at (i, j)."""
    shift = PIXEL_CENTER_OFFSET * (affine[:, :2].sum(axis=1) - 1.0)
    return np.concatenate([affine[:, :2], (affine[:, 2] + shift)[:, None]], axis=1)


def warp_image(image: np.ndarray, warp: Warp) -> np.ndarray:
    """[H, W, 3] uint8 -> [H', W', 3] uint8 (bilinear; blurred first when shrinking)."""
    if warp.scale < 1.0:
        # Gaussian prefilter so that shrinking does not alias (sigma of the lost bandwidth)
        sigma = 0.5 * np.sqrt(1.0 / warp.scale**2 - 1.0)
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=sigma)
    return cv2.warpAffine(
        image,
        _index_affine(warp.affine),
        warp.size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def warp_depth(depth: np.ndarray, warp: Warp) -> np.ndarray:
    """[H, W] float32 -> [H', W'] float32 with nearest sampling; outside is 0 (invalid)."""
    return cv2.warpAffine(
        depth,
        _index_affine(warp.affine),
        warp.size,
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def warp_pixels(
    pixels: np.ndarray,
    K: np.ndarray,
    cam_to_world: np.ndarray,
    new_K: np.ndarray,
    new_cam_to_world: np.ndarray,
) -> np.ndarray:
    """Pixels [M, 2] (x, y) moved from camera (K, cam_to_world) to the augmented camera of the
    same centre (new_K, new_cam_to_world): ``p' = K' R'^T R K^-1 p``, the affine of
    :func:`sample_warp` (the rotation is about the optical axis, so z stays 1)."""
    rotation = np.asarray(new_cam_to_world)[:3, :3].T @ np.asarray(cam_to_world)[:3, :3]
    H = np.asarray(new_K, np.float64) @ rotation @ np.linalg.inv(np.asarray(K, np.float64))
    points = np.asarray(pixels, np.float64).reshape(-1, 2)
    moved = points @ H[:2, :2].T + H[:2, 2]
    return moved.astype(np.float32)


def jitter_colors(image: np.ndarray, rng: np.random.Generator, config: DataConfig) -> np.ndarray:
    """Brightness, contrast and saturation jitter of [H, W, 3] uint8 (factors 1 +- aug_*)."""
    brightness, contrast, saturation = (
        rng.uniform(1.0 - a, 1.0 + a)
        for a in (config.aug_brightness, config.aug_contrast, config.aug_saturation)
    )
    pixels = image.astype(np.float32) * np.float32(brightness)
    grey = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY)  # BT.601 luma
    pixels = (pixels - grey.mean()) * np.float32(contrast) + grey.mean()
    grey = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY)[..., None]
    pixels = (pixels - grey) * np.float32(saturation) + grey
    return np.clip(np.round(pixels), 0, 255).astype(np.uint8)


def augment_frame(
    image: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    cam_to_world: np.ndarray,
    out_size: tuple[int, int],
    config: DataConfig,
    rng: np.random.Generator | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image [H', W', 3] uint8, depth [H', W'] float32, K' [3, 3], cam_to_world' [4, 4]).

    ``rng=None``: no augmentation (only the resize/crop to ``out_size``).
    """
    warp = sample_warp(rng, K, cam_to_world, (image.shape[1], image.shape[0]), out_size, config)
    if rng is not None:
        image = jitter_colors(image, rng, config)
    return warp_image(image, warp), warp_depth(depth, warp), warp.K, warp.cam_to_world
