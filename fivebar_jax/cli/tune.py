"""``fivebar tune``: tune the CTC gains Kp, Kv, Ki on closed-loop rollouts.

    fivebar tune --params params.json --out gains.json [--model-params M] [--optimizer ...]

The plant in the loop has the params of --params (identified friction and armature); the
controller's model is --model-params (default: the same file). The controller runs exactly as
the runtime will (rate, encoder quantisation, velocity estimate, delay): those settings are
written to the gains JSON ("controller") for ``fivebar export``. Writes the gains JSON
("kp", "kv", "ki", the loss, the trajectory set, the stability margins), and in the plots
folder loss.png, tracking.png, error_by_period.png and summary.json.
"""

from __future__ import annotations

import os

from fivebar_jax.cli.controller_options import RUNTIME_DEFAULTS, add_controller_arguments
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
    p.add_argument("--encoder-phases", type=int, default=4,
                   help="average the cost over this many sub-count offsets of the encoder "
                        "grid (smooths the cost's quantisation roughness; costs that many "
                        "times the rollouts; default %(default)s)")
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
    p.add_argument("--error", choices=("joint", "end_effector"), default="joint",
                   help="tracking error of the joints or the end effector's path "
                        "(default %(default)s)")
    p.add_argument("--samples", type=int, default=0,
                   help="robust tuning: plants sampled around --params (0: nominal only)")
    p.add_argument("--uncertainty", help="JSON of montecarlo.Uncertainty fields for --samples")
    p.add_argument("--risk", choices=("mean", "cvar"), default="mean",
                   help="robust cost over the sampled plants: mean or CVaR "
                        "(default %(default)s)")
    p.add_argument("--cvar-alpha", type=float, default=0.8,
                   help="CVaR level: the mean of the worst (1 - alpha) of the plants "
                        "(default %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the sampled plants (default %(default)s)")
    p.add_argument("--integrator", choices=("rk4", "euler"), default="rk4",
                   help="plant integrator (default %(default)s)")
    p.add_argument("--substeps", type=int, default=1, help="plant substeps per tick")






def gain_bounds(args):
    from fivebar_jax.control.stability import GainBounds

    kw = {k: tuple(getattr(args, f"{k}_bounds")) for k in ("kp", "kv", "ki")
          if getattr(args, f"{k}_bounds") is not None}
    if args.max_routh_ratio is not None:
        kw["max_routh_ratio"] = args.max_routh_ratio
    return GainBounds(**kw)



def plot_loss(path, history, title):
    import numpy as np

    from fivebar_jax.plots.figure import plt, save_figure

    loss = np.array([h["loss"] for h in history], dtype=float)
    # steps the optimiser tried outside the stable region carry a penalty, not a loss
    rejected = ~np.isfinite(loss) | ~np.array([h.get("stable", True) for h in history])
    loss[rejected] = np.nan
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(loss, ".", ms=3, color="0.6",
                label="evaluated" + (f" ({int(rejected.sum())} rejected steps not shown)"
                                     if rejected.any() else ""))
    ax.semilogy(np.fmin.accumulate(np.where(np.isnan(loss), np.inf, loss)), "C0",
                label="best so far")
    ax.set(xlabel="cost evaluation", ylabel="loss", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)


