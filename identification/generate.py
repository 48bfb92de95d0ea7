"""Realistic test logs: the closed loop running with a mismatched model on a hidden robot.

The hidden robot (``hidden_robot``) is the virtual robot (armature 0.0149 kg m^2, viscous
and Coulomb friction) with heavier distal links and a small payload; the controller runs the
CAD model (``cad_prior``: the paper's links, a datasheet armature, no friction). Each run
follows a rest-to-rest Fourier excitation inside the workspace; the encoder is quantised
(2000 x 66 counts/rev), the motor torque carries white noise (0.005 N m) on top of the
command, and the log records what the robot's controller knows: encoder angles, the
commanded torque, its velocity estimate and the reference. Any plant with the
``plants.base`` interface can be the robot (the MuJoCo plant is the independent one).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model import kinematics as kin
from fivebar_jax.control import trajectories as tr
from fivebar_jax.control.ctc import ControllerConfig, Gains
from fivebar_jax.model.dynamics import inverse_dynamics
from fivebar_jax.io.log_csv import write_log
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass
from fivebar_jax.io.params_json import params_to_dict, save_params
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.plants.drive import encoder_angle
from fivebar_jax.sim.rollout import rollout

TORQUE_NOISE = 0.005  # N m, standard deviation of the motor torque noise
CENTER_XY = (0.0775, 0.33)  # m, middle of the excitation region
TRUTH_FILE = "truth.json"  # the hidden robot's params, next to the logs (for tests only)


def hidden_robot() -> FiveBarParams:
    """The robot the logs come from: the virtual robot with link 3 12 % and link 4 8 %
    heavier (inertia scaled alike, centre of mass 5 mm further out) and a 30 g payload."""
    p = FiveBarParams.virtual_robot()
    scale = jnp.array([1.0, 1.12, 1.08, 1.0])
    return p.replace(mass=p.mass * scale, inertia=p.inertia * scale,
                     com_distance=p.com_distance + jnp.array([0.0, 0.005, 0.005, 0.0]),
                     payload_mass=jnp.array(0.03))


def cad_prior() -> FiveBarParams:
    """What the user knows before identification: the paper's links, the rotor's datasheet
    inertia without the gearbox (33.5 g cm^2 x 66^2), no friction. Also the controller model
    of the generated runs (a mismatched model)."""
    p = FiveBarParams.paper()
    a = p.actuators.replace(armature=jnp.full(2, 33.5e-7 * 66.0**2))
    return p.replace(actuators=a)


def default_gains() -> Gains:
    """Kp = 400, Kv = 40 (critically damped at 20 rad/s), Ki = 1000."""
    return Gains(kp=jnp.full(2, 400.0), kv=jnp.full(2, 40.0), ki=jnp.full(2, 1000.0))


def default_config(rate_hz: float = 1000.0) -> ControllerConfig:
    """Quantised encoder, 50 Hz low-pass on the differenced velocity, no delay."""
    return ControllerConfig(rate_hz=rate_hz, quantize=True, velocity_cutoff_hz=50.0)


@pytree_dataclass
class NoisyActuator:
    """A plant whose applied torque is the command plus a per-tick noise sample.

    inner: any plant; noise (T, 2) [N m]: tick k applies tau + noise[k]. State: (inner, k).
    """

    inner: Any
    noise: Any

    @property
    def params(self):
        return getattr(self.inner, "params", None)

    def init(self, theta0, omega0):
        return (self.inner.init(theta0, omega0), jnp.zeros((), jnp.int32))

    def observe(self, state):
        return self.inner.observe(state[0])

    def encoder_angle(self, state):
        return encoder_angle(self.inner, state[0])

    def step(self, state, tau, dt):
        inner, k = state
        return (self.inner.step(inner, tau + self.noise[k], dt), k + 1)


def random_excitation(template: FiveBarParams, t, rng, n_harmonics: int = 5,
                      base_frequency: float = 0.25, amplitude: float = 0.35,
                      torque_fraction: float = 0.6, margin: float = 0.15, tries: int = 200):
    """A random rest-to-rest Fourier excitation (``trajectories.fourier_excitation``) about
    the middle of the workspace: joint excursions up to ``amplitude`` [rad], both
    singularity measures above ``margin``, and the template's torque within
    ``torque_fraction`` of the limit. Returns (Trajectory, (theta0, a, b))."""
    theta_c = np.asarray(kin.inverse_kinematics(template, jnp.asarray(CENTER_XY)))
    lim = np.asarray(template.actuators.torque_limit)
    for _ in range(tries):
        a, b = tr.rest_to_rest(rng.normal(size=(2, n_harmonics)),
                               rng.normal(size=(2, n_harmonics)))
        probe = tr.fourier_excitation(template, t, jnp.zeros(2), a, b, base_frequency)
        dev = np.asarray(probe.theta)
        scale = amplitude / np.max(np.abs(dev - dev.mean(axis=0)))
        a, b = a * scale, b * scale
        theta0 = theta_c - scale * dev.mean(axis=0)
        traj = tr.fourier_excitation(template, t, jnp.asarray(theta0), a, b, base_frequency)
        s = kin.singularity_measures(template, traj.theta)
        if not (np.all(np.asarray(s.type1) > margin) and np.all(np.asarray(s.type2) > margin)):
            continue
        tau = np.asarray(inverse_dynamics(template, traj.theta, traj.omega, traj.alpha))
        if np.all(np.isfinite(tau)) and np.max(np.abs(tau) / lim) < torque_fraction:
            return traj, (theta0, a, b)
    raise RuntimeError("random_excitation: no feasible trajectory found; lower the amplitude")


def default_plant(params: FiveBarParams | None = None):
    """The analytic plant (RK4, 4 substeps per tick) of ``params`` (default hidden_robot)."""
    return AnalyticPlant(hidden_robot() if params is None else params, "rk4", 4)


@jax.jit
def _closed_loop(plant, model, gains, ref, config):
    return rollout(plant, model, gains, ref, config)


def simulate_log(plant, model: FiveBarParams, gains: Gains, config: ControllerConfig,
                 traj, torque_noise: float, rng):
    """One closed-loop run; returns (write_log columns, trace). The plant must be a pytree
    plant (jit). The trace's tau_applied is what the plant received: the saturated command
    plus the drive's noise (the log has the command only)."""
    ref = traj.reference
    noise = jnp.asarray(rng.normal(0.0, torque_noise, size=np.shape(ref[0])))
    trace, summary = _closed_loop(NoisyActuator(plant, noise), model, gains, ref, config)
    if bool(summary.failed):
        raise RuntimeError("simulate_log: the closed loop failed (diverged or singular)")
    trace = trace.replace(tau_applied=trace.tau_applied + noise)
    th_m, tau = np.asarray(trace.theta_measured), np.asarray(trace.tau_sat)
    cols = {"t": np.asarray(traj.t), "theta2": th_m[:, 0], "theta5": th_m[:, 1],
            "tau2": tau[:, 0], "tau5": tau[:, 1],
            "omega2": np.asarray(trace.omega_estimate[:, 0]),
            "omega5": np.asarray(trace.omega_estimate[:, 1])}
    for k, name in enumerate(("theta", "omega", "alpha")):
        r = np.asarray(ref[k])
        cols[f"{name}2_ref"], cols[f"{name}5_ref"] = r[:, 0], r[:, 1]
    return cols, trace


