"""The resonance test (``drive.resonance_excitation`` + ``drive.resonance_from_response``) on
MuJoCo's compliant-drive robot (rotor bodies coupled to the links by tendons of 3000 N m/rad,
the encoder on the motor), held by the position loop while the chirp runs on joint 2: the
first transmission resonance it finds is the undamped linear model's, an eigenvalue problem
built from the link-side mass matrix of ``inverse_dynamics`` and the rotors' inertia."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from fivebar_jax import inverse_dynamics
from fivebar_jax.identification import drive as drv
from fivebar_jax.identification import generate as gen
from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.drive import DriveParams

STIFFNESS = 3000.0  # N m/rad at the joint


def _robot():
    return gen.hidden_robot().replace(drive=DriveParams(
        latency=np.asarray(0.0), current_time_constant=np.zeros(2),
        stiffness=np.full(2, STIFFNESS), damping=np.full(2, 0.4), backlash=np.zeros(2),
        transmission="compliant"))


def _transmission_modes_hz(truth, theta):
    """Undamped modes of links (closed chain, no armature) + rotors coupled by the gear."""
    rigid = truth.replace(gravity=jnp.zeros(2), actuators=truth.actuators.replace(
        armature=jnp.zeros(2), viscous=jnp.zeros(2), coulomb=jnp.zeros(2)))
    z = jnp.zeros(2)
    m_link = np.stack([np.asarray(inverse_dynamics(rigid, theta, z, jnp.eye(2)[j]))
                       for j in range(2)], axis=1)
    m = scipy.linalg.block_diag(m_link, np.diag(np.asarray(truth.actuators.armature)))
    k = STIFFNESS * np.block([[np.eye(2), -np.eye(2)], [-np.eye(2), np.eye(2)]])
    w2 = scipy.linalg.eigh(k, m, eigvals_only=True)
    return np.sqrt(np.clip(w2, 0.0, None))[2:] / (2.0 * np.pi), m_link


@pytest.mark.slow
def test_resonance_of_the_mujoco_compliant_drive():
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

    truth, model = _robot(), gen.cad_prior()
    t, chirp = drv.resonance_excitation(duration_s=8.0, amplitude_nm=0.5, joint=0)
    theta0 = kin.inverse_kinematics(model, jnp.asarray(gen.CENTER_XY))
    hold = (jnp.tile(theta0, (len(t), 1)), jnp.zeros((len(t), 2)), jnp.zeros((len(t), 2)))
    plant = gen.NoisyActuator(MuJoCoCPlant.create(truth, nthread=1), jnp.asarray(chirp))
    trace, summary = gen._closed_loop(plant, model, gen.default_gains(), hold,
                                      gen.default_config())
    assert not bool(summary.failed)
    found = drv.resonance_from_response(chirp[:, 0], np.asarray(trace.theta_measured)[:, 0],
                                        1000.0)
    modes, m_link = _transmission_modes_hz(truth, theta0)
    assert found["coherence"] > 0.9, found
    assert np.min(np.abs(modes / found["frequency_hz"] - 1)) < 0.05, (found, modes)
    # the two-inertia formula of joint 2 alone is as close
    j_m = float(truth.actuators.armature[0])
    two_inertia = np.sqrt(STIFFNESS * (1 / j_m + 1 / m_link[0, 0])) / (2 * np.pi)
    assert found["frequency_hz"] == pytest.approx(two_inertia, rel=0.05)
    # an encoder that sees no response: no resonance is reported
    with pytest.raises(ValueError, match="no coherent frequency bin"):
        drv.resonance_from_response(chirp[:, 0], np.zeros(len(t)), 1000.0)
