"""The fused rollout against ``rollout(..., record=False)``: the kernel body runs as plain XLA
and through Pallas' interpreter here (no GPU), and its Triton lowering is built for CUDA
without one."""

import functools

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model import drive as drv
from fivebar_jax.sim.fused import (
    TRITON_PRIMITIVES,
    fused_summary_rollout,
    round_half_even,
)
from fivebar_jax.sim.fused.tick import extremum
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.plants.drive import make_plant
from fivebar_jax.sim.rollout import rollout

VIRTUAL = fb.FiveBarParams.virtual_robot()
FIELDS = ("sse", "max_error", "sum_tau2", "max_tau", "saturated_ticks", "min_type1",
          "min_type2", "failed", "ticks")


def reference(seconds, dtype=jnp.float64, ramp=0.5):
    traj = tr.circle(VIRTUAL, tr.ticks(seconds), period=4.0, ramp=ramp)
    return tuple(jnp.asarray(x, dtype) for x in traj.reference)


def perturbed_plants(rng, n):
    """n plants around the virtual robot (Monte Carlo style), stacked on a leading axis;
    non-zero centre-of-mass angles, payload and Stribeck friction so every term counts."""
    p, a = VIRTUAL, VIRTUAL.actuators

    def scale(x, rel):
        x = np.asarray(x)
        return jnp.asarray(x * (1 + rel * rng.uniform(-1, 1, (n,) + x.shape)))

    return p.replace(
        lengths=scale(p.lengths, 0.005), mass=scale(p.mass, 0.1),
        inertia=scale(p.inertia, 0.1), com_distance=scale(p.com_distance, 0.05),
        com_angle=jnp.asarray(rng.uniform(-0.05, 0.05, (n, 4))),
        payload_mass=jnp.asarray(rng.uniform(0.0, 0.05, n)),
        gravity=jnp.broadcast_to(p.gravity, (n, 2)),
        actuators=jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), a)
        .replace(armature=scale(a.armature, 0.1), viscous=scale(a.viscous, 0.3),
                 coulomb=scale(a.coulomb, 0.3),
                 stribeck_static=jnp.asarray(rng.uniform(0.0, 0.02, (n, 2)))))


def per_robot_gains(rng, n):
    return ctl.Gains(kp=jnp.asarray(rng.uniform(60, 140, (n, 2))),
                     kv=jnp.asarray(rng.uniform(200, 600, (n, 2))),
                     ki=jnp.asarray(rng.uniform(0, 20, (n, 2))))


def assert_gain_gradients_equal(got, want, rtol, moves=np.all):
    """Gains got == want to rtol, gain by gain, and want moves the loss: moves(|want| > 0)
    (np.all: every entry of every gain; np.any: some entry of each)."""
    for name in ("kp", "kv", "ki"):
        w = np.asarray(getattr(want, name))
        assert moves(np.abs(w) > 0), name
        np.testing.assert_allclose(np.asarray(getattr(got, name)), w, rtol=rtol, err_msg=name)


def batched_rollout(plant, model, gains, ref, config, theta0, omega0, integrator, substeps,
                    singularity_check, batch=None):
    """jit(vmap(rollout)) over ``batch`` robots, every leaf without a batch axis broadcast to
    one (the fused kernel gets the partly batched trees as they are); params are jit args."""
    def one(plant, model, gains, theta0, omega0):
        return rollout(AnalyticPlant(plant, integrator, substeps), model, gains, ref, config,
                       theta0, omega0, record=False, singularity_check=singularity_check)[1]
    args = (plant, model, gains, theta0, omega0)
    if batch is None:
        return jax.jit(one)(*args)
    one_robot = (VIRTUAL, VIRTUAL, ctl.Gains.paper_hardware(), jnp.zeros(2), jnp.zeros(2))

    def stacked(tree, ref_tree):
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        return jax.tree_util.tree_unflatten(treedef, [
            x if np.ndim(x) > np.ndim(r) else jnp.broadcast_to(x, (batch,) + np.shape(x))
            for x, r in zip(leaves, jax.tree_util.tree_leaves(ref_tree))])
    return jax.jit(jax.vmap(one))(*map(stacked, args, one_robot))


def fused(plant, model, gains, ref, config, theta0, omega0, integrator, substeps,
          singularity_check, block, implementation, traced=True):
    """The kernel body as XLA or through the interpreter. traced=True passes every input as a
    jit argument (shared values are loaded in the kernel); traced=False calls it on concrete
    values (shared values are compiled into the kernel as constants)."""
    def fn(plant, model, gains, theta0, omega0):
        return fused_summary_rollout(plant, model, gains, ref, config, theta0, omega0,
                                     integrator=integrator, substeps=substeps, block=block,
                                     singularity_check=singularity_check,
                                     implementation=implementation)
    return (jax.jit(fn) if traced else fn)(plant, model, gains, theta0, omega0)


