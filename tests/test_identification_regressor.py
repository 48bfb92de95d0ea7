"""Regressor (autodiff, linear in pi), parameter maps and base parameters, and exact recovery
of the base parameters from noise-free logs."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax import inverse_dynamics, load_params, traced
from fivebar_jax.control import trajectories as tr
from fivebar_jax.io.log_csv import write_log
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import pipeline
from fivebar_jax.identification import regressor as reg


@pytest.fixture(scope="module")
def motion():
    return reg.random_motion(gen.cad_prior(), 64, seed=3)


@pytest.fixture(scope="module")
def base():
    return reg.base_parameters(gen.cad_prior())


def test_params_vector_round_trip_and_dynamics(motion):
    truth = gen.hidden_robot()  # has a payload: folded into link 3
    pi = reg.vector_from_params(truth)
    back = reg.params_from_vector(pi, truth)
    assert float(back.payload_mass) == 0.0
    np.testing.assert_allclose(reg.vector_from_params(back), pi, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(inverse_dynamics(back, *motion), inverse_dynamics(truth, *motion),
                               rtol=1e-12, atol=1e-14)


def test_regressor_reproduces_inverse_dynamics(motion):
    truth = gen.hidden_robot()
    y = reg.regressor(truth, *motion)
    tau = jnp.einsum("nij,j->ni", y, reg.vector_from_params(truth))
    np.testing.assert_allclose(tau, inverse_dynamics(truth, *motion), rtol=1e-11, atol=1e-13)


def test_regressor_program_read_back_for_another_template(tmp_path, motion):
    """The regressor's traced program is kept on disk (``traced.persistent_jit``) and a new
    process reads it instead of tracing; the template is an argument, not baked into it:
    the program read back gives jax.jit's Y, bitwise, for another robot."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        few = tuple(m[:7] for m in motion)
        traced.persistent_jit(reg._regressor, ())(gen.cad_prior(), *few)
        assert len(os.listdir(tmp_path / traced.FOLDER)) == 1

        def untraceable(*args):
            raise AssertionError("traced although the program was on disk")

        untraceable.__qualname__ = reg._regressor.__qualname__
        truth = gen.hidden_robot()
        got = traced.persistent_jit(untraceable, ())(truth, *few)
        np.testing.assert_array_equal(np.asarray(got),
                                      np.asarray(jax.jit(reg._regressor)(truth, *few)))
        assert len(os.listdir(tmp_path / traced.FOLDER)) == 1
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_regressor_rows_padding_leaves_the_rows_unchanged(motion):
    """Short batches are padded (to a power of two, or to pad_to) and long ones cut into
    padded blocks: each sample's rows are those of the unpadded regressor, bitwise."""
    tmpl = gen.cad_prior()
    few = tuple(np.asarray(m[:37]) for m in motion)  # padded to 64
    want = np.asarray(jax.jit(reg._regressor)(tmpl, *few))
    for kw in ({}, {"pad_to": 50}, {"block": 16}):
        got = reg.regressor_rows(tmpl, *few, **kw)
        assert got.shape == (37, 2, reg.N_PARAMS)
        np.testing.assert_array_equal(got, want)


def test_dynamics_linear_in_pi(motion):
    """tau(pi) is linear: Y does not depend on the point of linearisation, and
    tau(a pi1 + b pi2) = a tau(pi1) + b tau(pi2) for consistent pi1, pi2."""
    tmpl = gen.cad_prior()
    pi1 = reg.vector_from_params(gen.hidden_robot())
    pi2 = reg.vector_from_params(tmpl)
    tau = lambda pi: inverse_dynamics(reg.params_from_vector(pi, tmpl), *motion)  # noqa: E731
    np.testing.assert_allclose(tau(0.3 * pi1 + 1.7 * pi2), 0.3 * tau(pi1) + 1.7 * tau(pi2),
                               rtol=1e-10, atol=1e-13)
    y1 = jax.jacfwd(lambda pi: tau(pi)[:5])(pi1)
    y2 = jax.jacfwd(lambda pi: tau(pi)[:5])(pi2)
    np.testing.assert_allclose(y1, y2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(y1, reg.regressor(tmpl, *(m[:5] for m in motion)), rtol=1e-10,
                               atol=1e-12)


def test_base_parameters(base, motion):
    assert base.n_base == 15
    names = [d["name"] for d in base.describe()]
    # reflected inertia of each actuated joint: armature + its link's inertia about the pivot
    assert names[0].startswith("ia2") and "izz2" in names[0] and "m3" in names[0]
    assert names[1].startswith("ia5") and "izz5" in names[1] and "m4" in names[1]
    assert {"fv2", "fv5", "fc2", "fc5"} <= set(names)
    # m3 enters the reflected inertia of joint 2 as m3 L2^2
    assert base.describe()[0]["terms"]["m3"] == pytest.approx(0.15**2, rel=1e-9)
    y = np.asarray(reg.regressor(gen.cad_prior(), *motion)).reshape(-1, reg.N_PARAMS)
    np.testing.assert_allclose(y @ base.null_space, 0.0, atol=1e-11)
    assert np.linalg.matrix_rank(base.columns(y)) == 15
    pi = np.asarray(reg.vector_from_params(gen.hidden_robot()))
    np.testing.assert_allclose(base.columns(y) @ base.from_standard(pi), y @ pi, rtol=1e-10,
                               atol=1e-12)


def test_noise_free_logs_recover_base_parameters(tmp_path, base):
    """Logs of the analytic model's torque along exact excitations, no noise, no quantisation:
    the base parameters come back to 1e-6 (relative to each parameter's scale)."""
    truth, prior = gen.hidden_robot(), gen.cad_prior()
    t = tr.ticks(4.0, 1000.0)
    rng = np.random.default_rng(7)
    paths = []
    for k in range(3):
        traj, _ = gen.random_excitation(prior, t, rng)
        tau = np.asarray(inverse_dynamics(truth, traj.theta, traj.omega, traj.alpha))
        th = np.asarray(traj.theta)
        paths.append(tmp_path / f"exact_{k}.csv")
        write_log(paths[-1], {"t": np.asarray(t), "theta2": th[:, 0], "theta5": th[:, 1],
                              "tau2": tau[:, 0], "tau5": tau[:, 1]})
    true_base = base.from_standard(reg.vector_from_params(truth))
    scale = np.maximum(np.abs(np.asarray(true_base)), 1e-3)
    for method in ("ls", "lmi"):
        if method == "ls":
            with pytest.raises(ValueError, match="physically inconsistent"):
                pipeline.identify(paths, method="ls", prior=prior, filter="none",
                                  torque_timing="sample")
            continue
        params, report = pipeline.identify(paths, method=method, prior=prior, filter="none",
                                           torque_timing="sample", out_dir=tmp_path / "plots")
        got = np.array([row[method] for row in report["base_parameters"]])
        ls = np.array([row["ls"] for row in report["base_parameters"]])
        assert np.max(np.abs(ls - true_base) / scale) < 1e-6
        assert np.max(np.abs(got - true_base) / scale) < 1e-6
        assert report["consistency_violations"]["lmi"] == []
        assert report["consistency_violations"]["ls"] != []  # LS alone is not consistent
        for png in report["plots"]:
            assert open(png, "rb").read(4) == b"\x89PNG"
    # and the params written through save_params load back
    from fivebar_jax import save_params

    save_params(params, tmp_path / "p.json")
    np.testing.assert_allclose(base.from_standard(reg.vector_from_params(
        load_params(tmp_path / "p.json"))), got, rtol=1e-12, atol=1e-15)
