"""The options that keep tuned gains safe on a real drive, shared by every command that tunes.

``fivebar tune`` and ``fivebar sweep`` tune on one kind of problem: the cost averaged over
sub-count phases of the encoder grid, and every accepted iterate keeping its gain and phase
margins on the linearised loops of the drives the params do not rule out (latency, current
loop, a compliant and backlashed gearhead: ``tuning.drive_ranges``), without saturating.
``add_drive_safety_arguments`` declares those options and ``margin_drives`` turns them into
the drives whose margins the tuner keeps, so a sweep's tuned sets are held to what
``fivebar tune``'s gains are.
"""

from __future__ import annotations

import argparse


# studies.montecarlo.DRIVE_MODES (not imported here: it would bring JAX into the parser)
DRIVE_CHOICES = ("auto", "conservative", "given")


def add_drive_argument(p: argparse.ArgumentParser, what: str) -> None:
    """--drive, the drive ranges of ``drive_ranges``; ``what`` says what they are for."""
    p.add_argument("--drive", choices=DRIVE_CHOICES, default="auto",
                   help=f"{what}: 'conservative' ranges (latency up to half a tick, current "
                        "loop up to 0.2 ms, a gearhead of 2,000-10,000 N m/rad with up to "
                        "0.2 deg backlash), 'given' (the params' drive section only), 'auto' "
                        "(default: conservative when the params have no drive section, i.e. "
                        "the drive was not measured)")


def add_drive_safety_arguments(p: argparse.ArgumentParser) -> None:
    """--encoder-phases, --drive, --margin-samples, --min-gain-margin, --min-phase-margin,
    --allow-saturation."""
    p.add_argument("--encoder-phases", type=int, default=4,
                   help="average the cost over this many sub-count offsets of the encoder "
                        "grid (smooths the cost's quantisation roughness; costs that many "
                        "times the rollouts; default %(default)s)")
    add_drive_argument(p, "drive effects the gains must be safe for")
    p.add_argument("--margin-samples", type=int, default=32,
                   help="plants drawn from the ranges whose linearised loops must keep the "
                        "margins (besides the nominal one; default %(default)s)")
    p.add_argument("--min-gain-margin", type=float, default=2.0,
                   help="smallest gain margin of every joint loop (default %(default)s)")
    p.add_argument("--min-phase-margin", type=float, default=40.0,
                   help="smallest phase margin [deg] (default %(default)s)")
    p.add_argument("--allow-saturation", action="store_true",
                   help="accept gains that saturate the motors on the training set")


def margin_drives(args, plant_params, model_params, train, config, uncertainty=None,
                  seed: int = 0):
    """(the uncertainty with the drive ranges of ``args.drive``, the linearised joint drives
    of the nominal plant and ``args.margin_samples`` plants drawn from it at the training
    references' mean configuration). ``uncertainty``: the user's (default
    ``Uncertainty()``); ValueError on a negative --margin-samples."""
    from fivebar_jax.studies import tuning as tu

    if args.margin_samples < 0:
        raise ValueError("--margin-samples must be >= 0")
    uncertainty = tu.drive_ranges(plant_params, uncertainty, args.drive, config)
    drives = tu.linearised_drives(plant_params, model_params, train, uncertainty,
                                  args.margin_samples, seed)
    return uncertainty, drives
