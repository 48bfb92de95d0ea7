"""Sampled-data loop margins of each joint with the drive in the loop.

CTC with a model of joint inertia M_hat turns each joint, linearised at a configuration and
decoupled, into: the commanded acceleration u [rad/s^2] -> torque command M_hat u -> latency
(a fraction f of the tick: the first f dt of each tick still run the previous command) ->
zero-order hold -> first-order current loop (time constant T) -> the mechanics -> the
encoder's angle y. The mechanics are the rigid joint (inertia J = M_jj, armature included)
or, with a compliant transmission, rotor J_m (the armature) and link J_l = M_jj - J_m coupled
by stiffness k and damping c (backlash is left out: the margins are those of the gear in
contact), read on the rotor or on the link. The controller closes the loop per tick:

    v_k = a v_{k-1} + (1 - a)(y_k - y_{k-1}) / dt,   I_k = I_{k-1} - dt y_k,
    u_k = -(kp y_k + kv v_k) + ki I_k,                applied d = delay_ticks ticks later.

``joint_loop`` builds that discrete system exactly (matrix exponentials of the continuous
plant over the parts of a tick); from it ``closed_loop_poles`` (stability) and
``loop_response`` (L(e^{j w dt}) = C(z) P(z) z^-d, the loop broken at the command), which
``margins`` reads for the gain margin (upper: the factor on the whole feedback that reaches
-1 first), the phase margin, the delay margin (phase margin / crossover frequency [s]) and
the sensitivity peak max |1 / (1 + L)|.

The plant part P(z) does not depend on the gains, so the tuner evaluates it once per plant
on a frequency grid (``plant_response``) and forms L for new gains in closed form
(``controller_response``), inside jit.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np
import scipy.linalg

from fivebar_jax.control.ctc import ControllerConfig, Gains


@dataclasses.dataclass(frozen=True)
class JointDrive:
    """One joint's linearised drive: inertias [kg m^2] (rigid: J = J_motor + J_link), the
    model's inertia m_hat [kg m^2] the CTC scales by, stiffness [N m/rad] and damping
    [N m s/rad] (compliant: stiffness > 0; rigid: None), current_time_constant [s],
    latency [s], encoder_on_motor."""

    j_motor: float
    j_link: float
    m_hat: float
    stiffness: float | None = None
    damping: float = 0.0
    current_time_constant: float = 0.0
    latency: float = 0.0
    encoder_on_motor: bool = True


def joint_drives(plant_params, model_params, theta) -> list[JointDrive]:
    """The two joints' ``JointDrive`` of a plant and the controller's model at actuated
    angles theta (2,) [rad] (the diagonal of each mass matrix there)."""
    from fivebar_jax.model.dynamics import dynamics_terms

    th = jnp.asarray(theta)
    m_plant = np.asarray(dynamics_terms(plant_params, th, jnp.zeros_like(th))[0])
    m_model = np.asarray(dynamics_terms(model_params, th, jnp.zeros_like(th))[0])
    d = plant_params.drive
    arm = np.asarray(plant_params.actuators.armature, dtype=float)
    out = []
    for j in range(2):
        compliant = d.compliant
        out.append(JointDrive(
            j_motor=float(arm[j]), j_link=float(m_plant[j, j] - arm[j]),
            m_hat=float(m_model[j, j]),
            stiffness=float(np.asarray(d.stiffness)[j]) if compliant else None,
            damping=float(np.asarray(d.damping)[j]),
            current_time_constant=float(np.asarray(d.current_time_constant)[j]),
            latency=float(np.asarray(d.latency)),
            encoder_on_motor=d.encoder_on_motor))
    return out


def continuous_plant(jd: JointDrive):
    """(A, B, C) of the joint from torque command [N m] to encoder angle [rad]."""
    if jd.stiffness is None:  # rigid: x = (y, y_dot)
        a = np.array([[0.0, 1.0], [0.0, 0.0]])
        b = np.array([[0.0], [1.0 / (jd.j_motor + jd.j_link)]])
        c = np.array([[1.0, 0.0]])
    else:  # x = (phi, phi_dot, theta, theta_dot)
        k, d, jm, jl = jd.stiffness, jd.damping, jd.j_motor, jd.j_link
        a = np.array([[0.0, 1.0, 0.0, 0.0],
                      [-k / jm, -d / jm, k / jm, d / jm],
                      [0.0, 0.0, 0.0, 1.0],
                      [k / jl, d / jl, -k / jl, -d / jl]])
        b = np.array([[0.0], [1.0 / jm], [0.0], [0.0]])
        c = np.array([[1.0, 0.0, 0.0, 0.0]] if jd.encoder_on_motor else [[0.0, 0.0, 1.0, 0.0]])
    if jd.current_time_constant > 0:  # the torque becomes a state: tau' = (cmd - tau) / T
        n = a.shape[0]
        rate = 1.0 / jd.current_time_constant
        a = np.block([[a, b], [np.zeros((1, n)), -rate * np.ones((1, 1))]])
        b = np.vstack([np.zeros((n, 1)), [[rate]]])
        c = np.hstack([c, [[0.0]]])
    return a, b, c


def _zoh(a, b, t):
    """(e^{A t}, int_0^t e^{A s} ds B)."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = a * t, b * t
    e = scipy.linalg.expm(big)
    return e[:n, :n], e[:n, n:]


