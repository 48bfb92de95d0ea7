"""Drive-train terms of the actuated joints: friction, armature, current <-> torque.

All functions take ``ActuatorParams`` and broadcast over (..., 2) = (joint 2, joint 5).

``FRICTION_TERMS`` is the one table of the friction model's parameters: what each one is, and
how the rest of the package treats it (the identification's linear columns, the MuJoCo
model, the link side of a compliant transmission, the params template). A new friction model
is a row here, its term in ``friction_torque``, its field in ``ActuatorParams`` and its range in
``fivebar_jax.spec`` (docs/extending.md).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from fivebar_jax.model.closed_form import array_namespace
from fivebar_jax.model.drive import concretely_zero
from fivebar_jax.model.params import ActuatorParams


@dataclasses.dataclass(frozen=True)
class FrictionTerm:
    """One parameter of ``friction_torque``: the ``ActuatorParams`` field ``name`` ((2,), per
    joint).

    label: the term's name in messages ("Stribeck"); doc: what the value is (the params
    template's note, after its unit); coefficient: True for a torque coefficient (0 switches
    the term off: the link side of a compliant transmission has every one at 0), False for a
    shape parameter (a velocity scale, > 0); column: the prefix of its standard parameter
    when the torque is linear in it (one column per joint of ``identification.regressor``,
    estimated by least squares), None when it is not (taken from the template params);
    in_mujoco: MuJoCo's joint model has it (``damping``, ``frictionloss``); the MJCF writer
    refuses a nonzero coefficient that it lacks.
    """

    name: str
    label: str
    doc: str = ""
    coefficient: bool = True
    column: str | None = None
    in_mujoco: bool = False


FRICTION_TERMS = (
    FrictionTerm("viscous", "viscous", column="fv", in_mujoco=True),
    FrictionTerm("coulomb", "Coulomb", column="fc", in_mujoco=True),
    FrictionTerm("stribeck_static", "Stribeck", "breakaway torque above coulomb"),
    FrictionTerm("stribeck_velocity", "Stribeck velocity", coefficient=False),
    FrictionTerm("coulomb_smoothing", "Coulomb smoothing", "velocity scale of tanh(w / s)",
                 coefficient=False),
)


def smooth_sign(a: ActuatorParams, w):
    """tanh(omega / coulomb_smoothing): a differentiable sign(omega), (..., 2). Multiplied by
    the reciprocal (a constant, or loop-invariant in a rollout), not divided: a division per
    joint and tick costs about ten multiplications on a GPU, in the reverse pass too."""
    return array_namespace(w).tanh(w * (1.0 / a.coulomb_smoothing))


def friction_torque(a: ActuatorParams, w):
    """Joint friction torque [N m] that opposes motion, (..., 2).

    tau_f = viscous * w + (coulomb + stribeck_static * exp(-(w / stribeck_velocity)^2))
            * tanh(w / coulomb_smoothing)
    With stribeck_static = 0 (the default) this is viscous plus smoothed Coulomb friction.
    """
    xp = array_namespace(w)
    breakaway = a.coulomb
    if not concretely_zero(a.stribeck_static):  # the hot loops skip exp when it cannot count
        breakaway = breakaway + a.stribeck_static * xp.exp(-((w / a.stribeck_velocity) ** 2))
    return a.viscous * w + breakaway * smooth_sign(a, w)


def without_friction(a: ActuatorParams, names=None) -> ActuatorParams:
    """``a`` with the friction coefficients ``names`` (default: every coefficient of
    ``FRICTION_TERMS``) at 0; the shape parameters are kept."""
    names = [t.name for t in FRICTION_TERMS if t.coefficient] if names is None else names
    return a.replace(**{n: jnp.zeros_like(jnp.asarray(getattr(a, n))) for n in names})
