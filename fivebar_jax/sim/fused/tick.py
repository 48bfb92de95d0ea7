"""The closed loop on per-joint components: every per-robot quantity is a (BLOCK,) array and
every quantity shared by the batch a scalar, so the tick uses only element-wise primitives
(``TRITON_PRIMITIVES``). The tick is the same as ``rollout`` with ``make_plant``'s plant
(``AnalyticPlant(plant_params, integrator, substeps)`` for the ideal drive; with a drive
(``DriveStructure``) ``plants.drive``'s latency split and ``drive_substeps`` on per-joint pairs)
and ``control.controller_step``: the dynamics are
``closed_form.dynamics_terms`` (of ``closed_form.lumped_dynamics``, computed once per kernel) /
``solve2`` and ``friction_torque`` evaluated on per-joint components, the controller's steps
2-4 are ``control.estimate_and_integrate`` and ``control.commanded_acceleration``, the
integrators are ``plants.analytic``'s. Only the rounding of the encoder is written here (Triton
has no round-to-nearest-even; ``round_half_even`` is bit-identical to ``jnp.round``)."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model import closed_form as cf
from fivebar_jax.model import drive as drv
from fivebar_jax.model.friction import friction_torque
from fivebar_jax.sim.fused.packing import Slot, joint_actuator, kernel_params
from fivebar_jax.sim.plants.analytic import _euler_step, _rk4_step
from fivebar_jax.sim.plants.drive import DriveState, drive_substeps, split_by_latency
from fivebar_jax.sim.rollout import DIVERGENCE_RAD, SINGULARITY_MARGIN

# Every primitive the kernels' jaxprs contain, the reverse pass's included (checked by the tests
# against the Triton lowering rules of the installed JAX).
TRITON_PRIMITIVES = (
    "get", "swap", "scan", "jit", "add", "sub", "mul", "div", "neg", "integer_pow", "max",
    "min", "abs", "sqrt", "sin", "cos", "exp", "tanh", "floor", "eq", "ne", "gt", "lt", "ge",
    "le", "and", "or", "not", "select_n", "is_finite", "convert_element_type", "broadcast_in_dim",
    "stop_gradient", "add_any", "custom_jvp_call",
)

# Rows of the kernel's output, one (B,) array each: those of every kernel, then those of a
# plant with a drive (``DriveStructure``): the tick-to-tick change of the saturated torque
# (chatter) and, with the encoder on the motor, the error of the true angle it reads.
SUMMARY_ROWS = ("sse2", "sse5", "max_error2", "max_error5", "sum_tau2_2", "sum_tau2_5",
                "max_tau2", "max_tau5", "saturated2", "saturated5", "min_type1", "min_type2",
                "failed")
CHATTER_ROWS = ("sum_dtau2_2", "sum_dtau2_5", "max_dtau2", "max_dtau5")
ENCODER_ROWS = ("sse_encoder2", "sse_encoder5")


class Joints(NamedTuple):
    """A per-joint pair (joint 2, joint 5) of components, with the element-wise arithmetic the
    integrators of ``plants.analytic`` and ``plants.drive`` use: pair +, -, * pair, scalar *
    pair, pair * scalar, pair / scalar. (Not tuple concatenation or repetition; NumPy scalars
    defer to these rather than turning the pair into an array.)"""

    j2: Any
    j5: Any

    __array_ufunc__ = None

    def __add__(self, other):
        return Joints(self.j2 + other.j2, self.j5 + other.j5)

    def __sub__(self, other):
        return Joints(self.j2 - other.j2, self.j5 - other.j5)

    def __mul__(self, other):
        if isinstance(other, Joints):
            return Joints(self.j2 * other.j2, self.j5 * other.j5)
        return Joints(self.j2 * other, self.j5 * other)

    def __rmul__(self, k):
        return Joints(k * self.j2, k * self.j5)

    def __truediv__(self, k):
        return Joints(self.j2 / k, self.j5 / k)


def round_half_even(x):
    """Nearest integer, ties to even (what ``jnp.round`` does), from floor and compares only
    (Triton lowers no round primitive). Exact: x - floor(x) and the parity test are exact."""
    r = jnp.floor(x)
    d = x - r
    odd = (r - 2.0 * jnp.floor(0.5 * r)) == 1.0
    return jnp.where((d > 0.5) | ((d == 0.5) & odd), r + 1.0, r)


def encoder_reading(theta, resolution):
    """``control.quantize`` with ``round_half_even``: the same expression, the same bits."""
    return theta + jax.lax.stop_gradient(round_half_even(theta / resolution) * resolution
                                         - theta)


# Rows without a derivative (counts and the failure flag): the reverse pass leaves them out.
COUNT_ROWS = ("saturated2", "saturated5", "failed")

# The running extrema of the summary, in the order of their branch codes (``extremum``).
EXTREMA = (("max_error2", jnp.maximum), ("max_error5", jnp.maximum),
           ("max_tau2", jnp.maximum), ("max_tau5", jnp.maximum),
           ("min_type1", jnp.minimum), ("min_type2", jnp.minimum),
           ("max_dtau2", jnp.maximum), ("max_dtau5", jnp.maximum))


def extremum(k, op, acc, v, codes):
    """op(acc, v) (jnp.maximum or jnp.minimum) of extremum k, and its branch.

    codes None (forward): (op(acc, v), codes of this tick) where the code of extremum k,
    4**k * (a + 2 b), records which side op's derivative takes: a = (v == result),
    b = (acc == result) (both on a tie: half each; neither for NaN), as JAX's rule for
    max/min does. codes given (reverse): (b' acc + a' v, None) with the weights a', b' of the
    stored code, a value with op's derivative; the value itself is not used (the running
    extrema are not stored, only their branches: one row per tick instead of six)."""
    scale = np.dtype(v.dtype).type(4.0 ** k)
    if codes is None:
        out = op(acc, v)
        a, b = v == out, acc == out
        return out, jnp.where(a, scale, 0.0) + jnp.where(b, 2.0 * scale, 0.0)
    c = jnp.floor(codes * (1.0 / scale))
    c = c - 4.0 * jnp.floor(c * 0.25)  # a + 2 b, exact (power-of-two scalings of integers)
    b = jnp.floor(c * 0.5)
    a = c - 2.0 * b
    return (b - 0.5 * a * b) * acc + (a - 0.5 * a * b) * v, None


@dataclasses.dataclass(frozen=True)
class DriveStructure:
    """The drive effects a kernel's plant has (``model.drive``), fixed at trace time: a
    compliant transmission (rotor and link two bodies; ``encoder_on_motor``: the encoder reads
    the rotor), a latency (the plant state then carries the previous command), a current loop
    (the state carries the motor torque it has reached). substeps: integration steps per tick
    (per part of a tick split by the latency) of a plant with a current loop or a compliant
    transmission, as ``DrivePlant.substeps``; backlash_smoothing [rad] as
    ``DrivePlant.backlash_smoothing``."""

    compliant: bool
    encoder_on_motor: bool
    latency: bool
    current_loop: bool
    substeps: int = 4
    backlash_smoothing: float = 0.0

    @property
    def drive_plant(self) -> bool:
        """Whether the plant is ``DrivePlant`` (else the rigid plant, with latency only)."""
        return self.compliant or self.current_loop


@dataclasses.dataclass(frozen=True)
class Statics:
    """What a kernel fixes at trace time: the input slots and the loop's configuration
    (drive: None for the ideal drive, the rigid ``AnalyticPlant``)."""

    slots: Any
    config: ctl.ControllerConfig
    integrator: str
    substeps: int
    singularity_check: bool
    block: int  # robots per program (the whole batch for "xla")
    ticks: int
    dtype: Any
    drive: DriveStructure | None = None

    def lanes(self, x):
        return jnp.broadcast_to(jnp.asarray(x, self.dtype), (self.block,))

    @property
    def encoder_offset(self) -> bool:
        """Whether the encoder's zero is off the link's (an ``encoder_offset`` input)."""
        return "encoder_offset" in self.slots

    @property
    def model_configuration_apart(self) -> bool:
        """Whether the controller's model is evaluated at angles other than the plant's link
        angles (a quantised or offset reading, or the rotor's): its configuration is then its
        own."""
        return (self.config.quantize or self.encoder_offset
                or (self.drive is not None and self.drive.encoder_on_motor))

    @property
    def encoder_rows(self) -> bool:
        """Whether the kernel sums the error of the encoder's angle apart from the link's: with
        a drive whose encoder reads the rotor or is offset."""
        return self.drive is not None and (self.drive.encoder_on_motor or self.encoder_offset)

    @property
    def rows(self) -> tuple:
        """The summary rows this kernel computes."""
        if self.drive is None:
            return SUMMARY_ROWS
        return SUMMARY_ROWS + CHATTER_ROWS + (ENCODER_ROWS if self.encoder_rows else ())


def slot_values(s: Statics, shared_ref, rows_ref):
    """The slots' values: constants, scalars loaded from shared_ref, (BLOCK,) rows from
    rows_ref, in the slots' tree."""
    def load(slot: Slot):
        if slot.kind == "const":
            return np.dtype(s.dtype).type(slot.value)
        return shared_ref[slot.index] if slot.kind == "shared" else rows_ref[slot.index, :]

    return jax.tree_util.tree_map(load, s.slots)


def reference_at(ref_ref, t):
    """(theta_ref, omega_ref, alpha_ref) of tick t, as Joints of scalars, and t (the chatter
    rows start at the second tick)."""
    return (Joints(ref_ref[t, 0], ref_ref[t, 1]), Joints(ref_ref[t, 2], ref_ref[t, 3]),
            Joints(ref_ref[t, 4], ref_ref[t, 5]), t)


class TickRecord(NamedTuple):
    """What the reverse pass reads of a tick besides its incoming carry: the branch codes of
    the running extrema (``extremum``) and the actuated links' directions of the tick's two
    configurations, the plant's at theta and the controller model's at the encoder reading
    (((cos, sin) of joint 2, (cos, sin) of joint 5), see ``closed_form.configuration``):
    evaluating sin and cos again took over a quarter of the reverse pass's time on a GPU."""

    codes: Any
    plant_directions: Any
    model_directions: Any


def closed_loop(values, s: Statics):
    """(carry0, tick) of the closed loop whose params, gains and initial state are ``values``:
    tick(reference_t, carry, given=None) -> (carry, TickRecord) (a pure function;
    reference_t from ``reference_at``). The tick computes its TickRecord, or, given one
    (the reverse pass), uses its directions and differentiates the extrema by its codes (the
    returned record's codes are then None). A carry is (plant state, ControllerState, summary
    accumulators), every leaf a (BLOCK,) array (per-joint pairs as Joints); the plant state is
    (theta, omega) for the ideal drive, else (``DriveState``, the previous command or None
    without latency), as ``make_plant``'s plants hold it."""
    dtype, config, drive = s.dtype, s.config, s.drive
    plant, model = values["plant"], values["model"]
    # the params' constant combinations, outside the tick (the reverse pass recomputes those of
    # perturbed params in each tick it differentiates)
    plant_dyn = cf.lumped_dynamics(kernel_params(plant))
    model_dyn = cf.lumped_dynamics(kernel_params(model))
    plant_act = [joint_actuator(plant.actuators, j) for j in (0, 1)]
    model_act = [joint_actuator(model.actuators, j) for j in (0, 1)]
    g = values["gains"]
    gains = [ctl.Gains(kp=g.kp[j], kv=g.kv[j], ki=g.ki[j]) for j in (0, 1)]
    resolution, limit = values["resolution"], model.actuators.torque_limit

    def accel(th: Joints, w: Joints, tau: Joints, conf=None, dyn=plant_dyn,
              friction=True) -> Joints:
        """forward_dynamics of the plant (dyn: its lumped dynamics; friction: whether the
        actuators' friction acts here), per component (conf: the configuration at th, when the
        caller has it)."""
        if conf is None:
            conf = cf.configuration(dyn.lengths, dyn.sigma, th.j2, th.j5)
        m00, m01, m11, cw2, cw5, g2, g5 = cf.dynamics_terms(dyn, conf, w.j2, w.j5)
        rhs2, rhs5 = tau.j2 - cw2 - g2, tau.j5 - cw5 - g5
        if friction:
            rhs2 = rhs2 - friction_torque(plant_act[0], w.j2)
            rhs5 = rhs5 - friction_torque(plant_act[1], w.j5)
        return Joints(*cf.solve2(m00, m01, m11, rhs2, rhs5))

    def inverse(conf, w: Joints, alpha: Joints) -> Joints:
        """inverse_dynamics of the controller's model at configuration conf, per component."""
        m00, m01, m11, cw2, cw5, g2, g5 = cf.dynamics_terms(model_dyn, conf, w.j2, w.j5)
        return Joints(m00 * alpha.j2 + m01 * alpha.j5 + cw2 + g2
                      + friction_torque(model_act[0], w.j2),
                      m01 * alpha.j2 + m11 * alpha.j5 + cw5 + g5
                      + friction_torque(model_act[1], w.j5))

    offset = values.get("encoder_offset")

    def read(th: Joints) -> Joints:
        """The encoder's angle of the true angle th (``UncertainPlant.encoder_angle``)."""
        return th if offset is None else Joints(th.j2 + offset[0], th.j5 + offset[1])

    def measure(th: Joints) -> Joints:
        if not config.quantize:
            return th
        return Joints(encoder_reading(th.j2, resolution[0]),
                      encoder_reading(th.j5, resolution[1]))

    sub = _rk4_step if s.integrator == "rk4" else _euler_step
    h = config.dt / s.substeps

    def actuated(conf):
        """(e2, e5): what ``closed_form.configuration`` takes as ``actuated``."""
        return conf.e2, conf.e5

    step_plant = None if drive is None else _drive_step(values, s, accel, sub)

    def tick(reference_t, carry, given=None):
        plant_state, cs, acc = carry
        th_ref, w_ref, a_ref, t = reference_t
        if drive is None:
            th, w = plant_state
            th_enc = th
        else:
            th, w = plant_state[0].theta, plant_state[0].omega
            th_enc = plant_state[0].rotor if drive.encoder_on_motor else th
        th_enc = read(th_enc)
        th_m = measure(th_enc)
        given = TickRecord(None, None, None) if given is None else given
        plant_conf = cf.configuration(plant_dyn.lengths, plant_dyn.sigma, th.j2, th.j5,
                                      given.plant_directions)
        model_conf = cf.configuration(
            model_dyn.lengths, model_dyn.sigma, th_m.j2, th_m.j5,
            given.model_directions if s.model_configuration_apart else actuated(plant_conf))
        omega, int_e, alpha = [], [], []
        for j in (0, 1):
            state_j = ctl.ControllerState(*(getattr(cs, f.name)[j]
                                            for f in dataclasses.fields(cs)))
            om_j, e_j, ie_j = ctl.estimate_and_integrate(config, state_j, th_m[j], th_ref[j])
            alpha.append(ctl.commanded_acceleration(gains[j], e_j, w_ref[j] - om_j, ie_j,
                                                    a_ref[j]))
            omega.append(om_j)
            int_e.append(ie_j)
        omega, int_e = Joints(*omega), Joints(*int_e)
        tau_cmd = inverse(model_conf, omega, Joints(*alpha))
        if config.saturate:
            tau_sat = Joints(*(ctl.clamp(tau_cmd[j], -limit[j], limit[j]) for j in (0, 1)))
        else:
            tau_sat = tau_cmd
        tau_app = cs.tau_sat_prev if config.delay_ticks == 1 else tau_sat
        tau_sat_prev = cs.tau_sat_prev
        cs = ctl.ControllerState(theta_prev=th_m, omega=omega, int_e=int_e,
                                 tau_cmd_prev=tau_cmd, tau_sat_prev=tau_sat)
        # rollout._update_summary, per component
        err = Joints(th_ref.j2 - th.j2, th_ref.j5 - th.j5)
        peaks = {"max_error2": jnp.abs(err.j2), "max_error5": jnp.abs(err.j5),
                 "max_tau2": jnp.abs(tau_app.j2), "max_tau5": jnp.abs(tau_app.j5)}
        if s.singularity_check:
            peaks["min_type1"], peaks["min_type2"] = cf.singularity(plant_conf)
        if drive is not None:  # chatter: the change of the saturated torque from tick 1 on
            dtau = Joints(*(jnp.where(t > 0, tau_sat[j] - tau_sat_prev[j], 0.0 * tau_sat[j])
                            for j in (0, 1)))
            peaks["max_dtau2"], peaks["max_dtau5"] = jnp.abs(dtau.j2), jnp.abs(dtau.j5)
        new, codes_out = {}, None
        for k, (name, op) in enumerate(EXTREMA):
            if name not in acc:
                continue
            if name not in peaks:
                new[name] = acc[name]
                continue
            new[name], code = extremum(k, op, acc[name], peaks[name], given.codes)
            if code is not None:
                codes_out = code if codes_out is None else codes_out + code
        min1, min2 = new["min_type1"], new["min_type2"]
        bad = (~(jnp.isfinite(th.j2) & jnp.isfinite(th.j5))
               | ~((jnp.abs(err.j2) <= DIVERGENCE_RAD) & (jnp.abs(err.j5) <= DIVERGENCE_RAD))
               | ~(min1 >= SINGULARITY_MARGIN) | ~(min2 >= SINGULARITY_MARGIN))
        new["failed"] = jnp.where(bad, 1.0, acc["failed"])
        for j, n in ((0, "2"), (1, "5")):
            new["sse" + n] = acc["sse" + n] + err[j] ** 2
            new["sum_tau2_" + n] = acc["sum_tau2_" + n] + tau_app[j] ** 2
            new["saturated" + n] = (acc["saturated" + n]
                                    + (tau_cmd[j] != tau_sat[j]).astype(dtype))
            if drive is not None:
                new["sum_dtau2_" + n] = acc["sum_dtau2_" + n] + dtau[j] ** 2
                if s.encoder_rows:
                    new["sse_encoder" + n] = (acc["sse_encoder" + n]
                                              + (th_ref[j] - th_enc[j]) ** 2)
        if drive is None:  # the plant over the tick (AnalyticPlant.step)
            state = (th, w)
            for i in range(s.substeps):
                a0 = accel(th, w, tau_app, plant_conf) if i == 0 else None
                state = sub(accel, state, tau_app, h, a0)
        else:
            state = step_plant(plant_state, tau_app, plant_conf)
        record = TickRecord(codes_out, actuated(plant_conf), actuated(model_conf))
        return (state, cs, new), record

    th0 = Joints(*(s.lanes(x) for x in values["theta0"]))
    w0 = Joints(*(s.lanes(x) for x in values["omega0"]))
    th_m0 = measure(read(th0))  # the rotor starts on the link: the encoder reads th0 either side
    zero = Joints(s.lanes(0.0), s.lanes(0.0))
    cs0 = ctl.ControllerState(theta_prev=th_m0, omega=zero, int_e=zero, tau_cmd_prev=zero,
                              tau_sat_prev=zero)
    acc0 = {name: s.lanes(1.0 if name.startswith("min_type") else 0.0) for name in s.rows}
    if drive is None:
        plant0 = (th0, w0)
    else:  # DrivePlant.init and LatencyPlant.init
        compliant = drive.compliant
        plant0 = (DriveState(theta=th0, omega=w0, rotor=th0 if compliant else None,
                             rotor_rate=w0 if compliant else None, torque=zero),
                  zero if drive.latency else None)
    return (plant0, cs0, acc0), tick


def _drive_step(values, s: Statics, accel, sub):
    """step(plant_state, tau_app, conf) -> plant_state over one tick: ``make_plant``'s plant
    for the drive ``s.drive`` (``LatencyPlant`` around ``DrivePlant``, or around the rigid
    plant when the drive has latency only), per component. conf: the plant's configuration at
    the tick's start (the first acceleration there reuses it)."""
    drive, plant = s.drive, values["plant"]
    d = plant.drive
    joint_drive = [drv.DriveParams(latency=d.latency,
                                   current_time_constant=d.current_time_constant[j],
                                   stiffness=d.stiffness[j], damping=d.damping[j],
                                   backlash=d.backlash[j], transmission=d.transmission,
                                   encoder=d.encoder) for j in (0, 1)]
    plant_act = [joint_actuator(plant.actuators, j) for j in (0, 1)]
    if drive.compliant:  # the link side: no armature, no friction (``plants.drive.link_side``)
        zero = np.dtype(s.dtype).type(0.0)
        link = plant.replace(actuators=plant.actuators.replace(armature=(zero, zero)))
        link_dyn = cf.lumped_dynamics(kernel_params(link))

    def step(plant_state, tau_app, conf):
        ds, previous = plant_state
        theta_start = ds.theta

        def at_start(x):
            """The start configuration when x is the tick's start state (the first stage)."""
            return conf if x is theta_start else None

        def accelerations(x: DriveState, torque):
            if not drive.compliant:
                return accel(x.theta, x.omega, torque, at_start(x.theta)), None
            tau_t = Joints(*(drv.transmission_torque(
                joint_drive[j], x.rotor[j] - x.theta[j], x.rotor_rate[j] - x.omega[j],
                drive.backlash_smoothing) for j in (0, 1)))
            link_accel = accel(x.theta, x.omega, tau_t, at_start(x.theta), dyn=link_dyn,
                               friction=False)
            rotor_accel = Joints(*((torque[j] - tau_t[j]
                                    - friction_torque(plant_act[j], x.rotor_rate[j]))
                                   / plant_act[j].armature for j in (0, 1)))
            return link_accel, rotor_accel

        decay = None
        if drive.current_loop:
            def decay(t):
                return Joints(*(drv.current_loop_decay(joint_drive[j].current_time_constant, t)
                                for j in (0, 1)))

        def part(x: DriveState, torque, duration):
            if drive.drive_plant:
                return drive_substeps(accelerations, decay, x, torque, duration, s.integrator,
                                      drive.substeps)
            hh = duration / s.substeps  # the rigid plant: AnalyticPlant.step over duration
            th_w = (x.theta, x.omega)
            for _ in range(s.substeps):
                th_w = sub(lambda th, w, tau: accelerations(DriveState(th, w, None, None, tau),
                                                            tau)[0], th_w, torque, hh)
            return DriveState(theta=th_w[0], omega=th_w[1], rotor=None, rotor_rate=None,
                              torque=torque)

        if drive.latency:
            ds = split_by_latency(part, ds, previous, tau_app, d.latency, s.config.dt)
            return ds, tau_app
        return part(ds, tau_app, s.config.dt), None

    return step
