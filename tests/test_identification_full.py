"""The full check: 4 generated runs x 8 s at 1 kHz (mismatched CTC, quantised encoder, torque
noise 0.005 N m) + 1 held-out run; LMI recovers the reflected inertias, viscous and Coulomb
coefficients within 5 % and predicts the held-out torque within 1 %. Also the CLI end to end
(params.json that load_params reads, report, plots)."""

import json

import numpy as np
import pytest

from fivebar_jax import load_params
from fivebar_jax.cli import main as cli
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import regressor as reg


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("gen")
    return gen.generate_logs(d, n_runs=5, duration=8.0, seed=1)


def test_generated_logs_lmi(tmp_path, capsys, logs):
    out = tmp_path / "params.json"
    code = cli.main(["identify", *logs[:4], "--holdout", logs[4], "--out", str(out),
                     "--prior", str(_prior_file(tmp_path))])
    assert code == 0, capsys.readouterr().err
    params = load_params(out)
    report = json.load(open(tmp_path / "params.report.json"))
    assert report["consistency_violations"]["lmi"] == []
    base = reg.base_parameters(gen.cad_prior())
    true_base = np.asarray(base.from_standard(reg.vector_from_params(gen.hidden_robot())))
    got = np.asarray(base.from_standard(reg.vector_from_params(params)))
    names = list(base.names)
    for key in ("ia2", "ia5", "fv2", "fv5", "fc2", "fc5"):
        i = next(k for k, n in enumerate(names) if n.startswith(key))
        assert abs(got[i] / true_base[i] - 1) < 0.05, (names[i], got[i], true_base[i])
    held = report["holdout_error"]["lmi"]
    assert held["idim"][0]["all"] < 0.01
    assert held["closed_loop"][0]["filtered"] < 0.01
    for png in ("torque", "residuals", "parameters"):
        assert (tmp_path / "params_plots" / f"{png}.png").read_bytes()[:4] == b"\x89PNG"
    assert "held-out torque error" in capsys.readouterr().out


def _prior_file(tmp_path):
    from fivebar_jax import save_params

    path = tmp_path / "prior.json"
    save_params(gen.cad_prior(), path)
    return path
