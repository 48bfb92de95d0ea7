"""Closed loop: controller behaviour, batching, dtypes and gradients against finite differences."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import trajectories as tr
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.rollout import rollout, tracking_loss

PAPER = fb.FiveBarParams.paper()
VIRTUAL = fb.FiveBarParams.virtual_robot()


def circle(p=PAPER, seconds=1.0, period=4.0, ramp=0.5):
    return tr.circle(p, tr.ticks(seconds), period=period, ramp=ramp)


def test_perfect_model_error_is_first_order_in_the_sample_time():
    """With the plant's own model, the only errors are the sampling ones (zero-order hold,
    backward-difference velocity): they shrink linearly with the control period."""
    errs = []
    for rate in (1000.0, 4000.0):
        traj = tr.circle(PAPER, tr.ticks(2.0, rate), period=4.0, ramp=0.5)
        cfg = ctl.ControllerConfig(rate_hz=rate, quantize=False)
        _, s = rollout(AnalyticPlant(PAPER, "rk4", 2), PAPER, ctl.Gains.paper_simulation(),
                       traj.reference, cfg)
        assert not bool(s.failed)
        errs.append(float(jnp.max(s.max_error)))
    assert errs[0] < 2e-3
    assert 3.5 < errs[0] / errs[1] < 4.5


def test_step_start_error_decays_like_the_designed_error_dynamics():
    """Robot at rest, reference at full speed: e'' + Kv e' + Kp e = 0 with e(0)=0,
    e'(0) = omega_ref(0): peak error = omega_ref(0) * (exp(r1 t*) - exp(r2 t*)) / (r1 - r2)."""
    traj = circle(seconds=2.0, period=8.0, ramp=0.0)
    cfg = ctl.ControllerConfig(quantize=False)
    trace, s = rollout(AnalyticPlant(PAPER, "rk4", 4), PAPER, ctl.Gains.paper_simulation(),
                       traj.reference, cfg)
    r1, r2 = -5 + np.sqrt(5), -5 - np.sqrt(5)
    t_star = np.log(r2 / r1) / (r1 - r2)
    peak = np.abs(np.asarray(traj.omega[0])) * (np.exp(r1 * t_star) - np.exp(r2 * t_star)) / (
        r1 - r2)
    np.testing.assert_allclose(np.asarray(s.max_error), peak, rtol=0.05)


def test_quantized_encoder_and_velocity_estimate():
    traj = circle(p=VIRTUAL, seconds=1.0)
    cfg = ctl.ControllerConfig(quantize=True)
    trace, _ = rollout(AnalyticPlant(VIRTUAL), VIRTUAL, ctl.Gains.paper_hardware(),
                       traj.reference, cfg)
    q = np.asarray(VIRTUAL.actuators.encoder_resolution)
    counts = np.asarray(trace.theta_measured) / q
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    diffs = np.diff(np.asarray(trace.theta_measured), axis=0) * 1000.0
    np.testing.assert_allclose(np.asarray(trace.omega_estimate)[1:], diffs, atol=1e-9)


def test_velocity_low_pass_filter_is_first_order():
    cfg = ctl.ControllerConfig(quantize=False, velocity_cutoff_hz=50.0)
    a = cfg.filter_coefficient
    state = ctl.init_controller(PAPER, cfg, jnp.zeros(2))
    ramp_theta = 1e-3 * jnp.arange(1, 6)[:, None] * jnp.ones(2)  # constant 1 rad/s
    omegas = []
    for th in ramp_theta:
        state, *_ = ctl.controller_step(PAPER, ctl.Gains.paper_simulation(), cfg, state, th,
                                        th, jnp.zeros(2), jnp.zeros(2))
        omegas.append(float(state.omega[0]))
    np.testing.assert_allclose(omegas, 1.0 - a ** np.arange(1, 6), rtol=1e-12)


