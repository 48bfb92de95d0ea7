"""Bad logs: every case gets a one-line reason, `fivebar identify` exits 2 and writes nothing."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax import inverse_dynamics, inverse_kinematics
from fivebar_jax.cli import main as cli
from fivebar_jax.control import trajectories as tr
from fivebar_jax.io.log_csv import write_log
from fivebar_jax.io.params_json import params_to_dict
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import logio


@pytest.fixture(scope="module")
def good_columns():
    """A valid 2 s log: a Fourier excitation and the hidden robot's exact torque."""
    prior = gen.cad_prior()
    t = tr.ticks(2.0, 1000.0)
    traj, _ = gen.random_excitation(prior, t, np.random.default_rng(0))
    tau = np.asarray(inverse_dynamics(gen.hidden_robot(), traj.theta, traj.omega, traj.alpha))
    th = np.asarray(traj.theta)
    return {"t": np.asarray(t), "theta2": th[:, 0], "theta5": th[:, 1],
            "tau2": tau[:, 0], "tau5": tau[:, 1]}


def _identify(tmp_path, log_path, *extra):
    out = tmp_path / "out" / "params.json"
    code = cli.main(["identify", str(log_path), "--out", str(out), *extra])
    written = list((tmp_path / "out").rglob("*")) if (tmp_path / "out").exists() else []
    return code, written


def _check_rejected(tmp_path, capsys, log_path, expected, *extra):
    code, written = _identify(tmp_path, log_path, *extra)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert written == []
    assert len(err.splitlines()) == 1, err
    assert err.startswith("fivebar identify: error: ")
    assert expected in err, err
    return err


def _write(tmp_path, cols, name="log.csv", meta=None):
    path = tmp_path / name
    write_log(path, cols, meta)
    return path


def test_good_log_reads(tmp_path, good_columns):
    log = logio.read_log(_write(tmp_path, good_columns), gen.cad_prior())
    assert log.n == 2000 and log.notes == ()
    np.testing.assert_allclose(log.rate_hz, 1000.0)


def test_missing_column(tmp_path, capsys, good_columns):
    cols = {k: v for k, v in good_columns.items() if k != "tau5"}
    path = tmp_path / "log.csv"
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        np.savetxt(f, np.column_stack(list(cols.values())), delimiter=",")
    _check_rejected(tmp_path, capsys, path, "missing required column(s) ['tau5']")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_inf(tmp_path, capsys, good_columns, bad):
    cols = dict(good_columns, theta2=good_columns["theta2"].copy())
    cols["theta2"][700] = bad
    err = _check_rejected(tmp_path, capsys, _write(tmp_path, cols), "NaN or inf in column theta2")
    assert "line 702" in err  # header is line 1, row k is line k + 2


def test_non_increasing_time(tmp_path, capsys, good_columns):
    t = good_columns["t"].copy()
    t[500] = t[499]
    _check_rejected(tmp_path, capsys, _write(tmp_path, dict(good_columns, t=t)),
                    "time is not increasing at line 502")


def test_irregular_time_gap(tmp_path, capsys, good_columns):
    t = good_columns["t"].copy()
    t[900:] += 0.004
    _check_rejected(tmp_path, capsys, _write(tmp_path, dict(good_columns, t=t)),
                    "irregular time: step of 5 ms at line 902")


def test_jitter_strict_rejected_lenient_resampled(tmp_path, capsys, good_columns):
    t = good_columns["t"] + np.random.default_rng(1).uniform(-5e-5, 5e-5, 2000)
    path = _write(tmp_path, dict(good_columns, t=t))
    _check_rejected(tmp_path, capsys, path, "strict mode", "--strict")
    log = logio.read_log(path, gen.cad_prior())
    assert "resampled" in log.notes[0]
    np.testing.assert_allclose(np.diff(log.t), 1e-3, rtol=1e-4)


def test_too_few_samples(tmp_path, capsys, good_columns):
    cols = {k: v[:150] for k, v in good_columns.items()}
    _check_rejected(tmp_path, capsys, _write(tmp_path, cols),
                    "too few samples: 150 rows, need at least 200")


def test_degrees_instead_of_radians(tmp_path, capsys, good_columns):
    cols = dict(good_columns, theta5=np.degrees(good_columns["theta5"]))
    _check_rejected(tmp_path, capsys, _write(tmp_path, cols),
                    "angles look like degrees, not radians")


