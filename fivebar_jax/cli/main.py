"""The ``fivebar`` command line.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``; this file only maps names to modules (imported lazily, so
``fivebar --help`` stays fast). Errors the user can fix (bad files, bad values, unreachable
targets) end with a one-line ``fivebar <cmd>: error: ...`` and exit code 2. Compiled XLA
programs are kept in JAX's persistent compilation cache (``compilation_cache_dir``; global
option ``--no-cache`` to skip it), so a command's second run skips most of its compilation.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help). Keep in pipeline order.
COMMANDS = {
    "pipeline": ("fivebar_jax.cli.pipeline",
                 "the whole job on the built-in virtual robot"),
    "params": ("fivebar_jax.cli.params", "a params JSON template for your robot's geometry"),
    "simulate": ("fivebar_jax.cli.simulate",
                 "closed-loop CTC simulation; writes a log CSV, plots and a JSON summary"),
    "convert": ("fivebar_jax.cli.convert", "a ROS 2 bag (MCAP or sqlite3) to the log CSV"),
    "identify": ("fivebar_jax.cli.identify",
                 "inertia, armature and friction from logs (CSV or ROS 2 bags)"),
    "excitation": ("fivebar_jax.cli.excitation", "optimised excitation reference CSV"),
    "tune": ("fivebar_jax.cli.tune", "tune Kp, Kv, Ki by gradients through closed-loop rollouts"),
    "sweep": ("fivebar_jax.cli.sweep", "gain and trajectory sweeps: error vs speed, error-effort Pareto front"),
    "montecarlo": ("fivebar_jax.cli.montecarlo", "batched closed-loop Monte Carlo under plant uncertainty"),
    "export": ("fivebar_jax.cli.export", "write the gain file (+ C header, ROS 2 YAML) the robot loads"),
    "export-mjcf": ("fivebar_jax.cli.export_mjcf", "write the robot's MuJoCo model (MJCF)"),
    "report": ("fivebar_jax.cli.report",
               "one self-contained HTML report (+ animation) of a run folder"),
}


class UserError(Exception):
    """A problem with the user's input; reported as one line, exit code 2."""


def _user_errors():
    from fivebar_jax.model.kinematics import KinematicsError
    from fivebar_jax.model.params import ParamsError

    return (UserError, ParamsError, KinematicsError, FileNotFoundError, ValueError)


def build_parser() -> argparse.ArgumentParser:
    from fivebar_jax import __version__

    parser = argparse.ArgumentParser(prog="fivebar", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fivebar {__version__}")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not use the persistent compilation cache (default: "
                             "$XDG_CACHE_HOME/fivebar-jax/jax, ~/.cache/fivebar-jax/jax)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def one_cpu_device_per_core() -> None:
    """Split the CPU into one XLA device per core (unless XLA_FLAGS already sets a count):
    the batched commands shard their batches over ``jax.devices()``, and on the CPU XLA runs
    one device's loop best on one core (README, "Rollout throughput"). Takes effect only before
    JAX starts its CPU backend; GPUs are unaffected."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = (
            f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}").strip()


def compilation_cache_dir() -> str:
    """The user's folder for compiled programs: $XDG_CACHE_HOME/fivebar-jax/jax, by default
    ~/.cache/fivebar-jax/jax."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fivebar-jax", "jax")


_cache_chosen = False  # once per process: the pipeline's stages call main() again


def use_compilation_cache(enabled: bool) -> None:
    """Point JAX's persistent compilation cache at ``compilation_cache_dir()`` (unless the user
    set JAX_COMPILATION_CACHE_DIR), caching every program (the commands compile many small
    ones); the first call in a process decides. Before the first compilation."""
    global _cache_chosen
    if _cache_chosen:
        return
    _cache_chosen = True
    import jax

    if not enabled or jax.config.jax_compilation_cache_dir:
        return
    path = compilation_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # a read-only home: run without the cache
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv=None) -> int:
    one_cpu_device_per_core()
    parser = build_parser()
    args = parser.parse_args(argv)
    use_compilation_cache(not args.no_cache)
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except _user_errors() as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"fivebar {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
