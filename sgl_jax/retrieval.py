"""Retrieval of co-visible training images for the BA trainer's bundles.

Owns the :class:`Retrieval` interface (``(views, k) -> neighbours [N, k]``), the per-frame
geometry it reads (:class:`ViewGeometry`: poses, intrinsics, a coarse depth grid) and the default
pose- and depth-based co-visibility graph (:class:`CoVisibilityRetrieval`): a grid of pixels of
image a is back-projected at its depth, projected into image b and counted when it lands inside
b, in front of it and (where b has depth) at b's depth. The paper uses HOW (image retrieval);
any callable with the same signature replaces the default (see ``docs/DESIGN.md``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Sequence
from typing import Any, Protocol

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax import geometry
from sgl_jax.config import BundleConfig
from sgl_jax.progress import progress_bar

# Upper bound on the [chunk, N, G, 3] float32 array of one step of the overlap computation.
_MAX_CHUNK_ELEMENTS = 1 << 23


@dataclasses.dataclass(frozen=True)
class ViewGeometry:
    """What a retrieval sees of the N training frames (NumPy, host side).

    names: N frame names. cam_to_world [N, 4, 4] float64. K [N, 3, 3] float64.
    image_hw [N, 2] int64 (height, width) of each frame's image.
    depth_grid [N, gy, gx] float32: median z-depth (metres) of each grid cell from the frame's
    depth map or SfM points; 0 where the cell has none. median_depth [N] float32 > 0: depth used
    for cells without any (the frame's median, else the scene's, else the config fallback).
    """

    names: tuple[str, ...]
    cam_to_world: np.ndarray
    K: np.ndarray
    image_hw: np.ndarray
    depth_grid: np.ndarray
    median_depth: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.names)
        gy, gx = self.depth_grid.shape[1:]
        chex.assert_shape(self.cam_to_world, (n, 4, 4))
        chex.assert_shape(self.K, (n, 3, 3))
        chex.assert_shape(self.image_hw, (n, 2))
        chex.assert_shape(self.depth_grid, (n, gy, gx))
        chex.assert_shape(self.median_depth, (n,))


class Retrieval(Protocol):
    """Chooses each training image's bundle partners.

    Called as ``retrieval(views, k)``; returns ``[N, k]`` int32 indices into the frames, best
    first, never the image itself, ``-1`` where fewer than k partners qualify. An optional
    ``cache_key`` attribute (str) names its settings so that cached bundles follow them.
    """

    def __call__(self, views: ViewGeometry, k: int) -> np.ndarray: ...


def _cell_centres(image_hw: Sequence[int], grid_hw: tuple[int, int]) -> np.ndarray:
    """Continuous coordinates ``[gy * gx, 2]`` (x, y) of the centres of an image's grid cells."""
    ys = (np.arange(grid_hw[0]) + 0.5) * image_hw[0] / grid_hw[0]
    xs = (np.arange(grid_hw[1]) + 0.5) * image_hw[1] / grid_hw[1]
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def _cell_of(x, y, height, width, grid_hw: tuple[int, int]) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Grid cell (row, col) of continuous coordinates (broadcasting; clipped to the grid)."""
    row = jnp.clip(jnp.floor(y * grid_hw[0] / height), 0, grid_hw[0] - 1).astype(jnp.int32)
    col = jnp.clip(jnp.floor(x * grid_hw[1] / width), 0, grid_hw[1] - 1).astype(jnp.int32)
    return row, col


def _cell_medians(
    pixels: np.ndarray, values: np.ndarray, image_hw: Sequence[int], grid_hw: tuple[int, int]
) -> np.ndarray:
    """Median ``[gy, gx]`` of ``values [M]`` per grid cell of ``pixels [M, 2]``; 0 if empty."""
    row, col = _cell_of(pixels[:, 0], pixels[:, 1], image_hw[0], image_hw[1], grid_hw)
    cell = np.asarray(row, np.int64) * grid_hw[1] + np.asarray(col)
    order = np.lexsort((values, cell))
    cell, values = cell[order], values[order]
    out = np.zeros(grid_hw[0] * grid_hw[1], np.float32)
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(cell) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(cell)]
    # Sorted by (cell, value): a cell's median sits at the middle of its run.
    out[cell[starts]] = (values[(starts + ends - 1) // 2] + values[(starts + ends) // 2]) / 2
    return out.reshape(grid_hw)


def depth_map_grid(depth: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """Cell medians ``[gy, gx]`` float32 of a depth map ``[H, W]`` (0 = invalid ignored).

    A pixel belongs to the cell of its centre (as :func:`_cell_medians` assigns points), so
    each cell is a block of whole rows and columns: the blocks are gathered and sorted row by
    row (no sort of the whole map and no JAX op per pixel: ~10x less CPU at 640x480), giving
    the same values as ``_cell_medians`` of the valid pixels' centres.
    """
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape [H, W], got {depth.shape}")
    height, width = depth.shape
    index = _grid_gather_index(height, width, tuple(grid_hw))
    # Invalid pixels and the padding (the extra last entry) sort last in their row.
    flat = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(np.inf)).ravel()
    flat = np.r_[flat, np.float32(np.inf)]
    values = np.sort(flat[index], axis=1)
    n = np.isfinite(values).sum(1)[:, None]
    low = np.take_along_axis(values, np.maximum(n - 1, 0) // 2, 1)
    high = np.take_along_axis(values, np.minimum(n // 2, values.shape[1] - 1), 1)
    return np.where(n > 0, (low + high) / 2, 0).astype(np.float32).reshape(grid_hw)


@functools.lru_cache(maxsize=8)
def _grid_gather_index(height: int, width: int, grid_hw: tuple[int, int]) -> np.ndarray:
    """[cells, largest block] flat pixel indices of each grid cell's block of an [H, W] map
    (cells row-major; each pixel in the cell of its centre, as :func:`_cell_of` puts it),
    padded with H * W."""
    centres = np.arange(max(height, width)) + geometry.PIXEL_CENTER_OFFSET
    row_cells, col_cells = _cell_of(centres[:width], centres[:height], height, width, grid_hw)
    rows = _block_indices(np.searchsorted(np.asarray(row_cells), np.arange(grid_hw[0] + 1)))
    cols = _block_indices(np.searchsorted(np.asarray(col_cells), np.arange(grid_hw[1] + 1)))
    index = rows[:, None, :, None] * width + cols[None, :, None, :]
    index[(rows[:, None, :, None] < 0) | (cols[None, :, None, :] < 0)] = height * width
    index = index.reshape(grid_hw[0] * grid_hw[1], -1)
    index.flags.writeable = False
    return index


def _block_indices(starts: np.ndarray) -> np.ndarray:
    """[cells, largest] indices of each cell's range ``starts[c]:starts[c + 1]``, -1-padded."""
    sizes = np.diff(starts)
    offsets = np.arange(max(int(sizes.max(initial=0)), 1))
    return np.where(offsets < sizes[:, None], starts[:-1, None] + offsets, -1)


