"""``fivebar export-mjcf``: write the MuJoCo model (MJCF) of a robot, e.g. to open it in
MuJoCo's viewer (``python -m mujoco.viewer --mjcf model.xml``).

The model is compiled by MuJoCo before it is written, so a file that appears loads.
"""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("--params", default="virtual",
                   help="params JSON of the robot, or 'paper' / 'virtual' for the built-ins "
                        "(default %(default)s)")
    p.add_argument("--out", default="fivebar.xml", help="output MJCF file (default %(default)s)")
    p.add_argument("--timestep", type=float, default=None,
                   help="MuJoCo timestep [s] (default: SimSettings' 1e-4)")
    p.add_argument("--integrator", choices=("RK4", "Euler", "implicitfast"), default=None,
                   help="MuJoCo integrator (default: SimSettings' RK4)")
    p.add_argument("--solref", type=float, nargs=2, metavar=("TIMECONST", "DAMPRATIO"),
                   default=None, help="loop constraint solref (default: 2 timesteps, 1)")
    p.add_argument("--solimp", type=float, nargs=5, default=None,
                   metavar=("DMIN", "DMAX", "WIDTH", "MID", "POWER"),
                   help="loop constraint solimp (default 0.9999 0.9999 0.001 0.5 2)")


def outputs(args):
    """The files and folders this command writes (checked and replaced as one, cli.main)."""
    return [args.out]


def run(args) -> int:
    import jax
    import mujoco

    jax.config.update("jax_enable_x64", True)  # params at full precision in the file

    from fivebar_jax.io.atomic import write_text_atomic
    from fivebar_jax.io.outputs import final_path
    from fivebar_jax.io.params_json import resolve_params
    from fivebar_jax.sim.plants.mjcf import SimSettings, mjcf_xml

    params = resolve_params(args.params, None)
    changes = {k: v for k, v in (("timestep", args.timestep), ("integrator", args.integrator),
                                 ("solref", args.solref), ("solimp", args.solimp))
               if v is not None}
    settings = SimSettings(**changes)
    xml = mjcf_xml(params, settings)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:  # mujoco reports compile errors as ValueError
        raise ValueError(f"MuJoCo rejects the generated model: {exc}") from None
    write_text_atomic(args.out, xml)
    out = final_path(args.out)
    print(f"wrote {out}: five-bar MJCF ({model.nq} joints, {model.nu} motors, "
          f"timestep {settings.timestep} s, integrator {settings.integrator}, "
          f"loop solref {list(settings.constraint_solref)}); "
          f"view it with: python -m mujoco.viewer --mjcf {out}")
    return 0
