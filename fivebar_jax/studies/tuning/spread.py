"""The tuner's kernels for a problem whose plants are spread over several JAX processes.

Under ``jax.distributed`` (``studies.distributed``) each process compiles the kernels of its
``distributed.share`` of the S sampled plants (the references and margin plants whole) and
evaluates them; ``distributed.stack`` (an all-gather) hands every process every share, and
the host puts the pieces together as one process would have computed them:

- residuals and Jacobian (Gauss-Newton): the plants' residual rows in plant order (the rows
  are plant-major, each scaled by the whole problem's S), then the margin residuals, which
  every process computes alike; the constant vector of cost 1e12 where any piece is not
  finite or the gains fail the traced sampled-data check, as ``kernels.make_residuals``;
- cost and gradient (Adam): the plants' costs (S,) and their forward-mode gradients (S, 6),
  combined by ``cost.risk_of`` (mean, CVaR, the worst) and its vector-Jacobian product, plus
  the margin penalty; +inf (and a zero gradient) outside the region, as
  ``kernels.make_objective``.

Every process then runs the same host optimiser on the same numbers, so every process takes
the same step; the gathered gains are compared at every evaluation, and a process that drifted
away (different host arithmetic) stops the job with an error instead of tuning on its own.
A share of one plant batch differs from the whole batch in XLA's vectorised arithmetic only
by round-off. L-BFGS and the CMA-ES baseline evaluate the cost inside one compiled update or
per population: they run on one process.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import stability as st
from fivebar_jax.studies import distributed
from fivebar_jax.studies.tuning.cost import (margin_residuals, plant_costs, risk_of,
                                             signal_residuals)
from fivebar_jax.studies.tuning.kernels import OUTSIDE_COST, cached, stable_in_jit
from fivebar_jax.studies.tuning.problem import LossWeights, TuningProblem
from fivebar_jax.traced import persistent_jit


def local_problem(problem: TuningProblem, process_id: int | None = None,
                  num_processes: int | None = None) -> TuningProblem:
    """This process's share of ``problem``'s plants (``distributed.share``), the rest whole;
    its residuals keep the whole problem's scale (n_plants = S)."""
    s = int(np.asarray(problem.plants.extra_delay).shape[0])
    idx = distributed.share(s, process_id, num_processes)
    plants = jax.tree.map(lambda x: jnp.asarray(x)[idx], problem.plants)
    return problem.replace(plants=plants, n_plants=s)


@dataclasses.dataclass(frozen=True)
class SpreadKernels:
    """``kernels.Kernels``' residuals_saturated, jacobian and value_and_grad (same arguments,
    same results to round-off) of a problem spread over the processes. Every process must
    call them in the same order with the same u (collectives)."""

    n_plants: int  # S of the whole problem
    share: int  # plants per process (the last shares padded)
    dtype: Any
    local: dict  # the jitted pieces of this process's share (``spread_kernels``)
    problem: TuningProblem  # the whole problem (risk, weights' static part)

    def _stack(self, u, tree):
        """Every process's ``tree``, stacked; a RuntimeError unless every process is at u."""
        tree = distributed.stack({"u": np.asarray(u), **jax.tree.map(np.asarray, tree)})
        if not np.all(tree["u"] == tree["u"][:1]):
            raise RuntimeError("the processes of the job evaluate different gains (their "
                               "host arithmetic differs): run the tuner on one process")
        return tree

    def _residuals(self, u, w):
        rows, margin, stable, saturated = self.local["residual_parts"](u, w)
        g = self._stack(u, {"rows": rows, "stable": stable, "saturated": saturated})
        per_plant = g["rows"].shape[1] // self.share
        r = np.concatenate([g["rows"].reshape(-1)[:self.n_plants * per_plant],
                            np.asarray(margin)])
        ok = bool(np.all(g["stable"])) and bool(np.all(np.isfinite(r)))
        return r, ok, g["saturated"].max()

    def residuals_saturated(self, u, w: LossWeights):
        """(r (N,), the largest count of saturated ticks of a rollout)."""
        r, ok, saturated = self._residuals(u, w)
        if not ok:
            r = np.full_like(r, np.sqrt(OUTSIDE_COST / r.shape[0]))
        return r, saturated

    def residuals(self, u, w: LossWeights):
        return self.residuals_saturated(u, w)[0]

    def jacobian(self, u, w: LossWeights):
        """d r / du (N, 6) (zero outside the region, where r is constant)."""
        (j_rows, j_margin), (finite, stable) = self.local["jacobian_parts"](u, w)
        g = self._stack(u, {"rows": j_rows, "finite": finite, "stable": stable})
        per_plant = g["rows"].shape[1] // self.share
        jac = np.concatenate([g["rows"].reshape(-1, j_rows.shape[-1])[
            :self.n_plants * per_plant], np.asarray(j_margin)])
        ok = bool(np.all(g["stable"])) and bool(np.all(g["finite"]))
        return jac if ok else np.zeros_like(jac)

    def value_and_grad(self, u, w: LossWeights):
        """(cost, d cost / du (6,)): +inf and a zero gradient outside the region."""
        (costs, penalty, stable), (d_costs, d_penalty) = self.local["cost_parts"](u, w)
        g = self._stack(u, {"costs": costs, "d_costs": d_costs, "stable": stable})
        c = jnp.asarray(g["costs"].reshape(-1)[:self.n_plants])
        dc = g["d_costs"].reshape(-1, d_costs.shape[-1])[:self.n_plants]
        risk, vjp = jax.vjp(lambda x: risk_of(x, self.problem), c)
        value = float(risk) + float(penalty)
        if not (np.all(g["stable"]) and np.isfinite(value)):
            return jnp.asarray(np.inf, self.dtype), jnp.zeros(d_penalty.shape, self.dtype)
        grad = np.asarray(vjp(jnp.ones((), c.dtype))[0]) @ dc + np.asarray(d_penalty)
        return jnp.asarray(value, self.dtype), jnp.asarray(grad, self.dtype)

    def values(self, us, w):
        raise ValueError("the CMA-ES baseline runs on one process")

    def lbfgs_update(self, *args):
        raise ValueError("optimizer 'lbfgs' runs on one process (its line search evaluates "
                         "the cost inside one compiled update); use gauss-newton or adam")


