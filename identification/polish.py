"""Polishing a conic solver's answer: Newton steps on the KKT system of the active set.

The physically consistent fits (``estimators.consistent_fit``, ``standard.closest_standard``)
are convex problems over the standard vector ``pi`` (22,) that an interior-point solver
(Clarabel) answers to its tolerance, ~1e-6 relative in the poorly conditioned directions: two
logs that differ by 1e-10 then give estimates that differ by 1e-6. This module takes the
solver's point, holds the constraints active there as equalities (a link's pseudo-inertia on
the PSD boundary: ``izz m - hx^2 - hy^2 = 0``; a mass at ``min_mass``; a joint parameter at 0;
a bound), and solves the KKT conditions of the objective on them by Newton's method to machine
precision. The polished point is kept only when it is a KKT point of the convex problem
(feasible, every active inequality's multiplier >= 0, Newton converged), so it is the exact
optimum; otherwise the solver's point is returned unchanged.

Everything works in the scaled coordinates ``x = pi / scale`` (``estimators.parameter_scale``)
the solvers use, where every component is O(1).
"""

from __future__ import annotations

import numpy as np

from fivebar_jax.identification import regressor as reg

ACTIVE_TOL = 1e-6  # a scaled inequality below this counts as active at the solver's point


def _inequalities(scale, min_mass: float, bounds: dict | None):
    """The consistency constraints (and bounds) as g(x) >= 0 in scaled coordinates: a list of
    (g(x) -> float, grad(x) -> (n,), hess(x) -> (n, n)), each normalised to O(1)."""
    n = len(scale)
    out = []

    def linear(i, sign, level):
        e = np.zeros(n)
        e[i] = sign
        zero = np.zeros((n, n))
        return (lambda x: sign * (x[i] - level), lambda x: e, lambda x: zero)

    for k in reg.LINKS:
        im, ihx, ihy, izz = range(reg.link_slice(k).start, reg.link_slice(k).start + 4)
        # izz m - hx^2 - hy^2 >= 0 (with m > 0: the planar pseudo-inertia PSD), in x and
        # divided by scale_izz * scale_m: x_izz x_m - c_hx x_hx^2 - c_hy x_hy^2
        c_hx, c_hy = (scale[i] ** 2 / (scale[izz] * scale[im]) for i in (ihx, ihy))
        hess = np.zeros((n, n))
        hess[im, izz] = hess[izz, im] = 1.0
        hess[ihx, ihx], hess[ihy, ihy] = -2 * c_hx, -2 * c_hy

        def g(x, im=im, ihx=ihx, ihy=ihy, izz=izz, c_hx=c_hx, c_hy=c_hy):
            return x[izz] * x[im] - c_hx * x[ihx] ** 2 - c_hy * x[ihy] ** 2

        def grad(x, im=im, ihx=ihx, ihy=ihy, izz=izz, c_hx=c_hx, c_hy=c_hy):
            d = np.zeros(n)
            d[im], d[izz] = x[izz], x[im]
            d[ihx], d[ihy] = -2 * c_hx * x[ihx], -2 * c_hy * x[ihy]
            return d

        out.append((g, grad, lambda x, h=hess: h))
        out.append(linear(im, 1.0, min_mass / scale[im]))
    for j in reg.JOINTS:
        for q, _ in reg.JOINT_PARAMS:
            out.append(linear(reg.index(f"{q}{j}"), 1.0, 0.0))
    for name, (lo, hi) in (bounds or {}).items():
        i = reg.index(name)
        if lo is not None:
            out.append(linear(i, 1.0, lo / scale[i]))
        if hi is not None:
            out.append(linear(i, -1.0, hi / scale[i]))
    return out


def polish(x, grad_f, hess_f, scale, *, min_mass: float, bounds: dict | None = None,
           a_eq=None, b_eq=None, iterations: int = 30):
    """The exact optimum near a solver's answer ``x`` (n,) (scaled coordinates) of
    min f(x) s.t. the consistency constraints (``min_mass``, ``bounds`` as in
    ``estimators.consistency_constraints``) and a_eq x = b_eq (optional, (e, n), (e,)).

    grad_f(x) -> (n,), hess_f(x) -> (n, n): the objective's derivatives (f convex).
    Returns (x, polished: bool); x unchanged when the Newton point is not a verified KKT
    point."""
    x0 = np.asarray(x, dtype=float)
    ineq = _inequalities(np.asarray(scale, dtype=float), min_mass, bounds)
    active = [c for c in ineq if c[0](x0) < ACTIVE_TOL]
    a_eq = np.zeros((0, len(x0))) if a_eq is None else np.asarray(a_eq, dtype=float)
    b_eq = np.zeros(0) if b_eq is None else np.asarray(b_eq, dtype=float)
    n, ne, na = len(x0), len(b_eq), len(active)
    xk, mu = x0.copy(), np.zeros(ne + na)
    converged = False
    for _ in range(iterations):
        jac = np.vstack([a_eq] + [c[1](xk)[None, :] for c in active])  # (ne + na, n)
        res = np.concatenate([a_eq @ xk - b_eq, [c[0](xk) for c in active]])
        lag_hess = hess_f(xk) - sum((m * c[2](xk) for m, c in zip(mu[ne:], active)),
                                    np.zeros((n, n)))
        kkt = np.block([[lag_hess, -jac.T], [jac, np.zeros((ne + na, ne + na))]])
        rhs = -np.concatenate([grad_f(xk) - jac.T @ mu, res])
        try:
            step = np.linalg.solve(kkt, rhs)
        except np.linalg.LinAlgError:
            return x0, False
        if not np.all(np.isfinite(step)):
            return x0, False
        xk, mu = xk + step[:n], mu + step[n:]
        # quadratic convergence: after a step this small the next is at rounding level
        if np.max(np.abs(step[:n])) < 1e-10 * max(1.0, np.max(np.abs(xk))):
            converged = True
            break
    if not converged:
        return x0, False
    mu_ineq = mu[ne:]
    if na and np.min(mu_ineq) < -1e-9 * max(1.0, np.max(np.abs(mu_ineq))):
        return x0, False  # an active constraint pulls the wrong way: not the optimum
    if any(c[0](xk) < -1e-12 for c in ineq):
        return x0, False
    if np.max(np.abs(xk - x0)) > 1e-3 * max(1.0, np.max(np.abs(x0))):
        return x0, False  # far from the solver's point: a different active set
    return xk, True
