"""Closed-loop CTC rollout throughput: this project's analytic JAX plant against its peers.

A step is one 1 kHz control tick: encoder quantisation, velocity estimate from encoder
differences, CTC with integral term and anti-windup, saturation, friction (in the model and
in the plant) and the plant's integration. Standard configuration: semi-implicit Euler, one
plant substep per tick; also RK4 with 4 substeps. Summary-only rollouts (``record=False``),
so memory does not grow with the horizon.

Peers, measured in the same run on the same machine:
  * fused-f32 / fused-f64 (and fused-f32-rk4x4): ``fivebar_jax.fused.fused_summary_rollout``
    with implementation="xla", the tick written on per-joint (B,) rows, one XLA loop over the
    ticks (the CPU path of the Monte Carlo);
  * jax-f32 / jax-f64: ``fivebar_jax.sim.rollout.rollout`` with ``AnalyticPlant`` (vmap over batch);
  * mjx-f32 / mjx-f64: the same controller through ``rollout`` driving ``plants.mjx.MJXPlant``
    (MuJoCo XLA) on the same model, set up for throughput: timestep = the control period,
    semi-implicit Euler, one MuJoCo step per tick, the batch sharded over the devices;
  * mujoco-c: MuJoCo's C engine as a C user writes the loop for speed
    (``benchmarks/mujoco_c_peer``: the libmujoco of the ``mujoco`` wheel, the runtime's
    ``fb_controller_tick`` in C, one MjData per thread, threads = cores), same settings as mjx;
  * mujoco-c-callback: MuJoCo C through ``plants.mujoco_c`` (``mujoco.rollout`` from a host
    callback once per tick, the MJX plant's default 0.1 ms RK4 steps; not a default peer);
  * numpy: a plain NumPy loop over ticks (vectorised over the batch) running the same
    closed-form formulas (``closed_form`` works on NumPy arrays too);
  * pallas-f32 / pallas-f64 (GPU backend only): ``fivebar_jax.fused.fused_summary_rollout``,
    the whole horizon of a block of robots in one Pallas (Triton) kernel, plus a check of its
    summaries against the CPU ``rollout`` of the same robots;
plus (``accuracy``) an accuracy-matched table: every peer's trajectory against a fine reference
(the analytic plant, RK4 with 100 substeps per tick, float64) on the virtual robot without
Coulomb friction (MuJoCo's dry friction is another model) and without quantisation (a count
flip would dominate), and each peer's cheapest setting that comes as close as the fused loop's
default (Euler, one 1 ms step) timed at its best batch; the 0.1 ms RK4 rows of the MJX plant's
defaults are among them, named as such; plus the reverse-mode gradient d loss / d gains through the fused rollout (its own reverse
pass: Pallas on a GPU, XLA elsewhere) and through autodiff of ``rollout`` with and without
``jax.checkpoint`` on each tick, each against the same path's forward.

On the CPU the host is split into one XLA device per core (unless XLA_FLAGS already sets a
count) and the JAX peers' batches (MJX's included) are sharded over them; the C peer runs one
thread per core.

    python benchmarks/bench_rollout.py --max-log2-batch 16 --budget 10 \
        --out benchmarks/results/rollout_cpu.json
    python benchmarks/bench_rollout.py --peers fused-f32,fused-f64,mjx-f32,mjx-f64,mujoco-c,accuracy \
        --max-log2-batch 14 --budget 10 --out benchmarks/results/rollout_cpu_peers.json
    python benchmarks/bench_rollout.py --peers pallas-f32,pallas-f64 --min-log2-batch-pallas 16 \
        --out benchmarks/results/rollout_h100.json            # on the GPU machine
    python benchmarks/bench_rollout.py --peers mjx --batches 16384 --budget 60 \
        --out benchmarks/results/rollout_h100_mjx.json        # on the GPU machine

Compilation is timed apart from the runs (``compile_s`` per batch size, ``compile_seconds``
per peer): the time budget counts only the timed runs, since XLA's GPU compile of the scan
takes minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from fivebar_jax.cli.main import one_cpu_device_per_core

one_cpu_device_per_core()  # before JAX starts its CPU backend

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import fivebar_jax as fb  # noqa: E402
from fivebar_jax.model import closed_form as cf  # noqa: E402
from fivebar_jax.control import ctc as ctl  # noqa: E402
from fivebar_jax.control import trajectories as tr  # noqa: E402
from fivebar_jax.model.friction import friction_torque  # noqa: E402
from fivebar_jax.sim.fused import fused_summary_rollout  # noqa: E402
from fivebar_jax.sim.plants.analytic import AnalyticPlant  # noqa: E402
from fivebar_jax.sim.rollout import rollout  # noqa: E402

import matched_peers as mp  # noqa: E402  (benchmarks/, next to this script)

PARAMS = fb.FiveBarParams.virtual_robot()
GAINS = ctl.Gains.paper_hardware()
CONFIG = ctl.ControllerConfig()  # 1 kHz, quantised encoder, raw differenced velocity


def reference(ticks, dtype):
    traj = tr.circle(PARAMS, tr.ticks(ticks / 1000.0), period=4.0, ramp=0.5)
    return tuple(jnp.asarray(x, dtype) for x in traj.reference)


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


def jax_rollout_fn(dtype, integrator="euler", substeps=1, plant_factory=None, check=False,
                   params=PARAMS, config=CONFIG):
    """jit(vmap(rollout)) over initial offsets; returns f(offsets (B, 2), ref) -> (B,) sse."""
    p = _cast(params, dtype)
    g = _cast(GAINS, dtype)
    plant = plant_factory(p) if plant_factory else AnalyticPlant(p, integrator, substeps)

    def one(off, ref):
        _, s = rollout(plant, p, g, ref, config, theta0=ref[0][0] + off, record=False,
                       singularity_check=check)
        return s.sse.sum()

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def fused_xla_fn(dtype, integrator="euler", substeps=1, check=False, params=PARAMS,
                 config=CONFIG):
    """jit of the fused body as XLA over initial offsets; f(offsets (B, 2), ref) -> (B,) sse.
    The params are closed over (compiled in as constants, as in the Pallas peer)."""
    p = _cast(params, dtype)
    g = _cast(GAINS, dtype)

    def run(offs, ref):
        s = fused_summary_rollout(p, p, g, ref, config, theta0=ref[0][0] + offs,
                                  integrator=integrator, substeps=substeps,
                                  singularity_check=check, implementation="xla")
        return s.sse.sum(-1)

    return jax.jit(run)


def pallas_rollout_fn(dtype, integrator="euler", substeps=1, check=False, block=128,
                      num_warps=4):
    """jit of the fused Pallas kernel over initial offsets; f(offsets (B, 2), ref) -> (B,) sse.
    The params are closed over, so the kernel gets them as compiled-in constants."""
    p = _cast(PARAMS, dtype)
    g = _cast(GAINS, dtype)

    def run(offs, ref):
        s = fused_summary_rollout(p, p, g, ref, CONFIG, theta0=ref[0][0] + offs,
                                  integrator=integrator, substeps=substeps,
                                  singularity_check=check, block=block, num_warps=num_warps,
                                  implementation="pallas")
        return s.sse.sum(-1)

    return jax.jit(run)


def pallas_check(dtype, ticks, batch=16, **kernel):
    """Relative sse difference of the GPU kernel against ``rollout`` on the CPU backend for the
    same robots. float64 should agree to ~1e-12; in float32 a one-ulp difference can move an
    encoder reading by one count, after which the runs drift apart (chaotic, not a bug)."""
    offs, ref = _offsets(batch, dtype), reference(ticks, dtype)
    got = np.asarray(pallas_rollout_fn(dtype, **kernel)(offs, ref))

    def one(p, g, off, ref):
        _, s = rollout(AnalyticPlant(p, "euler", 1), p, g, ref, CONFIG, theta0=ref[0][0] + off,
                       record=False, singularity_check=False)
        return s.sse.sum()

    args = jax.device_put((_cast(PARAMS, dtype), _cast(GAINS, dtype), offs, ref),
                          jax.devices("cpu")[0])  # committed to the CPU: jit runs there
    want = np.asarray(jax.jit(jax.vmap(one, in_axes=(None, None, 0, None)))(*args))
    rel = np.abs(got - want) / np.abs(want)
    out = {"batch": batch, "ticks": ticks, "max_rel_sse_diff": float(rel.max()),
           "median_rel_sse_diff": float(np.median(rel))}
    print(f"  check against CPU rollout: relative sse difference max {rel.max():.2e}, "
          f"median {np.median(rel):.2e}", flush=True)
    return out


def grad_fn(dtype, path, remat=True):
    """Reverse-mode d(sum of the batch's sse)/d gains, f(gains, offsets, ref) -> Gains, through
    ``path``: "fused", ``fused_summary_rollout`` with its default implementation (Pallas on a
    GPU, XLA elsewhere) and its reverse pass (stored records, ticks recomputed backwards);
    "rollout", autodiff of ``rollout`` with (remat) or without ``jax.checkpoint`` on each
    tick."""
    p = _cast(PARAMS, dtype)
    plant = AnalyticPlant(p, "euler", 1)

    def loss(g, offs, ref):
        if path == "fused":
            s = fused_summary_rollout(p, p, g, ref, CONFIG, theta0=ref[0][0] + offs,
                                      singularity_check=False)
            return jnp.sum(s.sse)

        def one(off):
            _, s = rollout(plant, p, g, ref, CONFIG, theta0=ref[0][0] + off, record=False,
                           singularity_check=False, remat=remat)
            return s.sse.sum()
        return jnp.sum(jax.vmap(one)(offs))

    return loss, jax.jit(jax.grad(loss))


def numpy_rollout(offs, ref):
    """The same tick in plain NumPy (float64), vectorised over the batch, looped over time."""
    p = jax.tree_util.tree_map(np.asarray, PARAMS)
    a = p.actuators
    kp, kv, ki = (np.asarray(x) for x in (GAINS.kp, GAINS.kv, GAINS.ki))
    th_ref, w_ref, a_ref = (np.asarray(x) for x in ref)
    dt, q, lim = CONFIG.dt, 2 * np.pi / a.encoder_counts, a.torque_limit
    th = th_ref[0] + offs
    w = np.zeros_like(th)
    prev = np.round(th / q) * q
    integ = np.zeros_like(th)
    cmd_prev = np.zeros_like(th)
    sat_prev = np.zeros_like(th)
    sse = np.zeros_like(th)
    lumped = cf.lumped_dynamics(p)

    def terms(theta, omega):
        conf = cf.configuration(lumped.lengths, lumped.sigma, theta[:, 0], theta[:, 1])
        return cf.dynamics_terms(lumped, conf, omega[:, 0], omega[:, 1])

    for k in range(th_ref.shape[0]):
        meas = np.round(th / q) * q
        west = (meas - prev) / dt
        e = th_ref[k] - meas
        wound = (cmd_prev != sat_prev) & (cmd_prev * e > 0)
        integ = np.where(wound, integ, np.clip(integ + e * dt, -CONFIG.integral_limit,
                                               CONFIG.integral_limit))
        acc = a_ref[k] + kp * e + kv * (w_ref[k] - west) + ki * integ
        m00, m01, m11, cw2, cw5, g2, g5 = terms(meas, west)
        f = friction_torque(a, west)
        cmd = np.stack([m00 * acc[:, 0] + m01 * acc[:, 1] + cw2 + g2,
                        m01 * acc[:, 0] + m11 * acc[:, 1] + cw5 + g5], -1) + f
        sat = np.clip(cmd, -lim, lim)
        sse += (th_ref[k] - th) ** 2
        m00, m01, m11, cw2, cw5, g2, g5 = terms(th, w)
        rhs = sat - np.stack([cw2 + g2, cw5 + g5], -1) - friction_torque(a, w)
        acc2, acc5 = cf.solve2(m00, m01, m11, rhs[:, 0], rhs[:, 1])
        w = w + dt * np.stack([acc2, acc5], -1)
        th = th + dt * w
        prev, cmd_prev, sat_prev = meas, cmd, sat
    return sse.sum(-1)


def _time(fn, *args, repeats=3):
    out = fn(*args)
    jax.block_until_ready(out)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def _offsets(batch, dtype, shard=True):
    """(batch, 2) initial angle offsets [rad]; with shard=True split over every device when
    the batch divides evenly (jit then partitions the whole rollout along the batch)."""
    offs = jnp.asarray(np.random.default_rng(0).normal(size=(batch, 2)) * 1e-3, dtype)
    devices = jax.devices()
    if shard and len(devices) > 1 and batch % len(devices) == 0:
        mesh = Mesh(np.asarray(devices), ("batch",))
        offs = jax.device_put(offs, NamedSharding(mesh, PartitionSpec("batch")))
    return offs


def measure(name, make, batches, ticks, dtype, budget_s, shard=True, keep=None):
    """Steps/s for each batch size until the timed runs of one size exceed the time budget or
    memory runs out. ``make()`` returns a jitted f(offsets, ref); each size is compiled first
    (ahead of time, timed as compile_s) and the budget counts only the timed runs. ``keep``: a
    dict that receives name -> (compiled, offsets, ref, batch) of the fastest batch."""
    rows = []
    fn = make()
    ref = reference(ticks, dtype)
    for b in batches:
        if rows and "steps_per_s" in rows[-1] and 3 * b * ticks / rows[-1]["steps_per_s"] > budget_s:
            break  # the next size would take longer than the budget even at the same rate
        try:
            offs = _offsets(b, dtype, shard)
            t0 = time.perf_counter()
            compiled = fn.lower(offs, ref).compile()
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            sec, _ = _time(compiled, offs, ref, repeats=2)
            total = time.perf_counter() - t0
        except Exception as exc:  # out of memory etc.: the end of this peer's range
            rows.append({"batch": b, "error": type(exc).__name__ + ": " + str(exc)[:120]})
            print(f"  {name:18s} batch {b:>9d}: {type(exc).__name__}: {str(exc)[:2000]}",
                  flush=True)
            break
        rows.append({"batch": b, "ticks": ticks, "seconds": sec, "steps_per_s": b * ticks / sec,
                     "compile_s": compile_s})
        if keep is not None and b * ticks / sec >= max(r.get("steps_per_s", 0.0) for r in rows):
            keep[name] = (compiled, offs, ref, b)  # the best batch so far, for interleaving
        print(f"  {name:18s} batch {b:>9d}: {b * ticks / sec:10.3g} steps/s "
              f"({sec * 1e3:.1f} ms for {ticks} ticks; compile {compile_s:.1f} s)", flush=True)
        if total > budget_s:
            break
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/rollout.json")
    ap.add_argument("--ticks", type=int, default=1000, help="horizon [ticks]")
    ap.add_argument("--max-log2-batch", type=int, default=20)
    ap.add_argument("--batches", help="comma-separated batch sizes for the XLA peers (jax-*, "
                    "mjx), instead of powers of 4 up to 2^max-log2-batch (GPU compiles of "
                    "the scan take minutes per size)")
    ap.add_argument("--max-log2-batch-pallas", type=int, default=24,
                    help="largest batch of the pallas peers (GPU only)")
    ap.add_argument("--min-log2-batch-pallas", type=int, default=0,
                    help="smallest batch of the pallas peers (e.g. for block/warp sweeps)")
    ap.add_argument("--pallas-block", type=int, default=128,
                    help="robots per Pallas program (a power of two)")
    ap.add_argument("--pallas-warps", type=int, default=4, help="Triton warps per program")
    ap.add_argument("--budget", type=float, default=20.0, help="seconds per peer and batch")
    ap.add_argument("--grad-batch", type=int, default=1024,
                    help="batch of the gradient through the fused rollout (its stored records "
                         "take 19 values per robot and tick: 389 MB per 1024 rollouts of 5 s "
                         "in float32)")
    ap.add_argument("--grad-batch-rollout", type=int, default=256,
                    help="batch of the gradient through rollout (slower)")
    ap.add_argument("--grad-ticks", type=int, default=5000, help="5 s at 1 kHz")
    ap.add_argument("--grad-rounds", type=int, default=7,
                    help="interleaved timing rounds of the forward and gradient programs")
    ap.add_argument("--grad-paths", default="fused,rollout",
                    help="gradient paths (on a GPU, rollout's compile takes minutes)")
    ap.add_argument("--peers", default="fused-f32,fused-f64,fused-f32-rk4x4,jax-f32,jax-f64,"
                    "jax-f32-rk4x4,mjx-f32,mjx-f64,mujoco-c,accuracy,numpy,grad")
    ap.add_argument("--interleaved-rounds", type=int, default=5,
                    help="rounds timing every peer once at its best batch, in turn (ratios "
                         "per round: a busy machine slows all peers of a round alike)")
    ap.add_argument("--accuracy-peers", default="fused,mjx,mujoco-c",
                    help="peers of the accuracy-matched comparison")
    ap.add_argument("--c-peer-build", default="build/mujoco_c_peer",
                    help="CMake build folder of benchmarks/mujoco_c_peer")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    peers = args.peers.split(",")
    batches = ([int(b) for b in args.batches.split(",")] if args.batches
               else [2**k for k in range(0, args.max_log2_batch + 1, 2)])
    pallas_batches = [2**k for k in range(args.min_log2_batch_pallas,
                                          args.max_log2_batch_pallas + 1, 2)]
    dev = jax.devices()[0]
    result = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                          "cpu_count": os.cpu_count(), "device": str(dev.device_kind),
                          "backend": jax.default_backend(), "jax": jax.__version__},
              "step": "1 kHz tick: quantisation, velocity estimate, CTC + integral, saturation, "
                      "friction, plant integration", "peers": {}, "compile_seconds": {}}
    f32, f64 = jnp.float32, jnp.float64
    makers = {
        "fused-f32": (lambda: fused_xla_fn(f32), f32, batches),
        "fused-f64": (lambda: fused_xla_fn(f64), f64, batches),
        "fused-f32-rk4x4": (lambda: fused_xla_fn(f32, "rk4", 4), f32, batches),
        "jax-f32": (lambda: jax_rollout_fn(f32), f32, batches),
        "jax-f64": (lambda: jax_rollout_fn(f64), f64, batches),
        "jax-f32-rk4x4": (lambda: jax_rollout_fn(f32, "rk4", 4), f32, batches),
        "jax-f32-checks": (lambda: jax_rollout_fn(f32, check=True), f32, batches),
    }
    kernel = {"block": args.pallas_block, "num_warps": args.pallas_warps}
    result["pallas_kernel"] = kernel
    for name, dtype in (("pallas-f32", f32), ("pallas-f64", f64)):
        if name not in peers:
            continue
        if jax.default_backend() == "gpu":
            makers[name] = (lambda dtype=dtype: pallas_rollout_fn(dtype, **kernel), dtype,
                            pallas_batches)
        else:
            result["peers"][name] = {"skipped": "the Pallas (Triton) kernel needs the GPU "
                                                f"backend; this run has {jax.default_backend()}"}
            print(f"{name}: skipped ({result['peers'][name]['skipped']})", flush=True)
    from fivebar_jax.sim.plants.mjx import MJXPlant

    dt = CONFIG.dt
    matched = mp.mujoco_settings(dt, "Euler")  # timestep = control period, one step per tick
    # "-tol": the solver's tolerance 1e-6 instead of 1e-10 (in float32 1e-10 is below the
    # round-off, so the Newton solver may run all its iterations)
    loose = matched.replace(tolerance=1e-6)
    for name, dtype, st in (("mjx-f32", f32, matched), ("mjx-f64", f64, matched),
                            ("mjx-f32-tol", f32, loose), ("mjx-f64-tol", f64, loose)):
        if name in peers:
            makers[name] = (lambda dtype=dtype, st=st: jax_rollout_fn(
                dtype, plant_factory=lambda p: MJXPlant.create(p, st)), dtype, batches)
    if "mujoco-c-callback" in peers:
        from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

        makers["mujoco-c-callback"] = (lambda: jax_rollout_fn(
            f64, plant_factory=MuJoCoCPlant.create), f64, batches[: max(1, len(batches) - 2)])
    c_peer = None
    if "mujoco-c" in peers or "accuracy" in peers:
        c_peer = mp.CPeer(args.c_peer_build)
    settings_of = {"mjx-f32": matched.to_dict(), "mjx-f64": matched.to_dict(),
                   "mjx-f32-tol": loose.to_dict(), "mjx-f64-tol": loose.to_dict(),
                   "mujoco-c": matched.to_dict(),
                   "mujoco-c-callback": mp.mujoco_settings(1e-4, "RK4").to_dict()}
    result["settings"] = {name: settings_of.get(name, {"integrator": "euler" if "rk4" not in
                                                       name else "rk4x4", "timestep": dt})
                          for name in peers if name not in ("grad", "numpy", "accuracy")}
    best = {}  # name -> the compiled program of its fastest batch (interleaved rounds)
    for name in peers:
        if name in makers:
            make, dtype, bs = makers[name]
            print(f"{name}:", flush=True)
            with jax.enable_x64(dtype == f64):  # MJX computes in float32 only without x64
                result["peers"][name] = measure(name, make, bs, args.ticks, dtype, args.budget,
                                                shard=name != "mujoco-c-callback", keep=best)
            compile_s = sum(r.get("compile_s", 0.0) for r in result["peers"][name])
            result["compile_seconds"][name] = compile_s
            print(f"  {name}: {compile_s:.1f} s of compilation (not in the budget)", flush=True)
            if name.startswith("pallas") and any("steps_per_s" in r
                                                 for r in result["peers"][name]):
                try:
                    check = pallas_check(dtype, args.ticks, **kernel)
                except Exception as exc:
                    check = {"error": type(exc).__name__ + ": " + str(exc)[:500]}
                    print(f"  check failed: {check['error']}", flush=True)
                result.setdefault("pallas_check", {})[name] = check
            _write(args.out, result)
    if "mujoco-c" in peers:
        print("mujoco-c:", flush=True)
        files = c_peer.files(PARAMS, GAINS, CONFIG, reference(args.ticks, f64), matched)
        result["peers"]["mujoco-c"] = measure_c_peer(c_peer, files, batches, args.ticks,
                                                     args.budget)
        result["mujoco_c_parity"] = mp.c_peer_parity(
            c_peer, PARAMS, GAINS, ctl.ControllerConfig(quantize=False),
            reference(args.ticks, f64), matched,
            np.asarray(_offsets(8, f64, shard=False)))
        print(f"  parity with the Python MuJoCo C plant: {result['mujoco_c_parity']}",
              flush=True)
        _write(args.out, result)
    if args.interleaved_rounds and len(best) + ("mujoco-c" in result["peers"]) > 1:
        print("interleaved rounds at each peer's best batch:", flush=True)
        result["interleaved"] = interleaved(best, c_peer, result, args)
        _write(args.out, result)
    if "accuracy" in peers:
        print("accuracy:", flush=True)
        result["accuracy"] = accuracy(c_peer, result, args)
        _write(args.out, result)
    if "numpy" in peers:
        print("numpy:", flush=True)
        rows = []
        for b in batches[:6]:
            ref = reference(args.ticks, f64)
            sec, _ = _time(numpy_rollout, np.asarray(_offsets(b, f64)), ref, repeats=1)
            rows.append({"batch": b, "ticks": args.ticks, "seconds": sec,
                         "steps_per_s": b * args.ticks / sec})
            print(f"  numpy              batch {b:>9d}: {b * args.ticks / sec:10.3g} steps/s",
                  flush=True)
        result["peers"]["numpy"] = rows
    if "grad" in peers:
        print("gradient:", flush=True)
        batch = {"fused": args.grad_batch, "rollout": args.grad_batch_rollout}
        result["gradient"] = {path: gradient_cost(f32, path, batch=batch[path],
                                                  ticks=args.grad_ticks,
                                                  rounds=args.grad_rounds)
                              for path in args.grad_paths.split(",")}
    _write(args.out, result)
    if c_peer is not None:
        c_peer.close()  # its temporary model, gain and reference files
    plot(result, os.path.splitext(args.out)[0] + ".png")
    print(f"wrote {args.out}")


def measure_c_peer(c_peer, files, batches, ticks, budget_s, threads=None):
    """Steps/s of the C peer for each batch size (best of 2 runs of the batch), until a batch
    takes longer than the budget."""
    rows = []
    for b in batches:
        if rows and 3 * b * ticks / rows[-1]["steps_per_s"] > budget_s:
            break
        t0 = time.perf_counter()
        out, _ = c_peer.run(files, np.asarray(_offsets(b, jnp.float64, shard=False)),
                            threads=threads, repeats=2)
        total = time.perf_counter() - t0
        rows.append({"batch": b, "ticks": ticks, "seconds": out["seconds"],
                     "steps_per_s": out["steps_per_s"], "threads": out["threads"],
                     "faults": out["faults"]})
        print(f"  {'mujoco-c':18s} batch {b:>9d}: {out['steps_per_s']:10.3g} steps/s "
              f"({out['seconds'] * 1e3:.1f} ms for {ticks} ticks, {out['threads']} threads)",
              flush=True)
        if total > budget_s:
            break
    return rows


def interleaved(best, c_peer, result, args):
    """Each peer's fastest batch timed once per round, the peers in turn, for
    ``--interleaved-rounds`` rounds; per peer the fastest round and the median over rounds of
    the fused body's rate over its rate in the same round (the anchor: pallas-f32 where it ran,
    the GPU's kernel, else fused-f32; the key keeps the name fused_f32_ratio_median)."""
    runs = {name: (lambda c=c, o=o, r=r: jax.block_until_ready(c(o, r)), b)
            for name, (c, o, r, b) in best.items()}
    if "mujoco-c" in result["peers"]:
        b = _best_batch(result, "mujoco-c", 1)
        files = c_peer.files(PARAMS, GAINS, CONFIG, reference(args.ticks, jnp.float64),
                             mp.mujoco_settings(CONFIG.dt, "Euler"))
        offs = np.asarray(_offsets(b, jnp.float64, shard=False))
        runs["mujoco-c"] = (lambda: c_peer.run(files, offs, repeats=1), b)
    rates = {name: [] for name in runs}
    for _ in range(args.interleaved_rounds):
        for name, (run, b) in runs.items():
            with jax.enable_x64("f32" not in name):
                t0 = time.perf_counter()
                out = run()
                sec = out[0]["seconds"] if name == "mujoco-c" else time.perf_counter() - t0
            rates[name].append(b * args.ticks / sec)
    anchor_name = "pallas-f32" if "pallas-f32" in rates else "fused-f32"
    anchor = rates.get(anchor_name)
    out = {"anchor": anchor_name} if anchor else {}
    for name, rs in rates.items():
        row = {"batch": runs[name][1], "steps_per_s_best": max(rs), "steps_per_s_rounds": rs}
        if anchor:
            row["fused_f32_ratio_median"] = float(np.median([a / r for a, r in zip(anchor, rs)]))
        out[name] = row
        print(f"  {name:18s} batch {row['batch']:>6d}: best {max(rs):.3g} steps/s"
              + (f"; {anchor_name} / this, median of rounds {row['fused_f32_ratio_median']:.3g}x"
                 if anchor else ""), flush=True)
    return out


def _best_batch(result, name, default):
    rows = [r for r in result["peers"].get(name, []) if isinstance(r, dict) and "steps_per_s" in r]
    return max(rows, key=lambda r: r["steps_per_s"])["batch"] if rows else default


def accuracy(c_peer, result, args):
    """The accuracy-matched comparison (``matched_peers.accuracy_study``) on the virtual robot
    without Coulomb friction and without quantisation: the fused loop (its error from
    ``rollout`` on the analytic plant of the same integrator; the fused body's float64
    summaries equal it to ~1e-12), MJX and MuJoCo C at 1 ms / 0.5 ms / 0.25 ms Euler and 1 ms /
    0.1 ms RK4 (the last: the MJX plant's defaults). Each setting is timed at its peer's best
    batch of the main table (or --accuracy-batch defaults)."""
    from fivebar_jax.sim.plants.analytic import AnalyticPlant
    from fivebar_jax.sim.plants.mjx import MJXPlant
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

    f32, f64 = jnp.float32, jnp.float64
    a = PARAMS.actuators
    params = PARAMS.replace(actuators=a.replace(coulomb=jnp.zeros_like(a.coulomb)))
    config = ctl.ControllerConfig(quantize=False)
    ticks = args.ticks
    ref64 = reference(ticks, f64)
    offs = np.asarray(_offsets(4, f64, shard=False))
    fused_settings = {"euler 1 ms (x1)": ("euler", 1), "euler 0.5 ms (x2)": ("euler", 2),
                      "rk4 1 ms (x1)": ("rk4", 1)}
    mj_settings = {"Euler 1 ms": (1e-3, "Euler"), "Euler 0.5 ms": (5e-4, "Euler"),
                   "Euler 0.25 ms": (2.5e-4, "Euler"), "RK4 1 ms": (1e-3, "RK4"),
                   "RK4 0.1 ms (MJX plant defaults)": (1e-4, "RK4")}
    candidates = {peer: [] for peer in args.accuracy_peers.split(",")}
    for dtype in (f32, f64):
        tag = "f32" if dtype == f32 else "f64"
        for label, (integ, n) in fused_settings.items():
            if "fused" not in candidates:
                break
            candidates["fused"].append((f"{tag} {label}", lambda p, i=integ, n=n:
                                        AnalyticPlant(p, i, n), dtype,
                                        {"integrator": integ, "substeps": n}))
        for label, (ts, integ) in mj_settings.items():
            if ("mjx" not in candidates or label == "Euler 0.25 ms"
                    or (dtype == f32 and ts < 5e-4)):
                continue  # MJX compiles for a minute per setting here: the informative ones
            st = mp.mujoco_settings(ts, integ)
            candidates["mjx"].append((f"{tag} {label}", lambda p, st=st: MJXPlant.create(p, st),
                                      dtype, st.to_dict()))
    for label, (ts, integ) in mj_settings.items():
        if "mujoco-c" not in candidates:
            break
        st = mp.mujoco_settings(ts, integ)
        candidates["mujoco-c"].append((f"f64 {label}", lambda p, st=st: MuJoCoCPlant.create(p, st),
                                       f64, st.to_dict()))
    batch = {"fused": _best_batch(result, "fused-f32", 4096),
             "mjx": _best_batch(result, "mjx-f32", 64),
             "mujoco-c": _best_batch(result, "mujoco-c", 256)}
    lookup = {peer: {c[0]: c for c in cands} for peer, cands in candidates.items()}

    def time_jax(peer):
        def timer(label):
            _, _, dtype, st = lookup[peer][label]
            if peer == "fused":
                make = lambda: fused_xla_fn(dtype, st["integrator"], st["substeps"],  # noqa: E731
                                            params=params, config=config)
            else:
                sim = mp.mujoco_settings(st["timestep"], st["integrator"])
                make = lambda: jax_rollout_fn(dtype, plant_factory=lambda p: MJXPlant.create(  # noqa: E731
                    p, sim), params=params, config=config)
            b = batch[peer]
            with jax.enable_x64(dtype == f64):
                rows = measure(f"{peer} {label}", make, [b], ticks, dtype, args.budget)
            return rows[0]
        return timer

    def time_c(label):
        _, _, _, st = lookup["mujoco-c"][label]
        sim = mp.mujoco_settings(st["timestep"], st["integrator"])
        files = c_peer.files(params, GAINS, config, ref64, sim, tag="accuracy")
        return measure_c_peer(c_peer, files, [batch["mujoco-c"]], ticks, args.budget)[0]

    study = mp.accuracy_study(params, GAINS, config, ref64, offs, candidates,
                              {"fused": time_jax("fused"), "mjx": time_jax("mjx"),
                               "mujoco-c": time_c})
    study["batches"] = batch
    study["problem"] = ("virtual robot without Coulomb friction, quantisation off, paper "
                        f"gains, circle period 4 s, {ticks} ticks, {len(offs)} initial offsets")
    # tolerances: every peer's Euler at 1 ms (5e-6), Euler at 0.5 ms or RK4 (2.5e-6), RK4 at
    # 1 ms in float64 (1e-9), and 1e-10
    study["matched"] = [mp.matched_table(study, tol, "fused")
                        for tol in (5e-6, 2.5e-6, 1e-9, 1e-10)]
    for m in study["matched"]:
        print(f"  within {m['tolerance_rad']:.2e} rad: " + "; ".join(
            f"{peer} {row['setting']} {row['steps_per_s']:.3g} steps/s (fused "
            f"{row['anchor_speedup']:.3g}x)" if row else f"{peer}: none"
            for peer, row in sorted(m["peers"].items())), flush=True)
    return study


def _write(path, result):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=2)


