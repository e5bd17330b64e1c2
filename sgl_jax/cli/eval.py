"""``bin/eval`` / ``sgl-eval``: evaluate trained scenes (per-frame errors, Table 1, figures).

    bin/eval --scene chess --workdir runs/chess [--data-root data] [--json out.json]
             [--alpha 0.8 | --alpha-sweep 0.5:0.99:0.05] [--figures DIR] [--batch 8]
             [--skip-bad-frames] [--set pnp.iterations=2000] [--poses pgt FILE]
             [--diagnose [train|test]] [--diagnose-every N] [--debug]
    bin/eval --scene chess --workdir runs/chess --scene fire --workdir runs/fire  (table rows)
    bin/eval --merge runs/chess/eval/chess.json runs/fire/eval/fire.json          (table only)
    bin/eval --scene chess --baseline sift [--set baseline.train_every=5]  (classical pipeline)
    bin/eval --scene chess --workdir runs/chess --baseline sift        (SGL and it side by side)

Each --scene pairs with the --workdir at the same position. Per scene a JSON (per-frame
results + "summary") is written to --json (one scene) or <workdir>/eval/<scene>.json; the
Markdown table (paper Table 1 layout, paper's SGL numbers as a reference column) is printed
and written to --table (default: beside the first JSON, table.md). A test frame that cannot be
loaded is a failure of that frame (--skip-bad-frames: left out); both are named. --baseline
sift adds the classical pipeline's row per scene (SIFT + depth or SfM points + PnP,
sgl_jax.baseline); its JSON goes beside SGL's as <scene>_sift.json, or without --workdir to
--json or runs/baseline/<scene>_sift.json. Each scene also gets its test error by camera
distance to the nearest training view (five equal groups of frames, printed and stored as the
JSON's "by_view_distance"): where it grows with the distance, the model extrapolates badly.
Exit status 2 on bad input.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sgl_jax import baseline, diagnose, evaluate, metrics
from sgl_jax import config as config_lib
from sgl_jax.cli import common
from sgl_jax.data.pgt import add_poses_argument

VIEW_DISTANCE_BINS = 5  # test frames in five equal groups by distance to the training views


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
    parser.add_argument(
        "--baseline",
        choices=baseline.METHODS,
        default=None,
        help="also (or, without --workdir, only) run this classical pipeline per scene",
    )
    add_poses_argument(parser)
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    if args.merge and args.scene:
        parser.error("--merge tabulates existing results; do not combine it with --scene")
    if not args.merge and not args.scene:
        parser.error("give --scene NAME --workdir DIR (or --merge JSON...)")
    if args.baseline and args.merge:
        parser.error("--baseline runs the classical pipeline; --merge only tabulates JSONs")
    if args.baseline and not args.workdir:
        sgl_only = [flag for flag in ("alpha", "alpha_sweep", "diagnose") if getattr(args, flag)]
        if sgl_only:
            parser.error(f"--{sgl_only[0].replace('_', '-')} needs an SGL run (--workdir)")
    elif len(args.scene) != len(args.workdir):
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
        # "Confidence means reliability": what each alpha keeps, next to the poses it gives.
        output["kept_points"] = diagnose.kept_point_curve(
            params, frames, config, alphas, progress=not args.quiet
        )
    else:
        output = evaluate.evaluate_scene(params, frames, config, alpha=args.alpha, **common)
        results = [output]
    shown = next((r for r in results if r["alpha"] == config.selection.alpha), results[0])
    by_distance = _add_error_by_view_distance(output, shown, scene)
    default = Path(workdir) / "eval" / f"{Path(scene_name).name}.json"
    path = Path(args.json) if args.json else default
    evaluate.write_json(output, path)
    print(f"{scene_name}: wrote {path}")
    if args.alpha_sweep:
        print(diagnose.format_kept_points(scene_name, output["kept_points"]), end="")
    if by_distance is not None:
        print(metrics.format_error_by_distance(scene_name, by_distance), end="")
    evaluate.print_bad_frames(results[0], scene_name)
    if args.figures:
        figure_dir = Path(args.figures)
        if args.alpha_sweep:
            print(f"  {evaluate.write_sweep_figure(output, figure_dir)}")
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
    return results, path, config


def _add_error_by_view_distance(output: dict, result: dict, scene) -> dict | None:
    """``result``'s error by distance to the nearest training view, stored in ``output`` as
    ``by_view_distance``; None (nothing stored) without training poses or enough frames."""
    train_poses = scene.split("train").cam_to_world
    if not len(train_poses) or len(result["frames"]) < VIEW_DISTANCE_BINS:
        return None
    by_distance = evaluate.error_by_view_distance(result, train_poses, VIEW_DISTANCE_BINS)
    output["by_view_distance"] = {"alpha": result["alpha"], **by_distance}
    return by_distance


def baseline_one(args, scene_name, config, sgl_path):
    """The classical pipeline's result on one scene, written beside SGL's JSON (or alone)."""
    scene, _ = evaluate.open_test_frames(
        scene_name, args.data_root, config, args.skip_bad_frames, args.poses
    )
    result = baseline.evaluate_baseline(
        scene,
        config,
        method=args.baseline,
        skip_bad_frames=args.skip_bad_frames,
        name=scene_name,
        progress=not args.quiet,
    )
    by_distance = _add_error_by_view_distance(result, result, scene)
    stem = Path(scene_name).name
    if sgl_path is not None:
        path = sgl_path.with_name(f"{sgl_path.stem}_{args.baseline}.json")
    else:
        path = Path(args.json or Path("runs") / "baseline" / f"{stem}_{args.baseline}.json")
    evaluate.write_json(result, path)
    print(f"{scene_name}: wrote {path} ({args.baseline} baseline)")
    if by_distance is not None:
        print(
            metrics.format_error_by_distance(f"{scene_name} ({args.baseline})", by_distance), end=""
        )
    evaluate.print_bad_frames(result, scene_name)
    if args.figures:
        for figure in evaluate.write_figures(result, [], None, config, args.figures):
            print(f"  {figure}")
    return result, path


def _evaluate(args: argparse.Namespace) -> int:
    results, paths = [], []
    if args.merge:
        for path in args.merge:
            results += evaluate.load_results(path)
        paths = [Path(p) for p in args.merge]
    for position, scene_name in enumerate(args.scene):
        sgl_path = None
        if args.workdir:
            workdir = args.workdir[position]
            scene_results, sgl_path, config = evaluate_one(args, scene_name, workdir)
            results += scene_results
            paths.append(sgl_path)
        else:  # --baseline without --workdir (parse_args checks)
            preset = config_lib.load_preset(args.dataset or "7scenes", "paper")
            config = config_lib.override(preset, args.set)
        if args.baseline:
            result, path = baseline_one(args, scene_name, config, sgl_path)
            results.append(result)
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