def _depth_map_grid_reference(depth: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """:func:`depth_map_grid` by :func:`_cell_medians` of every valid pixel (for tests)."""
    depth = np.asarray(depth, np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    rows, cols = np.nonzero(valid)
    pixels = np.stack([cols, rows], -1).astype(np.float64) + geometry.PIXEL_CENTER_OFFSET
    return _cell_medians(pixels, depth[valid], depth.shape, grid_hw)


def sparse_depth_grid(
    pixels: np.ndarray,
    points: np.ndarray,
    cam_to_world: np.ndarray,
    image_hw: Sequence[int],
    grid_hw: tuple[int, int],
) -> np.ndarray:
    """Cell medians ``[gy, gx]`` of the z-depth of SfM points ``[M, 3]`` seen at ``pixels``."""
    R, t = geometry.world_to_cam_from_matrix(np.asarray(cam_to_world, np.float64))
    z = (np.asarray(points, np.float64) @ np.asarray(R).T + np.asarray(t))[:, 2]
    pixels = np.asarray(pixels, np.float64)
    inside = (z > 0) & np.all(pixels >= 0, -1) & (pixels[:, 0] < image_hw[1])
    inside &= pixels[:, 1] < image_hw[0]
    return _cell_medians(pixels[inside], z[inside].astype(np.float32), image_hw, grid_hw)


def frame_names(frames: Any) -> tuple[str, ...]:
    """Names of a FrameList (its ``.names``, no image loaded) or of any sequence of Frames."""
    names = getattr(frames, "names", None)
    if names is None:
        names = [frames[i].name for i in range(len(frames))]
    return tuple(str(name) for name in names)


@dataclasses.dataclass(frozen=True)
class FrameView:
    """One frame's share of :class:`ViewGeometry` (see there); ``median_depth`` 0 if unknown."""

    name: str
    cam_to_world: np.ndarray
    K: np.ndarray
    image_hw: tuple[int, int]
    depth_grid: np.ndarray
    median_depth: float


def frame_view(frame: Any, config: BundleConfig) -> FrameView:
    """The geometry summary of one loaded Frame (``image``, ``K``, ``cam_to_world``, ``depth``
    or None, ``sparse_pixels``/``sparse_points`` or None, ``name``)."""
    grid_hw = (config.covis_grid_y, config.covis_grid_x)
    geometry.validate_intrinsics(frame.K)
    image_hw = tuple(int(v) for v in frame.image.shape[:2])
    depth_grid = np.zeros(grid_hw, np.float32)
    if frame.depth is not None:
        if frame.depth.shape != frame.image.shape[:2]:
            raise ValueError(
                f"frame {frame.name!r}: depth {frame.depth.shape} does not match image "
                f"{frame.image.shape[:2]}"
            )
        depth_grid = depth_map_grid(frame.depth, grid_hw)
        valid = frame.depth[frame.depth > 0]
    elif frame.sparse_points is not None and frame.sparse_pixels is not None:
        depth_grid = sparse_depth_grid(
            frame.sparse_pixels, frame.sparse_points, frame.cam_to_world, image_hw, grid_hw
        )
        valid = depth_grid[depth_grid > 0]
    else:
        valid = np.zeros(0, np.float32)
    median = float(np.median(valid)) if valid.size else 0.0
    return FrameView(
        str(frame.name),
        np.asarray(frame.cam_to_world),
        np.asarray(frame.K),
        image_hw,
        depth_grid,
        median,
    )


def stack_views(views: Sequence[FrameView], config: BundleConfig) -> ViewGeometry:
    """:class:`ViewGeometry` of per-frame summaries; unknown depths fall back to the scene's
    median, then ``config.fallback_depth_m``."""
    if not views:
        raise ValueError("view_geometry: frames is empty")
    median_depth = np.array([v.median_depth for v in views], np.float32)
    known = median_depth > 0
    scene_depth = np.median(median_depth[known]) if known.any() else config.fallback_depth_m
    median_depth[~known] = scene_depth
    return ViewGeometry(
        tuple(v.name for v in views),
        np.stack([v.cam_to_world for v in views]).astype(np.float64),
        np.stack([v.K for v in views]).astype(np.float64),
        np.array([v.image_hw for v in views], np.int64),
        np.stack([v.depth_grid for v in views]),
        median_depth,
    )


def view_geometry(frames: Any, config: BundleConfig) -> ViewGeometry:
    """Loads every frame once (progress bar) and summarises its geometry for retrieval.

    ``frames``: a FrameList or any sequence of Frames (see :func:`frame_view`).
    """
    views = [
        frame_view(frames[i], config)
        for i in progress_bar(range(len(frames)), desc="bundles: frame geometry", leave=False)
    ]
    return stack_views(views, config)


@functools.partial(jax.jit, static_argnames="grid_hw")
def _overlap_rows(
    world: jnp.ndarray,
    R: jnp.ndarray,
    t: jnp.ndarray,
    K: jnp.ndarray,
    image_hw: jnp.ndarray,
    depth_grid: jnp.ndarray,
    tolerance: jnp.ndarray,
    grid_hw: tuple[int, int],
) -> jnp.ndarray:
    """Directed overlap ``[c, N]`` of c images' world samples ``[c, G, 3]`` with all N views."""
    # One 3x4 camera matrix K [R | t] per view: a single einsum projects all c x N x G samples
    # (much faster under XLA than vmapping geometry.transform/project over views).
    P = jnp.einsum("nij,njk->nik", K, jnp.concatenate([R, t[:, :, None]], axis=2))
    uvw = jnp.einsum("nij,cgj->cngi", P[:, :, :3], world) + P[None, :, None, :, 3]
    z = uvw[..., 2]
    safe = jnp.where(z > 0, z, 1.0)
    x, y = uvw[..., 0] / safe, uvw[..., 1] / safe
    height, width = image_hw[None, :, None, 0], image_hw[None, :, None, 1]
    seen = (z > 0) & (x >= 0) & (y >= 0) & (x < width) & (y < height)
    row, col = _cell_of(x, y, height, width, grid_hw)
    cells = depth_grid.reshape(1, len(K), -1)
    depth_b = jnp.take_along_axis(cells, row * grid_hw[1] + col, axis=2)
    consistent = (depth_b <= 0) | (jnp.abs(z - depth_b) <= tolerance * depth_b)
    return jnp.mean(seen & consistent, axis=-1)


def directed_overlap(views: ViewGeometry, config: BundleConfig) -> np.ndarray:
    """``[N, N]`` float32: fraction of image a's grid samples that image b sees (row a, col b).

    A sample is image a's cell centre at the cell's depth (a's median depth where the cell has
    none). It counts for b when it projects inside b's image, in front of b, and, where b's
    depth grid knows the depth at that spot, within ``depth_tolerance`` (relative) of it.
    Computed in float32 by a jitted kernel over fixed-size chunks of rows (progress bar).
    """
    n = len(views.names)
    grid_hw = views.depth_grid.shape[1:]
    samples = np.stack([_cell_centres(hw, grid_hw) for hw in views.image_hw])
    depth = views.depth_grid.reshape(n, -1)
    depth = np.where(depth > 0, depth, views.median_depth[:, None])
    cam = jax.vmap(geometry.backproject)(views.K, samples, depth)
    world = jax.vmap(geometry.transform)(
        views.cam_to_world[:, :3, :3], views.cam_to_world[:, :3, 3], cam
    )
    R, t = jax.vmap(geometry.world_to_cam_from_matrix)(views.cam_to_world)
    chunk = max(1, min(n, _MAX_CHUNK_ELEMENTS // (n * samples.shape[1] * 3)))
    # Padding the last chunk keeps one compiled shape.
    world = jnp.pad(world, ((0, -n % chunk), (0, 0), (0, 0)))
    args = (R, t, views.K, views.image_hw.astype(np.float32), views.depth_grid)
    tolerance = jnp.float32(config.depth_tolerance)
    rows = [
        np.asarray(_overlap_rows(world[start : start + chunk], *args, tolerance, grid_hw))
        for start in progress_bar(range(0, n, chunk), desc="bundles: co-visibility", leave=False)
    ]
    return np.concatenate(rows)[:n]


def top_k_neighbours(scores: np.ndarray, k: int, min_score: float) -> np.ndarray:
    """``[N, k]`` int32: per row the k best other columns of ``scores [N, N]`` scoring at least
    ``min_score``, best first (ties: lower index), ``-1`` where fewer qualify."""
    scores = np.asarray(scores, np.float64)
    n = scores.shape[0]
    chex.assert_shape(scores, (n, n))
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    masked = np.where(np.eye(n, dtype=bool), -np.inf, scores)
    order = np.argsort(-masked, axis=1, kind="stable")[:, :k]
    best = np.take_along_axis(masked, order, 1)
    # The image itself (-inf) never qualifies, even with min_score = -inf.
    neighbours = np.where((best >= min_score) & (best > -np.inf), order, -1).astype(np.int32)
    if k > n - 1:
        neighbours = np.pad(neighbours, ((0, 0), (0, k - neighbours.shape[1])), constant_values=-1)
    return neighbours


@dataclasses.dataclass(frozen=True)
class CoVisibilityRetrieval:
    """Default :class:`Retrieval`: top-k by symmetric frustum overlap ``min(O_ab, O_ba)``.

    The minimum of the two directed overlaps bounds how many patches of either image can find
    a partner in the other (a close-up inside a wide view overlaps little the other way).
    """

    config: BundleConfig = BundleConfig()

    def scores(self, views: ViewGeometry) -> np.ndarray:
        """Symmetric overlap ``[N, N]`` float32 in [0, 1]."""
        directed = directed_overlap(views, self.config)
        return np.minimum(directed, directed.T)

    def __call__(self, views: ViewGeometry, k: int) -> np.ndarray:
        return top_k_neighbours(self.scores(views), k, self.config.min_overlap)

    @property
    def cache_key(self) -> str:
        fields = ("covis_grid_x", "covis_grid_y", "min_overlap", "depth_tolerance")
        settings = {name: getattr(self.config, name) for name in fields + ("fallback_depth_m",)}
        return "covisibility:" + json.dumps(settings, sort_keys=True)
