"""What a training workdir holds besides its newest params: its scene and its checkpoints.

Owns two conventions of the tools that read a workdir (``bin/show-bundles``, ``bin/localize``,
``bin/export``): the scene of a workdir is ``--scene`` when given, else the workdir's folder
name (``bin/train``'s default workdir is ``runs/<scene>``, ``bin/reproduce``'s cells are
``<root>/<cell>/<scene>``); and the checkpoints are every complete
``<workdir>/checkpoints/<step>/params``, oldest first.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sgl_jax import checkpoint
from sgl_jax.config import Config


def scene_name(workdir: str | Path, scene: str | None = None) -> str:
    """``scene``, else the workdir's folder name."""
    return scene or Path(workdir).resolve().name


def open_run_scene(
    workdir: str | Path,
    config: Config,
    scene: str | None = None,
    data_root: str | Path | None = None,
) -> Any:
    """The :class:`~sgl_jax.data.Scene` a workdir was trained on (see the module docstring).

    Raises ``FileNotFoundError`` / ``ValueError`` (as ``sgl_jax.data.open_scene``) naming the
    scene it looked for.
    """
    from sgl_jax import data

    name = scene_name(workdir, scene)
    try:
        return data.open_scene(name, data_root, config=config.data)
    except (FileNotFoundError, ValueError) as error:
        raise type(error)(
            f"scene {name!r} of {workdir} (pass --scene/--data-root): {error}"
        ) from error


def checkpoint_steps(workdir: str | Path) -> list[tuple[int, Path]]:
    """``(step, params dir)`` of every complete checkpoint of ``workdir``, oldest first."""
    root = Path(workdir) / checkpoint.CHECKPOINTS_DIR
    steps = sorted(int(p.name) for p in root.iterdir() if p.name.isdigit()) if root.is_dir() else []
    found = []
    for step in steps:
        try:
            found.append((step, checkpoint.find_params_dir(root / str(step))))
        except FileNotFoundError:
            continue  # a save cut short: orbax never finalised it
    return found
