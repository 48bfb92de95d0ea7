"""``tune_gains``: the gradient tuners on the stable parametrisation.

Optimisers, all on ``stability.StableGainMap``'s unconstrained coordinates (inside the bounds
and the continuous region with a decay margin at every step): Gauss-Newton (scipy's
trust-region least squares with the forward-mode Jacobian of the cost's residuals), optax
Adam, optax L-BFGS. Every iterate is checked at the controller's sample rate and the best
iterate that passes is returned. Gauss-Newton and Adam spread the sampled plants over the
processes of a ``jax.distributed`` job (``spread``).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.control import stability as st
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.studies.tuning.kernels import OUTSIDE_COST, _lbfgs
from fivebar_jax.studies.tuning.problem import (LossWeights, TuningProblem, linearised_drives,
                                                make_problem, paper_circles,
                                                with_margin_plants)
from fivebar_jax.studies.tuning.region import (MarginCheck, _Recorder, _Region, _region,
                                               _to_numpy_gains, active_bounds,
                                               slowed_to_margins)

class _Budget(Exception):
    """Raised inside the least-squares solver's Jacobian once the step budget is spent."""


OPTIMIZERS = ("adam", "lbfgs", "gauss-newton")


def tune_gains(plant_params: FiveBarParams, model_params: FiveBarParams, references=None, *,
               config: ctl.ControllerConfig | None = None, weights: LossWeights | None = None,
               bounds: st.GainBounds | None = None, init: ctl.Gains | None = None,
               steps: int = 15, optimizer: str = "gauss-newton", learning_rate: float = 0.2,
               uncertainty: mc.Uncertainty | None = None, n_samples: int = 0,
               risk: str = "mean", cvar_alpha: float = 0.8, seed: int = 0,
               min_decay_rate: float = st.DEFAULT_MIN_DECAY_RATE,
               target_loss: float | None = None, integrator: str = "rk4", substeps: int = 1,
               show_progress: bool = True, problem: TuningProblem | None = None,
               margin_samples: int = 0, min_gain_margin: float = 2.0,
               min_phase_margin_deg: float = 40.0, allow_saturation: bool = False,
               drive_substeps: int = 2, backlash_smoothing: float = 1e-4,
               margin_drives: list | None = None):
    """Tune Kp, Kv, Ki per joint on the closed-loop cost, by gradients.

    references: (theta, omega, alpha) (B, T, 2) (default ``paper_circles`` of the model).
    init: starting gains (default the paper's hardware gains); they must pass the
    sampled-data check. optimizer:
      "gauss-newton"  (default) scipy.optimize.least_squares (trust-region reflective) on
                      the residuals whose squares sum to the cost, with the exact
                      forward-mode Jacobian; at most ``steps`` Jacobians; needs risk="mean".
                      On the paper's circles it reaches in ~6 Jacobians what Adam does not
                      reach in 60 steps (benchmarks/bench_tuning.py);
      "adam"          optax.adam(learning_rate), ``steps`` iterations (any risk);
      "lbfgs"         optax.lbfgs with a backtracking (Armijo) line search, which reads the
                      cost as +inf outside the sampled-data region; ``steps`` iterations.
    With adam and lbfgs each proposed step is halved, per joint, until that joint passes the
    sampled-data check. target_loss: stop once the best cost is at or below it.
    problem: a prebuilt ``make_problem`` (then model/config/weights/n_samples/risk are not
    used; plant_params, references, uncertainty and seed still give the margin check's drives,
    by default from the problem's first plant and its references, unless ``margin_drives`` is
    given).
    Under ``jax.distributed`` with several processes (gauss-newton and adam) each process
    rolls out its share of the sampled plants and every process takes the same steps
    (``tuning.spread``): every process must call this with the same arguments, and each
    returns the same gains, those of one process to round-off.

    Constraints (on by default): every accepted iterate keeps, on the nominal plant's
    linearised joint loops and on ``margin_samples`` more drawn by ``uncertainty`` (or on
    ``margin_drives``), a stable closed loop with gain margin >= min_gain_margin and phase
    margin >= min_phase_margin_deg (drive, latency and current loop in the loop:
    ``control.margins``), and (unless allow_saturation) no saturated tick on the training
    rollouts; the cost penalises gain and phase margins below those bounds
    (``cost.margin_residuals``) to keep the iterates there. Initial
    gains that break the margins are replaced (``slowed_to_margins``) first. The defaults
    (no ``margin_samples``, ``uncertainty`` without drive ranges) hold the margins on the
    params' own drive only: for a drive nothing was measured of, pass the drives
    ``fivebar tune`` and ``fivebar sweep`` use, ``linearised_drives(plant, model, refs,
    drive_ranges(plant, uncertainty, "auto", config), 32)``
    (``benchmarks/bench_sweep_real_drive.py`` shows what the rigid loop's margins alone give
    on a real drive).

    Returns (gains, report). The gains are the best evaluated iterate that passes both the
    in-jit and the host eigenvalue checks of the sampled-data loop (for the config, and with
    one tick of delay if sampled plants have it), inside the bounds, and meets the
    constraints (report["constraints_met"]; when no iterate met them, the best stable one,
    with constraints_met False): gains outside the stable region never come out.
    """
    from fivebar_jax.progress import progress

    config = problem.config if problem is not None else (config or ctl.ControllerConfig())
    if margin_drives is None:
        refs = references if references is not None or problem is None else problem.references
        if problem is not None and plant_params is None:  # the first of its plants
            plant_params = jax.tree.map(lambda x: np.asarray(x)[0], problem.plants).params
            model_params = problem.model
        if refs is None:
            refs = paper_circles(model_params, rate_hz=config.rate_hz)
        margin_drives = linearised_drives(plant_params, model_params, refs,
                                         uncertainty or mc.Uncertainty(), margin_samples, seed)
    margin_check = MarginCheck(tuple(tuple(p) for p in margin_drives), config,
                               min_gain_margin, min_phase_margin_deg, min_decay_rate)
    if problem is not None and problem.margin_plants is None:
        problem = with_margin_plants(problem.replace(
            min_gain_margin=float(min_gain_margin),
            min_phase_margin_deg=float(min_phase_margin_deg)), margin_drives)
    if problem is None:
        if references is None:
            references = paper_circles(model_params, rate_hz=config.rate_hz)
        problem = make_problem(plant_params, model_params, references, config, weights,
                               uncertainty, n_samples, seed, risk, cvar_alpha, integrator,
                               substeps, margin_drives=margin_drives,
                               drive_substeps=drive_substeps,
                               backlash_smoothing=backlash_smoothing,
                               min_gain_margin=min_gain_margin,
                               min_phase_margin_deg=min_phase_margin_deg)
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if optimizer == "gauss-newton" and problem.risk != "mean":
        raise ValueError("optimizer 'gauss-newton' needs risk='mean' (a sum of squares)")
    if optimizer == "lbfgs" and jax.process_count() > 1:
        raise ValueError("optimizer 'lbfgs' runs on one process (its line search evaluates "
                         "the cost inside one compiled update); use gauss-newton or adam")
    if not (isinstance(steps, (int, np.integer)) and steps >= 0):
        raise ValueError(f"steps must be an integer >= 0, got {steps}")
    if not (learning_rate > 0 and math.isfinite(learning_rate)):
        raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
    region = _region(problem, bounds, min_decay_rate, margin_check)
    init = ctl.Gains.paper_hardware() if init is None else init
    st.check_gains(_to_numpy_gains(init), region.cfgs, min_decay_rate)
    given_init = init
    init = slowed_to_margins(_to_numpy_gains(init), margin_check)
    u0 = jnp.asarray(region.gain_map.from_gains(init), problem.model.dtype)
    if not region.stable(u0):
        raise st.UnstableGainsError("the initial gains, moved inside the bounds and the "
                                    "map's decay margin, fail the sampled-data check; choose "
                                    "other initial gains or bounds")
    rec = _Recorder(region, forbid_saturation=not allow_saturation)
    bar = progress(total=steps, desc=f"tune ({optimizer})", unit="step",
                   disable=not (show_progress and jax.process_index() == 0))
    try:
        if optimizer == "gauss-newton":
            _run_gauss_newton(problem, region, u0, steps, target_loss, rec, bar)
        else:
            _run_optax(problem, region, u0, steps, optimizer, learning_rate, target_loss, rec,
                       bar)
    finally:
        bar.close()
    wall = time.perf_counter() - rec.t0
    if rec.fallback is None:
        raise ValueError("the initial gains give a non-finite cost (the closed loop diverged)")

    constraints_met = rec.best is not None
    u_best, loss_best, i_best = rec.best if constraints_met else rec.fallback
    gains = region.gains(u_best)
    st.check_gains(gains, region.cfgs, min_decay_rate)  # the guarantee, once more on the output
    if not region.gain_map.bounds.contains(gains):
        raise RuntimeError("internal error: tuned gains left the bounds")
    report = {
        "loss": loss_best,
        "initial_loss": rec.history[0]["loss"],
        "best_evaluation": i_best,
        "evaluations": len(rec.history),
        "forward_evaluations": rec.forward_evaluations,
        "gradient_evaluations": rec.gradient_evaluations,
        "cut_steps": rec.cut_steps,
        "optimizer": optimizer,
        "learning_rate": learning_rate if optimizer == "adam" else None,
        "steps": steps,
        "wall_s": wall,
        "history": rec.history,
        "initial_gains": ctl.Gains.to_dict(_to_numpy_gains(init)),
        "given_initial_gains": ctl.Gains.to_dict(_to_numpy_gains(given_init)),
        "constraints_met": constraints_met,
        "constraints": {"no_saturated_tick": not allow_saturation,
                        "min_gain_margin": min_gain_margin,
                        "min_phase_margin_deg": min_phase_margin_deg},
        "margins": margin_check.report(gains),
        "active_bounds": active_bounds(gains, region.gain_map.bounds),
        "stability": st.stability_margins(gains, problem.config, min_decay_rate),
        "stability_configs": [c.to_dict() for c in region.cfgs],
        "weights": problem.weights.to_dict(),
        "bounds": dataclasses.asdict(region.gain_map.bounds),
        "risk": problem.risk,
        "n_plants": int(np.asarray(problem.plants.extra_delay).shape[0]),
        "n_references": int(problem.references[0].shape[0]),
        "controller": problem.config.to_dict(),
    }
    return gains, report