def test_saturation_and_anti_windup():
    traj = circle(seconds=1.0, ramp=0.0)
    low = PAPER.replace(actuators=PAPER.actuators.replace(torque_limit=jnp.full(2, 0.2)))
    cfg = ctl.ControllerConfig(quantize=False, integral_limit=10.0)
    gains = ctl.Gains(kp=jnp.full(2, 400.0), kv=jnp.full(2, 40.0), ki=jnp.full(2, 1000.0))
    trace, s = rollout(AnalyticPlant(low), low, gains, traj.reference, cfg)
    assert float(jnp.max(jnp.abs(trace.tau_sat))) <= 0.2 + 1e-15
    assert float(jnp.min(s.saturated_ticks)) > 0
    sat = np.asarray(trace.tau_cmd != trace.tau_sat)
    e = np.asarray(traj.theta - trace.theta_measured)
    di = np.diff(np.asarray(trace.int_e), axis=0)
    wound = sat[:-1] & (np.asarray(trace.tau_cmd)[:-1] * e[1:] > 0)
    assert wound.any()
    assert np.all(di[wound] == 0.0)  # held while pushing into the limit


def test_one_tick_delay_applies_previous_command():
    traj = circle(seconds=0.2)
    cfg = ctl.ControllerConfig(delay_ticks=1)
    trace, _ = rollout(AnalyticPlant(VIRTUAL), VIRTUAL, ctl.Gains.paper_hardware(),
                       traj.reference, cfg)
    np.testing.assert_array_equal(trace.tau_applied[1:], trace.tau_sat[:-1])
    np.testing.assert_array_equal(trace.tau_applied[0], jnp.zeros(2))


def test_euler_and_rk4_converge_to_each_other():
    traj = circle(seconds=0.5)
    cfg = ctl.ControllerConfig(quantize=False)
    g = ctl.Gains.paper_hardware()
    ref, _ = rollout(AnalyticPlant(VIRTUAL, "rk4", 8), VIRTUAL, g, traj.reference, cfg)
    errs = []
    for n in (1, 4, 16):
        tr_e, _ = rollout(AnalyticPlant(VIRTUAL, "euler", n), VIRTUAL, g, traj.reference, cfg)
        errs.append(float(jnp.max(jnp.abs(tr_e.theta - ref.theta))))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-6


def test_vmap_over_states_params_gains_and_trajectories():
    cfg = ctl.ControllerConfig()
    periods = jnp.array([3.0, 4.0, 6.0])
    trajs = jax.vmap(lambda T: tr.circle(PAPER, tr.ticks(0.3), period=T, ramp=0.2))(periods)
    masses = jnp.array([0.0, 0.1, 0.2])
    kps = jnp.array([50.0, 100.0, 200.0])
    offsets = jnp.array([0.0, 1e-3, -2e-3])

    def one(traj_ref, m, kp, off):
        plant = AnalyticPlant(VIRTUAL.replace(payload_mass=m))
        g = ctl.Gains(kp=jnp.full(2, kp), kv=jnp.full(2, 30.0), ki=jnp.zeros(2))
        return rollout(plant, VIRTUAL, g, traj_ref, cfg, theta0=traj_ref[0][0] + off,
                       record=False)[1].rms_error

    batched = jax.jit(jax.vmap(one))(trajs.reference, masses, kps, offsets)
    for i in range(3):
        ref_i = jax.tree_util.tree_map(lambda x: x[i], trajs.reference)
        np.testing.assert_allclose(batched[i], one(ref_i, masses[i], kps[i], offsets[i]),
                                   rtol=1e-12)


