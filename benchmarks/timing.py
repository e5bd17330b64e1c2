"""Timing primitives: alternating JAX/PyTorch repeats, the fp32 matmul peak, XLA FLOPs, load,
and which CPU the run had (model and instruction-set flags)."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def load_average() -> float:
    """1-minute load average (other processes share the cores; recorded with every case)."""
    return os.getloadavg()[0]


# Instruction-set flags that decide which kernels XLA, oneDNN and PyTorch pick on x86 (the
# CPU kinds this project runs on differ in exactly these: AVX2-only EPYC vs AVX-512/AMX Xeon).
KEY_CPU_FLAGS = (
    "avx2",
    "fma",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
)


def cpu_info(cpuinfo: str | None = None) -> dict:
    """The CPU of this run: ``model``, ``vendor``, ``flags`` (all, sorted), ``key_flags`` (the
    :data:`KEY_CPU_FLAGS` it has) and ``logical_cpus``; parsed from ``/proc/cpuinfo`` (text
    given or read), falling back to :mod:`platform` where that file does not exist."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() not in fields:  # the first processor's entry
            fields[key.strip()] = value.strip()
    flags = sorted(set(fields.get("flags", "").split()))
    return {
        "model": fields.get("model name") or platform.processor() or platform.machine(),
        "vendor": fields.get("vendor_id"),
        "logical_cpus": os.cpu_count(),
        "key_flags": [flag for flag in KEY_CPU_FLAGS if flag in flags],
        "flags": flags,
    }


def time_alternating(
    fns: dict[str, Callable[[], object]],
    repeats: int,
    warmup: int = 1,
    lead_in: bool = True,
) -> dict[str, list[float]]:
    """Wall-clock ms of each callable, run in turn ``repeats`` times after ``warmup`` rounds.

    Each callable must block until its result is ready. Interleaving the frameworks exposes
    them to the same machine load, so their ratio is meaningful even when absolute times move.
    With ``lead_in`` and several callables, every timed call follows one untimed call of the
    same callable, so it runs back to back with itself, as in a training loop: thread pools
    spin-wait after their work, and without the lead-in each callable paid for the one before
    it (a JAX step timed right after the NumPy matmul took 162 ms, against 106 ms after a
    pause; docs/PERFORMANCE.md). A single callable always follows itself.
    """
    lead_in = lead_in and len(fns) > 1
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            if lead_in:
                fn()
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    return times


def median(values: list[float]) -> float:
    return float(statistics.median(values))


def xla_flops(compiled) -> float | None:
    """FLOPs of a compiled XLA executable from its cost analysis (None where unavailable)."""
    try:
        analysis = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends do not implement cost analysis
        return None
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else None
    if not analysis or "flops" not in analysis:
        return None
    return float(analysis["flops"])


def matmul_peak(size: int, repeats: int) -> dict[str, float]:
    """Achieved fp32 GFLOP/s of a ``size`` x ``size`` matmul in NumPy, jax.numpy and torch."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    jmatmul = jax.jit(jnp.matmul)
    fns = {
        "numpy": lambda: np.matmul(a, b),
        "jax": lambda: jmatmul(ja, jb).block_until_ready(),
    }
    try:
        import torch

        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        fns["torch"] = lambda: torch.matmul(ta, tb)
    except ImportError:
        pass
    times = time_alternating(fns, repeats)
    flops = 2.0 * size**3
    # The best repeat: the peak is what the machine can do, not what the load allowed.
    return {name: flops / (min(ms) * 1e-3) / 1e9 for name, ms in times.items()}
