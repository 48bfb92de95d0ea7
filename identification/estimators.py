"""Estimators of the standard / base parameters from identification samples.

* ``Problem``: the IDIM equations compressed, per (fold group, joint), to the triangular QR
  factor of their rows [Y | y] (``ProblemBuilder`` accumulates it chunk by chunk): every
  estimator below needs only these 23 x 23 factors, so the rows of a long log are never held
  (``Equations``: the rows themselves, for a bounded part).
* ``ordinary_ls`` / ``weighted_ls``: IDIM-OLS and IDIM-WLS on the base parameters (weights:
  the inverse residual standard deviation of each joint's equation, Gautier's WLS).
* ``physically_consistent``: the LMI estimate as a cvxpy problem (per link m >= min_mass and
  the planar pseudo-inertia [[Izz, hx, hy], [hx, m, 0], [hy, 0, m]] >= 0; armature, viscous
  and Coulomb >= 0; optional bounds and a regulariser toward a CAD prior), solved by Clarabel
  (SCS as fallback). The unidentifiable directions are pinned to the prior by a regulariser
  that acts on the regressor's null space only, so it does not bias the base parameters.
* ``output_error``: closed-loop output-error refinement (DIDIM-like): batched differentiable
  rollouts of the logged references through the logged controller and the analytic plant of
  the estimate (its Coulomb velocity scale chosen from the logs, ``closed_loop_friction``),
  the low-passed torque error minimised by Gauss-Newton or optax L-BFGS in whitened base
  coordinates, then projected back onto the physically consistent set.
* ``fit_friction_nonlinear``: Stribeck / smoothing of the friction by variable projection.
"""

from __future__ import annotations

import dataclasses
import functools

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model.friction import FRICTION_TERMS, friction_torque
from fivebar_jax.control.ctc import ControllerConfig, Gains
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.io.params_json import params_from_dict
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.rollout import rollout
from fivebar_jax.traced import persistent_jit
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification.polish import polish as kkt_polish

METHODS = ("ls", "wls", "lmi", "oe")


@dataclasses.dataclass(frozen=True)
class Equations:
    """Stacked IDIM equations: y = Y @ pi + e. Y (n, 22), y (n,) [N m]; joint (n,) 0/1;
    run (n,) index of the log each row comes from. Rows in sample order, joint 2 before 5."""

    Y: np.ndarray
    y: np.ndarray
    joint: np.ndarray
    run: np.ndarray

    @property
    def n(self) -> int:
        return len(self.y)


def equation_rows(samples, template: FiveBarParams, pad_to: int | None = None):
    """(Y (m, 22), y (m,), joint (m,)) of the kept (sample, joint) rows of one piece of
    samples (``preprocess.Samples``); the Stribeck part of the friction, which is not in pi,
    is taken from the template and subtracted from the torque. pad_to: see
    ``regressor.regressor_rows``."""
    y = reg.regressor_rows(template, samples.theta, samples.omega, samples.alpha,
                           pad_to=pad_to)  # (N, 2, 22)
    tau = samples.tau - np.asarray(reg.stribeck_torque(template, jnp.asarray(samples.omega)))
    keep = samples.keep
    return y[keep], tau[keep], np.nonzero(keep)[1]


def equations(samples_list, template: FiveBarParams) -> Equations:
    """Regressor rows of every kept (sample, joint) of each log's samples (``equation_rows``)."""
    ys, taus, joints, runs = [], [], [], []
    for k, s in enumerate(samples_list):
        y, tau, joint = equation_rows(s, template)
        ys.append(y)
        taus.append(tau)
        joints.append(joint)
        runs.append(np.full(len(tau), k))
    if not ys or sum(len(t) for t in taus) == 0:
        raise ValueError("no usable samples (every row near a velocity reversal or an edge)")
    return Equations(Y=np.concatenate(ys), y=np.concatenate(taus),
                     joint=np.concatenate(joints), run=np.concatenate(runs))


def fold_labels(run: int, index, run_rows, n_runs: int, n_blocks: int = 4):
    """Fold group of rows ``index`` (m,) (their place among the kept rows of log ``run``, of
    ``run_rows`` in all) for the jackknife: the log when there are >= 3 logs, else one of
    ``n_blocks`` contiguous blocks of the log."""
    index = np.asarray(index)
    if n_runs >= 3:
        return np.full(len(index), run)
    return run * n_blocks + (index * n_blocks) // max(int(run_rows), 1)


N_COLUMNS = reg.N_PARAMS + 1  # [Y | y]


