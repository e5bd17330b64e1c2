"""Benchmarks of sgl_jax against a PyTorch twin of the network (``python -m benchmarks.run``).

Not part of the installed package: run from the repository root. torch is optional (the
``bench`` extra); without it the PyTorch columns are null.
"""

import os

# NumPy's OpenBLAS keeps its worker threads spinning for about 2^28 cycles (~0.1 s) after each
# multithreaded call. The fp32 matmul that the benchmarks time in every round would so steal a
# core from whatever runs next: the CPU net's 480x640 forward, timed right after it, took 44
# against 26 ms (docs/PERFORMANCE.md, session 30). 4 is OpenBLAS's shortest timeout. Set here,
# before NumPy loads, because `python -m benchmarks.X` imports this package first.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
