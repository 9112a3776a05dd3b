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

from jmbrl.inference.gaussian import Gaussian, check_gaussian
from jmbrl.inference.linalg import DEFAULT_JITTER, cholesky, symmetrize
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


def value_and_output(f: Function) -> Callable:
    """``x -> (mean of f(x), f(x))``: the function Linearization differentiates (its
    auxiliary output keeps a stochastic ``f``'s covariance); shared with the batch-last twin."""

    def with_aux(x):
        out = f(x)
        return (out.mean if isinstance(out, Gaussian) else out), out

    return with_aux


def _linearize(f: Function, gaussian: Gaussian, jitter: tuple[float, ...]) -> Propagated:
    # The input covariance is checked as the node rules check it (they factorise it to place
    # their nodes): eagerly a ValueError, under tracing ok = False.
    input_ok = cholesky(jnp.asarray(gaussian.cov), jitter).ok
    jac, out = jax.jacfwd(value_and_output(f), has_aux=True)(gaussian.mean)
    y_mean, y_cov = _split_output(jax.tree.map(lambda a: a[None], out), "propagate")
    cross = gaussian.cov @ jac.T
    cov = jac @ cross
    if y_cov is not None:
        cov = cov + y_cov[0]
    return checked_propagation(Gaussian(y_mean[0], symmetrize(cov)), cross, input_ok)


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
    return checked_propagation(Gaussian(y_mean, symmetrize(cov)), cross, sp.ok)


def checked_propagation(
    output: Gaussian, cross: jax.Array, ok: jax.Array, ndim_batch: int = 0
) -> Propagated:
    """The result, with ``ok`` also False when a moment is not finite (no silent NaN).

    ``ndim_batch``: trailing batch axes kept in the flag (the batch-last layout of
    :mod:`jmbrl.inference.batch_last`; 0 for one Gaussian)."""

    def finite(a: jax.Array) -> jax.Array:
        return jnp.all(jnp.isfinite(a), axis=tuple(range(a.ndim - ndim_batch)))

    return Propagated(output, cross, ok & finite(output.mean) & finite(output.cov) & finite(cross))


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
