"""Logged runs: the CSV contract shared by the simulator, the C runtime and identification.

CSV with a header row, one row per control tick, SI units, ``#`` comment lines allowed.
Required columns: t [s], theta2, theta5 [rad, encoder], tau2, tau5 [N m at the joint,
commanded]. Optional: omega2, omega5, theta2_ref, theta5_ref, omega2_ref, omega5_ref,
alpha2_ref, alpha5_ref, i2, i5 [A, motor current, instead of tau].
An optional sidecar NAME.json carries metadata (rate, gains, units, robot id).
"""

from __future__ import annotations

import io
import os

import numpy as np

from fivebar_jax.io.atomic import write_json_atomic, write_text_atomic

REQUIRED_COLUMNS = ("t", "theta2", "theta5", "tau2", "tau5")
OPTIONAL_COLUMNS = ("omega2", "omega5", "theta2_ref", "theta5_ref", "omega2_ref", "omega5_ref",
                    "alpha2_ref", "alpha5_ref", "i2", "i5")
ALL_COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS


def sidecar_path(path) -> str:
    root, _ = os.path.splitext(str(path))
    return root + ".json"


def write_log(path, columns: dict, metadata: dict | None = None, comment: str | None = None):
    """Write a log CSV (and its JSON sidecar if ``metadata``) atomically.

    columns: name -> (T,) array; names must be from the contract, the required ones present
    (``i2``/``i5`` may replace ``tau2``/``tau5``).
    """
    unknown = [c for c in columns if c not in ALL_COLUMNS]
    if unknown:
        raise ValueError(f"write_log: unknown column(s) {unknown}")
    have_tau = all(c in columns for c in ("tau2", "tau5"))
    have_i = all(c in columns for c in ("i2", "i5"))
    missing = [c for c in ("t", "theta2", "theta5") if c not in columns]
    if missing or not (have_tau or have_i):
        raise ValueError(f"write_log: missing required column(s) {missing or ['tau2', 'tau5']}")
    names = [c for c in ALL_COLUMNS if c in columns]
    data = np.column_stack([np.asarray(columns[c], dtype=float) for c in names])
    buf = io.StringIO()
    if comment:
        for line in comment.splitlines():
            buf.write(f"# {line}\n")
    buf.write(",".join(names) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.17g")
    write_text_atomic(path, buf.getvalue())
    if metadata is not None:
        write_json_atomic(sidecar_path(path), metadata)
