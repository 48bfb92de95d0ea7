"""``fivebar montecarlo`` and ``fivebar tune --samples`` as one jax.distributed job of 2 and 4
local CPU processes (gloo collectives, scripts/launch.py): Monte Carlo's statistics of one
process with as many devices, bit for bit; the tuner's gains and loss history those of one
process. Also the shares of the tuner's plants, and a job that stops when one process fails."""

import json
import math
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.control import ctc as ctl
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.studies import distributed
from fivebar_jax.studies import tuning as tu

LAUNCHER = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "launch.py"


def _launch(processes, command, cpu_devices=1):
    """``scripts/launch.py --processes N -- COMMAND...``, finished."""
    return subprocess.run([sys.executable, str(LAUNCHER), "--processes", str(processes),
                           "--cpu-devices", str(cpu_devices), "--timeout", "900", "--",
                           *command], capture_output=True, text=True, timeout=1000)


def _close(a, b, rel):
    """The same statistics tree, numbers within ``rel`` (0: identical)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], rel) for k in a)
    if isinstance(a, float) and isinstance(b, float):
        return a == b or math.isclose(a, b, rel_tol=rel, abs_tol=0.0)
    return a == b


@pytest.mark.slow
def test_montecarlo_over_2_and_4_processes_equals_one_process(tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({**ctl.Gains.paper_hardware().to_dict(),
                                 "controller": ctl.ControllerConfig().to_dict()}))
    # a random extra tick of delay takes the general rollout path; 10 rollouts in chunks of 4:
    # several chunks, the last one padded; rigid plants (--drive given), which compile faster
    # than the drive's
    study = ["--params", "virtual", "--gains", str(gains), "--n", "10", "--duration", "0.1",
             "--chunk", "4", "--traces", "0", "--integrator", "euler", "--seed", "5",
             "--delay-probability", "0.5", "--drive", "given"]

    def launch(processes, cpu_devices):
        out = tmp_path / f"p{processes}x{cpu_devices}"
        proc = _launch(processes, ["montecarlo", *study, "--out", str(out)], cpu_devices)
        assert proc.returncode == 0, proc.stderr[-3000:]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["settings"]["devices"] == processes * cpu_devices
        return summary["statistics"]

    # one process, this test process's 4 devices
    assert cli.main(["montecarlo", *study, "--out", str(tmp_path / "one")]) == 0
    one_x4 = json.loads((tmp_path / "one" / "summary.json").read_text())["statistics"]
    four_x1 = launch(4, 1)
    assert four_x1 == one_x4  # identical: the same rollouts per device
    two_x1, one_x2 = launch(2, 1), launch(1, 2)
    assert two_x1 == one_x2
    # across device counts a device's batch differs, and XLA's vectorised arithmetic with it,
    # by round-off (tests/test_montecarlo.py: the same on 1 and 4 devices to 1e-12)
    assert _close(two_x1, one_x4, 1e-12)
    assert one_x4["n"] == 10 and one_x4["n_failed"] == 0 and one_x4["rms_error"]["p50"] > 0


def test_shares_cover_the_items_in_order_with_the_last_padded():
    shares = [distributed.share(5, i, 3) for i in range(3)]
    assert [s.tolist() for s in shares] == [[0, 1], [2, 3], [4, 4]]
    assert distributed.share(2, 3, 4).tolist() == [1]  # more processes than items
    assert distributed.share(4, 0, 1).tolist() == [0, 1, 2, 3]


def test_the_shares_residual_rows_are_the_whole_problems_in_plant_order():
    """Each process's rows of a problem of 3 sampled plants over 2 processes (the second
    share padded with the last plant): one process's rows, in order, at one scale."""
    robot = FiveBarParams.virtual_robot()
    refs = tu.paper_circles(robot, (3.0,), 0.05, ramp=0.02)
    problem = tu.make_problem(robot, robot, refs, integrator="euler", n_samples=3, seed=2)
    gains = ctl.Gains.paper_hardware()
    rows = jax.jit(lambda p: tu.signal_residuals(gains, p)[0])
    whole = np.asarray(rows(problem))
    parts = [np.asarray(rows(tu.local_problem(problem, i, 2))) for i in range(2)]
    per_plant = whole.size // 3
    assert parts[0].size == parts[1].size == 2 * per_plant
    np.testing.assert_allclose(np.concatenate(parts)[:whole.size], whole, rtol=1e-12,
                               atol=0.0)
    np.testing.assert_array_equal(parts[1][:per_plant], parts[1][per_plant:])  # the padding
    plant_rows = whole.reshape(3, per_plant)
    assert not np.allclose(plant_rows[1], plant_rows[2], rtol=1e-6)  # the plants differ


# 3 sampled plants (2 processes: shares of 2, the second padded; 4: shares of 1, the last two
# copies of the third), one short circle, no encoder phases or extra margin plants; rigid
# plants (--drive given), which trace and compile faster than the drive's (the spread does not
# depend on the plant)
TUNE = ["--params", "virtual", "--samples", "3", "--seed", "1", "--periods", "3",
        "--duration", "0.3", "--ramp", "0.2", "--eval-duration", "0.3", "--encoder-phases",
        "1", "--margin-samples", "0", "--integrator", "euler", "--drive", "given"]


