"""Identification benchmark: this package's IDIM-LMI (+ output error) against MuJoCo's own
toolbox ``mujoco.sysid`` on the same generated logs, from three robots:

* ``analytic``: the hidden robot (``generate.hidden_robot``) as the analytic plant (RK4, 4
  substeps; tanh-smoothed Coulomb friction): our model family;
* ``mujoco``: the same robot as MuJoCo's C engine runs it (``MuJoCoCPlant``: 0.1 ms RK4, the
  loop closed by an equality constraint, dry friction as ``frictionloss`` that sticks at rest):
  sysid's model family;
* ``backlash``: that MuJoCo robot with a compliant, backlashed gear (rotor bodies coupled to
  the links by tendons of 8000 N m/rad, 0.6 N m s/rad, a 0.15 deg dead band; encoder on the
  motor): a drive neither tool's identified model has (both fit a rigid robot).

    python benchmarks/bench_identification.py [--plants analytic,mujoco,backlash] [--runs 4]
        [--duration 8] [--oe] [--skip-sysid] [--sysid-windows N] [--no-filter-sweep]

Logs: ``--runs`` closed-loop runs of ``--duration`` s at 1 kHz for the fit and one more held
out, mismatched CTC, quantised encoder, 0.005 N m torque noise (``generate``). Per plant and
method, held-out torque errors (relative RMS):

* ``heldout_exact``: the inverse model at the simulator's true states against the torque the
  plant received (``validation.exact_state_errors``): the model's error without the data's;
  "moving" leaves out ticks where a joint is slower than 0.05 rad/s (a sticking friction's
  torque is no function of the motion);
* ``heldout_filtered``: what ``fivebar identify`` reports: the inverse model on the filtered
  held-out motion against the filtered logged torque ("kept": the identification's rows, away
  from velocity reversals; "all"), next to the hidden robot's own error on the same
  (``truth_*``: the floor the noise and the filter set);
* key errors: reflected inertia and friction against the hidden robot.

mujoco.sysid needs ``pip install "mujoco[sysid]==3.17.0"`` (adds tabulate, plotly, imageio,
imageio-ffmpeg, narwhals, psutil; keeps mujoco 3.17.0). It is set up as its docs advise for
long horizons: it fits in open loop (simulate the logged torques, compare the joint angles),
so the logs are cut into windows (``--sysid-window-s``, default 0.5 s), each starting from
the logged state; its parameters
are armature, damping and frictionloss of both motors and the masses of links 3 and 4 (the
payload is folded into link 3 for the truth), on the rigid MJCF of the prior.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fivebar_jax.identification import generate as gen  # noqa: E402
from fivebar_jax.identification import logio, pipeline  # noqa: E402
from fivebar_jax.identification import preprocess as pre  # noqa: E402
from fivebar_jax.identification import regressor as reg  # noqa: E402
from fivebar_jax.identification import validation as val  # noqa: E402

KEYS = ("ia2", "ia5", "fv2", "fv5", "fc2", "fc5")


def key_errors(pi, truth_pi, base):
    """Relative errors of the reflected inertias and friction coefficients (base values)."""
    got, true = base.from_standard(pi), base.from_standard(truth_pi)
    out = {}
    for k in KEYS:
        i = next(j for j, n in enumerate(base.names) if n.startswith(k))
        out[k] = float(got[i] / true[i] - 1.0)
    return out


def run_sysid(logs, prior, window_s=0.5, max_windows=None):
    """mujoco.sysid on windows of the logs (``max_windows``: an evenly spaced subset);
    returns (standard pi, seconds, info)."""
    import mujoco
    from mujoco import sysid

    from fivebar_jax.sim.plants import mjcf

    spec = mujoco.MjSpec.from_string(mjcf.mjcf_xml(prior, timestep=1e-3))
    for j in ("joint2", "joint5"):
        spec.add_sensor(name=f"{j}_pos", type=mujoco.mjtSensor.mjSENS_JOINTPOS,
                        objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=j)
    model = spec.compile()
    params = sysid.ParameterDict()

    def set_joint(spec_, joint, attr, value):
        cur = getattr(spec_.joint(joint), attr)
        if np.ndim(cur) > 0:  # e.g. damping is a vector in MuJoCo 3.17's MjSpec
            cur = np.array(cur, dtype=float)
            cur[0] = value
            value = cur
        setattr(spec_.joint(joint), attr, value)

    def joint_param(name, attr, joint, nominal, lo, hi):
        params.add(sysid.Parameter(
            name, nominal=nominal, min_value=lo, max_value=hi,
            modifier=lambda s, p, j=joint, a=attr: set_joint(s, j, a, p.value[0])))

    for j, jn in ((0, "joint2"), (1, "joint5")):
        joint_param(f"ia{jn[-1]}", "armature", jn, float(prior.actuators.armature[j]), 1e-4, 0.1)
        joint_param(f"fv{jn[-1]}", "damping", jn, 0.01, 0.0, 0.2)
        joint_param(f"fc{jn[-1]}", "frictionloss", jn, 0.01, 0.0, 0.2)
    for k, body in ((1, "link3"), (2, "link4")):
        params.add(sysid.Parameter(
            f"m{body[-1]}", nominal=float(prior.mass[k]), min_value=0.05, max_value=0.5,
            modifier=lambda s, p, b=body: setattr(s.body(b), "mass", p.value[0])))
    sequences = []
    n_win = int(window_s * logs[0].rate_hz)
    data = mujoco.MjData(model)
    for log in logs:
        s = pre.preprocess(log, decimation=1)
        for k0 in range(n_win, log.n - 2 * n_win, n_win):
            sl = slice(k0, k0 + n_win)
            qpos, qvel = (np.asarray(x) for x in mjcf.assembled_qpos_qvel(
                prior, jnp.asarray(s.theta[k0]), jnp.asarray(s.omega[k0])))
            data.qpos[:], data.qvel[:] = qpos, qvel
            init = sysid.create_initial_state(model, data.qpos, data.qvel, data.act)
            t = log.t[sl] - log.t[k0]
            ctrl = sysid.TimeSeries(t, log.tau[sl])
            sens = sysid.TimeSeries.from_names(t, log.theta[sl], model)
            sequences.append(sysid.ModelSequences(f"w{len(sequences)}", spec, "measured",
                                                  init, ctrl, sens))
    if max_windows is not None and len(sequences) > max_windows:
        pick = np.linspace(0, len(sequences) - 1, max_windows).round().astype(int)
        sequences = [sequences[i] for i in pick]
    residual_fn = sysid.build_residual_fn(models_sequences=sequences)
    t0 = time.perf_counter()
    opt, info = sysid.optimize(initial_params=params, residual_fn=residual_fn,
                               optimizer="mujoco")
    seconds = time.perf_counter() - t0
    pi = np.asarray(reg.vector_from_params(prior)).copy()
    for name in ("ia2", "fv2", "fc2", "ia5", "fv5", "fc5"):
        pi[reg.index(name)] = float(opt[name].value[0])
    for k in (3, 4):
        sl = reg.link_slice(k)
        ratio = float(opt[f"m{k}"].value[0]) / pi[sl][0]
        pi[sl] = pi[sl] * ratio  # mass scales the link's first moment and inertia alike
    return pi, seconds, {"windows": len(sequences)}


PLANTS = ("analytic", "mujoco", "backlash")


def robot(name):
    """(plant, true params) of a benchmark robot."""
    truth = gen.hidden_robot()
    if name == "analytic":
        return gen.default_plant(truth), truth
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant

    if name == "backlash":
        from fivebar_jax.model.drive import DriveParams

        deg = np.pi / 180.0
        truth = truth.replace(drive=DriveParams(
            latency=np.asarray(0.0), current_time_constant=np.zeros(2),
            stiffness=np.full(2, 8000.0), damping=np.full(2, 0.6),
            backlash=np.full(2, 0.15 * deg), transmission="compliant"))
    return MuJoCoCPlant.create(truth, timestep=1e-4, integrator="RK4", nthread=1), truth


def method_row(params, report, method, held_trace, held_path, truth_pi, base, prior):
    pi = np.asarray(reg.vector_from_params(params))
    est_pi = np.array([report["standard_parameters"][method][n] for n in reg.PARAM_NAMES])
    hs = pre.preprocess(logio.read_log(held_path, prior), report["cutoff_hz"], report["filter"])
    return {
        "heldout_exact": val.exact_state_errors(held_trace, prior, est_pi, 1000.0),
        "heldout_filtered": {k: report["holdout_error"][method]["idim"][0][k]
                             for k in ("kept", "all")},
        "truth_heldout_filtered": {k: v for k, v in val.idim_errors(hs, prior, truth_pi).items()
                                   if k in ("kept", "all")},
        "key_errors": key_errors(pi, truth_pi, base),
    }


def bench_plant(name, args, prior, base):
    plant, truth = robot(name)
    folder = tempfile.mkdtemp(prefix=f"bench-ident-{name}-")
    traces = []
    t0 = time.perf_counter()
    paths = gen.generate_logs(folder, plant=plant, n_runs=args.runs + 1,
                              duration=args.duration, seed=1, traces=traces)
    out = {"generate_s": time.perf_counter() - t0,
           "logs": f"{args.runs} x {args.duration:g} s at 1 kHz + 1 held out"}
    fit, held = paths[:-1], paths[-1:]
    truth_pi = np.asarray(reg.vector_from_params(truth))
    out["truth_heldout_exact"] = val.exact_state_errors(traces[-1], prior, truth_pi, 1000.0)
    methods = ("lmi", "oe") if args.oe else ("lmi",)
    for method in methods:
        t0 = time.perf_counter()
        params, report = pipeline.identify(fit, method=method, holdout=held, prior=prior)
        row = method_row(params, report, method, traces[-1], held[0], truth_pi, base, prior)
        row["wall_s_incl_jit_and_holdout"] = time.perf_counter() - t0
        row["settings"] = {"filter": report["filter"], "cutoff_hz": report["cutoff_hz"],
                           "latency_s": report["drive"].get("latency_s")}
        if method == "oe":
            oe = report["output_error"]
            row["settings"].update({k: oe[k] for k in ("substeps", "coulomb_smoothing",
                                                       "smoothing_residuals", "loss_history")})
            row["heldout_closed_loop_filtered"] = {
                m: report["holdout_error"][m]["closed_loop"][0]["filtered"]
                for m in ("lmi", "oe")}
        out[f"ours_{method}"] = row
        print(name, method, json.dumps(row, indent=1), flush=True)
    if args.filter_sweep:
        fc = out["ours_lmi"]["settings"]["cutoff_hz"]
        sweep = []
        for filt, cut in (("butter", 0.5 * fc), ("butter", 2.0 * fc), ("savgol", fc),
                          ("savgol", 2.0 * fc)):
            params, report = pipeline.identify(fit, method="lmi", holdout=held, prior=prior,
                                               cutoff_hz=cut, filter=filt, ranges=False)
            row = method_row(params, report, "lmi", traces[-1], held[0], truth_pi, base, prior)
            sweep.append({"filter": filt, "cutoff_hz": cut, **row})
            print(name, filt, cut, row["heldout_exact"], row["heldout_filtered"], flush=True)
        out["filter_sweep_lmi"] = sweep
    if not args.skip_sysid:
        logs = logio.read_logs(fit, prior)
        pi_s, sec, info = run_sysid(logs, prior, window_s=args.sysid_window_s,
                                    max_windows=args.sysid_windows)
        hs = pre.preprocess(logio.read_log(held[0], prior), out["ours_lmi"]["settings"][
            "cutoff_hz"])
        out["mujoco_sysid"] = {
            "wall_s": sec, **info, "settings": {"window_s": args.sysid_window_s,
                                                "optimizer": "mujoco",
                                                "parameters": "armature, damping, "
                                                "frictionloss of joints 2/5; mass of links 3/4"},
            "heldout_exact": val.exact_state_errors(traces[-1], prior, pi_s, 1000.0),
            "heldout_filtered": {k: v for k, v in val.idim_errors(hs, prior, pi_s).items()
                                 if k in ("kept", "all")},
            "key_errors": key_errors(pi_s, truth_pi, base)}
        print(name, "sysid", json.dumps(out["mujoco_sysid"], indent=1), flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", default=",".join(PLANTS),
                    help=f"comma-separated, from {PLANTS}")
    ap.add_argument("--runs", type=int, default=4, help="fit runs per plant (+1 held out)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds per run")
    ap.add_argument("--oe", action="store_true", help="also run the output-error refinement")
    ap.add_argument("--skip-sysid", action="store_true")
    ap.add_argument("--sysid-windows", type=int, default=None,
                    help="fit sysid on this many evenly spaced 0.5 s windows (default all)")
    ap.add_argument("--sysid-window-s", type=float, default=0.5,
                    help="length of sysid's open-loop windows [s] (default %(default)s)")
    ap.add_argument("--no-filter-sweep", dest="filter_sweep", action="store_false")
    ap.add_argument("--out", default="benchmarks/results/identification.json")
    args = ap.parse_args(argv)
    plants = [p for p in args.plants.split(",") if p]
    bad = [p for p in plants if p not in PLANTS]
    if bad:
        ap.error(f"unknown plant(s) {bad}; choose from {PLANTS}")
    prior = gen.cad_prior()
    base = reg.base_parameters(prior)
    result = {"settings": {k: getattr(args, k) for k in (
        "runs", "duration", "oe", "sysid_windows", "sysid_window_s", "filter_sweep")}}
    for name in plants:
        result[name] = bench_plant(name, args, prior, base)
    from fivebar_jax.io.atomic import write_json_atomic

    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
