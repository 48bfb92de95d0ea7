"""``identify``: logs in, FiveBarParams and a report out (what ``fivebar identify`` runs)."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from fivebar_jax.model.params import FiveBarParams, validate_params
from fivebar_jax.identification import drive as drv
from fivebar_jax.identification import estimators as est
from fivebar_jax.identification import logio
from fivebar_jax.identification import preprocess as pre
from fivebar_jax.identification import regressor as reg
from fivebar_jax.identification import standard as std
from fivebar_jax.identification import validation as val


def identify(paths, method: str = "lmi", holdout=(), out_dir=None,
             prior: FiveBarParams | None = None, strict: bool = False,
             cutoff_hz: float | None = None, filter: str = "butter",
             torque_timing: str = "zoh",
             prior_weight: float = 0.0, bounds: dict | None = None,
             oe_iterations: int = 3, oe_optimizer: str = "gauss-newton",
             latency: bool = True, distance: str = "entropic", ranges: bool = True,
             progress=None):
    """Identify inertia, armature and friction from logged runs.

    paths: log CSVs used for the fit; holdout: logs only predicted (validation); method: "ls",
    "wls", "lmi" (physically consistent, the default) or "oe" (lmi, then closed-loop output
    error; needs the references and the controller in the logs); prior: geometry, drive train
    and CAD inertia (default the paper's robot): it fixes what the logs cannot tell (e.g. the
    mass of links 2 and 5); cutoff_hz: None chooses it from the data; out_dir: if given, the
    plots go there (torque.png, residuals.png, parameters.png); filter: "butter", "savgol" or
    "none" (noise-free logs); torque_timing: "zoh" (commands held over the tick, the
    default) or "sample" (torque at the sample instant); latency: estimate the drive latency
    from the logs (``drive.estimate_latency``) and, where it is identified, fit with the
    torque aligned by it; distance: "entropic" or "frobenius", how the reported standard
    parameters are chosen among those the logs cannot tell apart (nearest the prior, see
    ``standard``); ranges: also report how far each undetermined parameter may move.

    The params returned are the readable ones (``standard.closest_standard``): the fit's
    base parameters, the rest nearest the prior. The report's "identifiability" says per
    parameter what the logs determine (confidence intervals, leave-one-log-out spread,
    flags) and "drive" the latency and the drive quantities the logs cannot tell.

    Every log is validated before anything is computed: a bad one raises LogError (one line).
    Returns (FiveBarParams, report dict). Raises ValueError if ``method`` is ls/wls and the
    result is physically inconsistent (nothing usable to return).
    """
    if method not in est.METHODS:
        raise ValueError(f"unknown method {method!r} (choose from {list(est.METHODS)})")
    if filter not in pre.FILTERS:
        raise ValueError(f"unknown filter {filter!r} (choose from {list(pre.FILTERS)})")
    if distance not in std.DISTANCES:
        raise ValueError(f"unknown distance {distance!r} (choose from {list(std.DISTANCES)})")
    if not paths:
        raise ValueError("no logs given")
    t_start = time.perf_counter()
    prior = default_prior() if prior is None else validate_params(prior)
    holdout = list(holdout or ())
    logs = logio.read_logs(list(paths), prior, strict)
    held = logio.read_logs(holdout, prior, strict) if holdout else []
    if method == "oe":
        for log in logs:
            est.controller_from_log(log)
    if cutoff_hz is None:
        cutoff_hz = float(np.median([pre.choose_cutoff(log.theta, log.rate_hz) for log in logs]))
    samples = [pre.preprocess(log, cutoff_hz, filter, torque_timing=torque_timing)
               for log in logs]
    held_samples = [pre.preprocess(log, cutoff_hz, filter, torque_timing=torque_timing)
                    for log in held]
    base = reg.base_parameters(prior)
    problem = est.build_problem(samples, prior)
    if problem.n < 4 * base.n_base:
        raise ValueError(f"only {problem.n} usable equations for {base.n_base} base "
                         "parameters; log longer or more varied motion")
    prior_pi = np.asarray(reg.vector_from_params(prior))
    t_prep = time.perf_counter()

    wls = est.weighted_ls(problem, base)
    delay = None
    if latency:
        delay, torque_rows = drv.estimate_latency(logs, samples, problem, base, wls.weights,
                                                  prior, torque_timing)
        if delay.identified:
            problem = dataclasses.replace(problem, y=torque_rows(delay.latency_s))
            samples, held_samples = ([pre.preprocess(log, cutoff_hz, filter,
                                                     torque_timing=torque_timing,
                                                     torque_delay_s=delay.latency_s)
                                      for log in group] for group in (logs, held))
            wls = est.weighted_ls(problem, base)
    t_latency = time.perf_counter()
    ols = est.ordinary_ls(problem, base)
    pi_lmi, lmi_info = est.physically_consistent(problem, base, prior_pi, prior, wls.weights,
                                                 prior_weight=prior_weight, bounds=bounds)
    t_lmi = time.perf_counter()
    estimates = {"ls": est.standard_from_ls(ols, base, prior_pi),
                 "wls": est.standard_from_ls(wls, base, prior_pi), "lmi": pi_lmi}
    oe_info = None
    if method == "oe":
        a = base.columns(problem.Y) * wls.weights[:, None] / np.sqrt(problem.n)
        info_r = np.linalg.qr(a, mode="r")
        estimates["oe"], oe_info = est.output_error(
            logs, prior, pi_lmi, base, info_r, iterations=oe_iterations, optimizer=oe_optimizer, prior_pi=prior_pi,
            progress=progress, prior_weight=prior_weight, bounds=bounds)
    t_end = time.perf_counter()
    pi = estimates[method]
    violations = est.consistency_violations(pi)
    if violations:
        raise ValueError(f"method {method}: physically inconsistent estimate ({violations[0]}"
                         f"{'; ...' if len(violations) > 1 else ''}); use --method lmi")
    t_readable = time.perf_counter()
    pi_readable, identifiability = std.parameter_report(problem, base, wls, pi, prior_pi, prior,
                                                        distance=distance, ranges=ranges)
    t_readable = time.perf_counter() - t_readable
    params = validate_params(reg.params_from_vector(pi_readable, prior))

    base_values = {m: base.matrix @ v for m, v in estimates.items()}
    report = {
        "method": method, "logs": [str(p) for p in paths], "holdout": [str(p) for p in holdout],
        "notes": {log.path: list(log.notes) for log in logs + held if log.notes},
        "filter": filter, "cutoff_hz": cutoff_hz,
        "decimation": samples[0].decimation, "equations": problem.n,
        "rows_dropped_fraction": float(1 - np.mean(np.concatenate([s.keep for s in samples]))),
        "condition_number": wls.cond, "n_base": base.n_base,
        "base_parameters": val.base_table(base, base_values, wls.std),
        "standard_parameters": {m: dict(zip(reg.PARAM_NAMES, map(float, v)))
                                for m, v in estimates.items()},
        "consistency_violations": {m: est.consistency_violations(v)
                                   for m, v in estimates.items()},
        "residual_std": {"ols": ols.sigma.tolist(), "wls": wls.sigma.tolist()},
        "lmi": lmi_info,
        "fit_error": {m: val.relative_rms(problem.Y @ v, problem.y)
                      for m, v in estimates.items()},
        "identifiability": identifiability,
        "readable_parameters": dict(zip(reg.PARAM_NAMES, map(float, pi_readable))),
        "drive": (delay.to_dict() if delay is not None else
                  {"latency_s": None, "reason": "not estimated (latency=False)",
                   "not_identified": [{"quantity": k, "why": v}
                                      for k, v in drv.NOT_IDENTIFIED.items()]}),
        "timing_s": {"read_and_preprocess": t_prep - t_start,
                     "latency": t_latency - t_prep, "ls_wls_lmi": t_lmi - t_latency,
                     "output_error": (t_end - t_lmi) if oe_info else 0.0,
                     "identifiability": t_readable,
                     "total": time.perf_counter() - t_start},
    }
    if oe_info:
        report["output_error"] = oe_info
    if held:
        report["holdout_error"] = {}
        for m, v in estimates.items():
            report["holdout_error"][m] = {
                "idim": [val.idim_errors(s, prior, v) for s in held_samples]}
        closed = [m for m in ("lmi", "oe") if m in estimates]
        if all(log.reference is not None and "model_params" in log.metadata for log in held):
            for m in closed:
                errs = val.closed_loop_errors(held, prior, estimates[m], cutoff_hz)
                report["holdout_error"][m]["closed_loop"] = [
                    {k: e[k] for k in ("path", "filtered", "raw")} for e in errs]
    if out_dir is not None:
        shown = held_samples[0] if held_samples else samples[0]
        report["plots"] = val.write_plots(
            out_dir, shown, prior, pi, base,
            {m: base_values[m] for m in ("ls", "wls", "lmi", "oe") if m in base_values},
            wls.std, problem, f"{method}: {os.path.basename(shown.path)}"
            + (" (held out)" if held_samples else ""))
    report["base_combinations"] = base.describe()
    return params, report


def default_prior() -> FiveBarParams:
    """The prior without --prior: the paper's links and drive train with the rotor's datasheet
    inertia reflected through the gear (RE30: 33.5 g cm^2 x 66^2 = 0.0146 kg m^2), no friction.
    The logs determine only combinations of the link inertias and the armature; the readable
    parameters take the split nearest this prior, and a compliant drive's rotor is the
    armature, so a prior without it would put the rotor's inertia on the links."""
    from fivebar_jax.identification.generate import cad_prior

    return cad_prior()
