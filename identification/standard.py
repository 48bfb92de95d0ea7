"""What the logs determine: readable standard parameters, their uncertainty and repeatability.

The logs determine the base parameters ``pi_base = B @ pi`` (``regressor.BaseParameters``);
every physically consistent standard vector with the same base values predicts the same
torques. Among them ``closest_standard`` reports the one nearest the prior (CAD) values, by a
convex distance solved with cvxpy:

* ``"entropic"`` (default): per link the log-det (Bregman) divergence of the planar
  pseudo-inertia J = [[Izz, hx, hy], [hx, m, 0], [hy, 0, m]] from the prior's,
  tr(J0^-1 J) - log det(J0^-1 J) - 3, which is unit-free and invariant to the choice of link
  frame; per drive term with a prior > 0 the scalar Bregman divergence of -log,
  x / x0 - log(x / x0) - 1; drive terms whose prior is 0 use ((x - x0) / scale)^2.
* ``"frobenius"``: sum of ((pi - pi_prior) / scale)^2 (``estimators.parameter_scale``).

``parameter_report`` then says, per standard parameter, whether the logs determine it (its
unit vector lies in the row space of B, i.e. the regressor's null space has no component
along it), its 95 % confidence interval from the base parameters' covariance and from the
spread across logs (jackknife: leave one log out; one log is split into blocks), flags
(not identifiable, poorly determined, strongly correlated) and, for the parameters the logs
do not determine, the range over which they may move with the base parameters held at their
estimate and the physics (``estimators.consistency_constraints``) kept.
"""

from __future__ import annotations

import numpy as np
import cvxpy as cp

from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification.polish import polish as kkt_polish

DISTANCES = ("entropic", "frobenius")
CORRELATION_FLAG = 0.95  # |correlation| above which two estimates are flagged as entangled
POOR_FLAG = 0.10  # 95 % half-width above this fraction of |value| (or of the scale): poorly determined
DETERMINED_TOL = 1e-8  # null-space component below which a parameter counts as determined
Z95 = 1.959963984540054
# The divergence's exponential cones do not reach the LMI fit's 1e-12 gaps; 1e-10 keeps the
# base values to ~1e-12 relative (they are equality constraints) and the split well inside
# what the logs can tell.
_OPTIONS = {"CLARABEL": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-11,
                         "max_iter": 200},
            "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000}}


def _pseudo(p):
    """Planar pseudo-inertia (3, 3) of a link's (m, hx, hy, izz)."""
    m, hx, hy, izz = p
    return np.array([[izz, hx, hy], [hx, m, 0.0], [hy, 0.0, m]])


def _base_equality_rows(base, scale, pi_base):
    """(a (r, 22), b (r,)) with a @ x == b meaning B @ (scale * x) == pi_base, each row
    normalised for the solver."""
    bs = base.matrix * scale[None, :]
    norm = np.linalg.norm(bs, axis=1)
    return bs / norm[:, None], np.asarray(pi_base) / norm


def _squares(idx, x0):
    """(idx, gradient, Hessian) of sum((x[idx] - x0[idx])^2); idx a list of indices."""
    c = np.asarray(x0)[idx]
    return idx, (lambda z: 2.0 * (z - c)), (lambda z: 2.0 * np.eye(len(c)))


def _log_det_divergence(sl, s, scale, w):
    """(indices, gradient, Hessian) in the link's scaled (m, hx, hy, izz) of
    tr(w Js) - log det Js, Js = S J(scale * x) S (``_pseudo``), S = diag(s): each x_i enters
    Js as x_i E_i, so the gradient is tr(w E_i) - tr(Js^-1 E_i) and the Hessian
    tr(Js^-1 E_i Js^-1 E_j)."""
    sc = scale[sl]
    basis = np.zeros((4, 3, 3))
    basis[0, 1, 1] = basis[0, 2, 2] = sc[0]
    basis[1, 0, 1] = basis[1, 1, 0] = sc[1]
    basis[2, 0, 2] = basis[2, 2, 0] = sc[2]
    basis[3, 0, 0] = sc[3]
    basis = basis * np.outer(s, s)[None]

    def js_inv(z):
        return np.linalg.inv(np.einsum("i,ijk->jk", z, basis))

    def grad(z):
        return np.einsum("jk,ikj->i", w - js_inv(z), basis)

    def hess(z):
        a = np.einsum("jk,ikl->ijl", js_inv(z), basis)  # Js^-1 E_i
        return np.einsum("ijl,mlj->im", a, a)

    return list(range(sl.start, sl.stop)), grad, hess