@dataclasses.dataclass(frozen=True)
class Problem:
    """The IDIM equations y = Y @ pi + e, compressed to what every estimator needs: for each
    (fold group, joint) the triangular factor R (23, 23) of its rows [Y | y] (Y (m, 22),
    y (m,) [N m]; rows of zeros where m < 23), so that ||[Y | y] v|| = ||R v|| for every v.

    labels (G,): fold group of each factor (``fold_labels``); run (G,): the log it comes from;
    factor (G, 2, 23, 23); count (G, 2): rows of each. Built chunk by chunk
    (``ProblemBuilder``) or from ``Equations`` (``build_problem``)."""

    labels: np.ndarray
    run: np.ndarray
    factor: np.ndarray
    count: np.ndarray

    @property
    def n(self) -> int:
        return int(self.count.sum())

    def stacked(self, weights=None, groups=None, joint=None):
        """The factors of the selected groups (default all) and joints (default both), each
        joint's scaled by its weight (``weights`` (2,), default 1), stacked: (m, 23), with
        S^T S = the weighted [Y | y]^T [Y | y] of those rows."""
        w = np.ones(2) if weights is None else np.asarray(weights, dtype=float)
        g = np.arange(len(self.labels)) if groups is None else np.asarray(groups)
        js = (0, 1) if joint is None else (joint,)
        return np.concatenate([self.factor[k, j] * w[j] for k in g for j in js])


class ProblemBuilder:
    """Accumulates a ``Problem`` from rows added chunk by chunk: each (group, joint)'s factor
    is R of qr(vstack(R, new rows)), so only 23 x 23 per factor and one chunk's rows are held.

    run_rows: kept rows of each log (known from an earlier pass) for the jackknife's blocks
    when there are fewer than 3 logs; None groups by log."""

    FLUSH_ROWS = 8192  # pending rows of a factor that trigger its QR update

    def __init__(self, n_runs: int, run_rows=None):
        self.n_runs, self.run_rows = int(n_runs), run_rows
        self.seen = np.zeros(self.n_runs, dtype=np.int64)
        self.factors, self.pending, self.counts = {}, {}, {}

    def add(self, run: int, Y, y, joint) -> None:
        """Rows Y (m, 22), y (m,), joint (m,) of log ``run``, in the log's row order."""
        m = len(y)
        if m == 0:
            return
        index = self.seen[run] + np.arange(m)
        self.seen[run] += m
        if self.run_rows is None or self.n_runs >= 3:
            labels = np.full(m, run)
        else:
            labels = fold_labels(run, index, self.run_rows[run], self.n_runs)
        rows = np.column_stack([Y, y])
        for g in np.unique(labels):
            for j in (0, 1):
                sel = (labels == g) & (joint == j)
                if sel.any():
                    key = (int(g), j, run)
                    self.pending.setdefault(key, []).append(rows[sel])
                    self.counts[key] = self.counts.get(key, 0) + int(sel.sum())
                    if sum(len(p) for p in self.pending[key]) >= self.FLUSH_ROWS:
                        self._flush(key)

    def _flush(self, key) -> None:
        parts = ([self.factors[key]] if key in self.factors else []) + self.pending.pop(key, [])
        if parts:
            self.factors[key] = np.linalg.qr(np.concatenate(parts), mode="r")

    def problem(self) -> Problem:
        for key in list(self.pending):
            self._flush(key)
        if not self.counts:
            raise ValueError("no usable samples (every row near a velocity reversal or an "
                             "edge)")
        groups = sorted({(g, run) for g, _, run in self.counts})
        factor = np.zeros((len(groups), 2, N_COLUMNS, N_COLUMNS))
        count = np.zeros((len(groups), 2), dtype=np.int64)
        for i, (g, run) in enumerate(groups):
            for j in (0, 1):
                if (g, j, run) in self.factors:
                    r = self.factors[(g, j, run)]
                    factor[i, j, :len(r)] = r
                    count[i, j] = self.counts[(g, j, run)]
        return Problem(labels=np.array([g for g, _ in groups]),
                       run=np.array([run for _, run in groups]), factor=factor, count=count)


def fold_groups(eq: Equations, n_blocks: int = 4) -> np.ndarray:
    """(n,) fold group of each row of ``eq`` (``fold_labels``)."""
    run = np.asarray(eq.run)
    runs = np.unique(run)
    groups = np.empty_like(run)
    for r in runs:
        idx = np.flatnonzero(run == r)
        groups[idx] = fold_labels(r, np.arange(len(idx)), len(idx), len(runs), n_blocks)
    return groups


def build_problem(samples_list, template: FiveBarParams) -> Problem:
    """The compressed ``Problem`` of every kept (sample, joint) of each log's samples."""
    eq = equations(samples_list, template)
    n_runs = len(samples_list)
    builder = ProblemBuilder(n_runs, [int(np.sum(eq.run == r)) for r in range(n_runs)])
    for r in range(n_runs):
        sel = eq.run == r
        builder.add(int(r), eq.Y[sel], eq.y[sel], eq.joint[sel])
    return builder.problem()


