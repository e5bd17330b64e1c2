"""The per-frame record (Frame), lazily loaded frame lists, and checked readers of files.

Every dataset loader produces the same :class:`Frame`; a split is a :class:`FrameList` whose
poses and intrinsics are known without reading any image. Bad files raise :class:`DataError`,
which names the file and the problem; with ``skip_bad_frames`` the loaders log and drop such
frames instead (see :class:`Problems`). Nothing silently becomes zeros.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import chex
import cv2
import numpy as np

from sgl_jax.config import DataConfig
from sgl_jax.progress import progress_bar

LOG = logging.getLogger("sgl_jax.data")

# A rotation is accepted as rigid when |R R^T - I| and |det R - 1| stay below this; real
# 7-Scenes poses deviate by up to ~2e-4, a corrupted matrix by far more.
RIGID_TOLERANCE = 1e-2

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
_JPEG_START = b"\xff\xd8"
_JPEG_END = b"\xff\xd9"


class DataError(ValueError):
    """A bad or missing data file; ``path`` names it, ``problem`` says what is wrong."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


@dataclasses.dataclass(frozen=True)
class Frame:
    """One training or test image with its ground truth.

    image [H, W, 3] uint8 RGB; K [3, 3] float64 (full pinhole, pixel-centre convention of
    ``geometry``); cam_to_world [4, 4] float64; depth [H, W] float32 metres registered to the
    colour camera, 0 = invalid, or None; name like "seq-01/frame-000000"; sparse_pixels [M, 2]
    float32 (x, y) and sparse_points [M, 3] float64 world: SfM points seen by the image, or None.
    """

    image: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    depth: np.ndarray | None
    name: str
    sparse_pixels: np.ndarray | None = None
    sparse_points: np.ndarray | None = None

    def __post_init__(self) -> None:
        image = self.image
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(
                f"{self.name}: image must be [H, W, 3] uint8, got {image.dtype} {image.shape}"
            )
        chex.assert_shape(self.K, (3, 3))
        chex.assert_shape(self.cam_to_world, (4, 4))
        if self.depth is not None and self.depth.shape != image.shape[:2]:
            raise ValueError(
                f"{self.name}: depth {self.depth.shape} does not match image {image.shape[:2]}"
            )
        if (self.sparse_pixels is None) != (self.sparse_points is None):
            raise ValueError(f"{self.name}: sparse_pixels and sparse_points come together")
        if self.sparse_pixels is not None:
            chex.assert_shape(self.sparse_pixels, (None, 2))
            chex.assert_shape(self.sparse_points, (len(self.sparse_pixels), 3))


class Problems:
    """Collects bad-data findings: raises at once, or (``skip=True``) logs and records them."""

    def __init__(self, skip: bool) -> None:
        self.skip = skip
        self.found: list[tuple[str, str]] = []

    def report(self, error: DataError) -> None:
        """Raises ``error`` unless skipping; then logs it and keeps (path, problem)."""
        if not self.skip:
            raise error
        LOG.warning("skipping bad data: %s", error)
        self.found.append((error.path, error.problem))


class FrameList:
    """A split: ``len``, ``[i]`` -> :class:`Frame` (loaded on access), poses without images.

    ``names`` list[str]; ``cam_to_world`` [N, 4, 4] float64; ``K(i)`` [3, 3] float64;
    ``image_size`` (W, H) of every frame; ``has_depth`` whether frames carry dense depth.
    """

    def __init__(
        self,
        names: Sequence[str],
        cam_to_world: np.ndarray,
        intrinsics: np.ndarray,
        load: Callable[[int], Frame],
        image_size: tuple[int, int],
        has_depth: bool,
    ) -> None:
        self.names = list(names)
        self.cam_to_world = np.asarray(cam_to_world, dtype=np.float64).reshape(-1, 4, 4)
        self._intrinsics = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)
        if not (len(self.names) == len(self.cam_to_world) == len(self._intrinsics)):
            raise ValueError("names, cam_to_world and intrinsics must have one entry per frame")
        self._load = load
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.has_depth = has_depth

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        return self._load(int(index) % len(self))

    def K(self, index: int) -> np.ndarray:
        """Intrinsics [3, 3] float64 of frame ``index`` (no image is read)."""
        return self._intrinsics[index].copy()

    def subset(self, indices: Sequence[int]) -> FrameList:
        """The frames at ``indices`` (in that order) as a FrameList of their own."""
        indices = [int(i) for i in indices]
        return FrameList(
            [self.names[i] for i in indices],
            self.cam_to_world[indices],
            self._intrinsics[indices],
            lambda i: self._load(indices[i]),
            self.image_size,
            self.has_depth,
        )


