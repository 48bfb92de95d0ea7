"""What users see: PNG plots, JSON summaries and progress bars, all written atomically."""

from __future__ import annotations

import os
import tempfile

import numpy as np
from tqdm.auto import tqdm

from fivebar_jax.atomic import write_json_atomic

__all__ = ["plt", "save_figure", "write_summary", "progress", "to_jsonable"]


def _pyplot():
    """matplotlib.pyplot on the Agg backend, imported on first use (progress bars and JSON
    summaries do not pay for it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot

    return matplotlib.pyplot


def __getattr__(name):  # ``from fivebar_jax.reporting import plt``
    if name == "plt":
        return _pyplot()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def save_figure(fig, path, dpi: int = 120) -> str:
    """Save a matplotlib figure as PNG through a temporary file, close it, return the path."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        _pyplot().close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return str(path)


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


def progress(iterable=None, total=None, desc=None, **kw):
    """A tqdm progress bar on stderr (quiet when stderr is not a terminal and CI is set)."""
    disable = kw.pop("disable", None)
    if disable is None:
        disable = bool(os.environ.get("CI")) and not os.isatty(2)
    return tqdm(iterable, total=total, desc=desc, disable=disable, dynamic_ncols=True, **kw)
