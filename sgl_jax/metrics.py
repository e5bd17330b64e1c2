"""Localization metrics and the paper's accuracy table (pure NumPy, no device code).

Owns: per-frame pose errors (rotation in degrees, translation in cm between camera centres),
the per-scene summary of the paper's Table 1 (median errors) plus the usual accuracy
percentages, the paper's published SGL numbers and the Markdown table that sets ours beside
them.

A frame whose PnP failed has infinite errors: it stays in every median and in the
denominator of every percentage, so failures can never improve a summary.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from sgl_jax import geometry
from sgl_jax.config import EvalConfig

# Median (translation cm, rotation deg) of SGL as published. 7-Scenes: Table 1 ("sota") of the
# paper. Cambridge is not in Table 1; its numbers are the "SGL (S.=4)" column of the ablation
# table ("table:ablation"), the only place the paper reports SGL on Cambridge.
PAPER_SGL: dict[str, tuple[float, float]] = {
    "chess": (1.5, 0.52),
    "fire": (1.8, 0.67),
    "heads": (1.2, 0.78),
    "office": (2.3, 0.68),
    "pumpkin": (3.2, 0.94),
    "kitchen": (2.9, 0.94),
    "stairs": (3.1, 1.21),
    "greatcourt": (27.5, 0.21),
    "kingscollege": (12.9, 0.32),
    "oldhospital": (22.9, 0.41),
    "shopfacade": (5.1, 0.28),
    "stmaryschurch": (10.5, 0.44),
}
# Names the datasets use for the same scenes (7-Scenes' folder is "redkitchen").
_ALIASES = {"redkitchen": "kitchen", "stmchurch": "stmaryschurch", "stmarychurch": "stmaryschurch"}
# Display names as the paper's tables print them.
PAPER_NAMES = {
    "chess": "Chess",
    "fire": "Fire",
    "heads": "Heads",
    "office": "Office",
    "pumpkin": "Pumpkin",
    "kitchen": "Kitchen",
    "stairs": "Stairs",
    "greatcourt": "Great Court",
    "kingscollege": "Kings College",
    "oldhospital": "Old Hospital",
    "shopfacade": "Shop Facade",
    "stmaryschurch": "St M. Church",
}

DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = EvalConfig().thresholds


def paper_key(scene: str) -> str | None:
    """The key of ``PAPER_SGL`` for a scene name ("7scenes/chess", "KingsCollege", ...) or None.

    Only the last path component counts, case and punctuation are ignored; names with any
    other suffix (e.g. the "stairs-sample" excerpt) are not the paper's scenes.
    """
    last = re.split(r"[/\\]", scene.strip().rstrip("/\\"))[-1]
    key = re.sub(r"[^a-z0-9]", "", last.lower())
    key = _ALIASES.get(key, key)
    return key if key in PAPER_SGL else None


def threshold_key(cm: float, deg: float) -> str:
    """Summary key of an accuracy threshold: ``within_5cm_5deg``."""
    return f"within_{cm:g}cm_{deg:g}deg"


def pose_errors(cam_to_world_gt: np.ndarray, cam_to_world: np.ndarray) -> tuple[float, float]:
    """(translation error cm, rotation error deg) of a predicted camera-to-world ``[4, 4]``.

    Translation is the distance between the camera centres (the matrices' last columns), in
    cm. Rotation is arccos((trace(R_gt^T R) - 1) / 2) in degrees (geometry.rotation_error_deg).
    A non-finite prediction gives infinite errors.
    """
    gt = np.asarray(cam_to_world_gt, dtype=np.float64)
    pred = np.asarray(cam_to_world, dtype=np.float64)
    if gt.shape != (4, 4) or pred.shape != (4, 4):
        raise ValueError(f"poses must be [4, 4], got {gt.shape} and {pred.shape}")
    if not np.all(np.isfinite(pred)):
        return math.inf, math.inf
    translation_cm = 100.0 * float(np.linalg.norm(gt[:3, 3] - pred[:3, 3]))
    rotation_deg = float(geometry.rotation_error_deg(gt[:3, :3], pred[:3, :3]))
    return translation_cm, rotation_deg


def summarize(
    translation_cm: Sequence[float],
    rotation_deg: Sequence[float],
    success: Sequence[bool],
    elapsed_s: float,
    thresholds: Iterable[tuple[float, float]] = DEFAULT_THRESHOLDS,
) -> dict:
    """The per-scene summary of per-frame errors ``[N]``.

    Keys: ``frames``, ``median_translation_cm``, ``median_rotation_deg`` (failures count as
    infinite, so a median is infinite when half the frames or more failed), one
    ``within_<cm>cm_<deg>deg`` percentage per threshold, ``failures`` (frames whose PnP failed)
    and ``frames_per_second`` (``frames / elapsed_s``, the whole evaluation's wall time).
    """
    t = np.asarray(translation_cm, dtype=np.float64).reshape(-1)
    r = np.asarray(rotation_deg, dtype=np.float64).reshape(-1)
    ok = np.asarray(success, dtype=bool).reshape(-1)
    if not (t.shape == r.shape == ok.shape):
        raise ValueError(f"per-frame arrays differ in length: {t.shape}, {r.shape}, {ok.shape}")
    # A failed frame is infinitely wrong whatever pose the solver left behind.
    t = np.where(ok, t, np.inf)
    r = np.where(ok, r, np.inf)
    n = int(t.size)
    summary: dict = {
        "frames": n,
        "median_translation_cm": float(np.median(t)) if n else math.nan,
        "median_rotation_deg": float(np.median(r)) if n else math.nan,
    }
    for cm, deg in thresholds:
        inside = (t < cm) & (r < deg)
        summary[threshold_key(cm, deg)] = 100.0 * float(inside.mean()) if n else math.nan
    summary["failures"] = int(n - ok.sum())
    summary["frames_per_second"] = n / elapsed_s if elapsed_s > 0 else math.nan
    return summary


def rank_correlation(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation of ``a`` and ``b`` [N] (ties share their mean rank; an
    infinite error, a failure, ranks last)."""

    def ranks(values: np.ndarray) -> np.ndarray:
        order = np.argsort(values, kind="stable")
        first = np.empty(len(values))
        first[order] = np.arange(len(values))
        _, tie, count = np.unique(values, return_inverse=True, return_counts=True)
        return (np.bincount(tie, weights=first) / count)[tie]

    ra = ranks(np.asarray(a, np.float64).reshape(-1))
    rb = ranks(np.asarray(b, np.float64).reshape(-1))
    if ra.shape != rb.shape or len(ra) < 2:
        raise ValueError(f"need two sequences of one length >= 2, got {ra.shape} and {rb.shape}")
    return float(np.corrcoef(ra, rb)[0, 1])


def error_by_distance(
    distance_cm: Sequence[float],
    translation_cm: Sequence[float],
    rotation_deg: Sequence[float],
    bins: int = 5,
) -> dict:
    """The test error against each frame's distance to its nearest training view.

    ``distance_cm``, ``translation_cm``, ``rotation_deg``: [N] per test frame (a failure's
    errors infinite). The frames are sorted by distance and split into ``bins`` groups of
    (nearly) equal size; each row gives its ``frames``, ``distance_cm`` (min / median / max)
    and median errors. ``spearman``: :func:`rank_correlation` of distance and translation error.
    """
    distance = np.asarray(distance_cm, np.float64).reshape(-1)
    t = np.asarray(translation_cm, np.float64).reshape(-1)
    r = np.asarray(rotation_deg, np.float64).reshape(-1)
    if not (distance.shape == t.shape == r.shape) or len(distance) < bins:
        raise ValueError(f"need {bins} or more frames with one distance and error each")
    rows = []
    for group in np.array_split(np.argsort(distance, kind="stable"), bins):
        rows.append(
            {
                "frames": len(group),
                "distance_cm": [
                    float(np.min(distance[group])),
                    float(np.median(distance[group])),
                    float(np.max(distance[group])),
                ],
                "median_translation_cm": float(np.median(t[group])),
                "median_rotation_deg": float(np.median(r[group])),
            }
        )
    return {"spearman": rank_correlation(distance, t), "bins": rows}


def format_error_by_distance(name: str, table: dict) -> str:
    """A short Markdown table of :func:`error_by_distance`."""
    lines = [
        f"{name}: test error by distance to the nearest training view "
        f"(Spearman {table['spearman']:.2f} between distance and cm)",
        "| frames | distance cm (min / median / max) | median cm | median deg |",
        "|---:|---|---:|---:|",
    ]
    for row in table["bins"]:
        low, mid, high = row["distance_cm"]
        lines.append(
            f"| {row['frames']} | {low:.1f} / {mid:.1f} / {high:.1f} | "
            f"{row['median_translation_cm']:.2f} | {row['median_rotation_deg']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def format_cell(t_cm: float | None, r_deg: float | None) -> str:
    """A table cell "translation cm, rotation deg" ("-" for a failure or no number)."""
    if t_cm is None or r_deg is None or not (math.isfinite(t_cm) and math.isfinite(r_deg)):
        return "-"  # the paper's Table 1 marks a method's failure on a subset with a dash
    return f"{t_cm:.1f}, {r_deg:.2f}"


def _number(value: float | None, fmt: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, fmt)


def format_table(
    results: Sequence[Mapping],
    thresholds: Iterable[tuple[float, float]] = DEFAULT_THRESHOLDS,
) -> str:
    """A Markdown table in the layout of the paper's Table 1: one row per scene.

    Each result is an ``evaluate_scene`` output (``scene`` and ``summary``). Cells hold
    "median translation cm, median rotation deg"; the paper's SGL numbers are a reference
    column ("-" when the paper has no such scene), followed by the accuracy percentages,
    failures, frames and frames/s. An alpha sweep gives one row per alpha; a result with a
    ``method`` (the classical baseline) names it after the scene and has no alpha.
    """
    thresholds = tuple(thresholds)
    header = ["Scene", "alpha", "ours (cm, °)", "SGL paper (cm, °)"]
    header += [f"{cm:g}cm/{deg:g}° %" for cm, deg in thresholds]
    header += ["failures", "frames", "frames/s"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for result in results:
        s = result["summary"]
        key = paper_key(result["scene"])
        name = PAPER_NAMES[key] if key else result["scene"]
        if result.get("method"):  # a classical baseline's row (sgl_jax.baseline)
            name = f"{name} ({result['method']})"
        paper = PAPER_SGL.get(key, (None, None))
        row = [name, _number(result.get("alpha"), ".2f")]
        row += [
            format_cell(s["median_translation_cm"], s["median_rotation_deg"]),
            format_cell(*paper),
        ]
        row += [_number(s.get(threshold_key(cm, deg)), ".1f") for cm, deg in thresholds]
        row += [str(s["failures"]), str(s["frames"]), _number(s["frames_per_second"], ".1f")]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
