"""Shared by the sharding scripts (tests/test_sharding.py runs them): a tiny config, one
fixed batch and :func:`run`, two stage-1 steps on one device or on a mesh.

Importing this starts no JAX backend, so a script can still set up ``jax.distributed`` first.
"""

import jax
import numpy as np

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
    depth=np.where(rng.random((B, H, W)) < 0.8, rng.uniform(2.0, 4.0, (B, H, W)), 0.0).astype(
        np.float32
    ),
    has_depth=np.array([True, False, True, True]),
)


def run(mesh):
    """The train state and last metrics after two stage-1 steps (``mesh`` None: one device)."""
    params = model.init_params(jax.random.PRNGKey(1), config.model)
    state = train.create_train_state(params, config.train)
    if mesh is None:
        device = jax.local_devices()[0]
        state = jax.device_put(state, device)
        placed = jax.device_put(batch, device)
    else:
        state = sharding.replicate(state, mesh)
        placed = sharding.shard_batch(batch, mesh)
    for _step in range(2):
        state, metrics = train.train_step_stage1(state, placed, config)
    return state, metrics
