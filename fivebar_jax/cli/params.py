"""``fivebar params --template OUT.json``: a params JSON to fill in for your robot.

The template is a complete, loadable params file (the built-in virtual robot unless --from
says otherwise) whose "metadata" tells what every field is and its unit; --lengths sets the
geometry at once. Give it to ``fivebar identify --prior`` (docs/your-robot.md).
"""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("--template", required=True, metavar="OUT.json",
                   help="params template to write")
    p.add_argument("--from", dest="base", default="virtual",
                   help="start from: 'virtual' (the paper's links, a realistic drive train; "
                        "default), 'paper', or a params JSON")
    p.add_argument("--lengths", type=float, nargs=5, metavar=("L1", "L2", "L3", "L4", "L5"),
                   help="link lengths [m]: base, link 2, 3, 4, 5")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    return [args.template]


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.io.params_template import write_template

    path = write_template(args.template, resolve_params(args.base, None), args.lengths)
    print(f"fivebar params: wrote {final_path(path)}; edit it for your robot (each field's unit "
          "is in its metadata), then `fivebar identify LOG... --prior` it")
    return 0
