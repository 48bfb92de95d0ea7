"""Batched Monte Carlo: sampling, the uncertain sensor/actuation path, failure detection, and
sharding (the same seed gives the same statistics on 1 and on the 4 forced host devices)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.control import ctc as ctl
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.control import trajectories as tr
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.sim.plants.analytic import AnalyticPlant
from fivebar_jax.sim.rollout import rollout

TUNED = ctl.Gains(kp=jnp.full(2, 2500.0), kv=jnp.full(2, 100.0), ki=jnp.full(2, 1e4))


@pytest.fixture(scope="module")
def robot():
    return FiveBarParams.virtual_robot()


@pytest.fixture(scope="module")
def reference(robot):
    return tr.circle(robot, tr.ticks(0.3), period=3.0, ramp=0.15).reference


def test_samples_stay_in_their_ranges_and_depend_on_the_key_only(robot):
    unc = mc.Uncertainty(mass=0.1, inertia=0.2, armature=0.3, viscous=0.5, coulomb=0.5,
                         payload_mass=(0.01, 0.05))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(400))
    s = jax.vmap(lambda k: mc.sample_plant_params(k, robot, unc))(keys)
    for field, r in (("mass", 0.1), ("inertia", 0.2)):
        ratio = np.asarray(getattr(s, field)) / np.asarray(getattr(robot, field))
        assert ratio.min() >= 1 - r and ratio.max() <= 1 + r
        assert ratio.min() < 1 - 0.8 * r and ratio.max() > 1 + 0.8 * r  # the range is used
    for field, r in (("armature", 0.3), ("viscous", 0.5), ("coulomb", 0.5)):
        ratio = np.asarray(getattr(s.actuators, field)) / np.asarray(
            getattr(robot.actuators, field))
        assert ratio.min() >= 1 - r and ratio.max() <= 1 + r
    assert 0.01 <= float(s.payload_mass.min()) and float(s.payload_mass.max()) <= 0.05
    again = mc.sample_plant_params(keys[17], robot, unc)
    np.testing.assert_array_equal(again.mass, s.mass[17])
    assert not np.allclose(s.mass[0], s.mass[1])
    none = mc.sample_plant_params(keys[0], robot, mc.Uncertainty.none())
    np.testing.assert_array_equal(none.mass, robot.mass)


def test_uncertain_plant_adds_noise_and_one_tick_of_delay(robot):
    inner = AnalyticPlant(robot, "euler")
    noise = jnp.array([[1e-4, -2e-4], [3e-4, 0.0], [0.0, 5e-4]])
    plant = mc.UncertainPlant(inner, extra_delay=jnp.array(True), noise=noise)
    th0, taus = jnp.array([0.3, 2.6]), [jnp.array([0.1, -0.2]), jnp.array([0.3, 0.05])]
    s = plant.init(th0, jnp.zeros(2))
    ref_state = inner.init(th0, jnp.zeros(2))
    applied = [jnp.zeros(2)] + taus[:-1]  # late by one tick
    for k, (tau, late) in enumerate(zip(taus, applied)):
        reading = plant.encoder_angle(s)
        np.testing.assert_allclose(reading, inner.observe(ref_state)[0] + noise[k], rtol=1e-14)
        np.testing.assert_allclose(plant.observe(s)[0], inner.observe(ref_state)[0],
                                   rtol=1e-14)  # the link itself is not noisy
        s = plant.step(s, tau, 1e-3)
        ref_state = inner.step(ref_state, late, 1e-3)
    np.testing.assert_allclose(s[0][0], ref_state[0], rtol=1e-14)
    prompt = mc.UncertainPlant(inner, extra_delay=jnp.array(False))
    s = prompt.step(prompt.init(th0, jnp.zeros(2)), taus[0], 1e-3)
    np.testing.assert_allclose(s[0][0], inner.step(inner.init(th0, jnp.zeros(2)), taus[0],
                                                   1e-3)[0], rtol=1e-14)


def test_metrics_use_the_true_angle_under_sensor_noise(robot, reference):
    """With encoder noise the reported error is of the true angle, from the same rollout."""
    setup = mc.MonteCarloSetup(nominal=robot, model=robot, gains=TUNED, reference=reference,
                               config=ctl.ControllerConfig(),
                               uncertainty=mc.Uncertainty(sensor_noise_counts=2.0),
                               integrator="euler")
    key = jax.random.PRNGKey(5)
    m = jax.jit(mc.rollout_metrics)(setup, key)
    plant = mc.sampled_plant(setup, key)
    trace, _ = jax.jit(lambda p: rollout(p, robot, TUNED, reference))(plant)
    np.testing.assert_allclose(trace.theta_encoder - trace.theta, plant.noise, atol=1e-15)
    err = np.asarray(reference[0] - trace.theta)
    assert float(m["rms_error"]) == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-10)
    assert float(m["max_error"]) == pytest.approx(np.abs(err).max(), rel=1e-10)
    noisy = np.asarray(reference[0] - trace.theta_encoder)
    assert abs(np.sqrt(np.mean(noisy**2)) - float(m["rms_error"])) > 1e-7


def test_same_seed_same_statistics_on_one_and_four_devices(robot, reference):
    assert len(jax.devices()) >= 4, "conftest forces 4 host devices"
    unc = mc.Uncertainty(delay_probability=0.5, payload_mass=(0.0, 0.1))
    kw = dict(seed=11, reference=reference, uncertainty=unc, integrator="euler",
              n_traces=0, show_progress=False)
    one = mc.run_montecarlo(robot, robot, TUNED, 10, chunk_size=4, devices=jax.devices()[:1],
                            **kw)
    four = mc.run_montecarlo(robot, robot, TUNED, 10, chunk_size=4, devices=jax.devices()[:4],
                             **kw)
    assert one["settings"]["devices"] == 1 and four["settings"]["devices"] == 4
    for name, a in one["samples"].items():
        b = four["samples"][name]
        assert a.shape == (10,)
        if a.dtype == bool:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
    assert one["statistics"]["rms_error"]["p95"] == pytest.approx(
        four["statistics"]["rms_error"]["p95"], rel=1e-12)
    # the rollouts differ from each other, and so do other seeds
    assert np.ptp(one["samples"]["rms_error"]) > 0
    other = mc.run_montecarlo(robot, robot, TUNED, 10, chunk_size=4,
                              devices=jax.devices()[:4], **{**kw, "seed": 12})
    assert not np.allclose(other["samples"]["rms_error"], one["samples"]["rms_error"])
    stats = one["statistics"]
    assert stats["n"] == 10 and stats["failure_rate"] == 0.0
    s = one["samples"]["rms_error"]
    assert stats["rms_error"]["p50"] == pytest.approx(np.percentile(s, 50))


@pytest.mark.slow
def test_fused_path_equals_the_rollout_path(robot, reference):
    """Without encoder noise or random delay a study runs through the fused kernel body: the
    same plants from the same keys and the same metrics as ``rollout_metrics``, here on 4
    devices against 1; a loop that diverges (unstable at 1 kHz, no saturation) fails alike."""
    unstable = ctl.Gains(kp=jnp.full(2, 100.0), kv=jnp.full(2, 2500.0), ki=jnp.full(2, 10.0))
    unc = mc.Uncertainty(payload_mass=(0.0, 0.1))
    for gains, config in ((TUNED, ctl.ControllerConfig()),
                          (unstable, ctl.ControllerConfig(saturate=False))):
        setup = mc.MonteCarloSetup(nominal=robot, model=robot, gains=gains,
                                   reference=tuple(reference), config=config, uncertainty=unc,
                                   integrator="rk4")
        assert mc.fused_applies(setup)
        fused = mc.map_rollouts(setup, 6, seed=3, chunk_size=4, devices=jax.devices()[:4])
        general = mc.map_rollouts(setup, 6, seed=3, chunk_size=4, devices=jax.devices()[:1],
                                  fn=mc.rollout_metrics)
        assert fused.keys() == general.keys()
        for name, want in general.items():
            got = fused[name]
            assert got.shape == want.shape == (6,), name
            if want.dtype == bool:
                np.testing.assert_array_equal(got, want, err_msg=name)
            elif np.all(np.isfinite(want)):
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15, err_msg=name)
        assert np.all(fused["failed"]) == (gains is unstable)
        if gains is TUNED:
            assert np.ptp(fused["rms_error"]) > 0  # six different plants
    noisy = setup.replace(uncertainty=mc.Uncertainty(sensor_noise_counts=1.0))
    assert not mc.fused_applies(noisy)


def test_fused_path_runs_drive_studies(robot, reference):
    """A study over the conservative drive ranges (latency, current loop, a compliant
    backlashed gear with the encoder on the motor, an encoder offset) runs through the fused
    kernel too: the same plants and metrics as ``rollout_metrics`` with ``setup_plant``'s
    plants, the encoder-side error and the chatter included."""
    unc = dataclasses.replace(mc.Uncertainty(payload_mass=(0.0, 0.05)).conservative_drive(1e-3),
                              encoder_offset=5e-4)
    setup = mc.MonteCarloSetup(nominal=robot, model=robot, gains=TUNED,
                               reference=tuple(reference), config=ctl.ControllerConfig(),
                               uncertainty=unc, integrator="euler", drive_substeps=2)
    assert mc.has_drive(setup) and mc.fused_applies(setup)
    fused = mc.map_rollouts(setup, 4, seed=5, chunk_size=4, devices=jax.devices()[:1])
    general = mc.map_rollouts(setup, 4, seed=5, chunk_size=4, devices=jax.devices()[:1],
                              fn=mc.rollout_metrics)
    assert fused.keys() == general.keys() and "rms_dtau" in fused
    for name, want in general.items():
        got = fused[name]
        if want.dtype == bool:
            np.testing.assert_array_equal(got, want, err_msg=name)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15, err_msg=name)
    assert np.ptp(fused["rms_dtau"]) > 0 and not np.allclose(fused["rms_error_encoder"],
                                                             fused["rms_error"])


def test_failures_are_detected_and_classified(robot, reference):
    """Gains that are stable in continuous time but not at 1 kHz: without saturation the loop
    diverges; with it, it chatters at the torque limit (all saturated) but stays near the path.
    """
    unstable = ctl.Gains(kp=jnp.full(2, 100.0), kv=jnp.full(2, 2500.0), ki=jnp.full(2, 10.0))
    kw = dict(reference=reference, integrator="euler", n_traces=0, show_progress=False,
              uncertainty=mc.Uncertainty.none(), devices=jax.devices()[:1])
    r = mc.run_montecarlo(robot, robot, unstable, 4, config=ctl.ControllerConfig(
        saturate=False), **kw)
    assert r["statistics"]["failure_rate"] == 1.0
    assert np.all(r["samples"]["diverged"] | r["samples"]["left_workspace"])
    assert r["statistics"]["rms_error"]["p50"] is None  # no successful rollout to summarise
    chatter = mc.run_montecarlo(robot, robot, unstable, 4, **kw)
    ok = mc.run_montecarlo(robot, robot, TUNED, 4, **kw)
    assert chatter["statistics"]["saturation_time"]["p50"] > 0.5 * 0.3
    assert ok["statistics"]["failure_rate"] == 0.0
    assert ok["statistics"]["saturation_time"]["p99"] == 0.0
    assert ok["statistics"]["near_singularity_rate"] == 0.0


def test_fivebar_montecarlo_cli(tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({**TUNED.to_dict(),
                                 "controller": ctl.ControllerConfig().to_dict()}))
    out = tmp_path / "mc"
    rc = cli.main(["montecarlo", "--params", "virtual", "--gains", str(gains), "--n", "8",
                   "--duration", "0.3", "--out", str(out), "--chunk", "4", "--traces", "4",
                   "--seed", "2", "--integrator", "euler"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["statistics"]["n"] == 8
    assert summary["timing"]["steps_per_s"] > 0
    assert summary["stability"]["sampled_data_stable"]
    assert (out / "histograms.png").stat().st_size > 0
    assert (out / "envelope.png").stat().st_size > 0
    # the virtual robot's params have no drive section: by default (--drive auto) the plants
    # cover the conservative drive ranges, as `fivebar tune`'s gains do; --drive given: none
    unc = summary["settings"]["uncertainty"]
    assert unc["stiffness"] == [2000.0, 10000.0] and unc["backlash"][1] > 0
    assert cli.main(["montecarlo", "--params", "virtual", "--gains", str(gains), "--n", "4",
                     "--duration", "0.1", "--out", str(tmp_path / "given"), "--traces", "0",
                     "--integrator", "euler", "--drive", "given"]) == 0
    given = json.loads((tmp_path / "given" / "summary.json").read_text())
    assert given["settings"]["uncertainty"]["stiffness"] is None
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"kp": [100, 100], "kv": [2500, 2500], "ki": [10, 10]}))
    assert cli.main(["montecarlo", "--params", "virtual", "--gains", str(bad), "--n", "2",
                     "--out", str(tmp_path / "mc2")]) == 2
    assert not (tmp_path / "mc2").exists()
