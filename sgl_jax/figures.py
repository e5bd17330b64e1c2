"""Evaluation figures as PNG files (matplotlib, imported only when a figure is drawn).

Owns the paper's evaluation figures: localization trajectories (ground truth vs predicted
camera centres, top and side view), the confidence saliency map (kept keypoints in green over
the up-sampled confidence map), error histograms with cumulative curves, and the alpha sweep
(median errors against the confidence ratio alpha); and a training run's curves (losses,
errors, learning rate, test error against step and wall time: :func:`plot_run`). Every
function takes NumPy arrays, writes one PNG and returns its path; none touches pyplot's global
state (``Figure`` + Agg canvas), so they are safe in threads and in tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

GT_COLOR = "tab:green"  # the paper draws ground truth green and SGL blue
PRED_COLOR = "tab:blue"
KEPT_COLOR = "lime"


def _figure(**kwargs: Any):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as error:  # plotting is optional: pip install sgl_jax[plot]
        raise ImportError(
            "figures need matplotlib: pip install 'sgl_jax[plot]' (or matplotlib>=3.7)"
        ) from error
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _view_axes(cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(horizontal_1, horizontal_2, up) unit vectors for the trajectory views.

    Datasets do not agree on which world axis is up, but hand-held and car cameras are held
    roughly upright, so minus the mean camera y axis (OpenCV: y points down in the image)
    estimates "up". The horizontal axes are the principal directions of the camera centres in
    the plane orthogonal to it, so the top view shows the trajectory's widest extent.
    """
    up = -cam_to_world[:, :3, 1].mean(axis=0)
    norm = np.linalg.norm(up)
    up = up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
    centres = cam_to_world[:, :3, 3]
    flat = centres - centres.mean(axis=0)
    flat = flat - np.outer(flat @ up, up)
    helper = np.eye(3)[np.argmin(np.abs(up))]
    basis = np.linalg.qr(np.stack([up, helper, np.cross(up, helper)], axis=1))[0][:, 1:]
    if len(centres) > 1:
        _, _, vt = np.linalg.svd(flat @ basis, full_matrices=False)
        basis = basis @ vt.T
    h1, h2 = basis[:, 0], basis[:, 1]
    return h1, h2, up


