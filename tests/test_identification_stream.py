"""Streaming identification equals the whole-log computation: logs read chunk by chunk (and
resampled per chunk), filtered a window at a time, equations compressed to QR factors per
(fold group, joint), and ``identify`` with every bound forced small against the default
(one window per short log)."""

import numpy as np
import pytest

from fivebar_jax import inverse_dynamics
from fivebar_jax.control import trajectories as tr
from fivebar_jax.io.log_csv import write_log
from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import logio
from fivebar_jax.identification import pipeline
from fivebar_jax.identification import preprocess as pre
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification import standard as std


def _log(path, seed, duration=4.0, jitter=0.0):
    """A log of the hidden robot's torque (plus noise) along a random excitation."""
    prior = gen.cad_prior()
    rng = np.random.default_rng(seed)
    t = tr.ticks(duration, 1000.0)
    traj, _ = gen.random_excitation(prior, t, rng)
    tau = np.asarray(inverse_dynamics(gen.hidden_robot(), traj.theta, traj.omega, traj.alpha))
    tau = tau + rng.normal(0.0, 0.005, tau.shape)
    th = np.asarray(traj.theta)
    t = np.asarray(t) + rng.uniform(-jitter, jitter, len(t)) * 1e-3
    write_log(path, {"t": t, "theta2": th[:, 0], "theta5": th[:, 1],
                     "tau2": tau[:, 0], "tau5": tau[:, 1]})
    return str(path)


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    return [_log(d / f"run_{k}.csv", k) for k in range(3)]


def test_chunked_rows_equal_the_file_resampled_at_once(tmp_path, monkeypatch):
    """A jittery log read a chunk at a time (and interpolated onto the grid per chunk) equals
    numpy's interpolation of the whole parsed file; a held and a re-read log agree."""
    path = _log(tmp_path / "jitter.csv", 7, duration=3.0, jitter=0.1)
    names, data, _ = logio._parse_csv(path)
    prior = gen.cad_prior()
    monkeypatch.setattr(logio, "CHUNK_ROWS", 700)
    source, problems = logio.scan_log(path, prior, held_rows=0)
    assert problems == [] and source.resampled and source.held is None
    t = data[:, names.index("t")]
    step = (t[-1] - t[0]) / (len(t) - 1)
    grid = t[0] + step * np.arange(source.n)
    for rows in (None, 1234):
        log = source.head(rows)
        m = source.n if rows is None else rows
        np.testing.assert_array_equal(log.t, grid[:m])
        for field, cols in (("theta", ("theta2", "theta5")), ("tau", ("tau2", "tau5"))):
            want = np.column_stack([np.interp(grid[:m], t, data[:, names.index(c)])
                                    for c in cols])
            np.testing.assert_array_equal(getattr(log, field), want)
    held, _ = logio.scan_log(path, prior)
    assert held.held is not None
    np.testing.assert_array_equal(held.head().tau, source.head().tau)


@pytest.mark.parametrize("method", ["butter", "savgol"])
def test_windowed_preprocessing_equals_the_whole_log(paths, method):
    """Windows of 700 rows (each widened by ``filter_margin``) give the whole log's samples:
    the same decimated times and kept rows, filtered values to 1e-9 of their range."""
    prior = gen.cad_prior()
    log = logio.read_log(paths[0], prior)
    source, _ = logio.scan_log(paths[0], prior, held_rows=0)
    whole = pre.preprocess(log, 20.0, method, torque_delay_s=1.3e-3)
    assert pre.filter_margin(20.0, log.rate_hz, method) < log.n // 3  # windows short of the log
    pieces = [s for s, _ in pre.preprocess_chunks(source, 20.0, method, torque_delay_s=1.3e-3,
                                                  window_rows=700)]
    assert len(pieces) > 4
    parts = pre.concat_samples(pieces)
    np.testing.assert_array_equal(parts.t, whole.t)
    np.testing.assert_array_equal(parts.keep, whole.keep)
    for name in ("theta", "omega", "alpha", "tau"):
        a, b = getattr(parts, name), getattr(whole, name)
        assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(b)), name


