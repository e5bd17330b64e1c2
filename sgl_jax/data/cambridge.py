"""Cambridge Landmarks layout: list files, the NVM reconstruction, rescaled frames.

``<Scene>/dataset_train.txt`` / ``dataset_test.txt``: three header lines, then
``seqN/frameNNNNN.png X Y Z W P Q R`` (camera centre in world coordinates; world-to-camera
rotation as a quaternion, w first). ``reconstruction.nvm`` (NVM_V3) gives each image's focal
length and the SfM points with their measurements (u, v relative to the image centre, in the
original resolution). Images are rescaled so the short side is ``short_side`` px; K is scaled
to match and its principal point is the image centre. Frames carry no dense depth.
"""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import jax
import numpy as np

from sgl_jax.data.records import DataError, Frame, FrameList, Problems, read_color, validate_pose
from sgl_jax.geometry import intrinsics, quaternion_to_rotation

LIST_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
NVM_FILE = "reconstruction.nvm"
LIST_HEADER_LINES = 3


def _key(name: str) -> str:
    """Image names without extension: lists say .png where the NVM says .jpg."""
    return str(Path(name.replace("\\", "/")).with_suffix("")).lstrip("./")


def is_cambridge(root: Path) -> bool:
    return any((root / name).is_file() for name in LIST_FILES.values())


def parse_list_file(path: Path, problems: Problems) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, centres [N, 3], quaternions [N, 4] wxyz) of a dataset_*.txt file."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(path, "list file is missing") from None
    names, centres, quats = [], [], []
    for number, line in enumerate(lines[LIST_HEADER_LINES:], start=LIST_HEADER_LINES + 1):
        tokens = line.split()
        if not tokens:
            continue
        try:
            if len(tokens) != 8:
                raise ValueError(f"expected 'image X Y Z W P Q R' (8 fields), got {len(tokens)}")
            values = np.array([float(token) for token in tokens[1:]])
            if not np.all(np.isfinite(values)):
                raise ValueError("non-finite pose values")
            if np.linalg.norm(values[3:]) < 1e-6:
                raise ValueError("zero quaternion")
        except ValueError as error:
            problems.report(DataError(path, f"line {number}: {error}"))
            continue
        names.append(tokens[0])
        centres.append(values[:3])
        quats.append(values[3:])
    if not names:
        raise DataError(path, "list file names no images")
    return names, np.array(centres), np.array(quats)


