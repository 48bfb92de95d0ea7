"""``fivebar pipeline``: the whole job on the built-in virtual robot.

The stages run the same commands a user runs by hand, in the data flow
logs -> params -> gains -> report/export:

  1. logs       4 closed-loop runs x 8 s of the virtual robot (hidden friction, armature and
                mass changes, encoder quantisation, torque noise), CAD model in the loop
  2. identify   ``fivebar identify`` (physically consistent LMI fit, one run held out)
  3. tune       ``fivebar tune`` on the identified robot
  4. montecarlo ``fivebar montecarlo`` of the tuned gains under parameter uncertainty
  5. export     ``fivebar export``: the gain file the C runtime loads
  6. runtime    build ``fivebar-rt`` with CMake and run its 1 kHz loop on the simulated robot
  7. report     ``fivebar report``: OUT/report.html (self-contained) and the animation

Everything goes under OUT/ (one folder per stage) and OUT/pipeline.json sums it up.
"""

from __future__ import annotations

import json
import os
import time


def add_arguments(p):
    p.add_argument("--out", default="runs/pipeline", help="output folder (default %(default)s)")
    p.add_argument("--runs", type=int, default=4, help="logged runs to simulate (default 4)")
    p.add_argument("--duration", type=float, default=8.0, help="length of each run [s]")
    p.add_argument("--mc", type=int, default=1000, help="Monte Carlo rollouts (default 1000)")
    p.add_argument("--tune-steps", type=int, default=15, help="tuning iterations (default 15)")
    p.add_argument("--runtime-seconds", type=float, default=10.0,
                   help="how long the C runtime's loop runs on the simulated robot [s]")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the simulated logs, tuning and Monte Carlo (default 0)")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run of every stage at small settings (3 runs x 2 s, one "
                        "Gauss-Newton step on one 0.5 s circle in Euler, 8 Monte Carlo "
                        "rollouts x 0.5 s, 0.5 s of the runtime): checks that the stages "
                        "run, not what they find")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    return [args.out]


def _stage(k, n, title):
    print(f"\n[{k}/{n}] {title}", flush=True)
    return time.perf_counter()


def _cli(argv):
    from fivebar_jax.cli import main as cli

    code = cli.main(argv)
    if code != 0:
        raise cli.UserError(f"stage `fivebar {argv[0]}` failed (exit {code}); see above")


def _read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.export import build_runtime, run_simulated
    from fivebar_jax.identification.generate import generate_logs
    from fivebar_jax.io.atomic import record_final_paths
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.summary_json import write_summary

    tune_quick, mc_quick = [], []
    if args.quick:
        args.runs, args.duration, args.mc, args.tune_steps = 3, 2.0, 8, 1
        args.runtime_seconds = 0.5
        tune_quick = ["--periods", "4", "--encoder-phases", "1", "--duration", "0.5",
                      "--eval-duration", "0.5", "--integrator", "euler", "--margin-samples", "4"]
        mc_quick = ["--duration", "0.5", "--traces", "4", "--integrator", "euler"]
    if args.runs < 2:
        raise ValueError("--runs must be >= 2 (one run is held out for validation)")
    out = os.path.abspath(args.out)
    d = {name: os.path.join(out, name) for name in
         ("logs", "identify", "tune", "montecarlo", "export", "runtime")}
    timings, n = {}, 7

    t0 = _stage(1, n, f"simulate {args.runs} logged runs x {args.duration:g} s of the virtual "
                      "robot")
    logs = generate_logs(d["logs"], n_runs=args.runs, duration=args.duration, seed=args.seed)
    timings["logs"] = time.perf_counter() - t0

    params = os.path.join(d["identify"], "params.json")
    t0 = _stage(2, n, "identify friction and inertia (LMI), last run held out")
    _cli(["identify", *logs[:-1], "--holdout", logs[-1], "--method", "lmi", "--out", params])
    timings["identify"] = time.perf_counter() - t0

    gains = os.path.join(d["tune"], "gains.json")
    t0 = _stage(3, n, "tune Kp, Kv, Ki by gradients through closed-loop rollouts")
    _cli(["tune", "--params", params, "--out", gains, "--plots", d["tune"],
          "--steps", str(args.tune_steps), "--seed", str(args.seed), *tune_quick])
    timings["tune"] = time.perf_counter() - t0

    t0 = _stage(4, n, f"Monte Carlo: {args.mc} rollouts of the tuned gains")
    _cli(["montecarlo", "--params", params, "--gains", gains, "--n", str(args.mc),
          "--out", d["montecarlo"], "--seed", str(args.seed), *mc_quick])
    timings["montecarlo"] = time.perf_counter() - t0

    gain_file = os.path.join(d["export"], "gains.toml")
    t0 = _stage(5, n, "export the gain file (+ C header, ROS 2 YAML)")
    _cli(["export", "--params", params, "--gains", gains, "--out", gain_file,
          "--header", os.path.join(d["export"], "fivebar_gains.h"),
          "--ros2-yaml", os.path.join(d["export"], "fivebar_ctc.yaml")])
    timings["export"] = time.perf_counter() - t0

    t0 = _stage(6, n, f"build the C runtime and run its 1 kHz loop for "
                      f"{args.runtime_seconds:g} s on the simulated robot")
    build_runtime(os.path.join(out, "rt-build"))
    rt = run_simulated(gain_file, args.runtime_seconds, os.path.join(out, "rt-build"),
                       out_dir=d["runtime"])
    print(final_path(rt.get("stdout", "").rstrip()))
    for path in (rt["stats"], rt["log"], rt["truth"]):  # they name the staged gain file
        if path:
            record_final_paths(path)
    timings["runtime"] = time.perf_counter() - t0

    summary = {
        "stages": d, "seconds": timings,
        "logs": logs,
        "identify": _read_json(os.path.splitext(params)[0] + ".report.json"),
        "gains": _read_json(gains),
        "tune": _read_json(os.path.join(d["tune"], "summary.json")),
        "montecarlo": (_read_json(os.path.join(d["montecarlo"], "summary.json")) or {}).get(
            "statistics"),
        "runtime": {k: rt.get(k) for k in ("tracking", "loop", "fault", "ticks_run", "log")},
    }
    write_summary(os.path.join(out, "pipeline.json"), summary)

    t0 = _stage(7, n, "one report: HTML with every stage's numbers, figures and hashes")
    _cli(["report", out])
    timings["report"] = time.perf_counter() - t0
    total = sum(timings.values())
    print(f"\npipeline done in {total:.0f} s; summary in {final_path(out)}/pipeline.json")
    return 0