def plot_trajectory(
    gt_cam_to_world: np.ndarray,
    pred_cam_to_world: np.ndarray,
    success: np.ndarray,
    path: str | Path,
    title: str = "",
    segments: Sequence[str] | None = None,
    label: str = "SGL (ours)",
) -> Path:
    """Ground-truth vs predicted camera centres (the paper's "Localization Trajectories").

    gt_cam_to_world, pred_cam_to_world: [N, 4, 4]; success: [N] bool (failed frames are not
    drawn; their count is in the legend); segments: [N] labels (e.g. the sequence), the ground
    truth line breaks where the label changes; label names the predictions in the legend.
    Left: top view, right: side view. The view is
    fitted to the ground truth, so wild predictions do not squash it; their count is printed.
    """
    gt = np.asarray(gt_cam_to_world, dtype=np.float64)
    pred = np.asarray(pred_cam_to_world, dtype=np.float64)
    ok = np.asarray(success, dtype=bool) & np.all(np.isfinite(pred), axis=(1, 2))
    if (
        gt.ndim != 3
        or gt.shape[1:] != (4, 4)
        or pred.shape != gt.shape
        or ok.shape != gt[:, 0, 0].shape
    ):
        raise ValueError(f"need [N, 4, 4] poses and [N] success, got {gt.shape}, {pred.shape}")
    labels = np.asarray(segments if segments is not None else np.zeros(len(gt)))
    if labels.shape != ok.shape:
        raise ValueError(f"segments must have one label per frame, got {labels.shape}")
    breaks = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    runs = np.split(np.arange(len(gt)), breaks)
    h1, h2, up = _view_axes(gt)
    gt_c = gt[:, :3, 3]
    pred_c = pred[ok, :3, 3]
    fig = _figure(figsize=(11, 4.8))
    views = (
        ("top view", h1, h2, "horizontal 1 (m)", "horizontal 2 (m)"),
        ("side view", h1, up, "horizontal 1 (m)", "up (m)"),
    )
    for i, (name, a, b, xlabel, ylabel) in enumerate(views):
        ax = fig.add_subplot(1, 2, i + 1)
        gx, gy = gt_c @ a, gt_c @ b
        for j, run in enumerate(runs):
            label = "ground truth" if j == 0 else None
            ax.plot(gx[run], gy[run], ".-", color=GT_COLOR, lw=1.5, ms=3, label=label)
        ax.plot(pred_c @ a, pred_c @ b, ".", color=PRED_COLOR, ms=4, label=label)
        # A square window around the ground truth keeps metres equal on both axes.
        half = 0.65 * max(np.ptp(gx), np.ptp(gy), 0.2)
        mx, my = (gx.min() + gx.max()) / 2, (gy.min() + gy.max()) / 2
        xlim, ylim = (mx - half, mx + half), (my - half, my + half)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal", adjustable="box")
        px, py = pred_c @ a, pred_c @ b
        outside = int(np.sum((px < xlim[0]) | (px > xlim[1]) | (py < ylim[0]) | (py > ylim[1])))
        ax.set_title(f"{name}: {outside} predictions outside the view")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    ax.legend(title=f"{int((~ok).sum())} of {len(ok)} failed", loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def confidence_image(conf_map: np.ndarray) -> np.ndarray:
    """The full-resolution confidence ``[8h, 8w]`` of a confidence map ``[h, w, 64]``.

    Channel k of patch (v, u) is the pixel at row 8v + k // 8, column 8u + k % 8 (the
    geometry module's patch convention), so this is a depth-to-space, not an interpolation.
    """
    conf = np.asarray(conf_map, dtype=np.float32)
    h, w, c = conf.shape
    p = int(round(c**0.5))
    if p * p != c:
        raise ValueError(f"conf_map channels must be a square (64), got {c}")
    return conf.reshape(h, w, p, p).transpose(0, 2, 1, 3).reshape(h * p, w * p)


def plot_saliency(
    image: np.ndarray,
    conf_map: np.ndarray,
    pixels: np.ndarray,
    mask: np.ndarray,
    path: str | Path,
    title: str = "",
) -> Path:
    """The paper's "Saliency Map of confidence map": kept keypoints in green.

    image: [H, W, 3] uint8; conf_map: [h, w, 64] (h = H // 8); pixels: [N, 2] (x, y) keypoint
    centres; mask: [N] bool (kept). Left: the image with the kept keypoints; right: the
    up-sampled confidence map over a grey copy of the image, with the same keypoints.
    """
    image = np.asarray(image)
    pixels = np.asarray(pixels, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3], got {image.shape}")
    conf = confidence_image(conf_map)
    kept = pixels[mask]
    dot = float(np.clip(20_000 / max(len(mask), 1), 1.0, 6.0))  # dense grids get smaller dots
    fig = _figure(figsize=(11, 4.4))
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(image)
    ax.set_title(f"kept keypoints: {len(kept)} of {len(mask)} patches")
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.imshow(image.mean(axis=2), cmap="gray", vmin=0, vmax=255)
    extent = (0, conf.shape[1], conf.shape[0], 0)  # pixel corners, as geometry.py defines them
    # The threshold is relative (alpha between min and max), so is the colour scale.
    shown = ax2.imshow(
        conf, cmap="inferno", alpha=0.7, extent=extent, vmin=conf.min(), vmax=conf.max()
    )
    ax2.set_xlim(0, image.shape[1])
    ax2.set_ylim(image.shape[0], 0)
    ax2.set_title("confidence (8x8 channels to pixels)")
    fig.colorbar(shown, ax=ax2, fraction=0.035)
    for axis in (ax, ax2):
        # Pixel centres are at +0.5; imshow puts pixel i's centre at i, hence the shift.
        axis.scatter(kept[:, 0] - 0.5, kept[:, 1] - 0.5, s=dot, c=KEPT_COLOR, edgecolors="none")
        axis.set_axis_off()
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _finite_for_plot(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    return values[np.isfinite(values)]


def plot_error_curves(
    translation_cm: np.ndarray,
    rotation_deg: np.ndarray,
    path: str | Path,
    title: str = "",
) -> Path:
    """Histograms (top) and cumulative curves (bottom) of per-frame errors ``[N]``.

    The cumulative curves are fractions of *all* frames, so failures (infinite errors) keep
    them below 1 rather than vanishing.
    """
    fig = _figure(figsize=(10, 7))
    for col, (values, unit, name) in enumerate(
        ((translation_cm, "cm", "translation"), (rotation_deg, "deg", "rotation"))
    ):
        total = len(np.asarray(values))
        finite = np.sort(_finite_for_plot(values))
        hist = fig.add_subplot(2, 2, col + 1)
        hist.hist(finite, bins=min(50, max(5, len(finite) // 2 or 1)), color=PRED_COLOR)
        hist.set_xlabel(f"{name} error ({unit})")
        hist.set_ylabel("frames")
        hist.set_title(f"{name}: {total - len(finite)} failed of {total}")
        cdf = fig.add_subplot(2, 2, col + 3)
        if total:
            cdf.step(finite, np.arange(1, len(finite) + 1) / total, where="post", color=PRED_COLOR)
        cdf.set_ylim(0, 1)
        cdf.set_xlabel(f"{name} error ({unit})")
        cdf.set_ylabel("fraction of frames below")
        cdf.grid(alpha=0.3)
        # Errors span decades once most frames are good; a log axis keeps both ends readable.
        if len(finite) and finite[0] > 0 and finite[-1] / finite[0] > 20:
            from matplotlib.ticker import NullFormatter

            cdf.set_xscale("log")
            cdf.xaxis.set_minor_formatter(NullFormatter())
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_alpha_sweep(
    alphas: np.ndarray,
    median_translation_cm: np.ndarray,
    median_rotation_deg: np.ndarray,
    path: str | Path,
    title: str = "",
    kept_points: Sequence[dict] | None = None,
) -> Path:
    """Median errors ``[A]`` against alpha ``[A]`` (the paper's alpha ablation figure).

    As in the paper, rotation (deg) is on the left axis and translation (cm) on the right.
    Infinite medians (half the frames or more failed) are left out of the lines. With
    ``kept_points`` (the rows of ``diagnose.kept_point_curve``) a second panel shows what each
    alpha keeps: the kept points' median 3D (cm) and reprojection (px) errors, shaded over
    the 90 % interval of their change from the first alpha.
    """
    alphas = np.asarray(alphas, dtype=np.float64)
    t = np.asarray(median_translation_cm, dtype=np.float64)
    r = np.asarray(median_rotation_deg, dtype=np.float64)
    fig = _figure(figsize=(6.5, 7.6 if kept_points else 4.2))
    ax = fig.add_subplot(2 if kept_points else 1, 1, 1)
    ok_r, ok_t = np.isfinite(r), np.isfinite(t)
    ax.plot(alphas[ok_r], r[ok_r], "o-", color="tab:red", label="median rotation (deg)")
    ax.set_xlabel("confidence ratio alpha")
    ax.set_ylabel("median rotation error (deg)", color="tab:red")
    right = ax.twinx()
    right.plot(alphas[ok_t], t[ok_t], "s--", color=PRED_COLOR, label="median translation (cm)")
    right.set_ylabel("median translation error (cm)", color=PRED_COLOR)
    ax.grid(alpha=0.3)
    handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper center", fontsize=8)
    failed = int(np.sum(~(ok_r & ok_t)))
    ax.set_title(title + (f" ({failed} alphas with >= half failed)" if failed else ""))
    if kept_points:
        _plot_kept_points(fig.add_subplot(2, 1, 2), kept_points)
        fig.subplots_adjust(hspace=0.4)
    return _save(fig, path)


def _plot_kept_points(ax, rows: Sequence[dict]) -> None:
    """The kept points' medians against alpha, cm on the left axis and px on the right."""
    alphas = np.array([row["alpha"] for row in rows], np.float64)
    right = ax.twinx()
    for axis, key, color, marker, unit in (
        (ax, "cm", "tab:green", "o-", "3D error (cm)"),
        (right, "px", "tab:purple", "s--", "reprojection error (px)"),
    ):
        medians = np.array(
            [np.nan if r[f"median_{key}"] is None else r[f"median_{key}"] for r in rows]
        )
        if np.all(np.isnan(medians)):  # no depth: no 3D error
            continue
        axis.plot(alphas, medians, marker, color=color, label=f"kept points' median {unit}")
        bands = [r[f"change_{key}_interval"] for r in rows]
        if all(band is not None for band in bands):
            low, high = (medians[0] + np.array([band[i] for band in bands]) for i in (0, 1))
            axis.fill_between(alphas, low, high, color=color, alpha=0.2, linewidth=0)
        axis.set_ylabel(f"median {unit}", color=color)
    ax.set_xlabel("confidence ratio alpha")
    ax.grid(alpha=0.3)
    handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper center", fontsize=8)
    kept = ", ".join(f"{100 * r['kept_frac']:.0f}" for r in rows)
    ax.set_title(f"kept points at the confidence's pixel (kept %: {kept})", fontsize=9)


def plot_localized(
    train_cam_to_world: np.ndarray,
    cam_to_world: Sequence[np.ndarray],
    path: str | Path,
    title: str = "",
) -> Path:
    """Localized camera centres (blue, with their viewing direction) over the training cameras
    (grey): ``bin/localize --figure``. ``train_cam_to_world [N, 4, 4]``, ``cam_to_world``
    ``M`` successful ``[4, 4]`` poses. Left: top view, right: side view, as plot_trajectory."""
    train = np.asarray(train_cam_to_world, dtype=np.float64).reshape(-1, 4, 4)
    found = np.asarray(cam_to_world, dtype=np.float64).reshape(-1, 4, 4)
    h1, h2, up = _view_axes(train)
    # Arrows a tenth of the training extent long: visible, never longer than the path.
    reach = 0.1 * max(float(np.ptp(train[:, :3, 3], axis=0).max()), 0.05)
    fig = _figure(figsize=(11, 4.8))
    for i, (name, a, b, ylabel) in enumerate(
        (("top view", h1, h2, "horizontal 2 (m)"), ("side view", h1, up, "up (m)"))
    ):
        ax = fig.add_subplot(1, 2, i + 1)
        tc = train[:, :3, 3]
        ax.plot(tc @ a, tc @ b, ".", color="0.6", ms=3, label=f"training cameras ({len(train)})")
        if len(found):
            c, z = found[:, :3, 3], found[:, :3, 2]
            ax.quiver(
                c @ a,
                c @ b,
                reach * (z @ a),
                reach * (z @ b),
                color=PRED_COLOR,
                angles="xy",
                scale_units="xy",
                scale=1,
                width=0.004,
            )
            ax.plot(c @ a, c @ b, "o", color=PRED_COLOR, ms=4, label=f"localized ({len(found)})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("horizontal 1 (m)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def dark_mosaic(image: np.ndarray, kept: np.ndarray, factor: float = 0.25) -> np.ndarray:
    """``image [H, W, 3]`` uint8 with every patch whose ``kept [h, w]`` flag is False darkened
    to ``factor`` of its brightness (the paper's "dark mosaics" of low-confidence patches);
    patches are ``H // h`` pixels square."""
    image = np.asarray(image)
    kept = np.asarray(kept, dtype=bool)
    patch = image.shape[0] // kept.shape[0]
    if kept.shape != (image.shape[0] // patch, image.shape[1] // patch):
        raise ValueError(f"kept {kept.shape} does not tile image {image.shape[:2]}")
    scale = np.where(np.kron(kept, np.ones((patch, patch), bool)), 1.0, factor)
    out = image.astype(np.float32)
    out[: scale.shape[0], : scale.shape[1]] *= scale[..., None]
    return out.round().astype(np.uint8)


def plot_bundle(
    images: Sequence[np.ndarray],
    names: Sequence[str],
    kept: Sequence[np.ndarray],
    matches: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    path: str | Path,
    title: str = "",
) -> Path:
    """The paper's "influences from the confidence filter and BA trainer" figure for one bundle.

    ``images``: the query and its k retrieved images ``[H, W, 3]`` uint8 (same size);
    ``kept``: their ``[h, w]`` bool patches above the confidence threshold; ``matches``: per
    neighbour j, ``(kept_q [m, 2], kept_j [m, 2], cut_q [e, 2], cut_j [e, 2])`` pixel pairs
    of the matches kept by the confidence filter (drawn at SGL's keypoints, green) and
    eliminated by it (at the SIFT pixels, red). Top row: the bundle; one row per neighbour:
    query vs neighbour with the dark mosaics.
    """
    k = len(images) - 1
    if not (len(names) == len(kept) == k + 1 and len(matches) == k) or k < 1:
        raise ValueError("need a query and k >= 1 neighbours with names, kept patches, matches")
    height, width = images[0].shape[:2]
    fig = _figure(figsize=(3.2 * (k + 1), 2.6 * (k + 1) * height / width + 1.4 * k))
    grid = fig.add_gridspec(1 + k, k + 1, height_ratios=[1] + [1.6] * k)
    for j, (image, name) in enumerate(zip(images, names, strict=True)):
        ax = fig.add_subplot(grid[0, j])
        ax.imshow(image)
        ax.set_title(("query: " if j == 0 else f"DB {j}: ") + name, fontsize=8)
        ax.set_axis_off()
    for j, (kq, kj, cq, cj) in enumerate(matches, start=1):
        ax = fig.add_subplot(grid[j, :])
        pair = np.concatenate([dark_mosaic(images[0], kept[0]), dark_mosaic(images[j], kept[j])], 1)
        ax.imshow(pair)
        shift = np.array([width, 0.0])
        # Pixel centres are at +0.5; imshow puts pixel i's centre at i, hence the shift.
        for a, b, color in ((cq, cj, "red"), (kq, kj, KEPT_COLOR)):
            a, b = np.asarray(a).reshape(-1, 2) - 0.5, np.asarray(b).reshape(-1, 2) - 0.5 + shift
            for p, q in zip(a, b, strict=True):
                ax.plot([p[0], q[0]], [p[1], q[1]], "-", color=color, lw=0.7, alpha=0.8)
        ax.set_title(
            f"query vs DB {j}: {len(kq)} matches kept (green), {len(cq)} eliminated by the "
            f"confidence filter (red); dark: patches below the threshold",
            fontsize=9,
        )
        ax.set_axis_off()
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_mosaic_progress(
    image: np.ndarray,
    kept_per_step: Sequence[np.ndarray],
    steps: Sequence[int],
    path: str | Path,
    title: str = "",
) -> Path:
    """The kept-patch mosaic of one ``image [H, W, 3]`` at each checkpoint ``steps [S]``
    (``kept_per_step``: ``[h, w]`` bool each): how the confidence filter changed in training."""
    if len(kept_per_step) != len(steps) or not len(steps):
        raise ValueError("need one kept-patch mask per step, at least one step")
    cols = min(4, len(steps))
    rows = -(-len(steps) // cols)
    height, width = np.asarray(image).shape[:2]
    fig = _figure(figsize=(3.4 * cols, 3.4 * rows * height / width + 0.6))
    for i, (kept, step) in enumerate(zip(kept_per_step, steps, strict=True)):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(dark_mosaic(image, kept))
        ax.set_title(
            f"step {step}: {int(np.sum(kept))} of {np.size(kept)} patches kept", fontsize=9
        )
        ax.set_axis_off()
    if title:
        fig.suptitle(title)
    return _save(fig, path)


# Loss terms of both stages, drawn when a run logged them (stage 1: losses.stage1_loss,
# stage 2: L_all and its parts).
RUN_LOSS_TERMS = (
    "loss",
    "coord_loss",
    "repro_loss",
    "conf_loss",
    "l_all",
    "l_angle",
    "l_trans",
    "l_ba",
)


def _plot_columns(
    ax, x: np.ndarray, columns: dict, keys: Sequence[str], **style: Any
) -> np.ndarray:
    """Lines of ``columns[key]`` against ``x`` (NaN gaps skipped); returns the values drawn."""
    drawn = [np.zeros(0)]
    for key in keys:
        y = np.asarray(columns.get(key, ()), dtype=np.float64)
        ok = np.isfinite(y) & np.isfinite(x) if y.shape == x.shape else np.zeros(0, bool)
        # An all-zero term (e.g. repro_loss where every frame has depth) says nothing and
        # would keep its panel off the log scale.
        if ok.any() and np.any(y[ok] != 0):
            ax.plot(x[ok], y[ok], label=key, **style)
            drawn.append(y[ok])
    return np.concatenate(drawn)


def plot_run(
    train: dict[str, np.ndarray],
    evals: dict[str, np.ndarray],
    path: str | Path,
    title: str = "",
) -> Path:
    """A training run's curves against step (left) and wall time (right), one PNG.

    ``train`` / ``evals``: columns of the training / evaluation rows of ``metrics.jsonl``,
    each ``[N]`` / ``[E]`` float (NaN where a row lacks the value), with ``step`` and
    ``wall_s`` always present. Rows: loss terms (log scale), coordinate error
    (``coord_err_cm_median``), keypoint pixel gap, learning rate, test median cm / deg and
    test % within 5 cm / 5 deg and 2 cm / 2 deg (where evaluation rows exist). The first
    stage-2 step is marked by a dashed line.
    """
    for name, columns in (("train", train), ("evals", evals)):
        for key in ("step", "wall_s"):
            if key not in columns:
                raise ValueError(f"{name} columns need {key!r}, got {sorted(columns)}")
    steps = np.asarray(train["step"], dtype=np.float64)
    has_eval = len(np.asarray(evals["step"])) > 0
    stage = np.asarray(train.get("stage", np.ones_like(steps)), dtype=np.float64)
    second = np.flatnonzero(stage >= 2)
    panels = (
        ("loss terms", RUN_LOSS_TERMS, "log"),
        ("coordinate error (cm, median)", ("coord_err_cm_median",), "log"),
        ("keypoint pixel gap (px, median)", ("keypoint_gap_px_median", "keypoint_px_median"), None),
        ("learning rate", ("learning_rate",), "log"),
    )
    fig = _figure(figsize=(12, 15))
    axes = fig.subplots(len(panels) + 2, 2, squeeze=False)
    for col, (x_key, x_label) in enumerate((("step", "step"), ("wall_s", "wall time (min)"))):
        scale = 1.0 if x_key == "step" else 1.0 / 60.0
        x = np.asarray(train[x_key], dtype=np.float64) * scale
        ex = np.asarray(evals[x_key], dtype=np.float64) * scale
        boundary = x[second[0]] if len(second) else None
        for row, (name, keys, yscale) in enumerate(panels):
            ax = axes[row, col]
            drawn = _plot_columns(ax, x, train, keys, lw=1.0)
            if len(drawn):
                # Losses and errors fall by decades; a log axis needs every value positive.
                if yscale and drawn.min() > 0:
                    ax.set_yscale(yscale)
                ax.legend(fontsize=7, loc="best")
            else:
                ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(name, fontsize=9)
        ax = axes[len(panels), col]
        right = ax.twinx()
        if has_eval:
            _plot_columns(ax, ex, evals, ("test_median_cm",), marker="o", color=PRED_COLOR)
            _plot_columns(right, ex, evals, ("test_median_deg",), marker="s", color="tab:red")
            ax.set_ylabel("median cm", color=PRED_COLOR)
            right.set_ylabel("median deg", color="tab:red")
            handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
            ax.legend(handles=handles, fontsize=7, loc="best")
        ax.set_title("test error (median)", fontsize=9)
        ax2 = axes[len(panels) + 1, col]
        if has_eval:
            _plot_columns(
                ax2, ex, evals, ("test_within_5cm_5deg", "test_within_2cm_2deg"), marker="o"
            )
            ax2.set_ylim(-2, 102)
            ax2.legend(fontsize=7, loc="best")
        ax2.set_title("test frames within (%)", fontsize=9)
        for ax in (axes[len(panels), col], ax2):
            if not has_eval:
                ax.text(
                    0.5,
                    0.5,
                    "no evaluation rows (bin/train --eval-every N)",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                )
        for row in range(len(panels) + 2):
            axes[row, col].grid(alpha=0.3)
            if boundary is not None:
                axes[row, col].axvline(boundary, color="grey", ls="--", lw=0.8)
        axes[-1, col].set_xlabel(x_label)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
