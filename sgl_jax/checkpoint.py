"""Saving and loading network parameters (:class:`~sgl_jax.model.SGLParams`) with orbax.

Owns the on-disk layout of params and how :func:`sgl_jax.load` finds them.

**Params directory** (written by :func:`save_params`)::

    <dir>/                      an orbax StandardCheckpointer directory of the tree
                                {"variables": flax variables, "scene_center": [3] float32}
    <dir>/model_config.json     the ModelConfig (architecture), written after orbax finished

**Training workdir** (written by the trainer's orbax CheckpointManager)::

    <workdir>/checkpoints/<step>/params/    the same orbax tree as above (item "params")
    <workdir>/checkpoints/<step>/config/    the full Config as JSON (orbax JsonSave, item
                                            "config"); its "model" section is the architecture
                                            (:func:`saved_run_config` reads it)
    <workdir>/config.json                   the run's Config once more (RUN_CONFIG_FILE)

:func:`find_params_dir` accepts either (or ``<workdir>/checkpoints`` or one ``<step>`` dir)
and picks the highest step whose params directory is complete (orbax's ``_METADATA`` present
and an architecture found). orbax finalises directories by an atomic rename, so an
interrupted save never looks complete.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from sgl_jax.config import ModelConfig, from_dict, to_dict
from sgl_jax.model import SGLParams, init_params

MODEL_CONFIG_FILE = "model_config.json"
RUN_CONFIG_FILE = "config.json"  # the run's Config at the top of a training workdir
ORBAX_METADATA_FILE = "_METADATA"
CHECKPOINTS_DIR = "checkpoints"
PARAMS_ITEM = "params"
CONFIG_ITEM = "config"


def _tree(params: SGLParams) -> dict:
    return {"variables": params.variables, "scene_center": params.scene_center}


def save_params(
    directory: str | os.PathLike, params: SGLParams, *, overwrite: bool = False
) -> Path:
    """Writes ``params`` to ``directory`` (must not exist unless ``overwrite``); returns it."""
    directory = Path(directory).absolute()
    if directory.exists() and not overwrite:
        raise FileExistsError(f"save_params: {directory} exists; pass overwrite=True to replace")
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(directory, _tree(params), force=overwrite)
    checkpointer.wait_until_finished()
    checkpointer.close()
    # Written last and atomically: its presence marks the directory complete.
    tmp = directory / (MODEL_CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(to_dict(params.config), indent=2, sort_keys=True) + "\n")
    tmp.replace(directory / MODEL_CONFIG_FILE)
    return directory


def saved_run_config(params_dir: Path) -> tuple[dict, Path] | None:
    """The full Config dict a training checkpoint saved beside ``params_dir`` (its ``config``
    item: the first JSON file there with a ``model`` section; orbax writes other files beside
    it) and that file, or None where ``params_dir`` is no ``<step>/params`` or has none."""
    config_item = params_dir.parent / CONFIG_ITEM
    if params_dir.name != PARAMS_ITEM or not config_item.is_dir():
        return None
    for candidate in sorted(config_item.iterdir()):
        if not candidate.is_file():
            continue
        try:
            data = json.loads(candidate.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(data, dict) and isinstance(data.get("model"), dict):
            return data, candidate
    return None


def _model_config_data(params_dir: Path) -> dict | None:
    """The architecture dict beside an orbax params tree, or None if there is none."""
    own = params_dir / MODEL_CONFIG_FILE
    if own.is_file():
        return json.loads(own.read_text())
    saved = saved_run_config(params_dir)
    return None if saved is None else saved[0]["model"]


def _is_complete(params_dir: Path) -> bool:
    return (params_dir / ORBAX_METADATA_FILE).is_file() and _model_config_data(
        params_dir
    ) is not None


def load_params(directory: str | os.PathLike) -> SGLParams:
    """The :class:`SGLParams` saved in a params directory (either layout of the docstring)."""
    directory = Path(directory).absolute()
    if not (directory / ORBAX_METADATA_FILE).is_file():
        raise FileNotFoundError(f"load_params: {directory} is not an orbax params directory")
    data = _model_config_data(directory)
    if data is None:
        raise FileNotFoundError(
            f"load_params: no architecture for {directory}: expected {MODEL_CONFIG_FILE} in it "
            f"or a training '{CONFIG_ITEM}' item beside it"
        )
    config = from_dict(ModelConfig, data)
    abstract = jax.eval_shape(lambda key: init_params(key, config), jax.random.PRNGKey(0))
    target = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _tree(abstract))
    checkpointer = ocp.StandardCheckpointer()
    try:
        tree = checkpointer.restore(directory, target)
    finally:
        checkpointer.close()
    return SGLParams(variables=tree["variables"], scene_center=tree["scene_center"], config=config)


def find_params_dir(path: str | os.PathLike) -> Path:
    """The params directory meant by ``path``: itself, ``<path>/params``, or the newest complete
    ``<path>[/checkpoints]/<step>/params``."""
    path = Path(path).absolute()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint path {path} does not exist")
    for candidate in (path, path / PARAMS_ITEM):
        if _is_complete(candidate):
            return candidate
    steps_root = path / CHECKPOINTS_DIR if (path / CHECKPOINTS_DIR).is_dir() else path
    steps = sorted(
        (int(p.name) for p in steps_root.iterdir() if p.is_dir() and p.name.isdigit()),
        reverse=True,
    )
    for step in steps:
        candidate = steps_root / str(step) / PARAMS_ITEM
        if _is_complete(candidate):
            return candidate
    raise FileNotFoundError(
        f"no complete params under {path}: expected a params directory ({MODEL_CONFIG_FILE} + "
        f"orbax tree) or <workdir>/{CHECKPOINTS_DIR}/<step>/{PARAMS_ITEM}; steps seen: {steps}"
    )
