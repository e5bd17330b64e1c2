"""Shared test helpers (not tests): the tiny configs, tiny on-disk scenes in the real 7-Scenes
and Cambridge layouts, and a tiny COLMAP reconstruction (everything is written into the folder
it is given, a tmp_path); the small loss problems with NumPy references that the loss tests
share; where the paper's tables are and how to read them.

Session-scoped fixtures built from these (the rendered tiny scene, the tiny run config) are in
``tests/conftest.py``; scripts that tests run in a fresh interpreter are in ``tests/scripts/``.
Import as ``from helpers import ...`` (pytest puts ``tests/`` on ``sys.path``).
"""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from sgl_jax.config import (
    BundleConfig,
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    TrainConfig,
)
from sgl_jax.data import colmap
from sgl_jax.data.synthetic import SyntheticSceneConfig, format_pose
from sgl_jax.data.targets import patch_targets

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = Path(__file__).resolve().parent / "scripts"

# ---------------------------------------------------------------- the tiny run

# The smallest network the tests train and load (153,443 weights).
TINY_MODEL = ModelConfig(width=0.125, spatial_layers=2)
# The tiny synthetic scene of the ``tiny_scene`` fixture (rendered once per session, seed 0).
TINY_SCENE = SyntheticSceneConfig(
    width=64, height=48, train_sequences=1, train_frames=8, test_sequences=1, test_frames=4
)
TINY_SCENE_SEED = 0
# TINY_MODEL and the tiny scene's image size as ``--set`` overrides of a command line.
TINY_SETS = (
    f"model.width={TINY_MODEL.width}",
    f"model.spatial_layers={TINY_MODEL.spatial_layers}",
    f"data.image_height={TINY_SCENE.height}",
    f"data.image_width={TINY_SCENE.width}",
    "data.augment=false",
)


def tiny_config(**train_fields) -> Config:
    """A run of :data:`TINY_MODEL` on the tiny scene: no augmentation, short stages of batch 2,
    bundles of 2; ``train_fields`` replace :class:`TrainConfig` fields."""
    fields = dict(
        batch_size=2,
        stage2_batch_size=2,
        stage1_steps=8,
        stage2_steps=4,
        learning_rate=2e-3,
        stage2_learning_rate=1e-4,
        warmup_steps=0,
        stage2_warmup_steps=0,
        bundle_size=2,
    )
    fields.update(train_fields)
    return Config(
        dataset="synthetic",
        model=TINY_MODEL,
        data=DataConfig(
            image_height=TINY_SCENE.height, image_width=TINY_SCENE.width, augment=False
        ),
        bundle=BundleConfig(max_tracks=64, min_matches=8),
        train=TrainConfig(**fields),
    )