def pallas_grad_check(ticks, batch=8):
    """Difference of d(sum sse)/d gains through the fused kernel's reverse pass on the GPU
    against autodiff of ``rollout`` on the CPU backend, float64, for the same robots, relative
    to the largest entry of each gain's gradient."""
    f64 = jnp.float64
    offs, ref = _offsets(batch, f64, shard=False), reference(ticks, f64)
    g64 = _cast(GAINS, f64)
    got = grad_fn(f64, "fused")[1](g64, offs, ref)
    cpu = jax.devices("cpu")[0]
    want = grad_fn(f64, "rollout")[1](*jax.device_put((g64, offs, ref), cpu))
    rel = max(float(np.max(np.abs(a - b)) / np.max(np.abs(b)))
              for a, b in zip(map(np.asarray, jax.tree_util.tree_leaves(got)),
                              map(np.asarray, jax.tree_util.tree_leaves(want))))
    print(f"  check against autodiff of rollout on the CPU (float64): max relative gradient "
          f"difference {rel:.2e}", flush=True)
    return {"batch": batch, "ticks": ticks, "max_rel_grad_diff": rel}


def gradient_cost(dtype, path, batch, ticks, rounds=7):
    """Reverse-mode gradient of a 5 s rollout vs the forward rollout of the same path, batch
    and horizon, with the compiled program's temporary memory; for "fused" also its two halves
    (the forward pass that stores the records, the reverse pass). The programs are timed in
    ``rounds`` interleaved rounds (forward, then each gradient variant in turn), so a slow
    spell of the machine falls on all of them; each time is the fastest of its rounds, and
    ``ratio_to_forward`` is the ratio of those (the median of the rounds' own ratios is kept
    as ``ratio_median_of_rounds``)."""
    ref = reference(ticks, dtype)
    offs = _offsets(batch, dtype)
    if path == "fused":
        fwd = pallas_rollout_fn(dtype) if jax.default_backend() == "gpu" else fused_xla_fn(dtype)
    else:
        fwd = jax_rollout_fn(dtype)
    g32 = _cast(GAINS, dtype)
    variants = (("stored_records", None),) if path == "fused" else (
        ("remat", True), ("no_remat", False))
    timed = {"forward": (fwd, (offs, ref))}
    temp = {}
    for key, remat in variants:
        loss, gf = grad_fn(dtype, path, remat)
        mem = gf.lower(g32, offs, ref).compile().memory_analysis()
        temp[key] = getattr(mem, "temp_size_in_bytes", None)
        timed[key] = (gf, (g32, offs, ref))
        if path == "fused":
            timed["forward_with_stores"] = (jax.jit(
                lambda g, offs, ref: jax.vjp(lambda g: loss(g, offs, ref), g)[1]),
                (g32, offs, ref))
    reverse = jax.jit(lambda vjp: vjp(jnp.ones((), dtype)))
    times = {name: [] for name in timed}
    if "forward_with_stores" in timed:
        times["reverse_pass"] = []
    for r in range(rounds + 1):  # round 0 compiles and warms up
        for name, (fn, args) in timed.items():
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            seconds = time.perf_counter() - t0
            if r:
                times[name].append(seconds)
            if name == "forward_with_stores":  # out is the vjp: time its reverse pass
                t0 = time.perf_counter()
                jax.block_until_ready(reverse(out))
                if r:
                    times["reverse_pass"].append(time.perf_counter() - t0)
            del out
    best = {name: min(ts) for name, ts in times.items()}
    t_fwd = best["forward"]
    out = {"batch": batch, "ticks": ticks, "devices": len(jax.devices()), "rounds": rounds,
           "forward_s": t_fwd, "forward_steps_per_s": batch * ticks / t_fwd}
    for key, _ in variants:
        t_grad = best[key]
        row = {"seconds": t_grad, "ratio_to_forward": t_grad / t_fwd,
               "ratio_median_of_rounds": float(np.median(
                   [g / f for g, f in zip(times[key], times["forward"])])),
               "steps_per_s": batch * ticks / t_grad, "temp_bytes": temp[key]}
        if path == "fused":
            row["forward_with_stores_s"] = best["forward_with_stores"]
            row["reverse_pass_s"] = best["reverse_pass"]
            if jax.default_backend() == "gpu":
                row["check"] = pallas_grad_check(min(ticks, 1000))
        out[key] = row
        print(f"  gradient {path} ({key}), batch {batch}: {t_grad / t_fwd:.2f} x forward "
              f"(median of the rounds' ratios {row['ratio_median_of_rounds']:.2f}; "
              f"{batch * ticks / t_grad:.3g} steps/s), temp memory "
              f"{(temp[key] or 0) / 2**20:.1f} MiB", flush=True)
    return out


def plot(result, path):
    from fivebar_jax.plots.figure import plt, save_figure

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, rows in result["peers"].items():
        if not isinstance(rows, list):
            continue
        ok = [r for r in rows if "steps_per_s" in r]
        if ok:
            ax.loglog([r["batch"] for r in ok], [r["steps_per_s"] for r in ok], "o-", label=name)
    ax.set(xlabel="batch size", ylabel="closed-loop steps / s",
           title=f"CTC rollout throughput ({result['machine']['device']})")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    save_figure(fig, path)


if __name__ == "__main__":
    sys.exit(main())
