"""Cambridge Landmarks loader: list files, quaternion/centre convention, NVM focal and points."""

import cv2
import numpy as np
import pytest

from sgl_jax.config import DataConfig
from sgl_jax.data import DataError, check_scene, frame_example, open_scene

from helpers import example_targets, write_cambridge


@pytest.fixture
def cambridge(tmp_path):
    truth = write_cambridge(tmp_path / "KingsCollege", size=(64, 48), images=3)
    return tmp_path, truth


def test_poses_follow_centre_and_world_to_camera_quaternion(cambridge):
    root, truth = cambridge
    scene = open_scene("KingsCollege", root, short_side=24)
    assert scene.layout == "cambridge"
    train, test = scene.split("train"), scene.split("test")
    assert train.names == ["seq1/frame00001", "seq1/frame00002"] and len(test) == 1
    for frames, offset in ((train, 0), (test, 2)):
        for i in range(len(frames)):
            R, c = truth["R"][offset + i], truth["c"][offset + i]  # cv2.Rodrigues ground truth
            np.testing.assert_allclose(frames.cam_to_world[i][:3, :3], R.T, atol=1e-6)
            np.testing.assert_allclose(frames.cam_to_world[i][:3, 3], c, atol=1e-8)


def test_images_rescaled_to_short_side_with_scaled_nvm_focal(cambridge):
    root, truth = cambridge
    train = open_scene("KingsCollege", root, short_side=24).split("train")
    frame = train[1]
    assert frame.image.shape == (24, 32, 3) and train.image_size == (32, 24)
    f = truth["focal"][1] * 0.5
    np.testing.assert_allclose(frame.K, [[f, 0, 16], [0, f, 12], [0, 0, 1]])
    np.testing.assert_allclose(train.K(1), frame.K)
    assert frame.depth is None


def test_sparse_points_project_onto_their_pixels(cambridge):
    root, truth = cambridge
    frames = open_scene("KingsCollege", root, short_side=24).split("test")
    frame = frames[0]
    assert frame.sparse_points.shape[1] == 3 and len(frame.sparse_points) > 5
    R = frame.cam_to_world[:3, :3].T
    t = -R @ frame.cam_to_world[:3, 3]
    rvec, _ = cv2.Rodrigues(R)
    projected, _ = cv2.projectPoints(frame.sparse_points, rvec, t, frame.K, None)
    np.testing.assert_allclose(frame.sparse_pixels, projected[:, 0], atol=1e-4)


def test_sparse_targets_reproject_onto_pixel_centres(cambridge):
    root, _ = cambridge
    frame = open_scene("KingsCollege", root, short_side=24).split("train")[0]
    example = frame_example(frame, DataConfig(image_height=24, image_width=32), rng=None)
    coords, valid = example_targets(example)
    cells = {tuple(p) for p in np.floor(frame.sparse_pixels).astype(int)}
    assert valid.sum() == len(cells) and not example["has_depth"]
    pose = example["cam_to_world"].astype(np.float64)
    camera = (coords[valid] - pose[:3, 3]) @ pose[:3, :3]
    pixels = camera @ example["K"].T.astype(np.float64)
    pixels = pixels[:, :2] / pixels[:, 2:]
    v, u, k = np.nonzero(valid)
    centres = np.stack([8 * u + k % 8, 8 * v + k // 8], axis=1) + 0.5
    np.testing.assert_allclose(pixels, centres, atol=1e-3)


def test_malformed_list_line_and_missing_nvm_camera(cambridge, tmp_path):
    root, _ = cambridge
    listing = root / "KingsCollege" / "dataset_train.txt"
    lines = listing.read_text().splitlines()
    listing.write_text("\n".join(lines + ["seq1/frame00009.png 1 2 3"]) + "\n")
    with pytest.raises(
        DataError, match=r"dataset_train.txt: line 6: expected 'image X Y Z W P Q R'"
    ):
        open_scene("KingsCollege", root)
    assert len(open_scene("KingsCollege", root, skip_bad_frames=True).split("train")) == 2
    nvm = root / "KingsCollege" / "reconstruction.nvm"
    nvm.write_text(nvm.read_text().replace("seq1/frame00002.jpg", "seq1/other.jpg"))
    listing.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="has no camera for image seq1/frame00002.png"):
        open_scene("KingsCollege", root)


def test_check_scene_reports_cambridge_without_depth(cambridge):
    root, truth = cambridge
    report = check_scene("KingsCollege", root, progress=False)
    assert report["layout"] == "cambridge" and report["image_size"] == [640, 480]
    assert report["valid_depth_fraction"] is None and report["cross_view_depth_error_cm"] is None
    np.testing.assert_allclose(report["scene_bounds"]["min"], truth["points"].min(0), atol=1e-6)
