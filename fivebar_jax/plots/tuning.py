"""Figures of ``fivebar tune``: the cost over evaluations, tracking before/after per
reference, RMS error by reference."""

from __future__ import annotations

import numpy as np

from fivebar_jax.plots.figure import plt, save_figure


def plot_loss(path, history, title):
    loss = np.array([h["loss"] for h in history], dtype=float)
    # steps the optimiser tried outside the stable region carry a penalty, not a loss
    rejected = ~np.isfinite(loss) | ~np.array([h.get("stable", True) for h in history])
    loss[rejected] = np.nan
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(loss, ".", ms=3, color="0.6",
                label="evaluated" + (f" ({int(rejected.sum())} rejected steps not shown)"
                                     if rejected.any() else ""))
    ax.semilogy(np.fmin.accumulate(np.where(np.isnan(loss), np.inf, loss)), "C0",
                label="best so far")
    ax.set(xlabel="cost evaluation", ylabel="loss", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)


def plot_tracking(path, ts, errors_before, errors_after, titles, floor):
    """|theta_ref - theta| of each joint over time, initial vs tuned gains, one panel per
    reference; ts, errors_*: lists (one (T,) / (T, 2) array per reference)."""
    n = len(titles)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        for j, ls in enumerate(("-", "--")):
            ax.semilogy(ts[i], np.abs(errors_before[i][:, j]) + 1e-9, ls, color="C3", lw=0.6,
                        label=f"initial, joint {(2, 5)[j]}")
            ax.semilogy(ts[i], np.abs(errors_after[i][:, j]) + 1e-9, ls, color="C0", lw=0.6,
                        label=f"tuned, joint {(2, 5)[j]}")
        ax.axhline(floor, color="k", ls=":", lw=0.8, label="quantisation RMS")
        ax.set(ylabel="|error| [rad]", title=titles[i])
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_error_by_period(path, labels, rms_before, rms_after, floor, xlabel="circle period"):
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(x - 0.2, rms_before, 0.4, color="C3", label="initial gains")
    ax.bar(x + 0.2, rms_after, 0.4, color="C0", label="tuned gains")
    ax.axhline(floor, color="k", ls=":", label="quantisation RMS q / sqrt(12)")
    ax.set_yscale("log")
    ax.set_xticks(x, labels, rotation=20 if len(labels) > 4 else 0, fontsize=7)
    ax.set(xlabel=xlabel, ylabel="RMS joint error [rad]",
           title="Tracking before and after tuning")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)
