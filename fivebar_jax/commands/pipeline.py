"""``fivebar pipeline``: the whole job on the built-in virtual robot.

Stages, in the data flow logs -> params -> gains -> report/export:
  1. simulate logged runs of the virtual robot            (available)
  2. identify friction and inertia from the logs           (to come: identification issue)
  3. tune Kp/Kv/Ki by gradients                            (to come: tuning issue)
  4. Monte Carlo robustness check                          (to come: tuning issue)
  5. export the gain file, run the C runtime on it         (to come: export issue)
"""

from __future__ import annotations

import os
from types import SimpleNamespace


def add_arguments(p):
    p.add_argument("--out", default="runs/pipeline", help="output folder (default %(default)s)")


def run(args) -> int:
    from fivebar_jax.commands import simulate

    sim_args = SimpleNamespace(
        out=os.path.join(args.out, "simulate"), trajectory="circle", period=4.0,
        diameter=0.1, center=(0.0775, 0.35), ramp=1.0, start=None, end=None, duration=8.0,
        gains=None, kp=(100.0, 100.0), kv=(500.0, 500.0), ki=(10.0, 10.0),
        plant_params="virtual", model_params="paper", integrator="rk4", substeps=4,
        rate=1000.0, quantize=True, velocity_cutoff=None, delay=0)
    print("[1/5] simulate a logged run of the virtual robot (paper's hardware gains)")
    simulate.run(sim_args)
    print("stages still to come: [2/5] identify, [3/5] tune, [4/5] Monte Carlo, "
          "[5/5] export + C runtime")
    return 0
