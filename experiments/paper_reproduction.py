"""Reproduce the paper's simulation (Section 2.7, Figs. 7-10).

Run conditions (the paper states only the gains, the circle and "no friction"; the rest is
ours and stated here and in the JSON):
  * plant and controller model: the paper's robot (Tables 1-2), no friction, no armature;
  * circle of diameter 100 mm centred at (77.5, 350) mm, counter-clockwise, period 8 s,
    started at its lowest point; duration 8 s;
  * start: the robot at rest on the circle's first point while the reference moves at full
    speed from t = 0 (a velocity step: this transient is where the tracking error comes from;
    with a smooth start the error of a perfect model is only the sampling error, ~1e-3 rad);
  * CTC of eq. 58, Kp = 20 I, Kv = 10 I, Ki = 0, discrete at 1 kHz with zero-order hold,
    no encoder quantisation (the paper's Simulink model is continuous), RK4 with 4 substeps.

Writes OUT/fig7_path.png, fig8_joint_errors.png, fig9_velocity_errors.png,
fig10_torques.png and OUT/paper_reproduction.json.

    python experiments/paper_reproduction.py --out runs/paper
"""

from __future__ import annotations

import argparse
import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fivebar_jax as fb  # noqa: E402
from fivebar_jax.control import ctc as ctl  # noqa: E402
from fivebar_jax.plots import run_figures as plots  # noqa: E402
from fivebar_jax.control import trajectories as tr  # noqa: E402
from fivebar_jax.sim.plants.analytic import AnalyticPlant  # noqa: E402
from fivebar_jax.io.summary_json import write_summary  # noqa: E402
from fivebar_jax.sim.rollout import rollout  # noqa: E402

PAPER_VALUES = {"max_joint_error_rad": 0.014, "max_velocity_error_rad_s": 0.008,
                "max_abs_torque_Nm": 0.4}
CONDITIONS = {
    "robot": "paper Tables 1-2, no friction, no armature (plant = controller model)",
    "trajectory": "circle d = 100 mm, centre (77.5, 350) mm, CCW, period 8 s, from its lowest "
                  "point, 8 s",
    "start": "robot at rest on the first point, reference at full speed from t = 0",
    "controller": "CTC eq. 58, Kp = 20 I, Kv = 10 I, Ki = 0, 1 kHz ZOH, no quantisation",
    "plant_integration": "RK4, 4 substeps per tick (0.25 ms)",
}


def reproduce(out_dir: str, period: float = 8.0, duration: float = 8.0) -> dict:
    p = fb.FiveBarParams.paper()
    traj = tr.circle(p, tr.ticks(duration), period=period, ramp=0.0)
    tr.check_trajectory(p, traj)
    cfg = ctl.ControllerConfig(quantize=False)
    trace, summary = jax.jit(lambda g: rollout(AnalyticPlant(p, "rk4", 4), p, g,
                                               traj.reference, cfg))(
        ctl.Gains.paper_simulation())
    xy = fb.forward_kinematics(p, trace.theta)
    t = np.asarray(traj.t)
    err = np.asarray(traj.theta - trace.theta)
    verr = np.asarray(traj.omega - trace.omega)
    os.makedirs(out_dir, exist_ok=True)
    figures = [
        plots.plot_path(os.path.join(out_dir, "fig7_path.png"), traj.xy, xy,
                        "Fig. 7: reference and simulated paths"),
        plots.plot_joint_series(os.path.join(out_dir, "fig8_joint_errors.png"), t, err,
                                "error [rad]", "Fig. 8: actuated joint errors"),
        plots.plot_joint_series(os.path.join(out_dir, "fig9_velocity_errors.png"), t, verr,
                                "error [rad/s]", "Fig. 9: joint velocity errors"),
        plots.plot_torques(os.path.join(out_dir, "fig10_torques.png"), t, trace.tau_applied,
                           title="Fig. 10: motor torques (at the joints)"),
    ]
    after = t >= 1.0  # once the start transient has decayed (time constant ~0.36 s)
    ours = {
        "max_joint_error_rad": float(np.abs(err).max()),
        "max_velocity_error_rad_s": float(np.abs(verr).max()),
        "max_abs_torque_Nm": float(jnp.max(summary.max_tau)),
    }
    result = {
        "conditions": CONDITIONS,
        "table": {k: {"ours": v, "paper": PAPER_VALUES[k], "ratio": v / PAPER_VALUES[k]}
                  for k, v in ours.items()},
        "per_joint": {
            "max_joint_error_rad": np.abs(err).max(0),
            "max_velocity_error_rad_s": np.abs(verr).max(0),
            "max_velocity_error_after_1s_rad_s": np.abs(verr[after]).max(0),
            "max_abs_torque_Nm": np.asarray(summary.max_tau),
            "torque_range_Nm": [np.asarray(trace.tau_applied).min(0),
                                np.asarray(trace.tau_applied).max(0)],
        },
        "note": "The paper's 0.008 rad/s velocity error is smaller than the start step of the "
                "reference velocity here (~0.2 rad/s); after 1 s our velocity error is listed "
                "separately. The paper does not state its start condition.",
        "figures": figures,
    }
    write_summary(os.path.join(out_dir, "paper_reproduction.json"), result)
    return result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--out", default="runs/paper")
    args = ap.parse_args()
    res = reproduce(args.out)
    for k, row in res["table"].items():
        print(f"{k:28s} ours {row['ours']:.4g}  paper {row['paper']:.4g}  "
              f"ratio {row['ratio']:.2f}")
    print(f"wrote {args.out}/")


if __name__ == "__main__":
    main()