def closest_standard(base, pi_base, prior_pi, template: FiveBarParams,
                     distance: str = "entropic", min_mass: float = 1e-4,
                     solver: str | None = None):
    """The physically consistent standard vector (22,) with base values ``pi_base`` (r,)
    nearest ``prior_pi`` (22,) in ``distance`` ("entropic" or "frobenius").

    ``pi_base`` must be reachable by a consistent vector (e.g. an LMI estimate's B @ pi).
    A link whose prior pseudo-inertia is not positive definite (a point mass, a zero mass)
    falls back to the Frobenius term for that link. Returns (pi (22,), info dict)."""
    if distance not in DISTANCES:
        raise ValueError(f"distance must be one of {DISTANCES}, got {distance!r}")
    prior_pi = np.asarray(prior_pi, dtype=float)
    scale = est.parameter_scale(prior_pi, template)
    x = cp.Variable(reg.N_PARAMS)
    x0 = prior_pi / scale
    pi = cp.multiply(scale, x)
    cons, pseudos = est.consistency_constraints(pi, min_mass)
    a_eq, b_eq = _base_equality_rows(base, scale, pi_base)
    cons.append(a_eq @ x == b_eq)
    terms = []
    # the same distance for the polish, in numpy: per term (indices, gradient, Hessian)
    derivatives = []
    for k in reg.LINKS:
        sl = reg.link_slice(k)
        j0 = _pseudo(prior_pi[sl])
        if distance == "entropic" and np.linalg.eigvalsh(j0).min() > 1e-12 * np.abs(j0).max():
            # congruence with S = diag(1/(sqrt(m0) l), 1/sqrt(m0), 1/sqrt(m0)) keeps the
            # divergence and brings the matrix to O(1) for the solver
            s = 1.0 / np.sqrt(np.array([scale[sl.start + 3], scale[sl.start], scale[sl.start]]))
            j0s = s[:, None] * j0 * s[None, :]
            js = cp.multiply(np.outer(s, s), pseudos[k])
            terms.append(cp.trace(np.linalg.inv(j0s) @ js) - cp.log_det(js))
            derivatives.append(_log_det_divergence(sl, s, scale, np.linalg.inv(j0s)))
        else:
            terms.append(cp.sum_squares(x[sl] - x0[sl]))
            derivatives.append(_squares(list(range(sl.start, sl.stop)), x0))
    for j in reg.JOINTS:
        for q, _ in reg.JOINT_PARAMS:
            i = reg.index(f"{q}{j}")
            if distance == "entropic" and x0[i] > 0:
                terms.append(x[i] / x0[i] - cp.log(x[i]))
                derivatives.append(([i], lambda z, c=x0[i]: 1.0 / c - 1.0 / z,
                                    lambda z: np.diag(1.0 / z**2)))
            else:
                terms.append(cp.square(x[i] - x0[i]))
                derivatives.append(_squares([i], x0))
    prob = cp.Problem(cp.Minimize(cp.sum(cp.hstack(terms))), cons)
    status, used = est.solve_with_fallback(prob, solver, _OPTIONS)
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise ValueError(f"closest standard parameters: solver status {status} (base values "
                         "not reachable by a physically consistent robot?)")

    def grad(z):
        g = np.zeros_like(z)
        for idx, d, _ in derivatives:
            g[idx] += d(z[idx])
        return g

    def hess(z):
        h = np.zeros((len(z), len(z)))
        for idx, _, d2 in derivatives:
            h[np.ix_(idx, idx)] += d2(z[idx])
        return h

    # the solver's last digits (the exponential cones stop at ~1e-10 gaps): Newton on the KKT
    # system of the base equality and the active constraints
    x_opt, polished = kkt_polish(np.asarray(x.value), grad, hess, scale, min_mass=min_mass,
                                 a_eq=a_eq, b_eq=b_eq)
    out = est.clean_consistent(x_opt * scale)
    shift = float(np.max(np.abs(base.matrix @ out - pi_base)
                         / np.maximum(np.abs(pi_base), 1e-12 + 1e-9 * np.abs(pi_base).max())))
    return out, {"distance": distance, "solver": used, "status": status, "polished": polished,
                 "base_mismatch_rel": shift}


def determined(base, tol: float = DETERMINED_TOL) -> np.ndarray:
    """(22,) bool: the logs' base parameters fix this standard parameter on its own (its
    unit vector is in the row space of B: no null-space direction moves it)."""
    q = np.linalg.qr(base.null_space)[0] if base.null_space.shape[1] else base.null_space
    return np.linalg.norm(q, axis=1) < tol


