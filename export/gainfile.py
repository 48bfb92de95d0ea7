"""The gain file: what the robot loads (schema ``fivebar-gains/2``), the plant file and the
robot configuration. Their layout, codes, ranges and rules are the tables of
``fivebar_jax.spec``; this module writes the files and holds them to those rules, as the C
loader (export/runtime/src/gainfile.c, driven by the tables generated from the same spec) does.

A human-readable TOML file, SI units: provenance, the robot's identity (name + SHA-256 of the
model values), the controller settings (with the rate the gains were tuned for), the gains,
the runtime monitors' limits, the model the computed-torque law inverts, and a checksum
(SHA-256 of every byte before the ``[checksum]`` line). ``fivebar_jax.spec.layout`` documents
every key. A file this module writes is one ``fivebar-rt check`` accepts, and the reverse:
``validate_sections`` runs ``GAIN_RULES`` in their order with their codes.

The plant file (schema ``fivebar-plant/1``) gives ``fivebar-rt run --plant`` a simulated robot
that differs from the controller's model; the robot file (``fivebar-robot/1``) is what
``fivebar-rt run/check --robot`` holds a gain file's identity to.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import math
import os
import re
import stat
import tomllib

import numpy as np

from fivebar_jax.io.atomic import write_text_atomic
from fivebar_jax.control.ctc import ControllerConfig, Gains
from fivebar_jax.model.params import FiveBarParams, ParamsError
from fivebar_jax.io.params_json import params_from_dict, params_to_dict
from fivebar_jax.spec import errors as spec_errors
from fivebar_jax.spec import layout as spec_layout
from fivebar_jax.spec import limits as spec_limits
from fivebar_jax.spec.ranges import RATING

SCHEMA = spec_layout.GAIN_FILE.schema
PLANT_SCHEMA = spec_layout.PLANT_FILE.schema
ROBOT_SCHEMA = spec_layout.ROBOT_FILE.schema
RATED_TORQUE_NM = RATING["torque_nm"]
RATED_VELOCITY_RAD_S = RATING["velocity_rad_s"]
RATING_TOLERANCE = RATING["tolerance"]
DEFAULT_ROBOT_NAME = "fivebar"

ERROR_CODES = {s.name: s.number for s in spec_errors.STATUS}
MAX_BYTES = spec_layout.MAX_BYTES
STR_MAX = spec_layout.STR_MAX


class GainFileError(ValueError):
    """A gain, plant or robot file refused; ``code`` is the loader's FB_ERR_* name."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{message} [{code}]")
        self.code = code
        self.detail = message


def _limit_field(lim):
    default = spec_limits.default_limits()[lim.name]
    default = tuple(default) if lim.count else default
    return (lim.name, tuple if lim.count else type(default), dataclasses.field(default=default))


# The runtime monitors' settings: one field per fivebar_jax.spec.limits.RUNTIME_LIMITS entry,
# per-joint ones as tuples of 2, defaults the table's safe defaults.
Limits = dataclasses.make_dataclass(
    "Limits", [_limit_field(lim) for lim in spec_limits.RUNTIME_LIMITS], frozen=True,
    namespace={"__doc__": "The runtime's monitors ([limits] of the gain file; "
                          "fivebar_jax.spec.limits documents each field, its unit and range)."})
Limits.__module__ = __name__


@dataclasses.dataclass(frozen=True)
class GainFile:
    """The contents of a gain file; ``tuned_rate_hz`` None: the config's rate; ``sha256`` is
    the file's checksum."""

    params: FiveBarParams
    gains: Gains
    config: ControllerConfig
    limits: Limits
    provenance: dict
    robot_name: str = DEFAULT_ROBOT_NAME
    tuned_rate_hz: float | None = None
    sha256: str = ""


# {section: {key: (kind, count)}} of each file, from the spec's layout
def _kinds(file_layout) -> dict:
    return {s.name: {k.name: (k.kind, k.count) for k in s.keys} for s in file_layout.sections}


GAIN_LAYOUT = _kinds(spec_layout.GAIN_FILE)
PLANT_LAYOUT = _kinds(spec_layout.PLANT_FILE)
ROBOT_LAYOUT = _kinds(spec_layout.ROBOT_FILE)
_FILES = {SCHEMA: spec_layout.GAIN_FILE, PLANT_SCHEMA: spec_layout.PLANT_FILE,
          ROBOT_SCHEMA: spec_layout.ROBOT_FILE}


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


