"""Batch pipeline: the contract's keys/shapes, (seed, step) purity, resume, bad frames."""

import dataclasses

import jax
import numpy as np
import pytest

from sgl_jax.config import DataConfig
from sgl_jax.data import (
    BatchIterator,
    DataError,
    augment,
    batch_indices,
    drop_bad_frames,
    make_batch,
    open_scene,
    pipeline,
)
from sgl_jax.data.records import Frame, FrameList
from sgl_jax.data.targets import batch_targets, patch_targets

from helpers import write_seven_scenes

CONFIG = DataConfig(image_height=24, image_width=32, prefetch=2, loader_threads=2)


@pytest.fixture
def frames(tmp_path):
    write_seven_scenes(tmp_path / "room", size=(32, 24), train=(1, 2, 3), test=(4,), frames=3)
    return open_scene("room", tmp_path).split("train")


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_batch_has_contract_keys_shapes_and_dtypes(frames):
    batch = make_batch(frames, CONFIG, batch_size=3, seed=0, step=0)
    expected = {
        "image": ((3, 24, 32, 3), np.uint8),
        "K": ((3, 3, 3), np.float32),
        "cam_to_world": ((3, 4, 4), np.float32),
        "depth": ((3, 24, 32), np.float32),
        "has_depth": ((3,), np.bool_),
        "index": ((3,), np.int32),
    }
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == expected
    assert batch["has_depth"].all() and (batch["depth"] > 0).any()


def test_jitted_batch_targets_match_the_host_targets_of_each_example(frames):
    """The steps back-project the batch's depth (``batch_targets``, jitted, any leading axes);
    that equals the host's ``patch_targets`` of each example, to float32 rounding."""
    batch = make_batch(frames, CONFIG, batch_size=3, seed=0, step=0)
    stacked = {k: np.stack([batch[k]] * 2) for k in ("depth", "K", "cam_to_world")}  # [2, B]
    out = jax.jit(batch_targets)(stacked)
    assert out["coords"].shape == (2, 3, 3, 4, 64, 3) and out["valid"].shape == (2, 3, 3, 4, 64)
    for slot in range(3):
        host = patch_targets(batch["depth"][slot], batch["K"][slot], batch["cam_to_world"][slot])
        for lead in range(2):
            np.testing.assert_array_equal(out["valid"][lead, slot], host[1])
            np.testing.assert_allclose(out["coords"][lead, slot], host[0], atol=1e-5)
    assert out["valid"].any()


def test_indices_are_a_permutation_per_epoch_and_pure():
    seen = np.concatenate([batch_indices(10, 5, seed=3, step=s) for s in range(2)])
    np.testing.assert_array_equal(np.sort(seen), np.arange(10))
    np.testing.assert_array_equal(batch_indices(10, 4, 3, 7), batch_indices(10, 4, 3, 7))
    assert not np.array_equal(
        np.concatenate([batch_indices(10, 5, 3, s) for s in range(2)]),
        np.concatenate([batch_indices(10, 5, 4, s) for s in range(2)]),
    )
    # a batch straddling an epoch boundary: end of epoch 0, start of epoch 1
    straddle = batch_indices(10, 4, seed=3, step=2)
    np.testing.assert_array_equal(straddle[:2], batch_indices(10, 10, 3, 0)[8:])
    np.testing.assert_array_equal(batch_indices(5, 3, 0, 1, shuffle=False), [3, 4, 0])


def test_resumed_iterator_matches_unbroken_run(frames):
    with BatchIterator(frames, CONFIG, batch_size=2, seed=7) as unbroken:
        reference = [next(unbroken) for _ in range(5)]
        assert unbroken.step == 5
    with BatchIterator(frames, CONFIG, batch_size=2, seed=7, start_step=3) as resumed:
        for step in (3, 4):
            _assert_same(next(resumed), reference[step])
    _assert_same(make_batch(frames, CONFIG, 2, 7, 4), reference[4])
    other_seed = make_batch(frames, CONFIG, 2, 8, 4)
    assert not np.array_equal(other_seed["image"], reference[4]["image"])


