"""One process of a two-process ``jax.distributed`` cluster (one CPU device each), or, with no
coordinator in the environment, the single-device reference: two stage-1 steps, then the
params saved to ``argv[1]`` (.npz) and one JSON line printed. tests/test_sharding.py runs it.
"""

import json
import sys

import jax
import numpy as np

from sgl_jax import sharding

from sharded_setup import run

distributed = sharding.maybe_initialize_distributed()
state, metrics = run(sharding.make_mesh() if distributed else None)
leaves = jax.tree_util.tree_leaves(state.params.variables)
np.savez(sys.argv[1], *[np.asarray(x.addressable_data(0)) for x in leaves])
print(
    json.dumps(
        dict(
            processes=jax.process_count(),
            devices=jax.device_count(),
            loss=float(metrics["loss"]),
        )
    )
)
