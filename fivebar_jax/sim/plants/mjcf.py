"""MJCF model of the five-bar generated from ``FiveBarParams``, and the map between our link
angles and MuJoCo's joint coordinates.

The closed loop is two open chains from the motors, closed by an equality ``connect``:

    world -joint2 (motor, at B = (L1, 0))-> link2 -joint3 (passive, at C)-> link3 -> site tip3 (P)
    world -joint5 (motor, at A = (0, 0))--> link5 -joint4 (passive, at D)-> link4 -> site tip4 (P)
    connect(tip3, tip4)

The robot lies in the x-y plane, every hinge axis is +z, gravity is ``params.gravity`` in the
plane. Each link body's frame points along its link, so a link's centre of mass sits at
``com_distance * (cos beta, sin beta)`` in its frame. The motion is planar, so of the
rotational inertia only Izz (about the centre of mass) enters; the model gives the bodies
Ixx = Iyy = Izz (the smallest choice MuJoCo's triangle inequality Ixx + Iyy >= Izz accepts
without a special case), which leaves every planar quantity unchanged. The payload is a
point mass in a body welded to link 3 at its tip (always present, possibly with zero mass, so
that every ``FiveBarParams`` gives a model of the same structure).

The actuated joints carry the params' armature, viscous damping and Coulomb friction
(MuJoCo's ``frictionloss``: constraint-based dry friction, not the smoothed tanh of
``actuators.friction_torque``); the passive joints carry none. Motors (gear 1, ctrlrange =
the torque limit) drive joint 2 then joint 5, so ``ctrl = (tau2, tau5)``. Contacts are off.
A keyframe "home" holds the loop assembled at the paper's circle centre (for the viewer).

With a compliant transmission (``params.drive``) each motor drives a rotor body of its own
(a hinge at the motor's pivot, after the two chains: qpos[4:6] = (rotor2, rotor5), with the
armature, damping and frictionloss), coupled to its link by a fixed tendon rotor - link of the
drive's stiffness, damping and springlength dead band [-backlash/2, backlash/2]; the link joints
then carry none. A current loop (``drive.current_time_constant`` > 0) is a ``filterexact``
actuator: MuJoCo's own first-order filter on the torque command. MuJoCo has no latency: the
rollout's ``LatencyPlant`` splits the tick around any plant, this one included.

MuJoCo measures a child's hinge angle relative to its parent, so with qpos ordered as
``TREE_JOINTS`` = (joint2, joint3, joint5, joint4):

    qpos = (theta2, theta3 - theta2, theta5, theta4 - theta5)

and the same linear map takes link rates to qvel (``link_angles_to_qpos`` and back).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.friction import FRICTION_TERMS
from fivebar_jax.model.params import FiveBarParams, validate_params

# qpos / qvel order of the generated model (depth-first body order of the two chains)
TREE_JOINTS = ("joint2", "joint3", "joint5", "joint4")
ROTOR_JOINTS = ("rotor2", "rotor5")  # only with a compliant transmission, after TREE_JOINTS
ROTOR_DOFS = (4, 5)
ACTUATED_DOFS = (0, 2)  # joint2, joint5 in qpos/qvel
PASSIVE_DOFS = (1, 3)  # joint3, joint4
MOTORS = ("motor2", "motor5")
TIP_SITES = ("tip3", "tip4")

INTEGRATORS = ("Euler", "RK4", "implicitfast")
SOLVERS = ("Newton", "CG")


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """Numerical settings of the MuJoCo/MJX model (see experiments/MJX_SETTINGS.md).

    timestep [s]: MuJoCo step; a control tick of dt runs dt / timestep steps.
    integrator: "RK4" (default: the analytic plant's integrator), "Euler" or "implicitfast".
    solref: (timeconst [s], dampratio) of the loop-closure constraint; None gives
        (2 * timestep, 1), the stiffest MuJoCo accepts (its ``refsafe`` clamps timeconst to
        >= 2 timestep). Stiff, because MJX leaves out the Jdot qvel term of the constraint
        acceleration and recovers it only through this Baumgarte-like spring.
    solimp: impedance (dmin, dmax, width [m], midpoint, power) of the constraint; dmin = dmax
        = 0.9999 (MuJoCo's ceiling) makes the constraint as hard as MuJoCo allows: the soft
        constraint's regularisation is (1 - d) / d = 1e-4 of the constraint-space inertia.
    solref_friction / solimp_friction: the same for the frictionloss rows (None: as above).
    solver, iterations, ls_iterations, tolerance: MuJoCo's constraint solver options.
    euler_damping: MuJoCo's Euler integrates joint damping implicitly (its eulerdamp flag);
        False makes it the semi-implicit Euler of the analytic and drive plants.
    """

    timestep: float = 1e-4
    integrator: str = "RK4"
    solref: tuple | None = None
    solimp: tuple = (0.9999, 0.9999, 0.001, 0.5, 2.0)
    solref_friction: tuple | None = None
    solimp_friction: tuple | None = None
    solver: str = "Newton"
    iterations: int = 20
    ls_iterations: int = 20
    tolerance: float = 1e-10
    euler_damping: bool = True

    def __post_init__(self):
        for name in ("solref", "solimp", "solref_friction", "solimp_friction"):
            v = getattr(self, name)  # tuples: the settings are a static (hashed) jit argument
            if v is not None:
                object.__setattr__(self, name, tuple(float(x) for x in v))
        if not (self.timestep > 0 and np.isfinite(self.timestep)):
            raise ValueError(f"SimSettings.timestep must be > 0 s, got {self.timestep}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"SimSettings.integrator must be one of {INTEGRATORS}, "
                             f"got {self.integrator!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"SimSettings.solver must be one of {SOLVERS}, got {self.solver!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"SimSettings.iterations must be an int >= 1, got {self.iterations}")
        if not (isinstance(self.ls_iterations, int) and self.ls_iterations >= 1):
            raise ValueError("SimSettings.ls_iterations must be an int >= 1, "
                             f"got {self.ls_iterations}")
        for name in ("solref", "solref_friction"):
            v = getattr(self, name)
            if v is not None and (len(v) != 2 or not all(np.isfinite(v))):
                raise ValueError(f"SimSettings.{name} must be (timeconst, dampratio), got {v}")
        for name in ("solimp", "solimp_friction"):
            v = getattr(self, name)
            if v is not None and (len(v) != 5 or not 0 < v[0] <= v[1] < 1):
                raise ValueError(f"SimSettings.{name} must be (dmin, dmax, width, midpoint, "
                                 f"power) with 0 < dmin <= dmax < 1, got {v}")

    @property
    def constraint_solref(self) -> tuple:
        return (2.0 * self.timestep, 1.0) if self.solref is None else tuple(self.solref)

    @property
    def friction_solref(self) -> tuple:
        return self.constraint_solref if self.solref_friction is None else self.solref_friction

    @property
    def friction_solimp(self) -> tuple:
        return self.solimp if self.solimp_friction is None else self.solimp_friction

    def replace(self, **changes) -> "SimSettings":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["solref"] = list(self.constraint_solref)
        d["solref_friction"] = list(self.friction_solref)
        d["solimp"] = list(self.solimp)
        d["solimp_friction"] = list(self.friction_solimp)
        return d


def _f(x) -> str:
    """Shortest decimal that round-trips ``x`` in its own precision (float32 params give
    0.2, not 0.20000000298023224)."""
    return repr(float(str(np.asarray(x)[()])))


def _vec(*xs) -> str:
    return " ".join(_f(x) for x in xs)


def mjcf_xml(params: FiveBarParams, settings: SimSettings | None = None, **overrides) -> str:
    """MJCF text of the five-bar with the links, drive train and gravity of ``params``.

    settings: ``SimSettings`` (default ``SimSettings()``); keyword overrides replace its fields,
    e.g. ``mjcf_xml(p, timestep=2e-4)``. Raises ValueError for params MuJoCo cannot represent
    (a Stribeck breakaway term) or invalid params (ParamsError).
    """
    settings = (settings or SimSettings()).replace(**overrides)
    validate_params(params)
    a = params.actuators
    for term in FRICTION_TERMS:  # damping and frictionloss carry the others
        value = np.asarray(getattr(a, term.name))
        if term.coefficient and not term.in_mujoco and np.any(value > 0):
            raise ValueError(f"params.actuators.{term.name} > 0: MuJoCo's joint friction has no "
                             f"{term.label} term; set it to 0 to build the MuJoCo model")
    l1, l2, l3, l4, l5 = np.asarray(params.lengths)
    mass, izz = np.asarray(params.mass), np.asarray(params.inertia)
    rc, beta = np.asarray(params.com_distance), np.asarray(params.com_angle)
    gx, gy = np.asarray(params.gravity)
    arm, visc, coul, lim = (np.asarray(x) for x in
                            (a.armature, a.viscous, a.coulomb, a.torque_limit))
    payload = np.asarray(params.payload_mass)
    sr, si = settings.constraint_solref, settings.solimp
    fsr, fsi = settings.friction_solref, settings.friction_solimp

    def inertial(k):
        # a link's centre of mass and Izz; Ixx = Iyy = Izz (irrelevant in the plane)
        c = (rc[k] * np.cos(beta[k]), rc[k] * np.sin(beta[k]), 0.0 * rc[k])
        return (f'<inertial pos="{_vec(*c)}" mass="{_f(mass[k])}" '
                f'diaginertia="{_vec(izz[k], izz[k], izz[k])}"/>')

    drive = params.drive
    compliant = drive.compliant

    def driven_joint(name, j):  # the joint the motor turns: the link's, or the rotor's
        return (f'<joint name="{name}" type="hinge" axis="0 0 1" armature="{_f(arm[j])}" '
                f'damping="{_f(visc[j])}" frictionloss="{_f(coul[j])}" '
                f'solreffriction="{_vec(*fsr)}" solimpfriction="{_vec(*fsi)}"/>')

    def motor_joint(name, j):
        if compliant:
            return f'<joint name="{name}" type="hinge" axis="0 0 1"/>'
        return driven_joint(name, j)

    rotors, tendons = "", ""
    if compliant:
        k, c, b = (np.asarray(x) for x in (drive.stiffness, drive.damping, drive.backlash))
        # a rotor body: the joint's armature is its inertia (the body's own is negligible)
        rotors = "\n".join(
            f'    <body name="{ROTOR_JOINTS[j]}" pos="{_vec(*pivot)}">\n'
            f'      {driven_joint(ROTOR_JOINTS[j], j)}\n'
            f'      <inertial pos="0 0 0" mass="1e-9" diaginertia="1e-12 1e-12 1e-12"/>\n'
            f'    </body>' for j, pivot in ((0, (l1, 0.0, 0.0)), (1, (0.0, 0.0, 0.0))))
        tendons = "<tendon>\n" + "\n".join(
            f'    <fixed name="transmission{n}" stiffness="{_f(k[j])}" damping="{_f(c[j])}" '
            f'springlength="{_vec(-0.5 * b[j], 0.5 * b[j])}">'
            f'<joint joint="{ROTOR_JOINTS[j]}" coef="1"/><joint joint="joint{n}" coef="-1"/>'
            f'</fixed>' for j, n in ((0, "2"), (1, "5"))) + "\n  </tendon>"
    tc = np.asarray(drive.current_time_constant)

    def motor(j):
        joint = ROTOR_JOINTS[j] if compliant else ("joint2", "joint5")[j]
        rng = _vec(-lim[j], lim[j])
        if tc[j] > 0:
            return (f'<general name="{MOTORS[j]}" joint="{joint}" dyntype="filterexact" '
                    f'dynprm="{_f(tc[j])}" gainprm="1" biastype="none" ctrlrange="{rng}"/>')
        return f'<motor name="{MOTORS[j]}" joint="{joint}" gear="1" ctrlrange="{rng}"/>'

    def link_geom(length, rgba):
        return (f'<geom type="capsule" fromto="0 0 0 {_f(length)} 0 0" size="0.006" '
                f'rgba="{rgba}"/>')

    home = _home_keyframe(params)

    # link index in the per-link arrays: 0 = link2, 1 = link3, 2 = link4, 3 = link5
    return f"""<mujoco model="fivebar">
  <!-- generated by fivebar_jax.sim.plants.mjcf from FiveBarParams; SI units, radians -->
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{_f(settings.timestep)}" gravity="{_vec(gx, gy, 0.0)}"
          integrator="{settings.integrator}" solver="{settings.solver}"
          iterations="{settings.iterations}" ls_iterations="{settings.ls_iterations}"
          tolerance="{_f(settings.tolerance)}">
    <flag contact="disable"{'' if settings.euler_damping else ' eulerdamp="disable"'}/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" group="1"/>
  </default>
  <worldbody>
    <light pos="0.1 0.2 1.0" dir="0 0 -1"/>
    <geom name="base" type="capsule" fromto="0 0 -0.01 {_f(l1)} 0 -0.01" size="0.01"
          rgba="0.3 0.3 0.3 1"/>
    <body name="link2" pos="{_vec(l1, 0.0, 0.0)}">
      {motor_joint("joint2", 0)}
      {inertial(0)}
      {link_geom(l2, "0.2 0.4 0.8 1")}
      <body name="link3" pos="{_vec(l2, 0.0, 0.0)}">
        <joint name="joint3" type="hinge" axis="0 0 1"/>
        {inertial(1)}
        {link_geom(l3, "0.3 0.6 0.9 1")}
        <site name="tip3" pos="{_vec(l3, 0.0, 0.0)}" size="0.008"/>
        <body name="payload" pos="{_vec(l3, 0.0, 0.0)}">
          <inertial pos="0 0 0" mass="{_f(payload)}" diaginertia="0 0 0"/>
        </body>
      </body>
    </body>
    <body name="link5" pos="0 0 0">
      {motor_joint("joint5", 1)}
      {inertial(3)}
      {link_geom(l5, "0.8 0.4 0.2 1")}
      <body name="link4" pos="{_vec(l5, 0.0, 0.0)}">
        <joint name="joint4" type="hinge" axis="0 0 1"/>
        {inertial(2)}
        {link_geom(l4, "0.9 0.6 0.3 1")}
        <site name="tip4" pos="{_vec(l4, 0.0, 0.0)}" size="0.008"/>
      </body>
    </body>
{rotors}
  </worldbody>
  {tendons}
  <equality>
    <connect name="loop" site1="{TIP_SITES[0]}" site2="{TIP_SITES[1]}"
             solref="{_vec(*sr)}" solimp="{_vec(*si)}"/>
  </equality>
  {home}
  <actuator>
    {motor(0)}
    {motor(1)}
  </actuator>
</mujoco>
"""


def _home_keyframe(params: FiveBarParams) -> str:
    """<keyframe> with the loop assembled at the paper's circle centre (for the viewer: qpos0
    has every link along +x, far off the loop); empty if that point is unreachable."""
    from fivebar_jax.control.trajectories import PAPER_CIRCLE_CENTER

    th = kin.inverse_kinematics(params, jnp.asarray(PAPER_CIRCLE_CENTER, params.dtype))
    qpos, _ = assembled_qpos_qvel(params, th, jnp.zeros_like(th))
    qpos = np.asarray(qpos)
    if params.drive.compliant:
        qpos = np.concatenate([qpos, np.asarray(th)])
    if not np.all(np.isfinite(qpos)):
        return ""
    return f'<keyframe><key name="home" qpos="{_vec(*qpos)}"/></keyframe>'


def mj_model(params: FiveBarParams, settings: SimSettings | None = None, **overrides):
    """Compiled ``mujoco.MjModel`` of ``mjcf_xml(params, settings, **overrides)``."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(mjcf_xml(params, settings, **overrides))
    names = tuple(model.joint(i).name for i in range(model.njnt))
    expected = TREE_JOINTS + (ROTOR_JOINTS if params.drive.compliant else ())
    if names != expected or tuple(model.jnt_qposadr) != tuple(range(len(expected))):
        raise AssertionError(f"unexpected joint layout {names}")  # a bug in mjcf_xml
    return model


def substeps(dt, timestep) -> int:
    """MuJoCo steps per control tick: dt / timestep, which must be a whole number."""
    n = int(round(float(dt) / float(timestep)))
    if n < 1 or abs(n * timestep - dt) > 1e-9 * max(dt, timestep):
        raise ValueError(f"control period dt = {dt} s is not a whole number of MuJoCo steps "
                         f"of {timestep} s")
    return n


# ---- coordinates ---------------------------------------------------------------------------

def link_angles_to_qpos(angles):
    """Absolute link angles (..., 4) = (theta2, theta3, theta4, theta5) -> MuJoCo qpos (..., 4)
    ordered as TREE_JOINTS. The same linear map takes link rates to qvel."""
    t2, t3, t4, t5 = (angles[..., i] for i in range(4))
    return jnp.stack([t2, t3 - t2, t5, t4 - t5], axis=-1)


def qpos_to_link_angles(qpos):
    """Inverse of ``link_angles_to_qpos``: qpos (..., 4) -> (theta2, theta3, theta4, theta5)."""
    q2, q3, q5, q4 = (qpos[..., i] for i in range(4))
    return jnp.stack([q2, q2 + q3, q5 + q4, q5], axis=-1)


def actuated_from_qpos(qpos):
    """(theta2, theta5) (..., 2) from qpos (or omega from qvel) (..., 4)."""
    return jnp.stack([qpos[..., ACTUATED_DOFS[0]], qpos[..., ACTUATED_DOFS[1]]], axis=-1)


def assembled_qpos_qvel(params: FiveBarParams, theta, omega):
    """MuJoCo (qpos, qvel) (..., 4) of the assembled loop at actuated angles/rates (..., 2):
    passive angles and rates from the loop-closure kinematics (``params.assembly_mode``)."""
    theta = jnp.asarray(theta)
    omega = jnp.asarray(omega) + jnp.zeros_like(theta)
    th34 = kin.passive_angles(params, theta)
    w34 = kin.passive_rates(params, theta, omega)
    angles = jnp.stack([theta[..., 0], th34[..., 0], th34[..., 1], theta[..., 1]], axis=-1)
    rates = jnp.stack([omega[..., 0], w34[..., 0], w34[..., 1], omega[..., 1]], axis=-1)
    return link_angles_to_qpos(angles), link_angles_to_qpos(rates)


def drive_qpos_qvel(params: FiveBarParams, theta, omega, rotor=None, rotor_rate=None):
    """``assembled_qpos_qvel`` with, for a compliant transmission, the rotors' angles and rates
    (..., 2) appended (default: on their links)."""
    qpos, qvel = assembled_qpos_qvel(params, theta, omega)
    if not params.drive.compliant:
        return qpos, qvel
    theta = jnp.asarray(theta)
    omega = jnp.asarray(omega) + jnp.zeros_like(theta)
    rotor = theta if rotor is None else jnp.asarray(rotor)
    rotor_rate = omega if rotor_rate is None else jnp.asarray(rotor_rate) + jnp.zeros_like(theta)
    return (jnp.concatenate([qpos, rotor], axis=-1),
            jnp.concatenate([qvel, rotor_rate], axis=-1))
