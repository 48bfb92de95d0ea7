"""The uncertainty JSON: ``studies.montecarlo.Uncertainty`` fields (ranges of the sampled plants)."""

from __future__ import annotations

import json

from fivebar_jax.studies.montecarlo import Uncertainty


def read_uncertainty(path):
    """The Uncertainty a JSON file gives (None: the defaults); ValueError with the reason."""
    if path is None:
        return Uncertainty()
    try:
        with open(path) as f:
            return Uncertainty.from_dict(json.load(f))
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (json.JSONDecodeError, TypeError) as exc:
        raise ValueError(f"{path}: not an uncertainty JSON ({exc})") from None
