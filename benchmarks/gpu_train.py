"""GPU training run (the second half of ``benchmarks/gpu.sh``): a short stage 1 of the paper
preset on the synthetic full scene with test evaluations every ``--eval-every`` steps, inside a
wall-clock budget, summarised into one JSON.

Renders the scene (``bin/make-scene --preset full``, fewer frames than the preset's 700 so that
it fits the budget), runs ``bin/train --preset paper --no-eval`` with
``train.stage1_steps``/``train.stage2_steps=0``/``train.eval_every``/``train.eval_frames`` set,
under a timeout, then reads ``<workdir>/metrics.jsonl`` (whatever the run wrote, also when the
timeout stopped it) and merges ``{"stage1_run": ...}`` into ``--json`` (created if absent).
The same code runs on CPU with tiny settings (``tests/test_benchmarks.py``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# (cm, deg) median targets reported as the first evaluation that reaches them.
TARGETS = ((10.0, 5.0), (5.0, 2.0))


def read_metrics(path: Path) -> tuple[list[dict], list[dict]]:
    """Training and evaluation rows of a ``metrics.jsonl`` (a row without ``event`` is a
    training row: files written before evaluations existed)."""
    train_rows, eval_rows = [], []
    if not path.is_file():
        return train_rows, eval_rows
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        (eval_rows if row.get("event") == "eval" else train_rows).append(row)
    return train_rows, eval_rows


def wall_of(row: dict, start_time: float | None) -> float | None:
    """Seconds since the run began: ``wall_s``, else derived from the unix ``time``."""
    if "wall_s" in row:
        return float(row["wall_s"])
    if start_time is not None and "time" in row:
        return float(row["time"]) - start_time
    return None


def _median(row: dict, key: str) -> float:
    """An evaluation row's median; infinite where it has none (null: every frame failed)."""
    value = row.get(key)
    return float("inf") if value is None else float(value)


def summarise(train_rows: list[dict], eval_rows: list[dict], start_time: float) -> dict:
    """Steps reached, the logged stage-1 rate, the evaluations and time to each target
    (``train_s``: seconds without the evaluations, where the loop logs it)."""
    last = train_rows[-1] if train_rows else {}
    reached = {}
    for cm, deg in TARGETS:
        hit = next(
            (
                r
                for r in eval_rows
                if _median(r, "test_median_cm") <= cm and _median(r, "test_median_deg") <= deg
            ),
            None,
        )
        reached[f"{cm:g}cm_{deg:g}deg"] = (
            None
            if hit is None
            else {
                "step": hit["step"],
                "wall_s": wall_of(hit, start_time),
                "train_s": hit.get("train_s"),
            }
        )
    keys = (
        "step",
        "wall_s",
        "train_s",
        "test_median_cm",
        "test_median_deg",
        "test_within_5cm_5deg",
        "test_within_2cm_2deg",
        "test_failures",
        "test_frames",
    )
    evaluations = [
        {k: (wall_of(r, start_time) if k == "wall_s" else r.get(k)) for k in keys}
        for r in eval_rows
    ]
    return {
        "steps_done": last.get("step", 0),
        "steps_per_second": last.get("steps_per_second"),
        "last_loss": last.get("loss"),
        "evaluations": evaluations,
        "first_reached": reached,
    }


def run(command: list[str], timeout_s: float, log: Path) -> dict:
    """Runs ``command`` (output to ``log``) with a timeout; its exit code, seconds and whether
    it timed out."""
    start = time.perf_counter()
    with log.open("w") as out:
        try:
            code = subprocess.run(
                command, stdout=out, stderr=subprocess.STDOUT, timeout=max(timeout_s, 1.0)
            ).returncode
            timed_out = False
        except subprocess.TimeoutExpired:
            code, timed_out = None, True
    return {"returncode": code, "timed_out": timed_out, "seconds": time.perf_counter() - start}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", type=Path, required=True, help="merge the results into it")
    parser.add_argument("--workdir", type=Path, help="scene and run folder (default: temporary)")
    parser.add_argument("--budget-s", type=float, default=150.0, help="render + train seconds")
    parser.add_argument("--scene-preset", default="full", help="bin/make-scene --preset")
    parser.add_argument("--train-frames", type=int, default=60, help="per training sequence")
    parser.add_argument("--test-frames", type=int, default=40, help="per test sequence")
    parser.add_argument("--preset", default="paper", help="bin/train --preset")
    parser.add_argument("--steps", type=int, default=1500, help="stage-1 steps")
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--eval-frames", type=int, default=40)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    args = parser.parse_args(argv)
    if min(args.steps, args.eval_every, args.train_frames, args.test_frames) < 1:
        print("gpu_train: --steps, --eval-every and the frame counts must be >= 1", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="sgl-gpu-train-") as scratch:
        workdir = args.workdir or Path(scratch)
        workdir.mkdir(parents=True, exist_ok=True)
        # Named "synthetic" under the data root, so that bin/train takes the synthetic presets.
        scene, rundir = workdir / "synthetic", workdir / "run"
        start = time.perf_counter()
        render = [sys.executable, str(ROOT / "bin" / "make-scene"), str(scene)]
        render += ["--preset", args.scene_preset, "--train-frames", str(args.train_frames)]
        render += ["--test-frames", str(args.test_frames)]
        rendered = run(render, args.budget_s, workdir / "make-scene.log")
        train = [sys.executable, str(ROOT / "bin" / "train"), "--scene", scene.name]
        train += ["--data-root", str(workdir)]
        train += ["--workdir", str(rundir), "--preset", args.preset, "--no-eval"]
        settings = [
            f"train.stage1_steps={args.steps}",
            "train.stage2_steps=0",
            f"train.eval_every={args.eval_every}",
            f"train.eval_frames={args.eval_frames}",
            *args.overrides,
        ]
        for setting in settings:
            train += ["--set", setting]
        train_start = time.time()
        remaining = args.budget_s - (time.perf_counter() - start)
        trained = (
            run(train, remaining, workdir / "train.log")
            if rendered["returncode"] == 0
            else {"returncode": None, "timed_out": False, "seconds": 0.0, "skipped": "render"}
        )
        train_rows, eval_rows = read_metrics(rundir / "metrics.jsonl")
        log_tail = (workdir / "train.log").read_text()[-2000:] if trained["seconds"] else ""
        report = {
            "command": {"render": render, "train": train},
            "render": rendered,
            "train": trained,
            **summarise(train_rows, eval_rows, train_start),
            "train_rows": [
                {k: r.get(k) for k in ("step", "wall_s", "loss", "steps_per_second")}
                for r in train_rows
            ],
            "train_log_tail": log_tail,
        }
    merged = json.loads(args.json.read_text()) if args.json.is_file() else {}
    merged["stage1_run"] = report
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(merged, indent=2) + "\n")
    reached = ", ".join(f"{k}: {v}" for k, v in report["first_reached"].items())
    print(
        f"stage 1: {report['steps_done']} steps, {report['steps_per_second']} steps/s, "
        f"{len(eval_rows)} evaluations; first reached {reached}; wrote {args.json}"
    )
    return 0 if trained["returncode"] == 0 or trained["timed_out"] else 1


if __name__ == "__main__":
    sys.exit(main())
