"""The differentiable closed-loop cost of gains on a ``TuningProblem``.

The cost of gains g is the mean (or CVaR, or the worst) over sampled plants s of the mean
over reference trajectories b of

    w_track * mean_t,j (e / q)^2                       tracking [encoder counts^2]
  + w_effort * mean_t,j (tau_applied / limit)^2          effort
  + w_sat * mean_t,j relu(|tau_cmd| / limit - 1)^2       saturation (soft)
  + w_int * mean_t,j (int_e / integral_limit)^2         integrator state
  + w_chatter * mean_t,j (d tau_sat / limit)^2           chatter (tick-to-tick change)

plus w_margin times the squared shortfall of each margin plant's joint-loop gain and phase
margins (``margin_residuals``), from one closed-loop ``rollout`` per (s, b): the plant
(``AnalyticPlant`` or ``DrivePlant`` with the plant params: friction, armature; robust: drawn
by ``montecarlo.Uncertainty``) driven by the discrete CTC of ``control/ctc.py`` with the
*user's* model params and ``ControllerConfig`` (the one the runtime will run: rate, encoder
quantisation, velocity estimate, delay). e = theta_ref - theta is the true joint error (or,
with error="end_effector", the path error of P in micrometres). q is the encoder resolution
of the model. The cost is a mean of squares, so ``residual_vector`` (whose squares sum to it
for risk "mean") gives Gauss-Newton its residuals.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import margins as mg
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim import rollout as ro
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.studies.tuning.problem import TuningProblem

MICRON = 1e-6
TERMS = ("tracking", "effort", "saturation", "integrator", "chatter")


def trajectory_residuals(plant: mc.UncertainPlant, model: FiveBarParams, gains: ctl.Gains,
                         reference, config: ctl.ControllerConfig, error: str = "joint"):
    """One rollout's normalised signals, each (T, 2), in ``TERMS`` order: tracking error
    e / q (or the path error of P in micrometres), tau_applied / limit,
    relu(|tau_cmd| / limit - 1), int_e / integral_limit, the tick-to-tick change of the
    saturated torque / limit (chatter; 0 at the first tick). Each cost term is the mean of
    the square of its signal. Returns (stacked signals (5, T, 2), summary)."""
    trace, summary = ro.rollout(plant, model, gains, reference, config, record=True)
    theta = trace.theta
    if error == "joint":
        e = (reference[0] - theta) / model.actuators.encoder_resolution
    else:
        e = (kin.forward_kinematics(plant.params, reference[0])
             - kin.forward_kinematics(plant.params, theta)) / MICRON
    lim = model.actuators.torque_limit
    dtau = jnp.concatenate([jnp.zeros_like(trace.tau_sat[:1]),
                            jnp.diff(trace.tau_sat, axis=0)])
    return jnp.stack([e, trace.tau_applied / lim,
                      jax.nn.relu(jnp.abs(trace.tau_cmd) / lim - 1.0),
                      trace.int_e / config.integral_limit, dtau / lim]), summary


def signals(gains: ctl.Gains, problem: TuningProblem):
    """``trajectory_residuals`` of every (plant, reference) pair: (S, B, 5, T, 2), summaries
    (S, B)."""

    def per_plant(plant):
        return jax.vmap(lambda ref: trajectory_residuals(plant, problem.model, gains, ref,
                                                         problem.config,
                                                         problem.weights.error))(
            problem.references)

    return jax.vmap(per_plant)(problem.plants)


def _weight_vector(problem: TuningProblem, dtype):
    w = problem.weights
    return jnp.asarray([w.tracking, w.effort, w.saturation, w.integrator, w.chatter], dtype)


def cost_terms(gains: ctl.Gains, problem: TuningProblem):
    """Unweighted terms (S, B, 5) (mean squares of the signals) and summaries (S, B)."""
    sig, summary = signals(gains, problem)
    return jnp.mean(sig**2, axis=(-2, -1)), summary


def loop_margins(gains: ctl.Gains, problem: TuningProblem):
    """(gain margin, phase margin [rad]) of each margin plant's joint loop, each (M, 2), read
    off the grid as ``margins.margins_from_response`` does (traced: piecewise smooth in the
    gains); inf where the grid has no crossing. None without margin plants."""
    if problem.margin_plants is None:
        return None
    kp, kv, ki = (jnp.broadcast_to(getattr(gains, k), (2,)) for k in ("kp", "kv", "ki"))
    c = jnp.stack([mg.controller_response(kp[j], kv[j], ki[j], problem.config, problem.omegas)
                   for j in range(2)])  # (2, N)
    loop = c[None] * problem.margin_plants  # (M, 2, N)
    mag = jnp.abs(loop)
    phase = jnp.unwrap(jnp.angle(loop), axis=-1)
    inf = jnp.asarray(jnp.inf, mag.dtype)
    # gain crossovers: |L| = 1
    d = mag - 1.0
    cross = d[..., :-1] * d[..., 1:] <= 0
    t = d[..., :-1] / jnp.where(cross, d[..., :-1] - d[..., 1:], 1.0)
    ph = phase[..., :-1] + t * (phase[..., 1:] - phase[..., :-1])
    pm = jnp.mod(ph + jnp.pi, 2 * jnp.pi)
    pm = jnp.where(pm > jnp.pi, pm - 2 * jnp.pi, pm)
    phase_margin = jnp.min(jnp.where(cross, pm, inf), axis=-1)
    # phase crossovers: the phase passes -180 deg (mod 360) where |L| < 1
    sh = (phase + jnp.pi) / (2 * jnp.pi)
    fl = jnp.floor(sh)
    pc = fl[..., 1:] != fl[..., :-1]
    k = jnp.maximum(fl[..., :-1], fl[..., 1:])
    t2 = (k - sh[..., :-1]) / jnp.where(pc, sh[..., 1:] - sh[..., :-1], 1.0)
    m = mag[..., :-1] + t2 * (mag[..., 1:] - mag[..., :-1])
    gain_margin = jnp.min(jnp.where(pc & (m < 1.0), 1.0 / m, inf), axis=-1)
    return gain_margin, phase_margin


def margin_residuals(gains: ctl.Gains, problem: TuningProblem):
    """sqrt(w_margin) times relu(log(min gain margin / gain margin)) and relu(1 - phase
    margin / min phase margin), per margin plant and joint, flat (4 M,) (empty without margin
    plants): the penalty that keeps the loops' margins."""
    margins = loop_margins(gains, problem)
    if margins is None:
        return jnp.zeros(0, problem.model.dtype)
    gm, pm = margins
    pm_min = math.radians(problem.min_phase_margin_deg)
    gm_short = jax.nn.relu(math.log(problem.min_gain_margin) - jnp.log(gm))
    pm_short = jax.nn.relu(1.0 - pm / pm_min)
    return jnp.sqrt(problem.weights.margin) * jnp.concatenate([gm_short.reshape(-1),
                                                              pm_short.reshape(-1)])


