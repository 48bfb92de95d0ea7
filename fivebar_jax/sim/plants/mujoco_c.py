"""The MuJoCo C plant: the MJCF five-bar stepped by MuJoCo's C engine on the CPU, through
``mujoco.rollout`` (a thread pool over a batch of states).

``mujoco.rollout`` runs open-loop control sequences, while the CTC controller needs the
state at every tick. So the plant steps one control tick at a time: ``step`` hands the whole
batch of states and the tick's torques to ``mujoco.rollout`` with ``nstep = dt / timestep``
(the torque held over the tick, as on the robot), from a ``jax.pure_callback``. Under ``vmap``
the callback receives the whole batch at once, so one multi-threaded ``mujoco.rollout`` call
serves every trajectory of the batch per tick. The plant therefore implements the plant
interface and ``fivebar_jax.sim.rollout.rollout`` drives it unchanged, with the same controller
code as the analytic and MJX plants (``rollout_mujoco_c`` adds the batch loop and jit).

State: MuJoCo's ``mjSTATE_FULLPHYSICS`` vector (time, qpos, qvel, ...), float64; the plant
needs ``jax_enable_x64`` (a float32 round trip of the state every tick would lose MuJoCo's
precision). Not differentiable (a host callback).
"""

from __future__ import annotations

import os
import threading
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass, static_field
from fivebar_jax.sim.plants import mjcf


class _Engine:
    """Host side of a MuJoCoCPlant: the compiled model, one MjData per thread and a
    persistent ``mujoco.rollout.Rollout`` thread pool. Hashed by identity (a static field)."""

    def __init__(self, model, nthread: int):
        import mujoco
        import mujoco.rollout

        self.model = model
        self.nthread = nthread
        self.datas = [mujoco.MjData(model) for _ in range(max(nthread, 1))]
        self.pool = mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        self.nstate = mujoco.mj_stateSize(model, self.spec)
        self.lock = threading.Lock()  # one rollout at a time on these MjData
        # offsets of qpos/qvel in the state vector: [time, qpos, qvel, act, ...]
        self.qpos_slice = slice(1, 1 + model.nq)
        self.qvel_slice = slice(1 + model.nq, 1 + model.nq + model.nv)
        probe = mujoco.MjData(model)
        probe.qpos[:], probe.qvel[:] = np.arange(1, model.nq + 1), -np.arange(1, model.nv + 1)
        state = np.zeros(self.nstate)
        mujoco.mj_getState(model, probe, state, self.spec)
        if not (np.array_equal(state[self.qpos_slice], probe.qpos)
                and np.array_equal(state[self.qvel_slice], probe.qvel)):
            raise AssertionError("unexpected mjSTATE_FULLPHYSICS layout")
        self.template = np.zeros(self.nstate)
        mujoco.mj_getState(model, self.datas[0], self.template, self.spec)

    def advance(self, state, tau, nstep: int):
        """state (..., nstate), tau (..., 2) -> state after nstep MuJoCo steps under tau."""
        lead = np.broadcast_shapes(state.shape[:-1], tau.shape[:-1])
        s0 = np.ascontiguousarray(np.broadcast_to(state, lead + state.shape[-1:]),
                                  dtype=np.float64).reshape(-1, self.nstate)
        u = np.ascontiguousarray(np.broadcast_to(tau, lead + tau.shape[-1:]),
                                 dtype=np.float64).reshape(-1, 1, self.model.nu)
        with self.lock:
            out, _ = self.pool.rollout(self.model, self.datas, s0, u, nstep=nstep)
        return out[:, -1].reshape(lead + (self.nstate,))


