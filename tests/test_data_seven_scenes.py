"""7-Scenes loader: layout, poses, depth re-registration, bad data, discovery, real samples."""

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from sgl_jax import metrics
from sgl_jax.config import DataConfig
from sgl_jax.data import DataError, check_scene, find_scene, open_scene, seven_scenes
from sgl_jax.data.check import (
    cross_view_distances,
    depth_edge_offsets,
    nearest_views,
    neighbour_pairs,
    sequence_of,
    viewpoint_coverage,
)
from sgl_jax.data.records import Frame, Problems, read_depth_mm, read_pose
from sgl_jax.data.seven_scenes import camera_intrinsics, register_depth

from helpers import write_seven_scenes


def test_reads_layout_poses_and_scaled_intrinsics(tmp_path):
    poses = write_seven_scenes(tmp_path / "room", size=(32, 24), train=(1, 2), test=(3,))
    scene = open_scene("room", tmp_path)
    train, test = scene.split("train"), scene.split("test")
    assert scene.layout == "7scenes"
    assert train.names == [
        "seq-01/frame-000000",
        "seq-01/frame-000001",
        "seq-02/frame-000000",
        "seq-02/frame-000001",
    ]
    assert test.names == ["seq-03/frame-000000", "seq-03/frame-000001"]
    for frames in (train, test):
        for i, name in enumerate(frames.names):
            np.testing.assert_allclose(frames.cam_to_world[i], poses[name], atol=1e-6)
    # 7-Scenes' 525 / (320, 240) at 640x480, scaled to 32x24
    np.testing.assert_allclose(train.K(0), [[26.25, 0, 16], [0, 26.25, 12], [0, 0, 1]])
    frame = train[1]
    assert frame.image.shape == (24, 32, 3) and frame.image.dtype == np.uint8
    assert frame.depth.shape == (24, 32) and frame.depth.dtype == np.float32
    assert frame.name == "seq-01/frame-000001" and frame.sparse_points is None
    raw = cv2.imread(str(tmp_path / "room/seq-01/frame-000001.color.png"))
    np.testing.assert_array_equal(frame.image, raw[..., ::-1])  # RGB


def test_pose_parser_reads_tabs_and_three_digit_exponents(tmp_path):
    path = tmp_path / "frame-000000.pose.txt"
    path.write_text(
        "  1.0000000e+000\t  0.0000000e+000\t  0.0000000e+000\t -9.1287065e-001\t\n"
        "  0.0000000e+000\t  1.0000000e+000\t  0.0000000e+000\t -3.4388667e-001\t\n"
        "  0.0000000e+000\t  0.0000000e+000\t  1.0000000e+000\t  7.5986093e-001\t\n"
        "  0.0000000e+000\t  0.0000000e+000\t  0.0000000e+000\t  1.0000000e+000\t\n"
    )
    pose = read_pose(path)
    np.testing.assert_allclose(pose[:3, 3], [-0.91287065, -0.34388667, 0.75986093])


def _expected_registration_cells(size, K_depth, K_color):
    """Colour pixels receiving at least one depth pixel centre, by an explicit loop."""
    width, height = size
    ratio_x, ratio_y = K_color[0, 0] / K_depth[0, 0], K_color[1, 1] / K_depth[1, 1]
    cols = {
        int(np.floor(K_color[0, 2] + ratio_x * (x + 0.5 - K_depth[0, 2]))) for x in range(width)
    }
    rows = {
        int(np.floor(K_color[1, 2] + ratio_y * (y + 0.5 - K_depth[1, 2]))) for y in range(height)
    }
    mask = np.zeros((height, width), bool)
    mask[np.ix_(sorted(rows), sorted(cols))] = True
    return mask


