"""``rollout_model`` and ``episode_returns`` against the brax-style env and a Python loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.envs import episode_returns, make, qube, rollout, rollout_model


@pytest.mark.x64
@pytest.mark.slow
def test_rollout_model_with_true_dynamics_equals_the_env_rollout():
    """Reference: :func:`rollout` of the Qube env itself. The same policy (on observations
    there, on states here) from the same reset gives the same states, rewards and dones,
    including the one-step-late ``done`` after the arm leaves the box."""
    env = make("Qube-100-v0")
    p = env.params

    def policy_obs(key, obs, t):
        return jnp.array([3.0]) * jnp.sign(obs[1] + 0.1) + 0.0 * t

    horizon = 120
    key = jax.random.key(3)
    # the pendulum spins past |alpha| = 4 pi (the state box) a few steps in
    x0 = jnp.array([0.1, 4.0 * np.pi - 0.3, 0.0, 8.0])
    start = env.reset(key).replace(pipeline_state=x0, obs=qube.observe(p, x0))
    ref = rollout(env, policy_obs, key, horizon, state=start)
    got = rollout_model(
        lambda k, x, u: qube.dynamics(p, x, u),
        lambda k, x, t: policy_obs(k, qube.observe(p, x), t),
        x0,
        key,
        horizon,
        reward=lambda x, u: qube.reward(p, x, u),
        terminated=lambda x: qube.terminated(p, x),
        observe=lambda x: qube.observe(p, x),
    )
    np.testing.assert_allclose(got.states, ref.states, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.observations, ref.observations, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.rewards, ref.rewards, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(got.dones, ref.dones)
    assert 0 < float(ref.dones.sum()) < horizon  # the case under test really happens


def test_episode_returns_counts_up_to_the_first_done():
    """Reference: a Python loop that stops after the first step reporting done."""
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(5, 30))
    dones = (rng.uniform(size=(5, 30)) < 0.08).astype(float)
    dones[0] = 0.0
    want = []
    for r, d in zip(rewards, dones, strict=True):
        total = 0.0
        for rt, dt in zip(r, d, strict=True):
            total += rt
            if dt:
                break
        want.append(total)
    np.testing.assert_allclose(episode_returns(rewards, dones), want, rtol=1e-6)
