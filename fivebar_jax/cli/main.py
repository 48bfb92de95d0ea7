"""The ``fivebar`` command line.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``; this file only maps names to modules (imported lazily, so
``fivebar --help`` stays fast). Errors the user can fix (bad files, bad values, unreachable
targets) end with a one-line ``fivebar <cmd>: error: ...`` and exit code 2.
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


def main(argv=None) -> int:
    one_cpu_device_per_core()
    parser = build_parser()
    args = parser.parse_args(argv)
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except _user_errors() as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"fivebar {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
