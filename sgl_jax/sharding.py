"""Data parallelism: the 1-D device mesh over the batch, placement of state and batches, and
the optional multi-host start through ``jax.distributed``.

The same code runs on one CPU, several local GPUs and several hosts: parameters and optimiser
state are replicated over a 1-D :class:`jax.sharding.Mesh` (axis ``"batch"``) and each batch is
split along its leading axis. Under ``jax.jit`` the mean over the batch then becomes an
all-reduce, so a sharded step computes the single-device result.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def maybe_initialize_distributed(environ: Mapping[str, str] | None = None) -> bool:
    """Starts ``jax.distributed`` when the environment asks for it; returns whether it did.

    ``JAX_COORDINATOR_ADDRESS`` (with ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``) starts an
    explicitly described cluster; ``SGL_DISTRIBUTED=1`` lets JAX detect Slurm, Open MPI or a
    Cloud TPU pod. Otherwise nothing happens (one process, its local devices). Must run before
    any other JAX computation.
    """
    environ = os.environ if environ is None else environ
    explicit = bool(environ.get("JAX_COORDINATOR_ADDRESS"))
    if explicit:
        missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if k not in environ]
        if missing:
            raise ValueError(
                f"JAX_COORDINATOR_ADDRESS is set but {missing} are not; set all three to start "
                "a multi-host run, or unset it for a single process"
            )
    elif environ.get("SGL_DISTRIBUTED", "0").lower() not in ("1", "true", "yes"):
        return False
    # CPU processes exchange their all-reduces through Gloo (XLA:CPU has no default); GPU and
    # TPU backends ignore the setting.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if explicit:
        jax.distributed.initialize(
            coordinator_address=environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(environ["JAX_NUM_PROCESSES"]),
            process_id=int(environ["JAX_PROCESS_ID"]),
        )
    else:
        jax.distributed.initialize()
    return True


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh (axis ``"batch"``) over ``devices`` (default: every device of every host)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("make_mesh: no devices given")
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding that keeps a full copy on every device of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    """The sharding that splits the leading (batch) axis over ``mesh``."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """``tree`` (params, optimiser state) placed fully on every device of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """A host batch of arrays ``[B, ...]`` as global arrays split along B over ``mesh``.

    Every process holds the same global batch (the pipeline's order is a pure function of
    (seed, step)) and contributes the rows of its own devices, so multi-host runs need no data
    exchange. B must be a multiple of the number of devices.
    """
    n_devices = mesh.devices.size
    n_processes = jax.process_count()
    sharding = batch_sharded(mesh)
    out = {}
    for name, value in batch.items():
        value = np.asarray(value)
        if value.ndim == 0 or value.shape[0] % n_devices:
            raise ValueError(
                f"batch[{name!r}] has shape {value.shape}: its leading (batch) axis must be a "
                f"multiple of the {n_devices} devices of the mesh (set train.batch_size, or "
                "train.stage2_batch_size in stage 2)"
            )
        if n_processes == 1:
            out[name] = jax.device_put(value, sharding)
        else:
            rows = value.shape[0] // n_processes
            start = jax.process_index() * rows
            local = value[start : start + rows]
            out[name] = jax.make_array_from_process_local_data(sharding, local, value.shape)
    return out
