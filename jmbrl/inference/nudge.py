"""The cost-likelihood update ("nudge") of I2C and expected costs under a Gaussian.

I2C turns a cost ``c(z)`` into a likelihood of optimality ``exp(-alpha c(z))`` (thesis §2.4.1,
eq. 2.13) and moves the state-action prior ``N(z; m, S)`` towards low cost by Bayes' rule::

    p(z | optimal) = N(z; m, S) exp(-alpha c(z)) / Z,    Z = E_{N(m, S)}[exp(-alpha c(z))]

:func:`nudge` moment-matches this posterior by self-normalised importance weights on the
nodes ``z_i`` (prior weights ``w_i``) of a rule, in log space::

    l_i = log w_i - alpha c(z_i),    log Z ~= logsumexp_i l_i,    pi_i = exp(l_i - log Z)
    m'  = sum_i pi_i z_i,            S' = sum_i pi_i (z_i - m')(z_i - m')^T
    ESS = 1 / sum_i pi_i^2

(the thesis's method, ``docs/original-implementation.md`` §3, step 2). The ESS
shows a collapsed update: it is the number of nodes for equal weights and ``alpha = 0``
(``1 / sum_i w_i^2`` for unequal prior weights such as Gauss-Hermite's) and falls to 1 when one
node takes all the weight; ``S'`` then loses rank.

For a quadratic cost ``c(z) = 1/2 (z - z*)^T Q (z - z*)`` the posterior is Gaussian and
:func:`nudge_quadratic` gives it exactly (the precision adds ``alpha Q``)::

    S'^-1 = S^-1 + alpha Q,    m' = S' (S^-1 m + alpha Q z*)

computed without inverting ``S`` or ``Q`` as ``S' = (I + alpha S Q)^-1 S`` and
``m' = m + (I + alpha S Q)^-1 alpha S Q (z* - m)``, with
``log Z = -1/2 log det(I + alpha S Q) - 1/2 alpha (z* - m)^T Q (I + alpha S Q)^-1 (z* - m)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.inference.gaussian import Gaussian, check_gaussian
from jmbrl.inference.linalg import DEFAULT_JITTER, is_concrete, symmetrize
from jmbrl.inference.propagate import Expectation, expectation, sigma_points
from jmbrl.inference.rules import Linearization, MonteCarlo, Rule, unit_nodes

__all__ = ["NudgeResult", "expected_cost", "nudge", "nudge_quadratic"]

Cost = Callable[[jax.Array], jax.Array]


class NudgeResult(NamedTuple):
    """The posterior of ``N(z; m, S) exp(-alpha c(z))`` and its diagnostics.

    Attributes:
        posterior: ``Gaussian(mean [n], cov [n, n])``.
        ess: ``[]`` effective sample size ``1 / sum_i pi_i^2`` of the normalised weights
            (``inf`` for the exact :func:`nudge_quadratic`, which uses no nodes).
        log_normalizer: ``[]`` ``log Z = log E_prior[exp(-alpha c(z))]`` (estimated by the rule
            in :func:`nudge`, exact in :func:`nudge_quadratic`).
        ok: ``[]`` bool, False when the prior covariance was not positive definite (under
            tracing) or every weight underflowed.
    """

    posterior: Gaussian
    ess: jax.Array
    log_normalizer: jax.Array
    ok: jax.Array


def check_alpha(alpha, who: str) -> None:
    """Eagerly (a concrete ``alpha``), ``ValueError`` unless every entry is finite and
    ``>= 0``: a negative inverse temperature rewards cost and NaN poisons every moment.
    Traced values cannot be checked here; I2C's temperature strategies keep them in range."""
    if is_concrete(alpha):
        a = np.asarray(alpha, dtype=np.float64)
        if not np.all(np.isfinite(a) & (a >= 0)):
            raise ValueError(f"{who}: alpha must be finite and >= 0, got {a.tolist()}")


def check_nudge_rule(rule: Rule, n: int) -> None:
    """``ValueError`` for Linearization or a rule with a negative weight in dimension ``n``."""
    if isinstance(rule, Linearization):
        raise ValueError("nudge needs a node rule (Unscented, GaussHermite or MonteCarlo)")
    if not isinstance(rule, MonteCarlo):
        w = unit_nodes(rule, n).mean_weights
        if np.any(w < 0):
            raise ValueError(
                f"{rule} has negative weights in dimension {n} (min {w.min():.3g}); importance "
                "weights need w_i >= 0: use cubature(), GaussHermite or kappa >= 0"
            )


def log_weights(w):
    """``log w`` (``-inf`` where ``w = 0``) of the nodes' mean weights ``[p]``: computed once in
    NumPy for the deterministic rules' constant weights, else traced. Shared with
    :func:`jmbrl.inference.batch_last.nudge`."""
    if isinstance(w, np.ndarray):
        with np.errstate(divide="ignore"):
            return np.log(w).astype(w.dtype)
    return jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)