def test_compressed_problem_equals_the_stacked_rows(paths):
    """OLS, WLS (covariance, per-joint sigma, condition number), the fit error and the
    jackknife over blocks (two logs) from the QR factors, accumulated in uneven chunks, equal
    numpy's least squares on the stacked rows."""
    prior = gen.cad_prior()
    base = reg.base_parameters(prior)
    samples = [pre.preprocess(logio.read_log(p, prior)) for p in paths[:2]]
    rows = est.equations(samples, prior)
    counts = [int(np.sum(rows.run == r)) for r in (0, 1)]
    builder = est.ProblemBuilder(2, counts)
    builder.FLUSH_ROWS = 50
    rng = np.random.default_rng(0)
    for r in (0, 1):
        idx = np.flatnonzero(rows.run == r)
        for chunk in np.split(idx, np.sort(rng.choice(len(idx), 6, replace=False))):
            builder.add(r, rows.Y[chunk], rows.y[chunk], rows.joint[chunk])
    problem = builder.problem()
    assert problem.n == rows.n and len(problem.labels) == 8  # 2 logs x 4 blocks

    a_rows = base.columns(rows.Y)
    ols = est.ordinary_ls(problem, base)
    x_ols = np.linalg.lstsq(a_rows, rows.y, rcond=None)[0]
    np.testing.assert_allclose(ols.pi_base, x_ols, rtol=1e-9, atol=1e-13)
    res = rows.y - a_rows @ x_ols
    dof = rows.n - base.n_base
    sigma = [np.sqrt(np.sum(res[rows.joint == j] ** 2) / (dof * np.mean(rows.joint == j)))
             for j in (0, 1)]
    np.testing.assert_allclose(ols.sigma, sigma, rtol=1e-9)
    wls = est.weighted_ls(problem, base)
    w = 1.0 / np.asarray(sigma)[rows.joint]
    aw, bw = a_rows * w[:, None], rows.y * w
    x = np.linalg.lstsq(aw, bw, rcond=None)[0]
    np.testing.assert_allclose(wls.pi_base, x, rtol=1e-9, atol=1e-13)
    cov = np.sum((bw - aw @ x) ** 2) / dof * np.linalg.inv(aw.T @ aw)
    np.testing.assert_allclose(wls.cov, cov, rtol=1e-7, atol=1e-9 * np.abs(cov).max())
    np.testing.assert_allclose(wls.cond, np.linalg.cond(aw), rtol=1e-9)
    pi = est.standard_from_ls(wls, base, reg.vector_from_params(prior))
    np.testing.assert_allclose(est.fit_error(problem, pi),
                               np.sqrt(np.mean((rows.Y @ pi - rows.y) ** 2))
                               / np.sqrt(np.mean(rows.y ** 2)), rtol=1e-9)
    fits, _, labels = std.jackknife(problem, base, wls.weights)
    groups = est.fold_groups(rows)
    np.testing.assert_array_equal(labels, np.unique(groups))
    for fit, g in zip(fits, labels):
        keep = groups != g
        np.testing.assert_allclose(fit, np.linalg.lstsq(aw[keep], bw[keep], rcond=None)[0],
                                   rtol=1e-7, atol=1e-10)


@pytest.mark.slow
def test_identify_streamed_equals_whole_logs(paths, monkeypatch):
    """``identify`` on two logs (jackknife blocks) and a held-out one with its logs re-read a
    chunk at a time and filtered in windows of 1,000 rows equals the default (each log read
    once, one window): base parameters to 1e-9 of the largest, the LMI estimate to 1e-7."""
    prior = gen.cad_prior()
    kw = dict(holdout=[paths[2]], prior=prior, ranges=False, latency=False)
    _, whole = pipeline.identify(paths[:2], **kw)
    monkeypatch.setitem(pipeline.LIMITS, "held_rows", 0)
    monkeypatch.setitem(pipeline.LIMITS, "window_rows", 1000)
    monkeypatch.setattr(logio, "CHUNK_ROWS", 900)
    _, streamed = pipeline.identify(paths[:2], **kw)
    assert streamed["equations"] == whole["equations"]
    assert streamed["rows_dropped_fraction"] == whole["rows_dropped_fraction"]
    for m in ("ls", "wls", "lmi"):
        # relative to the largest: the windows' filtered angles differ from the whole log's
        # by rounding (~1e-13 rad), which the second derivative amplifies to ~1e-9 of alpha
        a, b = ([row[m] for row in r["base_parameters"]] for r in (streamed, whole))
        np.testing.assert_allclose(a, b, rtol=0, atol=(1e-9 if m != "lmi" else 1e-7)
                                   * np.max(np.abs(b)))
    np.testing.assert_allclose(streamed["condition_number"], whole["condition_number"],
                               rtol=1e-9)
    np.testing.assert_allclose(streamed["residual_std"]["wls"], whole["residual_std"]["wls"],
                               rtol=1e-9)
    jack = [[row["jackknife_std"] for row in r["identifiability"]["base"]]
            for r in (streamed, whole)]
    np.testing.assert_allclose(jack[0], jack[1], rtol=1e-7)
    assert streamed["identifiability"]["jackknife_groups"] == 8
    for m in ("ls", "wls", "lmi"):
        for a, b in zip(streamed["holdout_error"][m]["idim"], whole["holdout_error"][m]["idim"]):
            np.testing.assert_allclose([a[k] for k in sorted(a)], [b[k] for k in sorted(b)],
                                       rtol=1e-7)