def test_record_false_summary_equals_recorded_trace():
    traj = circle(p=VIRTUAL, seconds=0.5)
    args = (AnalyticPlant(VIRTUAL), VIRTUAL, ctl.Gains.paper_hardware(), traj.reference)
    trace, s_full = rollout(*args)
    none, s = rollout(*args, record=False)
    assert none is None
    np.testing.assert_allclose(s.rms_error, jnp.sqrt(jnp.mean((traj.theta - trace.theta) ** 2,
                                                             0)), rtol=1e-12)
    np.testing.assert_allclose(s.max_tau, jnp.max(jnp.abs(trace.tau_applied), 0))
    np.testing.assert_allclose(s.sse, s_full.sse)


def test_float32_rollout_close_to_float64():
    traj = circle(p=VIRTUAL, seconds=0.5)
    cfg = ctl.ControllerConfig(quantize=False)
    g = ctl.Gains.paper_hardware()
    t64, _ = rollout(AnalyticPlant(VIRTUAL), VIRTUAL, g, traj.reference, cfg)
    v32 = VIRTUAL.astype(jnp.float32)
    ref32 = tuple(x.astype(jnp.float32) for x in traj.reference)
    g32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), g)
    t32, _ = rollout(AnalyticPlant(v32), v32, g32, ref32, cfg)
    assert t32.theta.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(t32.theta - t64.theta))) < 1e-4


GRAD_TRAJ = circle(p=VIRTUAL, seconds=0.4)
GRAD_GAINS = ctl.Gains(kp=jnp.array([80.0, 120.0]), kv=jnp.array([20.0, 25.0]),
                       ki=jnp.array([10.0, 5.0]))
GRAD_MODEL = VIRTUAL.replace(actuators=VIRTUAL.actuators.replace(
    armature=jnp.array([0.012, 0.016])))


@jax.jit
def grad_loss(gains, plant_p, model_p):
    """Tracking loss of a short circle from a perturbed start, no quantisation/saturation
    (both are piecewise constant: finite differences of them say nothing)."""
    cfg = ctl.ControllerConfig(quantize=False, saturate=False)
    trace, _ = rollout(AnalyticPlant(plant_p, "rk4", 1), model_p, gains, GRAD_TRAJ.reference,
                       cfg, theta0=GRAD_TRAJ.theta[0] + jnp.array([2e-3, -1e-3]))
    return tracking_loss(trace, GRAD_TRAJ.reference, tau_weight=1e-3)


def _check_against_central_differences(f, x0, grad, rel_step=1e-4):
    """Every entry of grad (pytree like x0) against central differences of f."""
    leaves, treedef = jax.tree_util.tree_flatten(x0)
    g_leaves = treedef.flatten_up_to(grad)
    for k, (leaf, g) in enumerate(zip(leaves, g_leaves)):
        for j in range(leaf.shape[0]):
            eps = rel_step * float(leaf[j])

            def at(delta):
                new = list(leaves)
                new[k] = jnp.asarray(leaf).at[j].add(delta)
                return f(jax.tree_util.tree_unflatten(treedef, new))

            fd = (at(eps) - at(-eps)) / (2 * eps)
            np.testing.assert_allclose(g[j], fd, rtol=1e-5, err_msg=f"leaf {k} entry {j}")


@pytest.mark.slow
def test_grad_wrt_gains_matches_finite_differences():
    grad = jax.grad(grad_loss)(GRAD_GAINS, VIRTUAL, GRAD_MODEL)
    _check_against_central_differences(lambda g: grad_loss(g, VIRTUAL, GRAD_MODEL),
                                        GRAD_GAINS, grad)


@pytest.mark.slow
def test_grad_wrt_armature_and_friction_matches_finite_differences():
    """Plant armature, viscous and Coulomb (what identification fits) and the controller
    model's armature and viscous (what it feeds forward)."""
    fields = ("armature", "viscous", "coulomb")

    def with_plant(x):
        return VIRTUAL.replace(actuators=VIRTUAL.actuators.replace(**x))

    def with_model(x):
        return GRAD_MODEL.replace(actuators=GRAD_MODEL.actuators.replace(**x))

    def f(x):
        return grad_loss(GRAD_GAINS, with_plant(x["plant"]), with_model(x["model"]))

    x0 = {"plant": {k: getattr(VIRTUAL.actuators, k) for k in fields},
          "model": {k: getattr(GRAD_MODEL.actuators, k) for k in fields[:2]}}
    _check_against_central_differences(f, x0, jax.grad(f)(x0))


