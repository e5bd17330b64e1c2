"""Novel training views: an RGB-D training frame rendered from a camera moved a few centimetres.

The test views of a handheld scene lie tens of centimetres from their nearest training view
(``bin/check-data``'s ``test_viewpoints``: 28 cm median on redkitchen-dev), and the learned
points' error grows with that distance; the image-space augmentation (``augment``) can turn
the camera but not move it, because a moved camera sees parallax. A frame with depth can show
it: each pixel with depth is lifted to its camera point, moved into a camera displaced by
``shift`` (its own frame, the orientation and K kept) and forward-projected with a z-buffer.
The rendered frame has the same resolution, K and orientation, the moved centre, and the
depth of each pixel's winning point, so its scene coordinates (``targets``) are the source
surface's, within half a pixel of the point's projection. Source pixels without depth move
with a coarse fill of the depth around them: they give colour, never a target.

Where nothing lands (disocclusions, the border the camera moved away from), and where a
farther surface shows through a gap of up to three pixels in a nearer one, the depth is 0
(no target). Enclosed holes get their colour inpainted from their
neighbours (OpenCV's Telea method); larger empty areas stay black, as the warp's padding does.
"""

from __future__ import annotations

import cv2
import numpy as np

from sgl_jax.config import DataConfig
from sgl_jax.data.pipeline import CachedFrames
from sgl_jax.data.records import Frame, FrameList
from sgl_jax.geometry import PIXEL_CENTER_OFFSET

# A pixel whose nearer neighbours on both sides (within two pixels) are this much nearer shows a
# farther surface through a gap in a nearer one.
SEE_THROUGH_RATIO = 1.1
# Holes that a closing with this square fills count as enclosed (colour inpainted).
ENCLOSED_HOLE_PX = 5
INPAINT_RADIUS_PX = 3


def _nearer_on_both_sides(z: np.ndarray, axis: int) -> np.ndarray:
    """[H, W] bool: pixels with a nearer point (ratio :data:`SEE_THROUGH_RATIO`) within two
    pixels on each side along ``axis``; ``z`` holds inf where nothing landed."""
    padded = np.pad(z, [(2, 2) if a == axis else (0, 0) for a in range(2)], constant_values=np.inf)
    n = z.shape[axis]
    shifted = lambda offset: np.take(padded, np.arange(n) + 2 + offset, axis=axis)  # noqa: E731
    before = np.minimum(shifted(-1), shifted(-2))
    after = np.minimum(shifted(1), shifted(2))
    return (before * SEE_THROUGH_RATIO < z) & (after * SEE_THROUGH_RATIO < z)


