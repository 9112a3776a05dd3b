"""Bayesian multivariate linear regression with a matrix-normal prior and posterior (thesis §3).

Model, with features ``phi [D]`` and targets ``y [d_y]``::

    y^T = phi^T W + e^T,         e ~ N(0, Sigma_eps),    Sigma_eps = diag(noise_std^2)
    prior      W ~ MN(0,   sigma0^2 I_D, Sigma_eps)      (sigma0^2 = 1 + 1e-3)
    posterior  W ~ MN(M,   S,            Sigma_eps)      (S = L L^T, softplus diagonal of L)

The output covariance is shared by prior, posterior and likelihood (thesis §3.3), which makes
the posterior predictive of one input matrix-normal in closed form::

    mean(phi) = phi^T M,     cov(phi) = (1 + phi^T S phi) Sigma_eps          (eq. 3.19)

and the model conjugate: the exact posterior is ``MN(M_N, S_N, Sigma_eps)`` with
``S_N = (I / sigma0^2 + Phi^T Phi)^{-1}``, ``M_N = S_N Phi^T Y`` (:func:`exact_posterior`).

ELBO (Appendix B) of a minibatch ``(Phi [n, D], Y [n, d_y])`` drawn from ``N`` points::

    ELL = -n d_y/2 log 2 pi - n/2 log|Sigma_eps| - 1/2 tr(Sigma_eps^-1 (Y - Phi M)^T (Y - Phi M))
          - d_y/2 tr(S Phi^T Phi)
    KL  = d_y/2 tr(S) / sigma0^2 + 1/2 tr(M^T M Sigma_eps^-1) / sigma0^2
          - 1/2 (D d_y + d_y log|S| - D d_y log sigma0^2)
    loss = -(ELL / n) + KL / N           (the per-point negative ELBO; unbiased over minibatches)

The original added the full KL to every minibatch sum (over-weighting it by the number of
minibatches); here it is scaled by ``n / N`` and the loss is per point, so a stopping
threshold does not depend on the batch size.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "BLRPosterior",
    "PRIOR_VARIANCE",
    "elbo_loss",
    "exact_posterior",
    "expected_log_likelihood",
    "gaussian_kl",
    "kl_posterior_prior",
    "moment_matching_loss",
    "posterior_factor",
    "predict",
]

PRIOR_VARIANCE = 1.0 + 1e-3  # sigma0^2 of the thesis (eq. 3.7)


class BLRPosterior(NamedTuple):
    """The posterior in array form.

    Attributes:
        mean: ``M [D, d_y]``.
        chol: ``L [D, D]``, lower triangular with positive diagonal; ``S = L L^T``.
        noise_var: ``diag(Sigma_eps) [d_y]``.
    """

    mean: jax.Array
    chol: jax.Array
    noise_var: jax.Array


def posterior_factor(raw: jax.Array) -> jax.Array:
    """``L`` from an unconstrained square matrix: strict lower part plus softplus diagonal."""
    return jnp.tril(raw, -1) + jnp.diag(jax.nn.softplus(jnp.diag(raw)))


def predict(post: BLRPosterior, phi: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Posterior predictive of feature vectors ``phi [..., D]``: ``(mean [..., d_y],
    cov [..., d_y, d_y])``.

    Written for any leading batch shape (not ``vmap``-ed over points): the batch becomes one
    ``[B, D] @ [D, D]`` product whose rows are squared and summed, where ``vmap`` of the
    one-point form left XLA a ``[D, B]`` layout and an extra transpose and reduction pass
    (the head was then about half of a 14 000-point prediction; BENCHMARKS.md).
    """
    mean = phi @ post.mean
    lphi = phi @ post.chol
    scale = 1.0 + jnp.sum(lphi * lphi, axis=-1)
    return mean, scale[..., None, None] * jnp.diag(post.noise_var)


