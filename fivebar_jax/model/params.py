"""The five-bar's parameters as a pytree, with the paper's defaults and a JSON form.

Conventions (SI units throughout):
  * Motor of link 5 at A = (0, 0), motor of link 2 at B = (L1, 0).
  * Links: 2 (B->C), 3 (C->P), 5 (A->D), 4 (D->P); ``theta_i`` is the absolute angle of link i.
  * Per-link arrays are ordered (link 2, link 3, link 4, link 5); per-joint arrays are
    ordered (joint 2, joint 5), the actuated joints q = (theta2, theta5).

Working mode (inverse kinematics branch) and assembly mode (forward kinematics branch) are
static fields: they select branches, they are not differentiable quantities.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model.drive import DRIVE_FIELDS, DriveParams, validate_drive
from fivebar_jax.spec.ranges import PHYSICAL_RANGES
from fivebar_jax.struct import pytree_dataclass, static_field

# Working mode: the sign of cross(P - base, knee - base) for leg 2 (base B, knee C) and for
# leg 5 (base A, knee D). The paper's "elbows out": C right of B->P (-1), D left of A->P (+1).
PAPER_WORKING_MODE = (-1, 1)
WORKING_MODES = ((-1, 1), (1, -1), (1, 1), (-1, -1))
# Assembly mode: the sign of cross(C - D, P - D). The paper's: P above the line D->C (+1).
PAPER_ASSEMBLY_MODE = 1


class ParamsError(ValueError):
    """Invalid robot parameters (bad value, bad shape or malformed file)."""


@pytree_dataclass
class ActuatorParams:
    """Drive train of the two actuated joints; every field has shape (2,) = (joint 2, joint 5).

    gear_ratio [-], efficiency [-], torque_constant [N m/A at the motor], torque_limit [N m at
    the joint], encoder_counts [counts per joint revolution], armature [kg m^2, rotor inertia
    reflected to the joint], viscous [N m s/rad], coulomb [N m], stribeck_static [N m, breakaway
    torque above coulomb], stribeck_velocity [rad/s], coulomb_smoothing [rad/s, velocity scale
    of the tanh that smooths sign(omega)].
    """

    gear_ratio: Any
    efficiency: Any
    torque_constant: Any
    torque_limit: Any
    encoder_counts: Any
    armature: Any
    viscous: Any
    coulomb: Any
    stribeck_static: Any
    stribeck_velocity: Any
    coulomb_smoothing: Any

    @property
    def encoder_resolution(self):
        """Joint angle per encoder count [rad], shape (2,)."""
        return 2.0 * jnp.pi / self.encoder_counts

    def current_to_torque(self, current):
        """Motor current [A] -> joint torque [N m] through gear and efficiency, (..., 2)."""
        return current * self.torque_constant * self.gear_ratio * self.efficiency

    def torque_to_current(self, torque):
        """Joint torque [N m] -> motor current [A], (..., 2)."""
        return torque / (self.torque_constant * self.gear_ratio * self.efficiency)


@pytree_dataclass
class FiveBarParams:
    """Geometry, link inertia, payload, gravity and actuators of the five-bar.

    lengths (5,) [m] = (L1..L5); per link (2, 3, 4, 5): mass (4,) [kg], inertia (4,) [kg m^2,
    Izz about the centre of mass], com_distance (4,) [m, from the proximal joint along the
    link], com_angle (4,) [rad, beta_i, offset of the centre of mass from the link axis];
    payload_mass [kg, point mass at P]; gravity (2,) [m/s^2]; actuators: ActuatorParams;
    drive: DriveParams (latency, current loop, transmission; default the ideal drive).
    """

    lengths: Any
    mass: Any
    inertia: Any
    com_distance: Any
    com_angle: Any
    payload_mass: Any
    gravity: Any
    actuators: ActuatorParams
    drive: DriveParams = dataclasses.field(default_factory=DriveParams.ideal)
    working_mode: tuple = static_field(PAPER_WORKING_MODE)
    assembly_mode: int = static_field(PAPER_ASSEMBLY_MODE)

    @staticmethod
    def paper() -> "FiveBarParams":
        """The paper's robot (Tables 1 and 2, gravity -9.8 m/s^2 along y), no friction/armature.

        The leaves are float64 NumPy arrays holding the values as written; JAX casts them to
        its precision where they are used (so saving writes 0.15, not its float32 rounding)."""
        n = 66.0
        return FiveBarParams(
            lengths=np.array([0.200, 0.150, 0.300, 0.300, 0.150]),
            mass=np.array([0.079, 0.196, 0.194, 0.079]),
            inertia=np.array([186.95e-6, 1589.29e-6, 1517.91e-6, 186.95e-6]),
            com_distance=np.array([0.08043, 0.12492, 0.12284, 0.08043]),
            com_angle=np.zeros(4),
            payload_mass=np.array(0.0),
            gravity=np.array([0.0, -9.8]),
            actuators=ActuatorParams(
                gear_ratio=np.full(2, n),
                efficiency=np.full(2, 0.5),
                torque_constant=np.full(2, 25.9e-3),
                torque_limit=np.full(2, 1.7),
                encoder_counts=np.full(2, 2000.0 * n),
                armature=np.zeros(2),
                viscous=np.zeros(2),
                coulomb=np.zeros(2),
                stribeck_static=np.zeros(2),
                stribeck_velocity=np.full(2, 0.05),
                coulomb_smoothing=np.full(2, 0.01),
            ),
        )

    @staticmethod
    def virtual_robot() -> "FiveBarParams":
        """The built-in virtual robot: the paper's links with a realistic drive train.

        Armature: RE30 rotor 33.5 g cm^2 plus GP32 gearbox 0.8 g cm^2, times 66^2
        (= 0.0149 kg m^2 at the joint, about ten times link 2's inertia about its pivot).
        Friction of the order seen on such a gearbox at the joint: 0.02 N m s/rad viscous,
        0.04 N m Coulomb. These are the "hidden" values the identification must recover.
        """
        p = FiveBarParams.paper()
        rotor = 33.5e-7 + 0.8e-7
        a = p.actuators
        return p.replace(
            actuators=a.replace(
                armature=np.full(2, rotor * 66.0**2),
                viscous=np.array([0.020, 0.024]),
                coulomb=np.array([0.040, 0.035]),
            )
        )

    def astype(self, dtype) -> "FiveBarParams":
        """All array leaves cast to ``dtype`` (e.g. jnp.float32 for batched accelerator runs)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    @property
    def dtype(self):
        return jnp.asarray(self.lengths).dtype


# The fields' shapes, used by validation and by the JSON form.
_ROBOT_SHAPES = {
    "lengths": (5,),
    "mass": (4,),
    "inertia": (4,),
    "com_distance": (4,),
    "com_angle": (4,),
    "payload_mass": (),
    "gravity": (2,),
}
_ACTUATOR_FIELDS = tuple(f.name for f in dataclasses.fields(ActuatorParams))
_POSITIVE = {"lengths", "gear_ratio", "torque_constant", "torque_limit", "encoder_counts",
             "stribeck_velocity", "coulomb_smoothing"}
_NON_NEGATIVE = {"mass", "inertia", "com_distance", "payload_mass", "armature", "viscous",
                 "coulomb", "stribeck_static"}


def validate_params(p: FiveBarParams) -> FiveBarParams:
    """Raise ParamsError naming the first bad field; return ``p`` unchanged when valid.

    Checks shapes, finiteness, signs, efficiency in (0, 1], an assemblable geometry
    (each leg and the base can close the loop), the static modes and the physical range of
    every value (fivebar_jax.spec.ranges.PHYSICAL_RANGES, the gain file's ranges too).
    """
    values = {name: getattr(p, name) for name in _ROBOT_SHAPES}
    values.update({name: getattr(p.actuators, name) for name in _ACTUATOR_FIELDS})
    for name, value in values.items():
        shape = _ROBOT_SHAPES.get(name, (2,))
        arr = np.asarray(value, dtype=float)
        if arr.shape != shape:
            raise ParamsError(f"params.{name}: expected shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ParamsError(f"params.{name}: contains NaN or inf: {arr.tolist()}")
        if name in _POSITIVE and np.any(arr <= 0):
            raise ParamsError(f"params.{name}: must be > 0, got {arr.tolist()}")
        if name in _NON_NEGATIVE and np.any(arr < 0):
            raise ParamsError(f"params.{name}: must be >= 0, got {arr.tolist()}")
    mass = np.asarray(p.mass, dtype=float)
    if np.any(mass <= 0):
        raise ParamsError(f"params.mass: every link needs a positive mass, got {mass.tolist()}")
    eff = np.asarray(p.actuators.efficiency, dtype=float)
    if np.any((eff <= 0) | (eff > 1)):
        raise ParamsError(f"params.efficiency: must be in (0, 1], got {eff.tolist()}")
    l1, l2, l3, l4, l5 = np.asarray(p.lengths, dtype=float)
    if l1 > l2 + l3 + l4 + l5:
        raise ParamsError(f"params.lengths: base L1={l1} longer than the other links together; "
                          "the loop can never close")
    if tuple(p.working_mode) not in WORKING_MODES:
        raise ParamsError(f"params.working_mode: expected one of {WORKING_MODES}, "
                          f"got {p.working_mode}")
    try:
        validate_drive(p.drive)
    except ValueError as exc:
        raise ParamsError(f"params.{exc}") from None
    if p.drive.compliant and np.any(np.asarray(p.actuators.armature, dtype=float) <= 0):
        raise ParamsError("params.armature: a compliant transmission needs the rotor's "
                          "inertia (armature > 0)")
    if p.assembly_mode not in (-1, 1):
        raise ParamsError(f"params.assembly_mode: expected -1 or 1, got {p.assembly_mode}")
    values.update({name: getattr(p.drive, name) for name in DRIVE_FIELDS})
    for name, value in values.items():
        rng, unit = PHYSICAL_RANGES[name]
        arr = np.asarray(value, dtype=float).ravel()
        if not all(rng.contains(x) for x in arr):
            raise ParamsError(f"params.{name}: {arr.tolist()} outside the physical range "
                              f"[{rng.lo:g}, {rng.hi:g}] {unit} (fivebar_jax.spec.ranges)")
    return p
