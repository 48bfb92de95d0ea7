"""Batched closed-loop Monte Carlo under sampled plant uncertainty, sharded over devices.

Each rollout i draws its plant from ``rollout_keys(seed, i)`` alone (masses, inertias,
armature, friction, payload at P, optional encoder noise, optional extra tick of actuation
delay, optional link-length, base-distance and encoder-offset errors), so the statistics depend
on (seed, n) only, not on the number of devices or the order of evaluation (up to round-off
where XLA vectorises a batch differently). The inertia and friction come either from relative
widths around the nominal (``Uncertainty``) or from the identification's estimate and
covariance (``identified.IdentifiedLaw``). Batches are chunked (bounded memory) and each chunk
is sharded over all devices along its batch axis with ``jax.sharding`` (one code path for one
or many devices). Studies without encoder noise or random delay run through the fused
kernel body (``fused.fused_summary_rollout``: Pallas on a GPU, a component-wise XLA loop
elsewhere); the others through ``rollout.rollout``. With a specification
(``requirements.Spec``) a study also reports P(meeting it) and re-runs its worst cases in full
(``worst_cases``).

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
from fivebar_jax.model.standard_vector import params_from_vector
from fivebar_jax.studies import distributed
from fivebar_jax.struct import pytree_dataclass, static_field
from fivebar_jax.sim.plants.drive import encoder_angle, make_plant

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

    Kinematic tolerances, each None (exact) or a half-width of a uniform error: link_length
    [m] on each of L2..L5, base_distance [m] on L1 (the plant's geometry; the controller keeps
    the nominal's), encoder_offset [rad] per joint, added to the encoder's reading of the true
    angle (a homing / calibration error: the loop then tracks the offset angle).
    ``with_kinematic_tolerances`` fills them from ``KINEMATIC_TOLERANCES``.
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
    link_length: float | None = None
    base_distance: float | None = None
    encoder_offset: float | None = None

    _RELATIVE = ("mass", "inertia", "com_distance", "armature", "viscous", "coulomb")
    _DRIVE = ("latency", "current_time_constant", "stiffness", "damping", "backlash")
    _KINEMATIC = ("link_length", "base_distance", "encoder_offset")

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
        for name in self._KINEMATIC:
            r = getattr(self, name)
            if r is None:
                continue
            if isinstance(r, bool) or not isinstance(r, (int, float, np.floating, np.integer)):
                raise ValueError(f"Uncertainty.{name}: expected a number, got {r!r}")
            object.__setattr__(self, name, float(r))
            if not (0 <= r < KINEMATIC_LIMITS[name] and math.isfinite(r)):
                raise ValueError(f"Uncertainty.{name}: half-width must be in "
                                 f"[0, {KINEMATIC_LIMITS[name]:g}), got {r}")

    @property
    def samples_drive(self) -> bool:
        """Whether any drive quantity is sampled."""
        return any(getattr(self, n) is not None for n in self._DRIVE)

    @property
    def samples_geometry(self) -> bool:
        """Whether the plants' link lengths are drawn."""
        return bool(self.link_length or self.base_distance)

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

    def with_kinematic_tolerances(self) -> "Uncertainty":
        """These ranges with each kinematic tolerance not given set from
        ``KINEMATIC_TOLERANCES``."""
        return dataclasses.replace(self, **{n: v for n, v in KINEMATIC_TOLERANCES.items()
                                            if getattr(self, n) is None})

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


# The kinematic tolerances a robot's build is assumed to hold when none are given (half-widths
# of uniform errors): machined links and base to +-0.1 mm and +-0.2 mm (ISO 2768-m is +-0.2 mm
# over 120-400 mm), encoders homed to +-0.5 mrad (+-0.03 deg) of the links' zero.
KINEMATIC_TOLERANCES = {"link_length": 1e-4, "base_distance": 2e-4, "encoder_offset": 5e-4}
# Upper bounds of the tolerances (exclusive): beyond them a "tolerance" is a different robot.
KINEMATIC_LIMITS = {"link_length": 0.01, "base_distance": 0.01, "encoder_offset": 0.1}


DRIVE_MODES = ("auto", "conservative", "given")


def drive_ranges(plant_params: FiveBarParams, uncertainty: Uncertainty | None, mode: str,
                 config: ctl.ControllerConfig) -> Uncertainty:
    """The uncertainty a study of real drives covers (tuning, Monte Carlo): ``uncertainty``
    (default ``Uncertainty()``) with ``conservative_drive`` ranges filled in when mode is
    "conservative", or "auto" and the params have the ideal drive (nothing was measured of
    it); "given": as it is."""
    from fivebar_jax.model.drive import is_ideal

    if mode not in DRIVE_MODES:
        raise ValueError(f"drive mode must be one of {DRIVE_MODES}, got {mode!r}")
    unc = Uncertainty() if uncertainty is None else uncertainty
    if mode == "conservative" or (mode == "auto" and is_ideal(plant_params.drive)):
        return unc.conservative_drive(config.dt)
    return unc