@pytree_dataclass
class MuJoCoCPlant:
    """MuJoCo C five-bar plant; build it with ``MuJoCoCPlant.create``.

    params: the FiveBarParams of the model (initial assembly and singularity checks);
    settings: the SimSettings; engine: the host-side model and thread pool.
    """

    params: FiveBarParams
    settings: mjcf.SimSettings = static_field(mjcf.SimSettings())
    engine: Any = static_field(None)

    @staticmethod
    def create(params: FiveBarParams, settings: mjcf.SimSettings | None = None,
               nthread: int | None = None, **overrides) -> "MuJoCoCPlant":
        """Compile the MJCF of ``params`` for MuJoCo's C engine.

        nthread: threads of the rollout pool (default: the CPU count; 1 runs in the caller).
        Keyword overrides replace SimSettings fields.
        """
        if not jax.config.jax_enable_x64:
            raise ValueError("MuJoCoCPlant needs float64: enable it with "
                             "jax.config.update('jax_enable_x64', True)")
        settings = (settings or mjcf.SimSettings()).replace(**overrides)
        nthread = (os.cpu_count() or 1) if nthread is None else int(nthread)
        if nthread < 1:
            raise ValueError(f"MuJoCoCPlant nthread must be >= 1, got {nthread}")
        engine = _Engine(mjcf.mj_model(params, settings), nthread)
        return MuJoCoCPlant(params=params, settings=settings, engine=engine)

    @property
    def model(self):
        """The compiled ``mujoco.MjModel``."""
        return self.engine.model

    def init(self, theta0, omega0):
        """FULLPHYSICS state (nstate,) of the assembled loop at actuated angles/rates (2,)."""
        qpos, qvel = mjcf.drive_qpos_qvel(self.params, theta0, omega0)
        template = jnp.asarray(self.engine.template)
        return (template.at[self.engine.qpos_slice].set(qpos)
                .at[self.engine.qvel_slice].set(qvel))

    def observe(self, state):
        qpos = state[..., self.engine.qpos_slice]
        qvel = state[..., self.engine.qvel_slice]
        return mjcf.actuated_from_qpos(qpos), mjcf.actuated_from_qpos(qvel)

    def encoder_angle(self, state):
        """The rotors' angles (compliant transmission, encoder on the motor), else the links'."""
        qpos = state[..., self.engine.qpos_slice]
        if self.params.drive.encoder_on_motor:
            return qpos[..., jnp.asarray(mjcf.ROTOR_DOFS)]
        return mjcf.actuated_from_qpos(qpos)

    def step(self, state, tau, dt):
        """One control tick of dt seconds under the motor torques tau (2,) [N m]."""
        n = mjcf.substeps(dt, self.settings.timestep)
        engine = self.engine

        def host(s, u):
            return engine.advance(np.asarray(s), np.asarray(u), n)

        return jax.pure_callback(host, jax.ShapeDtypeStruct(state.shape, jnp.float64),
                                 state, jnp.asarray(tau, jnp.float64),
                                 vmap_method="broadcast_all")


def rollout_mujoco_c(plant: MuJoCoCPlant, model: FiveBarParams, gains, reference, config=None,
                     theta0=None, omega0=None, record: bool = True):
    """``fivebar_jax.sim.rollout.rollout`` on the MuJoCo C plant, batched over initial states.

    theta0, omega0: (2,) or (B, 2) [rad, rad/s] (default: on the reference, at rest). With a
    batch, every tick steps all B states in one multi-threaded ``mujoco.rollout`` call, and
    trace/summary fields get a leading B axis. Returns (Trace | None, Summary) as ``rollout``.
    """
    from fivebar_jax.sim.rollout import rollout

    th_ref = jnp.asarray(reference[0])
    theta0 = th_ref[0] if theta0 is None else jnp.asarray(theta0, jnp.float64)
    omega0 = jnp.zeros_like(theta0) if omega0 is None else jnp.asarray(omega0) + 0 * theta0

    def run(th0, w0):
        return rollout(plant, model, gains, reference, config, th0, w0, record)

    if theta0.ndim == 1:
        return jax.jit(run)(theta0, omega0)
    return jax.jit(jax.vmap(run))(theta0, omega0)
