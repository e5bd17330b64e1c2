"""Synthetic scene: ray casting, trajectories, determinism, and read-back by the 7-Scenes loader."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sgl_jax.data import check_scene, open_scene, scene_coordinates
from sgl_jax.data.synthetic import (
    PRESETS,
    build_room,
    cast_rays,
    make_scene,
    trajectories,
)
from sgl_jax.geometry import intrinsics

TINY = dataclasses.replace(
    PRESETS["small"],
    width=32,
    height=24,
    train_sequences=2,
    train_frames=16,
    test_frames=3,
    texels_per_metre=40.0,
)


def _looking(forward, down, position):
    """Camera-to-world with the given forward (z) and down (y) axes; x = y cross z."""
    forward, down = np.asarray(forward, float), np.asarray(down, float)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(down, forward), down, forward], axis=1)
    pose[:3, 3] = position
    return pose


def test_rays_hit_the_expected_surfaces():
    room = build_room(TINY, seed=0)
    K = intrinsics(10.0, 10.0, 1.0, 1.0)  # 2x2 image: every ray is within 4 deg of the axis
    centre = [room.size[0] / 2, room.size[1] / 2, 2.2]
    t, face, _ = cast_rays(room, K, _looking([0, 0, -1], [0, -1, 0], centre), 2, 2)
    # straight down onto the low table in the middle (top at 0.45 m): box 3, its +z face
    np.testing.assert_allclose(t, 2.2 - 0.45, rtol=1e-5)
    assert np.all(face == 6 + 6 * 3 + 2 * 2 + 1)
    t, face, _ = cast_rays(room, K, _looking([1, 0, 0], [0, 0, -1], centre), 2, 2)
    np.testing.assert_allclose(t, room.size[0] - centre[0], rtol=1e-5)  # the x = 4 m wall
    assert np.all(face == 2 * 0 + 1)
    # towards -x onto the cabinet (box 1, x up to 0.6 m): its +x face, 0.3 m ahead
    t, face, rays = cast_rays(room, K, _looking([-1, 0, 0], [0, 0, -1], [0.9, 0.7, 1.0]), 2, 2)
    np.testing.assert_allclose(t, 0.3, rtol=1e-5)
    assert np.all(face == 6 + 6 * 1 + 2 * 0 + 1)
    np.testing.assert_allclose(rays[0], -1.0, rtol=1e-6)  # z-depth scaling: unit x component


def test_trajectories_smooth_distinct_and_test_inside_training_region():
    poses = trajectories(PRESETS["small"], seed=0)
    assert [len(p) for p in poses["train"]] == [100, 100, 100] and len(poses["test"][0]) == 60
    centre = np.array(PRESETS["small"].room_size[:2]) / 2
    radius = lambda p: np.linalg.norm(p[:, :2, 3] - centre, axis=1)  # noqa: E731
    train = np.concatenate(poses["train"])
    test = poses["test"][0]
    assert radius(train).min() < radius(test).min() and radius(test).max() < radius(train).max()
    for sequence in poses["train"] + poses["test"]:
        steps = np.linalg.norm(np.diff(sequence[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 0.1
        cosines = np.einsum("nij,nij->n", sequence[1:, :3, :3], sequence[:-1, :3, :3])
        assert np.degrees(np.arccos(np.clip((cosines - 1) / 2, -1, 1))).max() < 12
        np.testing.assert_allclose(
            np.einsum("nji,njk->nik", sequence[:, :3, :3], sequence[:, :3, :3]),
            np.broadcast_to(np.eye(3), (len(sequence), 3, 3)),
            atol=1e-9,
        )
    gaps = np.linalg.norm(test[:, None, :3, 3] - train[None, :, :3, 3], axis=-1).min(axis=1)
    assert np.median(gaps) > 0.02  # a different path, not a replay of training frames


@pytest.fixture(scope="module")
def room_scene(tmp_path_factory):
    """This module's own room (32x24, two training sequences, seed 1), not the tiny scene."""
    out = tmp_path_factory.mktemp("synthetic") / "room"
    make_scene(out, TINY, seed=1, progress=False)
    return out


def test_written_scene_reads_back_with_seven_scenes_loader(room_scene):
    scene = open_scene(room_scene.name, room_scene.parent)
    train, test = scene.split("train"), scene.split("test")
    assert scene.layout == "7scenes" and (len(train), len(test)) == (32, 3)
    assert train.names[0] == "seq-01/frame-000000" and test.names[0] == "seq-03/frame-000000"
    np.testing.assert_allclose(train.K(0), intrinsics(26.25, 26.25, 16.0, 12.0))
    expected = trajectories(TINY, seed=1)
    np.testing.assert_allclose(train.cam_to_world[:16], expected["train"][0], atol=1e-6)
    frame = train[2]
    assert frame.image.shape == (24, 32, 3)
    valid = frame.depth > 0
    assert 0.6 < valid.mean() < 0.85  # the narrower 585-focal depth camera leaves a border
    points, mask = scene_coordinates(frame.depth, frame.K, frame.cam_to_world)
    size = np.array(TINY.room_size)
    assert np.all(points[mask] > -0.05) and np.all(points[mask] < size + 0.05)
    raw = (room_scene / "seq-01/frame-000002.depth.png").read_bytes()
    assert len(raw) > 0


