"""Jitted functions whose traced program is kept across processes, beside JAX's cache.

JAX's persistent compilation cache keeps XLA's executables, but every process still traces
and lowers a function to find its cache key; through the 1 kHz scan of a closed-loop
rollout, and its forward-mode Jacobian, that tracing takes most of a warm ``fivebar tune``
(and of ``fivebar identify``'s closed-loop check).
``persistent_jit(fn, constants)`` is ``jax.jit(fn)`` that, on its first call with a given
argument signature, looks for the program in ``<jax_compilation_cache_dir>/fivebar-traced/``
and otherwise exports it there (``jax.export``: the StableHLO module, serialised). The file's
name is a SHA-256 of everything the program depends on: the package's source code, JAX's
version, the backend and the config options that change tracing, the arguments' tree,
shapes and dtypes, ``fn``'s qualified name, and ``constants`` (whatever ``fn`` closes over: arrays by
value, other objects by ``repr``). It is the caller's duty to pass every constant ``fn``
closes over; the source hash covers the code. A process that finds the file deserialises it
instead of tracing, and XLA's compile of it hits the persistent cache. Without a
compilation cache folder, where exporting fails, or called inside a transformation (its
arguments are tracers: the program is then part of the caller's), it is plain ``jax.jit``. The program is
the one ``jax.jit(fn)`` lowers, so its results are the same.

The folder is bounded: a file (a few MB with a problem's references inside) is marked used
(its mtime) each time a process reads it, and after each write the least recently used files
go until the folder holds at most ``MAX_BYTES`` (each edit or upgrade of the package makes new
names, so the old files would otherwise stay for good). JAX's own cache beside it is JAX's:
unbounded unless ``JAX_COMPILATION_CACHE_MAX_SIZE`` is set.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
import time

import jax
import numpy as np

FOLDER = "fivebar-traced"
MAX_BYTES = 1 << 30  # the traced programs kept, at most [bytes]; the least recently used go
STALE_TMP_S = 3600.0  # a half-written file this old is a killed writer's: deleted [s]


# the package's code, wherever its subpackages are installed (identification/ and export/
# are folders of their own in the source tree)
_PACKAGES = ("fivebar_jax", "fivebar_jax.identification", "fivebar_jax.export")


@functools.cache
def _source_digest() -> str:
    """SHA-256 of every .py file of the package (the code the traced programs come from)."""
    import importlib.util

    paths = set()
    for name in _PACKAGES:
        spec = importlib.util.find_spec(name)  # imports the parent package only
        for top in (spec.submodule_search_locations or []) if spec else []:
            for folder, _, files in os.walk(top):
                paths.update(os.path.realpath(os.path.join(folder, f)) for f in files
                             if f.endswith(".py"))
    h = hashlib.sha256()
    for path in sorted(paths):
        h.update(path.encode())
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def _update(h, obj) -> bool:
    """Hash a pytree: its tree (static fields included) and its leaves by value. False if
    the tree or a leaf shows an object's address (no name that lasts a process)."""
    leaves, tree = jax.tree.flatten(obj)
    lasting = " at 0x" not in str(tree)
    h.update(str(tree).encode())
    for x in leaves:
        if isinstance(x, (np.ndarray, np.generic, jax.Array)):
            a = np.asarray(x)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        else:
            lasting &= " at 0x" not in repr(x)
            h.update(repr(x).encode())
    return lasting


def _signature(args) -> tuple:
    leaves, tree = jax.tree.flatten(args)
    return tree, tuple((np.shape(x), str(jax.numpy.result_type(x))) for x in leaves)


def _environment() -> str:
    """The versions, backend and config options a traced program depends on."""
    import jaxlib
    from jax import config

    return repr((jax.__version__, jaxlib.__version__, np.__version__,
                 jax.default_backend(), config.jax_enable_x64,
                 config.jax_default_matmul_precision, config.jax_numpy_dtype_promotion,
                 config.jax_numpy_rank_promotion))


