"""``bin/plot-run WORKDIR [--out FILE.png]``: a training run's curves from its metrics.jsonl.

Owns reading ``<workdir>/metrics.jsonl`` into columns (:func:`read_metrics`: training and
evaluation rows, old files without ``event`` / ``wall_s`` included) and the tool's ``main``;
the drawing is :func:`sgl_jax.figures.plot_run`.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sgl_jax.cli import common

METRICS_FILE = "metrics.jsonl"


class MetricsError(ValueError):
    """An unreadable or empty metrics file; the message names it."""


def _rows(path: Path) -> list[dict]:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise MetricsError(f"cannot read {path}: {error}") from error
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            # A run killed mid-write leaves a partial last line; anything else is corruption.
            if number == len(lines):
                break
            raise MetricsError(f"{path}:{number} is not JSON: {error}") from error
        if not isinstance(row, dict) or "step" not in row:
            raise MetricsError(f"{path}:{number} is not a metrics row (no 'step')")
        rows.append(row)
    return rows


def _wall_times(rows: list[dict]) -> np.ndarray:
    """Seconds of run time ``[N]`` of rows in file order.

    ``wall_s`` restarts at 0 when a run is resumed, so each restart continues from the
    previous segment's last value (the pause between processes is left out). Files where some
    row lacks ``wall_s`` (written before it existed) use ``time`` since the first row.
    """
    if all(isinstance(r.get("wall_s"), (int, float)) for r in rows):
        wall, offset, previous = [], 0.0, 0.0
        for row in rows:
            value = float(row["wall_s"])
            if value < previous:
                offset += previous
            wall.append(offset + value)
            previous = value
        return np.asarray(wall, np.float64)
    times = np.asarray([float(r.get("time", math.nan)) for r in rows], np.float64)
    if not np.isfinite(times).any():
        raise MetricsError("rows carry neither 'wall_s' nor 'time'")
    return times - np.nanmin(times)


def _columns(rows: list[dict], wall: np.ndarray) -> dict[str, np.ndarray]:
    """Numeric columns ``[N]`` float64 of rows (NaN where a row lacks the key or has null)."""
    keys = sorted({k for r in rows for k, v in r.items() if isinstance(v, (int, float))})
    columns = {
        key: np.asarray(
            [float(v) if isinstance(v := r.get(key), (int, float)) else math.nan for r in rows],
            np.float64,
        )
        for key in keys
        if key != "wall_s"
    }
    columns["step"] = np.asarray([float(r["step"]) for r in rows], np.float64)
    columns["wall_s"] = np.asarray(wall, np.float64)
    return columns


def read_metrics(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(training columns, evaluation columns) of a metrics.jsonl file or its workdir.

    A row without ``event`` is a training row. A step logged twice (a resumed run repeats the
    steps after its last checkpoint) keeps its last row. Each dict maps a key to ``[N]``
    float64 and always holds ``step`` and ``wall_s`` (run seconds, see :func:`_wall_times`).
    """
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.is_file():
        raise MetricsError(f"{path} does not exist (bin/train writes it into its workdir)")
    rows = _rows(path)
    if not rows:
        raise MetricsError(f"{path} holds no metrics rows")
    wall = _wall_times(rows)
    split: dict[str, dict[float, int]] = {"train": {}, "eval": {}}
    for i, row in enumerate(rows):
        kind = "eval" if row.get("event") == "eval" else "train"
        split[kind][float(row["step"])] = i  # the last row of a step wins
    result = []
    for kind in ("train", "eval"):
        keep = sorted(split[kind].values(), key=lambda i: (float(rows[i]["step"]), i))
        result.append(_columns([rows[i] for i in keep], wall[keep]))
    if not len(result[0]["step"]):
        raise MetricsError(f"{path} holds no training rows")
    return result[0], result[1]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="bin/plot-run",
        description="Draws a training run's losses, errors, learning rate and test error "
        "against step and wall time (one PNG).",
    )
    parser.add_argument("workdir", help="training workdir (or its metrics.jsonl)")
    parser.add_argument("--out", default=None, help="PNG path (default <workdir>/run.png)")
    parser.add_argument("--title", default=None, help="figure title (default: the workdir)")
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        source = Path(args.workdir)
        workdir = source.parent if source.is_file() else source
        out = Path(args.out) if args.out else workdir / "run.png"
        if out.suffix.lower() != ".png":
            raise common.BadInput(f"--out {out} must end in .png")
        train, evals = read_metrics(source)
        from sgl_jax import figures

        path = figures.plot_run(train, evals, out, title=args.title or str(workdir))
        print(
            f"bin/plot-run: wrote {path} ({len(train['step'])} training rows, "
            f"{len(evals['step'])} evaluation rows)"
        )
        return 0

    return common.run("bin/plot-run", body, args.debug, bad_input=(MetricsError,))
