"""Metrics and the accuracy table against hand-computed values and the paper's own tables."""

import math

import cv2
import numpy as np
import pytest

from sgl_jax import metrics

from helpers import PAPER_SOURCE, latex_rows


def _pose(rvec, centre):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = centre
    return T


def test_pose_errors_hand_computed():
    gt = _pose([0.1, -0.2, 0.3], [1.0, 2.0, 3.0])
    # 3 degrees about z on top of the ground truth, centre moved by (3, 4, 0) cm = 5 cm.
    delta = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(3.0)]))[0]
    pred = gt.copy()
    pred[:3, :3] = gt[:3, :3] @ delta
    pred[:3, 3] += [0.03, 0.04, 0.0]
    t_cm, r_deg = metrics.pose_errors(gt, pred)
    assert t_cm == pytest.approx(5.0, abs=1e-6)
    assert r_deg == pytest.approx(3.0, abs=1e-4)


def test_rotation_error_is_the_arccos_trace_formula():
    rng = np.random.default_rng(0)
    for _ in range(5):
        gt, pred = _pose(rng.normal(size=3), [0, 0, 0]), _pose(rng.normal(size=3), [0, 0, 0])
        R_gt, R = gt[:3, :3], pred[:3, :3]
        expected = math.degrees(math.acos(np.clip((np.trace(R_gt.T @ R) - 1) / 2, -1, 1)))
        assert metrics.pose_errors(gt, pred)[1] == pytest.approx(expected, abs=1e-3)


def test_non_finite_prediction_is_infinitely_wrong():
    pred = np.full((4, 4), np.nan)
    assert metrics.pose_errors(np.eye(4), pred) == (math.inf, math.inf)
    with pytest.raises(ValueError, match=r"\[4, 4\]"):
        metrics.pose_errors(np.eye(4), np.eye(3))


def test_summary_hand_computed_with_a_failure():
    # The failed frame's small errors must be ignored: it counts as infinitely wrong.
    summary = metrics.summarize(
        [1.0, 3.0, 6.0, 12.0, 0.5],
        [0.5, 3.0, 1.0, 20.0, 1.5],
        [True, True, True, True, False],
        elapsed_s=2.0,
    )
    assert list(summary) == [
        "frames",
        "median_translation_cm",
        "median_rotation_deg",
        "within_5cm_5deg",
        "within_2cm_2deg",
        "within_10cm_10deg",
        "failures",
        "frames_per_second",
    ]
    assert summary["frames"] == 5
    assert summary["median_translation_cm"] == 6.0  # of [1, 3, 6, 12, inf]
    assert summary["median_rotation_deg"] == 3.0  # of [0.5, 3, 1, 20, inf]
    assert summary["within_5cm_5deg"] == pytest.approx(40.0)
    assert summary["within_2cm_2deg"] == pytest.approx(20.0)
    assert summary["within_10cm_10deg"] == pytest.approx(60.0)
    assert summary["failures"] == 1
    assert summary["frames_per_second"] == pytest.approx(2.5)


def test_summary_median_is_infinite_when_most_frames_fail():
    summary = metrics.summarize([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [True, False, False], 1.0)
    assert summary["median_translation_cm"] == math.inf
    assert summary["within_10cm_10deg"] == pytest.approx(100.0 / 3.0)
    with pytest.raises(ValueError, match="differ in length"):
        metrics.summarize([1.0], [1.0, 2.0], [True], 1.0)


def test_rank_correlation_hand_computed():
    # ranks [1, 2.5, 2.5, 4] and [1, 3, 2, 4]: covariance 4.5 over sqrt(4.5 * 5)
    assert metrics.rank_correlation([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(3 / math.sqrt(10))
    # a failure (infinite error) ranks last: ranks [0, 1, 2] and [0, 2, 1]
    assert metrics.rank_correlation([1, 2, 3], [5, math.inf, 7]) == pytest.approx(0.5)
    assert metrics.rank_correlation([3, 1, 2], [30, 10, 20]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="one length"):
        metrics.rank_correlation([1, 2], [1, 2, 3])


def test_error_by_distance_groups_frames_by_distance():
    distance = [5.0, 1.0, 4.0, 2.0, 3.0, 6.0]
    translation = [50.0, 10.0, 40.0, 20.0, 30.0, math.inf]  # the farthest frame failed
    rotation = [5.0, 1.0, 4.0, 2.0, 3.0, math.inf]
    table = metrics.error_by_distance(distance, translation, rotation, bins=3)
    assert [row["frames"] for row in table["bins"]] == [2, 2, 2]
    assert [row["distance_cm"] for row in table["bins"]] == [[1, 1.5, 2], [3, 3.5, 4], [5, 5.5, 6]]
    assert [row["median_translation_cm"] for row in table["bins"]] == [15.0, 35.0, math.inf]
    assert [row["median_rotation_deg"] for row in table["bins"]] == [1.5, 3.5, math.inf]
    assert table["spearman"] == pytest.approx(1.0)
    printed = metrics.format_error_by_distance("room", table)
    assert "Spearman 1.00" in printed and "| 2 | 3.0 / 3.5 / 4.0 | 35.00 | 3.50 |" in printed
    with pytest.raises(ValueError, match="3 or more frames"):
        metrics.error_by_distance([1.0, 2.0], [1.0, 2.0], [1.0, 2.0], bins=3)


def test_paper_key_aliases():
    assert metrics.paper_key("chess") == "chess"
    assert metrics.paper_key("data/7scenes/redkitchen/") == "kitchen"
    assert metrics.paper_key("KingsCollege") == "kingscollege"
    assert metrics.paper_key("StMarysChurch") == "stmaryschurch"
    assert metrics.paper_key("stairs-sample") is None
    assert metrics.paper_key("synthetic") is None


def test_table_rows_and_reference_column():
    good = {"scene": "chess", "alpha": 0.8, "summary": metrics.summarize([1.0], [0.5], [True], 1)}
    failed = {"scene": "room", "alpha": 0.8, "summary": metrics.summarize([1.0], [0.5], [False], 1)}
    table = metrics.format_table([good, failed]).splitlines()
    assert len(table) == 4  # header, rule, two rows
    assert table[2].startswith("| Chess | 0.80 | 1.0, 0.50 | 1.5, 0.52 | 100.0 | 100.0 | 100.0 |")
    assert table[3].startswith("| room | 0.80 | - | - | 0.0 | 0.0 | 0.0 | 1 | 1 |")


def test_paper_numbers_match_the_paper_source():
    files = sorted(PAPER_SOURCE.glob("*.txt")) if PAPER_SOURCE.is_dir() else []
    if not files:
        pytest.skip(f"paper source not found at {PAPER_SOURCE}")
    text = files[0].read_text()
    sota = latex_rows(text, r"\label{sota}")  # Table 1: SGL is the last column
    ablation = latex_rows(text, r"\label{table:ablation}")  # SGL (S.=4) is the first column
    names = {v: k for k, v in metrics.PAPER_NAMES.items()}
    for display, key in names.items():
        expected = sota[display][-1] if display in sota else ablation[display][0]
        assert metrics.PAPER_SGL[key] == expected, display
    assert len(metrics.PAPER_SGL) == 12