IMPLEMENTATIONS = pytest.mark.parametrize("implementation", ["xla", "pallas-interpret"])


def assert_summaries_equal(got, want, rtol):
    for name in FIELDS:
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert g.shape == w.shape and g.dtype == w.dtype, name
        if w.dtype == bool:
            np.testing.assert_array_equal(g, w, err_msg=name)
        else:
            np.testing.assert_allclose(g, w, rtol=rtol, atol=0, err_msg=name)


def test_round_half_even_is_jnp_round():
    ties = np.arange(-6, 6) + 0.5
    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.float32):
        eps = np.finfo(dtype).eps
        x = np.concatenate([
            ties, np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf),
            [0.0, -0.0, 0.49999999999999994, -0.49999999999999994, 1e-30, -1e-30,
             2.0 / eps, 2.0 / eps + 1, -2.0 / eps - 1, 3.5 / eps, np.inf, -np.inf],
            rng.uniform(-2e5, 2e5, 20000), np.round(rng.uniform(-2e5, 2e5, 2000)) + 0.5,
        ]).astype(dtype)
        got = np.asarray(jax.jit(round_half_even)(jnp.asarray(x)))
        np.testing.assert_array_equal(got, np.asarray(jnp.round(jnp.asarray(x))))


def test_extremum_codes_give_the_derivative_of_max_and_min():
    """The reverse pass differentiates a running extremum from the branch code the forward
    stored, not from the extremum's value: for every branch (the new value wins, the old one
    does, a tie, a NaN) of jnp.maximum and jnp.minimum, as extremum k of six packed in one
    code, the blend's derivatives equal those of the op (and the forward value is the op's)."""
    acc = jnp.asarray([1.0, 3.0, 2.0, np.nan, 1.0, -0.0])
    v = jnp.asarray([2.0, 1.0, 2.0, 1.0, np.nan, 0.0])
    others = np.asarray([0, 1, 2, 3, 1, 2], float)  # codes of the other five extrema
    for k in (0, 3, 5):
        for op in (jnp.maximum, jnp.minimum):
            out, code = extremum(k, op, acc, v, None)
            np.testing.assert_array_equal(out, op(acc, v))
            packed = code + sum(4.0 ** i * others[(i + k) % 6] for i in range(6) if i != k)

            def blend(a, b, codes):
                return extremum(k, op, a, b, codes)[0]

            for argnum in (0, 1):
                got = jax.vmap(jax.grad(blend, argnum))(acc, v, packed)
                want = jax.vmap(jax.grad(op, argnum))(acc, v)
                np.testing.assert_array_equal(got, want, err_msg=f"{op.__name__} k={k}")


@IMPLEMENTATIONS
def test_per_robot_plants_and_gains_euler_quantized_float64(implementation):
    """Monte Carlo over plants, a gain sweep and initial errors at once; one robot starts
    0.55 rad off so that the divergence flag is exercised; 5 robots in blocks of 4 (padding)."""
    rng = np.random.default_rng(1)
    n = 5
    ref = reference(0.15)
    plants, gains = perturbed_plants(rng, n), per_robot_gains(rng, n)
    theta0 = ref[0][0] + jnp.asarray(rng.normal(size=(n, 2)) * 1e-3)
    theta0 = theta0.at[0, 0].add(0.55)
    omega0 = jnp.zeros(2)
    cfg = ctl.ControllerConfig()  # quantised encoder, raw differences, no delay
    args = (plants, VIRTUAL, gains, ref, cfg, theta0, omega0, "euler", 2, True)
    want = batched_rollout(*args, batch=n)
    got = fused(*args, block=4, implementation=implementation)
    assert_summaries_equal(got, want, rtol=1e-12)
    assert bool(want.failed[0]) and not np.any(np.asarray(want.failed[1:]))
    assert np.all(np.asarray(want.min_type2) < 1.0)  # the singularity measures were taken


