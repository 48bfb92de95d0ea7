"""Gain tuning: a differentiable closed-loop cost, optimised on a stable parametrisation.

The cost of gains g is the mean (or CVaR) over sampled plants s of the mean over reference
trajectories b of

    w_track * mean_t,j (e / q)^2                       tracking [encoder counts^2]
  + w_effort * mean_t,j (tau_applied / limit)^2          effort
  + w_sat * mean_t,j relu(|tau_cmd| / limit - 1)^2       saturation (soft)
  + w_int * mean_t,j (int_e / integral_limit)^2         integrator state

from one closed-loop ``rollout`` per (s, b): the plant (``AnalyticPlant`` with the plant
params: friction, armature; robust: drawn by ``montecarlo.Uncertainty``) driven by the
discrete CTC of ``control/ctc.py`` with the *user's* model params and ``ControllerConfig`` (the
one the runtime will run: rate, encoder quantisation, velocity estimate, delay).
e = theta_ref - theta is the true joint error (or, with error="end_effector", the path error of
P in micrometres). q is the encoder resolution of the model.

Gradients: six gains, so forward mode (one ``jvp`` per gain, vmapped) is several times
cheaper than reverse mode through the 1 kHz scan; ``forward_gradient`` gives it a custom VJP
so ``jax.grad`` and optax line searches use it. The cost is a mean of squares, so the same
forward pass also gives the Jacobian of its residuals for Gauss-Newton. Optimisers, all on
``stability.StableGainMap``'s unconstrained coordinates (inside the bounds and the
continuous region with a decay margin at every step): Gauss-Newton (scipy's trust-region
least squares with that Jacobian), optax Adam, optax L-BFGS. Every iterate is checked at the
controller's sample rate and the best iterate that passes is returned. CMA-ES (pycma) on the
same cost and coordinates is the gradient-free baseline.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import margins as mg
from fivebar_jax.model import kinematics as kin
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.sim import rollout as ro
from fivebar_jax.control import stability as st
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass, static_field
from fivebar_jax.sim.plants.drive import make_plant

DEFAULT_PERIODS = (3.0, 4.0, 5.0, 6.0)  # s, the paper's circle at these periods
MICRON = 1e-6


@pytree_dataclass
class LossWeights:
    """Weights of the cost's terms (see the module docstring), a pytree (so changing them
    does not recompile); error: "joint" or "end_effector" (static)."""

    tracking: Any = 1.0
    effort: Any = 0.1
    saturation: Any = 100.0
    integrator: Any = 0.01
    chatter: Any = 10.0
    margin: Any = 1000.0
    error: str = static_field("joint")

    def __post_init__(self):
        for name in ("tracking", "effort", "saturation", "integrator", "chatter", "margin"):
            w = getattr(self, name)
            if isinstance(w, (int, float)) and not (w >= 0 and math.isfinite(w)):
                raise ValueError(f"LossWeights.{name} must be finite and >= 0, got {w}")
        if self.error not in ("joint", "end_effector"):
            raise ValueError(f"LossWeights.error must be 'joint' or 'end_effector', "
                             f"got {self.error!r}")

    def to_dict(self) -> dict:
        return {"tracking": float(self.tracking), "effort": float(self.effort),
                "saturation": float(self.saturation), "integrator": float(self.integrator),
                "chatter": float(self.chatter), "margin": float(self.margin),
                "error": self.error}


@pytree_dataclass
class TuningProblem:
    """A batch of S plants x B references to evaluate gains on (a pytree).

    plants: ``montecarlo.UncertainPlant`` with a leading S axis on its leaves; references:
    (theta, omega, alpha), each (B, T, 2). margin_plants: None, or the plant part P(e^{j w dt})
    (complex (M, 2, N), ``margins.plant_response``) of M plants' joints on the frequency grid
    ``omegas`` (N,): the cost then penalises each joint loop's gain margin below
    ``min_gain_margin`` and phase margin below ``min_phase_margin_deg`` (``loop_margins``).
    """

    plants: Any
    model: FiveBarParams
    references: Any
    config: ctl.ControllerConfig
    weights: LossWeights = LossWeights()
    margin_plants: Any = None
    omegas: Any = None
    risk: str = static_field("mean")
    cvar_alpha: float = static_field(0.8)
    min_gain_margin: float = static_field(2.0)
    min_phase_margin_deg: float = static_field(40.0)


def paper_circles(p: FiveBarParams, periods=DEFAULT_PERIODS, duration: float = 3.0,
                  rate_hz: float = 1000.0, ramp: float = 1.0, **circle_kw):
    """The paper's circle at each period, from rest (``ramp`` s speed-up), over ``duration`` s:
    a reference batch (theta, omega, alpha), each (len(periods), T, 2)."""
    t = tr.ticks(duration, rate_hz)
    trajs = [tr.circle(p, t, period=float(T), ramp=ramp, **circle_kw) for T in periods]
    for traj in trajs:
        tr.check_trajectory(p, traj)
    return tuple(jnp.stack([traj.reference[k] for traj in trajs]) for k in range(3))


def encoder_phases(references, resolution, k: int):
    """The reference batch repeated at k offsets of the encoder's count grid: copy i has
    theta_ref + (i / k) q (q = resolution, (2,) [rad]); omega and alpha are unchanged. Returns
    (theta, omega, alpha), each (k B, T, 2), copy-major.

    Where the counts fall relative to the path is unknown on the robot below one count, and
    with a quantised encoder it makes the cost of gains rough at the scale of a few % (one
    rounding more or less over the run). Averaging over k phases gives the expected cost over
    that offset and smooths the roughness by about sqrt(k)."""
    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"encoder phases must be an int >= 1, got {k}")
    th, w, a = (jnp.asarray(r) for r in references)
    if th.ndim == 2:
        th, w, a = th[None], w[None], a[None]
    q = jnp.asarray(resolution, th.dtype)
    shifted = [th + (i / k) * q for i in range(k)]
    return (jnp.concatenate(shifted), jnp.concatenate([w] * k), jnp.concatenate([a] * k))


def make_problem(plant_params: FiveBarParams, model_params: FiveBarParams, references,
                 config: ctl.ControllerConfig | None = None, weights: LossWeights | None = None,
                 uncertainty: mc.Uncertainty | None = None, n_samples: int = 0, seed: int = 0,
                 risk: str = "mean", cvar_alpha: float = 0.8, integrator: str = "rk4",
                 substeps: int = 1, margin_drives: list | None = None,
                 drive_substeps: int = 2, backlash_smoothing: float = 1e-4,
                 min_gain_margin: float = 2.0,
                 min_phase_margin_deg: float = 40.0) -> TuningProblem:
    """Nominal problem (n_samples = 0: the plant params alone) or robust (n_samples plants
    drawn by ``uncertainty`` with keys fold_in(PRNGKey(seed), i), fixed for the whole run).

    Plants with drive effects (the params' drive, or drive ranges in ``uncertainty``) are
    ``DrivePlant``s of ``drive_substeps`` steps per part of a tick, with the dead band
    smoothed by ``backlash_smoothing`` [rad] for the gradients. margin_drives: the linearised
    joint drives (``linearised_drives``) whose loops' margins the cost keeps.
    """
    config = ctl.ControllerConfig() if config is None else config
    weights = LossWeights() if weights is None else weights
    if risk not in RISKS:
        raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
    if not 0 <= cvar_alpha < 1:
        raise ValueError(f"cvar_alpha must be in [0, 1), got {cvar_alpha}")
    references = tuple(jnp.asarray(r) for r in references)
    if references[0].ndim == 2:
        references = tuple(r[None] for r in references)
    unc = mc.Uncertainty() if uncertainty is None else uncertainty
    setup = mc.MonteCarloSetup(nominal=plant_params, model=model_params, gains=None,
                               reference=tuple(r[0] for r in references), config=config,
                               uncertainty=unc if n_samples else mc.Uncertainty.none(),
                               integrator=integrator, substeps=substeps,
                               drive_substeps=drive_substeps,
                               backlash_smoothing=backlash_smoothing)
    if n_samples and n_samples > 0:
        base = jax.random.PRNGKey(seed)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n_samples))
        plants = jax.vmap(lambda k: mc.sampled_plant(setup, k))(keys)
    else:
        plant = mc.UncertainPlant(mc.setup_plant(setup, plant_params),
                                  extra_delay=jnp.array(False))
        plants = jax.tree.map(lambda x: jnp.asarray(x)[None], plant)  # S = 1
    problem = TuningProblem(plants=plants, model=model_params, references=references,
                            config=config, weights=weights, risk=risk, cvar_alpha=cvar_alpha,
                            min_gain_margin=float(min_gain_margin),
                            min_phase_margin_deg=float(min_phase_margin_deg))
    return with_margin_plants(problem, margin_drives) if margin_drives else problem


def with_margin_plants(problem: TuningProblem, drives) -> TuningProblem:
    """``problem`` whose cost keeps the margins of the joint loops of ``drives`` (pairs of
    ``margins.JointDrive``): their plant responses on ``margins.frequency_grid``."""
    omegas = mg.frequency_grid(problem.config)
    responses = np.stack([[mg.plant_response(jd, problem.config, omegas) for jd in pair]
                          for pair in drives])
    return problem.replace(margin_plants=jnp.asarray(responses), omegas=jnp.asarray(omegas))


DRIVE_MODES = ("auto", "conservative", "given")


def drive_ranges(plant_params: FiveBarParams, uncertainty: mc.Uncertainty | None, mode: str,
                 config: ctl.ControllerConfig) -> mc.Uncertainty:
    """The uncertainty tuning should be robust to: ``uncertainty`` (default ``Uncertainty()``)
    with ``conservative_drive`` ranges filled in when mode is "conservative", or "auto" and
    the params have the ideal drive (nothing was measured of it); "given": as it is."""
    from fivebar_jax.model.drive import is_ideal

    if mode not in DRIVE_MODES:
        raise ValueError(f"drive mode must be one of {DRIVE_MODES}, got {mode!r}")
    unc = mc.Uncertainty() if uncertainty is None else uncertainty
    if mode == "conservative" or (mode == "auto" and is_ideal(plant_params.drive)):
        return unc.conservative_drive(config.dt)
    return unc


def linearised_drives(plant_params: FiveBarParams, model_params: FiveBarParams, references,
                  uncertainty: mc.Uncertainty, n: int, seed: int = 0) -> list:
    """The linearised joint drives (``margins.joint_drives``, at the references' mean
    configuration) of the nominal plant and n more drawn by ``uncertainty``: a list of pairs."""
    theta = np.mean(np.asarray(references[0]).reshape(-1, 2), axis=0)
    drives = [mg.joint_drives(plant_params, model_params, theta)]  # the nominal as it is
    nominal = mc.drive_structure(plant_params, uncertainty)
    base = jax.random.PRNGKey(seed + 7919)  # not the rollouts' plants: more of the range
    for i in range(n):
        p = mc.sample_plant_params(jax.random.fold_in(base, i), nominal, uncertainty)
        drives.append(mg.joint_drives(jax.tree.map(np.asarray, p), model_params, theta))
    return drives


TERMS = ("tracking", "effort", "saturation", "integrator", "chatter")
RISKS = ("mean", "cvar", "worst")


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
    """``trajectory_residuals`` of every (plant, reference) pair: (S, B, 4, T, 2), summaries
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
    """Unweighted terms (S, B, 4) (mean squares of the signals) and summaries (S, B)."""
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


def residuals_and_summary(gains: ctl.Gains, problem: TuningProblem):
    """(``residual_vector``, the rollouts' summaries (S, B))."""
    sig, summary = signals(gains, problem)
    s, b, _, t, j = sig.shape
    scale = jnp.sqrt(_weight_vector(problem, sig.dtype) / (s * b * t * j))
    r = (sig * scale[:, None, None]).reshape(-1)
    return jnp.concatenate([r, margin_residuals(gains, problem).astype(r.dtype)]), summary


def cvar(values, alpha: float):
    """Mean of the worst (1 - alpha) fraction of ``values`` (1-D); alpha = 0 is the mean."""
    n = values.shape[0]
    k = max(1, int(math.ceil((1.0 - alpha) * n)))
    return jnp.mean(jnp.sort(values)[n - k:])


def closed_loop_cost(gains: ctl.Gains, problem: TuningProblem):
    """Scalar cost of ``gains`` on the problem (see the module docstring)."""
    terms, _ = cost_terms(gains, problem)
    per_plant = jnp.mean(terms @ _weight_vector(problem, terms.dtype), axis=1)  # (S,)
    penalty = jnp.sum(margin_residuals(gains, problem) ** 2)
    if problem.risk == "cvar":
        return cvar(per_plant, problem.cvar_alpha) + penalty
    if problem.risk == "worst":
        return jnp.max(per_plant) + penalty
    return jnp.mean(per_plant) + penalty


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


def controller_configs(problem: TuningProblem) -> tuple:
    """The controller configs the gains must be stable under: the problem's, and with one tick
    of delay if any sampled plant has the extra delay."""
    cfgs = (problem.config,)
    if bool(np.any(np.asarray(problem.plants.extra_delay))) and problem.config.delay_ticks == 0:
        cfgs += (problem.config.replace(delay_ticks=1),)
    return cfgs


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
        r = jnp.where(ok, r, jnp.sqrt(1e12 / r.shape[0]))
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
    weights, tests) compile once.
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
    """Cached ``Kernels`` for (problem's plants, model, references and margin plants, by
    identity; its static settings; the region)."""
    import optax

    key = (id(problem.plants), id(problem.model), id(problem.references),
           id(problem.margin_plants), problem.config, problem.risk, problem.cvar_alpha,
           problem.min_gain_margin, problem.min_phase_margin_deg, problem.weights.error,
           gain_map, tuple(cfgs), min_decay_rate)
    hit = _KERNELS.get(key)
    if hit is not None:
        return hit[1]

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

    k = Kernels(
        value_and_grad=jax.jit(lambda u, w: jax.value_and_grad(objective(w))(u)),
        values=jax.jit(lambda us, w: jax.vmap(objective(w, False))(us)),
        residuals=jax.jit(lambda u, w: residuals(w)(u)),
        residuals_saturated=jax.jit(residuals_saturated),
        jacobian=jax.jit(lambda u, w: jax.jacfwd(residuals(w))(u)),
        lbfgs_update=jax.jit(lbfgs_update),
    )
    if len(_KERNELS) >= 8:  # keep the most recent problems (and their constants) alive
        _KERNELS.pop(next(iter(_KERNELS)))
    # the entry holds the problem, so the ids in the key cannot be reused while cached
    _KERNELS[key] = (problem, k)
    return k


