"""Rigid-body dynamics of the five-bar in the actuated coordinates q = (theta2, theta5).

    tau = M(q) alpha + C(q, w) w + g(q) + tau_friction(w)

M includes the armature (reflected rotor inertia) of each actuated joint; friction is a
separate term (``actuators.friction_torque``). Two implementations of (M, C w, g):

* ``method="closed_form"`` (default, the hot path): hand-derived link Jacobians and their
  velocity-product terms, written on components in ``closed_form.dynamics_terms``; no
  nested autodiff, no inverse trigonometry.
* ``method="autodiff"``: the paper's method (eqs. 47-49): M = sum J_i^T M_i J_i,
  C w = sum J_i^T M_i (dJ_i/dt w), g = -sum J_i^T m_i g_vec, with each link's Jacobian J_i
  (centre-of-mass velocity and angular rate per unit omega) and its time derivative taken by
  JAX from the loop-closure kinematics. The tests hold the closed form to it.

Shapes: th, w, alpha, tau (..., 2); M (..., 2, 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fivebar_jax.model import closed_form as cf
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.friction import friction_torque
from fivebar_jax.model.params import FiveBarParams


def _e(t):
    return jnp.stack([jnp.cos(t), jnp.sin(t)], axis=-1)


def _closed_form_terms(p: FiveBarParams, th, w):
    """(M, C w, g) from the hand-derived closed form (``closed_form.dynamics_terms``)."""
    lumped = cf.lumped_dynamics(p)
    conf = cf.configuration(lumped.lengths, lumped.sigma, th[..., 0], th[..., 1])
    m00, m01, m11, cw2, cw5, g2, g5 = cf.dynamics_terms(lumped, conf, w[..., 0], w[..., 1])
    return (kin._mat2(m00, m01, m01, m11), jnp.stack([cw2, cw5], -1),
            jnp.stack([g2, g5], -1))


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
        return _closed_form_terms(p, th, w)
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
    return kin.matvec2(m, alpha) + cw + g + friction_torque(p.actuators, w)


def forward_dynamics(p: FiveBarParams, th, w, tau, method: str = "closed_form"):
    """Joint accelerations [rad/s^2] (..., 2) under the applied joint torque tau (..., 2)."""
    m, cw, g = dynamics_terms(p, th, w, method)
    rhs = tau - cw - g - friction_torque(p.actuators, w)
    return jnp.stack(cf.solve2(m[..., 0, 0], m[..., 0, 1], m[..., 1, 1], rhs[..., 0],
                               rhs[..., 1]), -1)


def kinetic_energy(p: FiveBarParams, th, w):
    """Kinetic energy [J] (...,), armature included: 0.5 w^T M w."""
    return 0.5 * jnp.sum(w * kin.matvec2(mass_matrix(p, th), w), axis=-1)


def potential_energy(p: FiveBarParams, th):
    """Gravitational potential energy [J] (...,) of links and payload: -sum m_i g . r_i."""
    m, _ = _body_inertia(p)
    pos = body_poses(p, th)[..., :2]
    return -jnp.einsum("b,...bk,k->...", m, pos, p.gravity)
