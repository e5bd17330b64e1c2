"""The BA trainer made visible: one training frame's bundle with its matches split by SGL's
confidence filter, and how that frame's kept-patch mosaic changed across the checkpoints.

Owns :func:`bundle_view` (the numbers behind the figure, from public pieces: the cached
bundle table, ``bundles.bundle_tracks`` at the network resolution, the network's keypoints and
``track_filter.filter_tracks``, exactly as a stage-2 step sees them) and :func:`show_bundles`
(``bin/show-bundles``: both PNGs, drawn by :mod:`sgl_jax.figures`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from sgl_jax import bundles, checkpoint, evaluate, keypoints, model, runs, track_filter
from sgl_jax.config import Config
from sgl_jax.data import bundle_batches, pipeline  # BundleBatches: cached to network pixels


class BundleView(NamedTuple):
    """One bundle at the network resolution: ``n`` valid images, query first."""

    indices: list[int]  # [n] training-frame indices
    names: list[str]  # [n]
    images: np.ndarray  # [n, H, W, 3] uint8
    kept: np.ndarray  # [n, h, w] bool: patches at or above the confidence threshold
    # Per neighbour j (1..n-1): pixel pairs (query, neighbour) of the matches the filter kept
    # (at SGL's keypoints, as the BA loss sees them) and eliminated (at the SIFT pixels).
    matches: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


@jax.jit
def _keypoints(params: model.SGLParams, images: jax.Array, alpha: jax.Array):
    _, conf = model.apply(params, images)
    return keypoints.select_batch(conf, alpha)


def kept_patches(params: model.SGLParams, images: np.ndarray, alpha: float) -> np.ndarray:
    """``[n, h, w]`` bool: the patches of ``images [n, H, W, 3]`` above the threshold."""
    kp = _keypoints(params, jnp.asarray(images), jnp.float32(alpha))
    patch = params.config.patch_size
    return np.asarray(kp.mask).reshape(len(images), images.shape[1] // patch, -1)


def bundle_view(
    params: model.SGLParams, config: Config, frames: Any, table: bundles.BundleTable, index: int
) -> BundleView:
    """The bundle of training frame ``index`` under ``params`` (see :class:`BundleView`)."""
    if not 0 <= index < len(frames):
        raise ValueError(f"--frame {index}: the training split has frames 0..{len(frames) - 1}")
    mapping = bundle_batches.BundleBatches(frames, table, config, cache_size=1)
    bundle = bundles.bundle_tracks(
        table, index, mapping.image_hw, config.bundle, mapping.pixel_scale, mapping.pixel_offset
    )
    slots = np.flatnonzero(bundle["bundle_valid"])
    indices = [int(i) for i in bundle["bundle_index"][slots]]
    images = np.stack(
        [pipeline.frame_example(frames[i], config.data, None)["image"] for i in indices]
    )
    kp = _keypoints(params, jnp.asarray(images), jnp.float32(config.selection.alpha))
    tracks, track_pixels, track_mask = (
        bundle[k][:, slots] for k in ("tracks", "track_pixels", "track_mask")
    )
    pixels, mask = track_filter.filter_tracks(
        tracks, track_pixels, track_mask, kp.mask, kp.pixels, config.bundle.snap_to_keypoints
    )
    pixels, mask = np.asarray(pixels), np.asarray(mask)
    matches = []
    for j in range(1, len(slots)):
        both = track_mask[:, 0] & track_mask[:, j]
        kept = mask[:, 0] & mask[:, j]
        cut = both & ~kept
        matches.append(
            (pixels[kept, 0], pixels[kept, j], track_pixels[cut, 0], track_pixels[cut, j])
        )
    patch = params.config.patch_size
    kept_map = np.asarray(kp.mask).reshape(len(slots), images.shape[1] // patch, -1)
    names = [frames.names[i] for i in indices]
    return BundleView(indices, names, images, kept_map, matches)


def show_bundles(
    workdir: str | Path,
    frame: int = 0,
    out: str | Path | None = None,
    *,
    scene: str | None = None,
    data_root: str | Path | None = None,
    progress: bool = True,
) -> list[Path]:
    """Writes ``bundle_<frame>.png`` and ``mosaic_progress_<frame>.png`` (default folder
    ``<workdir>/figures``); returns their paths.

    The bundle table is the run's cache (``<workdir>/bundles``; computed there if training
    never reached stage 2). The progress figure loads every complete checkpoint.
    Raises ``evaluate.EvaluationError`` / ``FileNotFoundError`` / ``ValueError`` on bad input.
    """
    from sgl_jax import figures

    workdir = Path(workdir)
    out = Path(out) if out is not None else workdir / "figures"
    params, config = evaluate.load_run(workdir)
    frames = runs.open_run_scene(workdir, config, scene, data_root).split("train")
    table = bundles.build_bundle_table(
        frames, workdir / "bundles", config.bundle, config.train.bundle_size
    )
    view = bundle_view(params, config, frames, table, frame)
    if len(view.indices) < 2:
        raise ValueError(f"training frame {frame} ({view.names[0]}) has no retrieved neighbour")
    name = runs.scene_name(workdir, scene)
    written = [
        figures.plot_bundle(
            list(view.images),
            view.names,
            list(view.kept),
            view.matches,
            out / f"bundle_{frame:05d}.png",
            title=f"{name}: bundle of training frame {frame}, alpha {config.selection.alpha:.2f}",
        )
    ]
    steps, kept = [], []
    for step, params_dir in tqdm(
        runs.checkpoint_steps(workdir), desc="checkpoints", disable=not progress
    ):
        step_params = checkpoint.load_params(params_dir)
        kept.append(kept_patches(step_params, view.images[:1], config.selection.alpha)[0])
        steps.append(step)
    if steps:
        written.append(
            figures.plot_mosaic_progress(
                view.images[0],
                kept,
                steps,
                out / f"mosaic_progress_{frame:05d}.png",
                title=f"{name}: kept patches of training frame {frame} during training",
            )
        )
    return written
