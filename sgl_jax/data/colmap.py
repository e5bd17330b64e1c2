"""COLMAP sparse models (text and binary): the files, the camera models, the poses.

Owns the reading (and the writing of text models, :func:`write_text_model`) of ``cameras``,
``images`` and ``points3D`` (``.txt`` or ``.bin``, byte layout exactly as COLMAP's
``src/colmap/scene/reconstruction_io.cc``), the point filter of COLMAP's ``point_filtering``
(:func:`filter_points`), the conversion of COLMAP's camera models to a pinhole ``K`` plus
OpenCV distortion coefficients (:func:`camera_intrinsics`) and of COLMAP's world-to-camera
``(qvec, tvec)`` to our camera-to-world records (:func:`cam_to_world_from_colmap`, and back:
:func:`qvec_from_rotation`). No images and no splits: a COLMAP project as train/test frames is
:mod:`sgl_jax.data.colmap_scene`, its import as a DSAC*/ACE-layout scene
:mod:`sgl_jax.data.colmap_import`.

Pixel convention: COLMAP puts the image's top-left *corner* at (0, 0) and the centre of the
top-left pixel at (0.5, 0.5) -- the convention of :mod:`sgl_jax.geometry` -- so COLMAP's
``cx, cy`` and 2D observations are used unchanged.
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import jax
import numpy as np

from sgl_jax import geometry

# name -> (COLMAP model id, number of parameters); ids and counts of COLMAP's camera_models.h.
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
}
MODEL_NAMES: dict[int, str] = {model_id: name for name, (model_id, _) in CAMERA_MODELS.items()}
# Models whose distortion is OpenCV's (radial-tangential / rational) and can be undistorted.
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
# COLMAP stores "no 3D point" as uint64 max, i.e. -1 as int64.
INVALID_POINT3D_ID = -1
MODEL_FILES = ("cameras", "images", "points3D")


@dataclasses.dataclass(frozen=True)
class Camera:
    """One COLMAP camera: ``params`` [P] float64 in COLMAP's order for ``model``."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclasses.dataclass(frozen=True)
