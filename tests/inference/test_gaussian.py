"""Tests of the Gaussian helpers (:mod:`jmbrl.inference.gaussian`).

References: ``scipy.stats.multivariate_normal.logpdf``; the conditioning formulas written out in
NumPy with ``np.linalg.inv``; the linear-Gaussian model ``y = A x + b + v`` whose conditional
``p(y | x) = N(A x + b, R)`` is known by construction; Monte Carlo standard errors for sampling.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jmbrl.inference import (
    Gaussian,
    conditional,
    joint,
    linear_conditional,
    log_prob,
    marginal,
    sample,
)
from tests.inference.references import random_spd

pytestmark = pytest.mark.x64  # float64 throughout: tight references, one compile cache

MEAN = np.array([0.5, -1.0, 2.0])
COV = random_spd(3, seed=10)


def g3() -> Gaussian:
    return Gaussian(jnp.asarray(MEAN), jnp.asarray(COV))


def test_log_prob_matches_scipy():
    """Reference: scipy.stats.multivariate_normal.logpdf, for one point and a [2, 4] batch."""
    x = np.random.default_rng(11).standard_normal((2, 4, 3))
    expected = stats.multivariate_normal(MEAN, COV).logpdf(x)
    np.testing.assert_allclose(log_prob(g3(), jnp.asarray(x)), expected, rtol=1e-12)
    np.testing.assert_allclose(log_prob(g3(), jnp.asarray(x[0, 0])), expected[0, 0], rtol=1e-12)


def test_sample_moments_within_standard_errors():
    """Reference: the sample mean and covariance of 20000 draws lie within 5 Monte Carlo
    standard errors (sqrt(S_ii / N) and sqrt((S_ii S_jj + S_ij^2) / N)) of the true ones."""
    num = 20000
    x = np.asarray(sample(jax.random.key(0), g3(), (num,)))
    assert x.shape == (num, 3)
    se_mean = np.sqrt(np.diag(COV) / num)
    assert np.all(np.abs(x.mean(0) - MEAN) < 5 * se_mean)
    se_cov = np.sqrt((np.outer(np.diag(COV), np.diag(COV)) + COV**2) / num)
    assert np.all(np.abs(np.cov(x.T) - COV) < 5 * se_cov)
    shape = jax.eval_shape(lambda k: sample(k, g3(), (4, 5)), jax.random.key(1)).shape
    assert shape == (4, 5, 3)


def test_marginal_is_the_indexed_block():
    """Reference: NumPy fancy indexing of mean and covariance, in the requested order."""
    m = marginal(g3(), [2, 0])
    np.testing.assert_array_equal(m.mean, MEAN[[2, 0]])
    np.testing.assert_array_equal(m.cov, COV[np.ix_([2, 0], [2, 0])])


def test_conditional_matches_numpy_formulas():
    """Reference: mu_a + S_ag S_gg^-1 (v - mu_g) and S_aa - S_ag S_gg^-1 S_ga with np.linalg.inv;
    the linear form K v + k gives the same mean."""
    given, rest, value = [2, 0], [1], np.array([1.5, 0.2])
    s_gg_inv = np.linalg.inv(COV[np.ix_(given, given)])
    s_ag = COV[np.ix_(rest, given)]
    mean = MEAN[rest] + s_ag @ s_gg_inv @ (value - MEAN[given])
    cov = COV[np.ix_(rest, rest)] - s_ag @ s_gg_inv @ s_ag.T
    c = conditional(g3(), given, jnp.asarray(value))
    np.testing.assert_allclose(c.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(c.cov, cov, rtol=1e-12)
    lin = linear_conditional(g3(), given)
    np.testing.assert_allclose(lin.gain, s_ag @ s_gg_inv, rtol=1e-12)
    np.testing.assert_allclose(lin.gain @ value + lin.offset, mean, rtol=1e-12)


def test_joint_then_conditional_recovers_a_linear_gaussian_model():
    """Reference: for x ~ N(m, S) and y = A x + b + v, v ~ N(0, R), the joint has
    Cov[y] = A S A^T + R and Cov[x, y] = S A^T, and p(y | x) = N(A x + b, R) exactly."""
    rng = np.random.default_rng(12)
    a, b = rng.standard_normal((2, 3)), np.array([0.3, -0.7])
    r = random_spd(2, seed=13, scale=0.1)
    g_y = Gaussian(jnp.asarray(a @ MEAN + b), jnp.asarray(a @ COV @ a.T + r))
    z = joint(g3(), g_y, jnp.asarray(COV @ a.T))
    np.testing.assert_allclose(
        z.cov, np.block([[COV, COV @ a.T], [a @ COV, a @ COV @ a.T + r]]), rtol=1e-12
    )
    np.testing.assert_array_equal(z.mean, np.concatenate([MEAN, a @ MEAN + b]))
    lin = linear_conditional(z, [0, 1, 2])
    np.testing.assert_allclose(lin.gain, a, atol=1e-12)
    np.testing.assert_allclose(lin.offset, b, atol=1e-12)
    np.testing.assert_allclose(lin.cov, r, atol=1e-12)


def test_helpers_reject_batches_and_bad_indices():
    """Clear errors: a batched Gaussian must be vmapped; indices must be valid."""
    batched = Gaussian(jnp.zeros((4, 3)), jnp.tile(jnp.eye(3), (4, 1, 1)))
    with pytest.raises(ValueError, match="vmap over a batch"):
        log_prob(batched, jnp.zeros(3))
    with pytest.raises(ValueError, match="out of range"):
        marginal(g3(), [3])
    with pytest.raises(ValueError, match="duplicates"):
        marginal(g3(), [0, 0])
    with pytest.raises(ValueError, match="nothing to condition"):
        conditional(g3(), [0, 1, 2], jnp.zeros(3))
    with pytest.raises(ValueError, match="value must have shape"):
        conditional(g3(), [0], jnp.zeros(2))


def test_not_pd_covariance_raises_eagerly_and_is_nan_under_jit():
    """A covariance with eigenvalue -1: ValueError eagerly in log_prob, sample and conditional;
    NaN (not a silently wrong number) under jit."""
    bad = Gaussian(jnp.zeros(2), jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="not positive definite"):
        log_prob(bad, jnp.zeros(2))
    with pytest.raises(ValueError, match="not positive definite"):
        sample(jax.random.key(0), bad)
    bad3 = Gaussian(jnp.zeros(3), jnp.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="not positive definite"):
        conditional(bad3, [0, 1], jnp.zeros(2))
    with jax.disable_jit(False):
        lp = jax.jit(log_prob)(bad, jnp.zeros(2))
        x = jax.jit(lambda g: sample(jax.random.key(0), g, (3,)))(bad)
        c = jax.jit(lambda g: conditional(g, [0, 1], jnp.zeros(2)))(bad3)
    assert np.isnan(float(lp))
    assert np.all(np.isnan(np.asarray(x)))
    assert np.all(np.isnan(np.asarray(c.mean)))


@pytest.mark.slow  # distrax's import alone takes seconds
def test_to_distrax_scores_samples_and_kls_as_scipy_and_the_closed_form():
    """References: scipy's log-density, the closed-form KL between two normals (NumPy), the
    Monte Carlo mean and covariance of 20 000 draws (within 5 standard errors), and the
    eager ValueError of a covariance that is not positive definite."""
    from scipy import stats

    from jmbrl.inference import to_distrax

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    cov_p, cov_q = a @ a.T + 0.5 * np.eye(3), b @ b.T + 0.5 * np.eye(3)
    mean_p, mean_q = rng.normal(size=3), rng.normal(size=3)
    p = to_distrax(Gaussian(jnp.asarray(mean_p), jnp.asarray(cov_p)))
    q = to_distrax(Gaussian(jnp.asarray(mean_q), jnp.asarray(cov_q)))
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose(
        p.log_prob(jnp.asarray(x)), stats.multivariate_normal(mean_p, cov_p).logpdf(x), rtol=1e-9
    )
    inv_q = np.linalg.inv(cov_q)
    d = mean_q - mean_p
    kl = 0.5 * (
        np.trace(inv_q @ cov_p)
        + d @ inv_q @ d
        - 3
        + np.log(np.linalg.det(cov_q) / np.linalg.det(cov_p))
    )
    np.testing.assert_allclose(float(p.kl_divergence(q)), kl, rtol=1e-9)
    draws = np.asarray(p.sample(seed=jax.random.key(0), sample_shape=(20_000,)))
    se = np.sqrt(np.diag(cov_p) / 20_000)
    assert np.all(np.abs(draws.mean(axis=0) - mean_p) < 5 * se)
    np.testing.assert_allclose(np.cov(draws.T), cov_p, atol=0.1 * np.abs(cov_p).max())
    batch = to_distrax(Gaussian(jnp.stack([mean_p, mean_q]), jnp.stack([cov_p, cov_q])))
    assert batch.batch_shape == (2,) and batch.event_shape == (3,)
    with pytest.raises(ValueError, match="positive definite"):
        to_distrax(Gaussian(jnp.zeros(2), jnp.array([[1.0, 2.0], [2.0, 1.0]])))
