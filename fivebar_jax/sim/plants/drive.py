"""Plants with the drive effects of ``model.drive``: the current loop and a compliant,
backlashed transmission (``DrivePlant``), and the latency from reading to torque
(``LatencyPlant``, around any plant). ``make_plant`` picks the cheapest plant that has the
params' effects: the rigid ``AnalyticPlant`` for the ideal drive.

Each plant has the interface of ``plants.base`` plus ``encoder_angle(state)``: the true angle
(2,) the encoder reads (the rotor's with a compliant transmission and the encoder on the
motor), which the rollout quantises; ``observe`` gives the link's, which the tool tip follows.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model import drive as drv
from fivebar_jax.model.dynamics import forward_dynamics
from fivebar_jax.model.friction import friction_torque, without_friction
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim.plants.analytic import INTEGRATORS, AnalyticPlant
from fivebar_jax.struct import pytree_dataclass, static_field


def encoder_angle(plant, state):
    """The true angle (2,) the encoder of ``plant`` reads in ``state``: ``plant.encoder_angle``
    where the plant has one, else the observed (link) angle."""
    if hasattr(plant, "encoder_angle"):
        return plant.encoder_angle(state)
    return plant.observe(state)[0]


@pytree_dataclass
class DriveState:
    """theta, omega: link angles [rad] and rates [rad/s]; rotor, rotor_rate: the rotor's angle
    and rate at the joint side (None for a rigid transmission); torque: the motor torque the
    current loop has reached [N m]. Each (2,)."""

    theta: Any
    omega: Any
    rotor: Any
    rotor_rate: Any
    torque: Any


@pytree_dataclass
class DrivePlant:
    """The five-bar behind drives with a first-order current loop and, with
    ``params.drive.transmission == "compliant"``, a transmission of finite stiffness, damping
    and backlash between rotor (armature, the params' friction) and link (no armature, no
    friction); rigid: the armature and friction act on the joint as in ``AnalyticPlant``.

    integrator: "rk4" or "euler" (semi-implicit: rates first); substeps per ``step``;
    backlash_smoothing [rad]: 0 evaluates the hard dead band, > 0 its softplus version
    (``drive.dead_band``: smooth gradients for tuning). The current loop is integrated
    exactly over each substep (the torque held by the integrator is its value at the stage's
    time), as MuJoCo's ``filterexact`` actuators do.
    """

    params: FiveBarParams
    integrator: str = static_field("rk4")
    substeps: int = static_field(4)
    backlash_smoothing: float = static_field(0.0)

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"DrivePlant.integrator must be one of {INTEGRATORS}, "
                             f"got {self.integrator!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"DrivePlant.substeps must be an int >= 1, got {self.substeps}")
        if not self.backlash_smoothing >= 0:
            raise ValueError("DrivePlant.backlash_smoothing must be >= 0")

    @property
    def drive(self) -> drv.DriveParams:
        return self.params.drive

    def init(self, theta0, omega0) -> DriveState:
        """At rest in the transmission: rotor on the link, no motor torque yet."""
        th = jnp.asarray(theta0)
        w = jnp.asarray(omega0) + jnp.zeros_like(th)
        rotor, rate = (th, w) if self.drive.compliant else (None, None)
        return DriveState(theta=th, omega=w, rotor=rotor, rotor_rate=rate,
                          torque=jnp.zeros_like(th))

    def observe(self, state: DriveState):
        return state.theta, state.omega

    def encoder_angle(self, state: DriveState):
        return state.rotor if self.drive.encoder_on_motor else state.theta

    def accelerations(self, state: DriveState, torque):
        """(link acceleration, rotor acceleration or None) [rad/s^2] at ``state`` under the
        motor torque ``torque`` (2,) [N m]."""
        if not self.drive.compliant:
            return forward_dynamics(self.params, state.theta, state.omega, torque), None
        a = self.params.actuators
        tau_t = drv.transmission_torque(self.drive, state.rotor - state.theta,
                                        state.rotor_rate - state.omega,
                                        self.backlash_smoothing)
        link = forward_dynamics(link_side(self.params), state.theta, state.omega, tau_t)
        rotor = (torque - tau_t - friction_torque(a, state.rotor_rate)) / a.armature
        return link, rotor

    def step(self, state: DriveState, tau, dt):
        """``substeps`` integration steps over dt [s] under the command tau (2,) [N m]."""
        tc = self.drive.current_time_constant
        return drive_substeps(self.accelerations, lambda t: drv.current_loop_decay(tc, t),
                              state, tau, dt, self.integrator, self.substeps)


def link_side(params: FiveBarParams) -> FiveBarParams:
    """The link side of a compliant transmission: the params without armature and friction
    (those act on the rotor)."""
    a = params.actuators
    z = jnp.zeros_like(jnp.asarray(a.armature))
    return params.replace(actuators=without_friction(a).replace(armature=z))


def drive_substeps(accelerations, decay, state: DriveState, tau, dt, integrator: str,
                   substeps: int) -> DriveState:
    """``substeps`` steps of ``integrator`` over dt [s] under the command tau [N m]:
    accelerations(state, torque) -> (link, rotor or None) and decay(t), the current loop's
    ``current_loop_decay`` after t s, are the plant's (decay None: an ideal current loop, the
    torque is tau). The state's leaves need only +, - and * (arrays of any shape, or the fused
    kernel's per-joint pairs)."""
    h = dt / substeps

    def torque_at(s, t):  # the current loop's torque t seconds into the substep
        return tau if decay is None else tau + (s.torque - tau) * decay(t)

    sub = _rk4 if integrator == "rk4" else _euler
    for _ in range(substeps):
        state = sub(accelerations, state, torque_at, h)
    return state