@dataclasses.dataclass(frozen=True)
class LSResult:
    """Least-squares estimate of the base parameters: values (r,), covariance (r, r),
    std (r,), per-joint residual std sigma (2,), the per-joint row weights (2,) used,
    condition number of the weighted base regressor."""

    pi_base: np.ndarray
    cov: np.ndarray
    std: np.ndarray
    sigma: np.ndarray
    weights: np.ndarray
    cond: float


def _joint_sigma(problem: Problem, base, x):
    """Per-joint residual std (2,) of the base values x: sqrt(rss_j / (dof n_j / n))."""
    dof = max(problem.n - len(x), 1)
    v = np.concatenate([x, [-1.0]])
    cols = np.append(base.independent, reg.N_PARAMS)
    out = []
    for j in (0, 1):
        res2 = float(np.sum((problem.stacked(joint=j)[:, cols] @ v) ** 2))
        out.append(np.sqrt(res2 / max(dof * problem.count[:, j].sum() / problem.n, 1)))
    return np.array(out)


def _weighted_ls(problem: Problem, base, weights):
    s = problem.stacked(weights)
    a, b = s[:, base.independent], s[:, -1]
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    res = b - a @ x
    dof = max(problem.n - len(x), 1)
    s2 = float(res @ res) / dof
    cov = s2 * np.linalg.pinv(a.T @ a)
    return x, cov, np.linalg.cond(a)


def ordinary_ls(problem: Problem, base) -> LSResult:
    """IDIM-OLS on the base parameters; covariance sigma^2 (W^T W)^-1."""
    w = np.ones(2)
    x, cov, cond = _weighted_ls(problem, base, w)
    return LSResult(x, cov, np.sqrt(np.diag(cov)), _joint_sigma(problem, base, x), w, cond)


def weighted_ls(problem: Problem, base) -> LSResult:
    """IDIM-WLS: OLS, then each joint's rows weighted by 1 / (its residual std); a joint
    without rows (or without residual) keeps weight 1 (1 / 0 would turn its zero factor into
    NaN)."""
    ols = ordinary_ls(problem, base)
    has = (problem.count.sum(axis=0) > 0) & (ols.sigma > 0)
    w = np.where(has, 1.0 / np.where(has, ols.sigma, 1.0), 1.0)
    x, cov, cond = _weighted_ls(problem, base, w)
    return LSResult(x, cov, np.sqrt(np.diag(cov)), _joint_sigma(problem, base, x), w, cond)


def information_factor(problem: Problem, base, weights):
    """R (r, r) of the weighted base regressor / sqrt(n): R^T R is the information matrix per
    row (output error's whitening)."""
    a = problem.stacked(weights)[:, base.independent] / np.sqrt(problem.n)
    return np.linalg.qr(a, mode="r")


def fit_error(problem: Problem, pi) -> float:
    """Relative RMS of the equations' residual y - Y pi against y, pooled over the rows."""
    s = problem.stacked()
    return float(np.linalg.norm(s @ np.append(np.asarray(pi), -1.0))
                 / np.linalg.norm(s[:, -1]))


# The joint parameters of ``pi`` (regressor.JOINT_PARAMS: the armature and every friction
# coefficient the torque is linear in) are all >= 0. Floor of each one's typical magnitude in
# parameter_scale, by prefix: kg m^2 for the armature; 1e-2 (N m, N m s/rad) for the rest.
_SCALE_FLOOR = {"ia": 1e-3}
# how consistency_violations names each joint parameter (ActuatorParams field -> words)
_JOINT_PARAM_LABELS = {"armature": "armature"} | {t.name: f"{t.label} friction"
                                                  for t in FRICTION_TERMS if t.column}


def _joint_indices():
    """(prefix, index in ``pi``) of every joint parameter (regressor.JOINT_PARAMS), both
    joints."""
    return [(q, reg.index(f"{q}{j}")) for j in reg.JOINTS for q, _ in reg.JOINT_PARAMS]


def parameter_scale(prior_pi, template: FiveBarParams):
    """Typical magnitude of each standard parameter (22,), for conditioning."""
    prior_pi = np.asarray(prior_pi, dtype=float)
    lengths = np.asarray(template.lengths)[[1, 2, 3, 4]]
    s = np.empty(reg.N_PARAMS)
    for i, k in enumerate(reg.LINKS):
        sl = reg.link_slice(k)
        m = max(abs(prior_pi[sl][0]), 1e-2)
        s[sl] = [m, m * lengths[i], m * lengths[i], m * lengths[i] ** 2]
    for q, i in _joint_indices():
        s[i] = max(abs(prior_pi[i]), _SCALE_FLOOR.get(q, 1e-2))
    return s


