"""An animation of the robot following its path, drawn from the model: the links from the
logged joint angles by forward kinematics (base points, knees C and D, end effector P), the
reference path and the path P has traced so far.

GIF through matplotlib's PillowWriter; MP4 through FFMpegWriter when ffmpeg is installed and
the path ends in .mp4.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from fivebar_jax.model.params import FiveBarParams

MAX_FRAMES = 100


def robot_frames(params: FiveBarParams, theta):
    """Points to draw per sample, each (T, 2) [m]: A, B (base), C, D (knees), P."""
    import jax.numpy as jnp

    from fivebar_jax.model import kinematics as kin

    th = jnp.asarray(theta)
    a, b = kin.base_points(params)
    c, d = kin.knee_points(params, th)
    p = kin.forward_kinematics(params, th)
    n = th.shape[0]
    return {"A": np.broadcast_to(np.asarray(a), (n, 2)), "B": np.broadcast_to(np.asarray(b),
                                                                              (n, 2)),
            "C": np.asarray(c), "D": np.asarray(d), "P": np.asarray(p)}


def animate_robot(path, params: FiveBarParams, t, theta, theta_ref=None, title=None,
                  fps: int = 20, max_frames: int = MAX_FRAMES, dpi: int = 70) -> str:
    """Write the animation of the robot at joint angles ``theta`` (T, 2) [rad] over times
    ``t`` (T,) [s] to ``path`` (.gif, or .mp4 with ffmpeg), at most ``max_frames`` frames
    evenly spread over the run; ``theta_ref`` (T, 2) draws the reference path of P. Written
    through a temporary file (never half-written). Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    t = np.asarray(t, dtype=float)
    pts = robot_frames(params, theta)
    ref = None if theta_ref is None else robot_frames(params, theta_ref)["P"]
    frames = np.unique(np.linspace(0, len(t) - 1, min(max_frames, len(t))).astype(int))
    every = np.vstack([pts[k] for k in "ABCDP"] + ([ref] if ref is not None else []))
    lo, hi = np.nanmin(every, 0), np.nanmax(every, 0)
    pad = 0.08 * float(np.max(hi - lo))

    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    ax.set(xlim=(1e3 * (lo[0] - pad), 1e3 * (hi[0] + pad)),
           ylim=(1e3 * (lo[1] - pad), 1e3 * (hi[1] + pad)), xlabel="x [mm]",
           ylabel="y [mm]", aspect="equal", title=title or "five-bar, from the model")
    if ref is not None:
        ax.plot(1e3 * ref[:, 0], 1e3 * ref[:, 1], "k--", lw=0.8, label="reference path")
    traced, = ax.plot([], [], "C0", lw=1.0, label="P")
    links, = ax.plot([], [], "o-", color="C1", lw=2.5, ms=4)
    stamp = ax.text(0.02, 0.96, "", transform=ax.transAxes, va="top", fontsize=8)
    ax.legend(loc="lower right", fontsize=7)

    def draw(k):
        chain = np.array([pts["B"][k], pts["C"][k], pts["P"][k], pts["D"][k], pts["A"][k]])
        links.set_data(1e3 * chain[:, 0], 1e3 * chain[:, 1])
        traced.set_data(1e3 * pts["P"][:k + 1, 0], 1e3 * pts["P"][:k + 1, 1])
        stamp.set_text(f"t = {t[k]:.2f} s")
        return links, traced, stamp

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=True)
    ext = os.path.splitext(str(path))[1].lower()
    if ext == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            plt.close(fig)
            raise ValueError(f"{path}: MP4 needs ffmpeg; write a .gif instead")
        writer = animation.FFMpegWriter(fps=fps)
    elif ext == ".gif":
        writer = animation.PillowWriter(fps=fps)
    else:
        plt.close(fig)
        raise ValueError(f"{path}: the animation must be a .gif or .mp4")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=ext)
    os.close(fd)
    try:
        anim.save(tmp, writer=writer, dpi=dpi)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return str(path)
