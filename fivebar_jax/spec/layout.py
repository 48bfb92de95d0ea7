"""The layout of the files fivebar writes for the robot: the gain file (``GAIN_FILE``, what
``fb_load_gain_file`` reads), the plant file (``PLANT_FILE``, the simulated robot of
``fivebar-rt run --plant``) and the robot configuration (``ROBOT_FILE``, what
``fivebar-rt run/check --robot`` holds the gain file to).

All three are a TOML subset: ``schema = "..."`` first, ``[section]`` headers, ``key = value``
with numbers, booleans, strings without escapes and one-line arrays of numbers, and a last
``[checksum] sha256`` over every byte before the ``[checksum]`` line. Each section maps to a C
struct (``c_struct``) at ``c_path`` inside the file's struct; each key to a member of it.

A new section or key is one entry here (then ``python -m fivebar_jax.export.codegen``): the
writer, both validators, the C structs and key tables, the corpus and the fuzz dictionary
follow. The meaning of the values is checked by ``GAIN_RULES``, in that order (first refusal
wins), by the Python validator (fivebar_jax.export.gainfile) and the C one (gainfile.c) alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import struct

from fivebar_jax.spec.limits import RUNTIME_LIMITS
from fivebar_jax.spec.ranges import PHYSICAL_RANGES, Range

STR_MAX = 79  # characters of a string value (the C struct holds STR_MAX + 1)
MAX_BYTES = 65536  # largest file the loaders read


@dataclasses.dataclass(frozen=True)
class Key:
    """``kind``: "f" float (C double), "i" integer (C int, |x| < 2^31), "b" boolean (C int),
    "s" string (C char[STR_MAX + 1]); ``count``: 0 scalar, else the array length; ``range``:
    the values allowed (checked by the "ranges" rule; None: any); ``form`` of a string: "any",
    "name" (1..STR_MAX of [A-Za-z0-9_.-]) or "hex64" (64 lowercase hex digits); ``default``:
    None, the key is required; else the key is optional and an absent one reads as this value
    (a float, or a tuple of ``count`` floats; a section whose keys all have one may be absent)."""

    name: str
    kind: str
    count: int
    unit: str
    doc: str
    range: Range | None = None
    form: str = "any"
    default: float | tuple | None = None


@dataclasses.dataclass(frozen=True)
class Section:
    name: str
    doc: str
    keys: tuple
    c_struct: str
    c_path: str  # member path inside the file struct, e.g. "model.act"


@dataclasses.dataclass(frozen=True)
class Rule:
    """One check of a file's meaning: ``code`` (a STATUS name) on refusal."""

    name: str
    code: str
    doc: str


@dataclasses.dataclass(frozen=True)
class FileLayout:
    schema: str
    c_struct: str
    doc: str
    sections: tuple
    rules: tuple

    def section(self, name: str) -> Section:
        return next(s for s in self.sections if s.name == name)

    def keys(self):
        """(section, key) pairs in file order."""
        return [(s, k) for s in self.sections for k in s.keys]


def _physical(name: str, count: int, doc: str, kind: str = "f", default=None) -> Key:
    rng, unit = PHYSICAL_RANGES[name]
    return Key(name, kind, count, unit, doc, rng, default=default)


PROVENANCE = Section("provenance", "Where this file came from.", (
    Key("source_params_sha256", "s", 0, "-", "SHA-256 of the params JSON it was made from"),
    Key("source_gains_sha256", "s", 0, "-", "SHA-256 of the gains JSON"),
    Key("created", "s", 0, "-", "creation time, UTC, ISO 8601"),
    Key("package_version", "s", 0, "-", "fivebar_jax version that wrote it"),
    Key("generator", "s", 0, "-", "the command that wrote it"),
), "fb_provenance", "provenance")

