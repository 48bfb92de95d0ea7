"""Gain tuning: the closed-loop cost, its forward-mode gradient, the optimisers, the stable
region guarantee, robust (CVaR) costs, the CMA-ES baseline and ``fivebar tune``.

Short horizons, a semi-implicit Euler plant and one problem shape for most tests, so the
jitted cost, gradient and Jacobian compile once for the whole module."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.control import ctc as ctl
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.control import stability as st
from fivebar_jax.studies import tuning as tu
from fivebar_jax.studies.tuning.region import MarginCheck
from fivebar_jax.model.friction import friction_torque
from fivebar_jax.model.params import FiveBarParams

PERIODS = (3.0, 6.0)
DURATION, RAMP = 0.4, 0.2  # s


@pytest.fixture(scope="module")
def robot():
    return FiveBarParams.virtual_robot()


@pytest.fixture(scope="module")
def refs(robot):
    return tu.paper_circles(robot, PERIODS, DURATION, ramp=RAMP)


@pytest.fixture(scope="module")
def problem(robot, refs):
    return tu.make_problem(robot, robot, refs, integrator="euler")


def no_drive_train(p):
    a = p.actuators
    return p.replace(actuators=a.replace(armature=jnp.zeros(2), viscous=jnp.zeros(2),
                                         coulomb=jnp.zeros(2)))


def test_controller_feeds_forward_friction_and_armature(robot, refs):
    """With a model that carries friction and armature, the CTC torque adds exactly
    armature * alpha_cmd + friction(omega_estimate); in closed loop that feedforward cuts the
    tracking error of the virtual robot several times."""
    rng = np.random.default_rng(0)
    th = jnp.asarray(refs[0][0, 150] + rng.normal(0, 1e-3, 2))
    w = jnp.asarray(rng.normal(0, 0.5, 2))
    ref = [jnp.asarray(refs[k][0, 150]) for k in range(3)]
    int_e = jnp.asarray(rng.normal(0, 1e-4, 2))
    g = ctl.Gains.paper_hardware()
    bare = no_drive_train(robot)
    tau_full = ctl.ctc_torque(robot, g, th, w, *ref, int_e)
    tau_bare = ctl.ctc_torque(bare, g, th, w, *ref, int_e)
    alpha_cmd = ref[2] + g.kp * (ref[0] - th) + g.kv * (ref[1] - w) + g.ki * int_e
    expected = robot.actuators.armature * alpha_cmd + friction_torque(robot.actuators, w)
    np.testing.assert_allclose(tau_full - tau_bare, expected, rtol=1e-10, atol=1e-12)
    assert np.all(np.abs(expected) > 1e-3)

    with_ff = tu.evaluate_gains(robot, robot, g, refs, integrator="euler")
    without = tu.evaluate_gains(robot, bare, g, refs, integrator="euler")
    assert np.all(without["rms_error"] > 3.0 * with_ff["rms_error"])


def region_and_u(problem, gains=None):
    region = tu._region(problem, None, st.DEFAULT_MIN_DECAY_RATE)
    gains = gains or ctl.Gains(kp=jnp.array([900.0, 1500.0]), kv=jnp.array([80.0, 120.0]),
                               ki=jnp.array([300.0, 800.0]))
    return region, jnp.asarray(region.gain_map.from_gains(gains))


def test_cost_terms_match_a_direct_rollout(robot, refs, problem):
    """The residuals hold (e / q) of an independent rollout of the same gains; the cost is
    sum(r^2) of them, and the jnp cost agrees."""
    region, u = region_and_u(problem)
    gains = region.gains(u)
    k = region.kernels(problem)
    r = np.asarray(k.residuals(u, problem.weights))
    cost = float(k.values(u[None], problem.weights)[0])
    assert float(r @ r) == pytest.approx(cost, rel=1e-10)
    b, t = refs[0].shape[:2]
    w = problem.weights
    n_terms = len(tu.TERMS)
    assert r.size == b * n_terms * t * 2  # no margin plants in this problem: no penalty rows
    sig = r.reshape(1, b, n_terms, t, 2)
    tracking = sig[0, :, 0] / np.sqrt(float(w.tracking) / (b * t * 2))
    direct = tu.evaluate_gains(robot, robot, gains, refs, integrator="euler")
    q = np.asarray(robot.actuators.encoder_resolution)
    np.testing.assert_allclose(tracking, direct["error"] / q, rtol=1e-9, atol=1e-9)
    effort = np.sum(sig[0, :, 1] ** 2, axis=(1, 2)) * b / float(w.effort)  # mean (tau/lim)^2
    np.testing.assert_allclose(effort, np.mean((direct["rms_tau"] / 1.7) ** 2, axis=1),
                               rtol=1e-9)


def test_forward_gradient_wrapper_equals_reverse_mode():
    f = lambda u: jnp.sum(jnp.sin(u) * u**2) + jnp.prod(jnp.cos(u))  # noqa: E731
    u = jnp.linspace(-1.0, 2.0, 6)
    np.testing.assert_allclose(jax.grad(tu.forward_gradient(f))(u), jax.grad(f)(u),
                               rtol=1e-12)
    value, grad = jax.value_and_grad(tu.forward_gradient(f))(u)
    assert float(value) == pytest.approx(float(f(u)))


def test_gradient_is_twice_jacobian_transpose_residual(problem):
    region, u = region_and_u(problem)
    k = region.kernels(problem)
    value, grad = k.value_and_grad(u, problem.weights)
    r = k.residuals(u, problem.weights)
    jac = k.jacobian(u, problem.weights)
    assert float(value) == pytest.approx(float(r @ r), rel=1e-10)
    np.testing.assert_allclose(2.0 * jac.T @ r, grad, rtol=1e-8, atol=1e-12 * float(value))


def test_gradient_matches_finite_differences_without_quantisation(robot, refs):
    """With exact encoders the cost is smooth: the forward-mode gradient equals central
    differences."""
    problem = tu.make_problem(robot, robot, refs, ctl.ControllerConfig(quantize=False),
                              integrator="euler")
    region, u = region_and_u(problem)
    k = region.kernels(problem)
    _, grad = k.value_and_grad(u, problem.weights)
    h = 1e-5
    steps = jnp.concatenate([jnp.eye(6) * h, -jnp.eye(6) * h])
    vals = np.asarray(k.values(u + steps, problem.weights))
    fd = (vals[:6] - vals[6:]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


def test_gauss_newton_tunes_and_returns_stable_gains(robot, problem):
    gains, report = tu.tune_gains(robot, robot, problem=problem, optimizer="gauss-newton",
                                  steps=4, show_progress=False)
    assert report["loss"] < 0.2 * report["initial_loss"]
    assert report["gradient_evaluations"] <= 4
    assert report["forward_evaluations"] >= report["gradient_evaluations"]
    st.check_gains(gains, problem.config)
    assert report["stability"]["sampled_data_stable"]
    assert all(r < 1 for r in report["stability"]["spectral_radius"])
    assert st.GainBounds().contains(gains)
    assert report["controller"]["rate_hz"] == 1000.0 and report["controller"]["quantize"]
    # the best iterate is what comes out
    best = min(h["loss"] for h in report["history"] if h["stable"])
    assert report["loss"] == best


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_optax_optimizers_improve_the_cost(robot, problem, optimizer):
    gains, report = tu.tune_gains(robot, robot, problem=problem, optimizer=optimizer,
                                  steps=3, show_progress=False)
    assert report["loss"] < report["initial_loss"]
    st.check_gains(gains, problem.config)


def rewards_instability(problem):
    """The same rollouts with a cost that pays for torque and for saturation: its best is the
    torque chatter of a loop that is unstable at the sample rate (bang-bang at the limit).
    (Negative weights bypass LossWeights' check of Python floats on purpose.)"""
    w = tu.LossWeights(tracking=jnp.asarray(0.0), effort=jnp.asarray(-1e3),
                       saturation=jnp.asarray(-1e3), integrator=jnp.asarray(0.0),
                       chatter=jnp.asarray(0.0), margin=jnp.asarray(0.0))
    return problem.replace(weights=w)


WIDE = st.GainBounds(kv=(1.0, 5000.0))  # kv dt up to 5 at 1 kHz: far past the stable kv dt < 2


@pytest.mark.parametrize("optimizer,lr", [("adam", 1e3), ("adam", 0.5), ("lbfgs", 1.0)])
def test_cannot_force_gains_out_of_the_stable_region(robot, problem, optimizer, lr):
    """A cost that rewards instability, huge steps, and bounds that reach far past the sample
    rate's limit: every iterate and the result stay stable."""
    bad = rewards_instability(problem)
    init = ctl.Gains(kp=jnp.array([2e4, 2e4]), kv=jnp.array([30.0, 30.0]),
                     ki=jnp.array([1000.0, 1000.0]))
    gains, report = tu.tune_gains(robot, robot, problem=bad, optimizer=optimizer, steps=4,
                                  learning_rate=lr, init=init, bounds=WIDE,
                                  allow_saturation=True,  # the cost pays for saturation
                                  min_gain_margin=1.0, min_phase_margin_deg=0.0,
                                  show_progress=False)  # (only the stability region here)
    st.check_gains(gains, problem.config)
    assert report["loss"] < report["initial_loss"]  # it did chase the reward
    if lr > 1:
        assert report["cut_steps"] > 0  # and proposed steps out of the region
    for h in report["history"]:
        g = ctl.Gains.from_dict(h["gains"])
        assert st.sampled_data_stable(g, problem.config), h
    assert max(report["stability"]["spectral_radius"]) < 1.0


def test_cma_es_baseline_cannot_leave_the_region_either(robot, problem):
    gains, report = tu.tune_gains_cmaes(rewards_instability(problem), sigma0=3.0,
                                        max_evaluations=40, show_progress=False)
    st.check_gains(gains, problem.config)
    assert any(not h["stable"] for h in report["history"])  # it proposed unstable gains
    gains, report = tu.tune_gains_cmaes(problem, sigma0=1.0, max_evaluations=30,
                                        show_progress=False)
    assert report["loss"] < report["history"][0]["loss"]
    assert report["evaluations"] >= 30


def test_unstable_initial_gains_are_refused(robot, problem):
    with pytest.raises(st.UnstableGainsError):
        tu.tune_gains(robot, robot, problem=problem, steps=1, show_progress=False,
                      init=ctl.Gains(kp=jnp.full(2, 100.0), kv=jnp.full(2, 2500.0),
                                     ki=jnp.full(2, 10.0)))
    with pytest.raises(ValueError, match="optimizer"):
        tu.tune_gains(robot, robot, problem=problem, optimizer="sgd")


def test_robust_problem_with_delay_and_cvar(robot, refs):
    unc = mc.Uncertainty(delay_probability=1.0, sensor_noise_counts=0.5)
    robust = tu.make_problem(robot, robot, refs, uncertainty=unc, n_samples=4,
                             integrator="euler", risk="cvar", cvar_alpha=0.5)
    cfgs = tu.controller_configs(robust)
    assert [c.delay_ticks for c in cfgs] == [0, 1]  # the gains must survive the extra delay
    assert robust.plants.noise.shape == (4, refs[0].shape[1], 2)
    g = ctl.Gains(kp=jnp.full(2, 2500.0), kv=jnp.full(2, 100.0), ki=jnp.full(2, 1e4))
    cost_cvar = float(jax.jit(tu.closed_loop_cost)(g, robust))
    terms, _ = jax.jit(tu.cost_terms)(g, robust)
    w = robust.weights
    per_plant = np.mean(np.asarray(terms) @ np.array([w.tracking, w.effort, w.saturation,
                                                      w.integrator, w.chatter]), axis=1)
    assert cost_cvar == pytest.approx(np.sort(per_plant)[2:].mean(), rel=1e-10)
    assert cost_cvar > per_plant.mean()
    assert np.ptp(per_plant) > 0  # the sampled plants differ


def test_cvar_matches_sorting():
    rng = np.random.default_rng(7)
    x = rng.normal(size=37)
    for alpha in (0.0, 0.5, 0.8, 0.95):
        k = int(np.ceil((1 - alpha) * x.size))
        assert float(tu.cvar(jnp.asarray(x), alpha)) == pytest.approx(np.sort(x)[-k:].mean())


def test_fivebar_tune_cli_writes_stable_gains(tmp_path):
    """End to end, with a step size and bounds that invite instability: the gains JSON holds
    stable gains, the loss, the trajectory set, the margins and the controller settings."""
    out = tmp_path / "gains.json"
    rc = cli.main(["tune", "--params", "virtual", "--out", str(out), "--optimizer", "adam",
                   "--lr", "1000", "--steps", "2", "--periods", *map(str, PERIODS),
                   "--duration", str(DURATION), "--ramp", str(RAMP), "--eval-duration",
                   str(DURATION), "--integrator", "euler", "--kv-bounds", "1", "5000"])
    assert rc == 0
    doc = json.loads(out.read_text())
    gains = ctl.Gains.from_dict(doc)
    cfg = ctl.ControllerConfig.from_dict(doc["controller"])
    st.check_gains(gains, cfg)
    assert len(doc["kp"]) == 2 and doc["loss"] <= doc["initial_loss"]
    assert doc["trajectories"]["periods_s"] == list(PERIODS)
    assert doc["stability"]["sampled_data_stable"]
    for name in ("loss.png", "tracking.png", "error_by_period.png", "summary.json"):
        assert (tmp_path / "gains_tune" / name).stat().st_size > 0


def test_fivebar_tune_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "gains.json"
    assert cli.main(["tune", "--params", str(tmp_path / "missing.json"), "--out",
                     str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["tune", "--params", "virtual", "--out", str(out), "--kp-bounds", "10",
                     "1"]) == 2
    assert "GainBounds.kp" in capsys.readouterr().err
    assert not out.exists()


def test_fivebar_sweep_cli(tmp_path):
    """Tuning over effort weights and evaluation over periods x diameters: a table row per
    gain set and circle, a Pareto front, the two plots."""
    import csv

    out = tmp_path / "sweep"
    rc = cli.main(["sweep", "--params", "virtual", "--out", str(out), "--periods", "3", "6",
                   "--diameters", "0.1", "0.06", "--effort-weights", "0", "100",
                   "--train-periods", *map(str, PERIODS), "--duration", str(DURATION),
                   "--ramp", str(RAMP), "--eval-duration", str(DURATION), "--steps", "3",
                   "--integrator", "euler"])
    assert rc == 0
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 3 * 2 * 2  # (paper gains + 2 tuned) x 2 periods x 2 diameters
    speeds = {float(r["speed_m_s"]) for r in rows}
    assert len(speeds) == 4
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= len(summary["pareto_front"]) <= 2
    tuned = {t["effort_weight"]: t for t in summary["tuned"]}
    # each run lowers its own cost, and the effort weight moves the optimum (which way the
    # evaluation's error and torque go is not fixed: the torque is mostly feedforward, and
    # the margins bound both runs' gains)
    assert all(t["loss"] < t["initial_loss"] for t in tuned.values())
    assert not np.allclose(tuned[100.0]["kv"], tuned[0.0]["kv"], rtol=0.01)
    for name in ("error_vs_speed.png", "pareto.png", "tuning.csv"):
        assert (out / name).stat().st_size > 0
    # the virtual robot's drive was not measured: every tuned set keeps its margins on the
    # conservative drive ranges, as `fivebar tune`'s gains do (checked here on drives drawn
    # with another seed than the sweep's)
    assert summary["tuning"]["drive"] == "auto" and summary["tuning"]["margin_plants"] == 33
    config, p = ctl.ControllerConfig(), FiveBarParams.virtual_robot()
    train = tu.paper_circles(p, list(PERIODS), DURATION, ramp=RAMP)
    drives = tu.linearised_drives(p, p, train, tu.drive_ranges(p, None, "auto", config), 8,
                                  seed=1)
    check = MarginCheck(tuple(tuple(d) for d in drives), config)
    for t in summary["tuned"]:
        assert t["constraints_met"], t["name"]
        assert t["worst_gain_margin"] >= 2.0 and t["worst_phase_margin_deg"] >= 40.0, t
        report = check.report(ctl.Gains.from_dict(t))
        assert min(report["gain_margin"]) > 1.5 and min(report["phase_margin_deg"]) > 30, \
            (t["name"], report)


def test_sweep_tunes_the_problem_fivebar_tune_solves(tmp_path):
    """One tuning run of a sweep gives the gains `fivebar tune` gives at the same settings
    (encoder phases, drive margins, weights, start): both tune one problem."""
    settings = ["--duration", "0.4", "--ramp", "0.2", "--steps", "2", "--encoder-phases",
                "2", "--margin-samples", "3", "--integrator", "euler"]
    assert cli.main(["sweep", "--params", "virtual", "--out", str(tmp_path / "sweep"),
                     "--train-periods", "4", "--periods", "4", "--eval-duration", "0.4",
                     "--effort-weights", "0.1", *settings]) == 0
    assert cli.main(["tune", "--params", "virtual", "--out", str(tmp_path / "g.json"),
                     "--periods", "4", "--eval-duration", "0.4", "--w-effort", "0.1",
                     *settings]) == 0
    swept = json.loads((tmp_path / "sweep" / "summary.json").read_text())["tuned"]
    tuned = json.loads((tmp_path / "g.json").read_text())
    assert len(swept) == 1
    for key in ("kp", "kv", "ki"):
        np.testing.assert_allclose(swept[0][key], tuned[key], rtol=1e-9)
    assert swept[0]["worst_phase_margin_deg"] == pytest.approx(min(
        tuned["margins"]["phase_margin_deg"]), rel=1e-9)


def test_encoder_phases_shift_theta_by_fractions_of_a_count():
    p = FiveBarParams.virtual_robot()
    refs = tu.paper_circles(p, [3.0, 6.0], 0.05)
    q = np.asarray(p.actuators.encoder_resolution)
    th, w, a = tu.encoder_phases(refs, q, 4)
    assert th.shape == w.shape == a.shape == (8,) + refs[0].shape[1:]
    for i in range(4):
        np.testing.assert_allclose(np.asarray(th[2 * i:2 * i + 2] - refs[0]),
                                   np.broadcast_to(i / 4 * q, refs[0].shape), rtol=0,
                                   atol=1e-15)
        np.testing.assert_array_equal(w[2 * i:2 * i + 2], refs[1])
        np.testing.assert_array_equal(a[2 * i:2 * i + 2], refs[2])
    one = tu.encoder_phases(refs, q, 1)
    np.testing.assert_array_equal(one[0], refs[0])
    with pytest.raises(ValueError, match="phases"):
        tu.encoder_phases(refs, q, 0)


def test_kernel_cache_keeps_the_most_recently_used_problems():
    import importlib
    import types

    # the module (the package's name "kernels" is its function of the same name)
    kernels = importlib.import_module("fivebar_jax.studies.tuning.kernels")

    def problem(i):
        return types.SimpleNamespace(plants=object(), model=object(), references=object(),
                                     margin_plants=None, omegas=None, config=i, risk="mean",
                                     cvar_alpha=0.8, min_gain_margin=2.0,
                                     min_phase_margin_deg=40.0,
                                     weights=types.SimpleNamespace(error="joint"), n_plants=1)

    built = []

    def get(p):
        return kernels.cached("lru test", p, None, (), 0.01,
                              lambda: built.append(p.config) or p.config)

    saved = dict(kernels._KERNELS)
    kernels._KERNELS.clear()
    try:
        first, *others = [problem(i) for i in range(9)]
        for p in [first, *others[:7]]:
            get(p)
        assert get(first) == 0 and built.count(0) == 1  # a hit: used again
        get(others[7])  # the ninth evicts the least recently used: others[0], not first
        assert get(first) == 0 and built.count(0) == 1
        get(others[0])
        assert built.count(1) == 2
    finally:
        kernels._KERNELS.clear()
        kernels._KERNELS.update(saved)
