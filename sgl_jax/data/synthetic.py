"""A synthetic indoor scene, ray cast in NumPy and written in the exact 7-Scenes layout.

A box-shaped room (textured walls and floor, a texture-poor ceiling) with box furniture is
rendered along smooth hand-held-like trajectories: train and test sequences on different
paths through the same space, with per-sequence lighting, per-frame exposure changes, sensor
noise and motion blur. Depth is rendered in the 7-Scenes depth camera (focal 585 at 640x480,
same centre and orientation as the colour camera), with sensor-like holes (0 at grazing
angles, 65535 in random blobs), so the 7-Scenes loader's re-registration is exercised.

The same frames can instead be written as a depth-free COLMAP project (``layout="colmap"``):
the colour images, their poses and a simulated SfM reconstruction (:class:`SparseConfig`:
surface points with noisy 2D observations in every frame that sees them, a few per patch,
a fraction of badly triangulated outliers), as a depth-free scene to compare with the depth one.
Everything is a pure function of the config and the seed.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax.data import colmap, colmap_scene
from sgl_jax.data.seven_scenes import COLOR_FOCAL, DEPTH_FOCAL, SPLIT_FILES, camera_intrinsics
from sgl_jax.geometry import PIXEL_CENTER_OFFSET
from sgl_jax.progress import progress_bar

_UP = np.array([0.0, 0.0, 1.0])  # the room's world frame has z up


@dataclasses.dataclass(frozen=True)
class SyntheticSceneConfig:
    """Size and realism knobs of the synthetic scene (a dataset description, not a run)."""

    width: int = 160
    height: int = 120
    train_sequences: int = 3
    train_frames: int = 100  # per sequence
    test_sequences: int = 1
    test_frames: int = 60  # per sequence
    room_size: tuple[float, float, float] = (4.0, 3.5, 2.6)  # metres (x, y, z up)
    texels_per_metre: float = 160.0
    color_noise_std: float = 2.0  # grey levels
    depth_noise_std_m: float = 0.001  # at 1 m; grows with depth squared like structured light
    depth_hole_fraction: float = 0.02  # random 8x8 px blobs of invalid raw depth
    grazing_cos: float = 0.15  # raw depth is 0 where |cos(incidence)| is below this
    max_depth_m: float = 4.0  # raw depth is 0 beyond the sensor's range
    exposure_path: float = 0.001  # shutter time as a fraction of a sequence (motion blur)
    exposure_variation: float = 0.2  # relative amplitude of the per-frame exposure drift
    jitter_m: float = 0.02  # amplitude of the hand-held position wobble


@dataclasses.dataclass(frozen=True)
class SparseConfig:
    """The simulated SfM reconstruction of the COLMAP export (see :func:`sparse_model`).

    Points are surface points at pixel centres of textured faces (texture-poor faces yield no
    features), each observed in every frame that sees it unoccluded; each image keeps at most
    ``max_per_patch`` observations per 8x8 patch and ``max_per_image`` in all, and points left
    with fewer than two observations are dropped (nothing triangulates them).
    """

    seeds_per_frame: int = 40  # surface points drawn in each frame
    max_per_image: int = 150  # observations kept per image (the COLMAP test had 150)
    max_per_patch: int = 2
    pixel_noise_px: float = 0.5  # std of each observation's x and y
    point_noise_m: float = 0.01  # std of each coordinate of a (good) point
    outlier_fraction: float = 0.05  # points moved along their seed ray (bad triangulation)
    outlier_range_m: tuple[float, float] = (0.1, 0.5)  # how far (uniform), either direction
    visibility_tolerance: float = 0.02  # relative depth gap that counts as occluded


PRESETS = {
    "small": SyntheticSceneConfig(),
    "full": SyntheticSceneConfig(
        width=640, height=480, train_frames=200, test_frames=100, texels_per_metre=320.0
    ),
}

# Furniture as axis-aligned boxes (lo, hi) in metres, kept clear of the camera paths.
_BOXES = np.array(
    [
        [[2.6, 2.3, 0.0], [3.6, 3.2, 0.75]],  # table
        [[0.1, 0.2, 0.0], [0.6, 1.2, 1.9]],  # cabinet
        [[1.2, 3.1, 0.0], [2.4, 3.45, 1.6]],  # shelf
        [[1.5, 1.3, 0.0], [2.3, 1.9, 0.45]],  # low table in the middle
        [[3.5, 0.1, 0.0], [3.9, 0.5, 2.6]],  # pillar (texture-poor)
        [[0.8, 2.6, 0.0], [1.3, 3.0, 0.9]],  # chest
    ]
)
_POOR_BOXES = (4,)
_CEILING_FACE = 5  # room face id 2 * axis + side for z, hi side
_LIGHTS = np.array([[1.2, 1.2, 2.4], [3.0, 2.5, 2.4]])
_AMBIENT = 0.3
_LIGHT_RANGE = (0.35, 0.65)  # per-sequence lamp intensities of the training sequences
_LIGHT_FALLOFF_M = 3.0


@dataclasses.dataclass(frozen=True)
class Room:
    """Geometry and textures. Face ids: room 2 * axis + side (0..5), box b 6 + 6b + 2 * axis
    + side (side 0 = the lo plane).

    atlas [Ha, Wa, 3] uint8 holds every face's texture; per face [F]: row0, col0, rows, cols
    (its block in the atlas; columns run along the lower of the two other world axes, rows
    along the higher), origin [F, 3] (world point of texel (0, 0)), normal [F, 3] (facing
    into the free space).
    """

    size: np.ndarray
    boxes: np.ndarray
    atlas: np.ndarray
    row0: np.ndarray
    col0: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    origin: np.ndarray
    normal: np.ndarray
    texels_per_metre: float


def _faces(
    size: np.ndarray, boxes: np.ndarray
) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """(axis, lo corner, hi corner, inward normal) of every face, in face-id order."""
    faces = []
    for lo, hi, sign in [(np.zeros(3), size, 1.0)] + [(b[0], b[1], -1.0) for b in boxes]:
        for axis in range(3):
            for side in range(2):
                corner_lo, corner_hi = lo.copy(), hi.copy()
                plane = hi[axis] if side else lo[axis]
                corner_lo[axis] = corner_hi[axis] = plane
                normal = np.zeros(3)
                # room faces face inwards (+ at lo), box faces outwards (- at lo)
                normal[axis] = sign * (-1.0 if side else 1.0)
                faces.append((axis, corner_lo, corner_hi, normal))
    return faces


def _texture(rng: np.random.Generator, rows: int, cols: int, tpm: float, poor: bool) -> np.ndarray:
    """A [rows, cols, 3] uint8 texture: multi-octave colour noise plus sharp random stickers."""
    base = rng.uniform(50, 205, size=3).astype(np.float32)
    if poor:
        texture = base + rng.normal(0.0, 1.5, size=(rows, cols, 3)).astype(np.float32)
        return np.clip(texture, 0, 255).astype(np.uint8)
    texture = np.tile(base, (rows, cols, 1))
    for cell_m, amplitude in ((0.6, 50.0), (0.15, 40.0), (0.04, 30.0)):
        cell = max(cell_m * tpm, 1.0)
        grid = rng.uniform(-1, 1, size=(int(rows / cell) + 2, int(cols / cell) + 2, 3))
        # Bilinear, as every measured scene was made: cv2.INTER_CUBIC stood here in cv2.resize's
        # third place, which is dst, so OpenCV had used its default, INTER_LINEAR.
        noise = cv2.resize(grid.astype(np.float32), (cols, rows), interpolation=cv2.INTER_LINEAR)
        texture += amplitude * noise
    area_m2 = rows * cols / tpm**2
    for _ in range(int(25 * area_m2) + 3):
        color = tuple(float(c) for c in rng.uniform(0, 255, size=3))
        center = (int(rng.integers(0, cols)), int(rng.integers(0, rows)))
        extent = int(rng.uniform(0.02, 0.12) * tpm) + 1
        if rng.random() < 0.5:
            cv2.circle(texture, center, extent, color, -1)
        else:
            corner = (center[0] + extent, center[1] + int(rng.uniform(0.3, 2.0) * extent))
            cv2.rectangle(texture, center, corner, color, -1)
    return np.clip(texture, 0, 255).astype(np.uint8)


def _pack(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Shelf packing of texture blocks: (row0 [F], col0 [F], atlas (rows, cols)).

    A roughly square atlas keeps coordinates below cv2.remap's 32767 limit.
    """
    width = max(int(cols.max()), int(np.sqrt(np.sum(rows * cols)) * 1.2))
    row0, col0 = np.zeros_like(rows), np.zeros_like(cols)
    shelf_top, shelf_height, x = 0, 0, 0
    for face in np.argsort(-rows, kind="stable"):
        if x + cols[face] > width:
            shelf_top, shelf_height, x = shelf_top + shelf_height, 0, 0
        row0[face], col0[face] = shelf_top, x
        x += cols[face]
        shelf_height = max(shelf_height, int(rows[face]))
    height = shelf_top + shelf_height
    if max(height, width) >= 32767:
        raise ValueError(f"texture atlas {width}x{height} too large; lower texels_per_metre")
    return row0, col0, (height, width)


