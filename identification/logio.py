"""Read and validate logged runs (the CSV contract of ``fivebar_jax.io.log_csv``).

``read_log(path, params)`` returns a ``Log`` or raises ``LogError`` with a one-line reason;
``validate_log`` returns every problem found, one line each. The checks run in one pass over
the file, a chunk of rows at a time (``scan_log``: each keeps what names its first offending
row); ``scan_log`` returns a ``LogFile`` whose rows are read again chunk by chunk where used,
so a long log is never held whole (one of at most ``HELD_ROWS`` rows is kept from the first
read). Checks: malformed CSV, missing or duplicated columns, NaN/inf, non-increasing or
irregular time, too few samples, angles or rates out of physical range (degrees given as
radians), unassemblable or singular configurations, torque (or current) beyond the
actuator's limit, a sidecar that disagrees.

Timing: in lenient mode (default) small jitter of the time stamps (every step within
``JITTER_TOLERANCE`` of the mean step) is resampled onto the uniform grid by linear
interpolation; ``strict=True`` rejects any step more than ``STRICT_TOLERANCE`` off.
Motor currents ``i2``/``i5`` are converted to joint torque with the actuator data of
``params`` (torque constant x gear ratio x efficiency).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.io.files import json_number, json_numbers, load_json_input, open_input_text
from fivebar_jax.io.gains_json import controller_from_json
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


CHUNK_ROWS = 16384  # rows parsed to floats at a time: the text of one chunk is held, not the file's


class _RowBuffer:
    """A (rows, C) float64 array and its (rows,) int32 line numbers, filled chunk by chunk.
    Sized from the file's size and the bytes per row of the first chunk (so the file's rows
    are not held twice, as a list of chunks and their concatenation), grown if short."""

    def __init__(self, columns: int, file_bytes: int):
        self.columns, self.file_bytes, self.n = columns, file_bytes, 0
        self.data = np.empty((0, columns))
        self.lines = np.empty(0, dtype=np.int32)

    def add(self, values, lines, chunk_bytes: int) -> None:
        need = self.n + len(values)
        if need > len(self.data):
            estimate = int(self.file_bytes / max(chunk_bytes, 1) * len(values) * 1.02) + 1
            size = max(need, estimate, int(len(self.data) * 1.5))
            self.data = np.resize(self.data, (size, self.columns)) if self.n else np.empty(
                (size, self.columns))
            self.lines = np.resize(self.lines, size) if self.n else np.empty(size, np.int32)
        self.data[self.n:need] = values
        self.lines[self.n:need] = lines
        self.n = need

    def arrays(self):
        return self.data[:self.n], self.lines[:self.n]


def _csv_chunks(path):
    """Yield (names, values (k, C) float64, line numbers (k,) int32, bytes of those lines) of a
    log CSV, ``CHUNK_ROWS`` rows at a time (one (0, C) chunk when the file has a header only);
    raise LogError on the first malformed line. Lines are read one at a time, so the text of
    one chunk is held, not the file's."""
    names, rows, numbers, sent, size = None, [], [], False, [0]

    def flush():
        try:
            values = np.array(rows, dtype=float)
        except ValueError:
            for fields, lineno in zip(rows, numbers):
                for name, x in zip(names, fields):
                    try:
                        float(x)
                    except ValueError:
                        raise LogError(f"{path}: malformed CSV: line {lineno}, column {name}: "
                                       f"{x.strip()!r} is not a number") from None
            raise
        out = (names, values, np.array(numbers, dtype=np.int32), size[0])
        rows.clear()
        numbers.clear()
        size[0] = 0
        return out

    try:
        with open_input_text(path, LogError, newline="") as f:
            for lineno, line in enumerate(f, start=1):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                fields = s.split(",")
                if names is None:
                    names = [x.strip() for x in fields]
                    if any(not n for n in names):
                        raise LogError(f"{path}: malformed CSV: empty column name in the "
                                       f"header (line {lineno})")
                    dup = sorted({n for n in names if names.count(n) > 1})
                    if dup:
                        raise LogError(f"{path}: duplicated column(s) {dup}")
                    continue
                if len(fields) != len(names):
                    raise LogError(f"{path}: malformed CSV: line {lineno} has {len(fields)} "
                                   f"fields, the header has {len(names)}")
                rows.append(fields)
                numbers.append(lineno)
                size[0] += len(line)
                if len(rows) >= CHUNK_ROWS:
                    sent = True
                    yield flush()
            if names is None:
                raise LogError(f"{path}: malformed CSV: no header row")
            if rows or not sent:
                yield flush() if rows else (names, np.empty((0, len(names))),
                                            np.empty(0, np.int32), 0)
    except UnicodeDecodeError:
        raise LogError(f"{path}: malformed CSV: not a text file") from None


