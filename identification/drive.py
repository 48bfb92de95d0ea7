"""What the logs tell about the drives: the latency from encoder reading to applied torque.

A drive that applies the logged command ``latency`` seconds after its time stamp (on top of
the half tick a command held over the tick adds) makes the measured torque lag the torque
the motion needs. The inverse model is linear in the inertia and friction parameters but
not in the latency, so ``estimate_latency`` profiles it out: for each candidate latency the
torque is re-sampled (the filtered signal is smooth on the tick scale), the weighted LS fit
of the base parameters redone by one projection (the regressor does not change), and the
residual sum minimised over the latency (grid, then a parabola through the best three
points). Its uncertainty: the residual's curvature (LS theory) and the leave-one-log-out
spread (jackknife), the larger of the two. The latency counts as identified when the 95 %
interval is narrower than ``IDENTIFIED_HALF_WIDTH`` ticks either side and the minimum lies
inside the searched range.

Logged motor angles and commanded torques of a rigid-model fit do not tell the other drive
quantities (``NOT_IDENTIFIED``); a first-order current loop of time constant T_c lags like
a latency of T_c at frequencies well below 1 / (2 pi T_c), so the latency estimate includes
it. ``resonance_excitation`` gives a chirp to add to one motor's command while the position
loop holds a configuration; ``resonance_from_response`` finds the first transmission
resonance in the motor encoder's response to it (tests/test_identification_resonance.py:
within 5 % of the linear model's on MuJoCo's compliant-drive robot).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fivebar_jax.identification import estimators as est_mod
from fivebar_jax.identification import preprocess as pre
from fivebar_jax.identification import regressor as reg

IDENTIFIED_HALF_WIDTH = 0.25  # ticks: the 95 % half-width below which the latency counts
Z95 = 1.959963984540054

NOT_IDENTIFIED = {
    "transmission_stiffness": "the logs hold the motor-side encoder and the commanded torque "
                              "only; the gear's deflection needs a link-side measurement or a "
                              "resonance test (see resonance_excitation)",
    "transmission_damping": "as the stiffness: no link-side measurement",
    "backlash": "a dead band between motor and link shows only at the link side or at torque "
                "reversals under a resonance test",
    "current_loop_time_constant": "at the logged motion's frequencies a first-order current "
                                  "loop lags like a delay of its time constant; it is "
                                  "contained in latency_s and not told apart from it",
}


@dataclasses.dataclass(frozen=True)
class LatencyEstimate:
    """latency_s [s] (None when not identified), std_s (curvature), jackknife_std_s,
    ci95_s, identified, reason (why not, or notes), rss_ratio (least-squares residual at
    the estimate / at zero latency)."""

    latency_s: float | None
    estimate_s: float
    std_s: float
    jackknife_std_s: float
    ci95_s: tuple
    identified: bool
    reason: str
    rss_ratio: float

    def to_dict(self) -> dict:
        return {"latency_s": self.latency_s, "estimate_s": self.estimate_s,
                "std_s": self.std_s, "jackknife_std_s": self.jackknife_std_s,
                "ci95_s": list(self.ci95_s), "identified": self.identified,
                "reason": self.reason, "rss_ratio_vs_zero_latency": self.rss_ratio,
                "not_identified": [{"quantity": k, "why": v} for k, v in NOT_IDENTIFIED.items()]}


class TorqueRows:
    """The IDIM right-hand side as a function of the latency: rows of the aligned, filtered
    torque in ``eq``'s order (every sample's kept joints), minus what the latency-free
    equations subtracted (the Stribeck part).

    tracks: per log (t (T,) [s], filtered torque (T, 2) [N m]) at the log's rate, covering
    its samples (``preprocess.preprocess_chunks``' tracks)."""

    def __init__(self, tracks, samples, eq, torque_timing: str):
        self.tracks, self.samples = tracks, samples
        self.timing = torque_timing
        self.offset = self._raw(0.0) - eq.y  # what the equations subtracted

    def _raw(self, delay_s):
        out = []
        for (t, f), s in zip(self.tracks, self.samples):
            shift = pre.torque_shift(1.0 / float(t[1] - t[0]), self.timing, delay_s)
            out.append(pre.aligned_torque(t, f, shift, s.t)[s.keep])
        return np.concatenate(out)

    def __call__(self, delay_s: float):
        return self._raw(delay_s) - self.offset


def _reference_instruments(samples, template, base, weights, p0):
    """Instruments (n, r + 1): the weighted base regressor along each log's reference at the
    kept samples, and the rate of the torque it predicts with base values ``p0`` (finite
    differences over the decimated samples), in the equations' row order; weights (n,)."""
    cols, rates = [], []
    for s in samples:
        th, w, a = s.reference
        y = base.columns(reg.regressor_rows(template, th, w, a))  # (N, 2, r)
        rate = np.gradient(y @ p0, s.t, axis=0)  # (N, 2)
        cols.append(y[s.keep])
        rates.append(rate[s.keep])
    return np.column_stack([np.concatenate(cols) * weights[:, None],
                            np.concatenate(rates) * weights])
def _iv_solve(z, x, y):
    """Instrumental-variable solution of y = x theta + e with instruments z (n, k), k =
    x's columns: theta (k,), and its covariance sigma^2 (Z'X)^-1 Z'Z (X'Z)^-1."""
    zx = z.T @ x
    theta = np.linalg.solve(zx, z.T @ y)
    e = y - x @ theta
    s2 = float(e @ e) / max(len(y) - x.shape[1], 1)
    inv = np.linalg.inv(zx)
    return theta, s2 * inv @ (z.T @ z) @ inv.T


def estimate_latency(samples, tracks, eq, base, weights, template,
                     torque_timing: str = "zoh", iterations: int = 4,
                     groups=None) -> LatencyEstimate:
    """Estimate the drive latency with the inertia and friction parameters.

    The model y(d) = Y p with y(d) the aligned torque at latency d is linearised about the
    current d: y(d_k) = Y p + delta * f'(d_k) (f' the filtered torque's rate), and solved for
    (p, delta) by instrumental variables: the regressor along the logged reference and the
    rate of the torque that reference needs. The logged command is not independent of the
    torque noise the drives add (the loop reacts to it), which biases a least-squares
    latency by up to a tick; the reference is. A few Gauss-Newton passes, then the
    leave-one-log-out spread at the last linearisation. Logs without the reference columns
    give an estimate from least squares, reported but not used.

    samples: each log's ``Samples`` (built at zero latency; with the reference, if logged),
    or its first samples (the pipeline bounds them); tracks: each log's filtered torque at
    its rate over those samples (``TorqueRows``); eq: ``estimators.equations`` of the
    samples; weights (2,): the WLS weight of each joint's rows; template: the params the
    regressor uses."""
    try:
        return _estimate_latency(samples, tracks, eq, base, weights, template, torque_timing,
                                 iterations, groups)
    except np.linalg.LinAlgError:  # e.g. a log that starts with minutes at rest
        return LatencyEstimate(latency_s=None, estimate_s=0.0, std_s=float("inf"),
                               jackknife_std_s=float("inf"),
                               ci95_s=(float("-inf"), float("inf")), identified=False,
                               reason="too few usable rows among the logs' first samples for "
                                      "a latency estimate (singular); not used",
                               rss_ratio=1.0)


def _estimate_latency(samples, tracks, eq, base, weights, template, torque_timing,
                      iterations, groups) -> LatencyEstimate:
    dt = 1.0 / (1.0 / float(tracks[0][0][1] - tracks[0][0][0]))  # 1 / the log's rate_hz
    rows = TorqueRows(tracks, samples, eq, torque_timing)
    weights = np.asarray(weights)[eq.joint]
    yb = base.columns(eq.Y) * weights[:, None]
    p0 = np.linalg.lstsq(yb, eq.y * weights, rcond=None)[0]
    have_ref = all(s.reference is not None for s in samples)
    if have_ref:
        z = _reference_instruments(samples, template, base, weights, p0)
    d = 0.0
    for _ in range(iterations):
        target = rows(d) * weights
        # rows(d + e) = rows(d) - e * rate: the aligned torque's rate (a later drive shows older torque)
        rate = (rows(d - 0.5 * dt) - rows(d + 0.5 * dt)) / dt * weights
        x = np.column_stack([yb, rate])
        theta, cov = _iv_solve(z if have_ref else x, x, target)
        d += float(theta[-1])
        if not (abs(d) < 10 * dt):
            break
    groups = est_mod.fold_groups(eq) if groups is None else np.asarray(groups)
    labels = np.unique(groups)
    folds = []
    inst = z if have_ref else x
    for g in labels:
        keep = groups != g
        folds.append(d - theta[-1] + _iv_solve(inst[keep], x[keep], target[keep])[0][-1])
    folds = np.asarray(folds)
    m = len(labels)
    jack = float(np.sqrt((m - 1) / m * np.sum((folds - folds.mean()) ** 2))) if m > 1 else np.inf
    std = float(np.sqrt(cov[-1, -1]))
    half = Z95 * max(std, jack)
    finite = abs(d) < 10 * dt
    identified = bool(have_ref and finite and half < IDENTIFIED_HALF_WIDTH * dt)
    if not have_ref:
        reason = ("the logs have no reference columns: a least-squares latency is biased by "
                  "the loop's response to torque noise; not used")
    elif not finite:
        reason = "the estimate did not settle within 10 ticks"
    elif not identified:
        reason = (f"95 % interval +-{half / dt:.2g} ticks is wider than "
                  f"+-{IDENTIFIED_HALF_WIDTH:g} tick (too little torque variation)")
    elif d + half < 0:
        reason = ("negative: the logged torque leads the motion; check the torque timing "
                  f"(--torque-timing {'sample' if torque_timing == 'zoh' else 'zoh'}?)")
    else:
        reason = "instrumental variables on the reference"
    yb_res = lambda v: v - yb @ np.linalg.lstsq(yb, v, rcond=None)[0]  # noqa: E731
    rss0 = float(np.sum(yb_res(rows(0.0) * weights) ** 2))
    rss = float(np.sum(yb_res(rows(d) * weights) ** 2)) if finite else np.inf
    return LatencyEstimate(latency_s=float(d) if identified else None, estimate_s=float(d),
                           std_s=std, jackknife_std_s=jack,
                           ci95_s=(float(d - half), float(d + half)), identified=identified,
                           reason=reason, rss_ratio=rss / rss0 if rss0 > 0 else 1.0)


def resonance_excitation(rate_hz: float = 1000.0, duration_s: float = 4.0,
                         f0_hz: float = 2.0, f1_hz: float | None = None,
                         amplitude_nm: float = 0.05, joint: int = 0):
    """A logarithmic torque chirp to add, at standstill about a configuration held by the
    position loop, to one motor's command, for finding the first transmission resonance
    (the peak of the link-side / motor-side response ratio).

    Returns (t (N,) [s], tau (N, 2) [N m]): the chirp on ``joint`` (0: joint 2, 1: joint 5)
    from f0_hz to f1_hz (default rate / 4), tapered over its first and last 5 %."""
    import scipy.signal

    f1 = rate_hz / 4.0 if f1_hz is None else float(f1_hz)
    if not 0 < f0_hz < f1 < rate_hz / 2:
        raise ValueError(f"chirp needs 0 < f0 < f1 < rate / 2, got {f0_hz}, {f1}, {rate_hz}")
    t = np.arange(int(round(duration_s * rate_hz))) / rate_hz
    x = scipy.signal.chirp(t, f0_hz, t[-1], f1, method="logarithmic")
    taper = scipy.signal.windows.tukey(len(t), 0.1)
    tau = np.zeros((len(t), 2))
    tau[:, joint] = amplitude_nm * taper * x
    return t, tau


def resonance_from_response(excitation, theta_motor, rate_hz: float, f_range=(20.0, None),
                            segment_s: float = 1.0, min_coherence: float = 0.5) -> dict:
    """The first transmission resonance from a run of ``resonance_excitation`` on one joint:
    the peak of the motor-side accelerance |omega^2 Theta(f) / E(f)| from the excitation to
    the motor's encoder (Welch's H1 estimate, ``scipy.signal.csd`` over ``welch``), which a
    two-inertia drive has at sqrt(stiffness (1 / J_motor + 1 / J_link)) / (2 pi).

    excitation (N,) [N m]: the torque added to the command (the chirp itself: the whole
    command would not do, the position loop feeds the encoder's quantisation back into it,
    which makes it correlate with the angle); theta_motor (N,) [rad]: that motor's encoder
    angle. Above the position loop's band the response is the drive's own. f_range [Hz]:
    where to look (default from 20 Hz to rate / 4, the default chirp's end: where the chirp
    has no power the ratio is noise); only bins whose coherence reaches ``min_coherence``
    count (the encoder's quantisation swamps a weak response). Returns {"frequency_hz",
    "peak_accelerance" [rad/s^2 per N m], "coherence" at the peak}.
    """
    import scipy.signal

    tau = scipy.signal.detrend(np.asarray(excitation, dtype=float))
    theta = scipy.signal.detrend(np.asarray(theta_motor, dtype=float))
    nper = int(min(len(tau), round(segment_s * rate_hz)))
    f, p_xy = scipy.signal.csd(tau, theta, fs=rate_hz, nperseg=nper)
    _, p_xx = scipy.signal.welch(tau, fs=rate_hz, nperseg=nper)
    _, coh = scipy.signal.coherence(tau, theta, fs=rate_hz, nperseg=nper)
    accel = np.abs(p_xy / np.maximum(p_xx, 1e-300)) * (2.0 * np.pi * f) ** 2
    lo, hi = f_range[0], rate_hz / 4.0 if f_range[1] is None else f_range[1]
    band = (f >= lo) & (f <= hi) & (coh >= min_coherence)
    if not band.any():
        raise ValueError(f"no coherent frequency bin in {lo}-{hi} Hz; a larger chirp "
                         "amplitude, a longer run or a wider range")
    k = np.flatnonzero(band)[np.argmax(accel[band])]
    # a parabola through the peak bin and its neighbours (log magnitude) refines the bin
    freq = float(f[k])
    if 0 < k < len(f) - 1:
        y0, y1, y2 = np.log(accel[k - 1:k + 2])
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            freq += float(0.5 * (y0 - y2) / den * (f[1] - f[0]))
    return {"frequency_hz": freq, "peak_accelerance": float(accel[k]),
            "coherence": float(coh[k])}
