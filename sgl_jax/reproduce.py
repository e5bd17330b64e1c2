"""The paper's tables, cell by cell: train and evaluate every cell, tabulate ours beside theirs.

Owns the cells of the paper's Table 1 (``sota``: SGL per 7-Scenes scene) and of its ablation
table (``ablation``: S = 4 with and without the BA trainer, S = 2, S = 6, the transformer
spatial block, on 7-Scenes and Cambridge), the paper's ablation numbers (Table 1's SGL column
is :data:`sgl_jax.metrics.PAPER_SGL`), and the run: each cell trains with
``sgl_jax.train.train`` (resuming its own workdir ``<root>/<column>/<scene>``) and evaluates the
test split with ``sgl_jax.evaluate.evaluate_scene``, exactly what its recorded ``bin/train``
command does. A finished cell (``<cell>/cell.json`` with status ``done``) is skipped on a
rerun; a failed cell is recorded with its error and the others go on. After every cell
``<root>/cells.json`` and ``<root>/tables.md`` are rewritten.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
import time
import traceback
from collections.abc import Sequence
from pathlib import Path

from sgl_jax import config as config_lib
from sgl_jax import metrics
from sgl_jax.config import Config

TABLES = ("sota", "ablation")
CELL_FILE = "cell.json"
CELLS_FILE = "cells.json"
TABLES_FILE = "tables.md"

# Columns of the ablation table ("table:ablation") and the config each stands for. Table 1's
# SGL is the S = 4 net with the BA trainer, so its cells are the "s4" column's workdirs.
COLUMNS: dict[str, tuple[str, tuple[str, ...]]] = {
    "s4": ("SGL (S.=4)", ("model.spatial_block=conv", "model.spatial_layers=4")),
    "s4_noba": (
        "SGL (S.=4, w/o BA)",
        ("model.spatial_block=conv", "model.spatial_layers=4", "train.stage2_steps=0"),
    ),
    "s2": ("S.=2", ("model.spatial_block=conv", "model.spatial_layers=2")),
    "s6": ("S.=6", ("model.spatial_block=conv", "model.spatial_layers=6")),
    "transformer": ("S.=Transformer", ("model.spatial_block=transformer",)),
}
SOTA_COLUMN = "s4"

# The paper's ablation table ("table:ablation"): median (translation cm, rotation deg) per
# scene, in the order of COLUMNS. Keys are metrics.paper_key names.
PAPER_ABLATION: dict[str, tuple[tuple[float, float], ...]] = {
    "chess": ((1.6, 0.77), (1.8, 0.83), (1.7, 0.71), (1.6, 0.59), (1.6, 0.52)),
    "fire": ((1.9, 0.94), (2.0, 0.95), (1.9, 0.94), (1.9, 0.79), (1.8, 0.67)),
    "heads": ((1.1, 0.84), (1.2, 0.88), (1.3, 0.72), (1.2, 0.75), (1.3, 0.79)),
    "office": ((2.6, 0.74), (2.8, 0.82), (2.7, 0.78), (2.5, 0.71), (2.4, 0.68)),
    "pumpkin": ((3.9, 1.04), (3.9, 1.10), (4.0, 1.09), (3.7, 1.03), (3.2, 0.94)),
    "kitchen": ((3.8, 1.20), (4.0, 1.24), (3.9, 1.29), (3.7, 1.12), (3.0, 0.95)),
    "stairs": ((3.9, 1.06), (4.4, 1.22), (4.1, 1.08), (5.1, 1.54), (11.2, 1.77)),
    "greatcourt": ((27.5, 0.21), (32.1, 0.25), (30.6, 0.31), (35.1, 0.39), (59.0, 0.41)),
    "kingscollege": ((12.9, 0.32), (16.7, 0.32), (16.2, 0.42), (15.8, 0.41), (20.4, 0.32)),
    "oldhospital": ((22.9, 0.41), (21.5, 0.60), (20.2, 0.55), (26.9, 0.60), (30.7, 0.57)),
    "shopfacade": ((5.1, 0.28), (5.6, 0.27), (5.2, 0.28), (6.2, 0.31), (37.5, 1.34)),
    "stmaryschurch": ((10.5, 0.44), (12.1, 0.51), (12.5, 0.59), (14.8, 0.67), (21.0, 0.75)),
}
SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
CAMBRIDGE = ("GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch")
DEFAULT_SCENES = {"sota": SEVEN_SCENES, "ablation": SEVEN_SCENES + CAMBRIDGE}


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (scene, column) of a table: its workdir, config overrides and bin/train command."""

    scene: str
    column: str
    workdir: Path
    overrides: tuple[str, ...]  # the user's --set first, then the column's own
    command: str

    @property
    def label(self) -> str:
        return COLUMNS[self.column][0]


