"""Time to result of the commands users wait for, cold and warm, compile and run apart.

    python benchmarks/bench_time_to_result.py [--commands identify,tune,pipeline] \
        [--out benchmarks/results/time_to_result_cpu.json]

Commands (each in a fresh Python process, as a user starts it):
  * identify: ``fivebar identify`` of the pipeline's logs: 3 runs x 8 s fitted, a 4th held out
    (``identification.generate.generate_logs(n_runs=4, duration=8)``, made once beforehand);
  * tune: ``fivebar tune --params virtual`` (the default problem: 15 Gauss-Newton Jacobians);
  * pipeline: ``fivebar pipeline`` (every stage, defaults).
Each runs "cold" (an empty persistent compilation cache: a fresh XDG_CACHE_HOME) and then
"warm" (the same cache, second run). Per run: wall time of the process, its CPU time (user +
sys, with children: the pipeline's CMake build), the time to import JAX and the package, and
the compile time, the sum of JAX's compile events (tracing to a jaxpr, lowering to MLIR, XLA's
backend compile or the persistent cache's read): ``jax.monitoring`` duration listeners in the
process. run = wall - import - compile. On a shared machine wall time includes waiting for a
core; CPU time does not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

# runs in the child process: listeners on JAX's compile events, then the command
CHILD = r"""
import json, os, resource, sys, time
t0 = time.perf_counter()
import jax, jax.monitoring
from fivebar_jax.cli import main as cli
import_s = time.perf_counter() - t0
events = {}
def on(event, seconds, **kw):
    events[event] = events.get(event, 0.0) + seconds
jax.monitoring.register_event_duration_secs_listener(on)
counts = {}
jax.monitoring.register_event_listener(lambda e, **kw: counts.__setitem__(e, counts.get(e, 0) + 1))
rc = cli.main(sys.argv[2:])
wall = time.perf_counter() - t0
ru, rc_ = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
compile_keys = ("/jax/core/compile/jaxpr_trace_duration",
                "/jax/core/compile/jaxpr_to_mlir_module_duration",
                "/jax/core/compile/backend_compile_duration")
compile_s = sum(events.get(k, 0.0) for k in compile_keys)
json.dump({"rc": rc, "wall_s": wall, "import_s": import_s, "compile_s": compile_s,
           "run_s": wall - import_s - compile_s,
           "cpu_s": ru.ru_utime + ru.ru_stime + rc_.ru_utime + rc_.ru_stime,
           "compile_events_s": {k.rsplit("/", 1)[-1]: events.get(k, 0.0) for k in compile_keys},
           "cache_hits": counts.get("/jax/compilation_cache/cache_hits", 0),
           "cache_misses": counts.get("/jax/compilation_cache/cache_misses", 0),
           "cache_saved_s": events.get("/jax/compilation_cache/compile_time_saved_sec", 0.0),
           "backend": jax.default_backend(), "device": jax.devices()[0].device_kind},
          open(sys.argv[1], "w"))
"""


def run_command(argv, cache_home, workdir):
    """One command in a fresh process with XDG_CACHE_HOME=cache_home; its measurements. The
    commands carry --force: the warm run replaces the cold run's outputs."""
    out = os.path.join(workdir, "measure.json")
    env = dict(os.environ, XDG_CACHE_HOME=cache_home, MPLBACKEND="Agg")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, out, *argv], env=env, cwd=workdir,
                          capture_output=True, text=True)
    outer = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{argv[0]} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    with open(out) as f:
        row = json.load(f)
    if row["rc"] != 0:  # the command's own exit code (cli.main returns it)
        raise RuntimeError(f"{argv[0]} exited {row['rc']}:\n{proc.stderr[-3000:]}")
    row["process_wall_s"] = outer  # including the interpreter's start
    return row


def load_average():
    try:
        return os.getloadavg()
    except OSError:
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commands", default="identify,tune,pipeline")
    ap.add_argument("--out", default="benchmarks/results/time_to_result_cpu.json")
    args = ap.parse_args(argv)
    work = tempfile.mkdtemp(prefix="fivebar_ttr_")
    result = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                          "python": platform.python_version()},
              "load_average_start": load_average(), "commands": {}}
    import jax

    # this process only makes the logs, on the CPU: on a GPU it would otherwise take the
    # device's memory (XLA preallocates) from the commands it measures
    jax.config.update("jax_platforms", "cpu")
    result["machine"]["jax"] = jax.__version__
    logs_dir = os.path.join(work, "logs")
    commands = {
        "identify": None,  # built below once the logs exist
        "tune": ["tune", "--params", "virtual", "--out", os.path.join(work, "gains.json"),
                 "--force"],
        "pipeline": ["pipeline", "--out", os.path.join(work, "pipeline"), "--force"],
    }
    chosen = args.commands.split(",")
    if "identify" in chosen:
        jax.config.update("jax_enable_x64", True)
        from fivebar_jax.identification.generate import generate_logs

        logs = generate_logs(logs_dir, n_runs=4, duration=8.0, seed=0)
        commands["identify"] = ["identify", *logs[:-1], "--holdout", logs[-1], "--method",
                                "lmi", "--out", os.path.join(work, "params.json"), "--force"]
    for name in chosen:
        cache_home = tempfile.mkdtemp(prefix=f"cache_{name}_", dir=work)
        rows = {}
        for state in ("cold", "warm"):
            row = run_command(commands[name], cache_home, work)
            row["load_average"] = load_average()
            rows[state] = row
            print(f"{name:9s} {state}: wall {row['wall_s']:6.1f} s (import {row['import_s']:.1f}, "
                  f"compile {row['compile_s']:.1f}, run {row['run_s']:.1f}), CPU "
                  f"{row['cpu_s']:.1f} s, cache hits {row['cache_hits']} / misses "
                  f"{row['cache_misses']}; load {row['load_average']}", flush=True)
        result["commands"][name] = {"argv": commands[name][:1] + ["..."], **rows}
        result["machine"]["device"] = rows["warm"]["device"]
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    shutil.rmtree(work, ignore_errors=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
