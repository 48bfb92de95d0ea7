"""The gains JSON (what ``fivebar tune`` writes): kp, kv, ki per joint, the controller settings
the gains were tuned for, the loss and margins. One reader; ValueError with the file and reason."""

from __future__ import annotations

import json

import numpy as np

from fivebar_jax.control.ctc import ControllerConfig, Gains, validate_gains
from fivebar_jax.io.files import (
    json_bool,
    json_int,
    json_number,
    json_numbers,
    load_json_input,
    read_input_bytes,
)


def load_gains_and_bytes(path):
    """(Gains, the whole JSON dict, the file's bytes) of a gains JSON: an object with kp, kv,
    ki, each a list of 2 numbers (joint 2, joint 5), kp, kv > 0, ki >= 0; ValueError with the
    reason otherwise. The bytes are what was parsed (``export`` hashes them for provenance)."""
    d, raw = load_json_input(path)
    if not isinstance(d, dict):
        raise ValueError(f"{path}: the gains JSON must be an object with kp, kv, ki")
    values = {}
    for key in ("kp", "kv", "ki"):
        if key not in d:
            raise ValueError(f"{path}: missing key {key!r} (need kp, kv, ki)")
        values[key] = np.asarray(json_numbers(f"{path}: {key}", d[key], length=2))
    try:
        gains = validate_gains(Gains.from_dict(values))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return gains, d, raw


def read_gains_json(path):
    """(Gains, the whole JSON dict) of a gains JSON (``load_gains_and_bytes``)."""
    gains, d, _ = load_gains_and_bytes(path)
    return gains, d


def recorded_controller(doc: dict):
    """The ControllerConfig a gains JSON's "controller" object records (what the gains were
    tuned for); defaults where it has none; ValueError on unknown or bad settings."""
    given = doc.get("controller")
    if given is None:
        return ControllerConfig()
    return controller_from_json(given)


def controller_from_json(given, where: str = "controller"):
    """ControllerConfig of a JSON object of its settings, each of its JSON type
    (``CONTROLLER_TYPES``); ValueError naming ``where.key`` otherwise."""
    if not isinstance(given, dict):
        raise ValueError(f"{where}: expected a JSON object, got {json.dumps(given)}")
    checked = {}
    for name, v in given.items():
        kind = CONTROLLER_TYPES.get(name)
        if kind is None:
            continue  # ControllerConfig.from_dict names the unknown keys
        key = f"{where}.{name}"
        checked[name] = (json_bool(key, v) if kind == "bool" else
                         json_int(key, v) if kind == "int" else
                         json_number(key, v, allow_none=kind == "number|null"))
    return ControllerConfig.from_dict(checked | {k: v for k, v in given.items()
                                                 if k not in CONTROLLER_TYPES})


# ControllerConfig field -> its JSON type (tests check it covers every field)
CONTROLLER_TYPES = {"rate_hz": "number", "quantize": "bool", "velocity_cutoff_hz": "number|null",
                    "delay_ticks": "int", "integral_limit": "number", "saturate": "bool"}


BUILTIN_PARAMS = ("paper", "virtual")


def params_source_record(spec, params, raw: bytes | None) -> dict:
    """What the gains JSON records of the controller's model params: the spec given
    (a path or a built-in name), its absolute path, the SHA-256 of the file's bytes (None for
    a built-in) and the values (``params_to_dict``)."""
    import hashlib
    import os

    from fivebar_jax.io.params_json import params_to_dict

    builtin = spec in BUILTIN_PARAMS
    return {"model_params": spec,
            "model_params_path": None if builtin else os.path.abspath(spec),
            "model_params_sha256": None if raw is None else hashlib.sha256(raw).hexdigest(),
            "model_params_values": params_to_dict(params)}


