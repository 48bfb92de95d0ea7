"""``fivebar montecarlo``: N batched closed-loop rollouts under sampled plant uncertainty.

    fivebar montecarlo --params params.json --gains gains.json --n 10000 [--out DIR]

Each rollout draws a plant around --params (masses, inertias, centres of mass, armature,
friction, payload at P; optionally encoder noise and an extra tick of actuation delay) and
runs the CTC of --gains with the controller's model --model-params (default: --params) and
the gains JSON's controller settings. Rollouts are chunked and sharded over all devices; the
same --seed gives the same statistics on any number of devices. Writes OUT/summary.json
(percentiles of RMS and max tracking error, peak torque, saturation time; failure rates),
OUT/histograms.png and OUT/envelope.png. Under ``jax.distributed`` (several processes, e.g.
scripts/launch.py) the rollouts spread over every process's devices and process 0
writes OUT/.

    fivebar montecarlo --params params.json --gains gains.json --n 10000 \
        --from-identification params.report.json --spec rms=0.002,max=0.005,torque=1.5

--from-identification draws each plant's link inertia, armature and friction from the
identification's base-parameter estimate and covariance (``studies.identified``), its
geometry and encoder zero from the kinematic tolerances (``Uncertainty.link_length``,
``base_distance``, ``encoder_offset``; defaults ``montecarlo.KINEMATIC_TOLERANCES``) and, where
the logs identified it, its latency from the latency's 95 % interval. --spec gives P(meeting
the spec) with its interval (CLI line, summary.json "spec", histograms.png) and re-runs the
--worst plants of least margin in full (summary.json "worst_cases", OUT/worst_cases.csv,
OUT/worst_cases.png).
"""

from __future__ import annotations

import os

from fivebar_jax.cli.drive_safety_options import add_drive_argument
from fivebar_jax.cli.trajectory_options import FILE_HELP

_TOLERANCE_DEFAULT = ("default exact; with --from-identification the table "
                      "studies.montecarlo.KINEMATIC_TOLERANCES, docs/your-robot.md")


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
    add_drive_argument(p, "drive effects of the sampled plants (those `fivebar tune` makes "
                          "the gains safe for by default)")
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
    p.add_argument("--from-identification", metavar="REPORT",
                   help="draw inertia and friction from this identification report "
                        "(`fivebar identify`'s <out>.report.json: estimate and covariance) "
                        "instead of the relative widths, with the kinematic tolerances")
    p.add_argument("--link-tolerance", type=float, default=None, metavar="M",
                   help="half-width [m] of each link length's error L2..L5 (overrides the "
                        "JSON; " + _TOLERANCE_DEFAULT + ")")
    p.add_argument("--base-tolerance", type=float, default=None, metavar="M",
                   help="half-width [m] of the base distance L1's error (" + _TOLERANCE_DEFAULT
                        + ")")
    p.add_argument("--encoder-offset", type=float, default=None, metavar="RAD",
                   help="half-width [rad] of each encoder's zero offset, added to its reading ("
                        + _TOLERANCE_DEFAULT + ")")
    p.add_argument("--spec", metavar="KEY=VALUE,...",
                   help="the closed loop's specification, e.g. rms=0.002,max=0.005,torque=1.5: "
                        "RMS and max joint error [rad], peak torque [N m] (any of them); "
                        "reports P(meeting it) and re-runs the worst cases")
    p.add_argument("--confidence", type=float, default=0.95,
                   help="confidence of P(spec)'s Clopper-Pearson interval "
                        "(default %(default)s)")
    p.add_argument("--worst", type=int, default=3,
                   help="worst cases (least margin to --spec) recorded in full "
                        "(default %(default)s)")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main);
    none in a process other than 0 of a distributed job (process 0 writes OUT/)."""
    from fivebar_jax.studies import distributed

    return [args.out] if distributed.is_main_process() else []


def _worst_cases_json(cases) -> list:
    """The worst cases' rows of summary.json (without the traces): margin None = failed."""
    import math

    import jax

    from fivebar_jax.io.params_json import params_to_dict

    rows = []
    for rank, index in enumerate(cases["index"]):
        params = jax.tree.map(lambda x, r=rank: x[r], cases["params"])
        m = float(cases["margin"][rank])
        rows.append({"rollout": int(index), "margin": m if math.isfinite(m) else None,
                     "failed": bool(cases["failed"][rank]),
                     **{k: float(cases[k][rank]) for k in ("rms_error", "max_error",
                                                           "peak_torque")},
                     "encoder_offset_rad": [float(x) for x in cases["encoder_offset"][rank]],
                     "plant": params_to_dict(params)})
    return rows


