"""COLMAP models: a tiny reconstruction (written by tests/helpers.py, text and binary, COLMAP's
byte layout) read back and checked by reprojection; undistortion against COLMAP's formulas."""

import subprocess
import sys

import numpy as np
import pytest

from sgl_jax import geometry
from sgl_jax.data import colmap, colmap_scene, dsac_layout
from sgl_jax.data.records import DataError, Problems

from helpers import (
    CAMERAS,
    HEIGHT,
    REPO,
    WIDTH,
    colmap_distort,
    image_file_name,
    write_model,
    write_project,
)


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_model_round_trip_poses_intrinsics_and_observations(tmp_path, fmt):
    points, point_ids, images = write_model(tmp_path, fmt)
    model = colmap.read_model(tmp_path)
    assert colmap.find_model_files(tmp_path) == f".{fmt}"
    assert sorted(model.cameras) == sorted(CAMERAS)
    assert model.cameras[3].model == "OPENCV" and model.cameras[3].width == WIDTH
    np.testing.assert_array_equal(model.points.ids, point_ids)
    np.testing.assert_array_equal(model.points.rgb[0], [10, 20, 30])
    np.testing.assert_array_equal(model.points.track(4), [[im[0], 4] for im in images])
    for image_id, camera_id, R, t, _, _, _ in images:
        image = model.images[image_id]
        assert image.name == image_file_name(image_id) and image.camera_id == camera_id
        T = colmap.cam_to_world_from_colmap(image.qvec, image.tvec)[0]
        # Independent: the pose drawn with cv2.Rodrigues, inverted by hand.
        np.testing.assert_allclose(T[:3, :3], R.T, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], -R.T @ t, atol=1e-12)
        K, dist = colmap.camera_intrinsics(model.cameras[camera_id])
        pixels, xyz = colmap_scene.image_observations(model, image, K, dist)
        assert pixels.dtype == np.float32 and xyz.dtype == np.float64
        # Project the stored 3D points with the recovered pose and K (NumPy pinhole).
        cam = (xyz - T[:3, 3]) @ T[:3, :3]
        expected = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        inside = np.all((expected >= 0) & (expected < [WIDTH, HEIGHT]), axis=1)
        assert inside.sum() == len(pixels) > 20  # the -1 and 999 observations are dropped
        np.testing.assert_allclose(pixels, expected[inside], atol=1e-4)


def test_text_and_binary_agree(tmp_path):
    write_model(tmp_path / "t", "txt")
    write_model(tmp_path / "b", "bin")
    a, b = colmap.read_model(tmp_path / "t"), colmap.read_model(tmp_path / "b")
    for image_id in a.images:
        np.testing.assert_array_equal(a.images[image_id].xys, b.images[image_id].xys)
        np.testing.assert_array_equal(a.images[image_id].qvec, b.images[image_id].qvec)
    for field in ("ids", "xyz", "rgb", "error", "tracks", "track_offsets"):
        np.testing.assert_array_equal(getattr(a.points, field), getattr(b.points, field))


def test_intrinsics_of_each_model():
    for cid, (model, params) in CAMERAS.items():
        K, dist = colmap.camera_intrinsics(
            colmap.Camera(cid, model, WIDTH, HEIGHT, np.array(params))
        )
        geometry.validate_intrinsics(K)
        fx, fy = (params[0], params[0]) if model.startswith("SIMPLE") else params[:2]
        cx, cy = params[1:3] if model.startswith("SIMPLE") else params[2:4]
        np.testing.assert_array_equal(K, geometry.intrinsics(fx, fy, cx, cy))
        assert dist.size == {"PINHOLE": 0, "SIMPLE_PINHOLE": 0}.get(model, 4)
    fisheye = colmap.Camera(9, "OPENCV_FISHEYE", WIDTH, HEIGHT, np.zeros(8))
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not supported"):
        colmap.camera_intrinsics(fisheye)


@pytest.mark.parametrize(
    "model,params",
    [
        ("SIMPLE_RADIAL", [300.0, 320.0, 240.0, -0.25]),
        ("RADIAL", [300.0, 310.0, 250.0, -0.2, 0.05]),
        ("OPENCV", [320.0, 290.0, 330.0, 230.0, -0.25, 0.06, 0.004, -0.003]),
        (
            "FULL_OPENCV",
            [310.0, 300.0, 322.0, 241.0, -0.2, 0.05, 0.002, 0.001, 0.01, 0.05, 0.01, 0.002],
        ),
    ],
)
def test_undistort_points_inverts_colmap_distortion(model, params):
    rng = np.random.default_rng(1)
    # Up to ~38 degrees off-axis, where these (strong) distortions are still invertible.
    normalized = rng.uniform(-0.7, 0.7, (200, 2)) * [1.0, 0.75]
    raw = colmap_distort(model, params, normalized)
    K, dist = colmap.camera_intrinsics(colmap.Camera(1, model, 640, 480, np.array(params)))
    undistorted = colmap_scene.undistort_points(raw, K, dist)
    expected = normalized * K[[0, 1], [0, 1]] + K[:2, 2]
    np.testing.assert_allclose(undistorted, expected, atol=1e-6)