def drop_bad_frames(frames: FrameList, config: DataConfig, progress: bool = True) -> FrameList:
    """``frames`` without those that fail to load, when ``config.skip_bad_frames`` is set.

    Every frame is loaded once (``config.loader_threads`` threads) so that a bad one is left
    out before anything samples the split; each is logged by name and problem and the count
    is logged at the end. Without the option ``frames`` comes back unchanged (nothing read):
    the first bad frame then raises its :class:`DataError` where it is used.
    """
    if not config.skip_bad_frames:
        return frames

    def problem(index: int) -> DataError | None:
        try:
            frames[index]
        except DataError as error:
            return error
        return None

    with ThreadPoolExecutor(max_workers=max(1, config.loader_threads)) as pool:
        found = list(
            progress_bar(
                pool.map(problem, range(len(frames))),
                total=len(frames),
                desc="checking frames",
                unit="frame",
                disable=not progress,
                leave=False,
            )
        )
    bad = [i for i, error in enumerate(found) if error is not None]
    for i in bad:
        LOG.warning("leaving out bad frame %s: %s", frames.names[i], found[i])
    if bad:
        LOG.warning("left out %d bad frame(s) of %d (data.skip_bad_frames)", len(bad), len(frames))
    if len(bad) == len(frames):
        raise DataError(frames.names[0], "no frame of the split could be loaded")
    return frames.subset([i for i, error in enumerate(found) if error is None]) if bad else frames


@dataclasses.dataclass
class Scene:
    """A scene on disk: ``split("train" | "test")`` -> :class:`FrameList`.

    ``bad_frames`` lists (file, problem) of everything skipped while opening (only non-empty
    with ``skip_bad_frames``).
    """

    name: str
    root: Path
    layout: str
    splits: dict[str, FrameList]
    bad_frames: list[tuple[str, str]]

    def split(self, which: str) -> FrameList:
        if which not in self.splits:
            raise KeyError(f"scene {self.name!r} has splits {sorted(self.splits)}, not {which!r}")
        return self.splits[which]


def _check_complete(path: Path, data: bytes) -> None:
    """Truncated PNG/JPEG files decode to partly grey images without an error; catch them."""
    if data.startswith(_PNG_SIGNATURE):
        if not data.rstrip(b"\x00").endswith(_PNG_END):
            raise DataError(path, "truncated PNG (no IEND chunk at the end)")
    elif data.startswith(_JPEG_START):
        if not data.rstrip(b"\x00").endswith(_JPEG_END):
            raise DataError(path, "truncated JPEG (no end-of-image marker)")


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, "file is missing") from None
    except OSError as error:
        raise DataError(path, f"cannot read file ({error})") from None
    if not data:
        raise DataError(path, "file is empty")
    _check_complete(path, data)
    return data


def read_color(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """RGB image [H, W, 3] uint8 of a PNG/JPEG; ``expected_size`` (W, H) is enforced."""
    path = Path(path)
    image = cv2.imdecode(np.frombuffer(_read_bytes(path), np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(path, "not a readable image")
    _check_size(path, image, expected_size)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def image_size(path: str | Path) -> tuple[int, int]:
    """``(W, H)`` of the PNG/JPEG at ``path`` (decoded and checked like :func:`read_color`)."""
    image = read_color(path)
    return image.shape[1], image.shape[0]


def read_depth_mm(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Depth [H, W] float32 metres of a 16-bit PNG in millimetres; 0 and 65535 become 0."""
    path = Path(path)
    raw = cv2.imdecode(np.frombuffer(_read_bytes(path), np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(path, "not a readable depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DataError(path, f"depth must be single-channel uint16, got {raw.dtype} {raw.shape}")
    _check_size(path, raw, expected_size)
    invalid = (raw == 0) | (raw == np.iinfo(np.uint16).max)
    return np.where(invalid, 0.0, raw.astype(np.float32) / 1000.0).astype(np.float32)


def _check_size(path: Path, image: np.ndarray, expected_size: tuple[int, int] | None) -> None:
    if expected_size is not None and (image.shape[1], image.shape[0]) != tuple(expected_size):
        raise DataError(
            path,
            f"wrong size {image.shape[1]}x{image.shape[0]}, expected "
            f"{expected_size[0]}x{expected_size[1]} (the size of the scene's first frame)",
        )


def validate_pose(matrix: np.ndarray, source: str | Path) -> np.ndarray:
    """Returns ``matrix`` [4, 4] float64 if finite and rigid, else raises DataError(source)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise DataError(source, f"pose must be 4x4, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise DataError(source, "pose has non-finite entries")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise DataError(source, f"pose's last row must be 0 0 0 1, got {matrix[3].tolist()}")
    R = matrix[:3, :3]
    off = np.abs(R @ R.T - np.eye(3)).max()
    det = np.linalg.det(R)
    if off > RIGID_TOLERANCE or abs(det - 1.0) > RIGID_TOLERANCE:
        raise DataError(
            source,
            f"pose is not rigid: |R R^T - I| = {off:.3g}, det R = {det:.4f} (need orthonormal, +1)",
        )
    return matrix


def read_pose(path: str | Path) -> np.ndarray:
    """Camera-to-world [4, 4] float64 of a whitespace-separated 4x4 text file (7-Scenes)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(path, "pose file is missing") from None
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(path, f"cannot read pose file ({error})") from None
    tokens = text.split()
    if len(tokens) != 16:
        raise DataError(path, f"pose file must hold 16 numbers (4x4), found {len(tokens)}")
    try:
        values = [float(token) for token in tokens]
    except ValueError as error:
        raise DataError(path, f"pose file holds a non-number ({error})") from None
    return validate_pose(np.array(values).reshape(4, 4), path)
