"""Smoke test of ``fivebar pipeline --quick``: every stage runs, in order, on small settings,
and hands the next stage what it needs (the numbers at these settings mean little)."""

import json

import pytest

from fivebar_jax.cli import main as cli


@pytest.mark.slow
def test_fivebar_pipeline_quick_runs_every_stage(tmp_path):
    out = tmp_path / "pipeline"
    assert cli.main(["pipeline", "--quick", "--out", str(out)]) == 0
    summary = json.loads((out / "pipeline.json").read_text())
    assert list(summary["seconds"]) == ["logs", "identify", "tune", "montecarlo", "export",
                                        "runtime"]
    assert len(summary["logs"]) == 3  # 2 fitted + 1 held out
    assert summary["identify"]["holdout_error"] is not None
    assert (out / "identify" / "params.json").stat().st_size > 0
    assert all(k > 0 for k in summary["gains"]["kp"])
    assert summary["montecarlo"]["n"] == 8 and summary["montecarlo"]["n_failed"] == 0
    assert (out / "export" / "gains.toml").read_text().startswith("schema")
    assert summary["runtime"]["fault"] == "none" and summary["runtime"]["ticks_run"] == 500
    assert max(summary["runtime"]["tracking"]["max_error_rad"]) < 1e-3
