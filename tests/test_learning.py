"""Training makes keypoint and point agree: on the tiny scene the pixel the confidence picks
moves towards where the patch's point projects (issue 11, point 1), and the fit improves."""

import dataclasses
import json

import pytest

from sgl_jax import train
from sgl_jax.data import open_scene


@pytest.mark.slow
def test_the_pixel_gap_and_the_keypoint_error_shrink_with_training(
    tiny_scene, tiny_config, tmp_path
):
    config = dataclasses.replace(
        tiny_config,
        train=dataclasses.replace(
            tiny_config.train, stage1_steps=300, stage2_steps=0, log_every=20, warmup_steps=20
        ),
    )
    scene = open_scene(f"{tiny_scene}/tiny")
    train.train(config, scene, tmp_path, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("event", "train") == "train"]
    # the pixel metrics are medians over the patches reprojecting within 10 px: start once
    # half of them do (step ~120 of 300)
    fitted = [r for r in rows if r["repro_inlier_frac"] >= 0.5]
    early, late = fitted[:3], rows[-3:]
    assert len(fitted) >= 6 and late[-1]["step"] == 300

    def mean(key, group):
        return sum(r[key] for r in group) / len(group)

    # measured: keypoint 7.3 -> 2.5 px, gap 3.3 -> 1.9 px, coordinates 47 -> 6 cm
    assert mean("keypoint_px_median", late) < 0.5 * mean("keypoint_px_median", early)
    assert mean("keypoint_gap_px_median", late) < 0.75 * mean("keypoint_gap_px_median", early)
    assert mean("coord_err_cm_median", late) < 0.5 * mean("coord_err_cm_median", early)
