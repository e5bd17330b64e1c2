"""Preset for the synthetic room written by ``bin/make-scene`` in the 7-Scenes layout."""

import dataclasses

from sgl_jax.config import Config, DataConfig, ModelConfig, SelectionConfig, TrainConfig


def get_config(preset: str = "cpu") -> Config:
    """``cpu``: the CPU demo (160x120 frames, small net); ``paper``: paper-size net, 640x480."""
    config = Config(
        dataset="synthetic",
        model=ModelConfig(width=0.25, spatial_layers=4),
        # alpha 0.7, the low end of the paper's 0.70-0.95: at 3000 stage-1 steps every alpha in
        # 0.0-0.8 gave 17-25 cm / 7.6-11.6 deg on the test split with no PnP failure (the
        # 1500-step net had failed 14/60 frames at 0.8; docs/USAGE.md, "Training").
        selection=SelectionConfig(alpha=0.7),
        # Photometric augmentation only: the test sequence's lamp combination is in no training
        # sequence, and the geometric part (scale/rotation) slowed convergence too much here.
        # Measured at 600-800 stage-1 steps in docs/USAGE.md.
        data=DataConfig(
            image_height=120,
            image_width=160,
            augment=True,
            aug_scale_min=1.0,
            aug_scale_max=1.0,
            aug_rotation_deg=0.0,
        ),
        train=TrainConfig(
            batch_size=4,
            # 3000: the most that keeps the fresh-clone main job well inside 15 min on 2 cores;
            # 1800 steps gave 36.6 cm, 3000 gave 19.0 cm (test median, docs/USAGE.md).
            stage1_steps=3000,
            stage2_steps=30,
            learning_rate=1e-3,
            warmup_steps=50,
            bundle_size=2,
        ),
    )
    if preset == "cpu":
        return config
    if preset == "paper":
        return dataclasses.replace(
            config,
            model=ModelConfig(),
            selection=SelectionConfig(),
            data=DataConfig(),
            train=TrainConfig(),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'cpu' or 'paper'")
