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

    from benchmarks.cases import Shape, default_train_step, model_config, random_params

    shape = Shape(args.net, args.height, args.width, args.batch)
    params = random_params(model_config(args.net, args.smoke))
    name, step = default_train_step(params, shape)
    for _ in range(args.steps):
        step()
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    print(json.dumps({"step": name, "peak_rss_mib": peak_kib / 1024.0}))


if __name__ == "__main__":
    main()
