"""``bin/make-scene`` / ``sgl-make-scene``: write the synthetic room in the 7-Scenes layout, or
the same frames as a depth-free COLMAP project with simulated SfM points (``--format colmap``).

    bin/make-scene OUT [--preset small|...] [--seed N] [--train-frames N] [--test-frames N]
                       [--format 7scenes|colmap]

Prints one JSON line (the output folder, the preset and the render statistics).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from sgl_jax.cli import common
from sgl_jax.data.synthetic import LAYOUTS, PRESETS, make_scene


def main(argv: list[str] | None = None) -> int:
    """``bin/make-scene``: render the scene to OUT; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="make-scene",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("out", help="output scene folder (e.g. data/synthetic/room)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="render threads")
    parser.add_argument("--train-frames", type=int, help="frames per training sequence")
    parser.add_argument("--test-frames", type=int, help="frames per test sequence")
    parser.add_argument(
        "--format",
        choices=LAYOUTS,
        default="7scenes",
        help="colmap: the same frames as a COLMAP project with SfM-like points and no depth",
    )
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    for flag, value in (("--train-frames", args.train_frames), ("--test-frames", args.test_frames)):
        if value is not None and value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")

    def body() -> int:
        config = PRESETS[args.preset]
        sizes = {"train_frames": args.train_frames, "test_frames": args.test_frames}
        config = dataclasses.replace(config, **{k: v for k, v in sizes.items() if v is not None})
        common.writable_dir(args.out, "output folder")
        stats = make_scene(
            args.out, config, seed=args.seed, workers=args.workers, layout=args.format
        )
        print(json.dumps({"out": args.out, "preset": args.preset, "format": args.format, **stats}))
        return common.EXIT_OK

    return common.run("make-scene", body, args.debug)