def run_script(
    name: str, *args: str, timeout: float = 600, **kwargs
) -> subprocess.CompletedProcess:
    """``tests/scripts/<name>`` run by this interpreter in a fresh process (text output
    captured); ``kwargs`` go to :func:`subprocess.run`."""
    return subprocess.run(
        [sys.executable, str(SCRIPTS / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )


# ---------------------------------------------------------------- a tiny COLMAP reconstruction

WIDTH, HEIGHT = 64, 48
# (model, params): fx != fy and an off-centre principal point where the model allows it.
CAMERAS = {
    1: ("PINHOLE", [60.0, 52.0, 30.5, 21.0]),
    2: ("SIMPLE_RADIAL", [58.0, 33.0, 22.5, -0.08]),
    3: ("OPENCV", [61.0, 55.0, 29.0, 25.0, -0.1, 0.02, 0.003, -0.002]),
    4: ("SIMPLE_PINHOLE", [50.0, 32.0, 24.0]),
}


def colmap_distort(model: str, params, normalized: np.ndarray) -> np.ndarray:
    """Pixels of normalized undistorted camera coordinates [M, 2], COLMAP's formulas."""
    p = np.asarray(params, np.float64)
    x, y = normalized[:, 0], normalized[:, 1]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
    r2 = x * x + y * y
    k1 = k2 = p1 = p2 = k3 = k4 = k5 = k6 = 0.0
    if model == "SIMPLE_RADIAL":
        k1 = p[3]
    elif model == "RADIAL":
        k1, k2 = p[3], p[4]
    elif model == "OPENCV":
        k1, k2, p1, p2 = p[4:8]
    elif model == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = p[4:12]
    r4, r6 = r2 * r2, r2 * r2 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6) - 1
    dx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return np.stack([fx * (x + dx) + cx, fy * (y + dy) + cy], axis=-1)


def make_colmap_scene(seed: int = 0):
    """Points, per-image (camera id, R, t, qvec, raw observations with ids)."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, (30, 3))
    point_ids = np.arange(100, 130, dtype=np.int64)
    images = []
    for image_id, camera_id in zip((1, 2, 3, 4, 5), (1, 2, 3, 4, 1), strict=True):
        rotvec = rng.normal(0.0, 0.15, 3)
        R = cv2.Rodrigues(rotvec)[0]
        t = np.array([0.0, 0.0, 5.0]) + rng.normal(0.0, 0.2, 3)
        angle = np.linalg.norm(rotvec)
        qvec = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * rotvec / angle])
        cam = points @ R.T + t
        raw = colmap_distort(*CAMERAS[camera_id], cam[:, :2] / cam[:, 2:])
        # Two untriangulated keypoints (id -1) and one pointing at a deleted point.
        xys = np.concatenate([raw, [[5.0, 6.0], [7.5, 8.5], [9.0, 9.0]]])
        ids = np.concatenate([point_ids, [-1, -1, 999]])
        images.append((image_id, camera_id, R, t, qvec, xys, ids))
    return points, point_ids, images


def image_file_name(image_id: int) -> str:
    return f"seq a/img_{image_id:03d}.png"  # a space and a folder, both legal in COLMAP


def write_text(directory: Path, points, point_ids, images) -> None:
    with open(directory / "cameras.txt", "w") as f:
        f.write("# Camera list\n")
        for cid, (model, params) in CAMERAS.items():
            f.write(f"{cid} {model} {WIDTH} {HEIGHT} {' '.join(repr(v) for v in params)}\n")
    with open(directory / "images.txt", "w") as f:
        f.write("# Image list with two lines of data per image:\n#   ...\n")
        for image_id, camera_id, _, t, qvec, xys, ids in images:
            values = " ".join(repr(float(v)) for v in (*qvec, *t))
            f.write(f"{image_id} {values} {camera_id} {image_file_name(image_id)}\n")
            f.write(
                " ".join(
                    f"{float(x)!r} {float(y)!r} {i}" for (x, y), i in zip(xys, ids, strict=True)
                )
            )
            f.write("\n")
    with open(directory / "points3D.txt", "w") as f:
        f.write("# 3D point list\n")
        for row, (pid, xyz) in enumerate(zip(point_ids, points, strict=True)):
            track = " ".join(f"{im[0]} {row}" for im in images)
            xyz_text = " ".join(repr(float(v)) for v in xyz)
            f.write(f"{pid} {xyz_text} 10 20 30 0.5 {track}\n")


def write_binary(directory: Path, points, point_ids, images) -> None:
    with open(directory / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(CAMERAS)))
        for cid, (model, params) in CAMERAS.items():
            model_id = colmap.CAMERA_MODELS[model][0]
            f.write(struct.pack("<iiQQ", cid, model_id, WIDTH, HEIGHT))
            f.write(struct.pack(f"<{len(params)}d", *params))
    with open(directory / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(images)))
        for image_id, camera_id, _, t, qvec, xys, ids in images:
            f.write(struct.pack("<i4d3di", image_id, *qvec, *t, camera_id))
            f.write(image_file_name(image_id).encode() + b"\0")
            f.write(struct.pack("<Q", len(xys)))
            for (x, y), i in zip(xys, ids, strict=True):
                f.write(struct.pack("<ddq", x, y, i))
    with open(directory / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(points)))
        for row, (pid, xyz) in enumerate(zip(point_ids, points, strict=True)):
            f.write(struct.pack("<Q3d3Bd", pid, *xyz, 10, 20, 30, 0.5))
            f.write(struct.pack("<Q", len(images)))
            for im in images:
                f.write(struct.pack("<ii", im[0], row))


def write_model(directory: Path, fmt: str, seed: int = 0):
    directory.mkdir(parents=True, exist_ok=True)
    scene = make_colmap_scene(seed)
    (write_text if fmt == "txt" else write_binary)(directory, *scene)
    return scene


def write_project(root: Path, fmt: str = "bin", seed: int = 0):
    """A COLMAP project: images/<names> (random PNGs) and sparse/0/ (the tiny model)."""
    scene = write_model(root / "sparse" / "0", fmt, seed)
    rng = np.random.default_rng(seed)
    for image_id, *_ in scene[2]:
        path = root / "images" / image_file_name(image_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8))
    return scene


# ---------------------------------------------------------------- 7-Scenes and Cambridge layouts


def example_targets(example: dict) -> tuple[np.ndarray, np.ndarray]:
    """(coords [h, w, 64, 3], valid [h, w, 64]) of a pipeline example: its depth
    back-projected on the host, as the jitted steps do with the batch."""
    return patch_targets(example["depth"], example["K"], example["cam_to_world"])


def random_pose(rng: np.random.Generator, centre_scale: float = 1.0) -> np.ndarray:
    """A camera-to-world [4, 4] with a Rodrigues rotation (independent of sgl_jax)."""
    R, _ = cv2.Rodrigues(rng.normal(size=3) * 0.3)
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = rng.normal(size=3) * centre_scale
    return pose


def write_seven_scenes(
    root: Path,
    size: tuple[int, int] = (32, 24),
    train: tuple[int, ...] = (1, 2),
    test: tuple[int, ...] = (3,),
    frames: int = 2,
    depth_m: float = 1.5,
    color_ext: str = "png",
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A tiny 7-Scenes scene: constant raw depth ``depth_m``; returns {name: cam_to_world}."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{n}\n" for n in train))
    (root / "TestSplit.txt").write_text("".join(f"sequence{n}\r\n" for n in test))
    poses = {}
    for sequence in train + test:
        folder = root / f"seq-{sequence:02d}"
        folder.mkdir(exist_ok=True)
        for frame in range(frames):
            stem = folder / f"frame-{frame:06d}"
            image = rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8)
            cv2.imwrite(f"{stem}.color.{color_ext}", image)
            depth = np.full((size[1], size[0]), int(depth_m * 1000), np.uint16)
            cv2.imwrite(f"{stem}.depth.png", depth)
            pose = random_pose(rng)
            Path(f"{stem}.pose.txt").write_text(format_pose(pose))
            poses[f"seq-{sequence:02d}/frame-{frame:06d}"] = pose
    return poses


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation, by SciPy (independent of sgl_jax)."""
    return Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]


