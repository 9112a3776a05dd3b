"""Multivariate Gaussians as a ``(mean, cov)`` pytree, and their closed-form operations.

For ``z = (a, g) ~ N(mu, Sigma)`` split into the *rest* ``a`` and the *given* block ``g``::

    marginal:     g ~ N(mu_g, Sigma_gg)
    conditional:  a | g ~ N(mu_a + K (g - mu_g), Sigma_aa - K Sigma_ga),  K = Sigma_ag Sigma_gg^-1
    joint:        (x, y) ~ N([mu_x; mu_y], [[Sigma_x, C], [C^T, Sigma_y]])
    log-density:  log N(x; mu, Sigma) = -1/2 (r^T r + n log 2 pi) - sum_i log L_ii,
                  r = L^-1 (x - mu), Sigma = L L^T

All functions are unbatched (``mean [n]``, ``cov [n, n]``); ``vmap`` them over a batch of
Gaussians (a :class:`Gaussian` whose fields have a leading batch axis). Factorisations go
through :func:`jmbrl.inference.linalg.cholesky`: a covariance that is not positive definite
raises a ``ValueError`` eagerly and gives NaN under tracing (never a silently wrong value).

Why not ``distrax.MultivariateNormalFullCovariance`` (or ``jax.scipy.stats.multivariate_normal``)
for the density and sampling: both factorise without jitter and return NaN with no flag for a
covariance that is not positive definite, so they cannot share our checked factor; distrax's
``MultivariateNormalTri`` could take our factor but only wraps the same two triangular solves,
behind a ~4 s import of tensorflow-probability's substrate. The tests compare against
``scipy.stats.multivariate_normal``.

Where a user wants a distribution object (to sample, score, take KLs, or hand to other
code), :func:`to_distrax` gives ``distrax.MultivariateNormalTri`` over the checked factor;
distrax is imported on that call only, so the hot paths never pay for it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve, solve_triangular

from jmbrl.inference.linalg import DEFAULT_JITTER, cholesky, diagonal, symmetrize

__all__ = [
    "Gaussian",
    "LinearGaussian",
    "check_gaussian",
    "conditional",
    "joint",
    "linear_conditional",
    "log_prob",
    "marginal",
    "sample",
    "to_distrax",
]


class Gaussian(NamedTuple):
    """A multivariate normal ``N(mean, cov)``.

    Attributes:
        mean: ``[n]`` mean (``[..., n]`` for a batch, to be ``vmap``-ed over).
        cov: ``[n, n]`` covariance (``[..., n, n]`` for a batch).
    """

    mean: jax.Array
    cov: jax.Array


class LinearGaussian(NamedTuple):
    """A linear-Gaussian conditional ``p(a | g) = N(gain g + offset, cov)``.

    Attributes:
        gain: ``[m, k]`` the matrix ``K`` acting on the given variables.
        offset: ``[m]`` the constant ``k``.
        cov: ``[m, m]`` the conditional covariance (the Schur complement).
    """

    gain: jax.Array
    offset: jax.Array
    cov: jax.Array


def to_distrax(g: Gaussian, jitter: tuple[float, ...] = DEFAULT_JITTER):
    """``g`` as a ``distrax.MultivariateNormalTri`` (batch shape: ``g``'s leading axes).

    The scale is :func:`jmbrl.inference.linalg.cholesky` of each covariance (with its tiny
    relative jitter), so a covariance that is not positive definite raises ``ValueError``
    eagerly, and gives a NaN scale under tracing, never a silently different distribution::

        d = to_distrax(Gaussian(mean, cov))
        d.log_prob(x), d.sample(seed=key), d.kl_divergence(to_distrax(other))
    """
    import distrax  # lazy: a few seconds of tensorflow-probability's substrate

    def factor(cov):
        chol = cholesky(cov, jitter)  # raises eagerly when not positive definite
        return jnp.where(chol.ok, chol.factor, jnp.nan)  # under tracing: NaN, not a guess

    scale = jnp.vectorize(factor, signature="(n,n)->(n,n)")(g.cov)
    return distrax.MultivariateNormalTri(loc=g.mean, scale_tri=scale)


def check_gaussian(g: Gaussian, who: str = "this function") -> int:
    """Check that ``g`` is one unbatched Gaussian and return its dimension ``n``.

    Raises:
        ValueError: if ``mean`` is not ``[n]`` or ``cov`` not ``[n, n]``.
    """
    mean_shape, cov_shape = jnp.shape(g.mean), jnp.shape(g.cov)
    if len(mean_shape) != 1 or tuple(cov_shape) != (mean_shape[0], mean_shape[0]):
        raise ValueError(
            f"{who} expects one Gaussian with mean [n] and cov [n, n], got mean {mean_shape} "
            f"and cov {cov_shape}; vmap over a batch of Gaussians"
        )
    return mean_shape[0]


def _indices(idx: Sequence[int], n: int) -> np.ndarray:
    """Static, validated integer indices into a vector of length ``n``."""
    out = np.asarray(idx, dtype=np.int64).reshape(-1)
    if out.size == 0:
        raise ValueError("index set is empty")
    if np.any(out < -n) or np.any(out >= n):
        raise ValueError(f"indices {out.tolist()} out of range for dimension {n}")
    out = np.where(out < 0, out + n, out)
    if len(np.unique(out)) != out.size:
        raise ValueError(f"indices {out.tolist()} contain duplicates")
    return out


def split_indices(idx_given: Sequence[int], n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(given, rest)``: the validated indices ``idx_given`` and the other components of an
    ``n``-vector in increasing order (shared with :mod:`jmbrl.inference.batch_last`)."""
    gi = _indices(idx_given, n)
    ai = np.setdiff1d(np.arange(n), gi)
    if ai.size == 0:
        raise ValueError("conditioning on every component leaves nothing to condition")
    return gi, ai


def marginal(g: Gaussian, idx: Sequence[int]) -> Gaussian:
    """The marginal of the components ``idx`` (in that order).

    Args:
        g: the joint Gaussian, ``mean [n]``, ``cov [n, n]``.
        idx: static sequence of ``k`` distinct indices.

    Returns:
        ``Gaussian(mean [k], cov [k, k])``.
    """
    n = check_gaussian(g, "marginal")
    i = _indices(idx, n)
    return Gaussian(g.mean[i], g.cov[np.ix_(i, i)])


def linear_conditional(
    joint_g: Gaussian, idx_given: Sequence[int], jitter: tuple[float, ...] = DEFAULT_JITTER
) -> LinearGaussian:
    """The conditional of the other components given ``idx_given``, as a linear Gaussian.

    ``p(a | g) = N(K g + k, Sigma_aa - K Sigma_ga)`` with ``K = Sigma_ag Sigma_gg^-1`` and
    ``k = mu_a - K mu_g``, where ``a`` are the components not in ``idx_given`` in increasing
    order. (This is the thesis's closed-loop controller, eq. 5.3, when ``g`` is the state.)

    Args:
        joint_g: ``Gaussian(mean [n], cov [n, n])``.
        idx_given: static sequence of the ``k < n`` given indices.
        jitter: relative jitter ladder for factorising ``Sigma_gg``.

    Returns:
        ``LinearGaussian(gain [n - k, k], offset [n - k], cov [n - k, n - k])``; NaN under
        tracing if ``Sigma_gg`` is not positive definite (``ValueError`` eagerly).
    """
    gi, ai = split_indices(idx_given, check_gaussian(joint_g, "linear_conditional"))
    mu, cov = joint_g
    chol = cholesky(cov[np.ix_(gi, gi)], jitter)
    cov_ag = cov[np.ix_(ai, gi)]
    gain = cho_solve((chol.factor, True), cov_ag.T).T  # Sigma_ag Sigma_gg^-1
    gain = jnp.where(chol.ok, gain, jnp.nan)
    offset = mu[ai] - gain @ mu[gi]
    cond_cov = symmetrize(cov[np.ix_(ai, ai)] - gain @ cov_ag.T)
    return LinearGaussian(gain, offset, cond_cov)


def conditional(
    joint_g: Gaussian,
    idx_given: Sequence[int],
    value: jax.Array,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> Gaussian:
    """Condition ``joint_g`` on the components ``idx_given`` taking ``value``.

    Args:
        joint_g: ``Gaussian(mean [n], cov [n, n])``.
        idx_given: static sequence of the ``k < n`` given indices.
        value: ``[k]`` the observed values of those components (in the order of
            ``idx_given``).
        jitter: relative jitter ladder for factorising ``Sigma_gg``.

    Returns:
        ``Gaussian(mean [n - k], cov [n - k, n - k])`` over the remaining components in
        increasing index order.
    """
    k = len(_indices(idx_given, check_gaussian(joint_g, "conditional")))
    value = jnp.asarray(value, dtype=joint_g.mean.dtype)
    if value.shape != (k,):
        raise ValueError(f"value must have shape {(k,)}, got {value.shape}")
    lin = linear_conditional(joint_g, idx_given, jitter)
    return Gaussian(lin.gain @ value + lin.offset, lin.cov)


def joint(g_x: Gaussian, g_y: Gaussian, cross_cov: jax.Array) -> Gaussian:
    """The joint Gaussian of ``x`` and ``y`` from the marginals and ``Cov[x, y]``.

    Args:
        g_x: ``Gaussian(mean [n], cov [n, n])``.
        g_y: ``Gaussian(mean [m], cov [m, m])``.
        cross_cov: ``[n, m]`` the cross-covariance ``E[(x - mu_x)(y - mu_y)^T]`` (the second
            output of :func:`jmbrl.inference.propagate` when ``y = f(x)``).

    Returns:
        ``Gaussian(mean [n + m], cov [n + m, n + m])`` of ``(x, y)``.
    """
    n = check_gaussian(g_x, "joint")
    m = check_gaussian(g_y, "joint")
    if jnp.shape(cross_cov) != (n, m):
        raise ValueError(f"cross_cov must have shape {(n, m)}, got {jnp.shape(cross_cov)}")
    mean = jnp.concatenate([g_x.mean, g_y.mean])
    cov = jnp.block([[g_x.cov, cross_cov], [cross_cov.T, g_y.cov]])
    return Gaussian(mean, cov)


def log_prob(g: Gaussian, x: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER) -> jax.Array:
    """Log-density ``log N(x; mean, cov)``.

    Args:
        g: ``Gaussian(mean [n], cov [n, n])``.
        x: ``[..., n]`` points (any leading shape).
        jitter: relative jitter ladder (a jittered covariance gives the density of the
            jittered Gaussian).

    Returns:
        ``[...]`` log-densities; NaN under tracing if ``cov`` is not positive definite
        (``ValueError`` eagerly).
    """
    n = check_gaussian(g, "log_prob")
    x = jnp.asarray(x, dtype=g.mean.dtype)
    if x.shape[-1:] != (n,):
        raise ValueError(f"x must end in the dimension {n}, got shape {x.shape}")
    chol = cholesky(g.cov, jitter)
    lead = x.shape[:-1]
    r = solve_triangular(chol.factor, (x - g.mean).reshape(-1, n).T, lower=True)  # [n, N]
    maha = jnp.sum(r**2, axis=0).reshape(lead)
    half_logdet = jnp.sum(jnp.log(diagonal(chol.factor)))
    out = -0.5 * (maha + n * math.log(2.0 * math.pi)) - half_logdet
    return jnp.where(chol.ok, out, jnp.nan)


def sample(
    key: jax.Array,
    g: Gaussian,
    shape: Sequence[int] = (),
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> jax.Array:
    """Draw ``mean + L eps`` with ``eps ~ N(0, I)`` and ``cov = L L^T``.

    Args:
        key: a PRNG key.
        g: ``Gaussian(mean [n], cov [n, n])``.
        shape: static sample shape ``S``.
        jitter: relative jitter ladder.

    Returns:
        ``[*S, n]`` samples; NaN under tracing if ``cov`` is not positive definite
        (``ValueError`` eagerly).
    """
    n = check_gaussian(g, "sample")
    chol = cholesky(g.cov, jitter)
    eps = jax.random.normal(key, (*tuple(shape), n), dtype=g.mean.dtype)
    out = g.mean + eps @ chol.factor.T
    return jnp.where(chol.ok, out, jnp.nan)
