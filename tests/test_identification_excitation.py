"""Excitation design: the optimiser lowers the base regressor's condition number and keeps
the trajectory feasible; `fivebar excitation` writes a reference the controller can follow."""

import json

import jax.numpy as jnp
import numpy as np

from fivebar_jax.cli import main as cli
from fivebar_jax.model import kinematics as kin
from fivebar_jax.control import trajectories as tr
from fivebar_jax.identification import excitation as exc
from fivebar_jax.identification import generate as gen


def test_rest_to_rest_starts_the_excitation_at_rest():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 5)), rng.normal(size=(2, 5))
    prior = gen.cad_prior()
    t = np.linspace(0.0, 1.0, 11)
    for coeffs, kind in ((tr.rest_to_rest(a, b), np.ndarray),
                         (tr.rest_to_rest(jnp.asarray(a), jnp.asarray(b)), jnp.ndarray)):
        assert all(isinstance(c, kind) for c in coeffs)
        np.testing.assert_array_equal(np.asarray(coeffs[0])[:, 1:], a[:, 1:])  # only l = 1
        theta0 = kin.inverse_kinematics(prior, jnp.asarray(gen.CENTER_XY))
        traj = tr.fourier_excitation(prior, jnp.asarray(t), theta0, *coeffs, 0.25)
        np.testing.assert_allclose(np.asarray(traj.omega[0]), 0.0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(traj.alpha[0]), 0.0, atol=1e-12)
        assert np.all(np.abs(np.asarray(traj.omega[1:])) > 0)  # and moves afterwards


def test_design_lowers_condition_number_and_stays_feasible():
    prior = gen.cad_prior()
    e = exc.design_excitation(prior, iterations=15, samples_per_period=60, seed=1)
    assert e.cond_final < e.cond_initial
    assert e.min_singularity >= 0.15 and e.max_torque_fraction <= 0.6
    t = np.linspace(0.0, 4.0, 400)
    traj = e.trajectory(prior, t)
    np.testing.assert_allclose(np.asarray(traj.omega[0]), 0.0, atol=1e-12)  # starts at rest
    s = kin.singularity_measures(prior, traj.theta)
    assert float(np.min(np.asarray(s.type2))) >= 0.15 - 1e-9


def test_excitation_cli_writes_reference(tmp_path, capsys):
    out = tmp_path / "ref.csv"
    assert cli.main(["excitation", "--out", str(out), "--iterations", "5",
                     "--duration", "2"]) == 0
    lines = [x for x in out.read_text().splitlines() if not x.startswith("#")]
    assert lines[0] == ",".join(exc.REFERENCE_COLUMNS)
    data = np.loadtxt(lines[1:], delimiter=",")
    assert data.shape == (2000, 7)
    np.testing.assert_allclose(np.diff(data[:, 0]), 1e-3, rtol=1e-9)
    side = json.load(open(tmp_path / "ref.json"))
    assert side["kind"] == "fourier_excitation" and len(side["a"]) == 2
    assert (tmp_path / "ref.png").read_bytes()[:4] == b"\x89PNG"
    assert "condition number" in capsys.readouterr().out
    assert cli.main(["excitation", "--out", str(tmp_path / "bad.csv"), "--duration", "-1"]) == 2
    assert not (tmp_path / "bad.csv").exists()