class persistent_jit:
    """``jax.jit(fn)`` whose traced program is kept across processes (module docstring).
    constants: a pytree of everything ``fn`` closes over."""

    def __init__(self, fn, constants):
        self._fn = fn
        self._jit = jax.jit(fn)
        self._constants = constants
        self._digest = None
        self._programs = {}  # (argument signature, environment) -> callable

    def __call__(self, *args):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
            return self._jit(*args)  # inside a transformation (grad, jvp, vmap): plain jit
        sig = _signature(args)
        # the config options too: a program traced at one matmul precision (or x64 setting)
        # must not serve a call at another in this process either
        key = (sig, _environment())
        call = self._programs.get(key)
        if call is None:
            call = self._programs[key] = self._program(args, sig)
        return call(*args)

    def _program(self, args, sig):
        folder = jax.config.jax_compilation_cache_dir
        if not folder:
            return self._jit
        from jax import export

        if self._digest is None:  # the constants' part, once
            h = hashlib.sha256()
            self._digest = h.hexdigest() if _update(h, self._constants) else ""
        if not self._digest:
            return self._jit
        parts = (_source_digest(), _environment(), self._digest,
                 getattr(self._fn, "__qualname__", repr(self._fn)), repr(sig))
        if " at 0x" in parts[-1]:  # an object's address in the tree: no name lasts a process
            return self._jit
        h = hashlib.sha256()
        for part in parts:
            h.update(part.encode())
        path = os.path.join(folder, FOLDER, h.hexdigest() + ".stablehlo")
        tree = sig[0]

        def flat(*leaves):  # the exported program takes the arguments' leaves
            return self._fn(*jax.tree.unflatten(tree, leaves))

        def caller(exported):
            run = jax.jit(exported.call)
            return lambda *a: run(*jax.tree.leaves(a))

        try:
            with open(path, "rb") as f:
                program = caller(export.deserialize(bytearray(f.read())))
            _mark_used(path)
            return program
        except Exception:  # not there yet, unreadable or from another JAX: export it anew
            pass
        try:
            exported = export.export(jax.jit(flat))(*jax.tree.leaves(args))
            data = exported.serialize()
        except Exception:  # a program jax.export cannot keep: the plain jit
            return self._jit
        try:  # written whole or not at all: a concurrent reader never sees half a file
            os.makedirs(os.path.dirname(path), exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
            prune(os.path.dirname(path), MAX_BYTES, keep=path)
        except OSError:  # a read-only cache: this process uses it all the same
            pass
        return caller(exported)


def _mark_used(path) -> None:
    try:
        os.utime(path)
    except OSError:  # a read-only cache: it is read all the same
        pass


def prune(folder, max_bytes: int, keep=None) -> list[str]:
    """Delete the least recently used (oldest mtime) programs of ``folder`` until the rest
    hold at most ``max_bytes``; never ``keep`` (the file just written). Also deletes
    half-written ``.tmp`` files older than ``STALE_TMP_S``. Returns the deleted programs'
    paths. A file another process deletes or replaces meanwhile is skipped: a reader that then
    misses it exports the program again."""
    files = []
    with os.scandir(folder) as entries:
        for e in entries:
            try:
                st = e.stat()
            except OSError:
                continue
            if e.name.endswith(".tmp") and st.st_mtime < time.time() - STALE_TMP_S:
                try:  # a writer killed before its rename
                    os.unlink(e.path)
                except OSError:
                    pass
            if e.name.endswith(".stablehlo"):
                files.append((st.st_mtime, st.st_size, e.path))
    total = sum(size for _, size, _ in files)
    deleted = []
    for _, size, path in sorted(files):
        if total <= max_bytes:
            break
        if keep is not None and os.path.abspath(path) == os.path.abspath(keep):
            continue
        try:
            os.unlink(path)
        except OSError:
            continue
        total -= size
        deleted.append(path)
    return deleted
