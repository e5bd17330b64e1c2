"""Preset for Microsoft 7-Scenes (indoor, RGB-D ground truth, 640x480, focal 525)."""

import dataclasses

from sgl_jax.config import Config, DataConfig, ModelConfig, SelectionConfig, TrainConfig


def get_config(preset: str = "paper") -> Config:
    """``paper``: the paper-size net at full resolution; ``cpu``: a small net for laptops/CI."""
    config = Config(
        dataset="7scenes",
        model=ModelConfig(width=1.0, spatial_layers=4),
        selection=SelectionConfig(alpha=0.8),
        data=DataConfig(image_height=480, image_width=640),
    )
    if preset == "paper":
        return config
    if preset == "cpu":
        # Tuned on the real redkitchen-dev split (docs/ACCURACY.md, rows rk-*): the synthetic
        # schedule (rate 1e-3, short warmup, 4 images a step) instead of the paper's slow one,
        # DSAC*'s geometric augmentation kept (real test views are new viewpoints) plus strong
        # photometric jitter. Stage 2 is off: within the 60-minute CPU budget its bundle
        # preparation and steps were not measured to pay (on the synthetic scene 30 BA steps
        # changed the test median by 0.4 cm). alpha 0.5: at the paper's 0.8 the dynamic
        # threshold kept 1% of this net's patches (a few patches' confidences dominate the
        # maximum) and PnP failed on 14 of 100 frames.
        return dataclasses.replace(
            config,
            model=ModelConfig(width=0.25, spatial_layers=4),
            selection=SelectionConfig(alpha=0.5),
            data=dataclasses.replace(
                config.data,
                image_height=240,
                image_width=320,
                aug_brightness=0.3,
                aug_contrast=0.3,
                aug_saturation=0.2,
            ),
            train=TrainConfig(
                batch_size=4,
                stage1_steps=4500,
                stage2_steps=0,
                learning_rate=1e-3,
                warmup_steps=100,
            ),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'paper' or 'cpu'")