def plot_tracking(path, ts, errors_before, errors_after, titles, floor):
    """|theta_ref - theta| of each joint over time, initial vs tuned gains, one panel per
    reference; ts, errors_*: lists (one (T,) / (T, 2) array per reference)."""
    import numpy as np

    from fivebar_jax.plots.figure import plt, save_figure

    n = len(titles)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        for j, ls in enumerate(("-", "--")):
            ax.semilogy(ts[i], np.abs(errors_before[i][:, j]) + 1e-9, ls, color="C3", lw=0.6,
                        label=f"initial, joint {(2, 5)[j]}")
            ax.semilogy(ts[i], np.abs(errors_after[i][:, j]) + 1e-9, ls, color="C0", lw=0.6,
                        label=f"tuned, joint {(2, 5)[j]}")
        ax.axhline(floor, color="k", ls=":", lw=0.8, label="quantisation RMS")
        ax.set(ylabel="|error| [rad]", title=titles[i])
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_error_by_period(path, labels, rms_before, rms_after, floor, xlabel="circle period"):
    import numpy as np

    from fivebar_jax.plots.figure import plt, save_figure

    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(x - 0.2, rms_before, 0.4, color="C3", label="initial gains")
    ax.bar(x + 0.2, rms_after, 0.4, color="C0", label="tuned gains")
    ax.axhline(floor, color="k", ls=":", label="quantisation RMS q / sqrt(12)")
    ax.set_yscale("log")
    ax.set_xticks(x, labels, rotation=20 if len(labels) > 4 else 0, fontsize=7)
    ax.set(xlabel=xlabel, ylabel="RMS joint error [rad]",
           title="Tracking before and after tuning")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)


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
    from fivebar_jax.studies import tuning as tu
    from fivebar_jax.io.atomic import write_json_atomic
    from fivebar_jax.cli.controller_options import runtime_controller
    from fivebar_jax.control.ctc import Gains, quantization_rms
    from fivebar_jax.io.gains_json import format_gains, read_gains_json
    from fivebar_jax.io.gains_json import file_bytes, file_sha256, params_source_record
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.uncertainty_json import read_uncertainty
    from fivebar_jax.io.summary_json import to_jsonable, write_summary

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
                             error=args.error)
    optimizer = args.optimizer
    if args.risk == "cvar" and optimizer == "gauss-newton":
        raise ValueError("--risk cvar needs --optimizer adam or lbfgs (Gauss-Newton minimises "
                         "a mean of squares)")
    train, evaluation, labels, trajectories = _references(args, model_p, config)
    train = tu.encoder_phases(train, model_p.actuators.encoder_resolution, args.encoder_phases)
    uncertainty = read_uncertainty(args.uncertainty) if args.samples else None

    gains, report = tu.tune_gains(
        plant_p, model_p, train, config=config, weights=weights, bounds=bounds, init=init,
        steps=args.steps, optimizer=optimizer, learning_rate=args.lr,
        uncertainty=uncertainty, n_samples=args.samples, risk=args.risk,
        cvar_alpha=args.cvar_alpha, seed=args.seed, min_decay_rate=min_decay,
        integrator=args.integrator, substeps=args.substeps)

    # before / after on each whole reference (nominal plant), one call per reference
    def evaluate(g):
        runs = [tu.evaluate_gains(plant_p, model_p, g, ref, config, args.integrator,
                                  args.substeps) for ref in evaluation]
        return {k: np.concatenate([r[k] for r in runs]) if k != "error" else
                [r[k][0] for r in runs] for k in runs[0]}

    before, after = evaluate(init), evaluate(gains)
    rms = lambda r: np.sqrt(np.mean(r["rms_error"] ** 2, axis=1))  # noqa: E731  both joints
    floor = quantization_rms(model_p)

    out_dir = args.plots or (os.path.splitext(args.out)[0] + "_tune")
    os.makedirs(out_dir, exist_ok=True)
    ts = [np.arange(len(e)) / config.rate_hz for e in before["error"]]
    figures = [
        plot_loss(os.path.join(out_dir, "loss.png"), report["history"],
                  f"fivebar tune ({optimizer})"),
        plot_tracking(os.path.join(out_dir, "tracking.png"), ts, before["error"],
                      after["error"], labels, floor),
        plot_error_by_period(os.path.join(out_dir, "error_by_period.png"), labels,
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
                   "seed": args.seed,
                   "uncertainty": uncertainty.to_dict() if uncertainty else None},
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
    for label, b, a in zip(labels, rms(before), rms(after)):
        print(f"  {label}: RMS joint error {b:.3g} -> {a:.3g} rad ({b / a:.1f}x)")
    print(f"  spectral radius {report['stability']['spectral_radius']}, gain margin "
          f"{report['stability']['gain_margin']}; wrote {args.out} and {out_dir}/")
    return 0