def consistency_violations(pi, tol: float = 1e-9) -> list:
    """One line per physical-consistency violation of a standard vector (empty if none):
    mass <= 0, pseudo-inertia not PSD (Izz about the centre of mass < 0), negative armature
    or friction."""
    pi = np.asarray(pi, dtype=float)
    out = []
    for k in reg.LINKS:
        m, hx, hy, izz = pi[reg.link_slice(k)]
        if m <= 0:
            out.append(f"link {k}: mass {m:.4g} kg <= 0")
            continue
        izz_c = izz - (hx**2 + hy**2) / m
        if izz_c < -tol * max(abs(izz), 1e-6):
            out.append(f"link {k}: pseudo-inertia not PSD (Izz about the centre of mass "
                       f"{izz_c:.4g} kg m^2 < 0)")
    for j in reg.JOINTS:
        for q, name in reg.JOINT_PARAMS:
            v = pi[reg.index(f"{q}{j}")]
            if v < -tol * 1e-3:
                out.append(f"joint {j}: {_JOINT_PARAM_LABELS[name]} {v:.4g} < 0")
    return out


_SOLVER_OPTIONS = {"CLARABEL": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12,
                                 "max_iter": 500},
                   "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000}}


def consistency_constraints(pi, min_mass: float = 1e-4):
    """cvxpy constraints that make the standard vector expression ``pi`` (22,) physically
    consistent: per link m >= min_mass and the planar pseudo-inertia
    [[Izz, hx, hy], [hx, m, 0], [hy, 0, m]] PSD (Izz about the centre of mass >= 0);
    armature, viscous and Coulomb friction >= 0. Returns (constraints, {link: the 3x3 PSD
    variable tied to that link's pseudo-inertia})."""
    cons, pseudos = [], {}
    for k in reg.LINKS:
        i = reg.link_slice(k).start
        m, hx, hy, izz = pi[i], pi[i + 1], pi[i + 2], pi[i + 3]
        pseudo = cp.Variable((3, 3), PSD=True)
        cons += [pseudo[0, 0] == izz, pseudo[0, 1] == hx, pseudo[0, 2] == hy,
                 pseudo[1, 1] == m, pseudo[2, 2] == m, pseudo[1, 2] == 0, m >= min_mass]
        pseudos[k] = pseudo
    cons += [pi[i] >= 0 for _, i in _joint_indices()]
    return cons, pseudos


def solve_with_fallback(prob, solver: str | None = None, options: dict | None = None,
                        conclusive: tuple = ()):
    """Solve a cvxpy problem with Clarabel (SCS as fallback), at tight tolerances unless
    ``options`` ({solver: {option: value}}) says otherwise; returns (status, solver used).
    Status None when every solver raised. The fallback runs unless the status is optimal or
    one of ``conclusive`` (e.g. cp.UNBOUNDED where the problem may be unbounded: Clarabel's
    status then rests on a certificate, which SCS would only confirm)."""
    tried = [solver] if solver else ["CLARABEL", "SCS"]
    status, used = None, None
    for s in tried:
        try:
            prob.solve(solver=s, **(options or _SOLVER_OPTIONS).get(s, {}))
        except cp.error.SolverError:
            continue
        status, used = prob.status, s
        if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or status in conclusive:
            break
    return status, used


