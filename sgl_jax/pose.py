"""The differentiable pose of stage 2: a fixed number of damped Gauss-Newton steps on the
confidence-weighted, Huber-robust reprojection error, written in JAX so that the refined
world-to-camera pose (R, t) is a differentiable function of the predicted scene coordinates.

OpenCV RANSAC (``sgl_jax.pnp``, on the host) supplies the start pose and the inlier set; both
are constants here. The steps are unrolled (``lax.fori_loop`` with a static trip count, i.e. a
scan), so reverse-mode gradients flow through every step. Interpretation notes:
``docs/DESIGN.md``.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from sgl_jax import geometry
from sgl_jax.config import LossConfig

Array = jax.Array
DEFAULT_CONFIG = LossConfig()


def reprojection_residuals(R: Array, t: Array, points3d: Array, pixels: Array, K: Array) -> Array:
    """Residuals ``[N, 2]`` (px) ``pi(K (R X + t)) - p`` of world points ``[N, 3]``."""
    return geometry.project(K, geometry.transform(R, t, points3d)) - pixels


def _gauss_newton_step(R, t, points3d, pixels, weights, K, huber_px, damping):
    def residuals_at(delta):
        # Left-multiplied rotation increment and additive translation (the update below).
        return reprojection_residuals(
            geometry.so3_exp(delta[:3]) @ R, t + delta[3:], points3d, pixels, K
        )

    zero = jnp.zeros(6, points3d.dtype)
    residuals = residuals_at(zero)
    # Jacobian by forward-mode autodiff at delta = 0: no hand-derived projection derivatives,
    # and it follows geometry.project exactly (full K, depth clamp).
    jac = jax.jacfwd(residuals_at)(zero)  # [N, 2, 6]
    err = jnp.sqrt(jnp.sum(residuals * residuals, axis=-1) + 1e-12)
    # IRLS weights of the Huber loss on the per-point error norm.
    w = weights * jnp.where(err <= huber_px, 1.0, huber_px / err)
    hessian = jnp.einsum("n,nki,nkj->ij", w, jac, jac)
    gradient = jnp.einsum("n,nki,nk->i", w, jac, residuals)
    # Marquardt damping (scale-free across rotation and translation) plus a floor that keeps
    # the system solvable when every weight is zero (then the step is zero).
    damped = hessian + damping * jnp.diag(jnp.diag(hessian)) + 1e-9 * jnp.eye(6, dtype=w.dtype)
    delta = -jnp.linalg.solve(damped, gradient)
    return geometry.so3_exp(delta[:3]) @ R, t + delta[3:]


def refine_pose(
    points3d: Array,
    pixels: Array,
    weights: Array,
    K: Array,
    R0: Array,
    t0: Array,
    config: LossConfig = DEFAULT_CONFIG,
) -> tuple[Array, Array]:
    """World-to-camera pose ``(R [3, 3], t [3])`` refined from ``(R0, t0)``.

    Runs ``config.pose_refine_steps`` damped Gauss-Newton (LM with fixed damping
    ``config.pose_damping``) steps minimising ``sum_n weights_n * huber(|r_n|)`` with
    ``r_n = pi(K (R X_n + t)) - p_n`` (Huber threshold ``config.pose_huber_px``), updating
    ``R <- so3_exp(omega) R`` and ``t <- t + dt``.

    Args:
        points3d: [N, 3] predicted world points (the differentiable input).
        pixels: [N, 2] their pixel centres (x, y).
        weights: [N] non-negative weights, e.g. confidence x RANSAC inlier mask (constant).
        K: [3, 3] intrinsics.
        R0, t0: [3, 3], [3] the start pose (e.g. OpenCV RANSAC; constant).
        config: LossConfig (pose_refine_steps, pose_huber_px, pose_damping).
    Returns:
        (R, t), differentiable w.r.t. ``points3d`` (and the other array inputs). jit- and
        vmap-able; with all weights zero it returns the start pose.
    """
    chex.assert_rank([points3d, pixels, weights], [2, 2, 1])
    chex.assert_axis_dimension(points3d, 1, 3)
    chex.assert_axis_dimension(pixels, 1, 2)
    chex.assert_equal_shape_prefix([points3d, pixels, weights], 1)
    chex.assert_shape([K, R0], (3, 3))
    chex.assert_shape(t0, (3,))
    dtype = points3d.dtype
    pixels, weights, K = (jnp.asarray(a, dtype) for a in (pixels, weights, K))

    def body(_, pose):
        return _gauss_newton_step(
            *pose, points3d, pixels, weights, K, config.pose_huber_px, config.pose_damping
        )

    return jax.lax.fori_loop(
        0, config.pose_refine_steps, body, (jnp.asarray(R0, dtype), jnp.asarray(t0, dtype))
    )
