"""Trajectory files: the user's reference motion, read, sampled at the control rate, checked.

A trajectory file is a CSV with a header row (``#`` comment lines allowed) in one of two
spaces and two kinds:

  joint space   t, theta2, theta5 [rad] [, omega2, omega5 [rad/s], alpha2, alpha5 [rad/s^2]]
  task space    t, x, y [m] (the end effector P)

  samples       (default) one row per sample, t [s] strictly increasing, any spacing: the
                path is fitted by a cubic smoothing spline (``scipy.interpolate.
                make_smoothing_spline``, smoothing chosen by generalised cross-validation
                unless ``# smoothing: LAM`` says otherwise) whose derivatives give the
                velocity and acceleration (a natural spline: zero acceleration at both
                ends, so a path should start and end at rest); with omega (and alpha)
                columns the file's values are used as given (interpolated onto the
                control ticks by a cubic spline when needed).
  waypoints     a directive line ``# law: min_jerk`` or ``# law: trapezoidal`` (optionally
                ``# accel_fraction: 0.25``) makes each row a waypoint reached at its t, from
                rest to rest along a straight segment (``control.trajectories.waypoints``).

The ``*_ref`` column names of a runtime reference or an excitation CSV (``theta2_ref``, ...)
are read as the joint-space names. The sampled reference starts at t = 0 (the file's first
time) and runs to its last time, at the controller's rate.

Checks, each a ``TrajectoryFileError`` with one line naming the file and the first bad sample:
reachability of every task-space point, the singularity margin (the runtime's safety
monitor trips below it), the joint speed against the speed limit, the model's inverse-dynamics
torque against the actuator's torque limit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io

import numpy as np

from fivebar_jax.io.files import read_input_bytes

from fivebar_jax.io.atomic import write_text_atomic
from fivebar_jax.model.params import FiveBarParams

JOINT_COLUMNS = ("t", "theta2", "theta5")
JOINT_RATES = ("omega2", "omega5")
JOINT_ACCELERATIONS = ("alpha2", "alpha5")
TASK_COLUMNS = ("t", "x", "y")
ALIASES = {f"{q}{j}_ref": f"{q}{j}" for q in ("theta", "omega", "alpha") for j in ("2", "5")}
DIRECTIVES = ("law", "accel_fraction", "smoothing")
KINDS = ("samples", "waypoints")
MIN_SAMPLES = 4  # a cubic smoothing spline needs at least this many distinct points
DEFAULT_ACCEL_FRACTION = 0.25


class TrajectoryFileError(ValueError):
    """A trajectory file that cannot be used; one line naming the file and the first problem."""


@dataclasses.dataclass(frozen=True)
class TrajectoryFile:
    """A parsed trajectory file. space: "joint" or "task"; kind: "samples" or "waypoints";
    t (N,) [s]; values (N, 2) [rad or m]; omega, alpha (N, 2) or None (joint space only);
    law, accel_fraction (waypoints), smoothing (samples; None: GCV); lines (N,) the file's
    line numbers; sha256 of the file's bytes."""

    path: str
    space: str
    kind: str
    t: np.ndarray
    values: np.ndarray
    omega: np.ndarray | None
    alpha: np.ndarray | None
    law: str | None
    accel_fraction: float
    smoothing: float | None
    lines: np.ndarray
    sha256: str

    @property
    def duration(self) -> float:
        """Length of the motion [s]: last t minus first t."""
        return float(self.t[-1] - self.t[0])

    def describe(self) -> dict:
        """What the file is, for summaries and the gains JSON."""
        import os

        return {"path": self.path, "abs_path": os.path.abspath(self.path),
                "sha256": self.sha256, "space": self.space,
                "kind": self.kind, "law": self.law, "rows": int(len(self.t)),
                "duration_s": self.duration}


def _fail(path, msg):
    raise TrajectoryFileError(f"{path}: {msg}")


