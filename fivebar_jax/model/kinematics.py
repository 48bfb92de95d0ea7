"""Position, velocity and acceleration kinematics of the five-bar, in closed form.

Every function is pure, takes ``FiveBarParams`` first, broadcasts over leading batch
dimensions (``(..., 2)`` in, ``(..., 2)`` out) and works under jit, vmap and grad.
Angles are absolute link angles from +x [rad]; positions [m]; rates [rad/s, m/s].

The closed forms are derived from the loop closure

    B + L2 e(theta2) + L3 e(theta3) = P = A + L5 e(theta5) + L4 e(theta4),  e(t) = (cos t, sin t)

(the paper's eqs. 2-45 carry typos; these are re-derived and tested against autodiff).
Inputs outside the workspace give NaN inside jit; use ``check_reachable`` /
``check_configuration`` at the edges for a clear error.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from fivebar_jax.model import closed_form as cf
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.spec.limits import default_limits


class KinematicsError(ValueError):
    """Unreachable point, unassemblable configuration or a configuration near a singularity."""


def _e(t):
    return jnp.stack([jnp.cos(t), jnp.sin(t)], axis=-1)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _perp(e):
    return jnp.stack([-e[..., 1], e[..., 0]], axis=-1)


def _triangle_angle(adjacent, opposite, r):
    """Angle at a vertex between sides ``adjacent`` and ``r`` of a triangle with third side
    ``opposite`` (law of cosines, via atan2 for accuracy); NaN if the triangle cannot close."""
    c = (adjacent**2 + r**2 - opposite**2) / (2.0 * adjacent * r)
    return jnp.arctan2(jnp.sqrt(1.0 - c * c), c)


def base_points(p: FiveBarParams):
    """A (motor of link 5) and B (motor of link 2), each (2,)."""
    zero = jnp.zeros_like(p.lengths[0])
    return jnp.stack([zero, zero]), jnp.stack([p.lengths[0], zero])


def inverse_kinematics(p: FiveBarParams, xy, mode=None):
    """End-effector position P (..., 2) [m] -> actuated angles (theta2, theta5) (..., 2).

    ``mode`` = (sign for leg 2, sign for leg 5), the sign of cross(P - base, knee - base);
    default ``p.working_mode`` (the paper's elbows-out (-1, +1)). Angles are continuous for P
    above the base line.
    """
    s2, s5 = p.working_mode if mode is None else mode
    l2, l3, l4, l5 = (p.lengths[i] for i in range(1, 5))
    a, b = base_points(p)
    d2, d5 = xy - b, xy - a
    r2, r5 = jnp.linalg.norm(d2, axis=-1), jnp.linalg.norm(d5, axis=-1)
    th2 = jnp.arctan2(d2[..., 1], d2[..., 0]) + s2 * _triangle_angle(l2, l3, r2)
    th5 = jnp.arctan2(d5[..., 1], d5[..., 0]) + s5 * _triangle_angle(l5, l4, r5)
    return jnp.stack([th2, th5], axis=-1)


def knee_points(p: FiveBarParams, th):
    """C (tip of link 2) and D (tip of link 5), each (..., 2)."""
    a, b = base_points(p)
    return b + p.lengths[1] * _e(th[..., 0]), a + p.lengths[4] * _e(th[..., 1])


def _unpack(x):
    return (x[..., 0], x[..., 1])


def _pack(v):
    return jnp.stack(v, axis=-1)


def _lengths(p):
    return tuple(p.lengths[i] for i in range(5))


def _configuration(p, th, assembly=None) -> cf.Configuration:
    """``closed_form.configuration`` of the actuated angles (..., 2) (see ``link_directions``
    for the assembly mode)."""
    sigma = p.assembly_mode if assembly is None else assembly
    return cf.configuration(_lengths(p), sigma, th[..., 0], th[..., 1])


def link_directions(p: FiveBarParams, th, assembly=None):
    """Unit vectors along links 2, 3, 4, 5: (e2, e3, e4, e5), each (..., 2).

    ``assembly`` = sign of cross(C - D, P - D); default ``p.assembly_mode`` (paper: +1, P
    above the line D->C). NaN where the loop cannot be assembled (|C - D| > L3 + L4).
    """
    conf = _configuration(p, th, assembly)
    return tuple(_pack(e) for e in (conf.e2, conf.e3, conf.e4, conf.e5))


def passive_angles(p: FiveBarParams, th, assembly=None):
    """Actuated angles (..., 2) -> passive angles (theta3, theta4) (..., 2) (see
    ``link_directions`` for the assembly mode)."""
    _, e3, e4, _ = link_directions(p, th, assembly)
    return jnp.stack([jnp.arctan2(e3[..., 1], e3[..., 0]), jnp.arctan2(e4[..., 1], e4[..., 0])],
                     axis=-1)


def forward_kinematics(p: FiveBarParams, th, assembly=None):
    """Actuated angles (..., 2) -> end-effector position P (..., 2) [m]."""
    _, _, e4, _ = link_directions(p, th, assembly)
    _, d = knee_points(p, th)
    return d + p.lengths[3] * e4


def link_angles(p: FiveBarParams, th, assembly=None):
    """(theta2, theta3, theta4, theta5), each (...,)."""
    th34 = passive_angles(p, th, assembly)
    return th[..., 0], th34[..., 0], th34[..., 1], th[..., 1]


def _mat2(a00, a01, a10, a11):
    return jnp.stack([jnp.stack([a00, a01], -1), jnp.stack([a10, a11], -1)], -2)


def matvec2(m, v):
    """m @ v for (..., 2, 2) and (..., 2), written out (no dot kernel inside fused loops)."""
    return jnp.stack([m[..., 0, 0] * v[..., 0] + m[..., 0, 1] * v[..., 1],
                      m[..., 1, 0] * v[..., 0] + m[..., 1, 1] * v[..., 1]], -1)


def passive_jacobian(p: FiveBarParams, th, assembly=None):
    """d(theta3, theta4)/d(theta2, theta5), (..., 2, 2): passive rates = Jp @ omega
    (formulas in ``closed_form.Configuration``)."""
    conf = _configuration(p, th, assembly)
    return _mat2(conf.j00, conf.j01, conf.j10, conf.j11)


def passive_rates(p: FiveBarParams, th, w, assembly=None):
    """(omega3, omega4) (..., 2) from actuated angles and rates (..., 2)."""
    return _pack(cf.passive_rates(_configuration(p, th, assembly), *_unpack(w)))


def jacobian(p: FiveBarParams, th, assembly=None):
    """J (..., 2, 2) with V_P = J @ omega."""
    return _mat2(*cf.jacobian(_lengths(p), _configuration(p, th, assembly)))


def inverse_jacobian(p: FiveBarParams, th, assembly=None):
    """J^-1 (..., 2, 2) with omega = J^-1 @ V_P (the paper's eq. 21, re-derived):
    rows e3 / (L2 sin(t3 - t2)) and e4 / (L5 sin(t4 - t5))."""
    conf = _configuration(p, th, assembly)
    l2, l5 = p.lengths[1], p.lengths[4]
    row2 = _pack(conf.e3) / (l2 * conf.s23)[..., None]
    row5 = _pack(conf.e4) / (l5 * conf.s54)[..., None]
    return jnp.stack([row2, row5], axis=-2)


def _passive_bias(p, conf: cf.Configuration, w):
    """(b3, b4) of ``closed_form.passive_bias`` at rates w (..., 2)."""
    w2, w5 = _unpack(w)
    return cf.passive_bias(_lengths(p), conf, w2, *cf.passive_rates(conf, w2, w5), w5)


def passive_acceleration_bias(p: FiveBarParams, th, w, assembly=None):
    """Velocity-product part of the passive accelerations, (..., 2):
    (alpha3, alpha4) = Jp @ alpha + bias."""
    return _pack(_passive_bias(p, _configuration(p, th, assembly), w))


def end_effector_velocity(p: FiveBarParams, th, w, assembly=None):
    """V_P (..., 2) [m/s]."""
    return matvec2(jacobian(p, th, assembly), w)


def end_effector_acceleration(p: FiveBarParams, th, w, alpha, assembly=None):
    """A_P (..., 2) [m/s^2] from actuated angles, rates and accelerations."""
    conf = _configuration(p, th, assembly)
    e2, e3 = _pack(conf.e2), _pack(conf.e3)
    l2, l3 = p.lengths[1], p.lengths[2]
    w3, _ = cf.passive_rates(conf, *_unpack(w))
    a3 = cf.passive_rates(conf, *_unpack(alpha))[0] + _passive_bias(p, conf, w)[0]
    n2, n3 = _perp(e2), _perp(e3)
    return (l2 * (alpha[..., 0:1] * n2 - w[..., 0:1] ** 2 * e2)
            + l3 * (a3[..., None] * n3 - w3[..., None] ** 2 * e3))


def inverse_acceleration_kinematics(p: FiveBarParams, xy, vxy, axy, mode=None):
    """(theta, omega, alpha) (..., 2) each, from P, V_P and A_P of the end effector.

    alpha = J^-1 (A_P - dJ/dt omega) written out per leg (the paper's eqs. 44-45 drop the
    derivative of J^-1; this is re-derived):
      alpha2 = (A_P . e3 + L2 w2^2 cos(t3 - t2) + L3 w3^2) / (L2 sin(t3 - t2)), same for leg 5.
    The passive rates come from V_P directly, so the result does not depend on the assembly mode.
    """
    th = inverse_kinematics(p, xy, mode)
    l2, l3, l4, l5 = (p.lengths[i] for i in range(1, 5))
    c, d = knee_points(p, th)
    e2, e5 = _e(th[..., 0]), _e(th[..., 1])
    e3 = (xy - c) / l3
    e4 = (xy - d) / l4
    s32 = _cross(e2, e3)  # sin(t3 - t2)
    s45 = _cross(e5, e4)  # sin(t4 - t5)
    w2 = _dot(e3, vxy) / (l2 * s32)
    w5 = _dot(e4, vxy) / (l5 * s45)
    w3 = _dot(e2, vxy) / (l3 * -s32)
    w4 = _dot(e5, vxy) / (l4 * -s45)
    a2 = (_dot(axy, e3) + l2 * w2**2 * _dot(e2, e3) + l3 * w3**2) / (l2 * s32)
    a5 = (_dot(axy, e4) + l5 * w5**2 * _dot(e5, e4) + l4 * w4**2) / (l5 * s45)
    return th, jnp.stack([w2, w5], -1), jnp.stack([a2, a5], -1)


class Singularity(NamedTuple):
    """Distances from the two kinds of singularity, each (...,) in [0, 1].

    type1: min(|sin(t3 - t2)|, |sin(t4 - t5)|): a leg fully stretched or folded
           (serial singularity; J^-1 blows up, the end effector loses a direction).
    type2: |sin(t3 - t4)|: links 3 and 4 aligned (parallel singularity; J blows up, the
           actuators lose control of the end effector).
    """

    type1: jnp.ndarray
    type2: jnp.ndarray


def singularity_measures(p: FiveBarParams, th, assembly=None) -> Singularity:
    return Singularity(*cf.singularity(_configuration(p, th, assembly)))


def reachability_margin(p: FiveBarParams, xy):
    """Signed margin [m] of P inside both legs' annuli, (...,): > 0 reachable, < 0 not.

    Leg 2 reaches |P - B| in [|L2 - L3|, L2 + L3]; leg 5 reaches |P - A| in [|L5 - L4|, L5 + L4].
    """
    l2, l3, l4, l5 = (p.lengths[i] for i in range(1, 5))
    a, b = base_points(p)
    r2 = jnp.linalg.norm(xy - b, axis=-1)
    r5 = jnp.linalg.norm(xy - a, axis=-1)
    return jnp.min(jnp.stack([l2 + l3 - r2, r2 - jnp.abs(l2 - l3),
                              l5 + l4 - r5, r5 - jnp.abs(l5 - l4)], -1), axis=-1)


# |sin| below which a configuration counts as near-singular: the runtime monitor's default
DEFAULT_SINGULARITY_MARGIN = default_limits()["singularity_margin"]


def check_reachable(p: FiveBarParams, xy, margin: float = 0.0) -> None:
    """Raise KinematicsError naming the first point that is outside the workspace."""
    m = np.asarray(reachability_margin(p, jnp.asarray(xy)))
    xy = np.asarray(xy).reshape(-1, 2)
    bad = np.flatnonzero(~(m.reshape(-1) > margin))
    if bad.size:
        i = int(bad[0])
        raise KinematicsError(
            f"unreachable point P = ({xy[i, 0]:.4f}, {xy[i, 1]:.4f}) m "
            f"({bad.size} of {m.size} points outside the workspace by margin {margin} m)")


def check_configuration(p: FiveBarParams, th, margin: float = DEFAULT_SINGULARITY_MARGIN,
                        assembly=None) -> None:
    """Raise KinematicsError if any configuration (..., 2) is unassemblable or near-singular."""
    th_np = np.asarray(th).reshape(-1, 2)
    s = singularity_measures(p, jnp.asarray(th_np), assembly)
    t1, t2 = np.asarray(s.type1), np.asarray(s.type2)
    nan = np.flatnonzero(~np.isfinite(t1) | ~np.isfinite(t2))
    if nan.size:
        i = int(nan[0])
        raise KinematicsError(
            f"configuration theta = ({th_np[i, 0]:.4f}, {th_np[i, 1]:.4f}) rad cannot be "
            "assembled (|C - D| > L3 + L4 or a NaN input)")
    near = (t1 < margin) | (t2 < margin)
    if np.any(near):
        i = int(np.flatnonzero(near)[0])
        kinds = [f"{name} singularity ({what}: measure {val[i]:.3g} < margin {margin})"
                 for name, val, what in (("type 1", t1, "a leg stretched or folded"),
                                         ("type 2", t2, "links 3 and 4 aligned"))
                 if val[i] < margin]
        raise KinematicsError(
            f"configuration theta = ({th_np[i, 0]:.4f}, {th_np[i, 1]:.4f}) rad is near a "
            + " and a ".join(kinds))


def sample_states(p: FiveBarParams, n: int, seed: int = 0, speed: float = 2.0,
                  margin: float = 0.1, box=((-0.15, 0.35), (0.1, 0.45))):
    """n random assembled states away from singularities, for checks against other models:
    P uniform in ``box`` ((x_lo, x_hi), (y_lo, y_hi)) [m] and at least 1 cm inside the
    workspace, working mode of ``p``, both singularity measures above ``margin``; rates
    omega ~ N(0, speed^2) [rad/s]. Returns NumPy (theta, omega), each (n, 2)."""
    rng = np.random.default_rng(seed)
    (x_lo, x_hi), (y_lo, y_hi) = box
    xy = np.stack([rng.uniform(x_lo, x_hi, 4 * n), rng.uniform(y_lo, y_hi, 4 * n)], -1)
    xy = xy[np.asarray(reachability_margin(p, jnp.asarray(xy))) > 0.01]
    th = inverse_kinematics(p, jnp.asarray(xy))
    s = singularity_measures(p, th)
    keep = (np.asarray(s.type1) > margin) & (np.asarray(s.type2) > margin)
    th = np.asarray(th)[keep][:n]
    if th.shape[0] < n:
        raise ValueError(f"sample_states: only {th.shape[0]} of {n} states in the box are "
                         "assembled and non-singular; widen the box or lower the margin")
    return th, rng.normal(0.0, speed, th.shape)
