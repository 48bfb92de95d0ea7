"""Peak memory of ``fivebar identify`` on a long generated log.

    python benchmarks/bench_identify_memory.py --rows 10000000 [--dir /tmp/identify_memory]

Writes a log of ``--rows`` rows (t, theta2, theta5, tau2, tau5 at 1 kHz, ``%.10g``: a
generated 8 s closed-loop run, ``generate.generate_logs``, repeated) into ``--dir`` (not
removed: about 38 bytes a row), then runs ``fivebar identify`` on it in a fresh process and
prints the growth of its peak resident memory (``VmHWM`` of ``/proc/self/status``) over the
process after its imports, and the wall time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

MEASURE = """
import sys, time
import jax
jax.config.update("jax_enable_x64", True)
import fivebar_jax.identification.pipeline
from fivebar_jax.cli import main
def peak_mb():  # VmHWM: ru_maxrss would carry the parent's high-water mark over fork and exec
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
before = peak_mb()
start = time.perf_counter()
rc = main.main(["identify", sys.argv[1], "--out", sys.argv[2], "--force"])
after = peak_mb()
print(f"rc {rc}: imports {before:.0f} MB, peak {after:.0f} MB, growth {after - before:.0f} MB, "
      f"{time.perf_counter() - start:.0f} s")
"""


def write_long_log(path, rows: int) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.identification.generate import generate_logs, write_repeated_log

    run = generate_logs(os.path.join(os.path.dirname(path), "run"), n_runs=1, duration=8.0,
                        seed=0)[0]
    write_repeated_log(path, rows, run)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--dir", default="/tmp/identify_memory")
    args = ap.parse_args()
    os.makedirs(args.dir, exist_ok=True)
    path = os.path.join(args.dir, f"log_{args.rows}.csv")
    if not os.path.exists(path):
        write_long_log(path, args.rows)
    out = os.path.join(args.dir, "out", "params.json")
    res = subprocess.run([sys.executable, "-c", MEASURE, path, out], capture_output=True,
                         text=True, check=False)
    print(f"{args.rows} rows: " + (res.stdout.strip().splitlines() or [""])[-1])
    if res.returncode:
        sys.exit(res.stderr[-2000:])


if __name__ == "__main__":
    main()