def tuned_params_spec(doc: dict):
    """The params the gains were tuned with, as a command-line spec (an absolute path or a
    built-in name), or None when the gains JSON does not record them."""
    src = doc.get("source") if isinstance(doc.get("source"), dict) else {}
    spec = src.get("model_params")
    if spec in BUILTIN_PARAMS:
        return spec
    return src.get("model_params_path") or spec


def check_params_match(doc: dict, params, raw: bytes | None, where: str) -> None:
    """ValueError with the reason when ``params`` (read from ``where``; ``raw`` its bytes) are
    not the controller model the gains JSON records (by SHA-256 of the file, else by value).
    Nothing is checked when the gains JSON records no params (gains written by hand)."""
    import hashlib

    from fivebar_jax.io.params_json import params_to_dict

    src = doc.get("source") if isinstance(doc.get("source"), dict) else {}
    recorded_sha = src.get("model_params_sha256")
    if raw is not None and recorded_sha and hashlib.sha256(raw).hexdigest() == recorded_sha:
        return
    values = src.get("model_params_values")
    if not isinstance(values, dict):
        if recorded_sha:
            raise ValueError(f"{where} is not the params file the gains were tuned with "
                             f"({src.get('model_params')}, sha256 {recorded_sha[:12]}...)")
        return
    given = params_to_dict(params)
    for key in given:
        a, b = given[key], values.get(key)
        if isinstance(a, dict):
            diff = [k for k in a if not np.array_equal(np.asarray(a[k]), np.asarray(
                (b or {}).get(k)))]
            if diff:
                raise ValueError(f"{where}: {key}.{diff[0]} = {a[diff[0]]} differs from the "
                                 f"{(b or {}).get(diff[0])} the gains were tuned with "
                                 f"({src.get('model_params')}); tune again or give those params")
        elif not np.array_equal(np.asarray(a, dtype=object if isinstance(a, str) else None),
                                np.asarray(b, dtype=object if isinstance(b, str) else None)):
            raise ValueError(f"{where}: {key} = {a} differs from the {b} the gains were tuned "
                             f"with ({src.get('model_params')}); tune again or give those params")


def file_bytes(spec) -> bytes | None:
    """The bytes of a params file named on a command line (None for a built-in name)."""
    if spec is None or spec in BUILTIN_PARAMS:
        return None
    return read_input_bytes(spec)


def file_sha256(spec) -> str | None:
    import hashlib

    raw = file_bytes(spec)
    return None if raw is None else hashlib.sha256(raw).hexdigest()


def format_number(x: float, digits: int = 5) -> str:
    """x to ``digits`` significant digits, for people: 1e6 as 1e+06, not 999999.9999999995."""
    return f"{float(x):.{digits}g}"


def format_gains(g: dict, digits: int = 5) -> str:
    """'kp = [a, b], kv = [...], ki = [...]' with each value to ``digits`` significant digits."""
    return ", ".join(f"{k} = [" + ", ".join(format_number(v, digits) for v in g[k]) + "]"
                     for k in ("kp", "kv", "ki"))


def recorded_trajectory(doc: dict, where: str = "gains JSON"):
    """The first training trajectory file the gains JSON records (``fivebar tune
    --trajectory``), or None (tuned on circles). ValueError when that file is gone or its
    bytes changed since tuning (its SHA-256 is recorded)."""
    import hashlib
    import os

    record = doc.get("trajectories") if isinstance(doc.get("trajectories"), dict) else {}
    files = record.get("files") if record.get("kind") == "files" else None
    if not files:
        return None
    path, sha = files[0].get("abs_path") or files[0].get("path"), files[0].get("sha256")
    if not path or not os.path.exists(path):
        raise ValueError(f"{where}: the training trajectory {path} is gone; give --trajectory")
    if sha and hashlib.sha256(read_input_bytes(path)).hexdigest() != sha:
        raise ValueError(f"{where}: the training trajectory {path} changed since tuning "
                         "(sha256 differs); give --trajectory to export it anyway")
    return path
