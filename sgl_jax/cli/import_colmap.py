"""``bin/import-colmap`` / ``sgl-import-colmap``: import a COLMAP sparse model and its images
as a DSAC*/ACE-layout scene.

    bin/import-colmap MODEL_DIR IMAGES_DIR OUT [--test-every N | --test-list FILE]
                      [--short-side PX] [--skip-bad-frames] [--debug]

MODEL_DIR holds cameras/images/points3D (.bin or .txt). Distorted cameras (SIMPLE_RADIAL,
RADIAL, OPENCV, FULL_OPENCV) are undistorted to pinhole. The split: by default every 8th image
in name order (0, 8, 16, ...) is a test image, the LLFF / NeRF convention; --test-every N or a
--test-list file changes it, and the split made is printed. OUT/train|test/{rgb,poses,
calibration,sparse}/ is then read by open_scene, bin/check-data, bin/train and bin/eval.
"""

from __future__ import annotations

import argparse
import sys

from sgl_jax.cli import common
from sgl_jax.data.colmap_import import import_colmap
from sgl_jax.data.colmap_scene import DEFAULT_TEST_EVERY
from sgl_jax.data.records import Problems

SHOWN_NAMES = 10  # test image names printed in full before "..."


def split_line(written: dict[str, list[str]], rule: str) -> str:
    """``split (RULE): T train, N test; test: a, b, ...`` of :func:`import_colmap`'s names."""
    test = written.get("test", [])
    shown = ", ".join(test[:SHOWN_NAMES]) + (", ..." if len(test) > SHOWN_NAMES else "")
    return f"split ({rule}): {len(written.get('train', []))} train, {len(test)} test" + (
        f"; test: {shown}" if test else ""
    )


def main(argv: list[str] | None = None) -> int:
    """``bin/import-colmap``: write the scene and print the split; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="import-colmap",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("model_dir", help="COLMAP model folder (e.g. sparse/0)")
    parser.add_argument("images_dir", help="folder the model's image names are relative to")
    parser.add_argument("out", help="scene folder to write (DSAC*/ACE layout)")
    split = parser.add_mutually_exclusive_group()
    split.add_argument(
        "--test-every",
        type=int,
        metavar="N",
        help=f"images 0, N, 2N, ... (in name order) are test (default {DEFAULT_TEST_EVERY})",
    )
    split.add_argument(
        "--test-list", metavar="FILE", help="file naming the test images, one a line"
    )
    parser.add_argument(
        "--short-side",
        type=int,
        metavar="PX",
        help="resize so the short side has PX pixels (K and observations scaled); default: keep",
    )
    parser.add_argument("--skip-bad-frames", action="store_true", help="drop missing images")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    if args.test_list is None and args.test_every is None:
        args.test_every = DEFAULT_TEST_EVERY
    every = args.test_every
    rule = (
        f"test list {args.test_list}"
        if args.test_list
        else (f"images 0, {every}, {2 * every}, ... in name order are test")
    )

    def body() -> int:
        problems = Problems(skip=args.skip_bad_frames)
        written = import_colmap(
            args.model_dir,
            args.images_dir,
            args.out,
            problems,
            test_every=args.test_every,
            test_list=args.test_list,
            short_side=args.short_side,
        )
        for path, problem in problems.found:
            print(f"skipped {path}: {problem}", file=sys.stderr)
        print(split_line(written, rule))
        print(
            f"wrote {args.out}: {len(written['train'])} train, {len(written['test'])} test frames"
        )
        return common.EXIT_OK

    return common.run("import-colmap", body, args.debug)
