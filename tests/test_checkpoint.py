"""Params round trip through orbax, and finding params in a training workdir."""

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from sgl_jax.checkpoint import find_params_dir, load_params, save_params
from sgl_jax.config import Config, to_dict
from sgl_jax.model import apply, init_params

from helpers import TINY_MODEL

CONFIG = TINY_MODEL


@pytest.fixture(scope="module")
def params():
    return init_params(jax.random.PRNGKey(3), CONFIG, scene_center=jnp.array([0.5, 1.5, -2.0]))


def _assert_same(a, b):
    assert a.config == b.config
    np.testing.assert_array_equal(a.scene_center, b.scene_center)
    leaves_a, tree_a = jax.tree_util.tree_flatten(a.variables)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b.variables)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_round_trip(tmp_path, params):
    save_params(tmp_path / "p", params)
    assert json.loads((tmp_path / "p" / "model_config.json").read_text())["spatial_layers"] == 2
    loaded = load_params(tmp_path / "p")
    _assert_same(params, loaded)
    image = jnp.full((1, 16, 24, 3), 100, jnp.uint8)
    forward = jax.jit(apply)
    for x, y in zip(forward(params, image), forward(loaded, image), strict=True):
        np.testing.assert_array_equal(x, y)
    assert find_params_dir(tmp_path / "p") == (tmp_path / "p").absolute()


def test_refuses_to_overwrite(tmp_path, params):
    save_params(tmp_path / "p", params)
    with pytest.raises(FileExistsError, match="overwrite"):
        save_params(tmp_path / "p", params)
    other = params.replace(scene_center=jnp.zeros(3))
    save_params(tmp_path / "p", other, overwrite=True)
    np.testing.assert_array_equal(load_params(tmp_path / "p").scene_center, np.zeros(3))


def test_training_workdir_newest_complete_step(tmp_path, params):
    """The trainer's layout: orbax CheckpointManager items 'params' and 'config' per step."""
    manager = ocp.CheckpointManager(
        tmp_path / "checkpoints",
        options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False),
        item_names=("params", "config"),
    )
    full = dataclasses.replace(Config(), model=CONFIG)
    for step, center in ((10, 1.0), (20, 2.0)):
        manager.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(
                    {"variables": params.variables, "scene_center": jnp.full(3, center)}
                ),
                config=ocp.args.JsonSave(to_dict(full)),
            ),
        )
    manager.wait_until_finished()
    manager.close()
    # A newer step cut short (no orbax metadata) must be skipped.
    (tmp_path / "checkpoints" / "30" / "params").mkdir(parents=True)
    found = find_params_dir(tmp_path)
    assert found == (tmp_path / "checkpoints" / "20" / "params").absolute()
    loaded = load_params(found)
    _assert_same(params.replace(scene_center=jnp.full(3, 2.0)), loaded)
    assert find_params_dir(tmp_path / "checkpoints") == found
    shutil.rmtree(tmp_path / "checkpoints" / "20" / "config")  # no architecture -> incomplete
    assert find_params_dir(tmp_path) == (tmp_path / "checkpoints" / "10" / "params").absolute()


def test_missing_paths(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_params_dir(tmp_path / "nope")
    (tmp_path / "checkpoints" / "5").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no complete params"):
        find_params_dir(tmp_path)
    with pytest.raises(FileNotFoundError, match="not an orbax params directory"):
        load_params(tmp_path)


# Written by the trainer of commit 68ce1b8 (before issue 13 moved the orbax code into
# sgl_jax.checkpoint): a toy state (variables {"params": {"w": [3], "b": [1]}}, Adam) after two
# updates, saved at step 2 with `train.checkpoint_manager` / `train.save_checkpoint`.
OLD_WORKDIR = Path(__file__).resolve().parent / "fixtures" / "train_checkpoint_68ce1b8"


def _toy_state(train_config):
    from sgl_jax import model, train

    params = model.SGLParams(
        variables={"params": {"w": jnp.zeros(3), "b": jnp.zeros(1)}},
        scene_center=jnp.zeros(3),
        config=CONFIG,
    )
    return train.create_train_state(params, train_config)


def test_a_checkpoint_written_before_issue_13_restores_and_trains_on(tmp_path):
    """Step, params, scene centre, optimiser state and config of the old layout restore, and
    the next update equals the old code's third update (values printed by the old code)."""
    from sgl_jax import checkpoint
    from sgl_jax.config import TrainConfig

    workdir = shutil.copytree(OLD_WORKDIR, tmp_path / "run")
    train_config = TrainConfig(
        learning_rate=1e-2, warmup_steps=0, stage1_steps=3, stage2_steps=2, keep_checkpoints=1
    )
    manager = checkpoint.checkpoint_manager(workdir, train_config)
    try:
        state, step = checkpoint.restore_checkpoint(manager, _toy_state(train_config))
        assert checkpoint.checkpoint_train_config(manager, step) == train_config
    finally:
        manager.close()
    assert step == 2 and int(state.step) == 2
    variables = state.params.variables["params"]
    np.testing.assert_allclose(variables["w"], [0.98264062, -1.98642039, 2.99566913], rtol=1e-7)
    np.testing.assert_allclose(variables["b"], [0.48237515], rtol=1e-7)
    np.testing.assert_allclose(state.params.scene_center, [0.1, 0.2, 0.3], rtol=1e-7)
    grads = {"params": {"w": jnp.array([-1.0, 2.0, 0.5]), "b": jnp.array([-0.5])}}
    state, metrics = state.apply_gradients(grads)
    np.testing.assert_allclose(
        state.params.variables["params"]["w"], [0.98226708, -1.98628402, 2.99632502], rtol=1e-6
    )
    np.testing.assert_allclose(state.params.variables["params"]["b"], [0.48259264], rtol=1e-6)
    np.testing.assert_allclose(float(metrics["learning_rate"]), 0.0028749995, rtol=1e-6)
    # The params item is the layout load_params reads (architecture from the config item).
    assert find_params_dir(workdir) == workdir / "checkpoints" / "2" / "params"
