"""Builders of tiny on-disk scenes in the real 7-Scenes and Cambridge layouts (and their tests).

Other ``test_data_*`` files import these; everything is written with OpenCV into tmp_path.
"""

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from sgl_jax.data.synthetic import format_pose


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


def test_fixture_pose_files_use_seven_scenes_number_format(tmp_path):
    write_seven_scenes(tmp_path / "scene", frames=1)
    text = (tmp_path / "scene" / "seq-01" / "frame-000000.pose.txt").read_text()
    assert "\t" in text and ("e-001" in text or "e+000" in text)
    assert np.isfinite(np.loadtxt(tmp_path / "scene" / "seq-01" / "frame-000000.pose.txt")).all()
