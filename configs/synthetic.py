"""Preset for the synthetic room written by ``bin/make-scene`` in the 7-Scenes layout."""

import dataclasses

from sgl_jax.config import Config, DataConfig, ModelConfig, SelectionConfig, TrainConfig


def get_config(preset: str = "cpu") -> Config:
    """``cpu``: the CPU demo (160x120 frames, small net); ``paper``: paper-size net, 640x480."""
    config = Config(
        dataset="synthetic",
        model=ModelConfig(width=0.25, spatial_layers=4),
        selection=SelectionConfig(alpha=0.8),
        # No augmentation and a high rate: measured on this scene at 800 stage-1 steps, the
        # median training coordinate error was 19.8 cm without augmentation (lr 2e-3) against
        # 36.5 cm with it (lr 2e-3) and 40.7 cm with it at lr 3e-4 (docs/readme/training.md).
        data=DataConfig(image_height=120, image_width=160, augment=False),
        train=TrainConfig(
            batch_size=4,
            stage1_steps=1500,
            stage2_steps=30,
            learning_rate=2e-3,
            warmup_steps=100,
            bundle_size=2,
        ),
    )
    if preset == "cpu":
        return config
    if preset == "paper":
        return dataclasses.replace(
            config,
            model=ModelConfig(),
            data=dataclasses.replace(config.data, image_height=480, image_width=640, augment=True),
            train=TrainConfig(),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'cpu' or 'paper'")