@IMPLEMENTATIONS
def test_per_robot_models_rk4_filter_delay_saturation_float64(implementation):
    """Per-robot controller models (torque limits low enough to saturate), RK4, low-pass
    velocity, one tick of delay, no quantisation, per-robot initial rates."""
    rng = np.random.default_rng(2)
    n = 3
    ref = reference(0.12, ramp=0.0)  # full speed from rest: large early errors
    act = VIRTUAL.actuators
    models = VIRTUAL.replace(actuators=jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(x, (n,) + x.shape), act).replace(
        torque_limit=jnp.asarray(rng.uniform(0.3, 0.6, (n, 2))),
        armature=jnp.asarray(np.asarray(act.armature) * rng.uniform(0.8, 1.2, (n, 2)))))
    gains = ctl.Gains(kp=jnp.full(2, 400.0), kv=jnp.full(2, 40.0), ki=jnp.full(2, 400.0))
    omega0 = jnp.asarray(rng.normal(size=(n, 2)) * 0.1)
    cfg = ctl.ControllerConfig(quantize=False, velocity_cutoff_hz=50.0, delay_ticks=1,
                               integral_limit=1.0)
    args = (VIRTUAL, models, gains, ref, cfg, ref[0][0], omega0, "rk4", 1, False)
    want = batched_rollout(*args, batch=n)
    got = fused(*args, block=2, implementation=implementation)
    assert_summaries_equal(got, want, rtol=1e-12)
    assert np.all(np.max(np.asarray(want.saturated_ticks), axis=-1) > 0)  # every robot


@IMPLEMENTATIONS
def test_one_robot_quantized_filtered_delayed_float64(implementation):
    """No batch axis anywhere, concrete inputs (all compiled into the kernel as constants): the
    summary has the shapes of rollout's."""
    ref = reference(0.1)
    cfg = ctl.ControllerConfig(velocity_cutoff_hz=30.0, delay_ticks=1)
    args = (VIRTUAL, VIRTUAL, ctl.Gains.paper_hardware(), ref, cfg, ref[0][0] + 2e-3,
            jnp.zeros(2), "euler", 1, True)
    want = batched_rollout(*args)
    got = fused(*args, block=1, implementation=implementation, traced=False)
    assert got.sse.shape == (2,) and got.failed.shape == ()
    assert_summaries_equal(got, want, rtol=1e-12)


@IMPLEMENTATIONS
@pytest.mark.parametrize("quantize", [False, True])
def test_float32_matches_rollout(quantize, implementation):
    """float32, per-robot gains and initial errors, params compiled in as constants. Without
    quantisation the summaries agree to 1e-5. With it, a one-ulp difference (XLA contracts
    a*b+c into an FMA in one program and not in the other) can move an encoder reading by one
    count; the stable loop keeps the resulting difference small, not zero."""
    rng = np.random.default_rng(3)
    n = 6
    ref = reference(0.2, jnp.float32)
    p = VIRTUAL.astype(jnp.float32)
    gains = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), per_robot_gains(rng, n))
    theta0 = ref[0][0] + jnp.asarray(rng.normal(size=(n, 2)) * 1e-3, jnp.float32)
    args = (p, p, gains, ref, ctl.ControllerConfig(quantize=quantize), theta0,
            jnp.zeros(2, jnp.float32), "euler", 1, True)
    want = batched_rollout(*args, batch=n)
    got = fused(*args, block=4, implementation=implementation, traced=False)
    assert got.sse.dtype == jnp.float32
    if quantize:
        np.testing.assert_allclose(np.asarray(got.sse), np.asarray(want.sse), rtol=5e-2)
        np.testing.assert_array_equal(np.asarray(got.failed), np.asarray(want.failed))
    else:
        np.testing.assert_allclose(np.asarray(got.sse), np.asarray(want.sse), rtol=1e-5)
        assert_summaries_equal(got, want, rtol=1e-5)


def _subjaxprs(eqn):
    for v in eqn.params.values():
        for sub in v if isinstance(v, (tuple, list)) else (v,):
            if isinstance(sub, jex.core.ClosedJaxpr):
                yield sub.jaxpr
            elif isinstance(sub, jex.core.Jaxpr):
                yield sub


def _primitives(jaxpr, names):
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for sub in _subjaxprs(eqn):
            _primitives(sub, names)
    return names


