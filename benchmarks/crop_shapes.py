"""Stage-1 step cost per training-crop shape: which crops to train the CPU presets on.

``python -m benchmarks.crop_shapes [--preset synthetic] [--shapes 16x48x64 ...] [--json OUT]``

For a preset's net (default: the synthetic CPU preset, the main job's), compiles the real
``sgl_jax.train.train_step_stage1`` for a batch of each shape ``BxHxW`` (B crops of H x W) and
times the shapes alternately (``benchmarks.timing.time_alternating``, so all see the same
machine load). Reported per shape: median / min / max ms, pixels a step, ms per 1000 pixels,
and the ratio of its pixel throughput to the preset's whole-frame batch (``batch_size`` frames
at ``image_height x image_width``; for a preset that crops, the 4 whole frames it trained on
before, :data:`WHOLE_FRAMES_A_STEP`), measured in the same run. XLA:CPU's cost per pixel is not
flat in the batch's size (cache-sized working sets), and the crop shape trades frames a step
against steps a second: this is the figure that choice rests on (docs/PERFORMANCE.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

DEFAULT_SHAPES = ("16x64x80", "16x48x64", "12x64x80", "24x40x56", "20x48x64")
# The whole-frame reference of a cropping preset: both CPU presets trained 4 whole frames a
# step before they moved to crops.
WHOLE_FRAMES_A_STEP = 4


def parse_shape(text: str) -> tuple[int, int, int]:
    """``"16x48x64"`` -> (batch 16, height 48, width 64), each a positive int, H and W
    multiples of the 8-pixel patch."""
    try:
        batch, height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"shape {text!r} is not BxHxW, e.g. 16x48x64") from None
    if min(batch, height, width) <= 0 or height % 8 or width % 8:
        raise ValueError(f"shape {text!r}: B, H, W must be > 0 and H, W multiples of 8")
    return batch, height, width


def run(preset: str, shapes: list[str], repeats: int, smoke: bool = False) -> dict:
    """The report (``meta`` and one row per shape, the whole-frame reference first)."""
    import dataclasses

    from benchmarks import cases, timing
    from sgl_jax import train
    from sgl_jax.config import ModelConfig, load_preset

    config = load_preset(preset, "cpu")
    if smoke:  # a tiny net on tiny frames: the tests run the code, not the figures
        config = dataclasses.replace(
            config,
            model=ModelConfig(width=0.125, spatial_layers=2),
            data=dataclasses.replace(config.data, image_height=24, image_width=32),
        )
    data, batch_size = config.data, config.train.batch_size
    frames = WHOLE_FRAMES_A_STEP if data.crop_width else batch_size
    reference = f"{frames}x{data.image_height}x{data.image_width}"
    names = [reference] + [s for s in shapes if s != reference]
    params = cases.random_params(config.model)
    steps = {}
    for name in names:
        batch, height, width = parse_shape(name)
        shape = cases.Shape(net=preset, height=height, width=width, batch=batch)
        steps[name] = cases.stage1_step(train, params, cases.synthetic_batch(shape))[1]
    times = timing.time_alternating(steps, repeats=repeats, warmup=2)
    ref_ms = float(np.median(times[reference]))
    ref_pixels = int(np.prod(parse_shape(reference)))
    rows = []
    for name in names:
        pixels = int(np.prod(parse_shape(name)))
        median = float(np.median(times[name]))
        rows.append(
            {
                "shape": name,
                "pixels_per_step": pixels,
                "ms_median": median,
                "ms_min": float(np.min(times[name])),
                "ms_max": float(np.max(times[name])),
                "ms_per_kpixel": median / pixels * 1e3,
                "steps_per_s": 1e3 / median,
                "pixel_throughput_vs_whole_frames": (pixels / median) / (ref_pixels / ref_ms),
            }
        )
    meta = {
        "preset": preset,
        "net": dataclasses.asdict(config.model),
        "reference": reference,
        "repeats": repeats,
        "cpu": timing.cpu_info(),
        "load_average_1min": timing.load_average(),
        "smoke": smoke,
        "unit": "ms of one stage-1 step (fwd + bwd + AdamW), blocked; ratio = pixels/ms "
        "against the whole-frame reference of the same run",
    }
    return {"meta": meta, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    from sgl_jax import runtime

    runtime.configure_xla_for_cpu()  # before JAX starts its backend
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="synthetic", help="a configs/ preset name")
    parser.add_argument("--shapes", nargs="+", default=list(DEFAULT_SHAPES), help="BxHxW ...")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--smoke", action="store_true", help="tiny net, for the tests")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    try:
        for shape in args.shapes:
            parse_shape(shape)
    except ValueError as error:
        parser.error(str(error))
    report = run(args.preset, args.shapes, args.repeats, args.smoke)
    for row in report["rows"]:
        print(
            f"{row['shape']:>12}: {row['ms_median']:7.1f} ms ({row['ms_min']:.1f}-"
            f"{row['ms_max']:.1f}), {row['ms_per_kpixel']:.2f} ms/kpx, pixel throughput "
            f"{row['pixel_throughput_vs_whole_frames']:.2f}x whole frames"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
