"""persistent_jit: the traced program kept across processes gives jax.jit's results, is
read back instead of traced, and is keyed by the constants it closes over."""

import os

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax import traced
from fivebar_jax.studies.tuning.problem import LossWeights


def _scan_fn(c):
    def f(u, w):  # a scan with a closed-over constant and a pytree argument
        def body(x, ci):
            x = x + w.tracking * jnp.sin(x * ci) + w.effort
            return x, x

        return jax.lax.scan(body, u, c)[1], jnp.sum(u)

    return f


def test_persistent_jit_reads_back_the_same_program(tmp_path):
    # persistent_jit keeps its files under the compilation cache's folder (read per program)
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        c = np.linspace(0.1, 2.0, 50)
        u, w = jnp.linspace(-1.0, 1.0, 3), LossWeights(tracking=0.3, effort=0.01)
        want = jax.jit(_scan_fn(c))(u, w)
        first = traced.persistent_jit(_scan_fn(c), c)
        got = first(u, w)
        files = sorted(os.listdir(tmp_path / traced.FOLDER))
        assert len(files) == 1 and files[0].endswith(".stablehlo")
        for a, b in zip(got, want):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

        # a new instance (as in a new process) reads the file: tracing fn would fail here
        def untraceable(u, w):
            raise AssertionError("traced although the program was on disk")

        untraceable.__qualname__ = _scan_fn(c).__qualname__
        again = traced.persistent_jit(untraceable, c)
        w2 = LossWeights(tracking=0.5, effort=0.02)  # other weights: an argument, no new trace
        for a, b in zip(again(u, w2), jax.jit(_scan_fn(c))(u, w2)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert len(os.listdir(tmp_path / traced.FOLDER)) == 1

        # other constants or another argument shape: another program, traced anew
        c2 = c * 1.5
        other = traced.persistent_jit(_scan_fn(c2), c2)
        for a, b in zip(other(u, w), jax.jit(_scan_fn(c2))(u, w)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        first(jnp.ones(4), w)
        assert len(os.listdir(tmp_path / traced.FOLDER)) == 3
        # another static field of the weights (its tree): another program too
        first(u, LossWeights(tracking=0.3, effort=0.01, error="end_effector"))
        assert len(os.listdir(tmp_path / traced.FOLDER)) == 4
        # inside a transformation it is part of the caller's program: derivatives as jax.jit's
        d_got = jax.jacfwd(lambda x: first(x, w)[0])(u)
        d_want = jax.jacfwd(lambda x: jax.jit(_scan_fn(c))(x, w)[0])(u)
        np.testing.assert_allclose(np.asarray(d_got), np.asarray(d_want), rtol=1e-12)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_the_folder_keeps_the_recently_used_programs_within_its_bound(tmp_path, monkeypatch):
    """Programs written by persistent_jit past MAX_BYTES push out the least recently used
    ones; a program read back counts as used (it outlives one written before it)."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    folder = tmp_path / traced.FOLDER
    try:
        consts = [np.linspace(0.1, 2.0, 50) * (1 + k) for k in range(5)]
        u, w = jnp.linspace(-1.0, 1.0, 3), LossWeights(tracking=0.3, effort=0.01)

        def program(k):  # a new instance: a new process's view of constants k
            return traced.persistent_jit(_scan_fn(consts[k]), consts[k])

        names = []
        for k in range(3):
            program(k)(u, w)
            new = set(os.listdir(folder)) - set(names)
            assert len(new) == 1
            names.append(new.pop())
        sizes = [os.path.getsize(folder / n) for n in names]
        for i, n in enumerate(names):  # ages 3 s apart, the first oldest
            os.utime(folder / n, (1e9 + 3 * i, 1e9 + 3 * i))
        program(0)(u, w)  # read back: the first is now the most recently used
        assert os.path.getmtime(folder / names[0]) > 1e9 + 100
        # room for three programs: writing a fourth deletes the least recently used, the second
        monkeypatch.setattr(traced, "MAX_BYTES", sum(sizes) + max(sizes) // 2)
        program(3)(u, w)
        left = set(os.listdir(folder))
        assert names[1] not in left and {names[0], names[2]} <= left and len(left) == 3
        # a bound below one program keeps only the one just written; a killed writer's old
        # half-written file goes, a fresh one (a writer still at work) stays
        (folder / "old.tmp").write_bytes(b"half")
        os.utime(folder / "old.tmp", (1e9, 1e9))
        (folder / "fresh.tmp").write_bytes(b"half")
        monkeypatch.setattr(traced, "MAX_BYTES", 1)
        program(4)(u, w)
        left = os.listdir(folder)
        assert "fresh.tmp" in left and "old.tmp" not in left
        os.unlink(folder / "fresh.tmp")
        assert len(os.listdir(folder)) == 1
        # what is left still gives jax.jit's results
        for a, b in zip(program(4)(u, w), jax.jit(_scan_fn(consts[4]))(u, w)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_another_matmul_precision_in_the_same_process_is_another_program(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        a = np.linspace(0.1, 1.0, 16).reshape(4, 4)
        f = traced.persistent_jit(lambda x: x @ a, a)
        x = jnp.eye(4)
        f(x)
        with jax.default_matmul_precision("highest"):
            f(x)
        f(x)  # the default again: the first program
        assert len(os.listdir(tmp_path / traced.FOLDER)) == 2
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
