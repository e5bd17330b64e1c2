"""The differentiable pose refinement: convergence, robustness to zero-weight outliers, vmap,
and gradients against central finite differences (float64)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax import geometry
from sgl_jax.config import LossConfig
from sgl_jax.pose import refine_pose

CFG = LossConfig()
refine = jax.jit(refine_pose, static_argnums=6)


def _rodrigues(omega):
    theta = np.linalg.norm(omega)
    k = omega / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def _problem(seed, n=40):
    """Exact correspondences: world points in front of a camera, their projections."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0.0, 318.0], [0.0, 520.0, 243.0], [0.0, 0.0, 1.0]])
    R = _rodrigues(rng.normal(size=3))
    t = rng.normal(size=3)
    pix = rng.uniform([0, 0], [640, 480], size=(n, 2))
    depth = rng.uniform(1.0, 5.0, size=n)
    cam = (np.linalg.inv(K) @ np.c_[pix, np.ones(n)].T).T * depth[:, None]
    world = (R.T @ (cam - t).T).T
    R0 = _rodrigues(rng.normal(size=3) * 0.05 / np.sqrt(3)) @ R  # ~3 degrees off
    t0 = t + rng.normal(scale=0.05, size=3)
    return world, pix, K, R, t, R0, t0


def _rotation_error(R_a, R_b):
    return float(geometry.rotation_angle(jnp.asarray(R_a), jnp.asarray(R_b)))


def test_converges_to_the_true_pose_float64():
    world, pix, K, R, t, R0, t0 = _problem(0)
    with jax.enable_x64(True):
        R_hat, t_hat = refine(world, pix, np.ones(len(pix)), K, R0, t0, CFG)
        assert R_hat.dtype == jnp.float64
        assert _rotation_error(R_hat, R) < 1e-5
        assert np.max(np.abs(np.asarray(t_hat) - t)) < 1e-5
    assert _rotation_error(R0, R) > 1e-2  # the start really was off


def test_converges_in_float32_and_ignores_zero_weight_outliers():
    world, pix, K, R, t, R0, t0 = _problem(1)
    weights = np.ones(len(pix), np.float32)
    pix = pix.copy()
    pix[:8] += 80.0  # gross outliers ...
    weights[:8] = 0.0  # ... that RANSAC marked as such
    args = [np.float32(a) for a in (world, pix, weights, K, R0, t0)]
    R_hat, t_hat = refine(*args, CFG)
    assert _rotation_error(R_hat, R) < 1e-5
    assert np.max(np.abs(np.asarray(t_hat) - t)) < 1e-5
    # With every weight zero the start pose comes back unchanged.
    R_same, t_same = refine(*args[:2], np.zeros_like(weights), *args[3:], CFG)
    np.testing.assert_allclose(R_same, args[4], atol=1e-6)
    np.testing.assert_allclose(t_same, args[5], atol=1e-6)


def test_huber_limits_the_pull_of_a_weighted_outlier():
    world, pix, K, R, t, R0, t0 = _problem(2)
    pix = pix.copy()
    pix[0] += 200.0  # an outlier that kept weight 1
    ones = np.ones(len(pix))
    quadratic = dataclasses.replace(CFG, pose_huber_px=1e9)
    with jax.enable_x64(True):
        robust = refine(world, pix, ones, K, R0, t0, CFG)
        plain = refine(world, pix, ones, K, R0, t0, quadratic)
        err_robust = np.linalg.norm(np.asarray(robust[1]) - t)
        err_plain = np.linalg.norm(np.asarray(plain[1]) - t)
    assert err_robust < 0.2 * err_plain


def test_vmap_matches_single_problems():
    problems = [_problem(s, n=20) for s in (3, 4)]
    stacked = [np.stack([np.float32(p[i]) for p in problems]) for i in (0, 1, 2, 5, 6)]
    world, pix, K, R0, t0 = stacked
    weights = np.ones(pix.shape[:2], np.float32)
    batched = jax.jit(jax.vmap(lambda *a: refine_pose(*a, CFG)))(world, pix, weights, K, R0, t0)
    for i in range(2):
        single = refine(world[i], pix[i], weights[i], K[i], R0[i], t0[i], CFG)
        np.testing.assert_allclose(batched[0][i], single[0], atol=1e-5)
        np.testing.assert_allclose(batched[1][i], single[1], atol=1e-5)


def test_gradient_matches_finite_differences_float64():
    world, pix, K, R, t, R0, t0 = _problem(5, n=8)
    rng = np.random.default_rng(6)
    noisy = world + rng.normal(scale=0.01, size=world.shape)  # not an exact fit: curvature
    weights = rng.uniform(0.5, 1.0, size=len(pix))
    A, b = rng.normal(size=(3, 3)), rng.normal(size=3)

    def objective(points):
        R_hat, t_hat = refine_pose(points, pix, weights, K, R0, t0, CFG)
        return jnp.sum(A * R_hat) + jnp.dot(b, t_hat)

    with jax.enable_x64(True):
        grad = np.asarray(jax.jit(jax.grad(objective))(noisy))
        f = jax.jit(objective)
        h = 1e-6
        numeric = np.zeros_like(noisy)
        for i in range(noisy.shape[0]):
            for j in range(3):
                step = np.zeros_like(noisy)
                step[i, j] = h
                numeric[i, j] = (float(f(noisy + step)) - float(f(noisy - step))) / (2 * h)
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 1e-3
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-7)


def test_float32_gradient_is_finite_and_nonzero_at_an_exact_fit():
    world, pix, K, R, t, R0, t0 = _problem(7, n=12)
    args = [np.float32(a) for a in (pix, np.ones(len(pix)), K, R0, t0)]

    def objective(points):
        R_hat, t_hat = refine_pose(points, *args, CFG)
        return geometry.rotation_angle(jnp.float32(R), R_hat) + jnp.linalg.norm(t_hat - t)

    grad = jax.jit(jax.grad(objective))(np.float32(world))
    assert np.all(np.isfinite(grad)) and np.abs(np.asarray(grad)).max() > 0
