"""Rigid-body dynamics of the five-bar in the actuated coordinates q = (theta2, theta5).

    tau = M(q) alpha + C(q, w) w + g(q) + tau_friction(w)

M includes the armature (reflected rotor inertia) of each actuated joint; friction is a
separate term (``actuators.friction_torque``). Two implementations of (M, C w, g):

* ``method="closed_form"`` (default, the hot path): hand-derived link Jacobians and their
  velocity-product terms, no nested autodiff.
* ``method="autodiff"``: the paper's method (eqs. 47-49): M = sum J_i^T M_i J_i,
  C w = sum J_i^T M_i (dJ_i/dt w), g = -sum J_i^T m_i g_vec, with each link's Jacobian J_i
  (centre-of-mass velocity and angular rate per unit omega) and its time derivative taken by
  JAX from the loop-closure kinematics. The tests hold the closed form to it.

Shapes: th, w, alpha, tau (..., 2); M (..., 2, 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fivebar_jax import kinematics as kin
from fivebar_jax.actuators import friction_torque
from fivebar_jax.params import FiveBarParams


def _e(t):
    return jnp.stack([jnp.cos(t), jnp.sin(t)], axis=-1)


def _perp(e):
    return jnp.stack([-e[..., 1], e[..., 0]], axis=-1)


def _outer_col(v, col):
    """(..., 2) vector times the unit row vector [1, 0] (col 0) or [0, 1] (col 1) -> (..., 2, 2)."""
    z = jnp.zeros_like(v)
    return jnp.stack([v, z] if col == 0 else [z, v], axis=-1)


def _link_kinematics(p: FiveBarParams, th, w):
    """Per body (links 2, 3, 4, 5, payload at P): centre-of-mass Jacobian Jv (..., 2, 2),
    angular-rate row Jw (..., 2) and the velocity-product accelerations (dJv/dt w, dJw/dt w).

    Returns stacked arrays with a body axis of length 5 in position -3 / -2.
    """
    t2, t3, t4, t5 = kin.link_angles(p, th)
    l2, l3, l5 = p.lengths[1], p.lengths[2], p.lengths[4]
    r, beta = p.com_distance, p.com_angle
    jp = kin.passive_jacobian(p, th)
    w34 = jnp.einsum("...ij,...j->...i", jp, w)
    b34 = kin.passive_acceleration_bias(p, th, w)
    w2, w5, w3, w4 = w[..., 0], w[..., 1], w34[..., 0], w34[..., 1]
    b3, b4 = b34[..., 0], b34[..., 1]

    e2, e3, e5 = _e(t2), _e(t3), _e(t5)
    c2, c3, c4, c5 = (_e(t + beta[i]) for i, t in enumerate((t2, t3, t4, t5)))
    sq = lambda x: (x**2)[..., None]  # noqa: E731
    col = lambda x: x[..., None]  # noqa: E731

    # link 2: B + r2 e(t2 + b2)
    jv2 = _outer_col(r[0] * _perp(c2), 0)
    a2 = -r[0] * sq(w2) * c2
    # link 5: A + r5 e(t5 + b5)
    jv5 = _outer_col(r[3] * _perp(c5), 1)
    a5 = -r[3] * sq(w5) * c5
    # link 3: C + r3 e(t3 + b3), C = B + L2 e(t2)
    jv3 = _outer_col(l2 * _perp(e2), 0) + r[1] * _perp(c3)[..., :, None] * jp[..., None, 0, :]
    a3 = -l2 * sq(w2) * e2 + r[1] * (col(b3) * _perp(c3) - sq(w3) * c3)
    # link 4: D + r4 e(t4 + b4), D = A + L5 e(t5)
    jv4 = _outer_col(l5 * _perp(e5), 1) + r[2] * _perp(c4)[..., :, None] * jp[..., None, 1, :]
    a4 = -l5 * sq(w5) * e5 + r[2] * (col(b4) * _perp(c4) - sq(w4) * c4)
    # payload point mass at P = C + L3 e(t3)
    jvp = _outer_col(l2 * _perp(e2), 0) + l3 * _perp(e3)[..., :, None] * jp[..., None, 0, :]
    ap = -l2 * sq(w2) * e2 + l3 * (col(b3) * _perp(e3) - sq(w3) * e3)

    one, zero = jnp.ones_like(t2), jnp.zeros_like(t2)
    jw = jnp.stack([jnp.stack([one, zero], -1), jp[..., 0, :], jp[..., 1, :],
                    jnp.stack([zero, one], -1), jnp.stack([zero, zero], -1)], axis=-2)
    aw = jnp.stack([zero, b3, b4, zero, zero], axis=-1)
    jv = jnp.stack([jv2, jv3, jv4, jv5, jvp], axis=-3)
    av = jnp.stack([a2, a3, a4, a5, ap], axis=-2)
    return jv, jw, av, aw


def _body_inertia(p: FiveBarParams):
    """Masses and rotational inertias of the 5 bodies (links 2, 3, 4, 5, payload), each (5,)."""
    m = jnp.concatenate([p.mass, jnp.reshape(p.payload_mass, (1,))])
    i = jnp.concatenate([p.inertia, jnp.zeros((1,), p.inertia.dtype)])
    return m, i


def _assemble(p, jv, jw, av, aw):
    """Sum the bodies' contributions (eqs. 47-49) and add the armature to M."""
    m, inertia = _body_inertia(p)
    mass_matrix = (jnp.einsum("b,...bki,...bkj->...ij", m, jv, jv)
                   + jnp.einsum("b,...bi,...bj->...ij", inertia, jw, jw))
    mass_matrix = mass_matrix + jnp.diag(p.actuators.armature)
    coriolis = (jnp.einsum("b,...bki,...bk->...i", m, jv, av)
                + jnp.einsum("b,...bi,...b->...i", inertia, jw, aw))
    gravity = -jnp.einsum("b,...bki,k->...i", m, jv, p.gravity)
    return mass_matrix, coriolis, gravity


