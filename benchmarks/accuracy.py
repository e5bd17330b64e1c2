"""Accuracy experiments: ``python -m benchmarks.accuracy --scene NAME --name RUN [...]``.

One experiment = one training run and its measurement, always the same way, so that rows of
``docs/ACCURACY.md`` compare: train (``sgl_jax.train.train``, the code ``bin/train`` runs, with
``train.eval_every`` rows in ``metrics.jsonl``), then on the test split an alpha sweep
(``evaluate.sweep_alpha``, median cm / deg, % within 5 cm / 5 deg and 2 cm / 2 deg, failures)
and the kept points' errors per alpha (``diagnose.kept_point_curve``), the test error by
distance to the nearest training view (``evaluate.error_by_view_distance``), and on every
``--diagnose-every``-th training and test frame the pose-error split of
``diagnose.diagnose_frames`` (``bin/eval --diagnose``). Writes
``benchmarks/results/accuracy/RUN.json`` with the command, the commit when it started (the code
it imported), CPU and wall times.
``--kept-points`` / ``--inliers`` measure one part again on a finished run, into its file;
``--table`` prints the Markdown rows of every result file instead.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import timing
from sgl_jax.runtime import configure_xla_for_cpu

RESULTS = Path(__file__).parent / "results" / "accuracy"
SWEEP = (0.0, 0.2, 0.4, 0.6, 0.7, 0.8, 0.9)


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _last_train_row(workdir: Path, stage: int) -> dict:
    if not (workdir / "metrics.jsonl").exists():  # a params directory of --no-train
        return {}
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("event", "train") == "train" and r["stage"] == stage]
    return rows[-1] if rows else {}


def run(args: argparse.Namespace) -> dict:
    from sgl_jax import diagnose, evaluate
    from sgl_jax import train as train_lib
    from sgl_jax.cli import train as train_cli

    commit = _commit()  # the code this run imports, before anything is committed beside it
    workdir = Path(args.workdir or Path("runs") / "acc" / args.name)
    again = args.kept_points or args.inliers
    if workdir.exists() and not (args.reuse or args.no_train or args.resume or again):
        raise SystemExit(f"{workdir} exists; pick another --name or pass --reuse")
    overrides = list(args.overrides)
    if args.eval_every:
        overrides += [
            f"train.eval_every={args.eval_every}",
            f"train.eval_frames={args.eval_frames}",
        ]
    if again or args.no_train:  # the finished run's config, and its scene with it
        params, config = evaluate.load_run(workdir, overrides)
        scene = train_cli.prepare_scene(args.scene, args.data_root, False, config.data)
    else:
        scene, config = train_cli.open_run(
            args.scene,
            args.data_root,
            workdir,
            preset=args.preset,
            steps=args.steps,
            resume=False,
            overrides=tuple(overrides),
            progress=False,
        )
    train_cli.check_bad_frames(scene, config)
    if again:
        return _measure_again(args, scene, params, config, commit)
    if args.no_train:  # measure a finished run again (e.g. with other test-time settings)
        train_s, rates = None, {}
    else:
        started = time.perf_counter()
        result = train_lib.train(config, scene, workdir, progress=False, resume=args.resume)
        train_s, rates = time.perf_counter() - started, result.steps_per_second
        params = result.state.params
    test = scene.split("test")
    preset_alpha = config.selection.alpha
    alphas = sorted({*SWEEP, preset_alpha})
    sweep = evaluate.sweep_alpha(params, test, alphas, config, progress=False)
    kept = diagnose.kept_point_curve(params, test, config, list(SWEEP), progress=False)
    diagnoses = {
        split: diagnose.diagnose_frames(
            params, scene.split(split), config, every=args.diagnose_every, progress=False
        )["summary"]
        for split in ("train", "test")
    }
    choice = {
        split: diagnose.pixel_choice(
            params, scene.split(split), config, every=args.diagnose_every, progress=False
        )
        for split in ("train", "test")
    }
    at_alpha = next(r for r in sweep["results"] if r["alpha"] == preset_alpha)
    train_poses = scene.split("train").cam_to_world
    by_distance = evaluate.error_by_view_distance(at_alpha, train_poses)
    probes = _probes(args, params, config) if args.probes else None
    return {
        "name": args.name,
        "command": "python -m benchmarks.accuracy " + shlex.join(sys.argv[1:]),
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpu": {k: v for k, v in timing.cpu_info().items() if k != "flags"},
        "scene": args.scene,
        "overrides": overrides,
        "steps": [config.train.stage1_steps, config.train.stage2_steps],
        "train_s": train_s,
        "steps_per_second": rates,
        "stage1_end": _last_train_row(workdir, 1),
        "alpha": preset_alpha,
        "test": at_alpha["summary"],
        "by_view_distance": by_distance,
        "sweep": [{"alpha": r["alpha"], **r["summary"]} for r in sweep["results"]],
        "kept_points": kept,
        "diagnose": diagnoses,
        "pixel_choice": choice,
        "probes": probes,
    }


def _probes(args: argparse.Namespace, params, config) -> dict:
    """Test medians of the synthetic scene's probes (``synthetic.make_scene(probe=...)``: only
    new viewpoints, only new lighting, neither) at the run's alpha, rendered from the scene's
    own ``scene.json`` (config and seed) into a temporary folder."""
    import tempfile

    from sgl_jax import data, evaluate
    from sgl_jax.data import synthetic

    if args.scene != "synthetic":
        raise SystemExit("--probes needs --scene synthetic")
    folder = data.data_root(args.data_root) / "synthetic"
    meta = json.loads((folder / synthetic.META_FILE).read_text())
    scene_config = synthetic.SyntheticSceneConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items()}
    )
    results = {}
    with tempfile.TemporaryDirectory() as root:
        for probe in synthetic.PROBES[1:]:
            out = Path(root) / probe
            synthetic.make_scene(out, scene_config, meta["seed"], progress=False, probe=probe)
            frames = data.open_scene(str(out)).split("test")
            result = evaluate.evaluate_scene(params, frames, config, progress=False)
            results[probe] = result["summary"]
    return results


def _finite(value):
    """``value`` with every non-finite float as None (strict JSON; read back as a failure)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _or_inf(value) -> float:
    return math.inf if value is None else value


