"""The MuJoCo model of the five-bar against the analytic model.

MJCF generation and coordinates; actuated-coordinate M, C w, g projected from MuJoCo's tree
dynamics at 10,000 random assembled states; MuJoCo's constrained forward dynamics; the MJX
and MuJoCo C plants in the closed loop (short horizons: the 10 s circle is in
experiments/mjx_comparison.py); the export-mjcf command.
"""

import json
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.control import ctc as ctl
from fivebar_jax.model import dynamics as dyn
from fivebar_jax.model import kinematics as kin
from fivebar_jax.control import trajectories as tr
from fivebar_jax.sim.plants import mjcf, projected
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.rollout import rollout


def odd_robot():
    """Virtual robot with off-axis centres of mass, a payload and tilted gravity."""
    p = fb.FiveBarParams.virtual_robot()
    return p.replace(com_angle=jnp.array([0.1, -0.2, 0.3, 0.05]), payload_mass=jnp.array(0.3),
                     gravity=jnp.array([1.0, -9.7]))


ROBOTS = {
    "paper (no armature)": fb.FiveBarParams.paper(),
    "virtual (armature)": fb.FiveBarParams.virtual_robot(),
    "odd (com angle, payload, tilted g)": odd_robot(),
}


def per_state_relative(a, b):
    a, b = np.asarray(a).reshape(len(a), -1), np.asarray(b).reshape(len(b), -1)
    return np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)


# ---- MJCF and coordinates -------------------------------------------------------------------

def test_qpos_map_round_trip():
    rng = np.random.default_rng(1)
    angles = jnp.asarray(rng.uniform(-np.pi, np.pi, (50, 4)))
    q = mjcf.link_angles_to_qpos(angles)
    np.testing.assert_allclose(mjcf.qpos_to_link_angles(q), angles, atol=1e-15)
    np.testing.assert_allclose(q[:, 1], angles[:, 1] - angles[:, 0], atol=1e-15)  # relative
    np.testing.assert_allclose(mjcf.actuated_from_qpos(q), angles[:, [0, 3]], atol=0)


