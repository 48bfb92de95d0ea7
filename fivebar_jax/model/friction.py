"""Drive-train terms of the actuated joints: friction, armature, current <-> torque.

All functions take ``ActuatorParams`` and broadcast over (..., 2) = (joint 2, joint 5).
"""

from __future__ import annotations

import jax
import numpy as np

from fivebar_jax.model.closed_form import array_namespace
from fivebar_jax.model.params import ActuatorParams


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
    if not _known_zero(a.stribeck_static):  # the hot loops skip exp when it cannot count
        breakaway = breakaway + a.stribeck_static * xp.exp(-((w / a.stribeck_velocity) ** 2))
    return a.viscous * w + breakaway * smooth_sign(a, w)


def _known_zero(x) -> bool:
    """True when x is a concrete value (not traced) and every entry is 0."""
    try:
        return not np.any(np.asarray(x))
    except jax.errors.TracerArrayConversionError:
        return False