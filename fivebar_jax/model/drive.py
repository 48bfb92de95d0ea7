"""What a real drive adds between the controller's torque and the link: latency, the current
(torque) loop, and a transmission of finite stiffness with damping and backlash.

Per actuated joint, in joint-side units (angles and torques at the gearbox output; the rotor's
inertia is ``ActuatorParams.armature``, already reflected through the gear):

    latency      the command computed from the encoder reading of tick k reaches the motor
                 ``latency`` s after that reading (0 <= latency <= one control period; whole
                 ticks more are ``ControllerConfig.delay_ticks``).
    current loop d tau_m / dt = (tau_cmd - tau_m) / current_time_constant   (0: tau_m = tau_cmd)
    transmission "rigid": motor and link move together (today's model: the armature and the
                 friction act on the joint). "compliant": the rotor (armature, friction) and the
                 link are two bodies coupled by the transmission torque

                     tau_t = stiffness * dead_band(phi - theta, backlash / 2)
                             + damping * (phi_dot - theta_dot)

                 on the link and -tau_t on the rotor (phi: the rotor angle at the joint side).
                 This is MuJoCo's fixed tendon with stiffness, damping and a springlength dead
                 band [-backlash / 2, backlash / 2] (its damping acts over the whole band too),
                 which the MJCF of such a robot uses and the tests compare with.
    encoder      "motor": the encoder reads phi (the usual: it sits on the motor shaft),
                 "link": it reads theta (compliant transmissions only; rigid: the same angle).

The ideal drive (``DriveParams.ideal()``: rigid, no latency, no current-loop lag) is today's
model: plants built from params with it are the rigid ``AnalyticPlant``, bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.struct import pytree_dataclass, static_field

TRANSMISSIONS = ("rigid", "compliant")
ENCODER_SIDES = ("motor", "link")
DRIVE_FIELDS = ("latency", "current_time_constant", "stiffness", "damping", "backlash")
DRIVE_SHAPES = {"latency": (), "current_time_constant": (2,), "stiffness": (2,),
                "damping": (2,), "backlash": (2,)}


@pytree_dataclass
class DriveParams:
    """The drive of both actuated joints (see the module docstring).

    latency () [s]; current_time_constant (2,) [s]; stiffness (2,) [N m/rad at the joint];
    damping (2,) [N m s/rad]; backlash (2,) [rad at the joint, the whole dead band];
    transmission: "rigid" or "compliant" (static); encoder: "motor" or "link" (static).
    Stiffness, damping and backlash act only with a compliant transmission.
    """

    latency: Any = dataclasses.field(default_factory=lambda: np.zeros(()))
    current_time_constant: Any = dataclasses.field(default_factory=lambda: np.zeros(2))
    stiffness: Any = dataclasses.field(default_factory=lambda: np.zeros(2))
    damping: Any = dataclasses.field(default_factory=lambda: np.zeros(2))
    backlash: Any = dataclasses.field(default_factory=lambda: np.zeros(2))
    transmission: str = static_field("rigid")
    encoder: str = static_field("motor")

    def __post_init__(self):
        if self.transmission not in TRANSMISSIONS:
            raise ValueError(f"drive.transmission must be one of {TRANSMISSIONS}, "
                             f"got {self.transmission!r}")
        if self.encoder not in ENCODER_SIDES:
            raise ValueError(f"drive.encoder must be one of {ENCODER_SIDES}, "
                             f"got {self.encoder!r}")

    @staticmethod
    def ideal() -> "DriveParams":
        """Rigid transmission, no latency, an ideal current loop: today's model."""
        return DriveParams()

    @property
    def compliant(self) -> bool:
        return self.transmission == "compliant"

    @property
    def encoder_on_motor(self) -> bool:
        """Whether the encoder reads the rotor (only a compliant transmission tells apart)."""
        return self.compliant and self.encoder == "motor"


def concretely_zero(x) -> bool:
    """Whether x is known (not traced) to be all zeros."""
    try:
        return bool(np.all(np.asarray(x) == 0))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
            jax.errors.TracerBoolConversionError):
        return False


def concretely_nonzero(x) -> bool:
    """Whether x is known (not traced) to have a nonzero entry."""
    try:
        return bool(np.any(np.asarray(x) != 0))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
            jax.errors.TracerBoolConversionError):
        return False


def is_ideal(drive: DriveParams) -> bool:
    """Whether the drive is the ideal one (rigid, zero latency and current-loop lag). Needs
    concrete values (outside jit); traced values count as not ideal."""
    return (not drive.compliant and concretely_zero(drive.latency)
            and concretely_zero(drive.current_time_constant))


def validate_drive(d: DriveParams, period: float | None = None) -> DriveParams:
    """Raise ValueError naming the first bad field (shape, finiteness, sign; a compliant
    transmission needs stiffness > 0; latency <= ``period`` when given); return ``d``."""
    for name in DRIVE_FIELDS:
        v = np.asarray(getattr(d, name), dtype=float)
        if v.shape != DRIVE_SHAPES[name]:
            raise ValueError(f"drive.{name}: expected shape {DRIVE_SHAPES[name]}, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"drive.{name}: contains NaN or inf: {v.tolist()}")
        if np.any(v < 0):
            raise ValueError(f"drive.{name}: must be >= 0, got {v.tolist()}")
    if d.compliant and np.any(np.asarray(d.stiffness) <= 0):
        raise ValueError("drive.stiffness: a compliant transmission needs stiffness > 0, got "
                         f"{np.asarray(d.stiffness).tolist()}")
    if period is not None and float(d.latency) > period * (1 + 1e-9):
        raise ValueError(f"drive.latency: {float(d.latency)} s is more than one control period "
                         f"({period} s); use the controller's delay_ticks for whole ticks")
    return d


def dead_band(x, half_width, smoothing=0.0):
    """x moved towards 0 by ``half_width``, 0 inside [-half_width, half_width] (the backlash:
    no torque until the gap closes). smoothing > 0 [rad]: the softplus version
    s*softplus((x - h)/s) - s*softplus((-x - h)/s), smooth for gradients, within s*log 2 of
    the hard one (and equal to x when half_width = 0)."""
    if smoothing == 0.0:
        return jnp.where(x > half_width, x - half_width,
                         jnp.where(x < -half_width, x + half_width, 0.0 * x))
    s = smoothing
    return s * (jax.nn.softplus((x - half_width) / s) - jax.nn.softplus((-x - half_width) / s))


def transmission_torque(d: DriveParams, twist, twist_rate, smoothing=0.0):
    """Torque [N m] the transmission applies to the link (and minus it to the rotor) at twist
    phi - theta [rad] and its rate [rad/s], (..., 2)."""
    return (d.stiffness * dead_band(twist, 0.5 * d.backlash, smoothing)
            + d.damping * twist_rate)


def current_loop_decay(time_constant, h):
    """exp(-h / T), the fraction of the torque error left after h [s] of the first-order
    current loop (T = 0, the ideal loop: 0). Differentiable in T, also at T = 0."""
    t = jnp.asarray(time_constant)
    safe = jnp.where(t > 0, t, 1.0)
    return jnp.where(t > 0, jnp.exp(-h / safe), 0.0)