@functools.partial(jax.jit, static_argnames=("gain_map", "cfgs", "min_decay_rate"))
def _stable_joints(u, gain_map, cfgs, min_decay_rate):
    return stable_in_jit(gain_map.to_gains(u), cfgs, min_decay_rate)


def _to_numpy_gains(g: ctl.Gains) -> ctl.Gains:
    return ctl.Gains(**{k: np.asarray(getattr(g, k), dtype=float) for k in ("kp", "kv", "ki")})


def slowed_to_margins(gains: ctl.Gains, check: "MarginCheck", steps: int = 40) -> ctl.Gains:
    """Initial gains that keep the margins: ``gains`` if they do, else the loop with a triple
    pole at -w (kv = 3 w, kp = 3 w^2, ki = w^3) for half the largest w in [1, 1000] rad/s
    that keeps them (bisection; inside the region, not on its edge); ValueError if even
    w = 1 rad/s does not."""
    if check.ok(gains):
        return gains

    def triple(w):
        return ctl.Gains(kp=np.full(2, 3.0 * w * w), kv=np.full(2, 3.0 * w),
                         ki=np.full(2, w**3))

    lo, hi = 1.0, 1000.0
    if not check.ok(triple(lo)):
        raise ValueError("no initial gains keep the margins on the drive's plants (even a "
                         "loop of 1 rad/s); check the drive's ranges")
    for _ in range(steps):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if check.ok(triple(mid)) else (lo, mid)
    return triple(max(1.0, 0.5 * lo))


