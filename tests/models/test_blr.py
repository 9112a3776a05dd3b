"""Tests of the Bayesian multivariate linear head (:mod:`jmbrl.models.blr`), features frozen.

Independent references (all float64, see :mod:`tests.models.reference`):

* the conjugate Bayesian linear-regression posterior ``S_N = (I/s0^2 + Phi^T Phi)^-1``,
  ``M_N = S_N Phi^T Y`` and the matrix-normal evidence
  ``vec(Y) ~ N(0, Sigma_eps ⊗ (I + s0^2 Phi Phi^T))`` in NumPy / scipy.stats;
* the identity ``log p(D) = ELBO(q) + KL[q || p(W | D)]`` (thesis eq. 3.20) with the KL of
  the vectorised Gaussians in NumPy;
* a Monte Carlo estimate of the expected log-likelihood with ``W = M + L Z diag(sigma)``
  and scipy.stats.norm;
* distrax's KL between ``MultivariateNormalFullCovariance`` with Kronecker covariances;
* a NumPy transcription of appendix eq. B.23 and of the predictive eq. 3.19.
"""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import stats

from jmbrl.models import blr
from tests.models import reference as ref


def _problem(seed=0, n=40, D=6, d_y=2):
    """A fixed random feature matrix, targets from a random linear map plus noise."""
    rng = np.random.default_rng(seed)
    phi = rng.normal(size=(n, D)) / np.sqrt(D)
    noise_var = np.array([0.3, 1.7])[:d_y] if d_y <= 2 else rng.uniform(0.2, 2.0, d_y)
    w = rng.normal(size=(D, d_y))
    y = phi @ w + rng.normal(size=(n, d_y)) * np.sqrt(noise_var)
    return phi, y, noise_var


def _random_posterior(rng, D, d_y, noise_var):
    mean = rng.normal(size=(D, d_y))
    raw = rng.normal(size=(D, D)) * 0.5
    return (
        mean,
        raw,
        blr.BLRPosterior(
            jnp.asarray(mean), blr.posterior_factor(jnp.asarray(raw)), jnp.asarray(noise_var)
        ),
    )


@pytest.mark.x64
def test_posterior_factor_matches_numpy():
    """Reference: NumPy strict lower part + softplus (log1p-exp) diagonal."""
    raw = np.random.default_rng(1).normal(size=(5, 5)) * 3.0
    chol = np.asarray(blr.posterior_factor(jnp.asarray(raw)))
    np.testing.assert_allclose(chol, ref.chol_factor(raw), rtol=1e-14, atol=1e-14)
    assert np.all(np.diag(chol) > 0)
    np.testing.assert_array_equal(np.triu(chol, 1), 0.0)