def _run_optax(problem, region: _Region, u, steps, optimizer, learning_rate, target_loss,
               rec: _Recorder, bar):
    import optax

    k = region.kernels(problem)
    joint_of = np.array([0, 1, 0, 1, 0, 1])  # the joint of each coordinate of u

    def backtrack(u, step):
        """u + s_j step per joint j (the joints' loops are independent), with the largest
        s_j in 1, 1/2, ..., 2^-30 that keeps joint j stable, else s_j = 0."""
        scale = np.ones(2)
        for k in range(31):
            cand = u + step * jnp.asarray(scale[joint_of], u.dtype)
            ok = region.stable_joints(cand)
            if ok.all():
                rec.cut_steps += k > 0
                return cand
            scale[~ok] *= 0.5
        rec.cut_steps += 1
        return u + step * jnp.asarray(np.where(ok, scale, 0.0)[joint_of], u.dtype)

    def make(lr):
        return optax.adam(lr) if optimizer == "adam" else _lbfgs()

    opt = make(learning_rate)
    opt_state = opt.init(u)
    for it in range(steps + 1):
        value, grad = k.value_and_grad(u, problem.weights)
        rec.gradient_evaluations += 1
        saturated = rec.forbid_saturation and float(
            k.residuals_saturated(u, problem.weights)[1]) > 0
        ok = rec.add(u, float(value), saturated=saturated)
        if rec.fallback is None:
            return
        best = (rec.best or rec.fallback)[1]
        if it > 0:
            bar.update(1)
            bar.set_postfix(loss=f"{float(value):.4g}", best=f"{best:.4g}")
        if it == steps or (target_loss is not None and best <= target_loss):
            return
        if not (ok and np.all(np.isfinite(np.asarray(grad)))):
            # the cost diverged here: back to the best iterate with smaller steps
            learning_rate *= 0.5
            u, opt = (rec.best or rec.fallback)[0], make(learning_rate)
            opt_state = opt.init(u)
            continue
        if optimizer == "adam":
            upd, opt_state = opt.update(grad, opt_state, u)
        else:
            upd, opt_state, n_ls = k.lbfgs_update(u, opt_state, value, grad,
                                                  problem.weights)
            rec.forward_evaluations += int(n_ls)
        u = backtrack(u, upd)


