"""Fused summary-only closed-loop rollout: the whole horizon of a batch in one kernel body.

``rollout.rollout`` with ``record=False`` is a ``lax.scan`` over ticks of (2,) vectors vmapped
over the batch; XLA then splits each tick into tens of kernels that stack and slice (B, 2)
arrays. Here the tick is written on per-joint components: every per-robot quantity is a (B,)
array, so a tick is element-wise arithmetic on contiguous rows. The same body runs two ways
(``IMPLEMENTATIONS``): as one Pallas program (Triton backend on GPU) per block of robots, which
keeps the plant state, the controller state and the summary accumulators of each robot in
registers and runs all T ticks in one loop (``scf.for``); or as a plain XLA loop over the ticks
(any backend; the CPU path). The tick is the same as ``rollout`` with
``AnalyticPlant(plant_params, integrator, substeps)`` and ``control.controller_step``: the
dynamics are ``closed_form.dynamics_terms`` (of ``closed_form.lumped_dynamics``, computed once
per kernel) / ``solve2`` and ``actuators.friction_torque`` evaluated on per-joint components,
the controller's steps 2-4 are ``control.estimate_and_integrate`` and
``control.commanded_acceleration``, the integrators are ``plants.analytic``'s. Only the rounding
of the encoder is written here (Triton has no round-to-nearest-even; ``round_half_even`` is
bit-identical to ``jnp.round``).

Reverse mode has its own rule (``_summary_rows``): the forward kernel also stores what the
reverse pass needs of each tick (``_record``: the carry the tick returns, the branches of the
running extrema and the sin and cos of its configurations), and a second kernel of the same
form runs the ticks backwards, recomputing each tick from its record and differentiating it
with ``jax.vjp`` on the (BLOCK,) rows, so the gradient runs as fused as the rollout (Pallas on
the GPU too) and needs no reductions inside the loop. Only the summary rows the loss uses are
differentiated (and only what computes them).

Inside the kernel every per-robot quantity is a (BLOCK,) array and every quantity shared by the
batch a scalar, so the kernel uses only element-wise primitives, scalar and contiguous row
loads, row stores and one loop (``TRITON_PRIMITIVES`` lists them; the tests check that the
kernel lowers to Triton IR). Shared values that are concrete at trace time (e.g. params closed
over by a jitted function) are compiled into the kernel as constants, so new values mean a new
compile; pass them as jit arguments (loaded at run time) or batched to avoid that.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from fivebar_jax.model import closed_form as cf
from fivebar_jax.control import ctc as ctl
from fivebar_jax.model.friction import friction_torque
from fivebar_jax.model.params import ActuatorParams, FiveBarParams
from fivebar_jax.sim.plants.analytic import INTEGRATORS, _euler_step, _rk4_step
from fivebar_jax.sim.rollout import DIVERGENCE_RAD, SINGULARITY_MARGIN, Summary

# Every primitive the kernels' jaxprs contain, the reverse pass's included (checked by the tests
# against the Triton lowering rules of the installed JAX).
TRITON_PRIMITIVES = (
    "get", "swap", "scan", "jit", "add", "sub", "mul", "div", "neg", "integer_pow", "max",
    "min", "abs", "sqrt", "sin", "cos", "exp", "tanh", "floor", "eq", "ne", "gt", "lt", "ge",
    "le", "and", "or", "not", "select_n", "is_finite", "convert_element_type", "broadcast_in_dim",
    "stop_gradient", "add_any", "custom_jvp_call",
)

# Rows of the kernel's output, one (B,) array each.
_SUMMARY_ROWS = ("sse2", "sse5", "max_error2", "max_error5", "sum_tau2_2", "sum_tau2_5",
                 "max_tau2", "max_tau5", "saturated2", "saturated5", "min_type1", "min_type2",
                 "failed")


class _Joints(NamedTuple):
    """A per-joint pair (joint 2, joint 5) of components, with the vector arithmetic the
    integrators of ``plants.analytic`` use (pair + pair, scalar * pair)."""

    j2: Any
    j5: Any

    def __add__(self, other):
        return _Joints(self.j2 + other.j2, self.j5 + other.j5)

    def __rmul__(self, k):
        return _Joints(k * self.j2, k * self.j5)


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


# ---------------------------------------------------------------------------------------------
# Packing: every parameter component is per robot (a row of B values, loaded as a (BLOCK,)
# array), shared by the batch and traced (loaded as a scalar from one vector), or shared and
# concrete (a constant compiled into the kernel: no load, no register, constant folding). The
# constants enter as NumPy scalars of the kernel's dtype, never as Python floats: Pallas'
# Triton lowering evaluates a transcendental function of a weakly typed float in float32.

@dataclasses.dataclass(frozen=True)
class _Slot:
    kind: str  # "row", "shared" or "const"
    index: int = -1
    value: float = 0.0


def _as_dtype(x, dtype):
    """x in ``dtype``: a NumPy array when x is concrete (so it can become a kernel constant,
    also while an outer jit traces), else a traced jax array."""
    try:
        return np.asarray(x, dtype)
    except jax.errors.TracerArrayConversionError:
        return jnp.asarray(x, dtype)


class _Packer:
    def __init__(self, dtype):
        self.dtype = dtype
        self.shared, self.rows, self.batch = [], [], None

    def leaf(self, x, ndim, name):
        """Slots of one leaf whose per-robot rank is ``ndim``: a nested tuple of _Slot in the
        leaf's per-robot shape (a single _Slot for a scalar leaf)."""
        x = _as_dtype(x, self.dtype)
        if x.ndim == ndim + 1:
            if self.batch is None:
                self.batch = x.shape[0]
            elif x.shape[0] != self.batch:
                raise ValueError(f"{name}: batch axis of {x.shape[0]} robots, but another "
                                 f"input has {self.batch}")
            return self._split(x, ndim, batched=True)
        if x.ndim != ndim:
            raise ValueError(f"{name}: expected rank {ndim} (one robot) or {ndim + 1} (leading "
                             f"batch axis), got shape {x.shape}")
        return self._split(x, ndim, batched=False)

    def _split(self, x, ndim, batched):
        if ndim == 0:
            if not batched and isinstance(x, (np.ndarray, np.generic)):
                return _Slot("const", value=float(x))
            store = self.rows if batched else self.shared
            store.append(jnp.asarray(x))
            return _Slot("row" if batched else "shared", index=len(store) - 1)
        n = x.shape[1] if batched else x.shape[0]
        return tuple(self._split(x[:, i] if batched else x[i], ndim - 1, batched)
                     for i in range(n))

    def tree(self, tree, reference, name):
        """Slots for every leaf of ``tree``; per-robot ranks from the same leaf of
        ``reference`` (a one-robot instance of the same pytree type)."""
        leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
        ref_leaves = jax.tree_util.tree_leaves(reference)
        if len(leaves) != len(ref_leaves):
            raise ValueError(f"{name}: expected {len(ref_leaves)} array leaves, got "
                             f"{len(leaves)}")
        slots = [self.leaf(x, np.ndim(r), name + jax.tree_util.keystr(path))
                 for (path, x), r in zip(leaves, ref_leaves)]
        return jax.tree_util.tree_unflatten(treedef, slots)


