"""Signals that end a command as Ctrl-C does, and a check that none of them is lost.

Python raises a signal handler's exception wherever the interpreter happens to be. When that
is inside a callback whose exceptions Python only reports ("Exception ignored in ...": a gc
callback such as XLA's, a ``__del__``), the interrupt is printed and dropped, and the command
runs on. The handler therefore also records the signal, and ``raise_if_interrupted``, which
every progress bar step calls, raises it again until the command has handled it (``clear``).
"""

from __future__ import annotations

import signal

__all__ = ["Interrupted", "on_signal", "raise_if_interrupted", "clear"]

_pending: int | None = None  # the signal number of an interrupt not yet handled


class Interrupted(KeyboardInterrupt):
    """A signal that ends the command as Ctrl-C does (SIGINT, SIGTERM); ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def on_signal(signum, frame):
    """The handler: record the signal, then raise ``Interrupted``."""
    global _pending
    _pending = signum
    raise Interrupted(signum)


def raise_if_interrupted() -> None:
    """Raise ``Interrupted`` again if a signal came and was not handled yet."""
    if _pending is not None:
        raise Interrupted(_pending)


def clear() -> None:
    """The interrupt is handled (or a new command starts): forget it."""
    global _pending
    _pending = None
