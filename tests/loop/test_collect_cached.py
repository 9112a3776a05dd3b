""":func:`jmbrl.loop.collect` with a policy that is a :class:`jax.tree_util.Partial`.

References: the same policy as a plain closure (the roll-out compiled for the call, the
path every other policy takes), which must give the same episodes bit for bit; an
independent Python loop of the pendulum's dynamics and the linear policy; and jax's count of
compiled programs (a second policy of the same function compiles nothing).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.envs import make
from jmbrl.loop import collect
from jmbrl.utils.stages import compile_counts


def _linear(gain, key, x, t):
    del key, t
    return jnp.clip(-(gain @ x)[None], -2.0, 2.0)


def _closure(gain):
    def act(key, x, t):
        return _linear(gain, key, x, t)

    return act


@pytest.mark.parametrize("dither", [0.0, 0.5])
def test_partial_policy_gives_the_closures_episodes(dither):
    env = make("Pendulum-v0")
    gain = jnp.asarray([3.0, 1.0])
    key = jax.random.key(4)
    x0 = jnp.asarray([[0.4, 0.0], [-0.2, 0.3]])
    kwargs = dict(x0=x0, dither_std=dither, dither_correlation=0.5)
    got = collect(env, jax.tree_util.Partial(_linear, gain), key, 2, 30, **kwargs)
    want = collect(env, _closure(gain), key, 2, 30, **kwargs)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if dither == 0.0:  # the true system stepped by hand
        x = np.asarray(x0[0])
        for t in range(30):
            np.testing.assert_allclose(got.trajectory.states[0, t], x, rtol=1e-5, atol=1e-6)
            u = np.clip(-(np.asarray(gain) @ x), -2.0, 2.0)
            x = np.asarray(env.dynamics(env.params, jnp.asarray(x), jnp.asarray([u])))


@pytest.mark.compiled
def test_a_new_partial_policy_compiles_nothing():
    env = make("Pendulum-v0")
    key = jax.random.key(0)
    compile_counts()
    collect(env, jax.tree_util.Partial(_linear, jnp.asarray([3.0, 1.0])), key, 3, 40)
    before = compile_counts()[0]
    out = collect(env, jax.tree_util.Partial(_linear, jnp.asarray([5.0, 2.0])), key, 3, 40)
    assert compile_counts()[0] == before
    assert np.all(np.isfinite(np.asarray(out.trajectory.states)))
    collect(env, _closure(jnp.asarray([5.0, 2.0])), key, 3, 40)
    assert compile_counts()[0] > before  # a closure compiles its own program
