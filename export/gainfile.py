"""The gain file: what the robot loads (schema ``fivebar-gains/1``), and the plant file.

A human-readable TOML file, SI units, one file with the gains, the controller settings, the
limits, the model parameters the computed-torque law needs, provenance and a checksum::

    schema = "fivebar-gains/1"
    [provenance]   source_params_sha256, source_gains_sha256, created, package_version, generator
    [controller]   rate_hz, quantize, velocity_cutoff_hz (0: no filter), delay_ticks,
                   integral_limit            (fivebar_jax.control.ControllerConfig)
                   saturate
    [gains]        kp, kv, ki                (per joint: joint 2, joint 5)
    [limits]       max_velocity [rad/s], singularity_margin  (the runtime's safety monitors)
    [model]        lengths, mass, inertia, com_distance, com_angle, payload_mass, gravity,
                   working_mode, assembly_mode           (fivebar_jax.model.params.FiveBarParams)
    [actuators]    the ActuatorParams fields; torque_limit is where the controller saturates
    [checksum]     sha256 = SHA-256 of every byte before the "[checksum]" line

The C loader (export/runtime/src/gainfile.c) and ``read_gain_file`` here refuse the same
files with the same codes (``ERROR_CODES``, mirrored from fivebar/fivebar.h): unknown or
missing keys, a wrong schema, a bad checksum, NaN/inf, non-positive gains, gains outside the
stability region (Routh-Hurwitz of s^3 + kv s^2 + kp s + ki: kp, kv > 0, ki >= 0,
kv kp > ki), limits beyond the actuator's rating (``RATED_TORQUE_NM``,
``RATED_VELOCITY_RAD_S``), and any other value out of range.

The plant file (schema ``fivebar-plant/1``: provenance, model, actuators, checksum) gives
``fivebar-rt run --plant`` a simulated robot that differs from the controller's model.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import math
import tomllib

import numpy as np

from fivebar_jax.io.atomic import write_text_atomic
from fivebar_jax.control.ctc import ControllerConfig, Gains
from fivebar_jax.model.params import ActuatorParams, FiveBarParams, ParamsError
from fivebar_jax.io.params_json import params_from_dict, params_to_dict

SCHEMA = "fivebar-gains/1"
PLANT_SCHEMA = "fivebar-plant/1"

# The hardware's rating (FB_RATED_* in export/runtime/include/fivebar/fivebar.h; a test holds
# the two equal): 1.7 N m continuous joint torque; the GP32's 6000 rpm input speed over 66:1.
RATED_TORQUE_NM = 1.7
RATED_VELOCITY_RAD_S = 6000.0 * 2.0 * math.pi / 60.0 / 66.0
RATING_TOLERANCE = 1e-6  # FB_RATING_TOLERANCE: a float32 round trip of 1.7 is not beyond 1.7
DEFAULT_SINGULARITY_MARGIN = 0.05  # kinematics.DEFAULT_SINGULARITY_MARGIN

# fb_status of fivebar.h: one code per refusal.
ERROR_CODES = {
    "FB_OK": 0,
    "FB_ERR_IO": 1,
    "FB_ERR_TOO_LARGE": 2,
    "FB_ERR_ENCODING": 3,
    "FB_ERR_SYNTAX": 4,
    "FB_ERR_SCHEMA": 5,
    "FB_ERR_UNKNOWN_SECTION": 6,
    "FB_ERR_UNKNOWN_KEY": 7,
    "FB_ERR_DUPLICATE_KEY": 8,
    "FB_ERR_MISSING_KEY": 9,
    "FB_ERR_TYPE": 10,
    "FB_ERR_CHECKSUM": 11,
    "FB_ERR_NONFINITE": 12,
    "FB_ERR_NONPOSITIVE_GAIN": 13,
    "FB_ERR_UNSTABLE_GAINS": 14,
    "FB_ERR_LIMIT_EXCEEDS_ACTUATOR": 15,
    "FB_ERR_INVALID_VALUE": 16,
}
MAX_BYTES = 65536
STR_MAX = 79


class GainFileError(ValueError):
    """A gain or plant file refused; ``code`` is the loader's FB_ERR_* name."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{message} [{code}]")
        self.code = code
        self.detail = message