def _gains_per_robot_rank(gains: ctl.Gains, dtype) -> ctl.Gains:
    """Gains with scalar (both joints) entries broadcast to (2,); (B, 2) stays batched."""
    def fix(name):
        v = _as_dtype(getattr(gains, name), dtype)
        if v.ndim == 0:
            return np.broadcast_to(v, (2,)) if isinstance(v, np.ndarray) else jnp.broadcast_to(
                v, (2,))
        if v.shape[-1] != 2:
            raise ValueError(f"gains.{name}: expected shape (2,) or (B, 2), got {v.shape}")
        return v
    return ctl.Gains(kp=fix("kp"), kv=fix("kv"), ki=fix("ki"))


def _kernel_params(p: FiveBarParams) -> FiveBarParams:
    """The four com_angle values as a tuple (``closed_form`` reads them link by link; a
    stacked vector does not lower to Triton)."""
    return p.replace(com_angle=tuple(p.com_angle[i] for i in range(len(p.com_angle))))


def _joint(a: ActuatorParams, j: int) -> ActuatorParams:
    return ActuatorParams(**{f.name: getattr(a, f.name)[j] for f in dataclasses.fields(a)})


# ---------------------------------------------------------------------------------------------
# The closed loop on per-joint components.

IMPLEMENTATIONS = ("xla", "pallas", "pallas-interpret")

# Rows without a derivative (counts and the failure flag): the reverse pass leaves them out.
_COUNT_ROWS = ("saturated2", "saturated5", "failed")

# The running extrema of the summary, in the order of their branch codes (``_extremum``).
_EXTREMA = (("max_error2", jnp.maximum), ("max_error5", jnp.maximum),
            ("max_tau2", jnp.maximum), ("max_tau5", jnp.maximum),
            ("min_type1", jnp.minimum), ("min_type2", jnp.minimum))


def _extremum(k, op, acc, v, codes):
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
class _Statics:
    """What a kernel fixes at trace time: the input slots and the loop's configuration."""

    slots: Any
    config: ctl.ControllerConfig
    integrator: str
    substeps: int
    singularity_check: bool
    block: int  # robots per program (the whole batch for "xla")
    ticks: int
    dtype: Any

    def lanes(self, x):
        return jnp.broadcast_to(jnp.asarray(x, self.dtype), (self.block,))


def _values(s: _Statics, shared_ref, rows_ref):
    """The slots' values: constants, scalars loaded from shared_ref, (BLOCK,) rows from
    rows_ref, in the slots' tree."""
    def load(slot: _Slot):
        if slot.kind == "const":
            return np.dtype(s.dtype).type(slot.value)
        return shared_ref[slot.index] if slot.kind == "shared" else rows_ref[slot.index, :]

    return jax.tree_util.tree_map(load, s.slots)


def _reference_at(ref_ref, t):
    """(theta_ref, omega_ref, alpha_ref) of tick t, as _Joints of scalars."""
    return (_Joints(ref_ref[t, 0], ref_ref[t, 1]), _Joints(ref_ref[t, 2], ref_ref[t, 3]),
            _Joints(ref_ref[t, 4], ref_ref[t, 5]))


