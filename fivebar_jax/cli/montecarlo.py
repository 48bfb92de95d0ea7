"""``fivebar montecarlo``: N batched closed-loop rollouts under sampled plant uncertainty.

    fivebar montecarlo --params params.json --gains gains.json --n 10000 [--out DIR]

Each rollout draws a plant around --params (masses, inertias, centres of mass, armature,
friction, payload at P; optionally encoder noise and an extra tick of actuation delay) and
runs the CTC of --gains with the controller's model --model-params (default: --params) and
the gains JSON's controller settings. Rollouts are chunked and sharded over all devices; the
same --seed gives the same statistics on any number of devices. Writes OUT/summary.json
(percentiles of RMS and max tracking error, peak torque, saturation time; failure rates),
OUT/histograms.png and OUT/envelope.png. Under ``jax.distributed`` (several processes, e.g.
scripts/launch_montecarlo.py) the rollouts spread over every process's devices and process 0
writes OUT/.
"""

from __future__ import annotations

import os

from fivebar_jax.cli.trajectory_options import FILE_HELP


def add_arguments(p):
    p.add_argument("--params", required=True,
                   help="nominal plant params JSON; 'virtual' or 'paper' for the built-ins")
    p.add_argument("--gains", required=True, help="gains JSON (`fivebar tune`)")
    p.add_argument("--n", type=int, required=True, help="number of rollouts")
    p.add_argument("--model-params", help="controller model params (default: --params)")
    p.add_argument("--out", default="runs/montecarlo", help="output folder (default %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the sampled plants (default %(default)s)")
    p.add_argument("--duration", type=float, default=None,
                   help="horizon [s] (default 5, or the trajectory file's length)")
    p.add_argument("--period", type=float, default=4.0,
                   help="circle period [s] (without --trajectory)")
    p.add_argument("--trajectory", metavar="FILE",
                   help="reference instead of the paper's circle: a " + FILE_HELP)
    p.add_argument("--uncertainty", help="JSON of montecarlo.Uncertainty fields "
                   "(default: mass 5 %%, inertia 10 %%, com 2 %%, armature 10 %%, friction "
                   "30 %%, payload 0-50 g)")
    p.add_argument("--sensor-noise", type=float, default=None,
                   help="encoder noise standard deviation [counts] (overrides the JSON)")
    p.add_argument("--delay-probability", type=float, default=None,
                   help="probability of one extra tick of actuation delay (overrides the JSON)")
    p.add_argument("--drive", choices=("given", "conservative"), default="given",
                   help="drive effects of the sampled plants: the params' drive section "
                        "(default) or the conservative ranges `fivebar tune` is safe for "
                        "(latency, current loop, a compliant backlashed gear)")
    p.add_argument("--chunk", type=int, default=None,
                   help="rollouts per batch (memory bound; default 8192 without encoder noise "
                        "or random delay, else 512)")
    p.add_argument("--traces", type=int, default=32,
                   help="rollouts recorded in full for the error envelope")
    p.add_argument("--float32", action="store_true",
                   help="run in float32 (accelerators); default float64")
    p.add_argument("--integrator", choices=("rk4", "euler"), default="rk4",
                   help="plant integrator (default %(default)s)")
    p.add_argument("--substeps", type=int, default=1,
                   help="plant substeps per tick (default %(default)s)")


