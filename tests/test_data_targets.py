"""Patch targets (channel order, jit/vmap) and augmentation (exact reprojection, warps)."""

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import geometry
from sgl_jax.config import DataConfig
from sgl_jax.data import (
    augment,
    augment_frame,
    mean_scene_coordinate,
    open_scene,
    patch_targets,
    scene_coordinates,
)
from sgl_jax.data.augment import jitter_colors, sample_warp, warp_image

from helpers import write_seven_scenes


def _scene(seed=0, size=(48, 32)):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(1.0, 3.0, size=(size[1], size[0])).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    K = geometry.intrinsics(40.0, 44.0, 23.0, 17.0)
    R, _ = cv2.Rodrigues(rng.normal(size=3) * 0.5)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, rng.normal(size=3)
    return depth, K, pose


def _reprojection(coords, valid, K, cam_to_world):
    """(projected [M, 2], pixel centres [M, 2]) of valid targets, via geometry.project."""
    R, t = geometry.world_to_cam_from_matrix(jnp.asarray(cam_to_world, jnp.float32))
    projected = geometry.project(jnp.asarray(K, jnp.float32), geometry.transform(R, t, coords))
    h, w = coords.shape[:2]
    centres = geometry.patch_pixel_centers(h, w)
    return np.asarray(projected)[valid], np.asarray(centres)[valid]


def test_patch_targets_channel_order_and_depth():
    depth, K, pose = _scene()
    coords, valid = patch_targets(depth, K, pose)
    assert coords.shape == (4, 6, 64, 3) and coords.dtype == np.float32
    assert valid.shape == (4, 6, 64) and valid.dtype == bool
    projected, centres = _reprojection(coords, valid, K, pose)
    np.testing.assert_allclose(projected, centres, atol=1e-3)
    # channel k of cell (v, u) is pixel (row 8v + k // 8, col 8u + k % 8)
    v, u, k = 2, 3, 8 * 5 + 6
    assert valid[v, u, k] == (depth[8 * v + 5, 8 * u + 6] > 0)
    camera = (coords[v, u, k] - pose[:3, 3]) @ pose[:3, :3]
    np.testing.assert_allclose(camera[2], depth[8 * v + 5, 8 * u + 6], rtol=1e-5)
    assert np.all(coords[~valid] == 0)


def test_patch_targets_crops_partial_patches_and_matches_cv2_unprojection():
    depth, K, pose = _scene(size=(50, 37))
    coords, valid = patch_targets(depth, K, pose)
    assert coords.shape[:2] == (4, 6)
    points, mask = scene_coordinates(depth, K, pose)
    ys, xs = np.nonzero(mask)
    pixels = np.stack([xs, ys], 1).astype(np.float64) + 0.5
    rays = cv2.undistortPoints(pixels[:, None], K, None)[:, 0]
    camera = np.concatenate([rays, np.ones((len(rays), 1))], 1) * depth[ys, xs, None]
    np.testing.assert_allclose(points[mask], camera @ pose[:3, :3].T + pose[:3, 3], atol=2e-5)


def test_scene_coordinates_with_skew_match_a_float64_inverse_on_host_and_under_jit():
    """K^-1 is written out elementwise (skew included); against K^-1 p solved in float64."""
    depth, K, pose = _scene(seed=3)
    K = K.copy()
    K[0, 1] = 3.5  # geometry.validate_intrinsics allows skew; augmentation does not
    ys, xs = np.nonzero(depth > 0)
    pixels = np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))])
    camera = np.linalg.solve(K, pixels).T * depth[ys, xs, None].astype(np.float64)
    expected = camera @ pose[:3, :3].T + pose[:3, 3]
    traced = jax.jit(scene_coordinates)(
        jnp.asarray(depth), jnp.asarray(K, jnp.float32), jnp.asarray(pose, jnp.float32)
    )
    for points, mask in (scene_coordinates(depth, K, pose), traced):
        np.testing.assert_array_equal(np.asarray(mask), depth > 0)
        np.testing.assert_allclose(np.asarray(points)[ys, xs], expected, atol=2e-5)


