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
        # s11-rk-*): the synthetic schedule (rate 1e-3, short warmup) instead of the paper's
        # slow one, DSAC*'s geometric augmentation kept (real test views are new viewpoints)
        # plus strong photometric jitter. Like the synthetic preset it trains on 16 random
        # 80x64 windows of 16 frames a step with the centre coordinate target; 28,000 steps
        # (2662 s of training on 2 quiet AMD EPYC cores, 10.5 steps/s: `bin/train` from a
        # fresh clone, install included, took 45 min 20 s). Measured at the
        # training size (session 11; before, test frames met the net at their 640x480):
        # 7.1 cm / 1.85 deg at alpha 0.2 against 8.8 cm after 12,000 steps; alpha 0 to 0.2
        # are alike (7.0-7.1 cm), 0.6 gives 10.7 cm and 0.9 fails on 49 of 100 frames (with
        # crops a few patches dominate the dynamic threshold's maximum). One test view: the
        # synthetic preset's four grid views give 7.9 cm here. Stage 2 is off: 200 BA steps
        # on the whole-frame net left its best alpha at 22.2 cm, and on two 28,000-step crop
        # nets 100 BA steps moved the test median by -0.89 and +0.15 cm (session 21). ACE's
        # +-15 deg roll instead of DSAC*'s 30 fitted the training frames better and the test
        # frames worse (6.8 against 5.6 cm, seed 0, session 21); +-10 deg of pan and tilt
        # moved two seeds by -0.35 / +0.43 cm, -0.14 / +0.30 deg (sessions 21-22): left off.
        # A 1.5x / 0.75x wider head at 1/8 resolution (model.head_width 0.375 / 0.1875) gave
        # 5.38 / 5.19 cm against 5.13 on seed 0, the wider one in 69 min (session 27).
        # Dropout on the fusion input (model.feature_dropout 0.05 / 0.2): 5.68 / 20.6 cm
        # against 4.77 on seed 0, the same host (sessions 28-29): left at 0. Peak rate 2e-3 /
        # 5e-4: 5.27 / 4.67 cm; 112x96 crops, 8 a step: 5.36 cm / 1.30 deg (session 30): kept.
        return dataclasses.replace(
            config,
            # A 65-px receptive field (context_3x3=3), 27 % of the 240-px frame: on redkitchen-dev
            # 5.13 / 4.72 / 5.30 cm (seeds 0 / 1 / 2) against 5.60 / 5.41 cm at the paper's 113 px
            # (seeds 0 / 1); 49 px was a wash over two seeds (ACCURACY.md, sessions 24-25).
            model=ModelConfig(width=0.25, spatial_layers=4, context_3x3=3),
            selection=SelectionConfig(alpha=0.2),
            # The synthetic preset's reprojection term (0.03 per px at the centre pixel): on
            # redkitchen-dev 7.1 / 6.6 / 6.4 cm, 1.85 / 1.78 / 1.67 deg (seeds 0 / 1 / 2
            # without it) -> 5.2 cm / 1.24 deg, 48 % within 5 cm / 5 deg (one seed,
            # docs/ACCURACY.md session 12).
            loss=LossConfig(coord_target="centre", depth_repro_weight=0.03),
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
