"""Stage-2 (BA trainer) batches: bundles of co-visible training images with their cached SIFT
match tables, a pure function of (seed, step) like the stage-1 batches of
:mod:`sgl_jax.data.pipeline`.

The bundles and their match tables come from :mod:`sgl_jax.bundles` (built once per run into
``<workdir>/bundles``); this module turns them into the fixed-shape NumPy dicts the stage-2
step takes.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from sgl_jax import bundles
from sgl_jax.config import Config
from sgl_jax.data import augment, pipeline


class BundleBatches:
    """Stage-2 batches, a pure function of (seed, step): ``B`` anchor frames drawn like the
    stage-1 order (``pipeline.batch_indices``), each with its bundle (``bundles.bundle_batch``),
    and the un-augmented examples of every bundle image (the cached SIFT matches live in the
    unwarped images). Arrays are ``[B, n, ...]`` plus the match tables ``[B, T, n, ...]``.
    ``pixel_scale`` and ``pixel_offset`` map a cached match pixel p to ``p * scale - offset``
    in the example (:func:`bundles.downsample_to_patches`).
    """

    def __init__(
        self, frames: Any, table: bundles.BundleTable, config: Config, cache_size: int = 512
    ) -> None:
        self.frames, self.table, self.config = frames, table, config
        width, height = augment.output_size(config.data, config.model.patch_size)
        self.image_hw = (height, width)
        source_hw = np.unique(np.asarray(table.image_hw), axis=0)
        if len(source_hw) != 1:
            raise ValueError(
                f"bundle table has images of several sizes {source_hw.tolist()}; the stage-2 "
                "batch maps match pixels with one scale"
            )
        # Matches move like the un-augmented example's pixels: its resize (aspect kept) and
        # centre crop, i.e. the affine of ``augment.sample_warp`` without rng. That affine
        # depends on the two sizes only (not on K or the pose), so any camera gives it.
        source_wh = (int(source_hw[0][1]), int(source_hw[0][0]))
        affine = augment.sample_warp(
            None, np.eye(3), np.eye(4), source_wh, (width, height), config.data
        ).affine
        self.pixel_scale = (float(affine[0, 0]), float(affine[1, 1]))
        self.pixel_offset = (float(-affine[0, 2]), float(-affine[1, 2]))
        self._example = functools.lru_cache(maxsize=cache_size)(self._load_example)

    def _load_example(self, index: int) -> dict[str, np.ndarray]:
        return pipeline.frame_example(self.frames[index], self.config.data, None)

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        train = self.config.train
        anchors = pipeline.batch_indices(
            len(self.frames), train.stage2_batch_size, train.seed, step
        )
        out = bundles.bundle_batch(
            anchors,
            self.table,
            self.image_hw,
            self.config.bundle,
            self.pixel_scale,
            self.pixel_offset,
        )
        B, n = out["bundle_index"].shape
        examples = [self._example(int(i)) for i in out["bundle_index"].reshape(-1)]
        for key in examples[0]:
            stacked = np.stack([e[key] for e in examples])
            out[key] = stacked.reshape(B, n, *stacked.shape[1:])
        return out
