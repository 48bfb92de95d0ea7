"""Trajectory files (fivebar_jax.io.trajectory_csv, the time laws of control.trajectories):
time laws against numerical integration, the smoothing-spline derivatives against the
analytic ones, waypoints, every check's one-line error, and a task-space file tuned, exported
and played by fivebar-rt."""

import json

import numpy as np
import pytest
import scipy.integrate

from fivebar_jax.cli import main as cli
from fivebar_jax.control import trajectories as tr
from fivebar_jax.io import trajectory_csv as tc
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.params import FiveBarParams

P = FiveBarParams.virtual_robot()


def _write(path, header, rows, comment=""):
    text = comment + ",".join(header) + "\n" + "\n".join(
        ",".join(f"{v:.17g}" for v in r) for r in rows) + "\n"
    path.write_text(text)
    return path


@pytest.mark.parametrize("law, frac", [("min_jerk", None), ("trapezoidal", 0.25),
                                       ("trapezoidal", 0.5)])
def test_time_laws_integrate_to_themselves(law, frac):
    tau = np.linspace(0.0, 1.0, 200001)
    s, ds, dds = (np.asarray(x) for x in tr.time_law(law, tau, frac or 0.25))
    # independent: integrate the acceleration twice (trapezoid rule)
    ds_int = scipy.integrate.cumulative_trapezoid(dds, tau, initial=0.0)
    s_int = scipy.integrate.cumulative_trapezoid(ds, tau, initial=0.0)
    np.testing.assert_allclose(ds_int, ds, atol=1e-4)  # steps of dds: h / 2 each
    np.testing.assert_allclose(s_int, s, atol=1e-9)
    assert s[0] == 0.0 and abs(s[-1] - 1.0) < 1e-12 and ds[0] == 0.0 and abs(ds[-1]) < 1e-12
    if law == "trapezoidal":
        assert np.max(ds) == pytest.approx(1.0 / (1.0 - frac))


def test_smoothing_spline_derivatives_match_the_analytic_ones(tmp_path):
    # joint-space file at 200 Hz with no rates: the spline gives omega and alpha at 1 kHz
    t = np.arange(0, 601) / 200.0
    f = 0.5
    th0 = np.asarray(kin.inverse_kinematics(P, np.array([0.0775, 0.35])))

    def theta(t):
        return th0 + 0.1 * np.column_stack([np.sin(2 * np.pi * f * t),
                                            np.sin(2 * np.pi * f * t + 1.0)])

    path = _write(tmp_path / "joint.csv", ("t", "theta2", "theta5"),
                  np.column_stack([t, theta(t)]))
    traj, info = tc.load_trajectory(path, P, 1000.0, max_velocity=(9.5, 9.5))
    g = np.asarray(traj.t)
    assert len(g) == 3001 and g[-1] == pytest.approx(3.0)
    w = 2 * np.pi * f
    omega = 0.1 * w * np.column_stack([np.cos(w * g), np.cos(w * g + 1.0)])
    alpha = -0.1 * w**2 * np.column_stack([np.sin(w * g), np.sin(w * g + 1.0)])
    inner = slice(200, -200)  # a smoothing spline's natural ends bend the last samples
    np.testing.assert_allclose(np.asarray(traj.theta)[inner], theta(g)[inner], atol=1e-6)
    np.testing.assert_allclose(np.asarray(traj.theta), theta(g), atol=2e-4)
    np.testing.assert_allclose(np.asarray(traj.omega)[inner], omega[inner], atol=1e-4)
    np.testing.assert_allclose(np.asarray(traj.alpha)[inner], alpha[inner], atol=2e-3)
    assert info["space"] == "joint" and info["kind"] == "samples" and len(info["sha256"]) == 64


def test_written_reference_reads_back_exactly(tmp_path):
    t = tr.ticks(2.0)
    traj = tr.circle(P, t, period=2.0, ramp=0.5)
    path = tc.write_trajectory(tmp_path / "ref.csv", traj)
    back, _ = tc.load_trajectory(path, P, 1000.0, duration=2.0)
    for a, b in zip(traj.reference, back.reference):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-15)