class Image:
    """One registered COLMAP image: world-to-camera ``qvec`` [4] (w, x, y, z), ``tvec`` [3];
    ``xys`` [M, 2] float64 raw (distorted) observations; ``point3d_ids`` [M] int64 (-1 = none)."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray
    point3d_ids: np.ndarray


@dataclasses.dataclass(frozen=True)
class Points3D:
    """All 3D points: ``ids`` [P] int64, ``xyz`` [P, 3] float64, ``rgb`` [P, 3] uint8,
    ``error`` [P] float64; the tracks of all points concatenated, ``tracks`` [T, 2] int32
    (image_id, point2D_idx), point i's in rows ``track_offsets[i]:track_offsets[i + 1]``
    (``track_offsets`` [P + 1] int64; one flat array, not a million small ones)."""

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    tracks: np.ndarray
    track_offsets: np.ndarray

    def track(self, row: int) -> np.ndarray:
        """The track [L, 2] int32 of the point in row ``row``."""
        return self.tracks[self.track_offsets[row] : self.track_offsets[row + 1]]


@dataclasses.dataclass(frozen=True)
class Model:
    """A COLMAP sparse model: cameras and images by id, and the 3D points."""

    cameras: dict[int, Camera]
    images: dict[int, Image]
    points: Points3D

    def __post_init__(self) -> None:
        order = np.argsort(self.points.ids, kind="stable")
        object.__setattr__(self, "_sorted_ids", self.points.ids[order])
        object.__setattr__(self, "_sorted_rows", order)

    def point_rows(self, point3d_ids: np.ndarray) -> np.ndarray:
        """Rows ``[M]`` int64 into ``points`` of ``point3d_ids`` [M]; -1 where absent or -1."""
        ids = np.asarray(point3d_ids, np.int64)
        pos = np.clip(np.searchsorted(self._sorted_ids, ids), 0, max(len(self._sorted_ids) - 1, 0))
        if len(self._sorted_ids) == 0:
            return np.full(ids.shape, -1, np.int64)
        found = (self._sorted_ids[pos] == ids) & (ids != INVALID_POINT3D_ID)
        return np.where(found, self._sorted_rows[pos], -1)


def _check_params(model: str, params: np.ndarray, where: str) -> None:
    if model not in CAMERA_MODELS:
        raise ValueError(f"{where}: unknown COLMAP camera model {model!r}")
    expected = CAMERA_MODELS[model][1]
    if params.shape != (expected,):
        raise ValueError(f"{where}: model {model} needs {expected} parameters, got {params.size}")


# ---------------------------------------------------------------- text


def _data_lines(path: Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines()]


def read_cameras_text(path: str | Path) -> dict[int, Camera]:
    """``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`` per line."""
    path = Path(path)
    cameras = {}
    for number, line in enumerate(_data_lines(path), 1):
        if not line or line.startswith("#"):
            continue
        elems = line.split()
        where = f"{path}:{number}"
        try:
            cam = Camera(
                int(elems[0]),
                elems[1],
                int(elems[2]),
                int(elems[3]),
                np.array(elems[4:], np.float64),
            )
        except (IndexError, ValueError) as err:
            raise ValueError(f"{where}: bad camera line {line!r} ({err})") from None
        _check_params(cam.model, cam.params, where)
        cameras[cam.id] = cam
    return cameras


def read_images_text(path: str | Path) -> dict[int, Image]:
    """``images.txt``: per image a line ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and a
    line of ``X Y POINT3D_ID`` triples (possibly empty)."""
    path = Path(path)
    lines = _data_lines(path)
    images = {}
    i = 0
    while i < len(lines):
        line = lines[i]
        i += 1
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{i}"
        elems = line.split()
        if len(elems) < 10:
            raise ValueError(f"{where}: image line needs 10 fields, got {line!r}")
        # The observations line follows unconditionally, even when it is empty.
        obs = lines[i].split() if i < len(lines) else []
        i += 1
        if len(obs) % 3:
            raise ValueError(f"{path}:{i}: observations are not X Y POINT3D_ID triples")
        triples = np.array(obs, np.float64).reshape(-1, 3)
        images[int(elems[0])] = Image(
            id=int(elems[0]),
            qvec=np.array(elems[1:5], np.float64),
            tvec=np.array(elems[5:8], np.float64),
            camera_id=int(elems[8]),
            name=" ".join(elems[9:]),
            xys=triples[:, :2].copy(),
            point3d_ids=np.array(obs[2::3], np.int64),
        )
    return images


def read_points3d_text(path: str | Path) -> Points3D:
    """``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)*`` per line."""
    path = Path(path)
    ids, xyz, rgb, error, tracks = [], [], [], [], []
    for number, line in enumerate(_data_lines(path), 1):
        if not line or line.startswith("#"):
            continue
        elems = line.split()
        if len(elems) < 8 or (len(elems) - 8) % 2:
            raise ValueError(f"{path}:{number}: bad points3D line {line[:80]!r}")
        ids.append(int(elems[0]))
        xyz.append([float(v) for v in elems[1:4]])
        rgb.append([int(v) for v in elems[4:7]])
        error.append(float(elems[7]))
        tracks.append(np.array(elems[8:], np.int32).reshape(-1, 2))
    lengths = [len(track) for track in tracks]
    return Points3D(
        np.array(ids, np.int64),
        np.array(xyz, np.float64).reshape(-1, 3),
        np.array(rgb, np.uint8).reshape(-1, 3),
        np.array(error, np.float64),
        np.concatenate(tracks) if tracks else np.zeros((0, 2), np.int32),
        np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )


# ---------------------------------------------------------------- binary (little endian)


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.offset = 0

    def unpack(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.offset + size > len(self.data):
            raise ValueError(f"{self.path}: truncated at byte {self.offset} (wanted {size} more)")
        values = struct.unpack_from(fmt, self.data, self.offset)
        self.offset += size
        return values

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        dtype = np.dtype(dtype)
        if self.offset + dtype.itemsize * count > len(self.data):
            raise ValueError(f"{self.path}: truncated at byte {self.offset}")
        out = np.frombuffer(self.data, dtype, count, self.offset).copy()
        self.offset += dtype.itemsize * count
        return out

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise ValueError(f"{self.path}: unterminated image name at byte {self.offset}")
        text = self.data[self.offset : end].decode("utf-8")
        self.offset = end + 1
        return text

    def done(self) -> None:
        if self.offset != len(self.data):
            raise ValueError(f"{self.path}: {len(self.data) - self.offset} trailing bytes")


def read_cameras_binary(path: str | Path) -> dict[int, Camera]:
    """``cameras.bin``: uint64 count; per camera int32 id, int32 model_id, uint64 width,
    uint64 height, double params[P(model)]."""
    reader = _Reader(Path(path))
    cameras = {}
    for _ in range(reader.unpack("<Q")[0]):
        camera_id, model_id, width, height = reader.unpack("<iiQQ")
        if model_id not in MODEL_NAMES:
            raise ValueError(f"{path}: camera {camera_id} has unknown model id {model_id}")
        model = MODEL_NAMES[model_id]
        params = reader.array("<f8", CAMERA_MODELS[model][1])
        cameras[camera_id] = Camera(camera_id, model, width, height, params)
    reader.done()
    return cameras


_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<i4"), ("point2d_idx", "<i4")])
_POINT_HEADER = np.dtype(
    [("id", "<u8"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    + [("r", "u1"), ("g", "u1"), ("b", "u1"), ("error", "<f8")]
)  # packed: 43 bytes, as COLMAP writes it


def read_images_binary(path: str | Path) -> dict[int, Image]:
    """``images.bin``: uint64 count; per image int32 id, double qvec[4] (w first), double
    tvec[3], int32 camera_id, NUL-terminated name, uint64 M, then M x (double x, double y,
    int64 point3D_id)."""
    reader = _Reader(Path(path))
    images = {}
    for _ in range(reader.unpack("<Q")[0]):
        values = reader.unpack("<i7di")
        name = reader.cstring()
        obs = reader.array(_POINT2D, reader.unpack("<Q")[0])
        images[values[0]] = Image(
            id=values[0],
            qvec=np.array(values[1:5], np.float64),
            tvec=np.array(values[5:8], np.float64),
            camera_id=values[8],
            name=name,
            xys=np.stack([obs["x"], obs["y"]], axis=-1),
            point3d_ids=obs["id"].astype(np.int64),
        )
    reader.done()
    return images


def read_points3d_binary(path: str | Path) -> Points3D:
    """``points3D.bin``: uint64 count; per point uint64 id, double xyz[3], uint8 rgb[3], double
    error, uint64 L, then L x (int32 image_id, int32 point2D_idx)."""
    reader = _Reader(Path(path))
    count = reader.unpack("<Q")[0]
    # Only the track lengths need a sequential walk; the records are then gathered at once.
    starts = np.empty(count, np.int64)
    lengths = np.empty(count, np.int64)
    offset = reader.offset
    for i in range(count):
        if offset + _POINT_HEADER.itemsize + 8 > len(reader.data):
            raise ValueError(f"{path}: truncated at byte {offset} (point {i} of {count})")
        starts[i] = offset
        lengths[i] = struct.unpack_from("<Q", reader.data, offset + _POINT_HEADER.itemsize)[0]
        offset += _POINT_HEADER.itemsize + 8 + _TRACK.itemsize * int(lengths[i])
    if offset > len(reader.data):
        raise ValueError(f"{path}: truncated (the last track runs past the end)")
    reader.offset = offset
    reader.done()
    data = np.frombuffer(reader.data, np.uint8)
    header_bytes = data[starts[:, None] + np.arange(_POINT_HEADER.itemsize)]
    header = header_bytes.reshape(-1).view(_POINT_HEADER)
    track_bytes = _TRACK.itemsize * lengths
    first = starts + _POINT_HEADER.itemsize + 8
    begin = np.concatenate([[0], np.cumsum(track_bytes)])
    index = np.repeat(first - begin[:-1], track_bytes) + np.arange(begin[-1])
    track = data[index].view(_TRACK)
    return Points3D(
        header["id"].astype(np.int64),
        np.stack([header["x"], header["y"], header["z"]], axis=-1),
        np.stack([header["r"], header["g"], header["b"]], axis=-1),
        header["error"].astype(np.float64),
        np.stack([track["image_id"], track["point2d_idx"]], axis=-1).astype(np.int32),
        np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )


def find_model_files(model_dir: str | Path) -> str:
    """``".bin"`` or ``".txt"``: which complete model ``model_dir`` holds (binary preferred)."""
    model_dir = Path(model_dir)
    for ext in (".bin", ".txt"):
        if all((model_dir / f"{stem}{ext}").is_file() for stem in MODEL_FILES):
            return ext
    raise FileNotFoundError(
        f"{model_dir}: no COLMAP model (need cameras, images and points3D, all .bin or all .txt)"
    )


def read_model(model_dir: str | Path) -> Model:
    """The COLMAP sparse model in ``model_dir`` (``.bin`` files if present, else ``.txt``)."""
    model_dir = Path(model_dir)
    ext = find_model_files(model_dir)
    if ext == ".bin":
        readers = (read_cameras_binary, read_images_binary, read_points3d_binary)
    else:
        readers = (read_cameras_text, read_images_text, read_points3d_text)
    cameras, images, points = (
        read(model_dir / f"{stem}{ext}") for read, stem in zip(readers, MODEL_FILES, strict=True)
    )
    for image in images.values():
        if image.camera_id not in cameras:
            raise ValueError(
                f"{model_dir}: image {image.name!r} uses missing camera {image.camera_id}"
            )
    return Model(cameras, images, points)


def qvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[4]`` (w, x, y, z, w >= 0) of a rotation ``[3, 3]``: the inverse of
    :func:`sgl_jax.geometry.quaternion_to_rotation` (Shepperd's method, stable at any angle)."""
    R = np.asarray(R, np.float64)
    trace = np.trace(R)
    # Branch on the largest of w^2, x^2, y^2, z^2 (up to scale) so no division is by ~0.
    largest = int(np.argmax([trace, R[0, 0], R[1, 1], R[2, 2]]))
    if largest == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = largest - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q, np.float64)
    return q if q[0] >= 0 else -q