class _TickRecord(NamedTuple):
    """What the reverse pass reads of a tick besides its incoming carry: the branch codes of
    the running extrema (``_extremum``) and the actuated links' directions of the tick's two
    configurations, the plant's at theta and the controller model's at the encoder reading
    (((cos, sin) of joint 2, (cos, sin) of joint 5), see ``closed_form.configuration``):
    evaluating sin and cos again took over a quarter of the reverse pass's time on a GPU."""

    codes: Any
    plant_directions: Any
    model_directions: Any


def _closed_loop(values, s: _Statics):
    """(carry0, tick) of the closed loop whose params, gains and initial state are ``values``:
    tick(reference_t, carry, given=None) -> (carry, _TickRecord) (a pure function;
    reference_t from ``_reference_at``). The tick computes its _TickRecord, or, given one
    (the reverse pass), uses its directions and differentiates the extrema by its codes (the
    returned record's codes are then None). A carry is ((theta, omega), ControllerState,
    summary accumulators), every leaf a (BLOCK,) array (per-joint pairs as _Joints)."""
    dtype, config = s.dtype, s.config
    plant, model = values["plant"], values["model"]
    # the params' constant combinations, outside the tick (the reverse pass recomputes those of
    # perturbed params in each tick it differentiates)
    plant_dyn = cf.lumped_dynamics(_kernel_params(plant))
    model_dyn = cf.lumped_dynamics(_kernel_params(model))
    plant_act = [_joint(plant.actuators, j) for j in (0, 1)]
    model_act = [_joint(model.actuators, j) for j in (0, 1)]
    g = values["gains"]
    gains = [ctl.Gains(kp=g.kp[j], kv=g.kv[j], ki=g.ki[j]) for j in (0, 1)]
    resolution, limit = values["resolution"], model.actuators.torque_limit

    def accel(th: _Joints, w: _Joints, tau: _Joints, conf=None) -> _Joints:
        """forward_dynamics of the plant, per component (conf: the plant's configuration at
        th, when the caller has it)."""
        if conf is None:
            conf = cf.configuration(plant_dyn.lengths, plant_dyn.sigma, th.j2, th.j5)
        m00, m01, m11, cw2, cw5, g2, g5 = cf.dynamics_terms(plant_dyn, conf, w.j2, w.j5)
        rhs2 = tau.j2 - cw2 - g2 - friction_torque(plant_act[0], w.j2)
        rhs5 = tau.j5 - cw5 - g5 - friction_torque(plant_act[1], w.j5)
        return _Joints(*cf.solve2(m00, m01, m11, rhs2, rhs5))

    def inverse(conf, w: _Joints, alpha: _Joints) -> _Joints:
        """inverse_dynamics of the controller's model at configuration conf, per component."""
        m00, m01, m11, cw2, cw5, g2, g5 = cf.dynamics_terms(model_dyn, conf, w.j2, w.j5)
        return _Joints(m00 * alpha.j2 + m01 * alpha.j5 + cw2 + g2
                       + friction_torque(model_act[0], w.j2),
                       m01 * alpha.j2 + m11 * alpha.j5 + cw5 + g5
                       + friction_torque(model_act[1], w.j5))

    def measure(th: _Joints) -> _Joints:
        if not config.quantize:
            return th
        return _Joints(encoder_reading(th.j2, resolution[0]),
                       encoder_reading(th.j5, resolution[1]))

    sub = _rk4_step if s.integrator == "rk4" else _euler_step
    h = config.dt / s.substeps

    def actuated(conf):
        """(e2, e5): what ``closed_form.configuration`` takes as ``actuated``."""
        return conf.e2, conf.e5

    def tick(reference_t, carry, given=None):
        (th, w), cs, acc = carry
        th_ref, w_ref, a_ref = reference_t
        th_m = measure(th)
        given = _TickRecord(None, None, None) if given is None else given
        plant_conf = cf.configuration(plant_dyn.lengths, plant_dyn.sigma, th.j2, th.j5,
                                      given.plant_directions)
        model_conf = cf.configuration(
            model_dyn.lengths, model_dyn.sigma, th_m.j2, th_m.j5,
            given.model_directions if config.quantize else actuated(plant_conf))
        omega, int_e, alpha = [], [], []
        for j in (0, 1):
            state_j = ctl.ControllerState(*(getattr(cs, f.name)[j]
                                            for f in dataclasses.fields(cs)))
            om_j, e_j, ie_j = ctl.estimate_and_integrate(config, state_j, th_m[j], th_ref[j])
            alpha.append(ctl.commanded_acceleration(gains[j], e_j, w_ref[j] - om_j, ie_j,
                                                    a_ref[j]))
            omega.append(om_j)
            int_e.append(ie_j)
        omega, int_e = _Joints(*omega), _Joints(*int_e)
        tau_cmd = inverse(model_conf, omega, _Joints(*alpha))
        if config.saturate:
            tau_sat = _Joints(*(ctl.clamp(tau_cmd[j], -limit[j], limit[j]) for j in (0, 1)))
        else:
            tau_sat = tau_cmd
        tau_app = cs.tau_sat_prev if config.delay_ticks == 1 else tau_sat
        cs = ctl.ControllerState(theta_prev=th_m, omega=omega, int_e=int_e,
                                 tau_cmd_prev=tau_cmd, tau_sat_prev=tau_sat)
        # rollout._update_summary, per component
        err = _Joints(th_ref.j2 - th.j2, th_ref.j5 - th.j5)
        peaks = {"max_error2": jnp.abs(err.j2), "max_error5": jnp.abs(err.j5),
                 "max_tau2": jnp.abs(tau_app.j2), "max_tau5": jnp.abs(tau_app.j5)}
        if s.singularity_check:
            peaks["min_type1"], peaks["min_type2"] = cf.singularity(plant_conf)
        new, codes_out = {}, None
        for k, (name, op) in enumerate(_EXTREMA):
            if name not in peaks:
                new[name] = acc[name]
                continue
            new[name], code = _extremum(k, op, acc[name], peaks[name], given.codes)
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
        # the plant over the tick (AnalyticPlant.step)
        state = (th, w)
        for i in range(s.substeps):
            a0 = accel(th, w, tau_app, plant_conf) if i == 0 else None
            state = sub(accel, state, tau_app, h, a0)
        record = _TickRecord(codes_out, actuated(plant_conf), actuated(model_conf))
        return (state, cs, new), record

    th0 = _Joints(*(s.lanes(x) for x in values["theta0"]))
    w0 = _Joints(*(s.lanes(x) for x in values["omega0"]))
    th_m0 = measure(th0)
    zero = _Joints(s.lanes(0.0), s.lanes(0.0))
    cs0 = ctl.ControllerState(theta_prev=th_m0, omega=zero, int_e=zero, tau_cmd_prev=zero,
                              tau_sat_prev=zero)
    acc0 = {name: s.lanes(1.0 if name.startswith("min_type") else 0.0)
            for name in _SUMMARY_ROWS}
    return ((th0, w0), cs0, acc0), tick


