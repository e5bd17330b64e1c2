"""Microsoft 7-Scenes layout: split files, frames, poses and depth re-registration.

``<scene>/TrainSplit.txt`` and ``TestSplit.txt`` name sequences (``sequence1`` -> ``seq-01``);
each sequence folder holds ``frame-NNNNNN.color.png`` (or ``.color.jpg``),
``frame-NNNNNN.depth.png`` (uint16 mm; 0 and 65535 invalid) and ``frame-NNNNNN.pose.txt``
(camera-to-world). The raw depth comes from the depth camera (focal 585 at 640x480), so it is
re-registered into the colour camera (focal 525) by back-projection, projection and a
nearest-depth z-buffer; ``depth_dir`` instead reads depth already rendered in the colour camera.

The dataset's poses are the depth camera's (KinectFusion tracked it), and the colour camera
sits beside it. ``calibration`` says how the two relate (:data:`CALIBRATIONS`): ``"none"``
treats them as sharing centre and orientation (the dataset's own convention, and that of depth
rendered at its poses); ``"baseline"`` places the colour camera at the published Kinect
calibration's offset (2.56 cm along the depth camera's x axis) with the same orientation;
``"liris"`` applies that whole published calibration, rotation included (ACE's "calibrated"
7-Scenes setup). Either of the last two moves each depth point into the colour camera before
it is projected, and maps each pose onto the colour sensor (``cam_to_world @
inv(depth_to_color)``), so that a colour pixel's target is the scene point that pixel saw.
On redkitchen-dev the colour edges sit 11 / 6 / 4 px (640x480) beside the depth edges at
depths under 1.5 / 1.5-2.5 / over 2.5 m without calibration (a parallax), 0-2 px with
``"baseline"`` and 6-7 px the other way with ``"liris"``; ``"baseline"`` still did not give a
better pose there, so the presets keep ``"none"`` (docs/ACCURACY.md, session 20).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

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
from sgl_jax.data.targets import splat_nearest
from sgl_jax.geometry import PIXEL_CENTER_OFFSET, intrinsics

# The published calibration, stated for 640x480 images; other sizes scale it.
REFERENCE_SIZE = (640, 480)
COLOR_FOCAL = 525.0
DEPTH_FOCAL = 585.0
PRINCIPAL_POINT = (320.0, 240.0)
# Depth-camera coordinates -> colour-camera coordinates (metres) of the Kinect v1 calibration
# published with the LIRIS activities dataset (projet.liris.cnrs.fr/voir/activities-dataset/
# kinect-calibration.html), the one ACE's "calibrated" 7-Scenes setup applies.
LIRIS_DEPTH_TO_COLOR = np.array(
    [
        [
            9.9996518012567637e-01,
            2.6765126468950343e-03,
            -7.9041012313000904e-03,
            -2.5558943178152542e-02,
        ],
        [
            -2.7409311281316700e-03,
            9.9996302803027592e-01,
            -8.1504520778013286e-03,
            1.0109636268061706e-04,
        ],
        [
            7.8819942130445332e-03,
            8.1718328771890631e-03,
            9.9993554558014031e-01,
            2.0318321729487039e-03,
        ],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
BASELINE_DEPTH_TO_COLOR = np.eye(4)
BASELINE_DEPTH_TO_COLOR[:3, 3] = LIRIS_DEPTH_TO_COLOR[:3, 3]
# calibration name -> depth-to-colour transform [4, 4] (None: shared centre and orientation)
CALIBRATIONS: dict[str, np.ndarray | None] = {
    "none": None,
    "baseline": BASELINE_DEPTH_TO_COLOR,
    "liris": LIRIS_DEPTH_TO_COLOR,
}

SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
COLOR_SUFFIXES = (".color.png", ".color.jpg")
_SPLIT_LINE = re.compile(r"^sequence(\d+)$", re.IGNORECASE)
_FRAME_FILE = re.compile(r"^(frame-\d+)\.color\.(png|jpg)$")


def camera_intrinsics(size: tuple[int, int], focal: float = COLOR_FOCAL) -> np.ndarray:
    """K [3, 3] float64 of a 7-Scenes camera with ``focal`` (at 640x480) for an image (W, H)."""
    sx, sy = size[0] / REFERENCE_SIZE[0], size[1] / REFERENCE_SIZE[1]
    return intrinsics(focal * sx, focal * sy, PRINCIPAL_POINT[0] * sx, PRINCIPAL_POINT[1] * sy)


def register_depth(
    depth: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    color_size: tuple[int, int],
    depth_to_color: np.ndarray | None = None,
) -> np.ndarray:
    """Depth [H, W] float32 in the colour camera of raw depth [Hd, Wd] (metres, 0 = invalid).

    Each valid depth pixel centre is back-projected with ``K_depth``, moved into the colour
    camera by ``depth_to_color`` [4, 4] (default: none, both cameras share centre and
    orientation, 7-Scenes' convention), projected with ``K_color`` and written, with its
    colour-camera depth, to the colour pixel containing it; where several land in one pixel the
    nearest depth wins.

    With both intrinsics free of skew (the 7-Scenes cameras) a depth pixel's colour pixel does
    not depend on its depth and its column depends on its column alone (its row on its row),
    so the z-buffer is a minimum over fixed, contiguous blocks of depth pixels: two
    ``np.minimum.reduceat`` passes (:func:`_register_separable`, the same result as the
    general per-pixel splat, about 10x faster). Other intrinsics, and any extrinsics, take the
    general path.
    """
    if depth_to_color is None and _separable(K_depth) and _separable(K_color):
        return _register_separable(depth, K_depth, K_color, color_size)
    return _register_splat(depth, K_depth, K_color, color_size, depth_to_color)


def _separable(K: np.ndarray) -> bool:
    """Whether K is an upper-triangular pinhole without skew (x from u only, y from v only)."""
    K = np.asarray(K, np.float64)
    return K[0, 1] == 0 and K[1, 0] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])


def _target_cells(K_depth: np.ndarray, K_color: np.ndarray, axis: int, count: int) -> np.ndarray:
    """Colour column (axis 0) or row (axis 1) [count] int64 of each depth column or row centre:
    the general path's projection of a unit-depth point, whose depth cancels."""
    centres = np.arange(count) + PIXEL_CENTER_OFFSET
    Kd = np.linalg.inv(K_depth)
    ray = Kd[axis, axis] * centres + Kd[axis, 2]  # the ray's x (or y) at z = 1
    return np.floor(K_color[axis, axis] * ray + K_color[axis, 2]).astype(np.int64)


def _block_min(values: np.ndarray, targets: np.ndarray, size: int, axis: int) -> np.ndarray:
    """Minimum of ``values`` along ``axis`` over the slices sharing a target index (targets
    non-decreasing along that axis), placed at those indices of a length-``size`` axis; slices
    whose target lies outside ``[0, size)`` are dropped and targets receiving none hold +inf."""
    inside = np.flatnonzero((targets >= 0) & (targets < size))
    shape = list(values.shape)
    shape[axis] = size
    out = np.full(shape, np.inf, values.dtype)
    if not len(inside):
        return out
    values = np.take(values, inside, axis=axis)
    targets = targets[inside]
    starts = np.flatnonzero(np.r_[True, targets[1:] != targets[:-1]])
    index = [slice(None)] * values.ndim
    index[axis] = targets[starts]
    out[tuple(index)] = np.minimum.reduceat(values, starts, axis=axis)
    return out


def _register_separable(
    depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, color_size: tuple[int, int]
) -> np.ndarray:
    """:func:`register_depth` for skew-free intrinsics, by a minimum over rows then columns."""
    width, height = color_size
    cols = _target_cells(K_depth, K_color, 0, depth.shape[1])
    rows = _target_cells(K_depth, K_color, 1, depth.shape[0])
    if np.any(np.diff(cols) < 0) or np.any(np.diff(rows) < 0):  # a mirrored camera
        return _register_splat(depth, K_depth, K_color, color_size)
    z = np.where(depth > 0, depth, np.inf).astype(np.float32)
    out = _block_min(_block_min(z, cols, width, 1), rows, height, 0)
    return np.where(np.isinf(out), 0.0, out).astype(np.float32)


def _register_splat(
    depth: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    color_size: tuple[int, int],
    depth_to_color: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`register_depth` for any intrinsics and extrinsics: every depth pixel projected
    and z-buffered."""
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols].astype(np.float64)
    u, v = cols + PIXEL_CENTER_OFFSET, rows + PIXEL_CENTER_OFFSET
    # Row-wise 3x3 products: a (3, 3) @ (3, N) matmul goes through threaded BLAS, which is
    # many times slower than these elementwise ops on a busy machine.
    Kd = np.linalg.inv(K_depth)
    points = [(Kd[i, 0] * u + Kd[i, 1] * v + Kd[i, 2]) * z for i in range(3)]
    if depth_to_color is not None:
        T = np.asarray(depth_to_color, np.float64)
        points = [
            T[i, 0] * points[0] + T[i, 1] * points[1] + T[i, 2] * points[2] + T[i, 3]
            for i in range(3)
        ]
    image = [
        K_color[i, 0] * points[0] + K_color[i, 1] * points[1] + K_color[i, 2] * points[2]
        for i in range(3)
    ]
    x = np.floor(image[0] / image[2]).astype(np.int64)
    y = np.floor(image[1] / image[2]).astype(np.int64)
    return splat_nearest(x, y, points[2], color_size)


def parse_split_file(path: Path, problems: Problems) -> list[int]:
    """Sequence numbers of a split file (``sequence1`` lines); bad lines are reported."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(path, "split file is missing") from None
    sequences = []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text:
            continue
        match = _SPLIT_LINE.match(text)
        if match is None:
            problems.report(DataError(path, f"line {number}: expected 'sequenceN', got {text!r}"))
            continue
        sequences.append(int(match.group(1)))
    if not sequences:
        raise DataError(path, "split file names no sequences")
    return sequences


def _depth_candidates(depth_dir: Path, sequence: str, stem: str) -> list[Path]:
    return [
        depth_dir / sequence / f"{stem}.depth.png",
        depth_dir / f"{sequence}-{stem}.depth.png",
    ]


class _SevenScenesSplit:
    """File lists of one split; ``load(i)`` reads frame i."""

    def __init__(
        self,
        root: Path,
        which: str,
        depth_dir: Path | None,
        problems: Problems,
        depth_to_color: np.ndarray | None,
    ) -> None:
        self.depth_dir = depth_dir
        self.depth_to_color = depth_to_color
        self.names: list[str] = []
        self.colors: list[Path] = []
        self.depths: list[Path] = []
        poses = []
        for number in parse_split_file(root / SPLIT_FILES[which], problems):
            sequence = f"seq-{number:02d}"
            folder = root / sequence
            if not folder.is_dir():
                problems.report(
                    DataError(folder, f"sequence folder named by {SPLIT_FILES[which]} is missing")
                )
                continue
            frames = sorted(
                (m.group(1), folder / m.group(0))
                for m in map(_FRAME_FILE.match, (p.name for p in folder.iterdir()))
                if m is not None
            )
            if not frames:
                problems.report(DataError(folder, "no frame-NNNNNN.color.png/.jpg files"))
            for stem, color in frames:
                try:
                    pose = read_pose(folder / f"{stem}.pose.txt")
                    depth = self._depth_path(folder, sequence, stem)
                except DataError as error:
                    problems.report(error)
                    continue
                self.names.append(f"{sequence}/{stem}")
                self.colors.append(color)
                self.depths.append(depth)
                poses.append(pose)
        if not self.names:
            raise DataError(root / SPLIT_FILES[which], "no usable frames in this split")
        self.cam_to_world = np.stack(poses)
        if depth_to_color is not None:  # the depth camera's poses onto the colour sensor
            self.cam_to_world = self.cam_to_world @ np.linalg.inv(depth_to_color)
        self.image_size = image_size(self.colors[0])
        self.K_color = camera_intrinsics(self.image_size, COLOR_FOCAL)

    def _depth_path(self, folder: Path, sequence: str, stem: str) -> Path:
        if self.depth_dir is None:
            path = folder / f"{stem}.depth.png"
            if not path.is_file():
                raise DataError(path, "depth file is missing")
            return path
        candidates = _depth_candidates(self.depth_dir, sequence, stem)
        for path in candidates:
            if path.is_file():
                return path
        raise DataError(
            candidates[0], f"no colour-camera depth; looked for {[str(p) for p in candidates]}"
        )

    def load(self, index: int) -> Frame:
        image = read_color(self.colors[index], self.image_size)
        if self.depth_dir is not None:
            depth = read_depth_mm(self.depths[index], self.image_size)
        else:
            raw = read_depth_mm(self.depths[index])
            depth_size = (raw.shape[1], raw.shape[0])
            if depth_size != self.image_size:
                raise DataError(
                    self.depths[index],
                    f"wrong size {depth_size[0]}x{depth_size[1]}, expected the colour size "
                    f"{self.image_size[0]}x{self.image_size[1]}",
                )
            K_depth = camera_intrinsics(depth_size, DEPTH_FOCAL)
            depth = register_depth(raw, K_depth, self.K_color, self.image_size, self.depth_to_color)
        return Frame(
            image=image,
            K=self.K_color.copy(),
            cam_to_world=self.cam_to_world[index].copy(),
            depth=depth,
            name=self.names[index],
        )


def is_seven_scenes(root: Path) -> bool:
    return (root / SPLIT_FILES["train"]).is_file() or (root / SPLIT_FILES["test"]).is_file()


def open_seven_scenes(
    root: Path,
    problems: Problems,
    depth_dir: str | Path | None = None,
    calibration: str = "none",
) -> dict[str, FrameList]:
    """Both splits of a 7-Scenes scene folder as lazily loaded :class:`FrameList` s.

    ``calibration``: a key of :data:`CALIBRATIONS` (module docstring); depth read from
    ``depth_dir`` is already in a colour camera at the dataset's poses, so it takes ``"none"``.
    """
    if calibration not in CALIBRATIONS:
        raise ValueError(f"calibration must be one of {sorted(CALIBRATIONS)}, got {calibration!r}")
    depth_path = None if depth_dir is None else Path(depth_dir)
    if depth_path is not None and not depth_path.is_dir():
        raise DataError(depth_path, "depth_dir is not a folder")
    if depth_path is not None and calibration != "none":
        raise ValueError(
            f"depth_dir holds depth rendered at the dataset's poses; calibration {calibration!r} "
            "would move the poses off it (use calibration 'none')"
        )
    depth_to_color = CALIBRATIONS[calibration]
    splits = {}
    for which in SPLIT_FILES:
        split = _SevenScenesSplit(root, which, depth_path, problems, depth_to_color)
        splits[which] = FrameList(
            names=split.names,
            cam_to_world=split.cam_to_world,
            intrinsics=np.broadcast_to(split.K_color, (len(split.names), 3, 3)),
            load=split.load,
            image_size=split.image_size,
            has_depth=True,
        )
    return splits