def consistent_fit(a, c, base, prior_pi, template: FiveBarParams, min_mass: float = 1e-4,
                   bounds: dict | None = None, prior_weight: float = 0.0,
                   solver: str | None = None, null_weight: float = 1e-8):
    """min ||a pi - c||^2 (+ regularisers) over physically consistent standard vectors pi.

    a (n, 22), c (n,). The null space of ``a`` (from ``base``) is pinned to ``prior_pi`` by a
    small regulariser (``null_weight``, relative to the data's largest singular value) that
    leaves the base parameters free; ``prior_weight`` > 0 adds
    prior_weight * ||(pi - prior) / scale||^2 in every direction (poorly exciting data);
    ``bounds``: {name: (lo, hi)} on standard parameters (None for no bound).
    Returns (pi (22,), info dict)."""
    prior_pi = np.asarray(prior_pi, dtype=float)
    scale = parameter_scale(prior_pi, template)
    q, r = np.linalg.qr(np.asarray(a) * scale[None, :])
    cq = q.T @ np.asarray(c)
    norm = max(float(np.linalg.norm(r, 2)), 1e-300)
    r, cq = r / norm, cq / norm
    null = np.linalg.qr(base.null_space / scale[:, None])[0]  # orthonormal, scaled coords
    x = cp.Variable(reg.N_PARAMS)
    x_prior = prior_pi / scale
    lam = null_weight
    obj = cp.sum_squares(r @ x - cq) + lam * cp.sum_squares(null.T @ (x - x_prior))
    # The data term can be tiny (noise-free logs): tight tolerances keep it exact.
    if prior_weight > 0:
        obj = obj + prior_weight * cp.sum_squares(x - x_prior) / reg.N_PARAMS
    pi = cp.multiply(scale, x)
    cons, _ = consistency_constraints(pi, min_mass)
    for name, (lo, hi) in (bounds or {}).items():
        i = reg.index(name)
        if lo is not None:
            cons.append(pi[i] >= lo)
        if hi is not None:
            cons.append(pi[i] <= hi)
    prob = cp.Problem(cp.Minimize(obj), cons)
    status, used = solve_with_fallback(prob, solver)
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise ValueError(f"physically consistent estimate: solver status {status} "
                         "(bounds infeasible?)")
    # the solver's last digits: Newton on the KKT system of its active set
    reg_hess = 2 * lam * null @ null.T + 2 * prior_weight / reg.N_PARAMS * np.eye(reg.N_PARAMS)
    hess = 2 * r.T @ r + reg_hess
    x_opt, polished = kkt_polish(
        np.asarray(x.value), lambda z: 2 * r.T @ (r @ z - cq) + reg_hess @ (z - x_prior),
        lambda z: hess, scale, min_mass=min_mass, bounds=bounds)
    return clean_consistent(x_opt * scale), {"solver": used, "status": status,
                                             "polished": polished}


def clean_consistent(pi):
    """Clean a solver's last digits: the PSD constraint holds to ~1e-9 relative, so Izz is
    raised to (hx^2 + hy^2) / m where it falls short and the drive terms to >= 0."""
    out = np.array(pi, dtype=float)
    for k in reg.LINKS:
        sl = reg.link_slice(k)
        m, hx, hy, izz = out[sl]
        out[sl.start + 3] = max(izz, (hx**2 + hy**2) / m)
    for _, i in _joint_indices():
        out[i] = max(out[i], 0.0)
    return out


def physically_consistent(problem: Problem, base, prior_pi, template: FiveBarParams,
                          weights=None, **kw):
    """The LMI estimate on the IDIM equations (each joint's rows weighted by ``weights`` (2,),
    default WLS): ``consistent_fit`` of the stacked factors, whose least-squares objective is
    the rows' up to a constant."""
    if weights is None:
        weights = weighted_ls(problem, base).weights
    s = problem.stacked(weights)
    return consistent_fit(s[:, :-1], s[:, -1], base, prior_pi, template, **kw)


def standard_from_ls(ls: LSResult, base, prior_pi):
    """A standard vector with the LS base values, the dependent parameters at the prior
    (what plain LS gives; it can be physically inconsistent)."""
    return base.to_standard(ls.pi_base, np.asarray(prior_pi)[base.dependent])


# ---------------------------------------------------------------- output error (closed loop)

def controller_from_log(log):
    """(model params, gains, config) of the controller that produced ``log``, from its
    sidecar (keys model_params, gains, controller, rate_hz); ValueError if absent."""
    meta = log.metadata
    missing = [k for k in ("model_params", "gains") if k not in meta]
    if missing or log.reference is None:
        what = missing + ([] if log.reference is not None else ["reference columns"])
        raise ValueError(f"{log.path}: output-error needs the controller in the sidecar and the "
                         f"reference in the log; missing {what}")
    model = params_from_dict(meta["model_params"])
    gains = Gains.from_dict(meta["gains"])
    c = meta.get("controller", {})
    try:
        config = ControllerConfig.from_dict(
            {"rate_hz": float(meta.get("rate_hz", log.rate_hz)),
             **(c if isinstance(c, dict) else {})})
    except ValueError as exc:
        raise ValueError(f"{log.path}: sidecar: {exc}") from None
    return model, gains, config


def _stack_runs(logs):
    n = max(log.n for log in logs)

    def pad(x):
        return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)])

    refs = tuple(np.stack([pad(np.asarray(log.reference[i])) for log in logs]) for i in range(3))
    tau = np.stack([pad(log.tau) for log in logs])
    mask = np.stack([(np.arange(n) < log.n) for log in logs]).astype(float)
    theta0 = np.stack([log.theta[0] for log in logs])
    return refs, tau, mask, theta0


