"""`fivebar simulate`, `fivebar pipeline` and the paper reproduction, end to end."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.io.params_json import params_to_dict
from fivebar_jax.model.params import FiveBarParams

ROOT = Path(__file__).resolve().parents[1]


def test_simulate_writes_log_plots_and_summary(tmp_path):
    out = tmp_path / "sim"
    assert cli.main(["simulate", "--out", str(out), "--duration", "1.0", "--quantize",
                     "--plant-params", "virtual", "--kp", "100", "100", "--kv", "500",
                     "500", "--ki", "10", "10"]) == 0
    header = [line for line in (out / "log.csv").read_text().splitlines()
              if not line.startswith("#")][0].split(",")
    for col in ("t", "theta2", "theta5", "tau2", "tau5", "theta2_ref", "alpha5_ref"):
        assert col in header
    data = np.loadtxt(out / "log.csv", delimiter=",", skiprows=1, comments="#")
    assert data.shape == (1000, len(header))
    np.testing.assert_allclose(np.diff(data[:, 0]), 1e-3, atol=1e-12)
    meta = json.loads((out / "log.json").read_text())
    assert meta["rate_hz"] == 1000.0 and meta["gains"]["kv"] == [500.0, 500.0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["max_abs_torque_Nm"][0] > 0
    for name in ("path", "joint_errors", "velocity_errors", "torques"):
        assert (out / f"{name}.png").stat().st_size > 1000


@pytest.mark.parametrize("argv, message", [
    (["--center", "0.9", "0.9"], "unreachable point"),
    (["--kp", "nan", "20"], "gains.kp: contains NaN"),
    (["--kv", "-1", "10"], "gains.kv: must be > 0"),
    (["--duration", "0"], "--duration must be > 0"),
    (["--plant-params", "BADFILE"], "no such file"),
    (["--gains", "SCALARGAINS"], "kp: expected a list of 2 numbers, got 100.0"),
])
def test_simulate_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "sim"
    scalar_gains = tmp_path / "scalar.json"  # the gains JSON holds 2 values per gain
    scalar_gains.write_text('{"kp": 100.0, "kv": [500.0, 500.0], "ki": [10.0, 10.0]}')
    argv = [a.replace("BADFILE", str(tmp_path / "nope.json"))
            .replace("SCALARGAINS", str(scalar_gains)) for a in argv]
    assert cli.main(["simulate", "--out", str(out), "--duration", "0.2"] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.startswith("fivebar simulate: error:")
    assert len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("content, message", [
    ("{not json", "malformed JSON"),
    (None, "params.mass: must be >= 0"),
])
def test_simulate_refuses_bad_params_files(tmp_path, capsys, content, message):
    path = tmp_path / "p.json"
    if content is None:
        d = params_to_dict(FiveBarParams.paper())
        d["mass"][1] = -0.2
        content = json.dumps(d)
    path.write_text(content)
    assert cli.main(["simulate", "--out", str(tmp_path / "o"), "--plant-params",
                     str(path)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_console_script_help():
    res = subprocess.run([sys.executable, "-m", "fivebar_jax.cli.main", "--help"],
                         capture_output=True, text=True, check=True)
    assert "simulate" in res.stdout and "pipeline" in res.stdout


def test_paper_reproduction(tmp_path):
    sys.path.insert(0, str(ROOT / "experiments"))
    import paper_reproduction

    res = paper_reproduction.reproduce(str(tmp_path))
    table = res["table"]
    assert abs(table["max_abs_torque_Nm"]["ours"] - 0.4) <= 0.15 * 0.4
    # "of the same order" as the paper's 0.014 rad under the stated start condition
    assert 0.5 < table["max_joint_error_rad"]["ratio"] < 2.0
    # after the start transient the velocity error is that of the paper's Fig. 9
    assert max(res["per_joint"]["max_velocity_error_after_1s_rad_s"]) < 0.016
    # joint 2 pushes up (positive torque), joint 5 down (negative), as in the paper's Fig. 10
    lo, hi = res["per_joint"]["torque_range_Nm"]
    assert hi[0] > 0.3 and lo[1] < -0.3
    for f in res["figures"]:
        assert Path(f).stat().st_size > 1000
    assert (tmp_path / "paper_reproduction.json").exists()


def test_progress_bars_and_summaries_do_not_import_matplotlib(tmp_path):
    code = ("import sys\n"
            "from fivebar_jax.studies import montecarlo, tuning\n"
            "from fivebar_jax.progress import progress\n"
            "from fivebar_jax.io.summary_json import write_summary\n"
            f"write_summary({str(tmp_path / 's.json')!r}, {{'a': 1}})\n"
            "list(progress(range(3), disable=True))\n"
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported'\n"
            "from fivebar_jax.plots.figure import plt\n"
            "assert plt.get_backend().lower() == 'agg'\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert json.loads((tmp_path / "s.json").read_text()) == {"a": 1}