def read_trajectory_file(path) -> TrajectoryFile:
    """Parse a trajectory file (no robot needed); TrajectoryFileError with the reason."""
    path = str(path)
    raw = read_input_bytes(path, TrajectoryFileError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        _fail(path, "not a text file")
    directives, header, rows, lines = {}, None, [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            body = s[1:].strip()
            key, sep, value = body.partition(":")
            if sep and key.strip() in DIRECTIVES:
                directives[key.strip()] = value.strip()
            continue
        fields = [x.strip() for x in s.split(",")]
        if header is None:
            header = [ALIASES.get(x, x) for x in fields]
            continue
        if len(fields) != len(header):
            _fail(path, f"line {lineno} has {len(fields)} fields, the header has {len(header)}")
        try:
            rows.append([float(x) for x in fields])
        except ValueError:
            bad = next(x for x in fields if not _is_number(x))
            _fail(path, f"line {lineno}: {bad!r} is not a number")
        lines.append(lineno)
    if header is None:
        _fail(path, "no header row (need t,theta2,theta5 or t,x,y)")
    dup = sorted({n for n in header if header.count(n) > 1})
    if dup:
        _fail(path, f"duplicated column(s) {dup}")
    col = {n: i for i, n in enumerate(header)}
    if all(c in col for c in JOINT_COLUMNS):
        space, names = "joint", JOINT_COLUMNS
        allowed = set(JOINT_COLUMNS + JOINT_RATES + JOINT_ACCELERATIONS)
    elif all(c in col for c in TASK_COLUMNS):
        space, names, allowed = "task", TASK_COLUMNS, set(TASK_COLUMNS)
    else:
        _fail(path, f"header {','.join(header)} is neither joint space (t,theta2,theta5"
                    "[,omega2,omega5,alpha2,alpha5]) nor task space (t,x,y)")
    unknown = [n for n in header if n not in allowed]
    if unknown:
        _fail(path, f"unknown column(s) {unknown} for a {space}-space file "
                    f"(allowed: {sorted(allowed)})")
    data = np.asarray(rows, dtype=float).reshape(len(rows), len(header))
    lines = np.asarray(lines)
    finite = np.isfinite(data)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        _fail(path, f"line {lines[r]}: {header[c]} is NaN or inf")
    law = directives.get("law")
    kind = "waypoints" if law is not None else "samples"
    if law is not None and law not in ("min_jerk", "trapezoidal"):
        _fail(path, f"# law: {law!r} is not a time law (min_jerk or trapezoidal)")
    need = 2 if kind == "waypoints" else MIN_SAMPLES
    if len(data) < need:
        _fail(path, f"{len(data)} row(s); a {kind} file needs at least {need}")
    t = data[:, col["t"]]
    dt = np.diff(t)
    if np.any(dt <= 0):
        r = int(np.flatnonzero(dt <= 0)[0]) + 1
        _fail(path, f"line {lines[r]}: t = {t[r]:.6g} s is not after {t[r - 1]:.6g} s "
                    "(time must increase)")
    accel_fraction = _directive_float(path, directives, "accel_fraction",
                                      DEFAULT_ACCEL_FRACTION)
    if not 0 < accel_fraction <= 0.5:
        _fail(path, f"# accel_fraction: {accel_fraction:g} must be in (0, 0.5]")
    smoothing = _directive_float(path, directives, "smoothing", None)
    if smoothing is not None and not smoothing >= 0:
        _fail(path, f"# smoothing: {smoothing:g} must be >= 0")

    def pair(a, b):
        return data[:, [col[a], col[b]]] if a in col and b in col else None

    if space == "joint" and kind == "waypoints" and ("omega2" in col or "alpha2" in col):
        _fail(path, "waypoints take positions only (the time law gives the rates)")
    for a, b in (JOINT_RATES, JOINT_ACCELERATIONS):
        if (a in col) != (b in col):
            _fail(path, f"give both {a} and {b} or neither")
    omega, alpha = (pair(*JOINT_RATES), pair(*JOINT_ACCELERATIONS)) if space == "joint" \
        else (None, None)
    if alpha is not None and omega is None:
        _fail(path, "alpha2, alpha5 without omega2, omega5")
    return TrajectoryFile(path=path, space=space, kind=kind, t=t - t[0],
                          values=pair(names[1], names[2]), omega=omega, alpha=alpha, law=law,
                          accel_fraction=accel_fraction, smoothing=smoothing, lines=lines,
                          sha256=hashlib.sha256(raw).hexdigest())


def _is_number(x):
    try:
        float(x)
        return True
    except ValueError:
        return False


def _directive_float(path, directives, key, default):
    if key not in directives:
        return default
    try:
        return float(directives[key])
    except ValueError:
        _fail(path, f"# {key}: {directives[key]!r} is not a number")


def _spline_derivatives(t, y, grid, smoothing):
    """(value, first, second derivative) on ``grid`` of a cubic smoothing spline through
    (t, y (N, 2)), each (T, 2)."""
    from scipy.interpolate import make_smoothing_spline

    out = np.empty((3, len(grid), 2))
    for j in range(2):
        s = make_smoothing_spline(t, y[:, j], lam=smoothing)
        out[0, :, j] = s(grid)
        out[1, :, j] = s.derivative(1)(grid)
        out[2, :, j] = s.derivative(2)(grid)
    return out


def _interpolate(t, y, grid):
    """y (N, 2) at ``grid``: the samples themselves when the grid is theirs, else a cubic
    interpolating spline."""
    if len(t) == len(grid) and np.allclose(t, grid, rtol=0, atol=1e-9):
        return np.asarray(y, dtype=float)
    from scipy.interpolate import make_interp_spline

    return make_interp_spline(t, y, k=min(3, len(t) - 1), axis=0)(grid)


def sample_trajectory(tf: TrajectoryFile, params: FiveBarParams, rate_hz: float,
                      duration: float | None = None):
    """The reference the controller tracks: a ``control.trajectories.Trajectory`` on the
    ticks 0, 1 / rate_hz, ... up to the file's duration (or ``duration`` s: shorter cuts the
    motion, longer holds the last point at rest)."""
    import jax.numpy as jnp

    from fivebar_jax.control import trajectories as tr

    length = tf.duration if duration is None else float(duration)
    grid_t = tr.ticks(length + 1.0 / rate_hz, rate_hz) if duration is None \
        else tr.ticks(length, rate_hz)
    grid = np.asarray(grid_t, dtype=float)
    inside = grid <= tf.t[-1] + 1e-12
    if tf.kind == "waypoints":
        return tr.waypoints(params, jnp.asarray(grid), tf.t, tf.values, tf.law, tf.space,
                            tf.accel_fraction)
    g = grid[inside]
    if tf.omega is None:
        x, v, a = _spline_derivatives(tf.t, tf.values, g, tf.smoothing)
    else:  # the file's own rates: positions and rates as given
        x, v = _interpolate(tf.t, tf.values, g), _interpolate(tf.t, tf.omega, g)
        a = (_interpolate(tf.t, tf.alpha, g) if tf.alpha is not None
             else _spline_derivatives(tf.t, tf.omega, g, tf.smoothing)[1])
    if not inside.all():  # hold the last point at rest
        n = int((~inside).sum())
        x = np.concatenate([x, np.repeat(x[-1:], n, 0)])
        v = np.concatenate([v, np.zeros((n, 2))])
        a = np.concatenate([a, np.zeros((n, 2))])
    x, v, a, tj = (jnp.asarray(z) for z in (x, v, a, grid))
    if tf.space == "task":
        return tr.from_cartesian(params, tj, x, v, a)
    return tr.from_joint(params, tj, x, v, a)


def check_file_points(tf: TrajectoryFile, params: FiveBarParams) -> None:
    """Every task-space row of the file inside the workspace (line numbers of the file)."""
    from fivebar_jax.model import kinematics as kin

    if tf.space != "task":
        return
    m = np.asarray(kin.reachability_margin(params, tf.values))
    bad = np.flatnonzero(~(m > 0))
    if bad.size:
        i = int(bad[0])
        _fail(tf.path, f"line {tf.lines[i]} (t = {tf.t[i]:.6g} s): P = ({tf.values[i, 0]:.4f}, "
                       f"{tf.values[i, 1]:.4f}) m is outside the workspace ({bad.size} of "
                       f"{len(m)} rows)")


def check_feasible(path, params: FiveBarParams, traj, *, singularity_margin: float,
                   max_velocity=None, torque_limit=None) -> dict:
    """Check a sampled reference tick by tick; TrajectoryFileError naming the first bad tick.

    singularity_margin: smallest |sin| singularity measure allowed (the runtime faults below
    its limit); max_velocity (2,) [rad/s] or None (no check); torque_limit (2,) [N m]
    (default the actuators' limit), held against the model's inverse-dynamics torque of the
    reference (friction and armature included). Returns the margins met: min singularity
    measure, max |omega| and max |tau| per joint."""
    from fivebar_jax.model import dynamics as dyn
    from fivebar_jax.model import kinematics as kin

    t = np.asarray(traj.t)

    def where(i):
        return f"t = {t[i]:.6g} s (tick {i})"

    xy = np.asarray(traj.xy)
    m = np.asarray(kin.reachability_margin(params, traj.xy))
    bad = np.flatnonzero(~(m > 0))
    if bad.size:
        i = int(bad[0])
        _fail(path, f"{where(i)}: P = ({xy[i, 0]:.4f}, {xy[i, 1]:.4f}) m is outside the "
                    "workspace")
    th = np.asarray(traj.theta)
    s = kin.singularity_measures(params, traj.theta)
    s1, s2 = np.asarray(s.type1), np.asarray(s.type2)
    bad = np.flatnonzero(~(np.minimum(s1, s2) >= singularity_margin))
    if bad.size:
        i = int(bad[0])
        what = "cannot be assembled" if not np.isfinite(min(s1[i], s2[i])) else (
            f"is near a singularity (measure {min(s1[i], s2[i]):.3g} < margin "
            f"{singularity_margin:g})")
        _fail(path, f"{where(i)}: theta = ({th[i, 0]:.4f}, {th[i, 1]:.4f}) rad {what}")
    w = np.asarray(traj.omega)
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(np.asarray(traj.alpha))):
        i = int(np.flatnonzero(~np.all(np.isfinite(w) & np.isfinite(np.asarray(traj.alpha)),
                                       axis=1))[0])
        _fail(path, f"{where(i)}: non-finite joint velocity or acceleration")
    if max_velocity is not None:
        lim = np.broadcast_to(np.asarray(max_velocity, dtype=float), (2,))
        over = np.abs(w) > lim
        if over.any():
            i, j = np.argwhere(over)[0]
            _fail(path, f"{where(i)}: joint {(2, 5)[j]} speed {abs(w[i, j]):.4g} rad/s exceeds "
                        f"the limit {lim[j]:.4g} rad/s")
    tau = np.asarray(dyn.inverse_dynamics(params, traj.theta, traj.omega, traj.alpha))
    lim = np.asarray(params.actuators.torque_limit if torque_limit is None else torque_limit,
                     dtype=float)
    over = np.abs(tau) > lim
    if over.any():
        i, j = np.argwhere(over)[0]
        _fail(path, f"{where(i)}: joint {(2, 5)[j]} needs {tau[i, j]:.4g} N m, beyond the "
                    f"torque limit {lim[j]:.4g} N m (slow the motion down)")
    return {"min_singularity_measure": float(min(s1.min(), s2.min())),
            "max_abs_omega_rad_s": np.abs(w).max(0).tolist(),
            "max_abs_feedforward_torque_Nm": np.abs(tau).max(0).tolist()}


def load_trajectory(path, params: FiveBarParams, rate_hz: float, *,
                    singularity_margin: float | None = None, max_velocity=None,
                    duration: float | None = None):
    """Read, sample at ``rate_hz`` and check one trajectory file (``read_trajectory_file``,
    ``sample_trajectory``, ``check_file_points``, ``check_feasible``).
    Returns (Trajectory, info dict: the file's ``describe()`` plus the margins met)."""
    from fivebar_jax.model import kinematics as kin

    tf = read_trajectory_file(path)
    check_file_points(tf, params)
    try:
        traj = sample_trajectory(tf, params, rate_hz, duration)
    except ValueError as exc:  # e.g. ticks: too short for the rate
        _fail(tf.path, str(exc))
    margin = kin.DEFAULT_SINGULARITY_MARGIN if singularity_margin is None else singularity_margin
    info = tf.describe() | check_feasible(tf.path, params, traj, singularity_margin=margin,
                                          max_velocity=max_velocity)
    return traj, info


def stack_references(trajectories):
    """Trajectories of different lengths as one reference batch (theta, omega, alpha), each
    (B, T, 2): shorter ones hold their last point at rest up to the longest."""
    import jax.numpy as jnp

    n = max(int(tr.theta.shape[0]) for tr in trajectories)
    out = [[], [], []]
    for traj in trajectories:
        pad = n - int(traj.theta.shape[0])
        for k, x in enumerate(traj.reference):
            x = jnp.asarray(x)
            fill = jnp.repeat(x[-1:], pad, 0) if k == 0 else jnp.zeros((pad, 2), x.dtype)
            out[k].append(jnp.concatenate([x, fill]))
    return tuple(jnp.stack(o) for o in out)


def trajectory_csv_text(traj, space: str = "joint", comment: str | None = None) -> str:
    """CSV text of a sampled ``Trajectory``: joint space (t, theta2, theta5, omega2, omega5,
    alpha2, alpha5) or task space (t, x, y), 17 significant digits."""
    t = np.asarray(traj.t, dtype=float)[:, None]
    if space == "joint":
        names = JOINT_COLUMNS + JOINT_RATES + JOINT_ACCELERATIONS
        data = np.hstack([t] + [np.asarray(x, dtype=float) for x in traj.reference])
    elif space == "task":
        names, data = TASK_COLUMNS, np.hstack([t, np.asarray(traj.xy, dtype=float)])
    else:
        raise ValueError(f"space must be 'joint' or 'task', got {space!r}")
    buf = io.StringIO()
    for line in (comment or "").splitlines():
        buf.write(f"# {line}\n")
    buf.write(",".join(names) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.17g")
    return buf.getvalue()


def write_trajectory(path, traj, space: str = "joint", comment: str | None = None) -> str:
    """Write a sampled trajectory atomically (``trajectory_csv_text``)."""
    write_text_atomic(path, trajectory_csv_text(traj, space, comment))
    return str(path)


def load_trajectories(paths, params: FiveBarParams, rate_hz: float, *,
                      singularity_margin: float | None = None, max_velocity=None,
                      duration: float | None = None):
    """``load_trajectory`` of each path; (list of Trajectory, list of info dicts)."""
    loaded = [load_trajectory(p, params, rate_hz, singularity_margin=singularity_margin,
                              max_velocity=max_velocity, duration=duration) for p in paths]
    return [t for t, _ in loaded], [i for _, i in loaded]
