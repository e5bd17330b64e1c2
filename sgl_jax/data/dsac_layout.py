"""The DSAC*/ACE scene layout: reading it as :class:`FrameList` s, and writing frames into it.

``<scene>/train|test/`` each hold per-frame files in sub-folders, matched by file stem:

* ``rgb/<name>[.color].png|jpg`` -- the colour image;
* ``poses/<name>[.pose].txt`` -- the 4x4 camera-to-world matrix (text);
* ``calibration/<name>[.calibration].txt`` -- either one number, the focal length in pixels
  (``fx = fy = f``, principal point at the image centre ``(W / 2, H / 2)``, which is the centre
  line of the image in our pixel-centre convention), or a 3x3 K (any fx, fy, cx, cy);
* ``depth/<name>[.depth].png`` -- optional, 16-bit millimetres registered to the colour camera
  (0 and 65535 invalid);
* ``sparse/<name>.txt`` -- optional (our extension, written by ``bin/import-colmap``): one SfM
  observation ``x y X Y Z`` a line (undistorted pixel, world point), the frame's sparse targets.

Frame names are the stems without the ``.color``/``.pose``/... tags (``seq-01-frame-000000``).
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np

from sgl_jax import geometry
from sgl_jax.data.records import (
    DataError,
    Frame,
    FrameList,
    Problems,
    image_size,
    read_color,
    read_depth_mm,
    read_pose,
)

SPLITS = ("train", "test")
FOLDERS = ("rgb", "poses", "calibration", "depth", "sparse")
RGB_EXTENSIONS = (".png", ".jpg", ".jpeg")
SPARSE_FORMAT = "%.9g %.9g %.17g %.17g %.17g"  # float32 pixels, float64 world points
_TAG = re.compile(r"\.(color|pose|calibration|depth)$", re.IGNORECASE)


def frame_stem(path: Path) -> str:
    """``seq-01-frame-000000`` of ``.../seq-01-frame-000000.color.png`` (tags stripped)."""
    return _TAG.sub("", path.name[: -len(path.suffix)] if path.suffix else path.name)


def is_dsac_layout(root: Path) -> bool:
    """Whether ``root`` holds ``train/`` or ``test/`` with ``rgb/`` and ``poses/`` inside."""
    return any((root / s / "rgb").is_dir() and (root / s / "poses").is_dir() for s in SPLITS)


def read_calibration(path: Path, image_size: tuple[int, int]) -> np.ndarray:
    """K [3, 3] float64 of a calibration file: one focal (centre at (W/2, H/2)) or a 3x3 K."""
    try:
        values = np.array(path.read_text().split(), np.float64)
    except FileNotFoundError:
        raise DataError(path, "calibration file is missing") from None
    except ValueError as error:
        raise DataError(path, f"calibration holds a non-number ({error})") from None
    if values.size == 1:
        width, height = image_size
        K = geometry.intrinsics(values[0], values[0], width / 2.0, height / 2.0)
    elif values.size == 9:
        K = values.reshape(3, 3)
    else:
        raise DataError(path, f"calibration must be 1 number (focal) or 3x3 K, got {values.size}")
    try:
        geometry.validate_intrinsics(K)
    except ValueError as error:
        raise DataError(path, str(error)) from None
    return K


def read_sparse(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(pixels [M, 2] float32, points [M, 3] float64)`` of a ``sparse/`` file."""
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except (OSError, ValueError) as error:
        raise DataError(path, f"cannot read sparse observations ({error})") from None
    if table.size == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 3))
    if table.shape[1] != 5:
        raise DataError(path, f"sparse lines must be 'x y X Y Z', got {table.shape[1]} columns")
    return table[:, :2].astype(np.float32), table[:, 2:]


def _files_by_stem(folder: Path, extensions: tuple[str, ...]) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    files = {}
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.suffix.lower() in extensions:
            stem = frame_stem(path)
            if stem in files:
                raise DataError(path, f"two files for frame {stem!r} (also {files[stem].name})")
            files[stem] = path
    return files