@pytest.mark.x64
def test_exact_posterior_matches_numpy_closed_form():
    """Reference: NumPy S_N = (I/s0^2 + Phi^T Phi)^-1, M_N = S_N Phi^T Y (conjugate BLR)."""
    phi, y, noise_var = _problem()
    m_n, s_n = ref.exact_posterior(phi, y)
    post = blr.exact_posterior(jnp.asarray(phi), jnp.asarray(y), jnp.asarray(noise_var))
    chol = np.asarray(post.chol)
    np.testing.assert_allclose(np.asarray(post.mean), m_n, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(chol @ chol.T, s_n, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(np.triu(chol, 1), 0.0)
    assert np.all(np.diag(chol) > 0)
    np.testing.assert_array_equal(np.asarray(post.noise_var), noise_var)
    assert blr.PRIOR_VARIANCE == ref.SIGMA0_SQ  # thesis eq. 3.7


@pytest.mark.x64
def test_elbo_at_exact_posterior_equals_log_evidence():
    """Reference: scipy.stats.multivariate_normal of vec(Y) ~ N(0, Σε ⊗ (I + s0² ΦΦᵀ)).

    At the exact posterior KL[q || p(W|D)] = 0, so the ELBO equals the evidence (eq. 3.20).
    """
    phi, y, noise_var = _problem(seed=2)
    n = phi.shape[0]
    m_n, s_n = ref.exact_posterior(phi, y)
    post = blr.BLRPosterior(
        jnp.asarray(m_n), jnp.asarray(np.linalg.cholesky(s_n)), jnp.asarray(noise_var)
    )
    elbo = -n * float(blr.elbo_loss(post, jnp.asarray(phi), jnp.asarray(y), n))
    evidence = ref.log_evidence(phi, y, noise_var)
    np.testing.assert_allclose(elbo, evidence, rtol=1e-11)


@pytest.mark.x64
def test_evidence_gap_is_kl_to_exact_posterior():
    """Reference: NumPy KL of vectorised Gaussians; log p(D) - ELBO(q) = KL[q || p(W|D)].

    Checked at random (non-optimal) posteriors, where the gap is far from zero.
    """
    phi, y, noise_var = _problem(seed=3)
    n, D = phi.shape
    m_n, s_n = ref.exact_posterior(phi, y)
    evidence = ref.log_evidence(phi, y, noise_var)
    rng = np.random.default_rng(3)
    for _ in range(3):
        mean, raw, post = _random_posterior(rng, D, y.shape[1], noise_var)
        elbo = -n * float(blr.elbo_loss(post, jnp.asarray(phi), jnp.asarray(y), n))
        s = ref.chol_factor(raw) @ ref.chol_factor(raw).T
        kl = ref.matrix_normal_kl(mean, s, m_n, s_n, noise_var)
        assert kl > 1.0
        np.testing.assert_allclose(evidence - elbo, kl, rtol=1e-9)


@pytest.mark.x64
@pytest.mark.compiled
def test_elbo_optimum_is_exact_conjugate_posterior():
    """Reference: NumPy conjugate posterior (M_N, S_N) and evidence.

    Minimising ``elbo_loss`` over (M, raw Cholesky) with optax L-BFGS (jitted, float64)
    from the thesis's initialisation (M = 0, raw = I) reaches the exact posterior.
    """
    phi, y, noise_var = _problem(seed=4)
    n, D = phi.shape
    m_n, s_n = ref.exact_posterior(phi, y)
    phi_j, y_j, nv = jnp.asarray(phi), jnp.asarray(y), jnp.asarray(noise_var)

    def loss(params):
        mean, raw = params
        return blr.elbo_loss(blr.BLRPosterior(mean, blr.posterior_factor(raw), nv), phi_j, y_j, n)

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    @jax.jit
    def solve(params):
        def step(_, carry):
            params, state = carry
            value, grad = value_and_grad(params, state=state)
            updates, state = opt.update(grad, state, params, value=value, grad=grad, value_fn=loss)
            return optax.apply_updates(params, updates), state

        return jax.lax.fori_loop(0, 300, step, (params, opt.init(params)))[0]

    init = (jnp.zeros((D, y.shape[1])), jnp.eye(D))
    mean, raw = solve(init)
    chol = ref.chol_factor(raw)
    np.testing.assert_allclose(np.asarray(mean), m_n, atol=1e-7)
    np.testing.assert_allclose(chol @ chol.T, s_n, atol=1e-7)
    np.testing.assert_allclose(
        -n * float(loss((mean, raw))), ref.log_evidence(phi, y, noise_var), rtol=1e-10
    )
    # The start was far from the optimum, so the optimiser did the work.
    assert np.abs(m_n).max() > 0.3


@pytest.mark.x64
def test_elbo_gradient_vanishes_at_exact_posterior():
    """Reference: NumPy conjugate posterior; the gradient of the ELBO w.r.t. (M, raw L) is 0
    there (and is not 0 at a perturbed point)."""
    phi, y, noise_var = _problem(seed=5)
    n = phi.shape[0]
    m_n, s_n = ref.exact_posterior(phi, y)
    raw_n = ref.raw_from_chol(np.linalg.cholesky(s_n))
    nv = jnp.asarray(noise_var)

    def loss(mean, raw):
        post = blr.BLRPosterior(mean, blr.posterior_factor(raw), nv)
        return blr.elbo_loss(post, jnp.asarray(phi), jnp.asarray(y), n)

    g_m, g_r = jax.grad(loss, argnums=(0, 1))(jnp.asarray(m_n), jnp.asarray(raw_n))
    np.testing.assert_allclose(np.asarray(g_m), 0.0, atol=1e-10)
    np.testing.assert_allclose(np.tril(np.asarray(g_r)), 0.0, atol=1e-10)
    g_m, _ = jax.grad(loss, argnums=(0, 1))(jnp.asarray(m_n + 0.1), jnp.asarray(raw_n))
    assert np.abs(np.asarray(g_m)).max() > 1e-3


@pytest.mark.x64
def test_elbo_loss_matches_appendix_b_transcription():
    """Reference: NumPy transcription of eq. B.23 (ELL - (n/N) KL), per point and negated."""
    phi, y, noise_var = _problem(seed=6, n=25, D=5, d_y=2)
    rng = np.random.default_rng(6)
    mean, raw, post = _random_posterior(rng, 5, 2, noise_var)
    s = ref.chol_factor(raw) @ ref.chol_factor(raw).T
    for num_data in (25, 400):
        got = float(blr.elbo_loss(post, jnp.asarray(phi), jnp.asarray(y), num_data))
        want = -ref.elbo(phi, y, mean, s, noise_var, num_data) / 25
        np.testing.assert_allclose(got, want, rtol=1e-12)


@pytest.mark.x64
def test_expected_log_likelihood_matches_monte_carlo():
    """Reference: Monte Carlo over W = M + L Z diag(σ) (vec W ~ N(vec M, Σε ⊗ S)) with
    scipy.stats.norm log-densities; within 4 MC standard errors."""
    phi, y, noise_var = _problem(seed=7, n=30, D=5, d_y=2)
    rng = np.random.default_rng(7)
    mean, raw, post = _random_posterior(rng, 5, 2, noise_var)
    closed = float(blr.expected_log_likelihood(post, jnp.asarray(phi), jnp.asarray(y)))

    chol = ref.chol_factor(raw)
    k = 20_000
    z = rng.normal(size=(k, 5, 2))
    w = mean + np.einsum("ij,kjl->kil", chol, z) * np.sqrt(noise_var)
    loglik = stats.norm.logpdf(y, loc=phi @ w, scale=np.sqrt(noise_var)).sum(axis=(1, 2))
    mc, se = loglik.mean(), loglik.std(ddof=1) / np.sqrt(k)
    assert abs(closed - mc) < 4.0 * se, (closed, mc, se)
    # The test can fail: dropping the posterior-variance term d_y/2 tr(S ΦᵀΦ) is many SEs off.
    trace_term = 0.5 * 2 * np.trace(chol @ chol.T @ phi.T @ phi)
    assert trace_term > 20.0 * se
    # ... and the sample covariance of vec(W) is Σε ⊗ S (the sampler itself is right).
    cov = np.cov(w.transpose(0, 2, 1).reshape(k, -1), rowvar=False)
    np.testing.assert_allclose(cov, np.kron(np.diag(noise_var), chol @ chol.T), atol=0.1)


@pytest.mark.x64
@pytest.mark.slow
def test_kl_matches_distrax_vectorised_gaussians():
    """Reference: distrax.MultivariateNormalFullCovariance KL with covariances Σε ⊗ S and
    Σε ⊗ s0² I (vec stacks columns)."""
    rng = np.random.default_rng(8)
    D, d_y = 6, 3
    noise_var = rng.uniform(0.2, 2.0, d_y)
    for _ in range(3):
        mean, raw, post = _random_posterior(rng, D, d_y, noise_var)
        s = ref.chol_factor(raw) @ ref.chol_factor(raw).T
        sig = np.diag(noise_var)
        q = distrax.MultivariateNormalFullCovariance(
            jnp.asarray(ref.vec(mean)), jnp.asarray(np.kron(sig, s))
        )
        p = distrax.MultivariateNormalFullCovariance(
            jnp.zeros(D * d_y), jnp.asarray(np.kron(sig, ref.SIGMA0_SQ * np.eye(D)))
        )
        np.testing.assert_allclose(
            float(blr.kl_posterior_prior(post)), float(q.kl_divergence(p)), rtol=1e-10
        )
    # KL of the prior from itself is zero.
    prior = blr.BLRPosterior(
        jnp.zeros((D, d_y)), jnp.sqrt(ref.SIGMA0_SQ) * jnp.eye(D), jnp.asarray(noise_var)
    )
    np.testing.assert_allclose(float(blr.kl_posterior_prior(prior)), 0.0, atol=1e-12)


@pytest.mark.x64
@pytest.mark.slow
def test_minibatch_losses_average_to_full_batch_loss():
    """Reference: the full-batch per-point loss; the KL is scaled n/N per minibatch, so the
    mean of the minibatch losses over an equal partition equals it (the original added the
    whole KL to every minibatch), and unequal batches average with weights n_b/N."""
    phi, y, noise_var = _problem(seed=9, n=60, D=5, d_y=2)
    rng = np.random.default_rng(9)
    _, _, post = _random_posterior(rng, 5, 2, noise_var)
    full = float(blr.elbo_loss(post, jnp.asarray(phi), jnp.asarray(y), 60))
    perm = rng.permutation(60)
    parts = np.split(perm, 4)
    batch = [float(blr.elbo_loss(post, jnp.asarray(phi[p]), jnp.asarray(y[p]), 60)) for p in parts]
    np.testing.assert_allclose(np.mean(batch), full, rtol=1e-13)
    parts = np.split(perm, [7, 30, 31])
    batch = [float(blr.elbo_loss(post, jnp.asarray(phi[p]), jnp.asarray(y[p]), 60)) for p in parts]
    weights = np.array([len(p) for p in parts]) / 60
    np.testing.assert_allclose(np.dot(weights, batch), full, rtol=1e-13)
    # And the full-batch loss is the per-point negative ELBO of eq. B.23.
    chol = np.asarray(post.chol)
    s = chol @ chol.T
    np.testing.assert_allclose(
        full, -ref.elbo(phi, y, np.asarray(post.mean), s, noise_var) / 60, rtol=1e-12
    )


@pytest.mark.x64
def test_predict_matches_numpy_predictive():
    """Reference: NumPy (φᵀM, (1 + φᵀSφ) Σε) of eq. 3.19."""
    rng = np.random.default_rng(10)
    D, d_y = 7, 3
    noise_var = rng.uniform(0.1, 1.0, d_y)
    mean, raw, post = _random_posterior(rng, D, d_y, noise_var)
    s = ref.chol_factor(raw) @ ref.chol_factor(raw).T
    for _ in range(3):
        phi = rng.normal(size=D)
        got_m, got_c = blr.predict(post, jnp.asarray(phi))
        want_m, want_c = ref.predictive(phi, mean, s, noise_var)
        np.testing.assert_allclose(np.asarray(got_m), want_m, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(got_c), want_c, rtol=1e-12)
