"""The drive plant (latency, current loop, compliant backlashed transmission) against MuJoCo's
model of the same robot (rotor bodies, fixed tendons with a springlength dead band,
filterexact actuators), and its special cases against the rigid plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import fivebar_jax as fb  # noqa: E402
from fivebar_jax.control import ctc  # noqa: E402
from fivebar_jax.control import trajectories as tr  # noqa: E402
from fivebar_jax.io.params_json import params_from_dict, params_to_dict  # noqa: E402
from fivebar_jax.model import drive as drv  # noqa: E402
from fivebar_jax.model import kinematics as kin  # noqa: E402
from fivebar_jax.sim.plants import mjcf  # noqa: E402
from fivebar_jax.sim.plants.analytic import AnalyticPlant  # noqa: E402
from fivebar_jax.sim.plants.drive import (  # noqa: E402
    DrivePlant,
    DriveState,
    LatencyPlant,
    make_plant,
)
from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant  # noqa: E402
from fivebar_jax.sim.rollout import rollout  # noqa: E402


def compliant_robot(coulomb=False, current_time_constant=2e-4, encoder="motor"):
    """The virtual robot behind a soft, backlashed gear (no Coulomb friction by default:
    MuJoCo's is a constraint, ours a smoothed tanh)."""
    p = fb.FiveBarParams.virtual_robot()
    a = p.actuators
    if not coulomb:
        p = p.replace(actuators=a.replace(coulomb=np.zeros(2)))
    return p.replace(drive=drv.DriveParams(
        latency=np.asarray(3e-4), current_time_constant=np.full(2, current_time_constant),
        stiffness=np.array([1500.0, 1100.0]), damping=np.array([0.25, 0.2]),
        backlash=np.array([0.004, 0.003]), transmission="compliant", encoder=encoder))


def random_states(p, n, seed=0):
    rng = np.random.default_rng(seed)
    th, _ = kin.sample_states(p, n, seed=seed)
    w = rng.uniform(-2, 2, (n, 2))
    twist = rng.uniform(-0.006, 0.006, (n, 2))  # within and beyond the dead band
    rotor_rate = w + rng.uniform(-1, 1, (n, 2))
    tau = rng.uniform(-1.5, 1.5, (n, 2))
    return np.asarray(th), w, np.asarray(th) + twist, rotor_rate, tau


def test_transmission_torque_equals_mujoco_tendon_forces():
    p = compliant_robot()
    model = mjcf.mj_model(p)
    import mujoco

    d = mujoco.MjData(model)
    th, w, rotor, rotor_rate, _ = random_states(p, 200)
    ours = np.asarray(drv.transmission_torque(p.drive, rotor - th, rotor_rate - w))
    for k in range(len(th)):
        qpos, qvel = mjcf.drive_qpos_qvel(p, th[k], w[k], rotor[k], rotor_rate[k])
        d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
        mujoco.mj_forward(model, d)
        # MuJoCo's tendon force k dz(L) + c dL/dt, L = rotor - link, and what it and the
        # rotor's damping give the rotor joints
        spring = np.array([model.tendon_stiffness[j] * _dead(d.ten_length[j],
                                                             model.tendon_lengthspring[j])
                           for j in range(2)])
        tendon_force = spring + model.tendon_damping * d.ten_velocity
        np.testing.assert_allclose(tendon_force, ours[k], rtol=1e-12, atol=1e-13)
        rotor_passive = d.qfrc_passive[list(mjcf.ROTOR_DOFS)]
        viscous = np.asarray(p.actuators.viscous) * qvel[4:6]
        np.testing.assert_allclose(rotor_passive, -ours[k] - viscous, rtol=1e-10, atol=1e-12)


def _dead(length, band):
    lo, hi = band
    return length - hi if length > hi else (length - lo if length < lo else 0.0)


def test_dead_band_hard_and_smooth():
    x = jnp.linspace(-0.01, 0.01, 401)
    hard = drv.dead_band(x, 0.002)
    assert jnp.all(hard[jnp.abs(x) <= 0.002] == 0)
    np.testing.assert_allclose(hard[x > 0.002], x[x > 0.002] - 0.002, atol=1e-15)
    smooth = drv.dead_band(x, 0.002, smoothing=1e-4)
    assert float(jnp.max(jnp.abs(smooth - hard))) <= 1e-4 * np.log(2) + 1e-15
    np.testing.assert_allclose(drv.dead_band(x, 0.0, smoothing=1e-3), x, atol=1e-15)
    g = jax.vmap(jax.grad(lambda v: drv.dead_band(v, 0.002, 1e-4)))(x)
    assert jnp.all(jnp.isfinite(g)) and jnp.all((g >= 0) & (g <= 1))


def test_drive_accelerations_equal_mujoco_forward_dynamics():
    """Rotor accelerations exactly (no constraint acts on the rotors), link accelerations to
    the softness of MuJoCo's loop constraint."""
    import mujoco

    p = compliant_robot(current_time_constant=0.0)
    model = mjcf.mj_model(p, timestep=1e-4)
    d = mujoco.MjData(model)
    plant = DrivePlant(p)
    th, w, rotor, rotor_rate, tau = random_states(p, 100, seed=1)
    worst_link = 0.0
    for k in range(len(th)):
        qpos, qvel = mjcf.drive_qpos_qvel(p, th[k], w[k], rotor[k], rotor_rate[k])
        d.qpos[:], d.qvel[:], d.ctrl[:] = np.asarray(qpos), np.asarray(qvel), tau[k]
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(model, d)
        state = DriveState(theta=jnp.asarray(th[k]), omega=jnp.asarray(w[k]),
                           rotor=jnp.asarray(rotor[k]), rotor_rate=jnp.asarray(rotor_rate[k]),
                           torque=jnp.zeros(2))
        link, rot = plant.accelerations(state, jnp.asarray(tau[k]))
        np.testing.assert_allclose(rot, d.qacc[list(mjcf.ROTOR_DOFS)], rtol=1e-9, atol=1e-9)
        ref = d.qacc[list(mjcf.ACTUATED_DOFS)]
        worst_link = max(worst_link, float(np.max(np.abs(np.asarray(link) - ref))
                                           / (np.max(np.abs(ref)) + 1.0)))
    assert worst_link < 2e-3, worst_link


@pytest.mark.parametrize("integrator,current_loop,encoder", [
    ("rk4", 0.0, "motor"), ("euler", 2e-4, "motor"), ("euler", 2e-4, "link")])
def test_drive_plant_follows_mujoco_over_a_torque_sequence(integrator, current_loop, encoder):
    """Latency + soft backlashed gear (+ current loop), open loop: the JAX plant and MuJoCo's
    C engine stepped with the same torque sequence and the same step (0.05 ms). The current
    loop is compared under Euler, where MuJoCo integrates its filterexact actuator exactly
    (under RK4 it integrates the filter's ODE by RK4: not the same numbers)."""
    p = compliant_robot(current_time_constant=current_loop, encoder=encoder)
    p = p.replace(drive=p.drive.replace(latency=np.asarray(5e-4)))  # two 0.5 ms parts
    dt, ticks = 1e-3, 200
    th0 = kin.inverse_kinematics(p, jnp.asarray(tr.PAPER_CIRCLE_CENTER))
    rng = np.random.default_rng(3)
    g = np.asarray(fb.dynamics_terms(p, th0, jnp.zeros(2))[2])
    taus = jnp.asarray(g + rng.uniform(-0.3, 0.3, (ticks, 2)))  # around gravity hold
    ours = LatencyPlant(DrivePlant(p, integrator, substeps=10), p.drive.latency)
    mj = LatencyPlant(MuJoCoCPlant.create(p, timestep=5e-5, integrator=integrator.upper()
                                          if integrator == "rk4" else "Euler",
                                          euler_damping=False, nthread=1), p.drive.latency)

    def run(plant):
        def tick(s, tau):
            s = plant.step(s, tau, dt)
            return s, (plant.observe(s)[0], plant.encoder_angle(s))

        return jax.lax.scan(tick, plant.init(th0, jnp.zeros(2)), taus)[1]

    (link_j, enc_j), (link_m, enc_m) = jax.jit(run)(ours), run(mj)
    assert float(jnp.max(jnp.abs(link_j - th0))) > 0.005  # it moved
    np.testing.assert_allclose(link_j, link_m, atol=1e-7)
    np.testing.assert_allclose(enc_j, enc_m, atol=1e-7)
    if encoder == "motor":
        assert float(jnp.max(jnp.abs(enc_j - link_j))) > 1e-4  # twist + backlash seen


def test_ideal_drive_is_the_rigid_plant_bit_for_bit():
    p = fb.FiveBarParams.virtual_robot()
    plant = make_plant(p, "rk4", 1)
    assert isinstance(plant, AnalyticPlant)
    traj = tr.circle(p, tr.ticks(1.0), period=4.0)
    _, s1 = rollout(plant, p, ctc.Gains.paper_hardware(), traj.reference)
    _, s0 = rollout(AnalyticPlant(p), p, ctc.Gains.paper_hardware(), traj.reference)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s0)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(s1.sse_encoder, s1.sse)


