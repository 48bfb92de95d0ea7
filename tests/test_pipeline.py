"""Smoke test of ``fivebar pipeline --quick``: every stage runs, in order, on small settings,
and hands the next stage what it needs (the numbers at these settings mean little)."""

import json
import os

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
    assert max(summary["runtime"]["tracking"]["max_error_encoder_reading_rad"]) < 1e-3
    # every stage ran in the pipeline's temporary folder, its own inside that one: the files
    # name the final paths (which exist), and no temporary folder is left
    assert summary["stages"]["identify"] == str(out / "identify")
    assert all(os.path.exists(p) for p in summary["logs"])
    runtime = json.loads((out / "runtime" / "run.json").read_text())
    assert runtime["gains_file"] == str(out / "export" / "gains.toml")
    for folder, dirs, names in os.walk(tmp_path):
        dirs[:] = [d for d in dirs if d != "rt-build"]  # CMake's tree records where it ran
        assert not [d for d in dirs if ".tmp-" in d or ".old-" in d], folder
        for name in names:
            if name.endswith((".json", ".html", ".csv", ".toml", ".yaml", ".h")):
                with open(os.path.join(folder, name), "rb") as f:
                    assert b".tmp-" not in f.read(), os.path.join(folder, name)
