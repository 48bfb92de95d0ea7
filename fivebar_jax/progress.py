"""Progress bars for long work (tqdm on stderr)."""

from __future__ import annotations

import os

from tqdm.auto import tqdm

__all__ = ["progress"]


def progress(iterable=None, total=None, desc=None, **kw):
    """A tqdm progress bar on stderr (quiet when stderr is not a terminal and CI is set)."""
    disable = kw.pop("disable", None)
    if disable is None:
        disable = bool(os.environ.get("CI")) and not os.isatty(2)
    return tqdm(iterable, total=total, desc=desc, disable=disable, dynamic_ncols=True, **kw)