def write_cambridge(
    root: Path, size: tuple[int, int] = (64, 48), images: int = 3, seed: int = 0
) -> dict:
    """A tiny Cambridge scene (list files, NVM with points, PNGs); returns the ground truth.

    Ground truth: {"R": [N, 3, 3] world-to-camera, "c": [N, 3] centres, "focal": [N],
    "points": [P, 3], "names": [...]}. Image 0 and 1 are train, the rest test.
    """
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    (root / "seq1").mkdir(exist_ok=True)
    names = [f"seq1/frame{i + 1:05d}.png" for i in range(images)]
    Rs, centres, focals = [], [], []
    for name in names:
        rvec = rng.normal(size=3) * 0.1
        R, _ = cv2.Rodrigues(rvec)  # world-to-camera
        Rs.append(R)
        centres.append(rng.normal(size=3) * 0.2)
        focals.append(rng.uniform(50, 70))
        cv2.imwrite(str(root / name), rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    points = rng.uniform([-1, -1, 4], [1, 1, 6], size=(20, 3))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    numbers = lambda values: " ".join(f"{v:.9f}" for v in values)  # noqa: E731
    lines = [
        f"{name} {numbers(c)} {numbers(quaternion_wxyz(R))}"
        for name, c, R in zip(names, centres, Rs, strict=True)
    ]
    (root / "dataset_train.txt").write_text(header + "\n".join(lines[:2]) + "\n")
    (root / "dataset_test.txt").write_text(header + "\n".join(lines[2:]) + "\n")
    nvm = ["NVM_V3", "", str(images)]
    for name, c, R, f in zip(names, centres, Rs, focals, strict=True):
        q = quaternion_wxyz(R)
        nvm.append(f"{name.replace('.png', '.jpg')}\t{f} {numbers(q)} {numbers(c)} 0 0")
    nvm += ["", str(len(points))]
    for point in points:
        measurements = []
        for index, (R, c, f) in enumerate(zip(Rs, centres, focals, strict=True)):
            camera = R @ (point - c)
            u, v = f * camera[:2] / camera[2]  # relative to the image centre
            measurements.append(f"{index} 0 {u:.6f} {v:.6f}")
        nvm.append(f"{' '.join(map(str, point))} 128 128 128 {images} {' '.join(measurements)}")
    nvm += ["", "0", ""]
    (root / "reconstruction.nvm").write_text("\n".join(nvm))
    return dict(
        R=np.array(Rs), c=np.array(centres), focal=np.array(focals), points=points, names=names
    )


# ---------------------------------------------------------------- loss test problems

# The loss tests' grid of patches (the image is 24 x 32 px) and their LossConfig.
LOSS_H, LOSS_W = LOSS_GRID = (3, 4)
LOSS_CFG = LossConfig(
    coord_clamp_m=0.5,
    repro_clamp_px=20.0,
    repro_soft_clamp_px=3.0,
    sigma_px=4.0,
    coord_target="nearest",  # the NumPy references below are of the nearest-target rule
)


def random_rotation(rng, max_angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0, max_angle)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def loss_camera(rng):
    K = np.array([[30.0, 0.0, 15.3], [0.0, 33.0, 11.7], [0.0, 0.0, 1.0]])
    R = random_rotation(rng, 0.5)
    t = rng.normal(size=3)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return K, R, t, c2w


def pixel_centres_np():
    centres = np.zeros((LOSS_H, LOSS_W, 64, 2))
    for v in range(LOSS_H):
        for u in range(LOSS_W):
            for k in range(64):
                centres[v, u, k] = (8 * u + k % 8 + 0.5, 8 * v + k // 8 + 0.5)
    return centres


def project_np(K, R, t, X):
    x = R @ X + t
    return (K @ (x / max(x[2], 1e-6)))[:2], x


def scene_points(rng, K, R, t, noise_px, depth_range=(1.0, 4.0)):
    """World points that reproject near (noise_px) the centre of their patch."""
    pts = np.zeros((LOSS_H, LOSS_W, 3))
    for v in range(LOSS_H):
        for u in range(LOSS_W):
            pix = np.array([8 * u + 4.0, 8 * v + 4.0]) + rng.normal(scale=noise_px, size=2)
            z = rng.uniform(*depth_range)
            x_cam = np.linalg.inv(K) @ np.array([pix[0], pix[1], 1.0]) * z
            pts[v, u] = R.T @ (x_cam - t)
    return pts


def mixed_prediction(rng, K, R, t):
    """Points near their patch (valid), far off in the image, and behind the camera."""
    coords = scene_points(rng, K, R, t, noise_px=6.0)
    coords[0, 1] = scene_points(rng, K, R, t, noise_px=60.0)[0, 1]  # repro error > clamp
    coords[1, 2] = R.T @ (np.array([0.1, 0.2, -1.0]) - t)  # behind the camera
    coords[2, 3] = R.T @ (np.array([0.0, 0.0, 0.05]) - t)  # closer than min_depth
    return coords


def loss_batch(rng):
    K, R, t, c2w = loss_camera(rng)
    coords = np.stack([mixed_prediction(rng, K, R, t), scene_points(rng, K, R, t, 3.0)])
    coords_gt = coords[:, :, :, None, :] + rng.normal(scale=0.1, size=(2, LOSS_H, LOSS_W, 64, 3))
    valid = rng.random((2, LOSS_H, LOSS_W, 64)) < 0.5
    conf = rng.random((2, LOSS_H, LOSS_W, 64))
    batch = {
        "K": np.stack([K, K]).astype(np.float32),
        "cam_to_world": np.stack([c2w, c2w]).astype(np.float32),
        "coords": coords_gt.astype(np.float32),
        "valid": valid,
        "has_depth": np.array([False, True]),
    }
    return coords, conf, batch, (K, R, t)


# ---------------------------------------------------------------- the paper's tables

# The paper's LaTeX source beside the checkout (tests that read it skip where it is absent).
PAPER_SOURCE = Path(__file__).resolve().parents[2] / "shared" / "seed"


def latex_rows(text: str, label: str) -> dict[str, list[tuple[float, float]]]:
    """The rows of the paper table labelled ``label``: method -> [(cm, deg), ...]."""
    body = text[text.index(label) :]
    body = body[: body.index(r"\end{tabular}")]
    rows = {}
    for line in body.splitlines():
        cells = [c.strip() for c in line.strip().rstrip("\\").split("&")]
        if len(cells) < 3:
            continue
        pairs = [re.findall(r"[\d.]+", c) for c in cells[1:]]
        if all(len(p) == 2 for p in pairs):
            rows[cells[0]] = [(float(a), float(b)) for a, b in pairs]
    return rows