def simulate_torque(pi, template, logs, substeps: int = 1):
    """Closed-loop simulated saturated torque (n_runs, T, 2) for each log's reference and
    controller, with the analytic plant of ``pi``."""
    setups = [controller_from_log(log) for log in logs]
    refs, _, _, theta0 = _stack_runs(logs)
    model, gains, config = setups[0]
    fn = _batched_rollout(substeps)
    return np.asarray(fn(jnp.asarray(pi), template, model, gains, config,
                         tuple(map(jnp.asarray, refs)), jnp.asarray(theta0)))


@functools.lru_cache(maxsize=None)
def _batched_rollout(substeps):
    def one(pi, template, model, gains, config, ref, theta0):
        plant = AnalyticPlant(reg.params_from_vector(pi, template), "rk4", substeps)
        trace, _ = rollout(plant, model, gains, ref, config, theta0=theta0)
        return trace.tau_sat

    batched = jax.vmap(one, in_axes=(None, None, None, None, None, 0, 0))
    return persistent_jit(batched, substeps)  # a later process reads the traced program


def zero_phase_lowpass(x, cutoff_hz: float, rate_hz: float, order: int = 4):
    """``preprocess.lowpass`` in JAX (differentiable) along axis 1 of x (B, T, ...): the gain
    |H|^2 = 1 / (1 + (f / cutoff)^(2 order)) that sosfiltfilt applies with a Butterworth of
    that order, as one FFT product, x mirrored at its end so that it does not wrap around."""
    n_t = x.shape[1]
    f = np.fft.rfftfreq(2 * n_t, d=1.0 / rate_hz)
    gain = jnp.asarray(1.0 / (1.0 + (f / cutoff_hz) ** (2 * order)))
    gain = gain.reshape((1, -1) + (1,) * (x.ndim - 2))
    xp = jnp.concatenate([x, jnp.flip(x, axis=1)], axis=1)
    return jnp.fft.irfft(jnp.fft.rfft(xp, axis=1) * gain, n=2 * n_t, axis=1)[:, :n_t]


OE_OPTIMIZERS = ("gauss-newton", "lbfgs")

# Candidate Coulomb velocity scales of the output-error simulation, (coulomb_smoothing
# [rad/s], RK4 substeps per tick): a robot's dry friction sticks at rest, which tanh(w / s)
# approaches as s -> 0; a smaller s is a stiffer ODE (friction damping fc / s against the
# armature), so it needs more substeps. ``closed_loop_friction`` picks one from the logs.
SIM_FRICTION = ((None, 1), (3e-3, 2), (1e-3, 4))


def closed_loop_friction(logs, template: FiveBarParams, pi0, candidates=SIM_FRICTION):
    """The (template, substeps) of the closed-loop simulation whose torque best matches the
    logs at ``pi0``: one batched rollout per candidate (coulomb_smoothing, substeps) of
    ``SIM_FRICTION`` (None: the template's own smoothing). Returns (template with the chosen
    smoothing, substeps, [{coulomb_smoothing, substeps, torque_rel_rms}] per candidate)."""
    tau = np.concatenate([log.tau for log in logs])
    scores, best = [], None
    for smoothing, substeps in candidates:
        t = template if smoothing is None else template.replace(
            actuators=template.actuators.replace(
                coulomb_smoothing=jnp.full(2, float(smoothing))))
        sim = simulate_torque(pi0, t, logs, substeps)
        pred = np.concatenate([sim[k, :log.n] for k, log in enumerate(logs)])
        err = float(np.sqrt(np.mean((pred - tau) ** 2)) / np.sqrt(np.mean(tau**2)))
        scores.append({"coulomb_smoothing": float(np.max(np.asarray(
            t.actuators.coulomb_smoothing))), "substeps": int(substeps), "torque_rel_rms": err})
        if best is None or err < best[0]:
            best = (err, t, substeps)
    return best[1], best[2], scores


