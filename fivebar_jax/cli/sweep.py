"""``fivebar sweep``: gains against trajectories, and tuning against its loss weights.

    fivebar sweep --params params.json [--gains G ...] [--out DIR]
                  [--periods ...] [--diameters ...] [--centers X Y ...]
                  [--effort-weights ...] [--inits ...] [--steps N]

1. Tuning sweep: ``tune_gains`` for every (initial gains, effort weight) pair on the circle
   training set (the first diameter and centre, the periods given), on the problem
   ``fivebar tune`` solves: the cost over --encoder-phases phases of the encoder grid, the
   margins kept on the drives of --drive (``drive_safety_options``), no saturated tick.
2. Evaluation sweep: every gain set (the given --gains, the paper's hardware gains, each tuned
   set) on every circle of periods x diameters x centres, all circles of one gain set in one
   batched call.
Writes OUT/sweep.csv (one row per gain set x circle), OUT/tuning.csv, OUT/summary.json,
OUT/error_vs_speed.png and OUT/pareto.png (RMS tracking error vs RMS torque of the tuned sets,
the non-dominated ones joined).
"""

from __future__ import annotations

import os

from fivebar_jax.cli.controller_options import RUNTIME_DEFAULTS, add_controller_arguments
from fivebar_jax.cli.drive_safety_options import add_drive_safety_arguments, margin_drives
from fivebar_jax.cli.trajectory_options import FILE_HELP

BUILTIN_INITS = ("paper-hardware", "paper-simulation")


def add_arguments(p):
    p.add_argument("--params", required=True,
                   help="plant params JSON; 'virtual' or 'paper' for the built-ins")
    p.add_argument("--model-params", help="controller model params (default: --params)")
    p.add_argument("--out", default="runs/sweep", help="output folder (default %(default)s)")
    p.add_argument("--gains", nargs="*", default=[], help="gains JSON files to evaluate too")
    p.add_argument("--periods", type=float, nargs="+", default=[2.0, 3.0, 4.0, 6.0, 8.0],
                   help="circle periods [s] (speed sweep)")
    p.add_argument("--diameters", type=float, nargs="+", default=[0.100],
                   help="circle diameters [m]")
    p.add_argument("--centers", type=float, nargs="+", default=[0.0775, 0.350],
                   help="circle centres, as X Y pairs [m]")
    p.add_argument("--effort-weights", type=float, nargs="+", default=[0.0, 0.1, 1.0, 10.0],
                   help="effort weights of the tuning sweep (tracking weight 1)")
    p.add_argument("--inits", nargs="+", default=["paper-hardware"],
                   help="initial gains of the tuning sweep: paper-hardware, "
                        "paper-simulation or gains JSON files")
    p.add_argument("--train-periods", type=float, nargs="+", default=[3.0, 6.0],
                   help="circle periods of the tuning sweep's training set [s]")
    p.add_argument("--trajectory", nargs="+", default=[], metavar="FILE",
                   help="trajectory files: the tuning sweep's training set (instead of the "
                        "circles) and rows of the evaluation sweep; each a " + FILE_HELP)
    p.add_argument("--steps", type=int, default=8,
                   help="tuning iterations per run (default %(default)s)")
    p.add_argument("--optimizer", choices=("gauss-newton", "adam", "lbfgs"),
                   default="gauss-newton", help="tuning optimiser (default %(default)s)")
    p.add_argument("--duration", type=float, default=2.0,
                   help="training horizon of the circles [s] (trajectory files train whole)")
    p.add_argument("--eval-duration", type=float, default=7.0, help="evaluation horizon [s]")
    p.add_argument("--ramp", type=float, default=1.0, help="circle speed ramp-up [s]")
    add_controller_arguments(p, RUNTIME_DEFAULTS)
    add_drive_safety_arguments(p)
    p.add_argument("--integrator", choices=("rk4", "euler"), default="rk4",
                   help="plant integrator (default %(default)s)")


def _init_gains(spec):
    from fivebar_jax.io.gains_json import read_gains_json
    from fivebar_jax.control.ctc import Gains

    if spec == "paper-hardware":
        return Gains.paper_hardware()
    if spec == "paper-simulation":
        return Gains(kp=Gains.paper_simulation().kp, kv=Gains.paper_simulation().kv,
                     ki=Gains.paper_simulation().kp * 0.1)  # the tuner's region has ki > 0
    return read_gains_json(spec)[0]


