"""Benchmarks of sgl_jax against a PyTorch twin of the network (``python -m benchmarks.run``).

Not part of the installed package: run from the repository root. torch is optional (the
``bench`` extra); without it the PyTorch columns are null.
"""
