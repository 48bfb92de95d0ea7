"""Uncertainty, held-out torque prediction and the plot set of an identification."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import preprocess as pre
from fivebar_jax.identification import regressor as reg


def relative_rms(pred, meas) -> float:
    """sqrt(mean((pred - meas)^2)) / sqrt(mean(meas^2)), pooled over joints."""
    pred, meas = np.asarray(pred), np.asarray(meas)
    return float(np.sqrt(np.mean((pred - meas) ** 2)) / np.sqrt(np.mean(meas**2)))


def idim_prediction(samples: pre.Samples, template, pi, block: int | None = None):
    """Torque (N, 2) the inverse model of ``pi`` predicts from the filtered motion (block:
    samples per regressor call, ``regressor.regressor_rows``)."""
    return idim_predictions(samples, template, {"pi": pi}, block=block)["pi"]


def idim_predictions(samples: pre.Samples, template, estimates: dict,
                     pad_to: int | None = None, block: int | None = None) -> dict:
    """{name: torque (N, 2)} the inverse model of each standard vector in ``estimates``
    predicts from the filtered motion (one regressor evaluation for all; pad_to, block: see
    ``regressor.regressor_rows``)."""
    y = reg.regressor_rows(template, samples.theta, samples.omega, samples.alpha,
                           block=block, pad_to=pad_to)
    strib = np.asarray(reg.stribeck_torque(template, jnp.asarray(samples.omega)))
    return {m: y @ np.asarray(pi) + strib for m, pi in estimates.items()}


def idim_errors_streamed(pieces, n_samples: int, template, estimates: dict,
                         pad_to: int | None = None) -> dict:
    """``idim_errors`` of each estimate ({name: pi (22,)}) over a log's samples given as
    consecutive pieces (``preprocess.preprocess_chunks``) of ``n_samples`` in all: the sums
    of squares are accumulated piece by piece (pad_to: see ``regressor.regressor_rows``).
    Returns {name: idim_errors' dict}."""
    sums = {m: np.zeros(5) for m in estimates}  # kept: err, meas; all: err, meas; rows
    kept_rows, start, edge = 0, 0, None
    for s in pieces:
        if edge is None:
            dt = s.t[1] - s.t[0]
            edge = max(1, int(np.ceil(2.0 / (s.cutoff_hz * dt))))
        idx = start + np.arange(len(s.t))
        start += len(s.t)
        inner = (idx >= edge) & (idx < n_samples - edge)
        kept_rows += int(s.keep.sum())
        for m, pred in idim_predictions(s, template, estimates, pad_to).items():
            err2, meas2 = (pred - s.tau) ** 2, s.tau ** 2
            sums[m] += [err2[s.keep].sum(), meas2[s.keep].sum(), err2[inner].sum(),
                        meas2[inner].sum(), 2 * int(inner.sum())]
    out = {}
    for m, (ek, mk, ea, ma, rows) in sums.items():
        out[m] = {"kept": float(np.sqrt(ek / kept_rows) / np.sqrt(mk / kept_rows)),
                  "all": float(np.sqrt(ea / rows) / np.sqrt(ma / rows)),
                  "rms_torque": float(np.sqrt(ma / rows))}
    return out


def idim_errors(samples: pre.Samples, template, pi) -> dict:
    """Relative RMS torque error of the inverse model against the filtered measured torque:
    on the rows used for identification ("kept") and on every row but the edges ("all")."""
    return idim_errors_streamed([samples], len(samples.t), template, {"pi": pi})["pi"]


def closed_loop_errors(logs, template, pi, cutoff_hz: float, substeps: int = 1) -> list:
    """Per log: relative RMS of the closed-loop simulated torque (the log's reference and
    controller, the analytic plant of ``pi``) against the measured torque, both low-passed
    at ``cutoff_hz`` (the torque noise is white; the comparison is on the motion's band),
    and unfiltered ("raw")."""
    sim = est.simulate_torque(pi, template, logs, substeps)
    out = []
    for k, log in enumerate(logs):
        s = sim[k, :log.n]
        f_s = pre.lowpass(s, cutoff_hz, log.rate_hz)
        f_m = pre.lowpass(log.tau, cutoff_hz, log.rate_hz)
        out.append({"path": log.path, "filtered": relative_rms(f_s, f_m),
                    "raw": relative_rms(s, log.tau), "simulated": s})
    return out


def base_table(base, results: dict, std) -> list:
    """Rows {name, <method>: value, std, rel_std} for the report."""
    rows = []
    for i, name in enumerate(base.names):
        row = {"name": name}
        for m, vals in results.items():
            row[m] = float(vals[i])
        row["std"] = float(std[i])
        ref = results.get("wls", next(iter(results.values())))[i]
        row["rel_std_percent"] = float(100.0 * std[i] / abs(ref)) if ref != 0 else None
        rows.append(row)
    return rows


def plot_torque(path, t, measured, predicted, title):
    from fivebar_jax.plots.figure import plt, save_figure

    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(t, measured[:, j], lw=1.0, label="measured (filtered)")
        ax.plot(t, predicted[:, j], lw=1.0, ls="--", label="predicted")
        ax.set_ylabel(f"tau{(2, 5)[j]} [N m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_residuals(path, residual_by_joint):
    from fivebar_jax.plots.figure import plt, save_figure

    fig, ax = plt.subplots(figsize=(6, 4))
    for j, r in enumerate(residual_by_joint):
        ax.hist(np.asarray(r) * 1e3, bins=60, alpha=0.6, label=f"joint {(2, 5)[j]}")
    ax.set_xlabel("torque residual [mN m]")
    ax.set_ylabel("rows")
    ax.legend()
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_parameters(path, base, results: dict, std):
    """Base-parameter estimates of each method relative to WLS, with 2-sigma bars."""
    from fivebar_jax.plots.figure import plt, save_figure

    ref = np.asarray(results.get("wls", next(iter(results.values()))))
    scale = np.where(np.abs(ref) > 0, np.abs(ref), 1.0)
    x = np.arange(base.n_base)
    fig, ax = plt.subplots(figsize=(max(8, 0.6 * base.n_base), 4.5))
    width = 0.8 / len(results)
    for i, (m, vals) in enumerate(results.items()):
        ax.bar(x + (i - (len(results) - 1) / 2) * width, np.asarray(vals) / scale, width,
               label=m, yerr=2 * np.asarray(std) / scale if m == "wls" else None, capsize=2)
    ax.set_xticks(x)
    ax.set_xticklabels([reg.PARAM_NAMES[j] + ("+..." if "+" in n or "-" in n[1:] else "")
                        for j, n in zip(base.independent, base.names)], rotation=60,
                       fontsize=8)
    ax.set_ylabel("estimate / |WLS estimate|  (bars: 2 sigma)")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    return save_figure(fig, path)


def write_plots(out_dir, samples, template, pi, base, results, std, problem, title,
                block: int | None = None):
    """The plot set: torque.png (measured vs predicted on ``samples``), residuals.png
    (residuals per joint of ``problem``'s rows: ``estimators.Equations``, e.g. the first of
    the fit's), parameters.png. block: samples per regressor call (``idim_prediction``).
    Returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    pred = idim_prediction(samples, template, pi, block)
    res = problem.y - problem.Y @ np.asarray(pi)
    return [
        plot_torque(os.path.join(out_dir, "torque.png"), samples.t, samples.tau, pred, title),
        plot_residuals(os.path.join(out_dir, "residuals.png"),
                       [res[problem.joint == j] for j in (0, 1)]),
        plot_parameters(os.path.join(out_dir, "parameters.png"), base, results, std),
    ]


def exact_state_errors(trace, template, pi, rate_hz: float, min_speed: float = 0.05) -> dict:
    """Model error of ``pi`` on a simulated run, free of the data's errors: the inverse model
    at the true (simulator's) states against the torque the plant received.

    trace: a ``rollout.Trace`` whose tau_applied is what the plant received over each tick
    (``generate.simulate_log``'s, noise included). The torque held over tick k moves the
    state from k to k + 1, so the inverse model is evaluated at the tick's midpoint
    (mean angle and rate) with alpha = (omega_{k+1} - omega_k) * rate_hz: exact to O(dt^2).
    Returns relative RMS errors over every tick ("all") and over ticks where both joints
    move faster than ``min_speed`` [rad/s] ("moving": at rest a dry friction that sticks
    takes any value within its limit, which no function of the motion can predict).
    """
    from fivebar_jax.model.dynamics import inverse_dynamics

    th, w, tau = (np.asarray(x) for x in (trace.theta, trace.omega, trace.tau_applied))
    th_mid, w_mid = 0.5 * (th[1:] + th[:-1]), 0.5 * (w[1:] + w[:-1])
    alpha = (w[1:] - w[:-1]) * float(rate_hz)
    p = reg.params_from_vector(jnp.asarray(pi), template)
    pred = np.asarray(inverse_dynamics(p, jnp.asarray(th_mid), jnp.asarray(w_mid),
                                       jnp.asarray(alpha)))
    moving = np.all(np.abs(w_mid) > min_speed, axis=1)
    return {"all": relative_rms(pred, tau[:-1]),
            "moving": relative_rms(pred[moving], tau[:-1][moving]),
            "moving_fraction": float(np.mean(moving))}
