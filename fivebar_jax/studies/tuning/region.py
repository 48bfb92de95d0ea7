"""The region the tuners search and what they accept in it.

``_Region``: the stable gain map (inside the bounds and the continuous region with a decay
margin), the controller configs the gains must be stable under, the traced and the host
sampled-data checks, and the drive's margins (``MarginCheck``) every accepted iterate keeps;
``_Recorder``: every evaluated iterate and the best accepted one. Both are shared by the
gradient tuners (``optimisers``) and the CMA-ES baseline (``baseline``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import margins as mg
from fivebar_jax.control import stability as st
from fivebar_jax.studies.tuning.kernels import Kernels, kernels, stable_in_jit
from fivebar_jax.studies.tuning.problem import TuningProblem, margin_responses
from fivebar_jax.studies.tuning.spread import SpreadKernels, spread_kernels

def controller_configs(problem: TuningProblem) -> tuple:
    """The controller configs the gains must be stable under: the problem's, and with one tick
    of delay if any sampled plant has the extra delay."""
    cfgs = (problem.config,)
    if bool(np.any(np.asarray(problem.plants.extra_delay))) and problem.config.delay_ticks == 0:
        cfgs += (problem.config.replace(delay_ticks=1),)
    return cfgs



@functools.partial(jax.jit, static_argnames=("gain_map", "cfgs", "min_decay_rate"))
def _stable_joints(u, gain_map, cfgs, min_decay_rate):
    return stable_in_jit(gain_map.to_gains(u), cfgs, min_decay_rate)


def _to_numpy_gains(g: ctl.Gains) -> ctl.Gains:
    return ctl.Gains(**{k: np.asarray(getattr(g, k), dtype=float) for k in ("kp", "kv", "ki")})


def slowed_to_margins(gains: ctl.Gains, check: "MarginCheck", steps: int = 40) -> ctl.Gains:
    """Initial gains that keep the margins: ``gains`` if they do, else the loop with a triple
    pole at -w (kv = 3 w, kp = 3 w^2, ki = w^3) for half the largest w in [1, 1000] rad/s
    that keeps them (bisection; inside the region, not on its edge); ValueError if even
    w = 1 rad/s does not."""
    if check.ok(gains):
        return gains

    def triple(w):
        return ctl.Gains(kp=np.full(2, 3.0 * w * w), kv=np.full(2, 3.0 * w),
                         ki=np.full(2, w**3))

    lo, hi = 1.0, 1000.0
    if not check.ok(triple(lo)):
        raise ValueError("no initial gains keep the margins on the drive's plants (even a "
                         "loop of 1 rad/s); check the drive's ranges")
    for _ in range(steps):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if check.ok(triple(mid)) else (lo, mid)
    return triple(max(1.0, 0.5 * lo))


def active_bounds(gains: ctl.Gains, bounds: st.GainBounds, rel: float = 1e-3) -> list:
    """The gains within ``rel`` (relative, in log) of a bound: ["kp[0] upper", ...]."""
    out = []
    for name in ("kp", "kv", "ki"):
        lo, hi = getattr(bounds, name)
        for j, v in enumerate(np.broadcast_to(np.asarray(getattr(gains, name), float), (2,))):
            if abs(math.log(v / hi)) < rel:
                out.append(f"{name}[{j}] upper")
            elif abs(math.log(v / lo)) < rel:
                out.append(f"{name}[{j}] lower")
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class MarginCheck:
    """The margins every accepted iterate keeps on every one of ``drives`` (pairs of
    ``margins.JointDrive``): closed loop stable (every pole decays at min_decay_rate [1/s] or
    faster, as ``stability.joints_stable`` asks of the rigid loop), gain margin >=
    min_gain_margin, phase margin >= min_phase_margin_deg, at the controller's config."""

    drives: tuple
    config: ctl.ControllerConfig
    min_gain_margin: float = 2.0
    min_phase_margin_deg: float = 40.0
    min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE

    @property
    def responses(self):
        """(omegas, each drive pair's two plant responses): ``problem.margin_responses``."""
        return margin_responses(self.drives, self.config)

    def report(self, gains: ctl.Gains) -> dict:
        """The worst case over the drives, per joint: gain, phase and delay margins,
        sensitivity peak, spectral radius; and ``ok``."""
        omegas, responses = self.responses
        rows = [mg.margins(gains, list(pair), self.config, omegas, resp)
                for pair, resp in zip(self.drives, responses)]
        worst = {}
        for key, pick in (("gain_margin", min), ("phase_margin_deg", min),
                          ("delay_margin_s", min), ("sensitivity_peak", max),
                          ("spectral_radius", max)):
            worst[key] = [float(pick(r[key][j] for r in rows)) for j in range(2)]
        worst["ok"] = self._keeps_margins(worst)
        worst.update(plants=len(self.drives), min_gain_margin=self.min_gain_margin,
                     min_phase_margin_deg=self.min_phase_margin_deg)
        return worst

    def ok(self, gains: ctl.Gains) -> bool:
        """``report(gains)["ok"]``, ending at the first drive whose loops miss a margin (the
        initial gains' bisection asks this dozens of times)."""
        omegas, responses = self.responses
        return all(self._keeps_margins(mg.margins(gains, list(pair), self.config, omegas, resp))
                   for pair, resp in zip(self.drives, responses))

    def _keeps_margins(self, m: dict) -> bool:
        """Whether both joints' values in ``m`` (``margins.margins``' keys, lists of two) keep
        the decay rate, the gain margin and the phase margin."""
        rho_max = st.max_spectral_radius(self.config, self.min_decay_rate)
        return bool(all(r <= rho_max for r in m["spectral_radius"])
                    and min(m["gain_margin"]) >= self.min_gain_margin
                    and min(m["phase_margin_deg"]) >= self.min_phase_margin_deg)