def active_bounds(gains: ctl.Gains, bounds: st.GainBounds, rel: float = 1e-3) -> list:
    """The gains within ``rel`` (relative, in log) of a bound: ["kp[0] upper", ...]."""
    out = []
    for name in ("kp", "kv", "ki"):
        lo, hi = getattr(bounds, name)
        for j, v in enumerate(np.broadcast_to(np.asarray(getattr(gains, name), float), (2,))):
            if abs(math.log(v / hi)) < rel:
                out.append(f"{name}[{j}] upper")
            elif abs(math.log(v / lo)) < rel:
                out.append(f"{name}[{j}] lower")
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class MarginCheck:
    """The margins every accepted iterate keeps on every one of ``drives`` (pairs of
    ``margins.JointDrive``): closed loop stable (every pole decays at min_decay_rate [1/s] or
    faster, as ``stability.joints_stable`` asks of the rigid loop), gain margin >=
    min_gain_margin, phase margin >= min_phase_margin_deg, at the controller's config."""

    drives: tuple
    config: ctl.ControllerConfig
    min_gain_margin: float = 2.0
    min_phase_margin_deg: float = 40.0
    min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE

    @functools.cached_property
    def responses(self):
        """(omegas, each drive pair's two plant responses), computed once."""
        omegas = mg.frequency_grid(self.config)
        return omegas, [[mg.plant_response(jd, self.config, omegas) for jd in pair]
                        for pair in self.drives]

    def report(self, gains: ctl.Gains) -> dict:
        """The worst case over the drives, per joint: gain, phase and delay margins,
        sensitivity peak, spectral radius; and ``ok``."""
        omegas, responses = self.responses
        rows = [mg.margins(gains, list(pair), self.config, omegas, resp)
                for pair, resp in zip(self.drives, responses)]
        worst = {}
        for key, pick in (("gain_margin", min), ("phase_margin_deg", min),
                          ("delay_margin_s", min), ("sensitivity_peak", max),
                          ("spectral_radius", max)):
            worst[key] = [float(pick(r[key][j] for r in rows)) for j in range(2)]
        rho_max = st.max_spectral_radius(self.config, self.min_decay_rate)
        worst["ok"] = bool(all(r <= rho_max for r in worst["spectral_radius"])
                           and min(worst["gain_margin"]) >= self.min_gain_margin
                           and min(worst["phase_margin_deg"]) >= self.min_phase_margin_deg)
        worst.update(plants=len(self.drives), min_gain_margin=self.min_gain_margin,
                     min_phase_margin_deg=self.min_phase_margin_deg)
        return worst

    def ok(self, gains: ctl.Gains) -> bool:
        return self.report(gains)["ok"]


