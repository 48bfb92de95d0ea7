"""``fivebar tune``: tune the CTC gains Kp, Kv, Ki on closed-loop rollouts.

    fivebar tune --params params.json --out gains.json [--model-params M] [--optimizer ...]

The plant in the loop has the params of --params (identified friction and armature); the
controller's model is --model-params (default: the same file). The controller runs exactly as
the runtime will (rate, encoder quantisation, velocity estimate, delay): those settings are
written to the gains JSON ("controller") for ``fivebar export``. Writes the gains JSON
("kp", "kv", "ki", the loss, the trajectory set, the stability margins), and in the plots
folder loss.png, tracking.png, error_by_period.png and summary.json. Under
``jax.distributed`` (several processes, scripts/launch.py) the --samples plants spread over
the processes, every process takes the same steps, and process 0 evaluates and writes.
"""

from __future__ import annotations

import os

from fivebar_jax.cli.controller_options import RUNTIME_DEFAULTS, add_controller_arguments
from fivebar_jax.cli.drive_safety_options import add_drive_safety_arguments, margin_drives
from fivebar_jax.cli.trajectory_options import FILE_HELP

DEFAULT_PERIODS = (3.0, 4.0, 5.0, 6.0)


def add_arguments(p):
    p.add_argument("--params", required=True,
                   help="params JSON of the plant (what `fivebar identify` writes); "
                        "'virtual' or 'paper' for the built-ins")
    p.add_argument("--model-params", help="params JSON of the controller's model "
                   "(default: --params; 'virtual' or 'paper' for the built-ins)")
    p.add_argument("--out", required=True, help="gains JSON to write")
    p.add_argument("--plots", help="folder for plots and summary.json "
                   "(default: OUT without .json, plus _tune)")
    p.add_argument("--optimizer", choices=("gauss-newton", "adam", "lbfgs"),
                   default="gauss-newton", help="optimiser (default %(default)s)")
    p.add_argument("--steps", type=int, default=15,
                   help="iterations (gauss-newton: Jacobians) (default %(default)s)")
    p.add_argument("--lr", type=float, default=0.2, help="Adam learning rate")
    p.add_argument("--periods", type=float, nargs="+", default=list(DEFAULT_PERIODS),
                   help="circle periods of the training set [s] (without --trajectory)")
    p.add_argument("--trajectory", nargs="+", metavar="FILE",
                   help="training set of trajectory files instead of the circles: "
                        + FILE_HELP)
    p.add_argument("--holdout-trajectory", nargs="+", default=[], metavar="FILE",
                   help="trajectory files only evaluated (before/after), not tuned on")
    p.add_argument("--duration", type=float, default=None,
                   help="horizon of each training rollout [s] (default 3 for circles, the "
                        "whole file for --trajectory)")
    p.add_argument("--eval-duration", type=float, default=7.0,
                   help="horizon of the before/after evaluation on circles [s] (default "
                        "%(default)s; trajectory files are evaluated whole)")
    p.add_argument("--ramp", type=float, default=1.0, help="circle speed ramp-up [s]")
    p.add_argument("--diameter", type=float, default=0.100, help="circle diameter [m]")
    p.add_argument("--center", type=float, nargs=2, default=(0.0775, 0.350),
                   metavar=("X", "Y"), help="circle centre [m]")
    add_controller_arguments(p, RUNTIME_DEFAULTS)
    add_drive_safety_arguments(p)
    p.add_argument("--init", help="gains JSON to start from (default: the paper's hardware "
                   "gains Kp=100, Kv=500, Ki=10)")
    for name in ("kp", "kv", "ki"):
        p.add_argument(f"--{name}-bounds", type=float, nargs=2, metavar=("LOW", "HIGH"),
                       help=f"bounds on {name}")
    p.add_argument("--max-routh-ratio", type=float, default=None,
                   help="largest ki / (kv kp) (shifted by the decay margin), in (0, 1)")
    p.add_argument("--min-decay-rate", type=float, default=None,
                   help="slowest allowed discrete mode [1/s] (default 0.01)")
    p.add_argument("--w-tracking", type=float, default=1.0,
                   help="weight of the tracking error [per encoder count^2] "
                        "(default %(default)s)")
    p.add_argument("--w-effort", type=float, default=0.1,
                   help="weight of (torque / limit)^2 (default %(default)s)")
    p.add_argument("--w-saturation", type=float, default=100.0,
                   help="weight of the torque beyond the limit (default %(default)s)")
    p.add_argument("--w-integrator", type=float, default=0.01,
                   help="weight of (integral state / its limit)^2 (default %(default)s)")
    p.add_argument("--w-chatter", type=float, default=10.0,
                   help="weight of (tick-to-tick torque change / limit)^2, the chatter "
                        "(default %(default)s)")
    p.add_argument("--w-margin", type=float, default=1000.0,
                   help="weight of the penalty on gain and phase margins below their minimum "
                        "(default %(default)s)")
    p.add_argument("--error", choices=("joint", "end_effector"), default="joint",
                   help="tracking error of the joints or the end effector's path "
                        "(default %(default)s)")
    p.add_argument("--samples", type=int, default=0,
                   help="robust tuning: plants sampled around --params in the rollouts "
                        "(0: the nominal plant only; the margins use --margin-samples)")
    p.add_argument("--uncertainty", help="JSON of montecarlo.Uncertainty fields for --samples")
    p.add_argument("--risk", choices=("mean", "cvar", "worst"), default="mean",
                   help="robust cost over the sampled plants: mean, CVaR or the worst "
                        "(default %(default)s)")
    p.add_argument("--cvar-alpha", type=float, default=0.8,
                   help="CVaR level: the mean of the worst (1 - alpha) of the plants "
                        "(default %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the sampled plants (default %(default)s)")
    p.add_argument("--integrator", choices=("rk4", "euler"), default="rk4",
                   help="plant integrator (default %(default)s)")
    p.add_argument("--substeps", type=int, default=1, help="plant substeps per tick")