def _tuned(tmp_path, name, processes, options):
    """The summary.json of ``fivebar tune`` on one process (in this one) or on several."""
    out = tmp_path / name / "gains.json"
    command = ["tune", *TUNE, *options, "--out", str(out)]
    if processes == 1:
        assert cli.main(command) == 0
    else:
        proc = _launch(processes, command)
        assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((tmp_path / name / "gains_tune" / "summary.json").read_text())


def _same_tuning(a, b, rel):
    """The same gains, loss history and evaluation counts, numbers within ``rel``."""
    for k in ("kp", "kv", "ki"):
        np.testing.assert_allclose(b["gains"][k], a["gains"][k], rtol=rel, atol=0.0)
    np.testing.assert_allclose(b["loss_history"], a["loss_history"], rtol=rel, atol=0.0)
    for k in ("gradient_evaluations", "forward_evaluations", "n_plants", "constraints_met"):
        assert b[k] == a[k], k


def _moved(summary):
    """The tuner returned other gains than it started from (not only by round-off)."""
    assert not all(np.allclose(summary["gains"][k], summary["initial_gains"][k], rtol=1e-3)
                   for k in ("kp", "kv", "ki"))


# the shares' rollouts are batches of another size than the whole problem's, which may change
# XLA's vectorised arithmetic by round-off (docs/performance.md: identical on the 2-core VM)
REL = 1e-9


@pytest.mark.slow
def test_tune_gauss_newton_over_2_and_4_processes_equals_one_process(tmp_path):
    """Gauss-Newton: each process's residual rows and Jacobian rows gathered in plant order."""
    # margins the first Jacobian's step keeps, so the tuner moves the gains in 2 Jacobians
    options = ["--steps", "2", "--min-gain-margin", "1.2", "--min-phase-margin", "20"]
    one = _tuned(tmp_path, "one", 1, options)
    assert one["n_plants"] == 3 and len(one["loss_history"]) > 3
    assert one["constraints_met"] and one["loss"] < 0.1 * one["initial_loss"]
    _moved(one)
    _same_tuning(one, _tuned(tmp_path, "two", 2, options), REL)
    _same_tuning(one, _tuned(tmp_path, "four", 4, options), REL)
    written = json.loads((tmp_path / "four" / "gains.json").read_text())  # by process 0
    np.testing.assert_allclose(written["kp"], one["gains"]["kp"], rtol=REL, atol=0.0)


@pytest.mark.slow
def test_tune_adam_cvar_over_2_processes_equals_one_process(tmp_path):
    """Adam on the CVaR of the plants' costs: each process's plant costs and gradients
    gathered, the risk and its gradient taken over all of them."""
    options = ["--steps", "3", "--optimizer", "adam", "--risk", "cvar", "--cvar-alpha", "0.5"]
    one = _tuned(tmp_path, "one", 1, options)
    assert one["risk"] == "cvar" and one["loss"] < one["initial_loss"]
    _moved(one)
    _same_tuning(one, _tuned(tmp_path, "two", 2, options), REL)


def test_a_process_that_fails_stops_the_job(tmp_path):
    """Process 0 refuses an output that exists: the launcher ends the job with its exit
    status (process 1 would otherwise wait for it in a collective), the file untouched."""
    out = tmp_path / "gains.json"
    out.write_text("{}")
    proc = _launch(2, ["tune", *TUNE, "--steps", "1", "--out", str(out)])
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "fivebar tune: error:" in proc.stderr and "exists" in proc.stderr
    assert out.read_text() == "{}"


def test_the_launcher_refuses_a_command_that_does_not_spread():
    proc = subprocess.run([sys.executable, str(LAUNCHER), "--processes", "2", "--",
                           "identify", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "montecarlo, tune" in proc.stderr


@pytest.mark.slow
def test_ctrl_c_to_the_launcher_rolls_every_process_back(tmp_path):
    """SIGINT to the launcher of a local job (as Ctrl-C in its terminal: the processes run in
    sessions of their own) goes to each process once: the job exits 130 well within the
    launcher's grace period, with no output and no temporary folder left."""
    import os
    import re
    import signal
    import time

    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({**ctl.Gains.paper_hardware().to_dict(),
                                 "controller": ctl.ControllerConfig().to_dict()}))
    out = tmp_path / "mc"
    cmd = [sys.executable, str(LAUNCHER), "--processes", "2", "--timeout", "600", "--",
           "montecarlo", "--params", "virtual", "--gains", str(gains), "--n", "200000",
           "--duration", "5", "--traces", "0", "--integrator", "euler", "--drive", "given",
           "--chunk", "1024", "--out", str(out)]
    env = dict(os.environ, FIVEBAR_PROGRESS="1")  # the bar says when the rollouts run
    # a process takes the signal between chunks (not inside XLA's run of one): chunks of a
    # few seconds, so the rollback comes well within the launcher's grace period
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    seen, deadline = "", time.monotonic() + 300
    while not re.search(r"[0-9.]+rollout/s", seen):  # a chunk done: compiled, under way
        ch = proc.stderr.read(1)
        assert ch and time.monotonic() < deadline, seen[-3000:]
        seen += ch
    assert any(".tmp-" in n for n in os.listdir(tmp_path))  # process 0's staged outputs
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    err = seen + err
    assert proc.returncode == 130, err[-3000:]
    assert time.monotonic() - t0 < 25, "the processes were killed, not rolled back"
    assert "fivebar montecarlo: interrupted" in err
    assert sorted(os.listdir(tmp_path)) == ["gains.json"]
