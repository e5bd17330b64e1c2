"""``bin/localize``: poses of new images (no ground truth) against a trained scene.

    bin/localize --workdir runs/chess IMAGES... | --images DIR [--intrinsics K.txt | DIR |
                 --focal F] [--out poses.txt] [--format tum|colmap|7scenes] [--figure traj.png]
                 [--batch N] [--short-side N] [--alpha A] [--scene NAME] [--data-root DIR]

One line per image (a pose, or ``# NAME FAILED: why``) with its inlier count and confidence;
the formats are in docs/USAGE.md. Exit status 2 on bad flags, an unusable workdir or no images.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sgl_jax import localize
from sgl_jax.cli import common


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="localize", description=__doc__.split("\n")[0])
    parser.add_argument("images", nargs="*", help="image files (or folders of images)")
    parser.add_argument("--workdir", required=True, help="training workdir or bin/export output")
    parser.add_argument("--images", dest="image_dir", default=None, help="a folder of images")
    parser.add_argument("--intrinsics", default=None, help="K file (focal or 3x3) or a folder")
    parser.add_argument("--focal", type=float, default=None, help="focal (px), centre W/2, H/2")
    parser.add_argument("--out", default=None, help="pose file (default: standard output)")
    parser.add_argument("--format", choices=localize.FORMATS, default="tum")
    parser.add_argument("--figure", default=None, metavar="PNG", help="trajectory figure")
    parser.add_argument("--batch", type=int, default=None, help="images per network batch")
    parser.add_argument(
        "--short-side", type=int, default=None, help="resize to this short side (0: no resize)"
    )
    parser.add_argument("--alpha", type=float, default=None, help="confidence ratio alpha")
    parser.add_argument("--scene", default=None, help="the workdir's scene (default: its name)")
    parser.add_argument("--data-root", default=None, help="default: $SGL_DATA, else ./data")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    if args.intrinsics and args.focal is not None:
        parser.error("--intrinsics and --focal exclude each other")
    if not args.images and not args.image_dir:
        parser.error("give image files or --images DIR")
    if args.batch is not None and args.batch < 1:
        parser.error("--batch must be positive")
    if args.alpha is not None and not 0.0 <= args.alpha <= 1.0:
        parser.error("--alpha must lie in [0, 1]")
    if args.focal is not None and args.focal <= 0:
        parser.error("--focal must be positive")
    if args.intrinsics and not Path(args.intrinsics).exists():
        parser.error(f"--intrinsics {args.intrinsics} does not exist")
    return args


def main(argv: list[str] | None = None) -> int:
    """Runs ``bin/localize``; returns the exit status."""
    args = parse_args(argv)

    def body() -> int:
        paths = localize.list_images([*args.images, *([args.image_dir] if args.image_dir else [])])
        if not paths:
            raise common.BadInput("no images found")
        model = localize.open_model(args.workdir, args.scene, args.data_root)
        config = model.config
        if model.note and not (args.intrinsics or args.focal):
            print(f"localize: no default intrinsics ({model.note})", file=sys.stderr)
        short_side = args.short_side
        if short_side is None:  # the scale the network was trained at
            short_side = min(config.data.image_height, config.data.image_width)
        intrinsics = Path(args.intrinsics) if args.intrinsics else None
        items = localize.read_items(paths, intrinsics, args.focal, model.default_K)
        results = localize.localize_items(
            model.network,
            items,
            alpha=config.selection.alpha if args.alpha is None else args.alpha,
            pnp_config=config.pnp,
            shifts=config.selection.view_shifts,
            batch_size=args.batch or config.eval.batch_size,
            short_side=short_side,
            patch_size=config.model.patch_size,
            total=len(paths),
            progress=not args.quiet,
        )
        out = open(args.out, "w") if args.out else sys.stdout  # noqa: SIM115 - stdout stays open
        done = []
        try:
            print(localize.header(args.format), file=out)
            for index, result in enumerate(results):
                print(localize.format_line(result, index, args.format), file=out, flush=True)
                done.append(result)
        finally:
            if args.out:
                out.close()
        localized = sum(r.success for r in done)
        print(f"localize: {localized} of {len(done)} images localized", file=sys.stderr)
        if args.figure:
            if model.cameras is None:
                print(f"localize: no figure: no training cameras ({model.note})", file=sys.stderr)
            else:
                from sgl_jax import figures

                path = figures.plot_localized(
                    model.cameras,
                    [r.cam_to_world for r in done if r.success],
                    args.figure,
                    title=f"{len(done)} images, {localized} localized",
                )
                print(f"localize: wrote {path}", file=sys.stderr)
        return 0

    return common.run("localize", body, args.debug)
