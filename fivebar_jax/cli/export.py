"""``fivebar export``: write the gain file the robot loads (and optionally its C header and a
ros2_control YAML) from identified params and tuned gains.

    fivebar export --gains gains.json --out gains.toml [--params params.json]
                   [--header gains.h] [--ros2-yaml gains.yaml] [--trajectory path.csv]

The params are the controller model the gains JSON records (what ``fivebar tune`` tuned
with); a --params that differs from them is refused. With --trajectory the reference the
runtime plays is written next to the gain file (OUT without suffix + _reference.csv, the
CSV ``fivebar-rt run --reference`` reads), checked against the exported limits.

The controller settings come from the gains JSON's "controller" object when it has one
(ControllerConfig fields), else the defaults (1 kHz, quantised encoder, raw velocity, no
delay); the options below override them. Everything is validated as the C runtime's loader
would before anything is written; each file is written atomically. Also writes
OUT_summary.json (values, stability margins kv kp / ki, provenance).
"""

from __future__ import annotations

import dataclasses
import json
import os

from fivebar_jax.cli.controller_options import (
    RUNTIME_DEFAULTS,
    add_controller_arguments,
    controller_config,
)
from fivebar_jax.cli.trajectory_options import FILE_HELP


def add_arguments(p):
    from fivebar_jax.spec.layout import GAIN_FILE
    from fivebar_jax.spec.limits import default_limits

    p.add_argument("--params", help="params JSON (what `fivebar identify` writes; default: the "
                   "one the gains JSON records; a different one is refused)")
    p.add_argument("--gains", required=True, help="gains JSON with kp, kv, ki (`fivebar tune`)")
    p.add_argument("--out", required=True, help=f"gain file to write (TOML, {GAIN_FILE.schema})")
    p.add_argument("--header", help="also write a C header with the values as static data")
    p.add_argument("--ros2-yaml", help="also write a ros2_control-style parameter YAML")
    p.add_argument("--summary", help="JSON summary (default: OUT without suffix + _summary.json)")
    p.add_argument("--trajectory", metavar="FILE",
                   help="also write the reference the runtime plays (OUT without suffix + "
                        "_reference.csv) from a " + FILE_HELP + "; default: the first "
                        "training file the gains JSON records, if any")
    add_controller_arguments(p, "the gains JSON's controller section (what `fivebar tune` "
                                "tuned for), else " + RUNTIME_DEFAULTS)
    p.add_argument("--max-velocity", type=float, nargs=2, metavar=("W2", "W5"),
                   help="safety monitor: raw encoder velocity limit [rad/s] (default: rating)")
    p.add_argument("--singularity-margin", type=float,
                   help="safety monitor: |sin| singularity measure limit (default "
                        f"{default_limits()['singularity_margin']:g})")
    p.add_argument("--robot-name", default="fivebar",
                   help="the robot's name in the file's identity (fivebar-rt --robot checks it)")
    p.add_argument("--allow-unmet-constraints", action="store_true",
                   help="export gains whose JSON records constraints_met false (`fivebar tune` "
                        "found no iterate keeping the margins without saturating); refused "
                        "without it")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    root = os.path.splitext(args.out)[0]
    return [args.out, args.header, args.ros2_yaml, args.summary or root + "_summary.json",
            root + "_reference.csv"]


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

    from fivebar_jax.export import gainfile as gfm
    from fivebar_jax.export.runner import reference_csv_text
    from fivebar_jax.io.gains_json import (
        check_params_match,
        format_gains,
        load_gains_and_bytes,
        recorded_trajectory,
        tuned_params_spec,
    )
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import load_params_and_bytes, params_to_dict, resolve_params
    from fivebar_jax.io.summary_json import write_summary

    gains, gains_doc, gains_bytes = load_gains_and_bytes(args.gains)
    if gains_doc.get("constraints_met") is False and not args.allow_unmet_constraints:
        raise ValueError(f"{args.gains}: records constraints_met false (no tuning iterate kept "
                         "the margins on the drives without saturating); tune again, or "
                         "give --allow-unmet-constraints after checking its margins")
    spec = args.params or tuned_params_spec(gains_doc)
    if spec is None:
        raise ValueError(f"{args.gains} records no params; give --params")
    if spec in ("paper", "virtual"):
        params = resolve_params(spec, None)
        params_bytes = json.dumps(params_to_dict(params), sort_keys=True).encode()
        check_params_match(gains_doc, params, None, spec)
    else:
        params, params_bytes = load_params_and_bytes(spec)
        check_params_match(gains_doc, params, params_bytes, spec)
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
    reference_path, reference, trajectory_info = None, None, None
    trajectory = args.trajectory or recorded_trajectory(gains_doc, args.gains)
    if trajectory:
        from fivebar_jax.cli.trajectory_options import load_files

        trajs, infos = load_files([trajectory], gf.params, config.rate_hz, limits=limits)
        reference = reference_csv_text(trajs[0].reference, config.rate_hz)
        trajectory_info = infos[0]
        reference_path = os.path.splitext(args.out)[0] + "_reference.csv"

    from fivebar_jax.io.atomic import write_text_atomic

    gfm.write_gain_file(args.out, gf)
    written = [args.out]
    if header is not None:
        write_text_atomic(args.header, header)
        written.append(args.header)
    if ros is not None:
        write_text_atomic(args.ros2_yaml, ros)
        written.append(args.ros2_yaml)
    if reference is not None:
        write_text_atomic(reference_path, reference)
        written.append(reference_path)
    summary_path = args.summary or os.path.splitext(args.out)[0] + "_summary.json"
    summary = gfm.summary(gf) | {"files": written, "params": spec,
                                 "reference": reference_path, "trajectory": trajectory_info}
    write_summary(summary_path, summary)

    g = gf.gains.to_dict()
    margins = ", ".join("inf" if m == float("inf") else f"{m:.3g}"
                        for m in summary["stability_margin_kvkp_over_ki"])
    print(f"fivebar export: wrote {', '.join(map(final_path, written))} (schema {gfm.SCHEMA}, "
          f"sha256 {gf.sha256[:12]}...)")
    print(f"  {format_gains(g)}; stability margin kv kp / ki = {margins}")
    print(f"  params {spec}")
    print(f"  {config.rate_hz:g} Hz, quantise {config.quantize}, velocity cut-off "
          f"{config.velocity_cutoff_hz or 'none'}, delay {config.delay_ticks}; torque limit "
          f"{summary['torque_limit']} N m; summary {final_path(summary_path)}")
    if reference_path:
        print(f"  reference {trajectory}" + ("" if args.trajectory else
                                             " (the gains' training trajectory)"))
        print(f"  the runtime plays it with: fivebar-rt run --gains {final_path(args.out)} "
              f"--reference {final_path(reference_path)}")
    return 0
