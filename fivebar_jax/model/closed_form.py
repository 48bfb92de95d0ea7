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

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def array_namespace(x):
    """The array namespace of x: NumPy for NumPy inputs (the benchmarks' NumPy peer runs these
    same formulas), jax.numpy otherwise."""
    return np if isinstance(x, (np.ndarray, np.generic, float, int)) else jnp


@jax.custom_jvp
def _reciprocal(y):
    return 1.0 / y


@_reciprocal.defjvp
def _reciprocal_jvp(primals, tangents):
    (y,), (dy,) = primals, tangents
    r = 1.0 / y
    return r, -(r * r) * dy


def reciprocal(y):
    """1 / y. Its derivative -dy / y^2 is formed from the result as -r^2 dy: reverse mode then
    multiplies instead of dividing again (a float32 division costs about ten multiplications on
    a GPU, and the fused reverse pass runs this per tick)."""
    return 1.0 / y if array_namespace(y) is np else _reciprocal(y)


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1]


def cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def scale(k, a):
    return (k * a[0], k * a[1])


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
    inv_r2 = reciprocal(r2)
    e4 = ((a * dc[0] - h * dc[1]) * inv_r2, (a * dc[1] + h * dc[0]) * inv_r2)
    inv_l3 = 1.0 / l3
    e3 = ((d[0] + l4 * e4[0] - c[0]) * inv_l3, (d[1] + l4 * e4[1] - c[1]) * inv_l3)
    return e3, e4


class Configuration(NamedTuple):
    """The loop's trigonometry at one configuration (``configuration``), each entry (...,).

    e2, e3, e4, e5: link directions ((x, y) tuples); c_ij, s_ij: cos and sin of t_j - t_i for
    the link pairs the kinematics and dynamics couple (dot(e_i, e_j), cross(e_i, e_j));
    k3, k4 = 1 / (L3 sin(t3 - t4)), 1 / (L4 sin(t3 - t4)); j00 .. j11: the passive Jacobian,
    (w3, w4) = Jp (w2, w5), with
    w3 = (L5 sin(t4 - t5) w5 - L2 sin(t4 - t2) w2) / (L3 sin(t4 - t3)),
    w4 = (L2 sin(t3 - t2) w2 - L5 sin(t3 - t5) w5) / (L4 sin(t3 - t4)).
    """

    e2: tuple
    e3: tuple
    e4: tuple
    e5: tuple
    c23: Any
    s23: Any
    c24: Any
    s24: Any
    c53: Any
    s53: Any
    c54: Any
    s54: Any
    c34: Any
    s34: Any
    k3: Any
    k4: Any
    j00: Any
    j01: Any
    j10: Any
    j11: Any


def _passive_terms(lengths, s23, s24, s53, s54, s34):
    """(k3, k4, j00, j01, j10, j11) of ``Configuration`` from the pair sines (one division)."""
    _, l2, l3, l4, l5 = lengths
    inv_s43 = reciprocal(-s34)
    k3, k4 = inv_s43 * (1.0 / l3), inv_s43 * (1.0 / l4)
    # negated products, not lengths: Pallas' Triton lowering cannot negate a constant input
    return k3, k4, l2 * s24 * k3, -(l5 * s54) * k3, l2 * s23 * k4, -(l5 * s53) * k4


_PAIRS = ((2, 3), (2, 4), (5, 3), (5, 4), (3, 4))


def _configuration(lengths, sigma, t2, t5, actuated=None) -> Configuration:
    xp = array_namespace(t2)
    if actuated is None:
        actuated = (xp.cos(t2), xp.sin(t2)), (xp.cos(t5), xp.sin(t5))
    e2, e5 = actuated
    e3, e4 = directions(lengths, sigma, e2, e5)
    e = {2: e2, 3: e3, 4: e4, 5: e5}
    pairs = {}
    for i, j in _PAIRS:
        pairs[f"c{i}{j}"], pairs[f"s{i}{j}"] = dot(e[i], e[j]), cross(e[i], e[j])
    passive = _passive_terms(lengths, *(pairs[f"s{i}{j}"] for i, j in _PAIRS))
    return Configuration(e2, e3, e4, e5, **pairs,
                         **dict(zip(("k3", "k4", "j00", "j01", "j10", "j11"), passive)))


@jax.custom_jvp
def _configuration_ad(lengths, sigma, t2, t5, actuated):
    return _configuration(lengths, sigma, t2, t5, actuated)


def _instantiate(tangent, primal):
    if isinstance(tangent, jax.custom_derivatives.SymbolicZero):
        return jnp.zeros_like(primal)
    return tangent


