"""Gain sweeps: tuning against its loss weights, and gain sets against trajectories.

1. Tuning sweep: ``tune_gains`` for every (initial gains, effort weight) pair on one training
   set (one problem, its margin plants included: its kernels compile once, only the weights
   change). Each run keeps the margins on the linearised drives it is given, as
   ``fivebar tune`` does.
2. Evaluation sweep: every gain set (the given ones, then each tuned set) on every circle of
   diameters x centres x periods, all circles of one gain set in one batched call, and on
   each trajectory file.
The tuned sets' Pareto axes (RMS tracking error against RMS torque) are averages over the
evaluation circles; ``pareto_front`` picks the non-dominated ones.
"""

from __future__ import annotations

import itertools
import os

import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.progress import progress
from fivebar_jax.studies import montecarlo as mc
from fivebar_jax.studies import tuning as tu


def pareto_front(x, y):
    """Indices of the points not dominated in (x, y) (both minimised), sorted by x."""
    order = np.argsort(x)
    front, best_y = [], np.inf
    for i in order:
        if y[i] < best_y:
            front.append(int(i))
            best_y = y[i]
    return np.asarray(front, dtype=int)


def _metrics(ev, i):
    """The sweep table's numbers of reference i of an ``evaluate_gains`` result."""
    return {"rms_error_rad": float(np.sqrt(np.mean(ev["rms_error"][i] ** 2))),
            "max_error_rad": float(ev["max_error"][i].max()),
            "rms_torque_Nm": float(np.sqrt(np.mean(ev["rms_tau"][i] ** 2))),
            "max_torque_Nm": float(ev["max_tau_cmd"][i].max()),
            "saturated_ticks": int(ev["saturated_ticks"][i].max()),
            "failed": bool(ev["failed"][i])}


def run_sweep(plant_params: FiveBarParams, model_params: FiveBarParams, train,
              config: ctl.ControllerConfig, gain_sets: list, inits: list,
              effort_weights, diameters, centers, periods, eval_duration: float,
              ramp: float = 1.0, file_references: list = (), steps: int = 8,
              optimizer: str = "gauss-newton", integrator: str = "rk4",
              margin_drives: list | None = None, min_gain_margin: float = 2.0,
              min_phase_margin_deg: float = 40.0, allow_saturation: bool = False) -> dict:
    """The tuning sweep and the evaluation sweep (see the module docstring).

    train: the tuning sweep's references (theta, omega, alpha), each (B, T, 2); gain_sets:
    (name, ``Gains``) pairs evaluated as they are; inits: (label, initial ``Gains``) pairs of
    the tuning sweep; effort_weights: its effort weights (tracking weight 1); diameters [m],
    centers ((x, y) [m]) and periods [s]: the evaluation circles, each ``eval_duration`` [s]
    with a ``ramp`` [s] speed-up; file_references: (label, ``Trajectory``) pairs evaluated
    too. margin_drives: the linearised joint drives (``tuning.linearised_drives``) on which
    every tuning run keeps min_gain_margin and min_phase_margin_deg [deg] (default: the
    nominal plant's alone, as ``tune_gains``); allow_saturation as ``tune_gains``.

    Returns {"rows": one dict per gain set x reference (``sweep.csv``), "tuned": one dict per
    tuning run, "gain_sets": every (name, gains) evaluated, "pareto_front": indices into
    "tuned"}.
    """
    if margin_drives is None:
        margin_drives = tu.linearised_drives(plant_params, model_params, train,
                                             mc.Uncertainty(), 0)
    # the margin plants are made once here: tune_gains would make new arrays for each run,
    # and with them new kernels
    base = tu.make_problem(plant_params, model_params, train, config, integrator=integrator,
                           margin_drives=margin_drives, min_gain_margin=min_gain_margin,
                           min_phase_margin_deg=min_phase_margin_deg)
    gain_sets = list(gain_sets)
    tuned = []
    runs = list(itertools.product(inits, effort_weights))
    for (init_label, init), w_eff in progress(runs, desc="sweep: tuning", unit="run"):
        problem = base.replace(weights=tu.LossWeights(effort=w_eff))
        gains, rep = tu.tune_gains(plant_params, model_params, problem=problem, init=init,
                                   steps=steps, optimizer=optimizer, show_progress=False,
                                   margin_drives=margin_drives,
                                   min_gain_margin=min_gain_margin,
                                   min_phase_margin_deg=min_phase_margin_deg,
                                   allow_saturation=allow_saturation)
        name = f"tuned[{os.path.basename(init_label)}, w_effort={w_eff:g}]"
        gain_sets.append((name, gains))
        tuned.append({"name": name, "init": init_label, "effort_weight": w_eff,
                      "loss": rep["loss"], "initial_loss": rep["initial_loss"],
                      **{k: v for k, v in gains.to_dict().items()},
                      "spectral_radius": max(rep["stability"]["spectral_radius"]),
                      "constraints_met": rep["constraints_met"],
                      "worst_gain_margin": min(rep["margins"]["gain_margin"]),
                      "worst_phase_margin_deg": min(rep["margins"]["phase_margin_deg"])})

    circles = list(itertools.product(diameters, centers, periods))
    refs = [tu.paper_circles(model_params, [T], eval_duration, config.rate_hz, center=c,
                             diameter=d, ramp=ramp) for d, c, T in circles]
    refs = tuple(jnp.concatenate([r[k] for r in refs]) for k in range(3))
    rows = []
    for name, g in progress(gain_sets, desc="sweep: evaluating", unit="gain set"):
        ev = tu.evaluate_gains(plant_params, model_params, g, refs, config, integrator)
        for i, (d, c, T) in enumerate(circles):
            rows.append({"gains": name, "trajectory": "circle", "period_s": T,
                         "diameter_m": d, "center_x_m": c[0],
                         "center_y_m": c[1], "speed_m_s": float(np.pi * d / T),
                         **_metrics(ev, i), **{k: v[0] for k, v in g.to_dict().items()}})
        for label, traj in file_references:
            ev = tu.evaluate_gains(plant_params, model_params, g,
                                   tuple(x[None] for x in traj.reference), config, integrator)
            speed = float(np.max(np.linalg.norm(np.asarray(traj.vxy), axis=-1)))
            rows.append({"gains": name, "period_s": None, "diameter_m": None,
                         "center_x_m": None, "center_y_m": None, "speed_m_s": speed,
                         **_metrics(ev, 0), "trajectory": label,
                         **{k: v[0] for k, v in g.to_dict().items()}})
    for t in tuned:  # the Pareto axes: averages over the evaluation circles
        mine = [r for r in rows if r["gains"] == t["name"]]
        t["rms_error_rad"] = float(np.sqrt(np.mean([r["rms_error_rad"] ** 2 for r in mine])))
        t["rms_torque_Nm"] = float(np.sqrt(np.mean([r["rms_torque_Nm"] ** 2 for r in mine])))
    front = (pareto_front(np.array([t["rms_torque_Nm"] for t in tuned]),
                          np.array([t["rms_error_rad"] for t in tuned])) if tuned else [])
    return {"rows": rows, "tuned": tuned, "gain_sets": gain_sets,
            "pareto_front": [int(i) for i in front]}
