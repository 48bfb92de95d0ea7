"""The uncertainty JSON: ``studies.montecarlo.Uncertainty`` fields (ranges of the sampled plants)."""

from __future__ import annotations

import dataclasses

from fivebar_jax.io.files import json_number, json_numbers, load_json_input
from fivebar_jax.studies.montecarlo import Uncertainty


def uncertainty_from_dict(d, where="uncertainty") -> Uncertainty:
    """Uncertainty of a JSON object with strict types: a relative width or a noise level is a
    number, a range a list of 2 numbers (a drive range may be null); ValueError otherwise."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object of Uncertainty fields")
    defaults = {f.name: f.default for f in dataclasses.fields(Uncertainty)}
    checked = {}
    for name, v in d.items():
        if name not in defaults:
            checked[name] = v  # Uncertainty.from_dict names the unknown keys
        elif name in Uncertainty._DRIVE:
            checked[name] = None if v is None else json_numbers(f"{where}.{name}", v, length=2)
        elif isinstance(defaults[name], tuple):
            checked[name] = json_numbers(f"{where}.{name}", v, length=2)
        else:  # the kinematic tolerances: null (or absent) is exact
            checked[name] = json_number(f"{where}.{name}", v,
                                        allow_none=name in Uncertainty._KINEMATIC)
    try:
        return Uncertainty.from_dict(checked)
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from None


def read_uncertainty(path):
    """The Uncertainty a JSON file gives (None: the defaults); ValueError with the reason."""
    if path is None:
        return Uncertainty()
    d, _ = load_json_input(path)
    try:
        return uncertainty_from_dict(d)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
