"""``BatchLastEnv`` against the vmapped single env (the reference), for every variant."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.envs import BatchLastEnv, make, rollout

B, T = 16, 60


def _policy(gains):
    """A linear feedback that works on ``obs [o]`` and on ``obs [o, B]`` alike."""
    g = jnp.asarray(gains)

    def policy(key, obs, t):
        del key, t
        return -jnp.tensordot(g, obs, axes=1)[None]

    return policy


@pytest.mark.x64
@pytest.mark.parametrize(
    "env_id, gains, start",
    [
        ("Pendulum-v0", (0.1, 1.0, 0.1), None),
        ("GymPendulum-v1", (0.1, 1.0, 0.1), None),
        # a pendulum spinning past |alpha| = 4 pi: the state box ends some episodes
        ("Qube-100-v0", (0.1, 1.0, 0.1, 1.0, 0.05, 0.05), (0.1, 4.0 * np.pi - 0.3, 0.0, 8.0)),
    ],
)
@pytest.mark.slow
def test_batch_last_steps_equal_the_vmapped_env(env_id, gains, start):
    env = make(env_id)
    batched = BatchLastEnv(env, B)
    policy = _policy(gains)
    key = jax.random.key(7)
    s_bl = batched.reset(key)
    s_vm = jax.vmap(env.reset)(jax.random.split(key, B))
    if start is not None:  # move half the batch next to the box edge
        x = s_vm.pipeline_state.at[: B // 2].set(jnp.asarray(start))
        obs = jax.vmap(lambda xx: env.observe(env.params, xx))(x)
        s_vm = s_vm.replace(pipeline_state=x, obs=obs)
        s_bl = s_bl.replace(pipeline_state=x.T, obs=obs.T)
    np.testing.assert_array_equal(s_bl.pipeline_state, s_vm.pipeline_state.T)
    ref = jax.vmap(lambda s: rollout(env, policy, key, T, state=s))(s_vm)
    got = rollout(batched, policy, key, T, state=s_bl)
    assert got.states.shape == (T + 1, env.sample_initial_state(env.params, key).shape[0], B)
    np.testing.assert_allclose(np.moveaxis(got.states, -1, 0), ref.states, rtol=1e-12)
    np.testing.assert_allclose(np.moveaxis(got.observations, -1, 0), ref.observations, rtol=1e-12)
    np.testing.assert_allclose(np.moveaxis(got.actions, -1, 0), ref.actions, rtol=1e-12)
    np.testing.assert_allclose(got.rewards.T, ref.rewards, rtol=1e-12)
    np.testing.assert_array_equal(got.dones.T, ref.dones)
    if start is not None:
        assert 0 < float(ref.dones.sum()) < ref.dones.size


def test_batch_last_checks_the_action_shape():
    batched = BatchLastEnv(make("Pendulum-v0"), 4)
    state = batched.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"shape \(1, 4\)"):
        batched.step(state, jnp.zeros((4, 1)))
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        BatchLastEnv(make("Pendulum-v0"), 0)
