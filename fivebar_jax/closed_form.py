"""The five-bar's closed-form kinematics and dynamics, written on components.

Every quantity here is an array of the batch shape (...) and 2-vectors are (x, y) tuples,
so a whole control tick is element-wise arithmetic that XLA fuses into few loops (no
stacking, slicing, dot kernels or inverse trigonometry in the hot path). ``kinematics`` and
``dynamics`` wrap these into their (..., 2) array API; the tests hold them to autodiff of the
loop closure, to the paper's method with JAX Jacobians and to an independent Lagrangian.

Conventions: e_k = (cos theta_k, sin theta_k) is the direction of link k; sin(t_i - t_j) =
cross(e_j, e_i) and cos(t_i - t_j) = dot(e_j, e_i); lengths = (L1, L2, L3, L4, L5).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def array_namespace(x):
    """The array namespace of x: NumPy for NumPy inputs (the benchmarks' NumPy peer runs these
    same formulas), jax.numpy otherwise."""
    return np if isinstance(x, (np.ndarray, np.generic, float, int)) else jnp


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1]


def cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def perp(a):
    return (-a[1], a[0])


def add(*vs):
    return (sum(v[0] for v in vs), sum(v[1] for v in vs))


def scale(k, a):
    return (k * a[0], k * a[1])


def rotate(a, c, s):
    """a rotated by the angle whose cosine and sine are c, s."""
    return (a[0] * c - a[1] * s, a[0] * s + a[1] * c)


def directions(lengths, sigma, e2, e5):
    """Passive link directions (e3, e4) from the actuated ones by intersecting the circles of
    radius L4 about D and L3 about C: with d = C - D and a = (L4^2 - L3^2 + |d|^2) / (2 L4),
    e4 = (a d + sigma sqrt(|d|^2 - a^2) perp(d)) / |d|^2 and e3 = (D + L4 e4 - C) / L3.
    sigma = assembly mode (sign of cross(C - D, P - D)); NaN where the loop cannot close."""
    l1, l2, l3, l4, l5 = lengths
    c = (l1 + l2 * e2[0], l2 * e2[1])
    d = scale(l5, e5)
    dc = (c[0] - d[0], c[1] - d[1])
    r2 = dot(dc, dc)
    # multiplications by reciprocals of parameters: XLA hoists those out of the time loop
    a = (l4 * l4 - l3 * l3 + r2) * (0.5 / l4)
    h = sigma * array_namespace(r2).sqrt(r2 - a * a)
    inv_r2 = 1.0 / r2
    e4 = ((a * dc[0] - h * dc[1]) * inv_r2, (a * dc[1] + h * dc[0]) * inv_r2)
    inv_l3 = 1.0 / l3
    e3 = ((d[0] + l4 * e4[0] - c[0]) * inv_l3, (d[1] + l4 * e4[1] - c[1]) * inv_l3)
    return e3, e4


def passive_jacobian(lengths, e2, e3, e4, e5):
    """(j00, j01, j10, j11) of (omega3, omega4) = Jp (omega2, omega5):
    omega3 = (L5 sin(t4 - t5) w5 - L2 sin(t4 - t2) w2) / (L3 sin(t4 - t3)),
    omega4 = (L2 sin(t3 - t2) w2 - L5 sin(t3 - t5) w5) / (L4 sin(t3 - t4))."""
    _, l2, l3, l4, l5 = lengths
    k3, k4 = _passive_scales(lengths, e3, e4)
    return (l2 * cross(e2, e4) * k3, -l5 * cross(e5, e4) * k3,
            l2 * cross(e2, e3) * k4, -l5 * cross(e5, e3) * k4)


def _passive_scales(lengths, e3, e4):
    """1 / (L3 sin(t3 - t4)) and 1 / (L4 sin(t3 - t4)), with a single division."""
    inv_s34 = 1.0 / cross(e4, e3)
    return inv_s34 * (1.0 / lengths[2]), inv_s34 * (1.0 / lengths[3])


def passive_bias(lengths, e2, e3, e4, e5, w2, w3, w4, w5):
    """Velocity-product part (b3, b4) of the passive accelerations:
    (alpha3, alpha4) = Jp (alpha2, alpha5) + (b3, b4), with
    b3 = (L2 w2^2 cos(t2 - t4) + L3 w3^2 cos(t3 - t4) - L5 w5^2 cos(t5 - t4) - L4 w4^2)
         / (L3 sin(t4 - t3)),
    b4 = (L5 w5^2 cos(t5 - t3) + L4 w4^2 cos(t4 - t3) - L2 w2^2 cos(t2 - t3) - L3 w3^2)
         / (L4 sin(t3 - t4))."""
    _, l2, l3, l4, l5 = lengths
    k3, k4 = _passive_scales(lengths, e3, e4)
    b3 = -(l2 * w2**2 * dot(e2, e4) + l3 * w3**2 * dot(e3, e4) - l5 * w5**2 * dot(e5, e4)
           - l4 * w4**2) * k3
    b4 = (l5 * w5**2 * dot(e5, e3) + l4 * w4**2 * dot(e4, e3) - l2 * w2**2 * dot(e2, e3)
          - l3 * w3**2) * k4
    return b3, b4


def jacobian(lengths, e2, e3, e4, e5):
    """(J00, J01, J10, J11) of V_P = J omega."""
    _, l2, _, _, l5 = lengths
    s43 = cross(e3, e4)  # sin(t4 - t3)
    k2 = l2 * cross(e2, e3) / s43
    k5 = l5 * cross(e5, e4) / s43
    return k2 * e4[1], -k5 * e3[1], -k2 * e4[0], k5 * e3[0]


def singularity(e2, e3, e4, e5):
    """(type1, type2) = (min(|sin(t3 - t2)|, |sin(t4 - t5)|), |sin(t3 - t4)|)."""
    xp = array_namespace(e2[0])
    t1 = xp.minimum(xp.abs(cross(e2, e3)), xp.abs(cross(e5, e4)))
    return t1, xp.abs(cross(e4, e3))


def dynamics_terms(p, e2, e5, w2, w5):
    """(m00, m01, m11, cw2, cw5, g2, g5): M (armature included), C w and g of the actuated
    coordinates, from the actuated link directions e2, e5 and rates w2, w5.

    Body k (links 2, 3, 4, 5 and the payload point mass at P) has centre-of-mass velocity
    col0_k w2 + col1_k w5, angular rate j0_k w2 + j1_k w5, and velocity-product
    accelerations a_k (linear) and aw_k (angular); then (eqs. 47-49 of the paper, re-derived)
    M_ij = sum m_k col_i . col_j + I_k j_i j_j,  C w_i = sum m_k col_i . a_k + I_k j_i aw_k,
    g_i = -sum m_k col_i . g_vec.
    """
    lengths = tuple(p.lengths[i] for i in range(5))
    _, l2, l3, _, l5 = lengths
    r, m, inertia = p.com_distance, p.mass, p.inertia
    e3, e4 = directions(lengths, p.assembly_mode, e2, e5)
    beta = [p.com_angle[i] for i in range(4)]  # link by link: the fused kernel has no vectors
    xp = array_namespace(beta[0])
    c2, c3, c4, c5 = (rotate(e, xp.cos(b), xp.sin(b)) for e, b in zip((e2, e3, e4, e5), beta))
    j00, j01, j10, j11 = passive_jacobian(lengths, e2, e3, e4, e5)
    w3 = j00 * w2 + j01 * w5
    w4 = j10 * w2 + j11 * w5
    b3, b4 = passive_bias(lengths, e2, e3, e4, e5, w2, w3, w4, w5)
    n2, n3, n5, nc3, nc4 = perp(e2), perp(e3), perp(e5), perp(c3), perp(c4)
    zero = (0.0, 0.0)
    bodies = (  # (mass, inertia, col0, col1, (j0, j1), a, aw)
        (m[0], inertia[0], scale(r[0], perp(c2)), zero, (1.0, 0.0),
         scale(-r[0] * w2**2, c2), 0.0),
        (m[1], inertia[1], add(scale(l2, n2), scale(r[1] * j00, nc3)), scale(r[1] * j01, nc3),
         (j00, j01), add(scale(-l2 * w2**2, e2), scale(r[1] * b3, nc3), scale(-r[1] * w3**2, c3)),
         b3),
        (m[2], inertia[2], scale(r[2] * j10, nc4), add(scale(l5, n5), scale(r[2] * j11, nc4)),
         (j10, j11), add(scale(-l5 * w5**2, e5), scale(r[2] * b4, nc4), scale(-r[2] * w4**2, c4)),
         b4),
        (m[3], inertia[3], zero, scale(r[3], perp(c5)), (0.0, 1.0),
         scale(-r[3] * w5**2, c5), 0.0),
        (p.payload_mass, 0.0, add(scale(l2, n2), scale(l3 * j00, n3)), scale(l3 * j01, n3),
         (0.0, 0.0), add(scale(-l2 * w2**2, e2), scale(l3 * b3, n3), scale(-l3 * w3**2, e3)),
         0.0),
    )
    gvec = (p.gravity[0], p.gravity[1])
    m00 = m01 = m11 = cw2 = cw5 = g2 = g5 = 0.0
    for mk, ik, k0, k1, (q0, q1), ak, awk in bodies:
        m00 = m00 + mk * dot(k0, k0) + ik * q0 * q0
        m01 = m01 + mk * dot(k0, k1) + ik * q0 * q1
        m11 = m11 + mk * dot(k1, k1) + ik * q1 * q1
        cw2 = cw2 + mk * dot(k0, ak) + ik * q0 * awk
        cw5 = cw5 + mk * dot(k1, ak) + ik * q1 * awk
        g2 = g2 - mk * dot(k0, gvec)
        g5 = g5 - mk * dot(k1, gvec)
    arm = p.actuators.armature
    return m00 + arm[0], m01, m11 + arm[1], cw2, cw5, g2, g5


def solve2(m00, m01, m11, b0, b1):
    """Solve the symmetric 2x2 system [[m00, m01], [m01, m11]] x = b in closed form."""
    inv_det = 1.0 / (m00 * m11 - m01 * m01)
    return (m11 * b0 - m01 * b1) * inv_det, (m00 * b1 - m01 * b0) * inv_det