ROBOT = Section("robot", "Which robot this file is for: fivebar-rt --robot ROBOT.toml checks "
                "both against the robot's configuration.", (
    Key("name", "s", 0, "-", "the robot's name", form="name"),
    Key("model_sha256", "s", 0, "-", "SHA-256 of the [model] and [actuators] values "
        "(model_identity_values)", form="hex64"),
), "fb_robot_id", "robot")

CONTROLLER = Section("controller", "The discrete controller (fivebar_jax.control.ctc."
                     "ControllerConfig); velocity_cutoff_hz = 0: raw encoder differences.", (
    Key("rate_hz", "f", 0, "Hz", "control rate", Range(1.0, 20000.0)),
    Key("tuned_rate_hz", "f", 0, "Hz", "the rate the gains were tuned for (must equal rate_hz)",
        Range(1.0, 20000.0)),
    Key("quantize", "b", 0, "-", "round the angles to encoder counts"),
    Key("velocity_cutoff_hz", "f", 0, "Hz", "low-pass cut-off on the differenced velocity; "
        "0: none", Range(0.0, 1e5)),
    Key("delay_ticks", "i", 0, "ticks", "ticks between measurement and torque",
        Range(allowed=(0, 1))),
    Key("integral_limit", "f", 0, "rad s", "clamp on the integral of the error",
        Range(1e-9, 10.0)),
    Key("saturate", "b", 0, "-", "clip torques at torque_limit (must be true)"),
), "fb_config", "controller")

GAINS = Section("gains", "CTC gains per joint (joint 2, joint 5).", (
    Key("kp", "f", 2, "1/s^2", "position gain", Range(1e-3, 1e8)),
    Key("kv", "f", 2, "1/s", "velocity gain", Range(1e-3, 1e5)),
    Key("ki", "f", 2, "1/s^3", "integral gain (0: PD)", Range(0.0, 1e11)),
), "fb_gains", "gains")

LIMITS = Section("limits", "Monitors of the runtime (fivebar_jax.spec.limits): each latches "
                 "a named fault.", tuple(
    Key(lim.name, lim.kind, lim.count, lim.unit, lim.doc, lim.range) for lim in RUNTIME_LIMITS
), "fb_limits", "limits")

MODEL = Section("model", "The model the CTC law inverts "
                "(fivebar_jax.model.params.FiveBarParams).", (
    _physical("lengths", 5, "L1..L5"),
    _physical("mass", 4, "per link (2, 3, 4, 5)"),
    _physical("inertia", 4, "Izz about the centre of mass, per link"),
    _physical("com_distance", 4, "from the proximal joint, per link"),
    _physical("com_angle", 4, "offset of the centre of mass from the link axis, per link"),
    _physical("payload_mass", 0, "point mass at P"),
    _physical("gravity", 2, "(x, y)"),
    _physical("working_mode", 2, "IK branch signs (leg 2, leg 5)", "i"),
    _physical("assembly_mode", 0, "FK branch sign", "i"),
), "fb_model", "model")

_ACTUATOR_DOCS = (
    ("gear_ratio", ""), ("efficiency", ""), ("torque_constant", "at the motor"),
    ("torque_limit", "at the joint: the controller saturates here"),
    ("encoder_counts", "per joint revolution"), ("armature", "reflected to the joint"),
    ("viscous", ""), ("coulomb", ""), ("stribeck_static", "breakaway above coulomb"),
    ("stribeck_velocity", ""), ("coulomb_smoothing", "velocity scale of the tanh"))
ACTUATORS = Section("actuators", "Drive train per joint (fivebar_jax.model.params.ActuatorParams).",
                    tuple(_physical(n, 2, d) for n, d in _ACTUATOR_DOCS),
                    "fb_actuators", "model.act")

DRIVE = Section("drive", "What the drive adds between the torque command and the joint "
                "(fivebar_jax.model.drive.DriveParams), as far as the loader's sampled-data rule "
                "models it; optional: absent keys are the ideal drive (written only when it is "
                "not ideal). The transmission's stiffness, damping and backlash and the encoder's "
                "side are not here: the rule and the monitors do not use them.", (
    _physical("latency", 0, "from the encoder reading to the applied torque; at most one "
              "period (whole ticks are controller.delay_ticks)", default=0.0),
    _physical("current_time_constant", 2, "first-order current (torque) loop; 0: ideal",
              default=(0.0, 0.0)),
), "fb_drive", "drive")

