"""The analytic plant: forward dynamics of ``FiveBarParams`` integrated in JAX."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from fivebar_jax.model.dynamics import forward_dynamics
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass, static_field

INTEGRATORS = ("rk4", "euler")


@pytree_dataclass
class AnalyticPlant:
    """Rigid five-bar with the armature and friction of ``params``.

    integrator: "rk4" (classical Runge-Kutta) or "euler" (semi-implicit: omega first, then
    theta with the new omega); substeps: integration steps per control tick.
    State: (theta, omega), each (2,).
    """

    params: FiveBarParams
    integrator: str = static_field("rk4")
    substeps: int = static_field(1)

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"AnalyticPlant.integrator must be one of {INTEGRATORS}, "
                             f"got {self.integrator!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"AnalyticPlant.substeps must be an int >= 1, got {self.substeps}")

    def init(self, theta0, omega0) -> Any:
        return (jnp.asarray(theta0), jnp.asarray(omega0) + jnp.zeros_like(theta0))

    def observe(self, state):
        return state

    def acceleration(self, theta, omega, tau):
        return forward_dynamics(self.params, theta, omega, tau)

    def step(self, state, tau, dt):
        h = dt / self.substeps
        sub = _rk4_step if self.integrator == "rk4" else _euler_step

        def body(s, _):
            return sub(self.acceleration, s, tau, h), None

        if self.substeps == 1:
            return sub(self.acceleration, state, tau, h)
        return jax.lax.scan(body, state, None, length=self.substeps)[0]


def _euler_step(accel, state, tau, h, a0=None):
    """One semi-implicit Euler step; a0: accel(*state, tau) when the caller has it."""
    th, w = state
    w = w + h * (accel(th, w, tau) if a0 is None else a0)
    return th + h * w, w


def _rk4_step(accel, state, tau, h, a0=None):
    """One classical RK4 step; a0: accel(*state, tau) when the caller has it."""
    th, w = state
    k1w = accel(th, w, tau) if a0 is None else a0
    k1t = w
    k2w = accel(th + 0.5 * h * k1t, w + 0.5 * h * k1w, tau)
    k2t = w + 0.5 * h * k1w
    k3w = accel(th + 0.5 * h * k2t, w + 0.5 * h * k2w, tau)
    k3t = w + 0.5 * h * k2w
    k4w = accel(th + h * k3t, w + h * k3w, tau)
    k4t = w + h * k3w
    return (th + h / 6.0 * (k1t + 2 * k2t + 2 * k3t + k4t),
            w + h / 6.0 * (k1w + 2 * k2w + 2 * k3w + k4w))
