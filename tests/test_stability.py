"""The stable region of the CTC gains: Routh-Hurwitz, the sampled-data loop (state matrix vs
transfer functions vs the real controller code), the Schur-Cohn test, the parametrisation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.control import stability as st
from fivebar_jax.control.ctc import ControllerConfig, Gains
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.rollout import rollout

CONFIGS = [ControllerConfig(), ControllerConfig(velocity_cutoff_hz=80.0),
           ControllerConfig(delay_ticks=1), ControllerConfig(velocity_cutoff_hz=40.0,
                                                             delay_ticks=1)]


def gains(kp, kv, ki):
    return Gains(kp=np.full(2, float(kp)), kv=np.full(2, float(kv)), ki=np.full(2, float(ki)))


def random_gains(rng, n):
    kp = 10 ** rng.uniform(0, 5.5, n)
    kv = 10 ** rng.uniform(-0.5, 3.4, n)
    ki = kp * kv * 10 ** rng.uniform(-3, 0.3, n)
    return zip(kp, kv, ki)


@pytest.mark.parametrize("cfg", CONFIGS)
def test_state_matrix_poles_equal_transfer_function_poles(cfg):
    """Two derivations of the sampled loop: the state matrix's eigenvalues are the roots of
    the characteristic polynomial of 1 + P C z^-d (plus the cancelled pole at z = 0)."""
    rng = np.random.default_rng(1)
    for kp, kv, ki in random_gains(rng, 40):
        a = np.asarray(st.closed_loop_matrix(kp, kv, ki, cfg.dt, cfg.filter_coefficient,
                                             cfg.delay_ticks))
        eig = np.linalg.eigvals(a)
        roots = np.roots(st.characteristic_polynomial(kp, kv, ki, cfg.dt,
                                                      cfg.filter_coefficient, cfg.delay_ticks))
        assert len(eig) == len(roots) + 1
        # every root is an eigenvalue; the extra eigenvalue is the unobservable z = 0
        for r in roots:
            assert np.min(np.abs(eig - r)) < 1e-6 * max(1.0, abs(r))
        extra = [e for e in eig if np.min(np.abs(roots - e)) > 1e-6]
        assert len(extra) <= 1 and all(abs(e) < 1e-6 for e in extra)
        jnp_poly = np.asarray(st.characteristic_polynomial_jnp(
            kp, kv, ki, cfg.dt, cfg.filter_coefficient, cfg.delay_ticks))
        np.testing.assert_allclose(jnp_poly, st.characteristic_polynomial(
            kp, kv, ki, cfg.dt, cfg.filter_coefficient, cfg.delay_ticks), rtol=1e-12,
            atol=1e-14)


def test_discrete_poles_tend_to_continuous_ones_at_high_rate():
    """At 10 kHz the discrete poles are exp(s dt) of the cubic's roots, up to the shift of
    order kv dt from the half-tick lag of the differenced velocity."""
    cfg = ControllerConfig(rate_hz=1e4)
    for kp, kv, ki in [(100.0, 500.0, 10.0), (2500.0, 100.0, 1e4), (400.0, 30.0, 500.0)]:
        s = st.continuous_poles(kp, kv, ki)
        z = np.roots(st.characteristic_polynomial(kp, kv, ki, cfg.dt))
        s_from_z = np.log(z.astype(complex)) / cfg.dt
        for si in s:
            tol = (1e-2 + 2.0 * kv * cfg.dt) * abs(si) + 1e-3
            assert np.min(np.abs(s_from_z - si)) < tol, (si, s_from_z)


def test_routh_hurwitz_matches_roots_of_the_cubic():
    rng = np.random.default_rng(2)
    for _ in range(300):
        kp, kv = 10 ** rng.uniform(-1, 4), 10 ** rng.uniform(-1, 3)
        ki = kp * kv * rng.uniform(0.01, 2.0)
        stable_by_roots = np.all(np.roots([1.0, kv, kp, ki]).real < 0)
        if abs(ki / (kv * kp) - 1) < 1e-6:
            continue
        assert st.continuous_stable(gains(kp, kv, ki)) == stable_by_roots
    assert not st.continuous_stable(gains(-1.0, 10.0, 1.0))
    assert not st.continuous_stable(gains(10.0, 0.0, 0.0))
    assert st.continuous_stable(gains(20.0, 10.0, 0.0))  # the PD loop (ki = 0)


def test_schur_cohn_matches_numpy_roots():
    rng = np.random.default_rng(3)
    schur = jax.jit(st.schur_stable)
    for _ in range(300):
        n = rng.integers(1, 7)
        roots = rng.uniform(0, 1.3, n) * np.exp(1j * rng.uniform(0, np.pi, n))
        roots = np.concatenate([roots, roots.conj()])  # real coefficients
        coeffs = np.real(np.poly(roots))
        rmax = np.max(np.abs(roots))
        for radius in (1.0, 0.9):
            if abs(rmax - radius) < 1e-6:
                continue
            assert bool(schur(jnp.asarray(coeffs), radius)) == (rmax < radius)


@pytest.mark.parametrize("cfg", CONFIGS[:3])
def test_in_jit_check_agrees_with_eigenvalues(cfg):
    rng = np.random.default_rng(4)
    bound = st.max_spectral_radius(cfg)
    in_jit = jax.jit(st.sampled_data_stable_jnp, static_argnums=1)
    checked = unstable = 0
    for kp, kv, ki in random_gains(rng, 200):
        g = gains(kp, kv, ki)
        rho = st.spectral_radius(g, cfg)[0]
        if abs(rho - bound) < 1e-5:  # both tests are exact only up to round-off there
            continue
        host = st.sampled_data_stable(g, cfg)
        unstable += not host
        assert host == bool(np.all(in_jit(g, cfg))), (kp, kv, ki, rho)
        checked += 1
    assert checked > 150 and unstable > 20


def test_paper_gains_are_stable_and_sample_rate_limits_kv():
    cfg = ControllerConfig()
    assert st.sampled_data_stable(Gains.paper_hardware(), cfg)
    # stable in continuous time at any kv, but the differenced velocity limits kv dt < 2
    fast = gains(100.0, 2500.0, 10.0)
    assert st.continuous_stable(fast)
    assert not st.sampled_data_stable(fast, cfg)
    assert st.spectral_radius(fast, cfg)[0] > 1.0
    with pytest.raises(st.UnstableGainsError, match="sampled-data"):
        st.check_gains(fast, cfg)
    with pytest.raises(st.UnstableGainsError, match="continuous"):
        st.check_gains(gains(100.0, 1.0, 200.0), cfg)  # ki > kv kp


@jax.jit
def _hold_position(kp, kv, ki, theta_offset):
    """Real controller + plant, perfect model, no quantisation, holding a fixed pose from an
    initial offset: the error sequence of joint 2 and joint 5. No friction: its feedforward
    uses the estimated velocity, and near rest the smoothed Coulomb term is a steep slope
    (coulomb / coulomb_smoothing) that the linear double-integrator model leaves out."""
    p = FiveBarParams.virtual_robot()
    p = p.replace(actuators=p.actuators.replace(viscous=jnp.zeros(2), coulomb=jnp.zeros(2)))
    cfg = ControllerConfig(quantize=False, saturate=False)
    th_ref = jnp.array([0.3, 2.6])
    n = 400
    ref = (jnp.broadcast_to(th_ref, (n, 2)), jnp.zeros((n, 2)), jnp.zeros((n, 2)))
    g = Gains(kp=jnp.full(2, kp), kv=jnp.full(2, kv), ki=jnp.full(2, ki))
    trace, _ = rollout(AnalyticPlant(p, "rk4", 4), p, g, ref, cfg, theta0=th_ref + theta_offset)
    return th_ref - trace.theta


def test_linear_model_predicts_the_real_closed_loop():
    """From a small offset, the rollout of the real controller (perfect model) follows
    z_{k+1} = A z_k, and gains that are stable only in continuous time diverge."""
    offset = jnp.array([2e-5, -1e-5])
    cfg = ControllerConfig()
    for kp, kv, ki, diverges in [(2500.0, 100.0, 1e4, False), (1e5, 320.0, 1e5, False),
                                 (100.0, 2200.0, 10.0, True)]:
        err = np.asarray(_hold_position(kp, kv, ki, offset))
        a = np.asarray(st.closed_loop_matrix(kp, kv, ki, cfg.dt))
        for j in range(2):
            e0 = -float(offset[j])
            z = np.array([e0, 0.0, e0, 0.0, 0.0])  # at rest: e_{-1} = e_0, no filter/integral
            pred = []
            for _ in range(err.shape[0]):
                pred.append(z[0])
                z = a @ z
            pred = np.asarray(pred)
            linear = np.maximum.accumulate(np.abs(pred)) < 1e-3  # small-error regime
            assert linear.sum() > 100
            scale = np.max(np.abs(pred[linear]))
            np.testing.assert_allclose(err[linear, j], pred[linear], atol=2e-3 * scale)
            grew = np.max(np.abs(err[-50:, j])) > 10 * abs(e0)
            assert grew == diverges
            assert st.sampled_data_stable(gains(kp, kv, ki), cfg) == (not diverges)


def test_gain_margin_brackets_the_stability_boundary():
    cfg = ControllerConfig()
    for kp, kv, ki in [(2500.0, 100.0, 1e4), (1e5, 320.0, 1e5), (100.0, 500.0, 10.0)]:
        lo, hi = st.gain_margin(kp, kv, ki, cfg)
        g = gains(kp, kv, ki)
        assert lo < 1.0 < hi
        assert st.spectral_radius(g, cfg, hi * 0.999)[0] < 1.0
        assert st.spectral_radius(g, cfg, hi * 1.001)[0] > 1.0
        assert st.spectral_radius(g, cfg, lo * 1.001)[0] < 1.0
        assert st.spectral_radius(g, cfg, lo * 0.999)[0] > 1.0
        # the lower margin tends to the Routh ratio (kappa ki < kappa^2 kv kp) for slow loops
        if kp * cfg.dt**2 < 0.01:
            assert lo == pytest.approx(ki / (kv * kp), rel=0.05)
        else:
            assert lo > ki / (kv * kp)
    report = st.stability_margins(Gains.paper_hardware(), cfg)
    assert report["sampled_data_stable"] and report["continuous_stable"]
    assert len(report["gain_margin"]) == 2 and report["spectral_radius"][0] < 1
    # the report's verdicts are the checks' (continuous unstable; discrete unstable at 1 kHz)
    for g in (gains(100.0, 10.0, 2000.0), gains(1e7, 1e4, 10.0), Gains.paper_hardware()):
        r = st.stability_margins(g, cfg)
        assert r["continuous_stable"] == st.continuous_stable(g)
        assert r["sampled_data_stable"] == st.sampled_data_stable(g, cfg)
    assert not st.continuous_stable(gains(100.0, 10.0, 2000.0))
    assert st.continuous_stable(gains(1e7, 1e4, 10.0))
    assert not st.sampled_data_stable(gains(1e7, 1e4, 10.0), cfg)


def test_stable_map_stays_inside_bounds_and_decay_margin():
    bounds = st.GainBounds(kp=(5.0, 2e4), kv=(2.0, 800.0), ki=(0.1, 3e5), max_routh_ratio=0.4)
    gmap = st.StableGainMap(bounds, decay_rate=0.5)
    rng = np.random.default_rng(5)
    us = np.concatenate([rng.normal(0, 3, (300, 6)), rng.choice([-60.0, 60.0], (50, 6))])
    for u in us:
        g = gmap.to_gains(jnp.asarray(u))
        assert bounds.contains(g)
        kp, kv, ki = (np.asarray(getattr(g, k)) for k in ("kp", "kv", "ki"))
        for j in range(2):
            poles = st.continuous_poles(kp[j], kv[j], ki[j])
            assert np.max(poles.real) < -0.5 * (1 - 1e-9), (kp[j], kv[j], ki[j], poles)
        assert np.all(ki < kv * kp)
    # inverse: u -> gains -> u (away from saturated sigmoids) and gains -> u -> gains
    for u in rng.normal(0, 2, (50, 6)):
        g = gmap.to_gains(jnp.asarray(u))
        np.testing.assert_allclose(gmap.from_gains(g), u, rtol=1e-6, atol=1e-6)
    g0 = gains(300.0, 40.0, 1000.0)
    back = gmap.to_gains(jnp.asarray(gmap.from_gains(g0)))
    for k in ("kp", "kv", "ki"):
        np.testing.assert_allclose(getattr(back, k), getattr(g0, k), rtol=1e-9)


def test_bad_bounds_are_rejected():
    with pytest.raises(ValueError, match="kp"):
        st.GainBounds(kp=(10.0, 1.0))
    with pytest.raises(ValueError, match="max_routh_ratio"):
        st.GainBounds(max_routh_ratio=1.0)
    with pytest.raises(ValueError, match="ki low"):
        st.StableGainMap(st.GainBounds(kp=(1.0, 10.0), kv=(1.0, 10.0), ki=(5.0, 10.0)))
    with pytest.raises(ValueError, match="decay"):
        st.StableGainMap(dataclasses.replace(st.GainBounds(), kv=(0.01, 10.0)), decay_rate=1.0)