def _sampled_leaves(key, nominal: FiveBarParams, unc: Uncertainty, law=None):
    """The leaves one plant draws: ({link field: value}, {actuator field: value},
    {drive field: value}). law: an ``identified.IdentifiedLaw`` or None; given, the link
    inertia and the friction are its draw (the relative widths are not used)."""
    keys = jax.random.split(key, 8)

    def scale(k, x, r):
        x = jnp.asarray(x)
        return x * jax.random.uniform(k, x.shape, x.dtype, 1.0 - r, 1.0 + r)

    a = nominal.actuators
    lo, hi = unc.payload_mass
    payload = jax.random.uniform(keys[6], (), nominal.dtype, lo, hi)
    if law is None:
        links = {"mass": scale(keys[0], nominal.mass, unc.mass),
                 "inertia": scale(keys[1], nominal.inertia, unc.inertia),
                 "com_distance": scale(keys[2], nominal.com_distance, unc.com_distance),
                 "payload_mass": jnp.asarray(nominal.payload_mass) + payload}
        actuators = {"armature": scale(keys[3], a.armature, unc.armature),
                     "viscous": scale(keys[4], a.viscous, unc.viscous),
                     "coulomb": scale(keys[5], a.coulomb, unc.coulomb)}
    else:  # (fold_in: the other draws of a key stay those of a study without the law)
        drawn = params_from_vector(law.sample_vector(jax.random.fold_in(key, _LAW_STREAM),
                                                     nominal.dtype), nominal)
        links = {"mass": drawn.mass, "inertia": drawn.inertia,
                 "com_distance": drawn.com_distance, "com_angle": drawn.com_angle,
                 "payload_mass": payload}  # (the estimate holds the logged payload in link 3)
        actuators = {n: getattr(drawn.actuators, n) for n in ("armature", "viscous", "coulomb")}
    if unc.samples_geometry:
        half = jnp.asarray([unc.base_distance or 0.0] + [unc.link_length or 0.0] * 4,
                           nominal.dtype)
        links["lengths"] = jnp.asarray(nominal.lengths) + half * jax.random.uniform(
            jax.random.fold_in(key, _GEOMETRY_STREAM), (5,), nominal.dtype, -1.0, 1.0)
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


_LAW_STREAM, _GEOMETRY_STREAM, _OFFSET_STREAM = 1001, 1002, 1003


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


def sample_plant_params(key, nominal: FiveBarParams, unc: Uncertainty,
                        law=None) -> FiveBarParams:
    """One plant drawn around ``nominal`` (law: see ``_sampled_leaves``); pure in ``key``
    (vmap over keys for a batch)."""
    nominal = drive_structure(nominal, unc)
    return _with_leaves(nominal, _sampled_leaves(key, nominal, unc, law))


def sample_plant_batch(keys, nominal: FiveBarParams, unc: Uncertainty,
                       law=None) -> FiveBarParams:
    """``sample_plant_params`` for each of the keys (B,): the sampled leaves get a leading (B,)
    axis, the others (gravity, the drive train's data, ...) stay shared."""
    nominal = drive_structure(nominal, unc)
    return _with_leaves(nominal, jax.vmap(lambda k: _sampled_leaves(k, nominal, unc, law))(keys))


def _study_keys(key):
    """(params, delay, noise) keys of one rollout of a study."""
    return jax.random.split(key, 3)


@pytree_dataclass
class UncertainPlant:
    """A plant seen through an imperfect sensor and actuation path.

    noise: (T, 2) [rad] added to the encoder's angle at tick k (None: exact reading); the state
    counts the ticks to index it. offset: (2,) [rad] added to every reading (None: 0; the
    encoder's zero is off the link's). extra_delay: bool (traced, so it vmaps): apply each
    torque one tick late. ``observe`` gives the true link angle, ``encoder_angle`` the reading.
    """

    inner: Any
    extra_delay: Any
    noise: Any = None
    offset: Any = None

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
        if self.offset is not None:
            theta = theta + self.offset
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
    # RK4 steps per part of a tick for drive plants: the tuner's two (docs/performance.md
    # compares four, at twice the cost)
    drive_substeps: int = static_field(2)
    backlash_smoothing: float = static_field(0.0)
    structure: tuple | None = static_field(None)
    law: Any = None  # identified.IdentifiedLaw: the inertia and friction drawn from it

    def __post_init__(self):
        # the plants' structure (static: jit traces the params) from the concrete nominal
        if self.structure is None:
            object.__setattr__(self, "structure", plant_structure(self.nominal,
                                                                  self.uncertainty))


