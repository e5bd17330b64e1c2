"""Prints ``(dataset, preset, config.dataset)`` of every preset, loaded by import (run from
another directory by tests/test_packaging.py: the presets must not depend on the clone)."""

from sgl_jax import config as c

print(
    sorted((d, p, c.load_preset(d, p).dataset) for d in c.PRESET_MODULES for p in ("cpu", "paper"))
)
