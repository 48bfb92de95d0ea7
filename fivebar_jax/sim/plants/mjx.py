"""The MJX plant: MuJoCo's constrained dynamics of the MJCF five-bar, in JAX (jit, vmap).

    plant = MJXPlant.create(params)                 # SimSettings() defaults: RK4, 0.1 ms steps
    trace, summary = rollout(plant, model, gains, reference, config)

The state is an ``mjx.Data``; a control tick of dt runs dt / timestep MuJoCo steps under the
constant motor torque (zero-order hold). ``init`` assembles the loop exactly: the passive
angles and rates come from the loop-closure kinematics. The plant computes in float64 when
``jax_enable_x64`` is on (``mjx.put_model`` keeps the model's float64 arrays) and in float32
otherwise.

MJX (3.17) differs from MuJoCo C in one term: its loop-constraint reference acceleration
leaves out dJ/dt qvel, so its instantaneous forward dynamics at a freshly assembled moving
state are off by O(omega^2) (0.4 % median at omega ~ 2 rad/s). The stiff constraint spring of
``SimSettings`` (timeconst 2 timesteps) supplies the missing term within a fraction of a
millisecond, with the loop opening by ~1e-10 m; in closed loop MJX then tracks the analytic
plant to ~1e-6 rad over 10 s (experiments/MJX_SETTINGS.md).

Gradients (measured in tests/test_mujoco_gradients.py and experiments/MJX_SETTINGS.md):

* forward mode (``jax.jvp``, ``jax.jacfwd``) matches central finite differences for any
  solver setting;
* reverse mode (``jax.grad``, ``jax.vjp``) works only when MJX's constraint solver is unrolled,
  ``SimSettings(iterations=1)`` (one Newton step instead of a ``while_loop``); it then matches
  finite differences. One Newton step solves the loop constraint exactly (a quadratic
  problem); with Coulomb friction (frictionloss rows) it is warm-started from the previous
  step's solution and stays within a few 1e-6 rad of the converged solve over seconds.

``MJXPlant.create(params, gradients="reverse", iterations=1)`` builds a plant for reverse mode
(and forward mode); it refuses iterations != 1. The default ``gradients="forward"`` plant
raises ``ReverseModeError`` (with the fix in its message) as soon as JAX starts a
reverse-mode derivative through ``step``, instead of failing deep in JAX or returning numbers.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir
from jax.interpreters import partial_eval as pe

from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.struct import pytree_dataclass, static_field
from fivebar_jax.sim.plants import mjcf

GRADIENT_MODES = ("forward", "reverse")


class ReverseModeError(ValueError):
    """Reverse-mode differentiation through an MJX plant that does not support it."""


REVERSE_MODE_MESSAGE = (
    "reverse-mode differentiation (jax.grad, jax.vjp, jax.linearize) through this MJX plant is "
    "refused: its constraint solver runs up to SimSettings.iterations Newton steps in a "
    "while_loop, which JAX cannot reverse-differentiate. Use forward mode (jax.jvp, "
    "jax.jacfwd), or build the plant with MJXPlant.create(params, gradients='reverse', "
    "iterations=1) (see experiments/MJX_SETTINGS.md)")


def _refuse(*args, **kwargs):
    raise ReverseModeError(REVERSE_MODE_MESSAGE)


# An identity primitive that lets forward mode through and refuses reverse mode: JAX forms a
# reverse derivative by partially evaluating the JVP (to split off its linear part) and then
# transposing it; this primitive raises ReverseModeError at either stage, before JAX reaches
# the solver's while_loop (whose own error would name lax internals the user cannot change).
_forward_mode_only_p = Primitive("fivebar_mjx_forward_mode_only")
_forward_mode_only_p.def_impl(lambda x: x)
_forward_mode_only_p.def_abstract_eval(lambda x: x)
mlir.register_lowering(_forward_mode_only_p, lambda ctx, x: [x])
batching.primitive_batchers[_forward_mode_only_p] = (
    lambda args, dims: (_forward_mode_only_p.bind(*args), dims[0]))
ad.primitive_jvps[_forward_mode_only_p] = lambda primals, tangents: (
    _forward_mode_only_p.bind(primals[0]),
    tangents[0] if type(tangents[0]) is ad.Zero else _forward_mode_only_p.bind(tangents[0]))
ad.primitive_transposes[_forward_mode_only_p] = _refuse
# partial evaluation (how linearize splits the JVP; scan and remat use the "custom" table).
# Should a JAX version drop a table, the transpose rule (or JAX's own while_loop error) is left.
for _rules in (getattr(pe, "custom_partial_eval_rules", None),
               getattr(pe, "partial_eval_jaxpr_custom_rules", None)):
    if _rules is not None:
        _rules[_forward_mode_only_p] = _refuse


def forward_mode_only(tree):
    """Identity on every floating-point leaf of ``tree``; reverse-mode differentiation
    through it raises ReverseModeError."""
    def guard(x):
        if isinstance(x, jax.Array | np.ndarray) and jnp.issubdtype(x.dtype, jnp.inexact):
            return _forward_mode_only_p.bind(x)
        return x

    return jax.tree_util.tree_map(guard, tree)


@pytree_dataclass
class MJXPlant:
    """MuJoCo (MJX) five-bar plant; build it with ``MJXPlant.create``.

    params: the FiveBarParams the model was generated from (assembly of the initial state and
    the rollout's singularity checks); model: ``mjx.Model``; data0: ``mjx.Data`` template;
    settings: the ``SimSettings`` used; gradients: "forward" or "reverse" (see module doc).
    """

    params: FiveBarParams
    model: Any
    data0: Any
    settings: mjcf.SimSettings = static_field(mjcf.SimSettings())
    gradients: str = static_field("forward")

    @staticmethod
    def create(params: FiveBarParams, settings: mjcf.SimSettings | None = None,
               gradients: str = "forward", **overrides) -> "MJXPlant":
        """Generate the MJCF from ``params`` (``mjcf.mj_model``) and put it on the device.

        gradients: "forward" (reverse mode refused) or "reverse" (both modes; needs
        settings.iterations == 1). Keyword overrides replace SimSettings fields.
        """
        from mujoco import mjx

        settings = (settings or mjcf.SimSettings()).replace(**overrides)
        if gradients not in GRADIENT_MODES:
            raise ValueError(f"MJXPlant gradients must be one of {GRADIENT_MODES}, "
                             f"got {gradients!r}")
        if gradients == "reverse":
            if settings.iterations != 1:
                raise ReverseModeError(
                    "MJXPlant(gradients='reverse') needs SimSettings(iterations=1): with more "
                    f"solver iterations (here {settings.iterations}) MJX solves in a "
                    "while_loop, which JAX cannot reverse-differentiate")
        mj = mjcf.mj_model(params, settings)
        model = mjx.put_model(mj, impl="jax")
        data0 = mjx.make_data(model, impl="jax")
        return MJXPlant(params=params, model=model, data0=data0, settings=settings,
                        gradients=gradients)

    @property
    def timestep(self) -> float:
        return self.settings.timestep

    def init(self, theta0, omega0) -> Any:
        """mjx.Data of the assembled loop at actuated angles/rates (2,) each, at rest torque."""
        qpos, qvel = mjcf.assembled_qpos_qvel(self.params, theta0, omega0)
        dtype = self.data0.qpos.dtype
        return self.data0.replace(qpos=qpos.astype(dtype), qvel=qvel.astype(dtype),
                                  ctrl=jnp.zeros_like(self.data0.ctrl))

    def observe(self, state):
        """True actuated angles and rates (theta2, theta5), (omega2, omega5)."""
        return mjcf.actuated_from_qpos(state.qpos), mjcf.actuated_from_qpos(state.qvel)

    def step(self, state, tau, dt):
        """Advance one control tick of dt seconds under the motor torques tau (2,) [N m]."""
        from mujoco import mjx

        n = mjcf.substeps(dt, self.timestep)
        d = state.replace(ctrl=jnp.asarray(tau, state.ctrl.dtype))
        model = self.model
        if self.gradients == "forward":
            model, d = forward_mode_only((model, d))

        def body(d, _):
            return mjx.step(model, d), None

        return jax.lax.scan(body, d, None, length=n)[0]
