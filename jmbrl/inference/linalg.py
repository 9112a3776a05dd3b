"""Covariance numerics: symmetrisation, Cholesky with a jitter ladder and a flag, PSD solves.

A covariance ``Sigma [n, n]`` is factorised as ``Sigma + j I = L L^T`` with the smallest ``j``
of a *ladder* that works. The ladder is relative to the covariance's scale
``s = mean_i |Sigma_ii|`` (1 if that is 0, so a zero covariance gets absolute jitter)::

    j_0 = 0,   j_k = max(r_k, 10 eps) * s   for the relative levels r_k of ``jitter``

and, if every level fails, a last rung ``j = max_i(sum_{j != i} |Sigma_ij| - Sigma_ii) + j_K``
(the Gershgorin shift, which makes ``Sigma + j I`` strictly diagonally dominant and hence
positive definite for any finite symmetric ``Sigma``). The last rung is a *fallback*, not a
success: it keeps the result finite, and the correlations of ``Sigma``, but sets ``ok = False``.

What happens when the ladder fails depends on whether the values are known:

* **eagerly** (concrete arrays: jit disabled, or a call outside ``jax.jit``), :func:`cholesky`
  raises a ``ValueError`` that names the smallest eigenvalue;
* **under tracing** (``jax.jit``, ``vmap``) it cannot raise, so it returns the fallback factor
  with ``ok = False``. Functions that return one array (:func:`psd_solve` and the density
  helpers of :mod:`jmbrl.inference.gaussian`) turn a failed factorisation into NaN; functions
  that return containers (:func:`jmbrl.inference.propagate`, the nudges) carry the ``ok``
  flag. Never a silent switch to a diagonal covariance (the original implementation's fault,
  ``docs/original-implementation.md`` §3 and §7.9).

The factor is differentiable: its JVP is the standard Cholesky rule
``dL = L Phi(L^-1 dSigma L^-T)`` (``Phi`` = lower triangle with half the diagonal), with the
chosen jitter treated as a constant, so ``jax.grad`` works through the ladder's
``lax.while_loop``. In the common case (the first level works) the loop body never runs, also
under ``vmap``, so the ladder costs one factorisation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve, solve_triangular

__all__ = [
    "DEFAULT_JITTER",
    "CholeskyResult",
    "cholesky",
    "diagonal",
    "is_concrete",
    "psd_solve",
    "symmetrize",
]

#: Relative jitter levels tried in order (see the module docstring).
DEFAULT_JITTER: tuple[float, ...] = (0.0, 1e-9, 1e-7, 1e-5)


class CholeskyResult(NamedTuple):
    """A lower Cholesky factor of a jittered covariance, ``cov + jitter I = factor factor^T``.

    Attributes:
        factor: ``[n, n]`` lower-triangular factor (finite for finite input, also on failure).
        jitter: ``[]`` the absolute jitter added to the diagonal.
        ok: ``[]`` bool, False when no level of the ladder worked and ``factor`` is the
            Gershgorin fallback (or when the input is not finite).
    """

    factor: jax.Array
    jitter: jax.Array
    ok: jax.Array


def symmetrize(a: jax.Array) -> jax.Array:
    """``(a + a^T) / 2`` over the last two axes."""
    a = jnp.asarray(a)
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def diagonal(a: jax.Array) -> jax.Array:
    """The diagonal ``[n]`` of one ``[n, n]`` matrix (two ops, cheaper eagerly than
    ``jnp.diagonal``, which dispatches about ten)."""
    return jnp.sum(a * np.eye(a.shape[-1], dtype=a.dtype), axis=-1)


def is_concrete(x) -> bool:
    """True when ``x`` holds a known value (not a jit/vmap tracer), so Python may branch on it."""
    return jax.core.is_concrete(x)


def jitter_ladder(cov: jax.Array, levels: tuple[float, ...]) -> jax.Array:
    """Absolute jitters ``[len(levels) + 1, *B]`` for ``cov [n, n, *B]`` (``*B`` may be
    empty): the scaled ladder, then the Gershgorin rung. Shared by :func:`cholesky` and
    :func:`jmbrl.inference.batch_last.cholesky`."""
    # NumPy constants instead of jnp.eye/jnp.diagonal/concatenate: with jit disabled every jnp
    # op is compiled on its own, so fewer ops make the eager (fast-mode) path much cheaper.
    n = cov.shape[0]
    unit = (1,) * (cov.ndim - 2)
    eps = float(jnp.finfo(cov.dtype).eps)
    rel = [0.0 if r == 0 else max(r, 10 * eps) for r in levels]
    rel_all = np.array([*rel, rel[-1] if rel[-1] > 0 else 10 * eps], dtype=cov.dtype)
    last = np.zeros(len(rel) + 1, dtype=cov.dtype)
    last[-1] = 1.0
    diag = jnp.sum(cov * np.eye(n, dtype=cov.dtype).reshape((n, n) + unit), axis=1)  # [n, *B]
    abs_diag = jnp.abs(diag)
    scale = jnp.sum(abs_diag, axis=0) / n
    scale = jnp.where(scale > 0, scale, 1.0)
    # Gershgorin: cov + s I is strictly diagonally dominant for s > max_i(off_i - cov_ii)
    off = jnp.sum(jnp.abs(cov), axis=1) - abs_diag - diag
    gershgorin = jnp.maximum(jnp.max(off, axis=0), 0.0)
    return rel_all.reshape((-1, *unit)) * scale + last.reshape((-1, *unit)) * gershgorin


def tangent_mask(n: int, dtype, ndim_batch: int = 0) -> np.ndarray:
    """``Phi``'s mask of the Cholesky JVP (lower triangle, half the diagonal), ``[n, n]`` with
    ``ndim_batch`` trailing unit axes. Shared with :mod:`jmbrl.inference.batch_last`."""
    mask = (np.tril(np.ones((n, n)), -1) + 0.5 * np.eye(n)).astype(dtype)
    return mask.reshape((n, n) + (1,) * ndim_batch)


def _attempt(cov: jax.Array, jitter: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Factor ``cov + jitter I``; NaN-filled (so ``found`` is False) when that is not PD."""
    n = cov.shape[-1]
    # cholesky_p then a constant lower mask: what jax.lax.linalg.cholesky does, in 2 ops
    # instead of 7 (its tril builds the mask from iotas each call, costly with jit disabled).
    raw = jax.lax.linalg.cholesky_p.bind(cov + jitter * np.eye(n, dtype=cov.dtype))
    factor = raw * np.tril(np.ones((n, n), dtype=cov.dtype))
    return factor, jnp.all(jnp.isfinite(factor))


