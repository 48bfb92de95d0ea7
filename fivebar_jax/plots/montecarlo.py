"""Figures of ``fivebar montecarlo``: histograms of the per-rollout metrics (with the spec's
bounds and P(spec)), the error envelope over the recorded rollouts, and the worst cases' traces
against the spec."""

from __future__ import annotations

import numpy as np

from fivebar_jax.plots.figure import plt, save_figure


def plot_histograms(path, samples, stats, spec=None):
    """Histograms of RMS / max error [rad], peak torque [N m] and saturated time [s] of the
    rollouts that did not fail, with p50/p95/p99 and the spec's bounds; P(spec) in the title."""
    ok = ~samples["failed"]
    panels = (("rms_error", "RMS joint error [rad]"), ("max_error", "max joint error [rad]"),
              ("peak_torque", "peak |torque| [N m]"), ("saturation_time", "saturated time [s]"))
    fig, axes = plt.subplots(2, 2, figsize=(9, 6))
    for ax, (name, label) in zip(axes.ravel(), panels):
        vals = samples[name][ok]
        ax.hist(vals, bins=50, color="C0")
        if vals.size:
            for q, ls in ((50, "-"), (95, "--"), (99, ":")):
                ax.axvline(np.percentile(vals, q), color="k", ls=ls, lw=0.8, label=f"p{q}")
        bound = None if spec is None else next(
            (b["bound"] for b in spec["spec"].values() if b["metric"] == name), None)
        if bound is not None:
            ax.axvline(bound, color="C3", lw=1.2, label="spec")
        ax.set(xlabel=label, ylabel="rollouts")
        ax.legend(fontsize=7)
    title = (f"Monte Carlo: {stats['n']} rollouts, failure rate "
             f"{100 * stats['failure_rate']:.2f} %")
    if spec is not None:
        lo, hi = spec["interval"]
        title += (f"; P(spec) {100 * spec['p']:.2f} % ({100 * spec['confidence']:g} %: "
                  f"{100 * lo:.2f}-{100 * hi:.2f} %)")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_envelope(path, envelope, floor):
    """Percentile bands of |error| [rad] per joint over the recorded rollouts, against the
    quantisation RMS ``floor`` [rad]."""
    t, env, qs = envelope["t"], np.asarray(envelope["abs_error"]), envelope["percentiles"]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for j, ax in enumerate(axes):
        lo, hi = qs.index(5), qs.index(95)
        ax.fill_between(t, env[lo, :, j] + 1e-9, env[hi, :, j] + 1e-9, color="C0", alpha=0.3,
                        label="5-95 %")
        ax.semilogy(t, env[qs.index(50), :, j] + 1e-9, "C0", lw=0.8, label="median")
        ax.semilogy(t, env[qs.index(99), :, j] + 1e-9, "C3", lw=0.6, label="99 %")
        ax.axhline(floor, color="k", ls=":", lw=0.8, label="quantisation RMS")
        ax.set(ylabel=f"|error| joint {(2, 5)[j]} [rad]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[0].set_title(f"Error envelope over {envelope['n_traces']} recorded rollouts")
    axes[1].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_worst_cases(path, t, cases, spec):
    """|error| per joint [rad] and max |torque| [N m] over time t [s] of the rollouts of least
    margin to the spec, with its bounds."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    bounds = {k: b["bound"] for k, b in spec["spec"].items()}
    for rank, index in enumerate(cases["index"]):
        err = np.abs(np.asarray(cases["error"][rank]))
        tau = np.asarray(cases["tau"][rank])
        label = f"rollout {int(index)}" + (" (failed)" if cases["failed"][rank] else "")
        for j, ax in enumerate(axes[:2]):
            ax.semilogy(t, err[:, j] + 1e-12, lw=0.8, color=f"C{rank}", label=label)
        axes[2].plot(t, np.max(np.abs(tau), axis=1), lw=0.8, color=f"C{rank}", label=label)
    for j, ax in enumerate(axes[:2]):
        if "max" in bounds:
            ax.axhline(bounds["max"], color="k", ls="--", lw=0.8, label="spec max")
        if "rms" in bounds:
            ax.axhline(bounds["rms"], color="k", ls=":", lw=0.8, label="spec RMS")
        ax.set(ylabel=f"|error| joint {(2, 5)[j]} [rad]")
        ax.grid(alpha=0.3)
    if "torque" in bounds:
        axes[2].axhline(bounds["torque"], color="k", ls="--", lw=0.8, label="spec torque")
    axes[2].set(ylabel="max |torque| [N m]", xlabel="t [s]")
    axes[2].grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    axes[0].set_title(f"The {len(cases['index'])} rollouts of least margin to the spec")
    return save_figure(fig, path)
