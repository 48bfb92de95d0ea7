"""``fivebar simulate``: one closed-loop CTC run on the analytic plant.

With no arguments: the paper's simulation (circle of diameter 100 mm centred at
(77.5, 350) mm, Kp = 20 I, Kv = 10 I, no friction, robot at rest on the circle's first point
while the reference starts at full speed). Writes OUT/log.csv (+ log.json sidecar), OUT/*.png
and OUT/summary.json.
"""

from __future__ import annotations

import os

from fivebar_jax.cli.controller_options import add_controller_arguments, controller_config
from fivebar_jax.cli.trajectory_options import FILE_HELP

BUILTIN_TRAJECTORIES = ("circle", "line", "p2p")


def add_arguments(p):
    p.add_argument("--out", default="runs/simulate", help="output folder (default %(default)s)")
    p.add_argument("--trajectory", default="circle", metavar="circle|line|p2p|FILE",
                   help="the paper's circle (default), a straight line or a point-to-point "
                        "move between --start and --end, or a " + FILE_HELP)
    p.add_argument("--period", type=float, default=8.0, help="circle period [s]")
    p.add_argument("--diameter", type=float, default=0.100, help="circle diameter [m]")
    p.add_argument("--center", type=float, nargs=2, default=(0.0775, 0.350), metavar=("X", "Y"),
                   help="circle centre [m]")
    p.add_argument("--ramp", type=float, default=0.0,
                   help="circle speed ramp-up [s]; 0 = reference at full speed from t = 0")
    p.add_argument("--start", type=float, nargs=2, default=(0.03, 0.33), metavar=("X", "Y"),
                   help="line/p2p start point [m]")
    p.add_argument("--end", type=float, nargs=2, default=(0.12, 0.37), metavar=("X", "Y"),
                   help="line/p2p end point [m]")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] (default 8, or the trajectory file's length)")
    p.add_argument("--gains", help="gains JSON (kp, kv, ki); default the paper's Kp=20, Kv=10")
    p.add_argument("--kp", type=float, nargs=2, metavar=("K2", "K5"),
                   help="proportional gains [1/s^2] (override --gains)")
    p.add_argument("--kv", type=float, nargs=2, metavar=("K2", "K5"),
                   help="velocity gains [1/s] (override --gains)")
    p.add_argument("--ki", type=float, nargs=2, metavar=("K2", "K5"),
                   help="integral gains [1/s^3] (override --gains)")
    p.add_argument("--plant-params", help="params JSON of the simulated robot "
                   "(default: the paper's; 'virtual' for the built-in virtual robot)")
    p.add_argument("--model-params", help="params JSON of the controller's model "
                   "(default: the plant's; 'paper' or 'virtual' for the built-ins)")
    p.add_argument("--integrator", choices=("rk4", "euler"), default="rk4",
                   help="plant integrator (default %(default)s)")
    p.add_argument("--substeps", type=int, default=4,
                   help="plant substeps per control tick (default %(default)s)")
    add_controller_arguments(p, "1 kHz, exact angles (no quantisation, as in the paper's "
                                "simulation), raw differenced velocity, no delay, saturation on")



def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    return [args.out]


def resolve_gains(args):
    import dataclasses

    import jax.numpy as jnp

    from fivebar_jax.io.gains_json import read_gains_json
    from fivebar_jax.control.ctc import Gains, validate_gains

    gains = read_gains_json(args.gains)[0] if args.gains else Gains.paper_simulation()
    for name in ("kp", "kv", "ki"):
        v = getattr(args, name)
        if v is not None:
            gains = dataclasses.replace(gains, **{name: jnp.asarray(v, dtype=float)})
    return validate_gains(gains)


def make_trajectory(p, args, t):
    from fivebar_jax.control import trajectories as tr

    if args.trajectory not in BUILTIN_TRAJECTORIES:
        from fivebar_jax.cli.trajectory_options import load_files

        rate = 1.0 / float(t[1] - t[0])
        return load_files([args.trajectory], p, rate, duration=args.duration)[0][0]

    if args.trajectory == "circle":
        if not args.period > 0 or not args.diameter > 0:
            raise ValueError("--period and --diameter must be > 0")
        return tr.circle(p, t, center=tuple(args.center), diameter=args.diameter,
                         period=args.period, ramp=args.ramp)
    move = max(min(args.duration - 0.5, 2.0), 0.5)
    fn = tr.line if args.trajectory == "line" else tr.point_to_point
    return fn(p, t, tuple(args.start), tuple(args.end), duration=move, t0=0.25)


def run(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.model import kinematics as kin
    from fivebar_jax.plots import run_figures as plots
    from fivebar_jax.control.ctc import ControllerConfig
    from fivebar_jax.io.log_csv import write_log
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.model.params import FiveBarParams
    from fivebar_jax.io.params_json import params_to_dict, resolve_params
    from fivebar_jax.sim.plants.analytic import AnalyticPlant
    from fivebar_jax.io.summary_json import write_summary
    from fivebar_jax.sim.rollout import rollout
    from fivebar_jax.control.trajectories import check_trajectory, ticks

    plant_p = resolve_params(args.plant_params, FiveBarParams.paper())
    model_p = resolve_params(args.model_params, plant_p)
    gains = resolve_gains(args)
    if args.duration is None and args.trajectory in BUILTIN_TRAJECTORIES:
        args.duration = 8.0
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    if args.substeps < 1:
        raise ValueError(f"--substeps must be >= 1, got {args.substeps}")
    config = controller_config(args, ControllerConfig(quantize=False))
    t = ticks(args.duration or 1.0, config.rate_hz)
    traj = make_trajectory(model_p, args, t)
    t = traj.t
    duration = float(t.shape[0]) / config.rate_hz
    check_trajectory(model_p, traj)

    plant = AnalyticPlant(plant_p, args.integrator, args.substeps)
    run_fn = jax.jit(lambda g: rollout(plant, model_p, g, traj.reference, config))
    trace, summary = run_fn(gains)
    if bool(summary.failed):
        raise ValueError("the closed loop failed (diverged, NaN or reached a singularity); "
                         "check the gains and the trajectory")
    xy = kin.forward_kinematics(plant_p, trace.theta)

    os.makedirs(args.out, exist_ok=True)
    log_path = os.path.join(args.out, "log.csv")
    cols = {"t": t, "theta2": trace.theta_measured[:, 0], "theta5": trace.theta_measured[:, 1],
            "tau2": trace.tau_sat[:, 0], "tau5": trace.tau_sat[:, 1],
            "omega2": trace.omega_estimate[:, 0], "omega5": trace.omega_estimate[:, 1]}
    for k, name in enumerate(("theta", "omega", "alpha")):
        ref = traj.reference[k]
        cols[f"{name}2_ref"], cols[f"{name}5_ref"] = ref[:, 0], ref[:, 1]
    meta = {"source": "fivebar simulate", "rate_hz": config.rate_hz, "gains": gains.to_dict(),
            "units": "SI", "robot_id": "analytic-plant", "controller": config.to_dict(),
            "plant_params": params_to_dict(plant_p)}
    write_log(log_path, cols, meta)
    figures = plots.run_figures(args.out, traj, trace, xy, plant_p.actuators.torque_limit)
    err = np.asarray(traj.theta - trace.theta)
    result = {
        "trajectory": args.trajectory, "duration_s": duration, "rate_hz": config.rate_hz,
        "gains": gains.to_dict(),
        "max_joint_error_rad": np.abs(err).max(0),
        "rms_joint_error_rad": np.asarray(summary.rms_error),
        "max_velocity_error_rad_s": np.abs(np.asarray(traj.omega - trace.omega)).max(0),
        "max_abs_torque_Nm": np.asarray(summary.max_tau),
        "saturated_fraction": np.asarray(summary.saturated_ticks / summary.ticks),
        "max_path_error_m": float(jnp.max(jnp.linalg.norm(xy - traj.xy, axis=-1))),
        "log": log_path, "figures": figures,
    }
    write_summary(os.path.join(args.out, "summary.json"), result)
    print(f"simulated {duration:g} s at {config.rate_hz:g} Hz ({args.trajectory}); "
          f"max joint error {np.abs(err).max():.4g} rad, max |tau| "
          f"{float(jnp.max(summary.max_tau)):.3f} N m; wrote {final_path(args.out)}/")
    return 0