# Module-level loop functions (everything in the carry, nothing closed over) so that jax's
# caches hit: under an eager ``vmap`` a fresh closure would recompile the loop on every call.
def _ladder_cond(carry):
    i, _, found, _, _, ladder = carry
    return jnp.logical_and(jnp.logical_not(found), i < ladder.shape[0] - 1)


def _ladder_body(carry):
    i, _, _, _, cov, ladder = carry
    jitter = jax.lax.dynamic_index_in_dim(ladder, i + 1, keepdims=False)
    factor, found = _attempt(cov, jitter)
    return i + 1, factor, found, jitter, cov, ladder


@jax.custom_jvp
def jittered_cholesky(cov: jax.Array, ladder: jax.Array):
    """``(factor, level index, jitter)`` for the first rung of ``ladder`` that factorises
    (``cov [n, n]``, ``ladder`` from :func:`jitter_ladder`; differentiable in ``cov``)."""
    jitter0 = ladder[0]
    factor0, found0 = _attempt(cov, jitter0)
    init = (jnp.zeros((), jnp.int32), factor0, found0, jitter0, cov, ladder)
    i, factor, _, jitter, _, _ = jax.lax.while_loop(_ladder_cond, _ladder_body, init)
    return factor, i, jitter


@jittered_cholesky.defjvp
def _jittered_cholesky_jvp(primals, tangents):
    cov, ladder = primals
    dcov, _ = tangents  # the jitter is a constant: no tangent through the ladder
    factor, i, jitter = jittered_cholesky(cov, ladder)
    # dL = L Phi(L^-1 dA L^-T), the rule jax uses for jnp.linalg.cholesky.
    y = solve_triangular(factor, dcov, lower=True)
    x = solve_triangular(factor, y.T, lower=True).T
    phi = x * tangent_mask(cov.shape[-1], x.dtype)
    di = np.zeros(np.shape(i), dtype=jax.dtypes.float0)
    return (factor, i, jitter), (factor @ phi, di, jnp.zeros_like(jitter))


def _raise_not_pd(cov: jax.Array, jitter: jax.Array) -> None:
    values = np.asarray(jax.device_get(jax.lax.stop_gradient(cov)))
    if not np.all(np.isfinite(values)):
        raise ValueError(
            f"covariance is not finite (contains NaN or inf), shape {values.shape}; "
            "its Cholesky factor is undefined"
        )
    min_eig = float(np.linalg.eigvalsh(values).min())
    raise ValueError(
        "covariance is not positive definite: Cholesky failed even with jitter "
        f"{float(jitter):.3g} on the diagonal (smallest eigenvalue {min_eig:.3g}, "
        f"shape {values.shape})"
    )


def cholesky(cov: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER) -> CholeskyResult:
    """Lower Cholesky factor of the symmetrised ``cov``, with a jitter ladder and a flag.

    Args:
        cov: ``[n, n]`` covariance (unbatched; ``vmap`` for a batch).
        jitter: relative jitter levels tried in order (a static tuple; ``(0.0,)`` tries the
            exact factorisation only). See the module docstring for the scaling and the
            fallback rung.

    Returns:
        A :class:`CholeskyResult` ``(factor [n, n], jitter [], ok [])``.

    Raises:
        ValueError: eagerly (concrete values), when ``cov`` is not positive definite even with
            the largest jitter, or is not finite. Under tracing the result is flagged instead.
    """
    cov = jnp.asarray(cov)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1]:
        raise ValueError(f"cholesky expects one square [n, n] matrix, got shape {cov.shape}")
    if len(jitter) == 0:
        raise ValueError("jitter needs at least one level (use (0.0,) for no jitter)")
    cov = symmetrize(cov)
    ladder = jax.lax.stop_gradient(jitter_ladder(cov, tuple(jitter)))
    factor, i, used = jittered_cholesky(cov, ladder)
    ok = i < len(jitter)  # a rung of the ladder worked (the fallback rung is not success)
    if is_concrete(ok) and not bool(ok):
        _raise_not_pd(cov, ladder[-2])
    return CholeskyResult(factor, used, ok)


def psd_solve(a: jax.Array, b: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER) -> jax.Array:
    """Solve ``a x = b`` for a symmetric positive definite ``a`` by Cholesky.

    Args:
        a: ``[n, n]`` symmetric positive (semi-)definite matrix (jittered as in
            :func:`cholesky`).
        b: ``[n]`` or ``[n, k]`` right-hand side.
        jitter: relative jitter ladder, as in :func:`cholesky`.

    Returns:
        ``x`` with the shape of ``b``; all NaN under tracing when ``a`` is not positive
        definite (eagerly a ``ValueError`` is raised instead).
    """
    res = cholesky(a, jitter)
    x = cho_solve((res.factor, True), b)
    return jnp.where(res.ok, x, jnp.nan)