def _pallas_calls(jaxpr):
    """Every pallas_call equation in jaxpr, also inside custom_vjp and jit calls."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            found.append(eqn)
        else:
            for sub in _subjaxprs(eqn):
                found += _pallas_calls(sub)
    return found


def _assert_lowers_to_triton(fn, args):
    """Every primitive of every kernel in fn has a Triton lowering rule (and is listed in
    TRITON_PRIMITIVES), and fn lowers to Triton IR for CUDA. Returns the number of kernels."""
    from jax._src.pallas.triton import lowering

    rules = {str(k) for k in lowering.triton_lowering_rules}
    calls = _pallas_calls(jax.make_jaxpr(fn)(*args).jaxpr)
    for call in calls:
        used = _primitives(call.params["jaxpr"], set())
        assert used <= set(TRITON_PRIMITIVES) <= rules, (used - set(TRITON_PRIMITIVES),
                                                         set(TRITON_PRIMITIVES) - rules)
    text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert "xla.gpu.triton" in text or "triton_kernel_call" in text
    return len(calls)


def _lowering_case(dtype):
    """(reference, params, gains, theta0, per-robot plants) of 300 robots for the lowering
    tests."""
    ref = reference(0.02, dtype)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), ctl.Gains.paper_hardware())
    plants = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype),
                                    perturbed_plants(np.random.default_rng(4), 300))
    return ref, VIRTUAL.astype(dtype), gains, ref[0][0] + jnp.zeros((300, 2), dtype), plants


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_kernel_lowers_to_triton_for_cuda(dtype):
    """Every primitive in the kernel has a Triton lowering rule, and the whole kernel lowers
    to Triton IR for CUDA (no GPU needed); both integrators, filter and delay on."""
    ref, p, gains, theta0, plants = _lowering_case(dtype)
    for integrator, substeps, cfg in (
            ("euler", 1, ctl.ControllerConfig()),
            ("rk4", 2, ctl.ControllerConfig(velocity_cutoff_hz=50.0, delay_ticks=1))):
        def constants(theta0, ref, plant, model):  # shared params compiled in as constants
            return fused_summary_rollout(p, p, gains, ref, cfg, theta0,
                                         integrator=integrator, substeps=substeps,
                                         implementation="pallas")

        def loaded(theta0, ref, plant, model):  # per-robot plants; shared model loaded
            return fused_summary_rollout(plant, model, gains, ref, cfg, theta0,
                                         integrator=integrator, substeps=substeps,
                                         implementation="pallas")

        for fn, args in ((constants, (theta0, ref, None, None)),
                         (loaded, (theta0, ref, plants, p))):
            assert _assert_lowers_to_triton(fn, args) == 1


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_gradient_kernels_lower_to_triton_for_cuda(dtype):
    """The reverse pass (saving forward kernel + backward kernel) lowers to Triton too, for
    shared gains, per-robot plants and a traced initial state; RK4, filter and delay on."""
    ref, p, gains, theta0, plants = _lowering_case(dtype)
    cfg = ctl.ControllerConfig(velocity_cutoff_hz=50.0, delay_ticks=1)

    def loss(g, theta0, plant):
        s = fused_summary_rollout(plant, p, g, ref, cfg, theta0, integrator="rk4",
                                  substeps=2, implementation="pallas")
        return jnp.sum(s.sse) + jnp.sum(s.max_tau)

    assert _assert_lowers_to_triton(jax.grad(loss, argnums=(0, 1, 2)),
                                    (gains, theta0, plants)) == 2


def test_bad_inputs_are_rejected():
    ref = reference(0.01)
    g = ctl.Gains.paper_hardware()
    with pytest.raises(ValueError, match="power of two"):
        fused_summary_rollout(VIRTUAL, VIRTUAL, g, ref, block=6)
    with pytest.raises(ValueError, match="implementation"):
        fused_summary_rollout(VIRTUAL, VIRTUAL, g, ref, implementation="triton")
    with pytest.raises(ValueError, match="batch axis"):
        fused_summary_rollout(VIRTUAL, VIRTUAL, per_robot_gains(np.random.default_rng(0), 3),
                              ref, theta0=jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="gains.kp"):
        fused_summary_rollout(VIRTUAL, VIRTUAL, g.replace(kp=jnp.ones(3)), ref)
    with pytest.raises(ValueError, match="theta0"):
        fused_summary_rollout(VIRTUAL, VIRTUAL, g, ref, theta0=jnp.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="integrator"):
        fused_summary_rollout(VIRTUAL, VIRTUAL, g, ref, integrator="midpoint")


@pytest.mark.slow
@pytest.mark.parametrize("implementation", ["xla", "pallas-interpret"])
def test_gradient_matches_rollout_gradient(implementation):
    """d (sum of sse + 1e-3 sum of squared torque) / d gains through the "xla" body equals the
    same gradient through ``rollout`` (float64, quantised encoder with its straight-through
    gradient, filter, Stribeck friction and the integral term)."""
    rng = np.random.default_rng(5)
    n = 3
    ref = reference(0.15)
    theta0 = ref[0][0] + jnp.asarray(rng.normal(size=(n, 2)) * 2e-3)
    cfg = ctl.ControllerConfig(velocity_cutoff_hz=80.0)
    plant = VIRTUAL.replace(actuators=VIRTUAL.actuators.replace(
        stribeck_static=jnp.asarray([0.01, 0.02])))

    def loss_fused(g):
        s = fused_summary_rollout(plant, VIRTUAL, g, ref, cfg, theta0, integrator="euler",
                                  implementation=implementation)
        return jnp.sum(s.sse) + 1e-3 * jnp.sum(s.sum_tau2)

    def loss_rollout(g):
        def one(th0):
            _, s = rollout(AnalyticPlant(plant, "euler", 1), VIRTUAL, g, ref, cfg, th0,
                           record=False)
            return jnp.sum(s.sse) + 1e-3 * jnp.sum(s.sum_tau2)
        return jnp.sum(jax.vmap(one)(theta0))

    g0 = ctl.Gains.paper_hardware()
    got = jax.jit(jax.grad(loss_fused))(g0)
    want = jax.jit(jax.grad(loss_rollout))(g0)
    assert_gain_gradients_equal(got, want, rtol=1e-9)


@pytest.mark.slow
@IMPLEMENTATIONS
def test_gradient_of_per_robot_inputs_and_maxima(implementation):
    """Reverse mode with respect to per-robot gains, a per-robot plant parameter, the initial
    angles and the shared model's friction, of a loss on the maxima (peak error, peak torque,
    the singularity measures) as well as the sums: equal to autodiff of ``rollout`` (float64,
    Euler x 2 substeps, one-tick delay, saturating torque limit, singularity check on; RK4's
    reverse pass takes XLA's CPU compiler minutes, its lowering is checked above)."""
    rng = np.random.default_rng(7)
    n = 3
    ref = reference(0.1 if implementation == "xla" else 0.03)  # the interpreter is slow
    cfg = ctl.ControllerConfig(delay_ticks=1)
    model = VIRTUAL.replace(actuators=VIRTUAL.actuators.replace(
        torque_limit=jnp.asarray([0.45, 0.45])))
    gains = per_robot_gains(rng, n)
    viscous = jnp.asarray(rng.uniform(0.5, 1.5, (n, 2))) * VIRTUAL.actuators.viscous
    theta0 = ref[0][0] + jnp.asarray(rng.normal(size=(n, 2)) * 2e-3)
    coulomb = model.actuators.coulomb

    def loss(s):
        return (jnp.sum(s.sse) + 10.0 * jnp.sum(s.max_error) + 1e-3 * jnp.sum(s.max_tau)
                + 1e-6 * jnp.sum(s.min_type1 + s.min_type2))

    def with_(viscous, coulomb):
        plant = VIRTUAL.replace(actuators=jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x, (n,) + x.shape), VIRTUAL.actuators)
            .replace(viscous=viscous))
        return plant, model.replace(actuators=model.actuators.replace(coulomb=coulomb))

    def loss_fused(gains, viscous, theta0, coulomb):
        plant, m = with_(viscous, coulomb)
        return loss(fused_summary_rollout(plant, m, gains, ref, cfg, theta0,
                                          integrator="euler", substeps=2,
                                          implementation=implementation))

    def loss_rollout(gains, viscous, theta0, coulomb):
        plant, m = with_(viscous, coulomb)
        return loss(batched_rollout(plant, m, gains, ref, cfg, theta0, jnp.zeros(2), "euler",
                                    2, True, batch=n))

    args = (gains, viscous, theta0, coulomb)
    saturated = batched_rollout(*with_(viscous, coulomb), gains, ref, cfg, theta0,
                                jnp.zeros(2), "euler", 2, True, batch=n).saturated_ticks
    saturated = np.asarray(saturated)
    assert np.any(saturated > 0) and np.all(saturated < len(ref[0]))  # active at times
    got = jax.jit(jax.grad(loss_fused, argnums=(0, 1, 2, 3)))(*args)
    want = jax.grad(loss_rollout, argnums=(0, 1, 2, 3))(*args)
    for g, w, name in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want),
                          ("kp", "kv", "ki", "viscous", "theta0", "coulomb")):
        assert np.any(np.abs(np.asarray(w)) > 0), name
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-8, atol=1e-12,
                                   err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("quantize", [True, False])
