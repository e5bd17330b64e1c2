"""Scene discovery and layout detection: ``open_scene(name)`` -> :class:`Scene`.

The data root is the ``data_root`` argument, else ``$SGL_DATA``, else ``./data``; a scene NAME
resolves to ``<root>/NAME`` or ``<root>/<dataset>/NAME`` (any sub-folder of the root). The
layout is detected from the files present: 7-Scenes split files, Cambridge list files, the
DSAC*/ACE ``train|test/{rgb,poses}`` folders (``dsac_layout``), or a COLMAP project
(``images/`` + ``sparse/0``; ``colmap``).
"""

from __future__ import annotations

import os
from pathlib import Path

from sgl_jax.config import DataConfig
from sgl_jax.data import cambridge, colmap_scene, dsac_layout, seven_scenes
from sgl_jax.data.records import Problems, Scene

DATA_ENV = "SGL_DATA"
WHERE_TO_GET = (
    "Microsoft 7-Scenes: https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/"
    " (unzip each scene and its seq-XX.zip files); Cambridge Landmarks: "
    "https://www.repository.cam.ac.uk/handle/1810/251342 (e.g. KingsCollege); or write a "
    "synthetic scene with `bin/make-scene data/synthetic/room`."
)


def data_root(data_root: str | Path | None = None) -> Path:
    """The data root: the argument, else ``$SGL_DATA``, else ``./data``."""
    if data_root is not None:
        return Path(data_root)
    return Path(os.environ.get(DATA_ENV, "data"))


def find_scene(name: str, root: str | Path | None = None) -> Path:
    """Folder of scene ``name``: ``<root>/name`` or ``<root>/<dataset>/name`` (or ``name``
    itself when it is a path with a folder part, e.g. ``data/synthetic/room``).

    Raises FileNotFoundError listing what was looked for and where to get the data.
    """
    base = data_root(root)
    direct = Path(name)
    if (direct.is_absolute() or len(direct.parts) > 1) and direct.is_dir():
        return direct  # a path to the scene folder itself
    candidates = [base / name]
    if base.is_dir():
        candidates += sorted(child / name for child in base.iterdir() if child.is_dir())
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"scene {name!r} not found: looked for {base / name} and {base}/<dataset>/{name} "
        f"(data root from {'the argument' if root is not None else '$' + DATA_ENV + ' or ./data'})."
        f" Get the data from {WHERE_TO_GET}"
    )


def detect_layout(folder: Path) -> str:
    """``"7scenes"``, ``"cambridge"``, ``"dsac"`` (DSAC*/ACE train/test folders) or
    ``"colmap"`` (a COLMAP project) from the files in ``folder``; ValueError otherwise."""
    if seven_scenes.is_seven_scenes(folder):
        return "7scenes"
    if cambridge.is_cambridge(folder):
        return "cambridge"
    if dsac_layout.is_dsac_layout(folder):
        return "dsac"
    if colmap_scene.is_colmap_scene(folder):
        return "colmap"
    expected_7scenes = ", ".join(seven_scenes.SPLIT_FILES.values())
    expected_cambridge = ", ".join(cambridge.LIST_FILES.values())
    raise ValueError(
        f"{folder}: unknown layout; expected 7-Scenes ({expected_7scenes}), Cambridge "
        f"({expected_cambridge}), DSAC*/ACE (train/rgb + train/poses) or a COLMAP project "
        "(images/ + sparse/0)"
    )


def open_scene(
    name: str,
    data_root: str | Path | None = None,
    *,
    config: DataConfig | None = None,
    skip_bad_frames: bool | None = None,
    depth_dir: str | Path | None = None,
    short_side: int | None = None,
    sparse: bool = True,
) -> Scene:
    """Opens scene ``name`` (see module doc for discovery) with its layout detected.

    ``config`` supplies defaults (``skip_bad_frames``, ``cambridge_short_side``) and the
    7-Scenes calibration (``seven_scenes_calibration``); explicit options override it.
    ``depth_dir``: 7-Scenes depth already rendered in the colour camera.
    ``short_side``: Cambridge images are rescaled to this short side (K scaled to match;
    default ``config.cambridge_short_side``); COLMAP projects too (default: as stored).
    ``sparse``: Cambridge frames carry the SfM points they see.
    """
    config = DataConfig() if config is None else config
    skip = config.skip_bad_frames if skip_bad_frames is None else skip_bad_frames
    folder = find_scene(name, data_root)
    layout = detect_layout(folder)
    problems = Problems(skip)
    if depth_dir is not None and layout != "7scenes":
        raise ValueError(f"depth_dir applies to 7-Scenes scenes only; {folder} is {layout}")
    if layout == "7scenes":
        splits = seven_scenes.open_seven_scenes(
            folder, problems, depth_dir=depth_dir, calibration=config.seven_scenes_calibration
        )
    elif layout == "cambridge":
        splits = cambridge.open_cambridge(
            folder,
            problems,
            short_side=config.cambridge_short_side if short_side is None else short_side,
            sparse=sparse,
        )
    elif layout == "dsac":
        splits = dsac_layout.open_dsac_layout(folder, problems)
    else:
        splits = colmap_scene.open_colmap_scene(folder, problems, short_side=short_side)
    return Scene(name=name, root=folder, layout=layout, splits=splits, bad_frames=problems.found)
