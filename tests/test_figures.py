"""Evaluation figures: each PNG is written, decodes, and is not blank."""

import cv2
import numpy as np
import pytest

pytest.importorskip("matplotlib")

from sgl_jax import figures  # noqa: E402


def _check_png(path):
    assert path.exists() and path.stat().st_size > 5_000
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 200 and image.shape[1] > 300
    assert image.std() > 5.0  # something was drawn


def _trajectory(n, rng):
    s = np.linspace(0, 2 * np.pi, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.stack([np.cos(s), 0.1 * np.sin(3 * s), 0.5 * np.sin(s)], axis=1)
    return poses


def test_confidence_image_is_depth_to_space():
    rng = np.random.default_rng(0)
    conf = rng.uniform(size=(3, 4, 64)).astype(np.float32)
    full = figures.confidence_image(conf)
    assert full.shape == (24, 32)
    for v, u, k in [(0, 0, 0), (2, 3, 63), (1, 2, 9), (2, 0, 17)]:
        assert full[8 * v + k // 8, 8 * u + k % 8] == conf[v, u, k]
    with pytest.raises(ValueError, match="square"):
        figures.confidence_image(np.zeros((2, 2, 10)))


def test_all_figures_written(tmp_path):
    rng = np.random.default_rng(0)
    gt = _trajectory(30, rng)
    pred = gt.copy()
    pred[:, :3, 3] += rng.normal(scale=0.02, size=(30, 3))
    pred[4, :3, 3] += 50.0  # far outside the view
    pred[7] = np.nan
    success = np.ones(30, bool)
    success[9] = False
    _check_png(figures.plot_trajectory(gt, pred, success, tmp_path / "t.png", title="t"))

    image = (rng.uniform(size=(48, 64, 3)) * 255).astype(np.uint8)
    conf = rng.uniform(size=(6, 8, 64)).astype(np.float32)
    pixels = rng.uniform(0, 48, size=(48, 2)).astype(np.float32)
    mask = rng.uniform(size=48) > 0.5
    _check_png(figures.plot_saliency(image, conf, pixels, mask, tmp_path / "s.png"))

    t = np.abs(rng.normal(scale=5.0, size=30))
    r = np.abs(rng.normal(scale=2.0, size=30))
    t[3] = r[3] = np.inf
    _check_png(figures.plot_error_curves(t, r, tmp_path / "sub" / "e.png"))

    alphas = np.arange(0.5, 1.0, 0.1)
    med_t = np.array([5.0, 4.0, np.inf, 3.0, 6.0])
    _check_png(figures.plot_alpha_sweep(alphas, med_t, med_t / 3, tmp_path / "a.png"))
    # With the kept points' panel (bin/eval --alpha-sweep): a second, stacked panel; a scene
    # without depth (no cm) gets the px line alone.
    kept = [
        {
            "alpha": a,
            "kept_frac": 1.0 - a,
            "median_px": 3.0 - a,
            "median_cm": 5.0 - a,
            "change_px_interval": [-a - 0.1, -a + 0.1],
            "change_cm_interval": [-a - 0.2, -a + 0.2],
        }
        for a in alphas
    ]
    both = figures.plot_alpha_sweep(alphas, med_t, med_t / 3, tmp_path / "k.png", kept_points=kept)
    _check_png(both)
    heights = [cv2.imread(str(path)).shape[0] for path in (tmp_path / "a.png", both)]
    assert heights[1] > 1.5 * heights[0]
    px_only = [dict(row, median_cm=None, change_cm_interval=None) for row in kept]
    _check_png(
        figures.plot_alpha_sweep(alphas, med_t, med_t, tmp_path / "p.png", kept_points=px_only)
    )


def test_trajectory_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"\[N, 4, 4\]"):
        figures.plot_trajectory(np.zeros((3, 4, 4)), np.zeros((2, 4, 4)), [1, 1], tmp_path / "x")