def _carry_pairs(s: _Statics):
    """The per-joint pairs of a carry that a tick reads, in the order ``_carry_rows`` gives
    them: the plant state, the controller's last reading and integral, its velocity estimate
    (only with the filter: without it the tick does not read it), the last command's wind-up
    direction (tau_cmd where it was saturated, else 0: the anti-windup test reads nothing else
    of it; only with saturation) and tau_sat (only with the one-tick delay)."""
    c = s.config
    return (("theta", "omega", "theta_prev", "int_e")
            + (("omega_estimate",) if c.filter_coefficient != 0.0 else ())
            + (("windup",) if c.saturate else ()) + (("tau_sat",) if c.delay_ticks == 1 else ()))


def _tick_pairs(s: _Statics):
    """The per-joint pairs of a ``_TickRecord`` the reverse pass reads: the cos and sin of the
    plant's angles and of the encoder readings (only with quantisation: without it they are
    the plant's)."""
    return ("plant_cos", "plant_sin") + (("model_cos", "model_sin") if s.config.quantize else ())


def _n_carry(s: _Statics) -> int:
    """Rows ``_carry_rows`` gives per robot."""
    return 2 * len(_carry_pairs(s))


def _n_record(s: _Statics) -> int:
    """Rows ``_record`` stores per tick and robot: 19 in the default configuration."""
    return _n_carry(s) + 2 * len(_tick_pairs(s)) + 1


def _carry_rows(s: _Statics, carry):
    """The ``_carry_pairs`` of a carry, as a list of (BLOCK,) rows."""
    (th, w), cs, _ = carry
    windup = [jnp.where(c != t, c, 0.0) for c, t in zip(cs.tau_cmd_prev, cs.tau_sat_prev)]
    pairs = {"theta": th, "omega": w, "theta_prev": cs.theta_prev, "int_e": cs.int_e,
             "omega_estimate": cs.omega, "windup": windup, "tau_sat": cs.tau_sat_prev}
    return [row for name in _carry_pairs(s) for row in pairs[name]]


def _record(s: _Statics, new_carry, tick_record: _TickRecord):
    """Record t, what the reverse pass reads of tick t: the ``_carry_rows`` of the carry tick t
    returns (the reverse pass of tick t + 1 restores its incoming carry from them, that of
    tick 0 from the initial carry), the _TickRecord's ``_tick_pairs``, then its branch codes of
    the running extrema (``_extremum``; the extrema themselves and the sums feed nothing back
    into the loop). Storing the outgoing carry, not the incoming one, lets the loop update its
    carry in place: XLA's CPU loop copied every incoming carry row that the record still read
    after the new carry had been computed."""
    pairs = {}
    for name in ("plant", "model"):
        e2, e5 = getattr(tick_record, name + "_directions")
        pairs[name + "_cos"], pairs[name + "_sin"] = (e2[0], e5[0]), (e2[1], e5[1])
    return (_carry_rows(s, new_carry) + [row for name in _tick_pairs(s) for row in pairs[name]]
            + [tick_record.codes])


