"""``fivebar identify LOG... --out params.json``: inertia, armature and friction from logs.

Validates every log first (one-line reason, exit 2, nothing written), then fits the base
parameters (LS, WLS and the physically consistent LMI; ``--method oe`` adds the closed-loop
output-error refinement) with the drive latency, and writes the params JSON (what
``fivebar_jax.load_params`` reads), a JSON report (``<out>.report.json``) and plots (``<out>_plots/``).
"""

from __future__ import annotations

import os


def add_arguments(p):
    p.add_argument("logs", nargs="+", metavar="LOG",
                   help="log CSV files (SI units; docs/formats.md), fivebar-rt run logs, or "
                        "ROS 2 bags (rosbag2 folders; need --mapping)")
    p.add_argument("--mapping", help="YAML mapping of the bags' topics and fields to the log "
                   "columns (`fivebar convert`); the converted logs go to OUT_logs/")
    p.add_argument("--out", required=True, help="params JSON to write")
    p.add_argument("--method", choices=("ls", "wls", "lmi", "oe"), default="lmi",
                   help="estimator (default %(default)s: physically consistent)")
    p.add_argument("--holdout", action="append", default=[], metavar="LOG",
                   help="log used only to check the prediction (repeatable)")
    p.add_argument("--strict", action="store_true",
                   help="reject any timing jitter instead of resampling small jitter")
    p.add_argument("--prior", help="params JSON of the robot's geometry, drive train and CAD "
                   "inertia (default: the paper's robot with its motors' datasheet rotor "
                   "inertia as armature)")
    p.add_argument("--cutoff", type=float, default=None,
                   help="low-pass cut-off [Hz] (default: from the data)")
    p.add_argument("--filter", choices=("butter", "savgol", "none"), default="butter",
                   help="zero-phase filter before differentiating (default %(default)s)")
    p.add_argument("--torque-timing", choices=("zoh", "sample"), default="zoh",
                   help="zoh: logged torque is a command held over the tick (default)")
    p.add_argument("--prior-weight", type=float, default=0.0,
                   help="regulariser toward the prior in every direction (poor excitation)")
    p.add_argument("--oe-iterations", type=int, default=3,
                   help="output-error refinement iterations (--method oe; default %(default)s)")
    p.add_argument("--distance", choices=("entropic", "frobenius"), default="entropic",
                   help="how the standard parameters the logs cannot tell apart are chosen: "
                   "nearest the prior in this distance (default %(default)s)")


def _paths(out):
    root, _ = os.path.splitext(out)
    return root + ".report.json", root + "_plots"


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    from fivebar_jax.io.rosbag import is_bag

    if os.path.isdir(args.out):  # here, not in run(): run() sees the staged path
        raise ValueError(f"--out {args.out} is a folder; give the params JSON file to write")
    report_path, plot_dir = _paths(args.out)
    bags = any(is_bag(p) for p in args.logs + args.holdout)
    return [args.out, report_path, plot_dir] + (
        [os.path.splitext(args.out)[0] + "_logs"] if bags else [])


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import load_params, save_params
    from fivebar_jax.progress import progress
    from fivebar_jax.io.summary_json import write_summary
    from fivebar_jax.identification.pipeline import identify
    from fivebar_jax.io.rosbag import expand_bags, is_bag

    if not args.prior_weight >= 0:
        raise ValueError(f"--prior-weight must be >= 0, got {args.prior_weight}")
    prior = load_params(args.prior) if args.prior else None
    report_path, plot_dir = _paths(args.out)
    logs, holdout, bags = args.logs, args.holdout, []
    if any(is_bag(p) for p in logs + holdout):
        from fivebar_jax.model.params import FiveBarParams

        units = prior or FiveBarParams.paper()
        logs_dir = os.path.splitext(args.out)[0] + "_logs"
        logs, bags = expand_bags(logs, args.mapping, units, logs_dir)
        holdout, hold_bags = expand_bags(holdout, args.mapping, units, logs_dir)
        bags += hold_bags
    params, report = identify(logs, method=args.method, holdout=holdout,
                              out_dir=plot_dir, prior=prior, strict=args.strict,
                              cutoff_hz=args.cutoff, filter=args.filter,
                              torque_timing=args.torque_timing,
                              prior_weight=args.prior_weight,
                              oe_iterations=args.oe_iterations, distance=args.distance,
                              progress=progress)
    if bags:
        report["bags"] = bags
    write_summary(report_path, report)
    save_params(params, args.out, extra={"source": "fivebar identify", "method": args.method,
                                         "logs": [str(x) for x in logs],
                                         "report": report_path})
    for b in bags:
        delay = b["delay"]
        print(f"converted {b['bag']}: {len(b['segments'])} segment(s) at {b['rate_hz']:.6g} Hz"
              + (f", command-to-response delay {delay['delay_s'] * 1e3:.3g} ms" if delay
                 else ""))
    print(f"identified {report['n_base']} base parameters from {len(logs)} log(s), "
          f"method {args.method}, {report['equations']} equations, "
          f"cut-off {report['cutoff_hz']:.3g} Hz, condition number "
          f"{report['condition_number']:.4g}")
    for row in report["base_parameters"][:6]:
        rel = row["rel_std_percent"]
        print(f"  {row['name']:<40s} {row[args.method]: .5g}"
              + (f"  (+-{rel:.2g} %)" if rel is not None else ""))
    for m, d in report.get("holdout_error", {}).items():
        if m != args.method:
            continue
        idim = ", ".join(f"{e['all'] * 100:.3g} %" for e in d["idim"])
        line = f"  held-out torque error (inverse model): {idim}"
        if "closed_loop" in d:
            line += ("; closed loop: "
                     + ", ".join(f"{e['filtered'] * 100:.3g} %" for e in d["closed_loop"]))
        print(line)
    for line in report["identifiability"]["summary"][1:3]:
        print(f"  {line}")
    drive = report["drive"]
    print("  drive latency: " + (f"{drive['latency_s'] * 1e3:.3g} ms (95 % "
                                 f"{drive['ci95_s'][0] * 1e3:.3g} to "
                                 f"{drive['ci95_s'][1] * 1e3:.3g} ms)"
                                 if drive["latency_s"] is not None
                                 else f"not identified ({drive['reason']})")
          + "; not identifiable from these logs: "
          + ", ".join(d["quantity"] for d in drive["not_identified"]))
    print(f"wrote {final_path(args.out)}, {final_path(report_path)}, {final_path(plot_dir)}/")
    return 0
