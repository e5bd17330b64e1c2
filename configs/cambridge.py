"""Preset for Cambridge Landmarks (outdoor, SfM ground truth, short side 480 px).

Cambridge has no depth: stage 1 learns from the reconstruction's SfM points where a patch
holds one and from the reprojection loss elsewhere (``loss.sparse_targets``, docs/DESIGN.md).
"""

import dataclasses

from sgl_jax.config import (
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    SelectionConfig,
    TrainConfig,
)


def get_config(preset: str = "paper") -> Config:
    """``paper``: the paper-size net; ``cpu``: a small net for laptops/CI."""
    config = Config(
        dataset="cambridge",
        model=ModelConfig(width=1.0, spatial_layers=4),
        selection=SelectionConfig(alpha=0.9),
        data=DataConfig(image_height=480, image_width=852),
        loss=LossConfig(sparse_targets=True),
    )
    if preset == "paper":
        return config
    if preset == "cpu":
        return dataclasses.replace(
            config,
            model=ModelConfig(width=0.25, spatial_layers=4),
            # Loaded at the training size: resizing on load is cheaper than warping 480 px down.
            data=dataclasses.replace(
                config.data, image_height=240, image_width=426, cambridge_short_side=240
            ),
            train=TrainConfig(
                batch_size=2, stage2_batch_size=2, stage1_steps=2000, stage2_steps=200
            ),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'paper' or 'cpu'")