def standard_map(base) -> np.ndarray:
    """A (22, r): row i gives a determined parameter as pi[i] = A[i] @ pi_base (rows of
    undetermined parameters are the least-squares fit, meaningless, and set to 0)."""
    bt = base.matrix.T  # (22, r)
    a = np.linalg.lstsq(bt.T @ bt, bt.T, rcond=None)[0].T  # (22, r): B^T a_i = e_i
    a[~determined(base)] = 0.0
    return a


def feasible_ranges(base, pi_base, prior_pi, template: FiveBarParams, names,
                    min_mass: float = 1e-4, solver: str | None = None) -> dict:
    """{name: (lo, hi)} over every physically consistent standard vector with base values
    ``pi_base``: how far the logs (with the physics) leave each parameter free. One
    parametric cvxpy problem, solved twice per name; an unbounded side is +-inf."""
    prior_pi = np.asarray(prior_pi, dtype=float)
    scale = est.parameter_scale(prior_pi, template)
    x = cp.Variable(reg.N_PARAMS)
    c = cp.Parameter(reg.N_PARAMS)
    cons, _ = est.consistency_constraints(cp.multiply(scale, x), min_mass)
    a_eq, b_eq = _base_equality_rows(base, scale, pi_base)
    cons.append(a_eq @ x == b_eq)  # the logs' base values: what narrows the ranges
    prob = cp.Problem(cp.Minimize(c @ x), cons)
    out = {}
    for name in names:
        i = reg.index(name)
        ends = []
        for sign in (1.0, -1.0):
            c.value = sign * np.eye(reg.N_PARAMS)[i]
            # an unbounded side is an answer: no fallback solver (SCS after Clarabel would
            # also make cvxpy canonicalise the problem anew for each solver switch)
            status, _ = est.solve_with_fallback(prob, solver, _OPTIONS,
                                                conclusive=(cp.UNBOUNDED,))
            if status in (cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE):
                ends.append(-sign * np.inf)
            elif status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                ends.append(float(x.value[i] * scale[i]))
            else:
                ends.append(np.nan)
        out[name] = (ends[0], ends[1])
    return out


def jackknife(problem, base, weights):
    """Leave-one-group-out weighted LS refits of the base parameters, from per-group normal
    equations (columns scaled to unit norm, so the Gram matrices stay well conditioned).

    problem: ``estimators.Problem`` (its fold groups); weights (2,): each joint's row weight.
    Returns (estimates (g, r), jackknife standard error (r,), labels (g,))."""
    labels = np.unique(problem.labels)
    cols = np.append(base.independent, reg.N_PARAMS)
    parts = [problem.stacked(weights, np.flatnonzero(problem.labels == g))[:, cols]
             for g in labels]
    col = np.sqrt(sum(np.sum(p[:, :-1] ** 2, axis=0) for p in parts))
    col[col == 0] = 1.0
    parts = [np.column_stack([p[:, :-1] / col, p[:, -1]]) for p in parts]
    grams = np.stack([p[:, :-1].T @ p[:, :-1] for p in parts])
    rhs = np.stack([p[:, :-1].T @ p[:, -1] for p in parts])
    total_g, total_r = grams.sum(0), rhs.sum(0)
    fits = np.stack([np.linalg.solve(total_g - g_, total_r - r_)
                     for g_, r_ in zip(grams, rhs)]) / col
    n = len(labels)
    se = np.sqrt((n - 1) / n * np.sum((fits - fits.mean(0)) ** 2, axis=0))
    return fits, se, labels


def _correlated(cov, names, threshold):
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    out = {}
    for i, n in enumerate(names):
        partners = [(names[j], float(corr[i, j])) for j in range(len(names))
                    if j != i and np.isfinite(corr[i, j]) and abs(corr[i, j]) > threshold]
        if partners:
            out[n] = partners
    return out