def columns_of(table: str, cells: Sequence[str] | None = None) -> list[str]:
    """The columns of ``table`` (restricted to ``cells`` when given); ``ValueError`` if unknown."""
    if table not in TABLES:
        raise ValueError(f"--table must be one of {TABLES}, got {table!r}")
    available = [SOTA_COLUMN] if table == "sota" else list(COLUMNS)
    if not cells:
        return available
    unknown = [c for c in cells if c not in available]
    if unknown:
        raise ValueError(f"table {table} has no cells {unknown}; it has {available}")
    return list(cells)


def plan(
    table: str,
    scenes: Sequence[str],
    root: str | Path,
    *,
    preset: str,
    data_root: str | Path | None = None,
    overrides: Sequence[str] = (),
    cells: Sequence[str] | None = None,
) -> list[Cell]:
    """Every cell of ``table`` for ``scenes`` (scene-major), each with its bin/train command.

    ``overrides`` (``key=value``) are checked against :class:`Config` (``KeyError`` /
    ``ValueError`` for a bad one) and apply to every cell before the column's own.
    """
    config_lib.override(Config(), list(overrides))  # fail before any training
    root = Path(root)
    planned = []
    for scene in scenes:
        for column in columns_of(table, cells):
            workdir = root / column / Path(scene).name
            sets = (*overrides, *COLUMNS[column][1])
            argv = ["bin/train", "--scene", scene, "--workdir", str(workdir), "--preset", preset]
            argv += ["--data-root", str(data_root)] if data_root else []
            argv += ["--resume"] + [arg for item in sets for arg in ("--set", item)]
            planned.append(Cell(scene, column, workdir, sets, shlex.join(argv)))
    return planned


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, allow_nan=False) + "\n")
    tmp.replace(path)  # a kill never leaves half a cell.json, so "done" is always whole


def finished(cell: Cell) -> dict | None:
    """The record of a cell that finished earlier (``cell.json`` with status done), else None."""
    path = cell.workdir / CELL_FILE
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return record if record.get("status") == "done" else None


def _finite(summary: dict) -> dict:
    # Strict JSON: an infinite median (half the frames failed) is written as null.
    return {
        k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in summary.items()
    }


def run_cell(cell: Cell, *, preset: str, data_root: str | Path | None, progress: bool) -> dict:
    """Trains and evaluates one cell (resuming its workdir); returns and writes its record.

    Any exception becomes a ``failed`` record naming it (the caller goes on with other cells).
    """
    from sgl_jax import evaluate, train
    from sgl_jax.cli import train as train_cli

    record = {
        "scene": cell.scene,
        "column": cell.column,
        "label": cell.label,
        "workdir": str(cell.workdir),
        "command": cell.command,
    }
    started = time.perf_counter()
    try:
        scene, config = train_cli.open_run(
            cell.scene,
            data_root,
            cell.workdir,
            preset=preset,
            steps=None,
            resume=True,
            overrides=cell.overrides,
            progress=progress,
        )
        record["config"] = config_lib.to_dict(config)
        result = train.train(config, scene, cell.workdir, resume=True, progress=progress)
        evaluation = evaluate.evaluate_scene(result.state.params, scene, config, progress=progress)
        evaluate.write_json(evaluation, cell.workdir / "eval_test.json")
    except Exception as error:  # noqa: BLE001 - one failed cell must not stop the table
        record.update(
            status="failed",
            error=f"{type(error).__name__}: {error}",
            traceback=traceback.format_exc(limit=-3),
            wall_s=time.perf_counter() - started,
        )
    else:
        summary = evaluation["summary"]
        record.update(
            status="done",
            wall_s=time.perf_counter() - started,
            steps_per_second={str(k): v for k, v in result.steps_per_second.items()},
            summary=_finite(summary),
            failures=summary["failures"],
        )
    cell.workdir.mkdir(parents=True, exist_ok=True)
    _write_json(cell.workdir / CELL_FILE, record)
    return record


def _ours(record: dict | None) -> str:
    if record is None:
        return "not run"
    if record["status"] != "done":
        return "failed"
    s = record["summary"]
    return metrics.format_cell(s.get("median_translation_cm"), s.get("median_rotation_deg"))