def test_written_depth_is_consistent_across_views(room_scene):
    report = check_scene(room_scene.name, room_scene.parent, pair_gap=1, progress=False)
    assert report["bad_frames"] == []
    # at 32x24 a pixel spans ~8 cm at 2 m: agreement to a few cm shows depth, K and poses agree
    assert report["cross_view_depth_error_cm"] < 5.0
    views = report["test_viewpoints"]
    assert views["frames"] == report["test_frames"] and views["depth_ratio"] is not None


def test_deterministic_for_a_seed(tmp_path, room_scene):
    again = tmp_path / "again"
    make_scene(again, TINY, seed=1, progress=False, workers=1)
    files = sorted(p.relative_to(room_scene) for p in room_scene.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for name in files:
        assert (room_scene / name).read_bytes() == (again / name).read_bytes(), name
    other = tmp_path / "other"
    make_scene(other, dataclasses.replace(TINY, test_frames=1), seed=2, progress=False)
    first = "seq-01/frame-000000.color.png"
    assert (other / first).read_bytes() != (room_scene / first).read_bytes()


@pytest.mark.slow
def test_command_line_tools_write_and_check_a_scene(tmp_path):
    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "synthetic" / "room"
    subprocess.run(
        [sys.executable, repo / "bin/make-scene", out, "--train-frames", "3", "--test-frames", "2"],
        check=True,
        capture_output=True,
    )
    report_path = tmp_path / "report.json"
    subprocess.run(
        [
            sys.executable,
            repo / "bin/check-data",
            "--scene",
            "room",
            "--data-root",
            tmp_path,
            "--json",
            report_path,
        ],
        check=True,
        capture_output=True,
    )
    report = json.loads(report_path.read_text())
    assert set(report) == {
        "layout",
        "train_frames",
        "test_frames",
        "image_size",
        "K",
        "valid_depth_fraction",
        "scene_bounds",
        "cross_view_depth_error_cm",
        "depth_edge_offsets_px",
        "test_viewpoints",
        "bad_frames",
    }
    assert (report["train_frames"], report["test_frames"], report["image_size"]) == (
        9,
        2,
        [160, 120],
    )
    # the renderer's depth camera shares the colour camera's centre: its edges meet the colour
    # edges where they should (the real Kinect's do not without calibration)
    offsets = [o for o in report["depth_edge_offsets_px"] if o["edges"]]
    assert offsets and all(abs(o["dx"]) <= 1 and abs(o["dy"]) <= 1 for o in offsets), offsets
    missing = subprocess.run(
        [sys.executable, repo / "bin/check-data", "--scene", "nope", "--data-root", tmp_path],
        capture_output=True,
        text=True,
    )
    assert missing.returncode == 2 and str(tmp_path / "nope") in missing.stderr
    assert "Traceback" not in missing.stderr


def test_probes_swap_only_the_lighting_of_the_test_split(tmp_path, room_scene):
    """new-view: the test path lit like sequence 1; new-light: sequence 1's frames lit like the
    test path; seen: sequence 1's frames as they are. Poses never change."""
    probes = {}
    for probe in ("new-view", "new-light", "seen"):
        make_scene(tmp_path / probe, TINY, seed=1, progress=False, probe=probe)
        probes[probe] = tmp_path / probe
    plain = open_scene(room_scene.name, room_scene.parent)
    for probe, folder in probes.items():
        test = open_scene(folder.name, folder.parent).split("test")
        expected = plain.split("test") if probe == "new-view" else plain.split("train")
        np.testing.assert_array_equal(test.cam_to_world, expected.cam_to_world[: len(test)])
    test_frame, train_frame = "seq-03/frame-000001.color.png", "seq-01/frame-000005.color.png"
    assert (probes["new-view"] / test_frame).read_bytes() != (room_scene / test_frame).read_bytes()
    assert (probes["seen"] / train_frame).read_bytes() == (room_scene / train_frame).read_bytes()
    relit = (probes["new-light"] / train_frame).read_bytes()
    assert relit != (room_scene / train_frame).read_bytes()
    assert (probes["new-light"] / "TestSplit.txt").read_text() == "sequence1\n"
    with pytest.raises(ValueError, match="probe"):
        make_scene(tmp_path / "bad", TINY, seed=1, progress=False, probe="new-pose")