@dataclasses.dataclass(frozen=True)
class _Region:
    """The stable region as the tuners use it: the map, the configs and both checks (and the
    drive's margins when given)."""

    gain_map: st.StableGainMap
    cfgs: tuple
    min_decay_rate: float
    margin_check: MarginCheck | None = None

    def gains(self, u) -> ctl.Gains:
        return _to_numpy_gains(self.gain_map.to_gains(jnp.asarray(u)))

    def stable_joints(self, u) -> np.ndarray:
        """(2,) bool: the in-jit check the cost uses and the host eigenvalue check."""
        jit_ok = np.asarray(_stable_joints(jnp.asarray(u), self.gain_map, self.cfgs,
                                           self.min_decay_rate))
        host = np.all([st.joints_stable(self.gains(u), c, self.min_decay_rate)
                       for c in self.cfgs], axis=0)
        return jit_ok & host

    def stable(self, u) -> bool:
        return bool(np.all(self.stable_joints(u)))

    def acceptable(self, u) -> bool:
        """Stable, and keeps the margins of ``margin_check``."""
        return self.stable(u) and (self.margin_check is None
                                   or self.margin_check.ok(self.gains(u)))

    def kernels(self, problem: TuningProblem) -> Kernels | SpreadKernels:
        """The problem's kernels: its plants spread over the processes of a
        ``jax.distributed`` job of several (``spread``), else on this one."""
        make = spread_kernels if jax.process_count() > 1 else kernels
        return make(problem, self.gain_map, self.cfgs, self.min_decay_rate)


def _region(problem, bounds, min_decay_rate, margin_check=None) -> _Region:
    gain_map = st.StableGainMap(st.GainBounds() if bounds is None else bounds,
                                decay_rate=2.0 * min_decay_rate)
    return _Region(gain_map, controller_configs(problem), float(min_decay_rate), margin_check)


@dataclasses.dataclass
class _Recorder:
    """Every evaluated iterate, and the best one that passes both stability checks."""

    region: _Region
    t0: float = dataclasses.field(default_factory=time.perf_counter)
    history: list = dataclasses.field(default_factory=list)
    best: tuple | None = None  # (u, loss, index in history)
    forward_evaluations: int = 0
    gradient_evaluations: int = 0
    cut_steps: int = 0  # proposed steps shortened to stay in the sampled-data region
    forbid_saturation: bool = False
    fallback: tuple | None = None  # the best stable iterate that fails the other constraints

    def add(self, u, value: float, saturated: bool = False) -> bool:
        """Record an iterate; returns whether it is stable. The best iterate is the best one
        that is also acceptable (margins) and, when saturation is forbidden, unsaturated."""
        stable = math.isfinite(value) and self.region.stable(u)
        accepted = (stable and not (saturated and self.forbid_saturation)
                    and self.region.acceptable(u))
        self.history.append({"evaluation": len(self.history), "loss": value, "stable": stable,
                             "accepted": accepted, "saturated": bool(saturated),
                             "gains": ctl.Gains.to_dict(self.region.gains(u)),
                             "wall_s": time.perf_counter() - self.t0,
                             "forward_evaluations": self.forward_evaluations,
                             "gradient_evaluations": self.gradient_evaluations})
        if accepted and (self.best is None or value < self.best[1]):
            self.best = (jnp.asarray(u), value, len(self.history) - 1)
        if stable and (self.fallback is None or value < self.fallback[1]):
            self.fallback = (jnp.asarray(u), value, len(self.history) - 1)
        return stable