def _restored(s: _Statics, rows, template):
    """(carry, _TickRecord) of a tick from the ``_carry_rows`` of its incoming carry followed by
    the rest of its record (``_record``): a carry the tick computes the same derivatives from
    (what it does not read, and the summary's values, come from template)."""
    _, cs0, acc = template
    names = _carry_pairs(s) + _tick_pairs(s)
    pairs = {name: _Joints(rows[2 * k], rows[2 * k + 1]) for k, name in enumerate(names)}

    def actuated(name):
        """(e2, e5) of the plant's or the model's configuration, if stored."""
        if name + "_cos" not in pairs:
            return None
        cos, sin = pairs[name + "_cos"], pairs[name + "_sin"]
        return (cos.j2, sin.j2), (cos.j5, sin.j5)

    tau_sat = pairs.get("tau_sat", cs0.tau_sat_prev)
    windup = pairs.get("windup")
    tau_cmd = tau_sat if windup is None else _Joints(
        *(jnp.where(d != 0.0, d, t) for d, t in zip(windup, tau_sat)))
    cs = ctl.ControllerState(theta_prev=pairs["theta_prev"],
                             omega=pairs.get("omega_estimate", cs0.omega),
                             int_e=pairs["int_e"], tau_cmd_prev=tau_cmd, tau_sat_prev=tau_sat)
    tick_record = _TickRecord(rows[2 * len(names)], actuated("plant"), actuated("model"))
    return ((pairs["theta"], pairs["omega"]), cs, acc), tick_record


# lax.fori_loop with an int32 counter, written out as a scan: fori_loop's counter is int64
# under jax_enable_x64, and 64-bit index arithmetic is slow on GPUs.
def _loop(body, carry, length, packed=False):
    """body(t, carry) -> (carry, y) for t = 0 .. length - 1; returns the last carry and the
    y's stacked on a leading (length,) axis (None when y is None). packed: the carry's (BLOCK,)
    rows travel through the loop as one (rows, BLOCK) array. XLA's CPU loop copies every
    carried row that it cannot prove it may overwrite in place: in the reverse pass that was
    most of them, every tick; one array built at the end of the body it overwrites in place.
    (Not for the forward pass: packed, it took three times as long on the CPU.)"""
    leaves, treedef = jax.tree_util.tree_flatten(carry)
    is_row = [packed and jnp.ndim(x) == 1 for x in leaves]

    def pack(inner):
        xs = treedef.flatten_up_to(inner)
        rows = [x for x, r in zip(xs, is_row) if r]
        return (jnp.stack(rows) if rows else None), [x for x, r in zip(xs, is_row) if not r]

    def unpack(c):
        rows, rest = c
        rows, rest = iter([] if rows is None else list(rows)), iter(rest)
        return treedef.unflatten([next(rows) if r else next(rest) for r in is_row])

    def counted(c, _):
        t, inner = c
        inner, y = body(t, unpack(inner))
        return (t + 1, pack(inner)), y

    (_, carry), ys = jax.lax.scan(counted, (np.int32(0), pack(carry)), None, length=length)
    return unpack(carry), ys


def _split_refs(refs, has_shared, has_rows):
    refs = list(refs)
    shared_ref = refs.pop(0) if has_shared else None
    rows_ref = refs.pop(0) if has_rows else None
    return shared_ref, rows_ref, refs


def _forward_kernel(*refs, s: _Statics, has_shared, has_rows, save):
    """Summary rows (len(_SUMMARY_ROWS), BLOCK); with save, also every tick's ``_record``
    (T, K, BLOCK), K = ``_n_record(s)``, for the reverse pass (stored tick by tick into a Pallas
    ref; as the loop's stacked outputs when the body runs as XLA: one (K, B) block per tick, so
    XLA writes a single slice per tick, not K of them)."""
    shared_ref, rows_ref, (ref_ref, out_ref, *rest) = _split_refs(refs, has_shared, has_rows)
    records_ref = rest[0] if save else None
    in_loop = save and not isinstance(records_ref, _Sink)
    carry0, tick = _closed_loop(_values(s, shared_ref, rows_ref), s)

    def body(t, carry):
        new, tick_record = tick(_reference_at(ref_ref, t), carry)
        if not save:
            return new, None
        rows = _record(s, new, tick_record)
        if not in_loop:
            return new, jnp.stack(rows)
        for k, row in enumerate(rows):
            records_ref[t, k, :] = row
        return new, None

    (_, _, acc), ys = _loop(body, carry0, s.ticks)
    if ys is not None:
        records_ref[...] = ys
    for k, name in enumerate(_SUMMARY_ROWS):
        out_ref[k, :] = acc[name]


def _live(carry, live):
    """The carry with only the ``live`` summary rows."""
    state, cs, acc = carry
    return state, cs, {name: acc[name] for name in live}