def nudge(
    cost: Cost,
    prior: Gaussian,
    alpha: jax.Array,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> NudgeResult:
    """Moment-match ``N(z; m, S) exp(-alpha c(z))`` by importance weights on ``rule``'s nodes.

    Args:
        cost: unbatched cost ``[n] -> []``.
        prior: ``Gaussian(mean [n], cov [n, n])``, the prior ``N(m, S)``.
        alpha: ``[]`` inverse temperature (``>= 0``; may be traced or batched).
        rule: a node rule with non-negative mean weights (Gauss-Hermite, cubature, Monte
            Carlo, unscented with ``lambda >= 0``); static.
        key: PRNG key for Monte Carlo (ignored otherwise).
        jitter: relative jitter ladder for the prior's Cholesky factor.

    Returns:
        :class:`NudgeResult` ``(posterior, ess, log_normalizer, ok)``.

    Raises:
        ValueError: for Linearization, a rule with a negative weight, a cost that is not
            scalar, or (eagerly) a prior covariance that is not positive definite or an
            ``alpha`` that is negative or not finite.
    """
    n = check_gaussian(prior, "nudge")
    check_nudge_rule(rule, n)
    check_alpha(alpha, "nudge")
    sp = sigma_points(prior, rule, key=key, jitter=jitter)
    costs = jax.vmap(cost)(sp.points)
    if costs.shape != sp.mean_weights.shape:
        raise ValueError(f"cost must return a scalar per input, got shape {costs.shape[1:]}")
    logits = log_weights(sp.mean_weights) - jnp.asarray(alpha, costs.dtype) * costs
    log_z = jax.nn.logsumexp(logits)
    log_pi = logits - log_z
    pi = jnp.exp(log_pi)
    mean = pi @ sp.points
    d = sp.points - mean
    cov = symmetrize((pi[:, None] * d).T @ d)
    ess = jnp.exp(-jax.nn.logsumexp(2.0 * log_pi))
    ok = jnp.logical_and(sp.ok, jnp.isfinite(log_z))
    return NudgeResult(Gaussian(mean, cov), ess, log_z, ok)


def nudge_quadratic(
    prior: Gaussian, alpha: jax.Array, Q: jax.Array, target: jax.Array
) -> NudgeResult:
    """The exact posterior of ``N(z; m, S) exp(-alpha/2 (z - z*)^T Q (z - z*))``.

    Args:
        prior: ``Gaussian(mean [n], cov [n, n])``, the prior ``N(m, S)``.
        alpha: ``[]`` inverse temperature (``>= 0``).
        Q: ``[n, n]`` symmetric positive semi-definite cost weight (may be singular).
        target: ``[n]`` the cost's minimiser ``z*``.

    Returns:
        :class:`NudgeResult` with the exact posterior, ``ess = inf`` and the exact
        ``log_normalizer``; ``ok`` is False if the result is not finite.
    """
    n = check_gaussian(prior, "nudge_quadratic")
    check_alpha(alpha, "nudge_quadratic")
    m, S = prior
    Q = symmetrize(jnp.asarray(Q, m.dtype))
    target = jnp.asarray(target, m.dtype)
    if Q.shape != (n, n) or target.shape != (n,):
        raise ValueError(f"Q must be {(n, n)} and target {(n,)}, got {Q.shape}, {target.shape}")
    alpha = jnp.asarray(alpha, m.dtype)
    aSQ = alpha * (S @ Q)
    A = np.eye(n, dtype=m.dtype) + aSQ  # invertible: S Q has non-negative eigenvalues
    u = jnp.linalg.solve(A, target - m)
    mean = m + aSQ @ u
    cov = symmetrize(jnp.linalg.solve(A, S))
    _, logdet = jnp.linalg.slogdet(A)
    log_z = -0.5 * logdet - 0.5 * alpha * (target - m) @ (Q @ u)
    ok = jnp.all(jnp.isfinite(mean)) & jnp.all(jnp.isfinite(cov)) & jnp.isfinite(log_z)
    return NudgeResult(Gaussian(mean, cov), jnp.asarray(jnp.inf, m.dtype), log_z, ok)


def expected_cost(
    cost: Cost,
    gaussian: Gaussian,
    rule: Rule,
    *,
    key: jax.Array | None = None,
    jitter: tuple[float, ...] = DEFAULT_JITTER,
) -> Expectation:
    """``E[c(z)]`` for ``z ~ gaussian`` by ``rule`` (``c(mean)`` for Linearization).

    Args:
        cost: unbatched cost ``[n] -> []``.
        gaussian: ``Gaussian(mean [n], cov [n, n])``.
        rule: any rule (static).
        key: PRNG key for Monte Carlo.
        jitter: relative jitter ladder.

    Returns:
        :class:`~jmbrl.inference.propagate.Expectation` ``(value [], ok [])``.
    """
    out = expectation(cost, gaussian, rule, key=key, jitter=jitter)
    if out.value.shape != ():
        raise ValueError(f"cost must return a scalar, got shape {out.value.shape}")
    return out
