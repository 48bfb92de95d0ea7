"""Kinematics: round trips in all modes, and every closed form against autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.params import WORKING_MODES

P = fb.FiveBarParams.paper()
MARGIN = 0.1  # |sin| of both singularity measures kept above this in the random sets
N = 10_000


def _assembly_sign(p, th, xy):
    c, d = kin.knee_points(p, th)
    return jnp.sign(kin._cross(c - d, xy - d))


def random_points(mode, n=N, seed=0):
    """n random reachable points whose IK in ``mode`` is away from both singularities."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([-0.35, -0.45], [0.55, 0.45], size=(20 * n, 2))
    xy = jnp.asarray(xy[np.asarray(kin.reachability_margin(P, jnp.asarray(xy))) > 0.005])
    th = kin.inverse_kinematics(P, xy, mode)
    c, d = kin.knee_points(P, th)
    t3 = jnp.arctan2(*(xy - c)[..., ::-1].T)
    t4 = jnp.arctan2(*(xy - d)[..., ::-1].T)
    ok = ((jnp.abs(jnp.sin(t3 - th[:, 0])) > MARGIN) & (jnp.abs(jnp.sin(t4 - th[:, 1])) > MARGIN)
          & (jnp.abs(jnp.sin(t3 - t4)) > MARGIN))
    xy, th = xy[ok], th[ok]
    assert xy.shape[0] >= n, "not enough random points"
    return xy[:n], th[:n]


@pytest.mark.parametrize("mode", WORKING_MODES)
def test_fk_of_ik_is_identity_in_every_working_mode(mode):
    xy, th = random_points(mode)
    sigma = _assembly_sign(P, th, xy)
    back = jnp.where(sigma[:, None] > 0, kin.forward_kinematics(P, th, assembly=1),
                     kin.forward_kinematics(P, th, assembly=-1))
    assert float(jnp.max(jnp.abs(back - xy))) < 1e-12


@pytest.mark.parametrize("assembly", (1, -1))
def test_ik_of_fk_is_identity_in_both_assembly_modes(assembly):
    for mode in WORKING_MODES:
        xy, th = random_points(mode, seed=1)
        sigma = np.asarray(_assembly_sign(P, th, xy))
        th, xy = th[sigma == assembly], xy[sigma == assembly]
        if th.shape[0] == 0:
            continue
        xy_fk = kin.forward_kinematics(P, th, assembly=assembly)
        assert float(jnp.max(jnp.abs(kin.inverse_kinematics(P, xy_fk, mode) - th))) < 1e-12


def test_paper_start_configuration():
    th = jnp.array([0.0, jnp.pi])
    xy = kin.forward_kinematics(P, th)
    np.testing.assert_allclose(xy, [0.1, np.sqrt(0.3**2 - 0.25**2)], atol=1e-15)
    np.testing.assert_allclose(kin.inverse_kinematics(P, xy), th, atol=1e-13)


def _states(n=200, seed=3):
    xy, th = random_points(P.working_mode, n=n, seed=seed)
    sigma = np.asarray(_assembly_sign(P, th, xy))
    th = th[sigma == P.assembly_mode]
    rng = np.random.default_rng(seed)
    w = jnp.asarray(rng.normal(size=th.shape))
    a = jnp.asarray(rng.normal(size=th.shape))
    return th, w, a


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def test_jacobians_match_autodiff():
    th, _, _ = _states()
    j_ad = jax.vmap(jax.jacfwd(lambda q: kin.forward_kinematics(P, q)))(th)
    jp_ad = jax.vmap(jax.jacfwd(lambda q: kin.passive_angles(P, q)))(th)
    assert _rel(kin.jacobian(P, th), j_ad) < 1e-10
    assert _rel(kin.inverse_jacobian(P, th), jnp.linalg.inv(j_ad)) < 1e-10
    assert _rel(kin.passive_jacobian(P, th), jp_ad) < 1e-10


