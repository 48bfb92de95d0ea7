"""Monte Carlo throughput: N closed-loop rollouts x 5 s at 1 kHz under sampled uncertainty
(``fivebar_jax.montecarlo.run_montecarlo``: chunked, sharded over every device).

A step is one 1 kHz tick of one rollout (encoder quantisation, velocity estimate, CTC with
friction/armature feedforward, saturation, RK4 plant with friction and armature). On the CPU
the host is split into one XLA device per core (unless XLA_FLAGS already says otherwise) so
the sharded batch uses every core; on a GPU machine the same command runs on the GPU(s):

    python benchmarks/bench_montecarlo.py                      # 10,000 x 5 s, float64
    python benchmarks/bench_montecarlo.py --float32            # e.g. on a GPU

The time reported is the whole run: compilation (measured separately too) plus all chunks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from fivebar_jax.cli.main import one_cpu_device_per_core

if "--xla-devices" not in sys.argv:
    one_cpu_device_per_core()  # before JAX starts its CPU backend

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

# Gains `fivebar tune` found on the virtual robot (an earlier run, one encoder phase); any
# gains JSON can be passed with --gains.
TUNED = {"kp": [49172.6, 35745.3], "kv": [251.47, 234.29], "ki": [1.0e6, 1.0e6]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--chunk", type=int, default=None,
                    help="rollouts per chunk (default 8192, the library's on the fused path)")
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--gains", help="gains JSON (default: the tuned gains above)")
    ap.add_argument("--xla-devices", action="store_true",
                    help="keep XLA's default CPU device count")
    ap.add_argument("--out", default="benchmarks/results/montecarlo.json")
    args = ap.parse_args()
    if not args.float32:
        jax.config.update("jax_enable_x64", True)

    from fivebar_jax.control import ctc as ctl
    from fivebar_jax.studies import montecarlo as mc
    from fivebar_jax.model.params import FiveBarParams

    gains = ctl.Gains.from_dict(TUNED if args.gains is None else json.load(open(args.gains)))
    p = FiveBarParams.virtual_robot()
    dtype = jnp.float32 if args.float32 else None
    devices = jax.devices()
    # compile once on a chunk of the same shape (the jit cache serves the real run)
    t0 = time.perf_counter()
    chunk = 8192 if args.chunk is None else args.chunk  # the library's default, fused path
    first, _ = next(mc.chunks(args.n, chunk, len(devices)))
    mc.run_montecarlo(p, p, gains, len(first), seed=1, duration=args.duration,
                      chunk_size=chunk, n_traces=0, dtype=dtype, show_progress=False)
    warm = time.perf_counter() - t0

    t0 = time.perf_counter()
    rep = mc.run_montecarlo(p, p, gains, args.n, seed=0, duration=args.duration,
                            chunk_size=chunk, n_traces=0, dtype=dtype)
    wall = time.perf_counter() - t0
    ticks = rep["settings"]["ticks"]
    stats = rep["statistics"]
    out = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "devices": [str(d) for d in devices], "jax": jax.__version__},
        "n": args.n, "ticks_per_rollout": ticks, "dtype": rep["settings"]["dtype"],
        "chunk": rep["settings"]["chunk_size"], "path": rep["settings"]["path"],
        "compile_and_first_chunk_s": warm, "run_s": wall,
        "total_s": warm + wall, "steps_per_s": args.n * ticks / wall,
        "gains": ctl.Gains.to_dict(gains), "uncertainty": rep["settings"]["uncertainty"],
        "statistics": stats,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    r = stats["rms_error"]
    print(f"{args.n} rollouts x {ticks} ticks ({rep['settings']['dtype']}, {len(devices)} "
          f"{devices[0].platform} device(s)): {wall:.1f} s after {warm:.1f} s of compilation "
          f"and a warm-up chunk -> {out['steps_per_s']:.3g} steps/s")
    print(f"RMS error p50 {r['p50']:.3g} p95 {r['p95']:.3g} p99 {r['p99']:.3g} rad; failure "
          f"rate {stats['failure_rate']:.4f}; wrote {args.out}")


if __name__ == "__main__":
    main()
