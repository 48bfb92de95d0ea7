"""Monte Carlo from the identification and the probability of meeting a specification.

The law: a draw's standard parameters reproduce the drawn base parameters exactly, and the
drawn base parameters have the covariance given. P(spec) against a closed form: a quantity
exactly linear in the drawn parameters (a joint torque of the inverse dynamics at a fixed
state, tau = Y pi) is Gaussian, so P(tau <= bound) = Phi((bound - mu) / sigma); the Monte
Carlo interval holds it, its width shrinks as 1 / sqrt(N), and a wrong law is caught. The
kinematic tolerances: drawn in range, the encoder offset moves the loop's true angle. The
worst cases are the same plants re-run. The CLI: identify -> montecarlo
--from-identification --spec.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from fivebar_jax.cli import main as cli
from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import trajectories as tr
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import regressor as reg
from fivebar_jax.model.dynamics import inverse_dynamics
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.model.standard_vector import params_from_vector, vector_from_params
from fivebar_jax.studies import identified as idl
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.studies import requirements as rq

TUNED = ctl.Gains(kp=jnp.full(2, 2500.0), kv=jnp.full(2, 100.0), ki=jnp.full(2, 1e4))
STATE = (jnp.array([0.9, 2.3]), jnp.array([1.5, -0.8]), jnp.array([12.0, -6.0]))


@pytest.fixture(scope="module")
def law_parts():
    """(readable pi, B, covariance): the hidden robot's standard vector, the base matrix of
    the CAD prior, and a correlated covariance of 1-2.5 % of each base value (of 1e-4 where
    the value is 0)."""
    robot = gen.hidden_robot()
    base = reg.base_parameters(gen.cad_prior())
    pi = np.asarray(vector_from_params(robot))
    b = base.matrix
    rng = np.random.default_rng(7)
    sd = np.maximum(np.abs(b @ pi), 1e-4) * rng.uniform(0.01, 0.025, b.shape[0])
    a = rng.normal(size=(b.shape[0], b.shape[0]))
    corr = np.corrcoef(a @ a.T + 3 * np.eye(b.shape[0]))
    return pi, b, sd[:, None] * corr * sd[None, :]


def test_spec_parser_one_wording():
    assert rq.parse_spec("rms=0.002, max=0.005,torque=1.5") == rq.Spec(0.002, 0.005, 1.5)
    assert rq.parse_spec("torque=1").bounds() == {"torque": 1.0}
    for bad in ("", "rms", "rms=", "foo=1", "rms=1,rms=2", "rms=x", "rms=-1", "max=0",
                "rms=nan", "torque=inf", "rms=1,"):
        with pytest.raises(ValueError) as exc:
            rq.parse_spec(bad)
        msg = str(exc.value)
        assert msg.startswith("--spec: ") and rq.EXAMPLE in msg and "\n" not in msg, bad


def test_margins_and_clopper_pearson():
    samples = {"rms_error": np.array([1.0, 3.0, 1.0, 1.0]),
               "max_error": np.array([2.0, 2.0, 5.0, 2.0]),
               "peak_torque": np.zeros(4), "failed": np.array([False, False, False, True])}
    spec = rq.Spec(rms=2.0, max=4.0)
    m = rq.margins(samples, spec)
    np.testing.assert_allclose(m[:3], [0.5, -0.5, -0.25])
    assert m[3] == -np.inf
    result, _ = rq.evaluate(samples, spec)
    assert result["n_meeting"] == 1 and result["p"] == 0.25
    # Clopper-Pearson by its definition: the beta quantiles
    lo, hi = stats.beta.ppf(0.025, 1, 4), stats.beta.ppf(0.975, 2, 3)
    np.testing.assert_allclose(result["interval"], [lo, hi], rtol=1e-9)
    assert result["broken_rate"] == {"rms": 0.5, "max": 0.5}


def test_draws_reproduce_the_drawn_base_parameters(law_parts):
    pi, b, cov = law_parts
    law = idl.identified_law(pi, b, cov)
    assert idl.consistent_fraction(law) == 1.0
    np.testing.assert_allclose(law.base_mean, b @ pi)
    factor = idl.covariance_factor(cov)
    z = np.random.default_rng(0).standard_normal((5, law.n_base))
    drawn = np.asarray(law.vector(z))
    # B pi(z) = b_hat + L z: exactly the drawn base parameters
    np.testing.assert_allclose(drawn @ b.T, b @ pi + z @ factor.T, rtol=1e-10, atol=1e-15)
    # through the plant params and back: the same standard vector (payload 0: none added)
    template = FiveBarParams.virtual_robot()
    unc = mc.Uncertainty.none()
    keys = jax.random.split(jax.random.PRNGKey(1), 3000)
    plants = jax.vmap(lambda k: mc.sample_plant_params(k, template, unc, law))(keys)
    back = np.asarray(jax.vmap(vector_from_params)(plants))
    again = np.asarray(vector_from_params(params_from_vector(back[17], template)))
    np.testing.assert_allclose(again, back[17], rtol=1e-12, atol=1e-16)
    # the drawn base parameters have the covariance asked for
    got = np.cov((back @ b.T).T)
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(np.diag(got) / sd**2, 1.0, atol=0.12)
    np.testing.assert_allclose(got / np.outer(sd, sd), cov / np.outer(sd, sd), atol=0.08)
    np.testing.assert_allclose((back @ b.T).mean(0), b @ pi, atol=0.1 * sd.max())


def test_inflated_covariance_keeps_correlations():
    cov = np.array([[4.0, 1.0], [1.0, 1.0]])
    out = idl.inflated_covariance(cov, [1.0, 3.0])  # raise the second sd from 1 to 3
    np.testing.assert_allclose(np.sqrt(np.diag(out)), [2.0, 3.0])
    np.testing.assert_allclose(out[0, 1] / 6.0, cov[0, 1] / 2.0)


def _linear_torque(setup, key):
    """A 'rollout' whose metric is joint 2's inverse-dynamics torque of the drawn plant at
    STATE: exactly linear in the drawn standard vector."""
    params = mc.sampled_plant(setup, key).params
    tau = inverse_dynamics(params, *STATE)[0]
    zero = jnp.zeros_like(tau)
    return {"rms_error": zero, "max_error": zero, "peak_torque": tau,
            "failed": jnp.zeros((), bool)}


@pytest.mark.slow
def test_p_spec_matches_the_closed_form_of_a_linear_gaussian_case(law_parts):
    pi, b, cov = law_parts
    template = FiveBarParams.virtual_robot()
    law = idl.identified_law(pi, b, cov)
    # closed form: tau = y . pi, pi ~ N(mean, G G^T) (every draw is consistent: no rejection)
    y = np.asarray(jax.jacfwd(lambda p: inverse_dynamics(params_from_vector(p, template),
                                                         *STATE)[0])(jnp.asarray(pi)))
    mu = float(y @ law.mean)
    sigma = float(np.linalg.norm(y @ np.asarray(law.factor)))
    bound = mu + 0.5 * sigma
    exact = stats.norm.cdf(0.5)
    spec = rq.Spec(torque=bound)

    def study(the_law, n):
        setup = mc.MonteCarloSetup(nominal=template, model=template, gains=TUNED,
                                   reference=(jnp.zeros((2, 2)),) * 3,
                                   config=ctl.ControllerConfig(),
                                   uncertainty=mc.Uncertainty.none(), law=the_law)
        samples = mc.map_rollouts(setup, n, seed=4, chunk_size=1024, fn=_linear_torque)
        return rq.evaluate(samples, spec)[0]

    small, large = study(law, 400), study(law, 6400)
    for r in (small, large):
        lo, hi = r["interval"]
        assert lo < exact < hi, (r, exact)
    ratio = np.diff(small["interval"])[0] / np.diff(large["interval"])[0]
    assert 3.5 < ratio < 4.5  # width ~ 1 / sqrt(N): 16x the rollouts, a quarter of the width
    # a law with twice the spread (the covariance four times) is told apart
    wide = idl.identified_law(pi, b, 4 * cov)
    assert idl.consistent_fraction(wide) == 1.0
    r = study(wide, 6400)
    assert not r["interval"][0] < exact < r["interval"][1]
    assert r["p"] == pytest.approx(stats.norm.cdf(0.25), abs=0.02)


def test_kinematic_tolerances_are_drawn_in_range_and_the_offset_is_measured():
    robot = FiveBarParams.virtual_robot()
    unc = mc.Uncertainty.none().with_kinematic_tolerances()
    assert (unc.link_length, unc.base_distance, unc.encoder_offset) == (1e-4, 2e-4, 5e-4)
    keys = jax.random.split(jax.random.PRNGKey(2), 500)
    s = jax.vmap(lambda k: mc.sample_plant_params(k, robot, unc))(keys)
    dev = np.asarray(s.lengths) - np.asarray(robot.lengths)
    half = np.array([2e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    assert np.all(np.abs(dev) <= half) and np.all(np.abs(dev).max(0) > 0.9 * half)
    with pytest.raises(ValueError, match="encoder_offset"):
        mc.Uncertainty(encoder_offset=0.5)
    with pytest.raises(ValueError, match="link_length"):
        mc.Uncertainty.from_dict({"link_length": [1e-4]})


def test_encoder_offset_acts_on_the_measurement_in_the_loop():
    """Holding still with the integral action, the loop drives the encoder's reading to the
    reference: the true link angle ends off by the drawn offset (error = offset)."""
    robot = FiveBarParams.virtual_robot()
    theta = jnp.tile(jnp.array([0.9, 2.3]), (800, 1))
    ref = (theta, jnp.zeros_like(theta), jnp.zeros_like(theta))
    setup = mc.MonteCarloSetup(nominal=robot, model=robot, gains=TUNED, reference=ref,
                               config=ctl.ControllerConfig(),
                               uncertainty=dataclasses.replace(mc.Uncertainty.none(),
                                                               encoder_offset=0.01),
                               integrator="euler")
    assert mc.fused_applies(setup)
    out = jax.jit(mc.recorded_rollout)(setup, jax.random.PRNGKey(3))
    offset = np.asarray(out["encoder_offset"])
    assert np.all(np.abs(offset) > 1e-4) and np.all(np.abs(offset) <= 0.01)
    np.testing.assert_allclose(out["error"][-1], offset, rtol=0.02)
    np.testing.assert_allclose(out["error"][0], 0.0, atol=1e-15)  # starts on the reference
    # the fused kernel (the study's path) reads the same offsets from the same keys
    fused = mc.map_rollouts(setup, 3, seed=2, chunk_size=3)
    general = mc.map_rollouts(setup, 3, seed=2, chunk_size=3, fn=mc.rollout_metrics)
    for name in ("rms_error", "max_error", "peak_torque"):
        np.testing.assert_allclose(fused[name], general[name], rtol=1e-9, err_msg=name)
    assert np.ptp(fused["rms_error"]) > 0


@pytest.mark.slow
def test_worst_cases_are_the_same_plants_re_run(law_parts):
    pi, b, cov = law_parts
    robot = gen.hidden_robot().replace(payload_mass=np.array(0.0))
    reference = tr.circle(robot, tr.ticks(0.2), period=3.0, ramp=0.1).reference
    unc = mc.Uncertainty.none().with_kinematic_tolerances()
    law = idl.identified_law(pi, b, cov)
    r = mc.run_montecarlo(robot, robot, TUNED, 12, seed=5, reference=reference,
                          uncertainty=unc, integrator="euler", n_traces=0,
                          show_progress=False, law=law, chunk_size=6,
                          spec=rq.Spec(rms=2e-4, max=1e-3), n_worst=3)
    samples, cases = r["samples"], r["worst_cases"]
    margin = rq.margins(samples, rq.Spec(rms=2e-4, max=1e-3))
    np.testing.assert_array_equal(cases["index"], np.argsort(margin)[:3])
    assert r["spec"]["n_meeting"] == int(np.sum(margin >= 0))
    for rank, i in enumerate(cases["index"]):
        err = cases["error"][rank]
        assert np.sqrt(np.mean(err**2)) == pytest.approx(samples["rms_error"][i], rel=1e-9)
        assert np.abs(err).max() == pytest.approx(samples["max_error"][i], rel=1e-9)
    assert np.ptp(samples["rms_error"]) > 0


@pytest.mark.slow
def test_fused_path_with_the_law_and_tolerances_equals_the_rollout_path(law_parts):
    pi, b, cov = law_parts
    robot = gen.hidden_robot().replace(payload_mass=np.array(0.0))
    reference = tr.circle(robot, tr.ticks(0.2), period=3.0, ramp=0.1).reference
    unc = mc.Uncertainty.none().with_kinematic_tolerances()  # lengths, base and encoder offset
    setup = mc.MonteCarloSetup(nominal=robot, model=robot, gains=TUNED,
                               reference=tuple(reference), config=ctl.ControllerConfig(),
                               uncertainty=unc, integrator="rk4",
                               law=idl.identified_law(pi, b, cov))
    assert mc.fused_applies(setup)
    fused = mc.map_rollouts(setup, 4, seed=3, chunk_size=4)
    general = mc.map_rollouts(setup, 4, seed=3, chunk_size=4, fn=mc.rollout_metrics)
    for name in ("rms_error", "max_error", "peak_torque"):
        np.testing.assert_allclose(fused[name], general[name], rtol=1e-9)
    assert np.ptp(fused["rms_error"]) > 0


@pytest.mark.slow
def test_identify_then_montecarlo_from_identification_with_spec(tmp_path, capsys):
    from fivebar_jax import save_params

    logs = gen.generate_logs(tmp_path / "logs", n_runs=3, duration=3.0, seed=1)
    prior = tmp_path / "prior.json"
    save_params(gen.cad_prior(), prior)
    params = tmp_path / "id" / "params.json"
    assert cli.main(["identify", *logs, "--out", str(params), "--prior", str(prior)]) == 0
    report = json.loads((tmp_path / "id" / "params.report.json").read_text())
    cov = np.asarray(report["base_covariance"]["matrix"])
    np.testing.assert_allclose(np.sqrt(np.diag(cov)),
                               [row["std"] for row in report["base_parameters"]], rtol=1e-12)
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({**TUNED.to_dict(),
                                 "controller": ctl.ControllerConfig().to_dict()}))
    out = tmp_path / "mc"
    common = ["montecarlo", "--params", str(params), "--gains", str(gains), "--n", "8",
              "--duration", "0.2", "--traces", "0", "--integrator", "euler",
              "--from-identification", str(tmp_path / "id" / "params.report.json")]
    capsys.readouterr()
    assert cli.main(common + ["--out", str(out), "--spec", "rms=0.002,max=0.005",
                              "--worst", "2"]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if "P(spec" in x]
    assert len(line) == 1 and "95 % interval" in line[0]
    summary = json.loads((out / "summary.json").read_text())
    sp = summary["spec"]
    assert sp["n"] == 8 and 0 <= sp["interval"][0] <= sp["p"] <= sp["interval"][1] <= 1
    assert sp["spec"]["rms"]["bound"] == 0.002 and sp["method"] == "clopper-pearson"
    unc = summary["settings"]["uncertainty"]
    assert unc["link_length"] == 1e-4 and unc["encoder_offset"] == 5e-4 and unc["mass"] == 0
    assert summary["identification"]["n_base"] == len(report["base_combinations"])
    assert len(summary["worst_cases"]) == 2 and "plant" in summary["worst_cases"][0]
    rows = np.loadtxt(out / "worst_cases.csv", delimiter=",", skiprows=1)
    assert rows.shape == (2 * 200, 13)
    assert (out / "worst_cases.png").read_bytes()[:4] == b"\x89PNG"
    # a bad spec: one line, exit 2, nothing written
    assert cli.main(common + ["--out", str(tmp_path / "bad"), "--spec", "rms=fast"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fivebar montecarlo: error: --spec: ")
    assert not (tmp_path / "bad").exists()


def _report_doc(pi, b, cov, latency=None):
    """A report JSON with the keys `fivebar identify` writes that Monte Carlo reads."""
    names = [f"base{i}" for i in range(b.shape[0])]
    combos = [{"name": n, "independent": "", "terms": {reg.PARAM_NAMES[j]: float(b[i, j])
                                                       for j in np.flatnonzero(b[i])}}
              for i, n in enumerate(names)]
    sd = np.sqrt(np.diag(cov))
    return {"method": "lmi", "readable_parameters": dict(zip(reg.PARAM_NAMES, pi.tolist())),
            "base_combinations": combos,
            "base_covariance": {"source": "wls", "names": names, "matrix": cov.tolist()},
            "identifiability": {"base": [{"name": n, "jackknife_std": 2 * s}
                                         for n, s in zip(names, sd)]},
            "drive": {"latency_s": latency, "ci95_s": [-1e-4, 3e-4]}}


def test_identification_report_reader(tmp_path, law_parts):
    from fivebar_jax.io.identification_report import read_identification_report

    pi, b, cov = law_parts
    path = tmp_path / "r.report.json"
    path.write_text(json.dumps(_report_doc(pi, b, cov, latency=1e-4)))
    r = read_identification_report(path)
    np.testing.assert_array_equal(r.standard, pi)
    np.testing.assert_array_equal(r.base_matrix, b)
    assert r.latency_ci95 == (0.0, 3e-4)  # the interval, clipped at 0
    law = r.law()  # the spread (twice the sd) raises the covariance: 4 times
    got = np.asarray(law.factor) @ np.asarray(law.factor).T
    np.testing.assert_allclose(b @ got @ b.T, 4 * cov, rtol=1e-8, atol=1e-14)
    unidentified = _report_doc(pi, b, cov)
    path.write_text(json.dumps(unidentified))
    assert read_identification_report(path).latency_ci95 is None
    for change, words in ((lambda d: d.pop("base_covariance"), "run fivebar identify again"),
                          (lambda d: d["base_covariance"]["names"].reverse(), "names"),
                          (lambda d: d["base_covariance"].update(matrix=[[1.0]]), "shape"),
                          (lambda d: d["readable_parameters"].pop("m2"), "22 standard"),
                          (lambda d: d.pop("identifiability"), "not an identification")):
        doc = _report_doc(pi, b, cov)
        change(doc)
        path.write_text(json.dumps(doc))
        with pytest.raises(ValueError, match=words) as exc:
            read_identification_report(path)
        assert str(exc.value).startswith(str(path)) and "\n" not in str(exc.value)
    path.write_text("{")
    with pytest.raises(ValueError, match="malformed JSON"):
        read_identification_report(path)