def test_without_augmentation_batches_are_the_frames(frames):
    batch = make_batch(frames, CONFIG, batch_size=2, seed=0, step=1, augment=False)
    for slot, index in enumerate(batch["index"]):
        frame = frames[int(index)]
        np.testing.assert_array_equal(batch["image"][slot], frame.image)
        np.testing.assert_allclose(batch["K"][slot], frame.K)
        np.testing.assert_allclose(batch["cam_to_world"][slot], frame.cam_to_world, atol=1e-6)


def test_network_frame_is_the_unaugmented_training_example_at_the_training_size(tmp_path):
    write_seven_scenes(tmp_path / "big", size=(64, 48), train=(1,), test=(2,), frames=1)
    frame = open_scene("big", tmp_path).split("train")[0]
    half = CONFIG  # 32x24: half the files' size
    assert (
        pipeline.network_frame(frame, dataclasses.replace(CONFIG, image_height=48, image_width=64))
        is frame
    )
    sparse = dataclasses.replace(
        frame,
        sparse_pixels=np.array([[4.0, 2.0], [63.5, 47.5], [16.0, 12.0]], np.float32),
        sparse_points=np.arange(9.0).reshape(3, 3),
    )
    small = pipeline.network_frame(sparse, half)
    assert small.image.shape == (24, 32, 3) and small.depth.shape == (24, 32)
    # Continuous pixel coordinates (corner at 0) scale with the image: K' = diag(.5, .5, 1) K.
    np.testing.assert_allclose(small.K, np.diag([0.5, 0.5, 1.0]) @ frame.K, atol=1e-9)
    np.testing.assert_allclose(small.cam_to_world, frame.cam_to_world)
    np.testing.assert_allclose(small.sparse_pixels, 0.5 * sparse.sparse_pixels, atol=1e-5)
    np.testing.assert_array_equal(small.sparse_points, sparse.sparse_points)
    # The same pixels as the training loader's un-augmented example of the frame.
    example = pipeline.frame_example(frame, half, rng=None)
    np.testing.assert_array_equal(small.image, example["image"])
    np.testing.assert_allclose(small.K, example["K"], atol=1e-5)
    # Downsampling averages: the half-size image's mean stays the frame's.
    assert abs(small.image.mean() - frame.image.mean()) < 2.0


def test_bad_frame_raises_or_is_skipped(tmp_path):
    write_seven_scenes(tmp_path / "room", size=(32, 24), train=(1,), test=(2,), frames=3)
    path = tmp_path / "room/seq-01/frame-000001.color.png"
    path.write_bytes(path.read_bytes()[:-20])
    frames = open_scene("room", tmp_path).split("train")
    config = DataConfig(image_height=24, image_width=32)
    steps = [s for s in range(6) if 1 in batch_indices(3, 1, 0, s, shuffle=False)]
    with pytest.raises(DataError, match="truncated PNG"):
        make_batch(frames, config, 1, 0, steps[0], shuffle=False)
    with BatchIterator(frames, config, 1, seed=0, start_step=steps[0], shuffle=False) as it:
        with pytest.raises(DataError, match=str(path)):
            next(it)
    skip = DataConfig(image_height=24, image_width=32, skip_bad_frames=True)
    batch = make_batch(frames, skip, 1, 0, steps[0], shuffle=False)
    assert batch["index"].tolist() == [2]  # the next loadable frame, logged


