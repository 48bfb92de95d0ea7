"""matplotlib on the Agg backend, imported on first use, and atomic PNG writes."""

from __future__ import annotations

import os
import tempfile

__all__ = ["plt", "save_figure"]  # noqa: F822 (plt: module __getattr__)


def _pyplot():
    """matplotlib.pyplot on the Agg backend, imported on first use (progress bars and JSON
    summaries do not pay for it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot

    return matplotlib.pyplot


def __getattr__(name):  # ``from fivebar_jax.plots.figure import plt``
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