def expected_log_likelihood(post: BLRPosterior, phi: jax.Array, y: jax.Array) -> jax.Array:
    """``E_q[log p(Y | Phi, W)]`` of a batch ``phi [n, D]``, ``y [n, d_y]`` (closed form)."""
    n, d_y = y.shape
    resid = y - phi @ post.mean
    lphi = phi @ post.chol  # [n, D]; tr(S Phi^T Phi) = |Phi L|_F^2
    return (
        -0.5 * n * d_y * jnp.log(2.0 * jnp.pi)
        - 0.5 * n * jnp.sum(jnp.log(post.noise_var))
        - 0.5 * jnp.sum(resid**2 / post.noise_var)
        - 0.5 * d_y * jnp.sum(lphi**2)
    )


def kl_posterior_prior(post: BLRPosterior, prior_var: float = PRIOR_VARIANCE) -> jax.Array:
    """``KL[q(W) || p(W)]`` of the matrix normals (thesis eq. B.4)."""
    D, d_y = post.mean.shape
    trace_s = jnp.sum(post.chol**2)
    logdet_s = 2.0 * jnp.sum(jnp.log(jnp.diag(post.chol)))
    mahal = jnp.sum(post.mean**2 / post.noise_var) / prior_var
    return 0.5 * (
        d_y * trace_s / prior_var + mahal - D * d_y - d_y * logdet_s + D * d_y * jnp.log(prior_var)
    )


def elbo_loss(
    post: BLRPosterior,
    phi: jax.Array,
    y: jax.Array,
    num_data: int,
    prior_var: float = PRIOR_VARIANCE,
) -> jax.Array:
    """Per-point negative ELBO of a minibatch drawn from ``num_data`` points (module docstring)."""
    n = y.shape[0]
    return (
        -expected_log_likelihood(post, phi, y) / n + kl_posterior_prior(post, prior_var) / num_data
    )


def exact_posterior(
    phi: jax.Array, y: jax.Array, noise_var: jax.Array, prior_var: float = PRIOR_VARIANCE
) -> BLRPosterior:
    """The conjugate posterior for fixed features: ``S_N = (I/sigma0^2 + Phi^T Phi)^-1``."""
    D = phi.shape[1]
    precision = jnp.eye(D, dtype=phi.dtype) / prior_var + phi.T @ phi
    prec_chol = jnp.linalg.cholesky(precision)
    mean = jax.scipy.linalg.cho_solve((prec_chol, True), phi.T @ y)
    cov = jax.scipy.linalg.cho_solve((prec_chol, True), jnp.eye(D, dtype=phi.dtype))
    chol = jnp.linalg.cholesky(0.5 * (cov + cov.T))
    return BLRPosterior(mean=mean, chol=chol, noise_var=jnp.asarray(noise_var))


def gaussian_kl(mean_p, cov_p, mean_q, cov_q) -> jax.Array:
    """``KL[N(mean_p, cov_p) || N(mean_q, cov_q)]`` for ``[d]``/``[d, d]`` (Cholesky-based)."""
    d = mean_p.shape[-1]
    chol_q = jnp.linalg.cholesky(cov_q)
    chol_p = jnp.linalg.cholesky(cov_p)
    solve = jax.scipy.linalg.solve_triangular
    trace = jnp.sum(solve(chol_q, chol_p, lower=True) ** 2)
    diff = solve(chol_q, mean_q - mean_p, lower=True)
    logdet = 2.0 * (jnp.sum(jnp.log(jnp.diag(chol_q))) - jnp.sum(jnp.log(jnp.diag(chol_p))))
    return 0.5 * (trace + diff @ diff - d + logdet)


def moment_matching_loss(pred_mean, pred_cov, target_mean, target_cov) -> jax.Array:
    """Thesis eq. 3.23: mean over a batch of ``KL[N(target) || N(prediction)]`` (M-projection).

    Shapes ``[n, d]`` and ``[n, d, d]``. Unlike the original (``2 KL`` minus constants, summed),
    this is the KL itself, averaged, so its value is interpretable (0 at a perfect match).
    """
    return jnp.mean(jax.vmap(gaussian_kl)(target_mean, target_cov, pred_mean, pred_cov))
