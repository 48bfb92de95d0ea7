"""Peers of ``bench_rollout.py`` set up as their users would set them up, and the
accuracy-matched comparison.

* ``CPeer``: the C program of ``benchmarks/mujoco_c_peer`` (MuJoCo's C engine stepping the
  MJCF of ``plants.mjcf`` and the runtime's ``fb_controller_tick`` closing the loop, one MjData
  per thread, pthreads), built with CMake against the libmujoco and headers of the ``mujoco``
  wheel and the runtime's library; ``CPeer.run`` times a batch and returns its (B, 2) sse.
* ``mujoco_settings``: the MJCF / MJX settings of a peer row (timestep, integrator).
* ``accuracy_study``: each peer's deviation from a fine reference over a set of settings, then
  each peer's cheapest setting within a tolerance, timed at its batch.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent


def mujoco_settings(timestep: float, integrator: str):
    """``SimSettings`` of the MJCF / MJX plant at a MuJoCo ``timestep`` [s] and ``integrator``
    ("Euler": MuJoCo's semi-implicit Euler, or "RK4"); the solver settings stay the project's
    (Newton, 20 iterations, tolerance 1e-10; the loop constraint alone is a quadratic problem
    that one Newton step solves)."""
    from fivebar_jax.sim.plants.mjcf import SimSettings

    return SimSettings(timestep=float(timestep), integrator=integrator)


class CPeer:
    """The built ``mujoco_c_peer`` program and the files it reads for one problem."""

    def __init__(self, build_dir):
        cmake = shutil.which("cmake")
        if cmake is None:
            raise RuntimeError("cmake not found (the MuJoCo C peer is built with CMake)")
        self.build_dir = pathlib.Path(build_dir).resolve()
        for cmd in ([cmake, "-S", str(HERE / "mujoco_c_peer"), "-B", str(self.build_dir),
                     "-DCMAKE_BUILD_TYPE=Release", f"-DPython3_EXECUTABLE={sys.executable}"],
                    [cmake, "--build", str(self.build_dir), "-j", str(os.cpu_count() or 1)]):
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"building the MuJoCo C peer failed: {' '.join(cmd)}\n"
                                   f"{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
        self.exe = self.build_dir / "mujoco_c_peer"
        self.tmp = pathlib.Path(tempfile.mkdtemp(prefix="mujoco_c_peer_"))

    def files(self, params, gains, config, reference, settings, tag="run"):
        """Write the MJCF (of ``settings``), the gain file (params, gains, config) and the
        (T, 6) float64 reference; returns their paths."""
        from fivebar_jax.export.gainfile import make_gain_file, write_gain_file
        from fivebar_jax.sim.plants.mjcf import mjcf_xml

        d = self.tmp / tag
        d.mkdir(exist_ok=True)
        model = d / "fivebar.xml"
        model.write_text(mjcf_xml(params, settings))
        gain_file = d / "gains.toml"
        write_gain_file(gain_file, make_gain_file(params, gains, config))
        ref = d / "reference.bin"
        th, w, a = (np.asarray(x, np.float64) for x in reference)
        np.ascontiguousarray(np.concatenate([th, w, a], axis=1)).tofile(ref)
        return model, gain_file, ref

    def run(self, files, offsets, threads=None, repeats=2, cold_start=False, timeout=1200):
        """Run the batch of initial offsets (B, 2) [rad]; returns (the program's JSON: seconds
        = the best of ``repeats``, steps_per_s, ...; the (B, 2) sse)."""
        model, gain_file, ref = files
        offs = self.tmp / "offsets.bin"
        sse = self.tmp / "sse.bin"
        np.ascontiguousarray(np.asarray(offsets, np.float64)).tofile(offs)
        cmd = [str(self.exe), str(model), str(gain_file), str(ref), str(offs),
               "--threads", str(threads or os.cpu_count() or 1), "--repeats", str(repeats),
               "--sse", str(sse), "--cold-start", "1" if cold_start else "0"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(f"mujoco_c_peer failed ({proc.returncode}): {proc.stderr}")
        return json.loads(proc.stdout), np.fromfile(sse).reshape(-1, 2)

    def close(self):
        shutil.rmtree(self.tmp, ignore_errors=True)


def c_peer_parity(peer: CPeer, params, gains, config, reference, settings, offsets):
    """The C peer against ``rollout`` on ``plants.mujoco_c.MuJoCoCPlant`` (MuJoCo's C engine
    through ``mujoco.rollout``, the JAX controller) for the same robots: max relative sse
    difference, with the C peer's solver warm start zeroed each tick as that plant's state
    vector does (``cold_start``) and kept (as the peer runs)."""
    from fivebar_jax.sim.plants.mujoco_c import MuJoCoCPlant, rollout_mujoco_c

    files = peer.files(params, gains, config, reference, settings, tag="parity")
    plant = MuJoCoCPlant.create(params, settings)
    _, s = rollout_mujoco_c(plant, params, gains, reference, config,
                            theta0=jnp.asarray(reference[0][0]) + jnp.asarray(offsets),
                            record=False)
    want = np.asarray(s.sse)
    out = {"batch": int(len(offsets)), "settings": settings.to_dict(),
           "quantize": bool(config.quantize)}
    for key, cold in (("cold_start", True), ("warm_start", False)):
        _, got = peer.run(files, offsets, repeats=1, cold_start=cold)
        out[f"max_rel_sse_diff_{key}"] = float(np.max(np.abs(got - want) / np.abs(want)))
    return out


# ---- accuracy-matched comparison ------------------------------------------------------------

def _theta_traces(plant, params, gains, config, reference, offsets):
    """(B, T, 2) true joint angles of ``rollout`` from each initial offset."""
    from fivebar_jax.sim.rollout import rollout

    def one(off):
        trace, _ = rollout(plant, params, gains, reference, config,
                           theta0=reference[0][0] + off, singularity_check=False)
        return trace.theta

    return np.asarray(jax.jit(jax.vmap(one))(offsets), np.float64)


def accuracy_study(params, gains, config, reference, offsets, candidates, timers, fine_substeps=100):
    """Deviation of every candidate setting from a fine reference, and its throughput.

    params: the plant and controller model (the same); reference: (theta, omega, alpha) (T, 2)
    float64; offsets (B, 2) float64; candidates: {peer: [(label, make_plant(dtype) or None,
    dtype, settings dict), ...]} where make_plant builds a plant for ``rollout`` (None: the
    setting is evaluated by ``timers`` only); timers: {peer: f(label) -> row with steps_per_s
    (and batch)}. The fine reference: the analytic plant, RK4 with ``fine_substeps`` substeps
    per tick, float64. Returns {"fine": ..., "rows": [...]}: per candidate the max abs
    difference of the joint angles from the fine reference over all ticks and offsets [rad].
    """
    from fivebar_jax.sim.plants.analytic import AnalyticPlant

    fine_plant = AnalyticPlant(params, "rk4", fine_substeps)
    fine = _theta_traces(fine_plant, params, gains, config, reference, offsets)
    check = _theta_traces(AnalyticPlant(params, "rk4", fine_substeps // 2), params, gains,
                          config, reference, offsets)
    rows = []
    for peer, cands in candidates.items():
        for label, make_plant, dtype, settings in cands:
            cast = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)  # noqa: E731
            t0 = time.perf_counter()
            try:
                with jax.enable_x64(dtype == jnp.float64):
                    theta = _theta_traces(make_plant(cast(params)), cast(params), cast(gains),
                                          config, cast(tuple(reference)), cast(offsets))
            except Exception as exc:  # noqa: BLE001 (a peer that fails is a row, not a crash)
                rows.append({"peer": peer, "setting": label, "settings": settings,
                             "error": f"{type(exc).__name__}: {str(exc)[:300]}"})
                print(f"  accuracy {peer:10s} {label:34s}: {rows[-1]['error']}", flush=True)
                continue
            err_s = time.perf_counter() - t0
            dev = float(np.max(np.abs(theta - fine)))
            row = {"peer": peer, "setting": label, "dtype": jnp.dtype(dtype).name,
                   "settings": settings, "max_abs_dtheta_vs_fine_rad": dev,
                   "error_run_s": err_s}
            print(f"  accuracy {peer:10s} {label:34s}: max |dtheta| vs fine {dev:.2e} rad",
                  flush=True)
            rows.append(row)
    for row in rows:
        if "error" in row:
            continue
        try:
            timed = timers[row["peer"]](row["setting"])
        except Exception as exc:  # noqa: BLE001
            timed = {"timing_error": f"{type(exc).__name__}: {str(exc)[:300]}"}
        row.update(timed)
        print(f"  timed    {row['peer']:10s} {row['setting']:34s}: "
              f"{timed.get('steps_per_s', float('nan')):.3g} steps/s (batch "
              f"{timed.get('batch')})", flush=True)
    return {"fine": {"plant": f"analytic, RK4, {fine_substeps} substeps per tick, float64",
                     "self_check_max_abs_dtheta_rad": float(np.max(np.abs(fine - check))),
                     "self_check": f"against RK4 with {fine_substeps // 2} substeps"},
            "offsets": int(len(offsets)), "ticks": int(fine.shape[1]), "rows": rows}


def matched_table(study, tolerance, anchor=None):
    """Each peer's fastest row whose deviation is <= tolerance [rad] (None where no setting
    reaches it), with its speed relative to ``anchor`` (a peer name)."""
    best = {}
    for row in study["rows"]:
        if "steps_per_s" in row and row["max_abs_dtheta_vs_fine_rad"] <= tolerance:
            cur = best.get(row["peer"])
            if cur is None or row["steps_per_s"] > cur["steps_per_s"]:
                best[row["peer"]] = row
    out = {"tolerance_rad": tolerance, "peers": {}}
    ref = best.get(anchor, {}).get("steps_per_s") if anchor else None
    for peer in {r["peer"] for r in study["rows"]}:
        row = best.get(peer)
        out["peers"][peer] = None if row is None else {
            "setting": row["setting"], "dtype": row["dtype"], "batch": row.get("batch"),
            "steps_per_s": row["steps_per_s"],
            "max_abs_dtheta_vs_fine_rad": row["max_abs_dtheta_vs_fine_rad"],
            "anchor_speedup": (ref / row["steps_per_s"]) if ref else None}
    return out