def test_undistort_image_follows_the_pixel_centre_convention():
    """A distorted image whose value is its own x (y) coordinate at each pixel centre: after
    undistortion, pixel centre v must hold distort(v)'s coordinates (bilinear is exact on a
    linear ramp up to remap's 1/32 px fixed-point weights); a half-pixel convention slip would
    show as a 0.5 error."""
    model, params = "OPENCV", [70.0, 64.0, 41.0, 29.5, -0.15, 0.03, 0.002, -0.001]
    height, width = 60, 80
    centres = np.asarray(geometry.pixel_centers(height, width), np.float64)
    image = centres.astype(np.float32)  # [H, W, 2]: channel 0 = x, channel 1 = y
    K, dist = colmap.camera_intrinsics(colmap.Camera(1, model, width, height, np.array(params)))
    out = colmap_scene.undistort_image(image, K, dist)
    normalized = (centres.reshape(-1, 2) - K[:2, 2]) / K[[0, 1], [0, 1]]
    source = colmap_distort(model, params, normalized).reshape(height, width, 2)
    interior = np.all((source > 1.0) & (source < [width - 1.0, height - 1.0]), axis=-1)
    assert interior.mean() > 0.8
    np.testing.assert_allclose(out[interior], source[interior], atol=1.0 / 32)


def test_split_every_nth_and_list(tmp_path):
    names = [f"img_{i:02d}.jpg" for i in range(10)][::-1]
    split = colmap_scene.split_images(names, test_every=4)
    assert split["test"] == ["img_00.jpg", "img_04.jpg", "img_08.jpg"]
    assert len(split["train"]) == 7 and not set(split["train"]) & set(split["test"])
    (tmp_path / "test.txt").write_text("# test images\nimg_03\nimg_07.jpg\n")
    split = colmap_scene.split_images(names, test_list=tmp_path / "test.txt")
    assert split["test"] == ["img_03.jpg", "img_07.jpg"]
    (tmp_path / "bad.txt").write_text("img_99\n")
    with pytest.raises(ValueError, match="not in the model"):
        colmap_scene.split_images(names, test_list=tmp_path / "bad.txt")
    with pytest.raises(ValueError, match="exactly one"):
        colmap_scene.split_images(names)


def test_bad_files_are_named(tmp_path):
    write_model(tmp_path, "bin")
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[:-5])
    with pytest.raises(ValueError, match="images.bin: truncated"):
        colmap.read_model(tmp_path)
    points = (tmp_path / "points3D.bin").read_bytes()
    for cut in (3, 60):  # inside the last track / inside the last point's header
        (tmp_path / "points3D.bin").write_bytes(points[:-cut])
        with pytest.raises(ValueError, match="points3D.bin: truncated"):
            colmap.read_points3d_binary(tmp_path / "points3D.bin")
    (tmp_path / "points3D.bin").write_bytes(points + b"\0")
    with pytest.raises(ValueError, match="1 trailing bytes"):
        colmap.read_points3d_binary(tmp_path / "points3D.bin")
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 60 52 30\n")
    with pytest.raises(ValueError, match=r"cameras.txt:1: model PINHOLE needs 4"):
        colmap.read_cameras_text(tmp_path / "cameras.txt")
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        colmap.read_model(tmp_path / "nowhere")


def check_frame_reprojects(frame) -> None:
    """Sparse targets of a frame project onto their pixels with the frame's pose and K."""
    T, K = frame.cam_to_world, frame.K
    cam = (frame.sparse_points - T[:3, 3]) @ T[:3, :3]
    projected = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    assert len(frame.sparse_pixels) > 20
    np.testing.assert_allclose(frame.sparse_pixels, projected, atol=1e-4)


@pytest.mark.parametrize("short_side", [None, 30])
def test_colmap_project_opens_as_scene(tmp_path, short_side):
    write_project(tmp_path, "txt")
    assert colmap_scene.is_colmap_scene(tmp_path)
    (tmp_path / colmap_scene.TEST_LIST_FILE).write_text("seq a/img_002.png\n")
    splits = colmap_scene.open_colmap_scene(tmp_path, Problems(skip=False), short_side=short_side)
    assert splits["test"].names == ["seq a/img_002"] and len(splits["train"]) == 4
    size = (WIDTH, HEIGHT) if short_side is None else (40, 30)
    for frames in splits.values():
        assert not frames.has_depth and frames.image_size == size
        for i in range(len(frames)):
            frame = frames[i]
            assert frame.image.shape == (size[1], size[0], 3) and frame.depth is None
            np.testing.assert_array_equal(frame.K, frames.K(i))
            check_frame_reprojects(frame)


