"""Novel training views: a moved camera's render against the geometry it must reproduce (a
colour-coded plane, a box before a wall), the frame list that adds them, and a training run
that samples them."""

import dataclasses

import numpy as np
import pytest

from sgl_jax import train
from sgl_jax.config import DataConfig
from sgl_jax.data import novel_views, open_scene, pipeline, targets
from sgl_jax.data.records import Frame, FrameList

from helpers import tiny_config

WIDTH, HEIGHT, FOCAL = 80, 60, 60.0
K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])


def _code(world_x: np.ndarray) -> np.ndarray:
    """The colour that encodes a world x coordinate (50 levels per metre)."""
    return np.round((world_x + 2.0) * 50.0)


def _plane_frame(depth_m: float = 2.0) -> Frame:
    """A camera at the origin facing a fronto-parallel plane; red encodes the world x."""
    depth = np.full((HEIGHT, WIDTH), depth_m, np.float32)
    points, _ = targets.scene_coordinates(depth, K, np.eye(4))
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[..., 0] = _code(points[..., 0])
    image[..., 1] = 128
    return Frame(image=image, K=K, cam_to_world=np.eye(4), depth=depth, name="plane")


def test_zero_shift_gives_the_frame_back():
    frame = _plane_frame()
    rendered = novel_views.render_moved_camera(frame, np.zeros(3))
    np.testing.assert_array_equal(rendered.image, frame.image)
    np.testing.assert_array_equal(rendered.depth, frame.depth)
    np.testing.assert_array_equal(rendered.cam_to_world, frame.cam_to_world)


@pytest.mark.parametrize("shift", [(0.1, 0.0, 0.0), (0.05, -0.08, 0.0), (0.0, 0.0, 0.2)])
def test_moved_camera_targets_are_the_colours_surface_points(shift):
    """Every rendered target lies on the plane and is the point whose colour the pixel shows
    (within half a pixel, 0.83 colour levels at 2 m); the new centre is R @ shift."""
    frame = _plane_frame()
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, [0.3, -0.2, 1.0]
    # the same plane in a rotated, translated world: codes of world x there
    points, _ = targets.scene_coordinates(frame.depth, K, pose)
    image = frame.image.copy()
    image[..., 0] = _code(points[..., 0])
    frame = dataclasses.replace(frame, image=image, cam_to_world=pose)

    rendered = novel_views.render_moved_camera(frame, np.array(shift))
    np.testing.assert_allclose(rendered.cam_to_world[:3, 3], pose[:3, 3] + rotation @ shift)
    np.testing.assert_allclose(rendered.cam_to_world[:3, :3], rotation)
    world, valid = targets.scene_coordinates(rendered.depth, rendered.K, rendered.cam_to_world)
    assert valid.mean() > 0.7
    plane_z = pose[2, 3] + 2.0  # the plane's world z (the optical axis is the world z)
    np.testing.assert_allclose(world[valid][:, 2], plane_z, atol=1e-4)
    levels = np.abs(_code(world[valid][:, 0]) - rendered.image[valid][:, 0].astype(float))
    assert levels.max() <= 2.0, levels.max()
    assert np.mean(levels <= 1.0) > 0.9


def test_nearer_surface_hides_the_wall_and_disocclusion_has_no_target():
    """A box 1.5 m away before a wall at 3 m, camera moved 10 cm right: the box moves 4 px
    left and the wall 2 px, so the box's new footprint is box-coloured at box depth, and the
    2 px of wall it uncovers got nothing (no target there)."""
    depth = np.full((HEIGHT, WIDTH), 3.0, np.float32)
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[...] = (0, 200, 0)
    depth[20:40, 30:50] = 1.5
    image[20:40, 30:50] = (200, 0, 0)
    frame = Frame(image=image, K=K, cam_to_world=np.eye(4), depth=depth, name="box")
    rendered = novel_views.render_moved_camera(frame, np.array([0.1, 0.0, 0.0]))
    box = rendered.depth[22:38, 27:45]  # inside the moved box, away from its edges
    np.testing.assert_allclose(box, 1.5, atol=1e-5)
    assert np.all(rendered.image[22:38, 27:45] == (200, 0, 0))
    assert np.all(rendered.depth[22:38, 46:48] == 0)  # uncovered wall: nothing landed
    kept = rendered.depth[rendered.depth > 0]
    assert np.all(np.isclose(kept, 1.5, atol=1e-5) | np.isclose(kept, 3.0, atol=1e-5))


