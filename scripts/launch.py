"""Run a ``fivebar`` command as one JAX distributed job of several processes.

The commands that spread their work over the processes (``SPREAD``): ``montecarlo`` (its
rollouts) and ``tune`` (its --samples plants, gauss-newton or adam). On this host, N local
processes (each with its own CPU devices, or its GPUs), then process 0's outputs equal those
of one process (Monte Carlo: the statistics; tune: the gains, to round-off):

    python scripts/launch.py --processes 4 -- montecarlo \\
        --params params.json --gains gains.json --n 100000 --out runs/mc
    python scripts/launch.py --processes 4 -- tune \\
        --params params.json --samples 64 --out runs/gains.json

One process of a job spread over hosts (start it on every host, process ids 0..N-1; process 0's
host serves the coordinator):

    python scripts/launch.py --coordinator host0:1234 --num-processes 2 --process-id 0 -- \\
        montecarlo --params params.json --gains gains.json --n 1000000 --out runs/mc

Everything after ``--`` is the ``fivebar`` command line; every process must see the same files.
Only process 0 writes outputs. Exit status: the highest of the processes' exit codes, those
ended by a signal counting only when no process exited with a code (a local job stops every
process once one fails: the others would wait for it in a collective, or abort). Ctrl-C or
SIGTERM to a local job's launcher goes to each process once (each rolls its outputs back and
exits 130 / 143; a SIGHUP goes on as SIGTERM); those still running after ``GRACE_S`` are
killed.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
import traceback

SPREAD = ("montecarlo", "tune")  # the fivebar commands that spread over the processes
GRACE_S = 30.0  # after Ctrl-C / SIGTERM, how long the local processes have to roll back [s]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_process(coordinator: str, num_processes: int, process_id: int, argv,
                cpu_devices: int | None) -> int:
    """This process's part of the job: devices, the distributed runtime, the command
    (``argv``: the fivebar command line)."""
    if cpu_devices:
        flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count")]
        os.environ["XLA_FLAGS"] = " ".join(
            flags + [f"--xla_force_host_platform_device_count={cpu_devices}"])
    from fivebar_jax.studies import distributed

    distributed.initialize(coordinator, num_processes, process_id)
    from fivebar_jax.cli import main as cli

    try:
        code = cli.main(list(argv))
    except BaseException:  # noqa: BLE001 (a crash: its traceback, then the exit below)
        traceback.print_exc()
        code = 1
    if code != 0:
        # the distributed runtime's exit waits for every process at a barrier, where the
        # others, waiting for this one in a collective, never arrive: leave at once
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def launch_local(processes: int, argv, cpu_devices: int | None, timeout: float | None) -> int:
    """Start ``processes`` copies of this script on this host and wait for all of them."""
    coordinator = f"127.0.0.1:{_free_port()}"
    procs: list[subprocess.Popen] = []
    stopped: list[tuple[int, float]] = []  # (signal, when) of the first Ctrl-C / SIGTERM
    signalled: set[int] = set()

    def pass_on():
        signum = stopped[0][0]
        for p in procs:  # a closed terminal's SIGHUP: the processes roll back as on SIGTERM
            if p.pid not in signalled and p.poll() is None:
                signalled.add(p.pid)
                p.send_signal(signal.SIGTERM if signum == signal.SIGHUP else signum)

    def forward(signum, frame):
        if not stopped:
            stopped.append((signum, time.monotonic()))
            pass_on()

    # installed before the processes start: they then begin with the default dispositions (a
    # handler is reset at exec, an inherited "ignore", as in a background job, would stay)
    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    deadline = None if timeout is None else time.monotonic() + timeout
    timed_out = False
    codes: list = []
    try:
        for i in range(processes):
            cmd = [sys.executable, os.path.abspath(__file__), "--coordinator", coordinator,
                   "--num-processes", str(processes), "--process-id", str(i)]
            if cpu_devices:
                cmd += ["--cpu-devices", str(cpu_devices)]
            # a session of its own: a terminal's Ctrl-C reaches the launcher only, which
            # passes it on once (twice, a process would break off its rollback)
            procs.append(subprocess.Popen(cmd + ["--", *argv], start_new_session=True))
            if stopped:  # a signal came while the processes started
                pass_on()
        while True:
            codes = [p.poll() for p in procs]
            if None not in codes:
                break
            if stopped:  # the processes roll back: wait for them, up to GRACE_S
                if time.monotonic() > stopped[0][1] + GRACE_S:
                    break
            elif any(codes):  # one failed
                break
            elif deadline is not None and time.monotonic() > deadline:
                timed_out = True
                break
            time.sleep(0.1)
    finally:
        for p in procs:  # one failed or timed out: the others would wait for it forever
            if p.poll() is None:
                p.kill()
                p.wait()
        for s, handler in old.items():
            signal.signal(s, handler)
    if stopped:
        return 128 + stopped[0][0]
    # the codes seen before the kill (those killed count for nothing). A process that exited
    # with a code tells the cause; one a signal ended (128 + k, as in the shell) counts only
    # when none did: a process aborts by itself once another has left the job
    exited = [c for c in codes if c is not None and c > 0]
    signalled_codes = [128 - c for c in codes if c is not None and c < 0]
    return max([int(timed_out)] + (exited or signalled_codes))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--" in argv:
        cut = argv.index("--")
        own, rest = argv[:cut], argv[cut + 1:]
    else:
        own, rest = argv, []
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, help="local processes to start on this host")
    ap.add_argument("--coordinator", help="host:port of process 0 (a job over several hosts)")
    ap.add_argument("--num-processes", type=int, help="processes of the job, all hosts")
    ap.add_argument("--process-id", type=int, help="this process's id in the job")
    ap.add_argument("--cpu-devices", type=int, default=1,
                    help="XLA CPU devices per process (default 1; GPUs are unaffected)")
    ap.add_argument("--timeout", type=float, help="seconds to wait for the local processes")
    args = ap.parse_args(own)
    command = next((a for a in rest if not a.startswith("-")), None)  # after fivebar's options
    if command not in SPREAD:
        ap.error(f"after -- give the fivebar command line, one of {', '.join(SPREAD)}")
    if args.processes is not None:
        if args.processes < 1 or args.coordinator is not None:
            ap.error("--processes N (N >= 1) starts a local job; leave out --coordinator")
        return launch_local(args.processes, rest, args.cpu_devices, args.timeout)
    if None in (args.coordinator, args.num_processes, args.process_id):
        ap.error("give --processes N, or --coordinator, --num-processes and --process-id")
    return run_process(args.coordinator, args.num_processes, args.process_id, rest,
                       args.cpu_devices)


if __name__ == "__main__":
    sys.exit(main())