def filter_points(
    model: Model, max_error_px: float | None = None, min_track: int | None = None
) -> Model:
    """``model`` without the 3D points whose mean reprojection error exceeds ``max_error_px``
    or whose track is shorter than ``min_track`` (COLMAP's ``point_filtering``); the images'
    observations of dropped points become untriangulated (POINT3D_ID -1)."""
    points = model.points
    lengths = np.diff(points.track_offsets)
    keep = np.ones(len(points.ids), bool)
    if max_error_px is not None:
        keep &= points.error <= max_error_px
    if min_track is not None:
        keep &= lengths >= min_track
    rows = np.nonzero(keep)[0]
    tracks = [points.track(row) for row in rows]
    kept = Points3D(
        ids=points.ids[rows],
        xyz=points.xyz[rows],
        rgb=points.rgb[rows],
        error=points.error[rows],
        tracks=np.concatenate(tracks) if tracks else np.zeros((0, 2), np.int32),
        track_offsets=np.concatenate([[0], np.cumsum(lengths[rows])]).astype(np.int64),
    )
    dropped = set(points.ids[~keep].tolist())
    images = {
        image_id: dataclasses.replace(
            image,
            point3d_ids=np.where(
                np.isin(image.point3d_ids, list(dropped)), INVALID_POINT3D_ID, image.point3d_ids
            ),
        )
        for image_id, image in model.images.items()
    }
    return Model(model.cameras, images, kept)


