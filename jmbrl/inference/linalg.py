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


def _ladder(cov: jax.Array, levels: tuple[float, ...]) -> jax.Array:
    """Absolute jitters ``[len(levels) + 1]``: the scaled ladder, then the Gershgorin rung."""
    # NumPy constants instead of jnp.eye/jnp.diagonal/concatenate: with jit disabled every jnp
    # op is compiled on its own, so fewer ops make the eager (fast-mode) path much cheaper.
    n = cov.shape[-1]
    eps = float(jnp.finfo(cov.dtype).eps)
    rel = [0.0 if r == 0 else max(r, 10 * eps) for r in levels]
    rel_all = np.array([*rel, rel[-1] if rel[-1] > 0 else 10 * eps], dtype=cov.dtype)
    last = np.zeros(len(rel) + 1, dtype=cov.dtype)
    last[-1] = 1.0
    diag = diagonal(cov)
    abs_diag = jnp.abs(diag)
    scale = jnp.sum(abs_diag) / n
    scale = jnp.where(scale > 0, scale, 1.0)
    # Gershgorin: cov + s I is strictly diagonally dominant for s > max_i(off_i - cov_ii)
    gershgorin = jnp.maximum(jnp.max(jnp.sum(jnp.abs(cov), axis=-1) - abs_diag - diag), 0.0)
    return rel_all * scale + last * gershgorin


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
def _jittered_cholesky(cov: jax.Array, ladder: jax.Array):
    """``(factor, level index, jitter)`` for the first rung of ``ladder`` that factorises."""
    jitter0 = ladder[0]
    factor0, found0 = _attempt(cov, jitter0)
    init = (jnp.zeros((), jnp.int32), factor0, found0, jitter0, cov, ladder)
    i, factor, _, jitter, _, _ = jax.lax.while_loop(_ladder_cond, _ladder_body, init)
    return factor, i, jitter


@_jittered_cholesky.defjvp
def _jittered_cholesky_jvp(primals, tangents):
    cov, ladder = primals
    dcov, _ = tangents  # the jitter is a constant: no tangent through the ladder
    factor, i, jitter = _jittered_cholesky(cov, ladder)
    # dL = L Phi(L^-1 dA L^-T), the rule jax uses for jnp.linalg.cholesky.
    y = solve_triangular(factor, dcov, lower=True)
    x = solve_triangular(factor, y.T, lower=True).T
    n = cov.shape[-1]
    phi = x * (np.tril(np.ones((n, n)), -1) + 0.5 * np.eye(n)).astype(x.dtype)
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
    ladder = jax.lax.stop_gradient(_ladder(cov, tuple(jitter)))
    factor, i, used = _jittered_cholesky(cov, ladder)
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


# ---------------------------------------------------------------------------------------------
# Batch-last kernels (``*_bl``): for callers that hold thousands of tiny matrices at once.
#
# Everything above is unbatched and meant to be ``vmap``-ed, which puts the batch axis first:
# ``[N, n, n]``. For I2C's 2x2/3x3 covariances that layout is slow on CPU: batched LAPACK
# calls and fusions over tiny minor axes were most of the N = 1000 filter's time in a
# profile. Here the batch axes are *last* (``[n, n, *B]``, ``[n, *B]``), so each entry of a
# small matrix is a contiguous ``[*B]`` vector and the closed-form (unrolled) factorisation
# and solves below are plain vectorised elementwise code. Not exported: helpers for the
# batched passes (``jmbrl.control.i2c``); they never raise (a failed factorisation is
# flagged, as under tracing above), whether or not jit is enabled.
# ---------------------------------------------------------------------------------------------

#: Largest ``n`` factorised in closed form; larger matrices go through LAPACK (vmapped).
MAX_UNROLLED = 6


def transpose_bl(a: jax.Array) -> jax.Array:
    """Swap the two leading (matrix) axes of ``a [i, j, *B]``."""
    return jnp.swapaxes(a, 0, 1)


def symmetrize_bl(a: jax.Array) -> jax.Array:
    """``(a + a^T) / 2`` over the two leading axes of ``a [n, n, *B]``."""
    return 0.5 * (a + transpose_bl(a))


