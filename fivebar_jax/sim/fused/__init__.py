"""Fused summary-only closed-loop rollout: the whole horizon of a batch in one kernel body.

``rollout.rollout`` with ``record=False`` is a ``lax.scan`` over ticks of (2,) vectors vmapped
over the batch; XLA then splits each tick into tens of kernels that stack and slice (B, 2)
arrays. Here the tick is written on per-joint components: every per-robot quantity is a (B,)
array, so a tick is element-wise arithmetic on contiguous rows. The same body runs two ways
(``IMPLEMENTATIONS``): as one Pallas program (Triton backend on GPU) per block of robots, which
keeps the plant state, the controller state and the summary accumulators of each robot in
registers and runs all T ticks in one loop (``scf.for``); or as a plain XLA loop over the ticks
(any backend; the CPU path). The tick is the same as ``rollout`` with ``make_plant``'s plant
(the rigid ``AnalyticPlant`` for the ideal drive, else latency, current loop and compliant
transmission of ``plants.drive``) and ``control.controller_step``: the dynamics are
``closed_form.dynamics_terms`` (of ``closed_form.lumped_dynamics``, computed once per kernel) /
``solve2`` and ``friction.friction_torque`` evaluated on per-joint components,
the controller's steps 2-4 are ``control.estimate_and_integrate`` and
``control.commanded_acceleration``, the integrators are ``plants.analytic``'s. Only the rounding
of the encoder is written here (Triton has no round-to-nearest-even; ``round_half_even`` is
bit-identical to ``jnp.round``).

Reverse mode has its own rule (``kernels.summary_rows``): the forward kernel also stores what the
reverse pass needs of each tick (``record.record_rows``: the carry the tick returns, the branches of the
running extrema and the sin and cos of its configurations), and a second kernel of the same
form runs the ticks backwards, recomputing each tick from its record and differentiating it
with ``jax.vjp`` on the (BLOCK,) rows, so the gradient runs as fused as the rollout (Pallas on
the GPU too) and needs no reductions inside the loop. Only the summary rows the loss uses are
differentiated (and only what computes them).

Inside the kernel every per-robot quantity is a (BLOCK,) array and every quantity shared by the
batch a scalar, so the kernel uses only element-wise primitives, scalar and contiguous row
loads, row stores and one loop (``TRITON_PRIMITIVES`` lists them; the tests check that the
kernel lowers to Triton IR). Shared values that are concrete at trace time (e.g. params closed
over by a jitted function) are compiled into the kernel as constants, so new values mean a new
compile; pass them as jit arguments (loaded at run time) or batched to avoid that.

The package, one job per module: ``packing`` (inputs to per-robot rows, shared scalars and
kernel constants), ``tick`` (the closed loop on per-joint components), ``record`` (what the
forward pass stores per tick for the reverse pass), ``kernels`` (the forward and reverse kernel
bodies, how they run, the custom VJP), ``summary_rollout`` (the public entry point).
"""

from fivebar_jax.sim.fused.kernels import IMPLEMENTATIONS
from fivebar_jax.sim.fused.summary_rollout import fused_summary_rollout
from fivebar_jax.sim.fused.tick import (
           TRITON_PRIMITIVES,
           encoder_reading,
           round_half_even,
)

__all__ = ["IMPLEMENTATIONS", "TRITON_PRIMITIVES", "encoder_reading", "fused_summary_rollout",
           "round_half_even"]