@dataclasses.dataclass(frozen=True)
class _Region:
    """The stable region as the tuners use it: the map, the configs and both checks (and the
    drive's margins when given)."""

    gain_map: st.StableGainMap
    cfgs: tuple
    min_decay_rate: float
    margin_check: MarginCheck | None = None

    def gains(self, u) -> ctl.Gains:
        return _to_numpy_gains(self.gain_map.to_gains(jnp.asarray(u)))

    def stable_joints(self, u) -> np.ndarray:
        """(2,) bool: the in-jit check the cost uses and the host eigenvalue check."""
        jit_ok = np.asarray(_stable_joints(jnp.asarray(u), self.gain_map, self.cfgs,
                                           self.min_decay_rate))
        host = np.all([st.joints_stable(self.gains(u), c, self.min_decay_rate)
                       for c in self.cfgs], axis=0)
        return jit_ok & host

    def stable(self, u) -> bool:
        return bool(np.all(self.stable_joints(u)))

    def acceptable(self, u) -> bool:
        """Stable, and keeps the margins of ``margin_check``."""
        return self.stable(u) and (self.margin_check is None
                                   or self.margin_check.ok(self.gains(u)))

    def kernels(self, problem: TuningProblem) -> Kernels:
        return kernels(problem, self.gain_map, self.cfgs, self.min_decay_rate)


