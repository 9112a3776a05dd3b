"""Batch-last inference: the kernels of :mod:`jmbrl.inference` for thousands of small Gaussians.

The rest of :mod:`jmbrl.inference` is unbatched: one ``Gaussian(mean [n], cov [n, n])`` per
call, ``vmap`` for a batch, which puts the batch axis *first* (``[N, n, n]``). For I2C's
2x2 to 4x4 covariances at N = 1000 initial states that layout is slow on CPU: batched LAPACK
calls and fusions over tiny minor axes were most of the filter's time in a profile. This
module holds the same operations with the batch axes *last*::

    mean [n, *B]      cov [n, n, *B]      nodes [p, n, *B]      flags, alpha [*B]

so that each entry of a small matrix is a contiguous ``[*B]`` vector and the factorisation
and solves are unrolled closed forms, plain vectorised elementwise code. ``*B`` may be any
number of axes (also none). I2C's batched passes (:mod:`jmbrl.control.i2c`) run on it.

The names are those of the unbatched API, so a call reads the same in either layout::

    from jmbrl.inference import batch_last as bl

    out = bl.propagate(f, Gaussian(mean, cov), cubature())       # mean [n, B], cov [n, n, B]
    same = jax.vmap(lambda m, c: propagate(f, Gaussian(m, c), cubature()),
                    in_axes=(1, 2))(mean, cov)                     # the batch-first twin

=========================  =========================================================
batch-last                 unbatched partner (``vmap`` over the trailing axes)
=========================  =========================================================
:func:`cholesky`           :func:`jmbrl.inference.cholesky` (same ladder and flag)
:func:`psd_solve`          :func:`jmbrl.inference.psd_solve`
:func:`linear_conditional` :func:`jmbrl.inference.linear_conditional`
:func:`sigma_points`       :func:`jmbrl.inference.sigma_points`
:func:`propagate`          :func:`jmbrl.inference.propagate`
:func:`nudge`              :func:`jmbrl.inference.nudge`
:func:`symmetrize`         :func:`jmbrl.inference.symmetrize`
=========================  =========================================================

and the layout's own helpers: :func:`transpose`, :func:`matmul`, :func:`matvec`, :func:`eye`,
:func:`solve_lower`, :func:`solve_upper_t`, :func:`cho_solve`, :func:`weighted_cov`,
:func:`map_batch` (apply an unbatched function to every ``[n]`` column) and
:func:`map_points` (the same over nodes ``[p, n, *B]``).

**Contract.** The formulas, the jitter ladder and its fallback rung, and the ``ok`` flags are
those of the unbatched functions, per element; ``tests/inference/test_batch_last.py`` checks
every function here against ``vmap`` of its partner, value by value and flag by flag. One
difference, by design: these functions never raise for a covariance that is not positive
definite, not even eagerly (a batch of 1000 states should not stop at one bad state); they
flag it in ``ok [*B]`` as the unbatched functions do under tracing. What the unbatched twins
share with these (the ladder, the JVP's mask, the nudge's weights and checks, the
finiteness test of a propagation) is one private helper in their modules, used by both.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve as _lapack_cho_solve

from jmbrl.inference.gaussian import Gaussian, LinearGaussian, split_indices
from jmbrl.inference.linalg import (
    DEFAULT_JITTER,
    CholeskyResult,
    jitter_ladder,
    jittered_cholesky,
    tangent_mask,
)
from jmbrl.inference.nudge import (
    Cost,
    NudgeResult,
    check_nudge_rule,
    log_weights,
)
from jmbrl.inference.propagate import (
    Function,
    Propagated,
    SigmaPoints,
    checked_propagation,
    value_and_output,
)
from jmbrl.inference.rules import Linearization, Rule, unit_nodes

__all__ = [
    "MAX_UNROLLED",
    "MIN_ELEMENTS_COMPUTED_ONCE",
    "cho_solve",
    "cholesky",
    "eye",
    "linear_conditional",
    "map_batch",
    "map_points",
    "matmul",
    "matvec",
    "nudge",
    "propagate",
    "psd_solve",
    "sigma_points",
    "solve_lower",
    "solve_upper_t",
    "symmetrize",
    "transpose",
    "weighted_cov",
]

#: Largest ``n`` factorised in closed form; larger matrices go through LAPACK (vmapped).
MAX_UNROLLED = 6

#: Below this many node values per call, :func:`map_points` skips its conditional: its two
#: compiled copies of ``f`` cost more compile time than the duplicated evaluations cost at run
#: time on small batches (measured on the I2C pendulum at N = 10; BENCHMARKS.md).
MIN_ELEMENTS_COMPUTED_ONCE = 4096


# ---------------------------------------------------------------------------------------------
# The layout's small-matrix algebra
# ---------------------------------------------------------------------------------------------


def transpose(a: jax.Array) -> jax.Array:
    """Swap the two leading (matrix) axes of ``a [i, j, *B]``."""
    return jnp.swapaxes(a, 0, 1)


def symmetrize(a: jax.Array) -> jax.Array:
    """``(a + a^T) / 2`` over the two leading axes of ``a [n, n, *B]``."""
    return 0.5 * (a + transpose(a))


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a [i, j, *B] @ b [j, k, *B] -> [i, k, *B]`` (the same batch axes ``*B`` on both).

    A broadcast product summed over ``j`` rather than ``dot_general``: XLA's CPU dot wants the
    batch axes leading and would transpose; this stays one vectorised fusion."""
    return jnp.sum(a[:, :, None] * b[None], axis=1)


