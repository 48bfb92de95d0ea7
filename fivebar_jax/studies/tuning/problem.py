"""The tuning problem: what the gains are evaluated on.

The loss weights, the batch of S plants x B references (``TuningProblem``), the paper's
circles and their encoder phases, and the drive ranges and linearised drives whose loops the
tuned gains must keep the margins of.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import margins as mg
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass, static_field
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.traced import persistent_jit

DEFAULT_PERIODS = (3.0, 4.0, 5.0, 6.0)  # s, the paper's circle at these periods
RISKS = ("mean", "cvar", "worst")


@pytree_dataclass
class LossWeights:
    """Weights of the cost's terms (see ``tuning.cost``), a pytree (so changing them
    does not recompile); error: "joint" or "end_effector" (static)."""

    tracking: Any = 1.0
    effort: Any = 0.1
    saturation: Any = 100.0
    integrator: Any = 0.01
    chatter: Any = 10.0
    margin: Any = 1000.0
    error: str = static_field("joint")

    def __post_init__(self):
        for name in ("tracking", "effort", "saturation", "integrator", "chatter", "margin"):
            w = getattr(self, name)
            if isinstance(w, (int, float)) and not (w >= 0 and math.isfinite(w)):
                raise ValueError(f"LossWeights.{name} must be finite and >= 0, got {w}")
        if self.error not in ("joint", "end_effector"):
            raise ValueError(f"LossWeights.error must be 'joint' or 'end_effector', "
                             f"got {self.error!r}")

    def to_dict(self) -> dict:
        return {"tracking": float(self.tracking), "effort": float(self.effort),
                "saturation": float(self.saturation), "integrator": float(self.integrator),
                "chatter": float(self.chatter), "margin": float(self.margin),
                "error": self.error}


@pytree_dataclass
class TuningProblem:
    """A batch of S plants x B references to evaluate gains on (a pytree).

    plants: ``montecarlo.UncertainPlant`` with a leading S axis on its leaves; references:
    (theta, omega, alpha), each (B, T, 2). margin_plants: None, or the plant part P(e^{j w dt})
    (complex (M, 2, N), ``margins.plant_response``) of M plants' joints on the frequency grid
    ``omegas`` (N,): the cost then penalises each joint loop's gain margin below
    ``min_gain_margin`` and phase margin below ``min_phase_margin_deg`` (``loop_margins``).
    n_plants: the count of plants the cost's mean is over, when ``plants`` are one process's
    share of a problem spread over several processes (``spread``); None: S.
    """

    plants: Any
    model: FiveBarParams
    references: Any
    config: ctl.ControllerConfig
    weights: LossWeights = LossWeights()
    margin_plants: Any = None
    omegas: Any = None
    risk: str = static_field("mean")
    cvar_alpha: float = static_field(0.8)
    min_gain_margin: float = static_field(2.0)
    min_phase_margin_deg: float = static_field(40.0)
    n_plants: int | None = static_field(None)


def paper_circles(p: FiveBarParams, periods=DEFAULT_PERIODS, duration: float = 3.0,
                  rate_hz: float = 1000.0, ramp: float = 1.0, **circle_kw):
    """The paper's circle at each period, from rest (``ramp`` s speed-up), over ``duration`` s:
    a reference batch (theta, omega, alpha), each (len(periods), T, 2)."""
    t = tr.ticks(duration, rate_hz)
    center = jnp.asarray(circle_kw.pop("center", tr.PAPER_CIRCLE_CENTER), t.dtype)
    diameter = jnp.asarray(circle_kw.pop("diameter", tr.PAPER_CIRCLE_DIAMETER), t.dtype)
    if circle_kw.get("mode") is not None:  # a key of the programs' cache: hashable
        circle_kw["mode"] = tuple(circle_kw["mode"])
    circles = _circles_program(ramp, **circle_kw)
    batch = circles(p, t, jnp.asarray([float(T) for T in periods], t.dtype), center, diameter)
    tr.check_trajectory(p, batch)
    return batch.reference


@functools.cache
def _circles_program(ramp, start_angle=tr.PAPER_CIRCLE_START_ANGLE, mode=None):
    """``tr.circle`` at a batch of periods as one program kept across processes: traced op
    by op, the circles' inverse kinematics would make a warm process compile and fetch
    every operation from the caches. ramp [s], start_angle [rad] and mode are fixed by the
    program (``tr.circle`` branches on ramp == 0); the returned function takes
    (p, t (T,), periods (B,), center (2,), diameter) and gives a Trajectory of (B, T, ...)."""
    def circles(p, t, periods, center, diameter):
        return jax.vmap(lambda period: tr.circle(p, t, center, diameter, period, ramp,
                                                 start_angle, mode))(periods)

    return persistent_jit(circles, (ramp, start_angle, mode))


def encoder_phases(references, resolution, k: int):
    """The reference batch repeated at k offsets of the encoder's count grid: copy i has
    theta_ref + (i / k) q (q = resolution, (2,) [rad]); omega and alpha are unchanged. Returns
    (theta, omega, alpha), each (k B, T, 2), copy-major.

    Where the counts fall relative to the path is unknown on the robot below one count, and
    with a quantised encoder it makes the cost of gains rough at the scale of a few % (one
    rounding more or less over the run). Averaging over k phases gives the expected cost over
    that offset and smooths the roughness by about sqrt(k)."""
    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"encoder phases must be an int >= 1, got {k}")
    th, w, a = (jnp.asarray(r) for r in references)
    if th.ndim == 2:
        th, w, a = th[None], w[None], a[None]
    q = jnp.asarray(resolution, th.dtype)
    shifted = [th + (i / k) * q for i in range(k)]
    return (jnp.concatenate(shifted), jnp.concatenate([w] * k), jnp.concatenate([a] * k))


def make_problem(plant_params: FiveBarParams, model_params: FiveBarParams, references,
                 config: ctl.ControllerConfig | None = None, weights: LossWeights | None = None,
                 uncertainty: mc.Uncertainty | None = None, n_samples: int = 0, seed: int = 0,
                 risk: str = "mean", cvar_alpha: float = 0.8, integrator: str = "rk4",
                 substeps: int = 1, margin_drives: list | None = None,
                 drive_substeps: int = 2, backlash_smoothing: float = 1e-4,
                 min_gain_margin: float = 2.0,
                 min_phase_margin_deg: float = 40.0) -> TuningProblem:
    """Nominal problem (n_samples = 0: the plant params alone) or robust (n_samples plants
    drawn by ``uncertainty`` with keys fold_in(PRNGKey(seed), i), fixed for the whole run).

    Plants with drive effects (the params' drive, or drive ranges in ``uncertainty``) are
    ``DrivePlant``s of ``drive_substeps`` steps per part of a tick, with the dead band
    smoothed by ``backlash_smoothing`` [rad] for the gradients. margin_drives: the linearised
    joint drives (``linearised_drives``) whose loops' margins the cost keeps.
    """
    config = ctl.ControllerConfig() if config is None else config
    weights = LossWeights() if weights is None else weights
    if risk not in RISKS:
        raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")
    if not 0 <= cvar_alpha < 1:
        raise ValueError(f"cvar_alpha must be in [0, 1), got {cvar_alpha}")
    references = tuple(jnp.asarray(r) for r in references)
    if references[0].ndim == 2:
        references = tuple(r[None] for r in references)
    unc = mc.Uncertainty() if uncertainty is None else uncertainty
    setup = mc.MonteCarloSetup(nominal=plant_params, model=model_params, gains=None,
                               reference=tuple(r[0] for r in references), config=config,
                               uncertainty=unc if n_samples else mc.Uncertainty.none(),
                               integrator=integrator, substeps=substeps,
                               drive_substeps=drive_substeps,
                               backlash_smoothing=backlash_smoothing)
    if n_samples and n_samples > 0:
        base = jax.random.PRNGKey(seed)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n_samples))
        plants = jax.vmap(lambda k: mc.sampled_plant(setup, k))(keys)
    else:
        plant = mc.UncertainPlant(mc.setup_plant(setup, plant_params),
                                  extra_delay=jnp.array(False))
        plants = jax.tree.map(lambda x: jnp.asarray(x)[None], plant)  # S = 1
    problem = TuningProblem(plants=plants, model=model_params, references=references,
                            config=config, weights=weights, risk=risk, cvar_alpha=cvar_alpha,
                            min_gain_margin=float(min_gain_margin),
                            min_phase_margin_deg=float(min_phase_margin_deg))
    return with_margin_plants(problem, margin_drives) if margin_drives else problem


@functools.lru_cache(maxsize=8)
def margin_responses(drives: tuple, config: ctl.ControllerConfig):
    """(omegas (n,) [rad/s] of ``margins.frequency_grid``, the plant responses (D, 2, n)
    complex of the joint loops of ``drives``, D pairs of ``margins.JointDrive``). Cached: the
    cost's margin penalty and ``MarginCheck`` use the same responses (read-only arrays)."""
    omegas = mg.frequency_grid(config)
    responses = np.stack([[mg.plant_response(jd, config, omegas) for jd in pair]
                          for pair in drives])
    omegas.flags.writeable = responses.flags.writeable = False
    return omegas, responses


def with_margin_plants(problem: TuningProblem, drives) -> TuningProblem:
    """``problem`` whose cost keeps the margins of the joint loops of ``drives`` (pairs of
    ``margins.JointDrive``): their plant responses on ``margins.frequency_grid``."""
    omegas, responses = margin_responses(tuple(tuple(p) for p in drives), problem.config)
    return problem.replace(margin_plants=jnp.asarray(responses), omegas=jnp.asarray(omegas))


def linearised_drives(plant_params: FiveBarParams, model_params: FiveBarParams, references,
                  uncertainty: mc.Uncertainty, n: int, seed: int = 0) -> list:
    """The linearised joint drives (``margins.joint_drives``, at the references' mean
    configuration) of the nominal plant and n more drawn by ``uncertainty``: a list of pairs."""
    theta = np.mean(np.asarray(references[0]).reshape(-1, 2), axis=0)
    drives = [mg.joint_drives(plant_params, model_params, theta)]  # the nominal as it is
    nominal = mc.drive_structure(plant_params, uncertainty)
    base = jax.random.PRNGKey(seed + 7919)  # not the rollouts' plants: more of the range
    for i in range(n):
        p = mc.sample_plant_params(jax.random.fold_in(base, i), nominal, uncertainty)
        drives.append(mg.joint_drives(jax.tree.map(np.asarray, p), model_params, theta))
    return drives
