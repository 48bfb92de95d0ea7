"""``fivebar sweep``: gains against trajectories, and tuning against its loss weights.

    fivebar sweep --params params.json [--gains G ...] [--out DIR]
                  [--periods ...] [--diameters ...] [--centers X Y ...]
                  [--effort-weights ...] [--inits ...] [--steps N]

1. Tuning sweep: ``tune_gains`` for every (initial gains, effort weight) pair on the circle
   training set (the first diameter and centre, the periods given).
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
    p.add_argument("--duration", type=float, default=2.0, help="training horizon [s]")
    p.add_argument("--eval-duration", type=float, default=7.0, help="evaluation horizon [s]")
    p.add_argument("--ramp", type=float, default=1.0, help="circle speed ramp-up [s]")
    add_controller_arguments(p, RUNTIME_DEFAULTS)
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


def pareto_front(x, y):
    """Indices of the points not dominated in (x, y) (both minimised), sorted by x."""
    import numpy as np

    order = np.argsort(x)
    front, best_y = [], np.inf
    for i in order:
        if y[i] < best_y:
            front.append(int(i))
            best_y = y[i]
    return np.asarray(front, dtype=int)


def plot_error_vs_speed(path, rows):
    from fivebar_jax.plots.figure import plt, save_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    names = sorted({r["gains"] for r in rows}, key=[r["gains"] for r in rows].index)
    for k, name in enumerate(names):
        groups = {}
        for r in rows:
            if r["gains"] == name and r["period_s"] is not None:
                groups.setdefault((r["diameter_m"], r["center_x_m"], r["center_y_m"]), []).append(r)
        for g, (key, rs) in enumerate(groups.items()):
            rs = sorted(rs, key=lambda r: r["speed_m_s"])
            ax.loglog([r["speed_m_s"] for r in rs], [r["rms_error_rad"] for r in rs],
                      "o-" if g == 0 else "s--", color=f"C{k % 10}", ms=3, lw=1,
                      label=f"{name}, d={key[0] * 1e3:g} mm, c=({key[1]:g}, {key[2]:g})")
    ax.set(xlabel="end-effector speed on the circle [m/s]", ylabel="RMS joint error [rad]",
           title="Tracking error vs speed")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6)
    return save_figure(fig, path)


def plot_pareto(path, tuned):
    import numpy as np

    from fivebar_jax.plots.figure import plt, save_figure

    x = np.array([t["rms_torque_Nm"] for t in tuned])
    y = np.array([t["rms_error_rad"] for t in tuned])
    front = pareto_front(x, y)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(x, y, c="0.5", s=18, label="tuned gain sets")
    ax.plot(x[front], y[front], "C0o-", label="Pareto front")
    for t, xi, yi in zip(tuned, x, y):
        ax.annotate(f"w={t['effort_weight']:g}", (xi, yi), fontsize=6,
                    textcoords="offset points", xytext=(3, 3))
    ax.set(xlabel="RMS torque [N m]", ylabel="RMS joint error [rad]", yscale="log",
           title="Tracking error vs effort (tuning sweep)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)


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


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import itertools

    import jax.numpy as jnp
    import numpy as np

    from fivebar_jax.studies import tuning as tu
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.gains_json import read_gains_json
    from fivebar_jax.cli.controller_options import runtime_controller
    from fivebar_jax.control.ctc import Gains
    from fivebar_jax.progress import progress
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
    # one problem for every tuning run (only the weights change): its kernels compile once
    base = tu.make_problem(plant_p, model_p, train, config, integrator=args.integrator)

    # 1. tuning sweep over initial gains x effort weights (one compile for all runs)
    gain_sets = [("paper-hardware", Gains.paper_hardware())]
    gain_sets += [(os.path.basename(g), read_gains_json(g)[0]) for g in args.gains]
    tuned = []
    inits = {spec: _init_gains(spec) for spec in args.inits}  # bad files fail before tuning
    runs = list(itertools.product(args.inits, args.effort_weights))
    for init_spec, w_eff in progress(runs, desc="sweep: tuning", unit="run"):
        init = inits[init_spec]
        problem = base.replace(weights=tu.LossWeights(effort=w_eff))
        gains, rep = tu.tune_gains(plant_p, model_p, problem=problem, init=init,
                                   steps=args.steps, optimizer=args.optimizer,
                                   show_progress=False)
        name = f"tuned[{os.path.basename(init_spec)}, w_effort={w_eff:g}]"
        gain_sets.append((name, gains))
        tuned.append({"name": name, "init": init_spec, "effort_weight": w_eff,
                      "loss": rep["loss"], "initial_loss": rep["initial_loss"],
                      **{k: v for k, v in gains.to_dict().items()},
                      "spectral_radius": max(rep["stability"]["spectral_radius"])})

    # 2. evaluation sweep: every gain set on every circle, one batched call per gain set
    circles = list(itertools.product(args.diameters, centers, args.periods))
    refs = [tu.paper_circles(model_p, [T], args.eval_duration, config.rate_hz, center=c,
                             diameter=d, ramp=args.ramp) for d, c, T in circles]
    refs = tuple(jnp.concatenate([r[k] for r in refs]) for k in range(3))
    rows = []
    for name, g in progress(gain_sets, desc="sweep: evaluating", unit="gain set"):
        ev = tu.evaluate_gains(plant_p, model_p, g, refs, config, args.integrator)
        for i, (d, c, T) in enumerate(circles):
            rows.append({"gains": name, "trajectory": "circle", "period_s": T,
                         "diameter_m": d, "center_x_m": c[0],
                         "center_y_m": c[1], "speed_m_s": float(np.pi * d / T),
                         "rms_error_rad": float(np.sqrt(np.mean(ev["rms_error"][i] ** 2))),
                         "max_error_rad": float(ev["max_error"][i].max()),
                         "rms_torque_Nm": float(np.sqrt(np.mean(ev["rms_tau"][i] ** 2))),
                         "max_torque_Nm": float(ev["max_tau_cmd"][i].max()),
                         "saturated_ticks": int(ev["saturated_ticks"][i].max()),
                         "failed": bool(ev["failed"][i]),
                         **{k: v[0] for k, v in g.to_dict().items()}})
        for label, traj in file_refs:
            ev = tu.evaluate_gains(plant_p, model_p, g, tuple(x[None] for x in traj.reference),
                                   config, args.integrator)
            speed = float(np.max(np.linalg.norm(np.asarray(traj.vxy), axis=-1)))
            rows.append({"gains": name, "period_s": None, "diameter_m": None,
                         "center_x_m": None, "center_y_m": None, "speed_m_s": speed,
                         "rms_error_rad": float(np.sqrt(np.mean(ev["rms_error"][0] ** 2))),
                         "max_error_rad": float(ev["max_error"][0].max()),
                         "rms_torque_Nm": float(np.sqrt(np.mean(ev["rms_tau"][0] ** 2))),
                         "max_torque_Nm": float(ev["max_tau_cmd"][0].max()),
                         "saturated_ticks": int(ev["saturated_ticks"][0].max()),
                         "failed": bool(ev["failed"][0]), "trajectory": label,
                         **{k: v[0] for k, v in g.to_dict().items()}})
    for t in tuned:  # the Pareto axes: averages over the evaluation circles
        mine = [r for r in rows if r["gains"] == t["name"]]
        t["rms_error_rad"] = float(np.sqrt(np.mean([r["rms_error_rad"] ** 2 for r in mine])))
        t["rms_torque_Nm"] = float(np.sqrt(np.mean([r["rms_torque_Nm"] ** 2 for r in mine])))

    os.makedirs(args.out, exist_ok=True)
    files = [_write_csv(os.path.join(args.out, "sweep.csv"), rows),
             plot_error_vs_speed(os.path.join(args.out, "error_vs_speed.png"), rows)]
    if tuned:
        files.append(_write_csv(os.path.join(args.out, "tuning.csv"), [
            {k: (v if not isinstance(v, list) else " ".join(f"{x:.6g}" for x in v))
             for k, v in t.items()} for t in tuned]))
        files.append(plot_pareto(os.path.join(args.out, "pareto.png"), tuned))
        front = pareto_front(np.array([t["rms_torque_Nm"] for t in tuned]),
                             np.array([t["rms_error_rad"] for t in tuned]))
    else:
        front = []
    write_summary(os.path.join(args.out, "summary.json"), {
        "rows": rows, "tuned": tuned, "pareto_front": [tuned[i]["name"] for i in front],
        "files": files, "controller": config.to_dict()})
    width = max(len(n) for n, _ in gain_sets)
    print(f"{'gains':<{width}}  " + "  ".join(f"T={T:g}s" for T in args.periods))
    for name, _ in gain_sets:
        mine = [r for r in rows if r["gains"] == name and r["diameter_m"] == args.diameters[0]
                and (r["center_x_m"], r["center_y_m"]) == centers[0]]
        print(f"{name:<{width}}  " + "  ".join(f"{r['rms_error_rad']:.2e}" for r in mine))
    print(f"(RMS joint error [rad], d = {args.diameters[0] * 1e3:g} mm, centre {centers[0]}); "
          f"wrote {args.out}/")
    return 0