def _backward_kernel(*refs, s: _Statics, has_shared, has_rows, perturbed, live, prefetch):
    """Reverse pass: from the stored records (T, K, BLOCK) (``_record``) and the cotangents of
    the ``live`` summary rows (len(live), BLOCK), the cotangent of each ``perturbed`` input,
    (kind, index) of a shared or row slot, per robot: (len(perturbed), BLOCK). Each tick is
    recomputed from its stored record and differentiated by ``jax.vjp`` (element-wise on
    (BLOCK,) rows: shared scalars are differentiated as rows, so no reductions run inside the
    loop). A summary row feeds only itself (and the underivable ``failed``), so rows whose
    cotangent is zero and the counts (``_COUNT_ROWS``) are left out of the differentiated tick,
    and with them what computes only them (e.g. the singularity measures when the loss has no
    min_type). With prefetch (the Pallas kernel) each tick's loads are issued one tick ahead,
    so their latency overlaps the arithmetic; without (the body as an XLA loop, whose CPU
    backend would copy the prefetched rows every tick) the loop's carry is ``_loop``'s packed
    one."""
    shared_ref, rows_ref, (ref_ref, records_ref, ct_ref, grad_ref) = _split_refs(
        refs, has_shared, has_rows)
    base = _values(s, shared_ref, rows_ref)
    slot_leaves, slot_def = jax.tree_util.tree_flatten(s.slots)
    base_leaves = slot_def.flatten_up_to(base)
    primals = [s.lanes(shared_ref[i]) if kind == "shared" else rows_ref[i, :]
               for kind, i in perturbed]

    def closed_loop(pv):
        chosen = dict(zip(perturbed, pv))
        leaves = [chosen.get((slot.kind, slot.index), x)
                  for slot, x in zip(slot_leaves, base_leaves)]
        return _closed_loop(jax.tree_util.tree_unflatten(slot_def, leaves), s)

    carry0, _ = closed_loop(primals)
    state0, cs0, _ = carry0
    zeros = functools.partial(jax.tree_util.tree_map, jnp.zeros_like)
    ct_final = (zeros(state0), zeros(cs0), {name: ct_ref[k, :] for k, name in enumerate(live)})

    initial_rows = _carry_rows(s, carry0)
    n_carry = _n_carry(s)

    def stored_at(t):
        """Tick t's ``_restored`` rows (its incoming carry's from record t - 1, or for t = 0 of
        the initial carry, the rest from record t) and its reference."""
        incoming = [jnp.where(t > 0, records_ref[jnp.maximum(t - 1, 0), k, :], row0)
                    for k, row0 in enumerate(initial_rows)]
        rest = [records_ref[t, k, :] for k in range(n_carry, _n_record(s))]
        return incoming + rest, _reference_at(ref_ref, t)

    def body(i, carry):
        ct, grad, stored = carry
        t = np.int32(s.ticks - 1) - i
        if prefetch:  # the next (earlier) tick's loads, issued before this tick's arithmetic
            rows, reference_t = stored
            stored = stored_at(jnp.maximum(t - 1, 0))
        else:
            rows, reference_t = stored_at(t)
        (state, cs, acc), given = _restored(s, rows, carry0)

        def live_tick(state, cs, live_acc, pv):
            carry = (state, cs, {**acc, **live_acc})
            return _live(closed_loop(pv)[1](reference_t, carry, given)[0], live)

        _, vjp = jax.vjp(live_tick, *_live((state, cs, acc), live), primals)
        *ct, d = vjp(tuple(ct))
        return (tuple(ct), [a + b for a, b in zip(grad, d)], stored), None

    init = (ct_final, [jnp.zeros_like(p) for p in primals],
            stored_at(np.int32(s.ticks - 1)) if prefetch else None)
    (ct0, grad, _), _ = _loop(body, init, s.ticks, packed=not prefetch)
    _, vjp0 = jax.vjp(lambda pv: _live(closed_loop(pv)[0], live), primals)
    (d,) = vjp0(ct0)
    for k, (a, b) in enumerate(zip(grad, d)):
        grad_ref[k, :] = a + b


class _Sink:
    """Stands in for an output ref when a kernel body runs as plain XLA: ``sink[k, :] = row``
    sets row k, ``sink[...] = array`` the whole output."""

    def __init__(self):
        self.rows, self.whole = {}, None

    def __setitem__(self, index, value):
        if index is Ellipsis:
            self.whole = value
        else:
            self.rows[index[0]] = value

    def array(self):
        if self.whole is not None:
            return self.whole
        return jnp.stack([self.rows[k] for k in range(len(self.rows))])