def _region(problem, bounds, min_decay_rate, margin_check=None) -> _Region:
    gain_map = st.StableGainMap(st.GainBounds() if bounds is None else bounds,
                                decay_rate=2.0 * min_decay_rate)
    return _Region(gain_map, controller_configs(problem), float(min_decay_rate), margin_check)


@dataclasses.dataclass
class _Recorder:
    """Every evaluated iterate, and the best one that passes both stability checks."""

    region: _Region
    t0: float = dataclasses.field(default_factory=time.perf_counter)
    history: list = dataclasses.field(default_factory=list)
    best: tuple | None = None  # (u, loss, index in history)
    forward_evaluations: int = 0
    gradient_evaluations: int = 0
    cut_steps: int = 0  # proposed steps shortened to stay in the sampled-data region
    forbid_saturation: bool = False
    fallback: tuple | None = None  # the best stable iterate that fails the other constraints

    def add(self, u, value: float, saturated: bool = False) -> bool:
        """Record an iterate; returns whether it is stable. The best iterate is the best one
        that is also acceptable (margins) and, when saturation is forbidden, unsaturated."""
        stable = math.isfinite(value) and self.region.stable(u)
        accepted = (stable and not (saturated and self.forbid_saturation)
                    and self.region.acceptable(u))
        self.history.append({"evaluation": len(self.history), "loss": value, "stable": stable,
                             "accepted": accepted, "saturated": bool(saturated),
                             "gains": ctl.Gains.to_dict(self.region.gains(u)),
                             "wall_s": time.perf_counter() - self.t0,
                             "forward_evaluations": self.forward_evaluations,
                             "gradient_evaluations": self.gradient_evaluations})
        if accepted and (self.best is None or value < self.best[1]):
            self.best = (jnp.asarray(u), value, len(self.history) - 1)
        if stable and (self.fallback is None or value < self.fallback[1]):
            self.fallback = (jnp.asarray(u), value, len(self.history) - 1)
        return stable


class _Budget(Exception):
    """Raised inside the least-squares solver's Jacobian once the step budget is spent."""


OPTIMIZERS = ("adam", "lbfgs", "gauss-newton")


