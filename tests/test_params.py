"""Parameters: defaults from the paper, JSON round trip, validation with clear errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fivebar_jax as fb
from fivebar_jax.model.params import ParamsError
from fivebar_jax.io.params_json import params_to_dict


def test_paper_defaults():
    p = fb.FiveBarParams.paper()
    np.testing.assert_allclose(p.lengths, [0.2, 0.15, 0.3, 0.3, 0.15])
    np.testing.assert_allclose(p.mass, [0.079, 0.196, 0.194, 0.079])
    np.testing.assert_allclose(p.inertia, [186.95e-6, 1589.29e-6, 1517.91e-6, 186.95e-6])
    np.testing.assert_allclose(p.com_distance, [0.08043, 0.12492, 0.12284, 0.08043])
    np.testing.assert_allclose(p.gravity, [0.0, -9.8])
    a = p.actuators
    assert float(jnp.sum(a.armature + a.viscous + a.coulomb)) == 0.0
    np.testing.assert_allclose(a.encoder_counts, 132000.0)
    # 1.7 N m continuous at the joint = Kt * 66 * 50 % * 2 A (EPOS2 24/2)
    np.testing.assert_allclose(a.current_to_torque(jnp.full(2, 2.0)), 1.7094, rtol=1e-4)
    np.testing.assert_allclose(a.torque_to_current(a.current_to_torque(jnp.ones(2))), 1.0)


def test_virtual_robot_armature_dominates_link_inertia():
    p = fb.FiveBarParams.virtual_robot()
    link2_about_pivot = p.inertia[0] + p.mass[0] * p.com_distance[0] ** 2
    assert float(p.actuators.armature[0]) > 10 * float(link2_about_pivot)


def test_json_round_trip(tmp_path):
    p = fb.FiveBarParams.virtual_robot().replace(payload_mass=jnp.array(0.05),
                                                 working_mode=(1, -1))
    path = tmp_path / "params.json"
    fb.save_params(p, path, extra={"source": "test"})
    q = fb.load_params(path)
    assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(q)
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)):
        np.testing.assert_array_equal(a, b)
    assert q.working_mode == (1, -1)


def test_params_are_a_pytree_that_jit_and_grad_see():
    p = fb.FiveBarParams.paper()
    f = jax.jit(lambda p: jnp.sum(p.mass) * p.lengths[0])
    assert float(f(p)) == pytest.approx(0.548 * 0.2)
    g = jax.grad(lambda p: jnp.sum(p.mass * p.com_distance))(p)
    np.testing.assert_allclose(g.mass, p.com_distance)


def _write(tmp_path, d):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(d) if not isinstance(d, str) else d)
    return path


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(mass=[0.079, -0.196, 0.194, 0.079]), r"params\.mass: must be >= 0"),
    (lambda d: d.update(mass=[0.079, 0.0, 0.194, 0.079]), r"params\.mass: every link needs"),
    (lambda d: d.update(inertia=[1e-4, float("nan"), 1e-4, 1e-4]), r"params\.inertia: .*NaN"),
    (lambda d: d.update(lengths=[0.2, 0.15, 0.3]), r"params\.lengths: expected shape \(5,\)"),
    (lambda d: d["actuators"].update(efficiency=[0.5, 1.5]), r"params\.efficiency"),
    (lambda d: d["actuators"].update(viscous=[-0.1, 0.0]), r"params\.viscous: must be >= 0"),
    (lambda d: d.update(colour="red"), r"unknown key\(s\) \['colour'\]"),
    (lambda d: d.pop("gravity"), r"missing key\(s\) \['gravity'\]"),
    (lambda d: d.update(schema="other/9"), r"schema must be"),
    (lambda d: d.update(lengths=[5.0, 0.15, 0.3, 0.3, 0.15]), r"loop can never close"),
    (lambda d: d.update(mass="heavy"), r"params\.mass: expected a number or a list of numbers, "
                                     r"got \"heavy\""),
])
def test_bad_params_are_refused_with_the_reason(tmp_path, mutate, message):
    d = params_to_dict(fb.FiveBarParams.paper())
    mutate(d)
    with pytest.raises(ParamsError, match=message) as info:
        fb.load_params(_write(tmp_path, d))
    assert "\n" not in str(info.value)


def test_malformed_json_is_refused(tmp_path):
    with pytest.raises(ParamsError, match=r"malformed JSON: .* line 1"):
        fb.load_params(_write(tmp_path, '{"schema": "fivebar-params/1", '))
    with pytest.raises(ParamsError, match="no such file"):
        fb.load_params(tmp_path / "missing.json")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b'{"schema": "\xff\xfe\xfa"}')
    with pytest.raises(ParamsError, match="not UTF-8"):
        fb.load_params(binary)


def test_save_refuses_invalid_params_and_writes_nothing(tmp_path):
    bad = fb.FiveBarParams.paper().replace(mass=jnp.array([0.079, -1.0, 0.194, 0.079]))
    with pytest.raises(ParamsError):
        fb.save_params(bad, tmp_path / "out.json")
    assert list(tmp_path.iterdir()) == []