def test_gradient_without_saturation_with_delay_matches_rollout(quantize):
    """Without saturation the reverse pass stores no wind-up direction, with the one-tick delay
    it stores the applied torque, without quantisation only the plant's sin and cos (the
    model's are the same): d (sse + peak torque) / d gains still equals autodiff of
    ``rollout`` (float64)."""
    n = 2
    ref = reference(0.08)
    cfg = ctl.ControllerConfig(saturate=False, delay_ticks=1, quantize=quantize)
    theta0 = ref[0][0] + jnp.asarray([[1e-3, -2e-3], [-1e-3, 1e-3]])
    g0 = ctl.Gains.paper_hardware()

    def loss(s):
        return jnp.sum(s.sse) + 1e-3 * jnp.sum(s.max_tau)

    got = jax.jit(jax.grad(lambda g: loss(fused_summary_rollout(
        VIRTUAL, VIRTUAL, g, ref, cfg, theta0, implementation="xla"))))(g0)
    want = jax.grad(lambda g: loss(batched_rollout(
        VIRTUAL, VIRTUAL, g, ref, cfg, theta0, jnp.zeros(2), "euler", 1, True, batch=n)))(g0)
    assert_gain_gradients_equal(got, want, rtol=1e-8)


@pytest.mark.slow
def test_gradient_of_a_loss_on_one_row_only():
    """The reverse pass differentiates only the summary rows the loss uses (the others' zero
    cotangents are symbolic): a loss on the peak torque alone still equals autodiff of
    ``rollout``, and one on the (underivable) saturation counts gives zeros."""
    n = 2
    ref = reference(0.06)
    cfg = ctl.ControllerConfig()
    theta0 = ref[0][0] + jnp.asarray([[1e-3, -2e-3], [-1e-3, 1e-3]])
    g0 = ctl.Gains.paper_hardware()

    def fused(g, model=VIRTUAL):
        return fused_summary_rollout(VIRTUAL, model, g, ref, cfg, theta0, implementation="xla")

    def batched(g):
        return batched_rollout(VIRTUAL, VIRTUAL, g, ref, cfg, theta0, jnp.zeros(2), "euler", 1,
                               True, batch=n)

    got = jax.jit(jax.grad(lambda g: jnp.sum(fused(g).max_tau)))(g0)
    want = jax.grad(lambda g: jnp.sum(batched(g).max_tau))(g0)
    assert_gain_gradients_equal(got, want, rtol=1e-8, moves=np.any)
    tight = VIRTUAL.replace(actuators=VIRTUAL.actuators.replace(
        torque_limit=jnp.asarray([0.45, 0.45])))
    assert np.all(np.asarray(fused(g0, tight).saturated_ticks) > 0)
    counts = jax.jit(jax.grad(lambda g: jnp.sum(fused(g, tight).saturated_ticks)))(g0)
    for leaf in jax.tree_util.tree_leaves(counts):
        np.testing.assert_array_equal(np.asarray(leaf), 0.0)


