"""Preset for Microsoft 7-Scenes (indoor, RGB-D ground truth, 640x480, focal 525)."""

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
        # Tuned on the real redkitchen-dev split (docs/ACCURACY.md, rows rk-*, s8-rk-* to
        # s10-rk-*): the synthetic schedule (rate 1e-3, short warmup) instead of the paper's
        # slow one, DSAC*'s geometric augmentation kept (real test views are new viewpoints)
        # plus strong photometric jitter. Like the synthetic preset it trains on 16 random
        # 80x64 windows of 16 frames a step with the centre coordinate target; 28,000 steps
        # (about 46 min of training on 2 quiet cores at 10.2 steps/s): 11.8 cm / 3.39 deg at
        # alpha 0.2 against 18.7 cm after 12,000 steps (session 10). With crops the
        # confidence's range is wide (a few patches dominate the dynamic threshold's maximum),
        # so alpha 0.2 (0.6 gives 22.3 cm, 0.9 fails on 83 of 100 frames). Stage 2 is off:
        # 200 BA steps on the whole-frame net left its best alpha at 22.2 cm.
        return dataclasses.replace(
            config,
            model=ModelConfig(width=0.25, spatial_layers=4),
            # Four test-time grid views as in the synthetic preset: 11.8 -> 11.3 cm, 3.39 ->
            # 3.19 deg at alpha 0.2 on the same 28,000-step net (docs/ACCURACY.md, session 10).
            selection=SelectionConfig(alpha=0.2, view_shifts=((0, 0), (4, 0), (0, 4), (4, 4))),
            loss=LossConfig(coord_target="centre"),
            data=dataclasses.replace(
                config.data,
                image_height=240,
                image_width=320,
                aug_brightness=0.3,
                aug_contrast=0.3,
                aug_saturation=0.2,
                crop_width=80,
                crop_height=64,
            ),
            train=TrainConfig(
                batch_size=16,
                stage1_steps=28000,
                stage2_steps=0,
                learning_rate=1e-3,
                warmup_steps=100,
            ),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'paper' or 'cpu'")
