"""Pseudo ground-truth pose lists: parsing, matching to frames, substitution, --poses."""

import argparse
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgl_jax.data import dsac_layout, pgt
from sgl_jax.data.records import DataError, Problems, Scene
from sgl_jax.data.seven_scenes import open_seven_scenes

WIDTH, HEIGHT = 32, 24


def write_seven_scenes(root: Path, seed: int = 0) -> None:
    """A tiny 7-Scenes folder: seq-01 (train) and seq-02 (test), two frames each."""
    rng = np.random.default_rng(seed)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    for seq in (1, 2):
        folder = root / f"seq-{seq:02d}"
        folder.mkdir(parents=True)
        for i in range(2):
            stem = folder / f"frame-{i:06d}"
            image = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
            cv2.imwrite(f"{stem}.color.png", image)
            cv2.imwrite(f"{stem}.depth.png", np.full((HEIGHT, WIDTH), 1500, np.uint16))
            pose = np.eye(4)
            pose[:3, 3] = rng.normal(size=3)
            np.savetxt(f"{stem}.pose.txt", pose)


def pgt_line(name: str, cam_to_world: np.ndarray, focal: float | None) -> str:
    """World-to-camera quaternion (w first) + translation, computed with SciPy."""
    R = cam_to_world[:3, :3].T
    t = -R @ cam_to_world[:3, 3]
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    values = [w, x, y, z, *t] + ([] if focal is None else [focal])
    return name + " " + " ".join(repr(float(v)) for v in values)


def random_cam_to_world(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1.0, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 3.0, 3)
    return T


def open_tiny(root: Path) -> Scene:
    splits = open_seven_scenes(root, Problems(skip=False))
    return Scene(name="tiny", root=root, layout="7scenes", splits=splits, bad_frames=[])


def test_frame_keys_agree_across_layouts():
    keys = {
        pgt.frame_key(n)
        for n in ("seq-01/frame-000007.color.png", "seq-01/frame-000007", "seq-01-frame-000007")
    }
    assert keys == {"seq-01-frame-000007"}


def test_pgt_substituted_into_a_seven_scenes_scene(tmp_path):
    write_seven_scenes(tmp_path)
    scene = open_tiny(tmp_path)
    rng = np.random.default_rng(1)
    truth = {}
    lines = {"train": ["# pGT train"], "test": []}
    for split, seq in (("train", 1), ("test", 2)):
        for i in range(2):
            T = random_cam_to_world(rng)
            focal = 520.0 + i if split == "train" else None  # estimate files omit f
            truth[f"seq-{seq:02d}/frame-{i:06d}"] = (T, focal)
            lines[split].append(pgt_line(f"seq-{seq:02d}/frame-{i:06d}.color.png", T, focal))
    for split in lines:
        (tmp_path / f"{split}.txt").write_text("\n".join(lines[split]) + "\n")
    out = pgt.apply_pose_override(scene, "pgt", [tmp_path / "train.txt", tmp_path / "test.txt"])
    for split in ("train", "test"):
        frames, original = out.split(split), scene.split(split)
        assert frames.names == original.names
        for i, name in enumerate(frames.names):
            T, focal = truth[name]
            np.testing.assert_allclose(frames.cam_to_world[i], T, atol=1e-12)
            K0, K = original.K(i), frames.K(i)
            np.testing.assert_array_equal(K[:2, 2], K0[:2, 2])  # principal point unchanged
            if focal is None:
                np.testing.assert_array_equal(K, K0)
            else:
                assert K[0, 0] == K[1, 1] == focal
            frame = frames[i]
            np.testing.assert_array_equal(frame.cam_to_world, frames.cam_to_world[i])
            np.testing.assert_array_equal(frame.K, K)
            np.testing.assert_array_equal(frame.image, original[i].image)
    # Only the train list: the test split is dropped, train still substituted.
    train_only = pgt.apply_pose_override(scene, "pgt", [tmp_path / "train.txt"])
    assert sorted(train_only.splits) == ["train"]
    assert pgt.apply_pose_override(scene, "gt") is scene


