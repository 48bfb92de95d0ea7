"""The runtime monitors' settings (the gain file's [limits] section): range, unit and the safe
default derived from the robot (``default_limits``). The C runtime reads them from the gain
file; ``fivebar export`` fills in the defaults the user does not give."""

from __future__ import annotations

import dataclasses
import math

from fivebar_jax.spec.ranges import RATING, Range


@dataclasses.dataclass(frozen=True)
class RuntimeLimit:
    """One [limits] key: ``kind`` "f" (float) or "i" (integer), ``count`` 0 (scalar) or the
    per-joint 2; ``default`` is how ``default_limits`` derives it (documentation)."""

    name: str
    kind: str
    count: int
    range: Range
    unit: str
    default: str
    doc: str


STOP_ZERO, STOP_HOLD = 0, 1

RUNTIME_LIMITS = (
    RuntimeLimit("max_velocity", "f", 2, Range(1e-2, 1e3), "rad/s", "the rated joint velocity",
                 "raw encoder velocity above it: overspeed fault (and the reference's bound)"),
    RuntimeLimit("singularity_margin", "f", 0, Range(1e-2, 0.5), "-", "0.05",
                 "|sin| singularity measure below it: singularity fault; the reference must "
                 "keep it too"),
    RuntimeLimit("tracking_error_limit", "f", 2, Range(1e-4, 1.0), "rad",
                 "the angle covered in 10 ms at max_velocity",
                 "|theta_ref - theta_m| above it: tracking_error fault"),
    RuntimeLimit("saturation_time_limit", "f", 0, Range(1e-3, 1.0), "s", "0.1 s",
                 "a joint's torque saturated for longer: saturation_time fault"),
    RuntimeLimit("stuck_encoder_time", "f", 0, Range(1e-3, 1.0), "s", "0.02 s",
                 "window of the stuck-encoder monitor"),
    RuntimeLimit("stuck_encoder_counts", "i", 0, Range(1, 10000), "counts", "4 counts",
                 "a joint saturated over the whole window that moved fewer counts: "
                 "stuck_encoder fault"),
    RuntimeLimit("overrun_limit", "i", 0, Range(1, 1000), "ticks", "3",
                 "that many consecutive overruns: overrun fault"),
    RuntimeLimit("stop_mode", "i", 0, Range(allowed=(STOP_ZERO, STOP_HOLD)), "-", "1 (hold)",
                 "after the controlled stop's deceleration to rest: 0 zero torque, 1 hold the "
                 "position (CTC at rest: the model's gravity compensated) for hold_time, then "
                 "zero torque"),
    RuntimeLimit("stop_deceleration", "f", 2, Range(1e-1, 1e4), "rad/s^2",
                 "max_velocity / 0.5 s",
                 "peak joint deceleration of the controlled stop: along the path the reference "
                 "is time-scaled to rest over 1.5 max_j |omega_ref_j| / stop_deceleration_j "
                 "(smoothstep of the path speed); otherwise each joint decelerates at it from "
                 "its measured velocity"),
    RuntimeLimit("hold_time", "f", 0, Range(0.0, 3600.0), "s", "1 s",
                 "how long the controlled stop holds at rest (stop_mode 1) before the torque "
                 "goes to zero"),
)


def default_limits() -> dict:
    """The safe defaults of every [limits] key for the rated hardware (values as the gain file
    holds them: floats, ints, per-joint lists of 2)."""
    vmax = RATING["velocity_rad_s"]
    return {
        "max_velocity": [vmax, vmax],
        "singularity_margin": 0.05,
        "tracking_error_limit": [vmax * 0.01, vmax * 0.01],
        "saturation_time_limit": 0.1,
        "stuck_encoder_time": 0.02,
        "stuck_encoder_counts": 4,
        "overrun_limit": 3,
        "stop_mode": STOP_HOLD,
        "stop_deceleration": [vmax / 0.5, vmax / 0.5],
        "hold_time": 1.0,
    }


assert [lim.name for lim in RUNTIME_LIMITS] == list(default_limits()), "limits table/defaults"
assert all(math.isfinite(lim.range.hi) or lim.range.allowed for lim in RUNTIME_LIMITS)
