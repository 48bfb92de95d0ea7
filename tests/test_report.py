"""`fivebar report RUN_DIR` (fivebar_jax.plots.report, plots.animation): one self-contained
HTML file that references nothing outside itself, embeds every figure and the animation,
carries the stage numbers, the files' SHA-256 and the warnings; the animation's robot is the
model's (link lengths hold in every frame)."""

import base64
import hashlib
import html.parser
import io
import json

import numpy as np
import pytest
from PIL import Image

from fivebar_jax.cli import main as cli
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.plots import animation


class _Refs(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.imgs = [], []

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href", "data", "poster", "action"):
                self.refs.append(v)
        if tag == "img":
            self.imgs.append(dict(attrs)["src"])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    assert cli.main(["simulate", "--out", str(d / "simulate"), "--duration", "1.0",
                     "--plant-params", "virtual"]) == 0
    # a runtime statistics file that calls for a warning
    (d / "runtime").mkdir()
    (d / "runtime" / "run.csv").write_text("t,theta2,theta5\n")
    (d / "runtime" / "run.json").write_text(json.dumps(
        {"fault": "overspeed", "fault_tick": 12,
         "tracking": {"rms_error_encoder_reading_rad": [1e-4, 2e-4]}, "loop": {"overruns": 0}}))
    return d


def test_report_is_self_contained_and_embeds_everything(run_dir):
    assert cli.main(["report", str(run_dir)]) == 0
    text = (run_dir / "report.html").read_text()
    parser = _Refs()
    parser.feed(text)
    assert parser.refs and all(r.startswith("data:") for r in parser.refs), parser.refs
    assert "http://" not in text and "https://" not in text and "url(" not in text
    pngs = sorted(run_dir.rglob("*.png"))
    assert len(pngs) >= 4
    embedded = [base64.b64decode(s.split(",", 1)[1]) for s in parser.imgs
                if s.startswith("data:image/png;base64,")]
    assert sorted(embedded) == sorted(p.read_bytes() for p in pngs)
    gif = [s for s in parser.imgs if s.startswith("data:image/gif;base64,")]
    assert len(gif) == 1
    im = Image.open(io.BytesIO(base64.b64decode(gif[0].split(",", 1)[1])))
    assert im.n_frames > 10
    assert (run_dir / "report_animation.gif").read_bytes() == base64.b64decode(
        gif[0].split(",", 1)[1])
    # the numbers of the stage summaries, the hashes, the warnings
    summary = json.loads((run_dir / "simulate" / "summary.json").read_text())
    assert f"{summary['max_path_error_m']:.5g}" in text
    log_sha = hashlib.sha256((run_dir / "simulate" / "log.csv").read_bytes()).hexdigest()
    assert log_sha in text
    assert "the runtime entered its safe state (overspeed at tick 12)" in text


def test_report_of_a_missing_folder_is_one_line(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fivebar report: error: ") and "not a folder" in err
    assert "\n" not in err


def test_report_leaves_out_fifos_without_blocking(tmp_path):
    import os
    import signal

    def on_alarm(signum, frame):
        raise TimeoutError("blocked on a FIFO")

    d = tmp_path / "run"
    d.mkdir()
    (d / "montecarlo.json").write_text(json.dumps({"n": 4}))
    for name in ("notes.json", "log.csv", "log.json"):  # a summary, a log and its sidecar
        os.mkfifo(d / name)
    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(20)
    try:
        assert cli.main(["report", str(d)]) == 0
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    text = (d / "report.html").read_text()
    assert "notes.json: not a regular file, left out" in text
    assert "log.csv: not a regular file, left out" in text


def test_animation_draws_the_model():
    p = FiveBarParams.virtual_robot()
    from fivebar_jax.model import kinematics as kin

    th = np.asarray(kin.inverse_kinematics(p, np.array([[0.05, 0.33], [0.12, 0.38]])))
    f = animation.robot_frames(p, th)
    lengths = np.asarray(p.lengths)
    np.testing.assert_allclose(np.linalg.norm(f["C"] - f["B"], axis=1), lengths[1])
    np.testing.assert_allclose(np.linalg.norm(f["P"] - f["C"], axis=1), lengths[2])
    np.testing.assert_allclose(np.linalg.norm(f["P"] - f["D"], axis=1), lengths[3])
    np.testing.assert_allclose(np.linalg.norm(f["D"] - f["A"], axis=1), lengths[4])
    np.testing.assert_allclose(f["P"], [[0.05, 0.33], [0.12, 0.38]], atol=1e-12)


def test_animation_refuses_other_formats(tmp_path):
    p = FiveBarParams.paper()
    with pytest.raises(ValueError, match="must be a .gif or .mp4"):
        animation.animate_robot(tmp_path / "a.avi", p, np.arange(3) * 0.1,
                                np.tile([[1.0, 2.3]], (3, 1)))
    assert not list(tmp_path.iterdir())


def test_report_shows_the_monte_carlo_probability_of_meeting_the_spec(tmp_path):
    """A Monte Carlo summary with a ``spec`` (written by ``requirements.evaluate``, what
    ``fivebar montecarlo --spec`` writes) heads its section with P(spec) and its interval;
    the numbers checked against a count of the samples and the Clopper-Pearson interval from
    beta quantiles. A summary without ``spec`` gets no such line."""
    from scipy import stats

    from fivebar_jax.plots import report
    from fivebar_jax.studies import requirements

    rng = np.random.default_rng(1)
    n = 200
    samples = {"rms_error": rng.uniform(0.0, 3e-3, n), "max_error": rng.uniform(0.0, 6e-3, n),
               "peak_torque": rng.uniform(0.0, 2.0, n), "failed": rng.uniform(size=n) < 0.05}
    spec = requirements.parse_spec("rms=0.002,max=0.005")
    result, _ = requirements.evaluate(samples, spec)
    (tmp_path / "montecarlo").mkdir()
    (tmp_path / "montecarlo" / "summary.json").write_text(json.dumps(
        {"statistics": {"n": n}, "spec": result}))
    (tmp_path / "simulate").mkdir()
    (tmp_path / "simulate" / "summary.json").write_text(json.dumps({"rms_error": 1e-4}))

    k = int(np.sum(~samples["failed"] & (samples["rms_error"] <= 2e-3)
                   & (samples["max_error"] <= 5e-3)))
    lo, hi = stats.beta.ppf(0.025, k, n - k + 1), stats.beta.ppf(0.975, k + 1, n - k)
    run = report.collect_run(tmp_path)
    sections = {s["file"].split("/")[0]: s for s in run["sections"]}
    assert sections["simulate"]["headline"] is None
    line = sections["montecarlo"]["headline"]
    assert line == (f"P(meeting the spec: rms <= 0.002 rad, max <= 0.005 rad) = "
                    f"{100 * k / n:.2f} % ({k} of {n} rollouts); 95 % interval "
                    f"{100 * lo:.2f} to {100 * hi:.2f} % (clopper-pearson)")
    text = report.render_html(run)
    assert f'<p class="headline">{line.replace("<", "&lt;").replace(">", "&gt;")}</p>' in text
    # a spec without the keys the sentence needs: no line, no crash
    assert report.spec_headline({"spec": {"p": 0.5}}) is None
