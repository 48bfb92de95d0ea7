"""``fivebar excitation --out ref.csv``: an optimised Fourier excitation reference.

Optimises a rest-to-rest Fourier-series joint trajectory for the condition number of the
base regressor, inside the workspace, away from singularities and within the torque limits
of the prior model, and writes it sampled at the control rate (``t, theta2_ref, theta5_ref,
omega2_ref, omega5_ref, alpha2_ref, alpha5_ref``) with a JSON sidecar, a plot and a summary.
"""

from __future__ import annotations

import os


def add_arguments(p):
    p.add_argument("--out", required=True, help="reference CSV to write")
    p.add_argument("--params", help="prior params JSON (default: the paper's robot with the "
                   "datasheet armature)")
    p.add_argument("--duration", type=float, default=8.0, help="length of the reference [s]")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz]")
    p.add_argument("--harmonics", type=int, default=5,
                   help="Fourier harmonics per joint (default %(default)s)")
    p.add_argument("--base-frequency", type=float, default=0.25, help="[Hz]")
    p.add_argument("--amplitude", type=float, default=0.35,
                   help="joint excursion of the initial guess [rad]")
    p.add_argument("--torque-fraction", type=float, default=0.6,
                   help="largest |tau| allowed, as a fraction of the limit")
    p.add_argument("--margin", type=float, default=0.15,
                   help="smallest singularity measure allowed")
    p.add_argument("--iterations", type=int, default=300,
                   help="optimiser iterations (default %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the initial guess (default %(default)s)")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    from fivebar_jax.io.log_csv import sidecar_path

    root = os.path.splitext(args.out)[0]
    return [args.out, sidecar_path(args.out), root + ".png", root + ".summary.json"]


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import load_params
    from fivebar_jax.plots.figure import plt, save_figure
    from fivebar_jax.progress import progress
    from fivebar_jax.io.summary_json import write_summary
    from fivebar_jax.identification.excitation import design_excitation, write_reference
    from fivebar_jax.identification.generate import cad_prior
    from fivebar_jax.control.trajectories import ticks

    for name in ("duration", "rate", "base_frequency", "amplitude", "torque_fraction",
                 "margin"):
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0")
    if args.harmonics < 2 or args.iterations < 1:
        raise ValueError("--harmonics must be >= 2 and --iterations >= 1")
    params = load_params(args.params) if args.params else cad_prior()
    try:
        exc = design_excitation(params, args.harmonics, args.base_frequency, args.iterations,
                                margin=args.margin, torque_fraction=args.torque_fraction,
                                amplitude=args.amplitude, seed=args.seed, progress=progress)
    except RuntimeError as e:
        raise ValueError(str(e)) from None
    path = write_reference(args.out, params, exc, args.duration, args.rate)
    root, _ = os.path.splitext(args.out)
    t = ticks(args.duration, args.rate)
    traj = exc.trajectory(params, t)
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for ax, x, unit in zip(axes, traj.reference, ("rad", "rad/s", "rad/s^2")):
        ax.plot(np.asarray(t), np.asarray(x))
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"excitation: cond {exc.cond_initial:.4g} -> {exc.cond_final:.4g}")
    axes[-1].set_xlabel("t [s]")
    save_figure(fig, root + ".png")
    write_summary(root + ".summary.json", {
        "reference": path, "cond_initial": exc.cond_initial, "cond_final": exc.cond_final,
        "min_singularity_measure": exc.min_singularity,
        "max_torque_fraction": exc.max_torque_fraction, "iterations": args.iterations})
    print(f"condition number of the base regressor {exc.cond_initial:.4g} -> "
          f"{exc.cond_final:.4g}; min singularity measure {exc.min_singularity:.3g}; "
          f"max |tau| {exc.max_torque_fraction * 100:.3g} % of the limit")
    root = final_path(root)
    print(f"wrote {final_path(path)} (+ .json sidecar, {root}.png, {root}.summary.json)")
    return 0
