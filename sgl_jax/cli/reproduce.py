"""``bin/reproduce``: the paper's Table 1 or ablation table, trained and evaluated cell by cell.

    bin/reproduce --table sota|ablation [--scenes chess,fire,...] [--cells s4,s2,...]
                  [--data-root DIR] [--preset cpu|paper] [--workdir runs/reproduce]
                  [--set key=value ...] [--dry-run]

Each cell trains and evaluates in ``WORKDIR/<column>/<scene>``; ``WORKDIR/tables.md`` (the
paper's layout, their numbers beside ours) and ``WORKDIR/cells.json`` (per cell the command,
config, wall time, metrics, failures) are rewritten after every cell. Finished cells are
skipped on a rerun. Exit status 0 when every cell is done, 1 when one failed, 2 on bad input.
"""

from __future__ import annotations

import argparse

from sgl_jax import reproduce
from sgl_jax.cli import common


def main(argv: list[str] | None = None) -> int:
    """Runs ``bin/reproduce``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="reproduce", description=__doc__.split("\n")[0])
    parser.add_argument("--table", required=True, choices=reproduce.TABLES)
    parser.add_argument("--scenes", default=None, help="comma-separated (default: the table's)")
    parser.add_argument(
        "--cells", default=None, help=f"columns to run, comma-separated: {list(reproduce.COLUMNS)}"
    )
    parser.add_argument("--data-root", default=None, help="default: $SGL_DATA, else ./data")
    parser.add_argument(
        "--preset",
        choices=("cpu", "paper"),
        default=None,
        help="default: cpu on a CPU-only machine, paper with a GPU/TPU",
    )
    parser.add_argument("--workdir", default="runs/reproduce", help="root of the cells' workdirs")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    scenes = args.scenes.split(",") if args.scenes else reproduce.DEFAULT_SCENES[args.table]
    scenes = [s.strip() for s in scenes if s.strip()]
    if not scenes:
        parser.error("--scenes names no scene")

    def body() -> int:
        preset = args.preset
        if preset is None:
            import jax

            preset = "cpu" if jax.default_backend() == "cpu" else "paper"
        cells = reproduce.plan(
            args.table,
            scenes,
            args.workdir,
            preset=preset,
            data_root=args.data_root,
            overrides=args.overrides,
            cells=args.cells.split(",") if args.cells else None,
        )
        if args.dry_run:
            for cell in cells:
                done = " (done, would be skipped)" if reproduce.finished(cell) else ""
                print(cell.command + done)
            return 0
        records = reproduce.reproduce(
            args.table,
            cells,
            args.workdir,
            preset=preset,
            data_root=args.data_root,
            progress=not args.quiet,
        )
        failed = [r for r in records.values() if r["status"] != "done"]
        print(
            f"reproduce: {len(records) - len(failed)} of {len(records)} cells done; "
            f"wrote {args.workdir}/tables.md and cells.json"
        )
        return 1 if failed else 0

    return common.run("reproduce", body, args.debug)