def test_rigid_drive_without_lag_equals_the_analytic_plant():
    p = fb.FiveBarParams.virtual_robot()
    traj = tr.circle(p, tr.ticks(1.0), period=4.0)
    gains = ctc.Gains.paper_hardware()
    _, s0 = rollout(AnalyticPlant(p, "rk4", 4), p, gains, traj.reference)
    _, s1 = rollout(DrivePlant(p, "rk4", 4), p, gains, traj.reference)
    np.testing.assert_allclose(s1.sse, s0.sse, rtol=1e-9)
    np.testing.assert_allclose(s1.max_tau, s0.max_tau, rtol=1e-9)


def test_latency_of_a_whole_tick_is_the_controllers_tick_delay():
    p = fb.FiveBarParams.virtual_robot()
    traj = tr.circle(p, tr.ticks(1.0), period=4.0)
    gains = ctc.Gains.paper_hardware()
    cfg = ctc.ControllerConfig()
    late = LatencyPlant(AnalyticPlant(p), jnp.asarray(cfg.dt))
    _, s_late = rollout(late, p, gains, traj.reference, cfg)
    _, s_delay = rollout(AnalyticPlant(p), p, gains, traj.reference,
                         cfg.replace(delay_ticks=1))
    np.testing.assert_allclose(s_late.sse, s_delay.sse, rtol=1e-9)
    _, s_none = rollout(LatencyPlant(AnalyticPlant(p), jnp.asarray(0.0)), p, gains,
                        traj.reference, cfg)
    _, s_ref = rollout(AnalyticPlant(p), p, gains, traj.reference, cfg)
    np.testing.assert_allclose(s_none.sse, s_ref.sse, rtol=1e-12)


