"""The user's specification of the closed loop and the probability that a plant meets it.

A specification bounds, each optional (at least one): ``rms`` the RMS joint error [rad]
(``montecarlo`` metric ``rms_error``: both joints, the true link angle), ``max`` the largest
joint error [rad] (``max_error``), ``torque`` the peak applied joint torque [N m]
(``peak_torque``). A rollout meets it when it did not fail (``failed``: diverged, left the
workspace, came near a singularity) and every given bound holds (value <= bound).

P(spec) is the fraction of the N sampled plants that meet it; its interval is the
Clopper-Pearson ("exact") binomial interval of ``scipy.stats.binomtest``, which covers the
true probability with at least the stated confidence for every N and P.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import stats

# spec key -> (Monte Carlo metric, unit)
BOUNDS = {"rms": ("rms_error", "rad"), "max": ("max_error", "rad"),
          "torque": ("peak_torque", "N m")}
EXAMPLE = "rms=0.002,max=0.005,torque=1.5"


@dataclasses.dataclass(frozen=True)
class Spec:
    """Bounds (None: not part of the spec): rms, max [rad]; torque [N m]."""

    rms: float | None = None
    max: float | None = None
    torque: float | None = None

    def __post_init__(self):
        given = self.bounds()
        if not given:
            raise ValueError(_wording("give at least one bound"))
        for name, v in given.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(_wording(f"{name} must be a number > 0, got {v!r}"))

    def bounds(self) -> dict:
        """{spec key: bound} of the bounds given."""
        return {k: getattr(self, k) for k in BOUNDS if getattr(self, k) is not None}

    def to_dict(self) -> dict:
        return {k: {"bound": v, "metric": BOUNDS[k][0], "unit": BOUNDS[k][1]}
                for k, v in self.bounds().items()}


def _wording(reason: str) -> str:
    return (f"--spec: {reason}; expected KEY=VALUE[,KEY=VALUE...] with keys rms, max [rad] and "
            f"torque [N m], e.g. {EXAMPLE}")


def parse_spec(text: str) -> Spec:
    """``"rms=0.002,max=0.005,torque=1.5"`` -> Spec; ValueError (one line) otherwise."""
    values = {}
    for part in str(text).split(","):
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(_wording(f"{part.strip()!r} is not KEY=VALUE"))
        if key not in BOUNDS:
            raise ValueError(_wording(f"unknown key {key!r}"))
        if key in values:
            raise ValueError(_wording(f"{key} given twice"))
        try:
            values[key] = float(value)
        except ValueError:
            raise ValueError(_wording(f"{key}={value.strip()!r} is not a number")) from None
    return Spec(**values)


def margins(samples: dict, spec: Spec) -> np.ndarray:
    """(n,) relative margin of each rollout to the spec: min over the bounds of
    (bound - value) / bound (>= 0: meets it); -inf for a failed rollout."""
    failed = np.asarray(samples["failed"], dtype=bool)
    out = np.full(failed.shape, np.inf)
    for key, bound in spec.bounds().items():
        value = np.asarray(samples[BOUNDS[key][0]], dtype=float)
        out = np.minimum(out, (bound - value) / bound)
    out[failed | np.isnan(out)] = -np.inf
    return out


def probability(n_meeting: int, n: int, confidence: float = 0.95) -> dict:
    """{"p", "n_meeting", "n", "confidence", "interval": [low, high], "method"}: the fraction
    and its Clopper-Pearson interval."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    ci = stats.binomtest(int(n_meeting), int(n)).proportion_ci(confidence_level=confidence,
                                                              method="exact")
    return {"p": n_meeting / n, "n_meeting": int(n_meeting), "n": int(n),
            "confidence": float(confidence), "interval": [float(ci.low), float(ci.high)],
            "method": "clopper-pearson"}


def evaluate(samples: dict, spec: Spec, confidence: float = 0.95) -> tuple:
    """(result dict, margins (n,)): ``probability`` of meeting ``spec`` over the rollouts of
    ``samples`` (the Monte Carlo metrics), the spec itself and, per bound, the fraction of
    rollouts that break it."""
    m = margins(samples, spec)
    meets = m >= 0
    out = probability(int(np.sum(meets)), int(m.size), confidence)
    failed = np.asarray(samples["failed"], dtype=bool)
    out["spec"] = spec.to_dict()
    out["broken_rate"] = {k: float(np.mean(failed | ~(np.asarray(samples[BOUNDS[k][0]]) <= b)))
                          for k, b in spec.bounds().items()}
    return out, m