def matmul_bl(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a [i, j, *B] @ b [j, k, *B] -> [i, k, *B]`` (the same batch axes ``*B`` on both).

    A broadcast product summed over ``j`` rather than ``dot_general``: XLA's CPU dot wants the
    batch axes leading and would transpose; this stays one vectorised fusion."""
    return jnp.sum(a[:, :, None] * b[None], axis=1)


def matvec_bl(a: jax.Array, x: jax.Array) -> jax.Array:
    """``a [i, j, *B] @ x [j, *B] -> [i, *B]``."""
    return jnp.sum(a * x[None], axis=1)


def eye_bl(n: int, ndim_batch: int, dtype) -> np.ndarray:
    """The identity ``[n, n, 1, ...]`` (``ndim_batch`` unit axes) to broadcast against ``*B``."""
    return np.eye(n, dtype=dtype).reshape((n, n) + (1,) * ndim_batch)


def _stack_bl(rows) -> jax.Array:
    """``[[a_ij [*B]]] -> [n, k, *B]`` from nested lists of equally shaped arrays."""
    return jnp.stack([jnp.stack(r) for r in rows])


def _ladder_bl(cov: jax.Array, levels: tuple[float, ...]) -> jax.Array:
    """:func:`_ladder` for ``cov [n, n, *B]``: the absolute jitters ``[len(levels) + 1, *B]``."""
    n = cov.shape[0]
    eps = float(jnp.finfo(cov.dtype).eps)
    rel = [0.0 if r == 0 else max(r, 10 * eps) for r in levels]
    rel_all = np.array([*rel, rel[-1] if rel[-1] > 0 else 10 * eps], dtype=cov.dtype)
    last = np.zeros(len(rel) + 1, dtype=cov.dtype)
    last[-1] = 1.0
    shape = (-1,) + (1,) * (cov.ndim - 2)
    diag = jnp.stack([cov[i, i] for i in range(n)])
    abs_diag = jnp.abs(diag)
    scale = jnp.sum(abs_diag, axis=0) / n
    scale = jnp.where(scale > 0, scale, 1.0)
    off = jnp.sum(jnp.abs(cov), axis=1) - abs_diag - diag
    gershgorin = jnp.maximum(jnp.max(off, axis=0), 0.0)
    return rel_all.reshape(shape) * scale + last.reshape(shape) * gershgorin


def _attempt_bl(cov: jax.Array, jitter: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Closed-form factor of ``cov [n, n, *B] + jitter I`` (column by column, as LAPACK's
    ``potf2``); NaN where a pivot is not positive, so ``found [*B]`` is False there."""
    n = cov.shape[0]
    zero = jnp.zeros_like(jitter)
    L = [[zero] * n for _ in range(n)]
    for j in range(n):
        s = cov[j, j] + jitter - sum((L[j][k] ** 2 for k in range(j)), zero)
        d = jnp.sqrt(jnp.where(s > 0, s, jnp.nan))
        L[j][j] = d
        for i in range(j + 1, n):
            L[i][j] = (cov[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), zero)) / d
    factor = _stack_bl(L)
    return factor, jnp.all(jnp.isfinite(factor), axis=(0, 1))


def _ladder_bl_cond(carry):
    i, _, found, _, _, _, ladder = carry
    return jnp.logical_and(jnp.any(jnp.logical_not(found)), i < ladder.shape[0] - 1)


def _ladder_bl_body(carry):
    # every element that has not found a rung yet moves to the next one (what vmap of the
    # unbatched ladder does); the others keep their factor
    i, factor, found, level, jitter, cov, ladder = carry
    j = jax.lax.dynamic_index_in_dim(ladder, i + 1, keepdims=False)
    f, ok = _attempt_bl(cov, j)
    move = jnp.logical_not(found)
    factor = jnp.where(move, f, factor)
    level = jnp.where(move, i + 1, level)
    jitter = jnp.where(move, j, jitter)
    return i + 1, factor, jnp.logical_or(found, ok), level, jitter, cov, ladder


@jax.custom_jvp
def _jittered_cholesky_bl(cov: jax.Array, ladder: jax.Array):
    """``(factor [n, n, *B], level [*B], jitter [*B])``, the first rung that factorises."""
    factor, found = _attempt_bl(cov, ladder[0])
    level = jnp.zeros(found.shape, jnp.int32)
    init = (jnp.zeros((), jnp.int32), factor, found, level, ladder[0], cov, ladder)
    _, factor, _, level, jitter, _, _ = jax.lax.while_loop(_ladder_bl_cond, _ladder_bl_body, init)
    return factor, level, jitter


