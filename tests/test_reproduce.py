"""bin/reproduce end to end on the tiny scene: two cells trained and evaluated, the tables
and cells.json, a failed cell that does not stop the others, resume, --dry-run."""

import json
from pathlib import Path

import pytest

from sgl_jax import metrics, reproduce, train
from sgl_jax.cli import reproduce as reproduce_cli

from helpers import PAPER_SOURCE, latex_rows

# The tiny config (conftest's tiny_config) as --set flags (the cells' own settings come after).
TINY_KEYS = (
    "model.width",
    "data.image_height",
    "data.image_width",
    "data.augment",
    "bundle.max_tracks",
    "bundle.min_matches",
    "train.batch_size",
    "train.stage2_batch_size",
    "train.bundle_size",
    "train.warmup_steps",
)


def test_ablation_numbers_match_the_paper_source():
    files = sorted(PAPER_SOURCE.glob("*.txt")) if PAPER_SOURCE.is_dir() else []
    if not files:
        pytest.skip(f"paper source not found at {PAPER_SOURCE}")
    rows = latex_rows(files[0].read_text(), r"\label{table:ablation}")
    names = {v: k for k, v in metrics.PAPER_NAMES.items()}
    assert {names[display] for display in rows} == set(reproduce.PAPER_ABLATION)
    for display, numbers in rows.items():
        assert reproduce.PAPER_ABLATION[names[display]] == tuple(numbers), display
    assert [label for label, _ in reproduce.COLUMNS.values()][:2] == [
        "SGL (S.=4)",
        "SGL (S.=4, w/o BA)",
    ]


def test_dry_run_prints_every_cell_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "reproduce"
    argv = ["--table", "ablation", "--scenes", "chess,KingsCollege", "--workdir", str(out)]
    assert (
        reproduce_cli.main([*argv, "--preset", "paper", "--set", "train.seed=3", "--dry-run"]) == 0
    )
    commands = capsys.readouterr().out.splitlines()
    assert len(commands) == 10 and not out.exists()
    assert commands[0].startswith(
        f"bin/train --scene chess --workdir {out}/s4/chess --preset paper"
    )
    # The user's --set first, then the column's own settings (a column keeps its meaning).
    assert commands[1].endswith(
        "--set train.seed=3 --set model.spatial_block=conv --set model.spatial_layers=4 "
        "--set train.stage2_steps=0"
    )
    assert commands[4].endswith("--set train.seed=3 --set model.spatial_block=transformer")
    assert commands[5].startswith(f"bin/train --scene KingsCollege --workdir {out}/s4/KingsCollege")


@pytest.mark.slow
def test_two_cells_end_to_end_with_a_failure_resume(
    tiny_scene, tiny_config, tmp_path, capsys, monkeypatch
):
    config, root = tiny_config, tmp_path / "data"
    # Two scenes with one config: the second cell reuses the first one's compiled steps.
    root.mkdir()
    for name in ("tiny", "copy"):
        (root / name).symlink_to(tiny_scene / "tiny", target_is_directory=True)
    sets = [f"{key}={_value(config, key)}" for key in TINY_KEYS]
    sets += ["train.stage1_steps=2", "train.stage2_steps=0", "eval.batch_size=2"]
    out = tmp_path / "reproduce"
    argv = ["--table", "sota", "--scenes", "tiny,copy,nowhere", "--workdir", str(out)]
    argv += ["--data-root", str(root), "--preset", "cpu", "--quiet"]
    argv += [arg for item in sets for arg in ("--set", item)]

    assert reproduce_cli.main(argv) == 1  # the missing scene's cell failed, the others are done
    cells = json.loads((out / "cells.json").read_text())["cells"]
    assert [(c["scene"], c["column"], c["status"]) for c in cells] == [
        ("tiny", "s4", "done"),
        ("copy", "s4", "done"),
        ("nowhere", "s4", "failed"),
    ]
    for cell in cells[:2]:
        evaluated = json.loads((Path(cell["workdir"]) / "eval_test.json").read_text())
        assert cell["summary"]["frames"] == evaluated["summary"]["frames"] == 4
        assert cell["failures"] == evaluated["summary"]["failures"]
        assert cell["wall_s"] > 0 and cell["command"].startswith("bin/train --scene ")
        assert cell["config"]["model"]["spatial_layers"] == 4
        assert cell["config"]["train"]["stage1_steps"] == 2
    assert "nowhere" in cells[2]["error"]
    tables = (out / "tables.md").read_text()
    for row, cell in (("tiny", cells[0]), ("copy", cells[1])):
        s = cell["summary"]
        ours = metrics.format_cell(s["median_translation_cm"], s["median_rotation_deg"])
        assert f"| {row} | - | {ours} |" in tables
    assert "| nowhere | - | failed |" in tables and "Failed cells:" in tables

    # A rerun skips the finished cells (no training at all) and retries the failed one.
    def no_training(*args, **kwargs):
        raise AssertionError("a finished cell was trained again")

    monkeypatch.setattr(train, "train", no_training)
    capsys.readouterr()
    assert reproduce_cli.main(argv) == 1
    assert capsys.readouterr().out.count("done earlier, skipped") == 2
    # Bad input: one line, status 2.
    assert reproduce_cli.main(argv + ["--set", "model.nope=1"]) == 2
    assert reproduce_cli.main([*argv[:4], "--cells", "s9"]) == 2
    assert "has no cells ['s9']" in capsys.readouterr().err


def _value(config, key):
    section, field = key.split(".")
    return str(getattr(getattr(config, section), field)).lower()