def _uncertainty(args, config, report, plant_params):
    """The Uncertainty of the command line: the JSON, the options over it, and with an
    identification report its law's defaults (no relative widths, the kinematic tolerances,
    the identified latency), then the drive ranges of --drive (``drive_ranges``)."""
    import dataclasses

    from fivebar_jax.io.uncertainty_json import read_uncertainty

    unc = read_uncertainty(args.uncertainty)
    changes = {k: v for k, v in (("sensor_noise_counts", args.sensor_noise),
                                 ("delay_probability", args.delay_probability),
                                 ("link_length", args.link_tolerance),
                                 ("base_distance", args.base_tolerance),
                                 ("encoder_offset", args.encoder_offset)) if v is not None}
    unc = dataclasses.replace(unc, **changes)
    if report is not None:
        unc = dataclasses.replace(unc, **{n: 0.0 for n in unc._RELATIVE})
        unc = unc.with_kinematic_tolerances()
        if report.latency_ci95 is not None and unc.latency is None:
            unc = dataclasses.replace(unc, latency=report.latency_ci95)
    from fivebar_jax.studies.montecarlo import drive_ranges

    return drive_ranges(plant_params, unc, args.drive, config)


def run(args) -> int:
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from fivebar_jax.control.ctc import quantization_rms
    from fivebar_jax.control.stability import check_gains, stability_margins
    from fivebar_jax.io.gains_json import read_gains_json, recorded_controller
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.summary_json import write_summary
    from fivebar_jax.studies import distributed
    from fivebar_jax.studies import montecarlo as mc

    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    for name in ("duration", "period"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise ValueError(f"--{name} must be > 0")
    if (args.chunk is not None and args.chunk < 1) or args.traces < 0 or args.substeps < 1:
        raise ValueError("--chunk and --substeps must be >= 1, --traces >= 0")
    if args.worst < 0:
        raise ValueError(f"--worst must be >= 0, got {args.worst}")
    if not 0 < args.confidence < 1:
        raise ValueError(f"--confidence must be in (0, 1), got {args.confidence}")
    from fivebar_jax.studies.requirements import parse_spec

    spec = None if args.spec is None else parse_spec(args.spec)
    report_id = law = None
    if args.from_identification:
        from fivebar_jax.io.identification_report import read_identification_report
        from fivebar_jax.studies.identified import consistent_fraction

        report_id = read_identification_report(args.from_identification)
        law = report_id.law()
    plant_p = resolve_params(args.params, None)
    model_p = resolve_params(args.model_params, plant_p)
    if law is not None:
        import numpy as np

        from fivebar_jax.model.standard_vector import vector_from_params

        mine = np.asarray(vector_from_params(plant_p))
        if not np.allclose(mine, law.mean, rtol=1e-6, atol=1e-12):
            print(f"note: --params {args.params} is not the robot {args.from_identification} "
                  "reports; its geometry and drive train are used, the inertia and friction "
                  "are drawn around the report's")
    gains, doc = read_gains_json(args.gains)
    config = recorded_controller(doc)
    check_gains(gains, config)
    unc = _uncertainty(args, config, report_id, plant_p)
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
                               integrator=args.integrator, substeps=args.substeps,
                               law=law, spec=spec, confidence=args.confidence,
                               n_worst=args.worst)
    stats = report["statistics"]
    if not distributed.is_main_process():  # one job of several processes: process 0 writes
        return 0
    from fivebar_jax.plots.montecarlo import (
        plot_envelope,
        plot_histograms,
        plot_worst_cases,
    )

    os.makedirs(args.out, exist_ok=True)
    floor = quantization_rms(model_p)
    figures = [plot_histograms(os.path.join(args.out, "histograms.png"), report["samples"],
                               stats, report.get("spec"))]
    if report["envelope"] is not None:
        figures.append(plot_envelope(os.path.join(args.out, "envelope.png"),
                                     report["envelope"], floor))
    summary = {"settings": report["settings"], "statistics": stats,
               "timing": report["timing"], "stability": stability_margins(gains, config),
               "gains_file": args.gains, "figures": figures,
               "trajectory": trajectory_info or {"kind": "circle", "period_s": args.period}}
    if report_id is not None:
        fraction = consistent_fraction(law)
        summary["identification"] = {**report_id.summary(), "consistent_fraction": fraction}
    cases = report.get("worst_cases")
    if spec is not None:
        summary["spec"] = report["spec"]
        summary["worst_cases"] = [] if cases is None else _worst_cases_json(cases)
    if cases is not None:
        from fivebar_jax.io.traces_csv import write_traces_csv

        summary["worst_cases_file"] = write_traces_csv(
            os.path.join(args.out, "worst_cases.csv"), cases["t"], cases["theta_ref"], cases)
        figures.append(plot_worst_cases(os.path.join(args.out, "worst_cases.png"), cases["t"],
                                        cases, report["spec"]))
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
          f"{100 * stats['near_singularity_rate']:.2f} %); wrote {final_path(args.out)}/")
    if report_id is not None:
        print(f"  plants from {args.from_identification}: {len(report_id.base_names)} base "
              f"parameters and their covariance ({100 * fraction:.3g} % of its draws are "
              "physically consistent robots, the others are drawn again)")
    if spec is not None:
        sp = report["spec"]
        lo, hi = sp["interval"]
        bounds = ", ".join(f"{k} <= {b['bound']:g} {b['unit']}" for k, b in sp["spec"].items())
        print(f"  P(spec: {bounds}) = {100 * sp['p']:.2f} % ({sp['n_meeting']} of {sp['n']}; "
              f"{100 * sp['confidence']:g} % interval {100 * lo:.2f} to {100 * hi:.2f} %)")
    return 0
