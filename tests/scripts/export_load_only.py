"""Loads the export at ``argv[1]`` and localizes one random 64x48 image, then prints the
sorted ``sgl_jax`` modules this process imported (tests/test_export.py checks that no
training code is among them)."""

import sys

import numpy as np

import sgl_jax.export as e

m = e.load(sys.argv[1])
K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
image = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
result = m(image, K)
print(sorted(n for n in sys.modules if n.split(".")[0] == "sgl_jax"))