@dataclasses.dataclass(frozen=True)
class _Program:
    """How the kernels run (``implementation``) on n robots padded to n_pad (whole blocks)."""

    s: _Statics
    implementation: str
    n: int
    n_pad: int
    n_shared: int
    n_rows: int
    num_warps: int

    def _inputs(self, shared, rows, ref6):
        inputs, specs = [], []
        if self.n_shared:
            inputs.append(jnp.stack(shared))
            specs.append(pl.BlockSpec((self.n_shared,), lambda i: (0,)))
        if self.n_rows:
            inputs.append(jnp.pad(jnp.stack(rows), ((0, 0), (0, self.n_pad - self.n)),
                                  mode="edge"))
            specs.append(self._spec((self.n_rows,)))
        inputs.append(ref6)
        specs.append(pl.BlockSpec((self.s.ticks, 6), lambda i: (0, 0)))
        return inputs, specs

    def _spec(self, lead):
        """Block of one program in an array (*lead, n_pad): (*lead, BLOCK)."""
        zeros = (0,) * len(lead)
        return pl.BlockSpec((*lead, self.s.block), lambda i: (*zeros, i))

    def _run(self, kernel, inputs, in_specs, out_leads):
        kernel = functools.partial(kernel, s=self.s, has_shared=bool(self.n_shared),
                                   has_rows=bool(self.n_rows))
        if self.implementation == "xla":  # the arrays themselves stand in for the refs
            sinks = [_Sink() for _ in out_leads]
            kernel(*inputs, *sinks)
            return [x.array() for x in sinks]
        compiler_params = None
        if self.implementation == "pallas":
            from jax.experimental.pallas import triton as plgpu

            compiler_params = plgpu.CompilerParams(num_warps=self.num_warps, num_stages=1)
        return pl.pallas_call(
            kernel,
            out_shape=[jax.ShapeDtypeStruct((*lead, self.n_pad), self.s.dtype)
                       for lead in out_leads],
            grid=(self.n_pad // self.s.block,),
            in_specs=in_specs,
            out_specs=[self._spec(lead) for lead in out_leads],
            compiler_params=compiler_params,
            interpret=self.implementation == "pallas-interpret",
            name="fused_summary_rollout",
        )(*inputs)

    def forward(self, shared, rows, ref6, save=False):
        """[summary rows (len(_SUMMARY_ROWS), n_pad)] and with save the stored records
        (T, _n_record(s), n_pad)."""
        inputs, specs = self._inputs(shared, rows, ref6)
        leads = [(len(_SUMMARY_ROWS),)] + ([(self.s.ticks, _n_record(self.s))] if save else [])
        return self._run(functools.partial(_forward_kernel, save=save), inputs, specs, leads)

    def backward(self, shared, rows, ref6, records, ct_live, live, perturbed):
        """Per-robot cotangents (len(perturbed), n) of the perturbed slots from the cotangents
        ct_live (len(live), n) of the summary rows named ``live`` (the others' are zero)."""
        inputs, specs = self._inputs(shared, rows, ref6)
        inputs += [records, jnp.pad(ct_live, ((0, 0), (0, self.n_pad - self.n)))]
        specs += [self._spec((self.s.ticks, _n_record(self.s))), self._spec((len(live),))]
        kernel = functools.partial(_backward_kernel, perturbed=tuple(perturbed),
                                   live=tuple(live), prefetch=self.implementation != "xla")
        (grad,) = self._run(kernel, inputs, specs, [(len(perturbed),)])
        return grad[:, :self.n]


def _summary_rows(program: _Program, shared, rows, ref6):
    """The summary rows of the closed loop, a tuple of (n,) arrays in ``_SUMMARY_ROWS``' order,
    with a reverse-mode rule: the forward pass also stores every tick's record, the reverse pass
    (``_backward_kernel``) runs the ticks backwards, recomputing each from its record. Symbolic
    zeros tell which inputs are differentiated (only their cotangents are computed) and which
    rows the loss uses (only those are differentiated)."""
    n = program.n

    def split(out):
        return tuple(out[k, :n] for k in range(len(_SUMMARY_ROWS)))

    @jax.custom_vjp
    def run(shared, rows, ref6):
        return split(program.forward(shared, rows, ref6)[0])

    def fwd(shared, rows, ref6):
        if ref6.perturbed:
            raise ValueError("fused_summary_rollout is not differentiable with respect to the "
                             "reference trajectory (differentiate rollout.rollout instead)")
        shared_v, rows_v = [x.value for x in shared], [x.value for x in rows]
        out, records = program.forward(shared_v, rows_v, ref6.value, save=True)
        marks = ([() if x.perturbed else None for x in shared],
                 [() if x.perturbed else None for x in rows])
        return split(out), (shared_v, rows_v, ref6.value, records, marks)

    def bwd(res, ct_out):
        shared_v, rows_v, ref6_v, records, (shared_marks, row_marks) = res
        perturbed = ([("shared", i) for i, m in enumerate(shared_marks) if m is not None]
                     + [("row", i) for i, m in enumerate(row_marks) if m is not None])
        # a symbolic zero is a row the loss does not use; counts and flags have no derivative
        live = [name for name, ct in zip(_SUMMARY_ROWS, ct_out) if name not in _COUNT_ROWS
                and not isinstance(ct, jax.custom_derivatives.SymbolicZero)]
        ct_shared, ct_rows = [None] * len(shared_v), [None] * len(rows_v)
        if perturbed and live:
            ct_live = jnp.stack([ct_out[_SUMMARY_ROWS.index(name)] for name in live])
            grad = program.backward(shared_v, rows_v, ref6_v, records, ct_live, live,
                                    perturbed)
            for k, (kind, i) in enumerate(perturbed):
                if kind == "shared":
                    ct_shared[i] = jnp.sum(grad[k])
                else:
                    ct_rows[i] = grad[k]
        return ct_shared, ct_rows, None

    run.defvjp(fwd, bwd, symbolic_zeros=True)
    return run(shared, rows, ref6)


def fused_summary_rollout(plant_params: FiveBarParams, model_params: FiveBarParams,
                          gains: ctl.Gains, reference, config: ctl.ControllerConfig | None = None,
                          theta0=None, omega0=None, integrator: str = "euler",
                          substeps: int = 1, block: int = 128, num_warps: int = 4,
                          singularity_check: bool = True,
                          implementation: str | None = None) -> Summary:
    """Summary of the closed loop over the reference's ticks, the whole horizon in one kernel.

    Same result as ``rollout(AnalyticPlant(plant_params, integrator, substeps), model_params,
    gains, reference, config, theta0, omega0, record=False, singularity_check=...)[1]``,
    vmapped over the batch. plant_params, model_params (FiveBarParams), gains (Gains: (2,) or
    scalar entries), theta0, omega0 ((2,), default: on the reference at rest) may carry a leading
    batch axis (B,) on any leaf (e.g. per-robot plant params for Monte Carlo, per-robot gains for
    sweeps); reference = (theta_ref, omega_ref, alpha_ref), each (T, 2), shared by the batch.
    Computed in the reference's dtype (float32 or float64); params are cast to it.

    implementation: how the kernel body runs (``IMPLEMENTATIONS``): "pallas", one Triton
    program per block of robots (GPU); "xla", the same body as an XLA loop over the ticks on
    (B,) arrays (any backend; on the CPU XLA vectorises each tick over the batch and splits it
    over the cores); "pallas-interpret", Pallas' interpreter (any backend; slow, for tests).
    Default: "pallas" on a GPU backend, else "xla".
    block: robots per kernel program (a power of two; "pallas*" only); the batch is padded to a
    multiple of it. num_warps: Triton warps per program ("pallas" only).

    Returns a ``rollout.Summary`` whose fields have a leading (B,) axis when any input is
    batched, else the unbatched shapes of ``rollout``'s summary.

    Differentiable in reverse mode in every implementation, with respect to the params, the
    gains and the initial state (not the reference): the forward pass then also stores what the
    reverse pass needs of each tick (K values per robot and tick, T * K * B * itemsize bytes;
    K = 19 by default, 2 more with the velocity filter, 2 more with the one-tick delay, 2 fewer
    without saturation, 4 fewer without quantisation; e.g. 389 MB for 5 s of 1,024 robots in
    float32) and a second kernel runs the ticks backwards, recomputing each from its record
    and differentiating it with ``jax.vjp`` on the robots' rows. The summary's maxima and
    minima have the subgradients ``jnp.maximum``/``minimum`` give; counts and ``failed`` have
    none. Forward-only calls store nothing. Forward mode (``jax.jvp``, ``jacfwd``) is not
    available (a custom VJP has no JVP rule): use ``rollout.rollout`` for it.
    """
    config = ctl.ControllerConfig() if config is None else config
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ValueError(f"substeps must be an int >= 1, got {substeps}")
    if implementation is None:
        implementation = "pallas" if jax.default_backend() == "gpu" else "xla"
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, "
                         f"got {implementation!r}")
    if not (isinstance(block, int) and block >= 1 and block & (block - 1) == 0):
        raise ValueError(f"block must be a power of two, got {block}")
    th_ref, w_ref, a_ref = (jnp.asarray(x) for x in reference)
    dtype = th_ref.dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"reference must be floating point, got {dtype}")
    if th_ref.ndim != 2 or th_ref.shape[1] != 2 or th_ref.shape[0] < 1:
        raise ValueError(f"reference arrays must be (T, 2) with T >= 1, got {th_ref.shape}")
    for x in (w_ref, a_ref):
        if x.shape != th_ref.shape:
            raise ValueError(f"reference arrays differ in shape: {th_ref.shape} vs {x.shape}")
    ticks = th_ref.shape[0]
    theta0 = th_ref[0] if theta0 is None else theta0
    omega0 = np.zeros(2, dtype) if omega0 is None else omega0
    model_actuators = jax.tree_util.tree_map(lambda x: _as_dtype(x, dtype),
                                             model_params.actuators)

    one_robot = FiveBarParams.paper()
    packer = _Packer(dtype)
    slots = {
        "plant": packer.tree(plant_params, one_robot, "plant_params"),
        "model": packer.tree(model_params, one_robot, "model_params"),
        "gains": packer.tree(_gains_per_robot_rank(gains, dtype),
                             ctl.Gains.paper_simulation(), "gains"),
        "resolution": packer.leaf(model_actuators.encoder_resolution, 1,
                                  "model_params.actuators.encoder_counts"),
        "theta0": packer.leaf(theta0, 1, "theta0"),
        "omega0": packer.leaf(omega0, 1, "omega0"),
    }
    batch = packer.batch
    n = 1 if batch is None else batch
    xla = implementation == "xla"
    n_pad = n if xla else -(-n // block) * block
    program = _Program(
        _Statics(slots, config, integrator, substeps, singularity_check,
                 block=n_pad if xla else block, ticks=ticks, dtype=dtype),
        implementation, n=n, n_pad=n_pad, n_shared=len(packer.shared),
        n_rows=len(packer.rows), num_warps=num_warps)
    ref6 = jnp.concatenate([th_ref, w_ref, a_ref], axis=1).astype(dtype)
    out = _summary_rows(program, packer.shared, packer.rows, ref6)
    row = dict(zip(_SUMMARY_ROWS, out))

    def pair(a, b):
        return jnp.stack([row[a], row[b]], axis=-1)

    summary = Summary(
        sse=pair("sse2", "sse5"), max_error=pair("max_error2", "max_error5"),
        sum_tau2=pair("sum_tau2_2", "sum_tau2_5"), max_tau=pair("max_tau2", "max_tau5"),
        saturated_ticks=pair("saturated2", "saturated5"), min_type1=row["min_type1"],
        min_type2=row["min_type2"], failed=row["failed"] > 0.5,
        ticks=jnp.full((n,), ticks, dtype))
    if batch is None:
        summary = jax.tree_util.tree_map(lambda x: x[0], summary)
    return summary