def test_waypoints_rest_at_each_point(tmp_path):
    pts = [(0.05, 0.33), (0.10, 0.37), (0.10, 0.37), (0.05, 0.33)]
    times = [0.0, 1.0, 1.5, 2.5]
    for law in ("min_jerk", "trapezoidal"):
        path = _write(tmp_path / f"wp_{law}.csv", ("t", "x", "y"),
                      [(ti, *p) for ti, p in zip(times, pts)], comment=f"# law: {law}\n")
        traj, info = tc.load_trajectory(path, P, 1000.0)
        assert info["kind"] == "waypoints" and info["law"] == law
        for ti, p in zip(times, pts):
            k = int(round(ti * 1000))
            np.testing.assert_allclose(np.asarray(traj.xy)[k], p, atol=1e-12)
            np.testing.assert_allclose(np.asarray(traj.vxy)[k], 0.0, atol=1e-12)
        # the joint motion is the inverse kinematics of the path (independent: FK back)
        np.testing.assert_allclose(np.asarray(kin.forward_kinematics(P, traj.theta)),
                                   np.asarray(traj.xy), atol=1e-12)


@pytest.mark.parametrize("rows, comment, message", [
    ([(0, 0.05, 0.33), (0.1, 0.1, 0.37), (0.2, 0.3, 0.37), (0.3, 0.05, 0.33)], "",
     "line 4 (t = 0.2 s): P = (0.3000, 0.3700) m is outside the workspace"),
    ([(0, 0.02, 0.33), (0.1, 0.13, 0.37)], "# law: min_jerk\n",
     "joint 5 speed 9.768 rad/s exceeds the limit 9.52 rad/s"),  # the runtime's overspeed
    ([(0, 0.05, 0.33), (0.1, 0.1, 0.37), (0.1, 0.1, 0.37), (0.3, 0.05, 0.33)], "",
     "line 4: t = 0.1 s is not after 0.1 s"),
    ([(0, 0.05, 0.33), (1, 0.1, 0.37)], "# law: cubic\n", "is not a time law"),
    ([(0, 0.1, 0.40), (1, 0.1, 0.4387)], "# law: min_jerk\n",
     "is near a singularity (measure"),
])
def test_bad_files_one_line_naming_the_sample(tmp_path, capsys, rows, comment, message):
    path = _write(tmp_path / "bad.csv", ("t", "x", "y"), rows, comment)
    out = tmp_path / "sim"
    code = cli.main(["simulate", "--trajectory", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("fivebar simulate: error: ") and "\n" not in err
    assert message in err, err
    assert not out.exists()  # nothing half-written


def test_torque_limit_names_the_tick(tmp_path):
    path = _write(tmp_path / "fast.csv", ("t", "x", "y"),
                  [(0, 0.02, 0.33), (0.1, 0.13, 0.37)], "# law: min_jerk\n")
    with pytest.raises(tc.TrajectoryFileError, match=r"t = 0.002 s \(tick 2\): joint 5 needs "
                                                      r"-1.891 N m, beyond the torque limit 1.7"):
        tc.load_trajectory(path, P, 1000.0)


def test_speed_limit_names_the_tick(tmp_path):
    path = _write(tmp_path / "fast.csv", ("t", "x", "y"),
                  [(0, 0.04, 0.33), (0.5, 0.12, 0.37)], "# law: trapezoidal\n")
    with pytest.raises(tc.TrajectoryFileError, match=r"t = [0-9.]+ s \(tick \d+\): joint \d "
                                                      r"speed [0-9.]+ rad/s exceeds the limit 1"):
        tc.load_trajectory(path, P.replace(actuators=P.actuators.replace(
            torque_limit=P.actuators.torque_limit * 100)), 1000.0, max_velocity=(1.0, 1.0))


def test_task_space_file_tuned_exported_and_played_by_the_runtime(tmp_path, release_runtime):
    from fivebar_jax.export import runner

    # a recorded-looking task-space path at 100 Hz: a figure eight, from and to rest
    t = np.arange(0, 301) / 100.0
    s = np.asarray(tr._min_jerk(t / 3.0)[0])
    xy = np.column_stack([0.0775 + 0.04 * np.sin(2 * np.pi * s),
                          0.35 + 0.025 * np.sin(4 * np.pi * s)])
    path = _write(tmp_path / "eight.csv", ("t", "x", "y"), np.column_stack([t, xy]))
    hold = _write(tmp_path / "pick.csv", ("t", "x", "y"),
                  [(0, 0.06, 0.33), (1.0, 0.10, 0.37), (1.5, 0.10, 0.37)],
                  "# law: min_jerk\n")
    gains = tmp_path / "gains.json"
    assert cli.main(["tune", "--params", "virtual", "--out", str(gains), "--trajectory",
                     str(path), "--holdout-trajectory", str(hold), "--steps", "2",
                     "--encoder-phases", "1"]) == 0
    doc = json.loads(gains.read_text())
    assert doc["trajectories"]["kind"] == "files"
    assert doc["trajectories"]["files"][0]["sha256"] == tc.read_trajectory_file(path).sha256
    assert doc["evaluation"]["references"] == ["eight.csv", "pick.csv (held out)"]
    out = tmp_path / "export" / "gains.toml"
    assert cli.main(["export", "--gains", str(gains), "--out", str(out), "--trajectory",
                     str(path)]) == 0  # params: the ones the gains record ('virtual')
    ref_path = tmp_path / "export" / "gains_reference.csv"
    ref = runner.read_csv(ref_path)
    traj, _ = tc.load_trajectory(path, P, 1000.0)
    np.testing.assert_allclose(ref["theta2_ref"], np.asarray(traj.theta)[:, 0], atol=1e-12)
    assert len(ref["t"]) == 3001

    build, _ = release_runtime
    res = runner.run_simulated(out, 3.001, build, out_dir=tmp_path / "run",
                               extra_args=["--reference", str(ref_path)], fast=True,
                               realtime=False)
    assert res["fault"] == "none" and res["ticks_run"] == 3001
    log = runner.read_csv(res["log"])
    np.testing.assert_allclose(log["theta2_ref"], ref["theta2_ref"], rtol=0, atol=1e-15)
    true = runner.read_csv(res["truth"])
    err = np.abs(np.column_stack([log["theta2_ref"] - true["theta2"],
                                  log["theta5_ref"] - true["theta5"]]))
    assert err.max() < 2e-3  # the plant follows the file (tuned gains, quantised encoder)


def _pick(tmp_path):
    return _write(tmp_path / "pick.csv", ("t", "x", "y"),
                  [(0, 0.06, 0.33), (0.6, 0.10, 0.37), (1.0, 0.10, 0.37)],
                  "# law: trapezoidal\n")


def test_montecarlo_runs_the_file(tmp_path):
    from fivebar_jax.control.ctc import ControllerConfig, Gains

    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({**Gains.paper_hardware().to_dict(),
                                 "controller": ControllerConfig().to_dict()}))
    path = _pick(tmp_path)
    out = tmp_path / "mc"
    assert cli.main(["montecarlo", "--params", "virtual", "--gains", str(gains), "--n", "8",
                     "--traces", "4", "--trajectory", str(path), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["ticks"] == 1001  # the file's 1 s at 1 kHz, both ends
    assert summary["trajectory"]["sha256"] == tc.read_trajectory_file(path).sha256


def test_sweep_tunes_on_and_evaluates_the_file(tmp_path):
    path = _pick(tmp_path)
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--params", "virtual", "--out", str(out), "--trajectory",
                     str(path), "--effort-weights", "0.1", "--steps", "1", "--periods", "4",
                     "--eval-duration", "2"]) == 0
    import csv

    with open(out / "sweep.csv") as f:
        mine = list(csv.DictReader(f))
    on_file = [r for r in mine if r["trajectory"] == "pick.csv"]
    assert len(on_file) == 2  # paper-hardware and the one tuned set
    assert all(float(r["rms_error_rad"]) > 0 for r in on_file)


def test_export_defaults_to_the_training_trajectory(tmp_path, capsys):
    from fivebar_jax.control.ctc import ControllerConfig, Gains
    from fivebar_jax.export import runner
    from fivebar_jax.io import gains_json

    path = _pick(tmp_path)
    doc = {**Gains.paper_hardware().to_dict(), "controller": ControllerConfig().to_dict(),
           "trajectories": {"kind": "files",
                            "files": [tc.read_trajectory_file(path).describe()]},
           "source": gains_json.params_source_record("virtual", P, None)}
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps(doc))
    out = tmp_path / "a" / "robot.toml"
    assert cli.main(["export", "--gains", str(gains), "--out", str(out)]) == 0
    assert "(the gains' training trajectory)" in capsys.readouterr().out
    ref = runner.read_csv(tmp_path / "a" / "robot_reference.csv")
    assert len(ref["t"]) == 1001
    path.write_text(path.read_text().replace("0.37", "0.36"))  # edited after tuning
    out = tmp_path / "b" / "robot.toml"
    assert cli.main(["export", "--gains", str(gains), "--out", str(out)]) == 2
    assert "changed since tuning" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()