GAIN_RULES = (
    Rule("finite", "FB_ERR_NONFINITE", "every number finite"),
    Rule("gain_signs", "FB_ERR_NONPOSITIVE_GAIN", "kp > 0, kv > 0, ki >= 0"),
    Rule("continuous_stability", "FB_ERR_UNSTABLE_GAINS",
         "kv kp > ki per joint (Routh-Hurwitz of s^3 + kv s^2 + kp s + ki)"),
    Rule("rating", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         "torque_limit and max_velocity within RATING (relative tolerance)"),
    Rule("ranges", "FB_ERR_INVALID_VALUE", "every key with a range inside it; string forms"),
    Rule("geometry", "FB_ERR_INVALID_VALUE", "base L1 no longer than the other links together"),
    Rule("saturation_on", "FB_ERR_SATURATION_OFF", "controller.saturate is true"),
    Rule("rate_matches_tuning", "FB_ERR_RATE_MISMATCH",
         "controller.rate_hz equals controller.tuned_rate_hz"),
    Rule("drive_latency", "FB_ERR_INVALID_VALUE",
         "drive.latency at most one period at controller.rate_hz"),
    Rule("sampled_data_stability", "FB_ERR_SAMPLED_DATA_UNSTABLE",
         "each joint's discrete loop at rate_hz, with the [drive] latency and current loop "
         "(fivebar_jax.control.stability.joints_stable_with_drive): spectral radius <= "
         "exp(-SAMPLED_DATA_MIN_DECAY_RATE dt)"),
    Rule("model_hash", "FB_ERR_MODEL_HASH",
         "robot.model_sha256 equals the SHA-256 of the model and actuator values"),
)
_RULE = {r.name: r for r in GAIN_RULES}
SAMPLED_DATA_MIN_DECAY_RATE = 0.01  # [1/s], fivebar_jax.control.stability.DEFAULT_MIN_DECAY_RATE

GAIN_FILE = FileLayout(
    "fivebar-gains/2", "fb_gain_file",
    "Everything the robot loads: gains, controller settings, monitor limits, the model the CTC "
    "law inverts, the robot's identity and provenance.",
    (PROVENANCE, ROBOT, CONTROLLER, GAINS, LIMITS, MODEL, ACTUATORS, DRIVE), GAIN_RULES)

PLANT_FILE = FileLayout(
    "fivebar-plant/1", "fb_plant_file",
    "The simulated robot of fivebar-rt run --plant (differs from the controller's model).",
    (PROVENANCE, MODEL, ACTUATORS),
    (_RULE["finite"], _RULE["ranges"], _RULE["geometry"]))

ROBOT_FILE = FileLayout(
    "fivebar-robot/1", "fb_robot_file",
    "The robot's configuration: its name and the hash of the model it was identified as.",
    (ROBOT,), (_RULE["ranges"],))

LAYOUTS = (GAIN_FILE, PLANT_FILE, ROBOT_FILE)


def model_identity_values(doc: dict) -> bytes:
    """The bytes robot.model_sha256 hashes: every [model] then [actuators] value in layout
    order, floats as IEEE-754 binary64 little-endian, integers as int32 little-endian."""
    out = bytearray()
    for section in (MODEL, ACTUATORS):
        for key in section.keys:
            v = doc[section.name][key.name]
            for x in (v if key.count else [v]):
                out += struct.pack("<d", float(x)) if key.kind == "f" else struct.pack("<i", x)
    return bytes(out)


def model_sha256(doc: dict) -> str:
    """robot.model_sha256 of a file's {section: {key: value}}."""
    return hashlib.sha256(model_identity_values(doc)).hexdigest()
