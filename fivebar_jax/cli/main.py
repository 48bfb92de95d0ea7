"""The ``fivebar`` command line.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``; this file only maps names to modules (imported lazily, so
``fivebar --help`` stays fast). Errors the user can fix (bad files, bad values, unreachable
targets) end with a one-line ``fivebar <cmd>: error: ...`` and exit code 2; Ctrl-C ends with
``fivebar <cmd>: interrupted`` and exit code 130, SIGTERM with ``fivebar <cmd>: interrupted
(SIGTERM)`` and exit code 143 (128 + the signal's number). A command that writes lists its
outputs (``outputs(args)``): one that exists is refused unless ``--force``; the command runs
on arguments whose output paths point into a temporary folder beside each output, renamed
into place when it succeeds (``io.outputs``: all the new outputs, or the old ones as they
were and no temporary folder). Compiled XLA
programs are kept in JAX's persistent compilation cache (``compilation_cache_dir``; global
option ``--no-cache`` to skip it), so a command's second run skips most of its compilation.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading

from fivebar_jax import interrupts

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

    return (UserError, ParamsError, KinematicsError, FileNotFoundError, ValueError, OSError)


def _one_line(exc) -> str:
    if isinstance(exc, OSError) and exc.strerror and not isinstance(exc, FileNotFoundError):
        where = f"{exc.filename}: " if exc.filename else ""
        return where + exc.strerror
    if isinstance(exc, FileNotFoundError) and exc.filename:
        return f"{exc.filename}: no such file"
    text = str(exc)
    return text.splitlines()[0] if text.strip() else type(exc).__name__


FORCE_HELP = ("replace outputs that exist (default: refuse them); the old ones are deleted "
              "only once every new one is written")


class OneLineParser(argparse.ArgumentParser):
    """A usage error is one line too (``fivebar CMD: error: ...``, exit 2); --help still
    shows the usage."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from fivebar_jax import __version__

    parser = OneLineParser(prog="fivebar", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fivebar {__version__}")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not use the persistent compilation cache (default: "
                             "$XDG_CACHE_HOME/fivebar-jax/jax, ~/.cache/fivebar-jax/jax)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        if hasattr(mod, "outputs"):
            p.add_argument("--force", action="store_true", help=FORCE_HELP)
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


def _argument_strings(args):
    """(name, value) of every string among the command-line values (list items one by one)."""
    for key, v in vars(args).items():
        for x in v if isinstance(v, list) else [v]:
            if isinstance(x, str):
                yield key, x


def _refuse_an_output_that_is_an_input(args, outputs) -> None:
    """ValueError when an output path is also the value of another argument (``--prior
    p.json --out p.json``, a log given as --out): the run would read its own staged,
    not-yet-written output."""
    out = {os.path.abspath(str(p)) for p in outputs if p is not None}
    given: dict[str, list[str]] = {}
    for key, x in _argument_strings(args):
        if key != "command" and not key.startswith("_") and os.path.abspath(x) in out:
            given.setdefault(os.path.abspath(x), []).append(key)
    for path, keys in given.items():
        if len(keys) > 1:
            names = " and ".join("--" + k.replace("_", "-") for k in keys)
            raise ValueError(f"{os.path.relpath(path)} is given to {names}: an output cannot "
                             "also be an input; write it to another path")


def _given_paths(args, outputs) -> list[str]:
    """The existing paths among the command-line values, other than the outputs: what the
    command reads."""
    out = {os.path.abspath(str(p)) for p in outputs if p is not None}
    return [x for _, x in _argument_strings(args)
            if os.path.lexists(x) and os.path.abspath(x) not in out]


def _interrupt_line(exc) -> tuple[str, int]:
    """(what follows "fivebar CMD: ", exit code) of an interrupt."""
    signum = getattr(exc, "signum", signal.SIGINT)
    if signum == signal.SIGINT:
        return "interrupted", 128 + signal.SIGINT
    return f"interrupted ({signal.Signals(signum).name})", 128 + signum


_depth = 0  # main() inside main() (the pipeline's stages): Ctrl-C goes up to the outer one


def main(argv=None) -> int:
    global _depth
    one_cpu_device_per_core()
    parser = build_parser()
    args = parser.parse_args(argv)
    _depth += 1
    # SIGTERM (a service manager, `kill`, a cluster's scheduler) ends the command as Ctrl-C
    # does: outputs rolled back, one line. Both go through interrupts.on_signal, which keeps
    # an interrupt that Python dropped inside a callback for the next progress step. Left
    # alone where the caller chose other handlers.
    old_handlers = {}
    if _depth == 1 and threading.current_thread() is threading.main_thread():
        interrupts.clear()
        for s, default in ((signal.SIGTERM, signal.SIG_DFL),
                           (signal.SIGINT, signal.default_int_handler)):
            if signal.getsignal(s) is default:
                old_handlers[s] = signal.signal(s, interrupts.on_signal)
    try:
        use_compilation_cache(not args.no_cache)
        from fivebar_jax.io.outputs import OutputTransaction

        module = importlib.import_module(args._module)
        paths = module.outputs(args) if hasattr(module, "outputs") else []
        _refuse_an_output_that_is_an_input(args, paths)
        with OutputTransaction(paths, getattr(args, "force", False),
                               _given_paths(args, paths)) as outputs:
            code = int(module.run(outputs.redirect(args)) or 0)
            # an interrupt Python dropped after the command's last progress step: the run
            # was asked to stop, so its outputs are rolled back as for any other interrupt
            interrupts.raise_if_interrupted()
            if code != 0:
                outputs.fail()
        return code
    except _user_errors() as exc:
        print(f"fivebar {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        if _depth > 1:
            raise
        interrupts.clear()
        what, code = _interrupt_line(exc)
        print(f"fivebar {args.command}: {what}", file=sys.stderr)
        if argv is None:  # the command line, not a caller in Python
            for s in (signal.SIGINT, signal.SIGTERM):  # a second one: no traceback instead
                signal.signal(s, signal.SIG_IGN)
            # XLA's compiler and runtime threads may still run what the interrupt cut short;
            # the interpreter's shutdown can then crash (SIGSEGV) instead of exiting 130.
            # The outputs are already rolled back: leave at once.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        return code
    finally:
        for s, handler in old_handlers.items():
            signal.signal(s, handler)
        _depth -= 1


if __name__ == "__main__":
    sys.exit(main())