def output_error(logs, template: FiveBarParams, pi0, base, info_r, iterations: int = 3,
                 substeps: int | None = None, optimizer: str = "gauss-newton", prior_pi=None,
                 progress=None, cutoff_hz: float | None = None, **consistent_kw):
    """Refine ``pi0`` by closed-loop output error on the commanded torque (DIDIM-like).

    logs: Logs with reference columns and the controller in their sidecar (all from the same
    controller). The residual is the batched rollout's saturated torque minus the logged one,
    per joint divided by its initial RMS. Only the base parameters move (coordinates
    z = info_r @ delta_base, info_r (r, r) the factor of the weighted base information
    matrix, so the problem is close to round); the null space stays at pi0.

    optimizer: "gauss-newton" (default): damped Gauss-Newton steps with the exact Jacobian of
    the rollout by forward-mode autodiff (jax.jacfwd: r tangents through the scan, far cheaper
    than reverse mode over thousands of ticks); "lbfgs": optax L-BFGS with forward-mode
    gradients and a value-only backtracking line search. The result is projected back onto
    the physically consistent set in the information metric.
    substeps: RK4 substeps per tick of the simulation with the template's friction; None
    (default) lets ``closed_loop_friction`` choose the Coulomb velocity scale and substeps
    from the logs (a sticking robot needs a sharper one than the template's). The consistent
    projection and the returned pi keep the template's smoothing (it is not in pi).
    cutoff_hz: if given, the torque residual is low-passed there (zero phase, the gain of
    ``preprocess.lowpass``) before it is squared: the logged torque's response to the
    drive's noise and to encoder quantisation is no function of the parameters and, above the
    motion's band, would swamp the part that is.
    Returns (pi (22,), info dict).
    """
    if optimizer not in OE_OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OE_OPTIMIZERS}, got {optimizer!r}")
    setups = [controller_from_log(log) for log in logs]
    model, gains, config = setups[0]
    for m2, g2, c2 in setups[1:]:
        same = (c2 == config and all(np.allclose(getattr(g2, k), getattr(gains, k))
                                     for k in ("kp", "kv", "ki"))
                and np.allclose(reg.vector_from_params(m2), reg.vector_from_params(model)))
        if not same:
            raise ValueError("output-error needs every log from the same controller "
                             "(model, gains, config)")
    sim_template, friction_scores = template, None
    if substeps is None:
        sim_template, substeps, friction_scores = closed_loop_friction(logs, template, pi0)
    refs, tau, mask, theta0 = _stack_runs(logs)
    refs = tuple(map(jnp.asarray, refs))
    tau, theta0 = jnp.asarray(tau), jnp.asarray(theta0)
    w_tick = jnp.asarray(mask)[..., None] / np.sqrt(mask.sum())
    sim = _batched_rollout(substeps)
    r = base.n_base
    lift = np.zeros((reg.N_PARAMS, r))
    lift[base.independent, np.arange(r)] = 1.0
    pi0_j = jnp.asarray(pi0)
    m_lift = jnp.asarray(lift @ np.linalg.inv(info_r))
    if cutoff_hz is None:
        band = lambda x: x  # noqa: E731
    else:
        band = functools.partial(zero_phase_lowpass, cutoff_hz=float(cutoff_hz),
                                 rate_hz=float(config.rate_hz))

    res0 = np.asarray(band(sim(pi0_j, sim_template, model, gains, config, refs, theta0) - tau))
    sig = jnp.asarray(np.sqrt((res0**2 * mask[..., None]).sum((0, 1)) / mask.sum()))

    def residual(z):
        pi = pi0_j + m_lift @ z
        e = band(sim(pi, sim_template, model, gains, config, refs, theta0) - tau) / sig
        return (w_tick * e).reshape(-1)

    def loss(z):
        return 0.5 * jnp.sum(residual(z) ** 2)

    z = jnp.zeros(r)
    history = [float(loss(z))]
    steps = range(iterations) if progress is None else progress(range(iterations),
                                                                  desc="output error")
    if optimizer == "gauss-newton":
        jac = jax.jit(jax.jacfwd(residual))
        lam = 1e-6
        for _ in steps:
            j = np.asarray(jac(z))
            e = np.asarray(residual(z))
            jtj, jte = j.T @ j, j.T @ e
            while True:
                dz = -np.linalg.solve(jtj + lam * np.diag(np.diag(jtj)), jte)
                trial = z + jnp.asarray(dz)
                value = float(loss(trial))
                if value <= history[-1] or lam > 1e6:
                    break
                lam *= 10.0
            if value <= history[-1]:
                z = trial
                lam = max(lam / 10.0, 1e-9)
            history.append(min(value, history[-1]))
    else:
        import optax  # here, not at the top: only this branch needs it (not a default identify)

        grad = jax.jit(jax.jacfwd(loss))
        opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=12))
        state = opt.init(z)
        for _ in steps:
            g = grad(z)
            updates, state = opt.update(g, state, z, value=loss(z), grad=g, value_fn=loss)
            z = optax.apply_updates(z, updates)
            history.append(float(loss(z)))
    pi_oe = np.asarray(pi0_j + m_lift @ z)
    bmat = base.matrix
    a = info_r @ bmat
    pi_c, info = consistent_fit(a, a @ pi_oe, base, pi0 if prior_pi is None else prior_pi,
                                template, **consistent_kw)
    info = dict(info, optimizer=optimizer, loss_history=history, substeps=int(substeps),
                coulomb_smoothing=np.asarray(sim_template.actuators.coulomb_smoothing,
                                             dtype=float).tolist(),
                smoothing_residuals=friction_scores,
                torque_sigma=np.asarray(sig).tolist(),
                projection_shift=float(np.linalg.norm(info_r @ (bmat @ (pi_c - pi_oe)))))
    return pi_c, info


