"""The gradient-free baseline: CMA-ES (pycma) on the same cost, coordinates and region as
``tune_gains``."""

from __future__ import annotations

import math
import time

import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import stability as st
from fivebar_jax.studies.tuning.problem import TuningProblem
from fivebar_jax.studies.tuning.region import _Recorder, _region

def tune_gains_cmaes(problem: TuningProblem, init: ctl.Gains | None = None,
                     bounds: st.GainBounds | None = None, sigma0: float = 1.0,
                     max_evaluations: int = 3000, popsize: int | None = None, seed: int = 0,
                     min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE,
                     tolfun: float = 1e-6, show_progress: bool = True):
    """CMA-ES (pycma) on the same cost and coordinates as ``tune_gains`` (the baseline);
    each generation's population is evaluated in one vmapped call. Returns (gains, report);
    report["history"] has one entry per evaluation, like tune_gains'."""
    import cma

    from fivebar_jax.progress import progress

    region = _region(problem, bounds, min_decay_rate)
    k = region.kernels(problem)
    init = ctl.Gains.paper_hardware() if init is None else init
    x0 = region.gain_map.from_gains(init)
    opts = {"seed": seed + 1, "maxfevals": max_evaluations, "tolfun": tolfun, "verbose": -9}
    if popsize:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0.tolist(), sigma0, opts)
    rec = _Recorder(region)
    bar = progress(total=max_evaluations, desc="cma-es", unit="eval",
                   disable=not show_progress)
    try:
        while not es.stop():
            xs = np.stack(es.ask())
            f = np.asarray(k.values(jnp.asarray(xs, problem.model.dtype), problem.weights))
            for x, v in zip(xs, f):
                rec.forward_evaluations += 1
                rec.add(x, float(v))
            es.tell(list(xs), [float(v) if math.isfinite(v) else 1e30 for v in f])
            bar.update(len(xs))
            bar.set_postfix(best=f"{rec.best[1]:.4g}" if rec.best else "-")
    finally:
        bar.close()
    if rec.best is None:
        raise ValueError("CMA-ES found no stable gains with a finite cost")
    gains = region.gains(rec.best[0])
    st.check_gains(gains, region.cfgs, min_decay_rate)
    return gains, {"loss": rec.best[1], "evaluations": len(rec.history),
                   "forward_evaluations": rec.forward_evaluations, "history": rec.history,
                   "wall_s": time.perf_counter() - rec.t0,
                   "stop": {k: str(v) for k, v in es.stop().items()}, "popsize": es.popsize,
                   "sigma0": sigma0}