def matvec(a: jax.Array, x: jax.Array) -> jax.Array:
    """``a [i, j, *B] @ x [j, *B] -> [i, *B]``."""
    return jnp.sum(a * x[None], axis=1)


def eye(n: int, ndim_batch: int, dtype) -> np.ndarray:
    """The identity ``[n, n, 1, ...]`` (``ndim_batch`` unit axes) to broadcast against ``*B``."""
    return np.eye(n, dtype=dtype).reshape((n, n) + (1,) * ndim_batch)


def _stack(rows) -> jax.Array:
    """``[[a_ij [*B]]] -> [n, k, *B]`` from nested lists of equally shaped arrays."""
    return jnp.stack([jnp.stack(r) for r in rows])


# ---------------------------------------------------------------------------------------------
# Cholesky with the jitter ladder, and the solves
# ---------------------------------------------------------------------------------------------


def _attempt(cov: jax.Array, jitter: jax.Array) -> tuple[jax.Array, jax.Array]:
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
    factor = _stack(L)
    return factor, jnp.all(jnp.isfinite(factor), axis=(0, 1))


# Module-level loop functions (everything in the carry), as in linalg: jax's caches then hit.
def _ladder_cond(carry):
    i, _, found, _, _, _, ladder = carry
    return jnp.logical_and(jnp.any(jnp.logical_not(found)), i < ladder.shape[0] - 1)


def _ladder_body(carry):
    # every element that has not found a rung yet moves to the next one (what vmap of the
    # unbatched ladder does); the others keep their factor
    i, factor, found, level, jitter, cov, ladder = carry
    j = jax.lax.dynamic_index_in_dim(ladder, i + 1, keepdims=False)
    f, ok = _attempt(cov, j)
    move = jnp.logical_not(found)
    factor = jnp.where(move, f, factor)
    level = jnp.where(move, i + 1, level)
    jitter = jnp.where(move, j, jitter)
    return i + 1, factor, jnp.logical_or(found, ok), level, jitter, cov, ladder


@jax.custom_jvp
def _jittered_cholesky(cov: jax.Array, ladder: jax.Array):
    """``(factor [n, n, *B], level [*B], jitter [*B])``, the first rung that factorises."""
    factor, found = _attempt(cov, ladder[0])
    level = jnp.zeros(found.shape, jnp.int32)
    init = (jnp.zeros((), jnp.int32), factor, found, level, ladder[0], cov, ladder)
    _, factor, _, level, jitter, _, _ = jax.lax.while_loop(_ladder_cond, _ladder_body, init)
    return factor, level, jitter


@_jittered_cholesky.defjvp
def _jittered_cholesky_jvp(primals, tangents):
    cov, ladder = primals
    dcov, _ = tangents  # the jitter is a constant, as in the unbatched rule
    factor, level, jitter = _jittered_cholesky(cov, ladder)
    x = transpose(solve_lower(factor, transpose(solve_lower(factor, dcov))))
    phi = x * tangent_mask(cov.shape[0], x.dtype, cov.ndim - 2)
    dlevel = np.zeros(level.shape, dtype=jax.dtypes.float0)
    return (factor, level, jitter), (matmul(factor, phi), dlevel, jnp.zeros_like(jitter))