def test_rates_and_accelerations_match_autodiff():
    th, w, a = _states()

    def along(f):
        """value, first and second time derivative of f(q(s)), q(s) = th + w s + a s^2 / 2."""
        def path(s, q, v, acc):
            return f(q + v * s + 0.5 * acc * s * s)

        def d1(s, q, v, acc):
            return jax.jvp(lambda s_: path(s_, q, v, acc), (s,), (jnp.ones_like(s),))[1]

        def d2(q, v, acc):
            s0 = jnp.zeros(())
            return jax.jvp(lambda s_: d1(s_, q, v, acc), (s0,), (jnp.ones_like(s0),))[1]

        first = jax.vmap(lambda q, v, acc: d1(jnp.zeros(()), q, v, acc))(th, w, a)
        return first, jax.vmap(d2)(th, w, a)

    v_p, a_p = along(lambda q: kin.forward_kinematics(P, q))
    w34, a34 = along(lambda q: kin.passive_angles(P, q))
    assert _rel(kin.end_effector_velocity(P, th, w), v_p) < 1e-10
    assert _rel(kin.end_effector_acceleration(P, th, w, a), a_p) < 1e-10
    assert _rel(kin.passive_rates(P, th, w), w34) < 1e-10
    jp = kin.passive_jacobian(P, th)
    pred = jnp.einsum("nij,nj->ni", jp, a) + kin.passive_acceleration_bias(P, th, w)
    assert _rel(pred, a34) < 1e-10
    # inverse acceleration kinematics recovers the joint motion from the end effector's
    th_i, w_i, a_i = kin.inverse_acceleration_kinematics(
        P, kin.forward_kinematics(P, th), v_p, a_p)
    assert _rel(th_i, th) < 1e-12
    assert _rel(w_i, w) < 1e-10
    assert _rel(a_i, a) < 1e-10


def test_float32_kinematics_close_to_float64():
    th, w, _ = _states(n=50)
    p32 = P.astype(jnp.float32)
    xy32 = kin.forward_kinematics(p32, th.astype(jnp.float32))
    assert xy32.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(xy32 - kin.forward_kinematics(P, th)))) < 1e-5


def test_unreachable_point_is_a_clear_error():
    with pytest.raises(kin.KinematicsError, match=r"unreachable point P = \(1\.0000, 1\.0000\)"):
        kin.check_reachable(P, jnp.array([[0.1, 0.3], [1.0, 1.0]]))
    assert bool(jnp.all(jnp.isnan(kin.inverse_kinematics(P, jnp.array([1.0, 1.0])))))


def test_singular_configurations_are_flagged():
    # type 2: links 3 and 4 aligned. |C - D| <= L1 + L2 + L5 < L3 + L4 here, so the only
    # aligned posture is C = D (links 3 and 4 on top of each other): the knees' circles of
    # radius 0.15 about A and B meet at (0.1, +-0.1118). Stand just beside it.
    knee = jnp.array([0.1, jnp.sqrt(0.15**2 - 0.1**2)])
    th_sing = jnp.array([jnp.arctan2(knee[1], knee[0] - 0.2), jnp.arctan2(knee[1], knee[0])
                         + 1e-4])
    c, d = kin.knee_points(P, th_sing)
    assert float(jnp.linalg.norm(c - d)) < 2e-5
    assert float(kin.singularity_measures(P, th_sing).type2) < 1e-3
    assert float(kin.singularity_measures(P, jnp.array([0.0, jnp.pi])).type2) > 0.5
    with pytest.raises(kin.KinematicsError, match="type 2 singularity"):
        kin.check_configuration(P, th_sing)
    # type 1: leg 2 stretched along link 3 (P at distance L2 + L3 from B)
    xy = jnp.array([0.2, 0.0]) + 0.4499 * jnp.array([np.cos(1.8), np.sin(1.8)])
    th1 = kin.inverse_kinematics(P, xy)
    with pytest.raises(kin.KinematicsError, match="type 1 singularity"):
        kin.check_configuration(P, th1)
    with pytest.raises(kin.KinematicsError, match="cannot be assembled"):
        # with the paper's lengths |C - D| <= 0.5 < L3 + L4 always closes; shorten links 3, 4
        short = P.replace(lengths=jnp.array([0.2, 0.15, 0.1, 0.1, 0.15]))
        kin.check_configuration(short, jnp.array([0.0, jnp.pi]))


def test_sample_states_are_assembled_non_singular_and_in_the_box():
    p = fb.FiveBarParams.virtual_robot()
    th, w = kin.sample_states(p, 500, seed=1, speed=3.0)
    assert th.shape == w.shape == (500, 2)
    s = kin.singularity_measures(p, jnp.asarray(th))
    assert float(jnp.min(s.type1)) > 0.1 and float(jnp.min(s.type2)) > 0.1
    xy = np.asarray(kin.forward_kinematics(p, jnp.asarray(th)))
    assert np.all((xy[:, 0] >= -0.15) & (xy[:, 0] <= 0.35) & (xy[:, 1] >= 0.1)
                  & (xy[:, 1] <= 0.45))
    assert 2.5 < np.std(w) < 3.5
    with pytest.raises(ValueError, match="non-singular"):
        kin.sample_states(p, 50, box=((2.0, 2.1), (2.0, 2.1)))  # out of reach
