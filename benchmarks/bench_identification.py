"""Identification benchmark: this package's IDIM-LMI (+ output error) against MuJoCo's own
toolbox ``mujoco.sysid`` on the same generated logs (4 runs x 8 s at 1 kHz, mismatched CTC,
quantised encoder, 0.005 N m torque noise; one more run held out).

    python benchmarks/bench_identification.py [--plant analytic|mjx] [--oe] [--skip-sysid]

mujoco.sysid needs ``pip install "mujoco[sysid]==3.17.0"`` (adds tabulate, plotly, imageio,
imageio-ffmpeg, narwhals, psutil; keeps mujoco 3.17.0). It fits in open loop (simulate the
logged torques, compare the joint angles), so the logs are cut into windows that start from
the logged state, as its docs advise for long horizons. Its parameters: armature, damping and
frictionloss of both motors and the masses of links 3 and 4 (the payload is folded into link
3 for the truth). Accuracy: the reflected inertia / friction errors against the hidden robot,
and the held-out torque error of the inverse model (ours) or of MuJoCo's inverse dynamics
(sysid's model) on the held-out run's filtered motion.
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


def model_torque_error(pi, truth, prior, samples):
    """Relative RMS of inverse dynamics of the estimate vs the hidden robot on the held-out
    filtered motion (noise-free measure of the model)."""
    th, w, a = (jnp.asarray(x) for x in (samples.theta, samples.omega, samples.alpha))
    from fivebar_jax import inverse_dynamics

    est = np.asarray(inverse_dynamics(reg.params_from_vector(jnp.asarray(pi), prior), th, w, a))
    ref = np.asarray(inverse_dynamics(truth, th, w, a))
    return val.relative_rms(est, ref)


def run_sysid(logs, prior, window_s=0.5):
    """mujoco.sysid on windows of the logs; returns (standard pi, seconds, info)."""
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", choices=("analytic", "mjx"), default="analytic")
    ap.add_argument("--oe", action="store_true", help="also run the output-error refinement")
    ap.add_argument("--skip-sysid", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/identification.json")
    args = ap.parse_args(argv)
    truth, prior = gen.hidden_robot(), gen.cad_prior()
    folder = tempfile.mkdtemp(prefix="bench-ident-")
    plant = None
    if args.plant == "mjx":
        from fivebar_jax.sim.plants.mjx import MJXPlant

        plant = MJXPlant.create(truth)
    t0 = time.perf_counter()
    paths = gen.generate_logs(folder, plant=plant, n_runs=5, duration=8.0, seed=1)
    gen_s = time.perf_counter() - t0
    fit, held = paths[:4], paths[4:]
    base = reg.base_parameters(prior)
    truth_pi = np.asarray(reg.vector_from_params(truth))
    result = {"plant": args.plant, "generate_s": gen_s, "logs": "4 x 8 s at 1 kHz + 1 held out"}
    for method in (("lmi", "oe") if args.oe else ("lmi",)):
        t0 = time.perf_counter()
        params, report = pipeline.identify(fit, method=method, holdout=held, prior=prior)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        pipeline.identify(fit, method=method, prior=prior)
        warm = time.perf_counter() - t0
        pi = np.asarray(reg.vector_from_params(params))
        hs = pre.preprocess(logio.read_log(held[0], prior), report["cutoff_hz"])
        result[f"ours_{method}"] = {
            "wall_s_cold_incl_jit_and_holdout": cold, "wall_s_warm": warm,
            "key_errors": key_errors(pi, truth_pi, base),
            "heldout_idim_rel_rms": report["holdout_error"][method]["idim"][0]["all"],
            "heldout_closed_loop_rel_rms_filtered":
                report["holdout_error"][method]["closed_loop"][0]["filtered"],
            "model_vs_truth_rel_rms": model_torque_error(pi, truth, prior, hs),
        }
        print(method, json.dumps(result[f"ours_{method}"], indent=1), flush=True)
    hs = pre.preprocess(logio.read_log(held[0], prior))
    truth_sim = val.closed_loop_errors(logio.read_logs(held, prior), prior, truth_pi,
                                       hs.cutoff_hz)[0]
    result["truth_heldout_closed_loop_rel_rms_filtered"] = truth_sim["filtered"]
    result["truth_heldout_idim_rel_rms"] = val.idim_errors(hs, prior, truth_pi)["all"]
    if not args.skip_sysid:
        logs = logio.read_logs(fit, prior)
        pi_s, sec, info = run_sysid(logs, prior)
        result["mujoco_sysid"] = {
            "wall_s": sec, **info, "key_errors": key_errors(pi_s, truth_pi, base),
            "heldout_idim_rel_rms": val.idim_errors(hs, prior, pi_s)["all"],
            "model_vs_truth_rel_rms": model_torque_error(pi_s, truth, prior, hs)}
        print("sysid", json.dumps(result["mujoco_sysid"], indent=1), flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    from fivebar_jax.io.atomic import write_json_atomic

    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
