"""Metrics of gains on the nominal plant (the hard dead band), per reference: what
``fivebar tune`` and ``fivebar sweep`` report before and after tuning."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim import rollout as ro
from fivebar_jax.sim.plants.drive import make_plant
from fivebar_jax.traced import persistent_jit


def _evaluate_references(plant, model, gains, references, config):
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


_evaluate = persistent_jit(_evaluate_references, ())  # closes over nothing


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
