"""The JSON summaries every command writes for machines (arrays as lists, atomic writes)."""

from __future__ import annotations

import numpy as np

from fivebar_jax.io.atomic import write_json_atomic

__all__ = ["write_summary", "to_jsonable"]


def to_jsonable(x):
    """Arrays and numpy scalars -> lists and floats, recursively."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def write_summary(path, summary: dict) -> str:
    """Write the machine-readable JSON summary of a command."""
    write_json_atomic(path, to_jsonable(summary))
    return str(path)
