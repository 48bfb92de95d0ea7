"""A command's outputs as one transaction: refused when they exist (unless ``force``), written
into a temporary folder beside them and renamed into place at the end: all or nothing.

``OutputTransaction(paths, force, inputs)`` is a context manager around a command:

- On entry every output that exists is refused (``OutputExistsError``, naming it and
  ``--force``); with ``force`` it stays as it is for now. An output that is, or holds, the
  current folder or an input is never replaced.
- The command writes each output at ``tx.staged(path)`` (``tx.redirect(args)``: the command's
  arguments with every output path replaced by its staged one). That is inside a temporary
  folder created beside the output, on the same filesystem: ``PARENT/.NAME.tmp-HOST-PID-XXXX/NAME``
  (one such folder for the outputs of one parent folder; an output inside another output, a
  gains JSON in its plots folder, goes inside that one's staged folder). Folders above an
  output that do not exist yet are made inside the temporary folder too, the topmost of them
  renamed into place as a whole: a failed run creates no folder.
- On success every entry of the temporary folders is renamed to its final path (``os.rename``,
  atomic on one filesystem), then the temporary folders go. An output that exists (``force``)
  is first moved aside (``PARENT/.NAME.old-XXXX``), and the moved-aside ones are deleted once
  every rename has succeeded; an output listed but not written this time goes too, so a folder
  re-run with ``--force`` holds only this run's files. Files a command writes beside its
  listed outputs (``OUT_seg2.csv`` of a bag's second segment) are renamed the same way; one
  whose final path exists is refused.
- On failure (an exception, Ctrl-C, SIGTERM, a non-zero exit: ``fail()``) the temporary
  folders are deleted: the old outputs were never touched.
- Files record final paths, not staged ones: ``final_path(p)`` takes every open transaction's
  temporary folder out of a path (nested transactions, the pipeline's stages, included), the
  JSON writer (``io.atomic.write_json_atomic``) applies it to every string it writes, and the
  commands print final paths through it.
- The rename step and the clean-up run with SIGINT and SIGTERM held: one that comes during
  the renames is delivered once they are done (the outputs are then complete), one during a
  clean-up is dropped (the run is already failing).

A process killed with SIGKILL (the OOM killer, say) leaves its temporary folder
``PARENT/.NAME.tmp-HOST-PID-XXXX`` (and, in the short window of the renames,
``PARENT/.NAME.old-XXXX``) next to the destination; the outputs themselves are either all old
or all new, except in that window. The next transaction on an output of that NAME in that
PARENT deletes such temporary folders of its own host whose process is gone (HOST names the
machine and its PID namespace, so a run on another machine or in another container sharing
the folder is never taken for a dead one). ``.old`` folders stay: one may hold the only copy
of the old outputs.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import signal
import socket
import tempfile
import threading


class OutputExistsError(ValueError):
    """An output path exists and ``--force`` was not given."""


_OPEN: list["OutputTransaction"] = []  # transactions entered and not yet finished, outer first


def _host_tag() -> str:
    """This machine's name and, on Linux, its PID namespace (two containers of one host name
    number their processes apart): whose process IDs a temporary folder's PID is."""
    tag = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:40] or "host"
    try:
        tag += f"_{os.stat('/proc/self/ns/pid').st_ino}"
    except OSError:
        pass
    return tag


_HOST = _host_tag()
# a temporary folder's name: .NAME.tmp-HOST-PID-XXXX (HOST has no "-")
_STAGE_NAME = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)-[^-]+$")


def final_path(value):
    """``value`` (a path, or any text holding paths) with every open transaction's temporary
    folder taken out: where a staged path will be once the outputs are committed. Anything
    other than a ``str`` is returned as it is."""
    if not isinstance(value, str):
        return value
    for tx in reversed(_OPEN):
        for pattern in tx._name_patterns:
            value = pattern.sub("", value)
    return value


def final_paths(obj):
    """``final_path`` applied to every string of a JSON-ready object (dicts, lists); a
    container with nothing to change is returned as it is (no copy of a long list)."""
    if not _OPEN or isinstance(obj, (int, float)) or obj is None:
        return obj
    if isinstance(obj, str):
        return final_path(obj)
    if isinstance(obj, dict):
        items = [(k, v, final_paths(v)) for k, v in obj.items()]
        if all(w is v for _, v, w in items):
            return obj
        return {k: w for k, _, w in items}
    if isinstance(obj, (list, tuple)):
        out = None
        for i, v in enumerate(obj):
            w = final_paths(v)
            if w is not v:
                if out is None:
                    out = list(obj)
                out[i] = w
        return obj if out is None else out
    return obj


