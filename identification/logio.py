"""Read and validate logged runs (the CSV contract of ``fivebar_jax.io.log_csv``).

``read_log(path, params)`` returns a ``Log`` or raises ``LogError`` with a one-line reason;
``validate_log`` returns every problem found, one line each. Checks: malformed CSV, missing or
duplicated columns, NaN/inf, non-increasing or irregular time, too few samples, angles or
rates out of physical range (degrees given as radians), unassemblable or singular
configurations, torque (or current) beyond the actuator's limit, a sidecar that disagrees.

Timing: in lenient mode (default) small jitter of the time stamps (every step within
``JITTER_TOLERANCE`` of the median step) is resampled onto the uniform grid by linear
interpolation; ``strict=True`` rejects any step more than ``STRICT_TOLERANCE`` off.
Motor currents ``i2``/``i5`` are converted to joint torque with the actuator data of
``params`` (torque constant x gear ratio x efficiency).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.model import kinematics as kin
from fivebar_jax.io.log_csv import ALL_COLUMNS, REQUIRED_COLUMNS, sidecar_path
from fivebar_jax.model.params import FiveBarParams

MIN_SAMPLES = 200  # fewer samples than this cannot excite 15 base parameters
STRICT_TOLERANCE = 1e-3  # relative deviation of a time step allowed in strict mode
JITTER_TOLERANCE = 0.25  # relative deviation resampled in lenient mode; beyond: rejected
MAX_ANGLE = 2.0 * np.pi + 0.5  # |theta| [rad] beyond this: not radians
MAX_RATE = 100.0  # |omega| [rad/s] beyond this: not a 66:1 geared joint in rad/s
SINGULARITY_MARGIN = 0.02  # |sin| measure below which a configuration counts as singular
TORQUE_TOLERANCE = 1.02  # logged torque may exceed the limit by 2 % (rounding, current noise)


class LogError(ValueError):
    """A log that cannot be used; the message is one line naming the file and the problem."""


@dataclasses.dataclass(frozen=True)
class Log:
    """One validated run. t (T,) [s] uniform; theta, tau (T, 2) [rad, N m]; optional
    omega, theta_ref, omega_ref, alpha_ref (T, 2) or None; metadata: the sidecar (or {});
    notes: what was done to it (e.g. resampled)."""

    path: str
    t: np.ndarray
    theta: np.ndarray
    tau: np.ndarray
    omega: np.ndarray | None
    theta_ref: np.ndarray | None
    omega_ref: np.ndarray | None
    alpha_ref: np.ndarray | None
    metadata: dict
    notes: tuple = ()

    @property
    def rate_hz(self) -> float:
        return 1.0 / float(self.t[1] - self.t[0])

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def reference(self):
        """(theta_ref, omega_ref, alpha_ref) or None when the log has no complete reference."""
        if self.theta_ref is None or self.omega_ref is None or self.alpha_ref is None:
            return None
        return self.theta_ref, self.omega_ref, self.alpha_ref


def _parse_csv(path):
    """-> (names, data (T, C), line numbers (T,)) or raise LogError."""
    try:
        with open(path, newline="") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise LogError(f"{path}: malformed CSV: not a text file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a folder, not a log CSV") from None
    rows, numbers, header = [], [], None
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = [x.strip() for x in s.split(",")]
        if header is None:
            header = (lineno, fields)
            continue
        rows.append(fields)
        numbers.append(lineno)
    if header is None:
        raise LogError(f"{path}: malformed CSV: no header row")
    names = header[1]
    if any(not n for n in names):
        raise LogError(f"{path}: malformed CSV: empty column name in the header "
                       f"(line {header[0]})")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise LogError(f"{path}: duplicated column(s) {dup}")
    for fields, lineno in zip(rows, numbers):
        if len(fields) != len(names):
            raise LogError(f"{path}: malformed CSV: line {lineno} has {len(fields)} fields, "
                           f"the header has {len(names)}")
    try:
        data = np.array(rows, dtype=float).reshape(len(rows), len(names))
    except ValueError:
        for fields, lineno in zip(rows, numbers):
            for name, x in zip(names, fields):
                try:
                    float(x)
                except ValueError:
                    raise LogError(f"{path}: malformed CSV: line {lineno}, column {name}: "
                                   f"{x!r} is not a number") from None
        raise
    return names, data, np.asarray(numbers)


def _read_sidecar(path):
    side = sidecar_path(path)
    if not os.path.exists(side) or os.path.abspath(side) == os.path.abspath(path):
        return {}
    try:
        with open(side) as f:
            meta = json.load(f)
    except json.JSONDecodeError as exc:
        raise LogError(f"{side}: malformed JSON sidecar: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(meta, dict):
        raise LogError(f"{side}: sidecar must be a JSON object")
    return meta


@jax.jit
def _measures(p, th):
    s = kin.singularity_measures(p, th)
    return s.type1, s.type2


def _resample(t, data, step):
    """Linear interpolation of each column of data (T, C) onto t0 + k step."""
    n = int(np.floor((t[-1] - t[0]) / step + 1e-9)) + 1
    grid = t[0] + step * np.arange(n)
    return grid, np.column_stack([np.interp(grid, t, data[:, c]) for c in range(data.shape[1])])


def validate_log(path, params: FiveBarParams, strict: bool = False,
                 min_samples: int = MIN_SAMPLES):
    """Check one log. Returns (Log or None, problems): problems is a list of one-line
    reasons (empty when the log is usable)."""
    path = str(path)
    try:
        names, data, lines = _parse_csv(path)
        meta = _read_sidecar(path)
    except LogError as exc:
        return None, [str(exc).split(": ", 1)[1] if str(exc).startswith(path) else str(exc)]
    problems = []
    col = {n: i for i, n in enumerate(names)}
    have_tau = "tau2" in col and "tau5" in col
    have_i = "i2" in col and "i5" in col
    missing = [c for c in ("t", "theta2", "theta5") if c not in col]
    if not (have_tau or have_i):
        missing += [c for c in ("tau2", "tau5") if c not in col]
    if missing:
        return None, [f"missing required column(s) {missing} (need {list(REQUIRED_COLUMNS)}; "
                      "i2/i5 may replace tau2/tau5)"]
    unknown = [n for n in names if n not in ALL_COLUMNS]
    if unknown:
        problems.append(f"unknown column(s) {unknown} (allowed: {list(ALL_COLUMNS)})")
    if len(data) < min_samples:
        problems.append(f"too few samples: {len(data)} rows, need at least {min_samples}")
        return None, problems
    finite = np.isfinite(data)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        problems.append(f"NaN or inf in column {names[c]} at line {lines[r]} "
                        f"({int((~finite).sum())} non-finite values)")
        return None, problems

    t = data[:, col["t"]]
    dt = np.diff(t)
    if np.any(dt <= 0):
        r = int(np.flatnonzero(dt <= 0)[0])
        problems.append(f"time is not increasing at line {lines[r + 1]} "
                        f"(t = {t[r + 1]:.6g} s after {t[r]:.6g} s)")
        return None, problems
    step = float((t[-1] - t[0]) / (len(t) - 1))  # mean step: robust to jitter
    rate = 1.0 / step
    dev = np.abs(dt - step) / step
    resampled = False
    worst = int(np.argmax(dev))
    if dev[worst] > (STRICT_TOLERANCE if strict else JITTER_TOLERANCE):
        how = ("strict mode; leave out --strict to resample small jitter" if strict
               and dev[worst] <= JITTER_TOLERANCE else "too large to resample")
        problems.append(f"irregular time: step of {dt[worst] * 1e3:.4g} ms at line "
                        f"{lines[worst + 1]}, the mean step is {step * 1e3:.4g} ms ({how})")
        return None, problems
    if dev[worst] > STRICT_TOLERANCE:
        resampled = True
    side_rate = meta.get("rate_hz")
    if side_rate is not None:
        try:
            side_rate = float(side_rate)
        except (TypeError, ValueError):
            side_rate = float("nan")
        if not (abs(side_rate - rate) <= 0.01 * rate):
            problems.append(f"sidecar rate_hz {meta.get('rate_hz')} disagrees with the time "
                            f"column ({rate:.6g} Hz)")

    def cols(a, b):
        return data[:, [col[a], col[b]]] if a in col and b in col else None

    theta = cols("theta2", "theta5")
    omega = cols("omega2", "omega5")
    refs = [cols(f"{q}2_ref", f"{q}5_ref") for q in ("theta", "omega", "alpha")]
    for name, arr in (("theta", theta), ("theta_ref", refs[0])):
        if arr is None:
            continue
        for j, jn in enumerate(("2", "5")):
            big = np.abs(arr[:, j]) > MAX_ANGLE
            if big.any():
                r = int(np.argmax(big))
                cname = name.replace("theta", "theta" + jn)
                problems.append(f"{cname} = {arr[r, j]:.6g} at line {lines[r]} is beyond "
                                f"+-{MAX_ANGLE:.2f} rad: angles look like degrees, not radians")
                break
    for name, arr in (("omega", omega), ("omega_ref", refs[1])):
        if arr is None:
            continue
        big = np.abs(arr) > MAX_RATE
        if big.any():
            r, j = np.argwhere(big)[0]
            cname = name.replace("omega", "omega" + ("2", "5")[j])
            problems.append(f"{cname} = {arr[r, j]:.6g} at line {lines[r]} is beyond "
                            f"+-{MAX_RATE:g} rad/s (degrees/s instead of rad/s?)")
    rate_theta = np.abs(np.diff(theta, axis=0)) / step
    if not problems and np.any(rate_theta > MAX_RATE):
        r, j = np.argwhere(rate_theta > MAX_RATE)[0]
        problems.append(f"theta{('2', '5')[j]} jumps {np.diff(theta, axis=0)[r, j]:.4g} rad in "
                        f"one step at line {lines[r + 1]} (> {MAX_RATE:g} rad/s)")
    a = params.actuators
    limit = np.asarray(a.torque_limit, dtype=float)
    if have_tau:
        tau = cols("tau2", "tau5")
        source = "tau"
    else:
        cur = cols("i2", "i5")
        tau = np.asarray(a.current_to_torque(jnp.asarray(cur)))
        source = "i"
    over = np.abs(tau) > limit * TORQUE_TOLERANCE
    if over.any():
        r, j = np.argwhere(over)[0]
        jn = ("2", "5")[j]
        what = (f"tau{jn} = {tau[r, j]:.4g} N m" if source == "tau" else
                f"i{jn} = {data[r, col['i' + jn]]:.4g} A (= {tau[r, j]:.4g} N m at the joint)")
        problems.append(f"{what} at line {lines[r]} is beyond the actuator's limit "
                        f"{limit[j]:.4g} N m")
    if not problems:
        s1, s2 = (np.asarray(x) for x in _measures(params, jnp.asarray(theta)))
        bad = ~(np.isfinite(s1) & np.isfinite(s2))
        if bad.any():
            r = int(np.argmax(bad))
            problems.append(f"configuration theta = ({theta[r, 0]:.4f}, {theta[r, 1]:.4f}) rad "
                            f"at line {lines[r]} cannot be assembled with the robot's link "
                            f"lengths ({int(bad.sum())} rows)")
        else:
            near = (s1 < SINGULARITY_MARGIN) | (s2 < SINGULARITY_MARGIN)
            if near.any():
                r = int(np.argmax(near))
                problems.append(f"configuration theta = ({theta[r, 0]:.4f}, "
                                f"{theta[r, 1]:.4f}) rad at line {lines[r]} is at a "
                                f"singularity (measure < {SINGULARITY_MARGIN})")
    if problems:
        return None, problems

    notes = []
    if source == "i":
        notes.append("torque from motor current (Kt x gear ratio x efficiency)")
    stack = [theta, tau] + [x for x in [omega] + refs if x is not None]
    if resampled:
        merged = np.column_stack(stack)
        t, merged = _resample(t, merged, step)
        parts, k = [], 0
        for x in stack:
            parts.append(merged[:, k:k + 2])
            k += 2
        stack = parts
        notes.append(f"resampled onto a uniform {step * 1e3:.4g} ms grid "
                     f"(max jitter {dev[worst] * 100:.3g} % of a step)")
    else:
        t = t[0] + step * np.arange(len(t))
    theta, tau = stack[0], stack[1]
    rest = iter(stack[2:])
    omega = next(rest) if omega is not None else None
    refs = [next(rest) if r is not None else None for r in refs]
    log = Log(path=path, t=t, theta=theta, tau=tau, omega=omega, theta_ref=refs[0],
              omega_ref=refs[1], alpha_ref=refs[2], metadata=meta, notes=tuple(notes))
    return log, []


def read_log(path, params: FiveBarParams, strict: bool = False,
             min_samples: int = MIN_SAMPLES) -> Log:
    """Read and validate one log; LogError (one line: file and first problem) if unusable."""
    log, problems = validate_log(path, params, strict, min_samples)
    if problems:
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise LogError(f"{path}: {problems[0]}{more}")
    return log


def read_logs(paths, params: FiveBarParams, strict: bool = False,
              min_samples: int = MIN_SAMPLES) -> list:
    """Read every log; all are checked before the first LogError is raised."""
    logs, errors = [], []
    for p in paths:
        try:
            logs.append(read_log(p, params, strict, min_samples))
        except LogError as exc:
            errors.append(str(exc))
    if errors:
        more = f" ({len(errors) - 1} more bad log(s))" if len(errors) > 1 else ""
        raise LogError(errors[0] + more)
    return logs
