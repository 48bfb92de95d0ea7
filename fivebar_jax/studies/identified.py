"""The law of the plants the identification cannot rule out: its base-parameter estimate and
covariance, mapped to the standard inertial vector that the plants are built from.

The identification estimates the base parameters ``b = B @ pi`` (r,) with a covariance
``C`` (r, r); every standard vector ``pi`` (22,, ``model.standard_vector``) with the same
``b`` predicts the same torques. A draw ``b = b_hat + L z`` (z ~ N(0, I_r), L L^T = C) is
mapped to

    pi(b) = pi_hat + M (b - b_hat),   M = W B^T (B W B^T)^-1,   W = diag(max(|pi_hat|, floor)^2)

the standard vector nearest the reported one (``pi_hat``, whose base values are ``b_hat``) in
relative change: the minimum of sum(((pi - pi_hat) / w)^2) subject to B pi = b. B M = I, so a
draw's standard vector reproduces the drawn base parameters exactly; the split of a draw among
the standard parameters the logs cannot tell apart has no effect on the rigid dynamics (they
depend on ``pi`` through ``b`` only). The draw is linear in z: pi = pi_hat + (M L) z, so the
law is (mean (22,), factor (22, r)), a pytree that jit traces.

Friction (viscous, Coulomb) is in ``pi`` and so drawn from the same covariance; the Stribeck
term and the smoothing are the template's.

Only physically consistent robots are drawn (``consistent``: every link's mass and central
inertia > 0, armature and friction >= 0): the Gaussian conditioned on consistency, by
rejection (up to ``MAX_TRIES`` draws per plant). ``identified_law`` refuses a law whose
draws are consistent less than ``MIN_CONSISTENT`` of the time (logs too poor to say what the
robot is); at that floor a plant keeps an inconsistent last draw with probability
(1 - MIN_CONSISTENT)^MAX_TRIES < 1e-9.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model.standard_vector import N_PARAMS
from fivebar_jax.struct import pytree_dataclass

# Relative-change weight floor (in the SI units of each entry): keeps B W B^T invertible when
# a reported standard parameter is exactly 0.
WEIGHT_FLOOR = 1e-9
MAX_TRIES = 200
MIN_CONSISTENT = 0.10


@pytree_dataclass
class IdentifiedLaw:
    """pi = mean + factor @ z, z ~ N(0, I_r): mean (22,) the reported standard vector,
    factor (22, r) (see the module docstring). ``base_matrix`` (r, 22) and ``base_mean`` (r,)
    are kept for checks (B @ pi of a draw is base_mean + L z)."""

    mean: Any
    factor: Any
    base_matrix: Any
    base_mean: Any

    @property
    def n_base(self) -> int:
        return int(np.shape(self.factor)[1])

    def vector(self, z):
        """The standard vector (..., 22) of standard-normal draws z (..., r)."""
        return self.mean + jnp.asarray(z) @ jnp.asarray(self.factor).T

    def sample_vector(self, key, dtype=None):
        """One physically consistent standard vector (22,) drawn from ``key`` (rejection: the
        first consistent of the draws from fold_in(key, 0), fold_in(key, 1), ...)."""
        dtype = jnp.asarray(self.mean).dtype if dtype is None else dtype

        def draw(t):
            return self.vector(jax.random.normal(jax.random.fold_in(key, t), (self.n_base,),
                                                 dtype))

        def again(carry):
            t, pi = carry
            return (t < MAX_TRIES) & ~consistent(pi)

        def next_draw(carry):
            t, _ = carry
            return t + 1, draw(t)

        return jax.lax.while_loop(again, next_draw, (jnp.int32(1), draw(0)))[1]

    def astype(self, dtype) -> "IdentifiedLaw":
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


def consistent(pi):
    """Whether standard vectors (..., 22) are physically consistent robots: per link mass > 0
    and central inertia izz - (hx^2 + hy^2) / m > 0 (the planar pseudo-inertia is positive
    definite), armature, viscous and Coulomb friction >= 0."""
    pi = jnp.asarray(pi)
    links = pi[..., :16].reshape(pi.shape[:-1] + (4, 4))
    m, hx, hy, izz = (links[..., i] for i in range(4))
    ok_links = (m > 0) & (izz * m - hx**2 - hy**2 > 0)
    return jnp.all(ok_links, -1) & jnp.all(pi[..., 16:] >= 0, -1)


def consistent_fraction(law: IdentifiedLaw, n: int = 4000, seed: int = 0) -> float:
    """The fraction of the law's unconditioned Gaussian draws that are consistent (n draws)."""
    z = np.random.default_rng(seed).standard_normal((n, law.n_base))
    return float(np.mean(np.asarray(consistent(law.vector(z)))))


