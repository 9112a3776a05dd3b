"""A fixed-capacity transition buffer: a pytree with a jittable FIFO ``add``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.loop.collect import Transitions

__all__ = ["BufferRows", "TransitionBuffer"]


class BufferRows(NamedTuple):
    """The valid transitions of a :class:`TransitionBuffer`, oldest first (numpy;
    :meth:`TransitionBuffer.ordered`); unpacks as ``states, actions, next_states``.

    Attributes:
        states: ``[S, n]``; actions: ``[S, m]``; next_states: ``[S, n]``.
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray


class TransitionBuffer(NamedTuple):
    """The last ``capacity`` transitions (first in, first out), in a ring.

    Attributes:
        states, actions, next_states: ``[C, n]``, ``[C, m]``, ``[C, n]`` storage.
        size: ``[]`` int32, the number of valid rows (at most ``C``).
        insert: ``[]`` int32, the row the next transition goes to (the oldest once full).

    Example::

        buf = TransitionBuffer.create(10_000, state_dim=2, action_dim=1)
        buf = jax.jit(TransitionBuffer.add)(buf, data)     # data: Transitions [k]
        xs, us, xs_next = buf.ordered()                   # oldest first, numpy
    """

    states: jax.Array
    actions: jax.Array
    next_states: jax.Array
    size: jax.Array
    insert: jax.Array

    @classmethod
    def create(cls, capacity: int, state_dim: int, action_dim: int, dtype=jnp.float32):
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        c = int(capacity)
        zero = jnp.zeros((), jnp.int32)
        return cls(
            jnp.zeros((c, state_dim), dtype),
            jnp.zeros((c, action_dim), dtype),
            jnp.zeros((c, state_dim), dtype),
            zero,
            zero,
        )

    @property
    def capacity(self) -> int:
        return int(self.states.shape[0])

    def add(self, data: Transitions) -> TransitionBuffer:
        """Append ``k`` transitions (``data.states [k, n]`` ...); the oldest fall out once
        full. ``k`` may exceed the capacity (then only the last ``C`` stay). Jittable."""
        k = int(data.states.shape[0])
        c = self.capacity
        n, m = self.states.shape[1], self.actions.shape[1]
        if data.states.shape != (k, n) or data.next_states.shape != (k, n):
            raise ValueError(
                f"states and next_states must have shape [k, {n}], got "
                f"{tuple(data.states.shape)} and {tuple(data.next_states.shape)}"
            )
        if data.actions.shape != (k, m):
            raise ValueError(f"actions must have shape [{k}, {m}], got {tuple(data.actions.shape)}")
        kept = min(k, c)  # static: scatter indices must be distinct
        idx = (self.insert + (k - kept) + jnp.arange(kept)) % c
        rows = (jnp.asarray(a)[k - kept :] for a in (data.states, data.actions, data.next_states))
        return _written(self, *rows, idx, k)

    def extend(self, data: Transitions, size: int | None = None) -> TransitionBuffer:
        """:meth:`add` from the host, compiled once per padded size instead of once per
        ``k`` (the loop's new episodes end at their ``done``, so ``k`` changes every
        iteration): the rows are padded to :func:`jmbrl.utils.rows.bucket` ``(k)``, or to
        ``size >= k`` when given, and the padding is dropped."""
        from jmbrl.utils.rows import bucket, pad_rows

        k = int(data.states.shape[0])
        if k == 0:
            return self
        jax.eval_shape(TransitionBuffer.add, self, data)  # add's shape checks; nothing runs
        size = bucket(k) if size is None else int(size)
        if size < k:
            raise ValueError(f"extend: size={size} is less than the {k} new rows")
        padded = Transitions(*(None if a is None else pad_rows(a, size) for a in data))
        return _masked_add(self, padded, jnp.asarray(k, jnp.int32))

    def ordered(self) -> BufferRows:
        """:class:`BufferRows` ``(states [S, n], actions [S, m], next_states [S, n])`` of the
        ``S = size`` valid transitions, oldest first (numpy; outside ``jit``, as ``S`` is
        data-dependent)."""
        size, insert, c = int(self.size), int(self.insert), self.capacity
        idx = np.arange(size) if size < c else (insert + np.arange(c)) % c
        return BufferRows(
            *(np.asarray(a)[idx] for a in (self.states, self.actions, self.next_states))
        )


@jax.jit
def _masked_add(buf: TransitionBuffer, data: Transitions, k: jax.Array) -> TransitionBuffer:
    """:meth:`TransitionBuffer.add` of the first ``k`` (traced) of ``data``'s rows: row ``j``
    goes to ``(insert + j) % C``, the rows past ``k`` and all but the last ``C`` are dropped."""
    c = buf.capacity
    j = jnp.arange(data.states.shape[0])
    valid = (j < k) & (j >= k - c)
    idx = jnp.where(valid, (buf.insert + j) % c, c)  # c: out of bounds, dropped
    return _written(buf, data.states, data.actions, data.next_states, idx, k, mode="drop")


def _written(buf: TransitionBuffer, states, actions, next_states, idx, k, mode=None):
    """``buf`` with the rows written to the ring rows ``idx`` (``mode``: jax's scatter
    mode for indices out of bounds) and ``k`` more transitions counted."""
    c = buf.capacity

    def put(store, new):
        return store.at[idx].set(new.astype(store.dtype), mode=mode)

    return TransitionBuffer(
        put(buf.states, states),
        put(buf.actions, actions),
        put(buf.next_states, next_states),
        jnp.minimum(buf.size + k, c).astype(jnp.int32),
        ((buf.insert + k) % c).astype(jnp.int32),
    )