def sampled_plant(setup: MonteCarloSetup, key):
    """The i-th study's plant (an ``UncertainPlant``) from its key."""
    k_par, k_delay, k_noise = _study_keys(key)
    unc = setup.uncertainty
    params = sample_plant_params(k_par, setup.nominal, unc, setup.law)
    delayed = jax.random.bernoulli(k_delay, unc.delay_probability)
    noise = offset = None
    if unc.sensor_noise_counts > 0:
        q = setup.model.actuators.encoder_resolution
        shape = setup.reference[0].shape
        noise = unc.sensor_noise_counts * q * jax.random.normal(k_noise, shape,
                                                                setup.nominal.dtype)
    if unc.encoder_offset:
        offset = sampled_offset(setup, key)
    return UncertainPlant(setup_plant(setup, params), delayed, noise, offset)


def sampled_offset(setup: MonteCarloSetup, key):
    """The i-th study's encoder offset (2,) [rad] from its key: uniform within the
    uncertainty's +-encoder_offset."""
    return setup.uncertainty.encoder_offset * jax.random.uniform(
        jax.random.fold_in(key, _OFFSET_STREAM), (2,), setup.nominal.dtype, -1.0, 1.0)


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
    # a study that samples the transmission keeps the drive plant for its rigid nominal too
    return make_plant(params, setup.integrator, setup.substeps, setup.drive_substeps,
                      setup.backlash_smoothing, latency=latency, current_loop=lag or compliant)


def rollout_metrics(setup: MonteCarloSetup, key) -> dict:
    """Run one sampled rollout; per-rollout metrics (scalars): RMS / max joint error [rad]
    (true angle, both joints), peak applied torque [N m], saturation time [s] (the longer of
    the two joints), smallest singularity measure, and the failure flags."""
    plant = sampled_plant(setup, key)
    _, s = ro.rollout(plant, setup.model, setup.gains, setup.reference, setup.config,
                      record=False)
    return _with_drive_metrics(setup, s, _metrics(setup, s, s.sse, s.max_error))


def _with_drive_metrics(setup: MonteCarloSetup, s: ro.Summary, metrics: dict) -> dict:
    """``metrics`` plus, for a study with drive effects, the RMS error of the true angle at
    the encoder [rad] and the RMS tick-to-tick torque change (chatter) [N m]."""
    if has_drive(setup):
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
    """Whether ``fused_metrics`` can run the study: no encoder noise and no random delay (the
    fused kernel models neither); encoder offsets and drive effects it has (``setup_plant``'s
    plant)."""
    unc = setup.uncertainty
    return unc.sensor_noise_counts == 0 and unc.delay_probability == 0


def fused_metrics(setup: MonteCarloSetup, keys) -> dict:
    """``rollout_metrics`` for a batch of keys (B,) in one ``fused.fused_summary_rollout``:
    the same plants (drawn from the same keys), the same metrics, (B,) each. Only for setups
    where ``fused_applies``."""
    from fivebar_jax.sim.fused import fused_summary_rollout

    plants = sample_plant_batch(jax.vmap(lambda k: _study_keys(k)[0])(keys), setup.nominal,
                                setup.uncertainty, setup.law)
    offset = (jax.vmap(lambda k: sampled_offset(setup, k))(keys)
              if setup.uncertainty.encoder_offset else None)
    compliant, latency, lag = setup.structure
    if compliant != plants.drive.compliant:  # the sampled batch's static field, as setup_plant's
        raise ValueError("the sampled plants' transmission differs from the study's structure")
    s = fused_summary_rollout(plants, setup.model, setup.gains, setup.reference, setup.config,
                              integrator=setup.integrator, substeps=setup.substeps,
                              drive_substeps=setup.drive_substeps,
                              backlash_smoothing=setup.backlash_smoothing, latency=latency,
                              current_loop=lag, encoder_offset=offset)
    return _with_drive_metrics(setup, s, _metrics(setup, s, s.sse, s.max_error))


def rollout_keys(seed, idx):
    """The keys (B,) of rollouts ``idx`` (B,) of the study with ``seed``: fold_in(fold_in(
    PRNGKey(0), seed), i), so rollout i's plant depends on (seed, i) only."""
    key = jax.random.fold_in(jax.random.PRNGKey(0), jnp.asarray(seed, jnp.uint32))
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(idx, jnp.int32))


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
        return batch_fn(setup, rollout_keys(seed, idx))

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


