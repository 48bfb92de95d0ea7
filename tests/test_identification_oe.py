"""What MuJoCo's robot adds to the identification problem, and the output-error refinement.

Short closed-loop runs (2 x 3 s) from the analytic plant and from the MuJoCo C plant of the
same hidden robot. Checked against the simulators (not against this package's estimators):
the inverse model of the true parameters at the simulator's true states reproduces the torque
the plant received (``validation.exact_state_errors``), to O(dt^2) on the analytic plant and,
while both joints move, on MuJoCo's constrained dynamics; at rest MuJoCo's dry friction
sticks, which no velocity function predicts. The output error's simulation picks the friction
scale of each plant from its logs, and on the analytic logs it lowers the held-out closed-loop
torque error of the LMI estimate it starts from.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import generate as gen
from fivebar_jax.identification import logio, pipeline
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification import validation as val

RUNS, DURATION = 2, 3.0


def _logs(folder, plant):
    traces = []
    paths = gen.generate_logs(folder, plant=plant, n_runs=RUNS + 1, duration=DURATION, seed=3,
                              traces=traces)
    return paths, traces


@pytest.fixture(scope="module")
def analytic_logs(tmp_path_factory):
    return _logs(tmp_path_factory.mktemp("analytic"), gen.default_plant())


@pytest.fixture(scope="module")
def mujoco_logs(tmp_path_factory):
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

    return _logs(tmp_path_factory.mktemp("mujoco"),
                 MuJoCoCPlant.create(gen.hidden_robot(), nthread=1))


def _truth_pi():
    return np.asarray(reg.vector_from_params(gen.hidden_robot()))


@pytest.mark.slow
def test_exact_state_errors_against_the_plants(analytic_logs, mujoco_logs):
    prior, truth_pi = gen.cad_prior(), _truth_pi()
    off = truth_pi.copy()
    off[reg.index("ia2")] *= 1.1  # 10 % more armature on joint 2
    for paths, traces in (analytic_logs, mujoco_logs):
        worse = val.exact_state_errors(traces[0], prior, off, 1000.0)
        assert worse["moving"] > 1e-3, worse  # the measure sees it
    ana = val.exact_state_errors(analytic_logs[1][0], prior, truth_pi, 1000.0)
    assert ana["all"] < 1e-4 and ana["moving"] < 1e-5, ana
    mj = val.exact_state_errors(mujoco_logs[1][0], prior, truth_pi, 1000.0)
    # moving: MuJoCo's constrained RK4 dynamics are the analytic model's
    assert mj["moving"] < 1e-5, mj
    # at rest the frictionloss constraint holds the joint (stiction): torque not predicted
    assert mj["all"] > 100 * mj["moving"] and mj["all"] > 1e-3, mj


@pytest.mark.slow
def test_output_error_friction_scale_and_refinement(analytic_logs, mujoco_logs):
    prior, truth_pi = gen.cad_prior(), _truth_pi()
    mj = logio.read_logs(mujoco_logs[0][:RUNS], prior)
    chosen, substeps, scores = est.closed_loop_friction(mj, prior, truth_pi)
    assert float(chosen.actuators.coulomb_smoothing[0]) == min(
        s["coulomb_smoothing"] for s in scores), scores  # MuJoCo's friction sticks
    assert substeps == max(s["substeps"] for s in scores)
    paths = analytic_logs[0]
    params, report = pipeline.identify(paths[:RUNS], method="oe", holdout=paths[RUNS:],
                                       oe_iterations=2, ranges=False)
    oe = report["output_error"]
    # the analytic robot's own friction scale (the prior's) fits its logs best
    assert oe["coulomb_smoothing"] == pytest.approx(
        np.asarray(prior.actuators.coulomb_smoothing).tolist())
    assert oe["loss_history"][-1] < 0.99 * oe["loss_history"][0], oe["loss_history"]
    assert est.consistency_violations(reg.vector_from_params(params)) == []
    held = report["holdout_error"]
    assert held["oe"]["closed_loop"][0]["filtered"] < held["lmi"]["closed_loop"][0]["filtered"]
    pi = {m: np.array([report["standard_parameters"][m][n] for n in reg.PARAM_NAMES])
          for m in ("lmi", "oe")}
    exact = {m: val.exact_state_errors(analytic_logs[1][-1], prior, v, 1000.0)["moving"]
             for m, v in pi.items()}
    assert exact["oe"] < 1e-3 and exact["lmi"] < 1e-3, exact  # the 0.1 % target


def test_zero_phase_lowpass_is_the_preprocessing_filter():
    from fivebar_jax.identification import preprocess as pre

    rng = np.random.default_rng(0)
    t = np.arange(3000) / 1000.0
    x = np.stack([np.sin(2 * np.pi * 1.3 * t)[:, None] + 0.1 * rng.normal(size=(3000, 2))
                  for _ in range(2)])  # (2 runs, T, 2 joints)
    got = np.asarray(est.zero_phase_lowpass(jnp.asarray(x), 11.25, 1000.0))
    ref = np.stack([pre.lowpass(xi, 11.25, 1000.0) for xi in x])
    inner = slice(300, -300)  # the two handle the ends differently (padding)
    err = np.abs(got[:, inner] - ref[:, inner]).max()
    assert err < 2e-4 * np.abs(ref).max(), err
    assert np.abs(got - x).max() > 0.1  # it does filter