def test_gradient_with_respect_to_the_reference_is_refused():
    ref = reference(0.02)

    def loss(th_ref):
        s = fused_summary_rollout(VIRTUAL, VIRTUAL, ctl.Gains.paper_hardware(),
                                  (th_ref, ref[1], ref[2]), implementation="xla")
        return jnp.sum(s.sse)

    with pytest.raises(ValueError, match="reference trajectory"):
        jax.grad(loss)(ref[0])


# ---------------------------------------------------------------------------------------------
# Plants with a drive (latency, current loop, compliant backlashed transmission): the kernel
# against ``rollout`` with ``make_plant``'s plant of the same params (``sim.plants.drive``,
# itself checked against MuJoCo in test_drive.py).

DRIVE_FIELDS = FIELDS + ("sse_encoder", "sum_dtau2", "max_dtau")


def drive_plants(structure, n, rng):
    """n plants around the virtual robot with per-robot drive values of ``structure``:
    "lag" (rigid, latency and current loop), "motor" (compliant, encoder on the motor, all
    effects), "link" (compliant, encoder on the link, no latency or current loop)."""
    p = perturbed_plants(rng, n)
    u = functools.partial(rng.uniform, size=(n, 2))
    latency = jnp.asarray(rng.uniform(1e-4, 6e-4, n))
    lag = jnp.asarray(u(1e-4, 3e-4))
    if structure == "lag":
        z = jnp.zeros((n, 2))
        d = drv.DriveParams(latency=latency, current_time_constant=lag, stiffness=z, damping=z,
                            backlash=z)
    else:
        link = structure == "link"
        d = drv.DriveParams(
            latency=jnp.zeros(n) if link else latency,
            current_time_constant=jnp.zeros((n, 2)) if link else lag,
            stiffness=jnp.asarray(u(2000.0, 6000.0)), damping=jnp.asarray(u(0.3, 1.0)),
            backlash=jnp.asarray(u(0.0, 0.004)), transmission="compliant",
            encoder="link" if link else "motor")
    return p.replace(drive=d)


def drive_rollout(plants, gains, ref, config, theta0, integrator, drive_substeps):
    """jit(vmap(rollout)) of make_plant's plant of each robot."""
    def one(plant, th0):
        return rollout(make_plant(plant, integrator, 1, drive_substeps, latency=True), VIRTUAL,
                       gains, ref, config, th0, record=False)[1]
    return jax.jit(jax.vmap(one))(plants, theta0)


