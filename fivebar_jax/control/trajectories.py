"""Reference trajectories: Cartesian and joint position, velocity and acceleration.

Each generator is a pure JAX function of the sample times ``t`` (T,) [s] and its shape
parameters, so it jits and vmaps over e.g. a batch of periods or centres. It returns a
``Trajectory`` whose joint part (theta, omega, alpha) is what the controller tracks.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass

PAPER_CIRCLE_CENTER = (0.0775, 0.350)  # m
PAPER_CIRCLE_DIAMETER = 0.100  # m
PAPER_CIRCLE_START_ANGLE = -np.pi / 2  # rad: the circle starts at its lowest point


@pytree_dataclass
class Trajectory:
    """Sampled reference. t (T,) [s]; xy, vxy, axy (T, 2) [m, m/s, m/s^2] of P;
    theta, omega, alpha (T, 2) [rad, rad/s, rad/s^2] of the actuated joints."""

    t: Any
    xy: Any
    vxy: Any
    axy: Any
    theta: Any
    omega: Any
    alpha: Any

    @property
    def reference(self):
        """(theta, omega, alpha): what the controller tracks."""
        return self.theta, self.omega, self.alpha


def ticks(duration: float, rate_hz: float = 1000.0, dtype=None):
    """Control tick times [s]: 0, dt, ..., below ``duration`` (round(duration * rate) samples)."""
    n = int(round(duration * rate_hz))
    if n < 2:
        raise ValueError(f"duration {duration} s at {rate_hz} Hz gives fewer than 2 ticks")
    return jnp.arange(n, dtype=dtype) / rate_hz


def _min_jerk(tau):
    """s, ds/dtau, d2s/dtau2 of the quintic 10 tau^3 - 15 tau^4 + 6 tau^5 on tau in [0, 1]."""
    tau = jnp.clip(tau, 0.0, 1.0)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, ds, dds


def from_cartesian(p: FiveBarParams, t, xy, vxy, axy, mode=None) -> Trajectory:
    """Complete a Cartesian path with its joint motion by inverse kinematics."""
    th, w, a = kin.inverse_acceleration_kinematics(p, xy, vxy, axy, mode)
    return Trajectory(t=t, xy=xy, vxy=vxy, axy=axy, theta=th, omega=w, alpha=a)


def from_joint(p: FiveBarParams, t, theta, omega, alpha) -> Trajectory:
    """Complete a joint motion with the end effector's by forward kinematics."""
    return Trajectory(t=t, xy=kin.forward_kinematics(p, theta),
                      vxy=kin.end_effector_velocity(p, theta, omega),
                      axy=kin.end_effector_acceleration(p, theta, omega, alpha),
                      theta=theta, omega=omega, alpha=alpha)


def circle(p: FiveBarParams, t, center=PAPER_CIRCLE_CENTER, diameter=PAPER_CIRCLE_DIAMETER,
           period=4.0, ramp=1.0, start_angle=PAPER_CIRCLE_START_ANGLE, mode=None) -> Trajectory:
    """The paper's circle (counter-clockwise), starting at ``start_angle`` on it from rest.

    The angular rate rises from 0 to 2 pi / period over ``ramp`` seconds along a quintic
    (continuous acceleration); ramp = 0 starts at full speed (a step in velocity).
    """
    r = 0.5 * jnp.asarray(diameter)
    rate = 2.0 * jnp.pi / period
    if isinstance(ramp, (int, float)) and ramp == 0:
        phi, dphi, ddphi = rate * t, rate + 0.0 * t, 0.0 * t
    else:
        tau = t / ramp
        s_int = jnp.where(tau < 1.0, ramp * jnp.clip(tau, 0, 1) ** 4
                          * (2.5 - 3.0 * tau + tau**2), t - 0.5 * ramp)
        sig, dsig, _ = _min_jerk(tau)
        phi, dphi, ddphi = rate * s_int, rate * sig, rate * dsig / ramp
    phi = phi + start_angle
    e = jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
    n = jnp.stack([-jnp.sin(phi), jnp.cos(phi)], -1)
    xy = jnp.asarray(center) + r * e
    vxy = r * dphi[..., None] * n
    axy = r * ddphi[..., None] * n - r * (dphi**2)[..., None] * e
    return from_cartesian(p, t, xy, vxy, axy, mode)