def tune_gains(plant_params: FiveBarParams, model_params: FiveBarParams, references=None, *,
               config: ctl.ControllerConfig | None = None, weights: LossWeights | None = None,
               bounds: st.GainBounds | None = None, init: ctl.Gains | None = None,
               steps: int = 15, optimizer: str = "gauss-newton", learning_rate: float = 0.2,
               uncertainty: mc.Uncertainty | None = None, n_samples: int = 0,
               risk: str = "mean", cvar_alpha: float = 0.8, seed: int = 0,
               min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE,
               target_loss: float | None = None, integrator: str = "rk4", substeps: int = 1,
               show_progress: bool = True, problem: TuningProblem | None = None,
               margin_samples: int = 0, min_gain_margin: float = 2.0,
               min_phase_margin_deg: float = 40.0, allow_saturation: bool = False,
               drive_substeps: int = 2, backlash_smoothing: float = 1e-4,
               margin_drives: list | None = None):
    """Tune Kp, Kv, Ki per joint on the closed-loop cost, by gradients.

    references: (theta, omega, alpha) (B, T, 2) (default ``paper_circles`` of the model).
    init: starting gains (default the paper's hardware gains); they must pass the
    sampled-data check. optimizer:
      "gauss-newton"  (default) scipy.optimize.least_squares (trust-region reflective) on
                      the residuals whose squares sum to the cost, with the exact
                      forward-mode Jacobian; at most ``steps`` Jacobians; needs risk="mean".
                      On the paper's circles it reaches in ~6 Jacobians what Adam does not
                      reach in 60 steps (benchmarks/bench_tuning.py);
      "adam"          optax.adam(learning_rate), ``steps`` iterations (any risk);
      "lbfgs"         optax.lbfgs with a backtracking (Armijo) line search, which reads the
                      cost as +inf outside the sampled-data region; ``steps`` iterations.
    With adam and lbfgs each proposed step is halved, per joint, until that joint passes the
    sampled-data check. target_loss: stop once the best cost is at or below it.
    problem: a prebuilt ``make_problem`` (then plant/model/references/config/weights/
    uncertainty/n_samples/seed/risk are not used).

    Constraints (on by default): every accepted iterate keeps, on the nominal plant's
    linearised joint loops and on ``margin_samples`` more drawn by ``uncertainty`` (or on
    ``margin_drives``), a stable closed loop with gain margin >= min_gain_margin and phase
    margin >= min_phase_margin_deg (drive, latency and current loop in the loop:
    ``control.margins``), and (unless allow_saturation) no saturated tick on the training
    rollouts; the cost penalises the sensitivity peak to keep the iterates there. Initial
    gains that break the margins are replaced (``slowed_to_margins``) first.

    Returns (gains, report). The gains are the best evaluated iterate that passes both the
    in-jit and the host eigenvalue checks of the sampled-data loop (for the config, and with
    one tick of delay if sampled plants have it), inside the bounds, and meets the
    constraints (report["constraints_met"]; when no iterate met them, the best stable one,
    with constraints_met False): gains outside the stable region never come out.
    """
    from fivebar_jax.progress import progress

    config = problem.config if problem is not None else (config or ctl.ControllerConfig())
    if margin_drives is None:
        refs = references if references is not None or problem is None else problem.references
        if problem is not None and plant_params is None:  # the first of its plants
            plant_params = jax.tree.map(lambda x: np.asarray(x)[0], problem.plants).params
            model_params = problem.model
        if refs is None:
            refs = paper_circles(model_params, rate_hz=config.rate_hz)
        margin_drives = linearised_drives(plant_params, model_params, refs,
                                         uncertainty or mc.Uncertainty(), margin_samples, seed)
    margin_check = MarginCheck(tuple(tuple(p) for p in margin_drives), config,
                               min_gain_margin, min_phase_margin_deg, min_decay_rate)
    if problem is not None and problem.margin_plants is None:
        problem = with_margin_plants(problem.replace(
            min_gain_margin=float(min_gain_margin),
            min_phase_margin_deg=float(min_phase_margin_deg)), margin_drives)
    if problem is None:
        if references is None:
            references = paper_circles(model_params, rate_hz=config.rate_hz)
        problem = make_problem(plant_params, model_params, references, config, weights,
                               uncertainty, n_samples, seed, risk, cvar_alpha, integrator,
                               substeps, margin_drives=margin_drives,
                               drive_substeps=drive_substeps,
                               backlash_smoothing=backlash_smoothing,
                               min_gain_margin=min_gain_margin,
                               min_phase_margin_deg=min_phase_margin_deg)
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if optimizer == "gauss-newton" and problem.risk != "mean":
        raise ValueError("optimizer 'gauss-newton' needs risk='mean' (a sum of squares)")
    if not (isinstance(steps, (int, np.integer)) and steps >= 0):
        raise ValueError(f"steps must be an integer >= 0, got {steps}")
    if not (learning_rate > 0 and math.isfinite(learning_rate)):
        raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
    region = _region(problem, bounds, min_decay_rate, margin_check)
    init = ctl.Gains.paper_hardware() if init is None else init
    st.check_gains(_to_numpy_gains(init), region.cfgs, min_decay_rate)
    given_init = init
    init = slowed_to_margins(_to_numpy_gains(init), margin_check)
    u0 = jnp.asarray(region.gain_map.from_gains(init), problem.model.dtype)
    if not region.stable(u0):
        raise st.UnstableGainsError("the initial gains, moved inside the bounds and the "
                                    "map's decay margin, fail the sampled-data check; choose "
                                    "other initial gains or bounds")
    rec = _Recorder(region, forbid_saturation=not allow_saturation)
    bar = progress(total=steps, desc=f"tune ({optimizer})", unit="step",
                   disable=not show_progress)
    try:
        if optimizer == "gauss-newton":
            _run_gauss_newton(problem, region, u0, steps, target_loss, rec, bar)
        else:
            _run_optax(problem, region, u0, steps, optimizer, learning_rate, target_loss, rec,
                       bar)
    finally:
        bar.close()
    wall = time.perf_counter() - rec.t0
    if rec.fallback is None:
        raise ValueError("the initial gains give a non-finite cost (the closed loop diverged)")

    constraints_met = rec.best is not None
    u_best, loss_best, i_best = rec.best if constraints_met else rec.fallback
    gains = region.gains(u_best)
    st.check_gains(gains, region.cfgs, min_decay_rate)  # the guarantee, once more on the output
    if not region.gain_map.bounds.contains(gains):
        raise RuntimeError("internal error: tuned gains left the bounds")
    report = {
        "loss": loss_best,
        "initial_loss": rec.history[0]["loss"],
        "best_evaluation": i_best,
        "evaluations": len(rec.history),
        "forward_evaluations": rec.forward_evaluations,
        "gradient_evaluations": rec.gradient_evaluations,
        "cut_steps": rec.cut_steps,
        "optimizer": optimizer,
        "learning_rate": learning_rate if optimizer == "adam" else None,
        "steps": steps,
        "wall_s": wall,
        "history": rec.history,
        "initial_gains": ctl.Gains.to_dict(_to_numpy_gains(init)),
        "given_initial_gains": ctl.Gains.to_dict(_to_numpy_gains(given_init)),
        "constraints_met": constraints_met,
        "constraints": {"no_saturated_tick": not allow_saturation,
                        "min_gain_margin": min_gain_margin,
                        "min_phase_margin_deg": min_phase_margin_deg},
        "margins": margin_check.report(gains),
        "active_bounds": active_bounds(gains, region.gain_map.bounds),
        "stability": st.stability_margins(gains, problem.config, min_decay_rate),
        "stability_configs": [c.to_dict() for c in region.cfgs],
        "weights": problem.weights.to_dict(),
        "bounds": dataclasses.asdict(region.gain_map.bounds),
        "risk": problem.risk,
        "n_plants": int(np.asarray(problem.plants.extra_delay).shape[0]),
        "n_references": int(problem.references[0].shape[0]),
        "controller": problem.config.to_dict(),
    }
    return gains, report