def test_patch_targets_jit_and_vmap_match_numpy():
    scenes = [_scene(seed) for seed in range(3)]
    depth = jnp.asarray(np.stack([s[0] for s in scenes]))
    K = jnp.asarray(np.stack([s[1] for s in scenes]), jnp.float32)
    pose = jnp.asarray(np.stack([s[2] for s in scenes]), jnp.float32)
    coords, valid = jax.jit(jax.vmap(patch_targets))(depth, K, pose)
    for i, (d, k, p) in enumerate(scenes):
        expected_coords, expected_valid = patch_targets(d, k, p)
        np.testing.assert_array_equal(np.asarray(valid[i]), expected_valid)
        np.testing.assert_allclose(np.asarray(coords[i]), expected_coords, atol=1e-4)


@pytest.mark.parametrize("tilt_deg", [0.0, 15.0])
@pytest.mark.parametrize("seed", range(6))
def test_augmented_targets_reproject_exactly(seed, tilt_deg):
    depth, K, pose = _scene(seed, size=(64, 48))
    image = np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    config = DataConfig(image_height=40, image_width=56, aug_tilt_deg=tilt_deg)
    rng = np.random.default_rng(seed)
    out_image, out_depth, K_aug, pose_aug = augment_frame(
        image, depth, K, pose, (56, 40), config, rng
    )
    assert out_image.shape == (40, 56, 3) and out_depth.shape == (40, 56)
    assert not np.allclose(K_aug, K) and not np.allclose(pose_aug, pose)
    np.testing.assert_allclose(pose_aug[:3, 3], pose[:3, 3])  # same camera centre
    coords, valid = patch_targets(out_depth, K_aug, pose_aug)
    assert valid.sum() > 100
    projected, centres = _reprojection(coords, valid, K_aug, pose_aug)
    np.testing.assert_allclose(projected, centres, atol=1e-3)


@pytest.mark.parametrize("tilt_deg", [0.0, 15.0])
def test_augmented_targets_stay_on_the_original_surface(tilt_deg):
    """Targets after augmentation lie on the source depth's surface: their projection into
    the original camera lands on a source pixel whose depth matches (with a pan or tilt the
    new z-depth differs from the source's, so this checks its rescaling too)."""
    depth, K, pose = _scene(0, size=(64, 48))
    depth = np.full_like(depth, 2.0)
    depth[:, 32:] = 2.6
    image = np.zeros((48, 64, 3), np.uint8)
    config = DataConfig(aug_tilt_deg=tilt_deg)
    _, out_depth, K_aug, pose_aug = augment_frame(
        image, depth, K, pose, (64, 48), config, np.random.default_rng(3)
    )
    if tilt_deg:
        assert not np.allclose(out_depth[out_depth > 0], np.round(out_depth[out_depth > 0], 1))
    coords, valid = patch_targets(out_depth, K_aug, pose_aug)
    camera = (coords[valid] - pose[:3, 3]) @ pose[:3, :3]
    pixels = camera @ K.T
    cols = np.floor(pixels[:, 0] / pixels[:, 2]).astype(int)
    rows = np.floor(pixels[:, 1] / pixels[:, 2]).astype(int)
    inside = (cols >= 0) & (cols < 64) & (rows >= 0) & (rows < 48)
    assert inside.mean() > 0.99
    near_edge = np.abs(cols - 32) <= 1
    np.testing.assert_allclose(
        camera[inside & ~near_edge, 2], depth[rows, cols][inside & ~near_edge], rtol=1e-4
    )