def _parse_csv(path):
    """-> (names, data (T, C) float64, line numbers (T,) int32) or raise LogError.

    Streams the file (``_csv_chunks``), so the memory is the float array (8 bytes a value),
    not the text of the file.
    """
    size = os.path.getsize(path) if os.path.isfile(path) else 0
    names, buffer = None, None
    for names, values, lines, nbytes in _csv_chunks(path):
        if buffer is None:
            buffer = _RowBuffer(len(names), size)
        if len(values):
            buffer.add(values, lines, nbytes)
    return (names, *buffer.arrays())


def _read_sidecar(path):
    side = sidecar_path(path)
    if not os.path.exists(side) or os.path.abspath(side) == os.path.abspath(path):
        return {}
    meta, _ = load_json_input(side, LogError)
    if not isinstance(meta, dict):
        raise LogError(f"{side}: sidecar must be a JSON object")
    if meta.get("rate_hz") is not None:
        json_number(f"{side}: rate_hz", meta["rate_hz"], LogError)
    try:  # what output-error identification reads: strict types, as in a gains JSON
        if "controller" in meta:
            controller_from_json(meta["controller"], "controller")
        if isinstance(meta.get("gains"), dict):
            for key in ("kp", "kv", "ki"):
                if key in meta["gains"]:
                    json_numbers(f"gains.{key}", meta["gains"][key], length=2)
    except ValueError as exc:
        raise LogError(f"{side}: {exc}") from None
    return meta


@jax.jit
def _measures(p, th):
    s = kin.singularity_measures(p, th)
    return s.type1, s.type2


def _measures_chunk(p, theta, pad: bool):
    """``_measures`` of one chunk theta (k, 2) [rad]; ``pad``: padded to ``CHUNK_ROWS`` rows with
    its first row (a log longer than one chunk: one program serves every chunk). Two (k,)."""
    n = len(theta)
    if pad and n < CHUNK_ROWS:
        theta = np.concatenate([theta, np.repeat(theta[:1], CHUNK_ROWS - n, axis=0)])
    s1, s2 = _measures(p, jnp.asarray(theta))
    return np.asarray(s1)[:n], np.asarray(s2)[:n]


def _column_pair(data, col, a, b):
    """Columns a and b of data (T, C) as a (T, 2) copy, or None if either is missing."""
    return data[:, [col[a], col[b]]] if a in col and b in col else None


PAIRS = {"theta": ("theta2", "theta5"), "omega": ("omega2", "omega5"),
         "theta_ref": ("theta2_ref", "theta5_ref"), "omega_ref": ("omega2_ref", "omega5_ref"),
         "alpha_ref": ("alpha2_ref", "alpha5_ref")}  # Log's (T, 2) fields and their columns