def _run_optax(problem, region: _Region, u, steps, optimizer, learning_rate, target_loss,
               rec: _Recorder, bar):
    import optax

    k = region.kernels(problem)
    joint_of = np.array([0, 1, 0, 1, 0, 1])  # the joint of each coordinate of u

    def backtrack(u, step):
        """u + s_j step per joint j (the joints' loops are independent), with the largest
        s_j in 1, 1/2, ..., 2^-30 that keeps joint j stable, else s_j = 0."""
        scale = np.ones(2)
        for k in range(31):
            cand = u + step * jnp.asarray(scale[joint_of], u.dtype)
            ok = region.stable_joints(cand)
            if ok.all():
                rec.cut_steps += k > 0
                return cand
            scale[~ok] *= 0.5
        rec.cut_steps += 1
        return u + step * jnp.asarray(np.where(ok, scale, 0.0)[joint_of], u.dtype)

    def make(lr):
        return optax.adam(lr) if optimizer == "adam" else _lbfgs()

    opt = make(learning_rate)
    opt_state = opt.init(u)
    for it in range(steps + 1):
        value, grad = k.value_and_grad(u, problem.weights)
        rec.gradient_evaluations += 1
        saturated = rec.forbid_saturation and float(
            k.residuals_saturated(u, problem.weights)[1]) > 0
        ok = rec.add(u, float(value), saturated=saturated)
        if rec.fallback is None:
            return
        best = (rec.best or rec.fallback)[1]
        if it > 0:
            bar.update(1)
            bar.set_postfix(loss=f"{float(value):.4g}", best=f"{best:.4g}")
        if it == steps or (target_loss is not None and best <= target_loss):
            return
        if not (ok and np.all(np.isfinite(np.asarray(grad)))):
            # the cost diverged here: back to the best iterate with smaller steps
            learning_rate *= 0.5
            u, opt = (rec.best or rec.fallback)[0], make(learning_rate)
            opt_state = opt.init(u)
            continue
        if optimizer == "adam":
            upd, opt_state = opt.update(grad, opt_state, u)
        else:
            upd, opt_state, n_ls = k.lbfgs_update(u, opt_state, value, grad,
                                                  problem.weights)
            rec.forward_evaluations += int(n_ls)
        u = backtrack(u, upd)