def _run_gauss_newton(problem, region: _Region, u0, steps, target_loss, rec: _Recorder, bar):
    from scipy.optimize import least_squares

    k = region.kernels(problem)

    def fun(x):
        u = jnp.asarray(x, u0.dtype)
        r, saturated = k.residuals_saturated(u, problem.weights)
        r = np.asarray(r)
        rec.forward_evaluations += 1
        value = float(r @ r)
        rec.add(u, value if value < 0.5 * OUTSIDE_COST else math.inf,
                saturated=float(saturated) > 0)
        return r

    def jac(x):
        if rec.gradient_evaluations >= steps or (
                target_loss is not None and rec.best is not None and rec.best[1] <= target_loss):
            raise _Budget
        rec.gradient_evaluations += 1
        bar.update(1)
        bar.set_postfix(loss=f"{rec.history[-1]['loss']:.4g}",
                        best=f"{rec.best[1]:.4g}" if rec.best else "-")
        return np.asarray(k.jacobian(jnp.asarray(x, u0.dtype), problem.weights))

    # The quantised encoder makes the cost rough at small scales, so the trust region can
    # shrink to nothing before the budget is spent: then restart from the best iterate with a
    # fresh trust region, while a restart still improves the best cost. The first round
    # scales u by the Jacobian (fast descent from far away); restarts use u's own unit
    # scale, since near saturated sigmoids the Jacobian scaling asks for huge steps.
    start, scale = u0, "jac"
    while rec.gradient_evaluations < max(steps, 1):
        best = rec.best or rec.fallback
        before = best[1] if best else math.inf
        try:
            least_squares(fun, np.asarray(start), jac=jac, method="trf", x_scale=scale,
                          max_nfev=20 * max(steps, 1) + 1, ftol=1e-10, xtol=1e-10, gtol=1e-12)
        except _Budget:
            return
        best = rec.best or rec.fallback
        if best is None or not best[1] < before:
            return
        start, scale = best[0], 1.0