@functools.lru_cache(maxsize=4096)  # JointDrive is frozen: the tuner asks for the same ones
def discrete_plant(jd: JointDrive, dt: float):
    """(Phi, G_old, G_new, C): x_{k+1} = Phi x_k + G_old u_{k-1} + G_new u_k, y_k = C x_k, with
    u the commanded acceleration [rad/s^2] (scaled by m_hat into torque) and the latency's
    fraction of the tick run under the previous command."""
    a, b, c = continuous_plant(jd)
    b = b * jd.m_hat
    f = min(max(jd.latency / dt, 0.0), 1.0)
    e_new, g_new = _zoh(a, b, (1.0 - f) * dt)
    e_old, g_old = _zoh(a, b, f * dt)
    return e_new @ e_old, e_new @ g_old, g_new, c


def joint_loop(kp, kv, ki, jd: JointDrive, config: ControllerConfig) -> np.ndarray:
    """The closed loop's state matrix: state (x, u_{k-1}, [c_{k-1} with the tick delay],
    y_{k-1}, v_{k-1}, I_{k-1})."""
    phi, g_old, g_new, c = discrete_plant(jd, config.dt)
    n = phi.shape[0]
    dt, a = config.dt, config.filter_coefficient
    delay = config.delay_ticks
    size = n + 1 + delay + 3
    iu, ic = n, n + 1
    iy, iv, ii = n + 1 + delay, n + 2 + delay, n + 3 + delay
    # the controller's output at tick k as a row over the state at tick k: y_k = C x_k
    y = np.zeros(size)
    y[:n] = c[0]
    v = a * np.eye(size)[iv] + (1 - a) / dt * (y - np.eye(size)[iy])
    integ = np.eye(size)[ii] - dt * y
    out = -kp * y - kv * v + ki * integ
    applied = np.eye(size)[ic] if delay else out  # the command that reaches the drive at k
    m = np.zeros((size, size))
    m[:n, :n] = phi
    m[:n, :] += np.outer(g_new[:, 0], applied)
    m[:n, iu] += g_old[:, 0]
    m[iu] = applied
    if delay:
        m[ic] = out
    m[iy], m[iv], m[ii] = y, v, integ
    return m


def closed_loop_poles(gains: Gains, drives, config: ControllerConfig) -> list[np.ndarray]:
    """Per joint, the eigenvalues of ``joint_loop``."""
    kp, kv, ki = (np.broadcast_to(np.asarray(getattr(gains, k), float), (2,)) for k in
                  ("kp", "kv", "ki"))
    return [np.linalg.eigvals(joint_loop(kp[j], kv[j], ki[j], drives[j], config))
            for j in range(2)]


def frequency_grid(config: ControllerConfig, n: int = 2048, low: float = 0.1) -> np.ndarray:
    """Log-spaced angular frequencies [rad/s] from ``low`` to just below Nyquist (pi / dt)."""
    return np.geomspace(low, math.pi / config.dt * (1 - 1e-6), n)