def line(p: FiveBarParams, t, start, end, duration, t0=0.0, mode=None) -> Trajectory:
    """Straight line from ``start`` to ``end`` (m) with minimum-jerk timing over ``duration``
    seconds starting at ``t0``; at rest before and after."""
    start, end = jnp.asarray(start), jnp.asarray(end)
    s, ds, dds = _min_jerk((t - t0) / duration)
    d = end - start
    return from_cartesian(p, t, start + s[..., None] * d, (ds / duration)[..., None] * d,
                          (dds / duration**2)[..., None] * d, mode)


def point_to_point(p: FiveBarParams, t, start, end, duration, t0=0.0, mode=None) -> Trajectory:
    """Minimum-jerk motion in joint space between two end-effector points (a curved path)."""
    th0 = kin.inverse_kinematics(p, jnp.asarray(start), mode)
    th1 = kin.inverse_kinematics(p, jnp.asarray(end), mode)
    s, ds, dds = _min_jerk((t - t0) / duration)
    d = th1 - th0
    return from_joint(p, t, th0 + s[..., None] * d, (ds / duration)[..., None] * d,
                      (dds / duration**2)[..., None] * d)


def fourier_excitation(p: FiveBarParams, t, theta0, a, b, base_frequency) -> Trajectory:
    """Periodic joint-space excitation (Swevers et al.):

        theta_j(t) = theta0_j + sum_l a_jl / (l wf) sin(l wf t) - b_jl / (l wf) cos(l wf t)

    theta0 (2,) [rad]; a, b (2, n_harmonics) [rad/s]; base_frequency wf / 2 pi [Hz].
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    wf = 2.0 * jnp.pi * base_frequency
    harm = jnp.arange(1, a.shape[-1] + 1) * wf  # (n,)
    ph = t[..., None] * harm  # (T, n)
    s, c = jnp.sin(ph), jnp.cos(ph)
    theta = jnp.asarray(theta0) + (s @ (a / harm).T) - (c @ (b / harm).T)
    omega = c @ a.T + s @ b.T
    alpha = -(s * harm) @ a.T + (c * harm) @ b.T
    return from_joint(p, t, theta, omega, alpha)


def rest_to_rest(a, b):
    """``fourier_excitation`` coefficients a, b (2, n) with the first harmonic's replaced so
    that the excitation starts at rest: omega(0) = sum_l a_l = 0 and
    alpha(0) = wf sum_l l b_l = 0. NumPy in, NumPy out; JAX arrays (differentiable) otherwise."""
    xp = np if isinstance(a, np.ndarray) and isinstance(b, np.ndarray) else jnp
    ell = xp.arange(1, a.shape[-1] + 1)
    a0 = -xp.sum(a[:, 1:], axis=1, keepdims=True)
    b0 = -xp.sum(ell[1:] * b[:, 1:], axis=1, keepdims=True)
    return xp.concatenate([a0, a[:, 1:]], axis=1), xp.concatenate([b0, b[:, 1:]], axis=1)


def check_trajectory(p: FiveBarParams, traj: Trajectory, margin=kin.DEFAULT_SINGULARITY_MARGIN):
    """Raise KinematicsError if the reference leaves the workspace or nears a singularity."""
    kin.check_reachable(p, traj.xy)
    kin.check_configuration(p, traj.theta, margin)
    if not np.all(np.isfinite(np.asarray(traj.alpha))):
        raise kin.KinematicsError("reference has non-finite joint accelerations")


TIME_LAWS = ("min_jerk", "trapezoidal")


def trapezoidal(tau, accel_fraction=0.25):
    """s, ds/dtau, d2s/dtau2 of the trapezoidal-velocity law on tau in [0, 1]: constant
    acceleration over the first ``accel_fraction`` of the move, cruise, and the mirror
    deceleration (0 < accel_fraction <= 0.5; 0.5 is the triangular profile). s(0) = 0,
    s(1) = 1, at rest at both ends; the acceleration steps at the phase boundaries."""
    f = accel_fraction
    if isinstance(f, (int, float)) and not 0 < f <= 0.5:
        raise ValueError(f"accel_fraction must be in (0, 0.5], got {f}")
    tau = jnp.clip(tau, 0.0, 1.0)
    peak = 1.0 / (1.0 - f)  # cruise speed ds/dtau: the area under the trapezoid is 1
    acc = peak / f
    rise = tau < f
    fall = tau > 1.0 - f
    u = 1.0 - tau
    s = jnp.where(rise, 0.5 * acc * tau**2,
                  jnp.where(fall, 1.0 - 0.5 * acc * u**2, 0.5 * acc * f**2 + peak * (tau - f)))
    ds = jnp.where(rise, acc * tau, jnp.where(fall, acc * u, peak))
    dds = jnp.where(rise, acc, jnp.where(fall, -acc, 0.0))
    inside = (tau > 0.0) & (tau < 1.0)
    return s, ds, jnp.where(inside, dds, 0.0)


def time_law(name: str, tau, accel_fraction=0.25):
    """s, ds/dtau, d2s/dtau2 of the named law (``TIME_LAWS``) on tau in [0, 1]."""
    if name == "min_jerk":
        return _min_jerk(tau)
    if name == "trapezoidal":
        return trapezoidal(tau, accel_fraction)
    raise ValueError(f"unknown time law {name!r} (choose from {list(TIME_LAWS)})")


def _through_waypoints(t, times, points, law, accel_fraction):
    """Rest-to-rest straight segments between consecutive ``points`` (N, 2) reached at
    ``times`` (N,) [s], each timed by ``law``; (value, rate, acceleration), each (T, 2)."""
    times = np.asarray(times, dtype=float)
    points = jnp.asarray(points)
    k = jnp.clip(jnp.searchsorted(jnp.asarray(times), t, side="right") - 1, 0,
                 len(times) - 2)
    t0, t1 = jnp.asarray(times)[k], jnp.asarray(times)[k + 1]
    length = t1 - t0
    s, ds, dds = time_law(law, (t - t0) / length, accel_fraction)
    d = points[k + 1] - points[k]
    return (points[k] + s[..., None] * d, (ds / length)[..., None] * d,
            (dds / length**2)[..., None] * d)


def waypoints(p: FiveBarParams, t, times, points, law: str = "min_jerk",
              space: str = "task", accel_fraction=0.25, mode=None) -> Trajectory:
    """A pick-and-place style motion: from rest at each waypoint to rest at the next.

    times (N,) [s], strictly increasing arrival times (N >= 2); points (N, 2): end-effector
    points [m] (space="task", straight lines in the plane) or joint angles [rad]
    (space="joint", straight lines in joint space); law: "min_jerk" (quintic) or
    "trapezoidal" (``trapezoidal`` with ``accel_fraction``). Before the first and after the
    last time the motion rests at the first and last point."""
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or len(times) < 2 or np.any(np.diff(times) <= 0):
        raise ValueError("waypoint times must be a strictly increasing list of >= 2 values")
    value, rate, acc = _through_waypoints(t, times, points, law, accel_fraction)
    if space == "task":
        return from_cartesian(p, t, value, rate, acc, mode)
    if space == "joint":
        return from_joint(p, t, value, rate, acc)
    raise ValueError(f"space must be 'task' or 'joint', got {space!r}")