def _configuration_jvp(primals, tangents):
    """Tangents in angle space: every entry is a function of the link angles, whose rates are
    dt3 = j00 dt2 + j01 dt5, dt4 = j10 dt2 + j11 dt5; de_k = perp(e_k) dt_k,
    d cos(t_j - t_i) = -sin(t_j - t_i) (dt_j - dt_i), d sin(...) = cos(...) (dt_j - dt_i).
    Reverse mode then costs a few operations per entry instead of the transposed vector
    algebra (the passive directions' square root and division among it). Tangents of the
    lengths or sigma, where there are any, come from autodiff of the formulas; given actuated
    directions' tangents are those of the angles (their own are not read)."""
    lengths, sigma, t2, t5, actuated = primals
    dlengths, dsigma, dt2, dt5, _ = tangents
    shape, dshape = (*lengths, sigma), (*dlengths, dsigma)
    moving = [k for k, tangent in enumerate(dshape)
              if not isinstance(tangent, jax.custom_derivatives.SymbolicZero)]
    if moving:
        def of_moving(*x):
            full = list(shape)
            for k, v in zip(moving, x):
                full[k] = v
            return _configuration(tuple(full[:5]), full[5], t2, t5, actuated)

        conf, by_shape = jax.jvp(of_moving, [shape[k] for k in moving],
                                 [dshape[k] for k in moving])
    else:
        conf = _configuration(lengths, sigma, t2, t5, actuated)
    dt2, dt5 = _instantiate(dt2, t2), _instantiate(dt5, t5)
    dt3, dt4 = passive_rates(conf, dt2, dt5)
    dt = {2: dt2, 3: dt3, 4: dt4, 5: dt5}
    d = {}
    for k in (2, 3, 4, 5):
        e = getattr(conf, f"e{k}")
        d[f"e{k}"] = (-e[1] * dt[k], e[0] * dt[k])
    for i, j in _PAIRS:
        c, s = getattr(conf, f"c{i}{j}"), getattr(conf, f"s{i}{j}")
        rate = dt[j] - dt[i]
        d[f"c{i}{j}"], d[f"s{i}{j}"] = -s * rate, c * rate
    # k3 = r / L3, k4 = r / L4 with r = -1 / s34: dr = r^2 ds34, so dk = k u with u = r ds34
    _, l2, l3, _, l5 = lengths
    u = (conf.k3 * l3) * d["s34"]
    d["k3"], d["k4"] = conf.k3 * u, conf.k4 * u
    d["j00"] = l2 * conf.k3 * d["s24"] + conf.j00 * u
    d["j01"] = conf.j01 * u - l5 * conf.k3 * d["s54"]
    d["j10"] = l2 * conf.k4 * d["s23"] + conf.j10 * u
    d["j11"] = conf.j11 * u - l5 * conf.k4 * d["s53"]
    dconf = Configuration(**d)
    if moving:
        dconf = jax.tree_util.tree_map(jnp.add, dconf, by_shape)
    return conf, dconf


_configuration_ad.defjvp(_configuration_jvp, symbolic_zeros=True)


def configuration(lengths, sigma, t2, t5, actuated=None) -> Configuration:
    """``Configuration`` of the actuated angles t2, t5 [rad] (...,); lengths = (L1, .., L5),
    sigma = assembly mode (``directions``); NaN where the loop cannot close. Differentiable,
    with derivatives formed in angle space (``_configuration_jvp``).

    actuated: the actuated links' directions (e2, e5) = ((cos t2, sin t2), (cos t5, sin t5))
    when the caller has them (the fused reverse pass stores them instead of evaluating sin and
    cos again); they must be those of t2 and t5: derivatives come from the angles' tangents."""
    if array_namespace(t2) is np:
        return _configuration(lengths, sigma, t2, t5, actuated)
    return _configuration_ad(tuple(lengths), sigma, t2, t5, actuated)


def passive_rates(conf: Configuration, w2, w5):
    """(w3, w4) = Jp (w2, w5): the passive links' rates [rad/s]."""
    return conf.j00 * w2 + conf.j01 * w5, conf.j10 * w2 + conf.j11 * w5


