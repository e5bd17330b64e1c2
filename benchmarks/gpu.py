"""GPU benchmark (run by ``benchmarks/gpu.sh``): forward frames/s and train images/s at
480x640 for the paper-size net, float32 vs bfloat16 compute, batch 1/4/8, and device memory.

Stays within a wall-clock budget (``--budget-s``, default 270 s): cases that would start after
it are listed as skipped. Memory is ``device.memory_stats()``; ``peak_bytes_in_use`` is the
process's peak so far, so cases run in increasing batch order.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.cases import Shape, default_train_step, random_params, synthetic_batch
from benchmarks.timing import median, time_alternating
from sgl_jax import model
from sgl_jax.config import ModelConfig


def memory() -> dict:
    stats = jax.devices()[0].memory_stats() or {}
    return {k: stats.get(k) for k in ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--budget-s", type=float, default=270.0)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    args = parser.parse_args()
    start = time.perf_counter()
    rows, skipped = [], []
    for batch in (1, 4, 8):
        for dtype in ("bfloat16", "float32"):
            shape = Shape("paper", args.height, args.width, batch)
            if time.perf_counter() - start > args.budget_s:
                for kind in ("forward", "train"):
                    name = f"{kind}/{dtype}/{shape.tag}"
                    skipped.append({"name": name, "reason": "time budget spent"})
                continue
            cfg = ModelConfig(dtype=dtype)
            params = random_params(cfg)
            images = jnp.asarray(synthetic_batch(shape)["image"])
            forward = jax.jit(model.apply)
            step_name, step = default_train_step(params, shape)
            runs = {
                "forward": lambda f=forward, p=params, i=images: jax.block_until_ready(f(p, i)),
                step_name: step,
            }
            for kind, fn in runs.items():
                name = f"{kind}/{dtype}/{shape.tag}"
                if time.perf_counter() - start > args.budget_s:
                    skipped.append({"name": name, "reason": "time budget spent"})
                    continue
                try:
                    times = time_alternating({name: fn}, args.repeats, warmup=2)[name]
                except Exception as error:  # noqa: BLE001 - e.g. out of memory: record it
                    skipped.append({"name": name, "reason": repr(error)[:500]})
                    continue
                ms = median(times)
                rows.append({"name": name, "ms": ms, "items_per_s": batch * 1e3 / ms, **memory()})
                print(f"{name:<36} {ms:9.2f} ms {batch * 1e3 / ms:9.1f} items/s", flush=True)
    device = jax.devices()[0]
    report = {
        "meta": {
            "device": getattr(device, "device_kind", str(device)),
            "backend": jax.default_backend(),
            "jax": jax.__version__,
            "seconds": time.perf_counter() - start,
        },
        "cases": rows,
        "skipped": skipped,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
