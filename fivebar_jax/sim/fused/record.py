"""What the forward pass stores of each tick for the reverse pass (``record_rows``), and the
tick's carry restored from it (``restored``): only the per-joint pairs a tick reads."""

from __future__ import annotations

import jax.numpy as jnp

from fivebar_jax.control import ctc as ctl
from fivebar_jax.sim.fused.tick import Joints, Statics, TickRecord
from fivebar_jax.sim.plants.drive import DriveState


def carry_pairs(s: Statics):
    """The per-joint pairs of a carry that a tick reads, in the order ``carry_rows`` gives
    them: the plant state, the controller's last reading and integral, its velocity estimate
    (only with the filter: without it the tick does not read it), the last command's wind-up
    direction (tau_cmd where it was saturated, else 0: the anti-windup test reads nothing else
    of it; only with saturation) and tau_sat (with the one-tick delay, or the chatter rows of a
    drive). A drive's plant state adds the rotor's angle and rate (compliant transmission),
    the motor torque (current loop) and the previous command (latency)."""
    c, d = s.config, s.drive
    plant = ("theta", "omega")
    if d is not None:
        plant += ((("rotor", "rotor_rate") if d.compliant else ())
                  + (("motor_torque",) if d.current_loop else ())
                  + (("previous_command",) if d.latency else ()))
    return (plant + ("theta_prev", "int_e")
            + (("omega_estimate",) if c.filter_coefficient != 0.0 else ())
            + (("windup",) if c.saturate else ())
            + (("tau_sat",) if c.delay_ticks == 1 or d is not None else ()))


def tick_pairs(s: Statics):
    """The per-joint pairs of a ``TickRecord`` the reverse pass reads: the cos and sin of the
    plant's angles and of the angles the controller's model is evaluated at (only when those
    differ: ``Statics.model_configuration_apart``)."""
    return ("plant_cos", "plant_sin") + (("model_cos", "model_sin")
                                         if s.model_configuration_apart else ())


def n_carry(s: Statics) -> int:
    """Rows ``carry_rows`` gives per robot."""
    return 2 * len(carry_pairs(s))


def n_record(s: Statics) -> int:
    """Rows ``record_rows`` stores per tick and robot: 19 in the default configuration (ideal
    drive)."""
    return n_carry(s) + 2 * len(tick_pairs(s)) + 1


def carry_rows(s: Statics, carry):
    """The ``carry_pairs`` of a carry, as a list of (BLOCK,) rows."""
    plant_state, cs, _ = carry
    windup = [jnp.where(c != t, c, 0.0) for c, t in zip(cs.tau_cmd_prev, cs.tau_sat_prev)]
    pairs = {"theta_prev": cs.theta_prev, "int_e": cs.int_e,
             "omega_estimate": cs.omega, "windup": windup, "tau_sat": cs.tau_sat_prev}
    if s.drive is None:
        pairs["theta"], pairs["omega"] = plant_state
    else:
        ds, previous = plant_state
        pairs.update(theta=ds.theta, omega=ds.omega, rotor=ds.rotor, rotor_rate=ds.rotor_rate,
                     motor_torque=ds.torque, previous_command=previous)
    return [row for name in carry_pairs(s) for row in pairs[name]]


def record_rows(s: Statics, new_carry, tick_record: TickRecord):
    """Record t, what the reverse pass reads of tick t: the ``carry_rows`` of the carry tick t
    returns (the reverse pass of tick t + 1 restores its incoming carry from them, that of
    tick 0 from the initial carry), the TickRecord's ``tick_pairs``, then its branch codes of
    the running extrema (``extremum``; the extrema themselves and the sums feed nothing back
    into the loop). Storing the outgoing carry, not the incoming one, lets the loop update its
    carry in place: XLA's CPU loop copied every incoming carry row that the record still read
    after the new carry had been computed."""
    pairs = {}
    for name in ("plant", "model"):
        e2, e5 = getattr(tick_record, name + "_directions")
        pairs[name + "_cos"], pairs[name + "_sin"] = (e2[0], e5[0]), (e2[1], e5[1])
    return (carry_rows(s, new_carry) + [row for name in tick_pairs(s) for row in pairs[name]]
            + [tick_record.codes])


def restored(s: Statics, rows, template):
    """(carry, TickRecord) of a tick from the ``carry_rows`` of its incoming carry followed by
    the rest of its record (``record_rows``): a carry the tick computes the same derivatives from
    (what it does not read, and the summary's values, come from template)."""
    plant0, cs0, acc = template
    names = carry_pairs(s) + tick_pairs(s)
    pairs = {name: Joints(rows[2 * k], rows[2 * k + 1]) for k, name in enumerate(names)}

    def actuated(name):
        """(e2, e5) of the plant's or the model's configuration, if stored."""
        if name + "_cos" not in pairs:
            return None
        cos, sin = pairs[name + "_cos"], pairs[name + "_sin"]
        return (cos.j2, sin.j2), (cos.j5, sin.j5)

    tau_sat = pairs.get("tau_sat", cs0.tau_sat_prev)
    windup = pairs.get("windup")
    tau_cmd = tau_sat if windup is None else Joints(
        *(jnp.where(d != 0.0, d, t) for d, t in zip(windup, tau_sat)))
    cs = ctl.ControllerState(theta_prev=pairs["theta_prev"],
                             omega=pairs.get("omega_estimate", cs0.omega),
                             int_e=pairs["int_e"], tau_cmd_prev=tau_cmd, tau_sat_prev=tau_sat)
    tick_record = TickRecord(rows[2 * len(names)], actuated("plant"), actuated("model"))
    if s.drive is None:
        plant_state = (pairs["theta"], pairs["omega"])
    else:
        ds0, previous0 = plant0
        plant_state = (DriveState(theta=pairs["theta"], omega=pairs["omega"],
                                  rotor=pairs.get("rotor"), rotor_rate=pairs.get("rotor_rate"),
                                  torque=pairs.get("motor_torque", ds0.torque)),
                       pairs.get("previous_command", previous0))
    return (plant_state, cs, acc), tick_record