def passive_bias(lengths, conf: Configuration, w2, w3, w4, w5):
    """Velocity-product part (b3, b4) of the passive accelerations:
    (alpha3, alpha4) = Jp (alpha2, alpha5) + (b3, b4), with
    b3 = (L2 w2^2 cos(t2 - t4) + L3 w3^2 cos(t3 - t4) - L5 w5^2 cos(t5 - t4) - L4 w4^2)
         / (L3 sin(t4 - t3)),
    b4 = (L5 w5^2 cos(t5 - t3) + L4 w4^2 cos(t4 - t3) - L2 w2^2 cos(t2 - t3) - L3 w3^2)
         / (L4 sin(t3 - t4))."""
    _, l2, l3, l4, l5 = lengths
    b3 = -(l2 * w2**2 * conf.c24 + l3 * w3**2 * conf.c34 - l5 * w5**2 * conf.c54
           - l4 * w4**2) * conf.k3
    b4 = (l5 * w5**2 * conf.c53 + l4 * w4**2 * conf.c34 - l2 * w2**2 * conf.c23
          - l3 * w3**2) * conf.k4
    return b3, b4


def jacobian(lengths, conf: Configuration):
    """(J00, J01, J10, J11) of V_P = J omega."""
    _, l2, _, _, l5 = lengths
    inv_s34 = reciprocal(conf.s34)  # 1 / sin(t4 - t3)
    k2, k5 = l2 * conf.s23 * inv_s34, l5 * conf.s54 * inv_s34
    return k2 * conf.e4[1], -k5 * conf.e3[1], -k2 * conf.e4[0], k5 * conf.e3[0]


def singularity(conf: Configuration):
    """(type1, type2) = (min(|sin(t3 - t2)|, |sin(t4 - t5)|), |sin(t3 - t4)|)."""
    xp = array_namespace(conf.s23)
    return xp.minimum(xp.abs(conf.s23), xp.abs(conf.s54)), xp.abs(conf.s34)


class LumpedDynamics(NamedTuple):
    """The configuration-independent constants of M, C w and g (``lumped_dynamics``): one robot's
    params folded into the few combinations the dynamics depend on, so that a control tick
    evaluates only the configuration-dependent part.

    d2, d5 [kg m^2]: constant diagonal of M (links 2 and 5, the masses carried at their tips,
    armature); a3, a4 [kg m^2]: inertia of link 3 (with the payload at its tip) and of link 4
    about their proximal joints; kd3, kx3, kd4, kx4 [kg m^2]: the coupling of link 3 with
    link 2 and of link 4 with link 5; gamma2..gamma5 [N m, (x, y) tuples]: the gravity moment
    of the bodies moving with each link.
    """

    lengths: tuple
    sigma: Any
    d2: Any
    d5: Any
    a3: Any
    a4: Any
    kd3: Any
    kx3: Any
    kd4: Any
    kx4: Any
    gamma2: tuple
    gamma3: tuple
    gamma4: tuple
    gamma5: tuple


def lumped_dynamics(p) -> LumpedDynamics:
    """``LumpedDynamics`` of a ``FiveBarParams``.

    With the centre-of-mass velocities of links 2..5 r2 w2 perp(c2), L2 w2 perp(e2) +
    r3 w3 perp(c3), L5 w5 perp(e5) + r4 w4 perp(c4), r5 w5 perp(c5) and of the payload
    L2 w2 perp(e2) + L3 w3 perp(e3) (r_k: com_distance of link k, c_k: e_k rotated by its
    com_angle), the kinetic energy is
    2 T = d2 w2^2 + d5 w5^2 + a3 w3^2 + a4 w4^2 + 2 p3 w2 w3 + 2 p4 w5 w4 with
    p3 = kd3 cos(t3 - t2) - kx3 sin(t3 - t2) and p4 = kd4 cos(t4 - t5) - kx4 sin(t4 - t5), and
    the potential energy is V = -sum_k cross(gamma_k, e_k) + const, so gamma_k . e_k is
    -dV/dtheta_k (``dynamics_terms`` gives M, C w and g from these)."""
    l1, l2, l3, l4, l5 = (p.lengths[i] for i in range(5))
    m, inertia, r = ([x[i] for i in range(4)] for x in (p.mass, p.inertia, p.com_distance))
    beta = [p.com_angle[i] for i in range(4)]  # one by one: the fused kernel has no vectors
    mp, arm = p.payload_mass, p.actuators.armature
    xp = array_namespace(beta[0])
    cb, sb = [xp.cos(b) for b in beta], [xp.sin(b) for b in beta]
    gp = (p.gravity[1], -p.gravity[0])  # m r perp(c) . g = m r c . gp, perp(a) = (-a_y, a_x)

    def gamma(k, mass_at_tip, tip_length):
        """m_k r_k (gp rotated by -beta_k) + mass_at_tip * tip_length * gp."""
        scale_k = m[k] * r[k]
        return (scale_k * (gp[0] * cb[k] + gp[1] * sb[k]) + mass_at_tip * tip_length * gp[0],
                scale_k * (gp[1] * cb[k] - gp[0] * sb[k]) + mass_at_tip * tip_length * gp[1])

    return LumpedDynamics(
        lengths=(l1, l2, l3, l4, l5), sigma=p.assembly_mode,
        d2=m[0] * r[0] ** 2 + inertia[0] + (m[1] + mp) * l2 ** 2 + arm[0],
        d5=m[3] * r[3] ** 2 + inertia[3] + m[2] * l5 ** 2 + arm[1],
        a3=m[1] * r[1] ** 2 + inertia[1] + mp * l3 ** 2,
        a4=m[2] * r[2] ** 2 + inertia[2],
        kd3=m[1] * l2 * r[1] * cb[1] + mp * l2 * l3, kx3=m[1] * l2 * r[1] * sb[1],
        kd4=m[2] * l5 * r[2] * cb[2], kx4=m[2] * l5 * r[2] * sb[2],
        gamma2=gamma(0, m[1] + mp, l2), gamma3=gamma(1, mp, l3), gamma4=gamma(2, 0.0, 0.0),
        gamma5=gamma(3, m[2], l5))


