"""The fused kernel with the real-drive plant against the rigid plant: steps/s of each drive
structure, in one run on one machine, at the same batch, dtype, controller and integrator.

A step is one 1 kHz control tick of one robot (encoder quantisation, velocity estimate, CTC
with friction feedforward, saturation, the plant over the tick). Rows (each with its settings):

  rigid          the ideal drive: ``AnalyticPlant``, semi-implicit Euler, one step per tick;
  latency        0.5 tick from reading to torque (the tick is integrated in two parts);
  current-loop   a first-order current loop of 0.2 ms (``DrivePlant``, exact decay);
  latency+loop   both;
  compliant      a gear of 5000 N m/rad, 1 N m s/rad, 0.2 deg backlash, encoder on the motor
                 (rotor and link two bodies: the gear's mode needs two substeps at 1 ms);
  all            compliant + latency + current loop.

``dyn_evals`` is the number of plant dynamics evaluations per tick (the controller's inverse
dynamics adds one more in every row): the drive rows cost what their integration needs, so
the ratio to the rigid row is mostly fixed by it. Per-robot plants (masses varied by 5 %) are
kernel rows, as in Monte Carlo; one device (on the CPU, XLA's threads over the batch).
Compilation is timed apart; the timed runs of the rows are
interleaved (``--rounds`` rounds, each in a shuffled order, median reported) so load
changes and the first run of a round hit every row alike.

    python benchmarks/bench_fused_drive.py --out benchmarks/results/fused_drive_cpu.json
    python benchmarks/bench_fused_drive.py --batch 262144 --out benchmarks/results/fused_drive_gpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import fivebar_jax as fb
from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model import drive as drv
from fivebar_jax.sim.fused import fused_summary_rollout

GEAR = {"stiffness": np.full(2, 5000.0), "damping": np.full(2, 1.0),
        "backlash": np.full(2, np.deg2rad(0.2)), "transmission": "compliant", "encoder": "motor"}
LATENCY = {"latency": np.asarray(5e-4)}
LOOP = {"current_time_constant": np.full(2, 2e-4)}
CASES = {  # name: (drive fields, drive substeps)
    "rigid": ({}, 1),
    "latency": (LATENCY, 1),
    "current-loop": (LOOP, 1),
    "latency+loop": ({**LATENCY, **LOOP}, 1),
    "compliant": (GEAR, 2),
    "all": ({**GEAR, **LATENCY, **LOOP}, 2),
}


def dyn_evals(drive: drv.DriveParams, drive_substeps: int, substeps: int = 1) -> int:
    """Plant dynamics evaluations per tick (Euler): per part of the tick (two with latency),
    the drive plant's substeps or the rigid plant's."""
    parts = 1 if drv.concretely_zero(drive.latency) else 2
    drive_plant = drive.compliant or not drv.concretely_zero(drive.current_time_constant)
    return parts * (drive_substeps if drive_plant else substeps)


def plants(batch: int, drive: drv.DriveParams, dtype, seed: int = 0) -> fb.FiveBarParams:
    """``batch`` virtual robots with masses varied by 5 %, the drive shared."""
    p = fb.FiveBarParams.virtual_robot()
    rng = np.random.default_rng(seed)
    mass = np.asarray(p.mass) * (1 + 0.05 * rng.uniform(-1, 1, (batch, 4)))
    p = p.replace(drive=drive)
    leaves = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), p)
    return leaves.replace(mass=jnp.asarray(mass, dtype))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--ticks", type=int, default=1000, help="horizon [ticks at 1 kHz]")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timed rounds")
    ap.add_argument("--float64", action="store_true", help="float64 instead of float32")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated rows")
    ap.add_argument("--out", default="benchmarks/results/fused_drive.json")
    args = ap.parse_args(argv)
    dtype = jnp.float64 if args.float64 else jnp.float32
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    model = fb.FiveBarParams.virtual_robot().astype(dtype)
    ref = tuple(jnp.asarray(x, dtype) for x in tr.circle(
        model, tr.ticks(args.ticks / 1000.0), period=2.0, ramp=0.5).reference)
    gains = ctl.Gains(kp=jnp.asarray([3e3, 3e3], dtype), kv=jnp.asarray([110.0, 110.0], dtype),
                      ki=jnp.asarray([3e4, 3e4], dtype))
    implementation = "pallas" if jax.default_backend() == "gpu" else "xla"
    names = args.cases.split(",")
    runs, rows = {}, {}
    for name in names:
        fields, drive_substeps = CASES[name]
        drive = drv.DriveParams(**fields)
        batch_plants = plants(args.batch, drive, dtype)
        fn = jax.jit(lambda pl, k=drive_substeps: fused_summary_rollout(
            pl, model, gains, ref, integrator="euler", drive_substeps=k,
            implementation=implementation))
        t0 = time.perf_counter()
        compiled = fn.lower(batch_plants).compile()
        compile_s = time.perf_counter() - t0
        out = compiled(batch_plants)
        jax.block_until_ready(out)
        runs[name] = (compiled, batch_plants)
        rows[name] = {
            "settings": {"integrator": "euler", "substeps": 1, "drive_substeps": drive_substeps,
                         "dyn_evals_per_tick": dyn_evals(drive, drive_substeps),
                         "dtype": np.dtype(dtype).name, "batch": args.batch,
                         "ticks": args.ticks, "implementation": implementation,
                         "drive": {k: (np.asarray(v).tolist() if not isinstance(v, str) else v)
                                   for k, v in fields.items()}},
            "compile_s": compile_s,
            "failed_fraction": float(np.mean(np.asarray(out.failed))),
            "rms_error_mrad": float(1e3 * np.sqrt(np.mean(np.asarray(out.sse)) / args.ticks)),
            "seconds": []}
        print(f"{name}: compiled in {compile_s:.1f} s", file=sys.stderr)
    order = np.random.default_rng(0)
    for _ in range(args.rounds):  # each round in a new order: no row always runs first
        for name in order.permutation(names):
            compiled, batch_plants = runs[name]
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(batch_plants))
            rows[name]["seconds"].append(time.perf_counter() - t0)
    for name in names:
        r = rows[name]
        r["steps_per_s"] = args.batch * args.ticks / float(np.median(r["seconds"]))
    if "rigid" in rows:
        for name in names:
            rows[name]["ratio_to_rigid"] = rows[name]["steps_per_s"] / rows["rigid"]["steps_per_s"]
    result = {"machine": {"platform": platform.platform(), "backend": jax.default_backend(),
                          "devices": [str(d) for d in jax.devices()], "cpus": os.cpu_count(),
                          "jax": jax.__version__},
              "rows": rows}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"{'row':14s} {'dyn/tick':>8s} {'steps/s':>10s} {'x rigid':>8s} {'failed':>7s}")
    for name in names:
        r = rows[name]
        print(f"{name:14s} {r['settings']['dyn_evals_per_tick']:8d} {r['steps_per_s']:10.3g} "
              f"{r.get('ratio_to_rigid', float('nan')):8.2f} {r['failed_fraction']:7.3f}")


if __name__ == "__main__":
    main()
