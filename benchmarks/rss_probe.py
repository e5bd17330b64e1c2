"""Child process of the peak-RSS case: builds the net, runs a few training steps, prints its
own peak RSS as one JSON line. ``python -m benchmarks.rss_probe --net cpu --steps 2``."""

from __future__ import annotations

import argparse
import json
import resource

from sgl_jax.runtime import configure_xla_for_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--net", choices=("paper", "cpu"), default="cpu")
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    configure_xla_for_cpu()

    import dataclasses

    import jax

    from benchmarks.cases import (
        Carry,
        Shape,
        jax_twin_step,
        model_config,
        optional_module,
        random_params,
        synthetic_batch,
    )
    from sgl_jax.config import Config

    shape = Shape(args.net, args.height, args.width, args.batch)
    cfg = model_config(args.net, args.smoke)
    params = random_params(cfg)
    batch = {k: jax.numpy.asarray(v) for k, v in synthetic_batch(shape).items()}
    train = optional_module("sgl_jax.train")
    if train is not None:
        config = dataclasses.replace(Config(), model=cfg)
        state = train.create_train_state(params, config.train, stage=1)
        key = jax.random.key(0)
        step = Carry(train.train_step_stage1, (state,), batch, key, config)
        name = "train_stage1"
    else:
        jitted, carry = jax_twin_step(params, batch["image"])
        step = Carry(jitted, carry, batch["image"])
        name = "train_twin"
    for _ in range(args.steps):
        step()
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    print(json.dumps({"step": name, "peak_rss_mib": peak_kib / 1024.0}))


if __name__ == "__main__":
    main()
