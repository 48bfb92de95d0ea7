"""fivebar-jax: differentiable model, computed-torque control and tuning of the five-bar robot."""

from fivebar_jax.model.params import ActuatorParams, FiveBarParams, ParamsError, validate_params
from fivebar_jax.io.params_json import load_params, save_params
from fivebar_jax.model.kinematics import (
    KinematicsError,
    check_configuration,
    check_reachable,
    forward_kinematics,
    inverse_acceleration_kinematics,
    inverse_jacobian,
    inverse_kinematics,
    jacobian,
    passive_angles,
    passive_rates,
    singularity_measures,
)
from fivebar_jax.model.dynamics import dynamics_terms, forward_dynamics, inverse_dynamics
from fivebar_jax.model.friction import friction_torque

__version__ = "0.1.0"

__all__ = [
    "ActuatorParams", "FiveBarParams", "ParamsError", "load_params", "save_params",
    "validate_params", "KinematicsError", "check_configuration", "check_reachable",
    "forward_kinematics", "inverse_acceleration_kinematics", "inverse_jacobian",
    "inverse_kinematics", "jacobian", "passive_angles", "passive_rates", "singularity_measures",
    "dynamics_terms", "forward_dynamics", "inverse_dynamics", "friction_torque",
]