class _Scan:
    """The checks of ``validate_log``, fed chunk by chunk: each keeps what it needs to name its
    first offending row (index, line, values), so the problems are those of the whole log."""

    def __init__(self, params):
        self.params, self.n, self.chunks, self.names = params, 0, 0, None
        self.nonfinite, self.first_nonfinite = 0, None
        self.t0 = self.t_last = None
        self.not_increasing = None
        self.dt_max = self.dt_min = None  # (dt, line of the row after the step)
        self.angle = {}  # (field, joint) -> (value, line), first beyond MAX_ANGLE
        self.rate = {}  # field -> (value, joint, line), first beyond MAX_RATE
        self.jumps = [[], []]  # per joint: running records (|d theta|, d theta, line)
        self.jump_max = np.zeros(2)
        self.any_torque = False
        self.over = None
        self.bad, self.bad_count, self.near = None, 0, None
        self.prev = None  # the previous chunk's last row (t, theta)

    def setup(self, names):
        self.names = names
        self.col = {n: i for i, n in enumerate(names)}
        col = self.col
        self.have_tau = "tau2" in col and "tau5" in col
        self.have_i = "i2" in col and "i5" in col
        self.ok = "t" in col and "theta2" in col and "theta5" in col and (
            self.have_tau or self.have_i)

    def add(self, values, lines):
        if self.names is None or not len(values):
            return
        k0, self.n, self.chunks = self.n, self.n + len(values), self.chunks + 1
        finite = np.isfinite(values)
        if not finite.all():
            if self.first_nonfinite is None:
                r, c = np.argwhere(~finite)[0]
                self.first_nonfinite = (self.names[c], int(lines[r]))
            self.nonfinite += int((~finite).sum())
        if not self.ok:
            return
        col = self.col
        t = values[:, col["t"]]
        theta = _column_pair(values, col, "theta2", "theta5")
        if self.t0 is None:
            self.t0 = float(t[0])
        t_ext = t if self.prev is None else np.concatenate([[self.prev[0]], t])
        th_ext = theta if self.prev is None else np.concatenate([self.prev[1][None], theta])
        off = 0 if self.prev is None else 1  # row j of t_ext is row j - off of this chunk
        dt = np.diff(t_ext)
        if len(dt):
            if self.not_increasing is None and np.any(dt <= 0):
                r = int(np.flatnonzero(dt <= 0)[0])
                self.not_increasing = (int(lines[r + 1 - off]), float(t_ext[r + 1]),
                                       float(t_ext[r]))
            i_max, i_min = int(np.argmax(dt)), int(np.argmin(dt))
            if self.dt_max is None or dt[i_max] > self.dt_max[0]:
                self.dt_max = (float(dt[i_max]), int(lines[i_max + 1 - off]), k0 + i_max - off)
            if self.dt_min is None or dt[i_min] < self.dt_min[0]:
                self.dt_min = (float(dt[i_min]), int(lines[i_min + 1 - off]), k0 + i_min - off)
            d = np.diff(th_ext, axis=0)
            absd = np.abs(d)
            for j in range(2):
                run = np.maximum.accumulate(np.concatenate([[self.jump_max[j]], absd[:, j]]))
                rec = np.flatnonzero(absd[:, j] > run[:-1])
                self.jumps[j] += [(float(absd[r, j]), float(d[r, j]), int(lines[r + 1 - off]),
                                   k0 + r - off) for r in rec]
                self.jump_max[j] = run[-1]
        self.t_last = float(t[-1])
        self.prev = (float(t[-1]), theta[-1].copy())
        for field in ("theta", "theta_ref"):
            arr = _column_pair(values, col, *PAIRS[field])
            if arr is None:
                continue
            for j in range(2):
                big = np.abs(arr[:, j]) > MAX_ANGLE
                if (field, j) not in self.angle and big.any():
                    r = int(np.argmax(big))
                    self.angle[(field, j)] = (float(arr[r, j]), int(lines[r]))
        for field in ("omega", "omega_ref"):
            arr = _column_pair(values, col, *PAIRS[field])
            if arr is None or field in self.rate:
                continue
            big = np.abs(arr) > MAX_RATE
            if big.any():
                r, j = np.argwhere(big)[0]
                self.rate[field] = (float(arr[r, j]), int(j), int(lines[r]))
        a = self.params.actuators
        limit = np.asarray(a.torque_limit, dtype=float)
        logged = _column_pair(values, col, *(("tau2", "tau5") if self.have_tau else ("i2", "i5")))
        tau = logged if self.have_tau else np.asarray(a.current_to_torque(jnp.asarray(logged)))
        self.any_torque = self.any_torque or bool(np.any(tau))
        over = np.abs(tau) > limit * TORQUE_TOLERANCE
        if self.over is None and over.any():
            r, j = np.argwhere(over)[0]
            self.over = (int(j), float(tau[r, j]), float(logged[r, j]), int(lines[r]))
        if finite.all():
            s1, s2 = _measures_chunk(self.params, theta, pad=self.chunks > 1)
            bad = ~(np.isfinite(s1) & np.isfinite(s2))
            if bad.any():
                r = int(np.argmax(bad))
                if self.bad is None:
                    self.bad = (float(theta[r, 0]), float(theta[r, 1]), int(lines[r]))
                self.bad_count += int(bad.sum())
            near = (s1 < SINGULARITY_MARGIN) | (s2 < SINGULARITY_MARGIN)
            if self.near is None and near.any():
                r = int(np.argmax(near))
                self.near = (float(theta[r, 0]), float(theta[r, 1]), int(lines[r]))

    def problems(self, meta, strict: bool, min_samples: int):
        """(problems, timing): the one-line reasons in ``validate_log``'s order, and
        (step [s], resampled, max jitter) when the log is usable."""
        col, names = self.col, self.names
        missing = [c for c in ("t", "theta2", "theta5") if c not in col]
        if not (self.have_tau or self.have_i):
            missing += [c for c in ("tau2", "tau5") if c not in col]
        if missing:
            return [f"missing required column(s) {missing} (need {list(REQUIRED_COLUMNS)}; "
                    "i2/i5 may replace tau2/tau5)"], None
        problems = []
        unknown = [n for n in names if n not in ALL_COLUMNS]
        if unknown:
            problems.append(f"unknown column(s) {unknown} (allowed: {list(ALL_COLUMNS)})")
        if self.n < min_samples:
            problems.append(f"too few samples: {self.n} rows, need at least {min_samples}")
            return problems, None
        if self.first_nonfinite is not None:
            c, line = self.first_nonfinite
            problems.append(f"NaN or inf in column {c} at line {line} "
                            f"({self.nonfinite} non-finite values)")
            return problems, None
        if self.not_increasing is not None:
            line, t1, t0 = self.not_increasing
            problems.append(f"time is not increasing at line {line} "
                            f"(t = {t1:.6g} s after {t0:.6g} s)")
            return problems, None
        step = float((self.t_last - self.t0) / (self.n - 1))  # mean step: robust to jitter
        rate = 1.0 / step
        # the largest deviation from the mean step is at the longest or the shortest step
        dev_max, dev_min = (abs(x[0] - step) / step for x in (self.dt_max, self.dt_min))
        worst = (self.dt_max if dev_max > dev_min or (dev_max == dev_min
                                                      and self.dt_max[2] <= self.dt_min[2])
                 else self.dt_min)
        dev = max(dev_max, dev_min)
        if dev > (STRICT_TOLERANCE if strict else JITTER_TOLERANCE):
            how = ("strict mode; leave out --strict to resample small jitter" if strict
                   and dev <= JITTER_TOLERANCE else "too large to resample")
            problems.append(f"irregular time: step of {worst[0] * 1e3:.4g} ms at line "
                            f"{worst[1]}, the mean step is {step * 1e3:.4g} ms ({how})")
            return problems, None
        side_rate = meta.get("rate_hz")
        if side_rate is not None:
            if not (abs(side_rate - rate) <= 0.01 * rate):
                problems.append(f"sidecar rate_hz {meta.get('rate_hz')} disagrees with the "
                                f"time column ({rate:.6g} Hz)")
        for field in ("theta", "theta_ref"):
            for j, jn in enumerate(("2", "5")):
                if (field, j) in self.angle:
                    value, line = self.angle[(field, j)]
                    cname = field.replace("theta", "theta" + jn)
                    problems.append(f"{cname} = {value:.6g} at line {line} is beyond "
                                    f"+-{MAX_ANGLE:.2f} rad: angles look like degrees, not "
                                    "radians")
                    break
        for field in ("omega", "omega_ref"):
            if field in self.rate:
                value, j, line = self.rate[field]
                cname = field.replace("omega", "omega" + ("2", "5")[j])
                problems.append(f"{cname} = {value:.6g} at line {line} is beyond "
                                f"+-{MAX_RATE:g} rad/s (degrees/s instead of rad/s?)")
        if not problems:
            # the first step faster than MAX_RATE is a record of |d theta| (all before it are
            # smaller), so the records suffice; (row, joint) order as np.argwhere's
            first = []
            for j in range(2):
                hit = [x for x in self.jumps[j] if x[0] / step > MAX_RATE]
                if hit:
                    first.append((hit[0][3], j, hit[0]))
            if first:
                _, j, (_, d, line, _) = min(first)
                problems.append(f"theta{('2', '5')[j]} jumps {d:.4g} rad in one step at line "
                                f"{line} (> {MAX_RATE:g} rad/s)")
        source = "tau" if self.have_tau else "i"
        limit = np.asarray(self.params.actuators.torque_limit, dtype=float)
        if not self.any_torque:
            problems.append(f"{'tau2 and tau5' if source == 'tau' else 'i2 and i5'} are zero in "
                            "every row: no torque to identify from")
        if self.over is not None:
            j, tau, cur, line = self.over
            jn = ("2", "5")[j]
            what = (f"tau{jn} = {tau:.4g} N m" if source == "tau" else
                    f"i{jn} = {cur:.4g} A (= {tau:.4g} N m at the joint)")
            problems.append(f"{what} at line {line} is beyond the actuator's limit "
                            f"{limit[j]:.4g} N m")
        if not problems:
            if self.bad is not None:
                th2, th5, line = self.bad
                problems.append(f"configuration theta = ({th2:.4f}, {th5:.4f}) rad "
                                f"at line {line} cannot be assembled with the robot's link "
                                f"lengths ({self.bad_count} rows)")
            elif self.near is not None:
                th2, th5, line = self.near
                problems.append(f"configuration theta = ({th2:.4f}, {th5:.4f}) rad at line "
                                f"{line} is at a singularity (measure < {SINGULARITY_MARGIN})")
        if problems:
            return problems, None
        return [], (step, dev > STRICT_TOLERANCE, dev)


