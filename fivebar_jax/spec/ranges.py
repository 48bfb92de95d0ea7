"""The physical range of every model and actuator value, and the hardware's rating.

``fivebar_jax.model.params.validate_params``, the gain-file validator (Python) and the C loader
(generated ``FB_RANGES``) refuse a value outside its range. The ranges are wide enough for
any five-bar of bench size and narrow enough that a unit slip (mm for m, g for kg), an
identification that ran off, or an attack value (1e300, 1e-300, subnormals) is refused.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Range:
    """lo <= x <= hi (both inclusive), or x in ``allowed`` when that is given."""

    lo: float = -math.inf
    hi: float = math.inf
    allowed: tuple = ()

    def contains(self, x) -> bool:
        if self.allowed:
            return x in self.allowed
        return self.lo <= x <= self.hi  # False for NaN

    def describe(self) -> str:
        if self.allowed:
            return "one of " + ", ".join(str(a).lower() for a in self.allowed)
        return f"in [{self.lo:g}, {self.hi:g}]"


# name (as in FiveBarParams / ActuatorParams) -> (range, unit)
PHYSICAL_RANGES = {
    # geometry and links: per-link arrays (link 2, link 3, link 4, link 5)
    "lengths": (Range(1e-3, 2.0), "m"),
    "mass": (Range(1e-4, 50.0), "kg"),
    "inertia": (Range(0.0, 10.0), "kg m^2"),
    "com_distance": (Range(0.0, 2.0), "m"),
    "com_angle": (Range(-math.pi, math.pi), "rad"),
    "payload_mass": (Range(0.0, 20.0), "kg"),
    "gravity": (Range(-20.0, 20.0), "m/s^2"),
    "working_mode": (Range(allowed=(-1, 1)), "-"),
    "assembly_mode": (Range(allowed=(-1, 1)), "-"),
    # drive train: per joint (joint 2, joint 5)
    "gear_ratio": (Range(1e-2, 1e4), "-"),
    "efficiency": (Range(1e-2, 1.0), "-"),
    "torque_constant": (Range(1e-5, 10.0), "N m/A"),
    "torque_limit": (Range(1e-4, 100.0), "N m"),
    "encoder_counts": (Range(4.0, 1e10), "counts/rev"),
    "armature": (Range(0.0, 10.0), "kg m^2"),
    "viscous": (Range(0.0, 100.0), "N m s/rad"),
    "coulomb": (Range(0.0, 100.0), "N m"),
    "stribeck_static": (Range(0.0, 100.0), "N m"),
    "stribeck_velocity": (Range(1e-6, 100.0), "rad/s"),
    "coulomb_smoothing": (Range(1e-6, 100.0), "rad/s"),
    # the drive between motor and link (fivebar_jax.model.drive)
    "latency": (Range(0.0, 0.01), "s"),
    "current_time_constant": (Range(0.0, 0.01), "s"),
    "stiffness": (Range(0.0, 1e7), "N m/rad"),
    "damping": (Range(0.0, 1e3), "N m s/rad"),
    "backlash": (Range(0.0, 0.1), "rad"),
}

# The hardware this runtime drives (Maxon RE30 + GP32 66:1, EPOS2 24/2). torque_limit and
# max_velocity beyond the rating by more than ``tolerance`` (relative; a float32 round trip of
# 1.7 is not a request for more torque) are refused with FB_ERR_LIMIT_EXCEEDS_ACTUATOR.
RATING = {
    # 1.7 N m continuous at the joint: about 2 A through Kt 25.9 mN m/A, 66:1, 50 %
    "torque_nm": 1.7,
    # the GP32's 6000 rpm input speed through 66:1 [rad/s]
    "velocity_rad_s": 6000.0 * 2.0 * math.pi / 60.0 / 66.0,
    "tolerance": 1e-6,
}

# What ``fivebar identify`` may return, against the prior it was given (CAD masses and
# inertias, the datasheet's rotor inertia as armature): an identified link mass, link inertia
# or armature outside ratio x the prior's value is a torque logged in another unit (mN m for
# N m), a log of another robot or a fit that ran off, and is refused (Python only). Two
# orders of magnitude: a short, poorly exciting run moves a link's inertia to 0.06 x the CAD
# value and is still a fit of this robot.
IDENTIFIED_TO_PRIOR = {"ratio": Range(0.01, 100.0),
                       "fields": ("mass", "inertia", "armature")}