def render_sections(schema: str, sections: dict, comments: bool = True) -> str:
    """TOML text of {section: {key: value}} with a fresh checksum (no validation: the corpus
    generator writes malformed files through this); comments: each section's doc."""
    docs = {s.name: s.doc for s in _FILES[schema].sections} if comments and schema in _FILES \
        else {}
    out = [f'schema = "{schema}"', "# SI units; per-joint arrays are (joint 2, joint 5), "
           "per-link arrays (link 2, link 3, link 4, link 5); fivebar_jax/spec/layout.py "
           "documents every key."]
    for name, keys in sections.items():
        out.append("")
        if name in docs:
            out.append(f"# {docs[name]}")
        out.append(f"[{name}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in keys.items())
    return stamp_checksum("\n".join(out) + "\n\n")


def stamp_checksum(body: str) -> str:
    """Append the [checksum] section (SHA-256 of ``body``)."""
    digest = hashlib.sha256(body.encode("ascii")).hexdigest()
    return f'{body}[checksum]\nsha256 = "{digest}"\n'


def _floats(x) -> list:
    return [float(v) for v in np.broadcast_to(np.asarray(x, dtype=float), (2,))]


def model_sections(params: FiveBarParams) -> dict:
    """{"model": ..., "actuators": ...} of a FiveBarParams, as the files hold them."""
    d = params_to_dict(params)
    model = {k.name: d[k.name] for k in spec_layout.MODEL.keys}
    model["working_mode"] = [int(s) for s in d["working_mode"]]
    model["assembly_mode"] = int(d["assembly_mode"])
    return {"model": model, "actuators": dict(d["actuators"])}


def drive_section(params: FiveBarParams) -> dict:
    """[drive] of a FiveBarParams: latency [s] and current-loop time constants [s]; empty when
    both are zero (the ideal drive's file is then as it was before the section existed)."""
    d = params.drive
    latency = float(np.asarray(d.latency, dtype=float))
    tc = _floats(d.current_time_constant)
    if latency == 0.0 and tc == [0.0, 0.0]:
        return {}
    return {"latency": latency, "current_time_constant": tc}


def with_defaults(doc: dict, file_layout=spec_layout.GAIN_FILE) -> dict:
    """``doc`` with every absent optional key (``Key.default``) filled in, sections in the
    layout's order: what the loaders see."""
    out = {}
    for section in file_layout.sections:
        given = doc.get(section.name, {})
        keys = {}
        for key in section.keys:
            if key.name in given:
                keys[key.name] = given[key.name]
            elif key.default is not None:
                keys[key.name] = list(key.default) if key.count else key.default
        if keys or section.name in doc:
            out[section.name] = keys
    return out


def robot_section(name: str, sections: dict) -> dict:
    """[robot] of a file whose model and actuators are ``sections``'."""
    return {"name": name, "model_sha256": spec_layout.model_sha256(sections)}


def _limits_section(limits) -> dict:
    out = {}
    for lim in spec_limits.RUNTIME_LIMITS:
        v = getattr(limits, lim.name)
        cast = float if lim.kind == "f" else int
        out[lim.name] = [cast(x) for x in np.broadcast_to(v, (2,))] if lim.count else cast(v)
    return out


def gain_file_sections(gf: GainFile) -> dict:
    """{section: {key: value}} of a GainFile, in the layout's order."""
    c = gf.config
    models = model_sections(gf.params)
    tuned = c.rate_hz if gf.tuned_rate_hz is None else gf.tuned_rate_hz
    sections = {
        "provenance": {k.name: str(gf.provenance.get(k.name, ""))
                       for k in spec_layout.PROVENANCE.keys},
        "robot": robot_section(gf.robot_name, models),
        "controller": {"rate_hz": float(c.rate_hz), "tuned_rate_hz": float(tuned),
                       "quantize": bool(c.quantize),
                       "velocity_cutoff_hz": float(c.velocity_cutoff_hz or 0.0),
                       "delay_ticks": int(c.delay_ticks),
                       "integral_limit": float(c.integral_limit), "saturate": bool(c.saturate)},
        "gains": {k: _floats(getattr(gf.gains, k)) for k in ("kp", "kv", "ki")},
        "limits": _limits_section(gf.limits),
        **models,
    }
    drive = drive_section(gf.params)
    if drive:
        sections["drive"] = drive
    assert list(sections) == [s for s in GAIN_LAYOUT if s in sections], "the layout changed"
    return sections


def render_gain_file(gf: GainFile) -> str:
    """The gain file's text; GainFileError if the runtime would refuse it."""
    sections = gain_file_sections(gf)
    validate_sections(sections, spec_layout.GAIN_FILE)
    return render_sections(SCHEMA, sections)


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
                   limits=None, provenance: dict | None = None, *,
                   tuned_rate_hz: float | None = None,
                   robot_name: str = DEFAULT_ROBOT_NAME) -> GainFile:
    """Assemble and validate a GainFile (GainFileError with the runtime's code on refusal).

    tuned_rate_hz: the rate the gains were tuned for (None: the config's rate); limits None:
    the safe defaults of fivebar_jax.spec.limits; provenance None: hashes of the params and
    gains as JSON."""
    import json

    config = ControllerConfig() if config is None else config
    limits = Limits() if limits is None else limits
    if provenance is None:
        provenance = make_provenance(json.dumps(params_to_dict(params), sort_keys=True),
                                     json.dumps(gains.to_dict(), sort_keys=True))
    gf = GainFile(params=params, gains=gains, config=config, limits=limits,
                  provenance=provenance, robot_name=robot_name, tuned_rate_hz=tuned_rate_hz)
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
    sections = {"provenance": {k.name: str(provenance.get(k.name, ""))
                               for k in spec_layout.PROVENANCE.keys},
                **model_sections(params)}
    validate_sections(sections, spec_layout.PLANT_FILE)
    text = render_sections(PLANT_SCHEMA, sections)
    write_text_atomic(path, text)
    return _checksum_of(text)