def cholesky(cov: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER) -> CholeskyResult:
    """:func:`jmbrl.inference.cholesky` of every matrix of ``cov [n, n, *B]``.

    The same symmetrisation, jitter ladder, fallback rung and ``ok`` flag, per matrix, and
    the same differentiable factor; it never raises. Closed form for ``n <= MAX_UNROLLED``,
    LAPACK (``vmap`` of the unbatched factorisation) otherwise.

    Returns:
        :class:`~jmbrl.inference.CholeskyResult` ``(factor [n, n, *B], jitter [*B], ok [*B])``.
    """
    if cov.ndim < 2 or cov.shape[1] != cov.shape[0]:
        raise ValueError(f"batch_last.cholesky expects [n, n, *B], got shape {cov.shape}")
    if len(jitter) == 0:
        raise ValueError("jitter needs at least one level (use (0.0,) for no jitter)")
    n, batch = cov.shape[0], cov.shape[2:]
    cov = symmetrize(cov)
    ladder = jax.lax.stop_gradient(jitter_ladder(cov, tuple(jitter)))  # [levels + 1, *B]
    if n <= MAX_UNROLLED:
        factor, level, used = _jittered_cholesky(cov, ladder)
    else:
        flat = jnp.moveaxis(cov.reshape(n, n, -1), -1, 0)
        flat_ladder = jnp.moveaxis(ladder.reshape(ladder.shape[0], -1), -1, 0)
        factor, level, used = jax.vmap(jittered_cholesky)(flat, flat_ladder)
        factor = jnp.moveaxis(factor, 0, -1).reshape(cov.shape)
        level, used = level.reshape(batch), used.reshape(batch)
    return CholeskyResult(factor, used, level < len(jitter))


def solve_lower(factor: jax.Array, b: jax.Array) -> jax.Array:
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


