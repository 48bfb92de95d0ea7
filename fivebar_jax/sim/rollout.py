"""Closed-loop rollout: the discrete CTC controller driving any plant, one ``lax.scan`` tick
per control period, zero-order hold between ticks.

``rollout`` is a pure function of (plant, model, gains, reference, initial state): jit it,
vmap it over any of them (initial states, plant params, gains, trajectories), differentiate
it. With ``record=False`` only the running summary is carried, so memory does not grow with
the horizon (Monte Carlo, tuning).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim.plants.drive import encoder_angle
from fivebar_jax.struct import pytree_dataclass


@pytree_dataclass
class Trace:
    """Per-tick record, each (T, 2): true link theta/omega at the tick, the true angle at the
    encoder (the rotor's with a compliant transmission read on the motor, else theta), the
    encoder reading, velocity estimate, integral state, commanded (unsaturated), saturated and
    applied torque."""

    theta: Any
    omega: Any
    theta_measured: Any
    omega_estimate: Any
    int_e: Any
    tau_cmd: Any
    tau_sat: Any
    tau_applied: Any
    theta_encoder: Any = None


@pytree_dataclass
class Summary:
    """Running metrics over the horizon (true angles vs reference).

    sse (2,) sum of squared joint error [rad^2]; max_error (2,) [rad]; sum_tau2 (2,) [N^2 m^2];
    max_tau (2,) [N m] applied; saturated_ticks (2,); min_type2 / min_type1 smallest
    singularity measures met; failed: NaN, divergence or near-singularity at some tick;
    ticks: horizon length; sse_encoder (2,) the sum of squared error of the true angle at the
    encoder [rad^2] (what a motor-side encoder sees of the tracking; = sse for a rigid
    transmission); sum_dtau2 (2,) [N^2 m^2] and max_dtau (2,) [N m]: the tick-to-tick change of
    the controller's (saturated) torque from the second tick on (chatter). The fused kernel
    leaves the last three None for the ideal drive and computes them with a drive
    (sse_encoder with a motor-side encoder or an encoder offset).
    """

    sse: Any
    max_error: Any
    sum_tau2: Any
    max_tau: Any
    saturated_ticks: Any
    min_type1: Any
    min_type2: Any
    failed: Any
    ticks: Any
    sse_encoder: Any = None
    sum_dtau2: Any = None
    max_dtau: Any = None

    @property
    def rms_error(self):
        """(..., 2) [rad]; ``ticks`` broadcasts over the joint axis (also under vmap)."""
        return jnp.sqrt(self.sse / self.ticks[..., None])

    @property
    def rms_tau(self):
        return jnp.sqrt(self.sum_tau2 / self.ticks[..., None])

    @property
    def rms_error_encoder(self):
        """(..., 2) [rad] of the true angle at the encoder."""
        return jnp.sqrt(self.sse_encoder / self.ticks[..., None])

    @property
    def rms_dtau(self):
        """(..., 2) [N m]: RMS tick-to-tick torque change (chatter), over ticks - 1 changes."""
        return jnp.sqrt(self.sum_dtau2 / jnp.maximum(self.ticks[..., None] - 1, 1))


DIVERGENCE_RAD = 0.5  # a joint error beyond this counts as a failed (diverged) run
SINGULARITY_MARGIN = 0.02  # |sin| of a singularity measure below which a run has failed


def _empty_summary(dtype):
    z2 = jnp.zeros(2, dtype)
    return Summary(sse=z2, max_error=z2, sum_tau2=z2, max_tau=z2, saturated_ticks=z2,
                   min_type1=jnp.ones((), dtype), min_type2=jnp.ones((), dtype),
                   failed=jnp.zeros((), bool), ticks=jnp.zeros((), dtype), sse_encoder=z2,
                   sum_dtau2=z2, max_dtau=z2)


def _update_summary(s: Summary, geometry, theta, theta_ref, tau_cmd, tau_sat, tau_applied,
                    theta_enc, tau_sat_prev):
    err = theta_ref - theta
    dtau = jnp.where(s.ticks > 0, tau_sat - tau_sat_prev, 0.0)
    sing = kin.singularity_measures(geometry, theta) if geometry is not None else None
    min1 = s.min_type1 if sing is None else jnp.minimum(s.min_type1, sing.type1)
    min2 = s.min_type2 if sing is None else jnp.minimum(s.min_type2, sing.type2)
    # written as ~(x >= margin) so that a NaN measure (a loop that cannot close) counts too
    bad = (~jnp.all(jnp.isfinite(theta)) | jnp.any(~(jnp.abs(err) <= DIVERGENCE_RAD))
           | ~(min1 >= SINGULARITY_MARGIN) | ~(min2 >= SINGULARITY_MARGIN))
    return Summary(
        sse=s.sse + err**2,
        max_error=jnp.maximum(s.max_error, jnp.abs(err)),
        sum_tau2=s.sum_tau2 + tau_applied**2,
        max_tau=jnp.maximum(s.max_tau, jnp.abs(tau_applied)),
        saturated_ticks=s.saturated_ticks + (tau_cmd != tau_sat).astype(s.sse.dtype),
        min_type1=min1, min_type2=min2,
        failed=s.failed | bad,
        ticks=s.ticks + 1,
        sse_encoder=s.sse_encoder + (theta_ref - theta_enc)**2,
        sum_dtau2=s.sum_dtau2 + dtau**2,
        max_dtau=jnp.maximum(s.max_dtau, jnp.abs(dtau)),
    )


def rollout(plant, model: FiveBarParams, gains: ctl.Gains, reference, config=None,
            theta0=None, omega0=None, record: bool = True, geometry: FiveBarParams | None = None,
            singularity_check: bool = True, remat: bool = False):
    """Run the closed loop over the reference's ticks.

    plant: any ``plants.base.Plant``; model: the controller's FiveBarParams (may differ from
    the plant's); gains: ``Gains``; reference: (theta_ref, omega_ref, alpha_ref), each (T, 2),
    sampled at the control ticks (e.g. ``Trajectory.reference``); config: ControllerConfig
    (default 1 kHz, quantised encoder); theta0/omega0 (2,): initial plant state (default: on
    the reference at rest). geometry: params used for the singularity checks of the summary
    (default: the plant's ``params`` if it has them, else ``model``); singularity_check=False
    skips them (the summary's min_type1/min_type2 stay 1; NaN and divergence still count).
    remat=True checkpoints each tick (``jax.checkpoint``): reverse-mode gradients then store
    only the carry per tick and recompute the rest.

    Returns (trace, summary): trace is a ``Trace`` of (T, 2) arrays (None if record=False),
    summary a ``Summary``.
    """
    config = ctl.ControllerConfig() if config is None else config
    th_ref, w_ref, a_ref = (jnp.asarray(x) for x in reference)
    theta0 = th_ref[0] if theta0 is None else jnp.asarray(theta0)
    omega0 = jnp.zeros_like(theta0) if omega0 is None else jnp.asarray(omega0)
    if not singularity_check:
        geometry = None
    elif geometry is None:
        geometry = getattr(plant, "params", model)
    dt = config.dt

    plant_state = plant.init(theta0, omega0)
    ctrl_state = ctl.init_controller(model, config, encoder_angle(plant, plant_state))
    carry0 = (plant_state, ctrl_state, _empty_summary(th_ref.dtype))

    def tick(carry, ref_k):
        plant_state, ctrl_state, summary = carry
        theta, omega = plant.observe(plant_state)
        theta_enc = encoder_angle(plant, plant_state)
        theta_m = ctl.measure(model, config, theta_enc)
        tau_sat_prev = ctrl_state.tau_sat_prev
        ctrl_state, tau_cmd, tau_sat, tau_applied = ctl.controller_step(
            model, gains, config, ctrl_state, theta_m, *ref_k)
        summary = _update_summary(summary, geometry, theta, ref_k[0], tau_cmd, tau_sat,
                                  tau_applied, theta_enc, tau_sat_prev)
        plant_state = plant.step(plant_state, tau_applied, dt)
        out = None
        if record:
            out = Trace(theta=theta, omega=omega, theta_measured=theta_m,
                        omega_estimate=ctrl_state.omega, int_e=ctrl_state.int_e,
                        tau_cmd=tau_cmd, tau_sat=tau_sat, tau_applied=tau_applied,
                        theta_encoder=theta_enc)
        return (plant_state, ctrl_state, summary), out

    body = jax.checkpoint(tick) if remat else tick
    (_, _, summary), trace = jax.lax.scan(body, carry0, (th_ref, w_ref, a_ref))
    return trace, summary


def tracking_loss(trace: Trace, reference, tau_weight=0.0):
    """Mean squared joint error [rad^2] plus tau_weight * mean squared applied torque."""
    err = reference[0] - trace.theta
    return jnp.mean(err**2) + tau_weight * jnp.mean(trace.tau_applied**2)
