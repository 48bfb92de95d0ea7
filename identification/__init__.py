"""Identification of the five-bar's inertia, armature and friction from logged runs.

    from fivebar_jax.identification import identify, generate_logs
    paths = generate_logs("runs/logs", n_runs=5)               # realistic test logs
    params, report = identify(paths[:4], method="lmi", holdout=paths[4:])

Modules: ``logio`` (read + validate logs, chunk by chunk), ``preprocess`` (filtering,
differentiation, reversals, decimation, a window at a time), ``regressor`` (tau = Y pi by
autodiff, base parameters), ``estimators`` (the compressed equations; LS, WLS, LMI, output
error, nonlinear friction), ``validation`` (errors, plots), ``excitation`` (optimised
Fourier excitation), ``generate`` (test logs), ``pipeline`` (``identify``).
"""

from fivebar_jax.identification.generate import generate_logs  # noqa: F401
from fivebar_jax.identification.logio import LogError, read_log, read_logs  # noqa: F401
from fivebar_jax.identification.pipeline import identify  # noqa: F401
