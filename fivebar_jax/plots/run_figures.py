"""Standard figures of a closed-loop run (the paper's Figs. 7-10 and their kin)."""

from __future__ import annotations

import numpy as np

from fivebar_jax.plots.figure import plt, save_figure

JOINTS = ("joint 2 (theta2)", "joint 5 (theta5)")


def plot_path(path, xy_ref, xy, title="End-effector path"):
    """Reference vs actual path of P, in mm (the paper's Fig. 7)."""
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(1e3 * np.asarray(xy_ref)[:, 0], 1e3 * np.asarray(xy_ref)[:, 1], "k--", lw=1,
            label="reference")
    ax.plot(1e3 * np.asarray(xy)[:, 0], 1e3 * np.asarray(xy)[:, 1], "C0", lw=1, label="actual")
    ax.set(xlabel="x [mm]", ylabel="y [mm]", title=title, aspect="equal")
    ax.legend()
    return save_figure(fig, path)


def plot_joint_series(path, t, series, ylabel, title, labels=JOINTS):
    """Two joints' series (T, 2) against time."""
    s = np.asarray(series)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for j in range(2):
        ax.plot(np.asarray(t), s[:, j], lw=1, label=labels[j])
    ax.set(xlabel="t [s]", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def plot_torques(path, t, tau, limit=None, title="Joint torques"):
    """Applied torques (T, 2) with the saturation limit (the paper's Fig. 10)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    tau = np.asarray(tau)
    for j in range(2):
        ax.plot(np.asarray(t), tau[:, j], lw=1, label=JOINTS[j])
    if limit is not None:
        for lim in np.unique(np.asarray(limit)):
            ax.axhline(lim, color="r", ls=":", lw=0.8)
            ax.axhline(-lim, color="r", ls=":", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="torque [N m]", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def run_figures(out_dir, traj, trace, xy, limit=None, prefix=""):
    """Path, joint errors, velocity errors and torques of one run; returns the PNG paths."""
    import os

    t = np.asarray(traj.t)
    f = lambda name: os.path.join(out_dir, f"{prefix}{name}.png")  # noqa: E731
    return [
        plot_path(f("path"), traj.xy, xy),
        plot_joint_series(f("joint_errors"), t, np.asarray(traj.theta) - np.asarray(trace.theta),
                          "theta_ref - theta [rad]", "Joint position errors"),
        plot_joint_series(f("velocity_errors"), t,
                          np.asarray(traj.omega) - np.asarray(trace.omega),
                          "omega_ref - omega [rad/s]", "Joint velocity errors"),
        plot_torques(f("torques"), t, trace.tau_applied, limit),
    ]
