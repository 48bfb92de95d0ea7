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
    error on the torque low-passed at the cut-off, simulated with the Coulomb velocity scale
    that fits the logs best, ``estimators.closed_loop_friction``; needs the references and
    the controller in the logs); prior: geometry, drive train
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
    Long logs are streamed: each is read and filtered a window of rows at a time, the
    equations are kept compressed (``estimators.Problem``), and what needs rows uses the
    logs' first parts (``LIMITS``): the cut-off is chosen from each log's first rows, the
    latency estimated on the first samples (then the equations rebuilt in one more pass at
    it), the plots show the first samples and equations, and the closed-loop simulations
    (method "oe", held-out logs) run each log's first rows. Logs within those bounds (the
    usual few runs of seconds) are used whole.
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
    logs = logio.scan_logs(list(paths), prior, strict, held_rows=LIMITS["held_rows"])
    held = logio.scan_logs(holdout, prior, strict, held_rows=LIMITS["held_rows"]) \
        if holdout else []
    oe_logs = None
    if method == "oe":
        oe_logs = [log.head(LIMITS["simulation_rows"]) for log in logs]
        for log in oe_logs:
            est.controller_from_log(log)
    if cutoff_hz is None:
        cutoff_hz = float(np.median([pre.choose_cutoff(_first_rows(log, "theta"), log.rate_hz)
                                     for log in logs]))
    prep = dict(cutoff_hz=cutoff_hz, method=filter, torque_timing=torque_timing)
    base = reg.base_parameters(prior)
    first = _equations_pass(logs, prior, prep, 0.0, latency)
    problem = first.problem
    if problem.n < 4 * base.n_base:
        raise ValueError(f"only {problem.n} usable equations for {base.n_base} base "
                         "parameters; log longer or more varied motion")
    prior_pi = np.asarray(reg.vector_from_params(prior))
    t_prep = time.perf_counter()

    wls = est.weighted_ls(problem, base)
    delay = None
    if latency:
        delay = drv.estimate_latency(first.latency_samples, first.latency_tracks,
                                     first.latency_eq, base, wls.weights, prior, torque_timing)
    delay_s = delay.latency_s if delay is not None and delay.identified else 0.0
    final = first
    if delay_s or len(logs) < 3:
        # the equations at the latency, and with fewer than 3 logs the jackknife's blocks
        # (each log's kept rows in four, counted by the first pass)
        final = _equations_pass(logs, prior, prep, delay_s, False, first.run_rows)
        problem = final.problem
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
        info_r = est.information_factor(problem, base, wls.weights)
        estimates["oe"], oe_info = est.output_error(
            oe_logs, prior, pi_lmi, base, info_r, iterations=oe_iterations,
            optimizer=oe_optimizer, prior_pi=prior_pi, progress=progress, cutoff_hz=cutoff_hz,
            prior_weight=prior_weight, bounds=bounds)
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
    check_plausible(params, prior)

    base_values = {m: base.matrix @ v for m, v in estimates.items()}
    report = {
        "method": method, "logs": [str(p) for p in paths], "holdout": [str(p) for p in holdout],
        "notes": {log.path: list(log.notes) for log in logs + held if log.notes},
        "filter": filter, "cutoff_hz": cutoff_hz,
        "decimation": final.decimation, "equations": problem.n,
        "rows_dropped_fraction": final.dropped_fraction,
        "condition_number": wls.cond, "n_base": base.n_base,
        "base_parameters": val.base_table(base, base_values, wls.std),
        # the full WLS covariance (r, r) of the base parameters, in base_parameters' order:
        # what `fivebar montecarlo --from-identification` draws plants from
        "base_covariance": {"source": "wls", "names": list(base.names),
                            "matrix": np.asarray(wls.cov).tolist()},
        "standard_parameters": {m: dict(zip(reg.PARAM_NAMES, map(float, v)))
                                for m, v in estimates.items()},
        "consistency_violations": {m: est.consistency_violations(v)
                                   for m, v in estimates.items()},
        "residual_std": {"ols": ols.sigma.tolist(), "wls": wls.sigma.tolist()},
        "lmi": lmi_info,
        "fit_error": {m: est.fit_error(problem, v) for m, v in estimates.items()},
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
    shown, shown_log = final.shown, logs[0]
    if held:
        report["holdout_error"] = {m: {"idim": []} for m in estimates}
        for k, log in enumerate(held):
            limit = LIMITS["plot_samples"] if k == 0 else 0
            pieces = _HeldPieces(log, prep, delay_s, limit)
            n_samples = -(-log.n // pre.decimation_step(log.rate_hz, cutoff_hz))
            errors = val.idim_errors_streamed(
                pieces, n_samples, prior, estimates,
                _pad_to(log, pre.decimation_step(log.rate_hz, cutoff_hz)))
            for m, e in errors.items():
                report["holdout_error"][m]["idim"].append(e)
            if k == 0:
                shown, shown_log = pieces.head, log
        closed = [m for m in ("lmi", "oe") if m in estimates]
        held_runs = [log.head(LIMITS["simulation_rows"]) for log in held]
        if all(log.reference is not None and "model_params" in log.metadata
               for log in held_runs):
            # with the output error, both are simulated with the friction scale it chose
            sim_prior, substeps = prior, 1
            if oe_info:
                sim_prior = prior.replace(actuators=prior.actuators.replace(
                    coulomb_smoothing=np.asarray(oe_info["coulomb_smoothing"])))
                substeps = oe_info["substeps"]
            for m in closed:
                errs = val.closed_loop_errors(held_runs, sim_prior, estimates[m], cutoff_hz,
                                              substeps)
                report["holdout_error"][m]["closed_loop"] = [
                    {k: e[k] for k in ("path", "filtered", "raw")} for e in errs]
    if out_dir is not None:
        report["plots"] = val.write_plots(
            out_dir, shown, prior, pi, base,
            {m: base_values[m] for m in ("ls", "wls", "lmi", "oe") if m in base_values},
            wls.std, final.plot_eq, f"{method}: {os.path.basename(shown.path)}"
            + (" (held out)" if held else ""),
            block=_pad_to(shown_log, pre.decimation_step(shown_log.rate_hz, cutoff_hz)))
    report["base_combinations"] = base.describe()
    return params, report


# What ``identify`` holds in memory whatever the logs' length: it reads each log a window of
# rows at a time and keeps only the compressed equations (``estimators.Problem``) and these
# bounded parts (rows at the log's rate, or decimated samples, counted over the logs in order).
LIMITS = {
    "held_rows": logio.HELD_ROWS,  # a log this short is read once and held; longer: re-read
    "window_rows": 65536,  # rows filtered at a time (plus preprocess.filter_margin each side)
    "cutoff_rows": 262144,  # the first rows of each log the cut-off is chosen from
    "latency_samples": 20000,  # the first samples the drive latency is estimated on
    "plot_samples": 5000,  # the first samples of the log shown in torque.png
    "plot_rows": 20000,  # the first equations in residuals.png
    "simulation_rows": 20000,  # the first rows of each log simulated (method oe, holdout)
}


def _pad_to(log, step):
    """Samples a window holds, for a log longer than one window (its last, shorter piece and
    the plotted samples then run the windows' compiled regressor instead of compiling one
    of their own); else None (a short log's one piece)."""
    per_window = -(-LIMITS["window_rows"] // step)
    return per_window if log.n > per_window * step else None


def _first_rows(log, field):
    """The first ``LIMITS["cutoff_rows"]`` rows of one (T, 2) field of a LogFile."""
    return np.concatenate([c[field] for c in log.chunks((field,),
                                                        rows=LIMITS["cutoff_rows"])])


def _head(samples, m):
    """The first m samples of a Samples piece."""
    ref = None if samples.reference is None else tuple(x[:m] for x in samples.reference)
    return dataclasses.replace(samples, t=samples.t[:m], theta=samples.theta[:m],
                               omega=samples.omega[:m], alpha=samples.alpha[:m],
                               tau=samples.tau[:m], keep=samples.keep[:m], reference=ref)


@dataclasses.dataclass
class _Pass:
    """What one pass over the logs at a torque delay keeps: problem (``estimators.Problem``),
    run_rows (kept equations per log), decimation, dropped_fraction (of the samples' joint
    rows), plot_eq (the first equations, ``estimators.Equations``), shown (the first log's
    first samples), and, for the latency, the first samples of the logs, their tracks and
    equations (``drive.estimate_latency``'s samples, tracks, eq; None without)."""

    problem: est.Problem
    run_rows: list
    decimation: int
    dropped_fraction: float
    plot_eq: est.Equations
    shown: pre.Samples
    latency_samples: list | None = None
    latency_tracks: list | None = None
    latency_eq: est.Equations | None = None


def _equations_pass(logs, prior, prep, delay_s, latency, run_rows=None) -> _Pass:
    """One pass over the logs (a window at a time) with the torque at ``delay_s`` [s]:
    the compressed equations and the bounded parts (``LIMITS``); ``latency``: keep the first
    samples for the latency; run_rows: kept equations per log from an earlier pass (for the
    jackknife's blocks with fewer than 3 logs)."""
    builder = est.ProblemBuilder(len(logs), run_rows)
    counts, kept, total, decimation = [], 0, 0, None
    lat = {"samples": [], "tracks": [], "rows": []}
    lat_left = LIMITS["latency_samples"] if latency else 0
    plot_rows, plot_left, shown = [], LIMITS["plot_rows"], []
    for k, log in enumerate(logs):
        step = pre.decimation_step(log.rate_hz, prep["cutoff_hz"])
        want = lat_left
        pieces = pre.preprocess_chunks(log, torque_delay_s=delay_s,
                                       window_rows=LIMITS["window_rows"],
                                       track_rows=want * step + 32 if want else 0, **prep)
        got, tracks, count = [], [], 0
        for s, track in pieces:
            decimation = s.decimation
            kept, total = kept + int(s.keep.sum()), total + s.keep.size
            Y, y, joint = est.equation_rows(s, prior, _pad_to(log, step))
            builder.add(k, Y, y, joint)
            count += len(y)
            if plot_left > 0:
                plot_rows.append((Y[:plot_left], y[:plot_left], joint[:plot_left], k))
                plot_left -= len(plot_rows[-1][1])
            if k == 0 and sum(len(p.t) for p in shown) < LIMITS["plot_samples"]:
                shown.append(_head(s, LIMITS["plot_samples"] - sum(len(p.t) for p in shown)))
            if lat_left > 0:
                m = min(lat_left, len(s.t))
                r = int(s.keep[:m].sum())
                got.append(_head(s, m))
                lat["rows"].append((Y[:r], y[:r], joint[:r], len(lat["samples"])))
                lat_left -= m
            if track is not None:
                tracks.append(track)
        if got:
            lat["samples"].append(pre.concat_samples(got))
            lat["tracks"].append(tuple(np.concatenate(x) for x in zip(*tracks)))
        counts.append(count)
    out = _Pass(problem=builder.problem(), run_rows=counts, decimation=decimation,
                dropped_fraction=float(1 - kept / total), plot_eq=_stack_rows(plot_rows),
                shown=pre.concat_samples(shown))
    if latency:
        out.latency_samples, out.latency_tracks = lat["samples"], lat["tracks"]
        out.latency_eq = _stack_rows(lat["rows"])
    return out


def _stack_rows(rows) -> est.Equations:
    return est.Equations(Y=np.concatenate([r[0] for r in rows]),
                         y=np.concatenate([r[1] for r in rows]),
                         joint=np.concatenate([r[2] for r in rows]),
                         run=np.concatenate([np.full(len(r[1]), r[3]) for r in rows]))


class _HeldPieces:
    """The held-out log's sample pieces at the fit's delay, in order, keeping its first
    ``limit`` samples (``head``: the samples shown in torque.png)."""

    def __init__(self, log, prep, delay_s, limit):
        self.log, self.prep, self.delay_s, self.limit, self.kept = log, prep, delay_s, limit, []

    def __iter__(self):
        for s, _ in pre.preprocess_chunks(self.log, torque_delay_s=self.delay_s,
                                          window_rows=LIMITS["window_rows"], **self.prep):
            have = sum(len(p.t) for p in self.kept)
            if have < self.limit:
                self.kept.append(_head(s, self.limit - have))
            yield s

    @property
    def head(self):
        return pre.concat_samples(self.kept)


def check_plausible(params: FiveBarParams, prior: FiveBarParams) -> None:
    """ValueError (one line: the quantity, its value, the prior's and the plausible range)
    when an identified link mass, link inertia or armature is further from the prior's than
    ``spec.ranges.IDENTIFIED_TO_PRIOR`` allows; entries whose prior is 0 are not compared."""
    from fivebar_jax.spec.ranges import IDENTIFIED_TO_PRIOR, PHYSICAL_RANGES

    ratio = IDENTIFIED_TO_PRIOR["ratio"]
    for field in IDENTIFIED_TO_PRIOR["fields"]:
        owner = "actuators" if field == "armature" else None
        got = np.atleast_1d(np.asarray(getattr(params.actuators if owner else params, field),
                                       dtype=float))
        ref = np.atleast_1d(np.asarray(getattr(prior.actuators if owner else prior, field),
                                       dtype=float))
        unit = PHYSICAL_RANGES[field][1]
        what = "joint" if owner else "link"
        names = ("2", "5") if owner else ("2", "3", "4", "5")
        for k, (x, x0) in enumerate(zip(got, ref)):
            if x0 > 0 and not ratio.contains(x / x0):
                raise ValueError(
                    f"identified {field} of {what} {names[k]} = {x:.3g} {unit} is {x / x0:.3g} x "
                    f"the prior's {x0:.3g} {unit}, not plausible (plausible: {ratio.lo:g} to "
                    f"{ratio.hi:g} x the prior); check the logged torque's unit (N m at the "
                    "joint) and that the logs and the prior are of this robot")


def default_prior() -> FiveBarParams:
    """The prior without --prior: the paper's links and drive train with the rotor's datasheet
    inertia reflected through the gear (RE30: 33.5 g cm^2 x 66^2 = 0.0146 kg m^2), no friction.
    The logs determine only combinations of the link inertias and the armature; the readable
    parameters take the split nearest this prior, and a compliant drive's rotor is the
    armature, so a prior without it would put the rotor's inertia on the links."""
    from fivebar_jax.identification.generate import cad_prior

    return cad_prior()
