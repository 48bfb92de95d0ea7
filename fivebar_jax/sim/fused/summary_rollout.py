"""``fused_summary_rollout``: the summary of a batch's closed loop, the whole horizon in one
kernel."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model import drive as drv
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim.fused.kernels import IMPLEMENTATIONS, Program, summary_rows
from fivebar_jax.sim.fused.packing import Packer, as_dtype, gains_per_robot_rank
from fivebar_jax.sim.fused.tick import DriveStructure, Statics
from fivebar_jax.sim.plants.analytic import INTEGRATORS
from fivebar_jax.sim.rollout import Summary


def fused_summary_rollout(plant_params: FiveBarParams, model_params: FiveBarParams,
                          gains: ctl.Gains, reference, config: ctl.ControllerConfig | None = None,
                          theta0=None, omega0=None, integrator: str = "euler",
                          substeps: int = 1, block: int = 128, num_warps: int = 4,
                          singularity_check: bool = True,
                          implementation: str | None = None, drive_substeps: int = 4,
                          backlash_smoothing: float = 0.0, latency: bool | None = None,
                          current_loop: bool | None = None,
                          encoder_offset=None) -> Summary:
    """Summary of the closed loop over the reference's ticks, the whole horizon in one kernel.

    Same result as ``rollout(make_plant(plant_params, integrator, substeps, drive_substeps,
    backlash_smoothing, latency), model_params, gains, reference, config, theta0, omega0,
    record=False, singularity_check=...)[1]``, vmapped over the batch: for the ideal drive
    ``AnalyticPlant(plant_params, integrator, substeps)``, else the plant with the drive's
    latency, current loop and transmission (``plants.drive``). Which of those the plant has is
    fixed at trace time: the transmission and encoder side by the params' static fields,
    latency and current loop by ``latency`` / ``current_loop`` (True / False), or, when None,
    by their values being nonzero. Traced values (params passed into a jit) cannot be looked
    at and count as absent, so that jitting over an ideal robot's params keeps the rigid
    kernel: pass latency=True / current_loop=True for traced params that have them. plant_params, model_params (FiveBarParams), gains (Gains: (2,) or
    scalar entries), theta0, omega0 ((2,), default: on the reference at rest) may carry a leading
    batch axis (B,) on any leaf (e.g. per-robot plant params for Monte Carlo, per-robot gains for
    sweeps); reference = (theta_ref, omega_ref, alpha_ref), each (T, 2), shared by the batch.
    Computed in the reference's dtype (float32 or float64); params are cast to it.
    encoder_offset: None, or (2,) / (B, 2) [rad] added to every encoder reading of the true
    angle before its rounding (a homing error: ``montecarlo.UncertainPlant``'s offset).

    implementation: how the kernel body runs (``IMPLEMENTATIONS``): "pallas", one Triton
    program per block of robots (GPU); "xla", the same body as an XLA loop over the ticks on
    (B,) arrays (any backend; on the CPU XLA vectorises each tick over the batch and splits it
    over the cores); "pallas-interpret", Pallas' interpreter (any backend; slow, for tests).
    Default: "pallas" on a GPU backend, else "xla".
    block: robots per kernel program (a power of two; "pallas*" only); the batch is padded to a
    multiple of it. num_warps: Triton warps per program ("pallas" only).
    drive_substeps, backlash_smoothing: ``DrivePlant``'s substeps and dead-band smoothing [rad]
    (used with a current loop or a compliant transmission; smoothing > 0 uses softplus, which
    the Triton lowering lacks: "xla" only).

    Returns a ``rollout.Summary`` whose fields have a leading (B,) axis when any input is
    batched, else the unbatched shapes of ``rollout``'s summary; sse_encoder, sum_dtau2 and
    max_dtau only for a plant with a drive (None for the ideal one).

    Differentiable in reverse mode in every implementation, with respect to the params, the
    gains and the initial state (not the reference): the forward pass then also stores what the
    reverse pass needs of each tick (K values per robot and tick, T * K * B * itemsize bytes;
    K = 19 by default, 2 more with the velocity filter, 2 more with the one-tick delay, 2 fewer
    without saturation, 4 fewer without quantisation; e.g. 389 MB for 5 s of 1,024 robots in
    float32) and a second kernel runs the ticks backwards, recomputing each from its record
    and differentiating it with ``jax.vjp`` on the robots' rows. The summary's maxima and
    minima have the subgradients ``jnp.maximum``/``minimum`` give; counts and ``failed`` have
    none. Forward-only calls store nothing. Forward mode (``jax.jvp``, ``jacfwd``) is not
    available (a custom VJP has no JVP rule): use ``rollout.rollout`` for it.
    """
    config = ctl.ControllerConfig() if config is None else config
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"substeps must be an int >= 1, got {substeps}")
    if implementation is None:
        implementation = "pallas" if jax.default_backend() == "gpu" else "xla"
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, "
                         f"got {implementation!r}")
    if not (isinstance(block, int) and block >= 1 and block & (block - 1) == 0):
        raise ValueError(f"block must be a power of two, got {block}")
    th_ref, w_ref, a_ref = (jnp.asarray(x) for x in reference)
    dtype = th_ref.dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"reference must be floating point, got {dtype}")
    if th_ref.ndim != 2 or th_ref.shape[1] != 2 or th_ref.shape[0] < 1:
        raise ValueError(f"reference arrays must be (T, 2) with T >= 1, got {th_ref.shape}")
    for x in (w_ref, a_ref):
        if x.shape != th_ref.shape:
            raise ValueError(f"reference arrays differ in shape: {th_ref.shape} vs {x.shape}")
    ticks = th_ref.shape[0]
    theta0 = th_ref[0] if theta0 is None else theta0
    omega0 = np.zeros(2, dtype) if omega0 is None else omega0
    model_actuators = jax.tree_util.tree_map(lambda x: as_dtype(x, dtype),
                                             model_params.actuators)

    drive = _drive_structure(plant_params.drive, latency, current_loop, drive_substeps,
                             backlash_smoothing)
    one_robot = FiveBarParams.paper()
    packer = Packer(dtype)
    slots = {
        "plant": packer.tree(plant_params, one_robot, "plant_params"),
        "model": packer.tree(model_params, one_robot, "model_params"),
        "gains": packer.tree(gains_per_robot_rank(gains, dtype),
                             ctl.Gains.paper_simulation(), "gains"),
        "resolution": packer.leaf(model_actuators.encoder_resolution, 1,
                                  "model_params.actuators.encoder_counts"),
        "theta0": packer.leaf(theta0, 1, "theta0"),
        "omega0": packer.leaf(omega0, 1, "omega0"),
    }
    if encoder_offset is not None:
        slots["encoder_offset"] = packer.leaf(encoder_offset, 1, "encoder_offset")
    batch = packer.batch
    n = 1 if batch is None else batch
    xla = implementation == "xla"
    n_pad = n if xla else -(-n // block) * block
    program = Program(
        Statics(slots, config, integrator, substeps, singularity_check,
                block=n_pad if xla else block, ticks=ticks, dtype=dtype, drive=drive),
        implementation, n=n, n_pad=n_pad, n_shared=len(packer.shared),
        n_rows=len(packer.rows), num_warps=num_warps)
    ref6 = jnp.concatenate([th_ref, w_ref, a_ref], axis=1).astype(dtype)
    out = summary_rows(program, packer.shared, packer.rows, ref6)
    row = dict(zip(program.s.rows, out))

    def pair(a, b):
        return jnp.stack([row[a], row[b]], axis=-1)

    summary = Summary(
        sse=pair("sse2", "sse5"), max_error=pair("max_error2", "max_error5"),
        sum_tau2=pair("sum_tau2_2", "sum_tau2_5"), max_tau=pair("max_tau2", "max_tau5"),
        saturated_ticks=pair("saturated2", "saturated5"), min_type1=row["min_type1"],
        min_type2=row["min_type2"], failed=row["failed"] > 0.5,
        ticks=jnp.full((n,), ticks, dtype))
    if drive is not None:
        summary = summary.replace(
            sse_encoder=(pair("sse_encoder2", "sse_encoder5") if program.s.encoder_rows
                         else summary.sse),
            sum_dtau2=pair("sum_dtau2_2", "sum_dtau2_5"), max_dtau=pair("max_dtau2", "max_dtau5"))
    if batch is None:
        summary = jax.tree_util.tree_map(lambda x: x[0], summary)
    return summary

def _drive_structure(d: drv.DriveParams, latency, current_loop, substeps, smoothing):
    """The ``DriveStructure`` of the plant's drive, None for the ideal one."""
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"drive_substeps must be an int >= 1, got {substeps}")
    if not smoothing >= 0:
        raise ValueError(f"backlash_smoothing must be >= 0, got {smoothing}")
    latency = drv.concretely_nonzero(d.latency) if latency is None else bool(latency)
    if current_loop is None:
        current_loop = drv.concretely_nonzero(d.current_time_constant)
    if not (d.compliant or latency or current_loop):
        return None
    return DriveStructure(compliant=d.compliant, encoder_on_motor=d.encoder_on_motor,
                          latency=latency, current_loop=bool(current_loop), substeps=substeps,
                          backlash_smoothing=float(smoothing))
