"""Augmentation: random scale, camera rotation and colour jitter with consistent geometry.

A scale s and a rotation of the camera about its own centre (in-plane by theta about the
optical axis, optionally panned and tilted too) make a new pinhole camera: the same centre,
rotated by R (camera-to-world ``cam_to_world @ R^T``), with focals scaled by s and the
principal point where the source image centre lands (plus a random crop offset). The image
map is the homography ``p' = K' R K^-1 p`` (pixel-centre coordinates), an affine map when R
only rolls about the optical axis. Depth is warped with nearest sampling and rescaled to the
new camera's z (unchanged by a roll: z' = z / (R^T K'^-1 p')_z), and targets are recomputed
from it with the new K and pose, so every target reprojects exactly onto its pixel centre.
The output has a fixed size (crop/pad; padding is invalid).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from sgl_jax.config import DataConfig
from sgl_jax.geometry import PIXEL_CENTER_OFFSET, intrinsics


@dataclasses.dataclass(frozen=True)
class Warp:
    """A camera change: ``homography`` [3, 3] maps source to output pixel coordinates (centre
    convention); ``rotation`` [3, 3] takes source-camera to new-camera coordinates; ``K``
    [3, 3] and ``cam_to_world`` [4, 4] float64 describe the new camera."""

    homography: np.ndarray
    rotation: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    scale: float
    size: tuple[int, int]

    @property
    def is_affine(self) -> bool:
        """True when the camera only rolls about its optical axis (z unchanged)."""
        # Python floats: np.allclose costs more than the 80x64 warp it chooses (per crop).
        last = self.homography[2].tolist()
        return abs(last[0]) <= 1e-12 and abs(last[1]) <= 1e-12 and abs(last[2] - 1.0) <= 1e-12

    @property
    def affine(self) -> np.ndarray:
        """[2, 3]: the homography of a roll-only warp (ValueError for a pan or tilt)."""
        if not self.is_affine:
            raise ValueError("a panned or tilted warp is not affine; use Warp.homography")
        return self.homography[:2] / self.homography[2, 2]


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _whole_patches(size: tuple[int, int], patch_size: int, what: str) -> tuple[int, int]:
    """``size`` (W, H) cut down to whole patches; ValueError when less than one patch."""
    width, height = (side // patch_size * patch_size for side in size)
    if width == 0 or height == 0:
        raise ValueError(f"{what} {size[0]}x{size[1]} < one patch")
    return width, height


def output_size(config: DataConfig, patch_size: int = 8) -> tuple[int, int]:
    """(W, H) of training images: the configured size cropped to whole patches."""
    return _whole_patches((config.image_width, config.image_height), patch_size, "image size")


def crop_size(config: DataConfig, patch_size: int = 8) -> tuple[int, int] | None:
    """(W, H) of the training crops in whole patches, or None when training uses whole frames."""
    crop = (config.crop_width, config.crop_height)
    if crop == (0, 0):
        return None
    if 0 in crop or crop[0] > config.image_width or crop[1] > config.image_height:
        raise ValueError(
            f"crop {crop[0]}x{crop[1]} must be both 0 (off) or both > 0 and within the image "
            f"{config.image_width}x{config.image_height}"
        )
    return _whole_patches(crop, patch_size, "crop size")


def sample_warp(
    rng: np.random.Generator | None,
    K: np.ndarray,
    cam_to_world: np.ndarray,
    in_size: tuple[int, int],
    out_size: tuple[int, int],
    config: DataConfig,
    fill_size: tuple[int, int] | None = None,
) -> Warp:
    """The camera change for one frame; ``rng=None`` gives the plain resize + centre crop.

    The base scale fills ``fill_size`` (default ``out_size``; a training crop passes the
    whole frame's size) with the source (aspect kept); augmentation multiplies it
    by a log-uniform factor in [aug_scale_min, aug_scale_max], rolls the camera by up to
    +-aug_rotation_deg, pans and tilts it by up to +-aug_tilt_deg each (0: no draw, so the
    random stream of roll-only configs is unchanged) and shifts the crop uniformly within
    the overhang.
    """
    fill = out_size if fill_size is None else fill_size
    base = max(fill[0] / in_size[0], fill[1] / in_size[1])
    scale, theta, shift = base, 0.0, np.zeros(2)
    pan = tilt = 0.0
    if rng is not None:
        low, high = np.log(config.aug_scale_min), np.log(config.aug_scale_max)
        scale = base * float(np.exp(rng.uniform(low, high)))
        theta = float(np.radians(rng.uniform(-config.aug_rotation_deg, config.aug_rotation_deg)))
        overhang = np.maximum(scale * np.asarray(in_size, float) - np.asarray(out_size, float), 0)
        shift = rng.uniform(-0.5, 0.5, size=2) * overhang
        if config.aug_tilt_deg > 0:
            pan, tilt = np.radians(rng.uniform(-config.aug_tilt_deg, config.aug_tilt_deg, 2))
    if K[0, 1] != 0:
        raise ValueError("augmentation needs K without skew (K[0, 1] == 0)")
    # Roll about the new optical axis after the pan (about y) and tilt (about x).
    rotation = _axis_rotation(2, theta) @ _axis_rotation(1, pan) @ _axis_rotation(0, tilt)
    fx, fy = K[0, 0], K[1, 1]
    # p' = K' R K^-1 p; K' = diag(s fx, s fy) plus the principal point that puts the source
    # image centre at the output centre + shift.
    focal = np.diag([scale * fx, scale * fy, 1.0])
    K_inv = np.linalg.inv(K)
    centre_ray = rotation @ K_inv @ [in_size[0] / 2.0, in_size[1] / 2.0, 1.0]
    landed = (focal @ centre_ray)[:2] / centre_ray[2]
    new_centre = np.asarray(out_size, float) / 2.0 + shift - landed
    new_K = intrinsics(scale * fx, scale * fy, new_centre[0], new_centre[1])
    homography = new_K @ rotation @ K_inv
    homography /= homography[2, 2]
    new_pose = cam_to_world.copy()
    new_pose[:3, :3] = cam_to_world[:3, :3] @ rotation.T
    return Warp(
        homography=homography,
        rotation=rotation,
        K=new_K,
        cam_to_world=new_pose,
        scale=scale,
        size=tuple(out_size),
    )


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _index_homography(homography: np.ndarray) -> np.ndarray:
    """The homography in OpenCV's convention, where pixel (i, j) has its centre at (i, j)."""
    offset = PIXEL_CENTER_OFFSET
    return _translation(-offset, -offset) @ homography @ _translation(offset, offset)


def _warp(array: np.ndarray, warp: Warp, flags: int) -> np.ndarray:
    matrix = _index_homography(warp.homography)
    if warp.is_affine:  # the roll-only warps take OpenCV's affine path, as they always did
        return cv2.warpAffine(
            array, matrix[:2], warp.size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
    return cv2.warpPerspective(
        array, matrix, warp.size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def warp_image(image: np.ndarray, warp: Warp) -> np.ndarray:
    """[H, W, 3] uint8 -> [H', W', 3] uint8 (bilinear; blurred first when shrinking)."""
    sigma = _prefilter_sigma(warp)
    if sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=sigma)
    return _warp(image, warp, cv2.INTER_LINEAR)


def _prefilter_sigma(warp: Warp) -> float:
    """Sigma (source pixels) of the Gaussian that keeps a shrinking warp from aliasing (the
    lost bandwidth); 0 when the warp does not shrink."""
    return 0.5 * float(np.sqrt(1.0 / warp.scale**2 - 1.0)) if warp.scale < 1.0 else 0.0


def source_window(warp: Warp, in_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the source pixels that :func:`warp_image` and :func:`warp_depth`
    read for ``warp``'s output, its prefilter's support included, clipped to ``in_size``.

    The output rectangle's corners mapped back through the homography bound what it sees (a
    homography maps the rectangle to a quadrilateral with those corners); bilinear sampling
    reads one pixel beyond, the Gaussian prefilter its radius beyond that (OpenCV's kernel
    for uint8 images spans +-3 sigma).
    """
    width, height = warp.size
    corners = np.array([[0, 0, 1], [width, 0, 1], [0, height, 1], [width, height, 1]], float)
    source = corners @ np.linalg.inv(warp.homography).T
    if np.any(source[:, 2] <= 0):  # the output sees beyond the source's horizon
        return 0, 0, in_size[0], in_size[1]
    source = source[:, :2] / source[:, 2:]
    # 2 px for bilinear's second tap and the corners' rounding, 3 sigma (+1 for OpenCV's
    # rounding of the kernel size) for the prefilter, which is 0 when nothing shrinks.
    margin = 2 + int(np.ceil(3 * _prefilter_sigma(warp))) + 1
    x0, y0 = np.floor(source.min(axis=0)).astype(int) - margin
    x1, y1 = np.ceil(source.max(axis=0)).astype(int) + margin
    return max(x0, 0), max(y0, 0), min(max(x1, 0), in_size[0]), min(max(y1, 0), in_size[1])


def warp_depth(depth: np.ndarray, warp: Warp) -> np.ndarray:
    """[H, W] float32 -> [H', W'] float32 z-depth of the new camera, nearest sampling; outside
    is 0 (invalid). A pan or tilt changes z: z' = z / (R^T K'^-1 p')_z at output pixel p'."""
    warped = _warp(depth, warp, cv2.INTER_NEAREST)
    if warp.is_affine:
        return warped
    width, height = warp.size
    ys, xs = np.mgrid[0:height, 0:width] + PIXEL_CENTER_OFFSET
    pixels = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    source_z = pixels @ (warp.rotation.T @ np.linalg.inv(warp.K))[2]
    return (warped / source_z).astype(np.float32)


def warp_pixels(
    pixels: np.ndarray,
    K: np.ndarray,
    cam_to_world: np.ndarray,
    new_K: np.ndarray,
    new_cam_to_world: np.ndarray,
) -> np.ndarray:
    """Pixels [M, 2] (x, y) moved from camera (K, cam_to_world) to the augmented camera of the
    same centre (new_K, new_cam_to_world): ``p' = K' R'^T R K^-1 p``, the homography of
    :func:`sample_warp`."""
    rotation = np.asarray(new_cam_to_world)[:3, :3].T @ np.asarray(cam_to_world)[:3, :3]
    H = np.asarray(new_K, np.float64) @ rotation @ np.linalg.inv(np.asarray(K, np.float64))
    points = np.asarray(pixels, np.float64).reshape(-1, 2)
    moved = points @ H[:2, :2].T + H[:2, 2]
    depth = points @ H[2, :2] + H[2, 2]
    return (moved / depth[:, None]).astype(np.float32)


_LUMA = (0.299, 0.587, 0.114)  # BT.601, the weights of OpenCV's RGB2GRAY


def mean_luma(image: np.ndarray) -> float:
    """Mean BT.601 luma of [H, W, 3] RGB: the contrast jitter's pivot."""
    return float(np.dot(cv2.mean(image)[:3], _LUMA))


def jitter_colors(
    image: np.ndarray,
    rng: np.random.Generator,
    config: DataConfig,
    pivot_luma: float | None = None,
) -> np.ndarray:
    """Brightness, contrast and saturation jitter of [H, W, 3] uint8 (factors 1 +- aug_*).

    Contrast scales about the mean luma, ``pivot_luma`` (default: this image's own, see
    :func:`mean_luma`); a window of a frame passes the whole frame's to be jittered as the
    frame would be.
    """
    brightness, contrast, saturation = (
        rng.uniform(1.0 - a, 1.0 + a)
        for a in (config.aug_brightness, config.aug_contrast, config.aug_saturation)
    )
    pivot = brightness * (mean_luma(image) if pivot_luma is None else pivot_luma)
    # All three are affine in RGB (the luma weights sum to 1): x -> b x, then c (x - pivot) +
    # pivot, then s (x - luma(x)) + luma(x) is  c b (s I + (1 - s) 1 luma^T) x + (1 - c) pivot,
    # one 3x4 colour matrix that OpenCV applies in one pass, rounding and saturating to uint8.
    mix = saturation * np.eye(3) + (1.0 - saturation) * np.outer(np.ones(3), _LUMA)
    matrix = np.hstack([contrast * brightness * mix, np.full((3, 1), (1.0 - contrast) * pivot)])
    return cv2.transform(image, matrix)


def cutout(
    image: np.ndarray, depth: np.ndarray, rng: np.random.Generator, config: DataConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(image [H, W, 3] uint8, depth [H, W] float32) with, at probability ``config.aug_cutout``,
    one rectangle (sides uniform fractions in ``config.aug_cutout_size`` of the image's, at a
    uniform position inside it) filled with the image's mean colour and its depth set to 0
    (invalid). Draws nothing from ``rng`` when ``aug_cutout`` is 0."""
    if config.aug_cutout <= 0.0 or rng.uniform() >= config.aug_cutout:
        return image, depth
    height, width = depth.shape
    low, high = config.aug_cutout_size
    w = max(1, round(width * rng.uniform(low, high)))
    h = max(1, round(height * rng.uniform(low, high)))
    x0, y0 = rng.integers(0, width - w + 1), rng.integers(0, height - h + 1)
    image, depth = image.copy(), depth.copy()
    image[y0 : y0 + h, x0 : x0 + w] = np.round(image.reshape(-1, 3).mean(axis=0)).astype(np.uint8)
    depth[y0 : y0 + h, x0 : x0 + w] = 0.0
    return image, depth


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

    ``rng=None``: no augmentation (only the resize/crop to ``out_size``); otherwise, with
    ``config.crop_width`` set, a random crop of that size of the frame scaled to ``out_size``.
    """
    crop = crop_size(config) if rng is not None else None
    in_size = (image.shape[1], image.shape[0])
    warp = sample_warp(
        rng, K, cam_to_world, in_size, out_size if crop is None else crop, config, out_size
    )
    # Only the source window the output reads is jittered, blurred and warped (a training
    # crop reads a fraction of its frame); the result equals the whole frame's.
    x0, y0, x1, y1 = source_window(warp, in_size)
    if x1 <= x0 or y1 <= y0:
        # A crop drawn near a corner of the scaled frame and rolled about the frame's centre
        # can miss the frame altogether (0.2 % of 80x64 crops of 640x480 frames with
        # DSAC*'s scale and roll): it is an all-invalid example (no depth, zero pixels).
        width, height = warp.size
        empty = np.zeros((height, width, 3), np.uint8), np.zeros((height, width), np.float32)
        return *empty, warp.K, warp.cam_to_world
    window = dataclasses.replace(warp, homography=warp.homography @ _translation(x0, y0))
    source = image[y0:y1, x0:x1]
    if rng is not None:
        source = jitter_colors(source, rng, config, pivot_luma=mean_luma(image))
    out_image, out_depth = warp_image(source, window), warp_depth(depth[y0:y1, x0:x1], window)
    return out_image, out_depth, warp.K, warp.cam_to_world