def base_to_standard_map(base_matrix, standard_mean) -> np.ndarray:
    """M (22, r) of the module docstring: the minimum-relative-change standard vector change
    that moves the base parameters by a given amount (B M = I)."""
    b = np.asarray(base_matrix, dtype=float)
    w2 = np.maximum(np.abs(np.asarray(standard_mean, dtype=float)), WEIGHT_FLOOR) ** 2
    bw = b * w2[None, :]
    return np.linalg.solve(bw @ b.T, bw).T


def covariance_factor(covariance) -> np.ndarray:
    """L (r, r) with L L^T = covariance (symmetric; eigenvalues below 0 from round-off are
    set to 0, so a covariance that is positive semi-definite only still has a factor)."""
    c = np.asarray(covariance, dtype=float)
    c = 0.5 * (c + c.T)
    lam, v = np.linalg.eigh(c)
    if lam.min() < -1e-9 * max(lam.max(), 0.0):
        raise ValueError(f"the base-parameter covariance is not positive semi-definite "
                         f"(eigenvalue {lam.min():.3g})")
    return v * np.sqrt(np.maximum(lam, 0.0))[None, :]


def inflated_covariance(covariance, spread_std) -> np.ndarray:
    """The covariance with each base parameter's standard deviation raised to the larger of
    its own and ``spread_std`` (r,) (the leave-one-log-out spread; the least-squares
    covariance assumes white residuals), the correlations kept: D C D, D = diag(max(1,
    spread / std)). What the identification report's 95 % intervals use."""
    c = np.asarray(covariance, dtype=float)
    std = np.sqrt(np.maximum(np.diag(c), 0.0))
    spread = np.asarray(spread_std, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(std > 0, np.maximum(1.0, spread / std), 1.0)
    return d[:, None] * c * d[None, :]


def identified_law(standard_mean, base_matrix, covariance, spread_std=None) -> IdentifiedLaw:
    """The law of the module docstring.

    standard_mean (22,): the reported standard vector (its base values are the estimate);
    base_matrix (r, 22): B; covariance (r, r): of the base estimate; spread_std (r,) or None:
    the leave-one-out standard errors (``inflated_covariance``)."""
    pi = np.asarray(standard_mean, dtype=float)
    b = np.asarray(base_matrix, dtype=float)
    if pi.shape != (N_PARAMS,) or b.ndim != 2 or b.shape[1] != N_PARAMS:
        raise ValueError(f"identified law: need a (22,) standard vector and an (r, 22) base "
                         f"matrix, got {pi.shape} and {b.shape}")
    r = b.shape[0]
    c = np.asarray(covariance, dtype=float)
    if c.shape != (r, r) or not np.all(np.isfinite(c)):
        raise ValueError(f"identified law: the covariance must be a finite ({r}, {r}) matrix, "
                         f"got shape {c.shape}")
    if spread_std is not None:
        c = inflated_covariance(c, spread_std)
    if not bool(consistent(pi)):
        raise ValueError("identified law: the reported standard parameters are not a "
                         "physically consistent robot")
    factor = base_to_standard_map(b, pi) @ covariance_factor(c)
    law = IdentifiedLaw(mean=pi, factor=factor, base_matrix=b, base_mean=b @ pi)
    fraction = consistent_fraction(law)
    if fraction < MIN_CONSISTENT:
        raise ValueError(f"only {100 * fraction:.3g} % of the robots the identification's "
                         "covariance allows are physically consistent: the logs say too little "
                         "about the robot (log longer or more varied motion)")
    return law