def write_text_model(directory: str | Path, model: Model) -> None:
    """Writes ``model`` as ``cameras.txt``, ``images.txt`` and ``points3D.txt`` in
    ``directory`` (COLMAP's text format, read back by :func:`read_model`)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    cameras = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"]
    for cam in model.cameras.values():
        params = " ".join(repr(float(v)) for v in cam.params)
        cameras.append(f"{cam.id} {cam.model} {cam.width} {cam.height} {params}")
    images = [
        "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    for im in model.images.values():
        pose = " ".join(repr(float(v)) for v in (*im.qvec, *im.tvec))
        images.append(f"{im.id} {pose} {im.camera_id} {im.name}")
        images.append(
            " ".join(
                f"{x!r} {y!r} {i}"
                for (x, y), i in zip(im.xys.tolist(), im.point3d_ids.tolist(), strict=True)
            )
        )
    points = ["# POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    pts = model.points
    for row in range(len(pts.ids)):
        xyz = " ".join(repr(float(v)) for v in pts.xyz[row])
        rgb = " ".join(str(int(v)) for v in pts.rgb[row])
        track = " ".join(f"{a} {b}" for a, b in pts.track(row).tolist())
        points.append(f"{pts.ids[row]} {xyz} {rgb} {float(pts.error[row])!r} {track}")
    for stem, lines in zip(MODEL_FILES, (cameras, images, points), strict=True):
        (directory / f"{stem}.txt").write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- cameras


def camera_intrinsics(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """``(K [3, 3] float64, dist [D] float64)``: the pinhole part and OpenCV distortion
    coefficients ``(k1, k2, p1, p2[, k3, k4, k5, k6])`` (``D = 0`` for pinhole models).

    COLMAP's SIMPLE_RADIAL/RADIAL/OPENCV/FULL_OPENCV distortions are OpenCV's radial-tangential
    and rational models term for term, so undistorting with OpenCV is exact.
    """
    p = np.asarray(camera.params, np.float64)
    _check_params(camera.model, p, f"camera {camera.id}")
    model = camera.model
    if model == "SIMPLE_PINHOLE":
        return geometry.intrinsics(p[0], p[0], p[1], p[2]), np.zeros(0)
    if model == "PINHOLE":
        return geometry.intrinsics(*p[:4]), np.zeros(0)
    if model == "SIMPLE_RADIAL":
        return geometry.intrinsics(p[0], p[0], p[1], p[2]), np.array([p[3], 0.0, 0.0, 0.0])
    if model == "RADIAL":
        return geometry.intrinsics(p[0], p[0], p[1], p[2]), np.array([p[3], p[4], 0.0, 0.0])
    if model in ("OPENCV", "FULL_OPENCV"):
        return geometry.intrinsics(*p[:4]), p[4:].copy()
    raise ValueError(
        f"camera {camera.id}: model {model} is not supported (supported: {SUPPORTED_MODELS}); "
        "undistort the images with `colmap image_undistorter` first"
    )


# ---------------------------------------------------------------- poses


def cam_to_world_from_colmap(qvecs: np.ndarray, tvecs: np.ndarray) -> np.ndarray:
    """Camera-to-world ``[N, 4, 4]`` float64 of world-to-camera ``qvecs`` [N, 4] (w, x, y, z)
    and ``tvecs`` [N, 3] (COLMAP's and the pGT lists' convention)."""
    qvecs = np.asarray(qvecs, np.float64).reshape(-1, 4)
    tvecs = np.asarray(tvecs, np.float64).reshape(-1, 3)
    if len(qvecs) == 0:
        return np.zeros((0, 4, 4))
    # geometry's functions are the single definition of the conventions; float64 keeps
    # large outdoor coordinates exact.
    with jax.enable_x64(True):
        R = jax.vmap(geometry.quaternion_to_rotation)(qvecs)
        return np.asarray(jax.vmap(geometry.cam_to_world_matrix)(R, tvecs), np.float64)
