"""From logged encoder angles and torques to identification samples.

Zero-phase low-pass filtering and differentiation (Butterworth ``filtfilt`` then central
differences, or Savitzky-Golay), the same filter on the torque (parallel filtering, so the
regressor and the torque see the same delay-free band), cut-off from the data or given,
rows near velocity reversals dropped (Coulomb friction is ill-defined there and the filtered
torque smears its jump), edges trimmed, and decimation.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.signal

FILTERS = ("butter", "savgol", "none")  # "none": noise-free or already filtered logs


def motion_bandwidth(theta, rate_hz: float, energy: float = 0.999) -> float:
    """Frequency [Hz] below which ``energy`` of the detrended angles' power lies (Welch)."""
    x = scipy.signal.detrend(np.asarray(theta, dtype=float), axis=0)
    nper = int(min(len(x), 8 * rate_hz))
    f, pxx = scipy.signal.welch(x, fs=rate_hz, nperseg=nper, axis=0)
    pxx = pxx.sum(axis=1)
    cum = np.cumsum(pxx) / max(pxx.sum(), 1e-300)
    return float(f[min(np.searchsorted(cum, energy), len(f) - 1)])


def choose_cutoff(theta, rate_hz: float) -> float:
    """Cut-off [Hz] from the data: ten times the motion's bandwidth (Gautier's rule of
    thumb), kept within [2 Hz, rate / 20]."""
    bw = motion_bandwidth(theta, rate_hz)
    return float(np.clip(10.0 * max(bw, 0.1), 2.0, rate_hz / 20.0))


def lowpass(x, cutoff_hz: float, rate_hz: float, order: int = 4):
    """Zero-phase Butterworth low-pass (filtfilt) along axis 0."""
    sos = scipy.signal.butter(order, cutoff_hz, fs=rate_hz, output="sos")
    return scipy.signal.sosfiltfilt(sos, np.asarray(x, dtype=float), axis=0)


def savgol_window(cutoff_hz: float, rate_hz: float, polyorder: int = 3) -> int:
    """Odd Savitzky-Golay window whose -3 dB frequency is about ``cutoff_hz``
    (Schafer's approximation f_c = (N + 1) / (3.2 L - 4.6) fs for polynomial order N)."""
    length = ((polyorder + 1) * rate_hz / cutoff_hz + 4.6) / 3.2
    n = max(int(round(length)), polyorder + 2)
    return n + 1 if n % 2 == 0 else n


def derivative(x, dt: float):
    """d/dt along axis 0 by fourth-order central differences (second order at the ends)."""
    x = np.asarray(x, dtype=float)
    d = np.gradient(x, dt, axis=0)
    d[2:-2] = (x[:-4] - 8.0 * x[1:-3] + 8.0 * x[3:-1] - x[4:]) / (12.0 * dt)
    return d


def differentiate(theta, rate_hz: float, cutoff_hz: float, method: str = "butter"):
    """(theta, omega, alpha) filtered, each like ``theta`` (T, 2) [rad, rad/s, rad/s^2]."""
    dt = 1.0 / rate_hz
    if method == "butter":
        th = lowpass(theta, cutoff_hz, rate_hz)
        w = derivative(th, dt)
        return th, w, derivative(w, dt)
    if method == "none":
        w = derivative(theta, dt)
        return np.asarray(theta, dtype=float), w, derivative(w, dt)
    if method == "savgol":
        n = savgol_window(cutoff_hz, rate_hz)
        return tuple(scipy.signal.savgol_filter(theta, n, 3, deriv=d, delta=dt, axis=0)
                     for d in (0, 1, 2))
    raise ValueError(f"unknown filter {method!r} (choose from {FILTERS})")


def smooth(x, rate_hz: float, cutoff_hz: float, method: str = "butter"):
    """The zero-phase filter of ``differentiate`` applied to another signal (the torque)."""
    if method == "butter":
        return lowpass(x, cutoff_hz, rate_hz)
    if method == "none":
        return np.asarray(x, dtype=float)
    return scipy.signal.savgol_filter(x, savgol_window(cutoff_hz, rate_hz), 3, axis=0)


def reversal_mask(omega, guard: int, min_speed: float):
    """(T, 2) bool, False for joint rows within ``guard`` samples of a velocity sign change
    or slower than ``min_speed`` [rad/s]."""
    omega = np.asarray(omega)
    keep = np.abs(omega) >= min_speed
    for j in range(omega.shape[1]):
        flips = np.flatnonzero(np.signbit(omega[1:, j]) != np.signbit(omega[:-1, j]))
        near = np.zeros(len(omega), bool)
        for k in flips:
            near[max(0, k - guard):k + guard + 2] = True
        keep[:, j] &= ~near
    return keep


