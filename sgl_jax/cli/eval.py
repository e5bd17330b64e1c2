"""``bin/eval`` / ``sgl-eval``: evaluate trained scenes (per-frame errors, Table 1, figures).

    bin/eval --scene chess --workdir runs/chess [--data-root data] [--json out.json]
             [--alpha 0.8 | --alpha-sweep 0.5:0.99:0.05] [--figures DIR] [--batch 8]
             [--skip-bad-frames] [--set pnp.iterations=2000] [--poses pgt FILE]
             [--diagnose [train|test]] [--diagnose-every N] [--debug]
    bin/eval --scene chess --workdir runs/chess --scene fire --workdir runs/fire  (table rows)
    bin/eval --merge runs/chess/eval/chess.json runs/fire/eval/fire.json          (table only)

Each --scene pairs with the --workdir at the same position. Per scene a JSON (per-frame
results + "summary") is written to --json (one scene) or <workdir>/eval/<scene>.json; the
Markdown table (paper Table 1 layout, paper's SGL numbers as a reference column) is printed
and written to --table (default: beside the first JSON, table.md). A test frame that cannot be
loaded is a failure of that frame (--skip-bad-frames: left out); both are named. Exit status 2
on bad input.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sgl_jax import diagnose, evaluate, metrics
from sgl_jax.cli import common
from sgl_jax.data.pgt import add_poses_argument


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scene", action="append", default=[], help="scene name (repeatable)")
    parser.add_argument(
        "--workdir", action="append", default=[], help="training workdir or params dir"
    )
    parser.add_argument("--data-root", default=None, help="data root (else $SGL_DATA, ./data)")
    parser.add_argument("--json", default=None, help="result JSON path (one scene only)")
    parser.add_argument("--table", default=None, help="Markdown table path")
    parser.add_argument("--alpha", type=float, default=None, help="confidence ratio alpha")
    parser.add_argument("--alpha-sweep", default=None, metavar="A:B:STEP")
    parser.add_argument("--figures", default=None, metavar="DIR", help="write PNG figures here")
    parser.add_argument("--batch", type=int, default=None, help="images per network batch")
    parser.add_argument(
        "--skip-bad-frames",
        action="store_true",
        help="leave unloadable test frames out (default: each is a failed frame)",
    )
    parser.add_argument("--dataset", default=None, help="preset when the workdir has no config")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--merge", nargs="+", default=[], metavar="JSON", help="tabulate JSONs")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--diagnose",
        nargs="?",
        const="test",
        choices=("train", "test"),
        default=None,
        metavar="SPLIT",
        help="also localize SPLIT (default test) with oracle pixels / true points",
    )
    parser.add_argument("--diagnose-every", type=int, default=1, metavar="N", help="every Nth")
    add_poses_argument(parser)
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    if args.merge and args.scene:
        parser.error("--merge tabulates existing results; do not combine it with --scene")
    if not args.merge and not args.scene:
        parser.error("give --scene NAME --workdir DIR (or --merge JSON...)")
    if len(args.scene) != len(args.workdir):
        parser.error(f"{len(args.scene)} --scene but {len(args.workdir)} --workdir; pair them")
    if args.json and len(args.scene) > 1:
        parser.error("--json names one file; with several scenes each goes to <workdir>/eval/")
    if args.alpha is not None and args.alpha_sweep:
        parser.error("--alpha and --alpha-sweep exclude each other")
    return args


def evaluate_one(args, scene_name, workdir):
    params, config = evaluate.load_run(workdir, args.set, args.dataset)
    scene, frames = evaluate.open_test_frames(
        scene_name, args.data_root, config, args.skip_bad_frames, args.poses
    )
    common = dict(
        batch_size=args.batch,
        skip_bad_frames=args.skip_bad_frames,
        name=scene_name,
        progress=not args.quiet,
    )
    if args.alpha_sweep:
        alphas = evaluate.parse_sweep(args.alpha_sweep)
        output = evaluate.sweep_alpha(params, frames, alphas, config, **common)
        results = output["results"]
    else:
        output = evaluate.evaluate_scene(params, frames, config, alpha=args.alpha, **common)
        results = [output]
    default = Path(workdir) / "eval" / f"{Path(scene_name).name}.json"
    path = Path(args.json) if args.json else default
    evaluate.write_json(output, path)
    print(f"{scene_name}: wrote {path}")
    evaluate.print_bad_frames(results[0], scene_name)
    if args.figures:
        figure_dir = Path(args.figures)
        if args.alpha_sweep:
            print(f"  {evaluate.write_sweep_figure(output, figure_dir)}")
        shown = next((r for r in results if r["alpha"] == config.selection.alpha), results[0])
        for figure in evaluate.write_figures(shown, frames, params, config, figure_dir):
            print(f"  {figure}")
    if args.diagnose:
        split = frames if args.diagnose == "test" else scene.split(args.diagnose)
        diagnosis = diagnose.diagnose_frames(
            params,
            split,
            config,
            alpha=args.alpha,
            every=args.diagnose_every,
            progress=not args.quiet,
        )
        diagnosis_path = path.with_name(f"{path.stem}_diagnosis_{args.diagnose}.json")
        evaluate.write_json(diagnosis, diagnosis_path)
        print(diagnose.format_diagnosis(scene_name, args.diagnose, diagnosis), end="")
        print(f"{scene_name}: wrote {diagnosis_path}")
    return results, path


def _evaluate(args: argparse.Namespace) -> int:
    results, paths = [], []
    if args.merge:
        for path in args.merge:
            results += evaluate.load_results(path)
        paths = [Path(p) for p in args.merge]
    for scene_name, workdir in zip(args.scene, args.workdir, strict=True):
        scene_results, path = evaluate_one(args, scene_name, workdir)
        results += scene_results
        paths.append(path)
    table = metrics.format_table(results)
    table_path = Path(args.table) if args.table else paths[0].parent / "table.md"
    table_path.parent.mkdir(parents=True, exist_ok=True)
    table_path.write_text(table)
    print(table, end="")
    print(f"wrote {table_path}")
    return common.EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """``bin/eval``: evaluate scenes and write their table; returns the exit code."""
    args = parse_args(argv)
    return common.run(
        "eval", lambda: _evaluate(args), args.debug, bad_input=(evaluate.EvaluationError,)
    )
