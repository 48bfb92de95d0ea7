"""``fivebar convert BAG --mapping map.yaml --out log.csv``: a ROS 2 bag (rosbag2, MCAP or
sqlite3) to the log CSV ``fivebar identify`` reads.

The mapping YAML names the topic, field and unit of each log column (docs/formats.md, "ROS 2
bags"); the signals are resampled onto one uniform grid (stamp jitter), split into one log per
gap-free segment (OUT_seg1.csv, ...), and the command-to-response delay is estimated when the
mapping has a ``delay`` section. Each log gets a JSON sidecar with the bag's hash and the
conversion report. The segments are written together or not at all (cli.main: they go to a
temporary folder beside OUT, renamed into place when the last one is written).
"""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("bag", metavar="BAG", help="rosbag2 folder (with metadata.yaml)")
    p.add_argument("--mapping", required=True,
                   help="YAML: log column -> topic, field, joint or index, unit")
    p.add_argument("--out", required=True,
                   help="log CSV to write (OUT_seg1.csv, ... when the bag has gaps)")
    p.add_argument("--params", help="params JSON whose encoder counts and torque constant x "
                   "gear ratio x efficiency convert counts and amperes (default: the paper's "
                   "robot)")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main):
    OUT and its sidecar, and the OUT_segN.csv of an earlier conversion (with --force they
    go, so no stale segment stays next to the new ones)."""
    import glob
    import os
    import re

    from fivebar_jax.io.log_csv import sidecar_path

    root, ext = os.path.splitext(args.out)
    ext = ext or ".csv"  # what convert_bag writes for an OUT without one
    out = root + ext
    segment = re.compile(re.escape(root) + r"_seg\d+" + re.escape(ext))
    segments = sorted(p for p in glob.glob(glob.escape(root) + "_seg*" + ext)
                      if segment.fullmatch(p))
    return [args.out] + ([out] if out != args.out else []) + [sidecar_path(out)] + [
        p for s in segments for p in (s, sidecar_path(s))]


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.rosbag import convert_bag, is_bag
    from fivebar_jax.model.params import FiveBarParams

    if not is_bag(args.bag):
        raise ValueError(f"{args.bag}: not a rosbag2 bag (a folder with metadata.yaml)")
    params = resolve_params(args.params, FiveBarParams.paper())
    paths, report = convert_bag(args.bag, args.mapping, args.out, params)
    jit = report["stamp_jitter_s"]
    print(f"fivebar convert: {sum(report['messages'].values())} messages -> "
          f"{sum(s['samples'] for s in report['segments'])} samples at "
          f"{report['rate_hz']:.6g} Hz; stamp jitter std {jit['std'] * 1e6:.3g} us, max "
          f"{jit['max_abs'] * 1e6:.3g} us")
    if report["gaps"]:
        print(f"  {len(report['gaps'])} gap(s) longer than {report['max_gap_s'] * 1e3:.3g} ms: "
              f"{len(report['segments'])} segment(s)"
              + (f", {len(report['dropped_segments_s'])} too short, dropped"
                 if report["dropped_segments_s"] else ""))
    if report["delay"] is not None:
        print(f"  command-to-response delay {report['delay']['delay_s'] * 1e3:.3g} ms "
              f"(correlation {report['delay']['correlation']:.3f})")
    print(f"wrote {', '.join(map(final_path, paths))} (+ .json sidecars)")
    return 0