def build_room(config: SyntheticSceneConfig, seed: int) -> Room:
    """The room of ``seed``: geometry and a texture per face, distinct for every face."""
    rng = np.random.default_rng([seed, 0])
    size = np.array(config.room_size, dtype=np.float64)
    tpm = config.texels_per_metre
    faces = _faces(size, _BOXES)
    poor_faces = {_CEILING_FACE} | {6 + 6 * b + k for b in _POOR_BOXES for k in range(6)}
    textures, origins, normals = [], [], []
    for face, (axis, lo, hi, normal) in enumerate(faces):
        u_axis, v_axis = [a for a in range(3) if a != axis]
        cols = int(np.ceil((hi[u_axis] - lo[u_axis]) * tpm)) + 1
        rows = int(np.ceil((hi[v_axis] - lo[v_axis]) * tpm)) + 1
        textures.append(_texture(rng, rows, cols, tpm, face in poor_faces))
        origins.append(lo)
        normals.append(normal)
    rows = np.array([t.shape[0] for t in textures])
    cols = np.array([t.shape[1] for t in textures])
    row0, col0, atlas_shape = _pack(rows, cols)
    atlas = np.zeros(atlas_shape + (3,), dtype=np.uint8)
    for texture, r, c in zip(textures, row0, col0, strict=True):
        atlas[r : r + texture.shape[0], c : c + texture.shape[1]] = texture
    return Room(
        size=size,
        boxes=_BOXES.copy(),
        atlas=atlas,
        row0=row0,
        col0=col0,
        rows=rows,
        cols=cols,
        origin=np.array(origins),
        normal=np.array(normals),
        texels_per_metre=tpm,
    )


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _cast(K_inv, R, origin, size, boxes, *, width: int, height: int):
    """Traced core of :func:`cast_rays`; XLA fuses the per-ray slab tests into one pass."""
    ys, xs = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32) + PIXEL_CENTER_OFFSET,
        jnp.arange(width, dtype=jnp.float32) + PIXEL_CENTER_OFFSET,
        indexing="ij",
    )
    camera = [K_inv[i, 0] * xs + K_inv[i, 1] * ys + K_inv[i, 2] for i in range(3)]
    rays = [R[i, 0] * camera[0] + R[i, 1] * camera[1] + R[i, 2] * camera[2] for i in range(3)]
    inverse = [1.0 / jnp.where(r == 0.0, 1e-12, r) for r in rays]
    positive = [r > 0 for r in rays]
    t, face = None, None
    for axis in range(3):
        exit_t = (jnp.where(positive[axis], size[axis], 0.0) - origin[axis]) * inverse[axis]
        exit_face = 2 * axis + positive[axis].astype(jnp.int32)
        if t is None:
            t, face = exit_t, exit_face
        else:
            closer = exit_t < t
            t, face = jnp.where(closer, exit_t, t), jnp.where(closer, exit_face, face)
    for box in range(boxes.shape[0]):
        near = far = near_face = None
        for axis in range(3):
            t_lo = (boxes[box, 0, axis] - origin[axis]) * inverse[axis]
            t_hi = (boxes[box, 1, axis] - origin[axis]) * inverse[axis]
            enter, leave = jnp.minimum(t_lo, t_hi), jnp.maximum(t_lo, t_hi)
            # a ray travelling in +axis enters a box through its lo face (side 0)
            enter_face = 6 + 6 * box + 2 * axis + (~positive[axis]).astype(jnp.int32)
            if near is None:
                near, far, near_face = enter, leave, enter_face
            else:
                later = enter > near
                near = jnp.where(later, enter, near)
                near_face = jnp.where(later, enter_face, near_face)
                far = jnp.minimum(far, leave)
        hit = (near <= far) & (near > 1e-6) & (near < t)
        t, face = jnp.where(hit, near, t), jnp.where(hit, near_face, face)
    return t, face, jnp.stack(rays)