def test_partial_and_bad_lists_are_errors(tmp_path):
    write_seven_scenes(tmp_path)
    scene = open_tiny(tmp_path)
    T = np.eye(4)
    (tmp_path / "partial.txt").write_text(pgt_line("seq-01/frame-000000.color.png", T, 500) + "\n")
    with pytest.raises(DataError, match=r"1 of 2 frames of split 'train'.*frame-000001"):
        pgt.apply_pgt(scene, [tmp_path / "partial.txt"])
    (tmp_path / "other.txt").write_text(pgt_line("seq-09/frame-000000.color.png", T, 500) + "\n")
    with pytest.raises(DataError, match="no frame of scene 'tiny'"):
        pgt.apply_pgt(scene, [tmp_path / "other.txt"])
    (tmp_path / "short.txt").write_text("seq-01/frame-000000.color.png 1 0 0 0 1 2\n")
    with pytest.raises(DataError, match="short.txt: line 1: expected"):
        pgt.read_pose_list([tmp_path / "short.txt"])
    (tmp_path / "dup.txt").write_text(
        pgt_line("seq-01/frame-000000.color.png", T, 1) + "\n"
        + pgt_line("seq-01/frame-000000.color.png", T, 1) + "\n"
    )  # fmt: skip
    with pytest.raises(DataError, match="already at"):
        pgt.read_pose_list([tmp_path / "dup.txt"])


def test_real_redkitchen_names_match(shared_7scenes, tmp_path):
    root = shared_7scenes / "redkitchen-sample"
    scene = open_tiny(root)
    frames = scene.split("train")
    rng = np.random.default_rng(2)
    poses = [random_cam_to_world(rng) for _ in frames.names]
    lines = [pgt_line(f"{n}.color.png", T, 525.5) for n, T in zip(frames.names, poses, strict=True)]
    (tmp_path / "redkitchen.txt").write_text("\n".join(lines[::-1]) + "\n")  # order must not matter
    out = pgt.apply_pgt(scene, [tmp_path / "redkitchen.txt"])
    np.testing.assert_allclose(out.split("train").cam_to_world, np.stack(poses), atol=1e-12)
    assert out.split("train").K(3)[0, 0] == 525.5 and out.split("train").K(3)[0, 2] == 320.0


def test_poses_argument():
    parser = argparse.ArgumentParser()
    pgt.add_poses_argument(parser)
    assert parser.parse_args([]).poses == ("gt", ())
    assert parser.parse_args(["--poses", "gt"]).poses == ("gt", ())
    assert parser.parse_args(["--poses", "pgt", "a.txt", "b.txt"]).poses == (
        "pgt",
        ("a.txt", "b.txt"),
    )
    for bad in (["--poses", "pgt"], ["--poses", "dslam"], ["--poses", "gt", "a.txt"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_pgt_matches_dsac_layout_names(tmp_path):
    """DSAC*/ACE scenes name frames "seq-01-frame-000000"; the pGT's 7-Scenes paths match."""
    rng = np.random.default_rng(4)
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    K = np.array([[500.0, 0, 16.5], [0, 510.0, 11.0], [0, 0, 1]])
    lines = []
    for i in range(3):
        name = f"seq-03-frame-{i:06d}"
        dsac_layout.write_frame(tmp_path, "test", name, np.eye(4), K, image=image)
        lines.append(pgt_line(f"seq-03/frame-{i:06d}.color.png", random_cam_to_world(rng), 530.0))
    (tmp_path / "pgt.txt").write_text("\n".join(lines) + "\n")
    splits = dsac_layout.open_dsac_layout(tmp_path, Problems(skip=False))
    scene = Scene(name="d", root=tmp_path, layout="dsac", splits=splits, bad_frames=[])
    out = pgt.apply_pgt(scene, [tmp_path / "pgt.txt"]).split("test")
    poses = pgt.read_pose_list([tmp_path / "pgt.txt"])
    np.testing.assert_array_equal(out.cam_to_world, poses.cam_to_world)
    np.testing.assert_array_equal(out.K(2), [[530.0, 0, 16.5], [0, 530.0, 11.0], [0, 0, 1]])


def test_evaluation_opens_test_frames_against_pgt(tmp_path):
    from sgl_jax import evaluate
    from sgl_jax.config import Config

    scene_dir = tmp_path / "tiny"
    scene_dir.mkdir()
    write_seven_scenes(scene_dir)
    T = random_cam_to_world(np.random.default_rng(5))
    lines = [pgt_line(f"seq-02/frame-{i:06d}.color.png", T, 500.0) for i in range(2)]
    (tmp_path / "test.txt").write_text("\n".join(lines) + "\n")
    _, gt_frames = evaluate.open_test_frames("tiny", tmp_path, Config(), False)
    _, frames = evaluate.open_test_frames(
        "tiny", tmp_path, Config(), False, ("pgt", [tmp_path / "test.txt"])
    )
    assert frames.names == gt_frames.names
    np.testing.assert_allclose(frames.cam_to_world[1], T, atol=1e-12)
    assert not np.allclose(gt_frames.cam_to_world[1], T)
    assert frames.K(0)[0, 0] == 500.0