def _remove(path) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        os.unlink(path)


def _unit(path) -> str:
    """What is renamed into place for the output ``path``: the topmost of the folders above
    it that do not exist yet (made inside the temporary folder, so a failed run creates
    none), else ``path`` itself."""
    unit, parent = path, os.path.dirname(path)
    while parent != os.path.dirname(parent) and not os.path.lexists(parent):
        unit, parent = parent, os.path.dirname(parent)
    return unit


def _inside(path, folder) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process: alive
        return True
    return True


def remove_stale_stages(parent, names) -> list[str]:
    """Delete the temporary folders in ``parent`` that runs killed outright left for an output
    named in ``names``: those of this host whose process is gone. Returns their paths;
    what cannot be listed or deleted is left."""
    removed = []
    try:
        entries = os.listdir(parent)
    except OSError:
        return removed
    for entry in entries:
        m = _STAGE_NAME.match(entry)
        if (m is None or m["name"] not in names or m["host"] != _HOST
                or _process_alive(int(m["pid"]))):
            continue
        path = os.path.join(parent, entry)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _unique_sibling(path, tag) -> str:
    """A free name ``PARENT/.NAME.TAG-XXXX`` beside ``path``."""
    folder, name = os.path.split(path)
    made = tempfile.mkdtemp(prefix=f".{name}.{tag}-", dir=folder)
    os.rmdir(made)  # only the unique name is wanted
    return made


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT and SIGTERM (those with a Python handler) for the block; yields the list of
    the signals that came meanwhile (the caller delivers them again with ``_deliver``, or
    drops them)."""
    came, old = [], {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            handler = signal.getsignal(s)
            if callable(handler):
                old[s] = handler
                signal.signal(s, lambda signum, frame: came.append(signum))
    try:
        yield came
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def _deliver(came) -> None:
    if came:
        signal.raise_signal(came[0])


class OutputTransaction:
    """See the module docstring. ``paths``: every file and folder the command writes (None
    entries are skipped); ``inputs``: the paths it reads (an output that is or holds one is
    never replaced)."""

    def __init__(self, paths, force: bool = False, inputs=()):
        seen, self.paths = set(), []
        for p in paths:
            if p is None:
                continue
            a = os.path.abspath(str(p))
            if a not in seen:
                seen.add(a)
                self.paths.append(a)
        self.force = force
        self.inputs = [os.path.abspath(str(p)) for p in inputs]
        # outputs not inside another output: each is renamed on its own
        self._top = [p for p in self.paths
                     if not any(q != p and _inside(p, q) for q in self.paths)]
        self._units: list[str] = []  # what is renamed into place (see _unit)
        self._stage: dict[str, str] = {}  # parent folder -> its temporary folder
        self._name_patterns: list[re.Pattern] = []
        self._failed = self._done = False

    # --- entry -------------------------------------------------------------------------

    def __enter__(self):
        existing = [p for p in self.paths if os.path.lexists(p)]
        if existing and not self.force:
            what = "folder" if os.path.isdir(existing[0]) else "file"
            raise OutputExistsError(f"{os.path.relpath(existing[0])} exists ({what}); give "
                                    "--force to replace it")
        here = os.path.abspath(os.getcwd())
        for p in existing:
            if _inside(here, p):
                raise OutputExistsError(f"{p} holds the current folder; not replacing it")
            for q in self.inputs:
                if _inside(q, p):
                    raise OutputExistsError(f"{os.path.relpath(p)} is (or holds) the input "
                                            f"{os.path.relpath(q)}; not replacing it")
        with _signals_held() as came:
            try:
                for p in self._top:
                    unit = _unit(p)
                    if unit not in self._units:
                        self._units.append(unit)
                    parent = os.path.dirname(unit)
                    remove_stale_stages(parent, {os.path.basename(unit)})
                    if parent not in self._stage:
                        stage = tempfile.mkdtemp(
                            prefix=f".{os.path.basename(unit)}.tmp-{_HOST}-{os.getpid()}-",
                            dir=parent)
                        self._stage[parent] = stage
                        name = os.path.basename(stage)
                        self._name_patterns.append(
                            re.compile(r"(?<![^\s/\"'=(])" + re.escape(name) + r"(?:/|$)"))
            except BaseException:
                self._clean_up()
                raise
            _OPEN.append(self)
        if came:  # the with-block never runs, nor __exit__: roll back here
            self.finish(False)
        _deliver(came)
        return self

    # --- where the command writes ------------------------------------------------------

    def staged(self, path):
        """Where the command writes the output ``path`` (or a path inside one): in the same
        form, absolute or relative to the current folder. Other paths are returned as
        they are."""
        a = os.path.abspath(str(path))
        if not any(_inside(a, t) for t in self._top):
            return path
        unit = next(u for u in self._units if _inside(a, u))
        parent = os.path.dirname(unit)
        staged = os.path.join(self._stage[parent], os.path.relpath(a, parent))
        return staged if os.path.isabs(str(path)) else os.path.relpath(staged)

    def redirect(self, args: argparse.Namespace) -> argparse.Namespace:
        """A copy of the command's arguments where every value that is an output path (a
        string, or a string in a list) is its staged path."""
        outputs = set(self.paths)

        def one(v):
            if isinstance(v, str) and os.path.abspath(v) in outputs:
                return self.staged(v)
            return v

        return argparse.Namespace(**{
            k: (v if k == "command" or k.startswith("_") else
                [one(x) for x in v] if isinstance(v, list) else one(v))
            for k, v in vars(args).items()})

    # --- exit ----------------------------------------------------------------------------

    def __exit__(self, exc_type, exc, tb):
        self.finish(exc_type is None)
        return False

    def fail(self) -> None:
        """Mark the run failed (e.g. a non-zero exit code): ``__exit__`` rolls back."""
        self._failed = True

    def finish(self, ok: bool) -> None:
        """Commit (``ok`` and not ``fail()``-ed: rename the staged outputs into place) or roll
        back (delete them). Called once, by ``__exit__``."""
        with _signals_held() as came:
            if self._done:
                return
            self._done = True  # inside the held block: no signal between it and the work
            commit = ok and not self._failed
            try:
                if commit:
                    self._commit()
                else:
                    self._clean_up()
            except BaseException:
                if commit:
                    self._clean_up()
                raise
            finally:
                if self in _OPEN:
                    _OPEN.remove(self)
        if commit:  # the outputs are complete: an interrupt that came meanwhile goes on now
            _deliver(came)

    def _commit(self) -> None:
        moves = [(os.path.join(stage, name), os.path.join(parent, name))
                 for parent, stage in self._stage.items() for name in sorted(os.listdir(stage))]
        listed = set(self._top)
        for p in self._top:
            if os.path.lexists(p) and not self.force:  # written since the start, by another
                raise OutputExistsError(f"{os.path.relpath(p)} appeared during the run; "
                                        "give --force to replace it")
        for _, dst in moves:
            if dst not in listed and os.path.lexists(dst):
                raise OutputExistsError(f"{os.path.relpath(dst)} exists; not replacing it")
        for p in self._top:  # --force replaces a file by a file, a folder by a folder
            new = self.staged(p)
            if (os.path.lexists(p) and os.path.lexists(new)
                    and os.path.isdir(p) != os.path.isdir(new)):
                kinds = ("folder", "file") if os.path.isdir(p) else ("file", "folder")
                raise OutputExistsError(f"{os.path.relpath(p)} is a {kinds[0]} and this run "
                                        f"wrote a {kinds[1]} there; not replacing it")
        aside: dict[str, str] = {}
        moved: list[str] = []
        try:
            for p in self._top:
                if os.path.lexists(p):
                    aside[p] = _unique_sibling(p, "old")
                    os.rename(p, aside[p])
            for src, dst in moves:
                os.rename(src, dst)
                moved.append(dst)
        except BaseException:  # e.g. a folder without write permission: put back what moved
            for dst in reversed(moved):
                _remove(dst)
            for p, old in aside.items():
                os.rename(old, p)
            raise
        for old in aside.values():
            _remove(old)
        for stage in self._stage.values():
            _remove(stage)

    def _clean_up(self) -> None:
        for stage in self._stage.values():
            _remove(stage)
