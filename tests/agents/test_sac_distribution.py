"""The SAC policy's action distribution as distrax (``jmbrl.agents.sac.action_distribution``).

References: the closed-form density of ``scale * tanh(z)``, ``z ~ N(loc, std^2)`` (change of
variables, scipy's normal log-density); the closed-form KL of two diagonal Gaussians (a
bijection leaves the KL unchanged); and Monte Carlo against the stochastic policy itself,
which draws through brax's own distribution."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jmbrl.agents.sac import SACConfig, action_distribution, init_params, make_networks, make_policy

SCALE = 2.0


def _setup(obs_size=3, act_size=2):
    config = SACConfig(hidden_layer_sizes=(8, 8))
    params = init_params(config, obs_size, act_size, jax.random.key(3))
    spec = dict(config=config, observation_size=obs_size, action_size=act_size, action_scale=SCALE)
    return config, params, spec


def _loc_std(config, params, obs):
    logits = np.asarray(make_networks(config, 3, 2).policy_network.apply(*params, obs))
    loc, raw = np.split(logits, 2)
    return loc, np.logaddexp(0.0, raw) + 0.001  # brax: softplus + min_std


@pytest.mark.slow  # distrax's import takes seconds
def test_log_prob_and_kl_are_the_closed_forms():
    config, params, spec = _setup()
    obs_a, obs_b = jnp.array([0.3, -1.0, 2.0]), jnp.array([-0.5, 0.2, 0.1])
    dist_a, dist_b = (
        action_distribution(spec, params, obs_a),
        action_distribution(spec, params, obs_b),
    )
    loc_a, std_a = _loc_std(config, params, obs_a)
    loc_b, std_b = _loc_std(config, params, obs_b)
    for u in (np.array([0.5, -1.2]), np.array([1.9, 0.0])):
        z = np.arctanh(u / SCALE)
        want = np.sum(
            stats.norm.logpdf(z, loc_a, std_a) - np.log(SCALE) - np.log1p(-(np.tanh(z) ** 2))
        )
        np.testing.assert_allclose(dist_a.log_prob(jnp.asarray(u)), want, rtol=1e-4)
    kl = np.sum(np.log(std_b / std_a) + (std_a**2 + (loc_a - loc_b) ** 2) / (2 * std_b**2) - 0.5)
    np.testing.assert_allclose(dist_a.kl_divergence(dist_b), kl, rtol=1e-4)


@pytest.mark.slow
def test_samples_match_the_stochastic_policy_by_monte_carlo():
    config, params, spec = _setup()
    obs = jnp.array([0.3, -1.0, 2.0])
    n = 4000
    keys = jax.random.split(jax.random.key(0), n)
    ours = np.asarray(action_distribution(spec, params, obs).sample(seed=keys[0], sample_shape=n))
    policy = make_policy(params, config, 3, 2, SCALE, deterministic=False)
    brax_draws = np.asarray(jax.vmap(lambda k: policy(k, obs, 0))(keys))
    assert ours.shape == brax_draws.shape == (n, 2) and np.all(np.abs(ours) <= SCALE)
    se = np.sqrt(ours.var(0) / n + brax_draws.var(0) / n)
    assert np.all(np.abs(ours.mean(0) - brax_draws.mean(0)) < 5 * se)
    np.testing.assert_allclose(ours.std(0), brax_draws.std(0), rtol=0.1)