def test_cached_frames_load_each_frame_once_within_the_budget():
    image = np.zeros((16, 24, 3), np.uint8)
    loads = []

    def load(index: int) -> Frame:
        loads.append(index)
        return Frame(image + index, np.eye(3), np.eye(4), None, f"f{index}")

    frames = FrameList(
        [f"f{i}" for i in range(4)],
        np.tile(np.eye(4), (4, 1, 1)),
        np.tile(np.eye(3), (4, 1, 1)),
        load,
        (24, 16),
        False,
    )
    cached = pipeline.CachedFrames(frames, max_bytes=2 * image.nbytes)  # room for two frames
    for index in [0, 1, 2, 0, 1, 2, -1]:
        assert cached[index].image[0, 0, 0] == index % 4
    assert loads == [0, 1, 2, 2, 3]  # 0 and 1 are kept; 2 and 3 no longer fit
    assert len(cached) == 4 and cached.names == frames.names and cached.image_size == (24, 16)
    with pytest.raises(IndexError):
        cached[4]


def test_drop_bad_frames_leaves_out_exactly_the_unloadable_ones(frames, caplog):
    bad = {2, 5}

    def load(index: int) -> Frame:
        if index in bad:
            raise DataError(f"/data/{frames.names[index]}.color.png", "truncated PNG")
        return frames[index]

    Ks = np.stack([frames.K(i) for i in range(len(frames))])
    broken = FrameList(
        frames.names, frames.cam_to_world, Ks, load, frames.image_size, frames.has_depth
    )
    assert drop_bad_frames(broken, CONFIG) is broken  # without the option nothing is read
    skip = dataclasses.replace(CONFIG, skip_bad_frames=True)
    kept = drop_bad_frames(broken, skip, progress=False)
    good = [i for i in range(len(frames)) if i not in bad]
    assert kept.names == [frames.names[i] for i in good]
    np.testing.assert_array_equal(kept.cam_to_world, frames.cam_to_world[good])
    for position, index in enumerate(good):
        np.testing.assert_array_equal(kept.K(position), frames.K(index))
        np.testing.assert_array_equal(kept[position].image, frames[index].image)
    logged = caplog.text
    assert all(frames.names[i] in logged for i in bad)
    assert f"left out 2 bad frame(s) of {len(frames)}" in logged