@pytest.mark.parametrize("structure", ["lag", "motor", "link"])
def test_drive_plants_match_rollout_float64(structure):
    """Per-robot drive values (rows of the kernel), Euler with two drive substeps, quantised
    encoder: every summary field of the kernel equals rollout's, the encoder-side error and
    the chatter included; the ideal drive keeps the rigid kernel (no drive rows)."""
    rng = np.random.default_rng(11)
    n = 3
    plants = drive_plants(structure, n, rng)
    ref = reference(0.1)
    theta0 = ref[0][0] + jnp.asarray(rng.normal(size=(n, 2)) * 1e-3)
    gains = ctl.Gains(kp=jnp.array([3e3, 2e3]), kv=jnp.array([110.0, 90.0]),
                      ki=jnp.array([3e4, 2e4]))
    cfg = ctl.ControllerConfig()
    effects = structure != "link"  # traced params: say which effects the plants have
    got = jax.jit(lambda pl, th0: fused_summary_rollout(
        pl, VIRTUAL, gains, ref, cfg, th0, integrator="euler", drive_substeps=2,
        latency=effects, current_loop=effects))(plants, theta0)
    want = drive_rollout(plants, gains, ref, cfg, theta0, "euler", 2)
    for name in DRIVE_FIELDS:
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert g.shape == w.shape, name
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-300, err_msg=name)
    assert np.all(np.asarray(want.sum_dtau2) > 0)
    if structure == "motor":  # the encoder reads the rotor: its error is not the link's
        assert not np.allclose(np.asarray(want.sse_encoder), np.asarray(want.sse), rtol=1e-3)
    ideal = fused_summary_rollout(VIRTUAL, VIRTUAL, gains, ref, cfg)
    assert ideal.sum_dtau2 is None and ideal.sse_encoder is None
    if structure == "lag":  # traced drive values without the flags count as absent
        rigid = jax.jit(lambda pl: fused_summary_rollout(pl, VIRTUAL, gains, ref, cfg))(plants)
        assert rigid.sum_dtau2 is None


@pytest.mark.slow
def test_drive_plant_through_the_pallas_interpreter():
    """The drive kernel's body through Pallas' interpreter (the GPU program's semantics), RK4,
    one robot, against rollout."""
    rng = np.random.default_rng(12)
    plant = jax.tree_util.tree_map(lambda x: x[0], drive_plants("motor", 1, rng))
    ref = reference(0.03)
    gains = ctl.Gains(kp=jnp.array([3e3, 2e3]), kv=jnp.array([110.0, 90.0]),
                      ki=jnp.array([3e4, 2e4]))
    cfg = ctl.ControllerConfig()
    got = fused_summary_rollout(plant, VIRTUAL, gains, ref, cfg, integrator="rk4",
                                drive_substeps=1, implementation="pallas-interpret", block=1)
    want = rollout(make_plant(plant, "rk4", 1, 1), VIRTUAL, gains, ref, cfg, record=False)[1]
    for name in DRIVE_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(got, name)),
                                   np.asarray(getattr(want, name)), rtol=1e-9, err_msg=name)


@pytest.mark.slow
def test_drive_gradient_matches_rollout_gradient():
    """d (sse + sse at the encoder + 1e-2 chatter) / d (gains, stiffness, latency) through the
    kernel's reverse pass equals jax.grad through rollout (compliant, motor encoder, all
    effects; smooth dead band as the tuner differentiates it)."""
    rng = np.random.default_rng(13)
    n = 2
    plants = drive_plants("motor", n, rng)
    ref = reference(0.05)
    cfg = ctl.ControllerConfig()
    theta0 = ref[0][0] + jnp.zeros((n, 2))

    def loss(s):
        return jnp.sum(s.sse) + jnp.sum(s.sse_encoder) + 1e-2 * jnp.sum(s.sum_dtau2)

    def loss_fused(g, stiffness, latency):
        pl = plants.replace(drive=plants.drive.replace(stiffness=stiffness, latency=latency))
        return loss(fused_summary_rollout(pl, VIRTUAL, g, ref, cfg, theta0, integrator="euler",
                                          drive_substeps=2, backlash_smoothing=1e-4,
                                          latency=True, current_loop=True))

    def loss_rollout(g, stiffness, latency):
        pl = plants.replace(drive=plants.drive.replace(stiffness=stiffness, latency=latency))

        def one(p, th0):
            return rollout(make_plant(p, "euler", 1, 2, backlash_smoothing=1e-4, latency=True),
                           VIRTUAL, g, ref, cfg, th0, record=False)[1]
        return loss(jax.vmap(one)(pl, theta0))

    g0 = ctl.Gains(kp=jnp.array([3e3, 2e3]), kv=jnp.array([110.0, 90.0]),
                   ki=jnp.array([3e4, 2e4]))
    args = (g0, plants.drive.stiffness, plants.drive.latency)
    got = jax.jit(jax.grad(loss_fused, argnums=(0, 1, 2)))(*args)
    want = jax.jit(jax.grad(loss_rollout, argnums=(0, 1, 2)))(*args)
    assert_gain_gradients_equal(got[0], want[0], rtol=1e-8)
    for k in (1, 2):
        assert np.all(np.abs(np.asarray(want[k])) > 0)
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32])
def test_drive_kernels_lower_to_triton_for_cuda(dtype):
    """The drive kernel (compliant, encoder on the motor, latency, current loop and encoder
    offset per robot) and its reverse pass use only primitives with Triton lowering rules and
    lower for CUDA."""
    ref = reference(0.02, dtype)
    plants = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype),
                                    drive_plants("motor", 300, np.random.default_rng(14)))
    offset = jnp.full((300, 2), 1e-3, dtype)
    p = VIRTUAL.astype(dtype)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), ctl.Gains.paper_hardware())
    theta0 = ref[0][0] + jnp.zeros((300, 2), dtype)

    def forward(theta0, plant):
        return fused_summary_rollout(plant, p, gains, ref, None, theta0, integrator="euler",
                                     drive_substeps=2, implementation="pallas", latency=True,
                                     current_loop=True, encoder_offset=offset)

    def loss(g, plant):
        s = fused_summary_rollout(plant, p, g, ref, None, theta0, integrator="euler",
                                  drive_substeps=2, implementation="pallas", latency=True,
                                  current_loop=True, encoder_offset=offset)
        return jnp.sum(s.sse_encoder) + jnp.sum(s.sum_dtau2) + jnp.sum(s.max_dtau)

    assert _assert_lowers_to_triton(forward, (theta0, plants)) == 1
    assert _assert_lowers_to_triton(jax.grad(loss, argnums=(0, 1)), (gains, plants)) == 2


