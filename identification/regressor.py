"""The dynamics as a linear function of the standard parameters, and its base parameters.

Standard parameter vector ``pi`` (22,), SI units, its order and its conversions to and from
FiveBarParams: ``fivebar_jax.model.standard_vector`` (re-exported here). The Stribeck term and
the tanh smoothing of Coulomb friction are not in ``pi``
(``identification.estimators.fit_friction_nonlinear`` fits them).

``tau = Y(th, w, alpha) pi`` holds exactly (the model is linear in ``pi``); ``Y`` is built by
forward-mode autodiff of ``fivebar_jax.inverse_dynamics`` through ``params_from_vector``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from fivebar_jax.model import kinematics as kin
from fivebar_jax.model.dynamics import inverse_dynamics
from fivebar_jax.model.friction import friction_torque, without_friction
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.traced import persistent_jit

# the vector's layout and conversions live in model/ (Monte Carlo draws plants in it too)
from fivebar_jax.model.standard_vector import (  # noqa: F401 (re-exported)
    JOINT_PARAMS,
    JOINTS,
    LINKS,
    N_PARAMS,
    PARAM_NAMES,
    params_from_vector,
    vector_from_params,
)

_IDX = {n: i for i, n in enumerate(PARAM_NAMES)}


def index(name: str) -> int:
    """Position of a standard parameter (e.g. "izz2") in ``pi``."""
    return _IDX[name]


def link_slice(k: int) -> slice:
    """The (m, hx, hy, izz) block of link k in ``pi``."""
    i = 4 * LINKS.index(k)
    return slice(i, i + 4)


def _linearisation_point(template: FiveBarParams):
    """A point with every mass > 0 and nonzero first moments: jacfwd is exact there."""
    pi = vector_from_params(template)
    for k in LINKS:
        s = link_slice(k)
        m = jnp.maximum(pi[s][0], 1e-2)
        pi = pi.at[s.start].set(m).at[s.start + 1].set(jnp.where(pi[s][1] == 0, 1e-3, pi[s][1]))
    return pi


def _regressor(template: FiveBarParams, th, w, alpha):
    """Y (..., 2, 22) with tau = Y @ pi for motion (th, w, alpha), each (..., 2).

    The template gives geometry, gravity, Stribeck and the Coulomb smoothing.
    """
    pi0 = _linearisation_point(template)

    def tau_of_pi(pi, q, v, a):
        return inverse_dynamics(params_from_vector(pi, template), q, v, a)

    one = jax.jacfwd(tau_of_pi)  # (2, 22) for one sample
    fn = lambda q, v, a: one(pi0, q, v, a)  # noqa: E731
    batch = jnp.shape(th)[:-1]
    for _ in batch:
        fn = jax.vmap(fn)
    return fn(th, w, alpha)


# jitted, its traced program kept across processes (``fivebar_jax.traced``): every identify
# evaluates it, and tracing jacfwd through the inverse dynamics costs more than running it.
# The template is an argument, so the function closes over no array.
regressor = persistent_jit(_regressor, ())
regressor.__doc__ = _regressor.__doc__


REGRESSOR_BLOCK = 8192  # samples per regressor call: autodiff intermediates stay this size


def regressor_rows(template: FiveBarParams, th, w, alpha, block: int | None = None,
                   pad_to: int | None = None):
    """``regressor`` of N samples (th, w, alpha each (N, 2)), ``block`` (default
    ``REGRESSOR_BLOCK``) samples at a time
    (the last block padded with its first sample, so one compiled program serves every
    block): jacfwd's intermediates are those of a block, not of the log. pad_to: N < block
    samples are padded to this many (at most a block), so that pieces of a log shorter
    than a window share the windows' program; without it to the next power of two (at most
    a block), so that short batches of nearby sizes (a short log's pieces, the latency's
    samples, ``base_parameters``' motions) share one program. Returns a numpy (N, 2, 22)
    array equal to ``regressor`` of the whole batch (each sample's rows are computed on
    their own: the padding does not change them)."""
    block = REGRESSOR_BLOCK if block is None else int(block)
    th, w, alpha = (np.asarray(x, dtype=float) for x in (th, w, alpha))
    n = len(th)
    if n <= block:
        m = min(max(n, int(pad_to) if pad_to is not None else 1 << max(n - 1, 0).bit_length()),
                block)
        if m > n:
            th, w, alpha = (np.concatenate([x, np.repeat(x[:1], m - n, axis=0)])
                            for x in (th, w, alpha))
        return np.asarray(regressor(template, jnp.asarray(th), jnp.asarray(w),
                                    jnp.asarray(alpha)))[:n]
    out = np.empty((n, 2, N_PARAMS))
    for k in range(0, n, block):
        part = [x[k:k + block] for x in (th, w, alpha)]
        m = len(part[0])
        if m < block:
            part = [np.concatenate([x, np.repeat(x[:1], block - m, axis=0)]) for x in part]
        out[k:k + m] = np.asarray(regressor(template, *map(jnp.asarray, part)))[:m]
    return out


def stribeck_torque(template: FiveBarParams, w):
    """The part of the friction not in pi (the Stribeck bump), (..., 2): subtract it from
    the measured torque before least squares. Zero when stribeck_static = 0."""
    linear = [name for _, name in JOINT_PARAMS[1:]]
    return friction_torque(without_friction(template.actuators, linear), w)


def _ik_and_measures_fn(template, xy):
    th = kin.inverse_kinematics(template, xy)
    s = kin.singularity_measures(template, th)
    return th, s.type1, s.type2


_ik_and_measures = persistent_jit(_ik_and_measures_fn, ())  # closes over no array


def random_motion(template: FiveBarParams, n: int, seed: int = 0, margin: float = 0.15):
    """n random (th, w, alpha) (n, 2) each, inside the workspace and away from singularities
    (both singularity measures > margin), for the numerical base-parameter analysis."""
    rng = np.random.default_rng(seed)
    out = []
    center = np.array([0.0775, 0.30])
    while sum(len(x) for x in out) < n:
        xy = center + rng.uniform([-0.2, -0.12], [0.2, 0.12], size=(4 * n, 2))
        th, s1, s2 = (np.asarray(x) for x in _ik_and_measures(template, jnp.asarray(xy)))
        good = np.all(np.isfinite(th), axis=1) & (s1 > margin) & (s2 > margin)
        out.append(th[good])
    th = np.concatenate(out)[:n]
    w = rng.normal(0.0, 2.0, size=(n, 2))
    alpha = rng.normal(0.0, 20.0, size=(n, 2))
    return jnp.asarray(th), jnp.asarray(w), jnp.asarray(alpha)


# Order in which columns are offered as base parameters: the first independent column of a
# dependent group becomes its representative, so drive-train terms and the proximal links'
# inertia come first (their base parameters read as "armature + link inertia + ...").
_PREFERENCE = tuple(f"{q}{j}" for q, _ in JOINT_PARAMS for j in JOINTS) + (
    "hx2", "hy2", "hx5", "hy5", "hx3", "hy3", "hx4", "hy4",
    "izz3", "izz4", "m3", "m4", "izz2", "izz5", "m2", "m5")


class BaseParameters(NamedTuple):
    """The identifiable combinations: pi_base = pi[independent] + K @ pi[dependent].

    independent (r,), dependent (22 - r,) indices into pi; K (r, 22 - r);
    names: readable formulas; null_space (22, 22 - r): columns v with Y v = 0.
    """

    independent: np.ndarray
    dependent: np.ndarray
    K: np.ndarray
    names: tuple
    null_space: np.ndarray

    @property
    def n_base(self) -> int:
        return len(self.independent)

    @property
    def matrix(self) -> np.ndarray:
        """B (r, 22) with pi_base = B @ pi."""
        b = np.zeros((self.n_base, N_PARAMS))
        b[np.arange(self.n_base), self.independent] = 1.0
        b[:, self.dependent] = self.K
        return b

    def from_standard(self, pi):
        """pi (..., 22) -> pi_base (..., r)."""
        return jnp.asarray(pi) @ jnp.asarray(self.matrix.T)

    def columns(self, y):
        """Base regressor: Y (..., 22) -> Y[..., independent] (..., r)."""
        return y[..., self.independent]

    def to_standard(self, pi_base, pi_dependent):
        """A standard vector with the given base values and dependent values (..., 22)."""
        pi_base, pi_dep = np.asarray(pi_base), np.asarray(pi_dependent)
        pi = np.zeros(pi_base.shape[:-1] + (N_PARAMS,))
        pi[..., self.dependent] = pi_dep
        pi[..., self.independent] = pi_base - pi_dep @ self.K.T
        return pi

    def describe(self) -> list:
        """[{"name": formula, "independent": name, "terms": {param: coefficient}}, ...]."""
        out = []
        for i, j in enumerate(self.independent):
            terms = {PARAM_NAMES[j]: 1.0}
            for c, d in zip(self.K[i], self.dependent):
                if abs(c) > 1e-12:
                    terms[PARAM_NAMES[d]] = float(c)
            out.append({"name": self.names[i], "independent": PARAM_NAMES[j], "terms": terms})
        return out


def _formula(terms: dict) -> str:
    parts = []
    for n, c in terms.items():
        if abs(c - 1.0) < 1e-9:
            parts.append(n)
        elif abs(c + 1.0) < 1e-9:
            parts.append(f"-{n}")
        else:
            parts.append(f"{c:.6g}*{n}")
    return " + ".join(parts).replace("+ -", "- ")


def base_parameters(template: FiveBarParams, n_samples: int = 400, seed: int = 0,
                    rtol: float = 1e-8) -> BaseParameters:
    """Find the base parameters numerically: QR of the column-normalised regressor stacked
    over random motions, columns in ``_PREFERENCE`` order; a column whose R diagonal is below
    rtol (relative) depends on the earlier ones. K by least squares, checked to be exact."""
    th, w, alpha = random_motion(template, n_samples, seed)
    y = regressor_rows(template, th, w, alpha).reshape(-1, N_PARAMS)
    order = np.array([_IDX[n] for n in _PREFERENCE])
    norms = np.linalg.norm(y, axis=0)
    zero = norms <= 1e-12 * norms.max()
    yn = y / np.where(zero, 1.0, norms)
    r = scipy.linalg.qr(yn[:, order], mode="r")[0]
    diag = np.abs(np.diag(r))
    keep = diag > rtol * diag.max()
    keep &= ~zero[order]
    independent = order[keep]
    dependent = order[~keep]
    k, *_ = np.linalg.lstsq(y[:, independent], y[:, dependent], rcond=None)
    k[np.abs(k) < 1e-12 * max(1.0, np.abs(k).max())] = 0.0
    resid = np.linalg.norm(y[:, independent] @ k - y[:, dependent]) / max(
        np.linalg.norm(y[:, dependent]), 1e-300)
    if resid > 1e-7:
        raise RuntimeError(f"base_parameters: dependent columns not exactly combinations "
                           f"(relative residual {resid:.2e}); raise n_samples")
    null = np.zeros((N_PARAMS, len(dependent)))
    null[dependent, np.arange(len(dependent))] = 1.0
    null[independent, :] = -k
    names = []
    for i, j in enumerate(independent):
        terms = {PARAM_NAMES[j]: 1.0}
        terms.update({PARAM_NAMES[d]: float(c) for c, d in zip(k[i], dependent) if c != 0})
        names.append(_formula(terms))
    return BaseParameters(independent=independent, dependent=dependent, K=k,
                          names=tuple(names), null_space=null)
