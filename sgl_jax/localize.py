"""Localizing images without ground truth: image preparation, batched poses, pose-file formats.

Owns what ``bin/localize`` and the exported model (:mod:`sgl_jax.export`) share:

- :func:`prepare_image`: an image of any size to the network's input. With ``short_side`` the
  image is first resized (aspect kept) so that its shorter side has that many pixels, and K is
  scaled with it (``K' = diag(sx, sy, 1) K``, exact for pixel centres at +0.5, which is how
  ``cv2.resize`` samples); then it is cropped at the bottom/right to whole 8x8 patches (K
  unchanged, as ``sgl_jax.predict`` does). Poses do not depend on the resize.
- :func:`solve_batch`: network outputs ``[B, h, w, ...]`` (or ``[V * B, ...]`` on the test-time
  grid views, :func:`sgl_jax.keypoints.grid_views`) to poses: keypoint selection
  (:func:`sgl_jax.keypoints.select_alphas`, jitted) and OpenCV PnP + RANSAC on the host
  (:func:`sgl_jax.pnp.solve_batch_host`, the batch on a thread pool).
- :func:`localize_items`: a stream of (name, image, K) items through any ``network(images
  [B, H, W, 3] uint8) -> (coords, conf)`` in fixed-size batches (padded, so each image size
  compiles once); an item that failed to load passes through as a failure line.
- :func:`format_line`: the ``tum`` / ``colmap`` / ``7scenes`` pose lines (docs/USAGE.md).

This module imports no training code: the exported model runs with it alone.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from sgl_jax import geometry, keypoints, pnp
from sgl_jax.config import Config, PnPConfig

Network = Callable[[np.ndarray], tuple[jax.Array, jax.Array]]
FORMATS = ("tum", "colmap", "7scenes")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class LocalizeResult(NamedTuple):
    """One image's pose (world-to-camera ``R``, ``t`` as ``sgl_jax.predict``'s) or a failure."""

    name: str
    success: bool
    R: np.ndarray  # [3, 3] float64 (identity on failure)
    t: np.ndarray  # [3] float64
    cam_to_world: np.ndarray  # [4, 4] float64
    num_inliers: int
    kept: int  # patches above the confidence threshold (the PnP input)
    confidence: float  # mean network confidence c_uv of the PnP inliers (0 on failure)
    error: str  # why it failed ("" on success)


class Item(NamedTuple):
    """An image to localize: ``image [H, W, 3]`` uint8 RGB and ``K [3, 3]``, or an error."""

    name: str
    image: np.ndarray | None
    K: np.ndarray | None
    error: str = ""


class TrainedScene(NamedTuple):
    """What localizing needs of a trained scene (:func:`open_model`)."""

    network: Network
    config: Config
    default_K: Callable[[tuple[int, int]], np.ndarray] | None  # (W, H) -> the scene's K
    cameras: np.ndarray | None  # training camera-to-world [N, 4, 4], for figures
    note: str  # why default_K / cameras are missing ("" if they are not)


def scale_intrinsics(K: np.ndarray, image_hw: Sequence[int], image_size: tuple[int, int]):
    """``K`` of an ``image_hw`` (H, W) image, for the same camera at ``image_size`` (W, H)."""
    height, width = image_hw
    return np.diag([image_size[0] / width, image_size[1] / height, 1.0]) @ np.asarray(K, float)


def open_model(
    path: str | Path, scene: str | None = None, data_root: str | Path | None = None
) -> TrainedScene:
    """A training workdir (newest params, jitted ``model.apply``; K and cameras from its scene,
    :func:`sgl_jax.runs.open_run_scene`) or an export directory (:func:`sgl_jax.export.load`).

    Raises ``ValueError`` when ``path`` holds neither.
    """
    from sgl_jax import export

    if export.is_export_dir(path):
        try:
            loaded = export.load(path)
        except export.ExportError as error:
            raise ValueError(str(error)) from error
        default = loaded.default_K if loaded.intrinsics else None
        note = "" if loaded.intrinsics else f"{path} has no intrinsics defaults"
        return TrainedScene(loaded.forward, loaded.config, default, loaded.cameras, note)
    from sgl_jax import evaluate, model, runs

    try:
        params, config = evaluate.load_run(path)
    except evaluate.EvaluationError as error:
        raise ValueError(str(error)) from error
    forward = jax.jit(model.apply)  # params as an argument, not baked in as constants

    def network(images: np.ndarray) -> tuple[jax.Array, jax.Array]:
        return forward(params, images)

    try:
        frames = runs.open_run_scene(path, config, scene, data_root).split("train")
    except (FileNotFoundError, KeyError, ValueError) as error:
        return TrainedScene(network, config, None, None, str(error))
    width, height = frames.image_size
    K0 = frames.K(0)
    default = functools.partial(scale_intrinsics, K0, (height, width))
    return TrainedScene(network, config, default, frames.cam_to_world, "")


def failure(name: str, error: str, num_inliers: int = 0, kept: int = 0) -> LocalizeResult:
    """A failed result with an identity pose and the reason."""
    return LocalizeResult(
        name, False, np.eye(3), np.zeros(3), np.eye(4), num_inliers, kept, 0.0, error
    )


def prepare_image(
    image: np.ndarray, K: np.ndarray, short_side: int | None = None, patch_size: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """``(image [H', W', 3] uint8, K' [3, 3] float64)``: resized, then cropped to whole patches.

    Raises ``ValueError`` for an image that is not ``[H, W, 3]`` uint8, is smaller than one
    patch after the resize, or a K that is not a pinhole matrix.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an [H, W, 3] uint8 RGB image, got {image.shape} {image.dtype}")
    K = np.asarray(K, np.float64)
    geometry.validate_intrinsics(K)
    height, width = image.shape[:2]
    if short_side:
        scale = short_side / min(height, width)
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        if size != (width, height):
            shrink = size[0] < width
            image = cv2.resize(
                image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            )
            K = np.diag([size[0] / width, size[1] / height, 1.0]) @ K
    height, width = image.shape[:2]
    if height < patch_size or width < patch_size:
        raise ValueError(
            f"image {width}x{height} is smaller than one {patch_size}x{patch_size} patch"
        )
    return image[: height - height % patch_size, : width - width % patch_size], K


@functools.partial(jax.jit, static_argnames="shifts")
def _select(
    coords: jax.Array, conf: jax.Array, alpha: jax.Array, shifts: keypoints.ViewShifts
) -> tuple[jax.Array, keypoints.Keypoints]:
    kp = keypoints.select_alphas(conf, alpha[None], shifts)
    return keypoints.view_points(coords, len(shifts)), jax.tree_util.tree_map(lambda x: x[0], kp)


def solve_batch(
    coords: jax.Array,
    conf: jax.Array,
    Ks: np.ndarray,
    names: list[str],
    alpha: float,
    pnp_config: PnPConfig | None = None,
    shifts: keypoints.ViewShifts = keypoints.NO_SHIFT,
) -> list[LocalizeResult]:
    """Poses of the first ``len(names)`` images of ``coords [V * B, h, w, 3]``, ``conf [V * B,
    h, w, 64]`` (the network on :func:`sgl_jax.keypoints.grid_views` of ``shifts``; V = 1 by
    default) with intrinsics ``Ks [>= len(names), 3, 3]`` (rows past ``len(names)`` are
    padding)."""
    chex.assert_rank([coords, conf], 4)
    chex.assert_equal_shape_prefix([coords, conf], 3)
    shifts = keypoints.check_shifts(shifts, round(conf.shape[-1] ** 0.5))
    points, kp = _select(
        jnp.asarray(coords), jnp.asarray(conf), jnp.asarray(alpha, jnp.float32), shifts
    )
    points, pixels, mask, confidence = jax.device_get((points, kp.pixels, kp.mask, kp.confidence))
    count = len(names)
    poses, _ = pnp.solve_batch_host(
        points[:count], pixels[:count], mask[:count], np.asarray(Ks)[:count], pnp_config
    )
    results = []
    for row, name in enumerate(names):
        pose = jax.tree_util.tree_map(lambda x, row=row: x[row], poses)
        kept = int(mask[row].sum())
        if not bool(pose.success):
            results.append(failure(name, "PnP + RANSAC found no pose", 0, kept))
            continue
        inliers = np.asarray(pose.inlier_mask, bool)
        results.append(
            LocalizeResult(
                name=name,
                success=True,
                R=np.asarray(pose.R, np.float64),
                t=np.asarray(pose.t, np.float64).reshape(3),
                cam_to_world=np.asarray(pose.cam_to_world, np.float64),
                num_inliers=int(pose.num_inliers),
                kept=kept,
                confidence=float(confidence[row][inliers].mean()),
                error="",
            )
        )
    return results


def localize_items(
    network: Network,
    items: Iterable[Item],
    *,
    alpha: float,
    pnp_config: PnPConfig | None = None,
    shifts: keypoints.ViewShifts = keypoints.NO_SHIFT,
    batch_size: int = 4,
    short_side: int | None = None,
    patch_size: int = 8,
    total: int | None = None,
    progress: bool = True,
) -> Iterator[LocalizeResult]:
    """One result per item, in the items' order (a bad item yields a failure, the rest go on).

    Prepared images are buffered per size and run as a full batch of ``batch_size`` (the
    last one of each size padded with blank images), so every size compiles once.
    """
    pending: dict[int, LocalizeResult] = {}
    buffers: dict[tuple[int, int], list[tuple[int, str, np.ndarray, np.ndarray]]] = {}
    next_out = 0
    bar = tqdm(total=total, desc="localize", unit="image", disable=not progress)

    def flush(shape: tuple[int, int]) -> None:
        group = buffers.pop(shape)
        images = np.zeros((batch_size, *shape, 3), np.uint8)
        Ks = np.tile(np.eye(3), (batch_size, 1, 1))
        for row, (_, _, image, K) in enumerate(group):
            images[row], Ks[row] = image, K
        coords, conf = network(np.asarray(keypoints.grid_views(images, shifts, patch_size)))
        names = [name for _, name, _, _ in group]
        solved = solve_batch(coords, conf, Ks, names, alpha, pnp_config, shifts)
        for (index, _, _, _), result in zip(group, solved, strict=True):
            pending[index] = result

    def ready() -> Iterator[LocalizeResult]:
        nonlocal next_out
        while next_out in pending:
            bar.update(1)
            yield pending.pop(next_out)
            next_out += 1

    try:
        for index, item in enumerate(items):
            if item.error:
                pending[index] = failure(item.name, item.error)
            else:
                try:
                    image, K = prepare_image(item.image, item.K, short_side, patch_size)
                except ValueError as error:
                    pending[index] = failure(item.name, str(error))
                else:
                    group = buffers.setdefault(image.shape[:2], [])
                    group.append((index, item.name, image, K))
                    if len(group) == batch_size:
                        flush(image.shape[:2])
            # Output keeps the items' order, so an image waiting for a batch of its size holds
            # back the rest: past a bound, its batch runs part-full.
            if len(pending) > 4 * batch_size and next_out not in pending:
                flush(next(s for s, group in buffers.items() if group[0][0] == next_out))
            yield from ready()
        for shape in list(buffers):
            flush(shape)
        yield from ready()
    finally:
        bar.close()


# ----------------------------------------------------------------------------- files


def list_images(paths: Iterable[str | Path]) -> list[Path]:
    """The image files among ``paths``; a folder contributes its images in sorted order."""
    found: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            found += sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        else:
            found.append(path)
    return found


def read_image(path: Path) -> np.ndarray:
    """RGB ``[H, W, 3]`` uint8 of an 8-bit colour image file; ``ValueError`` says what is wrong
    (unreadable, greyscale, not 8-bit, uniform)."""
    data = np.fromfile(path, np.uint8) if path.is_file() else None
    if data is None:
        raise ValueError("no such file")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError("not a readable image")
    if image.dtype != np.uint8:
        raise ValueError(f"{image.dtype} pixels; expected an 8-bit colour image")
    if image.ndim == 2 or image.shape[2] == 1:
        raise ValueError("greyscale image; the network needs colour (RGB) images")
    if float(image[..., :3].std()) < 1.0:
        raise ValueError("uniform image (no texture to localize)")
    code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(image, code)


def intrinsics_for(
    image_path: Path,
    image_size: tuple[int, int],
    intrinsics: Path | None,
    focal: float | None,
    default: Callable[[tuple[int, int]], np.ndarray] | None = None,
) -> np.ndarray:
    """K of an image of ``image_size`` (W, H): ``focal`` with the centre at (W/2, H/2); or the
    ``intrinsics`` file (a focal or 3x3 K, DSAC*-style); or for a folder, its file named after
    the image (``<stem>.txt`` or ``<stem>.calibration.txt``); else ``default(image_size)``.
    ``ValueError`` if there is none."""
    from sgl_jax.data.dsac_layout import read_calibration  # the DSAC* calibration parser

    if focal is not None:
        width, height = image_size
        return geometry.intrinsics(focal, focal, width / 2.0, height / 2.0)
    if intrinsics is None:
        if default is None:
            raise ValueError("no intrinsics: give --intrinsics K.txt (or a folder) or --focal F")
        return default(image_size)
    path = intrinsics
    if intrinsics.is_dir():
        stem = image_path.name.split(".")[0]
        candidates = [intrinsics / f"{stem}.txt", intrinsics / f"{stem}.calibration.txt"]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise ValueError(f"no intrinsics file {candidates[0].name} in {intrinsics}")
    return read_calibration(path, image_size)


def read_items(
    paths: Iterable[Path],
    intrinsics: Path | None,
    focal: float | None,
    default: Callable[[tuple[int, int]], np.ndarray] | None = None,
) -> Iterator[Item]:
    """:class:`Item` per path (images read lazily); problems become the item's error."""
    for path in paths:
        try:
            image = read_image(path)
            K = intrinsics_for(path, (image.shape[1], image.shape[0]), intrinsics, focal, default)
        except ValueError as error:
            yield Item(str(path), None, None, str(error).replace("\n", " "))
        else:
            yield Item(str(path), image, K)


def _quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0."""
    rvec = cv2.Rodrigues(np.asarray(R, np.float64))[0].reshape(3)
    angle = float(np.linalg.norm(rvec))
    axis = rvec / angle if angle > 0 else np.zeros(3)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def header(fmt: str) -> str:
    """The comment line that opens a pose file of format ``fmt``."""
    columns = {
        "tum": "index tx ty tz qx qy qz qw (camera-to-world, TUM RGB-D)",
        "colmap": "name qw qx qy qz tx ty tz (world-to-camera, COLMAP)",
        "7scenes": "name, then the camera-to-world 4x4 matrix row-major (7-Scenes .pose.txt)",
    }
    stats = "'# name inliers=N kept=M confidence=C'"
    return f"# {columns[fmt]}; then {stats}; failures: '# name FAILED: why'"


def format_line(result: LocalizeResult, index: int, fmt: str) -> str:
    """One image's line in ``fmt`` (``tum`` / ``colmap`` / ``7scenes``), see :func:`header`."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if not result.success:
        counts = f"inliers={result.num_inliers}, kept={result.kept}"
        return f"# {result.name} FAILED: {result.error} ({counts})"
    stats = (
        f"# {result.name} inliers={result.num_inliers} kept={result.kept} "
        f"confidence={result.confidence:.4f}"
    )
    if fmt == "tum":
        centre = result.cam_to_world[:3, 3]
        w, x, y, z = _quaternion(result.cam_to_world[:3, :3])
        numbers = [*centre, x, y, z, w]
        return f"{index} " + " ".join(f"{v:.9g}" for v in numbers) + f"  {stats}"
    if fmt == "colmap":
        numbers = [*_quaternion(result.R), *result.t]
        return f"{result.name} " + " ".join(f"{v:.9g}" for v in numbers) + f"  {stats}"
    numbers = result.cam_to_world.reshape(-1)
    return f"{result.name} " + " ".join(f"{v:.9g}" for v in numbers) + f"  {stats}"