@dataclasses.dataclass(frozen=True)
class Limits:
    """The runtime's safety monitors: raw encoder velocity above ``max_velocity`` (2,) [rad/s]
    or a singularity measure below ``singularity_margin`` puts it in its safe state."""

    max_velocity: tuple = (RATED_VELOCITY_RAD_S, RATED_VELOCITY_RAD_S)
    singularity_margin: float = DEFAULT_SINGULARITY_MARGIN


@dataclasses.dataclass(frozen=True)
class GainFile:
    """The contents of a gain file; ``sha256`` is its checksum."""

    params: FiveBarParams
    gains: Gains
    config: ControllerConfig
    limits: Limits
    provenance: dict
    sha256: str = ""


# ---- the key layout (the C loader's GAIN_KEYS / PLANT_KEYS) ----------------------------------
# kind: "f" float, "i" integer, "b" bool, "s" string; n: array length (0: scalar)
_PROVENANCE = {"source_params_sha256": ("s", 0), "source_gains_sha256": ("s", 0),
               "created": ("s", 0), "package_version": ("s", 0), "generator": ("s", 0)}
_CONTROLLER = {"rate_hz": ("f", 0), "quantize": ("b", 0), "velocity_cutoff_hz": ("f", 0),
               "delay_ticks": ("i", 0), "integral_limit": ("f", 0), "saturate": ("b", 0)}
_GAINS = {"kp": ("f", 2), "kv": ("f", 2), "ki": ("f", 2)}
_LIMITS = {"max_velocity": ("f", 2), "singularity_margin": ("f", 0)}
_MODEL = {"lengths": ("f", 5), "mass": ("f", 4), "inertia": ("f", 4), "com_distance": ("f", 4),
          "com_angle": ("f", 4), "payload_mass": ("f", 0), "gravity": ("f", 2),
          "working_mode": ("i", 2), "assembly_mode": ("i", 0)}
_ACTUATORS = {f.name: ("f", 2) for f in dataclasses.fields(ActuatorParams)}
GAIN_LAYOUT = {"provenance": _PROVENANCE, "controller": _CONTROLLER, "gains": _GAINS,
               "limits": _LIMITS, "model": _MODEL, "actuators": _ACTUATORS}
PLANT_LAYOUT = {"provenance": _PROVENANCE, "model": _MODEL, "actuators": _ACTUATORS}


# ---- writing ---------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))  # shortest repr that round-trips: exact through strtod


