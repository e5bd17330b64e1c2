"""A COLMAP project as train/test frames: undistortion, observations, split, loading.

Owns the run-time reading of a COLMAP model over its images (:func:`open_colmap`, and the
project folder ``images/`` + ``sparse/[0/]`` + optional ``test_list.txt``:
:func:`open_colmap_scene`): the train/test split of the model's images
(:func:`split_images`), the undistortion of images and keypoints to the pinhole ``K`` with
OpenCV, the optional resize to a short side, and each frame's observations of triangulated
points (``Frame.sparse_pixels`` / ``sparse_points``). The model files themselves are
:mod:`sgl_jax.data.colmap`; writing a project as a DSAC*/ACE scene is
:mod:`sgl_jax.data.colmap_import`.

Pixel convention (:mod:`sgl_jax.geometry`, COLMAP's too): pixel centres at +0.5. OpenCV's
*raster* functions (``initUndistortRectifyMap``/``remap``) instead put pixel centres on
integers, so the image undistortion shifts the principal point by -0.5 for them (see
:func:`undistort_image`); the point functions (``undistortPoints``) are convention-free because
points and K move together.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from sgl_jax import geometry
from sgl_jax.data.colmap import (
    Image,
    Model,
    cam_to_world_from_colmap,
    camera_intrinsics,
    find_model_files,
    read_model,
)
from sgl_jax.data.records import DataError, Frame, FrameList, Problems, read_color

TEST_LIST_FILE = "test_list.txt"  # optional, beside images/ and sparse/ of a COLMAP project
DEFAULT_TEST_EVERY = 8  # LLFF / Mip-NeRF 360 convention: images 0, 8, 16, ... are test
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# cv2.undistortPoints runs a fixed 5 iterations by default, which leaves sub-pixel errors under
# strong distortion; iterate to convergence instead.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


# ---------------------------------------------------------------- undistortion and observations


def undistort_points(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Undistorted pixels ``[M, 2]`` float64 (same ``K``) of raw observations ``[M, 2]``."""
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    if not np.any(dist) or len(pixels) == 0:
        return pixels.copy()
    out = cv2.undistortPoints(
        pixels[:, None, :], K, np.asarray(dist, np.float64), P=K, criteria=UNDISTORT_CRITERIA
    )
    return out.reshape(-1, 2)