def test_registration_of_fronto_parallel_plane_at_known_depth():
    size = (64, 48)
    K_depth, K_color = camera_intrinsics(size, 585.0), camera_intrinsics(size, 525.0)
    depth = np.full((48, 64), 2.0, np.float32)
    registered = register_depth(depth, K_depth, K_color, size)
    expected = _expected_registration_cells(size, K_depth, K_color)
    np.testing.assert_array_equal(registered > 0, expected)
    np.testing.assert_array_equal(registered[expected], 2.0)
    # the 585-focal depth image covers a smaller field of view: a border stays empty
    assert not expected[:, 0].any() and not expected[0].any() and expected[24, 32]


def test_registration_of_tilted_plane_matches_colour_rays_and_fails_unregistered():
    size = (64, 48)
    K_depth, K_color = camera_intrinsics(size, 585.0), camera_intrinsics(size, 525.0)
    normal, offset = np.array([0.5, 0.3, 1.0]), 2.0  # plane n . X = offset in the camera

    def plane_depth(K):
        ys, xs = np.mgrid[0:48, 0:64] + 0.5
        rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
        return (offset / (rays @ normal)).astype(np.float32)

    raw, truth = plane_depth(K_depth), plane_depth(K_color)
    registered = register_depth(raw, K_depth, K_color, size)
    valid = registered > 0
    assert valid.mean() > 0.7
    # the winning sample lies inside the colour pixel: within half a pixel of its centre
    gy, gx = np.gradient(truth)
    bound = 0.55 * (np.abs(gx) + np.abs(gy)) + 1e-5
    assert np.all((np.abs(registered - truth) <= bound)[valid])
    # skipping registration would be caught
    assert np.mean((np.abs(raw - truth) > bound)[valid]) > 0.5


def test_registration_keeps_the_nearest_depth():
    size = (64, 48)
    K_depth, K_color = camera_intrinsics(size, 585.0), camera_intrinsics(size, 525.0)
    depth = np.where(np.arange(64) % 2 == 0, 1.0, 3.0).astype(np.float32)[None].repeat(48, 0)
    registered = register_depth(depth, K_depth, K_color, size)
    expected = np.zeros((48, 64))
    for y in range(48):
        for x in range(64):
            u = int(np.floor(K_color[0, 2] + 525 / 585 * (x + 0.5 - K_depth[0, 2])))
            v = int(np.floor(K_color[1, 2] + 525 / 585 * (y + 0.5 - K_depth[1, 2])))
            if 0 <= u < 64 and 0 <= v < 48:
                current = expected[v, u]
                expected[v, u] = depth[y, x] if current == 0 else min(current, depth[y, x])
    np.testing.assert_array_equal(registered, expected)
    assert (registered == 3.0).any() and (registered == 1.0).any()