@pytest.mark.parametrize("name", list(ROBOTS))
def test_mujoco_kinematics_match_ours(name):
    """At assembled qpos MuJoCo puts both tips on our P and the knees on our C and D; qvel
    from our passive rates moves the two tips together (loop velocity closes)."""
    p = ROBOTS[name]
    m = mjcf.mj_model(p)
    d = mujoco.MjData(m)
    th, w = kin.sample_states(p, 200, seed=2)
    qpos, qvel = (np.asarray(x) for x in mjcf.assembled_qpos_qvel(p, th, w))
    P = np.asarray(kin.forward_kinematics(p, jnp.asarray(th)))
    C, D = (np.asarray(x) for x in kin.knee_points(p, jnp.asarray(th)))
    s3, s4 = (m.site(s).id for s in mjcf.TIP_SITES)
    jac3, jac4 = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for k in range(len(th)):
        d.qpos[:] = qpos[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        np.testing.assert_allclose(d.site_xpos[s3, :2], P[k], atol=1e-14)
        np.testing.assert_allclose(d.site_xpos[s4, :2], P[k], atol=1e-14)
        np.testing.assert_allclose(d.xpos[m.body("link3").id, :2], C[k], atol=1e-14)
        np.testing.assert_allclose(d.xpos[m.body("link4").id, :2], D[k], atol=1e-14)
        mujoco.mj_jacSite(m, d, jac3, None, s3)
        mujoco.mj_jacSite(m, d, jac4, None, s4)
        v3, v4 = jac3 @ qvel[k], jac4 @ qvel[k]
        assert np.linalg.norm(v3 - v4) < 1e-13 * (1 + np.linalg.norm(v3))
        np.testing.assert_allclose(v3[:2], kin.end_effector_velocity(p, jnp.asarray(th[k]),
                                                                      jnp.asarray(w[k])),
                                   atol=1e-13)


def test_mjcf_carries_params():
    p = odd_robot()
    m = mjcf.mj_model(p, timestep=2e-4, solimp=(0.99, 0.999, 0.001, 0.5, 2))
    a = p.actuators
    ids = {n: m.body(n).id for n in ("link2", "link3", "link4", "link5", "payload")}
    np.testing.assert_allclose([m.body_mass[ids[n]] for n in ("link2", "link3", "link4", "link5")],
                               p.mass)
    np.testing.assert_allclose(m.body_mass[ids["payload"]], p.payload_mass)
    np.testing.assert_allclose([m.body_inertia[ids[n]][2] for n in
                                ("link2", "link3", "link4", "link5")], p.inertia)
    for k, n in enumerate(("link2", "link3", "link4", "link5")):
        r, b = float(p.com_distance[k]), float(p.com_angle[k])
        np.testing.assert_allclose(m.body_ipos[ids[n]], [r * np.cos(b), r * np.sin(b), 0],
                                   atol=1e-15)
    act = list(mjcf.ACTUATED_DOFS)
    pas = list(mjcf.PASSIVE_DOFS)
    np.testing.assert_allclose(m.dof_armature[act], a.armature)
    np.testing.assert_allclose(m.dof_damping[act], a.viscous)
    np.testing.assert_allclose(m.dof_frictionloss[act], a.coulomb)
    assert np.all(m.dof_armature[pas] == 0) and np.all(m.dof_damping[pas] == 0)
    assert np.all(m.dof_frictionloss[pas] == 0)
    np.testing.assert_allclose(m.actuator_ctrlrange, np.stack([-a.torque_limit,
                                                               a.torque_limit], 1))
    assert list(m.actuator_trnid[:, 0]) == [m.joint("joint2").id, m.joint("joint5").id]
    np.testing.assert_allclose(m.actuator_gear[:, 0], 1.0)
    np.testing.assert_allclose(m.opt.gravity, [1.0, -9.7, 0.0])
    assert m.opt.timestep == 2e-4
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    np.testing.assert_allclose(m.eq_solref[0], [4e-4, 1.0])  # default: 2 timesteps
    np.testing.assert_allclose(m.eq_solimp[0], [0.99, 0.999, 0.001, 0.5, 2])
    assert m.eq_type[0] == mujoco.mjtEq.mjEQ_CONNECT and m.eq_objtype[0] == mujoco.mjtObj.mjOBJ_SITE


def test_mjcf_rejects_what_mujoco_cannot_model():
    p = fb.FiveBarParams.virtual_robot()
    with pytest.raises(ValueError, match="Stribeck"):
        mjcf.mjcf_xml(p.replace(actuators=p.actuators.replace(
            stribeck_static=jnp.array([0.01, 0.0]))))
    with pytest.raises(fb.ParamsError, match="mass"):
        mjcf.mjcf_xml(p.replace(mass=jnp.array([0.079, -0.1, 0.194, 0.079])))
    with pytest.raises(ValueError, match="integrator"):
        mjcf.SimSettings(integrator="rk45")
    with pytest.raises(ValueError, match="solimp"):
        mjcf.SimSettings(solimp=(0.9, 1.2, 0.001, 0.5, 2))


# ---- dynamics: projected terms and constrained forward dynamics ------------------------------

@pytest.mark.parametrize("name", list(ROBOTS))
def test_projected_dynamics_equal_analytic_at_10000_states(name):
    p = ROBOTS[name]
    th, w = kin.sample_states(p, 10_000, seed=3)
    qpos, qvel = mjcf.assembled_qpos_qvel(p, th, w)
    t0 = time.perf_counter()
    pr = projected.projected_dynamics(mjcf.mj_model(p), qpos, qvel)
    elapsed = time.perf_counter() - t0
    M, Cw, g = dyn.dynamics_terms(p, jnp.asarray(th), jnp.asarray(w))
    errs = {k: per_state_relative(a, b).max() for k, a, b in
            (("M", M, pr.M), ("Cw", Cw, pr.Cw), ("g", g, pr.g))}
    print(f"\n{name}: 10000 states in {elapsed:.2f} s; max per-state relative error "
          + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    assert all(v < 1e-9 for v in errs.values()), errs
    assert pr.constraint_residual.max() < 1e-14
    # MuJoCo's loop-closure Jacobian equals ours
    jp = np.asarray(kin.passive_jacobian(p, jnp.asarray(th)))
    np.testing.assert_allclose(pr.G[:, list(mjcf.PASSIVE_DOFS), :], jp - np.eye(2), atol=1e-12)
    assert elapsed < 30.0


def test_projection_sees_armature():
    """The armature reaches M_act on the actuated diagonal (and nowhere else)."""
    p = fb.FiveBarParams.virtual_robot()
    bare = p.replace(actuators=p.actuators.replace(armature=jnp.zeros(2)))
    th, w = kin.sample_states(p, 20, seed=4)
    qpos, qvel = mjcf.assembled_qpos_qvel(p, th, w)
    d_m = (projected.projected_dynamics(mjcf.mj_model(p), qpos, qvel).M
           - projected.projected_dynamics(mjcf.mj_model(bare), qpos, qvel).M)
    np.testing.assert_allclose(d_m, np.broadcast_to(np.diag(p.actuators.armature), d_m.shape),
                               atol=1e-15)


@pytest.mark.parametrize("name", ["paper (no armature)", "virtual (armature)"])
def test_constrained_forward_dynamics_match_analytic(name):
    """MuJoCo's soft-constrained forward dynamics against ours at 10,000 states, under random
    torques. Relative error measured as the residual of our equation of motion with MuJoCo's
    accelerations, over the largest of its terms. The virtual robot's Coulomb friction: MuJoCo's
    dry friction equals our tanh-smoothed one only where |omega| >> coulomb_smoothing, so the
    states have |omega| > 0.1 rad/s on both joints (tanh(10) = 1 - 4e-9)."""
    p = ROBOTS[name]
    th, w = kin.sample_states(p, 12_000, seed=5)
    fast = np.all(np.abs(w) > 0.1, axis=1)
    th, w = th[fast][:10_000], w[fast][:10_000]
    tau = np.random.default_rng(6).uniform(-1.0, 1.0, th.shape)
    qpos, qvel = mjcf.assembled_qpos_qvel(p, th, w)
    a_mj = projected.constrained_forward_dynamics(mjcf.mj_model(p), qpos, qvel, tau)
    thj, wj = jnp.asarray(th), jnp.asarray(w)
    a_an = np.asarray(dyn.forward_dynamics(p, thj, wj, jnp.asarray(tau)))
    M, Cw, g = (np.asarray(x) for x in dyn.dynamics_terms(p, thj, wj))
    fr = np.asarray(fb.friction_torque(p.actuators, wj))
    m_a = np.einsum("nij,nj->ni", M, a_mj)
    residual = m_a + Cw + g + fr - tau
    scale = np.max(np.abs(np.stack([tau, Cw, g, fr, m_a])), axis=(0, 2))
    rel_res = np.linalg.norm(residual, axis=1) / scale
    rel_alpha = per_state_relative(a_mj, a_an)
    print(f"\n{name}: residual/scale max {rel_res.max():.2e}; alpha relative median "
          f"{np.median(rel_alpha):.2e}, p99 {np.percentile(rel_alpha, 99):.2e}, "
          f"max {rel_alpha.max():.2e}")
    assert rel_res.max() < 1e-4
    assert np.median(rel_alpha) < 1e-5 and np.percentile(rel_alpha, 99) < 1e-4


# ---- plants in the closed loop --------------------------------------------------------------

@pytest.fixture(scope="module")
def frictionless_virtual():
    """The virtual robot without Coulomb friction (the analytic plant smooths it, MuJoCo's is
    dry friction; see experiments/MJX_SETTINGS.md)."""
    p = fb.FiveBarParams.virtual_robot()
    return p.replace(actuators=p.actuators.replace(coulomb=jnp.zeros(2)))


@pytest.fixture(scope="module")
def short_circle(frictionless_virtual):
    traj = tr.circle(frictionless_virtual, tr.ticks(0.3), period=8.0, ramp=0.0)
    th0 = traj.theta[0] + jnp.array([[0.0, 0.0], [0.01, -0.015]])
    return traj, th0


@pytest.fixture(scope="module")
def analytic_reference(frictionless_virtual, short_circle):
    p = frictionless_virtual
    traj, th0 = short_circle
    plant = AnalyticPlant(p, "rk4", 10)
    run = jax.jit(jax.vmap(lambda a: rollout(plant, p, ctl.Gains.paper_simulation(),
                                             traj.reference, theta0=a)))
    return run(th0)


@pytest.mark.slow
def test_mjx_plant_closed_loop_matches_analytic(frictionless_virtual, short_circle,
                                                 analytic_reference):
    from fivebar_jax.sim.plants.mjx import MJXPlant

    p = frictionless_virtual
    traj, th0 = short_circle
    plant = MJXPlant.create(p)
    assert plant.model.body_mass.dtype == jnp.float64  # put_model keeps float64
    run = jax.jit(jax.vmap(lambda a: rollout(plant, p, ctl.Gains.paper_simulation(),
                                             traj.reference, theta0=a)))
    trace, summary = run(th0)
    assert trace.theta.dtype == jnp.float64
    ref_trace, ref_summary = analytic_reference
    diff = np.abs(np.asarray(trace.theta) - np.asarray(ref_trace.theta)).max()
    print(f"\nMJX vs analytic, 0.3 s closed loop, 2 initial states: max |dtheta| {diff:.2e} rad")
    assert diff < 1e-6
    # the initial error of the second run makes the loop actually work
    assert float(ref_summary.max_error[1].max()) > 0.01
    assert not np.any(np.asarray(summary.failed))


def test_mjx_init_is_assembled(frictionless_virtual):
    from fivebar_jax.sim.plants.mjx import MJXPlant

    p = frictionless_virtual
    plant = MJXPlant.create(p, integrator="Euler", timestep=1e-3)
    th = kin.inverse_kinematics(p, jnp.array([0.1, 0.33]))
    w = jnp.array([0.5, -0.7])
    d = plant.init(th, w)
    theta, omega = plant.observe(d)
    np.testing.assert_allclose(theta, th, atol=0)
    np.testing.assert_allclose(omega, w, atol=0)
    from mujoco import mjx

    d = jax.jit(mjx.forward)(plant.model, d)
    tips = np.asarray(d.site_xpos)
    np.testing.assert_allclose(tips[0], tips[1], atol=1e-14)
    with pytest.raises(ValueError, match="whole number"):
        plant.step(plant.init(th, w), jnp.zeros(2), 1.5e-3)


def test_mujoco_c_plant_closed_loop_matches_analytic(frictionless_virtual, short_circle,
                                                     analytic_reference):
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant, rollout_mujoco_c

    p = frictionless_virtual
    traj, th0 = short_circle
    plant = MuJoCoCPlant.create(p, nthread=2)
    trace, summary = rollout_mujoco_c(plant, p, ctl.Gains.paper_simulation(), traj.reference,
                                      theta0=th0)
    ref_trace, _ = analytic_reference
    assert trace.theta.shape == ref_trace.theta.shape
    diff = np.abs(np.asarray(trace.theta) - np.asarray(ref_trace.theta)).max()
    print(f"\nMuJoCo C vs analytic, 0.3 s closed loop, 2 initial states: "
          f"max |dtheta| {diff:.2e} rad")
    assert diff < 1e-6
    # one unbatched run equals the batch's first
    single, _ = rollout_mujoco_c(plant, p, ctl.Gains.paper_simulation(), traj.reference,
                                 theta0=th0[0])
    np.testing.assert_allclose(single.theta, trace.theta[0], atol=1e-12)


def test_mujoco_c_plant_needs_float64(frictionless_virtual):
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match="float64"):
            MuJoCoCPlant.create(frictionless_virtual)
    finally:
        jax.config.update("jax_enable_x64", True)


# ---- CLI -------------------------------------------------------------------------------------

def test_export_mjcf_command(tmp_path, capsys):
    from fivebar_jax.cli import main as cli

    params_path = tmp_path / "p.json"
    fb.save_params(odd_robot(), params_path)
    out = tmp_path / "robot.xml"
    assert cli.main(["export-mjcf", "--params", str(params_path), "--out", str(out),
                     "--timestep", "5e-4"]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.opt.timestep == 5e-4
    np.testing.assert_allclose(m.body_mass[m.body("payload").id], 0.3)
    # the home keyframe is assembled at the circle centre
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.site_xpos[:, :2], [tr.PAPER_CIRCLE_CENTER] * 2, atol=1e-12)
    assert "mujoco.viewer" in capsys.readouterr().out

    bad = tmp_path / "bad.json"
    d = json.loads(params_path.read_text())
    d["mass"][1] = -1.0
    bad.write_text(json.dumps(d))
    out2 = tmp_path / "never.xml"
    assert cli.main(["export-mjcf", "--params", str(bad), "--out", str(out2)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fivebar export-mjcf: error:") and "mass" in err
    assert not out2.exists() and not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]