def body_poses(p: FiveBarParams, th):
    """Centre-of-mass position and angle of links 2, 3, 4, 5 and the payload point P,
    (..., 5, 3) = (x, y, angle); the payload's angle is 0 (a point mass)."""
    t2, t3, t4, t5 = kin.link_angles(p, th)
    a, b = kin.base_points(p)
    c, d = kin.knee_points(p, th)
    r, beta = p.com_distance, p.com_angle
    pos = jnp.stack([b + r[0] * _e(t2 + beta[0]), c + r[1] * _e(t3 + beta[1]),
                     d + r[2] * _e(t4 + beta[2]), a + r[3] * _e(t5 + beta[3]),
                     c + p.lengths[2] * _e(t3)], axis=-2)
    ang = jnp.stack([t2, t3, t4, t5, jnp.zeros_like(t2)], axis=-1)
    return jnp.concatenate([pos, ang[..., None]], axis=-1)


def _dynamics_terms_autodiff_single(p, th, w):
    jac = lambda q: jax.jacfwd(lambda q_: body_poses(p, q_))(q)  # (5, 3, 2)  # noqa: E731
    jfull = jac(th)
    jdot_w = jax.jvp(lambda q: jac(q) @ w, (th,), (w,))[1]
    return _assemble(p, jfull[:, :2, :], jfull[:, 2, :], jdot_w[:, :2], jdot_w[:, 2])


def dynamics_terms(p: FiveBarParams, th, w, method: str = "closed_form"):
    """(M (..., 2, 2), C(q, w) w (..., 2), g (..., 2)) in the actuated coordinates.

    M includes the armature; friction is not part of these terms.
    """
    if method == "closed_form":
        return _assemble(p, *_link_kinematics(p, th, w))
    if method == "autodiff":
        fn = lambda q, v: _dynamics_terms_autodiff_single(p, q, v)  # noqa: E731
        batch = th.shape[:-1]
        for _ in batch:
            fn = jax.vmap(fn)
        return fn(jnp.broadcast_to(th, batch + (2,)), jnp.broadcast_to(w, batch + (2,)))
    raise ValueError(f"dynamics_terms: unknown method {method!r} (closed_form or autodiff)")


def mass_matrix(p: FiveBarParams, th):
    """M(q) (..., 2, 2), armature included."""
    return dynamics_terms(p, th, jnp.zeros_like(th))[0]


def inverse_dynamics(p: FiveBarParams, th, w, alpha, method: str = "closed_form"):
    """Joint torque [N m] (..., 2) for the motion (th, w, alpha), armature and friction of p."""
    m, cw, g = dynamics_terms(p, th, w, method)
    return jnp.einsum("...ij,...j->...i", m, alpha) + cw + g + friction_torque(p.actuators, w)


def solve2(m, b):
    """Solve the 2x2 systems m x = b in closed form, m (..., 2, 2), b (..., 2)."""
    det = m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    x0 = (m[..., 1, 1] * b[..., 0] - m[..., 0, 1] * b[..., 1]) / det
    x1 = (m[..., 0, 0] * b[..., 1] - m[..., 1, 0] * b[..., 0]) / det
    return jnp.stack([x0, x1], axis=-1)


def forward_dynamics(p: FiveBarParams, th, w, tau, method: str = "closed_form"):
    """Joint accelerations [rad/s^2] (..., 2) under the applied joint torque tau (..., 2)."""
    m, cw, g = dynamics_terms(p, th, w, method)
    return solve2(m, tau - cw - g - friction_torque(p.actuators, w))


def kinetic_energy(p: FiveBarParams, th, w):
    """Kinetic energy [J] (...,), armature included: 0.5 w^T M w."""
    return 0.5 * jnp.einsum("...i,...ij,...j->...", w, mass_matrix(p, th), w)


def potential_energy(p: FiveBarParams, th):
    """Gravitational potential energy [J] (...,) of links and payload: -sum m_i g . r_i."""
    m, _ = _body_inertia(p)
    pos = body_poses(p, th)[..., :2]
    return -jnp.einsum("b,...bk,k->...", m, pos, p.gravity)