def _paper(table: str, scene: str, column: str) -> tuple[float, float] | tuple[None, None]:
    key = metrics.paper_key(scene)
    if table == "sota":  # Table 1 has the 7-Scenes scenes only
        return (None, None) if key in _CAMBRIDGE_KEYS else metrics.PAPER_SGL.get(key, (None, None))
    row = PAPER_ABLATION.get(key)
    return row[list(COLUMNS).index(column)] if row else (None, None)


def format_tables(table: str, cells: Sequence[Cell], records: dict[Path, dict]) -> str:
    """``tables.md``: the table in the paper's layout (a row per scene; per column the paper's
    "cm, deg" and ours), 7-Scenes above Cambridge as in the paper, then each cell's details."""
    columns = list(dict.fromkeys(c.column for c in cells))
    scenes = list(dict.fromkeys(c.scene for c in cells))
    by_key = {(c.scene, c.column): c for c in cells}
    caption = (
        "Table 1 (label `sota`): SGL per scene"
        if table == "sota"
        else "Ablation table (label `table:ablation`): BA trainer and spatial block"
    )
    lines = [f"# {caption}", "", "Median translation (cm), rotation (°); paper | ours.", ""]
    header = ["Scene"] + [f"{COLUMNS[c][0]} {who}" for c in columns for who in ("paper", "ours")]
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    cambridge = [s for s in scenes if metrics.paper_key(s) in _CAMBRIDGE_KEYS]
    ordered = [s for s in scenes if s not in cambridge] + cambridge
    for i, scene in enumerate(ordered):
        if cambridge and scene == cambridge[0] and i:
            lines.append("|" + "|".join(" " for _ in header) + "|")  # the paper's \hline
        key = metrics.paper_key(scene)
        row = [metrics.PAPER_NAMES[key] if key else scene]
        for column in columns:
            cell = by_key[(scene, column)]
            row += [
                metrics.format_cell(*_paper(table, scene, column)),
                _ours(records.get(cell.workdir)),
            ]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "| cell | status | wall (s) | test frames | PnP failures | 5cm/5° % | command |"]
    lines.append("|---|---|---|---|---|---|---|")
    for cell in cells:
        record = records.get(cell.workdir) or {"status": "not run"}
        summary = record.get("summary") or {}
        wall = record.get("wall_s")
        within = summary.get("within_5cm_5deg")
        lines.append(
            f"| {cell.column}/{Path(cell.scene).name} | {record['status']} | "
            f"{'-' if wall is None else f'{wall:.0f}'} | {summary.get('frames', '-')} | "
            f"{summary.get('failures', '-')} | {'-' if within is None else f'{within:.1f}'} | "
            f"`{cell.command}` |"
        )
    failed = [
        records[c.workdir] for c in cells if records.get(c.workdir, {}).get("status") == "failed"
    ]
    if failed:
        lines += ["", "Failed cells:", ""]
        lines += [f"- {r['column']}/{Path(r['scene']).name}: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


_CAMBRIDGE_KEYS = {"greatcourt", "kingscollege", "oldhospital", "shopfacade", "stmaryschurch"}


def reproduce(
    table: str,
    cells: Sequence[Cell],
    root: str | Path,
    *,
    preset: str,
    data_root: str | Path | None = None,
    progress: bool = True,
    log=print,
) -> dict[Path, dict]:
    """Runs every unfinished cell (see the module docstring); returns the records by workdir."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    records: dict[Path, dict] = {}
    for number, cell in enumerate(cells, start=1):
        where = f"[{number}/{len(cells)}] {cell.column}/{Path(cell.scene).name}"
        record = finished(cell)
        if record is not None:
            log(f"{where}: done earlier, skipped")
        else:
            log(f"{where}: {cell.command}")
            record = run_cell(cell, preset=preset, data_root=data_root, progress=progress)
            outcome = _ours(record) if record["status"] == "done" else record["error"]
            log(f"{where}: {record['status']} in {record['wall_s']:.0f} s: {outcome}")
        records[cell.workdir] = record
        listed = [
            records.get(c.workdir)
            or {"scene": c.scene, "column": c.column, "command": c.command, "status": "not run"}
            for c in cells
        ]
        _write_json(root / CELLS_FILE, {"table": table, "preset": preset, "cells": listed})
        (root / TABLES_FILE).write_text(format_tables(table, cells, records))
    return records
