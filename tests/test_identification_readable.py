"""Readable identification and the drive latency.

The end-to-end check runs on logs from the MuJoCo C plant (MuJoCo's own dynamics, its
constraint-based dry friction, not the analytic model the estimator assumes), of a robot
whose CAD masses are 12-18 % off and whose drives apply each command 0.3 ms late: the
standard parameters the logs determine are within 10 % of the truth, the others are flagged
and their reported ranges hold the truth, the latency is found. The distance-to-prior
problem is checked against a closed form (Frobenius) and against its optimality along the
null space evaluated independently (entropic); the identifiability flags against the
inverse dynamics itself; the jackknife against direct refits.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax import FiveBarParams, inverse_dynamics
from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import pipeline
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification import standard as std

LATENCY = 3e-4  # s
MASS_ERROR = np.array([0.88, 1.15, 0.85, 1.18])  # CAD mass / true mass, links 2, 3, 4, 5


def _robot():
    """The true robot: virtual robot with a reflected rotor inertia of 0.012 kg m^2 and a
    30 g payload; the CAD prior: the same geometry with every link's mass (and, the shape
    being the CAD's, its first moment and inertia) off by MASS_ERROR, the datasheet armature
    and no friction."""
    truth = FiveBarParams.virtual_robot()
    truth = truth.replace(actuators=truth.actuators.replace(armature=jnp.full(2, 0.012)),
                          payload_mass=jnp.array(0.03))
    prior = truth.replace(mass=truth.mass * MASS_ERROR, inertia=truth.inertia * MASS_ERROR,
                          payload_mass=jnp.array(0.0),
                          actuators=truth.actuators.replace(
                              armature=jnp.full(2, 33.5e-7 * 66.0**2),
                              viscous=jnp.zeros(2), coulomb=jnp.zeros(2)))
    return truth, prior


@pytest.fixture(scope="module")
def mujoco_logs(tmp_path_factory):
    from fivebar_jax.sim.plants.drive import LatencyPlant
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

    truth, prior = _robot()
    plant = LatencyPlant.fixed(MuJoCoCPlant.create(truth, nthread=1), LATENCY)
    paths = gen.generate_logs(tmp_path_factory.mktemp("mj"), plant=plant, n_runs=3,
                              duration=5.0, seed=4, model=prior,
                              excitation={"base_frequency": 1.0, "amplitude": 0.2})
    return paths, truth, prior


@pytest.fixture(scope="module")
def identified(mujoco_logs):
    paths, truth, prior = mujoco_logs
    return pipeline.identify(paths, prior=prior)


def test_readable_parameters_on_mujoco_logs(mujoco_logs, identified):
    _, truth, prior = mujoco_logs
    params, report = identified
    ident = report["identifiability"]
    truth_pi = np.asarray(reg.vector_from_params(truth))
    prior_pi = np.asarray(reg.vector_from_params(prior))
    got = np.asarray(reg.vector_from_params(params))
    scale = est.parameter_scale(prior_pi, prior)
    rows = ident["standard"]
    assert {"fv2", "fv5", "fc2", "fc5"} <= set(ident["determined"])
    for i, name in enumerate(reg.PARAM_NAMES):
        row = rows[name]
        assert row["value"] == pytest.approx(got[i], rel=1e-9, abs=1e-15)
        if row["determined"]:
            _check_determined(name, got[i], truth_pi[i], row["ci95"], row["flags"], scale[i])
        else:
            assert any("not identifiable" in f for f in row["flags"]), name
            lo, hi = row["feasible_range"]
            slack = 0.05 * scale[i]
            assert lo - slack <= truth_pi[i] <= hi + slack, (name, lo, truth_pi[i], hi)
        if abs(prior_pi[i] - truth_pi[i]) > 0.10 * abs(truth_pi[i]):
            # the CAD is off here: either the logs fix it (checked above) or it is flagged
            assert row["determined"] or row["flags"], name
    # every mass was off by more than 10 %; none is determined by the logs alone
    assert all(f"m{k}" in ident["not_determined"] for k in reg.LINKS)
    # what the logs determine: the base parameters, within 10 % where they matter
    base = reg.base_parameters(prior)
    true_base = base.matrix @ truth_pi
    scale_b = np.abs(base.matrix) @ scale
    for i, row in enumerate(ident["base"]):
        _check_determined(row["name"], row["value"], true_base[i], row["ci95"], row["flags"],
                          scale_b[i])
    # the readable params predict what the LMI fit predicts (same base parameters)
    lmi_base = base.matrix @ np.asarray(list(report["standard_parameters"]["lmi"].values()))
    np.testing.assert_allclose(base.matrix @ got, lmi_base, rtol=1e-6,
                               atol=1e-9 * np.abs(lmi_base).max())
    assert "not determined" in " ".join(ident["summary"]).lower()


def _check_determined(name, value, truth, ci95, flags, scale):
    """What the logs determine: within 10 % of the truth, unless the report flags it as
    poorly determined or the truth is near zero (below a tenth of the parameter's scale,
    where 10 % means nothing): then the truth lies in the reported 95 % interval."""
    lo, hi = ci95
    assert lo < value < hi, name
    if "poorly determined" in flags or abs(truth) < 0.1 * scale:
        assert lo <= truth <= hi, (name, lo, truth, hi)
    else:
        assert abs(value - truth) <= 0.10 * abs(truth), (name, value, truth)


def test_latency_on_mujoco_logs(identified):
    _, report = identified
    drive = report["drive"]
    assert drive["identified"], drive["reason"]
    assert drive["latency_s"] == pytest.approx(LATENCY, abs=0.1e-3)
    lo, hi = drive["ci95_s"]
    assert lo < LATENCY < hi
    missing = {d["quantity"] for d in drive["not_identified"]}
    assert missing == {"transmission_stiffness", "transmission_damping", "backlash",
                       "current_loop_time_constant"}


def test_latency_without_reference_is_not_used(mujoco_logs, tmp_path):
    """Logs without the reference columns: the estimate is reported, not used."""
    import csv

    paths, _, prior = mujoco_logs
    stripped = []
    for k, p in enumerate(paths):
        with open(p) as f:
            lines = [x for x in f if not x.startswith("#")]
        rdr = list(csv.reader(lines))
        keep = [i for i, n in enumerate(rdr[0]) if not n.endswith("_ref")]
        out = tmp_path / f"r{k}.csv"
        with open(out, "w", newline="") as f:
            csv.writer(f).writerows([[r[i] for i in keep] for r in rdr])
        stripped.append(str(out))
    _, report = pipeline.identify(stripped, prior=prior, ranges=False)
    assert report["drive"]["latency_s"] is None
    assert "reference" in report["drive"]["reason"]


@pytest.fixture(scope="module")
def setting():
    truth, prior = _robot()
    base = reg.base_parameters(prior)
    return truth, prior, base


def test_closest_frobenius_equals_closed_form(setting):
    """Away from the inequality constraints the Frobenius-nearest vector is the weighted
    least-norm projection onto {B pi = b}."""
    truth, prior, base = setting
    truth_pi = np.asarray(reg.vector_from_params(truth))
    prior_pi = np.asarray(reg.vector_from_params(prior))
    b = base.matrix @ truth_pi
    scale = est.parameter_scale(prior_pi, prior)
    bs = base.matrix * scale
    x0 = prior_pi / scale
    x = x0 + bs.T @ np.linalg.solve(bs @ bs.T, b - bs @ x0)
    closed = x * scale
    assert est.consistency_violations(closed) == []  # inactive constraints: the case tested
    pi, info = std.closest_standard(base, b, prior_pi, prior, "frobenius")
    np.testing.assert_allclose(pi, closed, rtol=1e-6, atol=1e-9 * np.abs(closed).max())
    assert info["base_mismatch_rel"] < 1e-8


def _entropic(pi, prior_pi, scale):
    """The entropic distance written out with NumPy (log-det divergence of each link's
    pseudo-inertia; Itakura-Saito for drive terms with a prior > 0, squares otherwise)."""
    total = 0.0
    for k in reg.LINKS:
        j, j0 = (std._pseudo(v[reg.link_slice(k)]) for v in (pi, prior_pi))
        m = np.linalg.solve(j0, j)
        total += np.trace(m) - np.log(np.linalg.det(m)) - 3.0
    for j in reg.JOINTS:
        for q in ("ia", "fv", "fc"):
            i = reg.index(f"{q}{j}")
            if prior_pi[i] > 0:
                r = pi[i] / prior_pi[i]
                total += r - np.log(r) - 1.0
            else:
                total += ((pi[i] - prior_pi[i]) / scale[i]) ** 2
    return total


def test_closest_entropic_is_optimal_along_the_null_space(setting):
    truth, prior, base = setting
    truth_pi = np.asarray(reg.vector_from_params(truth))
    prior_pi = np.asarray(reg.vector_from_params(prior))
    b = base.matrix @ truth_pi
    pi, _ = std.closest_standard(base, b, prior_pi, prior, "entropic")
    np.testing.assert_allclose(base.matrix @ pi, b, rtol=1e-8, atol=1e-12)
    scale = est.parameter_scale(prior_pi, prior)
    d0 = _entropic(pi, prior_pi, scale)
    assert d0 < _entropic(truth_pi, prior_pi, scale)  # the truth has the same b
    rng = np.random.default_rng(0)
    null = base.null_space
    for _ in range(20):
        v = null @ rng.normal(size=null.shape[1])
        v *= 1e-3 / np.max(np.abs(v / scale))
        for s in (1.0, -1.0):
            moved = pi + s * v
            np.testing.assert_allclose(base.matrix @ moved, b, rtol=1e-9, atol=1e-14)
            if est.consistency_violations(moved):
                continue
            assert _entropic(moved, prior_pi, scale) >= d0 - 1e-9
    # a prior that already has these base values is returned unchanged
    same, _ = std.closest_standard(base, base.matrix @ prior_pi, prior_pi, prior)
    np.testing.assert_allclose(same, prior_pi, rtol=1e-5, atol=1e-7 * np.abs(prior_pi).max())


def test_determined_flags_against_the_dynamics(setting):
    """A parameter flagged as not determined can be moved along a null direction without
    changing the inverse dynamics; a determined one is a combination of base parameters."""
    truth, prior, base = setting
    det = std.determined(base)
    pi = np.asarray(reg.vector_from_params(truth))
    th, w, a = reg.random_motion(prior, 50, seed=11)
    tau0 = np.asarray(inverse_dynamics(truth, th, w, a))
    amap = std.standard_map(base)
    for i, name in enumerate(reg.PARAM_NAMES):
        if det[i]:
            np.testing.assert_allclose(amap[i] @ base.matrix, np.eye(reg.N_PARAMS)[i],
                                       atol=1e-9)
            continue
        k = int(np.argmax(np.abs(base.null_space[i])))
        v = base.null_space[:, k] / base.null_space[i, k]
        step = 0.05 * est.parameter_scale(pi, prior)[i]
        moved = reg.params_from_vector(jnp.asarray(pi + step * v), prior)
        tau1 = np.asarray(inverse_dynamics(moved, th, w, a))
        np.testing.assert_allclose(tau1, tau0, atol=1e-10 * np.abs(tau0).max(), err_msg=name)


def test_jackknife_equals_direct_refits(mujoco_logs):
    from fivebar_jax.identification import logio
    from fivebar_jax.identification import preprocess as pre

    paths, _, prior = mujoco_logs
    samples = [pre.preprocess(log) for log in logio.read_logs(paths, prior)]
    base = reg.base_parameters(prior)
    problem = est.build_problem(samples, prior)
    wls = est.weighted_ls(problem, base)
    fits, se, labels = std.jackknife(problem, base, wls.weights)
    rows = est.equations(samples, prior)  # the rows themselves, refitted directly
    w = wls.weights[rows.joint]
    a = base.columns(rows.Y) * w[:, None]
    b = rows.y * w
    assert len(np.unique(rows.run)) >= 3  # one group per log
    np.testing.assert_array_equal(labels, np.unique(rows.run))
    for fit, g in zip(fits, labels):
        keep = rows.run != g
        direct = np.linalg.lstsq(a[keep], b[keep], rcond=None)[0]
        np.testing.assert_allclose(fit, direct, rtol=1e-7, atol=1e-10)
    assert np.all(se > 0)


def test_feasible_ranges_are_those_the_base_values_leave():
    """The ranges of the parameters the logs do not fix are over the consistent vectors with
    the logs' base values, not physics alone: they hold the truth and most are bounded on
    both sides (physics alone bounds none of them above)."""
    prior, truth = gen.cad_prior(), gen.hidden_robot()
    base = reg.base_parameters(prior)
    truth_pi = np.asarray(reg.vector_from_params(truth))
    prior_pi = np.asarray(reg.vector_from_params(prior))
    free = [n for n, d in zip(reg.PARAM_NAMES, std.determined(base)) if not d]
    ranges = std.feasible_ranges(base, base.matrix @ truth_pi, prior_pi, prior, free)
    scale = est.parameter_scale(prior_pi, prior)
    for name in free:
        lo, hi = ranges[name]
        i = reg.index(name)
        assert lo - 1e-6 * scale[i] <= truth_pi[i] <= hi + 1e-6 * scale[i], (name, lo, hi)
    bounded = [n for n in free if np.isfinite(ranges[n][0]) and np.isfinite(ranges[n][1])]
    assert len(bounded) >= len(free) - 4, ranges  # here all but m2 and m5 (no upper bound)