def _write_csv(path, rows):
    import csv
    import io

    from fivebar_jax.io.atomic import write_text_atomic

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())
    return str(path)


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    return [args.out]


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.studies import tuning as tu
    from fivebar_jax.studies.sweep import run_sweep
    from fivebar_jax.plots.sweep import plot_error_vs_speed, plot_pareto
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.gains_json import read_gains_json
    from fivebar_jax.cli.controller_options import runtime_controller
    from fivebar_jax.control.ctc import Gains
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.summary_json import write_summary

    if len(args.centers) % 2:
        raise ValueError("--centers takes X Y pairs")
    for name in ("periods", "diameters", "train_periods"):
        if not all(v > 0 for v in getattr(args, name)):
            raise ValueError(f"--{name.replace('_', '-')} must all be > 0")
    if not all(w >= 0 for w in args.effort_weights):
        raise ValueError("--effort-weights must be >= 0")
    if args.steps < 0:
        raise ValueError("--steps must be >= 0")
    plant_p = resolve_params(args.params, None)
    model_p = resolve_params(args.model_params, plant_p)
    config = runtime_controller(args)
    centers = [tuple(args.centers[i:i + 2]) for i in range(0, len(args.centers), 2)]
    circle0 = {"center": centers[0], "diameter": args.diameters[0], "ramp": args.ramp}
    train = tu.paper_circles(model_p, args.train_periods, args.duration, config.rate_hz,
                             **circle0)
    file_refs = []
    if args.trajectory:
        from fivebar_jax.cli.trajectory_options import load_files
        from fivebar_jax.io.trajectory_csv import stack_references

        trajs, infos = load_files(args.trajectory, model_p, config.rate_hz)
        train = stack_references(trajs)
        file_refs = [(os.path.basename(i["path"]), t) for i, t in zip(infos, trajs)]
    train = tu.encoder_phases(train, model_p.actuators.encoder_resolution, args.encoder_phases)
    _, drives = margin_drives(args, plant_p, model_p, train, config)
    gain_sets = [("paper-hardware", Gains.paper_hardware())]
    gain_sets += [(os.path.basename(g), read_gains_json(g)[0]) for g in args.gains]
    inits = [(spec, _init_gains(spec)) for spec in args.inits]  # bad files fail before tuning
    result = run_sweep(plant_p, model_p, train, config, gain_sets, inits, args.effort_weights,
                       args.diameters, centers, args.periods, args.eval_duration, args.ramp,
                       file_refs, args.steps, args.optimizer, args.integrator,
                       margin_drives=drives, min_gain_margin=args.min_gain_margin,
                       min_phase_margin_deg=args.min_phase_margin,
                       allow_saturation=args.allow_saturation)
    rows, tuned, gain_sets = result["rows"], result["tuned"], result["gain_sets"]

    os.makedirs(args.out, exist_ok=True)
    files = [_write_csv(os.path.join(args.out, "sweep.csv"), rows),
             plot_error_vs_speed(os.path.join(args.out, "error_vs_speed.png"), rows)]
    front = result["pareto_front"]
    if tuned:
        files.append(_write_csv(os.path.join(args.out, "tuning.csv"), [
            {k: (v if not isinstance(v, list) else " ".join(f"{x:.6g}" for x in v))
             for k, v in t.items()} for t in tuned]))
        files.append(plot_pareto(os.path.join(args.out, "pareto.png"), tuned, front))
    write_summary(os.path.join(args.out, "summary.json"), {
        "rows": rows, "tuned": tuned, "pareto_front": [tuned[i]["name"] for i in front],
        "files": files, "controller": config.to_dict(),
        "tuning": {"encoder_phases": args.encoder_phases, "drive": args.drive,
                   "margin_plants": len(drives), "min_gain_margin": args.min_gain_margin,
                   "min_phase_margin_deg": args.min_phase_margin,
                   "allow_saturation": args.allow_saturation}})
    width = max(len(n) for n, _ in gain_sets)
    print(f"{'gains':<{width}}  " + "  ".join(f"T={T:g}s" for T in args.periods))
    for name, _ in gain_sets:
        mine = [r for r in rows if r["gains"] == name and r["diameter_m"] == args.diameters[0]
                and (r["center_x_m"], r["center_y_m"]) == centers[0]]
        print(f"{name:<{width}}  " + "  ".join(f"{r['rms_error_rad']:.2e}" for r in mine))
    print(f"(RMS joint error [rad], d = {args.diameters[0] * 1e3:g} mm, centre {centers[0]})")
    for t in tuned:
        if not t["constraints_met"]:
            print(f"warning: {t['name']}: no iterate met the constraints (margins on "
                  f"{len(drives)} plants' loops, no saturation); do not load these gains "
                  "before checking the margins")
    print(f"wrote {final_path(args.out)}/")
    return 0
