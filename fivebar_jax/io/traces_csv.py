"""Recorded rollouts as one CSV (``fivebar montecarlo``'s worst_cases.csv; docs/formats.md).

Columns: case (rank, 0 = the worst), rollout (its index in the study), t [s], then per joint
j = 2, 5: theta_ref_j, theta_j (true link angle), theta_measured_j (the encoder's reading)
and error_j (theta_ref_j - theta_j) [rad], tau_j (applied torque) [N m]. One row per case
and tick; written atomically.
"""

from __future__ import annotations

import io

import numpy as np

from fivebar_jax.io.atomic import write_text_atomic

COLUMNS = ("case", "rollout", "t") + tuple(
    f"{q}_{j}" for q in ("theta_ref", "theta", "theta_measured", "error", "tau") for j in (2, 5))


def write_traces_csv(path, t, theta_ref, cases: dict) -> str:
    """t (T,) [s]; theta_ref (T, 2); cases: "index" (k,), "theta", "theta_measured",
    "error", "tau" (k, T, 2) each. Returns the path."""
    t = np.asarray(t, dtype=float)
    ref = np.asarray(theta_ref, dtype=float)
    rows = []
    for rank, index in enumerate(np.asarray(cases["index"])):
        cols = [np.full_like(t, rank), np.full_like(t, index), t, ref[:, 0], ref[:, 1]]
        for q in ("theta", "theta_measured", "error", "tau"):
            a = np.asarray(cases[q][rank], dtype=float)
            cols += [a[:, 0], a[:, 1]]
        rows.append(np.stack(cols, axis=1))
    buf = io.StringIO()
    fmt = ["%d", "%d", "%.6f"] + ["%.9g"] * (len(COLUMNS) - 3)
    np.savetxt(buf, np.concatenate(rows) if rows else np.zeros((0, len(COLUMNS))),
               delimiter=",", header=",".join(COLUMNS), comments="", fmt=fmt)
    write_text_atomic(path, buf.getvalue())
    return str(path)
