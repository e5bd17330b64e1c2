"""``bin/export``: a trained workdir as a portable artifact (``jax.export`` StableHLO).

    bin/export WORKDIR OUT [--platforms cpu,cuda] [--scene NAME] [--data-root DIR]

Writes OUT/forward.jax, weights.npz, export.json (and cameras.npy); ``sgl_jax.export.load(OUT)``
gives ``localize(image, K)``. Exit status 2 on an unusable workdir or a failed export.
"""

from __future__ import annotations

import argparse
import sys

from sgl_jax import evaluate, export
from sgl_jax.cli import common


def main(argv: list[str] | None = None) -> int:
    """Runs ``bin/export``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="export", description=__doc__.split("\n")[0])
    parser.add_argument("workdir", help="training workdir or params directory")
    parser.add_argument("out", help="export directory to write")
    parser.add_argument(
        "--platforms", default="cpu,cuda", help="jax.export lowering targets (comma-separated)"
    )
    parser.add_argument("--scene", default=None, help="the workdir's scene (default: its name)")
    parser.add_argument("--data-root", default=None, help="default: $SGL_DATA, else ./data")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    if not platforms:
        parser.error("--platforms names no platform")

    def body() -> int:
        out, note = export.export_run(
            args.workdir, args.out, scene=args.scene, data_root=args.data_root, platforms=platforms
        )
        if note:
            print(f"export: {note}", file=sys.stderr)
        print(f"export: wrote {out} (platforms {', '.join(platforms)})")
        return 0

    bad = (evaluate.EvaluationError, export.ExportError)
    return common.run("export", body, args.debug, bad_input=bad)