def parameter_report(problem, base, ls, pi_fit, prior_pi, template: FiveBarParams,
                     distance: str = "entropic", ranges: bool = True,
                     min_mass: float = 1e-4) -> tuple:
    """The readable identification.

    problem: the IDIM equations (``estimators.Problem``); ls: the weighted LS result (its
    covariance and per-joint row weights); pi_fit: the physically consistent estimate whose base
    values are reported (LMI or output error); prior_pi: CAD values (22,).
    Returns (pi_readable (22,), report dict) where pi_readable has pi_fit's base values and
    is nearest the prior, and the report holds "standard" (per parameter: value, prior,
    determined, std, ci95, jackknife_std, flags, feasible range), "base" (per base
    parameter: value, std, ci95, jackknife_std, flags), "determined", "not_determined" and
    "summary" (sentences)."""
    prior_pi = np.asarray(prior_pi, dtype=float)
    pi_base = base.matrix @ np.asarray(pi_fit)
    pi_r, info = closest_standard(base, pi_base, prior_pi, template, distance, min_mass)
    scale = est.parameter_scale(prior_pi, template)
    det = determined(base)
    amap = standard_map(base)
    cov_b = np.asarray(ls.cov)
    fits, se_b, labels = jackknife(problem, base, ls.weights)
    std_b = np.sqrt(np.diag(cov_b))
    unc_b = np.maximum(std_b, se_b)  # the larger: the covariance assumes white residuals
    cov_s = amap @ cov_b @ amap.T
    std_s = np.sqrt(np.maximum(np.diag(cov_s), 0.0))
    se_s = np.sqrt((len(labels) - 1) / len(labels)
                   * np.sum((fits @ amap.T - (fits @ amap.T).mean(0)) ** 2, axis=0))
    unc_s = np.maximum(std_s, se_s)
    names_s = list(reg.PARAM_NAMES)
    det_names = [n for n, d in zip(names_s, det) if d]
    corr_s = _correlated(cov_s[np.ix_(det, det)], det_names, CORRELATION_FLAG)
    corr_b = _correlated(cov_b, list(base.names), CORRELATION_FLAG)
    free = [n for n, d in zip(names_s, det) if not d]
    rng = (feasible_ranges(base, pi_base, prior_pi, template, free, min_mass)
           if ranges and free else {})

    def poor(value, half, s):
        return half > POOR_FLAG * max(abs(value), s)

    standard = {}
    for i, n in enumerate(names_s):
        row = {"value": float(pi_r[i]), "prior": float(prior_pi[i]), "determined": bool(det[i])}
        flags = []
        if det[i]:
            half = Z95 * unc_s[i]
            row.update(std=float(std_s[i]), jackknife_std=float(se_s[i]),
                       ci95=[float(pi_r[i] - half), float(pi_r[i] + half)])
            if poor(pi_r[i], half, scale[i]):
                flags.append("poorly determined")
            if n in corr_s:
                flags.append("strongly correlated with "
                             + ", ".join(f"{m} ({c:+.2f})" for m, c in corr_s[n]))
        else:
            flags.append("not identifiable from these logs: value set by the prior")
            if n in rng:
                lo, hi = rng[n]
                row["feasible_range"] = [lo, hi]
        row["flags"] = flags
        standard[n] = row
    base_rows = []
    for i, name in enumerate(base.names):
        half = Z95 * unc_b[i]
        flags = []
        if poor(pi_base[i], half, abs(base.matrix[i]) @ scale):
            flags.append("poorly determined")
        if name in corr_b:
            flags.append("strongly correlated with "
                         + ", ".join(f"{m} ({c:+.2f})" for m, c in corr_b[name]))
        base_rows.append({"name": name, "value": float(pi_base[i]), "std": float(std_b[i]),
                          "jackknife_std": float(se_b[i]),
                          "ci95": [float(pi_base[i] - half), float(pi_base[i] + half)],
                          "flags": flags})
    well = [n for n in det_names if not standard[n]["flags"]]
    summary = [
        f"The logs determine {base.n_base} combinations of the {reg.N_PARAMS} standard "
        f"parameters (the base parameters, table 'base'); any robot with these combinations "
        "predicts the same torques.",
        "Determined on their own: " + (", ".join(det_names) or "none")
        + (f" (well determined: {', '.join(well)})" if well != det_names else "") + ".",
        "Not determined by these logs (reported at the physically consistent values nearest "
        f"the prior, {distance} distance): " + (", ".join(free) or "none") + ".",
        f"Uncertainty: 95 % intervals from the larger of the least-squares covariance and "
        f"the leave-one-out spread over {len(labels)} "
        + ("logs" if len(labels) == len(np.unique(problem.run)) else "blocks") + ".",
    ]
    report = {"distance": distance, "solver": info, "standard": standard, "base": base_rows,
              "determined": det_names, "not_determined": free,
              "jackknife_groups": int(len(labels)), "summary": summary}
    return pi_r, report
