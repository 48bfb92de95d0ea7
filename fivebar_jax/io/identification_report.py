"""The identification report JSON (``fivebar identify``'s ``<out>.report.json``, written by
``identification.pipeline.identify``), read for what Monte Carlo draws plants from: the
reported standard parameters, the base combinations, the base estimate's covariance and
leave-one-out spread, and the drive latency's interval. docs/formats.md lists the keys."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fivebar_jax.io.files import load_json_input
from fivebar_jax.model.standard_vector import N_PARAMS, PARAM_NAMES
from fivebar_jax.studies.identified import IdentifiedLaw, identified_law


@dataclasses.dataclass(frozen=True)
class IdentificationReport:
    """path; method (the estimator reported); standard (22,) the readable standard vector
    (``model.standard_vector`` order); base_names (r,); base_matrix (r, 22); covariance (r, r)
    of the base estimate (least squares); spread_std (r,) its leave-one-out standard errors;
    latency_ci95 ((low, high) [s] or None where the logs did not identify the latency)."""

    path: str
    method: str
    standard: np.ndarray
    base_names: tuple
    base_matrix: np.ndarray
    covariance: np.ndarray
    spread_std: np.ndarray
    latency_ci95: tuple | None

    def law(self) -> IdentifiedLaw:
        """The plants' law (``studies.identified``): the covariance raised to the
        leave-one-out spread where that is larger, as the report's 95 % intervals are."""
        return identified_law(self.standard, self.base_matrix, self.covariance,
                              self.spread_std)

    def summary(self) -> dict:
        """What a study records of its source (JSON-ready)."""
        return {"path": self.path, "method": self.method, "n_base": len(self.base_names),
                "latency_ci95_s": None if self.latency_ci95 is None else list(self.latency_ci95)}


def _numbers(path, where, v, shape):
    a = np.asarray(v, dtype=float) if _is_numeric(v) else None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: {where} must be finite numbers of shape {shape}")
    return a


def _is_numeric(v) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, float)):
        return True
    return isinstance(v, list) and all(_is_numeric(x) for x in v)


def read_identification_report(path) -> IdentificationReport:
    """The report at ``path``; ValueError (one line) naming what is missing or malformed."""
    doc, _ = load_json_input(path)  # a regular file (a FIFO would block), valid JSON
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not an identification report JSON (not an object)")
    for key in ("method", "readable_parameters", "base_combinations", "identifiability"):
        if key not in doc:
            raise ValueError(f"{path}: not an identification report (no {key!r}; "
                             "`fivebar identify` writes <out>.report.json)")
    if "base_covariance" not in doc:
        raise ValueError(f"{path}: has no base_covariance (written by an older fivebar "
                         "identify); run fivebar identify again")
    readable = doc["readable_parameters"]
    if not isinstance(readable, dict) or set(readable) != set(PARAM_NAMES):
        raise ValueError(f"{path}: readable_parameters must name the {N_PARAMS} standard "
                         f"parameters {', '.join(PARAM_NAMES)}")
    standard = _numbers(path, "readable_parameters", [readable[n] for n in PARAM_NAMES],
                        (N_PARAMS,))
    combos = doc["base_combinations"]
    if not isinstance(combos, list) or not combos:
        raise ValueError(f"{path}: base_combinations must be a non-empty list")
    r = len(combos)
    b = np.zeros((r, N_PARAMS))
    names = []
    for i, row in enumerate(combos):
        terms = row.get("terms") if isinstance(row, dict) else None
        if not isinstance(terms, dict) or not set(terms) <= set(PARAM_NAMES):
            raise ValueError(f"{path}: base_combinations[{i}].terms must map standard "
                             "parameter names to coefficients")
        for name, c in terms.items():
            b[i, PARAM_NAMES.index(name)] = _numbers(path, f"base_combinations[{i}]", c, ())
        names.append(str(row.get("name", "")))
    cov_doc = doc["base_covariance"]
    if not isinstance(cov_doc, dict) or cov_doc.get("names") != names:
        raise ValueError(f"{path}: base_covariance.names must list base_combinations' names "
                         "in their order")
    cov = _numbers(path, "base_covariance.matrix", cov_doc.get("matrix"), (r, r))
    base_rows = doc["identifiability"].get("base") if isinstance(doc["identifiability"],
                                                                 dict) else None
    if not isinstance(base_rows, list) or len(base_rows) != r:
        raise ValueError(f"{path}: identifiability.base must have one row per base parameter")
    spread = _numbers(path, "identifiability.base[].jackknife_std",
                      [row.get("jackknife_std") if isinstance(row, dict) else None
                       for row in base_rows], (r,))
    drive = doc.get("drive") or {}
    latency = None
    if isinstance(drive, dict) and drive.get("latency_s") is not None:
        lo, hi = _numbers(path, "drive.ci95_s", drive.get("ci95_s"), (2,))
        if not (lo <= hi and math.isfinite(hi)):
            raise ValueError(f"{path}: drive.ci95_s must be [low, high]")
        latency = (max(0.0, float(lo)), max(0.0, float(hi)))
    return IdentificationReport(path=str(path), method=str(doc["method"]), standard=standard,
                                base_names=tuple(names), base_matrix=b, covariance=cov,
                                spread_std=spread, latency_ci95=latency)