def generate_logs(out_dir, plant=None, n_runs: int = 4, duration: float = 8.0, seed: int = 0,
                  rate_hz: float = 1000.0, torque_noise: float = TORQUE_NOISE,
                  model: FiveBarParams | None = None, gains: Gains | None = None,
                  config: ControllerConfig | None = None, excitation: dict | None = None,
                  progress=None, traces: list | None = None) -> list:
    """Write ``n_runs`` logs ``run_{k}.csv`` (+ sidecar ``run_{k}.json``) of ``duration`` s
    at ``rate_hz`` into ``out_dir``, and ``truth.json`` (the plant's params, if it has them).

    plant: any pytree plant (default ``default_plant()``: the hidden robot, analytic);
    model/gains/config: the controller (default ``cad_prior()``, ``default_gains()``,
    ``default_config()``); excitation: keyword arguments of ``random_excitation`` (e.g.
    base_frequency, amplitude); traces: a list that, if given, receives each run's
    ``rollout.Trace`` (the true motion and applied torque, for benchmarks). Returns the CSV
    paths.
    """
    plant = default_plant() if plant is None else plant
    model = cad_prior() if model is None else model
    gains = default_gains() if gains is None else gains
    config = default_config(rate_hz) if config is None else config
    rng = np.random.default_rng(seed)
    t = tr.ticks(duration, rate_hz)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    runs = range(n_runs) if progress is None else progress(range(n_runs), desc="generate")
    for k in runs:
        traj, (theta0, a, b) = random_excitation(model, t, rng, **(excitation or {}))
        cols, trace = simulate_log(plant, model, gains, config, traj, torque_noise, rng)
        if traces is not None:
            traces.append(trace)
        meta = {
            "source": "fivebar_jax.identification.generate", "rate_hz": rate_hz,
            "units": "SI", "robot_id": f"hidden-robot/{type(plant).__name__}",
            "gains": gains.to_dict(),
            "controller": config.to_dict(),
            "model_params": params_to_dict(model),
            "excitation": {"theta0": list(map(float, theta0)), "a": a.tolist(),
                           "b": b.tolist(),
                   "base_frequency": (excitation or {}).get("base_frequency", 0.25)},
            "torque_noise_std": torque_noise, "seed": seed, "run": k,
        }
        path = os.path.join(out_dir, f"run_{k}.csv")
        write_log(path, cols, meta, comment=f"generated run {k} (seed {seed})")
        paths.append(path)
    truth = getattr(plant, "params", None)
    if isinstance(truth, FiveBarParams):
        save_params(truth, os.path.join(out_dir, TRUTH_FILE),
                    extra={"what": "hidden robot of the generated logs"})
    return paths


def write_repeated_log(path, rows: int | None, run_csv) -> int:
    """A long log at ``path``: the columns t, theta2, theta5, tau2, tau5 (``%.10g``) of the
    generated log ``run_csv`` repeated until ``rows`` rows (None: the run once), its time
    running on at the 1 kHz tick (what the memory checks of a long ``fivebar identify`` read).
    Returns the rows written."""
    from fivebar_jax.identification.logio import _parse_csv

    names, data, _ = _parse_csv(run_csv)
    columns = data[:, [names.index(c) for c in ("theta2", "theta5", "tau2", "tau5")]]
    rows = len(columns) if rows is None else rows
    with open(path, "w") as f:
        f.write("t,theta2,theta5,tau2,tau5\n")
        for k in range(0, rows, len(columns)):
            m = min(len(columns), rows - k)
            np.savetxt(f, np.column_stack([(k + np.arange(m)) * 1e-3, columns[:m]]),
                       delimiter=",", fmt="%.10g")
    return rows