@_jittered_cholesky_bl.defjvp
def _jittered_cholesky_bl_jvp(primals, tangents):
    cov, ladder = primals
    dcov, _ = tangents  # the jitter is a constant, as in the unbatched rule
    factor, level, jitter = _jittered_cholesky_bl(cov, ladder)
    n = cov.shape[0]
    x = transpose_bl(solve_lower_bl(factor, transpose_bl(solve_lower_bl(factor, dcov))))
    mask = (np.tril(np.ones((n, n)), -1) + 0.5 * np.eye(n)).astype(x.dtype)
    phi = x * mask.reshape((n, n) + (1,) * (cov.ndim - 2))
    dlevel = np.zeros(level.shape, dtype=jax.dtypes.float0)
    return (factor, level, jitter), (matmul_bl(factor, phi), dlevel, jnp.zeros_like(jitter))


def cholesky_bl(cov: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER) -> CholeskyResult:
    """:func:`cholesky` of every matrix of ``cov [n, n, *B]`` (batch axes last).

    The same symmetrisation, jitter ladder, fallback rung and ``ok`` flag, per matrix; it
    never raises. Closed form for ``n <= MAX_UNROLLED``, LAPACK otherwise.

    Returns:
        :class:`CholeskyResult` ``(factor [n, n, *B], jitter [*B], ok [*B])``.
    """
    n, batch = cov.shape[0], cov.shape[2:]
    if cov.ndim < 2 or cov.shape[1] != n:
        raise ValueError(f"cholesky_bl expects [n, n, *B], got shape {cov.shape}")
    if len(jitter) == 0:
        raise ValueError("jitter needs at least one level (use (0.0,) for no jitter)")
    cov = symmetrize_bl(cov)
    if n <= MAX_UNROLLED:
        ladder = jax.lax.stop_gradient(_ladder_bl(cov, tuple(jitter)))
        factor, level, used = _jittered_cholesky_bl(cov, ladder)
    else:
        flat = jnp.moveaxis(cov.reshape(n, n, -1), -1, 0)
        ladder = jax.lax.stop_gradient(jax.vmap(lambda c: _ladder(c, tuple(jitter)))(flat))
        factor, level, used = jax.vmap(_jittered_cholesky)(flat, ladder)
        factor = jnp.moveaxis(factor, 0, -1).reshape(cov.shape)
        level, used = level.reshape(batch), used.reshape(batch)
    return CholeskyResult(factor, used, level < len(jitter))


def solve_lower_bl(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``L^-1 b`` for lower-triangular ``L [n, n, *B]`` and ``b [n, *R]`` where ``*R`` ends in
    ``*B`` (``[n, *B]`` or ``[n, k, *B]``): forward substitution, unrolled over ``n``."""
    n = factor.shape[0]
    x = []
    for i in range(n):
        r = b[i]
        for k in range(i):
            r = r - factor[i, k] * x[k]
        x.append(r / factor[i, i])
    return jnp.stack(x)


def solve_upper_t_bl(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``L^-T b`` (back substitution with the transpose of ``L``), shapes as in
    :func:`solve_lower_bl`."""
    n = factor.shape[0]
    x = [None] * n
    for i in reversed(range(n)):
        r = b[i]
        for k in range(i + 1, n):
            r = r - factor[k, i] * x[k]
        x[i] = r / factor[i, i]
    return jnp.stack(x)


def cho_solve_bl(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``(L L^T)^-1 b`` for ``L [n, n, *B]``, ``b [n, *B]`` or ``[n, k, *B]``."""
    if factor.shape[0] > MAX_UNROLLED:
        n, batch = factor.shape[0], factor.shape[2:]
        lead = b.shape[1 : b.ndim - len(batch)]
        fl = jnp.moveaxis(factor.reshape(n, n, -1), -1, 0)
        bl = jnp.moveaxis(b.reshape((n, *lead, -1)), -1, 0)
        x = jax.vmap(lambda f, r: cho_solve((f, True), r))(fl, bl)
        return jnp.moveaxis(x, 0, -1).reshape(b.shape)
    return solve_upper_t_bl(factor, solve_lower_bl(factor, b))


def psd_solve_bl(a: jax.Array, b: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER):
    """:func:`psd_solve` for ``a [n, n, *B]``, ``b [n, *B]`` or ``[n, k, *B]`` (NaN where
    ``a`` is not positive definite; never raises)."""
    res = cholesky_bl(a, jitter)
    x = cho_solve_bl(res.factor, b)
    return jnp.where(res.ok, x, jnp.nan)
