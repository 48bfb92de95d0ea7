"""The C runtime against the JAX implementation: CMake build + ctest, torque parity on 100,000
random states, controller-tick parity over every branch, kinematics/dynamics parity, the
circle reference, closed-loop parity of fivebar-rt's simulated robot with rollout +
AnalyticPlant over 10 s, the corpus through fivebar-rt, the generated C header, a sanitizer
build, and a bounded fuzzing run of the loader.

The runtime is built once per module (Release) into a temporary folder."""

import dataclasses
import json
import pathlib
import re
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model import dynamics as dyn
from fivebar_jax.model import kinematics as kin
from fivebar_jax.sim import rollout as ro
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model.friction import friction_torque
from fivebar_jax.export import gainfile as gfm
from fivebar_jax.export import runner
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim.plants.analytic import AnalyticPlant

SRC = runner.runtime_source_dir()
VALID = SRC / "tests" / "data" / "valid_gains.toml"
CORPUS = SRC / "tests" / "corpus"
REL = 1e-12


@pytest.fixture(scope="module")
def build(release_runtime):
    """(build folder, fivebar-rt) of the Release build (conftest's, shared with other files)."""
    return release_runtime


@pytest.fixture(scope="module")
def gain_file():
    return gfm.read_gain_file(VALID)