def solve_upper_t(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``L^-T b`` (back substitution with the transpose of ``L``), shapes as in
    :func:`solve_lower`."""
    n = factor.shape[0]
    x = [None] * n
    for i in reversed(range(n)):
        r = b[i]
        for k in range(i + 1, n):
            r = r - factor[k, i] * x[k]
        x[i] = r / factor[i, i]
    return jnp.stack(x)


def cho_solve(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``(L L^T)^-1 b`` for ``L [n, n, *B]``, ``b [n, *B]`` or ``[n, k, *B]``."""
    if factor.shape[0] > MAX_UNROLLED:
        n, batch = factor.shape[0], factor.shape[2:]
        lead = b.shape[1 : b.ndim - len(batch)]
        fl = jnp.moveaxis(factor.reshape(n, n, -1), -1, 0)
        bl = jnp.moveaxis(b.reshape((n, *lead, -1)), -1, 0)
        x = jax.vmap(lambda f, r: _lapack_cho_solve((f, True), r))(fl, bl)
        return jnp.moveaxis(x, 0, -1).reshape(b.shape)
    return solve_upper_t(factor, solve_lower(factor, b))


def psd_solve(a: jax.Array, b: jax.Array, jitter: tuple[float, ...] = DEFAULT_JITTER):
    """:func:`jmbrl.inference.psd_solve` for ``a [n, n, *B]``, ``b [n, *B]`` or
    ``[n, k, *B]`` (NaN where ``a`` is not positive definite; never raises)."""
    res = cholesky(a, jitter)
    x = cho_solve(res.factor, b)
    return jnp.where(res.ok, x, jnp.nan)


# ---------------------------------------------------------------------------------------------
# Gaussians
# ---------------------------------------------------------------------------------------------


def linear_conditional(
    joint_g: Gaussian, idx_given: Sequence[int], jitter: tuple[float, ...] = DEFAULT_JITTER
) -> LinearGaussian:
    """:func:`jmbrl.inference.linear_conditional` for ``mean [n, *B]``, ``cov [n, n, *B]``:
    ``gain [n - k, k, *B]``, ``offset [n - k, *B]``, ``cov [n - k, n - k, *B]``; NaN where
    ``Sigma_gg`` is not positive definite (never raises)."""
    gi, ai = split_indices(idx_given, joint_g.mean.shape[0])
    mu, cov = joint_g
    chol = cholesky(cov[np.ix_(gi, gi)], jitter)
    cov_ag = cov[np.ix_(ai, gi)]
    gain = transpose(cho_solve(chol.factor, transpose(cov_ag)))  # Sigma_ag Sigma_gg^-1
    gain = jnp.where(chol.ok, gain, jnp.nan)
    offset = mu[ai] - matvec(gain, mu[gi])
    cond_cov = symmetrize(cov[np.ix_(ai, ai)] - matmul(gain, transpose(cov_ag)))
    return LinearGaussian(gain, offset, cond_cov)


def map_batch(f: Callable, x: jax.Array):
    """Apply the unbatched ``f([n]) -> pytree`` to every ``x [n, *B]``; outputs ``[..., *B]``."""
    batch = x.shape[1:]
    out = jax.vmap(f, in_axes=1, out_axes=-1)(x.reshape(x.shape[0], -1))
    return jax.tree.map(lambda a: a.reshape(a.shape[:-1] + batch), out)


def map_points(f: Callable, points: jax.Array):
    """:func:`map_batch` over nodes ``points [p, n, *B]``: outputs ``[p, ..., *B]``.

    For large batches ``f`` runs inside a conditional whose two branches are both ``f`` (so
    the result is exactly ``f`` at the nodes, whatever the predicate): XLA:CPU fuses an
    elementwise producer into *every* consumer fusion (and removes
    ``lax.optimization_barrier`` before fusion), so the cost at the nodes, read by the
    nudge's five reductions, was evaluated five times; a conditional's outputs are
    materialised once. With XLA's CPU ``cos`` that was most of the N = 1000 pendulum
    filter's time (a micro-benchmark of the nudge; BENCHMARKS.md).
    """

    def at_nodes(x):
        return jax.vmap(lambda xi: map_batch(f, xi))(x)

    if points.size < MIN_ELEMENTS_COMPUTED_ONCE:
        return at_nodes(points)
    unknown = jnp.isnan(points.reshape(-1)[0])  # a predicate XLA cannot fold
    return jax.lax.cond(unknown, at_nodes, at_nodes, points)


def sigma_points(
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
    chol: CholeskyResult | None = None,
) -> SigmaPoints:
    """:func:`jmbrl.inference.sigma_points` for ``mean [n, *B]``, ``cov [n, n, *B]``.

    ``chol``: the covariance's :func:`cholesky`, when the caller already has it (so several
    rules on one Gaussian factorise once).

    Returns:
        :class:`~jmbrl.inference.SigmaPoints` with ``points [p, n, *B]``, ``ok [*B]`` and the
        weights ``[p]`` (NumPy constants for the deterministic rules).
    """
    n = gaussian.mean.shape[0]
    dtype = jnp.result_type(gaussian.mean, gaussian.cov)
    nodes = unit_nodes(rule, n, key=key, dtype=dtype)
    if chol is None:
        chol = cholesky(jnp.asarray(gaussian.cov, dtype), jitter)
    as_dtype = np.asarray if isinstance(nodes.xi, np.ndarray) else jnp.asarray
    xi = as_dtype(nodes.xi, dtype)
    # points[p, i] = mean[i] + sum_k xi[p, k] L[i, k], the sum over k unrolled: one
    # elementwise fusion (a reduce over k could not fuse with the add of the mean, so the
    # [p, n, *B] nodes were written twice, a measurable share of I2C at N = 1000)
    unit = (1,) * (gaussian.mean.ndim - 1)
    points = jnp.asarray(gaussian.mean, dtype)[None]
    for k in range(n):
        points = points + xi[:, k].reshape(-1, 1, *unit) * chol.factor[None, :, k]
    wm, wc = as_dtype(nodes.mean_weights, dtype), as_dtype(nodes.cov_weights, dtype)
    return SigmaPoints(points, wm, wc, chol.ok)


def _weighted_sum(w, a: jax.Array) -> jax.Array:
    """``sum_p w[p] a[p]`` for ``a [p, ...]``."""
    return jnp.sum(w.reshape(w.shape + (1,) * (a.ndim - 1)) * a, axis=0)


def _weighted_outer(w, a: jax.Array, b: jax.Array) -> jax.Array:
    """``sum_p w[p] a[p, i] b[p, j]`` for ``a [p, i, *B]``, ``b [p, j, *B]`` -> ``[i, j, *B]``."""
    return _weighted_sum(w, a[:, :, None] * b[:, None, :])


def weighted_cov(w, d: jax.Array) -> jax.Array:
    """The symmetric ``sum_p w[p] d[p] d[p]^T`` for ``d [p, i, *B]`` (``w [p]`` or
    ``[p, *B]``) -> ``[i, i, *B]``.

    Only the ``i (i + 1) / 2`` entries on and above the diagonal are summed, then mirrored:
    half the work of the full product (nudge covariance, 27 x 1000 nodes: 45 -> 25 us in
    isolation), and exactly symmetric."""
    k = d.shape[1]
    wd = (w.reshape(-1, *(1,) * (d.ndim - 1)) if w.ndim == 1 else w[:, None]) * d
    upper = {(i, j): jnp.sum(wd[:, i] * d[:, j], axis=0) for i in range(k) for j in range(i, k)}
    return jnp.stack([jnp.stack([upper[min(i, j), max(i, j)] for j in range(k)]) for i in range(k)])


def propagate(
    f: Function,
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
    points: SigmaPoints | None = None,
    check_finite: bool = True,
) -> Propagated:
    """:func:`jmbrl.inference.propagate` for ``mean [n, *B]``, ``cov [n, n, *B]``.

    ``f`` is unbatched (``[n] -> [m]`` or ``-> Gaussian``), as for the unbatched function.
    ``points``: the rule's :func:`sigma_points` on ``gaussian``, when the caller has them.
    ``ok [*B]`` is False where the input covariance is not positive definite or an output
    moment is not finite, as in the unbatched function (never raises).
    ``check_finite=False`` leaves the second test out of ``ok`` for a node rule, for callers
    that catch non-finite moments downstream: the reductions over the moments cost I2C about
    10 % at N = 1000 (XLA:CPU fuses the moments' sums into them a second time).

    Returns:
        :class:`~jmbrl.inference.Propagated` ``(output (mean [m, *B], cov [m, m, *B]),
        cross_cov [n, m, *B], ok [*B])``.
    """
    ndim_batch = gaussian.mean.ndim - 1
    if isinstance(rule, Linearization):
        # the input covariance is checked as the node rules check it (by factorising it)
        input_ok = cholesky(jnp.asarray(gaussian.cov), jitter).ok
        jac, out = map_batch(jax.jacfwd(value_and_output(f), has_aux=True), gaussian.mean)
        y_mean = out.mean if isinstance(out, Gaussian) else out
        cross = matmul(gaussian.cov, transpose(jac))
        cov = matmul(jac, cross)
        if isinstance(out, Gaussian):
            cov = cov + out.cov
        return checked_propagation(Gaussian(y_mean, symmetrize(cov)), cross, input_ok, ndim_batch)
    sp = sigma_points(gaussian, rule, key=key, jitter=jitter) if points is None else points
    out = map_points(f, sp.points)
    y, y_covs = (out.mean, out.cov) if isinstance(out, Gaussian) else (out, None)
    if y.ndim != sp.points.ndim:
        raise ValueError("batch_last.propagate: f must return a vector [m] per input")
    y_mean = _weighted_sum(sp.mean_weights, y)
    dy = y - y_mean[None]
    cov = weighted_cov(sp.cov_weights, dy)
    if y_covs is not None:
        cov = cov + _weighted_sum(sp.mean_weights, y_covs)
    dx = sp.points - gaussian.mean[None]
    cross = _weighted_outer(sp.cov_weights, dx, dy)
    output = Gaussian(y_mean, symmetrize(cov))
    if not check_finite:
        return Propagated(output, cross, sp.ok)
    return checked_propagation(output, cross, sp.ok, ndim_batch)


def nudge(
    cost: Cost,
    prior: Gaussian,
    alpha: jax.Array,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> NudgeResult:
    """:func:`jmbrl.inference.nudge` for ``prior`` ``mean [n, *B]``, ``cov [n, n, *B]`` and
    ``alpha [*B]`` (or ``[]``); results ``[..., *B]``. ``cost`` is unbatched (``[n] -> []``).
    Never raises for a covariance that is not positive definite (flagged in ``ok``), nor
    for a bad ``alpha`` (the unbatched function raises for a concrete negative or NaN one):
    in I2C one state's NaN temperature must flag that state, not stop the batch."""
    n = prior.mean.shape[0]
    check_nudge_rule(rule, n)
    sp = sigma_points(prior, rule, key=key, jitter=jitter)
    costs = map_points(cost, sp.points)  # [p, *B]
    if costs.shape != sp.points.shape[:1] + sp.points.shape[2:]:
        raise ValueError("batch_last.nudge: cost must return a scalar per input")
    log_w = log_weights(sp.mean_weights).reshape(-1, *(1,) * (costs.ndim - 1))
    logits = log_w - jnp.asarray(alpha, costs.dtype)[None] * costs
    log_z = jax.nn.logsumexp(logits, axis=0)
    log_pi = logits - log_z[None]
    pi = jnp.exp(log_pi)
    mean = jnp.sum(pi[:, None] * sp.points, axis=0)
    d = sp.points - mean[None]
    cov = weighted_cov(pi, d)  # exactly symmetric
    ess = jnp.exp(-jax.nn.logsumexp(2.0 * log_pi, axis=0))
    ok = jnp.logical_and(sp.ok, jnp.isfinite(log_z))
    return NudgeResult(Gaussian(mean, cov), ess, log_z, ok)