@pytest.mark.parametrize("tilt_deg", [0.0, 15.0])
def test_image_warp_matches_inverse_mapping_with_remap(tilt_deg):
    rng = np.random.default_rng(1)
    image = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (0, 0), 2)
    K = geometry.intrinsics(50.0, 50.0, 32.0, 24.0)
    config = DataConfig(aug_scale_min=1.2, aug_tilt_deg=tilt_deg)
    warp = sample_warp(rng, K, np.eye(4), (64, 48), (64, 48), config)
    assert warp.is_affine == (tilt_deg == 0)
    warped = warp_image(image, warp).astype(np.float32)
    # independent inverse map in continuous coordinates: the source ray of each output pixel
    # centre, K R^T K'^-1 p', projected
    ys, xs = np.mgrid[0:48, 0:64] + 0.5
    rays = (
        warp.rotation.T
        @ np.linalg.inv(warp.K)
        @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    )
    source = K @ rays
    source = source / source[2]
    map_x = (source[0] - 0.5).reshape(48, 64).astype(np.float32)
    map_y = (source[1] - 0.5).reshape(48, 64).astype(np.float32)
    expected = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR).astype(np.float32)
    inside = (map_x > 1) & (map_x < 62) & (map_y > 1) & (map_y < 46)
    assert inside.mean() > 0.5
    assert np.abs(warped - expected)[inside].max() <= 2.0


@pytest.mark.parametrize(
    "config",
    [
        DataConfig(image_width=64, image_height=48, crop_width=24, crop_height=16),
        DataConfig(image_width=32, image_height=24, crop_width=16, crop_height=16),  # blurred
        DataConfig(aug_scale_min=0.7, aug_scale_max=1.4, aug_rotation_deg=30.0, aug_tilt_deg=15.0),
    ],
    ids=["crop", "shrunk-crop", "scale-roll-tilt"],
)
@pytest.mark.parametrize("seed", range(3))
def test_windowed_augmentation_equals_the_whole_frames(config, seed):
    """augment_frame jitters, blurs and warps only the source window its output reads; the
    result equals jittering and warping the whole frame (the pipeline before the window)."""
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (0, 0), 1.5)
    depth, K, pose = _scene(seed, size=(64, 48))
    config = dataclasses.replace(config, aug_brightness=0.3, aug_contrast=0.3)
    out_size = augment.output_size(config)
    fast = augment_frame(image, depth, K, pose, out_size, config, np.random.default_rng(seed))
    draw = np.random.default_rng(seed)
    crop = augment.crop_size(config) or out_size
    warp = sample_warp(draw, K, pose, (64, 48), crop, config, fill_size=out_size)
    jittered = jitter_colors(image, draw, config)
    window = augment.source_window(warp, (64, 48))
    if out_size == (64, 48) and config.crop_width:  # a crop of the unscaled frame
        assert (window[2] - window[0]) * (window[3] - window[1]) < 0.5 * 64 * 48
    assert np.abs(fast[0].astype(int) - warp_image(jittered, warp)).max() <= 1
    np.testing.assert_array_equal(fast[1], augment.warp_depth(depth, warp))
    np.testing.assert_allclose(fast[2], warp.K)
    np.testing.assert_allclose(fast[3], warp.cam_to_world)


def test_no_augmentation_is_identity_at_native_size():
    depth, K, pose = _scene(0, size=(64, 48))
    image = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    out = augment_frame(image, depth, K, pose, (64, 48), DataConfig(), rng=None)
    np.testing.assert_array_equal(out[0], image)
    np.testing.assert_array_equal(out[1], depth)
    np.testing.assert_allclose(out[2], K)
    np.testing.assert_allclose(out[3], pose)


def test_resize_without_augmentation_halves_focal_and_centre():
    depth, K, pose = _scene(0, size=(64, 48))
    image = np.zeros((48, 64, 3), np.uint8)
    _, out_depth, K_half, _ = augment_frame(image, depth, K, pose, (32, 24), DataConfig(), None)
    assert out_depth.shape == (24, 32)
    np.testing.assert_allclose(K_half[:2], 0.5 * K[:2], atol=1e-9)