# ---------------------------------------------------------------- nonlinear friction

def fit_friction_nonlinear(problem_samples, template: FiveBarParams, base, iterations: int = 60):
    """Fit the Stribeck bump (static level, velocity) and the Coulomb smoothing of each
    joint together with the base parameters, by variable projection: for given nonlinear
    parameters the rest is linear least squares; L-BFGS (optax) on log-parameters outside.

    problem_samples: list of ``preprocess.Samples`` (keep the reversals: that is where the
    shape shows). Returns (template with the fitted stribeck_static, stribeck_velocity,
    coulomb_smoothing and the fitted viscous/coulomb, base values (r,), info)."""
    ys, taus, ws, joints = [], [], [], []
    for s in problem_samples:
        y = np.asarray(reg.regressor(template, *(jnp.asarray(x) for x in
                                                 (s.theta, s.omega, s.alpha))))
        keep = s.keep
        ys.append(y[keep])
        taus.append(s.tau[keep])
        ws.append(s.omega[keep])
        joints.append(np.nonzero(keep)[1])
    y_all = base.columns(np.concatenate(ys))
    tau = jnp.asarray(np.concatenate(taus))
    w_all = jnp.asarray(np.concatenate(ws))
    joint = jnp.asarray(np.concatenate(joints))
    fc_cols = [int(np.flatnonzero(base.independent == reg.index(f"fc{j}"))[0])
               for j in reg.JOINTS]
    lin = jnp.asarray(np.delete(y_all, fc_cols, axis=1))
    a0 = template.actuators
    onehot = jax.nn.one_hot(joint, 2)

    def columns(log_s, log_vs):
        """Regressor columns of (coulomb_j, stribeck_static_j) from the friction model."""
        a = dataclasses.replace(a0, coulomb_smoothing=jnp.exp(log_s),
                                stribeck_velocity=jnp.exp(log_vs))

        def f(c, fs, w):
            return friction_torque(dataclasses.replace(a, viscous=jnp.zeros(2), coulomb=c,
                                                       stribeck_static=fs), w)

        jc = jax.vmap(jax.jacfwd(f, argnums=(0, 1)), in_axes=(None, None, 0))(
            jnp.zeros(2), jnp.zeros(2), w_all)  # each (n, 2, 2)
        pick = lambda j: jnp.einsum("nk,nkj->nj", onehot, j)  # noqa: E731
        return jnp.concatenate([pick(jc[0]), pick(jc[1])], axis=1)  # (n, 4)

    def solve(z):
        a = jnp.concatenate([lin, columns(z[:2], z[2:])], axis=1)
        x = jnp.linalg.lstsq(a, tau)[0]
        return x, a

    def loss(z):
        x, a = solve(z)
        return 0.5 * jnp.mean((a @ x - tau) ** 2) * 1e4

    import optax  # here, not at the top: a default identify does not fit this

    opt = optax.lbfgs()
    vg = optax.value_and_grad_from_state(loss)

    def descend(z0):
        def body(_, carry):
            z, state = carry
            value, grad = vg(z, state=state)
            updates, state = opt.update(grad, state, z, value=value, grad=grad,
                                        value_fn=loss)
            return optax.apply_updates(z, updates), state

        return jax.lax.fori_loop(0, iterations, body, (z0, opt.init(z0)))[0]

    # multi-start over a grid of (smoothing, Stribeck velocity): the problem has local minima
    grid = np.array([(s_, v_) for s_ in (0.005, 0.03) for v_ in (0.03, 0.1, 0.3)])
    starts = jnp.log(jnp.asarray(np.repeat(grid, 2, axis=1)))  # (6, 4): s2, s5, vs2, vs5
    ends = jax.jit(jax.vmap(descend))(starts)
    losses = jax.vmap(loss)(ends)
    z = ends[int(jnp.nanargmin(losses))]
    x, _ = solve(z)
    x = np.asarray(x)
    n_lin = lin.shape[1]
    coulomb, fs = x[n_lin:n_lin + 2], x[n_lin + 2:]
    base_vals = np.empty(base.n_base)
    others = [i for i in range(base.n_base) if i not in fc_cols]
    base_vals[others] = x[:n_lin]
    base_vals[fc_cols] = coulomb
    a = dataclasses.replace(a0, coulomb_smoothing=jnp.exp(z[:2]),
                            stribeck_velocity=jnp.exp(z[2:]), stribeck_static=jnp.asarray(fs),
                            coulomb=jnp.asarray(coulomb))
    return template.replace(actuators=a), base_vals, {"loss": float(loss(z))}