def cast_rays(
    room: Room, K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hits of a pinhole camera's pixel-centre rays: (t [H, W], face [H, W], rays).

    ``rays`` [3, H, W] float32 are world directions scaled so that ``t`` is the z-depth.
    The camera must lie inside the room and outside every box; every ray hits a room face.
    Runs jitted (XLA fuses the slab tests; several times faster than NumPy's temporaries).
    """
    t, face, rays = _cast(
        jnp.asarray(np.linalg.inv(K), jnp.float32),
        jnp.asarray(cam_to_world[:3, :3], jnp.float32),
        jnp.asarray(cam_to_world[:3, 3], jnp.float32),
        jnp.asarray(room.size, jnp.float32),
        jnp.asarray(room.boxes, jnp.float32),
        width=width,
        height=height,
    )
    return np.asarray(t), np.asarray(face), np.asarray(rays)


def _face_normals(face) -> list:
    """Normal components (3 arrays [H, W]) of face ids, from the id layout: room faces face
    inwards (+ on the lo plane), box faces outwards (- on the lo plane). Kept as separate
    planes: XLA's CPU backend fuses elementwise chains but not reductions over a stack."""
    axis, side = (face % 6) // 2, face % 2
    along = jnp.where(face < 6, 1 - 2 * side, 2 * side - 1).astype(jnp.float32)
    return [jnp.where(axis == k, along, 0.0) for k in range(3)]


@jax.jit
def _shade(t, face, rays, origin, corner, block, tpm, lights):
    """Atlas coordinates (x, y) [H, W] and irradiance [H, W] of the hit points.

    ``corner`` [3, H, W]: the hit face's texel-(0, 0) world point; ``block`` [4, H, W]: its
    atlas block (col0, row0, cols, rows); ``lights`` [L] intensities of ``_LIGHTS``.
    """
    points = [origin[k] + t * rays[k] for k in range(3)]
    axis = (face % 6) // 2
    u = jnp.where(axis == 0, points[1] - corner[1], points[0] - corner[0])
    v = jnp.where(axis == 2, points[1] - corner[1], points[2] - corner[2])
    # clamped inside the face's block so bilinear taps never read a neighbouring face
    x = jnp.clip(u * tpm - PIXEL_CENTER_OFFSET, 0, block[2] - 1.001) + block[0]
    y = jnp.clip(v * tpm - PIXEL_CENTER_OFFSET, 0, block[3] - 1.001) + block[1]
    normal = _face_normals(face)
    irradiance = jnp.full(t.shape, _AMBIENT, jnp.float32)
    for index, position in enumerate(_LIGHTS.astype(np.float32)):
        to_light = [position[k] - points[k] for k in range(3)]
        distance = jnp.sqrt(to_light[0] ** 2 + to_light[1] ** 2 + to_light[2] ** 2)
        facing = normal[0] * to_light[0] + normal[1] * to_light[1] + normal[2] * to_light[2]
        cosine = jnp.maximum(facing / distance, 0.0)
        irradiance += lights[index] * cosine / (1.0 + (distance / _LIGHT_FALLOFF_M) ** 2)
    return x, y, irradiance


def _surface(
    room: Room,
    t: np.ndarray,
    face: np.ndarray,
    rays: np.ndarray,
    origin: np.ndarray,
    lights: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Atlas coordinates (x, y) [H, W] float32 and irradiance [H, W] of the hit points.

    The per-face look-ups run as one NumPy gather (XLA's CPU gathers are slow); the per-pixel
    arithmetic runs fused in :func:`_shade`.
    """
    table = np.concatenate(
        [room.origin, np.stack([room.col0, room.row0, room.cols, room.rows], axis=1)], axis=1
    ).astype(np.float32)
    per_pixel = np.moveaxis(table[face], -1, 0)
    x, y, irradiance = _shade(
        t,
        face,
        rays,
        origin.astype(np.float32),
        per_pixel[:3],
        per_pixel[3:],
        np.float32(room.texels_per_metre),
        np.asarray(lights, np.float32),
    )
    return np.asarray(x), np.asarray(y), np.asarray(irradiance)


@jax.jit
def _incidence(face, rays):
    """|cos| [H, W] of the angle between each ray and the normal of the face it hits."""
    normal = _face_normals(face)
    facing = normal[0] * rays[0] + normal[1] * rays[1] + normal[2] * rays[2]
    return jnp.abs(facing) / jnp.sqrt(rays[0] ** 2 + rays[1] ** 2 + rays[2] ** 2)


def _look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation (columns: right, down, forward) for z-up yaw/pitch/roll."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, _UP)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    return np.stack([c * right + s * down, -s * right + c * down, forward], axis=1)


@dataclasses.dataclass(frozen=True)
class _Path:
    """A smooth hand-held path: an ellipse around the room centre with wobble and look-around."""

    radius: float
    height: float
    phase: float
    direction: float
    yaw_offset: float
    yaw_amplitude: float
    wobble: np.ndarray  # [3, 3]: per axis (amplitude, frequency, phase)
    angles: np.ndarray  # [3, 3]: yaw/pitch/roll (amplitude, frequency, phase)


def _make_path(rng: np.random.Generator, test: bool, index: int, jitter_m: float) -> _Path:
    radii, heights = (0.55, 0.95, 0.75), (1.45, 1.25, 1.6)
    return _Path(
        radius=0.8 if test else radii[index % 3],
        height=1.4 if test else heights[index % 3],
        phase=rng.uniform(0, 2 * np.pi),
        direction=-1.0 if (test or index % 2) else 1.0,
        yaw_offset=np.radians(rng.uniform(-15, 15)),
        yaw_amplitude=np.radians(20 if test else 30),
        wobble=np.stack(
            [
                jitter_m * rng.uniform(0.5, 1.0, 3),
                rng.uniform(3, 8, 3),
                rng.uniform(0, 2 * np.pi, 3),
            ],
            axis=1,
        ),
        angles=np.stack(
            [
                np.radians([1.0, 8.0, 4.0]) * rng.uniform(0.7, 1.0, 3),
                rng.uniform(1, 4, 3),
                rng.uniform(0, 2 * np.pi, 3),
            ],
            axis=1,
        ),
    )


def _pose(path: _Path, room_size: np.ndarray, s: float) -> np.ndarray:
    """Camera-to-world [4, 4] at path parameter ``s`` in [0, 1]."""
    wave = lambda p: p[:, 0] * np.sin(2 * np.pi * p[:, 1] * s + p[:, 2])  # noqa: E731
    phi = path.phase + path.direction * 2 * np.pi * s
    radius = path.radius * (1.0 + 0.1 * np.sin(4 * np.pi * s + path.phase))
    centre = np.array([room_size[0] / 2, room_size[1] / 2, path.height])
    position = centre + np.array([radius * np.cos(phi), 0.8 * radius * np.sin(phi), 0.0])
    position = position + wave(path.wobble)
    yaw_wobble, pitch, roll = wave(path.angles)
    yaw = phi + path.yaw_offset + path.yaw_amplitude * np.sin(2 * np.pi * 2 * s) + yaw_wobble
    pose = np.eye(4)
    pose[:3, :3] = _look_rotation(yaw, np.radians(-8.0) + pitch, roll)
    pose[:3, 3] = position
    return pose


def _paths(config: SyntheticSceneConfig, seed: int) -> list[tuple[str, int, _Path]]:
    """(split, frames per sequence, path) of every sequence, train first."""
    paths = []
    for which, count, frames in (
        ("train", config.train_sequences, config.train_frames),
        ("test", config.test_sequences, config.test_frames),
    ):
        for index in range(count):
            rng = np.random.default_rng([seed, 1, int(which == "test"), index])
            paths.append((which, frames, _make_path(rng, which == "test", index, config.jitter_m)))
    return paths


def trajectories(config: SyntheticSceneConfig, seed: int) -> dict[str, list[np.ndarray]]:
    """Camera-to-world poses per split: {"train": [[N, 4, 4], ...], "test": [...]}."""
    result: dict[str, list[np.ndarray]] = {"train": [], "test": []}
    for which, frames, path in _paths(config, seed):
        result[which].append(np.stack([_pose(path, config.room_size, s) for s in _times(frames)]))
    return result


def _times(frames: int) -> np.ndarray:
    return np.arange(frames) / frames


def _motion_blur(image: np.ndarray, streak: np.ndarray) -> np.ndarray:
    """Blurs [H, W, 3] float32 along the image-space streak [2] (px) of the exposure.

    The average of copies shifted along the streak (one per pixel of its length) costs a few
    array adds, where a line kernel in filter2D costs length^2 taps per pixel.
    """
    length = float(np.linalg.norm(streak))
    if length < 1.0:
        return image
    taps = np.round(np.linspace(-0.5, 0.5, int(np.ceil(length)) + 1)[:, None] * streak)
    taps = taps.astype(int)
    pad = int(np.abs(taps).max())
    padded = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    height, width = image.shape[:2]
    out = np.zeros_like(image)
    for dx, dy in taps:
        out += padded[pad + dy : pad + dy + height, pad + dx : pad + dx + width]
    return out / np.float32(len(taps))


def render_frame(
    room: Room,
    config: SyntheticSceneConfig,
    pose: np.ndarray,
    shutter_pose: np.ndarray,
    lights: np.ndarray,
    exposure: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(colour [H, W, 3] uint8 RGB, raw depth [H, W] uint16 mm in the depth camera)."""
    width, height = config.width, config.height
    K_color = camera_intrinsics((width, height), COLOR_FOCAL)
    origin = pose[:3, 3]
    t, face, rays = cast_rays(room, K_color, pose, width, height)
    x, y, irradiance = _surface(room, t, face, rays, origin, lights)
    albedo = cv2.remap(room.atlas, x, y, cv2.INTER_LINEAR)
    color = albedo.astype(np.float32) * (irradiance * np.float32(exposure))[..., None]
    centre = origin + t[height // 2, width // 2] * rays[:, height // 2, width // 2]
    previous = shutter_pose[:3, :3].T @ (centre - shutter_pose[:3, 3])
    previous_pixel = (K_color @ (previous / previous[2]))[:2]
    current_pixel = np.array([width / 2, height / 2])
    color = _motion_blur(color, current_pixel - previous_pixel)
    noise = rng.standard_normal(size=color.shape, dtype=np.float32)
    color = np.clip(np.round(color + np.float32(config.color_noise_std) * noise), 0, 255)
    color = color.astype(np.uint8)

    K_depth = camera_intrinsics((width, height), DEPTH_FOCAL)
    z, depth_face, directions = cast_rays(room, K_depth, pose, width, height)
    cosine = np.asarray(_incidence(depth_face, directions))
    noise = rng.standard_normal(size=z.shape, dtype=np.float32)
    z = z + noise * np.float32(config.depth_noise_std_m) * z**2
    depth_mm = np.clip(np.round(z * 1000.0), 1, 65534).astype(np.uint16)
    depth_mm[(cosine < config.grazing_cos) | (z > config.max_depth_m)] = 0
    # sensor holes in blobs of 8x8 px, half marked 0 and half 65535 (both appear in 7-Scenes)
    draw = rng.random((height // 8 + 1, width // 8 + 1))
    blobs = (
        np.where(draw < config.depth_hole_fraction / 2, 1, 0)
        + (np.abs(draw - 0.5) < config.depth_hole_fraction / 4) * 2
    )
    holes = cv2.resize(blobs.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
    depth_mm[holes == 1] = 0
    depth_mm[holes == 2] = 65535
    return color, depth_mm


def format_pose(pose: np.ndarray) -> str:
    """A 4x4 matrix as 7-Scenes writes it: tab-separated, three-digit exponents (e-001)."""

    def number(value: float) -> str:
        text = f"{value:.7e}"
        return re.sub(r"e([+-])(\d+)$", lambda m: f"e{m.group(1)}{int(m.group(2)):03d}", text)

    return "".join("\t".join(f"{number(v):>15}" for v in row) + "\t\n" for row in pose)


def _frame_jobs(config: SyntheticSceneConfig, seed: int) -> list[dict]:
    """One dict per frame: where it goes and everything its rendering depends on."""
    jobs = []
    for sequence, (which, frames, path) in enumerate(_paths(config, seed), start=1):
        rng = np.random.default_rng([seed, 3, sequence])
        lights = rng.uniform(*_LIGHT_RANGE, size=len(_LIGHTS))
        if which == "test":
            # one lamp bright, the other dim: a lighting no training sequence had, but with
            # each lamp inside the training range, so test images stay in distribution
            lights = np.array([_LIGHT_RANGE[1] - 0.05, _LIGHT_RANGE[0]])
        exposure_phase, exposure_freq = rng.uniform(0, 2 * np.pi), rng.uniform(1, 2)
        for frame, s in enumerate(_times(frames)):
            exposure = 1.0 + config.exposure_variation * np.sin(
                2 * np.pi * exposure_freq * s + exposure_phase
            )
            jobs.append(
                dict(
                    split=which,
                    sequence=sequence,
                    frame=frame,
                    pose=_pose(path, config.room_size, s),
                    # where the camera was when the shutter opened: the motion-blur streak
                    shutter_pose=_pose(path, config.room_size, s - config.exposure_path),
                    lights=lights,
                    exposure=exposure,
                )
            )
    return jobs


def _frame_name(job: dict) -> str:
    return f"seq-{job['sequence']:02d}/frame-{job['frame']:06d}"


def sparse_model(
    room: Room,
    config: SyntheticSceneConfig,
    poses: np.ndarray,
    names: list[str],
    sparse: SparseConfig,
    rng: np.random.Generator,
) -> colmap.Model:
    """A COLMAP model of the colour frames: one PINHOLE camera, the frames' exact poses and
    SfM-like points (see :class:`SparseConfig`); ``error`` is each point's mean reprojection
    error (px) at its observations, as COLMAP reports it.

    poses [N, 4, 4] camera-to-world of the frames named ``names`` (image ids 1..N).
    """
    width, height = config.width, config.height
    K = camera_intrinsics((width, height), COLOR_FOCAL)
    poor = {_CEILING_FACE} | {6 + 6 * b + k for b in _POOR_BOXES for k in range(6)}
    depths, seeds = [], []
    for pose in poses:
        t, face, rays = cast_rays(room, K, pose, width, height)
        depths.append(t)
        rows, cols = np.nonzero(~np.isin(face, list(poor)))
        pick = rng.choice(len(rows), size=min(sparse.seeds_per_frame, len(rows)), replace=False)
        ray = rays[:, rows[pick], cols[pick]].T  # z-depth scaled: origin + t * ray
        surface = pose[:3, 3] + t[rows[pick], cols[pick], None] * ray
        # Bad triangulations slide along the seed frame's ray (depth is what SfM gets wrong).
        bad = rng.random(len(pick)) < sparse.outlier_fraction
        shift = rng.uniform(*sparse.outlier_range_m, len(pick)) * rng.choice([-1.0, 1.0], len(pick))
        direction = ray / np.linalg.norm(ray, axis=1, keepdims=True)
        seeds.append((surface, surface + np.where(bad, shift, 0.0)[:, None] * direction))
    surface = np.concatenate([a for a, _ in seeds])
    estimate = np.concatenate([b for _, b in seeds])
    estimate = estimate + rng.normal(0.0, sparse.point_noise_m, estimate.shape)

    observations = []  # per image: (point indices, pixels)
    for pose, depth in zip(poses, depths, strict=True):
        cam = (surface - pose[:3, 3]) @ pose[:3, :3]
        z = np.maximum(cam[:, 2], 1e-9)
        pixels = (cam @ K.T)[:, :2] / z[:, None]
        pixels = pixels + rng.normal(0.0, sparse.pixel_noise_px, pixels.shape)
        cell = np.floor(pixels).astype(np.int64)
        inside = (cam[:, 2] > 0) & np.all((cell >= 0) & (cell < [width, height]), axis=1)
        index = np.nonzero(inside)[0]
        seen = depth[cell[index, 1], cell[index, 0]]
        index = index[np.abs(seen - cam[index, 2]) <= sparse.visibility_tolerance * seen]
        index = rng.permutation(index)
        patch = (cell[index, 1] // 8) * (width // 8 + 1) + cell[index, 0] // 8
        order = np.argsort(patch, kind="stable")
        rank = np.empty(len(index), np.int64)  # position of each observation within its patch
        rank[order] = np.arange(len(index)) - np.searchsorted(patch[order], patch[order])
        index = index[rank < sparse.max_per_patch][: sparse.max_per_image]
        observations.append((index, pixels[index]))

    counts = np.bincount(np.concatenate([i for i, _ in observations]), minlength=len(surface))
    kept = np.nonzero(counts >= 2)[0]
    new_id = np.full(len(surface), colmap.INVALID_POINT3D_ID, np.int64)
    new_id[kept] = np.arange(1, len(kept) + 1)
    tracks = [[] for _ in kept]
    row_of = np.full(len(surface), -1, np.int64)
    row_of[kept] = np.arange(len(kept))
    error_sum = np.zeros(len(kept))
    images = {}
    for image_id, (pose, name, (index, pixels)) in enumerate(
        zip(poses, names, observations, strict=True), start=1
    ):
        R_wc = pose[:3, :3].T
        t_wc = -R_wc @ pose[:3, 3]
        ok = counts[index] >= 2
        index, pixels = index[ok], pixels[ok]
        cam = estimate[index] @ R_wc.T + t_wc
        reprojected = (cam @ K.T)[:, :2] / cam[:, 2:]
        np.add.at(error_sum, row_of[index], np.linalg.norm(reprojected - pixels, axis=1))
        for point2d, point in enumerate(index):
            tracks[row_of[point]].append((image_id, point2d))
        images[image_id] = colmap.Image(
            id=image_id,
            qvec=colmap.qvec_from_rotation(R_wc),
            tvec=t_wc,
            camera_id=1,
            name=f"{name}.png",
            xys=pixels,
            point3d_ids=new_id[index],
        )
    lengths = np.array([len(track) for track in tracks], np.int64)
    points = colmap.Points3D(
        ids=new_id[kept],
        xyz=estimate[kept],
        rgb=np.full((len(kept), 3), 128, np.uint8),
        error=error_sum / np.maximum(lengths, 1),
        tracks=np.array([o for track in tracks for o in track], np.int32).reshape(-1, 2),
        track_offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )
    camera = colmap.Camera(1, "PINHOLE", width, height, K[[0, 1, 0, 1], [0, 1, 2, 2]].copy())
    return colmap.Model({1: camera}, images, points)


LAYOUTS = ("7scenes", "colmap")
PROBES = (None, "new-view", "new-light", "seen")


def _probe_jobs(jobs: list[dict], probe: str) -> list[dict]:
    """The frame jobs of a :func:`make_scene` probe (lighting swapped, poses untouched)."""
    train_light = next(job["lights"] for job in jobs if job["sequence"] == 1)
    test_light = next(job["lights"] for job in jobs if job["split"] == "test")
    probed = []
    for job in jobs:
        if probe == "new-view" and job["split"] == "test":
            job = dict(job, lights=train_light)
        if probe == "new-light" and job["sequence"] == 1:
            job = dict(job, lights=test_light)
        probed.append(job)
    return probed


META_FILE = "scene.json"  # what make_scene wrote (config, seed), informational


def make_scene(
    out: str | Path,
    config: SyntheticSceneConfig | str = "small",
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    layout: str = "7scenes",
    sparse: SparseConfig | None = None,
    probe: str | None = None,
) -> dict:
    """Writes the scene to ``out``; returns stats (frames, seconds[, points, observations]).

    ``layout="7scenes"``: ``TrainSplit.txt`` / ``TestSplit.txt`` (``sequenceN``),
    ``seq-0N/frame-NNNNNN.{color.png, depth.png, pose.txt}``. ``layout="colmap"``: the same
    colour frames as a depth-free COLMAP project, ``images/seq-0N/frame-NNNNNN.png``,
    ``sparse/0/{cameras,images,points3D}.txt`` (:func:`sparse_model` with ``sparse``) and
    ``test_list.txt`` (the test sequence). Both write ``scene.json`` (config and seed).

    ``probe`` (7-Scenes layout) writes a test split that separates the causes of a net's test
    error, for a net trained on the plain scene of the same config and seed:
    ``"new-view"`` lights the test path like training sequence 1 (only the viewpoints are new),
    ``"new-light"`` makes the test split sequence 1's training frames lit like the test
    sequence (only the lighting is new), ``"seen"`` makes it those frames unchanged.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if probe not in PROBES:
        raise ValueError(f"probe must be one of {PROBES}, got {probe!r}")
    if probe is not None and layout != "7scenes":
        raise ValueError(f"probe {probe!r} needs layout '7scenes', got {layout!r}")
    sparse = SparseConfig() if sparse is None else sparse
    config = PRESETS[config] if isinstance(config, str) else config
    out = Path(out)
    start = time.perf_counter()
    room = build_room(config, seed)
    jobs = _frame_jobs(config, seed)
    if probe is not None:
        jobs = _probe_jobs(jobs, probe)
    images = out / "images" if layout == "colmap" else out
    sequences = {"train": [], "test": []}
    for job in jobs:
        if job["sequence"] not in sequences[job["split"]]:
            sequences[job["split"]].append(job["sequence"])
        (images / f"seq-{job['sequence']:02d}").mkdir(parents=True, exist_ok=True)
    if probe in ("new-light", "seen"):
        sequences["test"] = [1]
    if layout == "7scenes":
        for which, numbers in sequences.items():
            (out / SPLIT_FILES[which]).write_text("".join(f"sequence{n}\n" for n in numbers))

    def write(job: dict) -> None:
        rng = np.random.default_rng([seed, 4, job["sequence"], job["frame"]])
        color, depth = render_frame(
            room, config, job["pose"], job["shutter_pose"], job["lights"], job["exposure"], rng
        )
        stem = images / _frame_name(job)
        path = f"{stem}.png" if layout == "colmap" else f"{stem}.color.png"
        if not cv2.imwrite(path, cv2.cvtColor(color, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        if layout == "colmap":
            return
        if not cv2.imwrite(f"{stem}.depth.png", depth):
            raise OSError(f"could not write {stem}.depth.png")
        Path(f"{stem}.pose.txt").write_text(format_pose(job["pose"]))

    render_start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = [pool.submit(write, job) for job in jobs]
        for future in progress_bar(
            as_completed(futures),
            total=len(futures),
            disable=not progress,
            desc=f"rendering {out.name}",
            unit="frame",
        ):
            future.result()
    render_seconds = time.perf_counter() - render_start
    meta = dict(
        seed=seed, config=dataclasses.asdict(config), frames=len(jobs), layout=layout, probe=probe
    )
    stats = {}
    if layout == "colmap":
        names = [_frame_name(job) for job in jobs]
        poses = np.stack([job["pose"] for job in jobs])
        model = sparse_model(room, config, poses, names, sparse, np.random.default_rng([seed, 5]))
        colmap.write_text_model(out / "sparse" / "0", model)
        tests = [f"{_frame_name(job)}.png\n" for job in jobs if job["split"] == "test"]
        (out / colmap_scene.TEST_LIST_FILE).write_text("".join(tests))
        meta["sparse"] = dataclasses.asdict(sparse)
        stats = dict(points=len(model.points.ids), observations=len(model.points.tracks))
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    seconds = time.perf_counter() - start
    return dict(
        frames=len(jobs), seconds=seconds, frames_per_second=len(jobs) / render_seconds, **stats
    )
