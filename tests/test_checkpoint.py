"""Params round trip through orbax, and finding params in a training workdir."""

import dataclasses
import json
import shutil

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