def test_pixels_without_depth_move_with_their_blocks_mean_depth():
    """One 16x16 block, a third of it measured: the fill is the measured pixels' mean."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 4.0, (16, 16)).astype(np.float32)
    measured = rng.uniform(size=(16, 16)) < 0.3
    fill = novel_views._coarse_fill(np.where(measured, depth, 0), measured)
    np.testing.assert_allclose(fill, depth[measured].mean(), rtol=1e-5)


def test_frame_without_depth_is_refused():
    frame = dataclasses.replace(_plane_frame(), depth=None)
    with pytest.raises(ValueError, match="needs a frame with depth"):
        novel_views.render_moved_camera(frame, np.zeros(3))


def _frame_list(count: int, has_depth: bool = True) -> FrameList:
    frames = []
    for i in range(count):
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        frames.append(dataclasses.replace(_plane_frame(2.0 + i), cam_to_world=pose, name=f"f{i}"))
    return FrameList(
        [f.name for f in frames],
        np.stack([f.cam_to_world for f in frames]),
        np.stack([K] * count),
        lambda i: frames[i],
        (WIDTH, HEIGHT),
        has_depth,
    )


def test_frame_list_appends_seeded_views_with_their_poses():
    frames = _frame_list(3)
    config = DataConfig(novel_views=2, novel_view_shift_m=0.15, novel_view_share=2 / 3)
    views = novel_views.with_novel_views(frames, config, seed=7)
    assert len(views) == 9
    assert views.names[:3] == frames.names
    assert views.names[3:5] == ["f0+view0", "f0+view1"]
    shifts = novel_views.sample_shifts(3, 2, 0.15, seed=7)
    assert np.all(np.linalg.norm(shifts, axis=-1) <= 0.15)
    np.testing.assert_allclose(shifts, novel_views.sample_shifts(3, 2, 0.15, seed=7))
    assert not np.allclose(shifts, novel_views.sample_shifts(3, 2, 0.15, seed=8))
    for index in range(9):
        frame = views[index]
        np.testing.assert_allclose(frame.cam_to_world, views.cam_to_world[index])
        np.testing.assert_allclose(views.K(index), K)
    # view 1 of frame 2 is frame 2 rendered with its own shift
    expected = novel_views.render_moved_camera(frames[2], shifts[2, 1])
    np.testing.assert_array_equal(views[8].depth, expected.depth)
    assert views[8].name == "f2+view1"


def test_share_repeats_the_real_frames_in_every_epoch():
    frames = _frame_list(3)
    config = DataConfig(novel_views=1, novel_view_shift_m=0.15, novel_view_share=0.25)
    views = novel_views.with_novel_views(frames, config, seed=7)
    assert views.names == frames.names * 3 + ["f0+view0", "f1+view0", "f2+view0"]
    for index in (0, 4, 8):  # frame 0, 1 and 2 in the first, second and third repeat
        np.testing.assert_array_equal(views[index].image, frames[index % 3].image)
        np.testing.assert_allclose(views.cam_to_world[index], frames.cam_to_world[index % 3])
    shifts = novel_views.sample_shifts(3, 1, 0.15, seed=7)
    np.testing.assert_array_equal(
        views[10].depth, novel_views.render_moved_camera(frames[1], shifts[1, 0]).depth
    )
    # one epoch of the sampler: a quarter of the examples are renders
    epoch = np.concatenate([pipeline.batch_indices(len(views), 4, 0, step) for step in range(3)])
    assert np.mean(epoch >= 9) == 0.25
    assert novel_views.real_repeats(2, 0.5) == 2
    with pytest.raises(ValueError, match="0.5, 0.3333, 0.25"):
        novel_views.with_novel_views(frames, DataConfig(novel_views=1, novel_view_share=0.3), 0)
    with pytest.raises(ValueError, match="novel_view_share"):
        DataConfig(novel_view_share=1.0)


def test_no_views_or_no_depth_leaves_the_list_as_it_is():
    frames = _frame_list(2)
    assert novel_views.with_novel_views(frames, DataConfig(), seed=0) is frames
    no_depth = _frame_list(2, has_depth=False)
    assert novel_views.with_novel_views(no_depth, DataConfig(novel_views=1), seed=0) is no_depth
    with pytest.raises(ValueError, match="novel_views"):
        DataConfig(novel_views=-1)


@pytest.mark.slow
def test_training_samples_the_rendered_views(tiny_scene, tmp_path, monkeypatch):
    renders = []
    real_render = novel_views.render_moved_camera

    def counting(frame, shift, name=None):
        renders.append(name)
        return real_render(frame, shift, name)

    monkeypatch.setattr(novel_views, "render_moved_camera", counting)
    config = tiny_config(stage1_steps=4, stage2_steps=0, log_every=1)
    config = dataclasses.replace(
        config, data=dataclasses.replace(config.data, novel_views=2, novel_view_shift_m=0.1)
    )
    result = train.train(config, open_scene(str(tiny_scene / "tiny")), tmp_path, progress=False)
    assert int(result.state.step) == 4
    assert renders and all("+view" in name for name in renders)