@pytest.mark.slow
def test_import_colmap_writes_a_dsac_layout_scene(tmp_path):
    write_project(tmp_path / "project", "bin")
    out = tmp_path / "scene"
    result = subprocess.run(
        [sys.executable, str(REPO / "bin" / "import-colmap"), str(tmp_path / "project/sparse/0"),
         str(tmp_path / "project/images"), str(out), "--test-every", "3"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "3 train, 2 test" in result.stdout
    splits = dsac_layout.open_dsac_layout(out, Problems(skip=False))
    assert splits["test"].names == ["seq a-img_001", "seq a-img_004"]
    model = colmap.read_model(tmp_path / "project/sparse/0")
    by_frame = {
        colmap_scene.frame_name(im.name).replace("/", "-"): im for im in model.images.values()
    }
    for which, frames in splits.items():
        for i in range(len(frames)):
            frame = frames[i]
            check_frame_reprojects(frame)
            image = by_frame[frame.name]
            written = (out / which / "rgb" / f"{frame.name}.png").read_bytes()
            source = (tmp_path / "project/images" / image.name).read_bytes()
            # Pinhole cameras are copied unchanged, distorted ones re-rendered.
            pinhole = model.cameras[image.camera_id].model.endswith("PINHOLE")
            assert (written == source) == pinhole


def test_missing_images_and_mixed_sizes(tmp_path):
    write_project(tmp_path, "txt")
    (tmp_path / "images" / image_file_name(3)).unlink()
    with pytest.raises(DataError, match="img_003.png: image of the COLMAP model is missing"):
        colmap_scene.open_colmap_scene(tmp_path, Problems(skip=False), test_every=2)
    problems = Problems(skip=True)
    splits = colmap_scene.open_colmap_scene(tmp_path, problems, test_every=2)
    assert len(splits["train"]) + len(splits["test"]) == 4 and len(problems.found) == 1
    text = (tmp_path / "sparse/0/cameras.txt").read_text()
    (tmp_path / "sparse/0/cameras.txt").write_text(
        text.replace("4 SIMPLE_PINHOLE 64 48", "4 SIMPLE_PINHOLE 80 60")
    )
    with pytest.raises(DataError, match="share one size.*64x48.*80x60"):
        colmap_scene.open_colmap_scene(tmp_path, Problems(skip=True), test_every=2)


def test_pnp_recovers_colmap_poses_with_general_K(tmp_path):
    """Distorted OPENCV observations (fx != fy, off-centre) undistorted to the frame's K: PnP
    on the sparse targets gives back COLMAP's pose, on the host and traced under jit + vmap."""
    import jax
    import jax.numpy as jnp

    from sgl_jax.config import PnPConfig
    from sgl_jax.pnp import solve_pnp_ransac, solve_pnp_ransac_host

    write_project(tmp_path, "bin")
    splits = colmap_scene.open_colmap_scene(tmp_path, Problems(skip=False), test_every=10)
    frames = splits["train"]
    config = PnPConfig(inlier_threshold_px=1.0)
    picked = ("seq a/img_005", "seq a/img_003")  # cameras PINHOLE and OPENCV
    batch = []
    for name in picked:
        frame = frames[frames.names.index(name)]
        result = solve_pnp_ransac_host(
            frame.sparse_points, frame.sparse_pixels, np.ones(len(frame.sparse_points), bool),
            frame.K, config,
        )  # fmt: skip
        assert result.success and result.num_inliers == len(frame.sparse_points)
        np.testing.assert_allclose(result.cam_to_world, frame.cam_to_world, atol=1e-5)
        batch.append((frame.sparse_points[:20], frame.sparse_pixels[:20], frame.K))
    points3d, points2d, K = (
        jnp.asarray(np.stack(b), jnp.float32) for b in zip(*batch, strict=True)
    )
    mask = jnp.ones(points3d.shape[:2], bool)
    solve = jax.jit(jax.vmap(lambda p, q, m, k: solve_pnp_ransac(p, q, m, k, config)))
    traced = solve(points3d, points2d, mask, K)
    assert bool(jnp.all(traced.success))
    for i, name in enumerate(picked):
        expected = frames.cam_to_world[frames.names.index(name)]
        np.testing.assert_allclose(np.asarray(traced.cam_to_world[i]), expected, atol=1e-3)
