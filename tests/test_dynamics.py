"""Dynamics: closed form vs the paper's method with JAX Jacobians vs an independent
Lagrangian, energy balance of the integrated plant, friction."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.model import dynamics as dyn
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.friction import friction_torque
from fivebar_jax.sim.plants.analytic import AnalyticPlant

PAPER = fb.FiveBarParams.paper()


def rich_params():
    """Paper robot with armature, payload, off-axis centres of mass and a tilted base (gravity
    not along -y): exercises every term."""
    p = fb.FiveBarParams.virtual_robot()
    return p.replace(com_angle=jnp.array([0.1, -0.2, 0.15, -0.05]), payload_mass=jnp.array(0.3),
                     gravity=jnp.array([0.9, -9.76]))


def random_states(p, n=300, seed=0):
    """(theta, omega, alpha), each (n, 2): kinematics.sample_states (away from singularities)
    with unit rates, and N(0, 1) accelerations."""
    th, w = kin.sample_states(p, n, seed, speed=1.0)
    alpha = np.random.default_rng(seed + 1).normal(size=(n, 2))
    return jnp.asarray(th), jnp.asarray(w), jnp.asarray(alpha)


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def lagrangian_terms(p, th, w):
    """M, C w, g from the Lagrangian T - V, where T sums 1/2 m v^2 + 1/2 I w^2 of each body
    with velocities from jvp of body_poses (no link Jacobian formulas involved)."""
    m, inertia = dyn._body_inertia(p)
    weights = jnp.stack([m, m, inertia], -1)  # (5, 3) for (vx, vy, w)

    def kinetic(q, v):
        vel = jax.jvp(lambda q_: dyn.body_poses(p, q_), (q,), (v,))[1]
        return 0.5 * jnp.sum(weights * vel**2) + 0.5 * jnp.sum(p.actuators.armature * v**2)

    mass = jax.hessian(kinetic, argnums=1)(th, w)
    dT_dv_dq = jax.jacfwd(jax.grad(kinetic, argnums=1), argnums=0)(th, w)
    cw = dT_dv_dq @ w - jax.grad(kinetic, argnums=0)(th, w)
    g = jax.grad(lambda q: dyn.potential_energy(p, q))(th)
    return mass, cw, g


@pytest.mark.slow
@pytest.mark.parametrize("params", [PAPER, rich_params()], ids=["paper", "armature+payload"])
def test_closed_form_matches_paper_method_and_lagrangian(params):
    th, w, _ = random_states(params)
    closed = dyn.dynamics_terms(params, th, w)
    paper_method = dyn.dynamics_terms(params, th, w, method="autodiff")
    lagrange = jax.vmap(lambda q, v: lagrangian_terms(params, q, v))(th, w)
    for name, a, b, c in zip(("M", "Cw", "g"), closed, paper_method, lagrange):
        assert _rel(a, b) < 1e-10, name
        assert _rel(a, c) < 1e-10, name


def test_mass_matrix_is_symmetric_positive_and_includes_armature():
    p = rich_params()
    th, _, _ = random_states(p, n=100)
    m = dyn.mass_matrix(p, th)
    assert _rel(m, jnp.swapaxes(m, -1, -2)) < 1e-14
    assert bool(jnp.all(jnp.linalg.eigvalsh(m) > 0))
    m0 = dyn.mass_matrix(p.replace(actuators=p.actuators.replace(armature=jnp.zeros(2))), th)
    np.testing.assert_allclose(m - m0, jnp.broadcast_to(jnp.diag(p.actuators.armature), m.shape),
                               atol=1e-15)


def test_forward_dynamics_inverts_inverse_dynamics():
    p = rich_params()
    th, w, a = random_states(p, n=100)
    tau = fb.inverse_dynamics(p, th, w, a)
    assert _rel(fb.forward_dynamics(p, th, w, tau), a) < 1e-12


def _energy(p, th, w):
    return dyn.kinetic_energy(p, th, w) + dyn.potential_energy(p, th)


def _free_motion(p, seconds=2.0, h=1e-4):
    """Swing about the hanging equilibrium (P below the base: the potential's minimum),
    which stays clear of singularities; RK4 at h."""
    from scipy.optimize import minimize

    p = p.replace(working_mode=(1, -1), assembly_mode=-1)
    guess = np.asarray(kin.inverse_kinematics(p, jnp.array([0.1, -0.35])))
    rest = minimize(lambda q: float(dyn.potential_energy(p, jnp.asarray(q))), guess).x
    plant = AnalyticPlant(p, "rk4", substeps=10)
    th0 = jnp.asarray(rest) + jnp.array([0.3, -0.2])
    kin.check_configuration(p, th0)
    state = plant.init(th0, jnp.array([1.0, 0.5]))

    def step(s, _):
        s = plant.step(s, jnp.zeros(2), 10 * h)
        return s, (_energy(p, *s), dyn.kinetic_energy(p, *s))

    _, (energies, kinetic) = jax.lax.scan(step, state, None,
                                          length=int(round(seconds / (10 * h))))
    return _energy(p, *state), energies, kinetic


def test_energy_is_conserved_without_friction_and_torque():
    p = rich_params().replace(actuators=rich_params().actuators.replace(
        viscous=jnp.zeros(2), coulomb=jnp.zeros(2)))
    e0, energies, kinetic = _free_motion(p)
    assert float(jnp.max(kinetic)) > 1e-2  # it really swings: energy is exchanged
    assert float(jnp.max(jnp.abs(energies - e0))) / abs(float(e0)) < 1e-6


def test_energy_decreases_monotonically_with_viscous_friction():
    p = rich_params().replace(actuators=rich_params().actuators.replace(
        viscous=jnp.array([0.02, 0.03]), coulomb=jnp.zeros(2)))
    e0, energies, _ = _free_motion(p)
    e = jnp.concatenate([jnp.array([e0]), energies])
    assert bool(jnp.all(jnp.diff(e) < 0))
    assert float(e[-1]) < float(e0) - 1e-3


def test_friction_opposes_motion_and_matches_its_formula():
    a = fb.FiveBarParams.virtual_robot().actuators.replace(stribeck_static=jnp.array([0.02,
                                                                                      0.01]))
    w = jnp.array([[0.5, -0.2], [-1.0, 0.0], [1e-4, -3.0]])
    tau = friction_torque(a, w)
    assert bool(jnp.all(tau * w >= 0))
    s = a.coulomb + a.stribeck_static * jnp.exp(-(w / a.stribeck_velocity) ** 2)
    np.testing.assert_allclose(tau, a.viscous * w + s * jnp.tanh(w / a.coulomb_smoothing),
                               rtol=1e-15)
    # at speed well above the Stribeck velocity it is viscous + Coulomb
    fast = friction_torque(a, jnp.array([2.0, -2.0]))
    np.testing.assert_allclose(fast, a.viscous * jnp.array([2.0, -2.0])
                               + a.coulomb * jnp.array([1.0, -1.0]), rtol=1e-9)


def test_inverse_dynamics_includes_friction_of_params():
    p = fb.FiveBarParams.virtual_robot()
    th, w, a = random_states(p, n=20)
    m, cw, g = fb.dynamics_terms(p, th, w)
    diff = fb.inverse_dynamics(p, th, w, a) - (jnp.einsum("nij,nj->ni", m, a) + cw + g)
    np.testing.assert_allclose(diff, friction_torque(p.actuators, w), rtol=1e-12)


def test_reciprocal_has_the_derivatives_of_one_over_y():
    from fivebar_jax.model import closed_form as cf
    y = jnp.asarray(np.random.default_rng(2).uniform(0.2, 3.0, 50) * np.repeat([1, -1], 25))
    dy = jnp.asarray(np.random.default_rng(3).normal(size=50))
    want = jax.jvp(lambda v: 1.0 / v, (y,), (dy,))
    got = jax.jvp(cf.reciprocal, (y,), (dy,))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-15)
    np.testing.assert_allclose(jax.grad(lambda v: jnp.sum(cf.reciprocal(v) ** 3))(y),
                               jax.grad(lambda v: jnp.sum((1.0 / v) ** 3))(y), rtol=1e-14)
    assert isinstance(cf.reciprocal(np.asarray([2.0])), np.ndarray)  # NumPy stays NumPy


def test_configuration_derivatives_equal_autodiff_of_its_formulas():
    """configuration's angle-space JVP against autodiff of the same formulas (the vector
    algebra of the loop closure), for angle, length and assembly-mode tangents, forward and
    reverse mode."""
    from fivebar_jax.model import closed_form as cf
    p = fb.FiveBarParams.virtual_robot()
    th, _ = kin.sample_states(p, 40, seed=6)
    t2, t5 = jnp.asarray(th[:, 0]), jnp.asarray(th[:, 1])
    lengths = tuple(p.lengths[i] for i in range(5))
    rng = np.random.default_rng(7)
    dt2, dt5 = (jnp.asarray(rng.normal(size=40)) for _ in range(2))
    dl = tuple(jnp.asarray(x) for x in rng.normal(size=5) * 0.1)
    zero_dl = tuple(0.0 * x for x in dl)
    for tangents in ((dl, 0.0, dt2, dt5), (zero_dl, 0.0, dt2, dt5), (dl, 0.0, 0 * dt2, 0 * dt5),
                     (zero_dl, 0.5, 0 * dt2, 0 * dt5)):
        got = jax.jvp(cf.configuration, (lengths, 1.0, t2, t5), tangents)
        want = jax.jvp(cf._configuration, (lengths, 1.0, t2, t5), tangents)
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(g, w, rtol=1e-11, atol=1e-12)
    weights = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=40)),
                                     cf._configuration(lengths, 1.0, t2, t5))

    def loss(fn, ls, sigma, a, b):
        conf = fn(ls, sigma, a, b)
        return sum(jnp.sum(w * x ** 2) for w, x in zip(jax.tree_util.tree_leaves(weights),
                                                        jax.tree_util.tree_leaves(conf)))

    got = jax.grad(functools.partial(loss, cf.configuration), argnums=(0, 1, 2, 3))(
        lengths, 1.0, t2, t5)
    want = jax.grad(functools.partial(loss, cf._configuration), argnums=(0, 1, 2, 3))(
        lengths, 1.0, t2, t5)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-12)
    numpy_lengths = tuple(np.asarray(p.lengths))  # NumPy stays NumPy
    assert isinstance(cf.configuration(numpy_lengths, 1.0, th[:, 0], th[:, 1]).s34, np.ndarray)


def test_configuration_from_given_directions_equals_it_from_the_angles():
    """The fused reverse pass passes the actuated links' stored directions (cos, sin) instead
    of evaluating them again: values, JVPs and gradients with respect to the angles and the
    lengths are those of the configuration of the angles alone."""
    from fivebar_jax.model import closed_form as cf
    p = fb.FiveBarParams.virtual_robot()
    th, _ = kin.sample_states(p, 30, seed=8)
    t2, t5 = jnp.asarray(th[:, 0]), jnp.asarray(th[:, 1])
    lengths = tuple(p.lengths[i] for i in range(5))
    actuated = ((jnp.cos(t2), jnp.sin(t2)), (jnp.cos(t5), jnp.sin(t5)))

    def given(ls, sigma, a, b):
        return cf.configuration(ls, sigma, a, b, actuated)

    for g, w in zip(jax.tree_util.tree_leaves(given(lengths, 1.0, t2, t5)),
                    jax.tree_util.tree_leaves(cf.configuration(lengths, 1.0, t2, t5))):
        np.testing.assert_array_equal(g, w)
    rng = np.random.default_rng(9)
    tangents = (tuple(jnp.asarray(x) for x in rng.normal(size=5) * 0.1), 0.0,
                jnp.asarray(rng.normal(size=30)), jnp.asarray(rng.normal(size=30)))
    got = jax.jvp(given, (lengths, 1.0, t2, t5), tangents)[1]
    want = jax.jvp(cf.configuration, (lengths, 1.0, t2, t5), tangents)[1]
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(g, w, rtol=1e-13, atol=1e-14)

    def loss(fn, ls, a, b):
        conf = fn(ls, 1.0, a, b)
        return jnp.sum(conf.s34 * conf.j01 + conf.e3[0] * conf.k4 + conf.c23 ** 2)

    got = jax.grad(functools.partial(loss, given), argnums=(0, 1, 2))(lengths, t2, t5)
    want = jax.grad(functools.partial(loss, cf.configuration), argnums=(0, 1, 2))(lengths, t2,
                                                                                  t5)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(g, w, rtol=1e-13, atol=1e-14)


def test_float32_dynamics():
    p32 = rich_params().astype(jnp.float32)
    th, w, a = random_states(rich_params(), n=50)
    tau32 = fb.inverse_dynamics(p32, th.astype(jnp.float32), w.astype(jnp.float32),
                                a.astype(jnp.float32))
    assert tau32.dtype == jnp.float32
    assert _rel(tau32, fb.inverse_dynamics(rich_params(), th, w, a)) < 1e-4
