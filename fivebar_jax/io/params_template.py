"""A params JSON template for another robot (``fivebar params --template OUT.json``): a
complete, loadable ``fivebar-params/1`` file (the built-in virtual robot, or another base)
whose "metadata" (ignored by ``load_params``) says what each field is and in which unit."""

from __future__ import annotations

from fivebar_jax.io.atomic import write_json_atomic
from fivebar_jax.io.params_json import params_to_dict
from fivebar_jax.model.friction import FRICTION_TERMS
from fivebar_jax.model.params import FiveBarParams, validate_params
from fivebar_jax.spec.ranges import PHYSICAL_RANGES


def _friction_note(term) -> str:
    """A friction parameter's note: unit (spec.ranges), what it is, whether identify
    estimates it (model.friction.FRICTION_TERMS)."""
    note = f"per joint [{PHYSICAL_RANGES[term.name][1]}]" + (f", {term.doc}" if term.doc else "")
    return note + (" (identify estimates it)" if term.column else "")


# field -> what it is, with units; per link: (link 2, link 3, link 4, link 5); per joint:
# (joint 2, joint 5)
FIELDS = {
    "lengths": "L1..L5 [m]: base (between the motors), link 2, link 3, link 4, link 5 "
               "(from CAD or measured joint to joint)",
    "mass": "per link 2, 3, 4, 5 [kg] (CAD; identify refines what the logs determine)",
    "inertia": "per link [kg m^2], Izz about the link's centre of mass (CAD)",
    "com_distance": "per link [m], centre of mass from the proximal joint along the link",
    "com_angle": "per link [rad], offset of the centre of mass from the link axis",
    "payload_mass": "[kg], point mass at the end effector P",
    "gravity": "[m/s^2] in the robot's plane (x along the base from the joint-5 motor, y up); "
               "[0, 0] for a horizontal robot",
    "actuators.gear_ratio": "per joint [-]",
    "actuators.efficiency": "per joint, gearbox efficiency in (0, 1]",
    "actuators.torque_constant": "per joint [N m/A] at the motor",
    "actuators.torque_limit": "per joint [N m] at the joint: where the controller saturates",
    "actuators.encoder_counts": "per joint, counts per joint revolution (motor counts x "
                                "gear ratio)",
    "actuators.armature": "per joint [kg m^2], rotor + gearbox inertia x gear ratio^2 "
                          "(identify estimates it)",
    **{f"actuators.{term.name}": _friction_note(term) for term in FRICTION_TERMS},
    "working_mode": "signs of the legs' elbows, e.g. [-1, 1] elbows out",
    "assembly_mode": "+1 or -1: which of the two closures of the loop",
}


def template_dict(base: FiveBarParams | None = None, lengths=None) -> dict:
    """The template as a dict: ``base`` (default the virtual robot) with ``lengths`` (5,) [m]
    if given, validated (ParamsError naming the field otherwise), plus the field notes."""
    import jax.numpy as jnp

    p = FiveBarParams.virtual_robot() if base is None else base
    if lengths is not None:
        p = p.replace(lengths=jnp.asarray(lengths, dtype=float))
    validate_params(p)
    return params_to_dict(p) | {"metadata": {
        "template": "edit the values for your robot; keep the shapes; `fivebar identify "
                    "--prior THIS.json` uses it as the geometry and CAD prior",
        "fields": FIELDS}}


def write_template(path, base: FiveBarParams | None = None, lengths=None) -> str:
    """Write ``template_dict`` atomically; returns the path."""
    write_json_atomic(path, template_dict(base, lengths))
    return str(path)