def test_ctest_passes(build):
    d, _ = build
    proc = subprocess.run(["ctest", "--test-dir", str(d), "--output-on-failure"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert "100% tests passed" in proc.stdout
    assert int(re.search(r"out of (\d+)", proc.stdout).group(1)) >= 11


# ---- torque parity ---------------------------------------------------------------------------

def _configurations(p, n, rng, margin=0.05):
    xy = np.column_stack([rng.uniform(-0.06, 0.26, 3 * n), rng.uniform(0.12, 0.44, 3 * n)])
    th = np.asarray(kin.inverse_kinematics(p, jnp.asarray(xy)))
    s = kin.singularity_measures(p, jnp.asarray(th))
    ok = (np.isfinite(th).all(1) & (np.asarray(s.type1) > margin)
          & (np.asarray(s.type2) > margin))
    assert ok.sum() >= n
    return th[ok][:n]


def _random_states(p, n, rng):
    """(theta, omega, theta_ref, omega_ref, alpha_ref, int_e) covering rest (omega = 0),
    creeping (tanh of the Coulomb term not saturated), moving, small and large errors (hence
    saturated and unsaturated torques of both signs)."""
    th = _configurations(p, n, rng)
    w = rng.uniform(-3, 3, (n, 2)) * rng.choice([0.0, 0.003, 1.0], (n, 1))
    scale = lambda: 10.0 ** rng.uniform(-6, -0.5, (n, 1))  # noqa: E731
    thr = th + rng.normal(0, 1, (n, 2)) * scale()
    wr = w + rng.normal(0, 1, (n, 2)) * scale()
    ar = rng.uniform(-10, 10, (n, 2))
    ie = rng.uniform(-0.05, 0.05, (n, 2))
    return th, w, thr, wr, ar, ie


def _term_scale(p, g, th, w, thr, wr, ar, ie):
    """Sum of the magnitudes of the terms of tau (|M alpha_cmd| + |C w| + |g| + |friction|):
    the scale against which floating-point error in the sum is measured."""
    J = [jnp.asarray(x) for x in (th, w)]
    acmd = ar + np.asarray(g.kp) * (thr - th) + np.asarray(g.kv) * (wr - w) + np.asarray(g.ki) * ie
    m, cw, grav = (np.asarray(x) for x in dyn.dynamics_terms(p, *J))
    f = np.asarray(friction_torque(p.actuators, J[1]))
    return (np.abs(m[..., 0] * acmd[..., :1]) + np.abs(m[..., 1] * acmd[..., 1:]) + np.abs(cw)
            + np.abs(grav) + np.abs(f))


def test_torques_equal_jax_on_100k_random_states(build, gain_file, record_property):
    _, rt = build
    p, g = gain_file.params, gain_file.gains
    rng = np.random.default_rng(20261201)
    n = 100_000
    states = _random_states(p, n, rng)
    tau_j = np.asarray(jax.jit(lambda *a: ctl.ctc_torque(p, g, *a))(
        *(jnp.asarray(x) for x in states)))
    sat_j = np.asarray(ctl.saturate(p, jnp.asarray(tau_j)))
    out = runner.eval_torques(rt, VALID, np.column_stack(states))  # one process call
    tau_c, sat_c = out[:, :2], out[:, 2:]

    err = np.abs(tau_c - tau_j)
    scale = _term_scale(p, g, *states)
    saturated = tau_j != sat_j
    assert saturated.mean() > 0.02 and (~saturated).mean() > 0.5  # both branches, many times
    assert (tau_j[saturated] > 0).any() and (tau_j[saturated] < 0).any()
    # 1e-12 relative to the torque's terms, on every state; ...
    assert np.all(err <= REL * scale), err.max()
    # ... 1e-12 relative to the torque itself wherever it is not a cancellation of larger
    # terms (|tau| at least 1e-3 of its terms), and close to it everywhere
    clean = np.abs(tau_j) >= 1e-3 * scale
    assert clean.mean() > 0.99
    assert np.all(err[clean] <= REL * np.abs(tau_j[clean]))
    rel = err / np.abs(tau_j)
    assert np.all(np.abs(sat_c - sat_j) <= REL * scale)
    record_property("max_rel_to_terms", float((err / scale).max()))
    record_property("max_rel_to_tau", float(rel.max()))
    record_property("within_1e-12_of_tau", int((rel <= REL).sum()))
    print(f"\n100,000 states x 2 joints: max |dtau| {err.max():.3g} N m; max relative to the "
          f"terms {(err / scale).max():.3g}; relative to tau: max {rel.max():.3g}, "
          f"{(rel <= REL).sum()} of {rel.size} within 1e-12; {saturated.mean():.1%} saturated")


# ---- the controller tick ---------------------------------------------------------------------

def _step_rows(p, cfg, n, rng):
    th = _configurations(p, n, rng)
    lim = np.asarray(p.actuators.torque_limit)
    q = 2 * np.pi / np.asarray(p.actuators.encoder_counts)
    prev = th - q * np.round(rng.normal(0, 20, (n, 2)))  # up to ~1 rad/s of raw velocity
    prev = np.asarray(ctl.measure(p, cfg, jnp.asarray(prev)))
    omega_prev = rng.uniform(-1, 1, (n, 2))
    int_lim = cfg.integral_limit
    int_prev = rng.uniform(-int_lim, int_lim, (n, 2))
    at_clamp = rng.random((n, 2)) < 0.2
    int_prev[at_clamp] = np.sign(int_prev[at_clamp]) * int_lim * (1 - 1e-6)
    sign = rng.choice([-1.0, 1.0], (n, 2))
    wound = rng.random((n, 2)) < 0.5
    tau_sat_prev = np.where(wound, sign * lim, rng.uniform(-1, 1, (n, 2)))
    tau_cmd_prev = np.where(wound, sign * (lim + rng.uniform(0.01, 2, (n, 2))), tau_sat_prev)
    thr = th + rng.normal(0, 1, (n, 2)) * 10.0 ** rng.uniform(-5, -0.5, (n, 1))
    wr = rng.uniform(-1, 1, (n, 2))
    ar = rng.uniform(-10, 10, (n, 2))
    return np.column_stack([th, prev, omega_prev, int_prev, tau_cmd_prev, tau_sat_prev, thr, wr,
                            ar])


def _jax_step(p, g, cfg, rows):
    c = lambda k: jnp.asarray(rows[:, k:k + 2])  # noqa: E731

    def one(th, prev, om, ie, tc, ts, thr, wr, ar):
        state = ctl.ControllerState(theta_prev=prev, omega=om, int_e=ie, tau_cmd_prev=tc,
                                    tau_sat_prev=ts)
        th_m = ctl.measure(p, cfg, th)
        new, tau_cmd, tau_sat, tau_app = ctl.controller_step(p, g, cfg, state, th_m, thr, wr, ar)
        return th_m, new.omega, new.int_e, tau_cmd, tau_sat, tau_app

    out = jax.jit(jax.vmap(one))(*(c(k) for k in range(0, 18, 2)))
    return dict(zip(("theta_m", "omega", "int_e", "tau_cmd", "tau_sat", "tau_applied"),
                    (np.asarray(x) for x in out)))


@pytest.mark.parametrize("config", [
    dict(),                                                     # the robot's default
    dict(velocity_cutoff_hz=80.0, delay_ticks=1, integral_limit=0.02),
    dict(quantize=False),  # saturate = false is refused by both validators (FB_ERR_SATURATION_OFF)
])
def test_controller_tick_equals_jax_in_every_branch(build, tmp_path, config):
    _, rt = build
    p = FiveBarParams.virtual_robot().replace(payload_mass=jnp.array(0.03))
    gains = ctl.Gains(kp=jnp.array([150.0, 90.0]), kv=jnp.array([40.0, 25.0]),
                      ki=jnp.array([20.0, 8.0]))
    cfg = ctl.ControllerConfig(**config)
    path = tmp_path / "g.toml"
    gf = gfm.make_gain_file(p, gains, cfg)
    gfm.write_gain_file(path, gf)
    gf = gfm.read_gain_file(path)
    rows = _step_rows(gf.params, gf.config, 20_000, np.random.default_rng(7))
    want = _jax_step(gf.params, gf.gains, gf.config, rows)
    got = runner.step_controller(rt, path, rows)

    e = rows[:, 12:14] - want["theta_m"]
    tc_prev, ts_prev = rows[:, 8:10], rows[:, 10:12]
    wound = (tc_prev != ts_prev) & (tc_prev * e > 0)
    clamped = np.abs(want["int_e"]) == cfg.integral_limit
    saturated = want["tau_cmd"] != want["tau_sat"]
    # every branch many times (counts of joint-ticks out of 40,000)
    assert wound.sum() > 4000 and clamped.sum() > 1000 and (~wound & ~clamped).sum() > 10000
    if cfg.saturate:
        assert saturated.sum() > 200 and (~saturated).sum() > 10000

    q = 2 * np.pi / np.asarray(gf.params.actuators.encoder_counts)
    np.testing.assert_allclose(got["theta_m"], want["theta_m"], rtol=0, atol=1e-15)
    # omega = (theta_m - theta_prev) / dt: one ulp of theta_m is 4e-13 rad/s
    np.testing.assert_allclose(got["omega"], want["omega"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got["int_e"], want["int_e"], rtol=1e-12, atol=1e-18)
    assert np.array_equal(np.abs(got["int_e"]) == cfg.integral_limit, clamped)
    th_m, om, ie = want["theta_m"], want["omega"], want["int_e"]
    scale = _term_scale(gf.params, gf.gains, th_m, om, rows[:, 12:14], rows[:, 14:16],
                        rows[:, 16:18], ie)
    for key in ("tau_cmd", "tau_sat", "tau_applied"):
        err = np.abs(got[key] - want[key])
        # the error of one ulp of omega through kv is within the terms' scale
        assert np.all(err <= REL * scale + 1e-12 * np.abs(gf.gains.kv) * 0.05), key
    if cfg.delay_ticks == 1:
        assert np.array_equal(got["tau_applied"], rows[:, 10:12])
    if cfg.quantize:
        counts = got["theta_m"] / q
        assert np.allclose(counts, np.round(counts), rtol=0, atol=1e-6)


# ---- kinematics and dynamics -----------------------------------------------------------------

def test_model_terms_equal_jax(build, gain_file):
    _, rt = build
    p = gain_file.params
    rng = np.random.default_rng(3)
    n = 10_000
    th = _configurations(p, n, rng, margin=0.05)
    w, al = rng.uniform(-3, 3, (n, 2)), rng.uniform(-20, 20, (n, 2))
    tau = rng.uniform(-1.5, 1.5, (n, 2))
    xy = np.asarray(kin.forward_kinematics(p, jnp.asarray(th)))
    vxy, axy = rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(-3, 3, (n, 2))
    got = runner.model_terms(rt, VALID, np.column_stack([th, w, al, tau, xy, vxy, axy]))

    J = {k: jnp.asarray(v) for k, v in dict(th=th, w=w, al=al, tau=tau, xy=xy, vxy=vxy,
                                              axy=axy).items()}
    m, cw, g = dyn.dynamics_terms(p, J["th"], J["w"])
    s = kin.singularity_measures(p, J["th"])
    iak = kin.inverse_acceleration_kinematics(p, J["xy"], J["vxy"], J["axy"])
    flat = lambda a: np.asarray(a).reshape(n, -1)  # noqa: E731
    want = {
        ("x", "y"): kin.forward_kinematics(p, J["th"]),
        ("theta3", "theta4"): kin.passive_angles(p, J["th"]),
        ("J00", "J01", "J10", "J11"): kin.jacobian(p, J["th"]),
        ("Ji00", "Ji01", "Ji10", "Ji11"): kin.inverse_jacobian(p, J["th"]),
        ("Jp00", "Jp01", "Jp10", "Jp11"): kin.passive_jacobian(p, J["th"]),
        ("type1",): s.type1, ("type2",): s.type2,
        ("M00", "M01", "M10", "M11"): m, ("Cw2", "Cw5"): cw, ("g2", "g5"): g,
        ("fric2", "fric5"): friction_torque(p.actuators, J["w"]),
        ("tau_id2", "tau_id5"): dyn.inverse_dynamics(p, J["th"], J["w"], J["al"]),
        ("alpha_fd2", "alpha_fd5"): dyn.forward_dynamics(p, J["th"], J["w"], J["tau"]),
        ("bias3", "bias4"): kin.passive_acceleration_bias(p, J["th"], J["w"]),
        ("ik2", "ik5"): kin.inverse_kinematics(p, J["xy"]),
        ("iak_theta2", "iak_theta5"): iak[0], ("iak_omega2", "iak_omega5"): iak[1],
        ("iak_alpha2", "iak_alpha5"): iak[2],
        ("q2", "q5"): ctl.quantize(p, J["th"]),
    }
    worst = {}
    for names, ref in want.items():
        ref = flat(ref)
        c = np.column_stack([got[k] for k in names])
        col_scale = np.max(np.abs(ref), axis=0)
        err = np.abs(c - ref) / np.maximum(np.abs(ref), 1e-3 * col_scale)
        worst[names[0]] = float(err.max())
        assert err.max() <= REL, (names, err.max())
    assert len(worst) == 19
    print("\nworst relative error per term:", {k: f"{v:.2g}" for k, v in worst.items()})


def test_circle_reference_equals_trajectories_circle(build, gain_file):
    _, rt = build
    p = gain_file.params
    proc = subprocess.run([str(rt), "reference", "--gains", str(VALID), "--duration", "10"],
                          capture_output=True, text=True, timeout=60, check=True)
    import io
    data = np.loadtxt(io.StringIO(proc.stdout), delimiter=",", skiprows=1)
    traj = tr.circle(p, tr.ticks(10.0))
    assert data.shape == (10_000, 7)
    # k / 1000 in C; XLA computes arange(n) / 1000 as arange(n) * 0.001 (one ulp apart)
    np.testing.assert_allclose(data[:, 0], np.asarray(traj.t), rtol=4e-16, atol=0)
    for k, ref in ((1, traj.theta), (3, traj.omega), (5, traj.alpha)):
        ref = np.asarray(ref)
        np.testing.assert_allclose(data[:, k:k + 2], ref, rtol=0,
                                   atol=REL * max(1.0, np.abs(ref).max()))


# ---- closed loop -----------------------------------------------------------------------------

def _jax_rollout(plant_params, model, gains, cfg, reference, integrator, substeps):
    plant = AnalyticPlant(plant_params, integrator, substeps)
    return jax.jit(lambda: ro.rollout(plant, model, gains, reference, cfg))()


def _c_theta(result):
    truth = runner.read_csv(result["truth"])
    return (np.column_stack([truth["theta2"], truth["theta5"]]),
            runner.read_csv(result["log"]))


@pytest.mark.parametrize("variant", ["rk4", "euler+filter+delay+plant"])
def test_closed_loop_equals_jax_rollout_over_10s(build, tmp_path, variant, record_property):
    d, _ = build
    p = FiveBarParams.virtual_robot()
    if variant == "rk4":
        cfg, integ, sub, plant_p = ctl.ControllerConfig(quantize=False), "rk4", 1, p
    else:
        cfg = ctl.ControllerConfig(quantize=False, velocity_cutoff_hz=100.0, delay_ticks=1)
        integ, sub = "euler", 4
        plant_p = p.replace(payload_mass=jnp.array(0.05),
                            actuators=p.actuators.replace(viscous=jnp.array([0.03, 0.02])))
    gains = ctl.Gains.paper_hardware()
    path = tmp_path / "g.toml"
    gfm.write_gain_file(path, gfm.make_gain_file(p, gains, cfg))
    gf = gfm.read_gain_file(path)
    plant_file = None
    if plant_p is not p:
        plant_file = tmp_path / "plant.toml"
        gfm.write_plant_file(plant_file, plant_p)
        plant_p = gfm.read_plant_file(plant_file)
    traj = tr.circle(gf.params, tr.ticks(10.0))
    trace, summary = _jax_rollout(plant_p, gf.params, gf.gains, gf.config, traj.reference,
                                  integ, sub)
    assert not bool(summary.failed)
    worst = {}
    for name, reference in (("csv", traj.reference), ("c-circle", None)):
        res = runner.run_simulated(path, 10.0, d, out_dir=tmp_path / name, reference=reference,
                                   plant_file=plant_file, integrator=integ, substeps=sub,
                                   fast=True)
        assert res["returncode"] == 0 and res["fault"] == "none" and res["ticks_run"] == 10_000
        theta_c, log = _c_theta(res)
        worst[name] = float(np.abs(theta_c - np.asarray(trace.theta)).max())
        assert worst[name] <= 1e-9, (name, worst[name])
        tau_c = np.column_stack([log["tau2"], log["tau5"]])
        np.testing.assert_allclose(tau_c, np.asarray(trace.tau_applied), rtol=0, atol=1e-9)
        np.testing.assert_allclose(res["tracking"]["max_error_encoder_reading_rad"],
                                   np.asarray(summary.max_error), rtol=1e-6)
    record_property("max_dtheta", worst)
    print(f"\nclosed loop ({variant}), 10 s: max |theta_C - theta_JAX| = {worst} rad")


def test_quantised_closed_loop_agrees_until_encoder_counts_differ(build, tmp_path):
    """With the encoder quantised the controller cannot see sub-count differences, and the
    plant alone grows them (open-loop unstable under gravity, e-folding ~0.3 s): a one-ulp
    difference between two implementations reaches a count within ~10 s. So: equal to 1e-9
    over the first 6 s, and the same tracking statistics over 10 s."""
    d, _ = build
    gf = gfm.read_gain_file(VALID)
    assert gf.config.quantize
    traj = tr.circle(gf.params, tr.ticks(10.0))
    trace, summary = _jax_rollout(gf.params, gf.params, gf.gains, gf.config, traj.reference,
                                  "rk4", 1)
    res = runner.run_simulated(VALID, 10.0, d, out_dir=tmp_path, reference=traj.reference,
                               fast=True)
    theta_c, log = _c_theta(res)
    diff = np.abs(theta_c - np.asarray(trace.theta)).max(axis=1)
    assert diff[:6000].max() <= 1e-9, diff[:6000].max()
    q = 2 * np.pi / 132000.0
    assert diff.max() < q
    np.testing.assert_allclose(res["tracking"]["max_error_encoder_reading_rad"],
                               np.asarray(summary.max_error), rtol=0.2)


def test_run_log_is_an_identification_log(build, tmp_path):
    d, _ = build
    res = runner.run_simulated(VALID, 2.0, d, out_dir=tmp_path, fast=True)
    log = runner.read_csv(res["log"])
    assert list(log)[:5] == ["t", "theta2", "theta5", "tau2", "tau5"]
    np.testing.assert_array_equal(log["t"], np.arange(2000) / 1000.0)
    side = json.loads((tmp_path / "run.json").read_text())  # the sidecar NAME.json
    assert side["rate_hz"] == 1000 and side["gains"]["kv"] == [500, 500]
    logio = pytest.importorskip("fivebar_jax.identification.logio")
    back = logio.read_log(res["log"], gfm.read_gain_file(VALID).params, strict=True)
    assert back.theta.shape == (2000, 2) and back.alpha_ref is not None


def test_realtime_loop_statistics(build, tmp_path):
    d, rt = build
    stats = tmp_path / "s.json"
    proc = subprocess.run([str(rt), "run", "--gains", str(VALID), "--duration", "1",
                           "--stats", str(stats)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(stats.read_text())
    loop = s["loop"]
    assert s["ticks_run"] == 1000 and s["mode"] == "realtime"
    assert loop["sched_fifo"] or "SCHED_FIFO" in loop["warnings"]
    assert loop["latency_ns"]["min"] >= 0 and loop["latency_ns"]["max"] >= loop["latency_ns"]["p50"]
    assert loop["overruns"] >= 0 and loop["tick_ns"]["p50"] > 0
    assert "overruns" in proc.stdout and "latency" in proc.stdout
    # the tracking errors are of the encoder reading, and their keys say so
    assert {"max_error_encoder_reading_rad", "rms_error_encoder_reading_rad"} <= set(s["tracking"])
    assert "encoder reading" in proc.stdout


def test_safe_state_on_lost_encoder(build, tmp_path):
    d, rt = build
    res = runner.run_simulated(VALID, 2.0, d, out_dir=tmp_path, fast=True,
                               extra_args=["--lose-encoder-at", "500"])
    assert res["returncode"] == 1 and res["fault"] == "encoder_lost"
    assert res["fault_tick"] == 500 and res["ticks_run"] == 501
    log = runner.read_csv(res["log"])
    assert log["tau2"][-1] == 0 and log["tau5"][-1] == 0 and log["tau2"][-2] != 0
    assert "fault at tick 500: encoder_lost" in res["stderr"]


def _c_check(rt, path):
    name = pathlib.Path(path).name
    flag = ("--plant" if name.startswith("plant_") else "--robot" if name.startswith("robot_")
            else "--gains")
    proc = subprocess.run([str(rt), "check", flag, str(path)], capture_output=True, text=True,
                          timeout=10)
    code = proc.stdout.split(":")[0].strip()
    assert proc.returncode == gfm.ERROR_CODES[code], (name, proc.stdout)
    return code


def test_runtime_and_python_give_each_corpus_file_its_code(build):
    """fivebar-rt check (C) and the reader `fivebar export` validates with (Python) give every
    file of the corpus (hundreds: the grammar's cases, one per key, defect and rule of the
    spec) the code of its manifest: the two cannot disagree on a file."""
    _, rt = build
    expected = dict(line.split() for line in open(CORPUS / "EXPECTED")
                    if line.strip() and not line.startswith("#"))
    assert len(expected) >= 300
    disagree = {}
    for name, code in expected.items():
        c, py = _c_check(rt, CORPUS / name), _python_code(CORPUS / name)
        if not c == py == code:
            disagree[name] = (code, c, py)
    assert not disagree
    # and a refusal as the runner reports it
    with pytest.raises(gfm.GainFileError) as info:
        runner.eval_torques(rt, CORPUS / "rule.unstable_gains.toml", np.zeros((1, 12)))
    assert info.value.code == "FB_ERR_UNSTABLE_GAINS"


def _python_code(path):
    name = pathlib.Path(path).name
    reader = (gfm.read_plant_file if name.startswith("plant_") else
              gfm.read_robot_file if name.startswith("robot_") else gfm.read_gain_file)
    try:
        reader(path)
        return "FB_OK"
    except gfm.GainFileError as exc:
        return exc.code


def test_sampled_data_rule_in_c_equals_stability_joints_stable(build):
    """The C rule (roots of the characteristic polynomial, an independent derivation of the
    poles) against the Python one (eigenvalues of closed_loop_matrix, stability.joints_stable)
    on 20,000 random gain sets, rates, filters and delays spread across the boundary."""
    from fivebar_jax.control import stability

    _, rt = build
    rng = np.random.default_rng(19)
    n = 20_000
    rate = rng.choice([100.0, 250.0, 500.0, 1000.0, 2000.0, 4000.0], n)
    kv = 10.0 ** rng.uniform(0, 4.5, n)
    kp = 10.0 ** rng.uniform(0, 7, n)
    ki = np.where(rng.random(n) < 0.2, 0.0, kv * kp * 10.0 ** rng.uniform(-6, 0, n))
    cutoff = np.where(rng.random(n) < 0.5, 0.0, 10.0 ** rng.uniform(1, 3.3, n))
    delay = rng.integers(0, 2, n).astype(float)
    c = _c_stability_verdicts(
        rt, np.column_stack([kp, kv, ki, rate, cutoff, delay, np.zeros(n), np.zeros(n)]))
    py, margin = np.zeros(n, bool), np.zeros(n)
    for i in range(n):
        cfg = ctl.ControllerConfig(rate_hz=rate[i], velocity_cutoff_hz=cutoff[i] or None,
                                   delay_ticks=int(delay[i]))
        g = ctl.Gains(kp=np.full(2, kp[i]), kv=np.full(2, kv[i]), ki=np.full(2, ki[i]))
        py[i] = stability.joints_stable(g, cfg)[0] and ki[i] < kv[i] * kp[i]
        margin[i] = abs(stability.spectral_radius(g, cfg)[0] / stability.max_spectral_radius(cfg)
                        - 1.0)
    assert 0.2 < py.mean() < 0.8  # both outcomes, many times
    # the two derivations give the slow poles to ~1e-10: rows within 1e-8 of the bound are
    # not a disagreement of the rules
    clear = margin > 1e-8
    assert clear.mean() > 0.999
    assert np.array_equal(c[clear], py[clear]), np.flatnonzero(c[clear] != py[clear])[:10]


_STABILITY_HEADER = "kp,kv,ki,rate_hz,velocity_cutoff_hz,delay_ticks,latency,current_time_constant\n"


def _c_stability_verdicts(rt, rows):
    """fivebar-rt stability's verdict (stable or not) of each row of ``rows`` (n, 8): kp, kv,
    ki, rate [Hz], velocity cutoff [Hz] (0: none), delay [ticks], latency [s], current-loop
    time constant [s]."""
    text = _STABILITY_HEADER + "\n".join(",".join(repr(float(x)) for x in r) for r in rows) + "\n"
    proc = subprocess.run([str(rt), "stability"], input=text, capture_output=True, text=True,
                          timeout=60, check=True)
    return np.array([int(x) for x in proc.stdout.split()[1:]], dtype=bool)


def test_drive_rule_in_c_equals_stability_joints_stable_with_drive(build):
    """The sampled-data rule with the [drive] latency and current loop: C (fb_joint_drive_stable,
    Aberth roots of the polynomial in w = z - 1) against Python
    (stability.joints_stable_with_drive: np.roots polished by Newton steps) on 4,000 random
    rows across the boundary."""
    from fivebar_jax.control import stability

    _, rt = build
    rng = np.random.default_rng(1819)
    n = 4000
    rate = rng.choice([250.0, 1000.0, 4000.0], n)
    kv = 10.0 ** rng.uniform(0, 3.5, n)
    kp = 10.0 ** rng.uniform(0, 6, n)
    ki = np.where(rng.random(n) < 0.2, 0.0, kv * kp * 10.0 ** rng.uniform(-4, 0, n))
    cutoff = np.where(rng.random(n) < 0.5, 0.0, 10.0 ** rng.uniform(1, 3, n))
    delay = rng.integers(0, 2, n).astype(float)
    latency = rng.uniform(0, 1, n) / rate * (rng.random(n) < 0.8)
    tc = np.where(rng.random(n) < 0.3, 0.0, 10.0 ** rng.uniform(-5, -2, n))
    latency[(latency == 0) & (tc == 0)] = 0.5 / rate[(latency == 0) & (tc == 0)]
    c = _c_stability_verdicts(rt, np.column_stack([kp, kv, ki, rate, cutoff, delay, latency, tc]))
    py, margin = np.zeros(n, bool), np.zeros(n)
    for i in range(n):
        cfg = ctl.ControllerConfig(rate_hz=rate[i], velocity_cutoff_hz=cutoff[i] or None,
                                   delay_ticks=int(delay[i]))
        g = ctl.Gains(kp=np.full(2, kp[i]), kv=np.full(2, kv[i]), ki=np.full(2, ki[i]))
        py[i] = stability.joints_stable_with_drive(g, cfg, latency[i], tc[i])[0] and (
            ki[i] < kv[i] * kp[i])
        margin[i] = abs(stability.drive_decay_margin(kp[i], kv[i], ki[i], cfg.dt,
                                                     cfg.filter_coefficient, cfg.delay_ticks,
                                                     latency[i] / cfg.dt, tc[i]))
    assert 0.2 < py.mean() < 0.8
    clear = margin > 1e-10 * 2 / rate  # |z|^2 - 1 against the bound, relative to 2 dt
    assert clear.mean() > 0.99
    assert np.array_equal(c[clear], py[clear]), np.flatnonzero(c[clear] != py[clear])[:10]


def test_latency_that_destabilises_the_gains_is_refused_by_check_and_export(build, tmp_path):
    """Issue 19: the same gain set, stable without latency and unstable with 0.9 of a tick of
    it, is refused by fivebar-rt check (C) and the writer of fivebar export (Python) with the
    same code; without the latency both accept it."""
    from fivebar_jax.model.drive import DriveParams

    _, rt = build
    params = gfm.read_gain_file(VALID).params
    gains = ctl.Gains(kp=jnp.array([100.0, 100.0]), kv=jnp.array([1000.0, 500.0]),
                      ki=jnp.array([10.0, 10.0]))
    for latency, code in ((0.0, "FB_OK"), (0.9e-3, "FB_ERR_SAMPLED_DATA_UNSTABLE")):
        p = params.replace(drive=DriveParams(latency=np.asarray(latency)))
        sections = gfm.gain_file_sections(gfm.GainFile(
            params=p, gains=gains, config=ctl.ControllerConfig(), limits=gfm.Limits(),
            provenance={}))
        path = tmp_path / f"latency_{latency}.toml"
        path.write_text(gfm.render_sections(gfm.SCHEMA, sections))  # not validated
        assert _c_check(rt, path) == code
        if code == "FB_OK":
            gfm.make_gain_file(p, gains)
        else:
            with pytest.raises(gfm.GainFileError) as info:
                gfm.make_gain_file(p, gains)
            assert info.value.code == code


def test_runtime_checks_the_robot_and_refuses_fifos(build, tmp_path):
    import os

    _, rt = build
    robot = tmp_path / "robot.toml"
    gf = gfm.read_gain_file(VALID)
    gfm.write_robot_file(robot, gf.params, name=gf.robot_name)
    run = lambda *a: subprocess.run([str(rt), *a], capture_output=True, text=True,  # noqa
                                    timeout=10)
    assert run("check", "--gains", str(VALID), "--robot", str(robot)).returncode == 0
    gfm.write_robot_file(robot, gf.params, name="another-robot")
    proc = run("check", "--gains", str(VALID), "--robot", str(robot))
    assert proc.returncode == gfm.ERROR_CODES["FB_ERR_WRONG_ROBOT"], proc.stdout
    proc = run("run", "--gains", str(VALID), "--robot", str(robot), "--fast", "--duration", "0.1")
    assert proc.returncode == 2 and "FB_ERR_WRONG_ROBOT" in proc.stderr
    proc = run("run", "--gains", str(VALID), "--backend", "epos2", "--duration", "0.1")
    assert proc.returncode == 2 and "--robot" in proc.stderr
    fifo = tmp_path / "gains.toml"
    os.mkfifo(fifo)
    proc = run("check", "--gains", str(fifo))  # no writer: a blocking open would hang here
    assert proc.returncode == gfm.ERROR_CODES["FB_ERR_NOT_REGULAR_FILE"], proc.stdout
    proc = run("check", "--gains", str(tmp_path))
    assert proc.returncode == gfm.ERROR_CODES["FB_ERR_NOT_REGULAR_FILE"], proc.stdout


def test_generated_c_header_compiles_and_equals_the_file(build, tmp_path, gain_file):
    d, _ = build
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    gfm.write_c_header(tmp_path / "gains.h", gain_file)
    (tmp_path / "main.c").write_text(r'''
#include <stdio.h>
#include <string.h>
#include "gains.h"
int main(int argc, char **argv) {
    fb_gain_file f;
    fb_error e;
    (void)argc;
    if (fb_validate_gain_file(&FIVEBAR_GAINS, &e) != FB_OK) {
        printf("invalid: %s\n", e.message);
        return 1;
    }
    if (fb_load_gain_file(argv[1], &f, &e) != FB_OK) {
        printf("load: %s\n", e.message);
        return 1;
    }
    printf("%s %.17g %.17g\n", memcmp(&f, &FIVEBAR_GAINS, sizeof f) == 0 ? "same" : "different",
           FB_RATED_TORQUE_NM, FB_RATED_VELOCITY_RAD_S);
    return 0;
}
''')
    exe = tmp_path / "main"
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    f"-I{SRC / 'include'}", f"-I{tmp_path}", str(tmp_path / "main.c"),
                    str(d / "libfivebar.a"), "-lm", "-o", str(exe)], check=True, timeout=60)
    out = subprocess.run([str(exe), str(VALID)], capture_output=True, text=True, timeout=10)
    assert out.returncode == 0, out.stdout
    same, torque, velocity = out.stdout.split()
    assert same == "same"
    assert float(torque) == gfm.RATED_TORQUE_NM and float(velocity) == gfm.RATED_VELOCITY_RAD_S


# ---- sanitizers and fuzzing ------------------------------------------------------------------

@pytest.fixture(scope="module")
def sanitized_build(tmp_path_factory):
    d = tmp_path_factory.mktemp("rt-asan")
    runner.build_runtime(d, build_type="Debug", sanitize=True)
    return d


def test_ctest_clean_under_address_and_undefined_sanitizers(sanitized_build, gain_file):
    d = sanitized_build
    proc = subprocess.run(["ctest", "--test-dir", str(d), "--output-on-failure"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert "100% tests passed" in proc.stdout
    # the eval path too, on states of every branch
    states = _random_states(gain_file.params, 2000, np.random.default_rng(11))
    out = runner.eval_torques(d / "fivebar-rt", VALID, np.column_stack(states))
    assert np.all(np.isfinite(out))


def test_random_mutation_smoke_of_the_loader(sanitized_build, tmp_path_factory):
    """Not fuzzing (no coverage feedback): the self-contained random-mutation driver under
    ASan + UBSan for 10 s, seeded with the corpus, so that a build without clang still runs
    the loader on many malformed inputs. The fuzz tests below are the libFuzzer runs."""
    seeds = tmp_path_factory.mktemp("smoke-corpus")
    for f in CORPUS.glob("*.toml"):
        shutil.copy(f, seeds)
    proc = subprocess.run([str(sanitized_build / "fuzz_loader_random"), "-seconds=10",
                           str(seeds)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    assert int(re.search(r"Done (\d+) runs", proc.stdout).group(1)) > 1000


@pytest.fixture(scope="module")
def libfuzzer_build(tmp_path_factory):
    """The libFuzzer targets (clang + its runtime, libclang-rt-*-dev on Debian). Without them
    the fuzz tests do not pass silently: they fail when FIVEBAR_REQUIRE_LIBFUZZER=1 (.ci/run
    sets it), else they are skipped with a warning that says the real fuzzer did not run."""
    import os
    import warnings

    why = None
    if not shutil.which("clang"):
        why = "clang not found"
    else:
        d = tmp_path_factory.mktemp("rt-fuzz")
        try:
            runner.build_runtime(d, fuzz=True, compiler="clang")
            return d
        except runner.RuntimeBuildError as exc:
            why = f"the libFuzzer build failed ({str(exc).splitlines()[0]})"
    message = (f"THE REAL FUZZER DID NOT RUN: {why}; install clang and libclang-rt-14-dev "
               "(.ci/run does)")
    if os.environ.get("FIVEBAR_REQUIRE_LIBFUZZER") == "1":
        pytest.fail(message)
    warnings.warn(message)
    pytest.skip(message)


def _libfuzzer(build_dir, target, seeds, seconds, record_property, extra=()):
    # libFuzzer's RSS limit reads getrusage's peak RSS, which on Linux starts at this (pytest,
    # JAX) process's peak when spawned from it: a per-malloc limit instead
    cmd = [str(build_dir / target), f"-max_total_time={seconds}", "-max_len=70000",
           "-rss_limit_mb=0", "-malloc_limit_mb=512", f"-artifact_prefix={build_dir}/",
           "-print_final_stats=1", *extra, str(seeds)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    runs = int(re.search(r"Done (\d+) runs", proc.stdout + proc.stderr).group(1))
    assert runs > 10_000
    record_property(f"{target}_executions", runs)
    print(f"\nlibFuzzer {target}: {runs} executions in {seconds} s, no crash")


def test_fuzz_the_loader_with_libfuzzer(libfuzzer_build, tmp_path_factory, record_property):
    """libFuzzer + ASan + UBSan on fb_parse_gain_file / fb_parse_plant_file for 30 s, seeded
    with the corpus, with the dictionary generated from the spec."""
    seeds = tmp_path_factory.mktemp("fuzz-corpus")
    for f in CORPUS.glob("*.toml"):
        shutil.copy(f, seeds)
    _libfuzzer(libfuzzer_build, "fuzz_loader", seeds, 30, record_property,
               [f"-dict={SRC / 'fuzz' / 'gainfile.dict'}"])


def test_fuzz_eval_csv_with_libfuzzer(libfuzzer_build, tmp_path_factory, record_property):
    """libFuzzer + ASan + UBSan on eval's CSV rows and the torque they give, 30 s."""
    seeds = tmp_path_factory.mktemp("fuzz-eval")
    for f in (SRC / "fuzz" / "seeds_eval").iterdir():
        shutil.copy(f, seeds)
    _libfuzzer(libfuzzer_build, "fuzz_eval_csv", seeds, 30, record_property)


# ---- the runtime's monitors, each with its fault injected in the simulated robot ------------

def _inject(build, tmp_path, *args, duration=4.0):
    d, _ = build
    res = runner.run_simulated(VALID, duration, d, out_dir=tmp_path, fast=True,
                               extra_args=list(args))
    log, truth = runner.read_csv(res["log"]), runner.read_csv(res["truth"])
    return res, log, truth


def _tau(log):
    return np.column_stack([log["tau2"], log["tau5"]])


def test_blocked_robot_faults_within_0_2_s(build, tmp_path):
    """Issue 19: a blocked robot got 2.5 s of full torque. Now: stuck_encoder (saturated torque
    without measured motion) latches within limits.stuck_encoder_time, then zero torque."""
    res, log, _ = _inject(build, tmp_path, "--block-at", "1500")
    assert res["returncode"] == 1 and res["fault"] == "stuck_encoder"
    assert 1500 < res["fault_tick"] <= 1500 + 200
    tau = _tau(log)
    at_limit = np.abs(tau[1500:]) >= 1.7 * (1 - 1e-9)
    assert at_limit.sum(axis=0).max() <= 0.2 * 1000  # ticks of full torque after the block
    assert np.all(tau[-1] == 0) and res["stopped_tick"] == res["fault_tick"]


def test_frozen_encoder_faults_before_the_robot_runs_away(build, tmp_path):
    res, log, truth = _inject(build, tmp_path, "--freeze-encoder-at", "1500")
    assert res["fault"] == "stuck_encoder" and res["fault_tick"] - 1500 <= 200
    moved = np.abs(np.column_stack([truth["theta2"], truth["theta5"]])[res["fault_tick"]]
                   - np.column_stack([truth["theta2"], truth["theta5"]])[1500])
    assert moved.max() < 0.03  # rad the robot moved, unseen, before the torque went to zero
    assert np.all(_tau(log)[-1] == 0)


def test_reference_jump_latches_the_reference_fault_and_holds(build, tmp_path):
    """A 0.3 rad jump of the reference mid-run (after the pre-run check) saturated 654 ticks
    before; now the reference monitor latches `reference` at the jump, and since the path can
    no longer be trusted the controlled stop decelerates each joint from its measured velocity,
    holds (hold_time 1 s), then zero torque."""
    res, log, truth = _inject(build, tmp_path, "--reference-jump-at", "1500:0.3")
    assert res["fault"] == "reference" and res["fault_tick"] == 1500
    assert res["stop_mode"] == "hold" and res["stop_tick"] == 1500
    assert res["stop_kind"] == "joints"
    lim = gfm.read_gain_file(VALID).limits
    w = np.column_stack([truth["omega2"], truth["omega5"]])
    rest = np.max(np.abs(w[1500]) / np.asarray(lim.stop_deceleration))  # [s], about
    assert 1000 <= res["stopped_tick"] - 1500 <= 1000 + rest * 1000 + 5
    tau = _tau(log)
    end = res["stopped_tick"]
    assert np.abs(tau[1501:end]).max() > 0  # holding against gravity, not unpowered
    assert np.all(tau[-1] == 0)
    th = np.column_stack([truth["theta2"], truth["theta5"]])
    assert np.abs(w[end - 100:end]).max() < 2 * np.pi / 132000 / 1e-3  # under a count a tick
    assert np.abs(th[end - 1] - th[end - 500]).max() < 1e-3  # and held there
    sat = np.abs(tau[1500:end]) >= 1.7 * (1 - 1e-9)
    assert sat.sum() < 100


def _path_deviation(truth, params, circle):
    """Distance [m] of the true end effector from the circle, per row."""
    th = jnp.asarray(np.column_stack([truth["theta2"], truth["theta5"]]))
    xy = np.asarray(jax.vmap(lambda t: kin.forward_kinematics(params, t))(th))
    center, radius = np.asarray(circle[:2]), 0.5 * circle[2]
    return np.abs(np.linalg.norm(xy - center, axis=1) - radius)


def test_overrun_stops_along_the_path_to_rest_then_holds(build, tmp_path):
    """Issue 19: a fault with trustworthy sensing (here the overrun watchdog) decelerates along
    the reference's path (its time scaled from speed 1 to rest over 1.5 max |omega_ref| /
    stop_deceleration), then holds (CTC at rest) for hold_time, then zero torque; the fault is
    latched and named. On a 1.5 s circle (about 1.5 rad/s at the joints) the end effector stays
    within 1 mm of the circle during the stop (the ten late ticks put the robot ten ticks ahead
    of its reference, which the gains pull back slowly); the per-joint deceleration of before,
    from the same state, cuts across the circle by far more."""
    circle = (0.0775, 0.35, 0.1)
    res, log, truth = _inject(build, tmp_path, "--circle-period", "1.5",
                              "--miss-deadlines-at", "1500:10")
    gf = gfm.read_gain_file(VALID)
    assert res["returncode"] == 1 and res["fault"] == "overrun"
    assert "fault at tick %d: overrun (controlled stop along the path" % res["fault_tick"] in \
        res["stderr"]
    assert res["stop_kind"] == "path" and res["stop_tick"] == res["fault_tick"]
    k0, end = res["stop_tick"], res["stopped_tick"]
    rest = _check_stop_reference(log, gf, circle, k0, end, hold=True)
    dev = _path_deviation(truth, gf.params, circle)
    assert dev[k0:end].max() < 1e-3, dev[k0:end].max()
    w = np.column_stack([truth["omega2"], truth["omega5"]])
    assert np.abs(w[rest + 200:end]).max() < 2 * np.pi / 132000 / 1e-3  # at rest: under a count
    tau = _tau(log)
    assert np.abs(tau[rest:end]).max() > 0 and np.all(tau[end:] == 0)  # held, then zero
    assert (np.abs(tau[k0:end]) >= 1.7 * (1 - 1e-9)).sum() == 0  # within the torque limit
    per_joint = _joint_stop_deviation(truth, gf, k0, circle)
    assert per_joint > 5 * dev[k0:end].max(), (per_joint, dev[k0:end].max())


def test_tracking_error_stops_along_the_path(build, tmp_path):
    """A payload the model lacks and a tight tracking_error_limit (3 mrad): tracking_error
    latches, the stop follows the circle's path (slowed to rest), holds, then zero torque."""
    d, _ = build
    circle = (0.0775, 0.35, 0.1)
    gf = gfm.read_gain_file(VALID)
    path = tmp_path / "tight.toml"
    gfm.write_gain_file(path, dataclasses.replace(
        gf, limits=dataclasses.replace(gf.limits, tracking_error_limit=(3e-3, 3e-3))))
    res = runner.run_simulated(path, 4.0, d, out_dir=tmp_path, fast=True,
                               extra_args=["--circle-period", "1.5", "--payload", "0.1"])
    log = runner.read_csv(res["log"])
    assert res["fault"] == "tracking_error" and res["stop_kind"] == "path"
    assert "fault at tick %d: tracking_error" % res["fault_tick"] in res["stderr"]
    _check_stop_reference(log, gf, circle, res["stop_tick"], res["stopped_tick"], hold=True)
    assert np.all(_tau(log)[res["stopped_tick"]:] == 0)


def _check_stop_reference(log, gf, circle, k0, end, hold):
    """The stop's reference (logged): on the circle, slowed from the reference's speed to rest
    over 1.5 max |omega_ref| / stop_deceleration, never faster than stop_deceleration along the
    path, then at rest (for hold_time when holding). Returns the tick it is at rest from."""
    ref_w = np.column_stack([log["omega2_ref"], log["omega5_ref"]])
    ref_a = np.column_stack([log["alpha2_ref"], log["alpha5_ref"]])
    duration = 1.5 * np.max(np.abs(ref_w[k0]) / np.asarray(gf.limits.stop_deceleration))
    assert duration > 0.01  # a deceleration, not a step to rest
    rest = k0 + int(np.ceil(duration * 1000))
    assert abs(end - (rest + (1000 * gf.limits.hold_time if hold else 0))) <= 2
    ref = {"theta2": log["theta2_ref"], "theta5": log["theta5_ref"]}
    assert _path_deviation(ref, gf.params, circle)[k0:end].max() < 1e-9
    speed = np.linalg.norm(ref_w, axis=1)
    assert np.all(np.diff(speed[k0 + 1:rest + 1]) <= 1e-9)  # slowing down all the way
    if hold:
        assert np.all(ref_w[rest + 1:end] == 0.0) and np.all(ref_a[rest + 1:end] == 0.0)
    return rest


def _joint_stop_deviation(truth, gf, k0, circle):
    """Largest distance from the circle of the per-joint stop's reference (each joint at
    stop_deceleration from the true state at k0): what the stop followed before."""
    th0 = np.array([truth["theta2"][k0], truth["theta5"][k0]])
    w0 = np.array([truth["omega2"][k0], truth["omega5"][k0]])
    dec = np.asarray(gf.limits.stop_deceleration)
    t = np.linspace(0.0, np.max(np.abs(w0) / dec), 200)[:, None]
    tr_ = np.minimum(t, np.abs(w0) / dec)
    th = th0 + w0 * tr_ - 0.5 * np.sign(w0) * dec * tr_**2
    return _path_deviation({"theta2": th[:, 0], "theta5": th[:, 1]}, gf.params, circle).max()


def test_stop_mode_zero_decelerates_along_the_path_then_zeroes(build, tmp_path):
    """limits.stop_mode = 0: the same deceleration along the path, then zero torque at rest
    (no hold)."""
    d, _ = build
    gf = gfm.read_gain_file(VALID)
    path = tmp_path / "zero_mode.toml"
    gfm.write_gain_file(path, dataclasses.replace(
        gf, limits=dataclasses.replace(gf.limits, stop_mode=0)))
    res = runner.run_simulated(path, 4.0, d, out_dir=tmp_path, fast=True,
                               extra_args=["--circle-period", "1.5", "--miss-deadlines-at",
                                           "1500:10"])
    log, truth = runner.read_csv(res["log"]), runner.read_csv(res["truth"])
    assert res["fault"] == "overrun" and res["stop_mode"] == "zero"
    assert res["stop_kind"] == "path"
    k0, end = res["stop_tick"], res["stopped_tick"]
    _check_stop_reference(log, gf, (0.0775, 0.35, 0.1), k0, end, hold=False)
    w = np.column_stack([truth["omega2"], truth["omega5"]])
    assert np.abs(w[end - 1]).max() < 0.05 * np.abs(w[k0]).max()  # at rest (nearly) when zeroed
    assert np.abs(_tau(log)[k0:end - 1]).max() > 0 and np.all(_tau(log)[end:] == 0)


def test_untrustworthy_sensing_zeroes_the_torque_at_once(build, tmp_path):
    """A lost encoder or a failed torque write (the readings or the output cannot be trusted):
    zero torque from the fault's tick, no stop along the path."""
    for args, fault in ((["--lose-encoder-at", "1500"], "encoder_lost"),
                        (["--fail-torque-write-at", "1500"], "torque_write")):
        res, log, _ = _inject(build, tmp_path, "--circle-period", "1.5", *args)
        assert res["fault"] == fault and res["fault_tick"] == 1500
        assert res["stop_kind"] == "none" and res["stopped_tick"] == 1500
        assert np.all(_tau(log)[1500:] == 0)


def test_heavy_payload_latches_saturation_time(build, tmp_path):
    res, log, _ = _inject(build, tmp_path, "--payload", "2.0")
    assert res["fault"] in ("saturation_time", "tracking_error"), res["fault"]
    sat = np.abs(_tau(log)[:res["fault_tick"] + 1]) >= 1.7 * (1 - 1e-9)
    assert sat.sum(axis=0).max() <= 0.1 * 1000 + 1


def test_one_missed_deadline_does_not_spike_the_velocity_or_torque(build, tmp_path):
    """The tick after a missed deadline divides the encoder difference by the measured two
    periods, not the nominal one (which doubled the velocity estimate and sent the torque to
    the limit)."""
    res, log, truth = _inject(build, tmp_path, "--miss-deadlines-at", "1500:1")
    assert res["fault"] == "none" and res["loop"]["late_ticks"] == 1
    est = np.column_stack([log["omega2"], log["omega5"]])[1501]
    # the true mean velocity over the two periods the estimate spans
    th = np.column_stack([truth["theta2"], truth["theta5"]])
    mean = (th[1501] - th[1500]) / 0.002
    np.testing.assert_allclose(est, mean, rtol=0.05, atol=2 * np.pi / 132000 / 0.002)
    tau = np.abs(_tau(log))
    assert tau[1498:1510].max() <= 1.2 * tau[1000:1490].max()


def test_consecutive_overruns_latch_the_overrun_fault(build, tmp_path):
    res, log, _ = _inject(build, tmp_path, "--miss-deadlines-at", "1500:10")
    limit = gfm.read_gain_file(VALID).limits.overrun_limit
    assert res["fault"] == "overrun" and res["fault_tick"] == 1500 + limit
    assert res["stop_tick"] == res["fault_tick"] and np.all(_tau(log)[-1] == 0)


def test_failed_torque_write_latches(build, tmp_path):
    res, log, _ = _inject(build, tmp_path, "--fail-torque-write-at", "1500")
    assert res["fault"] == "torque_write" and res["fault_tick"] == 1500
    assert res["ticks_run"] == 1501 and np.all(_tau(log)[-1] == 0)


def test_a_normal_run_trips_no_monitor(build, tmp_path):
    res, _, _ = _inject(build, tmp_path, duration=10.0)
    assert res["returncode"] == 0 and res["fault"] == "none" and res["ticks_run"] == 10_000


@pytest.mark.parametrize("circle, why", [
    (["--circle-center", "0.0775,0.45"], "singularity"),  # partly beyond the reach
    (["--circle-center", "0.0775,0.60"], "not reachable"),
    (["--circle-diameter", "0.25"], "max_velocity"),
])
def test_reference_outside_the_workspace_is_refused_before_moving(build, tmp_path, circle, why):
    _, rt = build
    log = tmp_path / "run.csv"
    proc = subprocess.run([str(rt), "run", "--gains", str(VALID), "--fast", "--duration", "4",
                           "--log", str(log), *circle], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and why in proc.stderr and "nothing moved" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not log.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary files left either


def test_reference_table_with_a_jump_is_refused_before_moving(build, tmp_path):
    _, rt = build
    gf = gfm.read_gain_file(VALID)
    traj = tr.circle(gf.params, tr.ticks(2.0))
    th = np.asarray(traj.theta).copy()
    th[1000:, 0] += 0.3
    ref = runner.write_reference_csv(tmp_path / "ref.csv", (th, traj.omega, traj.alpha))
    proc = subprocess.run([str(rt), "run", "--gains", str(VALID), "--fast", "--reference", ref],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "tick 1000" in proc.stderr and "jumps" in proc.stderr


def test_sigint_exits_130_after_the_controlled_stop(build, tmp_path):
    import signal
    import time

    _, rt = build
    log = tmp_path / "run.csv"
    proc = subprocess.Popen([str(rt), "run", "--gains", str(VALID), "--duration", "10",
                             "--no-rt", "--log", str(log)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err
    stats = json.loads((tmp_path / "run.json").read_text())
    assert stats["interrupted"] and stats["stop_kind"] == "path"
    data = runner.read_csv(log)
    tau = np.column_stack([data["tau2"], data["tau5"]])
    w_ref = np.column_stack([data["omega2_ref"], data["omega5_ref"]])
    # along the circle to rest (1.5 max |omega_ref| / stop_deceleration), then the 1 s hold
    decel = 1.5 * np.max(np.abs(w_ref[stats["stop_tick"]])
                         / np.asarray(gfm.read_gain_file(VALID).limits.stop_deceleration))
    assert abs(stats["stopped_tick"] - stats["stop_tick"] - 1000 - 1000 * decel) <= 2
    assert np.all(tau[-1] == 0) and np.abs(tau[-2]).max() > 0  # held until the end
    assert np.all(w_ref[-100:] == 0)  # the stop's reference came to rest


# ---- fivebar-rt command line --------------------------------------------------------------

def test_log_named_json_keeps_its_log(build, tmp_path):
    _, rt = build
    log = tmp_path / "out.json"
    proc = subprocess.run([str(rt), "run", "--gains", str(VALID), "--fast", "--duration", "0.5",
                           "--log", str(log)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert log.read_text().startswith("# fivebar-rt run")  # the CSV log, not the statistics
    assert json.loads((tmp_path / "out.stats.json").read_text())["ticks_run"] == 500


@pytest.mark.parametrize("args, needle", [
    (["--log", "/nonexistent/x.csv"], "/nonexistent/x.csv: cannot create"),
    (["--substeps", "5abc"], "--substeps"),
    (["--substeps", "0"], "--substeps"),
    (["--priority", "49x"], "--priority"),
    (["--lose-encoder-at", "12q"], "--lose-encoder-at"),
])
def test_bad_run_options_fail_before_the_run(build, tmp_path, args, needle):
    _, rt = build
    proc = subprocess.run([str(rt), "run", "--gains", str(VALID), "--duration", "10", *args],
                          capture_output=True, text=True, timeout=5)  # 10 s if it ran
    assert proc.returncode == 2 and needle in proc.stderr and "ticks at" not in proc.stdout


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "1e999"])
def test_eval_refuses_nonfinite_rows(build, bad):
    _, rt = build
    row = ["0.8", "2.1"] + ["0"] * 10
    row[8] = bad
    text = ",".join(runner.EVAL_COLUMNS) + "\n" + ",".join(row) + "\n"
    proc = subprocess.run([str(rt), "eval", "--gains", str(VALID)], input=text,
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 2 and "NaN or inf" in proc.stderr
    assert proc.stdout.strip().splitlines()[1:] == []  # no torque row written


@pytest.mark.parametrize("backend", ["foo", "epos2"])
def test_bad_backend_does_not_leak_under_asan(sanitized_build, tmp_path, backend):
    """LeakSanitizer (on with ASan on Linux) reports any allocation not freed at exit."""
    import os

    robot = tmp_path / "robot.toml"
    gf = gfm.read_gain_file(VALID)
    gfm.write_robot_file(robot, gf.params, name=gf.robot_name)
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=0")
    proc = subprocess.run([str(sanitized_build / "fivebar-rt"), "run", "--gains", str(VALID),
                           "--backend", backend, "--robot", str(robot), "--duration", "1",
                           "--log", str(tmp_path / "run.csv")], capture_output=True, text=True,
                          timeout=60, env=env)
    assert proc.returncode == (2 if backend == "foo" else 3), proc.stderr
    assert "LeakSanitizer" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.toml"]  # no half-written log