def poses_from_list(centres: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """Camera-to-world [N, 4, 4] of camera centres [N, 3] and world-to-camera wxyz [N, 4]."""
    R = np.asarray(jax.vmap(quaternion_to_rotation)(quaternions), dtype=np.float64)
    poses = np.tile(np.eye(4), (len(centres), 1, 1))
    poses[:, :3, :3] = np.transpose(R, (0, 2, 1))
    poses[:, :3, 3] = centres
    return poses


class NVMModel:
    """The first model of an NVM_V3 file: per-image focal; per-image points, parsed lazily."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            lines = [line for line in path.read_text().splitlines() if line.strip()]
        except FileNotFoundError:
            raise DataError(
                path, "reconstruction.nvm is missing (needed for focal lengths)"
            ) from None
        if not lines or not lines[0].startswith("NVM_V3"):
            raise DataError(path, "not an NVM_V3 file (first line must start with NVM_V3)")
        self.focals: dict[str, float] = {}
        self.image_index: dict[str, int] = {}
        count = self._count(lines, 1, "camera count")
        for offset in range(count):
            tokens = self._line(lines, 2 + offset, "camera").split()
            try:
                focal = float(tokens[1])
            except (IndexError, ValueError):
                raise DataError(
                    path, f"line {3 + offset}: camera line needs 'name focal ...'"
                ) from None
            self.focals[_key(tokens[0])] = focal
            self.image_index[_key(tokens[0])] = offset
        self._points_start = 2 + count
        self._lines = lines
        self._lock = threading.Lock()
        self._per_image: list[tuple[np.ndarray, np.ndarray]] | None = None

    def _line(self, lines: list[str], index: int, what: str) -> str:
        if index >= len(lines):
            raise DataError(self.path, f"file ends before the {what} (truncated?)")
        return lines[index]

    def _count(self, lines: list[str], index: int, what: str) -> int:
        text = self._line(lines, index, what).split()[0]
        try:
            return int(text)
        except ValueError:
            raise DataError(self.path, f"expected the {what}, got {text!r}") from None

    def observations(self, image: int) -> tuple[np.ndarray, np.ndarray]:
        """(uv [M, 2] relative to the image centre, points [M, 3] world) seen by ``image``."""
        with self._lock:
            if self._per_image is None:
                self._per_image = self._parse_points()
        return self._per_image[image]

    def _parse_points(self) -> list[tuple[np.ndarray, np.ndarray]]:
        lines, start = self._lines, self._points_start
        count = self._count(lines, start, "point count") if start < len(lines) else 0
        images, uvs, xyzs = [], [], []
        for offset in range(count):
            tokens = self._line(lines, start + 1 + offset, "point").split()
            try:
                n = int(tokens[6])
                meas = np.array(tokens[7 : 7 + 4 * n], dtype=np.float64).reshape(n, 4)
                xyz = np.array(tokens[:3], dtype=np.float64)
            except (IndexError, ValueError):
                raise DataError(
                    self.path, f"point {offset}: expected 'x y z r g b n (img feat u v)*'"
                ) from None
            images.append(meas[:, 0].astype(np.int64))
            uvs.append(meas[:, 2:4])
            xyzs.append(np.broadcast_to(xyz, (n, 3)))
        if not images:
            return [(np.zeros((0, 2)), np.zeros((0, 3)))] * len(self.focals)
        image = np.concatenate(images)
        uv, xyz = np.concatenate(uvs), np.concatenate(xyzs)
        order = np.argsort(image, kind="stable")
        bounds = np.searchsorted(image[order], np.arange(len(self.focals) + 1))
        return [
            (uv[order[a:b]], xyz[order[a:b]]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]


class _CambridgeSplit:
    def __init__(
        self,
        root: Path,
        which: str,
        nvm: NVMModel,
        short_side: int,
        sparse: bool,
        problems: Problems,
    ) -> None:
        list_path = root / LIST_FILES[which]
        names, centres, quats = parse_list_file(list_path, problems)
        self.nvm, self.sparse = nvm, sparse
        self.names, self.paths, self.focals, self.nvm_index, poses = [], [], [], [], []
        for name, pose in zip(names, poses_from_list(centres, quats), strict=True):
            try:
                validate_pose(pose, f"{list_path} ({name})")
                path = root / name
                if not path.is_file():
                    raise DataError(path, f"image named in {list_path.name} is missing")
                if _key(name) not in nvm.focals:
                    raise DataError(nvm.path, f"has no camera for image {name}")
            except DataError as error:
                problems.report(error)
                continue
            self.names.append(_key(name))
            self.paths.append(path)
            self.focals.append(nvm.focals[_key(name)])
            self.nvm_index.append(nvm.image_index[_key(name)])
            poses.append(pose)
        if not self.names:
            raise DataError(list_path, "no usable frames in this split")
        self.cam_to_world = np.stack(poses)
        first = read_color(self.paths[0])
        self.original_size = (first.shape[1], first.shape[0])
        scale = short_side / min(self.original_size)
        self.size = tuple(int(round(s * scale)) for s in self.original_size)
        self.scale = (self.size[0] / self.original_size[0], self.size[1] / self.original_size[1])
        self.K = np.stack([self._intrinsics(f) for f in self.focals])

    def _intrinsics(self, focal: float) -> np.ndarray:
        sx, sy = self.scale
        return intrinsics(focal * sx, focal * sy, self.size[0] / 2.0, self.size[1] / 2.0)

    def load(self, index: int) -> Frame:
        image = read_color(self.paths[index], self.original_size)
        image = cv2.resize(image, self.size, interpolation=cv2.INTER_AREA)
        pixels = points = None
        if self.sparse:
            uv, xyz = self.nvm.observations(self.nvm_index[index])
            half = np.array(self.original_size, dtype=np.float64) / 2.0
            pixels = (uv + half) * np.array(self.scale)
            inside = np.all((pixels >= 0) & (pixels < np.array(self.size)), axis=1)
            pixels, points = pixels[inside].astype(np.float32), xyz[inside]
        return Frame(
            image=image,
            K=self.K[index].copy(),
            cam_to_world=self.cam_to_world[index].copy(),
            depth=None,
            name=self.names[index],
            sparse_pixels=pixels,
            sparse_points=points,
        )


def open_cambridge(
    root: Path, problems: Problems, short_side: int = 480, sparse: bool = True
) -> dict[str, FrameList]:
    """Both splits of a Cambridge Landmarks scene folder as lazily loaded FrameLists."""
    nvm = NVMModel(root / NVM_FILE)
    splits = {}
    for which in LIST_FILES:
        split = _CambridgeSplit(root, which, nvm, short_side, sparse, problems)
        splits[which] = FrameList(
            names=split.names,
            cam_to_world=split.cam_to_world,
            intrinsics=split.K,
            load=split.load,
            image_size=split.size,
            has_depth=False,
        )
    return splits
