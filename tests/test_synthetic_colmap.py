"""The synthetic room as a depth-free COLMAP project (``make_scene(layout="colmap")``): the
text-model writer, rotation -> quaternion, and the simulated SfM points checked against the
room's geometry and the 7-Scenes-layout rendering of the same frames."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgl_jax import geometry
from sgl_jax.data import colmap, open_scene, synthetic

from helpers import write_model

TINY = synthetic.SyntheticSceneConfig(
    width=48,
    height=32,
    train_sequences=1,
    train_frames=6,
    test_sequences=1,
    test_frames=3,
    texels_per_metre=40.0,
)
SPARSE = synthetic.SparseConfig(seeds_per_frame=30, max_per_image=25, max_per_patch=1)


def test_qvec_from_rotation_inverts_quaternion_to_rotation_at_any_angle():
    rng = np.random.default_rng(0)
    rotations = list(Rotation.random(20, random_state=1).as_matrix())
    rotations += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.eye(3)]  # 180, 0
    for R in rotations + [cv2.Rodrigues(rng.normal(size=3) * 3.1)[0]]:
        q = colmap.qvec_from_rotation(R)
        reference = Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]
        reference = reference if reference[0] >= 0 else -reference
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        # q and -q are the same rotation; at w == 0 either sign is valid.
        assert min(np.abs(q - reference).max(), np.abs(q + reference).max()) < 1e-9
        np.testing.assert_allclose(geometry.quaternion_to_rotation(q), R, atol=1e-6)


def test_text_model_writer_round_trips_through_the_reader(tmp_path):
    write_model(tmp_path / "a", "bin")
    model = colmap.read_model(tmp_path / "a")
    colmap.write_text_model(tmp_path / "b", model)
    again = colmap.read_model(tmp_path / "b")
    assert colmap.find_model_files(tmp_path / "b") == ".txt"
    assert again.cameras.keys() == model.cameras.keys()
    for cid, cam in model.cameras.items():
        other = again.cameras[cid]
        assert (other.model, other.width, other.height) == (cam.model, cam.width, cam.height)
        np.testing.assert_array_equal(other.params, cam.params)
    for iid, image in model.images.items():
        other = again.images[iid]
        assert (other.name, other.camera_id) == (image.name, image.camera_id)
        for field in ("qvec", "tvec", "xys", "point3d_ids"):
            np.testing.assert_array_equal(getattr(other, field), getattr(image, field))
    for field in ("ids", "xyz", "rgb", "error", "tracks", "track_offsets"):
        np.testing.assert_array_equal(getattr(again.points, field), getattr(model.points, field))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("room")
    synthetic.make_scene(root / "depth", TINY, seed=3, progress=False)
    stats = synthetic.make_scene(
        root / "sfm", TINY, seed=3, progress=False, layout="colmap", sparse=SPARSE
    )
    exact = dataclasses.replace(SPARSE, pixel_noise_px=0.0, point_noise_m=0.0, outlier_fraction=0)
    synthetic.make_scene(
        root / "exact", TINY, seed=3, progress=False, layout="colmap", sparse=exact
    )
    return root, stats


def test_colmap_export_holds_the_same_frames_without_depth(scenes):
    root, stats = scenes
    depth, sfm = open_scene(str(root / "depth")), open_scene(str(root / "sfm"))
    assert sfm.layout == "colmap" and not sfm.split("train").has_depth
    assert not (root / "sfm" / "TrainSplit.txt").exists()
    for which in ("train", "test"):
        a, b = depth.split(which), sfm.split(which)
        assert a.names == b.names and len(b) == (6 if which == "train" else 3)
        np.testing.assert_allclose(b.cam_to_world, a.cam_to_world, atol=1e-9)
        for i in (0, len(a) - 1):
            fa, fb = a[i], b[i]
            np.testing.assert_array_equal(fb.image, fa.image)
            np.testing.assert_allclose(fb.K, fa.K)
            assert fb.depth is None
        assert sum(len(b[i].sparse_points) for i in range(len(b))) > 0
    model = colmap.read_model(root / "sfm" / "sparse" / "0")
    assert stats["points"] == len(model.points.ids)
    assert stats["observations"] == len(model.points.tracks)


def test_sfm_points_obey_the_stated_density_tracks_and_error(scenes):
    root, _ = scenes
    model = colmap.read_model(root / "sfm" / "sparse" / "0")
    camera = model.cameras[1]
    K, dist = colmap.camera_intrinsics(camera)
    assert not np.any(dist)
    lengths = np.diff(model.points.track_offsets)
    assert lengths.min() >= 2  # every point is seen twice or more
    error_sum = np.zeros(len(model.points.ids))
    for image in model.images.values():
        assert len(image.xys) <= SPARSE.max_per_image
        patches = [tuple(c) for c in np.floor(image.xys / 8).astype(int)]
        assert len(set(patches)) == len(patches)  # max_per_patch = 1
        rows = model.point_rows(image.point3d_ids)
        R = Rotation.from_quat(image.qvec[[1, 2, 3, 0]]).as_matrix()  # float64, by SciPy
        rvec, _ = cv2.Rodrigues(R)
        projected, _ = cv2.projectPoints(model.points.xyz[rows], rvec, image.tvec, K, None)
        np.add.at(error_sum, rows, np.linalg.norm(projected[:, 0] - image.xys, axis=1))
    # COLMAP's ERROR: the mean reprojection error of the point at its observations.
    np.testing.assert_allclose(model.points.error, error_sum / lengths, rtol=1e-6, atol=1e-9)
    # Most points are good (0.5 px observation noise, 1 cm point noise).
    assert np.median(model.points.error) < 1.5


def test_noise_free_points_lie_on_the_room_and_project_onto_their_observations(scenes):
    root, _ = scenes
    model = colmap.read_model(root / "exact" / "sparse" / "0")
    room = synthetic.build_room(TINY, seed=3)
    planes = [(axis, value) for axis in range(3) for value in (0.0, room.size[axis])]
    planes += [(axis, b[side, axis]) for b in room.boxes for side in (0, 1) for axis in range(3)]
    on_face = np.zeros(len(model.points.xyz), bool)
    for axis, value in planes:
        on_face |= np.abs(model.points.xyz[:, axis] - value) < 1e-4
    assert on_face.all()
    frames = open_scene(str(root / "exact")).split("train")
    for i in range(len(frames)):
        frame = frames[i]
        pose = frame.cam_to_world
        cam = (frame.sparse_points - pose[:3, 3]) @ pose[:3, :3]
        pixels = cam @ frame.K.T
        np.testing.assert_allclose(frame.sparse_pixels, pixels[:, :2] / pixels[:, 2:], atol=1e-3)