@pytest.mark.parametrize("structure", ["rigid", "motor"])
def test_encoder_offset_matches_rollout_float64(structure):
    """Per-robot encoder offsets (a homing error added to the reading before its rounding):
    every summary field (and, on the rigid plant, the gradient with respect to the gains)
    equals ``rollout``'s through ``montecarlo.UncertainPlant`` with the same offsets, on the
    rigid plant and on the compliant one whose encoder reads the rotor (the encoder-side error
    includes the offset)."""
    from fivebar_jax.studies.montecarlo import UncertainPlant

    rng = np.random.default_rng(13)
    n = 3
    plants = (perturbed_plants(rng, n) if structure == "rigid"
              else drive_plants("motor", n, rng))
    offset = jnp.asarray(rng.uniform(-2e-3, 2e-3, (n, 2)))
    ref = reference(0.1)
    theta0 = ref[0][0] + jnp.asarray(rng.normal(size=(n, 2)) * 1e-3)
    gains = ctl.Gains(kp=jnp.array([3e3, 2e3]), kv=jnp.array([110.0, 90.0]),
                      ki=jnp.array([3e4, 2e4]))
    cfg = ctl.ControllerConfig()
    drive = structure != "rigid"

    def loss(s):
        return jnp.sum(s.sse) + 1e-3 * jnp.sum(s.sum_tau2)

    def fused_summary(g):
        return fused_summary_rollout(plants, VIRTUAL, g, ref, cfg, theta0, integrator="euler",
                                     drive_substeps=2, latency=drive, current_loop=drive,
                                     encoder_offset=offset)

    def rollout_summary(g):
        def one(plant, th0, off):
            inner = (make_plant(plant, "euler", 1, 2, latency=True) if drive
                     else AnalyticPlant(plant, "euler", 1))
            return rollout(UncertainPlant(inner, False, offset=off), VIRTUAL, g, ref, cfg,
                           th0, record=False)[1]
        leaves, treedef = jax.tree_util.tree_flatten(plants)  # every leaf with the batch axis
        batched = jax.tree_util.tree_unflatten(treedef, [
            x if np.ndim(x) > np.ndim(r) else jnp.broadcast_to(x, (n,) + np.shape(x))
            for x, r in zip(leaves, jax.tree_util.tree_leaves(VIRTUAL))])
        return jax.vmap(one)(batched, theta0, offset)

    got, want = jax.jit(fused_summary)(gains), jax.jit(rollout_summary)(gains)
    for name in (DRIVE_FIELDS if drive else FIELDS):
        np.testing.assert_allclose(np.asarray(getattr(got, name)),
                                   np.asarray(getattr(want, name)), rtol=1e-9, atol=1e-300,
                                   err_msg=name)
    plain = fused_summary_rollout(plants, VIRTUAL, gains, ref, cfg, theta0, integrator="euler",
                                  drive_substeps=2, latency=drive, current_loop=drive)
    assert not np.allclose(np.asarray(plain.sse), np.asarray(got.sse), rtol=1e-3)
    if drive:  # the reverse pass of the offset reading is the same code with a drive
        return
    assert_gain_gradients_equal(jax.jit(jax.grad(lambda g: loss(fused_summary(g))))(gains),
                                jax.jit(jax.grad(lambda g: loss(rollout_summary(g))))(gains),
                                rtol=1e-8)