def _coarse_fill(depth: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """[H, W] float32: the mean measured depth of each 16x16 block, bilinearly upsampled;
    blocks without any measurement take the frame's median depth."""
    height, width = depth.shape
    size = (max(1, width // 16), max(1, height // 16))
    area = cv2.INTER_AREA
    total = cv2.resize(np.where(measured, depth, 0).astype(np.float32), size, interpolation=area)
    count = cv2.resize(measured.astype(np.float32), size, interpolation=area)
    median = np.median(depth[measured]) if measured.any() else 1.0
    coarse = np.where(count > 0, total / np.maximum(count, 1e-6), median).astype(np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)


def render_moved_camera(frame: Frame, shift: np.ndarray, name: str | None = None) -> Frame:
    """``frame`` seen from its camera moved by ``shift`` [3] (metres, in its camera frame).

    ``frame`` needs depth. Returns a :class:`Frame` with the same K and size: image [H, W, 3]
    uint8, depth [H, W] float32 (0 where no target), cam_to_world = frame.cam_to_world with
    its centre moved by R @ shift, no SfM observations.
    """
    if frame.depth is None:
        raise ValueError(f"{frame.name}: a novel view needs a frame with depth")
    shift = np.asarray(shift, np.float64).reshape(3)
    height, width = frame.depth.shape
    measured = frame.depth > 0
    # Pixels without depth still carry colour: they move with a coarse fill of the depth
    # around them and never get a target.
    z = np.where(measured, frame.depth, _coarse_fill(frame.depth, measured)).astype(np.float64)
    rows, cols = np.indices((height, width)).reshape(2, -1)
    pixels = np.stack(
        [cols + PIXEL_CENTER_OFFSET, rows + PIXEL_CENTER_OFFSET, np.ones(rows.shape)], axis=0
    )
    points = np.linalg.solve(frame.K, pixels) * z.reshape(-1) - shift[:, None]  # moved camera
    image_points = frame.K @ points
    depth = points[2]
    ahead = depth > 1e-6
    x = np.floor(image_points[0] / np.where(ahead, depth, 1.0)).astype(np.int64)
    y = np.floor(image_points[1] / np.where(ahead, depth, 1.0)).astype(np.int64)
    inside = ahead & (x >= 0) & (x < width) & (y >= 0) & (y < height)
    target = y[inside] * width + x[inside]
    source = np.flatnonzero(inside)
    order = np.lexsort((depth[source], target))  # per target pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = target[order][1:] != target[order][:-1]
    winners, where = source[order][first], target[order][first]

    zbuffer = np.full(height * width, np.inf)
    zbuffer[where] = depth[winners]
    zbuffer = zbuffer.reshape(height, width)
    has_target = np.zeros(height * width, bool)
    has_target[where] = measured.reshape(-1)[winners]
    image = np.zeros((height * width, 3), np.uint8)
    image[where] = frame.image.reshape(-1, 3)[winners]
    image = image.reshape(height, width, 3)

    see_through = _nearer_on_both_sides(zbuffer, 0) | _nearer_on_both_sides(zbuffer, 1)
    empty = ~np.isfinite(zbuffer) | see_through
    kernel = np.ones((ENCLOSED_HOLE_PX, ENCLOSED_HOLE_PX), np.uint8)
    covered = cv2.morphologyEx((~empty).astype(np.uint8), cv2.MORPH_CLOSE, kernel).astype(bool)
    enclosed = empty & covered
    image[empty] = 0
    if enclosed.any():
        image = cv2.inpaint(image, enclosed.astype(np.uint8), INPAINT_RADIUS_PX, cv2.INPAINT_TELEA)
    has_target = has_target.reshape(height, width) & ~empty
    rendered_depth = np.where(has_target, zbuffer, 0.0).astype(np.float32)

    cam_to_world = frame.cam_to_world.copy()
    cam_to_world[:3, 3] += frame.cam_to_world[:3, :3] @ shift
    return Frame(
        image=np.ascontiguousarray(image),
        K=frame.K.copy(),
        cam_to_world=cam_to_world,
        depth=rendered_depth,
        name=name or f"{frame.name}+moved",
    )


def sample_shifts(count: int, views: int, radius_m: float, seed: int) -> np.ndarray:
    """[count, views, 3] float64 camera shifts, uniform in the ball of ``radius_m``."""
    rng = np.random.default_rng([seed, 0x4E56])  # its own stream: the batches' draws unchanged
    direction = rng.normal(size=(count, views, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    radius = radius_m * rng.uniform(size=(count, views, 1)) ** (1.0 / 3.0)
    return direction * radius


def real_repeats(views: int, share: float) -> int:
    """How often each real frame appears per epoch so that ``views`` renders of it make
    ``share`` of the examples: ``views * (1 - share) / share``, which must be a whole number."""
    repeats = views * (1.0 - share) / share
    if repeats < 0.5 or abs(repeats - round(repeats)) > 1e-3 * max(1.0, repeats):
        feasible = [views / (views + k) for k in range(1, 5)]
        raise ValueError(
            f"novel_view_share {share} with novel_views {views} would repeat each real frame "
            f"{repeats:.3g} times; a whole number needs a share of "
            + ", ".join(f"{option:.4g}" for option in feasible)
            + ", ..."
        )
    return int(round(repeats))


def with_novel_views(frames: FrameList, config: DataConfig, seed: int) -> FrameList:
    """``frames`` repeated :func:`real_repeats` times, then ``config.novel_views`` rendered
    views of each frame, so that renders make ``config.novel_view_share`` of an epoch.

    With ``R`` repeats, index ``r * len(frames) + i`` is real frame ``i``; view ``k`` of frame
    ``i`` (index ``R * len(frames) + i * views + k``, name ``"<name>+view<k>"``) is
    :func:`render_moved_camera` with a shift from :func:`sample_shifts` (``seed``), rendered
    when first loaded and then cached (``config.frame_cache_mb``). Without depth, or with
    ``novel_views == 0``, ``frames`` comes back as is. ``frames`` may be any frame list (a
    :class:`FrameList` or a cache over one).
    """
    views = config.novel_views
    if views == 0 or not frames.has_depth:
        return frames
    repeats = real_repeats(views, config.novel_view_share)
    count = len(frames)
    shifts = sample_shifts(count, views, config.novel_view_shift_m, seed)
    moved = np.repeat(frames.cam_to_world, views, axis=0)
    rotations = moved[:, :3, :3]
    moved[:, :3, 3] += np.einsum("nij,nj->ni", rotations, shifts.reshape(-1, 3))
    render_names = [f"{name}+view{k}" for name in frames.names for k in range(views)]
    intrinsics = np.stack([frames.K(i) for i in range(count)])
    render_intrinsics = np.repeat(intrinsics, views, axis=0)

    def render(index: int) -> Frame:
        source, k = divmod(index, views)
        return render_moved_camera(frames[source], shifts[source, k], render_names[index])

    # Renders are kept in a cache of their own: ``frames`` (usually a cache already) keeps the
    # real ones, so neither budget counts a frame twice.
    renders = CachedFrames(
        FrameList(render_names, moved, render_intrinsics, render, frames.image_size, True),
        config.frame_cache_mb << 20,
    )
    num_real = repeats * count
    return FrameList(
        list(frames.names) * repeats + render_names,
        np.concatenate([np.tile(frames.cam_to_world, (repeats, 1, 1)), moved]),
        np.concatenate([np.tile(intrinsics, (repeats, 1, 1)), render_intrinsics]),
        lambda index: frames[index % count] if index < num_real else renders[index - num_real],
        frames.image_size,
        frames.has_depth,
    )
