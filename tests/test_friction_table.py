"""model.friction.FRICTION_TERMS against friction_torque itself (autodiff): the table names
exactly the parameters the torque depends on, its coefficients switch the torque off, its
identification columns are the ones the torque is linear in, and the MJCF writer refuses
what MuJoCo lacks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.model.friction import FRICTION_TERMS, friction_torque, without_friction
from fivebar_jax.model.params import ActuatorParams, FiveBarParams
from fivebar_jax.sim.plants.mjcf import mjcf_xml
from identification import regressor as reg

# a drive train where every friction term acts: Stribeck on, rates across its velocity scale
ACT = FiveBarParams.virtual_robot().actuators.replace(stribeck_static=np.array([0.02, 0.01]))
RATES = jnp.array([[0.03, -0.2], [-1.0, 0.004], [0.5, -3.0]])
NAMES = {t.name for t in FRICTION_TERMS}


def _sensitivity(name):
    """|d friction_torque / d field| summed over joints and rates."""
    def torque_sum(x):
        return jnp.sum(jnp.abs(friction_torque(ACT.replace(**{name: x}), RATES)))

    return float(jnp.sum(jnp.abs(jax.grad(torque_sum)(jnp.asarray(getattr(ACT, name),
                                                                      float)))))


def test_the_table_names_exactly_the_fields_the_torque_depends_on():
    depends = {f.name for f in dataclasses.fields(ActuatorParams) if _sensitivity(f.name) > 0}
    assert depends == NAMES
    assert len(NAMES) == len(FRICTION_TERMS)  # one row a parameter


def test_without_its_coefficients_the_torque_is_zero_and_shapes_are_kept():
    off = without_friction(ACT)
    np.testing.assert_array_equal(friction_torque(off, RATES), 0.0)
    for t in FRICTION_TERMS:
        if not t.coefficient:  # a velocity scale: kept, and > 0 as the ranges ask
            np.testing.assert_array_equal(getattr(off, t.name), getattr(ACT, t.name))
    assert np.all(np.asarray(friction_torque(ACT, RATES)) * np.asarray(RATES) > 0)


@pytest.mark.parametrize("term", [t for t in FRICTION_TERMS if t.column], ids=lambda t: t.name)
def test_identification_columns_are_terms_the_torque_is_linear_in(term):
    def torque(x):
        return friction_torque(ACT.replace(**{term.name: x}), RATES)

    x = jnp.asarray(getattr(ACT, term.name), float)
    hess = jax.jacfwd(jax.jacfwd(torque))(x)
    np.testing.assert_array_equal(hess, 0.0)
    # and the regressor carries it: one standard parameter per joint
    assert (term.column, term.name) in reg.JOINT_PARAMS
    assert {f"{term.column}2", f"{term.column}5"} <= set(reg.PARAM_NAMES)


def test_regressor_joint_columns_come_from_the_table():
    assert [name for _, name in reg.JOINT_PARAMS] == (
        ["armature"] + [t.name for t in FRICTION_TERMS if t.column])


@pytest.mark.parametrize("term", [t for t in FRICTION_TERMS
                                  if t.coefficient and not t.in_mujoco], ids=lambda t: t.name)
def test_mjcf_refuses_a_coefficient_mujoco_lacks(term):
    p = FiveBarParams.virtual_robot()
    p = p.replace(actuators=p.actuators.replace(**{term.name: np.full(2, 0.01)}))
    with pytest.raises(ValueError, match=f"{term.name} > 0"):
        mjcf_xml(p)