def spread_kernels(problem: TuningProblem, gain_map: st.StableGainMap, cfgs,
                   min_decay_rate: float) -> SpreadKernels:
    """The ``SpreadKernels`` of ``problem`` (whole) over this job's processes, cached as
    ``kernels.kernels``; this process's share compiled in as constants, as there."""
    return cached(f"process {jax.process_index()} of {jax.process_count()}", problem,
                  gain_map, cfgs, min_decay_rate,
                  lambda: _build(problem, gain_map, cfgs, min_decay_rate))


def _build(problem, gain_map, cfgs, min_decay_rate) -> SpreadKernels:
    local = local_problem(problem)
    share = int(np.asarray(local.plants.extra_delay).shape[0])

    def at(w):
        return local.replace(weights=w)

    def residual_parts(u, w):
        gains = gain_map.to_gains(u)
        rows, summary = signal_residuals(gains, at(w))
        margin = margin_residuals(gains, at(w)).astype(rows.dtype)
        stable = jnp.all(stable_in_jit(gains, cfgs, min_decay_rate))
        return rows, margin, stable, jnp.max(summary.saturated_ticks)

    def jacobian_parts(u, w):
        def f(u):
            rows, margin, stable, _ = residual_parts(u, w)
            finite = jnp.all(jnp.isfinite(rows)) & jnp.all(jnp.isfinite(margin))
            return (rows, margin), (finite, stable)

        return jax.jacfwd(f, has_aux=True)(u)

    def cost_parts(u, w):
        def f(u):
            gains = gain_map.to_gains(u)
            costs = plant_costs(gains, at(w))
            penalty = jnp.sum(margin_residuals(gains, at(w)) ** 2)
            return (costs, penalty), jnp.all(stable_in_jit(gains, cfgs, min_decay_rate))

        # forward mode, one jvp per coordinate of u (``kernels.forward_gradient``'s reason)
        basis = jnp.eye(u.shape[0], dtype=u.dtype)
        (values, stable), tangents = jax.vmap(
            lambda v: _jvp_aux(f, u, v), out_axes=((None, None), 0))(basis)
        costs, penalty = values
        d_costs, d_penalty = tangents
        return (costs, penalty, stable), (jnp.moveaxis(d_costs, 0, -1), d_penalty)

    constants = (local.replace(weights=LossWeights(error=local.weights.error)),
                 repr((gain_map, tuple(cfgs), min_decay_rate)))
    jitted = {name: persistent_jit(fn, constants) for name, fn in
              (("residual_parts", residual_parts), ("jacobian_parts", jacobian_parts),
               ("cost_parts", cost_parts))}
    return SpreadKernels(n_plants=local.n_plants, share=share, dtype=problem.model.dtype,
                         local=jitted, problem=problem)


def _jvp_aux(f, u, v):
    """((f's values, aux), tangents of the values) of f: u -> (values, aux)."""
    values, tangents, aux = jax.jvp(f, (u,), (v,), has_aux=True)
    return (values, aux), tangents
