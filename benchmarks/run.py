"""Entry point: ``python -m benchmarks.run [--smoke] [--json FILE] [--cases PATTERN ...]``.

Times, in one process, the jitted forward and train steps of the paper-size and CPU-preset
nets against the PyTorch twin (run alternately), their XLA FLOPs and fraction of an fp32 matmul
peak measured in the same run, PnP+RANSAC, ``predict``, batch evaluation, the data pipeline,
the stage-2 bundle preparation on real 7-Scenes frames, the training loop's steps/s against the
isolated step's (``benchmarks.loop``) and the peak RSS of a training process.
Prints a table; ``--json`` writes ``{"meta", "cases", "skipped"}``: ``meta`` records versions,
XLA flags, load and the CPU (model and instruction-set flags, ``timing.cpu_info``); each case
has name, jax_ms, torch_ms, speedup_vs_torch (torch_ms / jax_ms), flops, gflops_per_s and
fraction_of_matmul_peak. Cases whose module or data does not exist are listed under
"skipped" with the reason. ``--cases`` takes fnmatch patterns on case names (``'forward/*'``,
``'train*/paper/*'``).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import platform
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

from sgl_jax.runtime import configure_xla_for_cpu


def plan(smoke: bool):
    """``[(name, thunk(ctx) -> rows)]`` in run order."""
    from benchmarks import cases, loop
    from benchmarks.cases import Shape

    if smoke:
        fwd = [Shape("cpu", 32, 48)]
        train = [Shape("cpu", 32, 48, 2)]
        predict = Shape("cpu", 32, 48)
        rss = Shape("cpu", 32, 48)
    else:
        seven = cases.load_preset("7scenes", "cpu").data
        synth = cases.load_preset("synthetic", "cpu").data
        cpu_sizes = [
            (seven.image_height, seven.image_width),
            (synth.image_height, synth.image_width),
        ]
        fwd = [Shape("paper", 480, 640), Shape("paper", *cpu_sizes[0])]
        fwd += [Shape("cpu", 480, 640)] + [Shape("cpu", h, w) for h, w in cpu_sizes]
        train = [Shape("paper", 480, 640), Shape("paper", *cpu_sizes[0])]
        # The CPU presets' own stage-1 batches: batch_size training crops where they crop.
        for dataset in ("7scenes", "synthetic"):
            preset = cases.load_preset(dataset, "cpu")
            crop = (preset.data.crop_height, preset.data.crop_width)
            size = crop if crop[0] else (preset.data.image_height, preset.data.image_width)
            train.append(Shape("cpu", *size, preset.train.batch_size))
        # The whole-frame batches the CPU presets trained on until session 8 (issue 14's table).
        train += [Shape("cpu", 240, 320, 2), Shape("cpu", 120, 160, 4)]
        predict = Shape("paper", 480, 640)
        rss = Shape("paper", 480, 640)
    entries = [(f"forward/{s.tag}", partial(cases.run_forward, shape=s)) for s in fwd]
    for s in dict.fromkeys(train):  # both CPU presets train on the same crops: time them once
        entries.append((f"train/{s.tag}", partial(cases.run_train, shape=s)))
    stage2 = cases.stage2_shape(smoke)
    entries.append((f"train_stage2/{stage2.tag}", partial(cases.run_train_stage2, shape=stage2)))
    for fraction in (0.3, 0.7):
        entries.append(
            (f"pnp_ransac/{fraction}", partial(cases.run_pnp, outlier_fraction=fraction))
        )
    entries.append((f"predict/{predict.tag}", partial(cases.run_predict, shape=predict)))
    eval_shape = Shape("cpu", *((32, 48) if smoke else (240, 320)), 4)
    frames = 4 if smoke else 16
    entries.append(
        (f"evaluate/{eval_shape.tag}", partial(cases.run_evaluate, shape=eval_shape, frames=frames))
    )
    entries.append(("data_pipeline", cases.run_pipeline))
    entries.append(("bundle_prep", cases.run_bundle_prep))
    entries.append(("loop_vs_step", loop.run_case))
    entries.append(
        (f"peak_rss/{rss.tag}", partial(cases.run_peak_rss, shape=rss, steps=1 if smoke else 2))
    )
    return entries


def selected(name: str, patterns: list[str] | None) -> bool:
    return not patterns or any(fnmatch.fnmatch(name, p) or name.startswith(p) for p in patterns)


def _fmt(value, spec: str) -> str:
    if value is None:
        return format("-", f">{spec.split('.')[0]}")
    return format(value, spec)


def print_table(rows: list[dict], peak: dict) -> None:
    print("\nfp32 matmul peak (GFLOP/s): " + ", ".join(f"{k} {v:.1f}" for k, v in peak.items()))
    columns = ("jax ms", "torch ms", "torch/jax", "GFLOP", "GFLOP/s", "%peak", "items/s")
    header = f"{'case':<44} " + " ".join(f"{c:>9}" for c in columns)
    print(header)
    print("-" * len(header))
    for r in rows:
        frac = r.get("fraction_of_matmul_peak")
        print(
            f"{r['name']:<44} {_fmt(r['jax_ms'], '9.1f')} {_fmt(r['torch_ms'], '9.1f')} "
            f"{_fmt(r['speedup_vs_torch'], '9.2f')} "
            f"{_fmt(r['flops'] and r['flops'] / 1e9, '9.2f')} {_fmt(r['gflops_per_s'], '9.1f')} "
            f"{_fmt(frac and 100 * frac, '9.1f')} {_fmt(r.get('items_per_s'), '9.2f')}"
        )
        if "peak_rss_mib" in r:
            print(f"{'':<44} peak RSS {r['peak_rss_mib']:.0f} MiB")


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
    except OSError:
        return None
    return out.stdout.strip() or None


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, one repeat (CI)")
    parser.add_argument("--json", type=Path, help="write the results to this JSON file")
    parser.add_argument("--cases", nargs="+", help="fnmatch patterns or prefixes of case names")
    parser.add_argument("--repeats", type=int, help="timed repeats per case (default 5, smoke 1)")
    parser.add_argument("--no-torch", action="store_true", help="do not time the PyTorch twin")
    parser.add_argument(
        "--twin-only", action="store_true", help="train cases: time the twin step only"
    )
    parser.add_argument(
        "--conv-ab",
        action="store_true",
        help="train and forward cases: also time them with SGL_CONV_REWRITES=off in the same run",
    )
    parser.add_argument(
        "--no-xla-config", action="store_true", help="keep XLA's default flags (for comparisons)"
    )
    args = parser.parse_args(argv)
    # OpenMP threads spin-wait by default; with other processes on the cores a spinning thread
    # waits for a descheduled peer and the PyTorch twin slowed down 100x (docs/PERFORMANCE.md).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if not args.no_xla_config:
        configure_xla_for_cpu()

    import jax

    from benchmarks import cases, timing

    repeats = args.repeats or (1 if args.smoke else 5)
    load_start = timing.load_average()
    peak = timing.matmul_peak(256 if args.smoke else 4096, repeats=max(repeats, 3))
    ctx = cases.Context(
        args.smoke,
        repeats,
        max(peak.values()),
        use_torch=not args.no_torch,
        real_steps=not args.twin_only,
        peak_size=256 if args.smoke else 2048,
        lead_in=not args.smoke,
        conv_ab=args.conv_ab,
    )
    rows, skipped = [], []
    started = time.perf_counter()
    for name, thunk in plan(args.smoke):
        if not selected(name, args.cases):
            continue
        print(f"[{time.perf_counter() - started:6.1f}s] {name} ...", file=sys.stderr, flush=True)
        try:
            rows.extend(thunk(ctx))
        except cases.Skip as why:
            print(f"  skipped: {why}", file=sys.stderr)
            skipped.append({"name": name, "reason": str(why)})
    try:
        import torch

        torch_version = torch.__version__
    except ImportError:
        torch_version = None
    meta = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "commit": git_commit(),
        "smoke": args.smoke,
        "repeats": repeats,
        "jax": jax.__version__,
        "torch": torch_version if not args.no_torch else None,
        "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "cpu": timing.cpu_info(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "openblas_thread_timeout": os.environ.get("OPENBLAS_THREAD_TIMEOUT"),
        "conv_rewrites": os.environ.get("SGL_CONV_REWRITES", "auto"),
        "matmul_peak_gflops": peak,
        "load_avg_start": load_start,
        "load_avg_end": timing.load_average(),
        "seconds": time.perf_counter() - started,
    }
    report = {"meta": meta, "cases": rows, "skipped": skipped}
    print_table(rows, peak)
    print(f"load average {load_start:.2f} -> {meta['load_avg_end']:.2f}")
    print(f"XLA_FLAGS={meta['xla_flags']!r}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__":
    main()
