"""The compiled objective of a problem on the stable gain coordinates.

Gradients: six gains, so forward mode (one ``jvp`` per gain, vmapped) is several times
cheaper than reverse mode through the 1 kHz scan; ``forward_gradient`` gives it a custom VJP
so ``jax.grad`` and optax line searches use it. The objective and the residuals are functions
of ``stability.StableGainMap``'s unconstrained coordinates u (6,), +inf (or a constant
residual of cost ``OUTSIDE_COST``, 1e12) where the gains fail the traced sampled-data check;
``kernels`` compiles and caches them per problem.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import stability as st
from fivebar_jax.studies.tuning.cost import closed_loop_cost, residuals_and_summary
from fivebar_jax.studies.tuning.problem import LossWeights, TuningProblem
from fivebar_jax.traced import persistent_jit

def forward_gradient(f):
    """f: R^n -> R with a custom VJP that takes the gradient by forward mode (n jvps, vmapped):
    cheaper than reverse mode through a long scan when n is small."""

    @jax.custom_vjp
    def g(u):
        return f(u)

    def fwd(u):
        basis = jnp.eye(u.shape[0], dtype=u.dtype)
        value, grad = jax.vmap(lambda v: jax.jvp(f, (u,), (v,)), out_axes=(None, 0))(basis)
        return value, grad

    def bwd(grad, ct):
        return (ct * grad,)

    g.defvjp(fwd, bwd)
    return g



def stable_in_jit(gains: ctl.Gains, cfgs, min_decay_rate: float):
    """The sampled-data check per joint (2,) for every config in ``cfgs``, traced."""
    ok = jnp.ones(2, bool)
    for cfg in cfgs:
        ok = ok & st.sampled_data_stable_jnp(gains, cfg, min_decay_rate)
    return ok


def make_objective(problem: TuningProblem, gain_map: st.StableGainMap, cfgs,
                   min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE,
                   forward_mode: bool = True):
    """u (6,) -> cost of gain_map.to_gains(u); +inf where the gains fail the in-jit
    sampled-data check or the cost is not finite. Its jax.grad runs in forward mode unless
    forward_mode=False."""

    def objective(u):
        gains = gain_map.to_gains(u)
        ok = jnp.all(stable_in_jit(gains, cfgs, min_decay_rate))
        value = closed_loop_cost(gains, problem)
        return jnp.where(ok & jnp.isfinite(value), value, jnp.inf)

    return forward_gradient(objective) if forward_mode else objective


# the cost of the constant residual vector outside the region: far above any real cost, and
# read back as "outside" below half of it (the vector's squares sum to it only up to rounding)
OUTSIDE_COST = 1e12


def make_residuals(problem: TuningProblem, gain_map: st.StableGainMap, cfgs,
                   min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE,
                   with_saturation: bool = False):
    """u (6,) -> ``residual_vector``; outside the in-jit region (or non-finite) a constant
    vector of cost 1e12, so a least-squares step there fails. with_saturation: u -> (r, the
    largest count of saturated ticks of a rollout)."""

    def residuals(u):
        gains = gain_map.to_gains(u)
        r, summary = residuals_and_summary(gains, problem)
        ok = jnp.all(stable_in_jit(gains, cfgs, min_decay_rate)) & jnp.all(jnp.isfinite(r))
        r = jnp.where(ok, r, jnp.sqrt(OUTSIDE_COST / r.shape[0]))
        return (r, jnp.max(summary.saturated_ticks)) if with_saturation else r

    return residuals


def _lbfgs():
    import optax

    return optax.lbfgs(memory_size=10, linesearch=optax.scale_by_backtracking_linesearch(
        max_backtracking_steps=20, store_grad=False))


@dataclasses.dataclass(frozen=True)
class Kernels:
    """The jitted cost, gradient, residuals and Jacobian of one problem in one region, each
    taking u (and the loss weights, the only part of the problem that is an argument).

    The plants, the model and the references are compiled in as constants: with them as
    arguments XLA's forward-mode (vmapped jvp) code through the 1 kHz scan runs ~4x slower
    (measured: 1.1 s against 0.23 s for the Jacobian of the default problem on this CPU), the
    forward cost barely changes. ``kernels`` caches them, so runs on one problem (sweeps over
    weights, tests) compile once; all but lbfgs_update are ``fivebar_jax.traced.persistent_jit``, so a
    later process on the same problem reads their traced programs instead of tracing again.
    """

    value_and_grad: Any  # (u, weights) -> (cost, d cost / du), forward mode
    values: Any  # (us (n, 6), weights) -> costs (n,)
    residuals: Any  # (u, weights) -> r (N,), sum r^2 = cost (risk "mean")
    residuals_saturated: Any  # (u, weights) -> (r, saturated ticks of the worst rollout)
    jacobian: Any  # (u, weights) -> d r / du (N, 6), forward mode
    lbfgs_update: Any  # (u, opt_state, value, grad, weights) -> (update, state, line steps)


_KERNELS: dict = {}


def kernels(problem: TuningProblem, gain_map: st.StableGainMap, cfgs,
            min_decay_rate: float) -> Kernels:
    """Cached ``Kernels`` of ``problem`` in the region (``cached``)."""
    return cached("one process", problem, gain_map, cfgs, min_decay_rate,
                  lambda: _build(problem, gain_map, cfgs, min_decay_rate))


def cached(kind, problem: TuningProblem, gain_map, cfgs, min_decay_rate, build):
    """build()'s kernels of ``kind`` for (problem's plants, model, references and margin
    plants, by identity; its static settings; the region), built once: runs on one problem
    (sweeps over weights, tests) compile once."""
    key = (kind, id(problem.plants), id(problem.model), id(problem.references),
           id(problem.margin_plants), id(problem.omegas), problem.config, problem.risk,
           problem.cvar_alpha, problem.min_gain_margin, problem.min_phase_margin_deg, problem.weights.error,
           problem.n_plants, gain_map, tuple(cfgs), min_decay_rate)
    hit = _KERNELS.pop(key, None)
    if hit is not None:
        _KERNELS[key] = hit  # the most recently used last
        return hit[1]
    k = build()
    if len(_KERNELS) >= 8:  # keep the most recently used problems (and their constants)
        _KERNELS.pop(next(iter(_KERNELS)))
    # the entry holds the problem, so the ids in the key cannot be reused while cached
    _KERNELS[key] = (problem, k)
    return k


def _build(problem: TuningProblem, gain_map: st.StableGainMap, cfgs,
           min_decay_rate: float) -> Kernels:
    import optax

    def at(weights):
        return problem.replace(weights=weights)

    def objective(weights, forward_mode=True):
        return make_objective(at(weights), gain_map, cfgs, min_decay_rate, forward_mode)

    def lbfgs_update(u, opt_state, value, grad, weights):
        upd, opt_state = _lbfgs().update(grad, opt_state, u, value=value, grad=grad,
                                         value_fn=objective(weights, False))
        return upd, opt_state, optax.tree.get(opt_state, "info").num_linesearch_steps

    residuals = lambda w: make_residuals(at(w), gain_map, cfgs, min_decay_rate)  # noqa: E731

    def residuals_saturated(u, w):
        return make_residuals(at(w), gain_map, cfgs, min_decay_rate, with_saturation=True)(u)

    # what the kernels close over, for the traced programs' file names: the problem (its
    # weights are an argument) and the region
    constants = (problem.replace(weights=LossWeights(error=problem.weights.error)),
                 repr((gain_map, tuple(cfgs), min_decay_rate)))

    def value_and_grad(u, w):
        return jax.value_and_grad(objective(w))(u)

    def values(us, w):
        return jax.vmap(objective(w, False))(us)

    def jacobian(u, w):
        return jax.jacfwd(residuals(w))(u)

    return Kernels(
        value_and_grad=persistent_jit(value_and_grad, constants),
        values=persistent_jit(values, constants),
        residuals=persistent_jit(lambda u, w: residuals(w)(u), constants),
        residuals_saturated=persistent_jit(residuals_saturated, constants),
        jacobian=persistent_jit(jacobian, constants),
        lbfgs_update=jax.jit(lbfgs_update),
    )
