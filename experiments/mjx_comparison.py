"""The paper's circle in closed loop on the analytic plant, on MJX and on MuJoCo C.

Run conditions:
  * trajectory: ``trajectories.circle(p, ticks(10.0), period=8.0)``: the paper's circle
    (d = 100 mm, centre (77.5, 350) mm), period 8 s, 1 s speed ramp, 10 s;
  * controller: CTC, Kp = 20 I, Kv = 10 I, Ki = 0 (the paper's simulation gains), 1 kHz, ZOH,
    encoder quantisation on (``ControllerConfig()``); controller model = plant params;
  * analytic plant: RK4, 10 substeps per tick (0.1 ms);
  * MJX and MuJoCo C plants: ``SimSettings()`` (RK4, 0.1 ms, loop solref (0.2 ms, 1),
    solimp (0.9999, 0.9999, 0.001, 0.5, 2), Newton, 20 iterations) unless a sweep case says;
  * robots: the virtual robot without Coulomb friction (armature + viscous: the main case),
    the paper's robot (no friction, no armature), and the virtual robot with its Coulomb
    friction (MuJoCo's dry frictionloss vs the analytic plant's tanh-smoothed Coulomb: a
    model difference, reported, not hidden).

Also measured: MuJoCo's instantaneous constrained forward dynamics against the analytic one
at 10,000 random states (C and MJX: MJX leaves out the constraint's Jdot qvel term), the loop
residual |tip3 - tip4| along the MJX run, and (``--gradients``) closed-loop gradients through
MJX against central finite differences.

Writes OUT/*.png and OUT/mjx_comparison.json (default OUT: experiments/results/mjx_comparison).

    python experiments/mjx_comparison.py [--out DIR] [--quick] [--gradients]
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fivebar_jax as fb  # noqa: E402
from fivebar_jax.control import ctc as ctl  # noqa: E402
from fivebar_jax.model import dynamics as dyn  # noqa: E402
from fivebar_jax.model import kinematics as kin  # noqa: E402
from fivebar_jax.control import trajectories as tr  # noqa: E402
from fivebar_jax.sim.plants import mjcf, projected  # noqa: E402
from fivebar_jax.sim.plants.analytic import AnalyticPlant  # noqa: E402
from fivebar_jax.sim.plants.mjx import MJXPlant  # noqa: E402
from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant, rollout_mujoco_c  # noqa: E402
from fivebar_jax.plots.figure import plt, save_figure  # noqa: E402
from fivebar_jax.progress import progress  # noqa: E402
from fivebar_jax.io.summary_json import write_summary  # noqa: E402
from fivebar_jax.sim.rollout import rollout  # noqa: E402

GAINS = ctl.Gains.paper_simulation()
CONFIG = ctl.ControllerConfig()


def robots():
    v = fb.FiveBarParams.virtual_robot()
    return {
        "virtual_no_coulomb": v.replace(actuators=v.actuators.replace(coulomb=jnp.zeros(2))),
        "paper": fb.FiveBarParams.paper(),
        "virtual_with_coulomb": v,
    }


# MJX settings sweep on the main robot: what the faithful settings buy
SWEEP = {
    "default (RK4, 0.1 ms, solref 0.2 ms, solimp 0.9999)": mjcf.SimSettings(),
    "RK4, 1 ms steps (solref 2 ms)": mjcf.SimSettings(timestep=1e-3),
    "Euler, 0.1 ms": mjcf.SimSettings(integrator="Euler"),
    "RK4, 0.1 ms, 1 solver iteration": mjcf.SimSettings(iterations=1),
    "RK4, 0.1 ms, MuJoCo's default solref (0.02, 1), solimp (0.9, 0.95, 0.001)":
        mjcf.SimSettings(solref=(0.02, 1.0), solimp=(0.9, 0.95, 0.001, 0.5, 2.0)),
}


@jax.jit
def _closed_loop(plant, params, reference):
    return rollout(plant, params, GAINS, reference, CONFIG)


def run_case(p, traj, settings=None, with_c=True):
    """(analytic trace, MJX trace, MuJoCo C trace or None, wall times)."""
    times = {}
    t0 = time.perf_counter()
    an, _ = jax.block_until_ready(_closed_loop(AnalyticPlant(p, "rk4", 10), p, traj.reference))
    times["analytic_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mx, _ = jax.block_until_ready(_closed_loop(MJXPlant.create(p, settings), p, traj.reference))
    times["mjx_s_incl_compile"] = time.perf_counter() - t0
    c = None
    if with_c:
        t0 = time.perf_counter()
        c, _ = jax.block_until_ready(rollout_mujoco_c(MuJoCoCPlant.create(p, settings), p,
                                                      GAINS, traj.reference, CONFIG))
        times["mujoco_c_s_incl_compile"] = time.perf_counter() - t0
    return an, mx, c, times


def max_abs(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)).max(axis=0)


def loop_residual_along(p, tau, theta0, settings=None):
    """Replay the applied torques (T, 2) open loop through MJX and return the loop residual
    |tip3 - tip4| [m] at every tick (what the soft constraint lets the loop open)."""
    from mujoco import mjx

    plant = MJXPlant.create(p, settings)

    def tick(d, u):
        d = plant.step(d, u, CONFIG.dt)
        d = mjx.kinematics(plant.model, d)
        return d, jnp.linalg.norm(d.site_xpos[0] - d.site_xpos[1])

    d0 = plant.init(theta0, jnp.zeros(2))
    return np.asarray(jax.jit(lambda d, u: jax.lax.scan(tick, d, u)[1])(d0, tau))


def forward_dynamics_check(p, n):
    """Relative errors of MuJoCo C's and MJX's constrained forward dynamics vs ours."""
    from mujoco import mjx

    th, w = kin.sample_states(p, n, seed=5)
    tau = np.random.default_rng(6).uniform(-1.0, 1.0, th.shape)
    qpos, qvel = mjcf.assembled_qpos_qvel(p, th, w)
    a_an = np.asarray(dyn.forward_dynamics(p, jnp.asarray(th), jnp.asarray(w),
                                           jnp.asarray(tau)))

    M, Cw, g = (np.asarray(x) for x in dyn.dynamics_terms(p, jnp.asarray(th), jnp.asarray(w)))
    fr = np.asarray(fb.friction_torque(p.actuators, jnp.asarray(w)))

    def stats(a):
        """alpha: |a - a_ours| / |a_ours|; residual: |M a + Cw + g + f - tau| of our equation
        of motion with a, over its largest term (the measure of tests/test_mujoco_plant.py)."""
        r = np.linalg.norm(a - a_an, axis=1) / np.linalg.norm(a_an, axis=1)
        m_a = np.einsum("nij,nj->ni", M, a)
        scale = np.max(np.abs(np.stack([tau, Cw, g, fr, m_a])), axis=(0, 2))
        res = np.linalg.norm(m_a + Cw + g + fr - tau, axis=1) / scale
        return {"alpha_median": float(np.median(r)), "alpha_p99": float(np.percentile(r, 99)),
                "alpha_max": float(r.max()), "residual_max": float(res.max()),
                "residual_p99": float(np.percentile(res, 99))}

    t0 = time.perf_counter()
    a_c = projected.constrained_forward_dynamics(mjcf.mj_model(p), qpos, qvel, tau)
    t_c = time.perf_counter() - t0
    plant = MJXPlant.create(p)

    def one(args):
        qp, qv, u = args
        d = plant.data0.replace(qpos=qp, qvel=qv, ctrl=u)
        return mjcf.actuated_from_qpos(mjx.forward(plant.model, d).qacc)

    # lax.map, not vmap: a 10,000-wide batch of MJX's Cholesky factorisations deadlocked
    # jaxlib 0.10.2's CPU LAPACK kernels on a 2-thread pool once (ParallelBatchMap)
    mjx_accel = jax.jit(lambda qp, qv, u: jax.lax.map(one, (qp, qv, u)))

    a_x = np.asarray(mjx_accel(qpos, qvel, jnp.asarray(tau)))
    a_x0 = np.asarray(mjx_accel(qpos, 0 * qvel, jnp.asarray(tau)))
    a_an0 = np.asarray(dyn.forward_dynamics(p, jnp.asarray(th), 0 * jnp.asarray(w),
                                            jnp.asarray(tau)))
    r0 = np.linalg.norm(a_x0 - a_an0, axis=1) / np.linalg.norm(a_an0, axis=1)
    return {"states": int(len(th)), "omega_std_rad_s": 2.0, "mujoco_c_seconds": t_c,
            "mujoco_c_relative_error": stats(a_c),
            "mjx_relative_error": stats(a_x),
            "mjx_alpha_relative_error_at_rest": {"median": float(np.median(r0)),
                                                 "max": float(r0.max())}}


def gradient_check(horizon=0.2):
    """d(tracking loss)/d(kp, kv) through the closed loop on MJX: forward mode (default
    plant) and reverse mode (iterations=1 plant) against central finite differences."""
    out = {}
    for coulomb in (False, True):
        p = robots()["virtual_with_coulomb" if coulomb else "virtual_no_coulomb"]
        traj = tr.circle(p, tr.ticks(horizon), period=8.0, ramp=0.0)
        cfg = ctl.ControllerConfig(quantize=False)  # the encoder's rounding has no derivative
        th0 = traj.theta[0] + jnp.array([0.01, -0.01])
        x0 = jnp.array([20.0, 25.0, 10.0, 12.0])
        for mode, plant in (("forward (jvp), iterations=20",
                             MJXPlant.create(p, timestep=1e-3)),
                            ("reverse (vjp), iterations=1",
                             MJXPlant.create(p, gradients="reverse", iterations=1,
                                             timestep=1e-3))):
            def loss(x, plant=plant):
                g = ctl.Gains(kp=x[:2], kv=x[2:], ki=jnp.zeros(2))
                trace, _ = rollout(plant, p, g, traj.reference, cfg, theta0=th0)
                return 1e6 * jnp.mean((trace.theta - traj.theta) ** 2)

            t0 = time.perf_counter()
            if mode.startswith("forward"):
                f = jax.jit(lambda x, v: jax.jvp(loss, (x,), (v,)))
                grad = np.array([float(f(x0, e)[1]) for e in jnp.eye(4)])
            else:
                f = jax.jit(jax.value_and_grad(loss))
                grad = np.asarray(f(x0)[1])
            h = 1e-3
            fd = np.array([(float(f(x0 + h * e, e)[0] if mode.startswith("forward")
                                  else f(x0 + h * e)[0])
                            - float(f(x0 - h * e, e)[0] if mode.startswith("forward")
                                    else f(x0 - h * e)[0])) / (2 * h) for e in jnp.eye(4)])
            out[f"{mode}, coulomb={coulomb}"] = {
                "gradient": grad.tolist(), "central_fd": fd.tolist(),
                "relative_error": float(np.abs(grad - fd).max() / np.abs(fd).max()),
                "seconds_incl_compile": time.perf_counter() - t0}
    return out


def plot_differences(path, t, diffs, title):
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for j, ax in enumerate(axes):
        for label, d in diffs.items():
            ax.semilogy(t, np.maximum(np.abs(d[:, j]), 1e-16), lw=0.8, label=label)
        ax.set(ylabel=f"|dtheta{(2, 5)[j]}| [rad]")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_title(title)
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_errors(path, t, traces, reference, title):
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for j, ax in enumerate(axes):
        for label, trace in traces.items():
            ax.plot(t, np.asarray(reference[:, j] - trace.theta[:, j]), lw=0.8, label=label)
        ax.set(ylabel=f"e{(2, 5)[j]} [rad]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("t [s]")
    return save_figure(fig, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/results/mjx_comparison")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated time [s]")
    ap.add_argument("--quick", action="store_true",
                    help="main case only, no settings sweep (a few minutes less)")
    ap.add_argument("--gradients", action="store_true",
                    help="also measure closed-loop gradients (long compiles)")
    args = ap.parse_args(argv)
    if args.duration <= 0:
        raise SystemExit("mjx_comparison: error: --duration must be > 0")

    summary = {"conditions": {
        "trajectory": f"circle d=100 mm centre (77.5, 350) mm, period 8 s, ramp 1 s, "
                      f"{args.duration} s",
        "controller": "CTC Kp=20 I, Kv=10 I, Ki=0, 1 kHz ZOH, encoder quantisation on, "
                      "model = plant params",
        "analytic_plant": "RK4, 10 substeps per tick",
        "mujoco_settings_default": mjcf.SimSettings().to_dict()}}
    cases = robots()
    if args.quick:
        cases = {"virtual_no_coulomb": cases["virtual_no_coulomb"]}
    results = {}
    t_axis = None
    main_traces = None
    for name, p in progress(cases.items(), desc="closed-loop cases", total=len(cases)):
        traj = tr.circle(p, tr.ticks(args.duration), period=8.0)
        tr.check_trajectory(p, traj)
        an, mx, c, times = run_case(p, traj)
        t_axis = np.asarray(traj.t)
        d_mx = np.asarray(mx.theta) - np.asarray(an.theta)
        d_c = np.asarray(c.theta) - np.asarray(an.theta)
        results[name] = {
            "max_abs_dtheta_mjx_vs_analytic_rad": max_abs(mx.theta, an.theta).tolist(),
            "max_abs_dtheta_mujoco_c_vs_analytic_rad": max_abs(c.theta, an.theta).tolist(),
            "max_abs_dtheta_mjx_vs_mujoco_c_rad": max_abs(mx.theta, c.theta).tolist(),
            "max_abs_domega_mjx_vs_analytic_rad_s": max_abs(mx.omega, an.omega).tolist(),
            "max_tracking_error_analytic_rad": np.abs(
                np.asarray(traj.theta - an.theta)).max(0).tolist(),
            "max_tracking_error_mjx_rad": np.abs(
                np.asarray(traj.theta - mx.theta)).max(0).tolist(),
            "max_abs_tau_analytic_Nm": np.abs(np.asarray(an.tau_applied)).max(0).tolist(),
            **times}
        plot_differences(f"{args.out}/dtheta_{name}.png", t_axis,
                         {"MJX - analytic": d_mx, "MuJoCo C - analytic": d_c},
                         f"Joint-angle difference of the plants, {name}")
        plot_errors(f"{args.out}/tracking_error_{name}.png", t_axis,
                    {"analytic": an, "MJX": mx, "MuJoCo C": c}, np.asarray(traj.theta),
                    f"Tracking error on the three plants, {name}")
        if name == "virtual_no_coulomb":
            main_traces = (p, traj, an, mx)
    summary["closed_loop"] = results

    p, traj, an, mx = main_traces
    resid = loop_residual_along(p, mx.tau_applied, traj.theta[0])
    summary["mjx_loop_residual_m"] = {"max": float(resid.max()), "mean": float(resid.mean())}

    if not args.quick:
        sweep, diffs = {}, {}
        for label, settings in progress(SWEEP.items(), desc="MJX settings sweep",
                                        total=len(SWEEP)):
            _, mxs, _, times = run_case(p, traj, settings, with_c=False)
            diffs[label] = np.asarray(mxs.theta) - np.asarray(an.theta)
            gap = loop_residual_along(p, mxs.tau_applied, traj.theta[0], settings)
            sweep[label] = {"settings": settings.to_dict(),
                            "max_abs_dtheta_vs_analytic_rad":
                                np.abs(diffs[label]).max(0).tolist(),
                            "max_loop_residual_m": float(gap.max()), **times}
        summary["mjx_settings_sweep"] = sweep
        plot_differences(f"{args.out}/dtheta_settings_sweep.png", t_axis, diffs,
                         "MJX - analytic under different MuJoCo settings (virtual, no Coulomb)")

    summary["forward_dynamics_10000_states"] = {
        name: forward_dynamics_check(robots()[name], 10_000)
        for name in ("paper", "virtual_no_coulomb")}
    if args.gradients:
        summary["closed_loop_gradients"] = gradient_check()
    write_summary(f"{args.out}/mjx_comparison.json", summary)

    print(f"{'case':24s} {'MJX-analytic [rad]':>24s} {'C-analytic [rad]':>24s}")
    for name, r in results.items():
        print(f"{name:24s} {max(r['max_abs_dtheta_mjx_vs_analytic_rad']):24.3e} "
              f"{max(r['max_abs_dtheta_mujoco_c_vs_analytic_rad']):24.3e}")
    for label, r in summary.get("mjx_settings_sweep", {}).items():
        print(f"  sweep: {label}: {max(r['max_abs_dtheta_vs_analytic_rad']):.3e} rad, "
              f"loop residual {r['max_loop_residual_m']:.1e} m")
    print(f"MJX loop residual along the main run: max {resid.max():.2e} m")
    print(f"wrote {args.out}/mjx_comparison.json and PNG plots")
    return summary


if __name__ == "__main__":
    main()
