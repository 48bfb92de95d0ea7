"""The controller options every command that runs or exports the CTC shares.

``add_controller_arguments`` declares them (each defaults to "not given"), and
``controller_config`` lays what the user gave over a base ``ControllerConfig``: the command's
own default (``simulate`` starts from the paper's run without quantisation, ``tune`` and
``sweep`` from the runtime's defaults) or the controller section of a gains JSON (``export``).
"""

from __future__ import annotations

import argparse
import dataclasses

RUNTIME_DEFAULTS = ("the runtime's defaults (1 kHz, quantised encoder, raw differenced velocity, "
                    "no delay, integral limit 0.05 rad s, saturation on)")

# option dest -> ControllerConfig field
_FIELDS = {"rate": "rate_hz", "quantize": "quantize", "velocity_cutoff": "velocity_cutoff_hz",
           "delay": "delay_ticks", "integral_limit": "integral_limit", "saturate": "saturate"}


def add_controller_arguments(p: argparse.ArgumentParser, defaults: str) -> None:
    """--rate, --quantize/--no-quantize, --velocity-cutoff, --delay, --integral-limit,
    --saturate/--no-saturate, each None unless given; ``defaults`` says in the help where the
    values not given come from."""
    g = p.add_argument_group("controller (what the runtime runs)",
                             f"Options not given: {defaults}.")
    g.add_argument("--rate", type=float, help="control rate [Hz]")
    g.add_argument("--quantize", action=argparse.BooleanOptionalAction,
                   help="round the angles to the encoder's counts")
    g.add_argument("--velocity-cutoff", type=float,
                   help="low-pass cut-off on the differenced velocity [Hz]; 0: none")
    g.add_argument("--delay", "--delay-ticks", dest="delay", type=int, choices=(0, 1),
                   help="ticks of output delay")
    g.add_argument("--integral-limit", type=float, help="clamp on int e [rad s]")
    g.add_argument("--saturate", action=argparse.BooleanOptionalAction,
                   help="clip torques at the model's torque_limit")


def controller_config(args, base):
    """``base`` (a ControllerConfig) with every controller option the user gave."""
    changes = {field: getattr(args, dest) for dest, field in _FIELDS.items()
               if getattr(args, dest) is not None}
    if changes.get("velocity_cutoff_hz") == 0:
        changes["velocity_cutoff_hz"] = None
    return dataclasses.replace(base, **changes)


def runtime_controller(args):
    """The runtime's default ControllerConfig with the controller options given."""
    from fivebar_jax.control.ctc import ControllerConfig

    return controller_config(args, ControllerConfig())