@pytest.mark.parametrize("size", [(640, 480), (64, 48), (101, 77)])
def test_separable_registration_equals_the_per_pixel_splat(size):
    # The fast path (blocks of depth pixels by row and column) against the general z-buffer,
    # on random depth with holes, occlusion edges and 0 / NaN pixels, at the real size too.
    rng = np.random.default_rng(size[0])
    K_depth, K_color = camera_intrinsics(size, 585.0), camera_intrinsics(size, 525.0)
    depth = rng.uniform(0.5, 4.0, (size[1], size[0])).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    depth[:, size[0] // 3] = 0.4  # a near column: must win its colour pixels
    registered = register_depth(depth, K_depth, K_color, size)
    reference = seven_scenes._register_splat(depth, K_depth, K_color, size)
    assert registered.dtype == np.float32
    np.testing.assert_array_equal(registered, reference)
    # Intrinsics that do not separate (skew) or mirror take the general path, same result.
    skewed = K_depth.copy()
    skewed[0, 1] = 3.0
    np.testing.assert_array_equal(
        register_depth(depth, skewed, K_color, size),
        seven_scenes._register_splat(depth, skewed, K_color, size),
    )
    mirrored = K_color * np.array([[-1.0], [1.0], [1.0]])
    mirrored[0, 2] = size[0] - K_color[0, 2]
    np.testing.assert_array_equal(
        register_depth(depth, K_depth, mirrored, size),
        seven_scenes._register_splat(depth, K_depth, mirrored, size),
    )
    # A colour image smaller than the depth's footprint: depth pixels outside are dropped.
    small = (size[0] // 2, size[1] // 2)
    np.testing.assert_array_equal(
        register_depth(depth, K_depth, K_color, small),
        seven_scenes._register_splat(depth, K_depth, K_color, small),
    )


def test_depth_zero_and_65535_are_invalid(tmp_path):
    path = tmp_path / "d.png"
    cv2.imwrite(str(path), np.array([[0, 65535, 1500, 65534]], np.uint16))
    np.testing.assert_allclose(read_depth_mm(path), [[0.0, 0.0, 1.5, 65.534]], rtol=1e-6)


def test_jpeg_colour_and_depth_dir(tmp_path):
    write_seven_scenes(tmp_path / "room", color_ext="jpg", frames=1, depth_m=1.5)
    depth_dir = tmp_path / "rendered"
    depth_dir.mkdir()
    for sequence in (1, 2, 3):
        rendered = np.full((24, 32), 2500, np.uint16)
        cv2.imwrite(str(depth_dir / f"seq-{sequence:02d}-frame-000000.depth.png"), rendered)
    plain = open_scene("room", tmp_path).split("train")[0]
    assert 0.6 < (plain.depth > 0).mean() < 0.95  # re-registered: empty border
    rendered = open_scene("room", tmp_path, depth_dir=depth_dir).split("train")[0]
    np.testing.assert_array_equal(rendered.depth, 2.5)  # read as is, no registration


@pytest.mark.parametrize(
    "damage, problem",
    [
        ("truncate_png", "truncated PNG"),
        ("wrong_size", "wrong size"),
        ("garbage_png", "not a readable image"),
    ],
)
def test_bad_image_files_name_the_file_and_problem(tmp_path, damage, problem):
    write_seven_scenes(tmp_path / "room")
    path = tmp_path / "room/seq-02/frame-000001.color.png"
    if damage == "truncate_png":
        path.write_bytes(path.read_bytes()[:-30])
    elif damage == "wrong_size":
        cv2.imwrite(str(path), np.zeros((24, 30, 3), np.uint8))
    else:
        path.write_bytes(b"\x00not a png at all")
    train = open_scene("room", tmp_path).split("train")
    with pytest.raises(DataError) as info:
        train[3]
    assert str(path) in str(info.value) and problem in str(info.value)


@pytest.mark.parametrize(
    "content, problem",
    [
        (None, "pose file is missing"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n", "non-finite"),
        ("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "not rigid"),
        ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not rigid"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "16 numbers"),
    ],
)
def test_bad_pose_fails_or_is_skipped(tmp_path, caplog, content, problem):
    write_seven_scenes(tmp_path / "room")
    path = tmp_path / "room/seq-01/frame-000001.pose.txt"
    if content is None:
        path.unlink()
    else:
        path.write_text(content)
    with pytest.raises(DataError) as info:
        open_scene("room", tmp_path)
    assert str(path) in str(info.value) and problem in str(info.value)
    with caplog.at_level(logging.WARNING, logger="sgl_jax.data"):
        scene = open_scene("room", tmp_path, skip_bad_frames=True)
    assert "seq-01/frame-000001" not in scene.split("train").names
    assert len(scene.split("train")) == 3
    assert scene.bad_frames == [(str(path), info.value.problem)]
    assert str(path) in caplog.text


def test_malformed_split_line_names_file_and_line(tmp_path):
    write_seven_scenes(tmp_path / "room")
    (tmp_path / "room/TrainSplit.txt").write_text("sequence1\nseqeunce2\n")
    with pytest.raises(DataError, match=r"TrainSplit.txt: line 2: expected 'sequenceN'"):
        open_scene("room", tmp_path)
    scene = open_scene("room", tmp_path, skip_bad_frames=True)
    assert len(scene.split("train")) == 2


def test_discovery_via_dataset_folder_env_and_missing_message(tmp_path, monkeypatch):
    write_seven_scenes(tmp_path / "7scenes" / "chess", frames=1)
    assert find_scene("chess", tmp_path) == tmp_path / "7scenes" / "chess"
    assert (
        find_scene(str(tmp_path / "7scenes" / "chess"), "elsewhere") == tmp_path / "7scenes/chess"
    )
    monkeypatch.setenv("SGL_DATA", str(tmp_path))
    assert open_scene("chess").root == tmp_path / "7scenes" / "chess"
    with pytest.raises(FileNotFoundError) as info:
        open_scene("fire")
    message = str(info.value)
    assert str(tmp_path / "fire") in message and "7-scenes" in message.lower()


def test_real_samples_load(shared_7scenes):
    for name, counts in (("stairs-sample", (6, 6)), ("redkitchen-sample", (50, 50))):
        scene = open_scene(name, shared_7scenes)
        train, test = scene.split("train"), scene.split("test")
        assert (len(train), len(test)) == counts
        frame = train[0]
        assert frame.image.shape == (480, 640, 3)
        np.testing.assert_allclose(frame.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
        valid = frame.depth > 0
        assert 0.5 < valid.mean() < 0.9 and 0.3 < np.median(frame.depth[valid]) < 5.0
    assert open_scene("stairs-sample", shared_7scenes).split("train").names[0].startswith("seq-02")


def test_real_sample_depth_agrees_across_views_only_when_registered(shared_7scenes):
    registered = open_scene("redkitchen-sample", shared_7scenes).split("train")
    raw = open_scene(
        "redkitchen-sample", shared_7scenes, depth_dir=Path(shared_7scenes) / "redkitchen-sample"
    ).split("train")
    good = np.median(cross_view_distances(registered[0], registered[10]))
    bad = np.median(cross_view_distances(raw[0], raw[10]))
    assert good < 0.02 and bad > 1.5 * good


def test_check_scene_on_real_stairs(shared_7scenes):
    report = check_scene("stairs-sample", shared_7scenes, progress=False)
    assert report["layout"] == "7scenes" and report["image_size"] == [640, 480]
    assert (report["train_frames"], report["test_frames"]) == (6, 6)
    assert report["bad_frames"] == [] and report["cross_view_depth_error_cm"] < 2.0
    assert 0.5 < report["valid_depth_fraction"] < 0.9
    lo, hi = np.array(report["scene_bounds"]["min"]), np.array(report["scene_bounds"]["max"])
    assert np.all(hi - lo > 0.5) and np.all(hi - lo < 20)


def test_pairs_group_frames_by_sequence_across_naming_styles():
    names = ["seq-01/frame-000000", "seq-01-frame-000001", "seq1/frame00001", "IMG_1.jpg"]
    assert [sequence_of(n) for n in names] == ["seq-01", "seq-01", "seq1", "."]
    names = [f"seq-0{s}/frame-{f:06d}" for s in (1, 2) for f in range(4)]
    assert neighbour_pairs(names, gap=2, max_pairs=10) == [(0, 2), (1, 3), (4, 6), (5, 7)]
    assert neighbour_pairs(names, gap=10, max_pairs=10) == [(0, 3), (4, 7)]
    assert len(neighbour_pairs(names, gap=1, max_pairs=3)) == 3


def _rotation(rx, ry, rz):
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], np.float64))
    return R


def _plane_depth(K, normal, offset, size):
    """Depth [H, W] of the plane n . X = offset along each pixel centre's ray of K."""
    ys, xs = np.mgrid[0 : size[1], 0 : size[0]] + 0.5
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    return offset / (rays @ normal)


@pytest.mark.parametrize("calibration", ["baseline", "liris"])
def test_calibrated_registration_gives_the_colour_cameras_depth(calibration):
    # A tilted plane seen by a depth camera beside the colour camera: registered with the
    # depth-to-colour transform, each colour pixel gets the depth of its own ray (a NumPy ray
    # cast in the colour camera), within the half-pixel bound; registered as if the cameras
    # shared a centre it does not.
    size = (160, 120)
    T = seven_scenes.CALIBRATIONS[calibration]
    K_depth, K_color = camera_intrinsics(size, 585.0), camera_intrinsics(size, 525.0)
    normal, offset = np.array([0.3, -0.2, 1.0]), 0.8  # in the colour camera: n . X_c = offset
    R, t = T[:3, :3], T[:3, 3]  # X_c = R X_d + t
    raw = _plane_depth(K_depth, R.T @ normal, offset - normal @ t, size).astype(np.float32)
    truth = _plane_depth(K_color, normal, offset, size)
    registered = register_depth(raw, K_depth, K_color, size, T)
    valid = registered > 0
    assert valid.mean() > 0.6
    gy, gx = np.gradient(truth)
    bound = 0.55 * (np.abs(gx) + np.abs(gy)) + 1e-5
    assert np.all((np.abs(registered - truth) <= bound)[valid])
    shared_centre = register_depth(raw, K_depth, K_color, size)
    assert np.mean((np.abs(shared_centre - truth) > bound)[shared_centre > 0]) > 0.5


def test_calibration_moves_poses_onto_the_colour_sensor(tmp_path):
    poses = write_seven_scenes(tmp_path / "room", size=(32, 24))
    plain = seven_scenes.open_seven_scenes(tmp_path / "room", Problems(False))
    moved = seven_scenes.open_seven_scenes(
        tmp_path / "room", Problems(False), calibration="baseline"
    )
    T = seven_scenes.BASELINE_DEPTH_TO_COLOR
    for which in ("train", "test"):
        for i, name in enumerate(plain[which].names):
            np.testing.assert_allclose(plain[which].cam_to_world[i], poses[name], atol=1e-6)
            expected = poses[name] @ np.linalg.inv(T)
            np.testing.assert_allclose(moved[which].cam_to_world[i], expected, atol=1e-6)
            np.testing.assert_allclose(moved[which][i].cam_to_world, expected, atol=1e-6)
    # the colour centre is 2.56 cm from the depth centre, along the depth camera's x axis
    centre_shift = moved["train"].cam_to_world[0, :3, 3] - plain["train"].cam_to_world[0, :3, 3]
    np.testing.assert_allclose(
        centre_shift,
        plain["train"].cam_to_world[0, :3, :3] @ [0.02556, -0.0001, -0.00203],
        atol=2e-5,
    )
    # the same data option reaches the loader through open_scene
    via_config = open_scene(
        "room", tmp_path, config=DataConfig(seven_scenes_calibration="baseline")
    ).split("train")
    np.testing.assert_allclose(via_config.cam_to_world, moved["train"].cam_to_world)
    with pytest.raises(ValueError, match="calibration must be one of"):
        seven_scenes.open_seven_scenes(tmp_path / "room", Problems(False), calibration="x")
    with pytest.raises(ValueError, match="rendered at the dataset's poses"):
        seven_scenes.open_seven_scenes(
            tmp_path / "room",
            Problems(False),
            depth_dir=tmp_path / "room",
            calibration="liris",
        )


def test_depth_edge_offset_finds_a_known_misregistration():
    # A frame whose colour edge (a vertical step, plus a horizontal one) lies 7 px right of and
    # 3 px below its depth edges: the offset reads (+7, +3) in the band of the edge's depth.
    rng = np.random.default_rng(0)
    image = np.full((120, 160, 3), 60, np.uint8)
    image[:, 87:] = 200
    image[63:, :] //= 2
    image = (image + rng.integers(0, 4, image.shape)).astype(np.uint8)
    depth = np.full((120, 160), 2.0, np.float32)
    depth[:, 80:] = 1.0
    depth[60:, :] += 1.0
    offsets = depth_edge_offsets([Frame(image, np.eye(3), np.eye(4), depth, "f")], max_shift=10)
    assert [o["depth_m"] for o in offsets] == [[0.0, 1.5], [1.5, 2.5], [2.5, None]]
    pooled = [(o["dx"], o["dy"]) for o in offsets if o["edges"]]
    assert pooled and all(shift == (7, 3) for shift in pooled)


def test_real_redkitchen_depth_needs_the_baseline_calibration(shared_7scenes):
    # The measurement behind the calibration option (docs/ACCURACY.md, session 20):
    # without it the colour edges sit up to 11 px (640x480) left of the depth edges, more the
    # nearer they are (a parallax); with the 2.56 cm baseline within 2 px at every depth.
    if not (shared_7scenes / "redkitchen-dev").is_dir():
        pytest.skip("redkitchen-dev not in the shared data")
    offsets = {}
    for calibration in ("none", "baseline"):
        frames = open_scene(
            "redkitchen-dev",
            shared_7scenes,
            config=DataConfig(seven_scenes_calibration=calibration),
        ).split("train")
        offsets[calibration] = depth_edge_offsets([frames[i] for i in range(0, 400, 50)])
    near, middle, far = (o["dx"] for o in offsets["none"])
    assert near <= -8 and near < middle < 0 and near < far < 0
    assert all(abs(o["dx"]) <= 2 and abs(o["dy"]) <= 2 for o in offsets["baseline"])


def test_nearest_views_match_a_loop_over_pose_errors():
    rng = np.random.default_rng(3)

    def poses(count):
        out = np.tile(np.eye(4), (count, 1, 1))
        for pose in out:
            pose[:3, :3] = cv2.Rodrigues(rng.normal(scale=0.5, size=3))[0]
            pose[:3, 3] = rng.normal(scale=0.3, size=3)
        return out

    train, test = poses(12), poses(5)
    best, distance, angle = nearest_views(train, test)
    for m, pose in enumerate(test):
        errors = np.array([metrics.pose_errors(t, pose) for t in train])  # (cm, deg)
        score = errors[:, 0] / 5.0 + errors[:, 1] / 5.0
        assert best[m] == np.argmin(score)
        np.testing.assert_allclose(distance[m] * 100.0, errors[best[m], 0], rtol=1e-9)
        np.testing.assert_allclose(angle[m], errors[best[m], 1], rtol=1e-6)  # float32 there


def test_viewpoint_coverage_measures_distance_roll_and_scale():
    # Training cameras 1 m apart on a line, all looking down +z; one test camera is training
    # camera 3 moved 0.5 m back along its optical axis and rolled 12 deg about it, and sees a
    # wall 2.5 m ahead (2.0 m from camera 3): nearest view 3 at 50 cm, 12 deg, roll 12 deg, the
    # wall seen at 2.5 / 2.0 = 1.25 times the training depth.
    K = camera_intrinsics((640, 480))
    train = np.tile(np.eye(4), (6, 1, 1))
    train[:, 0, 3] = np.arange(6.0)
    roll, _ = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(12.0)]))
    test = np.eye(4)
    test[:3, :3] = roll
    test[:3, 3] = [3.0, 0.0, -0.5]
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.4, 0.4, 9)), -1)
    wall = np.concatenate([grid.reshape(-1, 2) + [3.0, 0.0], np.full((81, 1), 2.0)], axis=1)
    report = viewpoint_coverage(train, test[None], [wall], np.tile(K, (6, 1, 1)), (640, 480))
    assert report["frames"] == 1
    np.testing.assert_allclose(report["distance_cm"]["median"], 50.0, atol=1e-6)
    np.testing.assert_allclose(report["angle_deg"]["median"], 12.0, atol=1e-6)
    np.testing.assert_allclose(report["roll_deg"]["max"], 12.0, atol=1e-6)
    np.testing.assert_allclose(report["depth_ratio"]["median"], 1.25, atol=1e-9)
    # without points there is no scale; without a test split no report
    assert viewpoint_coverage(train, test[None])["depth_ratio"] is None
    assert viewpoint_coverage(train, np.zeros((0, 4, 4))) is None
