"""Batched closed-loop Monte Carlo under sampled plant uncertainty, sharded over devices.

Each rollout i draws its plant from ``jax.random.fold_in(PRNGKey(seed), i)`` alone (masses,
inertias, armature, friction, payload at P, optional encoder noise, optional extra tick of
actuation delay), so the statistics depend on (seed, n) only, not on the number of devices or
the order of evaluation (up to round-off where XLA vectorises a batch differently). Batches
are chunked (bounded memory) and each chunk is sharded over all devices along its batch axis
with ``jax.sharding`` (one code path for one or many devices). Studies without encoder noise
or random delay run through the fused kernel body (``fused.fused_summary_rollout``: Pallas on
a GPU, a component-wise XLA loop elsewhere); the others through ``rollout.rollout``.

The uncertainty model (``Uncertainty``, ``UncertainPlant``) is shared with robust tuning.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from fivebar_jax.control import ctc as ctl
from fivebar_jax.sim import rollout as ro
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model.drive import concretely_zero
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.studies import distributed
from fivebar_jax.struct import pytree_dataclass, static_field
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.plants.drive import (
    DrivePlant,
    LatencyPlant,
    encoder_angle,
)

PERCENTILES = (5, 50, 95, 99)


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """How the real plant may differ from the nominal one; relative half-widths of uniform
    factors U(1 - r, 1 + r) on each entry (per link, per joint), except:

    payload_mass: (low, high) [kg] point mass at P, uniform; sensor_noise_counts: standard
    deviation of white Gaussian noise added to each encoder reading before it is counted
    [counts]; delay_probability: chance that the real system applies each torque one tick
    later than the controller expects.

    The drive (``model.drive``), each None (keep the nominal's) or (low, high): latency [s]
    and current_time_constant [s] uniform; stiffness [N m/rad] log-uniform, damping
    [N m s/rad] and backlash [rad] uniform, per joint. Sampling stiffness, damping or backlash
    gives every plant a compliant transmission (the nominal's encoder side).
    ``conservative_drive`` fills the ranges a robot whose drive was not measured should be
    safe for.
    """

    mass: float = 0.05
    inertia: float = 0.10
    com_distance: float = 0.02
    armature: float = 0.10
    viscous: float = 0.30
    coulomb: float = 0.30
    payload_mass: tuple = (0.0, 0.05)
    sensor_noise_counts: float = 0.0
    delay_probability: float = 0.0
    latency: tuple | None = None
    current_time_constant: tuple | None = None
    stiffness: tuple | None = None
    damping: tuple | None = None
    backlash: tuple | None = None

    _RELATIVE = ("mass", "inertia", "com_distance", "armature", "viscous", "coulomb")
    _DRIVE = ("latency", "current_time_constant", "stiffness", "damping", "backlash")

    def __post_init__(self):
        for name in self._RELATIVE:
            r = getattr(self, name)
            if not (0 <= r < 1 and math.isfinite(r)):
                raise ValueError(f"Uncertainty.{name}: relative half-width must be in [0, 1), "
                                 f"got {r}")
        lo, hi = self.payload_mass
        if not (0 <= lo <= hi and math.isfinite(hi)):
            raise ValueError(f"Uncertainty.payload_mass: need 0 <= low <= high, got {lo, hi}")
        if not (0 <= self.sensor_noise_counts and math.isfinite(self.sensor_noise_counts)):
            raise ValueError("Uncertainty.sensor_noise_counts must be >= 0")
        if not 0 <= self.delay_probability <= 1:
            raise ValueError("Uncertainty.delay_probability must be in [0, 1]")
        for name in self._DRIVE:
            r = getattr(self, name)
            if r is None:
                continue
            r = tuple(float(x) for x in r)
            object.__setattr__(self, name, r)
            if not (len(r) == 2 and 0 <= r[0] <= r[1] and math.isfinite(r[1])):
                raise ValueError(f"Uncertainty.{name}: need (low, high) with 0 <= low <= high, "
                                 f"got {r}")
        if self.stiffness is not None and self.stiffness[0] <= 0:
            raise ValueError("Uncertainty.stiffness: the low end must be > 0")

    @property
    def samples_drive(self) -> bool:
        """Whether any drive quantity is sampled."""
        return any(getattr(self, n) is not None for n in self._DRIVE)

    @property
    def samples_transmission(self) -> bool:
        return any(getattr(self, n) is not None for n in ("stiffness", "damping", "backlash"))

    def conservative_drive(self, period: float) -> "Uncertainty":
        """These ranges with the drive's set where not given, for a robot whose drive was not
        measured (``period`` [s]: the control period): latency up to half a tick, a current
        loop up to 0.2 ms (an EPOS2-class amplifier's current loop is faster), a transmission
        stiffness of 2,000-10,000 N m/rad at the joint (small planetary gearheads:
        0.6-3 N m/arcmin), damping 0.3-1.5 N m s/rad (damping ratios of about 0.05-0.25 of
        the rotor-link mode of the five-bar's joints) and a backlash up to 0.2 degrees."""
        given = {n: getattr(self, n) for n in self._DRIVE if getattr(self, n) is not None}
        defaults = {"latency": (0.0, 0.5 * period), "current_time_constant": (0.0, 2e-4),
                    "stiffness": (2000.0, 10000.0), "damping": (0.3, 1.5),
                    "backlash": (0.0, math.radians(0.2))}
        return dataclasses.replace(self, **{**defaults, **given})

    @staticmethod
    def none() -> "Uncertainty":
        """The nominal plant only (every width 0)."""
        return Uncertainty(mass=0, inertia=0, com_distance=0, armature=0, viscous=0, coulomb=0,
                           payload_mass=(0.0, 0.0))

    @staticmethod
    def from_dict(d: dict) -> "Uncertainty":
        names = {f.name for f in dataclasses.fields(Uncertainty)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"uncertainty: unknown key(s) {unknown}")
        d = dict(d)
        for name in ("payload_mass",) + Uncertainty._DRIVE:
            if d.get(name) is not None:
                v = d[name]
                if not (isinstance(v, (list, tuple)) and all(
                        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                    raise ValueError(f"uncertainty.{name}: expected [low, high], got {v!r}")
                d[name] = tuple(float(x) for x in v)
        return Uncertainty(**d)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _sampled_leaves(key, nominal: FiveBarParams, unc: Uncertainty):
    """The leaves one plant draws: ({link field: value}, {actuator field: value},
    {drive field: value})."""
    keys = jax.random.split(key, 8)

    def scale(k, x, r):
        x = jnp.asarray(x)
        return x * jax.random.uniform(k, x.shape, x.dtype, 1.0 - r, 1.0 + r)

    a = nominal.actuators
    lo, hi = unc.payload_mass
    payload = jax.random.uniform(keys[6], (), nominal.dtype, lo, hi)
    links = {"mass": scale(keys[0], nominal.mass, unc.mass),
             "inertia": scale(keys[1], nominal.inertia, unc.inertia),
             "com_distance": scale(keys[2], nominal.com_distance, unc.com_distance),
             "payload_mass": jnp.asarray(nominal.payload_mass) + payload}
    actuators = {"armature": scale(keys[3], a.armature, unc.armature),
                 "viscous": scale(keys[4], a.viscous, unc.viscous),
                 "coulomb": scale(keys[5], a.coulomb, unc.coulomb)}
    drive = {}
    dkeys = jax.random.split(keys[7], len(Uncertainty._DRIVE))
    for k, name in zip(dkeys, Uncertainty._DRIVE):
        r = getattr(unc, name)
        if r is None:
            continue
        shape = np.shape(getattr(nominal.drive, name))
        if name == "stiffness":  # log-uniform: the stiffness range spans a factor of several
            lo, hi = math.log(r[0]), math.log(r[1])
            drive[name] = jnp.exp(jax.random.uniform(k, shape, nominal.dtype, lo, hi))
        else:
            drive[name] = jax.random.uniform(k, shape, nominal.dtype, r[0], r[1])
    return links, actuators, drive


def drive_structure(nominal: FiveBarParams, unc: Uncertainty) -> FiveBarParams:
    """``nominal`` with the transmission its samples have: compliant when the uncertainty
    samples the transmission (a plant batch shares its static structure)."""
    if unc.samples_transmission and not nominal.drive.compliant:
        return nominal.replace(drive=nominal.drive.replace(transmission="compliant"))
    return nominal


def _with_leaves(nominal: FiveBarParams, leaves) -> FiveBarParams:
    links, actuators, drive = leaves
    return nominal.replace(**links, actuators=nominal.actuators.replace(**actuators),
                           drive=nominal.drive.replace(**drive))


def sample_plant_params(key, nominal: FiveBarParams, unc: Uncertainty) -> FiveBarParams:
    """One plant drawn around ``nominal``; pure in ``key`` (vmap over keys for a batch)."""
    nominal = drive_structure(nominal, unc)
    return _with_leaves(nominal, _sampled_leaves(key, nominal, unc))


def sample_plant_batch(keys, nominal: FiveBarParams, unc: Uncertainty) -> FiveBarParams:
    """``sample_plant_params`` for each of the keys (B,): the sampled leaves get a leading (B,)
    axis, the others (geometry, gravity, ...) stay shared."""
    nominal = drive_structure(nominal, unc)
    return _with_leaves(nominal, jax.vmap(lambda k: _sampled_leaves(k, nominal, unc))(keys))


def _study_keys(key):
    """(params, delay, noise) keys of one rollout of a study."""
    return jax.random.split(key, 3)


@pytree_dataclass
class UncertainPlant:
    """A plant seen through an imperfect sensor and actuation path.

    noise: (T, 2) [rad] added to the encoder's angle at tick k (None: exact reading); the state
    counts the ticks to index it. extra_delay: bool (traced, so it vmaps): apply each torque one
    tick late. ``observe`` gives the true link angle, ``encoder_angle`` the noisy one.
    """

    inner: Any
    extra_delay: Any
    noise: Any = None

    @property
    def params(self):
        return self.inner.params

    def init(self, theta0, omega0):
        s = self.inner.init(theta0, omega0)
        return (s, jnp.zeros((), jnp.int32), jnp.zeros_like(jnp.asarray(theta0)))

    def observe(self, state):
        return self.inner.observe(state[0])

    def encoder_angle(self, state):
        s, k, _ = state
        theta = encoder_angle(self.inner, s)
        if self.noise is not None:
            theta = theta + self.noise[jnp.minimum(k, self.noise.shape[0] - 1)]
        return theta

    def step(self, state, tau, dt):
        s, k, tau_prev = state
        applied = jnp.where(self.extra_delay, tau_prev, tau)
        return (self.inner.step(s, applied, dt), k + 1, tau)


@pytree_dataclass
class MonteCarloSetup:
    """Everything one rollout of the study needs besides its index (a pytree; the static
    fields select code paths)."""

    nominal: FiveBarParams
    model: FiveBarParams
    gains: ctl.Gains
    reference: Any  # (theta, omega, alpha), each (T, 2)
    config: ctl.ControllerConfig
    uncertainty: Uncertainty = static_field(Uncertainty())
    integrator: str = static_field("rk4")
    substeps: int = static_field(1)
    drive_substeps: int = static_field(4)
    backlash_smoothing: float = static_field(0.0)
    structure: tuple | None = static_field(None)

    def __post_init__(self):
        # the plants' structure (static: jit traces the params) from the concrete nominal
        if self.structure is None:
            object.__setattr__(self, "structure", plant_structure(self.nominal,
                                                                  self.uncertainty))


def sampled_plant(setup: MonteCarloSetup, key):
    """The i-th study's plant (an ``UncertainPlant``) from its key."""
    k_par, k_delay, k_noise = _study_keys(key)
    unc = setup.uncertainty
    params = sample_plant_params(k_par, setup.nominal, unc)
    delayed = jax.random.bernoulli(k_delay, unc.delay_probability)
    noise = None
    if unc.sensor_noise_counts > 0:
        q = setup.model.actuators.encoder_resolution
        shape = setup.reference[0].shape
        noise = unc.sensor_noise_counts * q * jax.random.normal(k_noise, shape,
                                                                setup.nominal.dtype)
    return UncertainPlant(setup_plant(setup, params), delayed, noise)


def plant_structure(nominal: FiveBarParams, unc: Uncertainty) -> tuple:
    """(compliant, latency, current-loop lag): which drive effects a study's plants have, from
    the nominal params (concrete) and the uncertainty."""
    compliant = nominal.drive.compliant or unc.samples_transmission
    latency = unc.latency is not None or not concretely_zero(nominal.drive.latency)
    lag = (unc.current_time_constant is not None
           or not concretely_zero(nominal.drive.current_time_constant))
    return (bool(compliant), bool(latency), bool(lag))


def setup_plant(setup: "MonteCarloSetup", params: FiveBarParams):
    """The plant of one study's params: the structure (rigid or drive plant, latency) the
    setup fixed, the values from ``params`` (traced)."""
    compliant, latency, lag = setup.structure
    if compliant or lag:
        plant = DrivePlant(params, setup.integrator, setup.drive_substeps,
                           setup.backlash_smoothing)
    else:
        plant = AnalyticPlant(params, setup.integrator, setup.substeps)
    return LatencyPlant(plant, params.drive.latency) if latency else plant


def rollout_metrics(setup: MonteCarloSetup, key) -> dict:
    """Run one sampled rollout; per-rollout metrics (scalars): RMS / max joint error [rad]
    (true angle, both joints), peak applied torque [N m], saturation time [s] (the longer of
    the two joints), smallest singularity measure, and the failure flags."""
    plant = sampled_plant(setup, key)
    _, s = ro.rollout(plant, setup.model, setup.gains, setup.reference, setup.config,
                      record=False)
    metrics = _metrics(setup, s, s.sse, s.max_error)
    if has_drive(setup):  # (the fused path, for the ideal drive, has no encoder side of its own)
        metrics["rms_error_encoder"] = jnp.sqrt(jnp.sum(s.sse_encoder, -1) / (2.0 * s.ticks))
        metrics["rms_dtau"] = jnp.sqrt(jnp.sum(s.sum_dtau2, -1) / (2.0 * (s.ticks - 1)))
    return metrics


def has_drive(setup: "MonteCarloSetup") -> bool:
    """Whether the study's plants have drive effects (sampled, or the nominal's)."""
    return any(setup.structure)


def _metrics(setup: MonteCarloSetup, s: ro.Summary, sse, max_err) -> dict:
    """The metrics of ``rollout_metrics`` from a summary (sse, max_err: (..., 2) of the true
    angle); any leading batch axes carry through."""
    min_sing = jnp.minimum(s.min_type1, s.min_type2)
    left = ~jnp.isfinite(min_sing)  # the loop could not close: outside the workspace
    diverged = ((~jnp.all(jnp.isfinite(sse), -1) | jnp.any(max_err > ro.DIVERGENCE_RAD, -1))
                & ~left)
    near_sing = (min_sing < ro.SINGULARITY_MARGIN) & ~left & ~diverged
    return {
        "rms_error": jnp.sqrt(jnp.sum(sse, -1) / (2.0 * s.ticks)),
        "max_error": jnp.max(max_err, -1),
        "peak_torque": jnp.max(s.max_tau, -1),
        "saturation_time": jnp.max(s.saturated_ticks, -1) * setup.config.dt,
        "min_singularity": min_sing,
        "diverged": diverged,
        "left_workspace": left,
        "near_singularity": near_sing,
        "failed": s.failed | left | diverged | near_sing,
    }


def fused_applies(setup: MonteCarloSetup) -> bool:
    """Whether ``fused_metrics`` can run the study: no encoder noise, no random delay and the
    ideal drive (the fused kernel models none of them)."""
    unc = setup.uncertainty
    return unc.sensor_noise_counts == 0 and unc.delay_probability == 0 and not has_drive(setup)


def fused_metrics(setup: MonteCarloSetup, keys) -> dict:
    """``rollout_metrics`` for a batch of keys (B,) in one ``fused.fused_summary_rollout``:
    the same plants (drawn from the same keys), the same metrics, (B,) each. Only for setups
    where ``fused_applies``."""
    from fivebar_jax.sim.fused import fused_summary_rollout

    plants = sample_plant_batch(jax.vmap(lambda k: _study_keys(k)[0])(keys), setup.nominal,
                                setup.uncertainty)
    s = fused_summary_rollout(plants, setup.model, setup.gains, setup.reference, setup.config,
                              integrator=setup.integrator, substeps=setup.substeps)
    return _metrics(setup, s, s.sse, s.max_error)


@functools.lru_cache(maxsize=None)
def _over_keys(fn):
    """A batch function (setup, keys (B,)) -> fn(setup, key) for each key (vmapped)."""
    return lambda setup, keys: jax.vmap(lambda k: fn(setup, k))(keys)


@functools.lru_cache(maxsize=None)
def _sharded_runner(devices: tuple, batch_fn):
    """jit(batch_fn over rollout indices) with the index batch split over ``devices``: each
    device runs batch_fn on its own slice (``shard_map``; rollouts are independent, and the
    Pallas kernel of the fused path is a custom call that XLA could not partition itself).
    Cached, so repeated studies of one shape compile once."""
    mesh = Mesh(np.asarray(devices), ("batch",))
    batch = NamedSharding(mesh, PartitionSpec("batch"))
    replicated = NamedSharding(mesh, PartitionSpec())

    def run(setup, seed, idx):
        key = jax.random.fold_in(jax.random.PRNGKey(0), seed)
        return batch_fn(setup, jax.vmap(lambda i: jax.random.fold_in(key, i))(idx))

    # check_vma=False: the fused body's loop carry starts from per-device constants
    per_device = jax.shard_map(run, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec(),
                                                         PartitionSpec("batch")),
                               out_specs=PartitionSpec("batch"), check_vma=False)
    jitted = jax.jit(per_device, in_shardings=(replicated, replicated, batch),
                     out_shardings=batch)
    return jitted, batch, replicated


def chunks(n, chunk, n_dev):
    """Index chunks of one shape: as few as ``chunk`` allows, of equal size (so the padding of
    the last one stays small), each a multiple of the device count."""
    n_chunks = math.ceil(n / min(chunk, n))
    chunk = max(n_dev, math.ceil(math.ceil(n / n_chunks) / n_dev) * n_dev)
    for start in range(0, n, chunk):
        idx = np.arange(start, start + chunk)
        yield np.minimum(idx, n - 1), min(chunk, n - start)


def default_chunk_size(setup: MonteCarloSetup) -> int:
    """Rollouts per chunk: 8192 on the fused path (its memory is a few (B,) rows), 512 on the
    general one (with encoder noise it records whole traces)."""
    return 8192 if fused_applies(setup) else 512


def map_rollouts(setup: MonteCarloSetup, n: int, seed: int = 0, chunk_size: int | None = None,
                 devices=None, fn=None, progress=None) -> dict:
    """fn(setup, key_i) for i in 0..n-1, chunked and sharded; returns numpy arrays (n, ...).

    fn: a per-rollout function (vmapped over the chunk); default: the study's metrics, through
    ``fused_metrics`` where ``fused_applies`` (the fast path), else ``rollout_metrics``.
    The last chunk is padded with copies of the last index (dropped afterwards), so every
    chunk has one shape and compiles once. chunk_size: rollouts per chunk (default
    ``default_chunk_size``). ``progress``: a tqdm bar to update per rollout.
    """
    devices = list(jax.devices()) if devices is None else list(devices)
    if fn is None and fused_applies(setup):
        batch_fn = fused_metrics
    else:
        batch_fn = _over_keys(rollout_metrics if fn is None else fn)
    chunk_size = default_chunk_size(setup) if chunk_size is None else chunk_size
    runner, batch, replicated = _sharded_runner(tuple(devices), batch_fn)
    setup_r = jax.device_put(setup, replicated)
    seed_r = jax.device_put(jnp.asarray(seed, jnp.uint32), replicated)
    parts = []
    for idx, keep in chunks(n, chunk_size, len(devices)):
        out = runner(setup_r, seed_r, jax.device_put(jnp.asarray(idx, jnp.int32), batch))
        # the mesh may span the devices of several processes: every process gets it all
        parts.append(jax.tree.map(lambda x: x[:keep], distributed.gather(out)))
        if progress is not None:
            progress.update(keep)
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def error_traces(setup: MonteCarloSetup, key):
    """The true joint error (T, 2) [rad] of one sampled rollout (for envelopes)."""
    plant = sampled_plant(setup, key)
    trace, _ = ro.rollout(plant, setup.model, setup.gains, setup.reference, setup.config)
    return {"error": setup.reference[0] - trace.theta}


def statistics(samples: dict) -> dict:
    """Percentiles (over rollouts that did not fail) and failure rates, JSON-ready."""
    ok = ~samples["failed"]
    out = {"n": int(samples["failed"].size), "n_failed": int(np.sum(~ok)),
           "failure_rate": float(np.mean(~ok))}
    for reason in ("diverged", "left_workspace", "near_singularity"):
        out[f"{reason}_rate"] = float(np.mean(samples[reason]))
    for name, unit in (("rms_error", "rad"), ("max_error", "rad"), ("peak_torque", "N m"),
                       ("saturation_time", "s"), ("rms_error_encoder", "rad"),
                       ("rms_dtau", "N m")):
        if name not in samples:
            continue
        vals = samples[name][ok]
        out[name] = {"unit": unit, "mean": float(np.mean(vals)) if vals.size else None,
                     **{f"p{q}": (float(np.percentile(vals, q)) if vals.size else None)
                        for q in PERCENTILES}}
    out["saturated_rate"] = float(np.mean(samples["saturation_time"][ok] > 0)) if ok.any() else None
    return out


def run_montecarlo(plant_params: FiveBarParams, model_params: FiveBarParams, gains: ctl.Gains,
                   n: int, seed: int = 0, reference=None, config=None,
                   uncertainty: Uncertainty | None = None, duration: float = 5.0,
                   period: float = 4.0, chunk_size: int | None = None, n_traces: int = 32,
                   devices=None, dtype=None, integrator: str = "rk4", substeps: int = 1,
                   show_progress: bool = True) -> dict:
    """N closed-loop rollouts of the CTC (``model_params``, ``gains``, ``config``) on plants
    drawn around ``plant_params``.

    reference: (theta, omega, alpha) (T, 2) each; default the paper's circle of ``period`` s
    over ``duration`` s at the controller's rate. dtype: e.g. jnp.float32 for accelerators.
    Returns {"settings", "statistics" (percentiles, failure rates), "samples" (numpy (n,)
    arrays per metric), "envelope" (t (T,), percentiles of |error| over the first n_traces
    rollouts, (len(PERCENTILES), T, 2)), "timing"}.
    """
    from fivebar_jax.progress import progress  # (matplotlib: imported only when used)

    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be a positive integer, got {n}")
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    config = ctl.ControllerConfig() if config is None else config
    uncertainty = Uncertainty() if uncertainty is None else uncertainty
    if reference is None:
        t = tr.ticks(duration, config.rate_hz)
        reference = tr.circle(model_params, t, period=period).reference
    if dtype is not None:
        cast = lambda x: jax.tree.map(lambda a: jnp.asarray(a, dtype), x)  # noqa: E731
        plant_params, model_params = plant_params.astype(dtype), model_params.astype(dtype)
        gains, reference = cast(gains), cast(tuple(reference))
    setup = MonteCarloSetup(nominal=plant_params, model=model_params, gains=gains,
                            reference=tuple(reference), config=config,
                            uncertainty=uncertainty, integrator=integrator, substeps=substeps)
    devices = list(jax.devices()) if devices is None else list(devices)
    ticks = int(reference[0].shape[0])
    chunk_size = default_chunk_size(setup) if chunk_size is None else int(chunk_size)

    t0 = time.perf_counter()
    bar = progress(total=n, desc="montecarlo", unit="rollout", disable=not show_progress)
    try:
        samples = map_rollouts(setup, n, seed, chunk_size, devices, progress=bar)
    finally:
        bar.close()
    wall = time.perf_counter() - t0

    envelope = None
    if n_traces > 0:
        traces = map_rollouts(setup, min(n_traces, n), seed, min(n_traces, chunk_size),
                              devices, fn=error_traces)
        env = np.percentile(np.abs(traces["error"]), PERCENTILES, axis=0)
        envelope = {"t": np.arange(ticks) * config.dt, "percentiles": list(PERCENTILES),
                    "abs_error": env, "n_traces": int(traces["error"].shape[0])}
    return {
        "settings": {"n": int(n), "seed": int(seed), "ticks": ticks, "rate_hz": config.rate_hz,
                     "duration_s": ticks * config.dt, "gains": ctl.Gains.to_dict(gains),
                     "uncertainty": uncertainty.to_dict(), "devices": len(devices),
                     "device_kind": devices[0].platform, "chunk_size": chunk_size,
                     "path": "fused" if fused_applies(setup) else "rollout",
                     "dtype": str(jnp.asarray(reference[0]).dtype),
                     "controller": config.to_dict()},
        "statistics": statistics(samples),
        "samples": samples,
        "envelope": envelope,
        "timing": {"wall_s": wall, "steps_per_s": n * ticks / wall},
    }