HELD_ROWS = 131072  # a log of at most this many rows is held once read; a longer one is re-read


@dataclasses.dataclass(frozen=True)
class LogFile:
    """A validated log whose rows are read chunk by chunk (``scan_log``): what ``Log`` holds,
    without its arrays. path; n rows on the uniform grid t0 + k step [s]; names: the CSV's
    columns; resampled: the time stamps jitter and ``chunks`` interpolates onto the grid;
    metadata (the sidecar), notes; held: the parsed chunks when the log is short (read once),
    else None (every ``chunks`` re-reads the file)."""

    path: str
    n: int
    t0: float
    step: float
    names: tuple
    resampled: bool
    metadata: dict
    notes: tuple
    params: FiveBarParams
    held: tuple | None

    @property
    def rate_hz(self) -> float:
        """As ``Log.rate_hz``: 1 / (t[1] - t[0]) of the grid."""
        return 1.0 / float((self.t0 + self.step * 1.0) - self.t0)

    @property
    def has_reference(self) -> bool:
        return all(c in self.names for f in ("theta_ref", "omega_ref", "alpha_ref")
                   for c in PAIRS[f])

    def fields(self):
        """The Log fields this log has: t, theta, tau, then omega and the reference if logged."""
        return ("t", "theta", "tau") + tuple(f for f in ("omega", "theta_ref", "omega_ref",
                                                        "alpha_ref")
                                             if all(c in self.names for c in PAIRS[f]))

    def _raw(self):
        if self.held is not None:
            yield from self.held
            return
        for _, values, _, _ in _csv_chunks(self.path):
            yield values

    def _convert(self, values, fields):
        col = {n: i for i, n in enumerate(self.names)}
        out = {"t": values[:, col["t"]]}
        for f in fields:
            if f == "tau":
                if "tau2" in col and "tau5" in col:
                    out[f] = _column_pair(values, col, "tau2", "tau5")
                else:
                    out[f] = np.asarray(self.params.actuators.current_to_torque(
                        jnp.asarray(_column_pair(values, col, "i2", "i5"))))
            elif f != "t":
                out[f] = _column_pair(values, col, *PAIRS[f])
        return out

    def chunks(self, fields=None, rows: int | None = None):
        """Yield the log's rows on the uniform grid, in order, a chunk at a time: dicts of t
        (k,) [s] and each of ``fields`` (default ``fields()``; "t" is always there) (k, 2),
        what ``Log`` holds for those rows; ``rows``: stop after that many."""
        fields = tuple(f for f in (fields or self.fields()) if f != "t")
        end = self.n if rows is None else min(int(rows), self.n)
        k, prev = 0, None
        for values in self._raw():
            if k >= end:
                return
            part = self._convert(values, fields)
            if not self.resampled:
                m = min(len(part["t"]), end - k)
                out = {f: v[:m] for f, v in part.items()}
                out["t"] = self.t0 + self.step * np.arange(k, k + m)
            else:
                # linear interpolation onto the grid points up to this chunk's last time (all
                # the rest with the last chunk), between this chunk's rows and the previous
                # chunk's last: the same pair of rows as over the whole log
                ext = part if prev is None else {f: np.concatenate([prev[f], v])
                                                 for f, v in part.items()}
                grid = self.t0 + self.step * np.arange(k, end)
                m = int(np.searchsorted(grid, ext["t"][-1], side="right"))
                out = {"t": grid[:m]}
                for f in fields:
                    out[f] = np.column_stack([np.interp(grid[:m], ext["t"], ext[f][:, c])
                                              for c in range(2)])
                prev = {f: v[-1:] for f, v in ext.items()}
            k += len(out["t"])
            yield out
        if self.resampled and k < end and prev is not None:  # the grid's last point(s)
            grid = self.t0 + self.step * np.arange(k, end)
            out = {"t": grid}
            for f in fields:
                out[f] = np.repeat(prev[f], len(grid), axis=0)
            yield out

    def head(self, rows: int | None = None) -> Log:
        """The first ``rows`` rows (default all) as a ``Log``."""
        parts = list(self.chunks(rows=rows))
        arr = {f: np.concatenate([p[f] for p in parts]) for f in parts[0]}
        return Log(path=self.path, t=arr["t"], theta=arr["theta"], tau=arr["tau"],
                   omega=arr.get("omega"), theta_ref=arr.get("theta_ref"),
                   omega_ref=arr.get("omega_ref"), alpha_ref=arr.get("alpha_ref"),
                   metadata=self.metadata, notes=self.notes)


