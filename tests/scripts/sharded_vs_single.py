"""The stage-1 step on one device and sharded over two; prints one JSON line of comparisons.

Run in a fresh process with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (the device
count is fixed when JAX starts); tests/test_sharding.py does.
"""

import json

import jax
import numpy as np

from sgl_jax import model, sharding

from sharded_setup import batch, config, run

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
initial = model.init_params(jax.random.PRNGKey(1), config.model).variables
change = jax.tree_util.tree_map(lambda x, y: x - y, single.params.variables, initial)
print(
    json.dumps(
        dict(
            max_param_diff=max(
                float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                for a, b in zip(leaves1, leaves2, strict=True)
            ),
            max_param_change=max(
                float(np.max(np.abs(np.asarray(a)))) for a in jax.tree_util.tree_leaves(change)
            ),
            loss=[float(m1["loss"]), float(m2["loss"])],
            replicated=all(x.sharding.is_fully_replicated for x in leaves2),
            devices=len(leaves2[0].sharding.device_set),
            step=int(sharded.step),
            indivisible_rejected=indivisible_rejected,
        )
    )
)