@dataclasses.dataclass(frozen=True)
class Samples:
    """Identification samples of one log, after filtering, trimming and decimation.

    t (N,) [s]; theta, omega, alpha, tau (N, 2) (filtered); keep (N, 2) bool: joint rows
    used for identification; cutoff_hz, filter, decimation as applied; path of the log;
    reference: the logged (theta_ref, omega_ref, alpha_ref) at the samples, each (N, 2), or
    None. ``preprocess_chunks`` yields pieces of it (consecutive samples of one log).
    """

    path: str
    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    tau: np.ndarray
    keep: np.ndarray
    cutoff_hz: float
    filter: str
    decimation: int
    reference: tuple | None = None


def concat_samples(pieces) -> Samples:
    """One ``Samples`` of consecutive pieces of a log (``preprocess_chunks``)."""
    first = pieces[0]
    cat = lambda name: np.concatenate([getattr(p, name) for p in pieces])  # noqa: E731
    ref = (None if first.reference is None else
           tuple(np.concatenate([p.reference[i] for p in pieces]) for i in range(3)))
    return dataclasses.replace(first, t=cat("t"), theta=cat("theta"), omega=cat("omega"),
                               alpha=cat("alpha"), tau=cat("tau"), keep=cat("keep"),
                               reference=ref)


TORQUE_TIMING = ("zoh", "sample")


def torque_shift(rate_hz: float, torque_timing: str, delay_s: float = 0.0) -> float:
    """How much later [s] the logged torque acts than its time stamp: half a tick for a
    command held over the tick ("zoh"), none for a sampled torque ("sample"), plus the
    drive latency ``delay_s``."""
    if torque_timing not in TORQUE_TIMING:
        raise ValueError(f"torque_timing must be one of {TORQUE_TIMING}, got {torque_timing!r}")
    return (0.5 / rate_hz if torque_timing == "zoh" else 0.0) + float(delay_s)


def aligned_torque(t_log, tau_filtered, shift_s: float, t):
    """The filtered logged torque (T, 2) that acts at the times ``t`` (N,) [s]: its value at
    t - shift_s, linearly interpolated (the filtered signal is smooth on the tick scale),
    held at the ends. (N, 2)."""
    tq = np.asarray(t, dtype=float) - shift_s
    return np.stack([np.interp(tq, t_log, tau_filtered[:, j]) for j in range(2)], axis=1)


def decimation_step(rate_hz: float, cutoff_hz: float) -> int:
    """``preprocess``'s default decimation: about four samples per cut-off period."""
    return max(1, int(rate_hz / (4.0 * cutoff_hz)))


def filter_margin(cutoff_hz: float, rate_hz: float, method: str = "butter") -> int:
    """Rows a window of the log must reach past the rows it yields for their filtered values,
    derivatives, reversal mask and aligned torque to equal the whole log's: the filter's
    settling (Butterworth: its slowest pole decayed to 1e-16, sosfiltfilt's transient from
    the window's ends, plus its edge padding; Savitzky-Golay: half its window), the reversal
    guard, the derivative stencils and the torque's shift (up to ten ticks)."""
    if method == "butter":
        sos = scipy.signal.butter(4, cutoff_hz, fs=rate_hz, output="sos")
        rho = max(float(np.max(np.abs(np.roots(s[3:])))) for s in sos)
        settle = int(np.ceil(np.log(1e-16) / np.log(rho))) + 3 * (2 * len(sos) + 1)
    elif method == "savgol":
        settle = savgol_window(cutoff_hz, rate_hz) // 2 + 1
    else:
        settle = 0
    return settle + int(np.ceil(rate_hz / cutoff_hz)) + 16


def _log_chunks(log):
    """A ``Log``'s rows as one chunk, or a ``logio.LogFile``'s chunk by chunk (dicts of t and
    the (T, 2) fields)."""
    if hasattr(log, "chunks"):
        yield from log.chunks()
        return
    yield {k: v for k, v in (("t", log.t), ("theta", log.theta), ("tau", log.tau),
                             ("theta_ref", log.theta_ref), ("omega_ref", log.omega_ref),
                             ("alpha_ref", log.alpha_ref)) if v is not None}


def _windows(chunks, n: int, core: int, margin: int):
    """Yield (lo, core_lo, core_hi, rows) over consecutive cores [core_lo, core_hi) of ``core``
    rows covering [0, n): rows holds the rows [lo, hi) = the core widened by ``margin`` each
    side (within the log); only one window's rows are held at a time."""
    buf, buf_lo, core_lo = None, 0, 0
    for piece in chunks:
        buf = piece if buf is None else {k: np.concatenate([buf[k], v]) for k, v in piece.items()}
        buf_hi = buf_lo + len(buf["t"])
        while core_lo < n and buf_hi >= min(core_lo + core + margin, n):
            core_hi = min(core_lo + core, n)
            lo, hi = max(core_lo - margin, 0), min(core_hi + margin, n)
            yield lo, core_lo, core_hi, {k: v[lo - buf_lo:hi - buf_lo] for k, v in buf.items()}
            core_lo = core_hi
            cut = max(core_lo - margin, 0) - buf_lo
            if cut > 0:
                buf = {k: v[cut:].copy() for k, v in buf.items()}
                buf_lo += cut