def test_batched_summary_metrics_and_unclosable_loop_is_a_failure():
    traj = circle(p=VIRTUAL, seconds=0.1)
    offs = jnp.array([[0.0, 0.0], [1e-3, -1e-3], [2e-3, 0.0]])
    run = jax.vmap(lambda off: rollout(AnalyticPlant(VIRTUAL), VIRTUAL, ctl.Gains.paper_hardware(),
                                       traj.reference, theta0=traj.theta[0] + off,
                                       record=False)[1])
    s = run(offs)
    assert s.rms_error.shape == (3, 2) and s.rms_tau.shape == (3, 2)
    np.testing.assert_allclose(s.rms_error, jnp.sqrt(s.sse / 100.0))
    assert not bool(jnp.any(s.failed))
    # singularity checks against a geometry whose loop cannot close give NaN measures: failed
    short = VIRTUAL.replace(lengths=jnp.array([0.2, 0.15, 0.1, 0.1, 0.15]))
    _, bad = rollout(AnalyticPlant(VIRTUAL), VIRTUAL, ctl.Gains.paper_hardware(),
                     traj.reference, record=False, geometry=short)
    assert bool(bad.failed)


def test_controller_config_json_round_trip():
    cfg = ctl.ControllerConfig(rate_hz=500.0, quantize=False, velocity_cutoff_hz=80.0,
                               delay_ticks=1, integral_limit=0.2, saturate=False)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert ctl.ControllerConfig.from_dict(d) == cfg
    assert ctl.ControllerConfig.from_dict({"delay_ticks": 1}) == ctl.ControllerConfig(
        delay_ticks=1)
    with pytest.raises(ValueError, match=r"unknown controller setting\(s\) \['gain'\]"):
        ctl.ControllerConfig.from_dict({"gain": 2})
    with pytest.raises(ValueError, match="delay_ticks"):
        ctl.ControllerConfig.from_dict({"delay_ticks": 3})
    with pytest.raises(ValueError, match="bad controller setting"):
        ctl.ControllerConfig.from_dict({"rate_hz": "fast"})


def test_quantization_rms_is_the_rounding_error_rms():
    model = fb.FiveBarParams.virtual_robot()
    q = np.asarray(model.actuators.encoder_resolution)
    theta = np.random.default_rng(0).uniform(-3, 3, (200_000, 2))
    reading = np.asarray(ctl.quantize(model, jnp.asarray(theta)))
    per_joint = np.sqrt(np.mean((reading - theta) ** 2, axis=0))
    np.testing.assert_allclose(per_joint, q / np.sqrt(12.0), rtol=1e-2)
    assert ctl.quantization_rms(model) == pytest.approx(float(np.mean(per_joint)), rel=1e-2)


def test_clamp_is_clip_with_a_unit_derivative_inside():
    x = jnp.asarray([-2.0, -1.0, -0.3, 0.0, 0.7, 1.0, 3.0, jnp.nan])
    np.testing.assert_array_equal(ctl.clamp(x, -1.0, 1.0), jnp.clip(x, -1.0, 1.0))
    slope = jax.vmap(jax.grad(lambda v: ctl.clamp(v, -1.0, 1.0)))(x[:-1])
    np.testing.assert_array_equal(slope, [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0])
    # the bound's own derivative where it binds (a saturating torque limit is identified)
    d_hi = jax.vmap(jax.grad(lambda v, hi: ctl.clamp(v, -hi, hi), argnums=1), (0, None))(
        x[:-1], 1.0)
    np.testing.assert_array_equal(d_hi, [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
