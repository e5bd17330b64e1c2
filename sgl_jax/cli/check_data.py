"""``bin/check-data`` / ``sgl-check-data``: is my data set up right?

    bin/check-data --scene NAME [--data-root DIR] [--calibration none|baseline|liris]
                   [--json FILE] [--debug]

Loads every frame of the scene and prints a JSON report: frame counts, image size, K, the
valid-depth fraction, scene bounds, a cross-view depth check, where the colour edges lie
against the depth edges (px per depth band: (0, 0) within a pixel or two when the depth is
registered to the colour camera), how far the test views lie from their nearest training
views (distance, angle, in-plane roll, depth ratio: what the augmentation must cover) and
every bad file with its problem. Exit status 2 when the
scene cannot be opened.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sgl_jax.cli import common
from sgl_jax.data.check import check_scene
from sgl_jax.data.seven_scenes import CALIBRATIONS


def main(argv: list[str] | None = None) -> int:
    """``bin/check-data``: print (and optionally write) the scene's report."""
    parser = argparse.ArgumentParser(
        prog="check-data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--scene", required=True, help="scene name, e.g. chess or KingsCollege")
    parser.add_argument("--data-root", help="data root (default: $SGL_DATA, else ./data)")
    parser.add_argument("--depth-dir", help="7-Scenes depth already rendered in the colour camera")
    parser.add_argument(
        "--calibration",
        default="none",
        choices=sorted(CALIBRATIONS),
        help="7-Scenes depth-to-colour calibration (data.seven_scenes_calibration)",
    )
    parser.add_argument("--json", help="also write the report to this file")
    parser.add_argument("--pairs", type=int, default=20, help="frame pairs to compare")
    parser.add_argument("--pair-gap", type=int, default=10, help="frames between a pair's two")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        report = check_scene(
            args.scene,
            args.data_root,
            depth_dir=args.depth_dir,
            calibration=args.calibration,
            max_pairs=args.pairs,
            pair_gap=args.pair_gap,
        )
        text = json.dumps(report, indent=2)
        print(text)
        if args.json:
            Path(args.json).write_text(text + "\n")
        return common.EXIT_OK

    return common.run("check-data", body, args.debug)
