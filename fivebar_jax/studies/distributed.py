"""Batched studies over several JAX processes (one host or many): start-up, and the results
of arrays that span every process's devices.

    from fivebar_jax.studies import distributed
    distributed.initialize("host0:1234", num_processes=2, process_id=i)   # before any JAX work
    ...  # montecarlo.map_rollouts / run_montecarlo as on one process

After ``initialize``, ``jax.devices()`` lists the devices of every process, so the Monte Carlo's
mesh spans them all; ``jax.device_put`` of the same host value in every process fills each
process's own shards, each process runs the rollouts of its own devices, and ``gather`` hands
every process the whole result (a collective: gloo between CPU processes). Every process must
make the same calls with the same inputs. Rollout k draws its plant from ``fold_in(seed, k)``
whatever device runs it, so the statistics equal a single process's.
The tuner spreads its sampled plants the same way at the host level (``tuning.spread``): each
process evaluates its ``share`` of them, ``stack`` hands every process all the pieces, and every
process takes the same step. ``scripts/launch.py`` starts ``fivebar montecarlo`` and
``fivebar tune`` this way.
"""

from __future__ import annotations

import jax
import numpy as np


def initialize(coordinator_address: str, num_processes: int, process_id: int,
               initialization_timeout: int = 300) -> None:
    """Join a JAX distributed job: ``coordinator_address`` "host:port" (process 0 serves it),
    ``num_processes`` in all, this one ``process_id`` in [0, num_processes). CPU processes
    exchange results through gloo collectives. Call it before JAX computes anything."""
    if not (isinstance(num_processes, int) and num_processes >= 1
            and isinstance(process_id, int) and 0 <= process_id < num_processes):
        raise ValueError(f"need 0 <= process_id < num_processes, got {process_id} of "
                         f"{num_processes}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=num_processes, process_id=process_id,
                               initialization_timeout=initialization_timeout)


def gather(tree):
    """Every leaf of ``tree`` (jax.Arrays sharded over the devices of all processes) as one
    numpy array in every process (an all-gather across processes where there are several)."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def stack(tree):
    """Every process's value of each leaf of ``tree`` (host arrays, of one shape and dtype in
    every process), stacked in process order: numpy arrays (P, ...) in every process (an
    all-gather across processes; (1, ...) on one)."""
    if jax.process_count() == 1:
        return jax.tree.map(lambda x: np.asarray(x)[None], tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=False))


def share(n: int, process_id: int | None = None, num_processes: int | None = None):
    """This process's share of n items spread over the processes in order: the indices
    (m,) with m = ceil(n / P), process i's being i m .. i m + m - 1, clipped to n - 1 (the
    last shares padded with copies of the last item, so every share has one shape)."""
    p = jax.process_count() if num_processes is None else num_processes
    i = jax.process_index() if process_id is None else process_id
    m = -(-n // p)
    return np.minimum(np.arange(i * m, (i + 1) * m), n - 1)


def is_main_process() -> bool:
    """Whether this process writes the study's files (process 0 of the job)."""
    return jax.process_index() == 0
