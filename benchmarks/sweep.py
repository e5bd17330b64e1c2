"""XLA flag sweep: ``python -m benchmarks.sweep --cases 'forward/paper/*' -- '' '--xla_a=1'``.

Runs ``benchmarks.run`` once per flag set per round, each in a fresh process (XLA reads its
flags at start-up) with exactly those ``XLA_FLAGS``, rounds interleaved. Every process also
times the PyTorch twin alternately with JAX, so the per-process ratio torch_ms / jax_ms is the
load-robust figure of merit; its median over rounds is printed per flag set and case.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cases", nargs="+", required=True)
    parser.add_argument("flags", nargs="+", help="XLA_FLAGS values to compare (after --)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--run-args", default="--twin-only", help="extra benchmarks.run flags")
    args = parser.parse_args()
    results: dict[str, dict[str, list[dict]]] = {flags: {} for flags in args.flags}
    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.rounds):
            for i, flags in enumerate(args.flags):
                out = Path(tmp) / f"r{round_}_{i}.json"
                command = [sys.executable, "-m", "benchmarks.run", "--no-xla-config"]
                command += ["--repeats", str(args.repeats), "--json", str(out)]
                command += args.run_args.split() + ["--cases"]
                env = dict(os.environ, XLA_FLAGS=flags)
                done = subprocess.run(command + args.cases, env=env, capture_output=True, text=True)
                if done.returncode != 0:
                    print(f"XLA_FLAGS={flags!r} failed:\n{done.stderr[-1500:]}", file=sys.stderr)
                    continue
                for case in json.loads(out.read_text())["cases"]:
                    results[flags].setdefault(case["name"], []).append(case)
                print(f"round {round_} XLA_FLAGS={flags!r} done", file=sys.stderr, flush=True)
    print(f"{'XLA_FLAGS':<60} {'case':<36} {'jax ms':>8} {'torch ms':>8} {'torch/jax':>9}")
    summary = []
    for flags, by_case in results.items():
        for name, runs in by_case.items():
            row = {
                "xla_flags": flags,
                "case": name,
                "jax_ms": statistics.median(r["jax_ms"] for r in runs),
                "torch_ms": statistics.median(r["torch_ms"] or 0.0 for r in runs) or None,
                "speedup_vs_torch": statistics.median(r["speedup_vs_torch"] or 0.0 for r in runs),
                "rounds": len(runs),
                "load": [r["load_avg_1min"] for r in runs],
            }
            summary.append(row)
            print(
                f"{flags or '(default)':<60} {name:<36} {row['jax_ms']:8.1f} "
                f"{row['torch_ms'] or 0:8.1f} {row['speedup_vs_torch']:9.3f}"
            )
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