def recorded_rollout(setup: MonteCarloSetup, key) -> dict:
    """One sampled rollout in full (for the worst cases): per tick (T, 2) the true link angle
    "theta" [rad], the encoder's reading "theta_measured" [rad], the true joint error "error"
    [rad] (reference - theta) and the applied torque "tau" [N m]; and the plant drawn,
    "params" (FiveBarParams) and "encoder_offset" (2,) [rad]."""
    plant = sampled_plant(setup, key)
    trace, _ = ro.rollout(plant, setup.model, setup.gains, setup.reference, setup.config)
    offset = jnp.zeros(2, setup.nominal.dtype) if plant.offset is None else plant.offset
    return {"theta": trace.theta, "theta_measured": trace.theta_measured,
            "error": setup.reference[0] - trace.theta, "tau": trace.tau_applied,
            "params": plant.params, "encoder_offset": offset}


@functools.lru_cache(maxsize=None)
def _recorded_batch():
    return jax.jit(lambda setup, keys: jax.vmap(lambda k: recorded_rollout(setup, k))(keys))


def worst_cases(setup: MonteCarloSetup, seed: int, samples: dict, spec, n_worst: int,
                confidence: float = 0.95) -> tuple:
    """(P(spec) dict, worst cases dict or None): ``requirements.evaluate`` of the samples and
    the ``n_worst`` rollouts of smallest margin to ``spec`` (failed ones first) run again in
    full (``recorded_rollout``, from the same keys: the same plants). The worst cases dict
    has "index" (k,), "margin" (k,) (-inf: failed), the metrics of those rollouts, the
    traces (k, T, 2) and the plants of ``recorded_rollout``, "t" (T,) [s] and "theta_ref"
    (T, 2) [rad]."""
    from fivebar_jax.studies import requirements

    result, margin = requirements.evaluate(samples, spec, confidence)
    if n_worst <= 0:
        return result, None
    order = np.argsort(margin, kind="stable")[:n_worst]
    traces = _recorded_batch()(setup, rollout_keys(seed, order))
    cases = {"index": order, "margin": margin[order],
             "t": np.arange(setup.reference[0].shape[0]) * setup.config.dt,
             "theta_ref": np.asarray(setup.reference[0]),
             **{k: np.asarray(samples[k])[order] for k in ("rms_error", "max_error",
                                                           "peak_torque", "failed")},
             **jax.tree.map(np.asarray, traces)}
    return result, cases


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
                   show_progress: bool = True, law=None, spec=None, confidence: float = 0.95,
                   n_worst: int = 3) -> dict:
    """N closed-loop rollouts of the CTC (``model_params``, ``gains``, ``config``) on plants
    drawn around ``plant_params``.

    law: an ``identified.IdentifiedLaw`` (from the identification's estimate and covariance):
    the plants' link inertia and friction are its draws (instead of the relative widths of
    ``uncertainty``). spec: a ``requirements.Spec``: adds "spec" (P(meeting it) with its
    ``confidence`` interval) and "worst_cases" (the ``n_worst`` rollouts of least margin,
    recorded in full; see ``worst_cases``).

    reference: (theta, omega, alpha) (T, 2) each; default the paper's circle of ``period`` s
    over ``duration`` s at the controller's rate. dtype: e.g. jnp.float32 for accelerators.
    Returns {"settings", "statistics" (percentiles, failure rates), "samples" (numpy (n,)
    arrays per metric), "envelope" (t (T,), percentiles of |error| over the first n_traces
    rollouts, (len(PERCENTILES), T, 2)), "timing"} and, with a spec, "spec" and
    "worst_cases".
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
        law = None if law is None else law.astype(dtype)
    setup = MonteCarloSetup(nominal=plant_params, model=model_params, gains=gains,
                            reference=tuple(reference), config=config,
                            uncertainty=uncertainty, integrator=integrator, substeps=substeps,
                            law=law)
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
    spec_result = cases = None
    if spec is not None:
        spec_result, cases = worst_cases(setup, seed, samples, spec, n_worst, confidence)
    return {
        "settings": {"n": int(n), "seed": int(seed), "ticks": ticks, "rate_hz": config.rate_hz,
                     "duration_s": ticks * config.dt, "gains": ctl.Gains.to_dict(gains),
                     "uncertainty": uncertainty.to_dict(), "devices": len(devices),
                     "device_kind": devices[0].platform, "chunk_size": chunk_size,
                     "path": "fused" if fused_applies(setup) else "rollout",
                     "dtype": str(jnp.asarray(reference[0]).dtype),
                     "controller": config.to_dict(), "drive_substeps": setup.drive_substeps,
                     "inertia_and_friction": ("identified law" if law is not None
                                              else "relative widths")},
        "statistics": statistics(samples),
        "samples": samples,
        "envelope": envelope,
        "timing": {"wall_s": wall, "steps_per_s": n * ticks / wall},
        **({"spec": spec_result, "worst_cases": cases} if spec is not None else {}),
    }
