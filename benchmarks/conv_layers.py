"""Per-layer conv timings: XLA's own convs vs ``sgl_jax.conv_ops``'s rewrites vs PyTorch.

``python -m benchmarks.conv_layers [--repeats N] [--json FILE] [--forward]`` times, for each
convolution shape of the paper net at 240x320 (batch 1) and the CPU-preset net at 120x160
(batch 4), on its training crops (16 x 64x80) and on whole 240x320 frames (batch 2), 1x1 layers
included, one jitted forward + backward (input and weight gradients of
``sum(relu(conv(x, w))^2)``) three ways, alternately in one process: ``lax``
(``jax.lax.conv_general_dilated`` and the gradients XLA derives), ``sgl_jax``
(``conv_ops.conv_general_dilated``, what ``nn.Conv`` calls in the model) and ``torch``
(``nn.Conv2d``, channels_last; skipped without torch); ``--forward`` times conv + ReLU without
gradients instead (where ``sgl_jax`` computes the 3-channel image layer as a sum of taps).
Medians in ms. This is the measurement behind the rewrites in docs/PERFORMANCE.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from sgl_jax import runtime

if __name__ == "__main__":  # before JAX starts its backend; tests run in an initialised one
    runtime.configure_xla_for_cpu()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see docs/PERFORMANCE.md

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.timing import median, time_alternating  # noqa: E402
from sgl_jax import conv_ops  # noqa: E402

# (net, batch, height, width, in channels, out channels, kernel, stride)
LAYERS = [
    ("paper", 1, 240, 320, 3, 32, 3, 1),
    ("paper", 1, 240, 320, 32, 64, 3, 2),
    ("paper", 1, 120, 160, 64, 128, 3, 2),
    ("paper", 1, 60, 80, 128, 256, 3, 2),
    ("paper", 1, 30, 40, 256, 256, 3, 1),
    ("paper", 1, 30, 40, 256, 512, 3, 1),
    ("paper", 1, 30, 40, 512, 512, 3, 1),
    ("paper", 1, 30, 40, 512, 512, 1, 1),
    ("cpu", 4, 120, 160, 3, 8, 3, 1),
    ("cpu", 4, 120, 160, 8, 16, 3, 2),
    ("cpu", 4, 60, 80, 16, 32, 3, 2),
    ("cpu", 4, 30, 40, 32, 64, 3, 2),
    ("cpu", 4, 15, 20, 64, 128, 3, 1),
    ("cpu", 4, 15, 20, 128, 128, 3, 1),
    # The CPU presets' own stage-1 batches since session 8: 16 training crops of 64x80.
    ("cpu", 16, 64, 80, 3, 8, 3, 1),
    ("cpu", 16, 64, 80, 8, 16, 3, 2),
    ("cpu", 16, 32, 40, 16, 32, 3, 2),
    ("cpu", 16, 16, 20, 32, 64, 3, 2),
    ("cpu", 16, 8, 10, 64, 64, 3, 1),
    ("cpu", 16, 8, 10, 64, 128, 3, 1),
    ("cpu", 16, 8, 10, 128, 128, 3, 1),
    # The 7-Scenes CPU preset's layers at 1/8 resolution (context_3x3=3: three of the six
    # context convs are 1x1; the confidence head and the fusion are 1x1), on its crops and on
    # whole 240x320 frames, batch 2.
    ("cpu", 16, 8, 10, 64, 64, 1, 1),
    ("cpu", 16, 8, 10, 128, 128, 1, 1),
    ("cpu", 16, 8, 10, 64, 32, 1, 1),
    ("cpu", 16, 8, 10, 32, 64, 1, 1),
    ("cpu", 16, 8, 10, 192, 128, 1, 1),
    ("cpu", 16, 8, 10, 128, 3, 1, 1),
    ("cpu", 2, 240, 320, 3, 8, 3, 1),
    ("cpu", 2, 240, 320, 8, 16, 3, 2),
    ("cpu", 2, 120, 160, 16, 32, 3, 2),
    ("cpu", 2, 60, 80, 32, 64, 3, 2),
    ("cpu", 2, 30, 40, 64, 64, 3, 1),
    ("cpu", 2, 30, 40, 64, 128, 3, 1),
    ("cpu", 2, 30, 40, 64, 64, 1, 1),
    ("cpu", 2, 30, 40, 128, 128, 1, 1),
    ("cpu", 2, 30, 40, 64, 32, 1, 1),
    ("cpu", 2, 30, 40, 32, 64, 1, 1),
    ("cpu", 2, 30, 40, 192, 128, 1, 1),
    ("cpu", 2, 30, 40, 128, 3, 1, 1),
]
SMOKE_LAYERS = [("cpu", 1, 16, 24, 3, 8, 3, 1), ("cpu", 1, 16, 24, 8, 16, 3, 2)]


def _jax_step(conv, x, w, forward_only: bool = False):
    if forward_only:
        fn = jax.jit(lambda x, w: jax.nn.relu(conv(x, w)))
    else:
        fn = jax.jit(jax.grad(lambda x, w: jnp.sum(jax.nn.relu(conv(x, w)) ** 2), argnums=(0, 1)))
    jax.block_until_ready(fn(x, w))
    return lambda: jax.block_until_ready(fn(x, w))


def _torch_step(torch, batch, height, width, cin, cout, kernel, stride, forward_only=False):
    x = torch.randn(batch, cin, height, width).contiguous(memory_format=torch.channels_last)
    x.requires_grad_(not forward_only)
    conv = torch.nn.Conv2d(cin, cout, kernel, stride, kernel // 2)
    conv = conv.to(memory_format=torch.channels_last)

    def step():
        if forward_only:
            with torch.inference_mode():
                torch.relu(conv(x))
            return
        conv.zero_grad()
        x.grad = None
        (torch.relu(conv(x)) ** 2).sum().backward()

    step()
    return step


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--smoke", action="store_true", help="two tiny layers, one repeat")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--forward", action="store_true", help="time the forward (conv + ReLU) only, no gradients"
    )
    args = parser.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)
    except ImportError:
        torch = None
        print("torch not installed: the torch column is skipped", file=sys.stderr)
    repeats = 1 if args.smoke else args.repeats
    rng = np.random.default_rng(0)
    rows = []
    for net, batch, height, width, cin, cout, kernel, stride in (
        SMOKE_LAYERS if args.smoke else LAYERS
    ):
        x = jnp.asarray(rng.normal(size=(batch, height, width, cin)), jnp.float32)
        w = jnp.asarray(rng.normal(size=(kernel, kernel, cin, cout)) * 0.05, jnp.float32)
        pad = ((kernel // 2,) * 2,) * 2
        dims = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))

        def lax_conv(x, w, stride=stride, pad=pad, dims=dims):
            return jax.lax.conv_general_dilated(x, w, (stride, stride), pad, dimension_numbers=dims)

        def our_conv(x, w, stride=stride, pad=pad, dims=dims):
            return conv_ops.conv_general_dilated(
                x, w, (stride, stride), pad, dimension_numbers=dims
            )

        fns = {
            "lax": _jax_step(lax_conv, x, w, args.forward),
            "sgl_jax": _jax_step(our_conv, x, w, args.forward),
        }
        if torch is not None:
            fns["torch"] = _torch_step(
                torch, batch, height, width, cin, cout, kernel, stride, args.forward
            )
        times = time_alternating(fns, repeats, lead_in=not args.smoke)
        row = {
            "name": f"{net}/b{batch}/{height}x{width}/{cin}->{cout}/k{kernel}s{stride}",
            "pass": "forward" if args.forward else "forward+backward",
            **{f"{k}_ms": median(v) for k, v in times.items()},
        }
        rows.append(row)
        cells = "  ".join(f"{k} {row[f'{k}_ms']:8.2f}" for k in fns)
        print(f"{row['name']:40s} {cells}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