def dynamics_terms(k: LumpedDynamics, conf: Configuration, w2, w5):
    """(m00, m01, m11, cw2, cw5, g2, g5): M (armature included), C w and g of the actuated
    coordinates, from the lumped constants k (``lumped_dynamics``), the configuration conf
    (``configuration`` of k.lengths, k.sigma) and the actuated rates w2, w5.

    With the passive rates (w3, w4) = Jp (w2, w5), the passive velocity-product accelerations
    (b3, b4) (``passive_bias``), p3, p4 of ``lumped_dynamics`` and their quadrature parts
    q3 = kd3 sin(t3 - t2) + kx3 cos(t3 - t2), q4 = kd4 sin(t4 - t5) + kx4 cos(t4 - t5)
    (eqs. 47-49 of the paper summed body by body, re-derived):
    M = diag(d2, d5) + a3 j3 j3^T + a4 j4 j4^T + p3 (u2 j3^T + j3 u2^T) + p4 (u5 j4^T + j4 u5^T)
    with j3 = (Jp00, Jp01), j4 = (Jp10, Jp11), u2 = (1, 0), u5 = (0, 1);
    C w = u2 (p3 b3 - q3 w3^2) + u5 (p4 b4 - q4 w4^2) + j3 (q3 w2^2 + a3 b3)
          + j4 (q4 w5^2 + a4 b4);
    g = -(u2 gamma2 . e2 + u5 gamma5 . e5 + j3 gamma3 . e3 + j4 gamma4 . e4).
    """
    j00, j01, j10, j11 = conf.j00, conf.j01, conf.j10, conf.j11
    w3, w4 = passive_rates(conf, w2, w5)
    b3, b4 = passive_bias(k.lengths, conf, w2, w3, w4, w5)
    p3, q3 = k.kd3 * conf.c23 - k.kx3 * conf.s23, k.kd3 * conf.s23 + k.kx3 * conf.c23
    p4, q4 = k.kd4 * conf.c54 - k.kx4 * conf.s54, k.kd4 * conf.s54 + k.kx4 * conf.c54
    m00 = k.d2 + j00 * (2.0 * p3 + k.a3 * j00) + k.a4 * j10 * j10
    m01 = p3 * j01 + k.a3 * j00 * j01 + p4 * j10 + k.a4 * j10 * j11
    m11 = k.d5 + j11 * (2.0 * p4 + k.a4 * j11) + k.a3 * j01 * j01
    f3 = q3 * w2 * w2 + k.a3 * b3
    f4 = q4 * w5 * w5 + k.a4 * b4
    cw2 = p3 * b3 - q3 * w3 * w3 + j00 * f3 + j10 * f4
    cw5 = p4 * b4 - q4 * w4 * w4 + j01 * f3 + j11 * f4
    g3, g4 = dot(k.gamma3, conf.e3), dot(k.gamma4, conf.e4)
    g2 = -(dot(k.gamma2, conf.e2) + j00 * g3 + j10 * g4)
    g5 = -(dot(k.gamma5, conf.e5) + j01 * g3 + j11 * g4)
    return m00, m01, m11, cw2, cw5, g2, g5


def solve2(m00, m01, m11, b0, b1):
    """Solve the symmetric 2x2 system [[m00, m01], [m01, m11]] x = b in closed form."""
    inv_det = reciprocal(m00 * m11 - m01 * m01)
    return (m11 * b0 - m01 * b1) * inv_det, (m00 * b1 - m01 * b0) * inv_det
