"""Long compiled loops in host-visible chunks, a second or so at a time.

A compiled ``lax.while_loop`` holds the host until it returns: Python's signal handlers (a
Ctrl-C, a SIGTERM) and any progress line wait for the whole loop, which is tens of seconds for
I2C on the Qube's model or an epoch of SAC on the Qube. :func:`run_in_chunks` runs a
resumable loop ``run(state, until)`` chunk after chunk instead, each chunk aiming at
``chunk_s`` wall seconds, so the host sees it about once a second. The result is the
one-program loop's, bit for bit (the same steps in the same order; ``tests/control`` for
I2C's :attr:`I2CSolver.run <jmbrl.control.I2CSolver>`, ``tests/agents`` for SAC's epoch)::

    solver = make_i2c_solver(problem, config)
    run = jax.jit(solver.run)
    state = run_in_chunks(run, jax.jit(solver.init)(x0), config.max_iterations)
    result = solver.result(state)
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def _iteration(state) -> int:
    return int(state.iteration)


def _any_active(state) -> bool:
    return bool(np.any(np.asarray(state.active)))


def run_in_chunks(
    run: Callable,
    state,
    limit: int,
    chunk_s: float = 1.0,
    on_chunk: Callable | None = None,
    count: Callable = _iteration,
    active: Callable = _any_active,
):
    """``state = run(state, until)`` chunk after chunk until ``active(state)`` is false or
    ``count(state)`` reached ``limit``; the final state (by default an
    :class:`~jmbrl.control.I2CState`: its ``iteration`` and ``active`` fields).

    The chunks grow 1, 4, 16, ... iterations, then follow the measured time per iteration so
    that each takes about ``chunk_s`` seconds: a signal raised in the host is handled within
    about that long.

    Args:
        run: ``run(state, until) -> state`` (:attr:`I2CSolver.run
            <jmbrl.control.I2CSolver>`, jitted or not).
        state: the :class:`~jmbrl.control.I2CState` to go on from (``solver.init``'s).
        limit: the iteration limit (``I2CConfig.max_iterations``).
        chunk_s: wall seconds a chunk aims at (> 0).
        on_chunk: optional ``on_chunk(state, seconds_per_iteration)`` after each chunk (e.g.
            a progress line; the caller throttles it).
        count: ``count(state) -> int``, the iterations done.
        active: ``active(state) -> bool``, whether any work is left before ``limit``.
    """
    if not chunk_s > 0:
        raise ValueError(f"chunk_s must be > 0, got {chunk_s}")
    chunk = 1
    while True:
        done = count(state)
        if done >= limit or not active(state):
            return state
        t0 = time.perf_counter()
        state = run(state, np.int32(min(done + chunk, limit)))
        ran = count(state) - done  # waits for the chunk
        per_iteration = (time.perf_counter() - t0) / max(ran, 1)
        chunk = int(max(1, min(4 * chunk, chunk_s / max(per_iteration, 1e-9))))
        if on_chunk is not None:
            on_chunk(state, per_iteration)
