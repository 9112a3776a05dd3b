"""``jmbrl.utils.fastmath.sincos`` against float64 numpy (the reference)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.utils.fastmath import sincos


@pytest.mark.parametrize("bound", [4.0, 1e3, 1e4])
def test_float32_sincos_is_within_one_ulp_of_float64_numpy(bound):
    rng = np.random.default_rng(int(bound))
    x = rng.uniform(-bound, bound, 200_000).astype(np.float32)
    # the quadrant boundaries and the exact multiples of pi/2 are where reductions fail
    edges = (np.arange(-8, 9) * np.pi / 4).astype(np.float32)
    x = np.concatenate([x, edges, np.nextafter(edges, np.inf), np.nextafter(edges, -np.inf)])
    s, c = jax.jit(sincos)(jnp.asarray(x))
    assert s.dtype == c.dtype == jnp.float32
    xd = x.astype(np.float64)
    np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(xd), rtol=0, atol=1.1e-7)
    np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(xd), rtol=0, atol=1.1e-7)


@pytest.mark.x64
def test_float64_uses_the_exact_functions():
    x = jnp.linspace(-50.0, 50.0, 1001)
    s, c = sincos(x)
    assert s.dtype == jnp.float64
    np.testing.assert_array_equal(s, jnp.sin(x))
    np.testing.assert_array_equal(c, jnp.cos(x))


def test_float32_derivatives_are_cos_and_minus_sin_of_float64_numpy():
    """The custom JVP against float64 numpy's derivatives (cos x, -sin x), jitted and eager,
    forward and reverse mode."""
    x = np.linspace(-60.0, 60.0, 4001, dtype=np.float32)
    xd = x.astype(np.float64)
    for fn in (lambda f: f, jax.jit):
        ds = fn(jax.vmap(jax.grad(lambda v: sincos(v)[0])))(jnp.asarray(x))
        dc = fn(jax.vmap(jax.grad(lambda v: sincos(v)[1])))(jnp.asarray(x))
        np.testing.assert_allclose(np.asarray(ds, np.float64), np.cos(xd), rtol=0, atol=1.1e-7)
        np.testing.assert_allclose(np.asarray(dc, np.float64), -np.sin(xd), rtol=0, atol=1.1e-7)
    tangent = np.full_like(x, 0.5)
    _, (ts, tc) = jax.jvp(sincos, (jnp.asarray(x),), (jnp.asarray(tangent),))
    np.testing.assert_allclose(np.asarray(ts, np.float64), 0.5 * np.cos(xd), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tc, np.float64), -0.5 * np.sin(xd), rtol=0, atol=1e-7)
