"""Saving and loading network parameters (:class:`~sgl_jax.model.SGLParams`) with orbax.

Owns the on-disk layout of params and how :func:`sgl_jax.load` finds them.

**Params directory** (written by :func:`save_params`)::

    <dir>/                      an orbax StandardCheckpointer directory of the tree
                                {"variables": flax variables, "scene_center": [3] float32}
    <dir>/model_config.json     the ModelConfig (architecture), written after orbax finished

**Training workdir** (written by :func:`save_checkpoint` through the orbax CheckpointManager of
:func:`checkpoint_manager`)::

    <workdir>/checkpoints/<step>/params/    the same orbax tree as above (item "params")
    <workdir>/checkpoints/<step>/train_state/  {"step": [] int32, "opt_state": optax state}
                                            (item "train_state", what a resumed run restores)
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
import logging
import os
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from sgl_jax.config import Config, ModelConfig, TrainConfig, from_dict, to_dict
from sgl_jax.model import SGLParams, init_params

LOG = logging.getLogger("sgl_jax.checkpoint")

MODEL_CONFIG_FILE = "model_config.json"
RUN_CONFIG_FILE = "config.json"  # the run's Config at the top of a training workdir
ORBAX_METADATA_FILE = "_METADATA"
CHECKPOINTS_DIR = "checkpoints"
PARAMS_ITEM = "params"
TRAIN_STATE_ITEM = "train_state"  # step and optimiser state, beside the params item
CONFIG_ITEM = "config"


def _tree(params: SGLParams) -> dict:
    """The orbax tree of a params directory and of a checkpoint's params item."""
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


# ----------------------------------------------------------------------------- training workdirs


def checkpoint_manager(workdir: str | os.PathLike, config: TrainConfig) -> ocp.CheckpointManager:
    """orbax manager of ``<workdir>/checkpoints/<step>/{params, train_state, config}``,
    keeping the newest ``keep_checkpoints`` steps."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=config.keep_checkpoints, create=True, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(
        Path(workdir).absolute() / CHECKPOINTS_DIR,
        options=options,
        item_names=(PARAMS_ITEM, TRAIN_STATE_ITEM, CONFIG_ITEM),
    )


def save_checkpoint(manager: ocp.CheckpointManager, state: Any, config: Config) -> int:
    """Writes a train state (anything with ``step``, ``params`` and ``opt_state``, e.g.
    :class:`sgl_jax.train.TrainState`) at its step, synchronously and finalised atomically;
    returns the step."""
    step = int(state.step)
    manager.save(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(_tree(state.params)),
            train_state=ocp.args.StandardSave({"step": state.step, "opt_state": state.opt_state}),
            config=ocp.args.JsonSave(to_dict(config)),
        ),
    )
    manager.wait_until_finished()
    return step


def restore_checkpoint(manager: ocp.CheckpointManager, target: Any) -> tuple[Any, int] | None:
    """The newest checkpoint that restores into ``target``'s structure, as ``target`` with its
    ``step``, params and ``opt_state`` replaced, and its step (``None`` if none).

    A step whose files fail to restore (cut short, corrupted) is reported and skipped in
    favour of the next older one.
    """
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            restored = manager.restore(
                step,
                args=ocp.args.Composite(
                    params=ocp.args.StandardRestore(_tree(abstract.params)),
                    train_state=ocp.args.StandardRestore(
                        {"step": abstract.step, "opt_state": abstract.opt_state}
                    ),
                ),
            )
        except Exception as error:  # noqa: BLE001 - orbax raises many types for a bad step
            LOG.warning(
                "checkpoint %d in %s is unusable (%s); trying older", step, manager.directory, error
            )
            continue
        params = target.params.replace(**restored[PARAMS_ITEM])
        train_state = restored[TRAIN_STATE_ITEM]
        state = target.replace(
            step=train_state["step"], params=params, opt_state=train_state["opt_state"]
        )
        return state, step
    return None


def checkpoint_train_config(manager: ocp.CheckpointManager, step: int) -> TrainConfig | None:
    """The ``train`` section of the config saved with checkpoint ``step`` (``None``: none)."""
    try:
        saved = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))[
            CONFIG_ITEM
        ]
    except Exception as error:  # noqa: BLE001 - orbax raises many types for a missing item
        LOG.warning("checkpoint %d has no readable config (%s)", step, error)
        return None
    return from_dict(TrainConfig, saved.get("train", {}))
