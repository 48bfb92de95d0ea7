"""A tuning sweep's gains on robots whose drives are not ideal: with and without the margins
that ``fivebar sweep`` keeps on the conservative drive ranges.

The controller's model is the hidden robot of ``identification.generate`` without a drive
section (what ``fivebar identify`` writes when nothing was measured of the drive). One run of
``studies.sweep.run_sweep`` (the paper's hardware gains as the start, one effort weight) tunes
it twice:
- "margins on the nominal drive only": the rigid loop's margins alone, no encoder phases (what
  ``fivebar sweep`` tuned before it shared ``fivebar tune``'s problem), no saturated tick;
- "margins on the drive ranges": ``fivebar sweep``'s defaults (4 encoder phases, the margins
  kept on the nominal and 32 linearised loops drawn from the conservative drive ranges, no
  saturated tick).
Both, and the hardware gains, run on the MuJoCo model of that robot (``bench_real_drive``:
rotor bodies, tendons of finite stiffness with a dead band, MuJoCo's dry friction), rigid and
with every drive effect, over the paper's circle at 3 and 6 s.

    python benchmarks/bench_sweep_real_drive.py [--steps 8] [--out benchmarks/results]

Writes OUT/sweep_real_drive.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_real_drive as real  # noqa: E402

from fivebar_jax.control import ctc as ctl  # noqa: E402
from fivebar_jax.identification import generate  # noqa: E402
from fivebar_jax.studies import montecarlo as mc  # noqa: E402
from fivebar_jax.studies import sweep  # noqa: E402
from fivebar_jax.studies import tuning as tu  # noqa: E402


def tuned_gains(model, config, steps):
    """{label: Gains} of one sweep run per way of keeping the margins."""
    train = tu.paper_circles(model, [3.0, 6.0], 2.0, config.rate_hz)
    start = [("paper-hardware", ctl.Gains.paper_hardware())]
    common = dict(effort_weights=[0.1], diameters=[0.1], centers=[(0.0775, 0.35)],
                  periods=[3.0], eval_duration=2.0, steps=steps)
    nominal = sweep.run_sweep(
        model, model, train, config, [], start,
        margin_drives=tu.linearised_drives(model, model, train, mc.Uncertainty(), 0), **common)
    phased = tu.encoder_phases(train, model.actuators.encoder_resolution, 4)
    ranges = tu.drive_ranges(model, None, "auto", config)
    drives = tu.linearised_drives(model, model, phased, ranges, 32, 0)
    safe = sweep.run_sweep(model, model, phased, config, [], start, margin_drives=drives,
                           **common)
    return {"margins on the nominal drive only": nominal["gain_sets"][0][1],
            "margins on the drive ranges": safe["gain_sets"][0][1],
            "hardware (Kp 100, Kv 500, Ki 10)": ctl.Gains.paper_hardware()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8, help="Gauss-Newton steps per run")
    p.add_argument("--out", default=os.path.join(real.HERE, "results"))
    args = p.parse_args(argv)

    config = ctl.ControllerConfig()
    model = generate.hidden_robot()
    t0 = time.perf_counter()
    gains = tuned_gains(model, config, args.steps)
    t_tune = time.perf_counter() - t0
    rows = []
    for robot in ("rigid", "all"):
        params = real.robots()[robot]
        plant = real.mujoco_robot(params)
        for label, g in gains.items():
            gj = ctl.Gains(**{k: jnp.asarray(np.broadcast_to(getattr(g, k), (2,)), float)
                              for k in ("kp", "kv", "ki")})
            cases = real.evaluate(plant, model, gj, config, [3.0, 6.0], 5.0)
            m = real.margins_of(params, model, g, config)
            row = {"robot": robot, "gains": label, "values": ctl.Gains.to_dict(g),
                   "rms_motor_rad": float(np.mean([c["rms_motor_rad"] for c in cases])),
                   "rms_link_rad": float(np.mean([c["rms_link_rad"] for c in cases])),
                   "chatter_Nm": float(np.mean([c["chatter_Nm"] for c in cases])),
                   "saturated_fraction": max(c["saturated_fraction"] for c in cases),
                   "failed": any(c["failed"] for c in cases),
                   "gain_margin": min(m["gain_margin"]),
                   "phase_margin_deg": min(m["phase_margin_deg"])}
            rows.append(row)
            print(f"{robot:6s} | {label:34s} | motor {row['rms_motor_rad']:.3g} rad, link "
                  f"{row['rms_link_rad']:.3g} rad, chatter {row['chatter_Nm']:.3g} N m, "
                  f"saturated {100 * row['saturated_fraction']:.1f} %, margins "
                  f"{row['gain_margin']:.3g} / {row['phase_margin_deg']:.3g} deg", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=real.HERE).stdout.strip()
    result = {"settings": {"steps": args.steps, "train": "circle 3 and 6 s, 2 s each",
                           "evaluation": "circle 3 and 6 s, 5 s each, MuJoCo C, 0.1 ms RK4",
                           "controller": config.to_dict()},
              "tuning_wall_s": t_tune, "rows": rows,
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "jax": jax.__version__, "commit": commit}}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "sweep_real_drive.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