class _DsacSplit:
    """File lists of one split; ``load(i)`` reads frame i."""

    def __init__(self, folder: Path, problems: Problems) -> None:
        rgb = _files_by_stem(folder / "rgb", RGB_EXTENSIONS)
        if not rgb:
            raise DataError(folder / "rgb", "no .png/.jpg images")
        poses = _files_by_stem(folder / "poses", (".txt",))
        calibration = _files_by_stem(folder / "calibration", (".txt",))
        depth = _files_by_stem(folder / "depth", (".png",))
        sparse = _files_by_stem(folder / "sparse", (".txt",))
        self.has_depth = bool(depth)
        self.image_size = image_size(next(iter(rgb.values())))
        self.names, self.rgb, self.depth, self.sparse = [], [], [], []
        cam_to_world, Ks = [], []
        for name, image_path in rgb.items():
            try:
                pose = read_pose(poses.get(name, folder / "poses" / f"{name}.pose.txt"))
                K = read_calibration(
                    calibration.get(name, folder / "calibration" / f"{name}.calibration.txt"),
                    self.image_size,
                )
                # A folder that exists must cover every frame: a half-filled depth/ is a
                # broken export, not a scene without depth.
                for files, sub in ((depth, "depth"), (sparse, "sparse")):
                    if files and name not in files:
                        raise DataError(folder / sub / name, f"{sub}/ has no file for this frame")
            except DataError as error:
                problems.report(error)
                continue
            self.names.append(name)
            self.rgb.append(image_path)
            self.depth.append(depth.get(name))
            self.sparse.append(sparse.get(name))
            cam_to_world.append(pose)
            Ks.append(K)
        if not self.names:
            raise DataError(folder, "no usable frames in this split")
        self.cam_to_world = np.stack(cam_to_world)
        self.K = np.stack(Ks)

    def load(self, index: int) -> Frame:
        image = read_color(self.rgb[index], self.image_size)
        depth = None
        if self.depth[index] is not None:
            depth = read_depth_mm(self.depth[index], self.image_size)
        pixels = points = None
        if self.sparse[index] is not None:
            pixels, points = read_sparse(self.sparse[index])
        return Frame(
            image=image,
            K=self.K[index].copy(),
            cam_to_world=self.cam_to_world[index].copy(),
            depth=depth,
            name=self.names[index],
            sparse_pixels=pixels,
            sparse_points=points,
        )


def open_dsac_layout(root: Path, problems: Problems) -> dict[str, FrameList]:
    """The ``train`` and ``test`` splits present under ``root`` as lazy :class:`FrameList` s."""
    splits = {}
    for which in SPLITS:
        if not (root / which / "rgb").is_dir():
            continue
        split = _DsacSplit(root / which, problems)
        splits[which] = FrameList(
            names=split.names,
            cam_to_world=split.cam_to_world,
            intrinsics=split.K,
            load=split.load,
            image_size=split.image_size,
            has_depth=split.has_depth,
        )
    if not splits:
        raise DataError(root, "no train/rgb or test/rgb folder (DSAC*/ACE layout)")
    return splits


# ---------------------------------------------------------------- writing


def write_frame(
    root: Path,
    split: str,
    name: str,
    cam_to_world: np.ndarray,
    K: np.ndarray,
    *,
    image: np.ndarray | None = None,
    image_file: Path | None = None,
    depth_m: np.ndarray | None = None,
    sparse_pixels: np.ndarray | None = None,
    sparse_points: np.ndarray | None = None,
) -> None:
    """Writes one frame into the layout under ``root/split``.

    Either ``image`` [H, W, 3] uint8 RGB (written as PNG) or ``image_file`` (copied byte for
    byte, keeping its extension: no re-encoding of JPEGs that need no undistortion). ``K`` is
    written as a full 3x3 matrix; ``depth_m`` [H, W] metres as 16-bit millimetres (0 invalid).
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if (image is None) == (image_file is None):
        raise ValueError("give exactly one of image and image_file")
    if "/" in name or not name:
        raise ValueError(f"frame name {name!r} must be a non-empty file stem without '/'")
    geometry.validate_intrinsics(K)
    base = Path(root) / split
    for folder in FOLDERS[:3]:
        (base / folder).mkdir(parents=True, exist_ok=True)
    if image is not None:
        _write_image(base / "rgb" / f"{name}.png", image[:, :, ::-1])
    else:
        shutil.copyfile(image_file, base / "rgb" / f"{name}{Path(image_file).suffix.lower()}")
    np.savetxt(base / "poses" / f"{name}.txt", np.asarray(cam_to_world, np.float64), fmt="%.17g")
    np.savetxt(base / "calibration" / f"{name}.txt", np.asarray(K, np.float64), fmt="%.17g")
    if depth_m is not None:
        (base / "depth").mkdir(exist_ok=True)
        millimetres = np.round(np.asarray(depth_m, np.float64) * 1000.0)
        millimetres = np.clip(millimetres, 0, np.iinfo(np.uint16).max - 1).astype(np.uint16)
        _write_image(base / "depth" / f"{name}.png", millimetres)
    if sparse_pixels is not None:
        (base / "sparse").mkdir(exist_ok=True)
        table = np.concatenate(
            [np.asarray(sparse_pixels, np.float64), np.asarray(sparse_points, np.float64)], axis=1
        )
        np.savetxt(base / "sparse" / f"{name}.txt", table.reshape(-1, 5), fmt=SPARSE_FORMAT)


def _write_image(path: Path, array: np.ndarray) -> None:
    if not cv2.imwrite(str(path), array):
        raise OSError(f"{path}: OpenCV could not write the image")
