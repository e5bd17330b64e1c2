"""Process-level runtime set-up: the XLA CPU flags, chosen by measurement (docs/PERFORMANCE.md).

This is the one place where XLA CPU flags are set. :func:`configure_xla_for_cpu` must run
before JAX initialises its backend (the bin scripts and ``benchmarks`` call it first thing);
it only touches ``XLA_FLAGS`` when no GPU/TPU platform is requested, and a flag the user
already put in ``XLA_FLAGS`` always wins over ours.
"""

from __future__ import annotations

import os
import sys
import warnings

# Flags measured to speed up the SGL network on XLA:CPU; docs/PERFORMANCE.md has the numbers
# and the command that reproduces them.
CPU_XLA_FLAGS: tuple[str, ...] = ("--xla_cpu_experimental_ynn_fusion_type=",)

_ACCELERATORS = ("gpu", "cuda", "rocm", "tpu", "metal")


def _flag_name(flag: str) -> str:
    return flag.split("=", 1)[0].lstrip("-")


def requested_platforms() -> list[str]:
    """Platforms named by ``JAX_PLATFORMS`` / ``JAX_PLATFORM_NAME`` (lower case; may be empty)."""
    names = os.environ.get("JAX_PLATFORMS", "") or os.environ.get("JAX_PLATFORM_NAME", "")
    return [name.strip().lower() for name in names.split(",") if name.strip()]


def _backend_initialised() -> bool:
    """Whether JAX has started its backends (and so has read ``XLA_FLAGS`` already).

    JAX has no public query for this: the public ways to look at backends
    (``jax.devices()``, ``jax.extend.backend.backends()``) start them, which is exactly what
    must not happen before the flags are set. So this asks the private
    ``jax._src.xla_bridge.backends_are_initialized`` (side-effect free), and where a JAX
    release lacks it answers False: the only cost is a missing warning.
    """
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
    except ImportError:
        return False
    check = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(check()) if check is not None else False


def merge_xla_flags(existing: str, flags: tuple[str, ...] | list[str]) -> str:
    """``existing`` plus each of ``flags`` whose name ``existing`` does not already set."""
    present = {_flag_name(token) for token in existing.split()}
    added = [flag for flag in flags if _flag_name(flag) not in present]
    return " ".join([existing.strip(), *added]).strip()


def configure_xla_for_cpu(flags: tuple[str, ...] | list[str] = CPU_XLA_FLAGS) -> str:
    """Adds the measured XLA CPU ``flags`` to ``os.environ["XLA_FLAGS"]``; returns its value.

    No-op when ``JAX_PLATFORMS``/``JAX_PLATFORM_NAME`` asks for a GPU/TPU, and when JAX's
    backend is already up (then XLA has read its flags; a warning says so). The user's own
    ``XLA_FLAGS`` entries are kept and take precedence over ours flag by flag.
    """
    current = os.environ.get("XLA_FLAGS", "")
    if any(name.startswith(_ACCELERATORS) for name in requested_platforms()):
        return current
    if _backend_initialised():
        warnings.warn(
            "configure_xla_for_cpu() called after JAX initialised its backend; XLA flags "
            "are read once at start-up, so the measured CPU flags are not applied",
            stacklevel=2,
        )
        return current
    merged = merge_xla_flags(current, flags)
    if merged:
        os.environ["XLA_FLAGS"] = merged
    return merged
