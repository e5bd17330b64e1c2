"""The classical baseline: keypoint lifting against NumPy, localization on a tiny synthetic
scene against the ground truth, its results through the summary / table / JSON code, and
``bin/eval --baseline``."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from sgl_jax import baseline, evaluate, metrics
from sgl_jax.cli import eval as eval_cli
from sgl_jax.config import Config, override
from sgl_jax.data import Frame, open_scene, synthetic

# Big enough for SIFT to find a few hundred keypoints per frame, small enough to render fast.
SCENE = dataclasses.replace(
    synthetic.PRESETS["small"], train_sequences=1, train_frames=12, test_frames=3
)
CONFIG = override(Config(), ["baseline.train_every=1"])


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("baseline")
    synthetic.make_scene(root / "room", SCENE, seed=0, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def scene(data_root):
    return open_scene("room", data_root)


def _pose(rng):
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3], cam_to_world[:3, 3] = R, rng.normal(size=3)
    return cam_to_world


def test_lift_keypoints_with_depth_matches_numpy_projection():
    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0.0, 16.2], [0.0, 52.0, 11.7], [0.0, 0.0, 1.0]])
    depth = rng.uniform(1.0, 3.0, size=(24, 32)).astype(np.float32)
    depth[3, 7] = 0.0  # invalid
    cam_to_world = _pose(rng)
    frame = Frame(np.zeros((24, 32, 3), np.uint8), K, cam_to_world, depth, "f")
    # Keypoints in geometry's convention: pixel (col 7, row 3) spans [7, 8) x [3, 4).
    pixels = np.array([[10.7, 5.2], [0.01, 23.99], [7.5, 3.5], [31.9, 0.3]])
    points = baseline.lift_keypoints(pixels, frame, sparse_radius_px=2.0)
    assert np.isnan(points[2]).all() and np.isfinite(points[[0, 1, 3]]).all()
    # Independent check: back into the camera, the point has the containing pixel's depth
    # and projects onto the keypoint's sub-pixel position.
    world_to_cam = np.linalg.inv(cam_to_world)
    camera = points[[0, 1, 3]] @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    expected_depth = depth[[5, 23, 0], [10, 0, 31]]
    np.testing.assert_allclose(camera[:, 2], expected_depth, rtol=1e-6)
    projected = camera[:, :2] / camera[:, 2:] @ K[:2, :2].T + K[:2, 2]
    np.testing.assert_allclose(projected, pixels[[0, 1, 3]], atol=1e-6)


def test_lift_keypoints_with_sfm_points_takes_the_nearest_within_the_radius():
    rng = np.random.default_rng(1)
    seen = np.array([[5.0, 5.0], [20.0, 10.0], [21.0, 10.0]], np.float32)
    world = rng.normal(size=(3, 3))
    frame = Frame(np.zeros((24, 32, 3), np.uint8), np.eye(3), np.eye(4), None, "f", seen, world)
    pixels = np.array([[5.5, 6.0], [20.6, 10.0], [12.0, 12.0]])
    points = baseline.lift_keypoints(pixels, frame, sparse_radius_px=1.5)
    np.testing.assert_array_equal(points[0], world[0])
    np.testing.assert_array_equal(points[1], world[2])  # 0.4 px from it, 0.6 from the other
    assert np.isnan(points[2]).all()
    bare = dataclasses.replace(frame, sparse_pixels=None, sparse_points=None)
    with pytest.raises(baseline.BaselineError, match="neither depth nor SfM points"):
        baseline.lift_keypoints(pixels, bare, 1.5)


def test_global_descriptor_is_normalised_cross_correlation():
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-60, 60, size=a.shape), 0, 255).astype(np.uint8)
    da, db = baseline.global_descriptor(a, 16), baseline.global_descriptor(b, 16)
    assert da.shape == (16 * 12,) and np.linalg.norm(da) == pytest.approx(1.0, abs=1e-5)

    def thumb(image):
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        return cv2.resize(gray, (16, 12), interpolation=cv2.INTER_AREA).astype(np.float32)

    reference = cv2.matchTemplate(thumb(a), thumb(b), cv2.TM_CCOEFF_NORMED)[0, 0]
    assert float(da @ db) == pytest.approx(float(reference), abs=1e-4)


def test_map_keeps_every_nth_training_frame(scene):
    config = override(CONFIG, ["baseline.train_every=3"])
    sift_map = baseline.build_map(scene.split("train"), config, progress=False)
    assert sift_map.indices.tolist() == list(range(0, SCENE.train_frames, 3))
    assert sift_map.names[1] == scene.split("train").names[3]
    assert sift_map.lifted > 0.5 * len(sift_map.pixels) > 100
    with pytest.raises(ValueError, match="train_every"):
        baseline.map_indices(10, 0)


@pytest.mark.parametrize("matching", ["retrieval", "all"])
def test_baseline_localizes_the_tiny_scene(scene, matching):
    """Both matchings (``"all"``: one FLANN search over every lifted map descriptor; SIFT
    descriptors are uint8, FLANN's KD-tree needs float32)."""
    config = override(CONFIG, [f"baseline.matching={matching}"])
    result = baseline.evaluate_baseline(scene, config, progress=False)
    frames = result["frames"]
    errors = np.array([[f["translation_error_cm"], f["rotation_error_deg"]] for f in frames])
    ok = np.array([f["success"] for f in frames])
    assert len(errors) == SCENE.test_frames
    # Real check against the rendered ground truth, at 160x120 with a 12-frame map: measured
    # 1.6 cm / 0.71 deg and 0.58 cm / 0.28 deg; the middle test frame failed PnP.
    assert ok.sum() >= 2 and np.isfinite(errors[ok]).all()
    assert errors[ok, 0].max() < 5.0 and errors[ok, 1].max() < 2.0
    summary = result["summary"]
    assert summary == pytest.approx(
        metrics.summarize(
            errors[:, 0],
            errors[:, 1],
            ok,
            SCENE.test_frames / summary["frames_per_second"],
        )
    )
    assert summary["median_translation_cm"] < 5.0
    assert result["method"] == "sift" and result["alpha"] is None
    assert result["map"]["frames"] == SCENE.train_frames
    assert all(f["inliers"] <= f["kept"] for f in frames)
    table = metrics.format_table([result])
    assert "| room (sift) | - |" in table


def test_baseline_result_round_trips_through_json(scene, tmp_path):
    result = baseline.evaluate_baseline(scene, CONFIG, progress=False)
    path = evaluate.write_json(result, tmp_path / "room_sift.json")
    (loaded,) = evaluate.load_results(path)
    assert loaded["summary"] == pytest.approx(result["summary"])
    assert metrics.format_table([loaded]) == metrics.format_table([result])


def test_unknown_method_and_matching_raise(scene):
    with pytest.raises(ValueError, match="unknown baseline"):
        baseline.evaluate_baseline(scene, CONFIG, method="orb", progress=False)
    config = override(CONFIG, ["baseline.matching=nearest"])
    with pytest.raises(ValueError, match="baseline.matching"):
        baseline.evaluate_baseline(scene, config, progress=False)


def test_bin_eval_baseline(data_root, tmp_path, capsys):
    main = eval_cli.main
    out = tmp_path / "room_sift.json"
    args = ["--scene", "room", "--data-root", str(data_root), "--baseline", "sift", "--quiet"]
    args += ["--set", "baseline.train_every=1", "--json", str(out), "--figures", str(tmp_path)]
    assert main(args) == 0
    result = json.loads(out.read_text())
    assert result["method"] == "sift" and result["summary"]["frames"] == SCENE.test_frames
    assert "| room (sift) |" in capsys.readouterr().out
    assert (tmp_path / "room_sift_trajectory.png").stat().st_size > 5_000
    assert main(["--merge", str(out), "--table", str(tmp_path / "t.md")]) == 0
    assert "| room (sift) |" in (tmp_path / "t.md").read_text()
    # Bad input: one message, exit status 2.
    assert main(args[:-2] + ["--set", "baseline.train_every=0"]) == 2
    assert "train_every" in capsys.readouterr().err
    assert main(["--scene", "nowhere", "--data-root", str(data_root), "--baseline", "sift"]) == 2
    assert "nowhere" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(args + ["--alpha", "0.5"])
    assert exit_info.value.code == 2
    assert "--alpha needs an SGL run" in capsys.readouterr().err