def undistort_image(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The image ``[H, W, C]`` (any dtype) resampled to the pinhole camera ``K`` (same size).

    Bilinear; pixels whose source lies outside the distorted image become 0. OpenCV's raster
    maps index pixel centres by integers, ours sit at +0.5, hence the shifted principal point.
    """
    if not np.any(dist):
        return image
    height, width = image.shape[:2]
    K_cv = np.array(K, np.float64)
    K_cv[:2, 2] -= geometry.PIXEL_CENTER_OFFSET
    map_x, map_y = cv2.initUndistortRectifyMap(
        K_cv, np.asarray(dist, np.float64), None, K_cv, (width, height), cv2.CV_32FC1
    )
    return cv2.remap(
        image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def image_observations(
    model: Model, image: Image, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(pixels [M, 2] float32, points [M, 3] float64)``: the image's observations of
    triangulated points, undistorted to ``K``, keeping those inside the image."""
    camera = model.cameras[image.camera_id]
    rows = model.point_rows(image.point3d_ids)
    keep = rows >= 0
    pixels = undistort_points(image.xys[keep], K, dist)
    points = model.points.xyz[rows[keep]].reshape(-1, 3)
    inside = (
        (pixels[:, 0] >= 0)
        & (pixels[:, 0] < camera.width)
        & (pixels[:, 1] >= 0)
        & (pixels[:, 1] < camera.height)
    )
    return pixels[inside].astype(np.float32), points[inside]


# ---------------------------------------------------------------- split


def frame_name(image_name: str) -> str:
    """Our frame name of a COLMAP image name: the relative path without its image extension."""
    path = Path(image_name)
    return str(path.with_suffix("")) if path.suffix.lower() in IMAGE_EXTENSIONS else image_name


def split_images(
    names: Sequence[str], test_every: int | None = None, test_list: str | Path | None = None
) -> dict[str, list[str]]:
    """``{"train": [...], "test": [...]}`` of image ``names`` (sorted within each split).

    ``test_list``: a file naming the test images (one a line, with or without extension, ``#``
    comments); ``test_every=N``: images ``0, N, 2N, ...`` in sorted order are test images.
    Exactly one of the two must be given.
    """
    if (test_every is None) == (test_list is None):
        raise ValueError("give exactly one of test_every and test_list")
    ordered = sorted(names)
    if test_every is not None:
        if test_every < 2:
            raise ValueError(f"test_every must be >= 2 (got {test_every}); 1 leaves no training")
        test = set(ordered[::test_every])
    else:
        wanted = {
            frame_name(line.strip())
            for line in Path(test_list).read_text().splitlines()
            if line.strip() and not line.strip().startswith("#")
        }
        by_frame = {frame_name(n): n for n in ordered}
        missing = sorted(wanted - by_frame.keys())
        if missing:
            raise ValueError(
                f"{test_list}: {len(missing)} test images are not in the model, e.g. {missing[:3]}"
            )
        test = {by_frame[w] for w in wanted}
    return {
        "train": [n for n in ordered if n not in test],
        "test": [n for n in ordered if n in test],
    }


# ---------------------------------------------------------------- scenes


def find_model_dir(folder: str | Path) -> Path | None:
    """The model folder of a COLMAP project ``folder``: ``sparse/0``, ``sparse`` or itself."""
    folder = Path(folder)
    for candidate in (folder / "sparse" / "0", folder / "sparse", folder):
        try:
            find_model_files(candidate)
        except FileNotFoundError:
            continue
        return candidate
    return None


def is_colmap_scene(folder: str | Path) -> bool:
    """Whether ``folder`` holds ``images/`` and a COLMAP model (``sparse/0``, ``sparse``)."""
    folder = Path(folder)
    return (folder / "images").is_dir() and find_model_dir(folder) is not None


class ColmapSplit:
    """The images of one split, undistorted on load; ``load(i)`` reads frame i."""

    def __init__(
        self,
        model: Model,
        images: list[Image],
        images_dir: Path,
        problems: Problems,
        short_side: int | None,
    ):
        self.model = model
        self.images, self.paths, self.names, self.K, self.dist = [], [], [], [], []
        sizes = {}
        for image in images:
            path = images_dir / image.name
            if not path.is_file():
                problems.report(DataError(path, "image of the COLMAP model is missing"))
                continue
            camera = model.cameras[image.camera_id]
            try:
                K, dist = camera_intrinsics(camera)
            except ValueError as error:
                problems.report(DataError(path, str(error)))
                continue
            sizes.setdefault((camera.width, camera.height), image.name)
            self.images.append(image)
            self.paths.append(path)
            self.names.append(frame_name(image.name))
            self.K.append(K)
            self.dist.append(dist)
        if not self.images:
            raise DataError(images_dir, "no usable images of the COLMAP model in this split")
        if len(sizes) > 1:
            raise DataError(
                images_dir,
                "images of one split must share one size (batches have fixed shapes); found "
                + ", ".join(f"{w}x{h} (e.g. {name})" for (w, h), name in sizes.items()),
            )
        self.source_size = next(iter(sizes))
        self.image_size = self.source_size
        if short_side is not None:
            factor = short_side / min(self.source_size)
            self.image_size = tuple(int(round(n * factor)) for n in self.source_size)
        # Continuous pixel coordinates scale by (sx, sy) exactly (the corner (0, 0) is fixed),
        # so K and observations are scaled, the undistortion itself runs at source size.
        self.scale = np.array(self.image_size, np.float64) / self.source_size
        self.cam_to_world = cam_to_world_from_colmap(
            np.stack([im.qvec for im in self.images]), np.stack([im.tvec for im in self.images])
        )

    def needs_resampling(self, index: int) -> bool:
        return bool(np.any(self.dist[index])) or self.image_size != self.source_size

    def scaled_K(self, index: int) -> np.ndarray:
        return np.diag([*self.scale, 1.0]) @ self.K[index]

    def load(self, index: int) -> Frame:
        image = read_color(self.paths[index], self.source_size)
        K, dist = self.K[index], self.dist[index]
        pixels, points = image_observations(self.model, self.images[index], K, dist)
        image = undistort_image(image, K, dist)
        if self.image_size != self.source_size:
            image = cv2.resize(image, self.image_size, interpolation=cv2.INTER_AREA)
            pixels = (pixels * self.scale).astype(np.float32)
        return Frame(
            image=image,
            K=self.scaled_K(index),
            cam_to_world=self.cam_to_world[index].copy(),
            depth=None,
            name=self.names[index],
            sparse_pixels=pixels,
            sparse_points=points,
        )


def open_splits(
    model_dir: str | Path,
    images_dir: str | Path,
    problems: Problems,
    test_every: int | None,
    test_list: str | Path | None,
    short_side: int | None,
) -> dict[str, ColmapSplit]:
    """``{"train", "test"}`` -> :class:`ColmapSplit` of the model in ``model_dir``: what
    :func:`open_colmap` serves as frame lists and ``colmap_import`` writes out."""
    if short_side is not None and short_side < 8:
        raise ValueError(f"short_side must be at least one 8 px patch, got {short_side}")
    model = read_model(model_dir)
    by_name = {image.name: image for image in model.images.values()}
    names = split_images(list(by_name), test_every=test_every, test_list=test_list)
    return {
        which: ColmapSplit(
            model, [by_name[n] for n in names[which]], Path(images_dir), problems, short_side
        )
        for which in ("train", "test")
    }


def open_colmap(
    model_dir: str | Path,
    images_dir: str | Path,
    problems: Problems,
    *,
    test_every: int | None = None,
    test_list: str | Path | None = None,
    short_side: int | None = None,
) -> dict[str, FrameList]:
    """Both splits of a COLMAP model over ``images_dir``, undistorted to pinhole on load.

    Frames carry the model's pinhole K, camera-to-world poses, no depth, and the undistorted
    observations of triangulated points as ``sparse_pixels`` / ``sparse_points``.
    ``short_side``: images are resized (after undistortion) so their short side has this many
    pixels, K and observations scaled to match; None keeps the model's resolution.
    """
    splits = open_splits(model_dir, images_dir, problems, test_every, test_list, short_side)
    return {
        which: FrameList(
            names=split.names,
            cam_to_world=split.cam_to_world,
            intrinsics=np.stack([split.scaled_K(i) for i in range(len(split.names))]),
            load=split.load,
            image_size=split.image_size,
            has_depth=False,
        )
        for which, split in splits.items()
    }


def open_colmap_scene(
    folder: str | Path,
    problems: Problems,
    *,
    test_every: int | None = None,
    short_side: int | None = None,
) -> dict[str, FrameList]:
    """A COLMAP project folder (``images/`` + ``sparse/[0/]``) as splits: ``test_list.txt``
    beside them names the test images, else every ``test_every``-th (default 8) image is one.
    ``short_side`` as in :func:`open_colmap`."""
    folder = Path(folder)
    model_dir = find_model_dir(folder)
    if model_dir is None or not (folder / "images").is_dir():
        raise DataError(folder, "not a COLMAP project (need images/ and sparse/0 or sparse/)")
    test_list = folder / TEST_LIST_FILE
    images = folder / "images"
    if test_list.is_file() and test_every is None:
        return open_colmap(model_dir, images, problems, test_list=test_list, short_side=short_side)
    every = DEFAULT_TEST_EVERY if test_every is None else test_every
    return open_colmap(model_dir, images, problems, test_every=every, short_side=short_side)
