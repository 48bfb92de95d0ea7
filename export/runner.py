"""Build and drive the C runtime (export/runtime/) from Python (fivebar_jax.export.runner).

    rt = build_runtime("build/runtime")                   # CMake + the C compiler -> fivebar-rt
    result = run_simulated("gains.toml", 10.0, "build/runtime", out_dir="out/rt")
    result["tracking"]["max_error_encoder_reading_rad"], result["loop"]["overruns"]

``eval_torques``, ``step_controller`` and ``model_terms`` pipe arrays through the ``fivebar-rt
eval | step | model`` commands (CSV in, CSV out at 17 significant digits): the parity tests
and anyone else can hold the C code to another implementation with them.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
import subprocess

import numpy as np

from fivebar_jax.io.atomic import write_text_atomic
from fivebar_jax.export.gainfile import ERROR_CODES, GainFileError

EVAL_COLUMNS = ("theta2", "theta5", "omega2", "omega5", "theta2_ref", "theta5_ref",
                "omega2_ref", "omega5_ref", "alpha2_ref", "alpha5_ref", "int_e2", "int_e5")
EVAL_OUTPUT = ("tau2", "tau5", "tau2_sat", "tau5_sat")
STEP_COLUMNS = ("theta2", "theta5", "theta_prev2", "theta_prev5", "omega_prev2", "omega_prev5",
                "int_e_prev2", "int_e_prev5", "tau_cmd_prev2", "tau_cmd_prev5", "tau_sat_prev2",
                "tau_sat_prev5", "theta2_ref", "theta5_ref", "omega2_ref", "omega5_ref",
                "alpha2_ref", "alpha5_ref")
MODEL_COLUMNS = ("theta2", "theta5", "omega2", "omega5", "alpha2", "alpha5", "tau2", "tau5",
                 "x", "y", "vx", "vy", "ax", "ay")
REFERENCE_COLUMNS = ("t", "theta2_ref", "theta5_ref", "omega2_ref", "omega5_ref", "alpha2_ref",
                     "alpha5_ref")


class RuntimeBuildError(RuntimeError):
    """The C runtime could not be configured, built or run (missing cmake/compiler, ...)."""


def runtime_source_dir() -> pathlib.Path:
    """The C sources (CMakeLists.txt, include/, src/, tests/, fuzz/, bench/)."""
    return pathlib.Path(__file__).resolve().parent / "runtime"


def build_runtime(build_dir, *, build_type: str = "Release", sanitize: bool = False,
                  fuzz: bool = False, compiler: str | None = None, jobs: int | None = None,
                  timeout: float = 600.0) -> pathlib.Path:
    """Configure and build the runtime with CMake in ``build_dir``; returns the path of
    ``fivebar-rt``. Rebuilding an existing folder only recompiles what changed.

    sanitize: AddressSanitizer + UndefinedBehaviorSanitizer; fuzz: also the libFuzzer target
    (needs clang, e.g. compiler="clang").
    """
    cmake = shutil.which("cmake")
    if cmake is None:
        raise RuntimeBuildError("cmake not found: the C runtime needs CMake >= 3.16 and a C99 "
                                "compiler (e.g. apt-get install cmake gcc)")
    build_dir = pathlib.Path(build_dir).resolve()
    build_dir.mkdir(parents=True, exist_ok=True)
    configure = [cmake, "-S", str(runtime_source_dir()), "-B", str(build_dir),
                 f"-DCMAKE_BUILD_TYPE={build_type}",
                 f"-DFIVEBAR_SANITIZE={'ON' if sanitize else 'OFF'}",
                 f"-DFIVEBAR_FUZZ={'ON' if fuzz else 'OFF'}"]
    if compiler:
        configure.append(f"-DCMAKE_C_COMPILER={compiler}")
    _run_checked(configure, "configure", timeout)
    _run_checked([cmake, "--build", str(build_dir), "-j", str(jobs or os.cpu_count() or 1)],
                 "build", timeout)
    rt = build_dir / "fivebar-rt"
    if not rt.exists():
        raise RuntimeBuildError(f"build finished but {rt} is missing")
    return rt


def _run_checked(cmd, what, timeout):
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RuntimeBuildError(f"C runtime {what}: timed out after {timeout} s") from None
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise RuntimeBuildError(f"C runtime {what} failed ({' '.join(cmd[:3])} ...):\n{tail}")
    return proc


def _rt_path(rt_or_build_dir) -> pathlib.Path:
    p = pathlib.Path(rt_or_build_dir)
    return p / "fivebar-rt" if p.is_dir() else p


def _pipe(rt, command, gain_file, columns, rows, timeout) -> tuple[list[str], np.ndarray]:
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != len(columns):
        raise ValueError(f"fivebar-rt {command}: expected an (N, {len(columns)}) array, got "
                         f"{rows.shape}")
    buf = io.StringIO()
    buf.write(",".join(columns) + "\n")
    np.savetxt(buf, rows, delimiter=",", fmt="%.17g")
    proc = subprocess.run([str(_rt_path(rt)), command, "--gains", str(gain_file)],
                          input=buf.getvalue(), capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise _runtime_error(proc, command)
    lines = proc.stdout.splitlines()
    header = lines[0].split(",")
    data = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", ndmin=2)
    return header, data.reshape(len(rows), len(header))


def _runtime_error(proc, command):
    msg = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
    msg = msg.removeprefix("fivebar-rt: error: ")
    for code in ERROR_CODES:
        if code != "FB_OK" and msg.endswith(f"[{code}]"):
            return GainFileError(code, msg[: -len(code) - 3])
    return RuntimeBuildError(f"fivebar-rt {command}: {msg}")


def eval_torques(rt, gain_file, states, timeout: float = 300.0) -> np.ndarray:
    """``fivebar-rt eval``: states (N, 12) in EVAL_COLUMNS order -> (N, 4) = (tau2, tau5,
    tau2_sat, tau5_sat), the CTC torque before and after saturation."""
    return _pipe(rt, "eval", gain_file, EVAL_COLUMNS, states, timeout)[1]


def step_controller(rt, gain_file, rows, timeout: float = 300.0) -> dict:
    """``fivebar-rt step``: one controller tick per row (N, 18) in STEP_COLUMNS order (raw
    angles, previous state, references) -> dict of (N, 2) arrays: theta_m, omega, int_e,
    tau_cmd, tau_sat, tau_applied."""
    header, data = _pipe(rt, "step", gain_file, STEP_COLUMNS, rows, timeout)
    return _pairs(header, data)


def model_terms(rt, gain_file, rows, timeout: float = 300.0) -> dict:
    """``fivebar-rt model``: kinematics and dynamics terms per row (N, 14) in MODEL_COLUMNS
    order -> dict name -> (N,) array (x, y, theta3, theta4, J00..J11, Ji.., Jp.., type1, type2,
    M00..M11, Cw2, Cw5, g2, g5, fric2, fric5, tau_id2, tau_id5, alpha_fd2, alpha_fd5, bias3,
    bias4, ik2, ik5, iak_theta2, ..., q2, q5)."""
    header, data = _pipe(rt, "model", gain_file, MODEL_COLUMNS, rows, timeout)
    return {name: data[:, i] for i, name in enumerate(header)}


def _pairs(header, data) -> dict:
    out = {}
    for i in range(0, len(header), 2):
        out[header[i][:-1]] = data[:, i:i + 2]
    return out


def reference_csv_text(reference, rate_hz: float = 1000.0) -> str:
    """CSV text of a reference (theta, omega, alpha), each (T, 2), one row per tick, in the
    form ``fivebar-rt run --reference FILE`` reads."""
    th, w, a = (np.asarray(x, dtype=float) for x in reference)
    t = np.arange(th.shape[0]) / rate_hz
    buf = io.StringIO()
    buf.write(",".join(REFERENCE_COLUMNS) + "\n")
    np.savetxt(buf, np.column_stack([t, th, w, a]), delimiter=",", fmt="%.17g")
    return buf.getvalue()


def write_reference_csv(path, reference, rate_hz: float = 1000.0) -> str:
    write_text_atomic(path, reference_csv_text(reference, rate_hz))
    return str(path)


def run_simulated(gain_file, duration: float, build_dir, *, out_dir, reference=None,
                  plant_file=None, integrator: str = "rk4", substeps: int = 1,
                  fast: bool = False, realtime: bool = True, truth: bool = True,
                  extra_args=(), timeout: float | None = None) -> dict:
    """Build (if needed) and run ``fivebar-rt run`` on the simulated robot.

    gain_file: the exported gain file; duration [s]; build_dir: CMake build folder (built here
    when fivebar-rt is missing); out_dir: where run.csv (the log, identification format),
    run.json (loop statistics), truth.csv (the simulated robot's true state) and
    reference.csv go. reference: None for the paper's circle computed in C, or (theta, omega,
    alpha) arrays (T, 2) written to reference.csv. plant_file: a plant file (schema
    fivebar-plant/1); default: the gain file's model. fast: no sleeping (tests); realtime:
    try SCHED_FIFO 49 + mlockall (a warning when not permitted).

    Returns the statistics JSON as a dict plus "log", "stats", "truth", "stdout",
    "returncode"; "fault" is "none" unless the runtime entered its safe state.
    Raises GainFileError when the runtime refuses the gain file, RuntimeBuildError otherwise.
    """
    build_dir = pathlib.Path(build_dir)
    rt = build_dir / "fivebar-rt"
    if not rt.exists():
        rt = build_runtime(build_dir)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log, stats, truth_path = out_dir / "run.csv", out_dir / "run.json", out_dir / "truth.csv"
    cmd = [str(rt), "run", "--gains", str(gain_file), "--backend", "sim",
           "--duration", repr(float(duration)), "--log", str(log), "--stats", str(stats),
           "--integrator", integrator, "--substeps", str(int(substeps))]
    if reference is not None:
        rate = _rate_of(gain_file)
        ref_path = write_reference_csv(out_dir / "reference.csv", reference, rate)
        cmd += ["--reference", ref_path]
    if plant_file is not None:
        cmd += ["--plant", str(plant_file)]
    if truth:
        cmd += ["--truth", str(truth_path)]
    if fast:
        cmd.append("--fast")
    if not realtime:
        cmd.append("--no-rt")
    cmd += list(extra_args)
    if timeout is None:
        timeout = 60.0 + (0.0 if fast else 2.0 * duration)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode not in (0, 1):  # 1: the loop ran and entered its safe state
        raise _runtime_error(proc, "run")
    with open(stats) as f:
        result = json.load(f)
    result.update(log=str(log), stats=str(stats), truth=str(truth_path) if truth else None,
                  stdout=proc.stdout, stderr=proc.stderr, returncode=proc.returncode)
    return result


def _rate_of(gain_file) -> float:
    from fivebar_jax.export.gainfile import read_gain_file

    return float(read_gain_file(gain_file).config.rate_hz)


def read_csv(path) -> dict:
    """A CSV written by fivebar-rt (``#`` comments, a header row) -> dict name -> (T,) array."""
    with open(path) as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    header = lines[0].strip().split(",")
    data = np.loadtxt(io.StringIO("".join(lines[1:])), delimiter=",", ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header)}


__all__ = ["RuntimeBuildError", "runtime_source_dir", "build_runtime", "run_simulated",
           "eval_torques", "step_controller", "model_terms", "write_reference_csv",
           "reference_csv_text", "read_csv", "EVAL_COLUMNS", "STEP_COLUMNS", "MODEL_COLUMNS"]
