"""Figures of ``fivebar sweep``: tracking error against speed, and the tuning sweep's
error-effort front."""

from __future__ import annotations

import numpy as np

from fivebar_jax.plots.figure import plt, save_figure


def plot_error_vs_speed(path, rows):
    """RMS joint error against the end effector's speed, one line per gain set and circle
    (diameter, centre); rows: ``studies.sweep.run_sweep``'s rows."""
    fig, ax = plt.subplots(figsize=(7, 4))
    names = sorted({r["gains"] for r in rows}, key=[r["gains"] for r in rows].index)
    for k, name in enumerate(names):
        groups = {}
        for r in rows:
            if r["gains"] == name and r["period_s"] is not None:
                groups.setdefault((r["diameter_m"], r["center_x_m"], r["center_y_m"]), []).append(r)
        for g, (key, rs) in enumerate(groups.items()):
            rs = sorted(rs, key=lambda r: r["speed_m_s"])
            ax.loglog([r["speed_m_s"] for r in rs], [r["rms_error_rad"] for r in rs],
                      "o-" if g == 0 else "s--", color=f"C{k % 10}", ms=3, lw=1,
                      label=f"{name}, d={key[0] * 1e3:g} mm, c=({key[1]:g}, {key[2]:g})")
    ax.set(xlabel="end-effector speed on the circle [m/s]", ylabel="RMS joint error [rad]",
           title="Tracking error vs speed")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6)
    return save_figure(fig, path)


def plot_pareto(path, tuned, front):
    """RMS joint error against RMS torque of the tuned sets, the non-dominated ones (indices
    ``front``, sorted by torque) joined; tuned: ``run_sweep``'s "tuned"."""
    x = np.array([t["rms_torque_Nm"] for t in tuned])
    y = np.array([t["rms_error_rad"] for t in tuned])
    front = np.asarray(front, dtype=int)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(x, y, c="0.5", s=18, label="tuned gain sets")
    ax.plot(x[front], y[front], "C0o-", label="Pareto front")
    for t, xi, yi in zip(tuned, x, y):
        ax.annotate(f"w={t['effort_weight']:g}", (xi, yi), fontsize=6,
                    textcoords="offset points", xytext=(3, 3))
    ax.set(xlabel="RMS torque [N m]", ylabel="RMS joint error [rad]", yscale="log",
           title="Tracking error vs effort (tuning sweep)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)