def scan_log(path, params: FiveBarParams, strict: bool = False,
             min_samples: int = MIN_SAMPLES, held_rows: int = HELD_ROWS):
    """Check one log in one pass over its rows (the file is read a chunk at a time). Returns
    (LogFile or None, problems): problems is a list of one-line reasons (empty when the log
    is usable). A log of at most ``held_rows`` rows keeps its parsed rows."""
    path = str(path)
    scan, held = _Scan(params), []
    try:
        for names, values, lines, _ in _csv_chunks(path):
            if scan.names is None:
                scan.setup(names)
            scan.add(values, lines)
            if held is not None and len(values):
                held.append(values)
                if scan.n > held_rows:
                    held = None
        meta = _read_sidecar(path)
    except LogError as exc:
        return None, [str(exc).split(": ", 1)[1] if str(exc).startswith(path) else str(exc)]
    problems, timing = scan.problems(meta, strict, min_samples)
    if problems:
        return None, problems
    step, resampled, max_jitter = timing
    notes = []
    if not scan.have_tau:
        notes.append("torque from motor current (Kt x gear ratio x efficiency)")
    n = scan.n
    if resampled:
        n = int(np.floor((scan.t_last - scan.t0) / step + 1e-9)) + 1
        notes.append(f"resampled onto a uniform {step * 1e3:.4g} ms grid "
                     f"(max jitter {max_jitter * 100:.3g} % of a step)")
    return LogFile(path=path, n=n, t0=scan.t0, step=step, names=tuple(scan.names),
                   resampled=resampled, metadata=meta, notes=tuple(notes), params=params,
                   held=tuple(held) if held is not None else None), []


