"""Pseudo ground-truth pose lists (7-Scenes / 12-Scenes SfM pGT) and the ``--poses`` option.

A pGT file (Brachmann et al., ICCV 2021, ``pgt/sfm/7scenes/chess_test.txt``) has one line per
frame: ``seq-XX/frame-XXXXXX.color.png qw qx qy qz tx ty tz [f]`` -- a **world-to-camera**
quaternion (w first) and translation, ``p_cam = R(q) p_world + t`` (COLMAP's convention), and
the re-estimated focal length of the RGB camera (absent in estimate files). This module parses
such lists, matches them to a scene's frames by name and substitutes the poses (and
``fx = fy = f`` with the principal point unchanged) so training and evaluation can run against
either ground truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sgl_jax.data.colmap import cam_to_world_from_colmap
from sgl_jax.data.records import DataError, Frame, FrameList, Scene

LOG = logging.getLogger("sgl_jax.data")
POSE_KINDS = ("gt", "pgt")
_SUFFIX = re.compile(r"(\.color)?\.(png|jpg|jpeg)$", re.IGNORECASE)


@dataclasses.dataclass(frozen=True)
class PoseList:
    """Parsed pose lines: ``keys`` (see :func:`frame_key`), ``cam_to_world`` [N, 4, 4] float64,
    ``focal`` [N] float64 (NaN where the line has none), ``sources`` ("file:line") per entry."""

    keys: list[str]
    cam_to_world: np.ndarray
    focal: np.ndarray
    sources: list[str]

    def index(self) -> dict[str, int]:
        return {key: i for i, key in enumerate(self.keys)}


def frame_key(name: str) -> str:
    """The matching key of a frame or file name: image suffix dropped, ``/`` -> ``-``.

    ``seq-01/frame-000000.color.png`` (pGT), ``seq-01/frame-000000`` (7-Scenes loader) and
    ``seq-01-frame-000000`` (DSAC*/ACE layout) all give ``seq-01-frame-000000``.
    """
    return _SUFFIX.sub("", name.strip()).replace("/", "-")


def read_pose_list(paths: Sequence[str | Path]) -> PoseList:
    """All lines of the pGT files ``paths`` (e.g. a scene's train and test files) in one list."""
    keys, qt, focal, sources = [], [], [], []
    seen: dict[str, str] = {}
    for path in map(Path, paths):
        try:
            lines = path.read_text().splitlines()
        except OSError as error:
            raise DataError(path, f"cannot read pose list ({error})") from None
        for number, line in enumerate(lines, 1):
            fields = line.split()
            if not fields or fields[0].startswith("#"):
                continue
            where = f"{path}:{number}"
            if len(fields) not in (8, 9):
                raise DataError(
                    path, f"line {number}: expected 'name qw qx qy qz tx ty tz [f]', got {line!r}"
                )
            try:
                values = [float(v) for v in fields[1:]]
            except ValueError:
                raise DataError(path, f"line {number}: non-number in {line!r}") from None
            key = frame_key(fields[0])
            if key in seen:
                raise DataError(path, f"line {number}: frame {fields[0]!r} already at {seen[key]}")
            seen[key] = where
            if not np.all(np.isfinite(values)) or np.linalg.norm(values[:4]) < 1e-6:
                raise DataError(path, f"line {number}: non-finite or zero quaternion in {line!r}")
            keys.append(key)
            qt.append(values[:7])
            focal.append(values[7] if len(values) == 8 else np.nan)
            sources.append(where)
    if not keys:
        raise DataError(", ".join(map(str, paths)), "pose lists hold no poses")
    qt = np.array(qt, np.float64)
    return PoseList(keys, cam_to_world_from_colmap(qt[:, :4], qt[:, 4:]), np.array(focal), sources)


def match_frames(poses: PoseList, names: Sequence[str]) -> np.ndarray:
    """Row ``[N]`` int64 of ``poses`` for each frame name (-1 where the list lacks it)."""
    index = poses.index()
    return np.array([index.get(frame_key(name), -1) for name in names], np.int64)


def substitute_poses(frames: FrameList, poses: PoseList, rows: np.ndarray) -> FrameList:
    """``frames`` with pose ``rows[i]`` of ``poses`` for frame i; where that line has a focal,
    K becomes ``fx = fy = f`` with the frame's principal point unchanged."""
    if np.any(rows < 0):
        raise ValueError("every frame needs a pose row; check match_frames first")
    cam_to_world = poses.cam_to_world[rows]
    Ks = np.stack([_with_focal(frames.K(i), poses.focal[r]) for i, r in enumerate(rows)])

    def load(index: int) -> Frame:
        return dataclasses.replace(
            frames[index], cam_to_world=cam_to_world[index].copy(), K=Ks[index].copy()
        )

    return FrameList(
        names=frames.names,
        cam_to_world=cam_to_world,
        intrinsics=Ks,
        load=load,
        image_size=frames.image_size,
        has_depth=frames.has_depth,
    )


def _with_focal(K: np.ndarray, focal: float) -> np.ndarray:
    if np.isnan(focal):
        return K
    K = K.copy()
    K[0, 0] = K[1, 1] = focal
    return K


def apply_pgt(scene: Scene, paths: Sequence[str | Path]) -> Scene:
    """``scene`` with the poses (and focals) of pGT files ``paths`` substituted.

    A split the files fully cover gets the pGT; one they do not touch at all is dropped (with a
    warning: pass both the train and the test file to keep both); a partly covered split is an
    error naming the missing frames, since it means the wrong files or scene.
    """
    poses = read_pose_list(paths)
    splits = {}
    for which, frames in scene.splits.items():
        rows = match_frames(poses, frames.names)
        missing = [name for name, row in zip(frames.names, rows, strict=True) if row < 0]
        if len(missing) == len(rows):
            LOG.warning("pose lists %s cover no frame of split %r: split dropped", paths, which)
            continue
        if missing:
            raise DataError(
                ", ".join(map(str, paths)),
                f"{len(missing)} of {len(rows)} frames of split {which!r} of scene "
                f"{scene.name!r} have no pose, e.g. {missing[:3]}",
            )
        splits[which] = substitute_poses(frames, poses, rows)
    if not splits:
        raise DataError(
            ", ".join(map(str, paths)),
            f"no frame of scene {scene.name!r} is in these pose lists (e.g. "
            f"{poses.keys[0]!r} vs the scene's {next(iter(scene.splits.values())).names[:1]})",
        )
    return dataclasses.replace(scene, splits=splits)


def apply_pose_override(scene: Scene, kind: str = "gt", paths: Sequence[str | Path] = ()) -> Scene:
    """The ``--poses`` option: ``"gt"`` returns ``scene`` unchanged, ``"pgt"`` applies files."""
    if kind == "gt":
        if paths:
            raise ValueError("--poses gt takes no files")
        return scene
    if kind == "pgt":
        if not paths:
            raise ValueError("--poses pgt needs at least one pose-list FILE")
        return apply_pgt(scene, paths)
    raise ValueError(f"--poses must be one of {POSE_KINDS}, got {kind!r}")


class _PosesAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        kind, *paths = values
        if kind not in POSE_KINDS:
            parser.error(f"{option_string}: KIND must be one of {POSE_KINDS}, got {kind!r}")
        if (kind == "pgt") != bool(paths):
            parser.error(f"{option_string}: use 'gt' or 'pgt FILE [FILE ...]'")
        setattr(namespace, self.dest, (kind, tuple(paths)))


def add_poses_argument(parser: argparse.ArgumentParser) -> None:
    """Adds ``--poses gt | pgt FILE [FILE ...]``; ``args.poses`` is ``(kind, files)``, for
    ``apply_pose_override(scene, *args.poses)``."""
    parser.add_argument(
        "--poses",
        nargs="+",
        action=_PosesAction,
        default=("gt", ()),
        metavar="KIND [FILE",
        help="ground truth to train/evaluate against: 'gt' (the dataset's poses, default) or "
        "'pgt FILE [FILE ...]' (pseudo-GT lists 'name qw qx qy qz tx ty tz f', world-to-camera)",
    )
