"""Loop margins with the drive in the loop, against independent derivations: the rigid loop's
closed-form ZOH plant, the stability module's eigenvalue bisection, the delay margin as the
latency that destabilises the loop, and the traced margins the tuner penalises."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import fivebar_jax as fb  # noqa: E402
from fivebar_jax.control import margins as mg  # noqa: E402
from fivebar_jax.control import stability as st  # noqa: E402
from fivebar_jax.control.ctc import ControllerConfig, Gains  # noqa: E402
from fivebar_jax.studies import montecarlo as mc  # noqa: E402
from fivebar_jax.studies import tuning as tu  # noqa: E402

GAINS = [Gains.paper_hardware(),
         Gains(kp=np.full(2, 46662.0), kv=np.full(2, 270.0), ki=np.full(2, 1e6)),
         Gains(kp=np.full(2, 3e3), kv=np.full(2, 110.0), ki=np.full(2, 3e4))]
RIGID = mg.JointDrive(j_motor=0.012, j_link=0.006, m_hat=0.018)


def test_rigid_plant_response_is_the_zoh_double_integrator():
    cfg = ControllerConfig()
    w = mg.frequency_grid(cfg, 64)
    z = np.exp(1j * w * cfg.dt)
    closed_form = cfg.dt**2 * (z + 1) / (2 * (z - 1) ** 2)  # unit inertia ratio
    np.testing.assert_allclose(mg.plant_response(RIGID, cfg, w), closed_form, rtol=1e-9)
    delayed = cfg.replace(delay_ticks=1)
    np.testing.assert_allclose(mg.plant_response(RIGID, delayed, w), closed_form / z, rtol=1e-9)


@pytest.mark.parametrize("k", range(3))
def test_rigid_margins_agree_with_the_eigenvalue_bisection(k):
    cfg = ControllerConfig()
    g = GAINS[k]
    m = mg.margins(g, [RIGID, RIGID], cfg)
    _, kappa_hi = st.gain_margin(float(g.kp[0]), float(g.kv[0]), float(g.ki[0]), cfg)
    np.testing.assert_allclose(m["gain_margin"][0], kappa_hi, rtol=2e-3)
    np.testing.assert_allclose(m["spectral_radius"][0], st.spectral_radius(g, cfg)[0],
                               rtol=1e-9)


def test_a_latency_of_the_delay_margin_puts_the_loop_on_the_edge():
    cfg = ControllerConfig()
    g = Gains(kp=np.full(2, 1e5), kv=np.full(2, 1000.0), ki=np.full(2, 1e6))
    dm = mg.margins(g, [RIGID, RIGID], cfg)["delay_margin_s"][0]
    assert 0 < dm < cfg.dt  # within what the latency can express

    def radius(latency):
        jd = mg.JointDrive(RIGID.j_motor, RIGID.j_link, RIGID.m_hat, latency=latency)
        return float(np.max(np.abs(np.linalg.eigvals(mg.joint_loop(1e5, 1e3, 1e6, jd, cfg)))))

    assert radius(0.9 * dm) < 1.0 < radius(1.1 * dm)


def test_a_very_stiff_transmission_has_the_rigid_margins():
    cfg = ControllerConfig()
    g = GAINS[2]
    stiff = mg.JointDrive(RIGID.j_motor, RIGID.j_link, RIGID.m_hat, stiffness=1e9, damping=1.0)
    rigid, compliant = (mg.margins(g, [d, d], cfg) for d in (RIGID, stiff))
    np.testing.assert_allclose(compliant["phase_margin_deg"], rigid["phase_margin_deg"],
                               rtol=1e-3)
    soft = mg.JointDrive(RIGID.j_motor, RIGID.j_link, RIGID.m_hat, stiffness=2000.0,
                         damping=0.2, latency=4e-4, current_time_constant=2e-4)
    assert mg.margins(g, [soft, soft], cfg)["gain_margin"][0] < rigid["gain_margin"][0]


def test_traced_margins_equal_the_host_margins():
    p = fb.FiveBarParams.virtual_robot()
    cfg = ControllerConfig()
    unc = mc.Uncertainty().conservative_drive(cfg.dt)
    train = tu.paper_circles(p, periods=(4.0,), duration=0.2)
    drives = tu.linearised_drives(p, p, train, unc, 4, seed=1)
    problem = tu.make_problem(p, p, train, cfg, margin_drives=drives)
    for g in GAINS[2:] + [Gains(kp=np.full(2, 5e3), kv=np.full(2, 120.0), ki=np.full(2, 5e4))]:
        gm, pm = tu.loop_margins(Gains(**{k: jnp.asarray(getattr(g, k)) for k in
                                          ("kp", "kv", "ki")}), problem)
        for i, pair in enumerate(drives):
            host = mg.margins(g, list(pair), cfg)
            np.testing.assert_allclose(np.asarray(gm)[i], host["gain_margin"], rtol=1e-9)
            np.testing.assert_allclose(np.degrees(np.asarray(pm)[i]), host["phase_margin_deg"],
                                       rtol=1e-9)
    assert math.isfinite(float(jnp.min(gm)))