def _advance(s: DriveState, h, rates, accels, torque) -> DriveState:
    """s moved by h along (link rate, rotor rate) and (link, rotor) accelerations."""
    w, rw = rates
    a, ra = accels
    return DriveState(theta=s.theta + h * w, omega=s.omega + h * a,
                      rotor=None if s.rotor is None else s.rotor + h * rw,
                      rotor_rate=None if s.rotor is None else s.rotor_rate + h * ra,
                      torque=torque)


def _euler(accelerations, s: DriveState, torque_at, h) -> DriveState:
    """Semi-implicit Euler: rates with the accelerations at the step's start, then angles with
    the new rates; the torque at the start of the step acts over it."""
    a, ra = accelerations(s, torque_at(s, 0.0))
    w = s.omega + h * a
    rw = None if s.rotor is None else s.rotor_rate + h * ra
    return DriveState(theta=s.theta + h * w, omega=w,
                      rotor=None if s.rotor is None else s.rotor + h * rw, rotor_rate=rw,
                      torque=torque_at(s, h))


def _rk4(accelerations, s: DriveState, torque_at, h) -> DriveState:
    """Classical RK4 on (angles, rates); the current loop's torque exact at each stage time."""

    def deriv(x: DriveState, t):
        return (x.omega, x.rotor_rate), accelerations(x, torque_at(s, t))

    k1 = deriv(s, 0.0)
    x2 = _advance(s, 0.5 * h, *k1, s.torque)
    k2 = deriv(x2, 0.5 * h)
    x3 = _advance(s, 0.5 * h, *k2, s.torque)
    k3 = deriv(x3, 0.5 * h)
    x4 = _advance(s, h, *k3, s.torque)
    k4 = deriv(x4, h)

    def comb(i, j):
        parts = [k[i][j] for k in (k1, k2, k3, k4)]
        if parts[0] is None:
            return None
        return (parts[0] + 2 * parts[1] + 2 * parts[2] + parts[3]) / 6.0

    return _advance(s, h, (comb(0, 0), comb(0, 1)), (comb(1, 0), comb(1, 1)), torque_at(s, h))


@pytree_dataclass
class LatencyPlant:
    """``inner`` with the command of each tick reaching it ``latency`` s late: over a tick of
    dt it runs ``latency`` s under the previous tick's command, then dt - latency s under the
    new one (0 <= latency <= dt; latency = dt is the controller's one-tick delay).

    latency: scalar [s], traced (so plants of a batch may differ); or, for plants that need
    a concrete step (MuJoCo's: whole timesteps) under jit, ``LatencyPlant.fixed(inner, s)``:
    a static latency. The state is (inner state, the previous command (2,)); the first
    tick's "previous" command is 0.
    """

    inner: Any
    latency: Any = None
    fixed_latency: float | None = static_field(None)

    @staticmethod
    def fixed(inner, latency: float) -> LatencyPlant:
        """``inner`` with a latency of ``latency`` s that jit does not trace."""
        return LatencyPlant(inner, None, float(latency))

    @property
    def params(self):
        return self.inner.params

    def init(self, theta0, omega0):
        return (self.inner.init(theta0, omega0), jnp.zeros_like(jnp.asarray(theta0)))

    def observe(self, state):
        return self.inner.observe(state[0])

    def encoder_angle(self, state):
        return encoder_angle(self.inner, state[0])

    def step(self, state, tau, dt):
        s, previous = state
        latency = self.latency if self.fixed_latency is None else self.fixed_latency
        s = split_by_latency(self.inner.step, s, previous, tau, latency, dt)
        return (s, jnp.asarray(tau) + jnp.zeros_like(previous))


def split_by_latency(step, state, previous, tau, latency, dt):
    """state after one tick of dt [s] whose first ``latency`` s (clipped to [0, dt]) run under
    the previous command and the rest under tau: step(state, torque, duration) -> state.
    latency: a scalar, or per-robot values (B,) of a batch. A concrete scalar stays a Python float (plants with a fixed step, MuJoCo's, need one) and a
    part of zero length is not run; a traced one runs both parts."""
    if isinstance(latency, jax.core.Tracer) or np.ndim(latency) > 0:
        late = jnp.clip(latency, 0.0, dt)
    else:
        late = float(np.clip(np.asarray(latency, dtype=float), 0.0, dt))
    if not (isinstance(late, float) and late == 0.0):
        state = step(state, previous, late)
    if not (isinstance(late, float) and late == dt):
        state = step(state, tau, dt - late)
    return state


def make_plant(params: FiveBarParams, integrator: str = "rk4", substeps: int = 1,
               drive_substeps: int = 4, backlash_smoothing: float = 0.0,
               latency: bool | None = None, current_loop: bool | None = None):
    """The plant of ``params``: ``AnalyticPlant`` for the ideal drive (today's model, the
    fastest), else ``DrivePlant`` (``drive_substeps`` integration steps per tick, or per part
    of a tick split by the latency), wrapped in ``LatencyPlant`` when the drive has latency.

    latency, current_loop: None decides from the params' values (traced values count as
    present); True / False forces the wrapper or the current loop's plant (e.g. for a batch
    whose sampled values are traced).
    """
    d = params.drive
    if latency is None:
        latency = not drv.concretely_zero(d.latency)
    if current_loop is None:
        current_loop = not drv.concretely_zero(d.current_time_constant)
    if d.compliant or current_loop:
        plant = DrivePlant(params, integrator, drive_substeps, backlash_smoothing)
    else:
        plant = AnalyticPlant(params, integrator, substeps)
    return LatencyPlant(plant, d.latency) if latency else plant
