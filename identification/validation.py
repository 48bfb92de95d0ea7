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


def idim_prediction(samples: pre.Samples, template, pi):
    """Torque (N, 2) the inverse model of ``pi`` predicts from the filtered motion."""
    th, w, a = (jnp.asarray(x) for x in (samples.theta, samples.omega, samples.alpha))
    y = np.asarray(reg.regressor(template, th, w, a))
    return y @ np.asarray(pi) + np.asarray(reg.stribeck_torque(template, w))


def idim_errors(samples: pre.Samples, template, pi) -> dict:
    """Relative RMS torque error of the inverse model against the filtered measured torque:
    on the rows used for identification ("kept") and on every row but the edges ("all")."""
    pred = idim_prediction(samples, template, pi)
    inner = np.ones(len(samples.t), bool)
    edge = max(1, int(np.ceil(2.0 / (samples.cutoff_hz * (samples.t[1] - samples.t[0])))))
    inner[:edge] = inner[-edge:] = False
    keep = samples.keep
    return {"kept": relative_rms(pred[keep], samples.tau[keep]),
            "all": relative_rms(pred[inner], samples.tau[inner]),
            "rms_torque": float(np.sqrt(np.mean(samples.tau[inner] ** 2)))}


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


def write_plots(out_dir, samples, template, pi, base, results, std, problem, title):
    """The plot set: torque.png (measured vs predicted on ``samples``), residuals.png
    (identification residuals per joint), parameters.png. Returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    pred = idim_prediction(samples, template, pi)
    res = problem.y - problem.Y @ np.asarray(pi)
    return [
        plot_torque(os.path.join(out_dir, "torque.png"), samples.t, samples.tau, pred, title),
        plot_residuals(os.path.join(out_dir, "residuals.png"),
                       [res[problem.joint == j] for j in (0, 1)]),
        plot_parameters(os.path.join(out_dir, "parameters.png"), base, results, std),
    ]