def render_sections(schema: str, sections: dict, comments: dict | None = None) -> str:
    """TOML text of {section: {key: value}} with a fresh checksum (no validation: the corpus
    generator writes malformed files through this)."""
    comments = comments or {}
    out = [f'schema = "{schema}"', "# SI units; per-joint arrays are (joint 2, joint 5), "
           "per-link arrays (link 2, link 3, link 4, link 5)."]
    for name, keys in sections.items():
        out.append("")
        if name in comments:
            out.extend(f"# {line}" for line in comments[name].splitlines())
        out.append(f"[{name}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in keys.items())
    return stamp_checksum("\n".join(out) + "\n\n")


def stamp_checksum(body: str) -> str:
    """Append the [checksum] section (SHA-256 of ``body``)."""
    digest = hashlib.sha256(body.encode("ascii")).hexdigest()
    return f'{body}[checksum]\nsha256 = "{digest}"\n'


_COMMENTS = {
    "provenance": "Where this file came from.",
    "controller": "The discrete controller (fivebar_jax.control.ControllerConfig); "
                  "velocity_cutoff_hz = 0: raw encoder differences.",
    "gains": "CTC gains: kp [1/s^2], kv [1/s], ki [1/s^3]. Stable iff kp, kv > 0, ki >= 0, "
             "kv kp > ki.",
    "limits": f"Safety monitors of the runtime: max_velocity [rad/s] (rating "
              f"{RATED_VELOCITY_RAD_S:.4g}),\nsingularity_margin [|sin| measure].",
    "model": "The model the CTC law inverts (fivebar_jax.model.params.FiveBarParams).",
    "actuators": f"Drive train; torque_limit [N m] is where the controller saturates "
                 f"(rating {RATED_TORQUE_NM} N m).",
}


def _floats(x) -> list:
    return [float(v) for v in np.broadcast_to(np.asarray(x, dtype=float), (2,))]


def _model_sections(params: FiveBarParams) -> dict:
    d = params_to_dict(params)
    model = {k: d[k] for k in ("lengths", "mass", "inertia", "com_distance", "com_angle",
                               "payload_mass", "gravity")}
    model["working_mode"] = [int(s) for s in d["working_mode"]]
    model["assembly_mode"] = int(d["assembly_mode"])
    return {"model": model, "actuators": dict(d["actuators"])}


def gain_file_sections(gf: GainFile) -> dict:
    c = gf.config
    prov = {k: str(gf.provenance.get(k, "")) for k in _PROVENANCE}
    return {
        "provenance": prov,
        "controller": {"rate_hz": float(c.rate_hz), "quantize": bool(c.quantize),
                       "velocity_cutoff_hz": float(c.velocity_cutoff_hz or 0.0),
                       "delay_ticks": int(c.delay_ticks),
                       "integral_limit": float(c.integral_limit), "saturate": bool(c.saturate)},
        "gains": {k: _floats(getattr(gf.gains, k)) for k in ("kp", "kv", "ki")},
        "limits": {"max_velocity": _floats(gf.limits.max_velocity),
                   "singularity_margin": float(gf.limits.singularity_margin)},
        **_model_sections(gf.params),
    }


def render_gain_file(gf: GainFile) -> str:
    """The gain file's text; GainFileError if the runtime would refuse it."""
    sections = gain_file_sections(gf)
    _validate_gain_sections(sections)
    return render_sections(SCHEMA, sections, _COMMENTS)


def make_provenance(params_source: bytes | str | None = None,
                    gains_source: bytes | str | None = None,
                    generator: str = "fivebar export", created: str | None = None) -> dict:
    """Provenance entries: SHA-256 of the source params and gains (file bytes or text),
    creation time (UTC, ISO 8601) and the package version."""
    from fivebar_jax import __version__

    def sha(x):
        if x is None:
            return ""
        return hashlib.sha256(x.encode() if isinstance(x, str) else x).hexdigest()

    if created is None:
        created = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return {"source_params_sha256": sha(params_source), "source_gains_sha256": sha(gains_source),
            "created": created, "package_version": __version__, "generator": generator}


def make_gain_file(params: FiveBarParams, gains: Gains, config: ControllerConfig | None = None,
                   limits: Limits | None = None, provenance: dict | None = None) -> GainFile:
    """Assemble (and validate) a GainFile; provenance defaults to hashes of the params and gains
    as JSON."""
    import json

    config = ControllerConfig() if config is None else config
    limits = Limits() if limits is None else limits
    if provenance is None:
        provenance = make_provenance(json.dumps(params_to_dict(params), sort_keys=True),
                                     json.dumps(gains.to_dict(), sort_keys=True))
    gf = GainFile(params=params, gains=gains, config=config, limits=limits,
                  provenance=provenance)
    text = render_gain_file(gf)
    return dataclasses.replace(gf, sha256=_checksum_of(text))


def write_gain_file(path, gf: GainFile) -> str:
    """Write the gain file atomically (temporary file + rename); returns its sha256."""
    text = render_gain_file(gf)
    write_text_atomic(path, text)
    return _checksum_of(text)


def write_plant_file(path, params: FiveBarParams, provenance: dict | None = None) -> str:
    """Write a plant file (schema fivebar-plant/1) for ``fivebar-rt run --plant``."""
    import json

    if provenance is None:
        provenance = make_provenance(json.dumps(params_to_dict(params), sort_keys=True),
                                     generator="fivebar_jax.export.write_plant_file")
    sections = {"provenance": {k: str(provenance.get(k, "")) for k in _PROVENANCE},
                **_model_sections(params)}
    _check_model(sections["model"], sections["actuators"])
    text = render_sections(PLANT_SCHEMA, sections, _COMMENTS)
    write_text_atomic(path, text)
    return _checksum_of(text)


def _checksum_of(text: str) -> str:
    return text.rsplit('sha256 = "', 1)[1][:64]


# ---- reading ---------------------------------------------------------------------------------

def parse_gain_file(text: str | bytes) -> GainFile:
    """Parse and validate a gain file's text: the C loader's refusals, with its codes."""
    text, body, digest, doc = _parse_common(text, SCHEMA, GAIN_LAYOUT)
    _validate_gain_sections(doc)
    return _gain_file_from_sections(doc, digest)


def read_gain_file(path) -> GainFile:
    """Read and validate a gain file (GainFileError with the FB_ERR_* code on refusal)."""
    return parse_gain_file(_read_bytes(path))


def read_plant_file(path) -> FiveBarParams:
    """Read and validate a plant file; returns its FiveBarParams."""
    _, _, _, doc = _parse_common(_read_bytes(path), PLANT_SCHEMA, PLANT_LAYOUT)
    _check_finite(doc, PLANT_LAYOUT)
    _check_model(doc["model"], doc["actuators"])
    return _params_from_sections(doc)


def _read_bytes(path) -> bytes:
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise GainFileError("FB_ERR_IO", f"{path}: {exc.strerror}") from None
    if len(data) > MAX_BYTES:
        raise GainFileError("FB_ERR_TOO_LARGE", f"{path}: larger than {MAX_BYTES} bytes")
    return data


def _parse_common(data, schema, layout):
    if isinstance(data, str):
        data = data.encode("utf-8")
    if len(data) > MAX_BYTES:
        raise GainFileError("FB_ERR_TOO_LARGE", f"{len(data)} bytes > {MAX_BYTES}")
    bad = [i for i, ch in enumerate(data) if not (ch in (9, 10) or 32 <= ch < 127 or
                                                 (ch == 13 and data[i + 1:i + 2] == b"\n"))]
    if bad:
        raise GainFileError("FB_ERR_ENCODING", f"byte 0x{data[bad[0]]:02x} at offset {bad[0]}")
    text = data.decode("ascii")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GainFileError("FB_ERR_SYNTAX", str(exc)) from None
    keys = list(doc)
    if not keys or keys[0] != "schema" or doc["schema"] != schema:
        raise GainFileError("FB_ERR_SCHEMA", f'the file must start with schema = "{schema}"')
    if "checksum" in doc and keys[-1] != "checksum":
        raise GainFileError("FB_ERR_CHECKSUM", "[checksum] must be the last section")
    for name in keys[1:]:
        if not isinstance(doc[name], dict):
            raise GainFileError("FB_ERR_UNKNOWN_KEY", f"'{name}' at the top level")
        if name != "checksum" and name not in layout:
            raise GainFileError("FB_ERR_UNKNOWN_SECTION", f"[{name}]")
    for name, spec in layout.items():
        if name not in doc:
            continue
        for key, value in doc[name].items():
            if key not in spec:
                raise GainFileError("FB_ERR_UNKNOWN_KEY", f"'{key}' in [{name}]")
            _check_type(name, key, value, *spec[key])
    for name, spec in layout.items():
        for key in spec:
            if key not in doc.get(name, {}):
                raise GainFileError("FB_ERR_MISSING_KEY", f"{name}.{key}")
    checksum = doc.get("checksum", {})
    if set(checksum) - {"sha256"}:
        raise GainFileError("FB_ERR_UNKNOWN_KEY", f"'{sorted(set(checksum) - {'sha256'})[0]}' "
                            "in [checksum]")
    given = checksum.get("sha256")
    if given is None:
        raise GainFileError("FB_ERR_CHECKSUM", "no [checksum] sha256 at the end of the file")
    if not (isinstance(given, str) and len(given) == 64
            and all(c in "0123456789abcdef" for c in given)):
        raise GainFileError("FB_ERR_CHECKSUM", "checksum.sha256 must be 64 lowercase hex digits")
    at = text.find("\n[checksum]")
    body = text[:at + 1] if at >= 0 else text
    actual = hashlib.sha256(body.encode("ascii")).hexdigest()
    if actual != given:
        raise GainFileError("FB_ERR_CHECKSUM", f"sha256 of the file is {actual[:12]}..., the "
                            f"file says {given[:12]}... (edited?)")
    return text, body, given, doc


def _check_type(section, key, value, kind, n):
    def scalar_ok(x):
        if kind == "f":
            return isinstance(x, (int, float)) and not isinstance(x, bool)
        if kind == "i":
            return isinstance(x, int) and not isinstance(x, bool) and abs(x) < 2**31
        if kind == "b":
            return isinstance(x, bool)
        return isinstance(x, str) and len(x) <= STR_MAX

    if n:
        if not isinstance(value, list) or len(value) != n or not all(map(scalar_ok, value)):
            raise GainFileError("FB_ERR_TYPE", f"{section}.{key}: expected {n} "
                                f"{'integers' if kind == 'i' else 'numbers'}")
    elif not scalar_ok(value):
        raise GainFileError("FB_ERR_TYPE", f"{section}.{key}: wrong type or length")


def _check_finite(doc, layout):
    for section, spec in layout.items():
        for key, (kind, n) in spec.items():
            if kind != "f":
                continue
            values = doc[section][key] if n else [doc[section][key]]
            for j, x in enumerate(values):
                if not math.isfinite(x):
                    raise GainFileError("FB_ERR_NONFINITE", f"{section}.{key}[{j}] is {x}")


def _invalid(msg):
    return GainFileError("FB_ERR_INVALID_VALUE", msg)


def _check_model(model: dict, act: dict) -> None:
    """fb_validate_model: the ranges of params.validate_params, with the loader's code."""
    rules = [("model", model, "lengths", ">0"), ("model", model, "mass", ">0"),
             ("model", model, "inertia", ">=0"), ("model", model, "com_distance", ">=0"),
             ("model", model, "payload_mass", ">=0"),
             ("actuators", act, "gear_ratio", ">0"), ("actuators", act, "efficiency", "(0,1]"),
             ("actuators", act, "torque_constant", ">0"), ("actuators", act, "torque_limit", ">0"),
             ("actuators", act, "encoder_counts", ">0"), ("actuators", act, "armature", ">=0"),
             ("actuators", act, "viscous", ">=0"), ("actuators", act, "coulomb", ">=0"),
             ("actuators", act, "stribeck_static", ">=0"),
             ("actuators", act, "stribeck_velocity", ">0"),
             ("actuators", act, "coulomb_smoothing", ">0")]
    for section, d, key, rule in rules:
        values = d[key] if isinstance(d[key], list) else [d[key]]
        for j, x in enumerate(values):
            ok = {">0": x > 0, ">=0": x >= 0, "(0,1]": 0 < x <= 1}[rule]
            if not ok:
                raise _invalid(f"{section}.{key}[{j}] = {x}: must be {rule}")
    lengths = model["lengths"]
    if lengths[0] > sum(lengths[1:]):
        raise _invalid(f"model.lengths: base L1 = {lengths[0]} longer than the other links "
                       "together")
    if tuple(model["working_mode"]) not in ((-1, 1), (1, -1), (1, 1), (-1, -1)):
        raise _invalid(f"model.working_mode = {model['working_mode']}: each must be -1 or 1")
    if model["assembly_mode"] not in (-1, 1):
        raise _invalid(f"model.assembly_mode = {model['assembly_mode']}: must be -1 or 1")


def stability_margins(kp, kv, ki) -> list:
    """kv kp / ki per joint (Routh-Hurwitz of s^3 + kv s^2 + kp s + ki holds iff > 1; inf when
    ki = 0)."""
    return [float("inf") if i == 0 else v * p / i
            for p, v, i in zip(_floats(kp), _floats(kv), _floats(ki))]


def _validate_gain_sections(doc: dict) -> None:
    """fb_validate_gain_file, in its order (first refusal wins)."""
    _check_finite(doc, GAIN_LAYOUT)
    g, c, lim, act = doc["gains"], doc["controller"], doc["limits"], doc["actuators"]
    for j in range(2):
        for key, ok, rule in (("kp", g["kp"][j] > 0, "> 0"), ("kv", g["kv"][j] > 0, "> 0"),
                              ("ki", g["ki"][j] >= 0, ">= 0")):
            if not ok:
                raise GainFileError("FB_ERR_NONPOSITIVE_GAIN",
                                    f"gains.{key}[{j}] = {g[key][j]} must be {rule}")
    for j in range(2):
        kv, kp, ki = g["kv"][j], g["kp"][j], g["ki"][j]
        if not kv * kp > ki:
            raise GainFileError("FB_ERR_UNSTABLE_GAINS",
                                f"joint {(2, 5)[j]}: kv*kp = {kv * kp} <= ki = {ki} "
                                "(s^3 + kv s^2 + kp s + ki is not Hurwitz)")
    for j in range(2):
        if act["torque_limit"][j] > RATED_TORQUE_NM * (1.0 + RATING_TOLERANCE):
            raise GainFileError("FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
                                f"actuators.torque_limit[{j}] = {act['torque_limit'][j]} N m > "
                                f"rated {RATED_TORQUE_NM} N m")
        if lim["max_velocity"][j] > RATED_VELOCITY_RAD_S * (1.0 + RATING_TOLERANCE):
            raise GainFileError("FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
                                f"limits.max_velocity[{j}] = {lim['max_velocity'][j]} rad/s > "
                                f"rated {RATED_VELOCITY_RAD_S:.6g} rad/s")
    if not 0 < c["rate_hz"] <= 20000:
        raise _invalid(f"controller.rate_hz = {c['rate_hz']}: must be in (0, 20000]")
    if not c["velocity_cutoff_hz"] >= 0:
        raise _invalid(f"controller.velocity_cutoff_hz = {c['velocity_cutoff_hz']}: must be >= 0 "
                       "(0: no filter)")
    if c["delay_ticks"] not in (0, 1):
        raise _invalid(f"controller.delay_ticks = {c['delay_ticks']}: must be 0 or 1")
    if not c["integral_limit"] > 0:
        raise _invalid(f"controller.integral_limit = {c['integral_limit']}: must be > 0")
    for j in range(2):
        if not lim["max_velocity"][j] > 0:
            raise _invalid(f"limits.max_velocity[{j}] = {lim['max_velocity'][j]}: must be > 0")
    if not 0 < lim["singularity_margin"] < 1:
        raise _invalid(f"limits.singularity_margin = {lim['singularity_margin']}: must be in "
                       "(0, 1)")
    _check_model(doc["model"], act)


def _params_from_sections(doc: dict) -> FiveBarParams:
    m = doc["model"]
    d = {"schema": "fivebar-params/1", **{k: m[k] for k in m if k not in ("working_mode",
                                                                         "assembly_mode")},
         "working_mode": m["working_mode"], "assembly_mode": m["assembly_mode"],
         "actuators": doc["actuators"]}
    try:
        return params_from_dict(d)
    except ParamsError as exc:  # the checks above should have caught it first
        raise _invalid(str(exc)) from None


def _gain_file_from_sections(doc: dict, digest: str) -> GainFile:
    import jax.numpy as jnp

    c = doc["controller"]
    config = ControllerConfig(rate_hz=float(c["rate_hz"]), quantize=bool(c["quantize"]),
                              velocity_cutoff_hz=(float(c["velocity_cutoff_hz"])
                                                  if c["velocity_cutoff_hz"] > 0 else None),
                              delay_ticks=int(c["delay_ticks"]),
                              integral_limit=float(c["integral_limit"]),
                              saturate=bool(c["saturate"]))
    g = doc["gains"]
    gains = Gains(**{k: jnp.asarray(np.asarray(g[k], dtype=float)) for k in ("kp", "kv", "ki")})
    lim = doc["limits"]
    limits = Limits(max_velocity=tuple(float(x) for x in lim["max_velocity"]),
                    singularity_margin=float(lim["singularity_margin"]))
    return GainFile(params=_params_from_sections(doc), gains=gains, config=config,
                    limits=limits, provenance=dict(doc["provenance"]), sha256=digest)


# ---- other forms: C header, ros2_control YAML -------------------------------------------------

def _c_number(x) -> str:
    if isinstance(x, bool):
        return "1" if x else "0"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    s = repr(float(x))
    return s if any(ch in s for ch in ".e") else s + ".0"


def _c_init(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "{" + ", ".join(_c_number(x) for x in v) + "}"
    return _c_number(v)


def render_c_header(gf: GainFile, name: str = "FIVEBAR_GAINS") -> str:
    """A C header with the gain file's values as ``static const fb_gain_file NAME`` (C99
    designated initializers), for builds without a file system; check it at start-up with
    fb_validate_gain_file(&NAME, &err)."""
    s = gain_file_sections(gf)
    text = render_gain_file(gf)
    digest = _checksum_of(text)
    guard = f"{name}_H"

    def block(section, keys, indent="    "):
        lines = [f"{indent}    .{k} = {_c_init(v)}," for k, v in keys.items()]
        return "\n".join(lines)

    model = dict(s["model"])
    return "\n".join([
        f"/* Generated by fivebar export (gain file sha256 {digest}). Do not edit:",
        "   export again. The same values as the gain file, as static data. */",
        f"#ifndef {guard}",
        f"#define {guard}",
        '#include "fivebar/fivebar.h"',
        f'#define {name}_SHA256 "{digest}"',
        f"static const fb_gain_file {name} = {{",
        "    .provenance = {", block("provenance", s["provenance"]), "    },",
        "    .controller = {", block("controller", s["controller"]), "    },",
        "    .gains = {", block("gains", s["gains"]), "    },",
        "    .limits = {", block("limits", s["limits"]), "    },",
        "    .model = {", block("model", model),
        "        .act = {", block("actuators", s["actuators"], "        "), "        },",
        "    },",
        "};",
        f"#endif /* {guard} */",
        "",
    ])


def render_ros2_yaml(gf: GainFile, node: str = "fivebar_ctc_controller") -> str:
    """A ros2_control-style parameter file (node -> ros__parameters) with the same values."""
    s = gain_file_sections(gf)
    digest = _checksum_of(render_gain_file(gf))

    out = [f"# Generated by fivebar export (gain file sha256 {digest}). SI units;",
           "# per-joint lists are (joint2, joint5).", f"{node}:", "  ros__parameters:",
           f'    schema: "{SCHEMA}"', '    joints: ["joint2", "joint5"]',
           f'    gain_file_sha256: "{digest}"']
    for section, keys in s.items():
        out.append(f"    {section}:")
        # YAML flow scalars and lists are written as in the TOML file
        out.extend(f"      {k}: {_toml_value(v)}" for k, v in keys.items())
    return "\n".join(out) + "\n"


def write_c_header(path, gf: GainFile, name: str = "FIVEBAR_GAINS") -> None:
    write_text_atomic(path, render_c_header(gf, name))


def write_ros2_yaml(path, gf: GainFile, node: str = "fivebar_ctc_controller") -> None:
    write_text_atomic(path, render_ros2_yaml(gf, node))


def summary(gf: GainFile) -> dict:
    """JSON-ready summary of a gain file."""
    return {"schema": SCHEMA, "sha256": gf.sha256, "gains": gf.gains.to_dict(),
            "stability_margin_kvkp_over_ki": stability_margins(gf.gains.kp, gf.gains.kv,
                                                               gf.gains.ki),
            "rate_hz": gf.config.rate_hz,
            "torque_limit": _floats(gf.params.actuators.torque_limit),
            "max_velocity": list(gf.limits.max_velocity),
            "singularity_margin": gf.limits.singularity_margin,
            "provenance": gf.provenance}


__all__ = [
    "SCHEMA", "PLANT_SCHEMA", "RATED_TORQUE_NM", "RATED_VELOCITY_RAD_S", "ERROR_CODES",
    "GainFileError", "Limits", "GainFile", "make_gain_file", "make_provenance",
    "write_gain_file", "read_gain_file", "parse_gain_file", "render_gain_file",
    "write_plant_file", "read_plant_file", "render_c_header", "write_c_header",
    "render_ros2_yaml", "write_ros2_yaml", "render_sections", "stamp_checksum",
    "stability_margins", "summary", "gain_file_sections",
]
