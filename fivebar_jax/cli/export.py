"""``fivebar export``: write the gain file the robot loads (and optionally its C header and a
ros2_control YAML) from identified params and tuned gains.

    fivebar export --params params.json --gains gains.json --out gains.toml
                   [--header gains.h] [--ros2-yaml gains.yaml]

The controller settings come from the gains JSON's "controller" object when it has one
(ControllerConfig fields), else the defaults (1 kHz, quantised encoder, raw velocity, no
delay); the options below override them. Everything is validated as the C runtime's loader
would before anything is written; each file is written atomically. Also writes
OUT_summary.json (values, stability margins kv kp / ki, provenance).
"""

from __future__ import annotations

import dataclasses
import os

from fivebar_jax.cli.controller_options import (
    RUNTIME_DEFAULTS,
    add_controller_arguments,
    controller_config,
)


def add_arguments(p):
    p.add_argument("--params", required=True, help="params JSON (what `fivebar identify` writes)")
    p.add_argument("--gains", required=True, help="gains JSON with kp, kv, ki (`fivebar tune`)")
    p.add_argument("--out", required=True, help="gain file to write (TOML, fivebar-gains/1)")
    p.add_argument("--header", help="also write a C header with the values as static data")
    p.add_argument("--ros2-yaml", help="also write a ros2_control-style parameter YAML")
    p.add_argument("--summary", help="JSON summary (default: OUT without suffix + _summary.json)")
    add_controller_arguments(p, "the gains JSON's controller section (what `fivebar tune` "
                                "tuned for), else " + RUNTIME_DEFAULTS)
    p.add_argument("--max-velocity", type=float, nargs=2, metavar=("W2", "W5"),
                   help="safety monitor: raw encoder velocity limit [rad/s] (default: rating)")
    p.add_argument("--singularity-margin", type=float,
                   help="safety monitor: |sin| singularity measure limit (default 0.05)")
    p.add_argument("--robot-name", default="fivebar",
                   help="the robot's name in the file's identity (fivebar-rt --robot checks it)")


def _config(d: dict, args):
    """(the ControllerConfig to export, the rate the gains were tuned for)."""
    from fivebar_jax.io.gains_json import recorded_controller

    try:
        tuned = recorded_controller(d)
        return controller_config(args, tuned), tuned.rate_hz
    except ValueError as exc:
        raise ValueError(f"gains JSON: {exc}") from None


def run(args) -> int:
    import jax

    # the model goes to the robot at full precision, whatever the caller's default dtype
    jax.config.update("jax_enable_x64", True)

    from fivebar_jax.io.gains_json import load_gains_and_bytes
    from fivebar_jax.export import gainfile as gfm
    from fivebar_jax.io.params_json import load_params_and_bytes
    from fivebar_jax.io.summary_json import write_summary

    params, params_bytes = load_params_and_bytes(args.params)
    gains, gains_doc, gains_bytes = load_gains_and_bytes(args.gains)
    config, tuned_rate_hz = _config(gains_doc, args)
    limits = gfm.Limits()
    if args.max_velocity is not None:
        limits = dataclasses.replace(limits, max_velocity=tuple(args.max_velocity))
    if args.singularity_margin is not None:
        limits = dataclasses.replace(limits, singularity_margin=args.singularity_margin)
    provenance = gfm.make_provenance(params_bytes, gains_bytes)
    gf = gfm.make_gain_file(params, gains, config, limits, provenance,  # validates
                            tuned_rate_hz=tuned_rate_hz, robot_name=args.robot_name)
    # render everything first: nothing is written unless all of it can be
    header = gfm.render_c_header(gf) if args.header else None
    ros = gfm.render_ros2_yaml(gf) if args.ros2_yaml else None

    from fivebar_jax.io.atomic import write_text_atomic

    gfm.write_gain_file(args.out, gf)
    written = [args.out]
    if header is not None:
        write_text_atomic(args.header, header)
        written.append(args.header)
    if ros is not None:
        write_text_atomic(args.ros2_yaml, ros)
        written.append(args.ros2_yaml)
    summary_path = args.summary or os.path.splitext(args.out)[0] + "_summary.json"
    summary = gfm.summary(gf) | {"files": written}
    write_summary(summary_path, summary)

    g = gf.gains.to_dict()
    margins = ", ".join("inf" if m == float("inf") else f"{m:.3g}"
                        for m in summary["stability_margin_kvkp_over_ki"])
    print(f"fivebar export: wrote {', '.join(written)} (schema {gfm.SCHEMA}, sha256 "
          f"{gf.sha256[:12]}...)")
    print(f"  kp = {g['kp']}, kv = {g['kv']}, ki = {g['ki']}; stability margin kv kp / ki = "
          f"{margins}")
    print(f"  {config.rate_hz:g} Hz, quantise {config.quantize}, velocity cut-off "
          f"{config.velocity_cutoff_hz or 'none'}, delay {config.delay_ticks}; torque limit "
          f"{summary['torque_limit']} N m; summary {summary_path}")
    return 0