def _fmt(value, spec=".1f") -> str:
    if value is None:
        return "-"
    return "inf" if value == float("inf") else format(value, spec)


def table() -> str:
    """Markdown rows of every result file, oldest first."""
    lines = [
        "| run | steps | train s | stage-1 end: coord cm / keypoint px / gap px | "
        "test at alpha: cm / deg / % 5cm5deg / fails | best sweep alpha: cm / deg | "
        "kept-point cm at alpha 0 -> 0.9 | diagnose train sgl / perfect-conf cm | commit |",
        "|---|---|---:|---|---|---|---|---|---|",
    ]
    rows = [json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))]
    rows = [r for r in rows if "sweep" in r]  # other scripts' results share the folder
    for r in sorted(rows, key=lambda r: r["date"]):
        s1, test = r["stage1_end"], r["test"]
        best = min(r["sweep"], key=lambda x: _or_inf(x["median_translation_cm"]))
        kept = " / ".join(_fmt(k["median_cm"]) for k in r["kept_points"])
        interval = r["kept_points"][-1].get("change_cm_interval")
        if interval:  # the last alpha's change from the first, 90 % frame bootstrap
            kept += f" (change {interval[0]:+.2f} .. {interval[1]:+.2f})"
        diag = r["diagnose"]["train"]
        lines.append(
            f"| {r['name']} | {r['steps'][0]}+{r['steps'][1]} | {_fmt(r['train_s'], '.0f')} | "
            f"{_fmt(s1.get('coord_err_cm_median'))} / {_fmt(s1.get('keypoint_px_median'), '.2f')}"
            f" / {_fmt(s1.get('keypoint_gap_px_median'), '.2f')} | "
            f"{_fmt(test['median_translation_cm'])} / {_fmt(test['median_rotation_deg'], '.2f')}"
            f" / {_fmt(test['within_5cm_5deg'])} / {test['failures']} (a={r['alpha']:g}) | "
            f"{_fmt(best['median_translation_cm'])} / {_fmt(best['median_rotation_deg'], '.2f')}"
            f" (a={best['alpha']:g}) | {kept} | "
            f"{_fmt(diag['sgl']['median_translation_cm'])} / "
            f"{_fmt(diag['nearest_pixel']['median_translation_cm'])} | {r['commit']} |"
        )
    return "\n".join(lines)


def _measure_again(args, scene, params, config, commit: str) -> dict:
    """The result file of ``--name`` with one measurement taken again on the finished run:
    ``--kept-points`` its ``kept_points`` (e.g. to add the change intervals to a result that
    predates them), ``--inliers`` the test diagnosis on every frame, per frame (``inliers``:
    the share of kept patches within the inlier threshold, RANSAC's inliers, the pose)."""
    from sgl_jax import diagnose

    path = RESULTS / f"{args.name}.json"
    if not path.exists():
        raise SystemExit(f"{path} does not exist: measuring again needs the run's result")
    record = json.loads(path.read_text())
    test = scene.split("test")
    if args.kept_points:
        key = "kept_points"
        record[key] = diagnose.kept_point_curve(params, test, config, list(SWEEP), progress=False)
        print(diagnose.format_kept_points(args.name, record[key]), end="")
    else:
        key = "inliers"
        record[key] = diagnose.diagnose_frames(params, test, config, progress=False)
        print(diagnose.format_diagnosis(args.name, "test", record[key]), end="")
    record[f"{key}_measured"] = {
        "command": "python -m benchmarks.accuracy " + shlex.join(sys.argv[1:]),
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="synthetic")
    parser.add_argument("--name", help="result name (runs/acc/NAME, results/accuracy/NAME.json)")
    parser.add_argument("--preset", default="cpu", choices=("cpu", "paper"))
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--data-root", default=None)
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--reuse", action="store_true", help="train into an existing workdir")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the workdir's newest checkpoint (e.g. a finished stage 1 + stage 2 steps)",
    )
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument(
        "--no-train", action="store_true", help="measure the finished run in --workdir"
    )
    parser.add_argument(
        "--kept-points",
        action="store_true",
        help="with --workdir: measure only the kept points' curve again, into NAME.json",
    )
    parser.add_argument(
        "--inliers",
        action="store_true",
        help="with --workdir: measure the test diagnosis per frame (inlier shares) into NAME.json",
    )
    parser.add_argument("--eval-every", type=int, default=0)
    parser.add_argument("--eval-frames", type=int, default=20)
    parser.add_argument("--diagnose-every", type=int, default=5)
    parser.add_argument(
        "--probes",
        action="store_true",
        help="synthetic scene: also test on new-view / new-light / seen probe splits",
    )
    parser.add_argument("--table", action="store_true", help="print the rows of all results")
    args = parser.parse_args(argv)
    if args.table:
        print(table())
        return 0
    if not args.name:
        parser.error("--name is required")
    configure_xla_for_cpu()
    record = run(args)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{args.name}.json"
    path.write_text(json.dumps(_finite(record), indent=1) + "\n")
    print(table().splitlines()[0])
    print(next(line for line in table().splitlines() if line.startswith(f"| {args.name} |")))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
