"""Excitation design: a Fourier-series joint trajectory that makes the base regressor well
conditioned, inside the workspace, away from singularities and within the torque limits.

The trajectory is ``trajectories.fourier_excitation`` with rest-to-rest coefficients (the
first harmonic is fixed so that omega(0) = alpha(0) = 0, so the robot can start from rest on
it and repeat it). The objective is log cond(Y_base) over one period plus smooth penalties
(singularity measures below ``margin``, the loop near coming apart, |tau| of the prior
model above ``torque_fraction`` of the limit), minimised by optax Adam from a random feasible
start.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fivebar_jax.model import kinematics as kin
from fivebar_jax.control import trajectories as tr
from fivebar_jax.io.atomic import write_json_atomic, write_text_atomic
from fivebar_jax.model.dynamics import inverse_dynamics
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.identification import regressor as reg

REFERENCE_COLUMNS = ("t", "theta2_ref", "theta5_ref", "omega2_ref", "omega5_ref",
                     "alpha2_ref", "alpha5_ref")


@dataclasses.dataclass(frozen=True)
class Excitation:
    """The designed trajectory: theta0 (2,), a, b (2, n), base_frequency [Hz], condition
    numbers of the base regressor at the start and at the end, and the final margins."""

    theta0: np.ndarray
    a: np.ndarray
    b: np.ndarray
    base_frequency: float
    cond_initial: float
    cond_final: float
    min_singularity: float
    max_torque_fraction: float
    loss_history: list

    def trajectory(self, params: FiveBarParams, t):
        return tr.fourier_excitation(params, t, jnp.asarray(self.theta0), self.a, self.b,
                                     self.base_frequency)


def _measures(p, th):
    """Singularity measures and the loop-closure margin, NaN-free even where the loop
    cannot close (the penalty then pushes back)."""
    c, d = kin.knee_points(p, th)
    gap = jnp.linalg.norm(c - d, axis=-1)
    reach = p.lengths[2] + p.lengths[3]
    middle = kin.inverse_kinematics(p, jnp.asarray((0.0775, 0.33)))
    safe_th = jnp.where((gap < 0.98 * reach)[..., None], th, middle)
    s = kin.singularity_measures(p, safe_th)
    return s.type1, s.type2, (reach - gap) / reach


def design_excitation(params: FiveBarParams, n_harmonics: int = 5,
                      base_frequency: float = 0.25, iterations: int = 300,
                      samples_per_period: int = 200, margin: float = 0.15,
                      torque_fraction: float = 0.6, amplitude: float = 0.35, seed: int = 0,
                      learning_rate: float = 0.02, progress=None) -> Excitation:
    """Optimise a rest-to-rest Fourier excitation for the condition number of the base
    regressor of ``params`` (the prior; its inertia and friction set the torque check)."""
    from fivebar_jax.identification.generate import random_excitation

    base = reg.base_parameters(params)
    ind = jnp.asarray(base.independent)
    t = jnp.arange(samples_per_period) / (samples_per_period * base_frequency)
    rng = np.random.default_rng(seed)
    _, (theta0, a, b) = random_excitation(params, t, rng, n_harmonics, base_frequency,
                                          amplitude, torque_fraction, margin)
    lim = params.actuators.torque_limit

    def parts(z):
        a_, b_ = tr.rest_to_rest(z["a"], z["b"])
        traj = tr.fourier_excitation(params, t, z["theta0"], a_, b_, base_frequency)
        y = reg.regressor(params, traj.theta, traj.omega, traj.alpha)[..., ind]
        sv = jnp.linalg.svd(y.reshape(-1, y.shape[-1]), compute_uv=False)
        s1, s2, gap = _measures(params, traj.theta)
        tau = inverse_dynamics(params, traj.theta, traj.omega, traj.alpha)
        return jnp.log(sv[0] / sv[-1]), s1, s2, gap, jnp.abs(tau) / lim

    def loss(z):
        measures = parts(z)
        log_cond, s1, s2, gap, frac = measures
        relu2 = lambda x: jnp.sum(jax.nn.relu(x) ** 2)  # noqa: E731
        pen = (relu2(margin - s1) + relu2(margin - s2) + relu2(0.05 - gap)
               + relu2(frac - torque_fraction))
        return log_cond + 1e3 * pen, measures

    z = {"theta0": jnp.asarray(theta0), "a": jnp.asarray(a), "b": jnp.asarray(b)}
    opt = optax.adam(learning_rate)
    state = opt.init(z)

    @jax.jit
    def step(z, state):
        """One Adam step from z; also the loss and the measures at z (for the feasibility
        check of z itself)."""
        (value, measures), grad = jax.value_and_grad(loss, has_aux=True)(z)
        updates, state = opt.update(grad, state, z)
        return optax.apply_updates(z, updates), state, value, measures

    parts = jax.jit(parts)
    cond0 = float(jnp.exp(parts(z)[0]))
    best, best_value, history = z, np.inf, []
    it = range(iterations) if progress is None else progress(range(iterations),
                                                               desc="excitation")
    for _ in it:
        z_new, state, value, measures = step(z, state)
        value = float(value)
        history.append(value)
        log_cond, s1, s2, gap, frac = (np.asarray(x) for x in measures)
        feasible = (s1.min() >= margin and s2.min() >= margin and gap.min() >= 0.05
                    and frac.max() <= torque_fraction)
        if feasible and float(log_cond) < best_value:
            best, best_value = z, float(log_cond)
        z = z_new
    log_cond, s1, s2, gap, frac = (np.asarray(x) for x in parts(best))
    a_f, b_f = tr.rest_to_rest(best["a"], best["b"])
    return Excitation(theta0=np.asarray(best["theta0"]), a=np.asarray(a_f), b=np.asarray(b_f),
                      base_frequency=base_frequency, cond_initial=cond0,
                      cond_final=float(np.exp(log_cond)),
                      min_singularity=float(min(s1.min(), s2.min())),
                      max_torque_fraction=float(frac.max()), loss_history=history)


def write_reference(path, params: FiveBarParams, exc: Excitation, duration: float,
                    rate_hz: float = 1000.0) -> str:
    """Write the excitation sampled at the control rate as a reference CSV (columns
    ``REFERENCE_COLUMNS``) with a JSON sidecar of its coefficients; atomically."""
    from fivebar_jax.io.log_csv import sidecar_path

    t = tr.ticks(duration, rate_hz)
    traj = exc.trajectory(params, t)
    tr.check_trajectory(params, traj)
    cols = [np.asarray(t)] + [np.asarray(x)[:, j] for x in traj.reference for j in (0, 1)]
    data = np.column_stack(cols)
    lines = ["# Fourier excitation reference (fivebar excitation); SI units",
             ",".join(REFERENCE_COLUMNS)]
    lines += [",".join(f"{v:.17g}" for v in row) for row in data]
    write_text_atomic(path, "\n".join(lines) + "\n")
    write_json_atomic(sidecar_path(path), {
        "kind": "fourier_excitation", "rate_hz": rate_hz, "duration_s": duration,
        "theta0": exc.theta0.tolist(), "a": exc.a.tolist(), "b": exc.b.tolist(),
        "base_frequency": exc.base_frequency, "cond_initial": exc.cond_initial,
        "cond_final": exc.cond_final, "min_singularity_measure": exc.min_singularity,
        "max_torque_fraction": exc.max_torque_fraction, "units": "SI"})
    return os.fspath(path)
