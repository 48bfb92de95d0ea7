"""Consistency tools: the actuated-coordinate dynamics computed by MuJoCo, for checking ours.

MuJoCo simulates the five-bar as an open tree (4 hinges) plus a loop-closure constraint. On the
constraint manifold the tree velocity is qvel = G(q) omega, omega = (omega2, omega5), and the
actuated-coordinate terms are the tree's projected through G:

    M_act = G^T M_tree G
    C w   = G^T (b_v + M_tree dG/dt omega)     b_v = qfrc_bias(q, qvel) with gravity off
    g     = G^T qfrc_bias(q, 0)

G and dG/dt omega come from MuJoCo too, not from our kinematics: the loop constraint's
Jacobian Jc = d(tip3 - tip4)/dq (``mj_jacSite``) splits into actuated and passive columns,
Jc = [Ja Jp], so G's passive rows are -Jp^-1 Ja, and differentiating Jc G omega = 0 gives
(dG/dt omega)_passive = -Jp^-1 dJc/dt qvel (``mj_jacDot``). M_tree includes the armature.

These run the MuJoCo C API in a loop over states (numpy in, numpy out; float64).
"""

from __future__ import annotations

from typing import NamedTuple

import copy

import numpy as np

from fivebar_jax.sim.plants.mjcf import ACTUATED_DOFS, PASSIVE_DOFS, TIP_SITES


class ProjectedDynamics(NamedTuple):
    """Per state: M (N, 2, 2), Cw (N, 2), g (N, 2) [N m]; G (N, 4, 2) loop-closure Jacobian
    (qvel = G omega); constraint_residual (N,) [m] |tip3 - tip4| at the state."""

    M: np.ndarray
    Cw: np.ndarray
    g: np.ndarray
    G: np.ndarray
    constraint_residual: np.ndarray


def _as_batch(x, width):
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1] != width:
        raise ValueError(f"expected trailing dimension {width}, got shape {x.shape}")
    return x.reshape(-1, width), x.shape[:-1]


def projected_dynamics(model, qpos, qvel) -> ProjectedDynamics:
    """MuJoCo's M, C w, g (and G) in the actuated coordinates at tree states (..., 4).

    model: the ``mujoco.MjModel`` of ``mjcf.mj_model``; qpos, qvel (..., 4) should be
    assembled (``mjcf.assembled_qpos_qvel``): off the manifold the projection is not the
    constrained system's dynamics.
    """
    import mujoco

    qpos, batch = _as_batch(qpos, model.nq)
    qvel, _ = _as_batch(qvel, model.nv)
    n, nv = qpos.shape[0], model.nv
    d = mujoco.MjData(model)
    # the velocity part of the bias from a gravity-free copy: no cancellation against gravity
    weightless = copy.deepcopy(model)
    weightless.opt.gravity[:] = 0.0
    s3, s4 = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in TIP_SITES)
    b3, b4 = model.site_bodyid[s3], model.site_bodyid[s4]
    act, pas = list(ACTUATED_DOFS), list(PASSIVE_DOFS)
    m_tree = np.zeros((nv, nv))
    j3, j4, jd3, jd4 = (np.zeros((3, nv)) for _ in range(4))
    bias_v, bias_g = np.zeros(nv), np.zeros(nv)
    out_m = np.zeros((n, 2, 2))
    out_cw, out_g = np.zeros((n, 2)), np.zeros((n, 2))
    out_G, out_res = np.zeros((n, nv, 2)), np.zeros(n)
    for k in range(n):
        d.qpos[:] = qpos[k]
        d.qvel[:] = qvel[k]
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        mujoco.mj_crb(model, d)
        mujoco.mj_comVel(model, d)
        mujoco.mj_fullM(model, d, m_tree)
        mujoco.mj_rne(weightless, d, 0, bias_v)
        mujoco.mj_jacSite(model, d, j3, None, s3)
        mujoco.mj_jacSite(model, d, j4, None, s4)
        mujoco.mj_jacDot(model, d, jd3, None, d.site_xpos[s3], b3)
        mujoco.mj_jacDot(model, d, jd4, None, d.site_xpos[s4], b4)
        out_res[k] = np.linalg.norm(d.site_xpos[s3] - d.site_xpos[s4])
        # gravity part: the bias at zero velocity
        d.qvel[:] = 0.0
        mujoco.mj_comVel(model, d)
        mujoco.mj_rne(model, d, 0, bias_g)

        jc = (j3 - j4)[:2]
        jp_inv = np.linalg.inv(jc[:, pas])
        G = np.zeros((nv, 2))
        G[act, :] = np.eye(2)
        G[pas, :] = -jp_inv @ jc[:, act]
        gdot_w = np.zeros(nv)
        gdot_w[pas] = -jp_inv @ ((jd3 - jd4)[:2] @ qvel[k])
        out_m[k] = G.T @ m_tree @ G
        out_cw[k] = G.T @ (bias_v + m_tree @ gdot_w)
        out_g[k] = G.T @ bias_g
        out_G[k] = G
    return ProjectedDynamics(
        M=out_m.reshape(batch + (2, 2)), Cw=out_cw.reshape(batch + (2,)),
        g=out_g.reshape(batch + (2,)), G=out_G.reshape(batch + (nv, 2)),
        constraint_residual=out_res.reshape(batch))


def constrained_forward_dynamics(model, qpos, qvel, tau):
    """MuJoCo's constrained forward dynamics (``mj_forward``): actuated accelerations
    (alpha2, alpha5) (..., 2) [rad/s^2] under motor torques tau (..., 2) at tree states
    (..., 4). Includes the model's armature, damping, frictionloss and its soft loop
    constraint; the motor ctrlrange clamps tau."""
    import mujoco

    qpos, batch = _as_batch(qpos, model.nq)
    qvel, _ = _as_batch(qvel, model.nv)
    tau, _ = _as_batch(np.broadcast_to(tau, batch + (model.nu,)), model.nu)
    d = mujoco.MjData(model)
    out = np.zeros((qpos.shape[0], 2))
    for k in range(qpos.shape[0]):
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[k], qvel[k], tau[k]
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(model, d)
        out[k] = d.qacc[list(ACTUATED_DOFS)]
    return out.reshape(batch + (2,))