def preprocess_chunks(log, cutoff_hz: float | None = None, method: str = "butter",
                      decimation: int | None = None, reversal_speed: float = 0.05,
                      drop_reversals: bool = True, torque_timing: str = "zoh",
                      torque_delay_s: float = 0.0, window_rows: int | None = None,
                      track_rows: int = 0):
    """``preprocess`` of a ``Log`` or a ``logio.LogFile``, a window of rows at a time.

    Yields (Samples piece, track): the pieces are consecutive samples of the log (what
    ``preprocess`` returns, cut into pieces: equal to it to rounding, ``filter_margin``);
    track: (t (k,) [s], filtered torque (k, 2) [N m]) at the log's rate, of the piece's rows
    below ``track_rows`` (what ``drive.TorqueRows`` re-aligns), else None. window_rows: rows
    filtered at a time (rounded up to a multiple of the decimation; None: the whole log in
    one window), each widened by ``filter_margin`` each side. cutoff_hz None: chosen from
    the angles of a ``Log``; a ``LogFile`` (not held in memory) needs it given (the pipeline
    chooses it on the logs' first rows).
    """
    if torque_timing not in TORQUE_TIMING:
        raise ValueError(f"torque_timing must be one of {TORQUE_TIMING}, got {torque_timing!r}")
    rate, n = log.rate_hz, log.n
    if cutoff_hz is None and not hasattr(log, "theta"):
        raise ValueError("preprocess of a LogFile needs cutoff_hz (choose_cutoff on its "
                         "first rows)")
    fc = choose_cutoff(log.theta, rate) if cutoff_hz is None else float(cutoff_hz)
    if not 0 < fc < rate / 2:
        raise ValueError(f"cut-off {fc} Hz must be in (0, {rate / 2}) Hz for a {rate:g} Hz log")
    step = decimation_step(rate, fc) if decimation is None else int(decimation)
    if step < 1:
        raise ValueError(f"decimation must be >= 1, got {decimation}")
    guard = int(np.ceil(rate / fc))
    edge = min(int(np.ceil(2.0 * rate / fc)), n // 4)
    shift = torque_shift(rate, torque_timing, torque_delay_s)
    core = n if window_rows is None else max(1, -(-int(window_rows) // step)) * step
    margin = filter_margin(fc, rate, method) if core < n else 0
    for lo, core_lo, core_hi, rows in _windows(_log_chunks(log), n, core, margin):
        th, w, a = differentiate(rows["theta"], rate, fc, method)
        keep = (reversal_mask(w, guard, reversal_speed) if drop_reversals
                else np.ones_like(w, dtype=bool))
        c0, c1 = core_lo - lo, core_hi - lo
        idx = np.arange(core_lo, core_hi)
        keep = keep[c0:c1]
        keep[(idx < edge) | (idx >= n - edge)] = False
        # copies of the decimated rows (slices would be views that keep the window alive),
        # taken before the torque is filtered so the two passes over the window do not overlap
        start = c0 + (-core_lo) % step
        pick = slice(start, c1, step)
        t, th, w, a = (np.array(x[pick]) for x in (rows["t"], th, w, a))
        keep = np.array(keep[start - c0::step])
        ref = (tuple(np.array(rows[f][pick]) for f in ("theta_ref", "omega_ref", "alpha_ref"))
               if all(f in rows for f in ("theta_ref", "omega_ref", "alpha_ref")) else None)
        tau_f = smooth(rows["tau"], rate, fc, method)
        tau = aligned_torque(rows["t"], tau_f, shift, t)
        track = None
        if core_lo < track_rows:
            stop = min(c1, track_rows - lo)
            track = (np.array(rows["t"][c0:stop]), np.array(tau_f[c0:stop]))
        yield Samples(path=log.path, t=t, theta=th, omega=w, alpha=a, tau=tau, keep=keep,
                      cutoff_hz=fc, filter=method, decimation=step, reference=ref), track


def preprocess(log, cutoff_hz: float | None = None, method: str = "butter",
               decimation: int | None = None, reversal_speed: float = 0.05,
               drop_reversals: bool = True, torque_timing: str = "zoh",
               torque_delay_s: float = 0.0, window_rows: int | None = None) -> Samples:
    """Filter, differentiate, trim and decimate one ``Log`` (or ``logio.LogFile``).

    cutoff_hz: None chooses it from a ``Log``'s angles (``choose_cutoff``); decimation: None keeps
    about four samples per cut-off period (the filtered signal carries nothing faster);
    reversal_speed [rad/s]: rows slower than this, or within one cut-off period of a
    velocity reversal, are marked keep = False. torque_timing: "zoh" (a command held over
    the tick [t_k, t_k+1), as the controller applies it: its filtered value is moved back
    half a tick to t_k) or "sample" (the torque at t_k itself). torque_delay_s: a drive
    latency [s] on top of that (the logged command acts that much later; see ``drive``).
    window_rows: see ``preprocess_chunks`` (None: the whole log at once).
    """
    return concat_samples([s for s, _ in preprocess_chunks(
        log, cutoff_hz, method, decimation, reversal_speed, drop_reversals, torque_timing,
        torque_delay_s, window_rows)])
