"""Moment propagation of a Gaussian through a function: ``y = f(x)``, ``x ~ N(mu, Sigma)``.

The output is moment-matched to a Gaussian and returned with the input-output
cross-covariance ``C = Cov[x, y]``, so that ``(x, y)`` is jointly Gaussian (the filtering step
of I2C, thesis §2.4.2 and §5.1.2). With nodes ``x_i = mu + L xi_i`` of a rule
(:mod:`jmbrl.inference.rules`)::

    mu_y    = sum_i w_i y_i
    Sigma_y = sum_i w^c_i (y_i - mu_y)(y_i - mu_y)^T  [+ sum_i w_i Sigma_f(x_i)]
    C       = sum_i w^c_i (x_i - mu)(y_i - mu_y)^T

and for :class:`~jmbrl.inference.rules.Linearization`, with ``J = df/dx(mu)``:
``mu_y = f(mu)``, ``Sigma_y = J Sigma J^T [+ Sigma_f(mu)]``, ``C = Sigma J^T``.

A *stochastic model* ``f`` returns a :class:`~jmbrl.inference.gaussian.Gaussian` per input
(predictive mean ``[m]`` and covariance ``[m, m]``); its expected predictive covariance
``E[Sigma_f(x)]`` (the bracketed terms) is added, i.e. the law of total covariance.

Everything is unbatched: ``f`` maps one ``[n]`` input to one ``[m]`` output (or Gaussian) and is
``vmap``-ed over the nodes here; ``vmap`` :func:`propagate` over a batch of Gaussians at the
call site. No ``jax.jit`` inside: it runs with jit disabled, and the caller jits.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.inference.gaussian import Gaussian, check_gaussian
from jmbrl.inference.linalg import (
    DEFAULT_JITTER,
    CholeskyResult,
    cholesky,
    cholesky_bl,
    matmul_bl,
    symmetrize,
    symmetrize_bl,
    transpose_bl,
)
from jmbrl.inference.rules import Linearization, Rule, unit_nodes

__all__ = ["Expectation", "Propagated", "SigmaPoints", "expectation", "propagate", "sigma_points"]

Function = Callable[[jax.Array], "jax.Array | Gaussian"]


class SigmaPoints(NamedTuple):
    """The nodes of a rule placed on a Gaussian.

    Attributes:
        points: ``[p, n]`` nodes ``x_i = mu + L xi_i``.
        mean_weights: ``[p]`` weights ``w_i`` for expectations.
        cov_weights: ``[p]`` weights ``w^c_i`` for (cross-)covariances.
        ok: ``[]`` bool, False when the covariance was not positive definite (under
            tracing; the points then use the flagged fallback factor, see
            :func:`jmbrl.inference.linalg.cholesky`).
    """

    points: jax.Array
    mean_weights: jax.Array
    cov_weights: jax.Array
    ok: jax.Array


class Propagated(NamedTuple):
    """The result of :func:`propagate`.

    Attributes:
        output: ``Gaussian(mean [m], cov [m, m])`` moment-matched to ``f(x)``.
        cross_cov: ``[n, m]`` ``Cov[x, f(x)]``.
        ok: ``[]`` bool, False when the input covariance was not positive definite (only
            possible under tracing; eagerly a ``ValueError`` is raised), or when the output
            moments are not finite (``f`` returned NaN or inf at some node).
    """

    output: Gaussian
    cross_cov: jax.Array
    ok: jax.Array


def sigma_points(
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> SigmaPoints:
    """Place the nodes of ``rule`` on ``gaussian``.

    Args:
        gaussian: ``Gaussian(mean [n], cov [n, n])``.
        rule: a node rule (not :class:`~jmbrl.inference.rules.Linearization`).
        key: PRNG key for :class:`~jmbrl.inference.rules.MonteCarlo` (ignored otherwise).
        jitter: relative jitter ladder for the Cholesky factor.

    Returns:
        :class:`SigmaPoints` ``(points [p, n], mean_weights [p], cov_weights [p], ok [])``.
    """
    n = check_gaussian(gaussian, "sigma_points")
    dtype = jnp.result_type(gaussian.mean, gaussian.cov)
    nodes = unit_nodes(rule, n, key=key, dtype=dtype)
    chol = cholesky(jnp.asarray(gaussian.cov, dtype), jitter)
    xi = jnp.asarray(nodes.xi, dtype)
    points = jnp.asarray(gaussian.mean, dtype) + xi @ chol.factor.T
    wm = jnp.asarray(nodes.mean_weights, dtype)
    wc = jnp.asarray(nodes.cov_weights, dtype)
    return SigmaPoints(points, wm, wc, chol.ok)


def _split_output(y, who: str) -> tuple[jax.Array, jax.Array | None]:
    """``(means [p, m], covs [p, m, m] or None)`` of ``f`` evaluated on ``p`` nodes."""
    if isinstance(y, Gaussian):
        mean, cov = jnp.asarray(y.mean), jnp.asarray(y.cov)
        if mean.ndim != 2 or cov.shape != (*mean.shape, mean.shape[-1]):
            raise ValueError(
                f"{who}: a stochastic f must return Gaussian(mean [m], cov [m, m]) per input, "
                f"got mean {mean.shape[1:]} and cov {cov.shape[1:]}"
            )
        return mean, cov
    y = jnp.asarray(y)
    if y.ndim != 2:
        raise ValueError(f"{who}: f must return a vector [m] per input, got shape {y.shape[1:]}")
    return y, None


def _linearize(f: Function, gaussian: Gaussian, jitter: tuple[float, ...]) -> Propagated:
    # The input covariance is checked as the node rules check it (they factorise it to place
    # their nodes): eagerly a ValueError, under tracing ok = False.
    input_ok = cholesky(jnp.asarray(gaussian.cov), jitter).ok

    def with_aux(x):
        out = f(x)
        return (out.mean if isinstance(out, Gaussian) else out), out

    jac, out = jax.jacfwd(with_aux, has_aux=True)(gaussian.mean)
    y_mean, y_cov = _split_output(jax.tree.map(lambda a: a[None], out), "propagate")
    cross = gaussian.cov @ jac.T
    cov = jac @ cross
    if y_cov is not None:
        cov = cov + y_cov[0]
    return _checked(Gaussian(y_mean[0], symmetrize(cov)), cross, input_ok)


def propagate(
    f: Function,
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> Propagated:
    """Propagate ``x ~ gaussian`` through ``f``: the moments of ``f(x)`` and ``Cov[x, f(x)]``.

    Args:
        f: unbatched function ``[n] -> [m]``, or ``[n] -> Gaussian(mean [m], cov [m, m])`` for
            a stochastic model (its expected covariance is added).
        gaussian: the input ``Gaussian(mean [n], cov [n, n])``.
        rule: :class:`~jmbrl.inference.rules.Linearization`,
            :class:`~jmbrl.inference.rules.Unscented` (e.g.
            :func:`~jmbrl.inference.rules.cubature`),
            :class:`~jmbrl.inference.rules.GaussHermite` or
            :class:`~jmbrl.inference.rules.MonteCarlo`; static.
        key: PRNG key, required for Monte Carlo, ignored by the other rules.
        jitter: relative jitter ladder for factorising the input covariance.

    Returns:
        :class:`Propagated` ``(output Gaussian [m], cross_cov [n, m], ok [])``.

    Raises:
        ValueError: for a batched Gaussian, an ``f`` whose output is not ``[m]``, or
            (eagerly) a covariance that is not positive definite.
    """
    check_gaussian(gaussian, "propagate")
    if isinstance(rule, Linearization):
        return _linearize(f, gaussian, jitter)
    sp = sigma_points(gaussian, rule, key=key, jitter=jitter)
    y, y_covs = _split_output(jax.vmap(f)(sp.points), "propagate")
    y_mean = sp.mean_weights @ y
    dy = y - y_mean
    cov = (sp.cov_weights[:, None] * dy).T @ dy
    if y_covs is not None:
        cov = cov + jnp.einsum("p,pij->ij", sp.mean_weights, y_covs)
    dx = sp.points - gaussian.mean
    cross = (sp.cov_weights[:, None] * dx).T @ dy
    return _checked(Gaussian(y_mean, symmetrize(cov)), cross, sp.ok)


def _checked(output: Gaussian, cross: jax.Array, ok: jax.Array) -> Propagated:
    """The result, with ``ok`` also False when a moment is not finite (no silent NaN)."""
    finite = jnp.all(jnp.isfinite(output.mean)) & jnp.all(jnp.isfinite(output.cov))
    return Propagated(output, cross, ok & finite & jnp.all(jnp.isfinite(cross)))


class Expectation(NamedTuple):
    """The result of :func:`expectation`.

    Attributes:
        value: ``E[g(x)]``, shaped like one output of ``g``.
        ok: ``[]`` bool, as in :class:`Propagated` (False also for a non-finite value).
    """

    value: jax.Array
    ok: jax.Array


def expectation(
    g: Callable[[jax.Array], jax.Array],
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> Expectation:
    """``E[g(x)]`` for ``x ~ gaussian`` by ``rule`` (``g(mean)`` for Linearization).

    Args:
        g: unbatched function of one ``[n]`` input, any output shape.
        gaussian: ``Gaussian(mean [n], cov [n, n])``.
        rule: any rule (static).
        key: PRNG key for Monte Carlo.
        jitter: relative jitter ladder.

    Returns:
        :class:`Expectation` ``(value, ok)``.
    """
    check_gaussian(gaussian, "expectation")
    if isinstance(rule, Linearization):
        value = jnp.asarray(g(gaussian.mean))
        ok = cholesky(jnp.asarray(gaussian.cov), jitter).ok
    else:
        sp = sigma_points(gaussian, rule, key=key, jitter=jitter)
        vals = jnp.asarray(jax.vmap(g)(sp.points))
        value, ok = jnp.tensordot(sp.mean_weights, vals, axes=1), sp.ok
    return Expectation(value, ok & jnp.all(jnp.isfinite(value)))


# ---------------------------------------------------------------------------------------------
# Batch-last versions (``*_bl``, see the note in :mod:`jmbrl.inference.linalg`): a batch of
# Gaussians ``mean [n, *B]``, ``cov [n, n, *B]``; nodes ``[p, n, *B]``. Same formulas as above,
# written as broadcast products summed over the small leading axes so that XLA emits
# vectorised loops over ``*B``. Not exported; used by the batched I2C passes.
# ---------------------------------------------------------------------------------------------


def map_bl(f: Callable, x: jax.Array):
    """Apply the unbatched ``f([n]) -> pytree`` to every ``x [n, *B]``; outputs ``[..., *B]``."""
    batch = x.shape[1:]
    out = jax.vmap(f, in_axes=1, out_axes=-1)(x.reshape(x.shape[0], -1))
    return jax.tree.map(lambda a: a.reshape(a.shape[:-1] + batch), out)


#: Below this many node values per call, :func:`map_points_bl` skips its conditional: its two
#: compiled copies of ``f`` cost more compile time than the duplicated evaluations cost at run
#: time on small batches (measured on the I2C pendulum at N = 10; BENCHMARKS.md).
MIN_ELEMENTS_COMPUTED_ONCE = 4096


def map_points_bl(f: Callable, points: jax.Array):
    """:func:`map_bl` over nodes ``points [p, n, *B]``: outputs ``[p, ..., *B]``.

    For large batches ``f`` runs inside a conditional whose two branches are both ``f`` (so
    the result is exactly ``f`` at the nodes, whatever the predicate): XLA:CPU fuses an
    elementwise producer into *every* consumer fusion (and removes
    ``lax.optimization_barrier`` before fusion), so the cost at the nodes, read by the
    nudge's five reductions, was evaluated five times; a conditional's outputs are
    materialised once. With XLA's CPU ``cos`` that was most of the N = 1000 pendulum
    filter's time (a micro-benchmark of the nudge; BENCHMARKS.md).
    """

    def at_nodes(x):
        return jax.vmap(lambda xi: map_bl(f, xi))(x)

    if points.size < MIN_ELEMENTS_COMPUTED_ONCE:
        return at_nodes(points)
    unknown = jnp.isnan(points.reshape(-1)[0])  # a predicate XLA cannot fold
    return jax.lax.cond(unknown, at_nodes, at_nodes, points)


def sigma_points_bl(
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
    chol: CholeskyResult | None = None,
) -> SigmaPoints:
    """:func:`sigma_points` for ``mean [n, *B]``, ``cov [n, n, *B]``.

    ``chol``: the covariance's :func:`~jmbrl.inference.linalg.cholesky_bl`, when the caller
    already has it (so several rules on one Gaussian factorise once).

    Returns:
        :class:`SigmaPoints` with ``points [p, n, *B]``, ``ok [*B]`` and the weights ``[p]``
        (NumPy constants for the deterministic rules).
    """
    n = gaussian.mean.shape[0]
    dtype = jnp.result_type(gaussian.mean, gaussian.cov)
    nodes = unit_nodes(rule, n, key=key, dtype=dtype)
    if chol is None:
        chol = cholesky_bl(jnp.asarray(gaussian.cov, dtype), jitter)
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


def weighted_cov_bl(w, d: jax.Array) -> jax.Array:
    """The symmetric ``sum_p w[p] d[p] d[p]^T`` for ``d [p, i, *B]`` (``w [p]`` or
    ``[p, *B]``) -> ``[i, i, *B]``.

    Only the ``i (i + 1) / 2`` entries on and above the diagonal are summed, then mirrored:
    half the work of the full product (nudge covariance, 27 x 1000 nodes: 45 -> 25 us in
    isolation), and exactly symmetric."""
    k = d.shape[1]
    wd = (w.reshape(-1, *(1,) * (d.ndim - 1)) if w.ndim == 1 else w[:, None]) * d
    upper = {(i, j): jnp.sum(wd[:, i] * d[:, j], axis=0) for i in range(k) for j in range(i, k)}
    return jnp.stack([jnp.stack([upper[min(i, j), max(i, j)] for j in range(k)]) for i in range(k)])


def propagate_bl(
    f: Function,
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
    points: SigmaPoints | None = None,
) -> Propagated:
    """:func:`propagate` for a batch ``mean [n, *B]``, ``cov [n, n, *B]`` (never raises).

    ``points``: the rule's :func:`sigma_points_bl` on ``gaussian``, when the caller has them.

    Returns:
        :class:`Propagated` ``(output (mean [m, *B], cov [m, m, *B]), cross_cov [n, m, *B],
        ok [*B])``.
    """
    if isinstance(rule, Linearization):

        def with_aux(x):
            out = f(x)
            return (out.mean if isinstance(out, Gaussian) else out), out

        jac, out = map_bl(jax.jacfwd(with_aux, has_aux=True), gaussian.mean)
        y_mean = out.mean if isinstance(out, Gaussian) else out
        cross = matmul_bl(gaussian.cov, transpose_bl(jac))
        cov = matmul_bl(jac, cross)
        if isinstance(out, Gaussian):
            cov = cov + out.cov
        ok = jnp.ones(y_mean.shape[1:], bool)
        return Propagated(Gaussian(y_mean, symmetrize_bl(cov)), cross, ok)
    sp = sigma_points_bl(gaussian, rule, key=key, jitter=jitter) if points is None else points
    out = map_points_bl(f, sp.points)
    y, y_covs = (out.mean, out.cov) if isinstance(out, Gaussian) else (out, None)
    if y.ndim != sp.points.ndim:
        raise ValueError("propagate: f must return a vector [m] per input")
    y_mean = _weighted_sum(sp.mean_weights, y)
    dy = y - y_mean[None]
    cov = weighted_cov_bl(sp.cov_weights, dy)
    if y_covs is not None:
        cov = cov + _weighted_sum(sp.mean_weights, y_covs)
    dx = sp.points - gaussian.mean[None]
    cross = _weighted_outer(sp.cov_weights, dx, dy)
    return Propagated(Gaussian(y_mean, symmetrize_bl(cov)), cross, sp.ok)
