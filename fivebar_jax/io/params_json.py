"""The params JSON (``fivebar-params/1``): what ``fivebar identify`` writes and every command
reads. One reader and one writer; every problem is a ParamsError naming the file and field."""

from __future__ import annotations

import numpy as np

from fivebar_jax.io.atomic import write_json_atomic
from fivebar_jax.io.files import json_numbers, json_sign, json_signs, load_json_input
from fivebar_jax.model.drive import (
    DRIVE_FIELDS,
    ENCODER_SIDES,
    TRANSMISSIONS,
    DriveParams,
    is_ideal,
)
from fivebar_jax.model.params import (
    _ACTUATOR_FIELDS,
    _ROBOT_SHAPES,
    PAPER_ASSEMBLY_MODE,
    PAPER_WORKING_MODE,
    ActuatorParams,
    FiveBarParams,
    ParamsError,
    validate_params,
)

SCHEMA = "fivebar-params/1"


def params_to_dict(p: FiveBarParams) -> dict:
    """JSON-ready dict (plain lists of floats) of ``p``."""
    out = {"schema": SCHEMA}
    for name in _ROBOT_SHAPES:
        out[name] = np.asarray(getattr(p, name), dtype=float).tolist()
    out["actuators"] = {n: np.asarray(getattr(p.actuators, n), dtype=float).tolist()
                        for n in _ACTUATOR_FIELDS}
    if not is_ideal(p.drive):  # files of robots with the ideal drive stay as they were
        out["drive"] = drive_to_dict(p.drive)
    out["working_mode"] = list(p.working_mode)
    out["assembly_mode"] = int(p.assembly_mode)
    return out


def drive_to_dict(d: DriveParams) -> dict:
    """JSON-ready dict of a DriveParams (numbers as lists, the settings as strings)."""
    out = {n: np.asarray(getattr(d, n), dtype=float).tolist() for n in DRIVE_FIELDS}
    out.update(transmission=d.transmission, encoder=d.encoder)
    return out


def drive_from_dict(d, where="params.drive") -> DriveParams:
    """Inverse of drive_to_dict; every key optional (the ideal drive's value), strict types."""
    if not isinstance(d, dict):
        raise ParamsError(f"{where}: must be a JSON object")
    _check_keys(where, d, set(DRIVE_FIELDS) | {"transmission", "encoder"},
                optional=set(DRIVE_FIELDS) | {"transmission", "encoder"})
    values = {}
    for name in DRIVE_FIELDS:
        if name in d:
            values[name] = _numbers(f"{where}.{name}", d[name])
    for name, choices in (("transmission", TRANSMISSIONS), ("encoder", ENCODER_SIDES)):
        if name in d:
            if d[name] not in choices:
                raise ParamsError(f"{where}.{name}: expected one of {list(choices)}, "
                                  f"got {d[name]!r}")
            values[name] = d[name]
    return DriveParams(**values)


def _numbers(where, v):
    """float64 array of a JSON number or list of numbers (booleans, strings, NaN refused)."""
    return np.asarray(json_numbers(where, v, ParamsError), dtype=np.float64)


def params_from_dict(d: dict) -> FiveBarParams:
    """Inverse of params_to_dict; unknown or missing keys raise ParamsError."""
    if not isinstance(d, dict):
        raise ParamsError("params: top level must be a JSON object")
    if d.get("schema") != SCHEMA:
        raise ParamsError(f"params: schema must be {SCHEMA!r}, got {d.get('schema')!r}")
    expected = set(_ROBOT_SHAPES) | {"schema", "actuators", "drive", "working_mode",
                                     "assembly_mode", "metadata"}
    _check_keys("params", d, expected,
                optional={"drive", "working_mode", "assembly_mode", "metadata"})
    act = d["actuators"]
    if not isinstance(act, dict):
        raise ParamsError("params.actuators: must be a JSON object")
    _check_keys("params.actuators", act, set(_ACTUATOR_FIELDS), optional=set())

    p = FiveBarParams(
        **{n: _numbers(f"params.{n}", d[n]) for n in _ROBOT_SHAPES},
        actuators=ActuatorParams(**{n: _numbers(f"params.actuators.{n}", act[n])
                                    for n in _ACTUATOR_FIELDS}),
        drive=drive_from_dict(d["drive"]) if "drive" in d else DriveParams.ideal(),
        working_mode=json_signs("params.working_mode",
                                d.get("working_mode", list(PAPER_WORKING_MODE)), 2,
                                ParamsError),
        assembly_mode=json_sign("params.assembly_mode",
                                d.get("assembly_mode", PAPER_ASSEMBLY_MODE), ParamsError),
    )
    return validate_params(p)


def _check_keys(where, d, expected, optional):
    unknown = sorted(set(d) - expected)
    if unknown:
        raise ParamsError(f"{where}: unknown key(s) {unknown}")
    missing = sorted(expected - set(optional) - set(d))
    if missing:
        raise ParamsError(f"{where}: missing key(s) {missing}")


def load_params(path) -> FiveBarParams:
    """Read params JSON (what ``fivebar identify`` writes); ParamsError on any problem."""
    return load_params_and_bytes(path)[0]


def load_params_and_bytes(path) -> tuple[FiveBarParams, bytes]:
    """(params, the file's bytes) from one read (e.g. to hash exactly what was parsed)."""
    d, raw = load_json_input(path, ParamsError)
    try:
        return params_from_dict(d), raw
    except ParamsError as exc:
        raise ParamsError(f"{path}: {exc}") from None


def save_params(p: FiveBarParams, path, extra: dict | None = None) -> None:
    """Validate ``p`` and write it as JSON atomically (temporary file, then rename).

    ``extra`` entries (e.g. provenance) go under the key "metadata", which load_params ignores.
    """
    validate_params(p)
    d = params_to_dict(p)
    if extra:
        d["metadata"] = extra
    write_json_atomic(path, d)


def resolve_params(spec, default):
    """Params named on a command line: None -> ``default``, "paper" / "virtual" -> the
    built-ins, anything else a params JSON path (``load_params``)."""
    if spec is None:
        return default
    if spec == "paper":
        return FiveBarParams.paper()
    if spec == "virtual":
        return FiveBarParams.virtual_robot()
    return load_params(spec)
