"""``fivebar report RUN_DIR``: one self-contained HTML file of a run folder (every stage's
numbers from its JSON summary, the figures inline, the SHA-256 of the inputs, the warnings)
and an animation of the robot following the path, drawn from the model.

Writes RUN_DIR/report.html and RUN_DIR/report_animation.gif (also inside the HTML); it opens
offline and can be sent as it is.
"""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("run_dir", metavar="RUN_DIR",
                   help="a folder of fivebar outputs (e.g. `fivebar pipeline --out`)")
    p.add_argument("--out", help="HTML file to write (default RUN_DIR/report.html)")
    p.add_argument("--animation", choices=("gif", "mp4", "none"), default="gif",
                   help="animation format (mp4 needs ffmpeg; default %(default)s)")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main);
    fills in --out's default, so that the HTML is written where cli.main stages it."""
    import os

    html = args.out = args.out or os.path.join(args.run_dir, "report.html")
    return [html] + ([] if args.animation == "none" else
                     [os.path.splitext(html)[0] + "_animation." + args.animation])


def run(args) -> int:
    import os

    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.plots.report import write_report

    if not os.path.isdir(args.run_dir):
        raise ValueError(f"{args.run_dir}: not a folder")
    res = write_report(args.run_dir, args.out,
                       None if args.animation == "none" else args.animation)
    print(f"fivebar report: {len(res['sections'])} summaries, {len(res['warnings'])} "
          f"warning(s); wrote {final_path(res['html'])}" + (f" and {final_path(res['animation'])}"
                                                 if res["animation"] else ""))
    for w in res["warnings"][:10]:
        print(f"  warning: {w}")
    return 0
