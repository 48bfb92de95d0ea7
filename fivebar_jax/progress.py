"""Progress bars for long work (tqdm on stderr).

A bar says "compiling" until its first step is done: the first step of a jitted loop is where
XLA compiles, often the longest wait of the run, and a bar standing at 0 % through it reads as
a hang. Bars are drawn only when stderr is a terminal (redirected output stays free of bar
frames); FIVEBAR_PROGRESS=1 draws them anyway, FIVEBAR_PROGRESS=0 never. Each step also
raises an interrupt that Python dropped inside a callback (``interrupts``).
"""

from __future__ import annotations

import os
import sys

from tqdm.auto import tqdm

from fivebar_jax import interrupts

__all__ = ["progress", "bars_enabled"]


def bars_enabled() -> bool:
    """Whether bars are drawn: FIVEBAR_PROGRESS=1/0 if set, else whether stderr is a terminal."""
    forced = os.environ.get("FIVEBAR_PROGRESS")
    if forced in ("0", "1"):
        return forced == "1"
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


class _Bar(tqdm):
    """tqdm whose description carries " (compiling)" until the first step is counted."""

    def __init__(self, iterable=None, desc=None, compiling=True, **kw):
        self._final_desc = desc
        self._compiling = bool(compiling)
        label = f"{desc}: compiling" if compiling and desc else ("compiling" if compiling
                                                                  else desc)
        super().__init__(iterable, desc=label, **kw)

    def update(self, n=1):
        interrupts.raise_if_interrupted()  # one that Python dropped inside a callback
        if self._compiling and n:
            self._compiling = False
            self.set_description_str(self._final_desc or "", refresh=False)
        return super().update(n)

    def __iter__(self):
        if self.disable:
            for x in self.iterable:
                yield x
                interrupts.raise_if_interrupted()
            return
        try:  # counted by update() after each item, so "compiling" lasts the first item
            for x in self.iterable:
                yield x
                self.update(1)
        finally:
            self.close()


def progress(iterable=None, total=None, desc=None, compiling=True, **kw):
    """A tqdm progress bar on stderr; ``disable=True`` or a stderr that is not a terminal
    (``bars_enabled``) keeps it quiet. compiling: label the bar "compiling" until its first
    step (the first step of jitted work compiles it)."""
    disable = bool(kw.pop("disable", False)) or not bars_enabled()
    if iterable is not None and total is None and hasattr(iterable, "__len__"):
        total = len(iterable)
    return _Bar(iterable, total=total, desc=desc, compiling=compiling, disable=disable,
                dynamic_ncols=True, **kw)