def _bilinear(image: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """image [H, W, C] sampled at index coordinates (xs, ys), all inside the image."""
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    x1, y1 = np.minimum(x0 + 1, image.shape[1] - 1), np.minimum(y0 + 1, image.shape[0] - 1)
    fx, fy = (xs - x0)[..., None], (ys - y0)[..., None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def test_training_crops_are_random_windows_of_the_frame(frames):
    config = dataclasses.replace(
        CONFIG,
        crop_width=16,
        crop_height=16,
        aug_scale_min=1.0,
        aug_scale_max=1.0,
        aug_rotation_deg=0.0,
        aug_brightness=0.0,
        aug_contrast=0.0,
        aug_saturation=0.0,
    )
    batch = make_batch(frames, config, batch_size=6, seed=0, step=0)
    assert batch["image"].shape == (6, 16, 16, 3) and batch["depth"].shape == (6, 16, 16)
    offsets = []
    for slot, index in enumerate(batch["index"]):
        coords, valid = patch_targets(
            batch["depth"][slot], batch["K"][slot], batch["cam_to_world"][slot]
        )
        frame = frames[int(index)]
        # crop pixel + offset = frame pixel (same focal, same pose: a pure window)
        offset = frame.K[:2, 2] - batch["K"][slot][:2, 2]
        assert 0.0 <= offset[0] <= 16.0 and 0.0 <= offset[1] <= 8.0
        np.testing.assert_allclose(batch["K"][slot][[0, 1], [0, 1]], frame.K[[0, 1], [0, 1]])
        ys, xs = np.mgrid[0:16, 0:16].astype(np.float64)
        expected = _bilinear(frame.image.astype(np.float64), xs + offset[0], ys + offset[1])
        np.testing.assert_allclose(batch["image"][slot], expected, atol=1.01)
        # every target seen from the whole frame lands on its crop pixel's centre + offset
        points = coords[valid]
        world_to_camera = np.linalg.inv(frame.cam_to_world)
        camera = points @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        pixels = camera @ frame.K.T
        pixels = pixels[:, :2] / pixels[:, 2:]
        cells = np.argwhere(valid)  # (row, col, channel)
        centres = np.stack(
            [cells[:, 1] * 8 + cells[:, 2] % 8 + 0.5, cells[:, 0] * 8 + cells[:, 2] // 8 + 0.5], 1
        )
        np.testing.assert_allclose(pixels, centres + offset, atol=1e-3)
        offsets.append(offset)
    assert len({tuple(np.round(o, 3)) for o in offsets}) == len(offsets)
    whole = make_batch(frames, config, batch_size=2, seed=0, step=0, augment=False)
    assert whole["image"].shape == (2, 24, 32, 3)


@pytest.mark.parametrize("crop", [(8, 0), (40, 16), (4, 4)])
def test_bad_crop_sizes_are_refused(frames, crop):
    config = dataclasses.replace(CONFIG, crop_width=crop[0], crop_height=crop[1])
    with pytest.raises(ValueError, match="crop"):
        make_batch(frames, config, batch_size=1, seed=0, step=0)


def test_negative_crop_sizes_are_refused_at_once():
    with pytest.raises(ValueError, match="crop"):
        dataclasses.replace(CONFIG, crop_width=-8, crop_height=8)


def _erased_box(changed):
    """(y0, y1, x0, x1) of the mask's bounding box, asserting the mask is not empty and fills it."""
    ys, xs = np.nonzero(changed)
    assert len(ys), "no pixel changed"
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    assert changed[y0:y1, x0:x1].all() and changed.sum() == (y1 - y0) * (x1 - x0)
    return y0, y1, x0, x1


def test_cutout_is_the_same_example_with_one_mean_coloured_box_without_depth(frames):
    """The cutout's draws come after every other draw, so the example is the cutout-free one
    (same seed) except for one box of the image's mean colour whose depth is 0."""
    config = dataclasses.replace(CONFIG, aug_cutout_size=(0.25, 0.5))
    for step in range(6):
        plain = make_batch(frames, config, batch_size=3, seed=0, step=step)
        cut = make_batch(
            frames, dataclasses.replace(config, aug_cutout=1.0), batch_size=3, seed=0, step=step
        )
        for key in ("K", "cam_to_world", "index", "has_depth"):
            np.testing.assert_array_equal(plain[key], cut[key])
        for slot in range(3):
            image, depth = plain["image"][slot], plain["depth"][slot]
            changed = np.any(image != cut["image"][slot], axis=-1) | (depth != cut["depth"][slot])
            y0, y1, x0, x1 = _erased_box(changed)  # every example gets its box at aug_cutout=1
            mean = np.round(image.reshape(-1, 3).astype(np.float64).mean(axis=0))
            assert np.all(cut["image"][slot][changed] == mean)
            assert np.all(cut["depth"][slot][changed] == 0.0)
            assert 0.25 * 24 - 1 <= y1 - y0 <= 0.5 * 24 + 1
            assert 0.25 * 32 - 1 <= x1 - x0 <= 0.5 * 32 + 1


def test_cutout_probability_and_off_draws_nothing():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.uniform(1.0, 2.0, (24, 32)).astype(np.float32)
    off = DataConfig()
    draw = np.random.default_rng(5)
    out = augment.cutout(image, depth, draw, off)
    assert out[0] is image and out[1] is depth
    assert draw.uniform() == np.random.default_rng(5).uniform()  # nothing was drawn
    half = DataConfig(aug_cutout=0.5)
    hits = [
        bool(np.any(augment.cutout(image, depth, np.random.default_rng(s), half)[1] == 0))
        for s in range(400)
    ]
    assert 0.42 < np.mean(hits) < 0.58


@pytest.mark.parametrize(
    "fields", [{"aug_cutout": 1.5}, {"aug_cutout": -0.1}, {"aug_cutout_size": (0.5, 0.25)}]
)
def test_bad_cutout_settings_are_refused(fields):
    with pytest.raises(ValueError, match="aug_cutout"):
        DataConfig(**fields)
