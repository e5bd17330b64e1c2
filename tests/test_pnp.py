"""PnP + RANSAC: known poses recovered through jit and vmap; failures flagged, never raised."""

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import config as config_lib
from sgl_jax import pnp
from sgl_jax.config import PnPConfig
from sgl_jax.pnp import solve_pnp_ransac, solve_pnp_ransac_host

K = np.array([[525.0, 0.0, 318.0], [0.0, 530.0, 243.0], [0.0, 0.0, 1.0]])


def _rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _problem(seed, n=200, outliers=0.5, noise_px=0.1):
    """World points seen from a random pose; a fraction replaced by uniform random pixels."""
    rng = np.random.default_rng(seed)
    pixels = rng.uniform([0, 0], [640, 480], (n, 2))
    depth = rng.uniform(1.0, 5.0, n)
    cam = (
        np.concatenate([(pixels - K[:2, 2]) / np.diag(K)[:2], np.ones((n, 1))], 1) * depth[:, None]
    )
    R, t = _rotation(rng), rng.normal(0, 1, 3)
    world = (cam - t) @ R
    observed = pixels + rng.normal(0, noise_px, (n, 2))
    bad = rng.permutation(n) < int(outliers * n)
    observed[bad] = rng.uniform([0, 0], [640, 480], (bad.sum(), 2))
    return world, observed, R, t, bad


def _check_pose(R_est, t_est, R, t):
    cos = (np.trace(np.asarray(R_est, np.float64).T @ R) - 1) / 2
    assert np.arccos(np.clip(cos, -1, 1)) < 1e-3
    assert np.linalg.norm(np.asarray(t_est) - t) < 1e-3


def test_host_recovers_pose_and_flags_outliers():
    world, observed, R, t, bad = _problem(0)
    result = solve_pnp_ransac_host(world, observed, np.ones(len(world), bool), K)
    assert bool(result.success)
    _check_pose(result.R, result.t, R, t)
    np.testing.assert_allclose(result.cam_to_world[:3, :3], R.T, atol=1e-3)
    np.testing.assert_allclose(result.cam_to_world[:3, 3], -R.T @ t, atol=1e-3)
    # Every true inlier is found; at most a couple of outliers land within the threshold.
    assert result.inlier_mask[~bad].all()
    assert result.inlier_mask[bad].sum() <= 2
    assert int(result.num_inliers) == int(result.inlier_mask.sum())


def test_jit_recovers_pose_and_respects_mask():
    world, observed, R, t, bad = _problem(1)
    mask = np.ones(len(world), bool)
    mask[:20] = False  # masked points must never be inliers
    result = jax.jit(solve_pnp_ransac)(jnp.asarray(world), jnp.asarray(observed), mask, K)
    assert result.R.dtype == jnp.float32 and result.inlier_mask.shape == (len(world),)
    assert bool(result.success)
    _check_pose(result.R, result.t, R, t)
    assert not bool(result.inlier_mask[:20].any())


def test_vmap_over_batch_of_four():
    problems = [_problem(seed) for seed in range(2, 6)]
    world = jnp.asarray(np.stack([p[0] for p in problems]))
    observed = jnp.asarray(np.stack([p[1] for p in problems]))
    mask = jnp.ones(world.shape[:2], bool)
    Ks = jnp.asarray(np.stack([K] * 4))
    result = jax.jit(jax.vmap(solve_pnp_ransac))(world, observed, mask, Ks)
    assert result.R.shape == (4, 3, 3) and result.success.shape == (4,)
    for i, (_, _, R, t, _) in enumerate(problems):
        assert bool(result.success[i])
        _check_pose(result.R[i], result.t[i], R, t)


def test_nested_vmap_is_one_batched_host_call_equal_to_the_per_problem_solver():
    """jit(vmap(vmap(...))) over [2, 3] problems (one of them failing): one host call solves
    them all (the call's wall time is the same for every problem), each result is the
    per-problem host solver's, and the batched host driver does not depend on its threads."""
    problems = [_problem(seed, n=60) for seed in range(20, 26)]
    # float32 inputs, as the callback passes them to the host
    world = np.stack([p[0] for p in problems]).reshape(2, 3, 60, 3).astype(np.float32)
    observed = np.stack([p[1] for p in problems]).reshape(2, 3, 60, 2).astype(np.float32)
    mask = np.ones((2, 3, 60), bool)
    mask[1, 2, 3:] = False  # three points: a failure inside the batch
    solve = functools.partial(pnp.solve_pnp_ransac_timed, workers=3)
    result, solve_ms, call_ms = jax.jit(
        jax.vmap(jax.vmap(solve, (0, 0, 0, None)), (0, 0, 0, None))
    )(world, observed, mask, K)
    assert result.R.shape == (2, 3, 3, 3) and result.inlier_mask.shape == (2, 3, 60)
    assert np.all(np.asarray(call_ms) == np.asarray(call_ms)[0, 0])
    assert np.all(np.asarray(solve_ms) >= 0) and np.all(np.asarray(solve_ms) <= call_ms)
    for i in range(2):
        for j in range(3):
            alone = solve_pnp_ransac_host(world[i, j], observed[i, j], mask[i, j], np.float32(K))
            np.testing.assert_array_equal(result.R[i, j], np.float32(alone.R))
            np.testing.assert_array_equal(result.cam_to_world[i, j], np.float32(alone.cam_to_world))
            np.testing.assert_array_equal(result.inlier_mask[i, j], alone.inlier_mask)
            assert bool(result.success[i, j]) == bool(alone.success) == ((i, j) != (1, 2))
    serial, _ = pnp.solve_batch_host(world, observed, mask, K, workers=1)
    threaded, _ = pnp.solve_batch_host(world, observed, mask, K, workers=4)
    for a, b in zip(serial, threaded, strict=True):
        np.testing.assert_array_equal(a, b)
    assert serial.R.dtype == np.float64 and serial.success.shape == (2, 3)


