"""Time to accuracy of finished (or running) training runs:
``python -m benchmarks.time_to_accuracy RUN_DIR_OR_METRICS ... [--stage 1] [--json OUT]``.

Reads the ``"event": "eval"`` rows of each run's ``metrics.jsonl`` (written by the training
loop every ``train.eval_every`` steps, ``benchmarks.accuracy --eval-every``) and reports, per
target of :data:`benchmarks.gpu_train.TARGETS` (10 cm / 5 deg and 5 cm / 2 deg median on the
test subset), the first evaluation whose medians reach it: step, ``train_s`` (training wall
seconds, evaluations excluded) and ``wall_s``; or ``null`` with the best medians seen. Only
reads the runs (a lead's ``runs/acc/*`` may be given directly). ``--records DIR``: a folder of
``benchmarks.accuracy`` result files (``NAME.json``) whose command, commit and CPU are copied
into the row of the run named NAME.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from benchmarks.gpu_train import TARGETS, read_metrics


def metrics_path(run: Path) -> Path:
    """``run`` itself if it is a file, else ``run/metrics.jsonl``."""
    return run if run.is_file() else run / "metrics.jsonl"


def _reaches(row: dict, cm: float, deg: float) -> bool:
    median_cm, median_deg = row.get("test_median_cm"), row.get("test_median_deg")
    # An infinite median (more than half the frames failed) is written as null.
    return (
        median_cm is not None and median_deg is not None and median_cm <= cm and median_deg <= deg
    )


def time_to_accuracy(eval_rows: list[dict], train_rows: list[dict], stage: int | None) -> dict:
    """Per target the first evaluation reaching it (``step``, ``stage``, ``train_s``,
    ``wall_s``, the medians) or ``None``; the best evaluation (lowest median cm, then deg);
    the evaluations seen and the last logged step rate of each stage."""
    if stage is not None:
        eval_rows = [r for r in eval_rows if r.get("stage") == stage]
        train_rows = [r for r in train_rows if r.get("stage", 1) == stage]
    keys = ("step", "stage", "train_s", "wall_s", "test_median_cm", "test_median_deg")
    keys += ("test_within_5cm_5deg", "test_failures", "test_frames")
    evaluations = [{k: r.get(k) for k in keys} for r in eval_rows]
    reached = {}
    for cm, deg in TARGETS:
        hit = next((e for e in evaluations if _reaches(e, cm, deg)), None)
        reached[f"{cm:g}cm_{deg:g}deg"] = hit
    finite = [e for e in evaluations if e["test_median_cm"] is not None]
    best = min(finite, key=lambda e: (e["test_median_cm"], e["test_median_deg"]), default=None)
    rates = {}
    for row in train_rows:
        if row.get("steps_per_second"):
            rates[str(row.get("stage", 1))] = row["steps_per_second"]
    return {
        "first_reached": reached,
        "best": best,
        "evaluations": evaluations,
        "last_step": train_rows[-1]["step"] if train_rows else None,
        "last_train_s": train_rows[-1].get("train_s") if train_rows else None,
        "steps_per_second": rates,
    }


def describe(run: Path, stage: int | None, records: Path | None) -> dict:
    """One run's row: its name, path, config summary, record fields and time to accuracy."""
    path = metrics_path(run)
    directory = path.parent
    train_rows, eval_rows = read_metrics(path)
    row = {"name": directory.name, "metrics": str(path.resolve()), "stage": stage}
    config_file = directory / "config.json"
    if config_file.is_file():
        config = json.loads(config_file.read_text())
        train = config.get("train", {})
        fields = ("stage1_steps", "stage2_steps", "batch_size", "eval_every", "eval_frames")
        row["config"] = {k: train.get(k) for k in fields}
        data = config.get("data", {})
        row["config"]["image_hw"] = [data.get("image_height"), data.get("image_width")]
    record = records / f"{directory.name}.json" if records else None
    if record is not None and record.is_file():
        saved = json.loads(record.read_text())
        row["record"] = {k: saved.get(k) for k in ("command", "commit", "date", "cpu", "train_s")}
    row.update(time_to_accuracy(eval_rows, train_rows, stage))
    return row


def _fmt_hit(hit: dict | None) -> str:
    if hit is None:
        return "not reached"
    return f"step {hit['step']}, train {hit['train_s']:.0f} s"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders or metrics.jsonl files")
    parser.add_argument("--stage", type=int, choices=(1, 2), help="only this stage's rows")
    parser.add_argument("--records", type=Path, help="folder of benchmarks.accuracy results")
    parser.add_argument("--json", type=Path, help="write the rows to this JSON file")
    args = parser.parse_args(argv)
    missing = [str(r) for r in args.runs if not metrics_path(r).is_file()]
    if missing:
        print(f"no metrics.jsonl for: {', '.join(missing)}", file=sys.stderr)
        return 2
    rows = [describe(run, args.stage, args.records) for run in args.runs]
    for row in rows:
        best = row["best"]
        best_text = (
            "-"
            if best is None
            else (
                f"{best['test_median_cm']:.1f} cm / {best['test_median_deg']:.2f} deg "
                f"at step {best['step']}"
            )
        )
        hits = "; ".join(f"{k}: {_fmt_hit(v)}" for k, v in row["first_reached"].items())
        print(f"{row['name']}: {hits}; best {best_text}")
    if args.json:
        report = {
            "command": "python -m benchmarks.time_to_accuracy "
            + shlex.join(sys.argv[1:] if argv is None else argv),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "targets": [{"cm": cm, "deg": deg} for cm, deg in TARGETS],
            "runs": rows,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