def validate_log(path, params: FiveBarParams, strict: bool = False,
                 min_samples: int = MIN_SAMPLES):
    """Check one log (``scan_log``) and read it whole. Returns (Log or None, problems):
    problems is a list of one-line reasons (empty when the log is usable)."""
    source, problems = scan_log(path, params, strict, min_samples)
    return (source.head() if source is not None else None), problems


def _first_error(path, problems):
    more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
    return LogError(f"{path}: {problems[0]}{more}")


def read_log(path, params: FiveBarParams, strict: bool = False,
             min_samples: int = MIN_SAMPLES) -> Log:
    """Read and validate one log; LogError (one line: file and first problem) if unusable."""
    log, problems = validate_log(path, params, strict, min_samples)
    if problems:
        raise _first_error(path, problems)
    return log


def _all_or_error(paths, one):
    out, errors = [], []
    for p in paths:
        try:
            out.append(one(p))
        except LogError as exc:
            errors.append(str(exc))
    if errors:
        more = f" ({len(errors) - 1} more bad log(s))" if len(errors) > 1 else ""
        raise LogError(errors[0] + more)
    return out


def read_logs(paths, params: FiveBarParams, strict: bool = False,
              min_samples: int = MIN_SAMPLES) -> list:
    """Read every log; all are checked before the first LogError is raised."""
    return _all_or_error(paths, lambda p: read_log(p, params, strict, min_samples))


def scan_logs(paths, params: FiveBarParams, strict: bool = False,
              min_samples: int = MIN_SAMPLES, held_rows: int = HELD_ROWS) -> list:
    """``scan_log`` every log (LogFiles, rows not held unless short); all are checked before
    the first LogError is raised."""
    def one(p):
        source, problems = scan_log(p, params, strict, min_samples, held_rows)
        if problems:
            raise _first_error(p, problems)
        return source

    return _all_or_error(paths, one)
