"""Geometry conventions against independent NumPy / OpenCV computations."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import geometry


def _random_pose(rng):
    rvec = rng.normal(size=3)
    R, _ = cv2.Rodrigues(rvec)
    return R, rng.normal(size=3), rvec


def test_so3_exp_matches_opencv_rodrigues():
    rng = np.random.default_rng(0)
    for _ in range(5):
        R, _, rvec = _random_pose(rng)
        np.testing.assert_allclose(geometry.so3_exp(jnp.asarray(rvec)), R, atol=1e-5)
    np.testing.assert_allclose(geometry.so3_exp(jnp.zeros(3)), np.eye(3), atol=1e-7)


def test_projection_matches_cv2_project_points():
    rng = np.random.default_rng(1)
    R, t, rvec = _random_pose(rng)
    t = np.array([0.1, -0.2, 4.0])
    K = geometry.intrinsics(500.0, 520.0, 310.0, 245.0)
    points = rng.uniform(-1, 1, size=(20, 3))
    expected, _ = cv2.projectPoints(points, rvec, t, K, None)
    got = geometry.project(
        jnp.asarray(K), geometry.transform(jnp.asarray(R), jnp.asarray(t), points)
    )
    np.testing.assert_allclose(got, expected[:, 0], rtol=1e-5, atol=1e-3)


def test_backproject_inverts_project():
    K = jnp.asarray(geometry.intrinsics(100.0, 110.0, 40.0, 30.0))
    pixels = geometry.pixel_centers(6, 8).reshape(-1, 2)
    depth = jnp.linspace(0.5, 3.0, pixels.shape[0])
    np.testing.assert_allclose(
        geometry.project(K, geometry.backproject(K, pixels, depth)), pixels, atol=1e-4
    )


def test_pose_matrix_round_trip_and_camera_centre():
    rng = np.random.default_rng(2)
    R, t, _ = _random_pose(rng)
    T = geometry.cam_to_world_matrix(jnp.asarray(R), jnp.asarray(t))
    world_to_cam = np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    np.testing.assert_allclose(np.asarray(T), np.linalg.inv(world_to_cam), atol=1e-5)
    R2, t2 = geometry.world_to_cam_from_matrix(T)
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(t2, t, atol=1e-5)
    np.testing.assert_allclose(geometry.camera_center(R2, t2), T[:3, 3], atol=1e-5)


def test_quaternion_matches_axis_angle():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    angle = 0.7
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    expected, _ = cv2.Rodrigues(axis * angle)
    np.testing.assert_allclose(geometry.quaternion_to_rotation(jnp.asarray(q)), expected, atol=1e-6)


def test_rotation_angle_value_and_finite_gradient_at_zero():
    rng = np.random.default_rng(3)
    R_a, _, _ = _random_pose(rng)
    R_b, _, _ = _random_pose(rng)
    expected = np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1))
    np.testing.assert_allclose(
        geometry.rotation_angle(jnp.asarray(R_a), jnp.asarray(R_b)), expected, atol=1e-5
    )
    grad = jax.grad(lambda w: geometry.rotation_angle(jnp.eye(3), geometry.so3_exp(w)))(
        jnp.zeros(3)
    )
    assert np.all(np.isfinite(grad))
    grad_away = jax.grad(lambda w: geometry.rotation_angle(jnp.eye(3), geometry.so3_exp(w)))(
        jnp.array([0.2, 0.0, 0.0])
    )
    np.testing.assert_allclose(grad_away, [1.0, 0.0, 0.0], atol=1e-4)


def test_patch_pixel_order_is_row_major_inside_patch():
    centers = np.asarray(geometry.patch_pixel_centers(2, 3))
    assert centers.shape == (2, 3, 64, 2)
    # channel k = row k // 8, column k % 8 of patch (v=1, u=2): pixel (x=16 + k % 8, y=8 + k // 8)
    k = 19
    np.testing.assert_allclose(centers[1, 2, k], [16 + k % 8 + 0.5, 8 + k // 8 + 0.5])
    full = np.asarray(geometry.pixel_centers(16, 24))
    np.testing.assert_allclose(centers[1, 2].reshape(8, 8, 2), full[8:16, 16:24])


@pytest.mark.parametrize(
    "K, message",
    [
        (np.eye(2), "shape"),
        (np.diag([0.0, 1.0, 1.0]), "positive focal"),
        (np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 1.0]]), "last row"),
        (np.full((3, 3), np.nan), "non-finite"),
    ],
)
def test_validate_intrinsics_rejects_bad_matrices(K, message):
    with pytest.raises(ValueError, match=message):
        geometry.validate_intrinsics(K)


def test_optical_axis_twist_is_the_roll_under_any_swing():
    # R = swing @ twist: a twist of 15 deg about z after a 20 deg swing about x (and about an
    # axis in the x-y plane) reads 15; a pure roll reads itself; jit gives the same.
    def rodrigues(axis, degrees):
        rotation, _ = cv2.Rodrigues(np.radians(degrees) * np.asarray(axis, np.float64))
        return rotation

    roll = rodrigues([0, 0, 1], 15.0)
    for swing_axis in ([1, 0, 0], [0.6, 0.8, 0]):
        R = rodrigues(swing_axis, 20.0) @ roll
        np.testing.assert_allclose(geometry.optical_axis_twist_deg(R), 15.0, atol=1e-4)
    np.testing.assert_allclose(
        jax.jit(geometry.optical_axis_twist_deg)(jnp.asarray(rodrigues([0, 0, 1], -40.0))),
        -40.0,
        atol=1e-4,
    )
    # a swing alone has no twist
    np.testing.assert_allclose(
        geometry.optical_axis_twist_deg(rodrigues([1, 1, 0], 25.0)), 0.0, atol=1e-6
    )
