"""fivebar-jax: differentiable model, computed-torque control and tuning of the five-bar robot.

The names below are imported on first use (PEP 562), so ``import fivebar_jax`` (and with it
``fivebar --help``) does not start JAX.
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "fivebar_jax.model.params": ("ActuatorParams", "FiveBarParams", "ParamsError",
                                 "validate_params"),
    "fivebar_jax.io.params_json": ("load_params", "save_params"),
    "fivebar_jax.model.kinematics": ("KinematicsError", "check_configuration",
                                     "check_reachable", "forward_kinematics",
                                     "inverse_acceleration_kinematics", "inverse_jacobian",
                                     "inverse_kinematics", "jacobian", "passive_angles",
                                     "passive_rates", "singularity_measures"),
    "fivebar_jax.model.dynamics": ("dynamics_terms", "forward_dynamics", "inverse_dynamics"),
    "fivebar_jax.model.friction": ("friction_torque",),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [name for names in _EXPORTS.values() for name in names]


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