def render_robot_file(params: FiveBarParams, name: str = DEFAULT_ROBOT_NAME) -> str:
    sections = {"robot": robot_section(name, model_sections(params))}
    validate_sections(sections, spec_layout.ROBOT_FILE)
    return render_sections(ROBOT_SCHEMA, sections)


def write_robot_file(path, params: FiveBarParams, name: str = DEFAULT_ROBOT_NAME) -> str:
    """Write the robot configuration (schema fivebar-robot/1) of the robot ``params`` model:
    what ``fivebar-rt run/check --robot`` holds gain files to."""
    text = render_robot_file(params, name)
    write_text_atomic(path, text)
    return _checksum_of(text)


def _checksum_of(text: str) -> str:
    return text.rsplit('sha256 = "', 1)[1][:64]


# ---- reading ---------------------------------------------------------------------------------

def parse_gain_file(text: str | bytes) -> GainFile:
    """Parse and validate a gain file's text: the C loader's refusals, with its codes."""
    _, _, digest, doc = _parse_common(text, SCHEMA, GAIN_LAYOUT)
    validate_sections(doc, spec_layout.GAIN_FILE)
    return _gain_file_from_sections(doc, digest)


def read_gain_file(path) -> GainFile:
    """Read and validate a gain file (GainFileError with the FB_ERR_* code on refusal)."""
    return parse_gain_file(_read_bytes(path))


def read_plant_file(path) -> FiveBarParams:
    """Read and validate a plant file; returns its FiveBarParams."""
    _, _, _, doc = _parse_common(_read_bytes(path), PLANT_SCHEMA, PLANT_LAYOUT)
    validate_sections(doc, spec_layout.PLANT_FILE)
    return _params_from_sections(doc)


def read_robot_file(path) -> dict:
    """Read and validate a robot configuration; returns its [robot] section."""
    _, _, _, doc = _parse_common(_read_bytes(path), ROBOT_SCHEMA, ROBOT_LAYOUT)
    validate_sections(doc, spec_layout.ROBOT_FILE)
    return dict(doc["robot"])