def _run_gauss_newton(problem, region: _Region, u0, steps, target_loss, rec: _Recorder, bar):
    from scipy.optimize import least_squares

    k = region.kernels(problem)

    def fun(x):
        u = jnp.asarray(x, u0.dtype)
        r, saturated = k.residuals_saturated(u, problem.weights)
        r = np.asarray(r)
        rec.forward_evaluations += 1
        value = float(r @ r)
        rec.add(u, value if value < 1e12 else math.inf, saturated=float(saturated) > 0)
        return r

    def jac(x):
        if rec.gradient_evaluations >= steps or (
                target_loss is not None and rec.best is not None and rec.best[1] <= target_loss):
            raise _Budget
        rec.gradient_evaluations += 1
        bar.update(1)
        bar.set_postfix(loss=f"{rec.history[-1]['loss']:.4g}",
                        best=f"{rec.best[1]:.4g}" if rec.best else "-")
        return np.asarray(k.jacobian(jnp.asarray(x, u0.dtype), problem.weights))

    # The quantised encoder makes the cost rough at small scales, so the trust region can
    # shrink to nothing before the budget is spent: then restart from the best iterate with a
    # fresh trust region, while a restart still improves the best cost. The first round
    # scales u by the Jacobian (fast descent from far away); restarts use u's own unit
    # scale, since near saturated sigmoids the Jacobian scaling asks for huge steps.
    start, scale = u0, "jac"
    while rec.gradient_evaluations < max(steps, 1):
        best = rec.best or rec.fallback
        before = best[1] if best else math.inf
        try:
            least_squares(fun, np.asarray(start), jac=jac, method="trf", x_scale=scale,
                          max_nfev=20 * max(steps, 1) + 1, ftol=1e-10, xtol=1e-10, gtol=1e-12)
        except _Budget:
            return
        best = rec.best or rec.fallback
        if best is None or not best[1] < before:
            return
        start, scale = best[0], 1.0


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


@jax.jit
def _evaluate(plant, model, gains, references, config):
    def one(ref):
        trace, s = ro.rollout(plant, model, gains, ref, config, record=True)
        return {"rms_error": s.rms_error, "max_error": s.max_error,
                "rms_error_encoder": s.rms_error_encoder,
                "max_tau": s.max_tau, "max_tau_cmd": jnp.max(jnp.abs(trace.tau_cmd), 0),
                "rms_tau": s.rms_tau, "chatter": s.rms_dtau,
                "saturated_ticks": s.saturated_ticks,
                "saturated_fraction": s.saturated_ticks / s.ticks, "failed": s.failed,
                "error": ref[0] - trace.theta}

    return jax.vmap(one)(references)


def evaluate_gains(plant_params: FiveBarParams, model_params: FiveBarParams, gains: ctl.Gains,
                   references, config: ctl.ControllerConfig | None = None,
                   integrator: str = "rk4", substeps: int = 1) -> dict:
    """Nominal-plant metrics of ``gains`` per reference (B, T, 2): rms_error (at the link),
    rms_error_encoder (the encoder's true angle: the motor with a compliant transmission),
    max_error (B, 2) [rad], max_tau, max_tau_cmd, rms_tau, chatter (RMS tick-to-tick torque
    change) (B, 2) [N m], saturated_ticks, saturated_fraction (B, 2), failed (B,), error
    (B, T, 2) = theta_ref - theta [rad]; numpy arrays. The plant has the params' drive
    (``make_plant``, the hard dead band)."""
    config = ctl.ControllerConfig() if config is None else config
    plant = make_plant(plant_params, integrator, substeps)
    references = tuple(jnp.asarray(r) for r in references)
    gains = ctl.Gains(**{k: jnp.broadcast_to(jnp.asarray(getattr(gains, k),
                                                         references[0].dtype), (2,))
                         for k in ("kp", "kv", "ki")})
    out = _evaluate(plant, model_params, gains, references, config)
    return {k: np.asarray(v) for k, v in out.items()}
