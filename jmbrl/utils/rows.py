"""Row-wise work on data that grow, compiled once per size bucket instead of once per size.

The loop's data grow every iteration (the real buffer, the new episode cut at its ``done``).
An eager ``jax.vmap(f)(states, actions)`` or ``jnp.mean(x)`` on them compiles each primitive
afresh for every new number of rows: on the Qube loop about 130 small programs an iteration,
3-5 s of pure compiling. :func:`map_rows` and :func:`masked_moments` pad the rows to
:func:`bucket` ``(n)``, the next power of two, and run one cached program per bucket::

    pred = map_rows(dynamics, params, states, actions)        # [n, ...], dynamics(params, x, u)
    mean, cov, var = masked_moments(inputs)                   # the sample moments of inputs [n, d]

jax has no "bucketed jit" of its own (``jax.jit`` specialises on every shape), hence these
few lines. The padding repeats the last row, so a function sees only real inputs; its results
for the padded rows are dropped.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["bucket", "pad_rows", "map_rows", "masked_moments"]


def bucket(n: int) -> int:
    """The smallest power of two ``>= n`` (1 for ``n <= 1``)."""
    return 1 << max(0, int(n) - 1).bit_length()


def pad_rows(a, size: int):
    """``a [n, ...]`` with its last row repeated up to ``size >= n`` rows (numpy, on the
    host, when ``a`` is concrete: no program compiles per ``n``; ``jnp`` under a trace)."""
    n = a.shape[0]
    if isinstance(a, jax.core.Tracer):
        return jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)])
    a = np.asarray(a)
    return jnp.asarray(np.concatenate([a, np.repeat(a[-1:], size - n, axis=0)]))


@functools.lru_cache(maxsize=128)
def _row_program(fn: Callable):
    """``jit(vmap(fn))`` over the rows of every array argument, ``consts`` shared; one
    program per function and bucket (jit's own cache)."""
    return jax.jit(jax.vmap(lambda consts, rows: fn(consts, *rows), in_axes=(None, 0)))


def map_rows(fn: Callable, consts, *arrays, size: int | None = None):
    """``vmap(fn, in_axes=(None, 0, ...))(consts, *arrays)`` as numpy arrays: ``fn(consts,
    *row)`` for each row of ``arrays`` (each ``[n, ...]``, the same ``n >= 1``), compiled
    once per ``fn`` and padded size: :func:`bucket` ``(n)``, or ``size >= n`` when given (e.g.
    the most rows an episode can yield, so that every call shares one program).

    ``fn`` should be a stable function (a module-level function, or one built once and
    kept, e.g. a :class:`jmbrl.models.dynamics.ModelPair`'s): a fresh closure per call
    compiles per call. The results are cut to ``n`` rows on the host (a device slice would
    compile per ``n`` again)."""
    n = int(arrays[0].shape[0])
    if n < 1 or any(int(a.shape[0]) != n for a in arrays):
        raise ValueError(
            f"map_rows needs arrays with the same number of rows >= 1, got "
            f"{[tuple(a.shape) for a in arrays]}"
        )
    size = bucket(n) if size is None else int(size)
    if size < n:
        raise ValueError(f"map_rows: size={size} is less than the {n} rows")
    out = _row_program(fn)(consts, tuple(pad_rows(a, size) for a in arrays))
    return jax.tree.map(lambda a: np.asarray(a)[:n], out)


@jax.jit
def _moments(x, n):
    valid = (jnp.arange(x.shape[0]) < n)[:, None]
    mean = jnp.sum(jnp.where(valid, x, 0.0), axis=0) / n
    centred = jnp.where(valid, x - mean, 0.0)
    second = centred.T @ centred
    return mean, second / jnp.maximum(n - 1, 1), jnp.diag(second) / n


def masked_moments(x) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(mean [d], cov [d, d], var [d])`` of ``x [n, d]``: the sample covariance (``n - 1``
    in the denominator, as ``jnp.cov``) and the population variance (``n``, as ``jnp.var``),
    in one program per :func:`bucket` ``(n)``."""
    n = int(x.shape[0])
    return _moments(pad_rows(x, bucket(n)), jnp.asarray(n, jnp.result_type(x.dtype, float)))
