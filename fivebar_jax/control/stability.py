"""The stable region of the CTC gains, its sampled-data check, and a parametrisation inside it.

With a perfect model, CTC turns each actuated joint's error e = theta_ref - theta into a
double integrator driven by the feedback, e'' = -(Kp e + Kv e_dot + Ki int e):

* continuous time: s^3 + kv s^2 + kp s + ki is Hurwitz iff kp, kv, ki > 0 and kv kp > ki
  (Routh-Hurwitz); ki = 0 is the PD loop (the integral is then never fed back);
* sampled data, as ``control/ctc.py`` runs it: the feedback is computed once per tick from the
  encoder, with the velocity from encoder differences (optionally low-passed), the integral
  updated before use, the torque held over the tick (zero-order hold) and optionally applied
  one tick late. Per joint this is a linear discrete system z_{k+1} = A z_k; it is stable iff
  the spectral radius of A is below 1. ``closed_loop_matrix`` builds A;
  ``characteristic_polynomial`` derives the same poles from transfer functions (an
  independent derivation the tests compare).

Units: kp [1/s^2], kv [1/s], ki [1/s^3]; per-joint arrays (2,) = (joint 2, joint 5).

``StableGainMap`` maps unconstrained reals u (6,) to gains inside user bounds and inside the
continuous region (so every optimiser step stays there); the sampled-data check is applied on
top by the tuner (``check_gains``), because the discrete region is not a box.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control.ctc import ControllerConfig, Gains

# Default required decay rate [1/s] of the slowest discrete mode: rho <= exp(-rate * dt).
DEFAULT_MIN_DECAY_RATE = 0.01


class UnstableGainsError(ValueError):
    """Gains outside the stable region (continuous or sampled-data)."""


def _per_joint(gains: Gains):
    return tuple(np.broadcast_to(np.asarray(getattr(gains, k), dtype=float), (2,))
                 for k in ("kp", "kv", "ki"))


# ---------------------------------------------------------------- continuous time


def routh_ratio(gains: Gains):
    """ki / (kv kp) per joint, (2,): the continuous loop is stable iff it is in [0, 1).

    It is also the lower gain margin: with the whole feedback scaled by kappa (e.g. the
    model's inertia kappa times the true one) the loop stays stable only for kappa > ratio."""
    kp, kv, ki = _per_joint(gains)
    return ki / (kv * kp)


def _continuous_joints(gains: Gains) -> np.ndarray:
    """Per joint (2,) bool: finite, kp, kv > 0, ki >= 0 and kv kp > ki (Routh-Hurwitz)."""
    kp, kv, ki = _per_joint(gains)
    with np.errstate(invalid="ignore"):
        return (np.isfinite(kp) & np.isfinite(kv) & np.isfinite(ki) & (kp > 0) & (kv > 0)
                & (ki >= 0) & (ki < kv * kp))


def continuous_stable(gains: Gains) -> bool:
    """True iff kp, kv > 0, ki >= 0 and kv kp > ki for both joints (finite values)."""
    return bool(np.all(_continuous_joints(gains)))


def continuous_poles(kp: float, kv: float, ki: float) -> np.ndarray:
    """Roots [1/s] of s^3 + kv s^2 + kp s + ki (or s^2 + kv s + kp when ki = 0), one joint."""
    return np.roots([1.0, kv, kp, ki]) if ki > 0 else np.roots([1.0, kv, kp])


# ---------------------------------------------------------------- sampled data


def closed_loop_matrix(kp, kv, ki, dt: float, filter_coefficient: float = 0.0,
                       delay_ticks: int = 0, xp=jnp):
    """A of the linearised per-joint error loop z_{k+1} = A z_k under CTC, perfect model.

    z_k = (e_k, e_dot_k, e_{k-1}, ef_{k-1}, I_{k-1}[, u_{k-1}]): true error and rate at tick k,
    the previous encoder error, filtered-rate and integral states, and with one tick of delay
    the previous command. At tick k the controller forms
        raw = (e_k - e_{k-1}) / dt, ef = a ef_{k-1} + (1 - a) raw, I = I_{k-1} + dt e_k,
        u = kp e + kv ef + ki I,
    applies v = u (or u_{k-1} with the delay) over the tick, and e'' = -v integrates exactly
    under the hold. kp, kv, ki are scalars; xp = jnp (jit, vmap, grad) or np.
    Shape (5, 5), or (6, 6) with the delay.
    """
    a, d = filter_coefficient, (1.0 - filter_coefficient) / dt
    pad = [0.0] * delay_ticks
    ef = [d, 0.0, -d, a, 0.0] + pad
    integ = [dt, 0.0, 0.0, 0.0, 1.0] + pad
    u = [kp + kv * d + ki * dt, 0.0, -kv * d, kv * a, ki] + pad
    v = u if delay_ticks == 0 else [0.0] * 5 + [1.0]
    rows = [[(1.0 if i == 0 else dt if i == 1 else 0.0) - 0.5 * dt**2 * v[i]
             for i in range(len(v))],
            [(1.0 if i == 1 else 0.0) - dt * v[i] for i in range(len(v))],
            [1.0] + [0.0] * (4 + delay_ticks),
            ef,
            integ]
    if delay_ticks:
        rows.append(u)
    return xp.stack([xp.stack([xp.asarray(x, dtype=float) for x in row]) for row in rows])


def characteristic_polynomial(kp: float, kv: float, ki: float, dt: float,
                              filter_coefficient: float = 0.0,
                              delay_ticks: int = 0) -> np.ndarray:
    """Coefficients (highest power first) of the closed loop's characteristic polynomial,
    from transfer functions: plant (ZOH double integrator) P = dt^2/2 (z+1)/(z-1)^2, controller
    C = kp + kv (1-a)(z-1) / (dt (z-a)) + ki dt z / (z-1), delay z^-d; 1 + P C z^-d = 0 times
    2 z^d (z-1)^3 (z-a) / dt:
        2 z^d (z-1)^3 (z-a) + dt (z+1) [kp dt (z-a)(z-1) + kv (1-a)(z-1)^2 + ki dt^2 z (z-a)].
    """
    a = filter_coefficient
    pm = np.polynomial.polynomial  # lowest power first inside
    zm1, zma, zp1, zd = [-1.0, 1.0], [-a, 1.0], [1.0, 1.0], [0.0] * delay_ticks + [1.0]
    lhs = 2.0 * pm.polymul(pm.polymul(zd, pm.polypow(zm1, 3)), zma)
    fb = pm.polyadd(pm.polyadd(kp * dt * pm.polymul(zma, zm1),
                               kv * (1.0 - a) * pm.polypow(zm1, 2)),
                    ki * dt**2 * pm.polymul([0.0, 1.0], zma))
    total = pm.polyadd(lhs, dt * pm.polymul(zp1, fb))
    return np.asarray(total)[::-1]


def _step_through_lag(h: float, time_constant: float) -> float:
    """T^2 phi3(h/T) = h^2/2 - T h + T^2 (1 - e^{-h/T}) [s^2]: the double integrator's response
    at h [s] to a unit step through the first-order current loop (T = 0: h^2/2); phi3 by its
    series below x = 0.5, where the closed form cancels."""
    if time_constant <= 0.0:
        return 0.5 * h * h
    x = h / time_constant
    if x < 0.5:  # phi3(x) = x^3/3! - x^4/4! + x^5/5! - ...
        term, total, k = x**3 / 6.0, 0.0, 3
        while abs(term) > 1e-18 * abs(total) or k < 6:
            total += term
            k += 1
            term *= -x / k
        return time_constant**2 * total
    return 0.5 * h * h - time_constant * h - time_constant**2 * math.expm1(-x)


def drive_characteristic_polynomial(kp: float, kv: float, ki: float, dt: float,
                                    filter_coefficient: float = 0.0, delay_ticks: int = 0,
                                    latency_fraction: float = 0.0,
                                    current_time_constant: float = 0.0) -> np.ndarray:
    """Coefficients in w = z - 1 (highest power first) of one joint's closed loop with the
    drive of the gain file: the CTC-linearised double integrator behind a first-order current
    loop (time constant T [s]) whose command arrives ``latency_fraction`` f in [0, 1] of a tick
    late (the first f dt of each tick still run the previous command), with the controller of
    ``characteristic_polynomial``.

    The plant's pulse transfer function (modified z-transform of the step response
    s(t) = t^2/2 - T t + T^2 (1 - e^{-t/T}); delta = (1 - f) dt, p = e^{-dt/T},
    q = e^{-delta/T}, X = delta^2/2 - T delta + T^2, X - T^2 q = T^2 phi3(delta / T)):
        P(z) = N(z) / (z (z-1)^2 (z-p)),
        N(z) = (z-p) [dt^2/2 (z+1) + dt (delta - T)(z-1)] + X (1-p) (z-1)^2
               + T^2 phi3 (z-1)^3,
    and 1 + P C z^-d = 0 times dt z^(d+1) (z-1)^3 (z-p)(z-a):
        dt z^(d+1) (z-1)^3 (z-p)(z-a) + N(z) [kp dt (z-a)(z-1) + kv (1-a)(z-1)^2 + ki dt^2 z (z-a)].
    With ki = 0 a factor (z-1) (the integral, never fed back) is divided out. Written in
    w = z - 1 (z-1 = w, z+1 = 2+w, z-a = (1-a)+w, z-p = (1-p)+w) the slow poles, which a high
    rate puts within 1e-6 of z = 1, are small roots of a polynomial whose low coefficients
    carry their digits. f = T = 0 is ``characteristic_polynomial`` times dt z^2 / 2. The C
    loader builds the same polynomial (gainfile.c, fb_joint_drive_stable)."""
    a, f, tc = filter_coefficient, min(max(latency_fraction, 0.0), 1.0), current_time_constant
    pm = np.polynomial.polynomial  # lowest power first inside
    delta = (1.0 - f) * dt
    one_minus_p = -math.expm1(-dt / tc) if tc > 0 else 1.0
    t2phi3 = _step_through_lag(delta, tc)
    x = 0.5 * delta * delta - tc * delta + tc * tc
    w, zp1, zma, zmp, z = [0.0, 1.0], [2.0, 1.0], [1.0 - a, 1.0], [one_minus_p, 1.0], [1.0, 1.0]
    inner = [dt * dt, 0.5 * dt * dt + dt * (delta - tc)]  # dt^2/2 (2+w) + dt (delta - T) w
    num = pm.polyadd(pm.polymul(zmp, inner),
                     [0.0, 0.0, x * one_minus_p, t2phi3])
    powers = 3 if ki > 0 else 2
    lhs = dt * pm.polymul(pm.polymul(pm.polypow(z, delay_ticks + 1), pm.polypow(w, powers)),
                          pm.polymul(zmp, zma))
    if ki > 0:
        fb = pm.polyadd(pm.polyadd(kp * dt * pm.polymul(zma, w), kv * (1.0 - a) * pm.polypow(w, 2)),
                        ki * dt**2 * pm.polymul(z, zma))
    else:
        fb = pm.polyadd(kp * dt * np.asarray(zma), kv * (1.0 - a) * np.asarray(w))
    return np.asarray(pm.polyadd(lhs, pm.polymul(num, fb)))[::-1]


def drive_decay_margin(kp: float, kv: float, ki: float, dt: float,
                       filter_coefficient: float = 0.0, delay_ticks: int = 0,
                       latency_fraction: float = 0.0, current_time_constant: float = 0.0,
                       min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> float:
    """max over the poles z = 1 + w of ``drive_characteristic_polynomial`` of
    (|z|^2 - 1) - (radius^2 - 1), radius = exp(-min_decay_rate dt): <= 0 iff every pole decays
    at least at min_decay_rate [1/s]. |z|^2 - 1 = 2 Re w + |w|^2 keeps the digits of the slow
    poles; the roots are np.roots' polished by Newton steps on the polynomial in w."""
    c = drive_characteristic_polynomial(kp, kv, ki, dt, filter_coefficient, delay_ticks,
                                        latency_fraction, current_time_constant)
    if not np.all(np.isfinite(c)):
        return math.inf
    roots = np.roots(c)
    dc = np.polyder(c)
    for _ in range(3):
        d = np.polyval(dc, roots)
        step = np.where(d != 0, np.polyval(c, roots) / np.where(d != 0, d, 1.0), 0.0)
        roots = roots - step
    return float(np.max(2.0 * roots.real + np.abs(roots) ** 2)
                 - math.expm1(-2.0 * min_decay_rate * dt))


def characteristic_polynomial_jnp(kp, kv, ki, dt: float, filter_coefficient: float = 0.0,
                                  delay_ticks: int = 0):
    """``characteristic_polynomial`` in jnp (jit, vmap, any backend); kp, kv, ki scalars."""
    a = filter_coefficient
    conv = jnp.convolve
    zm1, zma, zp1 = jnp.array([1.0, -1.0]), jnp.array([1.0, -a]), jnp.array([1.0, 1.0])
    zd = jnp.array([1.0] + [0.0] * delay_ticks)
    lhs = 2.0 * conv(conv(zd, conv(zm1, conv(zm1, zm1))), zma)
    fb = (kp * dt * conv(zma, zm1) + kv * (1.0 - a) * conv(zm1, zm1)
          + ki * dt**2 * conv(jnp.array([1.0, 0.0]), zma))  # each of degree 2
    rhs = dt * conv(zp1, fb)
    return lhs + jnp.pad(rhs, (lhs.shape[0] - rhs.shape[0], 0))


def schur_stable(coeffs, radius=1.0):
    """True iff every root of the polynomial (coefficients highest power first, jnp) lies
    strictly inside |z| < radius: the Schur-Cohn recursion (all reflection coefficients
    |c_0 / c_n| < 1 while the degree is lowered), arithmetic only, so it jits on any backend."""
    c = jnp.asarray(coeffs)
    n = c.shape[0] - 1
    c = c * radius ** jnp.arange(n, -1, -1, dtype=c.dtype)  # roots of p(r z) are roots / r
    ok = jnp.array(True)
    for _ in range(n):
        k = c[-1] / c[0]
        ok = ok & (jnp.abs(k) < 1.0) & jnp.isfinite(k)
        c = (c - k * c[::-1])[:-1]
    return ok


def sampled_data_stable_jnp(gains: Gains, config: ControllerConfig,
                            min_decay_rate: float = DEFAULT_MIN_DECAY_RATE):
    """``sampled_data_stable`` per joint as a traced bool (2,) (for losses and line searches
    inside jit); for ki > 0 (the tuner's region; ki = 0 puts a pole on z = 1: unstable)."""
    kp, kv, ki = (jnp.broadcast_to(getattr(gains, k), (2,)) for k in ("kp", "kv", "ki"))
    radius = max_spectral_radius(config, min_decay_rate)
    ok = (kp > 0) & (kv > 0) & (ki > 0) & (ki < kv * kp)
    schur = [schur_stable(characteristic_polynomial_jnp(kp[j], kv[j], ki[j], config.dt,
                                                        config.filter_coefficient,
                                                        config.delay_ticks), radius)
             for j in range(2)]
    return ok & jnp.stack(schur)


def _joint_matrix(kp, kv, ki, config: ControllerConfig, scale=1.0):
    a = closed_loop_matrix(scale * kp, scale * kv, scale * ki, config.dt,
                           config.filter_coefficient, config.delay_ticks, xp=np)
    if ki == 0:  # PD loop: the integral state is never fed back; drop its (z = 1) mode
        keep = [i for i in range(a.shape[0]) if i != 4]
        a = a[np.ix_(keep, keep)]
    return a


def spectral_radius(gains: Gains, config: ControllerConfig | None = None,
                    scale: float = 1.0) -> np.ndarray:
    """Largest |pole| of each joint's discrete closed loop, (2,); feedback scaled by ``scale``."""
    config = ControllerConfig() if config is None else config
    out = []
    for kp, kv, ki in zip(*_per_joint(gains)):
        if not (np.isfinite(kp) and np.isfinite(kv) and np.isfinite(ki)):
            out.append(np.inf)
            continue
        out.append(float(np.max(np.abs(np.linalg.eigvals(_joint_matrix(kp, kv, ki, config,
                                                                         scale))))))
    return np.asarray(out)


def max_spectral_radius(config: ControllerConfig,
                        min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> float:
    """The bound rho <= exp(-min_decay_rate dt) the sampled-data check asks for."""
    return math.exp(-min_decay_rate * config.dt)


def joints_stable(gains: Gains, config: ControllerConfig | None = None,
                  min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> np.ndarray:
    """Per joint (2,) bool: in the continuous region, and every discrete pole decays at least
    at ``min_decay_rate`` [1/s] (rho <= exp(-min_decay_rate dt)) at the controller's rate."""
    config = ControllerConfig() if config is None else config
    ok = _continuous_joints(gains)
    if ok.any():
        rho = spectral_radius(gains, config)
        ok &= rho <= max_spectral_radius(config, min_decay_rate)
    return ok


def joints_stable_with_drive(gains: Gains, config: ControllerConfig | None = None,
                             latency: float = 0.0, current_time_constant=0.0,
                             min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> np.ndarray:
    """``joints_stable`` with the drive of the gain file in each joint's loop: ``latency`` [s]
    from the encoder reading to the applied torque (at most one period: the fraction f of the
    tick of ``drive_characteristic_polynomial``) and the current loop's time constant [s]
    (scalar or per joint (2,)). A joint without either is ``joints_stable``'s check, to the
    bit; one with them is continuous-stable and ``drive_decay_margin`` <= 0."""
    config = ControllerConfig() if config is None else config
    tc = np.broadcast_to(np.asarray(current_time_constant, dtype=float), (2,))
    fraction = float(latency) / config.dt
    ok = joints_stable(gains, config, min_decay_rate)
    cont = _continuous_joints(gains)
    for j, (kp, kv, ki) in enumerate(zip(*_per_joint(gains))):
        if latency == 0.0 and tc[j] == 0.0:
            continue
        ok[j] = bool(cont[j]) and drive_decay_margin(
            kp, kv, ki, config.dt, config.filter_coefficient, config.delay_ticks, fraction,
            float(tc[j]), min_decay_rate) <= 0.0
    return ok


def sampled_data_stable(gains: Gains, config: ControllerConfig | None = None,
                        min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> bool:
    """True iff both joints pass ``joints_stable``."""
    return bool(np.all(joints_stable(gains, config, min_decay_rate)))


def gain_margin(kp: float, kv: float, ki: float, config: ControllerConfig,
                upper_limit: float = 1e3) -> tuple[float, float]:
    """(kappa_lo, kappa_hi): the range of a common factor on (kp, kv, ki) (for CTC: model
    inertia / true inertia) over which one joint's discrete loop stays stable (rho < 1).

    kappa_lo is found by bisection from below (it tends to the Routh ratio ki / (kv kp) at
    high rates); kappa_hi is capped at ``upper_limit``. (nan, nan) if unstable at kappa = 1.
    """
    g = Gains(kp=np.full(2, kp), kv=np.full(2, kv), ki=np.full(2, ki))

    def stable(s):
        return spectral_radius(g, config, s)[0] < 1.0

    if not stable(1.0):
        return math.nan, math.nan

    def bisect(lo, hi, lo_is_stable):  # geometric bisection on the stability boundary
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            if stable(mid) == lo_is_stable:
                lo = mid
            else:
                hi = mid
        return lo if lo_is_stable else hi

    hi = upper_limit if stable(upper_limit) else bisect(1.0, upper_limit, True)
    if ki == 0:
        lo = 0.0
    else:
        floor = 1e-12
        lo = floor if stable(floor) else bisect(floor, 1.0, False)
    return float(lo), float(hi)


def stability_margins(gains: Gains, config: ControllerConfig | None = None,
                      min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> dict:
    """JSON-ready report of both checks and the margins, per joint (lists of two)."""
    config = ControllerConfig() if config is None else config
    rho = spectral_radius(gains, config)
    rho_max = max_spectral_radius(config, min_decay_rate)
    margins = [gain_margin(kp, kv, ki, config) for kp, kv, ki in zip(*_per_joint(gains))]
    slowest = []
    for kp, kv, ki in zip(*_per_joint(gains)):
        poles = continuous_poles(kp, kv, ki)
        slowest.append(float(-np.max(poles.real)))
    with np.errstate(divide="ignore"):
        decay = (-np.log(rho) / config.dt).tolist()
    return {
        "continuous_stable": continuous_stable(gains),
        "routh_ratio": routh_ratio(gains).tolist(),
        "continuous_slowest_decay_per_s": slowest,
        "sampled_data_stable": sampled_data_stable(gains, config, min_decay_rate),
        "spectral_radius": rho.tolist(),
        "spectral_radius_bound": rho_max,
        "discrete_slowest_decay_per_s": decay,
        "min_decay_rate_per_s": min_decay_rate,
        "gain_margin": [list(m) for m in margins],
        "rate_hz": config.rate_hz,
        "velocity_cutoff_hz": config.velocity_cutoff_hz,
        "delay_ticks": config.delay_ticks,
    }


def check_gains(gains: Gains, configs, min_decay_rate: float = DEFAULT_MIN_DECAY_RATE) -> None:
    """Raise UnstableGainsError naming the first check the gains fail, for any of ``configs``
    (a ControllerConfig or a sequence of them, e.g. with and without the tick delay)."""
    configs = [configs] if isinstance(configs, ControllerConfig) else list(configs)
    if not continuous_stable(gains):
        raise UnstableGainsError(
            f"gains {Gains.to_dict(gains)} are outside the continuous stable region "
            "(kp, kv > 0, ki >= 0, kv kp > ki)")
    for cfg in configs:
        rho = spectral_radius(gains, cfg)
        bound = max_spectral_radius(cfg, min_decay_rate)
        if not np.all(rho <= bound):
            raise UnstableGainsError(
                f"gains {Gains.to_dict(gains)} fail the sampled-data check at {cfg.rate_hz:g} Hz "
                f"(delay {cfg.delay_ticks} tick): spectral radius {rho.tolist()} > {bound:.9f}")


# ---------------------------------------------------------------- parametrisation


@dataclasses.dataclass(frozen=True)
class GainBounds:
    """User bounds on each gain (same for both joints): (low, high) with 0 < low < high.

    max_routh_ratio: r < 1, the largest a0 / (a2 a1) that ``StableGainMap`` allows (with no
    decay margin: ki <= r kv kp; r is then also the lowest model/true inertia ratio that keeps
    the continuous loop stable).
    """

    kp: tuple = (1.0, 1.0e5)
    kv: tuple = (1.0, 1.0e3)
    ki: tuple = (1.0e-2, 1.0e6)
    max_routh_ratio: float = 0.5

    def __post_init__(self):
        for name in ("kp", "kv", "ki"):
            lo, hi = getattr(self, name)
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ValueError(f"GainBounds.{name}: need 0 < low < high < inf, got ({lo}, {hi})")
        if not 0 < self.max_routh_ratio < 1:
            raise ValueError(f"GainBounds.max_routh_ratio must be in (0, 1), got "
                             f"{self.max_routh_ratio}")

    def contains(self, gains: Gains) -> bool:
        kp, kv, ki = _per_joint(gains)
        inside = lambda x, b: np.all((x >= b[0] * (1 - 1e-9)) & (x <= b[1] * (1 + 1e-9)))  # noqa
        return bool(inside(kp, self.kp) and inside(kv, self.kv) and inside(ki, self.ki))


def _log_box(u, lo, hi):
    return jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * jax.nn.sigmoid(u))


def _log_box_inverse(x, lo, hi, eps=1e-12):
    f = (np.log(x) - np.log(lo)) / (np.log(hi) - np.log(lo))
    f = np.clip(f, eps, 1.0 - eps)
    return np.log(f) - np.log1p(-f)


@dataclasses.dataclass(frozen=True)
class StableGainMap:
    """u (6,) = (u_kp2, u_kp5, u_kv2, u_kv5, u_ki2, u_ki5) in R^6 -> Gains inside the bounds and
    inside the continuous region with decay margin sigma = ``decay_rate`` [1/s] (every root of
    s^3 + kv s^2 + kp s + ki has real part < -sigma), smooth in u.

    Shifting s = x - sigma gives x^3 + a2 x^2 + a1 x + a0 with a2 = kv - 3 sigma,
    a1 = kp - 2 kv sigma + 3 sigma^2, a0 = ki - L, L = kp sigma - kv sigma^2 + sigma^3; it is
    Hurwitz iff a2, a1, a0 > 0 and a0 < a2 a1 (Routh-Hurwitz). The map (log-scale boxes):

        kv in [kv_lo, kv_hi]
        kp in [max(kp_lo, 4 kv sigma), kp_hi]               (so a1 >= kp / 2 > 0)
        ki in [max(ki_lo, L), min(ki_hi, L + r a2 a1)]      (r = max_routh_ratio < 1)

    With sigma = 0 this is kp, kv, ki in their boxes and ki <= r kv kp.
    """

    bounds: GainBounds = GainBounds()
    decay_rate: float = 2.0 * DEFAULT_MIN_DECAY_RATE

    def __post_init__(self):
        b, sg = self.bounds, self.decay_rate
        if not (sg >= 0 and math.isfinite(sg)):
            raise ValueError(f"StableGainMap.decay_rate must be >= 0, got {sg}")
        if not b.kv[0] > 3.0 * sg:
            raise ValueError(f"GainBounds.kv low {b.kv[0]} must exceed 3 x decay rate {sg} 1/s")
        if not b.kp[1] > 4.0 * b.kv[1] * sg:
            raise ValueError(f"GainBounds.kp high {b.kp[1]} must exceed 4 x kv high x decay "
                             f"rate = {4.0 * b.kv[1] * sg}")
        if not b.ki[1] > b.kp[1] * sg:
            raise ValueError(f"GainBounds.ki high {b.ki[1]} must exceed kp high x decay rate = "
                             f"{b.kp[1] * sg}")
        smallest = b.max_routh_ratio * (b.kv[0] - 3.0 * sg) * 0.5 * b.kp[0]
        if not b.ki[0] < smallest:
            raise ValueError(f"GainBounds.ki low {b.ki[0]} must be below max_routh_ratio x "
                             f"(kv low - 3 decay rate) x kp low / 2 = {smallest}")

    def _kp_low(self, kv, xp):
        return xp.maximum(self.bounds.kp[0], 4.0 * kv * self.decay_rate)

    def _ki_range(self, kp, kv, xp):
        b, sg = self.bounds, self.decay_rate
        low = kp * sg - kv * sg**2 + sg**3
        a2a1 = (kv - 3.0 * sg) * (kp - 2.0 * kv * sg + 3.0 * sg**2)
        return (xp.maximum(b.ki[0], low),
                xp.minimum(b.ki[1], low + b.max_routh_ratio * a2a1))

    def to_gains(self, u) -> Gains:
        b = self.bounds
        kv = _log_box(u[2:4], b.kv[0], b.kv[1])
        kp = _log_box(u[0:2], self._kp_low(kv, jnp), b.kp[1])
        ki = _log_box(u[4:6], *self._ki_range(kp, kv, jnp))
        return Gains(kp=kp, kv=kv, ki=ki)

    def from_gains(self, gains: Gains) -> np.ndarray:
        """Inverse of to_gains; gains outside the map's range are first clipped into it."""
        b = self.bounds
        kp, kv, ki = _per_joint(gains)
        kv = np.clip(kv, b.kv[0], b.kv[1])
        kp_lo = self._kp_low(kv, np)
        kp = np.clip(kp, kp_lo, b.kp[1])
        ki_lo, ki_hi = self._ki_range(kp, kv, np)
        ki = np.clip(ki, ki_lo, ki_hi)
        return np.concatenate([_log_box_inverse(kp, kp_lo, b.kp[1]),
                               _log_box_inverse(kv, b.kv[0], b.kv[1]),
                               _log_box_inverse(ki, ki_lo, ki_hi)])
