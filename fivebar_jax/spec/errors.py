"""The codes of the gain-file loader and validator (``STATUS``) and the runtime's latched
faults (``FAULTS``). The C enums ``fb_status`` / ``fb_fault``, their name and summary tables,
``fivebar_jax.export.gainfile.ERROR_CODES`` and the README's tables come from these."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Status:
    """One refusal: C enumerator ``name`` = ``number`` (also the exit status of
    ``fivebar-rt check``); ``summary`` starts the one-line message; ``meaning`` documents it."""

    name: str
    number: int
    summary: str
    meaning: str


STATUS = (
    Status("FB_OK", 0, "ok", "the file is valid"),
    Status("FB_ERR_IO", 1, "cannot read the file", "cannot open or read the file"),
    Status("FB_ERR_TOO_LARGE", 2, "file too large", "larger than the loader's 64 KiB"),
    Status("FB_ERR_ENCODING", 3, "not printable ASCII",
           "a byte that is not printable ASCII, tab or newline (CR only before LF)"),
    Status("FB_ERR_SYNTAX", 4, "syntax error",
           "not [section], key = value or a comment (also valid TOML outside the subset)"),
    Status("FB_ERR_SCHEMA", 5, "wrong or missing schema", "schema missing, wrong or not first"),
    Status("FB_ERR_UNKNOWN_SECTION", 6, "unknown section", "a section the layout lacks"),
    Status("FB_ERR_UNKNOWN_KEY", 7, "unknown key", "a key the layout lacks"),
    Status("FB_ERR_DUPLICATE_KEY", 8, "duplicate key or section", "a key or section twice"),
    Status("FB_ERR_MISSING_KEY", 9, "missing key", "a key of the layout absent"),
    Status("FB_ERR_TYPE", 10, "wrong value type or length",
           "wrong value type, array length or string length"),
    Status("FB_ERR_CHECKSUM", 11, "bad checksum",
           "[checksum] sha256 absent, malformed, not last, or not matching"),
    Status("FB_ERR_NONFINITE", 12, "NaN or inf", "NaN, inf, or a number that overflows"),
    Status("FB_ERR_NONPOSITIVE_GAIN", 13, "non-positive gain", "kp <= 0, kv <= 0 or ki < 0"),
    Status("FB_ERR_UNSTABLE_GAINS", 14, "gains outside the stability region",
           "continuous loop not Hurwitz: kv kp <= ki (Routh-Hurwitz of s^3 + kv s^2 + kp s + ki)"),
    Status("FB_ERR_LIMIT_EXCEEDS_ACTUATOR", 15, "limit beyond the actuator's rating",
           "torque_limit or max_velocity above the rating by more than its tolerance"),
    Status("FB_ERR_INVALID_VALUE", 16, "value out of range",
           "a value outside its physical range or allowed set, or an impossible geometry"),
    Status("FB_ERR_SAMPLED_DATA_UNSTABLE", 17, "gains unstable at the file's rate",
           "a joint's discrete closed loop (encoder differences, filter, integral, hold, "
           "delay at controller.rate_hz, the [drive] latency and current loop) has a pole "
           "outside the decay bound"),
    Status("FB_ERR_RATE_MISMATCH", 18, "rate differs from the tuning",
           "controller.rate_hz is not the controller.tuned_rate_hz the gains were tuned for"),
    Status("FB_ERR_SATURATION_OFF", 19, "saturation off",
           "controller.saturate = false: the torque would not be limited to torque_limit"),
    Status("FB_ERR_NOT_REGULAR_FILE", 20, "not a regular file",
           "a directory, FIFO, device or socket given as the file"),
    Status("FB_ERR_MODEL_HASH", 21, "model hash does not match",
           "robot.model_sha256 is not the SHA-256 of the file's model and actuator values"),
    Status("FB_ERR_WRONG_ROBOT", 22, "file is for another robot",
           "robot name or model hash differs from the robot configuration's"),
)


@dataclasses.dataclass(frozen=True)
class Fault:
    """One latched runtime fault: ``name`` as printed and logged (C ``FB_FAULT_<NAME>``),
    ``stop``: "zero" (zero torque at once: the readings or the output cannot be trusted) or
    "controlled" (the readings can be trusted: decelerate to rest, along the reference's path
    where the reference can be trusted, then what ``limits.stop_mode`` selects: hold or zero)."""

    name: str
    number: int
    stop: str
    meaning: str


FAULTS = (
    Fault("none", 0, "zero", "no fault"),
    Fault("nonfinite", 1, "zero", "NaN/inf in a reading or a torque"),
    Fault("encoder_lost", 2, "zero", "the hardware reported no valid encoder reading"),
    Fault("overspeed", 3, "zero", "raw encoder velocity beyond limits.max_velocity"),
    Fault("singularity", 4, "zero",
          "unassemblable reading or a singularity measure below limits.singularity_margin"),
    Fault("tracking_error", 5, "controlled",
          "|theta_ref - theta| beyond limits.tracking_error_limit"),
    Fault("saturation_time", 6, "controlled",
          "torque saturated for longer than limits.saturation_time_limit"),
    Fault("stuck_encoder", 7, "zero",
          "torque saturated for limits.stuck_encoder_time with fewer than "
          "limits.stuck_encoder_counts counts of measured motion (blocked robot or frozen "
          "encoder)"),
    Fault("overrun", 8, "controlled",
          "limits.overrun_limit late ticks in a row (the encoder read more than 1.5 periods "
          "after the previous one, or on hardware a tick that ended past its deadline)"),
    Fault("torque_write", 9, "zero", "the hardware refused a torque command"),
    Fault("reference", 10, "controlled",
          "a reference mid-run that is NaN/inf, faster than limits.max_velocity or jumps more "
          "than max_velocity allows in a tick (the stop then decelerates each joint from its "
          "measured velocity: the path cannot be trusted)"),
)


def status_number(name: str) -> int:
    return next(s.number for s in STATUS if s.name == name)


def fault_number(name: str) -> int:
    return next(f.number for f in FAULTS if f.name == name)