def plots_dir(args) -> str:
    return args.plots or (os.path.splitext(args.out)[0] + "_tune")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main);
    none in a process other than 0 of a distributed job (process 0 writes them)."""
    from fivebar_jax.studies import distributed

    return [args.out, plots_dir(args)] if distributed.is_main_process() else []


def gain_bounds(args):
    from fivebar_jax.control.stability import GainBounds

    kw = {k: tuple(getattr(args, f"{k}_bounds")) for k in ("kp", "kv", "ki")
          if getattr(args, f"{k}_bounds") is not None}
    if args.max_routh_ratio is not None:
        kw["max_routh_ratio"] = args.max_routh_ratio
    return GainBounds(**kw)


def _references(args, model_p, config):
    """(training batch, evaluation batches (list, one per reference), labels, the
    "trajectories" record of the gains JSON)."""
    from fivebar_jax.studies import tuning as tu

    if not args.trajectory:
        if args.holdout_trajectory:
            raise ValueError("--holdout-trajectory needs --trajectory (the training files)")
        duration = 3.0 if args.duration is None else args.duration
        circle_kw = {"center": tuple(args.center), "diameter": args.diameter,
                     "ramp": args.ramp}
        train = tu.paper_circles(model_p, args.periods, duration, config.rate_hz, **circle_kw)
        evaluation = [tu.paper_circles(model_p, [T], args.eval_duration, config.rate_hz,
                                       **circle_kw) for T in args.periods]
        labels = [f"circle {T:g} s" for T in args.periods]
        record = {"kind": "circle", "periods_s": list(args.periods), "duration_s": duration,
                  "ramp_s": args.ramp, "diameter_m": args.diameter,
                  "center_m": list(args.center), "rate_hz": config.rate_hz}
        return train, evaluation, labels, record
    from fivebar_jax.cli.trajectory_options import load_files
    from fivebar_jax.io.trajectory_csv import stack_references

    train_trajs, train_info = load_files(args.trajectory, model_p, config.rate_hz,
                                         args.duration)
    whole = (load_files(args.trajectory, model_p, config.rate_hz)[0] if args.duration
             else train_trajs)
    hold_trajs, hold_info = load_files(args.holdout_trajectory, model_p, config.rate_hz)
    evaluation = [tuple(x[None] for x in tr.reference) for tr in whole + hold_trajs]
    labels = ([os.path.basename(f) for f in args.trajectory]
              + [os.path.basename(f) + " (held out)" for f in args.holdout_trajectory])
    record = {"kind": "files", "files": train_info, "holdout": hold_info,
              "duration_s": args.duration, "rate_hz": config.rate_hz}
    return stack_references(train_trajs), evaluation, labels, record


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from fivebar_jax.control import stability as st
    from fivebar_jax.plots import tuning as figs
    from fivebar_jax.studies import tuning as tu
    from fivebar_jax.io.atomic import write_json_atomic
    from fivebar_jax.cli.controller_options import runtime_controller
    from fivebar_jax.control.ctc import Gains, quantization_rms
    from fivebar_jax.io.gains_json import format_gains, read_gains_json
    from fivebar_jax.io.gains_json import file_bytes, file_sha256, params_source_record
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.uncertainty_json import read_uncertainty
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.summary_json import to_jsonable, write_summary
    from fivebar_jax.studies import distributed

    for name in ("duration", "eval_duration", "diameter"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0")
    if not all(T > 0 for T in args.periods):
        raise ValueError("--periods must all be > 0")
    if args.steps < 0 or args.samples < 0:
        raise ValueError("--steps and --samples must be >= 0")
    plant_p = resolve_params(args.params, None)
    model_p = resolve_params(args.model_params, plant_p)
    config = runtime_controller(args)
    bounds = gain_bounds(args)
    min_decay = st.DEFAULT_MIN_DECAY_RATE if args.min_decay_rate is None else args.min_decay_rate
    init = Gains.paper_hardware() if args.init is None else read_gains_json(args.init)[0]
    weights = tu.LossWeights(tracking=args.w_tracking, effort=args.w_effort,
                             saturation=args.w_saturation, integrator=args.w_integrator,
                             chatter=args.w_chatter, margin=args.w_margin, error=args.error)
    optimizer = args.optimizer
    if args.risk != "mean" and optimizer == "gauss-newton":
        raise ValueError(f"--risk {args.risk} needs --optimizer adam or lbfgs (Gauss-Newton "
                         "minimises a mean of squares)")
    train, evaluation, labels, trajectories = _references(args, model_p, config)
    train = tu.encoder_phases(train, model_p.actuators.encoder_resolution, args.encoder_phases)
    uncertainty, drives = margin_drives(args, plant_p, model_p, train, config,
                                        read_uncertainty(args.uncertainty), args.seed)

    gains, report = tu.tune_gains(
        plant_p, model_p, train, config=config, weights=weights, bounds=bounds, init=init,
        steps=args.steps, optimizer=optimizer, learning_rate=args.lr,
        uncertainty=uncertainty, n_samples=args.samples, risk=args.risk,
        cvar_alpha=args.cvar_alpha, seed=args.seed, min_decay_rate=min_decay,
        integrator=args.integrator, substeps=args.substeps, margin_drives=drives,
        min_gain_margin=args.min_gain_margin, min_phase_margin_deg=args.min_phase_margin,
        allow_saturation=args.allow_saturation)
    if not distributed.is_main_process():  # one job of several processes: process 0 writes
        return 0

    # before / after on each whole reference (nominal plant), one call per reference
    def evaluate(g):
        runs = [tu.evaluate_gains(plant_p, model_p, g, ref, config, args.integrator,
                                  args.substeps) for ref in evaluation]
        return {k: np.concatenate([r[k] for r in runs]) if k != "error" else
                [r[k][0] for r in runs] for k in runs[0]}

    def rms_of(r, key):  # both joints
        return np.sqrt(np.mean(r[key] ** 2, axis=1))

    def rms(r):
        return rms_of(r, "rms_error")

    before, after = evaluate(init), evaluate(gains)
    floor = quantization_rms(model_p)

    out_dir = plots_dir(args)
    os.makedirs(out_dir, exist_ok=True)
    ts = [np.arange(len(e)) / config.rate_hz for e in before["error"]]
    figures = [
        figs.plot_loss(os.path.join(out_dir, "loss.png"), report["history"],
                       f"fivebar tune ({optimizer})"),
        figs.plot_tracking(os.path.join(out_dir, "tracking.png"), ts, before["error"],
                           after["error"], labels, floor),
        figs.plot_error_by_period(os.path.join(out_dir, "error_by_period.png"), labels,
                                  rms(before), rms(after), floor,
                                  "reference" if args.trajectory else "circle period"),
    ]
    evaluation_summary = {
        "duration_s": [len(e) / config.rate_hz for e in before["error"]],
        "references": labels,
        "rms_error_rad": {"initial": rms(before), "tuned": rms(after)},
        "improvement": rms(before) / rms(after),
        "max_error_rad": {"initial": before["max_error"].max(1),
                          "tuned": after["max_error"].max(1)},
        "max_abs_torque_Nm": {"initial": before["max_tau_cmd"].max(1),
                              "tuned": after["max_tau_cmd"].max(1)},
        "saturated_ticks": {"initial": before["saturated_ticks"].max(1),
                            "tuned": after["saturated_ticks"].max(1)},
        "saturated_fraction": {"initial": before["saturated_fraction"].max(1),
                               "tuned": after["saturated_fraction"].max(1)},
        "rms_error_motor_rad": {"initial": rms_of(before, "rms_error_encoder"),
                                "tuned": rms_of(after, "rms_error_encoder")},
        "chatter_rms_dtau_Nm": {"initial": rms_of(before, "chatter"),
                                "tuned": rms_of(after, "chatter")},
        "margins": {"tuned": report["margins"]},
        "quantisation_floor_rad": floor,
        "tuned_over_floor": rms(after) / floor,
    }
    doc = {
        **gains.to_dict(),
        "loss": report["loss"], "initial_loss": report["initial_loss"],
        "trajectories": trajectories,
        "stability": report["stability"],
        "controller": report["controller"],
        "weights": report["weights"], "bounds": report["bounds"],
        "optimizer": optimizer, "steps": args.steps,
        "robust": {"samples": args.samples, "risk": args.risk, "cvar_alpha": args.cvar_alpha,
                   "seed": args.seed, "drive": args.drive,
                   "margin_samples": args.margin_samples,
                   "uncertainty": uncertainty.to_dict()},
        "constraints_met": report["constraints_met"],
        "margins": report["margins"],
        "active_bounds": report["active_bounds"],
        "initial_gains": report["initial_gains"],
        "evaluation": evaluation_summary,
        "source": {"params": args.params,
                   "params_sha256": file_sha256(args.params),
                   **params_source_record(args.model_params or args.params, model_p,
                                          file_bytes(args.model_params or args.params))},
    }
    write_json_atomic(args.out, to_jsonable(doc))
    summary = {k: v for k, v in report.items() if k != "history"}
    summary.update(gains=gains.to_dict(), gains_file=args.out, figures=figures,
                   evaluation=evaluation_summary, loss_history=[h["loss"] for h in
                                                                report["history"]])
    write_summary(os.path.join(out_dir, "summary.json"), summary)
    g = gains.to_dict()
    print(f"tuned ({optimizer}, {report['gradient_evaluations']} gradient / "
          f"{report['forward_evaluations']} forward evaluations, {report['wall_s']:.1f} s): "
          f"loss {report['initial_loss']:.4g} -> {report['loss']:.4g}")
    print(f"  {format_gains(g)}")
    m = report["margins"]
    print(f"  worst over {m['plants']} plants' loops: gain margin {_fmt(m['gain_margin'])}, "
          f"phase margin {_fmt(m['phase_margin_deg'])} deg, delay margin "
          f"{_fmt([1e3 * x for x in m['delay_margin_s']])} ms")
    if report["active_bounds"]:
        print(f"  warning: gains on a bound of the search box: "
              f"{', '.join(report['active_bounds'])} (widen --kp/--kv/--ki-bounds)")
    if not report["constraints_met"]:
        print("  warning: no iterate met the constraints (margins, no saturation); these are "
              "the best stable gains: do not load them before checking the margins")
    for label, b, a in zip(labels, rms(before), rms(after)):
        print(f"  {label}: RMS joint error {b:.3g} -> {a:.3g} rad ({b / a:.1f}x)")
    print(f"  wrote {final_path(args.out)} and {final_path(out_dir)}/")
    return 0


def _fmt(values) -> str:
    """A list of numbers for people: [4.666e+04, 3.815e+04]."""
    from fivebar_jax.io.gains_json import format_number

    return "[" + ", ".join(format_number(v, 4) for v in values) + "]"

