"""Discrete computed-torque controller (the paper's eq. 58 with an integral term).

One tick k at ``rate_hz`` (1 kHz on the robot), in this order:

1. encoder: theta_m = round(theta / q) * q, q = 2 pi / encoder_counts of the controller's model
   (a straight-through estimator keeps gradients flowing through the rounding);
2. velocity: omega_raw = (theta_m - theta_m_prev) / dt, then optionally a first-order
   low-pass omega_f += (1 - a)(omega_raw - omega_f), a = exp(-2 pi f_c dt);
3. errors: e = theta_ref - theta_m, e_dot = omega_ref - omega_f;
   integral (anti-windup): int_e = clip(int_e + e dt, +-integral_limit), held instead for a
   joint whose previous command saturated in the direction of e;
4. torque: tau = inverse_dynamics(model, theta_m, omega_f,
                                  alpha_ref + Kp e + Kv e_dot + Ki int_e)
   (friction and armature of ``model`` are fed forward when the model has them);
5. saturation: tau_sat = clip(tau, +-torque_limit of the model);
6. output: held constant over the tick (zero-order hold); with delay_ticks = 1 the tick
   applies the previous tick's tau_sat.

The C runtime (export/) implements exactly this sequence; the parity tests hold it to that.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model.dynamics import inverse_dynamics
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass, static_field


@pytree_dataclass
class Gains:
    """CTC gains per actuated joint (joint 2, joint 5): kp [1/s^2], kv [1/s], ki [1/s^3]."""

    kp: Any
    kv: Any
    ki: Any

    @staticmethod
    def paper_simulation() -> "Gains":
        """Kp = 20 I, Kv = 10 I, no integral (the paper's Simulink run)."""
        return Gains(kp=jnp.full(2, 20.0), kv=jnp.full(2, 10.0), ki=jnp.zeros(2))

    @staticmethod
    def paper_hardware() -> "Gains":
        """Kp = 100 I, Kv = 500 I, Ki = 10 I (the paper's gains on the robot at 1 kHz)."""
        return Gains(kp=jnp.full(2, 100.0), kv=jnp.full(2, 500.0), ki=jnp.full(2, 10.0))

    @staticmethod
    def from_dict(d: dict) -> "Gains":
        return Gains(**{k: jnp.asarray(d[k], dtype=float) for k in ("kp", "kv", "ki")})

    def to_dict(self) -> dict:
        return {k: [float(x) for x in jnp.broadcast_to(getattr(self, k), (2,))]
                for k in ("kp", "kv", "ki")}


def validate_gains(gains: Gains) -> Gains:
    """Raise ValueError unless every gain is finite, of shape (2,) (or scalar), kp, kv > 0 and
    ki >= 0; return ``gains``. (The stable region's finer checks live in ``stability``.)"""
    for name in ("kp", "kv", "ki"):
        v = np.asarray(getattr(gains, name), dtype=float)
        if v.shape not in ((), (2,)):
            raise ValueError(f"gains.{name}: expected 2 values (joint 2, joint 5), got shape "
                             f"{v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"gains.{name}: contains NaN or inf: {v.tolist()}")
        if np.any(v < 0) or (name != "ki" and np.any(v == 0)):
            raise ValueError(f"gains.{name}: must be {'>= 0' if name == 'ki' else '> 0'}, "
                             f"got {v.tolist()}")
    return gains


@pytree_dataclass
class ControllerConfig:
    """Static settings of the discrete controller (not differentiated).

    rate_hz: control rate; quantize: round angles to the encoder's counts;
    velocity_cutoff_hz: low-pass on the differenced velocity (None: raw differences);
    delay_ticks: 0 or 1 tick between measurement and torque; integral_limit [rad s]:
    clamp on int e; saturate: clip torques at the model's torque_limit.
    """

    rate_hz: float = static_field(1000.0)
    quantize: bool = static_field(True)
    velocity_cutoff_hz: float | None = static_field(None)
    delay_ticks: int = static_field(0)
    integral_limit: float = static_field(0.05)
    saturate: bool = static_field(True)

    def __post_init__(self):
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"ControllerConfig.rate_hz must be > 0, got {self.rate_hz}")
        if self.delay_ticks not in (0, 1):
            raise ValueError(f"ControllerConfig.delay_ticks must be 0 or 1, got {self.delay_ticks}")
        if self.velocity_cutoff_hz is not None and not self.velocity_cutoff_hz > 0:
            raise ValueError("ControllerConfig.velocity_cutoff_hz must be > 0 or None")
        if not self.integral_limit > 0:
            raise ValueError("ControllerConfig.integral_limit must be > 0")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def to_dict(self) -> dict:
        """Every setting, JSON-ready (what the runtime must run for the gains to hold)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerConfig":
        """From ``to_dict``'s keys; a key left out takes its default; ValueError on others."""
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown controller setting(s) {unknown}")
        try:
            return cls(**d)
        except TypeError as exc:  # e.g. a string where a number belongs
            raise ValueError(f"bad controller setting: {exc}") from None

    @property
    def filter_coefficient(self) -> float:
        """a of omega_f += (1 - a)(omega_raw - omega_f); 0 means no filter."""
        if self.velocity_cutoff_hz is None:
            return 0.0
        return math.exp(-2.0 * math.pi * self.velocity_cutoff_hz * self.dt)



@pytree_dataclass
class ControllerState:
    """What the controller remembers between ticks, each (..., 2)."""

    theta_prev: Any  # last measured angle [rad]
    omega: Any  # velocity estimate [rad/s]
    int_e: Any  # integral of the position error [rad s]
    tau_cmd_prev: Any  # last unsaturated command [N m]
    tau_sat_prev: Any  # last saturated command [N m]


def quantize(model: FiveBarParams, theta):
    """Encoder reading of ``theta`` [rad]: nearest count, with a straight-through gradient."""
    q = model.actuators.encoder_resolution
    return theta + jax.lax.stop_gradient(jnp.round(theta / q) * q - theta)


def measure(model: FiveBarParams, config: ControllerConfig, theta):
    return quantize(model, theta) if config.quantize else theta


def init_controller(model: FiveBarParams, config: ControllerConfig, theta0, omega0=None):
    """Controller state at power-on: encoder read at theta0, velocity estimate omega0 (or 0)."""
    th_m = measure(model, config, theta0)
    zero = jnp.zeros_like(th_m)
    return ControllerState(theta_prev=th_m, omega=zero if omega0 is None else omega0 + zero,
                           int_e=zero, tau_cmd_prev=zero, tau_sat_prev=zero)


def ctc_torque(model: FiveBarParams, gains: Gains, theta, omega, theta_ref, omega_ref,
               alpha_ref, int_e):
    """The CTC torque (before saturation), (..., 2) [N m]:
    inverse_dynamics(model, theta, omega, alpha_ref + Kp e + Kv e_dot + Ki int_e)."""
    alpha_cmd = commanded_acceleration(gains, theta_ref - theta, omega_ref - omega, int_e,
                                       alpha_ref)
    return inverse_dynamics(model, theta, omega, alpha_cmd)


def quantization_rms(model: FiveBarParams) -> float:
    """q / sqrt(12) [rad], the RMS of the encoder's rounding error (mean of the two joints'
    resolutions q): the floor under the RMS error a quantised loop can show."""
    return float(np.mean(np.asarray(model.actuators.encoder_resolution)) / np.sqrt(12.0))


def commanded_acceleration(gains: Gains, e, e_dot, int_e, alpha_ref):
    """alpha_ref + Kp e + Kv e_dot + Ki int_e [rad/s^2], joint by joint (element-wise: (..., 2)
    arrays, or one joint's components with that joint's gains, as in ``fused``)."""
    return alpha_ref + gains.kp * e + gains.kv * e_dot + gains.ki * int_e


def clamp(x, lo, hi):
    """x limited to [lo, hi], element-wise: the values of ``jnp.clip``, but by selects, so its
    derivative is 1 inside the bounds, 0 outside and 1 at a bound (``jnp.clip``'s max/min split
    a tie between both sides, which in reverse mode costs a division per bound and tick)."""
    return jnp.where(x > hi, hi, jnp.where(x < lo, lo, x))


def saturate(model: FiveBarParams, tau):
    lim = model.actuators.torque_limit
    return clamp(tau, -lim, lim)


def estimate_and_integrate(config: ControllerConfig, state: ControllerState, theta_measured,
                           theta_ref):
    """Steps 2-3 of the tick: (omega estimate, error e, anti-windup integral int_e).

    Joint by joint (element-wise), so ``state`` and the angles may be (..., 2) arrays or one
    joint's components (the fused kernel in ``fused`` calls it per joint)."""
    dt = config.dt
    a = config.filter_coefficient
    omega_raw = (theta_measured - state.theta_prev) * (1.0 / dt)  # a multiply, in reverse too
    omega = omega_raw if a == 0.0 else a * state.omega + (1.0 - a) * omega_raw
    e = theta_ref - theta_measured
    wound = (state.tau_cmd_prev != state.tau_sat_prev) & (state.tau_cmd_prev * e > 0)
    int_e = jnp.where(wound, state.int_e,
                      clamp(state.int_e + e * dt, -config.integral_limit,
                            config.integral_limit))
    return omega, e, int_e


def controller_step(model: FiveBarParams, gains: Gains, config: ControllerConfig,
                    state: ControllerState, theta_measured, theta_ref, omega_ref, alpha_ref):
    """One tick from an encoder reading; returns (new state, tau_cmd, tau_sat, tau_applied)."""
    omega, _, int_e = estimate_and_integrate(config, state, theta_measured, theta_ref)
    tau_cmd = ctc_torque(model, gains, theta_measured, omega, theta_ref, omega_ref, alpha_ref,
                         int_e)
    tau_sat = saturate(model, tau_cmd) if config.saturate else tau_cmd
    tau_applied = state.tau_sat_prev if config.delay_ticks == 1 else tau_sat
    new_state = ControllerState(theta_prev=theta_measured, omega=omega, int_e=int_e,
                                tau_cmd_prev=tau_cmd, tau_sat_prev=tau_sat)
    return new_state, tau_cmd, tau_sat, tau_applied