def test_colour_jitter_bounds():
    image = np.random.default_rng(0).integers(30, 220, (16, 16, 3), dtype=np.uint8)
    config = DataConfig(aug_brightness=0.2, aug_contrast=0.0, aug_saturation=0.0)
    jittered = jitter_colors(image, np.random.default_rng(1), config).astype(np.float32)
    ratio = jittered.mean() / image.mean()
    assert 0.8 <= ratio <= 1.2 and abs(ratio - 1) > 1e-3
    only_saturation = DataConfig(aug_brightness=0.0, aug_contrast=0.0, aug_saturation=0.5)
    out = jitter_colors(image, np.random.default_rng(2), only_saturation).astype(np.float32)
    luma = np.array([0.299, 0.587, 0.114], np.float32)
    before, after = image.astype(np.float32) @ luma, out @ luma
    assert np.abs(after - before).mean() <= 0.5  # saturation keeps the luminance (up to clipping)
    chroma = np.linalg.norm(out - after[..., None]) / np.linalg.norm(image - before[..., None])
    assert 0.5 <= chroma <= 1.5 and abs(chroma - 1) > 1e-2


def test_mean_scene_coordinate_matches_all_valid_points(tmp_path):
    write_seven_scenes(tmp_path / "room", size=(32, 24), frames=2)
    frames = open_scene("room", tmp_path).split("train")
    points = []
    for i in range(len(frames)):
        frame = frames[i]
        camera_rays = cv2.undistortPoints(
            (np.stack(np.nonzero(frame.depth > 0)[::-1], 1) + 0.5)[:, None].astype(np.float64),
            frame.K,
            None,
        )[:, 0]
        z = frame.depth[frame.depth > 0][:, None]
        camera = np.concatenate([camera_rays * z, z], 1)
        points.append(camera @ frame.cam_to_world[:3, :3].T + frame.cam_to_world[:3, 3])
    expected = np.concatenate(points).mean(axis=0)
    np.testing.assert_allclose(mean_scene_coordinate(frames), expected, atol=1e-5)


def test_warp_pixels_follow_a_tilted_warp():
    """SfM observations move with the image: warp_pixels (from the two poses) equals OpenCV's
    perspectiveTransform with the warp's homography."""
    rng = np.random.default_rng(5)
    K = geometry.intrinsics(50.0, 52.0, 31.0, 25.0)
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.2, 1.0]
    warp = sample_warp(rng, K, pose, (64, 48), (56, 40), DataConfig(aug_tilt_deg=20.0))
    pixels = rng.uniform([0, 0], [64, 48], (50, 2))
    moved = augment.warp_pixels(pixels, K, pose, warp.K, warp.cam_to_world)
    expected = cv2.perspectiveTransform(pixels[None], warp.homography)[0]
    np.testing.assert_allclose(moved, expected, atol=1e-3)


def test_a_crop_that_misses_the_frame_is_an_empty_example():
    """A crop drawn near a corner of the scaled frame and rolled about the frame's centre can
    land wholly outside it (80x64 crops of 640x480 frames, DSAC*'s scale and roll): it comes
    back as zero pixels and no valid depth, with the drawn camera, instead of an OpenCV error."""
    config = DataConfig(image_width=640, image_height=480, crop_width=80, crop_height=64)
    K = geometry.intrinsics(525.0, 525.0, 320.0, 240.0)
    rng = np.random.default_rng(0)
    image = rng.integers(1, 256, (480, 640, 3), dtype=np.uint8)
    depth = np.full((480, 640), 2.0, np.float32)

    def misses(seed):
        warp = sample_warp(
            np.random.default_rng(seed), K, np.eye(4), (640, 480), (80, 64), config, (640, 480)
        )
        x0, y0, x1, y1 = augment.source_window(warp, (640, 480))
        return x1 <= x0 or y1 <= y0

    seed = next(s for s in range(2000) if misses(s))
    out_image, out_depth, out_K, out_pose = augment_frame(
        image, depth, K, np.eye(4), (640, 480), config, np.random.default_rng(seed)
    )
    assert out_image.shape == (64, 80, 3) and out_image.dtype == np.uint8
    assert out_depth.shape == (64, 80) and out_depth.dtype == np.float32
    assert not out_image.any() and not out_depth.any()
    warp = sample_warp(
        np.random.default_rng(seed), K, np.eye(4), (640, 480), (80, 64), config, (640, 480)
    )
    np.testing.assert_allclose(out_K, warp.K)
    np.testing.assert_allclose(out_pose, warp.cam_to_world)
