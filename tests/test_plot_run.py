"""bin/plot-run: metrics.jsonl (old and new rows) read into columns, the PNG written."""

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("matplotlib")

from sgl_jax.cli import plot_run  # noqa: E402


def _write(path, rows, tail=""):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)
    return path


def _train_row(step, wall, **extra):
    row = {"event": "train", "step": step, "stage": 1, "time": 1000.0 + wall, "wall_s": wall}
    row.update(loss=2.0 / step, coord_loss=1.0 / step, conf_loss=0.5, repro_loss=0.0)
    row.update(coord_err_cm_median=100.0 / step, keypoint_gap_px_median=3.0)
    row.update(keypoint_px_median=4.0, learning_rate=1e-3, grad_norm=1.0)
    row.update(extra)
    return row


def _eval_row(step, wall, cm):
    return {
        "event": "eval",
        "step": step,
        "stage": 1,
        "time": 1000.0 + wall,
        "wall_s": wall,
        "alpha": 0.7,
        "test_frames": 20,
        "test_failures": 0,
        "test_median_cm": cm,
        "test_median_deg": cm / 3,
        "test_within_5cm_5deg": 100.0 / cm,
        "test_within_2cm_2deg": 0.0,
    }


def _check_png(path):
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 800 and image.shape[1] > 800
    assert image.std() > 20.0  # drawn, not blank
    # Lines in several colours, not only black-on-white text and axes.
    hues = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    assert (hues[..., 1] > 100).mean() > 0.001


def test_read_metrics_new_rows_resume_and_duplicates(tmp_path):
    rows = [_train_row(1, 5.0), _train_row(50, 20.0), _eval_row(50, 30.0, 40.0)]
    rows += [_train_row(100, 40.0)]
    # Resumed from the step-50 checkpoint: a new process whose wall_s restarts at 0.
    rows += [_train_row(100, 8.0, loss=0.9), _train_row(150, 18.0), _eval_row(150, 25.0, 9.0)]
    path = _write(tmp_path / "metrics.jsonl", rows, tail='{"event": "train", "st')
    train, evals = plot_run.read_metrics(tmp_path)
    np.testing.assert_array_equal(train["step"], [1, 50, 100, 150])
    # Offsets: the second process continues after the first one's last wall_s (40 s).
    np.testing.assert_allclose(train["wall_s"], [5, 20, 48, 58])
    assert train["loss"][2] == 0.9  # the repeated step keeps its last row
    np.testing.assert_array_equal(evals["step"], [50, 150])
    np.testing.assert_allclose(evals["wall_s"], [30, 65])
    np.testing.assert_allclose(evals["test_median_cm"], [40, 9])
    assert "test_median_cm" not in train and "loss" not in evals
    assert plot_run.main([str(path), "--out", str(tmp_path / "run.png")]) == 0
    _check_png(tmp_path / "run.png")


def test_old_rows_without_event_or_wall_and_no_eval_rows(tmp_path, capsys):
    rows = []
    for i, step in enumerate((1, 50, 100)):
        row = _train_row(step, 0.0)
        del row["event"], row["wall_s"]
        row["time"] = 5000.0 + 7.0 * i
        rows.append(row)
    stage2 = {"step": 130, "stage": 2, "time": 5030.0, "l_all": 3.0, "loss": 3.5}
    _write(tmp_path / "metrics.jsonl", rows + [stage2])
    train, evals = plot_run.read_metrics(tmp_path / "metrics.jsonl")
    np.testing.assert_allclose(train["wall_s"], [0, 7, 14, 30])
    assert len(evals["step"]) == 0 and np.isnan(train["l_all"][:3]).all()
    assert plot_run.main([str(tmp_path)]) == 0
    assert "0 evaluation rows" in capsys.readouterr().out
    _check_png(tmp_path / "run.png")


def test_bad_input_exits_2(tmp_path, capsys):
    assert plot_run.main([str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    _write(tmp_path / "metrics.jsonl", [_train_row(1, 1.0)], tail="garbage\n{}\n")
    assert plot_run.main([str(tmp_path)]) == 2
    assert "metrics.jsonl:2 is not JSON" in capsys.readouterr().err
    _write(tmp_path / "metrics.jsonl", [_eval_row(10, 1.0, 5.0)])
    assert plot_run.main([str(tmp_path)]) == 2
    assert "no training rows" in capsys.readouterr().err
    assert plot_run.main([str(tmp_path), "--out", str(tmp_path / "x.pdf")]) == 2
    assert "must end in .png" in capsys.readouterr().err
