"""``fivebar montecarlo`` as one jax.distributed job of 2 and 4 local CPU processes (gloo
collectives, scripts/launch_montecarlo.py): the statistics of one process with as many
devices, bit for bit."""

import json
import math
import pathlib
import subprocess
import sys

import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.control import ctc as ctl

LAUNCHER = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "launch_montecarlo.py"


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
    # several chunks, the last one padded
    study = ["--params", "virtual", "--gains", str(gains), "--n", "10", "--duration", "0.1",
             "--chunk", "4", "--traces", "0", "--integrator", "euler", "--seed", "5",
             "--delay-probability", "0.5"]

    def launch(processes, cpu_devices):
        out = tmp_path / f"p{processes}x{cpu_devices}"
        proc = subprocess.run([sys.executable, str(LAUNCHER), "--processes", str(processes),
                               "--cpu-devices", str(cpu_devices), "--timeout", "900", "--",
                               *study, "--out", str(out)],
                              capture_output=True, text=True, timeout=1000)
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