def check_robot(gf: GainFile, robot: dict) -> None:
    """fb_check_robot: FB_ERR_WRONG_ROBOT unless the gain file is for ``robot``
    (read_robot_file's dict)."""
    mine = robot_section(gf.robot_name, model_sections(gf.params))
    if mine["name"] != robot["name"]:
        raise GainFileError("FB_ERR_WRONG_ROBOT", f"the gain file is for robot "
                            f"'{mine['name']}', this is '{robot['name']}'")
    if mine["model_sha256"] != robot["model_sha256"]:
        raise GainFileError("FB_ERR_WRONG_ROBOT", f"the gain file's model "
                            f"{mine['model_sha256'][:12]}... is not robot '{robot['name']}''s "
                            f"model {robot['model_sha256'][:12]}...")


def _read_bytes(path) -> bytes:
    """At most MAX_BYTES + 1 bytes of a regular file; opened without blocking (a FIFO would
    block forever) and refused unless regular."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise GainFileError("FB_ERR_IO", f"{path}: {exc.strerror}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            what = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                    else "not a regular file")
            raise GainFileError("FB_ERR_NOT_REGULAR_FILE", f"{path}: {what}")
        chunks, n = [], 0
        while n <= MAX_BYTES:
            chunk = os.read(fd, MAX_BYTES + 1 - n)
            if not chunk:
                break
            chunks.append(chunk)
            n += len(chunk)
    except OSError as exc:
        raise GainFileError("FB_ERR_IO", f"{path}: {exc.strerror}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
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
    _check_subset(text)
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
    optional = {(s.name, k.name) for s in _FILES[schema].sections for k in s.keys
                if k.default is not None}
    for name, spec in layout.items():
        for key in spec:
            if key not in doc.get(name, {}) and (name, key) not in optional:
                raise GainFileError("FB_ERR_MISSING_KEY", f"{name}.{key}")
    checksum = doc.get("checksum", {})
    if set(checksum) - {"sha256"}:
        raise GainFileError("FB_ERR_UNKNOWN_KEY", f"'{sorted(set(checksum) - {'sha256'})[0]}' "
                            "in [checksum]")
    given = checksum.get("sha256")
    if given is None:
        raise GainFileError("FB_ERR_CHECKSUM", "no [checksum] sha256 at the end of the file")
    if not (isinstance(given, str) and _is_hex64(given)):
        raise GainFileError("FB_ERR_CHECKSUM", "checksum.sha256 must be 64 lowercase hex digits")
    at = text.find("\n[checksum]")
    body = text[:at + 1] if at >= 0 else text
    actual = hashlib.sha256(body.encode("ascii")).hexdigest()
    if actual != given:
        raise GainFileError("FB_ERR_CHECKSUM", f"sha256 of the file is {actual[:12]}..., the "
                            f"file says {given[:12]}... (edited?)")
    return text, body, given, with_defaults(doc, _FILES[schema])


_DECIMAL = re.compile(r"[+-]?(inf|nan|(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?)$")


def _check_subset(text: str) -> None:
    """Where TOML allows more than the runtime's subset (gainfile.c): a key or section given
    twice (FB_ERR_DUPLICATE_KEY, tomllib calls it a syntax error), escapes in strings and
    numbers other than decimal (hex, octal, binary, underscores: FB_ERR_SYNTAX)."""
    section, seen = None, set()
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            name = line.split("]", 1)[0] + "]"
            if name in seen:
                raise GainFileError("FB_ERR_DUPLICATE_KEY", f"line {n}: section {name} given "
                                    "twice")
            seen.add(name)
            section = name
            continue
        key, eq, value = line.partition("=")
        if not eq:
            continue  # tomllib reports it
        where = (section, key.strip())
        if where in seen:
            raise GainFileError("FB_ERR_DUPLICATE_KEY", f"line {n}: {key.strip()} given twice")
        seen.add(where)
        value = value.strip()
        if value.startswith('"'):
            if "\\" in value.split('"')[1] if value.count('"') >= 2 else "\\" in value:
                raise GainFileError("FB_ERR_SYNTAX", f"line {n}: escapes are outside the subset")
            continue
        if value in ("true", "false"):
            continue
        body = value.split("#", 1)[0].strip().strip("[]")
        for token in filter(None, (t.strip() for t in body.split(","))):
            if token[0] in "+-0123456789in" and not _DECIMAL.match(token):
                raise GainFileError("FB_ERR_SYNTAX", f"line {n}: {token!r} is not a decimal "
                                    "number")


def _is_hex64(s: str) -> bool:
    return len(s) == 64 and all(c in "0123456789abcdef" for c in s)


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


# ---- the meaning: GAIN_RULES of fivebar_jax.spec.layout, one function per rule ------------------

def _values(doc, section, key):
    v = doc[section][key]
    return v if isinstance(v, list) else [v]


def _rule_finite(doc, file_layout):
    for section, key in file_layout.keys():
        if key.kind != "f":
            continue
        for j, x in enumerate(_values(doc, section.name, key.name)):
            if not math.isfinite(x):
                raise GainFileError("FB_ERR_NONFINITE", f"{section.name}.{key.name}[{j}] is {x}")


def _rule_gain_signs(doc, _):
    g = doc["gains"]
    for j in range(2):
        for key, ok, rule in (("kp", g["kp"][j] > 0, "> 0"), ("kv", g["kv"][j] > 0, "> 0"),
                              ("ki", g["ki"][j] >= 0, ">= 0")):
            if not ok:
                raise GainFileError("FB_ERR_NONPOSITIVE_GAIN",
                                    f"gains.{key}[{j}] = {g[key][j]} must be {rule}")


def _gains(doc) -> Gains:
    g = doc["gains"]
    return Gains(**{k: np.asarray(g[k], dtype=float) for k in ("kp", "kv", "ki")})


def _rule_continuous_stability(doc, _):
    from fivebar_jax.control import stability

    with np.errstate(over="ignore", invalid="ignore"):
        ratio = stability.routh_ratio(_gains(doc))
    for j in range(2):
        if not ratio[j] < 1.0:
            g = doc["gains"]
            raise GainFileError("FB_ERR_UNSTABLE_GAINS",
                                f"joint {(2, 5)[j]}: kv*kp = {g['kv'][j] * g['kp'][j]} <= ki = "
                                f"{g['ki'][j]} (s^3 + kv s^2 + kp s + ki is not Hurwitz)")


def _rule_rating(doc, _):
    act, lim = doc["actuators"], doc["limits"]
    for j in range(2):
        if act["torque_limit"][j] > RATED_TORQUE_NM * (1.0 + RATING_TOLERANCE):
            raise GainFileError("FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
                                f"actuators.torque_limit[{j}] = {act['torque_limit'][j]} N m > "
                                f"rated {RATED_TORQUE_NM} N m")
        if lim["max_velocity"][j] > RATED_VELOCITY_RAD_S * (1.0 + RATING_TOLERANCE):
            raise GainFileError("FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
                                f"limits.max_velocity[{j}] = {lim['max_velocity'][j]} rad/s > "
                                f"rated {RATED_VELOCITY_RAD_S:.6g} rad/s")


def _name_ok(s: str) -> bool:
    return 0 < len(s) and all(c.isascii() and (c.isalnum() or c in "_.-") for c in s)


def _rule_ranges(doc, file_layout):
    for section, key in file_layout.keys():
        where = f"{section.name}.{key.name}"
        if key.kind == "s":
            v = doc[section.name][key.name]
            if key.form == "name" and not _name_ok(v):
                raise _invalid(f"{where} = {v!r}: must be 1 to {STR_MAX} of A-Z a-z 0-9 _ . -")
            if key.form == "hex64" and not _is_hex64(v):
                raise _invalid(f"{where}: must be 64 lowercase hex digits")
            continue
        if key.range is None:
            continue
        for j, x in enumerate(_values(doc, section.name, key.name)):
            if not key.range.contains(x):
                unit = "" if key.unit == "-" else f" {key.unit}"
                raise _invalid(f"{where}[{j}] = {x!r}: must be {key.range.describe()}{unit}")


def _rule_geometry(doc, _):
    lengths = doc["model"]["lengths"]
    if lengths[0] > sum(lengths[1:]):
        raise _invalid(f"model.lengths: base L1 = {lengths[0]} longer than the other links "
                       "together")


def _rule_saturation_on(doc, _):
    if doc["controller"]["saturate"] is not True:
        raise GainFileError("FB_ERR_SATURATION_OFF",
                            "controller.saturate = false: torques would exceed torque_limit")


def _rule_rate_matches_tuning(doc, _):
    c = doc["controller"]
    if c["rate_hz"] != c["tuned_rate_hz"]:
        raise GainFileError("FB_ERR_RATE_MISMATCH", f"controller.rate_hz = {c['rate_hz']:g} Hz "
                            f"but the gains were tuned for {c['tuned_rate_hz']:g} Hz")


def _config(doc) -> ControllerConfig:
    c = doc["controller"]
    return ControllerConfig(rate_hz=float(c["rate_hz"]), quantize=bool(c["quantize"]),
                            velocity_cutoff_hz=(float(c["velocity_cutoff_hz"])
                                                if c["velocity_cutoff_hz"] > 0 else None),
                            delay_ticks=int(c["delay_ticks"]),
                            integral_limit=float(c["integral_limit"]),
                            saturate=bool(c["saturate"]))


def _rule_drive_latency(doc, _):
    latency, rate = doc["drive"]["latency"], doc["controller"]["rate_hz"]
    if latency * rate > 1.0:
        raise _invalid(f"drive.latency = {latency:g} s is more than one period at {rate:g} Hz "
                       "(whole ticks are controller.delay_ticks)")


def _rule_sampled_data_stability(doc, _):
    from fivebar_jax.control import stability

    config = _config(doc)
    drive = doc["drive"]
    ok = stability.joints_stable_with_drive(_gains(doc), config, drive["latency"],
                                            drive["current_time_constant"],
                                            spec_layout.SAMPLED_DATA_MIN_DECAY_RATE)
    for j in range(2):
        if not ok[j]:
            g = doc["gains"]
            raise GainFileError(
                "FB_ERR_SAMPLED_DATA_UNSTABLE",
                f"joint {(2, 5)[j]}: kp {g['kp'][j]:g}, kv {g['kv'][j]:g}, ki {g['ki'][j]:g} "
                f"unstable at {config.rate_hz:g} Hz (delay {config.delay_ticks}, cut-off "
                f"{config.velocity_cutoff_hz or 0:g} Hz, latency {drive['latency']:g} s, "
                f"current loop {drive['current_time_constant'][j]:g} s): a discrete pole beyond "
                f"{stability.max_spectral_radius(config, spec_layout.SAMPLED_DATA_MIN_DECAY_RATE):.9f}")


def _rule_model_hash(doc, _):
    actual = spec_layout.model_sha256(doc)
    given = doc["robot"]["model_sha256"]
    if actual != given:
        raise GainFileError("FB_ERR_MODEL_HASH", f"robot.model_sha256 = {given[:12]}..., the "
                            f"model's values hash to {actual[:12]}...")


RULES = {"finite": _rule_finite, "gain_signs": _rule_gain_signs,
         "continuous_stability": _rule_continuous_stability, "rating": _rule_rating,
         "ranges": _rule_ranges, "geometry": _rule_geometry,
         "saturation_on": _rule_saturation_on, "rate_matches_tuning": _rule_rate_matches_tuning,
         "drive_latency": _rule_drive_latency, "sampled_data_stability": _rule_sampled_data_stability, "model_hash": _rule_model_hash}
assert set(RULES) == {r.name for r in spec_layout.GAIN_RULES}, "a rule of the spec lacks code"


def validate_sections(doc: dict, file_layout=spec_layout.GAIN_FILE) -> None:
    """The file's rules (``file_layout.rules``) in order, first refusal wins: GainFileError
    with the rule's code. ``doc``: {section: {key: value}} of well-typed values (absent
    optional keys read as their defaults)."""
    doc = with_defaults(doc, file_layout)
    for rule in file_layout.rules:
        RULES[rule.name](doc, file_layout)


def _invalid(msg):
    return GainFileError("FB_ERR_INVALID_VALUE", msg)


def _params_from_sections(doc: dict) -> FiveBarParams:
    d = {"schema": "fivebar-params/1", **doc["model"], "actuators": doc["actuators"]}
    drive = doc.get("drive", {})
    if drive and (drive["latency"] != 0.0 or any(drive["current_time_constant"])):
        d["drive"] = {"latency": drive["latency"],
                      "current_time_constant": drive["current_time_constant"]}
    try:
        return params_from_dict(d)
    except ParamsError as exc:  # the rules above should have caught it first
        raise _invalid(str(exc)) from None


def _gain_file_from_sections(doc: dict, digest: str) -> GainFile:
    import jax.numpy as jnp

    g = doc["gains"]
    gains = Gains(**{k: jnp.asarray(np.asarray(g[k], dtype=float)) for k in ("kp", "kv", "ki")})
    limits = Limits(**{k: tuple(v) if isinstance(v, list) else v
                       for k, v in doc["limits"].items()})
    return GainFile(params=_params_from_sections(doc), gains=gains, config=_config(doc),
                    limits=limits, provenance=dict(doc["provenance"]),
                    robot_name=doc["robot"]["name"],
                    tuned_rate_hz=float(doc["controller"]["tuned_rate_hz"]), sha256=digest)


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
    designated initializers, members as the layout's c_path), for builds without a file
    system; check it at start-up with fb_validate_gain_file(&NAME, &err)."""
    s = with_defaults(gain_file_sections(gf))  # every member, the ideal drive's too
    digest = _checksum_of(render_gain_file(gf))
    guard = f"{name}_H"

    def block(section, depth):
        pad = "    " * depth
        lines = [f"{pad}.{k} = {_c_init(v)}," for k, v in s[section.name].items()]
        for child in spec_layout.GAIN_FILE.sections:
            parent, _, member = child.c_path.rpartition(".")
            if parent == section.c_path:
                lines += [f"{pad}.{member} = {{", *block(child, depth + 1), f"{pad}}},"]
        return lines

    body = []
    for section in spec_layout.GAIN_FILE.sections:
        if "." not in section.c_path:
            body += [f"    .{section.c_path} = {{", *block(section, 2), "    },"]
    return "\n".join([
        f"/* Generated by fivebar export (gain file sha256 {digest}). Do not edit:",
        "   export again. The same values as the gain file, as static data. */",
        f"#ifndef {guard}",
        f"#define {guard}",
        '#include "fivebar/fivebar.h"',
        f'#define {name}_SHA256 "{digest}"',
        f"static const fb_gain_file {name} = {{",
        *body,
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


def stability_margins(kp, kv, ki) -> list:
    """kv kp / ki per joint (the continuous loop is stable iff > 1; inf when ki = 0)."""
    return [float("inf") if i == 0 else v * p / i
            for p, v, i in zip(_floats(kp), _floats(kv), _floats(ki))]


def summary(gf: GainFile) -> dict:
    """JSON-ready summary of a gain file."""
    from fivebar_jax.control import stability

    return {"schema": SCHEMA, "sha256": gf.sha256, "robot": gf.robot_name,
            "gains": gf.gains.to_dict(),
            "stability_margin_kvkp_over_ki": stability_margins(gf.gains.kp, gf.gains.kv,
                                                               gf.gains.ki),
            "spectral_radius": stability.spectral_radius(gf.gains, gf.config).tolist(),
            "rate_hz": gf.config.rate_hz,
            "tuned_rate_hz": gf.config.rate_hz if gf.tuned_rate_hz is None else gf.tuned_rate_hz,
            "torque_limit": _floats(gf.params.actuators.torque_limit),
            "limits": _limits_section(gf.limits),
            "provenance": gf.provenance}


__all__ = [
    "SCHEMA", "PLANT_SCHEMA", "ROBOT_SCHEMA", "RATED_TORQUE_NM", "RATED_VELOCITY_RAD_S",
    "ERROR_CODES", "GainFileError", "Limits", "GainFile", "make_gain_file", "make_provenance",
    "write_gain_file", "read_gain_file", "parse_gain_file", "render_gain_file",
    "write_plant_file", "read_plant_file", "write_robot_file", "read_robot_file",
    "render_robot_file", "check_robot", "render_c_header", "write_c_header",
    "render_ros2_yaml", "write_ros2_yaml", "render_sections", "stamp_checksum",
    "stability_margins", "summary", "gain_file_sections", "model_sections", "robot_section",
    "validate_sections", "RULES", "drive_section", "with_defaults",
]
