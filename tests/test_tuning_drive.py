"""Tuning for real drives: margins kept on every sampled drive, no saturated tick, bounds
reported, the conservative drive ranges by default when the drive was not measured."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import fivebar_jax as fb  # noqa: E402
from fivebar_jax.control import ctc  # noqa: E402
from fivebar_jax.control import margins as mg  # noqa: E402
from fivebar_jax.control import stability as st  # noqa: E402
from fivebar_jax.model.drive import DriveParams  # noqa: E402
from fivebar_jax.studies import montecarlo as mc  # noqa: E402
from fivebar_jax.studies import tuning as tu  # noqa: E402


def test_drive_ranges_are_conservative_when_the_drive_was_not_measured():
    p = fb.FiveBarParams.virtual_robot()
    cfg = ctc.ControllerConfig()
    auto = tu.drive_ranges(p, None, "auto", cfg)
    assert auto.latency == (0.0, 0.5 * cfg.dt) and auto.stiffness[0] > 0
    measured = p.replace(drive=DriveParams(latency=np.asarray(2e-4)))
    assert not tu.drive_ranges(measured, None, "auto", cfg).samples_drive
    assert tu.drive_ranges(measured, None, "conservative", cfg).samples_drive
    with pytest.raises(ValueError, match="drive mode"):
        tu.drive_ranges(p, None, "optimistic", cfg)


def test_sampled_drives_span_the_ranges_and_are_compliant():
    p = fb.FiveBarParams.virtual_robot()
    unc = mc.Uncertainty.none().conservative_drive(1e-3)
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    s = mc.sample_plant_batch(keys, p, unc)
    assert s.drive.transmission == "compliant"
    k = np.asarray(s.drive.stiffness)
    assert k.min() >= 2000 and k.max() <= 10000 and k.max() / k.min() > 3
    lat = np.asarray(s.drive.latency)
    assert lat.min() >= 0 and lat.max() <= 5e-4 and np.ptp(lat) > 2e-4


def test_active_bounds_names_the_gains_on_the_box():
    b = st.GainBounds()
    g = ctc.Gains(kp=np.array([b.kp[1], 3e3]), kv=np.array([100.0, 100.0]),
                  ki=np.array([1e4, b.ki[1] * (1 - 1e-6)]))
    assert tu.active_bounds(g, b) == ["kp[0] upper", "ki[1] upper"]


def test_slowed_initial_gains_keep_the_margins():
    p = fb.FiveBarParams.virtual_robot()
    cfg = ctc.ControllerConfig()
    unc = mc.Uncertainty().conservative_drive(cfg.dt)
    train = tu.paper_circles(p, periods=(4.0,), duration=0.2)
    drives = tu.linearised_drives(p, p, train, unc, 8)
    check = tu.MarginCheck(tuple(tuple(d) for d in drives), cfg)
    hardware = ctc.Gains.paper_hardware()
    assert not check.ok(hardware)  # kv = 500 on a soft, late drive
    init = tu.slowed_to_margins(hardware, check)
    assert check.ok(init)
    report = check.report(init)
    assert min(report["gain_margin"]) >= 2 and min(report["phase_margin_deg"]) >= 40


def test_margin_check_ok_agrees_with_its_report():
    """``MarginCheck.ok`` stops at the first plant that misses a margin; its verdict is the
    report's on triple-pole gains from far inside to far outside the margins."""
    p = fb.FiveBarParams.virtual_robot()
    cfg = ctc.ControllerConfig()
    unc = mc.Uncertainty().conservative_drive(cfg.dt)
    drives = tu.linearised_drives(p, p, tu.paper_circles(p, periods=(4.0,), duration=0.2),
                                  unc, 8)
    check = tu.MarginCheck(tuple(tuple(d) for d in drives), cfg)
    verdicts = []
    for w in np.geomspace(1.0, 3000.0, 25):
        g = ctc.Gains(kp=np.full(2, 3 * w * w), kv=np.full(2, 3 * w), ki=np.full(2, w**3))
        verdicts.append(check.ok(g))
        assert verdicts[-1] == check.report(g)["ok"], w
    assert verdicts[0] and not verdicts[-1]  # both verdicts occur


@pytest.mark.slow
def test_tuned_gains_keep_margins_and_do_not_saturate_on_a_compliant_robot():
    p = fb.FiveBarParams.virtual_robot()
    cfg = ctc.ControllerConfig()
    robot = p.replace(drive=DriveParams(latency=np.asarray(3e-4),
                                        current_time_constant=np.full(2, 1e-4),
                                        stiffness=np.full(2, 4000.0), damping=np.full(2, 0.5),
                                        backlash=np.full(2, 1e-3), transmission="compliant"))
    train = tu.paper_circles(p, periods=(4.0,), duration=1.0)
    unc = tu.drive_ranges(p, mc.Uncertainty.none(), "conservative", cfg)
    drives = tu.linearised_drives(robot, p, train, unc, 6)
    gains, report = tu.tune_gains(robot, p, train, config=cfg, steps=3, margin_drives=drives,
                                  show_progress=False)
    assert report["constraints_met"]
    assert report["margins"]["ok"]
    m = mg.margins(gains, mg.joint_drives(robot, p, np.asarray(train[0][0, 0])), cfg)
    assert min(m["gain_margin"]) >= 2.0 and min(m["phase_margin_deg"]) >= 40.0
    assert all(h["saturated"] is False for h in report["history"]
               if h["evaluation"] == report["best_evaluation"])
    assert report["loss"] < report["initial_loss"]