def residual_vector(gains: ctl.Gains, problem: TuningProblem):
    """Flat residuals r with sum(r^2) = the cost for risk = "mean" (for Gauss-Newton)."""
    return residuals_and_summary(gains, problem)[0]


def signal_residuals(gains: ctl.Gains, problem: TuningProblem):
    """The rollouts' part of ``residual_vector``: the weighted signals, flat (S B 5 T 2,)
    in (plant, reference, term, tick, joint) order, each scaled by 1 / sqrt(n_plants B T 2);
    and the summaries (S, B)."""
    sig, summary = signals(gains, problem)
    s, b, _, t, j = sig.shape
    n = s if problem.n_plants is None else problem.n_plants
    scale = jnp.sqrt(_weight_vector(problem, sig.dtype) / (n * b * t * j))
    return (sig * scale[:, None, None]).reshape(-1), summary


def residuals_and_summary(gains: ctl.Gains, problem: TuningProblem):
    """(``residual_vector``: ``signal_residuals`` then ``margin_residuals``, the rollouts'
    summaries (S, B))."""
    r, summary = signal_residuals(gains, problem)
    return jnp.concatenate([r, margin_residuals(gains, problem).astype(r.dtype)]), summary


def cvar(values, alpha: float):
    """Mean of the worst (1 - alpha) fraction of ``values`` (1-D); alpha = 0 is the mean."""
    n = values.shape[0]
    k = max(1, int(math.ceil((1.0 - alpha) * n)))
    return jnp.mean(jnp.sort(values)[n - k:])


def plant_costs(gains: ctl.Gains, problem: TuningProblem):
    """Each plant's weighted cost, the mean over the references of its terms (S,)."""
    terms, _ = cost_terms(gains, problem)
    return jnp.mean(terms @ _weight_vector(problem, terms.dtype), axis=1)


def risk_of(per_plant, problem: TuningProblem):
    """The problem's risk (mean, CVaR or the worst) of the plants' costs (S,)."""
    if problem.risk == "cvar":
        return cvar(per_plant, problem.cvar_alpha)
    if problem.risk == "worst":
        return jnp.max(per_plant)
    return jnp.mean(per_plant)


def closed_loop_cost(gains: ctl.Gains, problem: TuningProblem):
    """Scalar cost of ``gains`` on the problem (see the module docstring)."""
    penalty = jnp.sum(margin_residuals(gains, problem) ** 2)
    return risk_of(plant_costs(gains, problem), problem) + penalty
