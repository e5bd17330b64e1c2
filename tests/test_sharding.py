"""Data parallelism: a stage-1 step sharded over two (forced host) devices, or over two
processes of a ``jax.distributed`` cluster, gives the single-device result; batch placement
and the multi-host switch reject bad input."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from sgl_jax import sharding

_SETUP = textwrap.dedent(
    """
    import json, sys, jax, numpy as np
    from sgl_jax import model, sharding, train
    from sgl_jax.config import Config, LossConfig, ModelConfig, TrainConfig

    config = Config(
        model=ModelConfig(width=0.125, spatial_layers=2),
        # A fixed anchor pixel: with the default "confidence" target, the nearly flat
        # confidences of an untrained net make argmax ties that rounding flips between layouts.
        loss=LossConfig(coord_target="centre"),
        train=TrainConfig(batch_size=4, stage1_steps=4, learning_rate=1e-3, warmup_steps=0),
    )
    rng = np.random.default_rng(0)
    B, H, W = 4, 32, 48
    K = np.array([[40.0, 0, 23.0], [0, 42.0, 17.0], [0, 0, 1]], np.float32)
    pose = np.eye(4, dtype=np.float32)
    batch = dict(
        image=rng.integers(0, 256, (B, H, W, 3)).astype(np.uint8),
        K=np.tile(K, (B, 1, 1)),
        cam_to_world=np.tile(pose, (B, 1, 1)),
        coords=(rng.normal(size=(B, H // 8, W // 8, 64, 3)) + [0, 0, 3]).astype(np.float32),
        valid=rng.random((B, H // 8, W // 8, 64)) < 0.8,
        has_depth=np.array([True, False, True, True]),
    )

    def run(mesh):
        params = model.init_params(jax.random.PRNGKey(1), config.model)
        state = train.create_train_state(params, config.train)
        if mesh is None:
            device = jax.local_devices()[0]
            state = jax.device_put(state, device)
            placed = jax.device_put(batch, device)
        else:
            state = sharding.replicate(state, mesh)
            placed = sharding.shard_batch(batch, mesh)
        for step in range(2):
            state, metrics = train.train_step_stage1(
                state, placed, train.step_key(0, step), config
            )
        return state, metrics
    """
)

# Runs in a fresh process: the device count is fixed when JAX starts.
_SHARDED_VS_SINGLE = _SETUP + textwrap.dedent(
    """
    assert jax.device_count() == 2, jax.devices()
    single, m1 = run(None)
    mesh = sharding.make_mesh()
    try:
        sharding.shard_batch({"image": batch["image"][:3]}, mesh)
        indivisible_rejected = False
    except ValueError:
        indivisible_rejected = True
    sharded, m2 = run(mesh)
    leaves1 = jax.tree_util.tree_leaves(single.params.variables)
    leaves2 = jax.tree_util.tree_leaves(sharded.params.variables)
    print(json.dumps(dict(
        max_param_diff=max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                           for a, b in zip(leaves1, leaves2)),
        max_param_change=max(float(np.max(np.abs(np.asarray(a))))
                             for a in jax.tree_util.tree_leaves(
                                 jax.tree_util.tree_map(lambda x, y: x - y,
                                                        single.params.variables,
                                                        model.init_params(jax.random.PRNGKey(1),
                                                                          config.model).variables))),
        loss=[float(m1["loss"]), float(m2["loss"])],
        replicated=all(x.sharding.is_fully_replicated for x in leaves2),
        devices=len(leaves2[0].sharding.device_set),
        step=int(sharded.step),
        indivisible_rejected=indivisible_rejected,
    )))
    """
)


def test_sharded_step_equals_single_device_step():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", _SHARDED_VS_SINGLE],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["step"] == 2
    assert result["indivisible_rejected"]
    assert result["devices"] == 2 and result["replicated"]
    # The update moved the params (so equality is not vacuous) and both runs agree.
    assert result["max_param_change"] > 1e-4
    assert result["max_param_diff"] < 1e-5
    np.testing.assert_allclose(result["loss"][0], result["loss"][1], rtol=1e-5)


# One of two processes of a jax.distributed cluster (one CPU device each), or (no coordinator
# in the environment) the single-device reference; both save the params after two steps.
_PROCESS = _SETUP + textwrap.dedent(
    """
    distributed = sharding.maybe_initialize_distributed()
    state, metrics = run(sharding.make_mesh() if distributed else None)
    leaves = jax.tree_util.tree_leaves(state.params.variables)
    np.savez(sys.argv[1], *[np.asarray(x.addressable_data(0)) for x in leaves])
    print(json.dumps(dict(processes=jax.process_count(), devices=jax.device_count(),
                          loss=float(metrics["loss"]))))
    """
)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def test_two_process_step_equals_single_device_step(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    cluster = dict(JAX_COORDINATOR_ADDRESS=f"localhost:{_free_port()}", JAX_NUM_PROCESSES="2")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _PROCESS, str(tmp_path / f"process{i}.npz")],
            env=dict(env, **cluster, JAX_PROCESS_ID=str(i)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    reference = subprocess.run(
        [sys.executable, "-c", _PROCESS, str(tmp_path / "single.npz")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    outputs = [proc.communicate(timeout=300) for proc in procs]
    for proc, (_, err) in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, err[-3000:]
    assert reference.returncode == 0, reference.stderr[-3000:]
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outputs]
    single = json.loads(reference.stdout.strip().splitlines()[-1])
    assert [r["processes"] for r in results] == [2, 2] and single["processes"] == 1
    assert [r["devices"] for r in results] == [2, 2]
    for result in results:
        np.testing.assert_allclose(result["loss"], single["loss"], rtol=1e-5)
    expected = np.load(tmp_path / "single.npz")
    for i in range(2):
        got = np.load(tmp_path / f"process{i}.npz")
        assert len(got.files) == len(expected.files) > 0
        for name in expected.files:
            np.testing.assert_allclose(got[name], expected[name], atol=1e-5)


def test_shard_batch_places_rows_and_rejects_scalars():
    mesh = sharding.make_mesh(jax.devices()[:1])
    batch = {"x": np.arange(6, dtype=np.float32).reshape(3, 2)}
    placed = sharding.shard_batch(batch, mesh)
    np.testing.assert_array_equal(np.asarray(placed["x"]), batch["x"])
    with pytest.raises(ValueError, match=r"batch\['s'\].*leading \(batch\) axis"):
        sharding.shard_batch({"s": np.float32(1.0)}, mesh)


def test_distributed_start_only_when_asked():
    assert sharding.maybe_initialize_distributed({}) is False
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES"):
        sharding.maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "localhost:1234"})
