"""Tuned against hardware gains on robots whose drives are not ideal.

For each robot (the hidden robot of ``identification.generate`` with a drive: rigid; a soft
gear; a backlashed gear; latency and a current loop; all together) this runs what a user
runs, on the MuJoCo model of that robot (rotor bodies, tendons of finite stiffness with a
springlength dead band, filterexact actuators; MuJoCo's dry friction, not our tanh):

    closed-loop logs -> fivebar identify -> fivebar tune (defaults) -> evaluation

and evaluates the tuned and the paper's hardware gains (Kp = 100, Kv = 500, Ki = 10) on that
MuJoCo robot over the paper's circle at several periods: RMS error at the motor (the encoder's
true angle) and at the link (what the tool tip follows), torque chatter (RMS tick-to-tick
change), saturated ticks, and the margins of the linearised joint loops.

    python benchmarks/bench_real_drive.py [--robots rigid soft ...] [--quick]

Writes benchmarks/results/real_drive.json and real_drive.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fivebar_jax.control import ctc  # noqa: E402
from fivebar_jax.control import margins as mg  # noqa: E402
from fivebar_jax.control import trajectories as tr  # noqa: E402
from fivebar_jax.identification import generate  # noqa: E402
from fivebar_jax.io.gains_json import read_gains_json, recorded_controller  # noqa: E402
from fivebar_jax.io.params_json import load_params  # noqa: E402
from fivebar_jax.model.drive import DriveParams  # noqa: E402
from fivebar_jax.sim.plants.drive import LatencyPlant  # noqa: E402
from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant  # noqa: E402
from fivebar_jax.sim.rollout import rollout  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def robots() -> dict:
    """name -> params: the hidden robot with each drive (joint-side values)."""
    base = generate.hidden_robot()
    deg = np.pi / 180.0

    def drive(**kw):
        d = dict(latency=np.asarray(0.0), current_time_constant=np.zeros(2),
                 stiffness=np.zeros(2), damping=np.zeros(2), backlash=np.zeros(2))
        d.update({k: np.asarray(v, dtype=float) for k, v in kw.items()
                  if k not in ("transmission",)})
        return base.replace(drive=DriveParams(**d, transmission=kw.get("transmission",
                                                                         "rigid")))

    return {
        "rigid": base,
        "soft_gear": drive(stiffness=[3000.0, 3000.0], damping=[0.4, 0.4],
                           transmission="compliant"),
        "backlash": drive(stiffness=[8000.0, 8000.0], damping=[0.6, 0.6],
                          backlash=[0.15 * deg, 0.15 * deg], transmission="compliant"),
        "latency_current_loop": drive(latency=3e-4, current_time_constant=[1.5e-4, 1.5e-4]),
        "all": drive(stiffness=[3000.0, 3000.0], damping=[0.4, 0.4],
                     backlash=[0.15 * deg, 0.15 * deg], latency=3e-4,
                     current_time_constant=[1.5e-4, 1.5e-4], transmission="compliant"),
    }


def mujoco_robot(params, nthread=1):
    """The MuJoCo C plant of ``params`` (0.1 ms RK4), behind the latency of its drive."""
    plant = MuJoCoCPlant.create(params, timestep=1e-4, integrator="RK4", nthread=nthread)
    return LatencyPlant.fixed(plant, float(np.asarray(params.drive.latency)))


def evaluate(plant, model, gains, config, periods, duration):
    """Per period: RMS error at the motor and at the link [rad], chatter [N m], saturated
    fraction of ticks, failed."""
    out = []
    for period in periods:
        t = tr.ticks(duration, config.rate_hz)
        ref = tr.circle(model, t, period=period, ramp=1.0).reference
        _, s = jax.jit(lambda g: rollout(plant, model, g, ref, config, record=False))(gains)
        n = float(s.ticks)
        out.append({
            "period_s": period,
            "rms_motor_rad": float(np.sqrt(np.mean(np.asarray(s.sse_encoder)) / n)),
            "rms_link_rad": float(np.sqrt(np.mean(np.asarray(s.sse)) / n)),
            "chatter_Nm": float(np.sqrt(np.mean(np.asarray(s.sum_dtau2)) / (n - 1))),
            "saturated_fraction": float(np.max(np.asarray(s.saturated_ticks)) / n),
            "failed": bool(s.failed)})
    return out


def margins_of(true_params, model, gains, config):
    th = tr.circle(model, tr.ticks(1.0, config.rate_hz), period=4.0).reference[0][0]
    m = mg.margins(gains, mg.joint_drives(true_params, model, th), config)
    return {k: [float(x) for x in v] for k, v in m.items()}


def fivebar(*args):
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "fivebar_jax.cli.main", *args],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"fivebar {args[0]} failed: {res.stderr.strip()[-2000:]}")
    return time.perf_counter() - t0, res.stdout


def run_robot(name, params, out_dir, args):
    work = os.path.join(out_dir, name)
    os.makedirs(work, exist_ok=True)
    t0 = time.perf_counter()
    paths = generate.generate_logs(os.path.join(work, "logs"), plant=mujoco_robot(params),
                                   n_runs=args.logs, duration=args.log_duration, seed=1)
    t_logs = time.perf_counter() - t0
    t_id, _ = fivebar("identify", *paths[1:], "--holdout", paths[0], "--out",
                      os.path.join(work, "params.json"))
    tune_args = ["tune", "--params", os.path.join(work, "params.json"), "--out",
                 os.path.join(work, "gains.json")] + (["--steps", "6"] if args.quick else [])
    t_tune, tune_out = fivebar(*tune_args)
    identified = load_params(os.path.join(work, "params.json"))
    tuned, doc = read_gains_json(os.path.join(work, "gains.json"))
    config = recorded_controller(doc)
    hardware = ctc.Gains.paper_hardware()
    plant = mujoco_robot(params)
    rows = {}
    for label, g in (("hardware", hardware), ("tuned", tuned)):
        gj = ctc.Gains(**{k: jnp.asarray(np.broadcast_to(getattr(g, k), (2,)), float)
                          for k in ("kp", "kv", "ki")})
        rows[label] = {"gains": ctc.Gains.to_dict(g),
                       "cases": evaluate(plant, identified, gj, config, args.periods,
                                         args.duration),
                       "margins": margins_of(params, identified, g, config)}
    return {"robot": name, "drive": params.drive.transmission,
            "times_s": {"logs": t_logs, "identify": t_id, "tune": t_tune},
            "tune_stdout": tune_out.splitlines(), "tune_report": {
                k: doc.get(k) for k in ("constraints_met", "active_bounds", "margins")},
            **rows}


def summarise(r):
    def mean(label, key):
        return float(np.mean([c[key] for c in r[label]["cases"]]))

    hw, tu = "hardware", "tuned"
    return {
        "motor_rms_ratio": mean(hw, "rms_motor_rad") / mean(tu, "rms_motor_rad"),
        "link_rms_ratio": mean(hw, "rms_link_rad") / mean(tu, "rms_link_rad"),
        "chatter_Nm": {hw: mean(hw, "chatter_Nm"), tu: mean(tu, "chatter_Nm")},
        "saturated_fraction": {hw: max(c["saturated_fraction"] for c in r[hw]["cases"]),
                               tu: max(c["saturated_fraction"] for c in r[tu]["cases"])},
        "tuned_on_a_bound": bool(r["tune_report"]["active_bounds"]),
        "tuned_gain_margin": min(r[tu]["margins"]["gain_margin"]),
        "tuned_phase_margin_deg": min(r[tu]["margins"]["phase_margin_deg"]),
        "hardware_gain_margin": min(r[hw]["margins"]["gain_margin"]),
        "hardware_phase_margin_deg": min(r[hw]["margins"]["phase_margin_deg"]),
    }


def plot(results, path):
    from fivebar_jax.plots.figure import plt, save_figure

    names = [r["robot"] for r in results]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, label) in zip(axes, (("rms_motor_rad", "RMS error at the motor [rad]"),
                                       ("rms_link_rad", "RMS error at the link [rad]"),
                                       ("chatter_Nm", "torque chatter, RMS change [N m]"))):
        for k, (g, c) in enumerate((("hardware", "C3"), ("tuned", "C0"))):
            vals = [np.mean([cc[key] for cc in r[g]["cases"]]) for r in results]
            ax.bar(x + (k - 0.5) * 0.4, vals, 0.4, color=c, label=f"{g} gains")
        ax.set_xticks(x, names, rotation=20)
        ax.set(title=label)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend()
    return save_figure(fig, path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", nargs="+", default=list(robots()))
    p.add_argument("--quick", action="store_true", help="fewer logs, periods and steps")
    p.add_argument("--out", default=os.path.join(HERE, "results"))
    p.add_argument("--work", default="runs/bench_real_drive")
    args = p.parse_args(argv)
    args.logs = 3 if args.quick else 4
    args.log_duration = 6.0 if args.quick else 8.0
    args.periods = (4.0,) if args.quick else (3.0, 4.0, 5.0, 6.0)
    args.duration = 5.0 if args.quick else 7.0
    all_robots = robots()
    results = []
    os.makedirs(args.out, exist_ok=True)
    for name in args.robots:  # the results so far are written after each robot
        r = run_robot(name, all_robots[name], args.work, args)
        r["summary"] = summarise(r)
        results.append(r)
        print(name, json.dumps(r["summary"]), flush=True)
        doc = {"settings": {"robots": args.robots, "quick": args.quick,
                            "periods_s": args.periods, "duration_s": args.duration,
                            "plant": "MuJoCo C, RK4 0.1 ms", "machine": os.uname().nodename,
                            "cpus": os.cpu_count()},
               "results": results}
        with open(os.path.join(args.out, "real_drive.json"), "w") as f:
            json.dump(doc, f, indent=1)
        plot(results, os.path.join(args.out, "real_drive.png"))


if __name__ == "__main__":
    main()