def plot_histograms(path, samples, stats):
    import numpy as np

    from fivebar_jax.plots.figure import plt, save_figure

    ok = ~samples["failed"]
    panels = (("rms_error", "RMS joint error [rad]"), ("max_error", "max joint error [rad]"),
              ("peak_torque", "peak |torque| [N m]"), ("saturation_time", "saturated time [s]"))
    fig, axes = plt.subplots(2, 2, figsize=(9, 6))
    for ax, (name, label) in zip(axes.ravel(), panels):
        vals = samples[name][ok]
        ax.hist(vals, bins=50, color="C0")
        if vals.size:
            for q, ls in ((50, "-"), (95, "--"), (99, ":")):
                ax.axvline(np.percentile(vals, q), color="k", ls=ls, lw=0.8, label=f"p{q}")
        ax.set(xlabel=label, ylabel="rollouts")
        ax.legend(fontsize=7)
    fig.suptitle(f"Monte Carlo: {stats['n']} rollouts, failure rate "
                 f"{100 * stats['failure_rate']:.2f} %")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_envelope(path, envelope, floor):
    import numpy as np

    from fivebar_jax.plots.figure import plt, save_figure

    t, env, qs = envelope["t"], np.asarray(envelope["abs_error"]), envelope["percentiles"]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for j, ax in enumerate(axes):
        lo, hi = qs.index(5), qs.index(95)
        ax.fill_between(t, env[lo, :, j] + 1e-9, env[hi, :, j] + 1e-9, color="C0", alpha=0.3,
                        label="5-95 %")
        ax.semilogy(t, env[qs.index(50), :, j] + 1e-9, "C0", lw=0.8, label="median")
        ax.semilogy(t, env[qs.index(99), :, j] + 1e-9, "C3", lw=0.6, label="99 %")
        ax.axhline(floor, color="k", ls=":", lw=0.8, label="quantisation RMS")
        ax.set(ylabel=f"|error| joint {(2, 5)[j]} [rad]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[0].set_title(f"Error envelope over {envelope['n_traces']} recorded rollouts")
    axes[1].set_xlabel("t [s]")
    return save_figure(fig, path)


def run(args) -> int:
    import dataclasses

    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from fivebar_jax.studies import distributed, montecarlo as mc
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.gains_json import read_gains_json, recorded_controller
    from fivebar_jax.io.uncertainty_json import read_uncertainty
    from fivebar_jax.control.ctc import quantization_rms
    from fivebar_jax.io.summary_json import write_summary
    from fivebar_jax.control.stability import check_gains, stability_margins

    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    for name in ("duration", "period"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise ValueError(f"--{name} must be > 0")
    if (args.chunk is not None and args.chunk < 1) or args.traces < 0 or args.substeps < 1:
        raise ValueError("--chunk and --substeps must be >= 1, --traces >= 0")
    plant_p = resolve_params(args.params, None)
    model_p = resolve_params(args.model_params, plant_p)
    gains, doc = read_gains_json(args.gains)
    config = recorded_controller(doc)
    check_gains(gains, config)
    unc = read_uncertainty(args.uncertainty)
    changes = {k: v for k, v in (("sensor_noise_counts", args.sensor_noise),
                                 ("delay_probability", args.delay_probability)) if v is not None}
    unc = dataclasses.replace(unc, **changes)
    if args.drive == "conservative":
        unc = unc.conservative_drive(config.dt)
    reference, trajectory_info = None, None
    if args.trajectory:
        from fivebar_jax.cli.trajectory_options import load_files

        trajs, infos = load_files([args.trajectory], model_p, config.rate_hz, args.duration)
        reference, trajectory_info = trajs[0].reference, infos[0]

    report = mc.run_montecarlo(plant_p, model_p, gains, args.n, seed=args.seed, config=config,
                               uncertainty=unc, reference=reference,
                               duration=5.0 if args.duration is None else args.duration,
                               period=args.period,
                               chunk_size=args.chunk, n_traces=args.traces,
                               dtype=jnp.float32 if args.float32 else None,
                               integrator=args.integrator, substeps=args.substeps)
    stats = report["statistics"]
    if not distributed.is_main_process():  # one job of several processes: process 0 writes
        return 0
    os.makedirs(args.out, exist_ok=True)
    floor = quantization_rms(model_p)
    figures = [plot_histograms(os.path.join(args.out, "histograms.png"), report["samples"],
                               stats)]
    if report["envelope"] is not None:
        figures.append(plot_envelope(os.path.join(args.out, "envelope.png"),
                                     report["envelope"], floor))
    summary = {"settings": report["settings"], "statistics": stats,
               "timing": report["timing"], "stability": stability_margins(gains, config),
               "gains_file": args.gains, "figures": figures,
               "trajectory": trajectory_info or {"kind": "circle", "period_s": args.period}}
    write_summary(os.path.join(args.out, "summary.json"), summary)
    r, pk = stats["rms_error"], stats["peak_torque"]
    print(f"{args.n} rollouts x {report['settings']['duration_s']:g} s at "
          f"{config.rate_hz:g} Hz in {report['timing']['wall_s']:.1f} s "
          f"({report['timing']['steps_per_s']:.3g} steps/s on {report['settings']['devices']} "
          f"{report['settings']['device_kind']} device(s))")
    if r["p50"] is not None:
        print(f"  RMS error p50 {r['p50']:.3g} / p95 {r['p95']:.3g} / p99 {r['p99']:.3g} rad; "
              f"peak torque p99 {pk['p99']:.3f} N m")
    print(f"  failure rate {100 * stats['failure_rate']:.2f} % (diverged "
          f"{100 * stats['diverged_rate']:.2f} %, left workspace "
          f"{100 * stats['left_workspace_rate']:.2f} %, near singularity "
          f"{100 * stats['near_singularity_rate']:.2f} %); wrote {args.out}/")
    return 0
