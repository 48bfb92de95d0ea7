"""The gains JSON (what ``fivebar tune`` writes): kp, kv, ki per joint, the controller settings
the gains were tuned for, the loss and margins. One reader; ValueError with the file and reason."""

from __future__ import annotations

import json

import numpy as np

from fivebar_jax.control.ctc import ControllerConfig, Gains, validate_gains


def load_gains_and_bytes(path):
    """(Gains, the whole JSON dict, the file's bytes) of a gains JSON: an object with kp, kv,
    ki, each a list of 2 numbers (joint 2, joint 5), kp, kv > 0, ki >= 0; ValueError with the
    reason otherwise. The bytes are what was parsed (``export`` hashes them for provenance)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
        d = json.loads(raw)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: malformed JSON ({exc})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: the gains JSON must be an object with kp, kv, ki")
    values = {}
    for key in ("kp", "kv", "ki"):
        if key not in d:
            raise ValueError(f"{path}: missing key {key!r} (need kp, kv, ki)")
        try:
            v = np.asarray(d[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {key} must be a list of 2 numbers") from None
        if v.shape != (2,):
            raise ValueError(f"{path}: {key} must hold 2 values (joint 2, joint 5), got "
                             f"{v.tolist()}")
        values[key] = v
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
    return ControllerConfig.from_dict(given if isinstance(given, dict) else {})
