"""Preset for the synthetic room written by ``bin/make-scene`` in the 7-Scenes layout."""

import dataclasses

from sgl_jax.config import Config, DataConfig, ModelConfig, SelectionConfig, TrainConfig


def get_config(preset: str = "cpu") -> Config:
    """``cpu``: the CPU demo (160x120 frames, small net); ``paper``: paper-size net, 640x480."""
    config = Config(
        dataset="synthetic",
        model=ModelConfig(width=0.25, spatial_layers=4),
        selection=SelectionConfig(alpha=0.8),
        data=DataConfig(image_height=120, image_width=160),
        train=TrainConfig(batch_size=4, stage1_steps=1500, stage2_steps=100),
    )
    if preset == "cpu":
        return config
    if preset == "paper":
        return dataclasses.replace(
            config,
            model=ModelConfig(),
            data=dataclasses.replace(config.data, image_height=480, image_width=640),
            train=TrainConfig(),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'cpu' or 'paper'")
