"""Which derivatives through the MJX plant are right, measured against central finite
differences, and the refusal of the ones JAX cannot form.

f(x): the actuated state (theta, omega) after 20 control ticks of 1 ms from theta0 + x[:2] at
rest under constant motor torques x[2:]; differentiated w.r.t. x (4,).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.control import ctc as ctl
from fivebar_jax.model import kinematics as kin
from fivebar_jax.control import trajectories as tr
from fivebar_jax.sim.plants.mjx import MJXPlant, ReverseModeError
from fivebar_jax.sim.rollout import rollout

TICKS, DT = 20, 1e-3
SETTINGS = dict(integrator="Euler", timestep=5e-4)  # small graphs: fast compiles
X0 = jnp.array([0.0, 0.0, 0.15, -0.1])


def robot(coulomb: bool):
    p = fb.FiveBarParams.virtual_robot()
    return p if coulomb else p.replace(actuators=p.actuators.replace(coulomb=jnp.zeros(2)))


def final_state(plant):
    th0 = kin.inverse_kinematics(plant.params, jnp.array([0.0775, 0.33]))

    def f(x):
        s = plant.init(th0 + x[:2], jnp.zeros(2))
        s = jax.lax.scan(lambda s, _: (plant.step(s, x[2:], DT), None), s, None,
                         length=TICKS)[0]
        theta, omega = plant.observe(s)
        return jnp.concatenate([theta, omega])

    return f


def rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


def check_against_central_differences(f, mode, h=1e-6):
    """Jacobian of f at X0 by ``mode`` ("jvp": columns, "vjp": rows) and by central
    differences of the same compiled function's primal output (one compile per test)."""
    if mode == "jvp":
        g = jax.jit(lambda x, v: jax.jvp(f, (x,), (v,)))
    else:
        g = jax.jit(lambda x, v: (lambda y, pull: (y, pull(v)[0]))(*jax.vjp(f, x)))
    n_in, n_out = X0.size, 4
    basis_in, basis_out = np.eye(n_in), np.eye(n_out)
    fd = np.stack([(np.asarray(g(X0 + h * e, basis_out[0] if mode == "vjp" else e)[0])
                    - np.asarray(g(X0 - h * e, basis_out[0] if mode == "vjp" else e)[0]))
                   / (2 * h) for e in basis_in], axis=-1)
    if mode == "jvp":
        jac = np.stack([np.asarray(g(X0, e)[1]) for e in basis_in], axis=-1)
    else:
        jac = np.stack([np.asarray(g(X0, e)[1]) for e in basis_out], axis=0)
    return jac, fd


@pytest.mark.slow
def test_forward_mode_matches_finite_differences():
    """Default plant (20 solver iterations in a while_loop), with Coulomb friction."""
    plant = MJXPlant.create(robot(coulomb=True), **SETTINGS)
    jac, fd = check_against_central_differences(final_state(plant), "jvp")
    err = rel_err(jac, fd)
    print(f"\nforward mode (jvp), iterations=20, Coulomb: relative error vs central FD {err:.2e}")
    assert err < 1e-5
    # the Jacobian is not trivially small: the torques move the rates within 20 ms
    assert np.abs(fd[2:, 2:]).max() > 0.5


@pytest.mark.slow
def test_reverse_mode_with_one_solver_iteration_matches_finite_differences():
    """gradients='reverse' plant (iterations=1), with Coulomb friction."""
    plant = MJXPlant.create(robot(coulomb=True), gradients="reverse", iterations=1, **SETTINGS)
    jac, fd = check_against_central_differences(final_state(plant), "vjp")
    err = rel_err(jac, fd)
    print(f"\nreverse mode (vjp), iterations=1, Coulomb: relative error vs central FD {err:.2e}")
    assert err < 1e-5


def test_reverse_mode_is_refused_with_a_clear_message():
    plant = MJXPlant.create(robot(False), **SETTINGS)
    f = final_state(plant)
    with pytest.raises(ReverseModeError, match="jax.jvp, jax.jacfwd"):
        jax.grad(lambda x: f(x)[0])(X0)
    # ... also through the closed-loop rollout (the step inside lax.scan, rematerialised)
    p = plant.params
    traj = tr.circle(p, tr.ticks(0.005), period=8.0, ramp=0.0)

    def loss(kp):
        gains = ctl.Gains(kp=kp, kv=jnp.full(2, 10.0), ki=jnp.zeros(2))
        trace, _ = rollout(plant, p, gains, traj.reference, remat=True)
        return jnp.sum(trace.theta)

    with pytest.raises(ReverseModeError, match="gradients='reverse'"):
        jax.jit(jax.grad(loss))(jnp.full(2, 20.0))
    # a reverse-mode plant needs the unrolled solver
    with pytest.raises(ReverseModeError, match="iterations=1"):
        MJXPlant.create(p, gradients="reverse", iterations=5)
    with pytest.raises(ValueError, match="gradients"):
        MJXPlant.create(p, gradients="backward")
