"""Benchmark: one control tick of the C runtime (read encoders, quantise, safety checks, CTC by
inverse dynamics of the model, saturation, write torques), median ns per tick, against the same
tick in JAX on the same machine in the same run (jitted controller_step inside lax.scan,
amortised per tick; and one jitted call from Python, as a host loop would pay it).

    python benchmarks/bench_tick.py [--build-dir DIR] [--out benchmarks/results/bench_tick.json]

Builds the runtime (Release) with CMake first. Prints the numbers and writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time


def jax_peer(gain_path, ticks=4000, repeats=5):
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.control import ctc as ctl
    from fivebar_jax.control import trajectories as tr
    from fivebar_jax.export import read_gain_file

    gf = read_gain_file(gain_path)
    p, g, cfg = gf.params, gf.gains, gf.config
    traj = tr.circle(p, 1.0 + tr.ticks(ticks / cfg.rate_hz, cfg.rate_hz))
    th_ref, w_ref, a_ref = traj.reference
    readings = th_ref + 1e-4 * jnp.sin(jnp.arange(ticks))[:, None]

    def tick(state, x):
        theta, r, w, a = x
        th_m = ctl.measure(p, cfg, theta)
        state, _, tau_sat, tau_app = ctl.controller_step(p, g, cfg, state, th_m, r, w, a)
        return state, tau_app

    state0 = ctl.init_controller(p, cfg, readings[0])
    scan = jax.jit(lambda s, xs: jax.lax.scan(tick, s, xs))
    xs = (readings, th_ref, w_ref, a_ref)
    jax.block_until_ready(scan(state0, xs))
    scan_ns = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        jax.block_until_ready(scan(state0, xs))
        scan_ns.append((time.perf_counter_ns() - t0) / ticks)

    one = jax.jit(tick)
    x0 = tuple(v[0] for v in xs)
    jax.block_until_ready(one(state0, x0))
    call_ns = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        jax.block_until_ready(one(state0, x0))
        call_ns.append(time.perf_counter_ns() - t0)
    return {"scan_median_ns_per_tick": float(np.median(scan_ns)),
            "jit_call_median_ns": float(np.median(call_ns)), "backend": jax.default_backend()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build-dir", default=os.path.join(tempfile.gettempdir(), "fivebar-rt-bench"))
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "results", "bench_tick.json"))
    ap.add_argument("--batches", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=1000)
    ap.add_argument("--no-jax", action="store_true", help="skip the JAX peer")
    args = ap.parse_args(argv)

    from fivebar_jax.io.atomic import write_json_atomic
    from fivebar_jax.export import build_runtime, runtime_source_dir

    build_runtime(args.build_dir, build_type="Release")
    gains = runtime_source_dir() / "tests" / "data" / "valid_gains.toml"
    bench = os.path.join(args.build_dir, "bench_tick")
    proc = subprocess.run([bench, str(gains), "--batches", str(args.batches), "--batch-size",
                           str(args.batch_size)], capture_output=True, text=True, check=True)
    c = json.loads(proc.stdout)
    result = {"c_tick": c, "machine": {"platform": platform.platform(),
                                       "processor": platform.processor() or platform.machine(),
                                       "cpus": os.cpu_count()},
              "gains_file": str(gains)}
    print(f"C runtime, one control tick: median {c['median_ns']:.1f} ns "
          f"(min {c['min_ns']:.1f}, p25 {c['p25_ns']:.1f}, p75 {c['p75_ns']:.1f} ns; "
          f"{args.batches} batches of {args.batch_size} ticks; clock_gettime "
          f"{c['clock_gettime_ns']:.1f} ns)")
    if not args.no_jax:
        peer = jax_peer(gains)
        result["jax_tick"] = peer
        result["ratio_jax_scan_over_c"] = peer["scan_median_ns_per_tick"] / c["median_ns"]
        result["ratio_jax_call_over_c"] = peer["jit_call_median_ns"] / c["median_ns"]
        print(f"JAX ({peer['backend']}), same tick: {peer['scan_median_ns_per_tick']:.0f} ns per "
              f"tick inside lax.scan ({result['ratio_jax_scan_over_c']:.1f}x the C tick), "
              f"{peer['jit_call_median_ns']:.0f} ns per jitted call from Python "
              f"({result['ratio_jax_call_over_c']:.0f}x)")
    write_json_atomic(args.out, result)
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
