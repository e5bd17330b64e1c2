"""The DSAC*/ACE layout: files written here by hand (DSAC* naming) and by write_frame."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgl_jax import geometry
from sgl_jax.data import dsac_layout
from sgl_jax.data.check import check_scene
from sgl_jax.data.records import DataError, Problems
from sgl_jax.data.seven_scenes import open_seven_scenes
from sgl_jax.data.synthetic import SyntheticSceneConfig, make_scene

from helpers import example_targets, write_project

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 40, 24


def random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 2.0, 3)
    return T


def write_dsac_star_scene(root: Path, seed: int = 0) -> dict:
    """DSAC*'s own naming: <stem>.color.png, .pose.txt, .calibration.txt (one focal),
    .depth.png; test split with 3x3 K files and no depth."""
    rng = np.random.default_rng(seed)
    truth = {}
    for split, count in (("train", 3), ("test", 2)):
        for folder in ("rgb", "poses", "calibration") + (("depth",) if split == "train" else ()):
            (root / split / folder).mkdir(parents=True)
        for i in range(count):
            stem = f"seq-0{i + 1}-frame-00000{i}"
            image = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
            cv2.imwrite(str(root / split / "rgb" / f"{stem}.color.png"), image[:, :, ::-1])
            pose = random_pose(rng)
            np.savetxt(root / split / "poses" / f"{stem}.pose.txt", pose)
            if split == "train":
                focal = 30.0 + i
                (root / split / "calibration" / f"{stem}.calibration.txt").write_text(f"{focal}\n")
                K = geometry.intrinsics(focal, focal, WIDTH / 2, HEIGHT / 2)
                depth = rng.integers(0, 5000, (HEIGHT, WIDTH)).astype(np.uint16)
                depth[0, 0] = 65535
                cv2.imwrite(str(root / split / "depth" / f"{stem}.depth.png"), depth)
            else:
                K = geometry.intrinsics(31.0, 29.0, 18.25, 13.5)
                np.savetxt(root / split / "calibration" / f"{stem}.calibration.txt", K)
                depth = None
            truth[(split, stem)] = (image, pose, K, depth)
    return truth


def test_reads_dsac_star_files(tmp_path):
    truth = write_dsac_star_scene(tmp_path)
    assert dsac_layout.is_dsac_layout(tmp_path) and not dsac_layout.is_dsac_layout(tmp_path / "x")
    splits = dsac_layout.open_dsac_layout(tmp_path, Problems(skip=False))
    assert splits["train"].has_depth and not splits["test"].has_depth
    assert splits["train"].image_size == (WIDTH, HEIGHT)
    for (split, stem), (image, pose, K, depth) in truth.items():
        frames = splits[split]
        i = frames.names.index(stem)
        np.testing.assert_allclose(frames.cam_to_world[i], pose, atol=1e-15)
        np.testing.assert_array_equal(frames.K(i), K)
        frame = frames[i]
        np.testing.assert_array_equal(frame.image, image)
        np.testing.assert_array_equal(frame.K, K)
        assert frame.sparse_pixels is None
        if depth is None:
            assert frame.depth is None
        else:
            expected = np.where(depth == 65535, 0, depth) / 1000.0
            np.testing.assert_allclose(frame.depth, expected, rtol=1e-6)


def test_missing_files_are_reported_or_skipped(tmp_path):
    write_dsac_star_scene(tmp_path)
    (tmp_path / "train" / "depth" / "seq-02-frame-000001.depth.png").unlink()
    (tmp_path / "train" / "calibration" / "seq-03-frame-000002.calibration.txt").write_text("1 2\n")
    with pytest.raises(DataError, match="depth/ has no file"):
        dsac_layout.open_dsac_layout(tmp_path, Problems(skip=False))
    problems = Problems(skip=True)
    splits = dsac_layout.open_dsac_layout(tmp_path, problems)
    assert splits["train"].names == ["seq-01-frame-000000"]
    assert any("1 number (focal) or 3x3 K" in problem for _, problem in problems.found)


def test_write_frame_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    pose = random_pose(rng)
    K = geometry.intrinsics(33.3, 28.1, 17.9, 12.6)
    depth = rng.uniform(0.5, 4.0, (HEIGHT, WIDTH)).astype(np.float32)
    depth[3, 4] = 0.0
    pixels = rng.uniform(0, WIDTH, (7, 2)).astype(np.float32)
    points = rng.normal(0, 100.0, (7, 3))
    dsac_layout.write_frame(
        tmp_path, "train", "a", pose, K, image=image, depth_m=depth,
        sparse_pixels=pixels, sparse_points=points,
    )  # fmt: skip
    jpeg = tmp_path / "b.jpg"
    cv2.imwrite(str(jpeg), image)
    dsac_layout.write_frame(tmp_path, "test", "b", pose, K, image_file=jpeg)
    splits = dsac_layout.open_dsac_layout(tmp_path, Problems(skip=False))
    frame = splits["train"][0]
    np.testing.assert_array_equal(frame.image, image)
    np.testing.assert_array_equal(frame.cam_to_world, pose)
    np.testing.assert_array_equal(frame.K, K)
    np.testing.assert_allclose(frame.depth, np.round(depth * 1000) / 1000, atol=1e-6)
    np.testing.assert_array_equal(frame.sparse_pixels, pixels)
    np.testing.assert_array_equal(frame.sparse_points, points)
    assert (tmp_path / "test" / "rgb" / "b.jpg").read_bytes() == jpeg.read_bytes()
    assert splits["test"][0].depth is None
    with pytest.raises(ValueError, match="without '/'"):
        dsac_layout.write_frame(tmp_path, "train", "x/y", pose, K, image=image)


def test_general_K_scene_gives_exactly_reprojecting_patch_targets(tmp_path):
    """fx != fy, principal point far off centre: targets from the written-and-read scene
    project back (NumPy pinhole) onto the centres of their pixels, on host and under jit."""
    import jax
    import jax.numpy as jnp

    from sgl_jax.data.targets import patch_targets

    rng = np.random.default_rng(5)
    height, width = 32, 48
    K = geometry.intrinsics(61.0, 43.5, 30.25, 9.75)
    pose = random_pose(rng)
    depth = rng.uniform(1.0, 6.0, (height, width)).astype(np.float32)
    depth[5, 7] = 0.0
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    dsac_layout.write_frame(tmp_path, "train", "f", pose, K, image=image, depth_m=depth)
    frame = dsac_layout.open_dsac_layout(tmp_path, Problems(skip=False))["train"][0]
    np.testing.assert_array_equal(frame.K, K)
    centres = np.asarray(geometry.patch_pixel_centers(height // 8, width // 8), np.float64)
    host = patch_targets(frame.depth, frame.K, frame.cam_to_world)
    traced = jax.jit(patch_targets)(
        jnp.asarray(frame.depth), jnp.asarray(frame.K, jnp.float32), jnp.asarray(pose, jnp.float32)
    )
    for coords, valid in (host, traced):
        coords, valid = np.asarray(coords, np.float64), np.asarray(valid)
        assert valid.sum() == height * width - 1 and not valid[0, 0, 5 * 8 + 7]
        cam = (coords[valid] - pose[:3, 3]) @ pose[:3, :3]
        projected = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        np.testing.assert_allclose(projected, centres[valid], atol=2e-3)
        cols, rows = np.floor(centres[valid]).astype(int).T
        np.testing.assert_allclose(cam[:, 2], frame.depth[rows, cols], rtol=1e-5)


def run_check_data(scenes: list[str], data_root: Path) -> dict[str, tuple[int, str, str]]:
    """(returncode, stdout, stderr) of ``bin/check-data`` per scene, run concurrently."""
    running = {
        scene: subprocess.Popen(
            [
                sys.executable,
                str(REPO / "bin" / "check-data"),
                "--scene",
                scene,
                "--data-root",
                str(data_root),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for scene in scenes
    }
    outputs = {scene: process.communicate(timeout=120) for scene, process in running.items()}
    return {scene: (running[scene].returncode, *outputs[scene]) for scene in scenes}


@pytest.mark.slow
def test_scenes_in_each_layout_pass_check_data(tmp_path):
    """A synthetic 7-Scenes scene, the same frames rewritten in the DSAC*/ACE layout, and a
    COLMAP project: check-data accepts each, and the rewritten scene is as consistent."""
    data = tmp_path / "data"
    small = SyntheticSceneConfig(
        width=64, height=48, train_sequences=1, train_frames=40, test_sequences=1, test_frames=2
    )  # 40 frames: enough overlap between frames 10 apart for check-data's cross-view check
    make_scene(data / "room", small, seed=0, workers=1, progress=False)
    for which, frames in open_seven_scenes(data / "room", Problems(skip=False)).items():
        for i in range(len(frames)):
            f = frames[i]
            name = f.name.replace("/", "-")
            dsac_layout.write_frame(
                data / "room_dsac", which, name, f.cam_to_world, f.K, image=f.image, depth_m=f.depth
            )
    write_project(data / "colmap_project", "txt")
    results = run_check_data(["room_dsac", "colmap_project"], data)
    original = check_scene("room", data, progress=False)  # the reference, in-process
    for name, layout in (("room_dsac", "dsac"), ("colmap_project", "colmap")):
        returncode, stdout, stderr = results[name]
        assert returncode == 0, stderr
        report = json.loads(stdout)
        assert report["layout"] == layout and report["bad_frames"] == []
        if name == "room_dsac":
            for key in ("train_frames", "test_frames", "image_size", "K"):
                assert report[key] == original[key], key
            # Depth is stored in whole millimetres: bounds move by under a millimetre.
            for side in ("min", "max"):
                np.testing.assert_allclose(
                    report["scene_bounds"][side], original["scene_bounds"][side], atol=1e-3
                )
            # Same cross-view consistency; DSAC*-layout names ("seq-01-frame-000000") must
            # still be grouped into sequences for check-data's neighbouring pairs.
            reference = original["cross_view_depth_error_cm"]
            assert reference is not None
            error = report["cross_view_depth_error_cm"]
            assert error is not None and abs(error - reference) < 0.1, (error, reference)


def test_augmented_general_K_targets_land_on_the_source_surface(tmp_path):
    """Training examples of a frame with fx != fy and an off-centre principal point, under
    random scale and rotation. Each target, projected into the *source* camera at u, must
    (a) lie on the source's surface (a slanted plane, analytic depth at u) and (b) sit where
    the output pixel's colour came from: the source image is a linear ramp f(u) = (4x, 5y),
    so the output pixel must hold f(u) (bilinear is exact on ramps; a half-pixel slip in K
    or the image warp shows as 2 grey levels)."""
    from sgl_jax.config import DataConfig
    from sgl_jax.data.pipeline import frame_example

    height, width = 48, 64
    K = geometry.intrinsics(70.0, 52.0, 38.5, 17.25)
    pose = random_pose(np.random.default_rng(6))
    centres = np.asarray(geometry.pixel_centers(height, width), np.float64)
    normal = np.array([0.2, -0.3, 1.0])

    def plane_depth(pixels):  # z of the plane normal . x = 2 (source camera) through pixels
        rays = np.concatenate([pixels, np.ones_like(pixels[..., :1])], -1) @ np.linalg.inv(K).T
        return 2.0 / (rays @ normal)

    ramp = np.stack([4.0 * centres[..., 0], 5.0 * centres[..., 1], np.zeros((height, width))], -1)
    image = np.round(ramp).astype(np.uint8)
    depth = plane_depth(centres).astype(np.float32)
    dsac_layout.write_frame(tmp_path, "train", "f", pose, K, image=image, depth_m=depth)
    frame = dsac_layout.open_dsac_layout(tmp_path, Problems(skip=False))["train"][0]
    no_jitter = dict(aug_brightness=0.0, aug_contrast=0.0, aug_saturation=0.0)
    config = DataConfig(image_height=40, image_width=56, **no_jitter)
    grid = np.asarray(geometry.patch_pixel_centers(40 // 8, 56 // 8), np.float64)
    for seed in range(3):
        example = frame_example(frame, config, np.random.default_rng(seed))
        assert example["K"][0, 0] / example["K"][1, 1] == pytest.approx(70.0 / 52.0, rel=1e-5)
        coords, valid = example_targets(example)
        coords = coords[valid].astype(np.float64)
        cam = (coords - pose[:3, 3]) @ pose[:3, :3]
        u = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        inner = np.all((u > 1.5) & (u < [width - 1.5, height - 1.5]), axis=1)
        assert inner.sum() > 500
        # (a) nearest depth sampling: off the plane by at most the depth change over ~0.7 px
        np.testing.assert_allclose(cam[inner, 2], plane_depth(u[inner]), rtol=0.02)
        # (b) colour at the output pixel = the ramp at the target's source location
        out_cols, out_rows = np.floor(grid[valid][inner]).astype(int).T
        colours = example["image"][out_rows, out_cols, :2].astype(np.float64)
        np.testing.assert_allclose(colours, u[inner] * [4.0, 5.0], atol=1.2)
