"""Preset for the synthetic room written by ``bin/make-scene`` in the 7-Scenes layout."""

import dataclasses

from sgl_jax.config import (
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    SelectionConfig,
    TrainConfig,
)


def get_config(preset: str = "cpu") -> Config:
    """``cpu``: the CPU demo (160x120 frames, small net); ``paper``: paper-size net, 640x480."""
    config = Config(
        dataset="synthetic",
        model=ModelConfig(width=0.25, spatial_layers=4),
        # alpha 0.7, the low end of the paper's 0.70-0.95 (at 3000 stage-1 steps every alpha in
        # 0.0-0.8 worked without a PnP failure; docs/ACCURACY.md has the sweeps).
        # Four test-time grid views (keypoints.grid_views, not in the paper): the patches of
        # the image and of its copies with the patch grid moved by 4 px go to one PnP; on the
        # same three 6000-step nets 5.7 / 4.5 / 5.9 -> 4.8 / 3.6 / 4.9 cm (docs/ACCURACY.md,
        # session 10).
        selection=SelectionConfig(alpha=0.7, view_shifts=((0, 0), (4, 0), (0, 4), (4, 4))),
        # DSAC*'s centre target: on crops (below) the patch grid lands at every phase, and the
        # default confidence-anchored target stopped settling on the centre pixel, so the
        # confidence had to guess which pixel a point stood for; with the pixel fixed the main
        # job went 6.2 / 5.9 / 6.2 -> 5.7 / 4.5 / 5.9 cm (seeds 0 / 1 / 2, docs/ACCURACY.md
        # session 9). Each point also pays 0.03 x its reprojection error (px) at that pixel:
        # training-frame keypoint error 1.86 / 1.98 / 1.87 -> 1.50 / 1.57 / 1.57 px and the
        # main job 4.8 / 3.6 / 4.9 -> 4.3 / 3.5 / 5.0 cm over seeds 0 / 1 / 2, and 4.7 / 3.9 /
        # 5.6 cm at the stride-2 gradient rule's float rounding (seed noise: docs/ACCURACY.md
        # session 12). From 50 % to 75 % of stage 1 that weight ramps to 1.0 (DSAC*'s hand-over
        # to the reprojection loss once the points are close; a constant 0.1 had cost the early
        # fit): 4.7 / 3.9 / 5.6 cm, 2.32 / 1.60 / 2.31 deg -> 4.2 / 3.3 / 4.4 cm, 1.84 / 1.44 /
        # 2.08 deg over seeds 0 / 1 / 2, ahead of a late weight of 0.3 (4.5 / 3.3 / 4.7 cm,
        # 2.05 / 1.45 / 2.03 deg; docs/ACCURACY.md session 13).
        loss=LossConfig(
            coord_target="centre", depth_repro_weight=0.03, depth_repro_weight_late=1.0
        ),
        # A strong photometric augmentation: the test sequence's lamp combination is in no
        # training sequence (jitter 0.3 brought the test points' median error from 7.5 to 6.8
        # cm). The geometric part is mild (scale 0.9-1.1, +-5 deg; DSAC*'s 2/3-3/2 and 30 deg,
        # and 0.8-1.25 / 10 deg on whole frames and on crops, slowed convergence too much for
        # this budget: rows syn-conf-aug-*, s6-augmild, s19-geoaug-strong-seed0 of
        # docs/ACCURACY.md): on crops at 7500 steps it moved seeds 0-4 by -0.45 / +0.05 / +0.03 /
        # -0.39 / -1.15 cm and -0.13 / -0.11 / -0.14 / +0.11 / -0.40 deg, within 5 cm / 5 deg
        # +1.7 / +1.6 / +10.0 / 0 / +18.3 points; median over the five seeds 3.55 -> 3.00 cm,
        # 1.41 -> 1.28 deg, 76.7 -> 83.3 % (sessions 18-19).
        data=DataConfig(
            image_height=120,
            image_width=160,
            augment=True,
            aug_scale_min=0.9,
            aug_scale_max=1.1,
            aug_rotation_deg=5.0,
            aug_brightness=0.3,
            aug_contrast=0.3,
            aug_saturation=0.2,
            # 16 random 80x64 windows of 16 frames a step instead of 4 whole frames, the same
            # pixels: the main job's median over three seeds 7.99 -> 6.2 cm (7000 whole-frame
            # steps against 6000 crop steps), test-frame keypoint error 3.2-4.0 -> 2.5 px
            # (docs/ACCURACY.md, session 8).
            crop_width=80,
            crop_height=64,
        ),
        train=TrainConfig(
            batch_size=16,
            # Steps are a lever: with the late reprojection ramp, 7500 steps against 6000 gave
            # 3.7 / 3.0 / 2.9 cm, 1.64 / 1.39 / 1.39 deg against 4.2 / 4.4 / 4.5 cm, 1.75 /
            # 2.01 / 2.06 deg over seeds 0 / 1 / 2 (docs/ACCURACY.md session 17), and the
            # fresh-clone main job stays inside 15 minutes on 2 cores (stage 1 at 11-12 steps/s).
            # 9000 steps brought every seed's points closer (test points 2.4-2.7 -> 2.2-2.4 cm)
            # but not the pose (2.6 / 3.1 / 3.3 cm, 0.99 / 1.30 / 1.40 deg; session 18), for
            # 20 % more time.
            stage1_steps=7500,
            # The BA trainer's 30 steps: the training frames' pose improves on every seed, the
            # test pose on four nets of six; 300 steps fit the training poses better and made the
            # test rotation worse (docs/ACCURACY.md sessions 17-18).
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
            loss=LossConfig(),  # whole frames: the paper's pairing (see the cpu preset)
            data=DataConfig(),
            train=TrainConfig(),
        )
    raise KeyError(f"unknown preset {preset!r}; use 'cpu' or 'paper'")
