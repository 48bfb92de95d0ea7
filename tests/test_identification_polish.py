"""identification.polish: Newton on the KKT system of a conic solver's active set.

The projection of an inconsistent standard vector onto the physically consistent set (one
link's pseudo-inertia outside the PSD cone, one friction coefficient negative) is solved by
Clarabel (cvxpy), polished, and checked against SciPy's SLSQP (an independent solver, run to
1e-15) and against the constraints it must sit on exactly.
"""

import cvxpy as cp
import numpy as np
import scipy.optimize

from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification.polish import polish
from fivebar_jax.model.params import FiveBarParams


def _target():
    """A standard vector (22,) of the virtual robot with link 4's Izz below (hx^2 + hy^2) / m
    and a negative viscous friction at joint 2: two constraints active at the projection."""
    t = np.asarray(reg.vector_from_params(FiveBarParams.virtual_robot()), dtype=float).copy()
    m, hx, hy, _ = t[reg.link_slice(4)]
    t[reg.link_slice(4).start + 3] = 0.8 * (hx**2 + hy**2) / m
    t[reg.index("fv2")] = -0.01
    return t


def test_polish_reaches_the_exact_projection():
    t = _target()
    scale = np.ones(reg.N_PARAMS)
    x = cp.Variable(reg.N_PARAMS)
    cons, _ = est.consistency_constraints(x)
    cp.Problem(cp.Minimize(cp.sum_squares(x - t)), cons).solve(solver="CLARABEL")
    x_solver = np.asarray(x.value)

    got, polished = polish(x_solver, lambda z: 2 * (z - t), lambda z: 2 * np.eye(len(z)),
                           scale, min_mass=1e-4)
    assert polished
    # exactly on the two active constraints, everything else as consistent as before
    m, hx, hy, izz = got[reg.link_slice(4)]
    assert abs(izz * m - hx**2 - hy**2) < 1e-15 * izz * m
    assert got[reg.index("fv2")] == 0.0 or abs(got[reg.index("fv2")]) < 1e-15
    assert est.consistency_violations(got, tol=1e-12) == []
    assert np.sum((got - t) ** 2) <= np.sum((x_solver - t) ** 2) + 1e-15

    # SciPy's SLSQP on the same projection, PSD written as izz m - hx^2 - hy^2 >= 0
    def psd(z, k):
        m, hx, hy, izz = z[reg.link_slice(k)]
        return izz * m - hx**2 - hy**2

    constraints = [{"type": "ineq", "fun": psd, "args": (k,)} for k in reg.LINKS]
    constraints += [{"type": "ineq", "fun": lambda z, k=k: z[reg.link_slice(k).start] - 1e-4}
                    for k in reg.LINKS]
    joint = [reg.index(f"{q}{j}") for j in reg.JOINTS for q, _ in reg.JOINT_PARAMS]
    constraints.append({"type": "ineq", "fun": lambda z: z[joint]})
    ref = scipy.optimize.minimize(lambda z: np.sum((z - t) ** 2), t, jac=lambda z: 2 * (z - t),
                                  constraints=constraints, method="SLSQP",
                                  options={"ftol": 1e-15, "maxiter": 500})
    assert ref.success, ref.message
    np.testing.assert_allclose(got, ref.x, rtol=1e-7, atol=1e-9)  # SLSQP: ~1e-11 at zeros
    # the solver alone is further off than the polished point
    assert np.max(np.abs(x_solver - ref.x)) > np.max(np.abs(got - ref.x))


def test_polish_keeps_the_solver_point_when_it_is_not_a_kkt_point():
    # a point just inside the PSD boundary (within the activity tolerance) whose objective
    # pulls it inward: held on the boundary, the multiplier comes out negative
    t = np.asarray(reg.vector_from_params(FiveBarParams.virtual_robot()), dtype=float)
    start = t.copy()
    m, hx, hy, _ = start[reg.link_slice(2)]
    start[reg.link_slice(2).start + 3] = (hx**2 + hy**2) / m * (1 + 1e-7)
    inner = t.copy()
    inner[reg.link_slice(2).start + 3] = start[reg.link_slice(2).start + 3] * 2
    got, polished = polish(start, lambda z: 2 * (z - inner), lambda z: 2 * np.eye(len(z)),
                           np.ones(reg.N_PARAMS), min_mass=1e-4)
    assert not polished
    np.testing.assert_array_equal(got, start)
