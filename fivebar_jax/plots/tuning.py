"""Figures of ``fivebar tune``: the cost over evaluations, tracking before/after, RMS error by
circle period."""

from __future__ import annotations

import numpy as np

from fivebar_jax.plots.figure import plt, save_figure


def plot_loss(path, history, title):
    loss = np.array([h["loss"] for h in history], dtype=float)
    loss[~np.isfinite(loss) | (loss >= 1e12)] = np.nan  # rejected steps (outside the region)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(loss, ".", ms=3, color="0.6", label="evaluated")
    ax.semilogy(np.fmin.accumulate(np.where(np.isnan(loss), np.inf, loss)), "C0",
                label="best so far")
    ax.set(xlabel="cost evaluation", ylabel="loss", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)


def plot_tracking(path, t, errors_before, errors_after, periods, floor):
    """|theta_ref - theta| of each joint over time, initial vs tuned gains, per period."""
    n = len(periods)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        for j, ls in enumerate(("-", "--")):
            ax.semilogy(t, np.abs(errors_before[i, :, j]) + 1e-9, ls, color="C3", lw=0.6,
                        label=f"initial, joint {(2, 5)[j]}")
            ax.semilogy(t, np.abs(errors_after[i, :, j]) + 1e-9, ls, color="C0", lw=0.6,
                        label=f"tuned, joint {(2, 5)[j]}")
        ax.axhline(floor, color="k", ls=":", lw=0.8, label="quantisation RMS")
        ax.set(ylabel="|error| [rad]", title=f"circle period {periods[i]:g} s")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_error_by_period(path, periods, rms_before, rms_after, floor):
    x = np.arange(len(periods))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(x - 0.2, rms_before, 0.4, color="C3", label="initial gains")
    ax.bar(x + 0.2, rms_after, 0.4, color="C0", label="tuned gains")
    ax.axhline(floor, color="k", ls=":", label="quantisation RMS q / sqrt(12)")
    ax.set_yscale("log")
    ax.set_xticks(x, [f"{p:g} s" for p in periods])
    ax.set(xlabel="circle period", ylabel="RMS joint error [rad]",
           title="Tracking before and after tuning")
    ax.legend()
    return save_figure(fig, path)
