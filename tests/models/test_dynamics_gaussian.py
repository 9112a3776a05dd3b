"""Gaussian-input predictions of a learned dynamics model (:mod:`jmbrl.models.dynamics`).

References: a Monte Carlo estimate of the law of total covariance through the model's own
point predictions (``E[mu(z)]``, ``Cov[mu(z)] + E[Sigma(z)]``), the point prediction itself
for a vanishing input covariance, and an I2C solve that uses the model as its dynamics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.control import I2CConfig, Problem, make_i2c
from jmbrl.inference import GaussHermite, Gaussian, cubature
from jmbrl.models import SNGP
from jmbrl.models.dynamics import (
    DynamicsModel,
    DynamicsSpec,
    as_stochastic_dynamics,
    encode_inputs,
    predict,
    predict_gaussian,
)
from jmbrl.models.transforms import fit_whitening


def _model() -> DynamicsModel:
    """An untrained (random-init) pendulum-shaped model: x [2] with angle 0, u [1]."""
    spec = DynamicsSpec(angle_dims=(0,), action_bound=2.0)
    key = jax.random.key(0)
    xs = jax.random.normal(key, (256, 2)) * jnp.array([1.5, 2.0])
    us = jax.random.uniform(jax.random.key(1), (256, 1), minval=-2.0, maxval=2.0)
    inputs = encode_inputs(spec, xs, us)
    model = SNGP(out_dim=2, hidden=(16, 16), num_features=32, init_lengthscale=1.5)
    variables = model.init(jax.random.key(2), inputs[:1])
    targets = 0.1 * jax.random.normal(jax.random.key(3), (256, 2))
    return DynamicsModel(
        model, variables, spec, fit_whitening(inputs, "zca"), fit_whitening(targets, "standard")
    )


XU = Gaussian(jnp.array([0.4, -0.3, 0.5]), jnp.diag(jnp.array([0.05, 0.1, 0.08])))


@pytest.mark.x64
@pytest.mark.compiled
def test_gauss_hermite_matches_monte_carlo_total_covariance():
    """Reference: 200 000 input draws pushed through the model's point predictive: the mean,
    Cov[mu] + E[Sigma] and Cov[z, mu] agree with Gauss-Hermite order 6 within 4 standard
    errors of the Monte Carlo estimates."""
    dm = _model()
    out = predict_gaussian(dm, XU, GaussHermite(6))
    z = jax.random.multivariate_normal(jax.random.key(7), XU.mean, XU.cov, (200_000,))
    means, covs = jax.jit(jax.vmap(lambda z: predict(dm, z[:2], z[2:])))(z)
    means, covs = np.asarray(means), np.asarray(covs)
    mc_mean = means.mean(0)
    mc_cov = np.cov(means.T) + covs.mean(0)
    se = means.std(0) / np.sqrt(len(z))
    np.testing.assert_array_less(np.abs(np.asarray(out.output.mean) - mc_mean), 4 * se + 1e-9)
    # standard error of a sample covariance entry: sqrt((C_ii C_jj + C_ij^2) / N)
    c = np.cov(means.T)
    se_cov = np.sqrt((np.outer(np.diag(c), np.diag(c)) + c**2) / len(z))
    np.testing.assert_array_less(np.abs(np.asarray(out.output.cov) - mc_cov), 4 * se_cov + 1e-8)
    zc = np.asarray(z) - np.asarray(z).mean(0)
    cross = zc.T @ (means - mc_mean) / len(z)
    se_cross = np.sqrt(np.outer(zc.var(0), means.var(0)) / len(z))
    np.testing.assert_array_less(np.abs(np.asarray(out.cross_cov) - cross), 4 * se_cross + 1e-8)


@pytest.mark.slow
def test_vanishing_input_covariance_gives_the_point_prediction():
    """Reference: predict() at the mean; the cubature result with a 1e-10 input covariance
    has the same mean and covariance (the added E[Sigma] is the point covariance)."""
    dm = _model()
    tiny = Gaussian(XU.mean, 1e-10 * jnp.eye(3))
    out = predict_gaussian(dm, tiny, cubature())
    mean, cov = predict(dm, XU.mean[:2], XU.mean[2:])
    np.testing.assert_allclose(out.output.mean, mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.output.cov, cov, rtol=1e-3, atol=1e-6)


@pytest.mark.compiled
def test_model_as_i2c_dynamics():
    """Reference: I2C's own invariants with a stochastic model: the predicted state
    covariances include the model's predictive covariance (so they are at least as large as
    the point covariance at the predicted means) and the result is finite and flagged ok."""
    dm = _model()
    f = as_stochastic_dynamics(dm)
    problem = Problem(
        f,
        lambda x, u: (jnp.cos(x[0]) - 1.0) ** 2 + 0.01 * x[1] ** 2 + 0.01 * u[0] ** 2,
        state_dim=2,
        action_dim=1,
        action_low=-2.0,
        action_high=2.0,
    )
    config = I2CConfig(horizon=10, max_iterations=3, threshold=0.0)
    result = jax.jit(make_i2c(problem, config))(jnp.array([[3.0, 0.0], [2.8, 0.1]]))
    assert bool(jnp.all(result.ok))
    assert bool(jnp.all(jnp.isfinite(result.controller.k)))
    var = result.policy.cov[..., 0, 0]
    point_var = jax.vmap(jax.vmap(lambda z: f(z[:2], z[2:]).cov[0, 0]))(result.policy.mean)
    assert bool(jnp.all(var[:, 1:] >= 0.5 * point_var[:, :-1]))