def plant_response(jd: JointDrive, config: ControllerConfig, omegas) -> np.ndarray:
    """P(e^{j w dt}) * z^-delay_ticks on the grid (complex (n,)): the plant from the commanded
    acceleration to the reading, latency and the tick delay included."""
    phi, g_old, g_new, c = discrete_plant(jd, config.dt)
    n = phi.shape[0]
    z = np.exp(1j * np.asarray(omegas) * config.dt)
    # (z I - Phi) x = (G_old z^-1 + G_new) u, at every z at once
    lhs = z[:, None, None] * np.eye(n) - phi
    rhs = g_new[None, :, 0] + g_old[None, :, 0] / z[:, None]
    out = np.linalg.solve(lhs, rhs[..., None])[..., 0] @ c[0]
    return out * z ** (-config.delay_ticks)


def controller_response(kp, kv, ki, config: ControllerConfig, omegas, xp=jnp):
    """C(e^{j w dt}) = kp + kv (1 - a)(1 - z^-1) / (dt (1 - a z^-1)) + ki dt / (1 - z^-1):
    the feedback per unit of reading (jnp: differentiable in the gains)."""
    dt, a = config.dt, config.filter_coefficient
    zi = xp.exp(-1j * xp.asarray(omegas) * dt)
    return kp + kv * (1 - a) * (1 - zi) / (dt * (1 - a * zi)) + ki * dt / (1 - zi)


def margins_from_response(loop, omegas) -> dict:
    """Gain margin (upper), phase margin [deg], delay margin [s], crossover [rad/s] and the
    sensitivity peak from the loop's response on a grid. A margin that the grid does not
    cross is inf."""
    loop = np.asarray(loop)
    w = np.asarray(omegas)
    mag = np.abs(loop)
    phase = np.unwrap(np.angle(loop))
    pm, dm, wc = math.inf, math.inf, math.nan
    for i in np.nonzero(np.diff(np.sign(mag - 1.0)) != 0)[0]:  # gain crossovers
        t = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        ph = phase[i] + t * (phase[i + 1] - phase[i])
        wi = w[i] + t * (w[i + 1] - w[i])
        margin = math.degrees((ph + math.pi) % (2 * math.pi))
        margin = margin - 360.0 if margin > 180.0 else margin
        if margin < pm:
            pm, wc = margin, wi
        delay = math.radians(margin) / wi if margin > 0 else 0.0
        dm = min(dm, delay)
    gm = math.inf
    shifted = (phase + math.pi) / (2 * math.pi)  # integer at a -180 deg (mod 360) crossing
    for i in np.nonzero(np.floor(shifted[1:]) != np.floor(shifted[:-1]))[0]:
        k = max(np.floor(shifted[i]), np.floor(shifted[i + 1]))
        t = (k - shifted[i]) / (shifted[i + 1] - shifted[i])
        m = mag[i] + t * (mag[i + 1] - mag[i])
        if m < 1.0:
            gm = min(gm, 1.0 / m)
    return {"gain_margin": gm, "phase_margin_deg": pm, "delay_margin_s": dm,
            "crossover_rad_s": wc, "sensitivity_peak": float(np.max(1.0 / np.abs(1.0 + loop)))}


def margins(gains: Gains, drives, config: ControllerConfig, omegas=None,
            responses=None) -> dict:
    """Per joint (lists of two): the ``margins_from_response`` values, the closed loop's
    spectral radius and whether it is stable (radius < 1). responses: the two joints'
    ``plant_response`` on ``omegas`` when the caller has them."""
    omegas = frequency_grid(config) if omegas is None else omegas
    if responses is None:
        responses = [plant_response(jd, config, omegas) for jd in drives]
    kp, kv, ki = (np.broadcast_to(np.asarray(getattr(gains, k), float), (2,)) for k in
                  ("kp", "kv", "ki"))
    rows = []
    for j in range(2):
        loop = (np.asarray(controller_response(kp[j], kv[j], ki[j], config, omegas, xp=np))
                * responses[j])
        row = margins_from_response(loop, omegas)
        rho = float(np.max(np.abs(np.linalg.eigvals(
            joint_loop(kp[j], kv[j], ki[j], drives[j], config)))))
        row.update(spectral_radius=rho, stable=rho < 1.0)
        rows.append(row)
    return {key: [r[key] for r in rows] for key in rows[0]}