def test_chatter_and_encoder_error_in_the_summary_match_the_trace():
    p = compliant_robot()
    traj = tr.circle(p, tr.ticks(0.5), period=4.0)
    plant = make_plant(p)
    trace, s = rollout(plant, p.replace(drive=drv.DriveParams.ideal()),
                       ctc.Gains.paper_hardware(), traj.reference)
    dtau = np.diff(np.asarray(trace.tau_sat), axis=0)
    np.testing.assert_allclose(s.sum_dtau2, np.sum(dtau**2, 0), rtol=1e-10)
    np.testing.assert_allclose(s.max_dtau, np.max(np.abs(dtau), 0), rtol=1e-12)
    err_enc = np.asarray(traj.reference[0]) - np.asarray(trace.theta_encoder)
    np.testing.assert_allclose(s.sse_encoder, np.sum(err_enc**2, 0), rtol=1e-10)
    assert not np.allclose(s.sse_encoder, s.sse)  # the gear twists: motor and link differ


@pytest.mark.slow
def test_gradient_through_the_drive_plant_matches_finite_differences():
    p = compliant_robot()
    traj = tr.circle(p, tr.ticks(0.15), period=4.0)
    model = p.replace(drive=drv.DriveParams.ideal())
    cfg = ctc.ControllerConfig(quantize=False)
    # two substeps a part of a tick, the tuner's: the default four make XLA's reverse pass
    # 4x larger (a 3x longer compile) and check nothing more
    plant = make_plant(p, backlash_smoothing=2e-4, drive_substeps=2)

    def loss(kp):
        g = ctc.Gains(kp=kp, kv=jnp.full(2, 60.0), ki=jnp.full(2, 100.0))
        return rollout(plant, model, g, traj.reference, cfg, record=False)[1].sse.sum()

    kp = jnp.full(2, 900.0)
    grad = jax.grad(loss)(kp)
    h = 1e-3 * kp
    fd = jnp.stack([(loss(kp + h * e) - loss(kp - h * e)) / (2 * h[i])
                    for i, e in enumerate(jnp.eye(2))])
    np.testing.assert_allclose(grad, fd, rtol=1e-4)


def test_params_json_keeps_the_drive_and_writes_ideal_robots_as_before():
    p = compliant_robot()
    d = params_to_dict(p)
    assert d["drive"]["transmission"] == "compliant" and d["drive"]["latency"] == 3e-4
    q = params_from_dict(d)
    assert q.drive.transmission == "compliant" and q.drive.encoder == "motor"
    np.testing.assert_array_equal(q.drive.backlash, p.drive.backlash)
    assert "drive" not in params_to_dict(fb.FiveBarParams.virtual_robot())
    bad = dict(d, drive=dict(d["drive"], transmission="elastic"))
    with pytest.raises(fb.ParamsError, match="transmission"):
        params_from_dict(bad)
    with pytest.raises(fb.ParamsError, match="latency"):
        params_from_dict(dict(d, drive=dict(d["drive"], latency=True)))
    with pytest.raises(fb.ParamsError, match="stiffness"):
        params_from_dict(dict(d, drive=dict(d["drive"], stiffness=[0.0, 1.0])))


def test_saved_params_keep_the_values_as_given_in_float32(tmp_path):
    import subprocess
    import sys
    import json

    path = tmp_path / "p.json"
    code = ("import jax; import fivebar_jax as fb; "
            f"fb.save_params(fb.FiveBarParams.paper(), {str(path)!r}); "
            "assert not jax.config.jax_enable_x64")
    subprocess.run([sys.executable, "-c", code], check=True)
    d = json.loads(path.read_text())
    assert d["lengths"][1] == 0.15 and d["mass"][0] == 0.079
