"""``bin/show-bundles``: the BA trainer at work on one training frame (two PNGs).

    bin/show-bundles WORKDIR [--frame N] [--out DIR] [--scene NAME] [--data-root DIR]

``bundle_<N>.png``: the frame and its k retrieved co-visible images, then per neighbour the
verified matches kept (green) and eliminated (red) by SGL's confidence filter over dark mosaics
of the low-confidence patches. ``mosaic_progress_<N>.png``: the frame's kept-patch mosaic at
every checkpoint. Exit status 2 on bad input.
"""

from __future__ import annotations

import argparse

from sgl_jax import evaluate, show_bundles
from sgl_jax.cli import common


def main(argv: list[str] | None = None) -> int:
    """Runs ``bin/show-bundles``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="show-bundles", description=__doc__.split("\n")[0])
    parser.add_argument("workdir", help="training workdir")
    parser.add_argument("--frame", type=int, default=0, help="training frame index (default 0)")
    parser.add_argument("--out", default=None, help="output folder (default WORKDIR/figures)")
    parser.add_argument("--scene", default=None, help="the workdir's scene (default: its name)")
    parser.add_argument("--data-root", default=None, help="default: $SGL_DATA, else ./data")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        paths = show_bundles.show_bundles(
            args.workdir,
            args.frame,
            args.out,
            scene=args.scene,
            data_root=args.data_root,
            progress=not args.quiet,
        )
        for path in paths:
            print(f"show-bundles: wrote {path}")
        return 0

    return common.run("show-bundles", body, args.debug, bad_input=(evaluate.EvaluationError,))
