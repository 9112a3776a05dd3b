""":mod:`jmbrl.utils.rows` and :meth:`jmbrl.loop.TransitionBuffer.extend`.

References: ``jax.vmap`` of the same function on the unpadded rows; NumPy's mean,
covariance (``ddof=1``) and variance (``ddof=0``) in float64; a Python FIFO list for the
buffer; jax's count of compiled programs (a second size in the same bucket compiles
nothing).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.loop import TransitionBuffer, Transitions
from jmbrl.utils.rows import bucket, map_rows, masked_moments
from jmbrl.utils.stages import compile_counts


def _affine(consts, x, u):
    w, b = consts
    return jnp.tanh(w @ x + b) * u[0], jnp.sum(x)


def test_bucket_is_the_next_power_of_two():
    got = [bucket(n) for n in (0, 1, 2, 3, 4, 5, 127, 128, 129, 1000)]
    assert got == [1, 1, 2, 4, 4, 8, 128, 128, 256, 1024]


@pytest.mark.parametrize("n", [1, 5, 8, 13])
def test_map_rows_is_vmap_on_the_real_rows(n):
    rng = np.random.default_rng(n)
    consts = (jnp.asarray(rng.normal(size=(3, 4)), jnp.float32), jnp.ones(3))
    x = jnp.asarray(rng.normal(size=(n, 4)), jnp.float32)
    u = jnp.asarray(rng.normal(size=(n, 1)), jnp.float32)
    got = map_rows(_affine, consts, x, u)
    want = jax.vmap(_affine, in_axes=(None, 0, 0))(consts, x, u)
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-6, atol=1e-6)
    big = map_rows(_affine, consts, x, u, size=32)
    np.testing.assert_allclose(big[0], got[0], rtol=1e-6, atol=1e-6)


def test_map_rows_refuses_ragged_rows_and_a_small_size():
    with pytest.raises(ValueError, match="same number of rows"):
        map_rows(_affine, None, jnp.zeros((3, 4)), jnp.zeros((2, 1)))
    with pytest.raises(ValueError, match="size=2 is less than the 3 rows"):
        map_rows(_affine, None, jnp.zeros((3, 4)), jnp.zeros((3, 1)), size=2)


@pytest.mark.parametrize("n", [2, 3, 17, 64])
def test_masked_moments_are_numpys(n):
    x = np.random.default_rng(0).normal(size=(n, 3)) * [1.0, 2.0, 0.5] + [3.0, -1.0, 0.0]
    mean, cov, var = masked_moments(jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(mean, x.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cov, np.cov(x, rowvar=False), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(var, x.var(0), rtol=1e-4, atol=1e-5)


@pytest.mark.compiled
def test_a_new_size_in_the_same_bucket_compiles_nothing():
    consts = (jnp.eye(3, 4), jnp.zeros(3))
    ones = np.ones((17, 4), np.float32)  # host arrays: making them compiles nothing

    def fn(consts, x, u):  # a function of its own: no program of it is cached yet
        return _affine(consts, x, u)[0]

    compile_counts()
    map_rows(fn, consts, ones[:9], ones[:9, :1])
    masked_moments(ones[:9])
    before = compile_counts()[0]
    map_rows(fn, consts, ones[:13], ones[:13, :1])  # bucket 16 again
    masked_moments(ones[:15])
    assert compile_counts()[0] == before
    map_rows(fn, consts, ones, ones[:, :1])  # bucket 32: a new program
    assert compile_counts()[0] > before


def _data(rng, k):
    return Transitions(
        jnp.asarray(rng.normal(size=(k, 2)), jnp.float32),
        jnp.asarray(rng.normal(size=(k, 1)), jnp.float32),
        jnp.asarray(rng.normal(size=(k, 2)), jnp.float32),
        jnp.zeros(k),
        jnp.zeros(k),
    )


def test_extend_is_a_fifo_of_the_added_rows():
    """Batches of 3, 5, 1, 9 (past the capacity of 8) and 4 rows, padded each time, against a
    Python list that keeps the last 8 rows."""
    rng = np.random.default_rng(1)
    buf = TransitionBuffer.create(8, state_dim=2, action_dim=1)
    fifo = []
    for k in (3, 5, 1, 9, 4):
        data = _data(rng, k)
        buf = buf.extend(data, size=16 if k == 4 else None)
        fifo = (fifo + [np.concatenate([data.states[i], data.actions[i]]) for i in range(k)])[-8:]
        xs, us, _ = buf.ordered()
        np.testing.assert_array_equal(np.concatenate([xs, us], axis=1), np.asarray(fifo))
        assert int(buf.size) == len(fifo)
    # extend and add agree field by field
    data = _data(rng, 6)
    for a, b in zip(buf.extend(data), buf.add(data), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_extend_refuses_wrong_shapes_and_a_small_size():
    buf = TransitionBuffer.create(8, state_dim=2, action_dim=1)
    bad = Transitions(jnp.zeros((3, 3)), jnp.zeros((3, 1)), jnp.zeros((3, 3)), None, None)
    with pytest.raises(ValueError, match=r"shape \[k, 2\]"):
        buf.extend(bad)
    with pytest.raises(ValueError, match="size=2 is less than the 3 new rows"):
        buf.extend(_data(np.random.default_rng(0), 3), size=2)
