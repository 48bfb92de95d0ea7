"""The physically consistent (LMI) estimate stays consistent where plain LS is not, and the
nonlinear friction fit recovers the Stribeck and smoothing parameters."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax import inverse_dynamics, validate_params
from fivebar_jax.control import trajectories as tr
from fivebar_jax.io.log_csv import write_log
from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import logio
from fivebar_jax.identification import preprocess as pre
from fivebar_jax.identification import regressor as reg


def _pseudo_inertia_eigs(pi):
    out = []
    for k in reg.LINKS:
        m, hx, hy, izz = np.asarray(pi)[reg.link_slice(k)]
        out.append(np.linalg.eigvalsh(np.array([[izz, hx, hy], [hx, m, 0], [hy, 0, m]])))
    return np.array(out)


@pytest.fixture(scope="module")
def poor_problem(tmp_path_factory):
    """1 s of tiny motion (0.03 rad) with quantised angles and 0.005 N m torque noise."""
    truth, prior = gen.hidden_robot(), gen.cad_prior()
    rng = np.random.default_rng(2)
    t = tr.ticks(1.0, 1000.0)
    traj, _ = gen.random_excitation(prior, t, rng, amplitude=0.03, base_frequency=1.0,
                                    n_harmonics=3)
    tau = np.asarray(inverse_dynamics(truth, traj.theta, traj.omega, traj.alpha))
    tau = tau + rng.normal(0.0, 0.005, tau.shape)
    q = float(prior.actuators.encoder_resolution[0])
    th = np.round(np.asarray(traj.theta) / q) * q
    path = tmp_path_factory.mktemp("poor") / "poor.csv"
    write_log(path, {"t": np.asarray(t), "theta2": th[:, 0], "theta5": th[:, 1],
                     "tau2": tau[:, 0], "tau5": tau[:, 1]})
    samples = pre.preprocess(logio.read_log(path, prior))
    base = reg.base_parameters(prior)
    return est.build_problem([samples], prior), base, prior


def test_lmi_consistent_where_ls_is_not(poor_problem):
    problem, base, prior = poor_problem
    prior_pi = reg.vector_from_params(prior)
    for ls in (est.ordinary_ls(problem, base), est.weighted_ls(problem, base)):
        pi_ls = est.standard_from_ls(ls, base, prior_pi)
        bad = est.consistency_violations(pi_ls)
        # plain LS: negative friction and armature, and non-PSD links
        assert any("friction" in b and "< 0" in b for b in bad), bad
        assert any("armature" in b for b in bad), bad
        assert any("not PSD" in b for b in bad), bad
        assert np.min(_pseudo_inertia_eigs(pi_ls)) < 0
    for kw in ({}, {"prior_weight": 1e-3}, {"bounds": {"fc2": (0.01, 0.1)}}):
        pi, info = est.physically_consistent(problem, base, prior_pi, prior, **kw)
        assert info["status"] == "optimal"
        assert est.consistency_violations(pi) == []
        eig = _pseudo_inertia_eigs(pi)
        assert np.all(eig >= -1e-12 * np.abs(eig).max())
        masses = np.asarray(pi)[[reg.index(f"m{k}") for k in reg.LINKS]]
        assert np.all(masses > 0)
        for q in ("ia", "fv", "fc"):
            assert all(pi[reg.index(f"{q}{j}")] >= 0 for j in reg.JOINTS)
        validate_params(reg.params_from_vector(pi, prior))
        if "bounds" in kw:
            assert 0.01 - 1e-9 <= pi[reg.index("fc2")] <= 0.1 + 1e-9


def test_lmi_equals_wls_when_unconstrained(poor_problem):
    """With consistent data far from the constraints, the LMI base estimate is the WLS one
    (the null-space regulariser does not bias the identifiable part)."""
    _, base, prior = poor_problem
    truth = gen.hidden_robot()
    th, w, a = reg.random_motion(prior, 300, seed=5)
    y = np.asarray(reg.regressor(prior, th, w, a)).reshape(-1, reg.N_PARAMS)
    pi_true = np.asarray(reg.vector_from_params(truth))
    rng = np.random.default_rng(0)
    tau = y @ pi_true + rng.normal(0, 1e-3, len(y))
    pi, _ = est.consistent_fit(y, tau, base, reg.vector_from_params(prior), prior)
    ls = np.linalg.lstsq(base.columns(y), tau, rcond=None)[0]
    np.testing.assert_allclose(base.from_standard(pi), ls, rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_nonlinear_friction_fit():
    """Samples with a Stribeck bump and a wider tanh: variable projection finds them."""
    prior = gen.cad_prior()
    a = prior.actuators
    truth = gen.hidden_robot()
    truth = truth.replace(actuators=dataclasses.replace(
        truth.actuators, stribeck_static=jnp.array([0.02, 0.015]),
        stribeck_velocity=jnp.array([0.08, 0.12]), coulomb_smoothing=jnp.array([0.02, 0.03])))
    th, w, al = reg.random_motion(prior, 300, seed=9)
    w = w * 0.1  # many slow samples, where the friction's shape shows
    tau = np.asarray(inverse_dynamics(truth, th, w, al))
    samples = pre.Samples(path="synthetic", t=np.arange(len(w)) * 1e-3, theta=np.asarray(th),
                          omega=np.asarray(w), alpha=np.asarray(al), tau=tau,
                          keep=np.ones((len(w), 2), bool), cutoff_hz=10.0, filter="none",
                          decimation=1)
    base = reg.base_parameters(prior)
    fitted, base_vals, info = est.fit_friction_nonlinear([samples], prior, base,
                                                         iterations=30)
    fa = fitted.actuators
    np.testing.assert_allclose(fa.coulomb_smoothing, [0.02, 0.03], rtol=1e-3)
    np.testing.assert_allclose(fa.stribeck_velocity, [0.08, 0.12], rtol=1e-3)
    np.testing.assert_allclose(fa.stribeck_static, [0.02, 0.015], rtol=1e-3)
    np.testing.assert_allclose(fa.coulomb, truth.actuators.coulomb, rtol=1e-3)
    assert a.stribeck_static.sum() == 0  # the prior had none


def test_bounded_memory_paths_leave_the_fit_unchanged(tmp_path, monkeypatch):
    """The regressor computed a block at a time (``regressor.regressor_rows``) and samples that
    are copies of the decimated rows (the torque aligned at the decimated times only) equal
    the full-rate signals decimated, and give the same problem (to 1e-12) and the same WLS and
    LMI estimates (to 1e-9 relative) as the regressor of the whole batch on one normal log."""
    truth, prior = gen.hidden_robot(), gen.cad_prior()
    rng = np.random.default_rng(5)
    t = tr.ticks(4.0, 1000.0)
    traj, _ = gen.random_excitation(prior, t, rng)
    tau = np.asarray(inverse_dynamics(truth, traj.theta, traj.omega, traj.alpha))
    tau = tau + rng.normal(0.0, 0.005, tau.shape)
    th = np.asarray(traj.theta)
    path = tmp_path / "normal.csv"
    write_log(path, {"t": np.asarray(t), "theta2": th[:, 0], "theta5": th[:, 1],
                     "tau2": tau[:, 0], "tau5": tau[:, 1]})
    log = logio.read_log(path, prior)
    samples = pre.preprocess(log)
    full_theta = pre.differentiate(log.theta, log.rate_hz, samples.cutoff_hz)[0]
    for name in ("t", "theta", "omega", "alpha", "tau", "keep"):
        assert getattr(samples, name).base is None, f"{name} is a view of a full-rate array"
    np.testing.assert_array_equal(samples.theta, full_theta[::samples.decimation])
    full_tau = pre.aligned_torque(log.t, pre.smooth(log.tau, log.rate_hz, samples.cutoff_hz),
                                  pre.torque_shift(log.rate_hz, "zoh"), log.t)
    np.testing.assert_array_equal(samples.tau, full_tau[::samples.decimation])

    base = reg.base_parameters(prior)
    prior_pi = np.asarray(reg.vector_from_params(prior))
    n = len(samples.t)
    assert n < reg.REGRESSOR_BLOCK  # the default path: one regressor call of the whole batch
    whole = est.equations([samples], prior)
    whole_problem = est.build_problem([samples], prior)
    monkeypatch.setattr(reg, "REGRESSOR_BLOCK", 37)  # several blocks, the last one padded
    assert n % 37 != 0 and n > 3 * 37
    blocked = est.equations([samples], prior)
    np.testing.assert_allclose(blocked.Y, whole.Y, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(blocked.y, whole.y)
    results = []
    for problem in (whole_problem, est.build_problem([samples], prior)):
        wls = est.weighted_ls(problem, base)
        pi, _ = est.physically_consistent(problem, base, prior_pi, prior, wls.weights)
        results.append((wls.pi_base, pi))
    np.testing.assert_allclose(results[1][0], results[0][0], rtol=1e-9)
    np.testing.assert_allclose(results[1][1], results[0][1], rtol=1e-9, atol=1e-12)


def test_weighted_ls_with_a_joint_without_rows():
    """Every kept row on joint 2 (joint 5 below the reversal speed throughout, say): WLS
    weights that joint's rows as OLS does and keeps joint 5's weight finite, instead of a
    1 / 0 that turned its zero factor into NaN."""
    prior = gen.cad_prior()
    base = reg.base_parameters(prior)
    rng = np.random.default_rng(3)
    y_rows = rng.normal(size=(500, reg.N_PARAMS))
    pi = np.asarray(reg.vector_from_params(prior))
    builder = est.ProblemBuilder(1)
    builder.add(0, y_rows, y_rows @ pi + 1e-3 * rng.normal(size=500), np.zeros(500, int))
    problem = builder.problem()
    ols, wls = est.ordinary_ls(problem, base), est.weighted_ls(problem, base)
    assert wls.weights[1] == 1.0 and wls.weights[0] == pytest.approx(1.0 / ols.sigma[0])
    assert np.all(np.isfinite(wls.pi_base)) and np.all(np.isfinite(wls.cov))
    np.testing.assert_allclose(wls.pi_base, ols.pi_base, rtol=1e-9, atol=1e-12)


def test_latency_on_rows_that_cannot_tell_it_is_not_identified(tmp_path, monkeypatch):
    """The latency is estimated on each log's first samples; when those hold no usable rows
    (here the first 10 of logs that start at rest; a log that starts with minutes at rest
    alike) its regressor is singular: identify reports the latency as not identified
    instead of failing with LinAlgError."""
    from fivebar_jax.identification import pipeline

    paths = gen.generate_logs(tmp_path, n_runs=3, duration=3.0, seed=2)
    monkeypatch.setitem(pipeline.LIMITS, "latency_samples", 10)
    params, report = pipeline.identify(paths, prior=gen.cad_prior(), ranges=False)
    drive = report["drive"]
    assert drive["latency_s"] is None and not drive["identified"], drive
    assert "singular" in drive["reason"], drive["reason"]