@pytest.mark.parametrize("method", ["ap3p", "sqpnp", "epnp"])
def test_other_minimal_solvers(method):
    world, observed, R, t, _ = _problem(6)
    config = dataclasses.replace(PnPConfig(), ransac_method=method)
    result = solve_pnp_ransac_host(world, observed, np.ones(len(world), bool), K, config)
    assert bool(result.success)
    _check_pose(result.R, result.t, R, t)


def _assert_failure(result, n):
    assert not bool(result.success)
    np.testing.assert_array_equal(result.R, np.eye(3))
    np.testing.assert_array_equal(result.t, np.zeros(3))
    np.testing.assert_array_equal(result.cam_to_world, np.eye(4))
    assert result.inlier_mask.shape == (n,) and not bool(np.any(result.inlier_mask))
    assert int(result.num_inliers) == 0


def test_failure_three_points():
    world, observed, *_ = _problem(7, n=3, outliers=0.0)
    _assert_failure(jax.jit(solve_pnp_ransac)(world, observed, jnp.ones(3, bool), K), 3)
    _assert_failure(solve_pnp_ransac_host(world, observed, np.ones(3, bool), K), 3)


def test_failure_all_masked_inside_vmap():
    world, observed, *_ = _problem(8, n=50)
    world = np.stack([world, world])
    observed = np.stack([observed, observed])
    mask = np.stack([np.zeros(50, bool), np.ones(50, bool)])
    result = jax.vmap(solve_pnp_ransac, in_axes=(0, 0, 0, None))(world, observed, mask, K)
    _assert_failure(jax.tree_util.tree_map(lambda x: x[0], result), 50)
    assert bool(result.success[1])


def test_failure_degenerate_and_non_finite():
    world, observed, *_ = _problem(9, n=40, outliers=0.0)
    collinear = np.linspace([0, 0, 3], [1, 1, 4], 40)
    _assert_failure(solve_pnp_ransac_host(collinear, observed, np.ones(40, bool), K), 40)
    nan_world = np.full_like(world, np.nan)
    _assert_failure(solve_pnp_ransac_host(nan_world, observed, np.ones(40, bool), K), 40)


def test_mismatched_lengths_raise():
    with pytest.raises(ValueError, match="same length"):
        solve_pnp_ransac_host(np.zeros((5, 3)), np.zeros((4, 2)), np.ones(5, bool), K)


def _pose_error_m(result, R, t):
    return float(np.linalg.norm(result.cam_to_world[:3, 3] - (-R.T @ t)))


def test_annealed_refinement_drops_biased_points_within_the_threshold():
    """The left third of the image is displaced 5-9 px (inside the 10 px threshold, like a
    region of badly regressed points): LM on all RANSAC inliers is pulled by it; the
    refine_shrink rounds end on the clean points, near the LM fit of the clean points alone
    (computed here directly with OpenCV from the true pose)."""
    world, observed, R, t, _ = _problem(3, n=300, outliers=0.0, noise_px=0.5)
    rng = np.random.default_rng(3)
    biased = observed[:, 0] < 213
    observed[biased, 0] += rng.uniform(5.0, 9.0, biased.sum())
    mask = np.ones(len(world), bool)
    plain = solve_pnp_ransac_host(world, observed, mask, K, PnPConfig(refine_shrink=()))
    annealed = solve_pnp_ransac_host(world, observed, mask, K, PnPConfig())
    assert bool(plain.success) and bool(annealed.success)
    rvec, _ = cv2.Rodrigues(R)
    clean = ~biased
    rvec, tvec = cv2.solvePnPRefineLM(world[clean], observed[clean], K, None, rvec, t.copy())
    R_clean, _ = cv2.Rodrigues(rvec)
    clean_error = float(np.linalg.norm(-R_clean.T @ tvec.ravel() + R.T @ t))
    plain_error, annealed_error = _pose_error_m(plain, R, t), _pose_error_m(annealed, R, t)
    assert clean_error < annealed_error < 0.2 * plain_error  # 0.1 / 1.9 / 17.6 mm
    # the reported inliers are still those within the full threshold
    assert int(plain.num_inliers) == int(annealed.num_inliers) == len(world)


def test_refine_shrink_is_settable_from_the_command_line():
    config = config_lib.override(config_lib.Config(), ["pnp.refine_shrink=0.8,0.5"])
    assert config.pnp.refine_shrink == (0.8, 0.5)
    assert config_lib.override(config, ["pnp.refine_shrink="]).pnp.refine_shrink == ()
    with pytest.raises(ValueError, match="nested"):
        config_lib.override(config, ["eval.thresholds=5,5"])
