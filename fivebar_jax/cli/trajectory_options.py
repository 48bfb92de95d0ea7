"""The trajectory-file options the commands share (``--trajectory FILE``): the file is
sampled at the controller's rate and checked against the runtime's safety monitors' default
limits (``export.gainfile.Limits``: speed, singularity margin) and the actuators' torque limit,
so a file the tools accept is one the runtime can play."""

from __future__ import annotations

FILE_HELP = ("trajectory CSV: joint space t,theta2,theta5[,omega2,omega5,alpha2,alpha5] [rad] "
             "or task space t,x,y [m]; '# law: min_jerk|trapezoidal' makes the rows waypoints "
             "(docs/formats.md)")


def load_files(paths, params, rate_hz, duration=None, limits=None):
    """(list of Trajectory, list of info dicts) of the files, sampled at ``rate_hz`` and
    checked against ``limits`` (default ``Limits()``); TrajectoryFileError (one line) on the
    first bad sample."""
    from fivebar_jax.export.gainfile import Limits
    from fivebar_jax.io.trajectory_csv import load_trajectories

    limits = Limits() if limits is None else limits
    return load_trajectories(paths, params, rate_hz, duration=duration,
                             singularity_margin=limits.singularity_margin,
                             max_velocity=limits.max_velocity)