def test_unassemblable_configuration(tmp_path, capsys, good_columns):
    prior = gen.cad_prior()
    short = prior.replace(lengths=jnp.array([0.200, 0.150, 0.200, 0.200, 0.150]))
    prior_path = tmp_path / "prior.json"
    with open(prior_path, "w") as f:
        json.dump(params_to_dict(short), f)
    cols = dict(good_columns, theta2=good_columns["theta2"] - 0.8,
                theta5=good_columns["theta5"] + 0.8)  # legs spread: |C - D| > L3 + L4
    _check_rejected(tmp_path, capsys, _write(tmp_path, cols), "cannot be assembled",
                    "--prior", str(prior_path))


def test_singular_configuration(tmp_path, capsys, good_columns):
    # leg 2 stretched (type 1): P at L2 + L3 from B, slowly wobbling by 1 mrad
    prior = gen.cad_prior()
    phi = np.radians(110.0)
    p_xy = np.array([0.2, 0.0]) + 0.449999 * np.array([np.cos(phi), np.sin(phi)])
    th = np.asarray(inverse_kinematics(prior, jnp.asarray(p_xy)))
    wobble = 1e-3 * np.sin(2 * np.pi * good_columns["t"])
    cols = dict(good_columns, theta2=th[0] + wobble, theta5=th[1] + wobble)
    _check_rejected(tmp_path, capsys, _write(tmp_path, cols), "at a singularity")


def test_torque_beyond_limit(tmp_path, capsys, good_columns):
    cols = dict(good_columns, tau2=good_columns["tau2"].copy())
    cols["tau2"][1000] = 3.4
    _check_rejected(tmp_path, capsys, _write(tmp_path, cols),
                    "tau2 = 3.4 N m at line 1002 is beyond the actuator's limit 1.7 N m")


def test_current_beyond_limit_and_current_conversion(tmp_path, capsys, good_columns):
    prior = gen.cad_prior()
    cur = np.asarray(prior.actuators.torque_to_current(
        jnp.stack([good_columns["tau2"], good_columns["tau5"]], -1)))
    cols = {k: v for k, v in good_columns.items() if k not in ("tau2", "tau5")}
    cols.update(i2=cur[:, 0], i5=cur[:, 1])
    log = logio.read_log(_write(tmp_path, cols), prior)
    np.testing.assert_allclose(log.tau[:, 0], good_columns["tau2"], rtol=1e-12)
    cols["i2"] = cur[:, 0].copy()
    cols["i2"][10] = 5.0  # 5 A x 25.9 mN m/A x 66 x 0.5 = 4.27 N m
    _check_rejected(tmp_path, capsys, _write(tmp_path, cols, "cur.csv"),
                    "i2 = 5 A (= 4.274 N m at the joint)")


@pytest.mark.parametrize("body, expected", [
    ("t,theta2,theta5,tau2,tau5\n0,0.1,2.0,0.1\n", "line 2 has 4 fields, the header has 5"),
    ("t,theta2,theta5,tau2,tau5\n0,0.1,2.0,abc,0.1\n", "column tau2: 'abc' is not a number"),
    ("# only a comment\n", "no header row"),
    ("t,theta2,,tau2,tau5\n0,1,2,3,4\n", "empty column name"),
])
def test_malformed_csv(tmp_path, capsys, body, expected):
    path = tmp_path / "bad.csv"
    path.write_text(body)
    _check_rejected(tmp_path, capsys, path, "malformed CSV: ")
    _check_rejected(tmp_path, capsys, path, expected)


def test_binary_file(tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_bytes(b"\xff\xfe\x00\x01" * 100)
    _check_rejected(tmp_path, capsys, path, "malformed CSV: not a text file")


def test_sidecar_rate_disagrees(tmp_path, capsys, good_columns):
    path = _write(tmp_path, good_columns, meta={"rate_hz": 500.0})
    _check_rejected(tmp_path, capsys, path, "sidecar rate_hz 500.0 disagrees")


def test_missing_file_and_oe_without_controller(tmp_path, capsys, good_columns):
    _check_rejected(tmp_path, capsys, tmp_path / "nope.csv", "no such file")
    path = _write(tmp_path, good_columns)
    _check_rejected(tmp_path, capsys, path, "output-error needs the controller", "--method",
                    "oe")


def test_all_logs_checked_one_line(tmp_path, good_columns):
    good = _write(tmp_path, good_columns, "good.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,theta2\n0,1\n")
    with pytest.raises(logio.LogError) as e:
        logio.read_logs([bad, good, bad], gen.cad_prior())
    msg = str(e.value)
    assert "\n" not in msg and "missing required column(s)" in msg and "1 more bad log" in msg
    assert not os.path.exists(tmp_path / "params.json")
