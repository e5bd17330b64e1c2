"""Data parallelism: a stage-1 step sharded over two (forced host) devices, or over two
processes of a ``jax.distributed`` cluster, gives the single-device result; batch placement
and the multi-host switch reject bad input."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from sgl_jax import sharding

from helpers import SCRIPTS, run_script


@pytest.mark.slow
def test_sharded_step_equals_single_device_step():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    # A fresh process: the device count is fixed when JAX starts.
    proc = run_script("sharded_vs_single.py", env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["step"] == 2
    assert result["indivisible_rejected"]
    assert result["devices"] == 2 and result["replicated"]
    # The update moved the params (so equality is not vacuous) and both runs agree.
    assert result["max_param_change"] > 1e-4
    assert result["max_param_diff"] < 1e-5
    np.testing.assert_allclose(result["loss"][0], result["loss"][1], rtol=1e-5)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_two_process_step_equals_single_device_step(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    cluster = dict(JAX_COORDINATOR_ADDRESS=f"localhost:{_free_port()}", JAX_NUM_PROCESSES="2")
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(SCRIPTS / "sharded_process.py"),
                str(tmp_path / f"process{i}.npz"),
            ],
            env=dict(env, **cluster, JAX_PROCESS_ID=str(i)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    # No coordinator in its environment: the single-device reference.
    reference = run_script("sharded_process.py", str(tmp_path / "single.npz"), env=env, timeout=300)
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
