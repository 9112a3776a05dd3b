"""Linear-Gaussian filtering and RTS smoothing in parallel over time (associative scans).

The temporal parallelisation of Särkkä and García-Fernández ("Temporal parallelization of
Bayesian smoothers", IEEE TAC 66(1), 2021, §IV): the Kalman filter and the Rauch-Tung-Striebel
smoother written as prefix sums of an associative operator, run by
``jax.lax.associative_scan`` in ``O(log T)`` depth (``O(T)`` work, about twice the sequential
scan's). dynamax keeps the same pair, ``parallel_inference.py`` beside ``inference.py``.

**Model** (:class:`LinearGaussianChain`, time-major, one trajectory; ``vmap`` for a batch)::

    x_0 ~ N(m_0, P_0),     x_{t+1} | x_t ~ N(F_t x_t + c_t, Q_t)      (t = 0 .. T-2)
    p(x_{0:T-1} | data)  propto  prior x  prod_t exp(rho_t - 1/2 x_t^T Lambda_t x_t + eta_t^T x_t)

Each step's likelihood is a Gaussian *site* in information form (:class:`Site`): a
measurement ``y = H x + r``, ``r ~ N(0, R)``, is the site ``Lambda = H^T R^-1 H``,
``eta = H^T R^-1 y``, ``rho = -1/2 y^T R^-1 y - 1/2 log det(2 pi R)``
(:func:`observation_site`); I2C's cost nudge is one too (:mod:`jmbrl.control.i2c_parallel`).
The information form allows a singular ``Lambda`` (a cost on part of the state) and never
inverts ``Q`` or ``Lambda``: every solve is with ``I + Q Lambda`` or ``I + C J``.

**Filtering elements** (the paper's Lemma 7 in information form, with ``M = I + Q Lambda``)::

    A = M^-1 F,   b = M^-1 (c + Q eta),   C = M^-1 Q,
    J = F^T Lambda M^-1 F,   e = F^T M^-T (eta - Lambda c)

so that ``p(x_t | x_{t-1}, y_t) = N(A x_{t-1} + b, C)`` and ``p(y_t | x_{t-1})`` is
proportional to ``exp(-1/2 x^T J x + e^T x)``. The first element is the same formula with
``F = 0``, ``c = m_0``, ``Q = P_0`` (then ``A = 0``, ``J = 0``, ``e = 0``). The operator
(``i`` before ``j``; ``N = I + C_i J_j``)::

    A = A_j N^-1 A_i,               b = A_j N^-1 (b_i + C_i e_j) + b_j,
    C = A_j N^-1 C_i A_j^T + C_j,   e = A_i^T N^-T (e_j - J_j b_i) + e_i,
    J = A_i^T N^-T J_j A_i + J_i

and the prefix ``b, C`` are the filtered means and covariances.

**Smoothing elements** ``p(x_t | x_{t+1}, y_{0:t}) = N(E_t x_{t+1} + g_t, L_t)``::

    E_t = P_t F_t^T (F_t P_t F_t^T + Q_t)^-1,   g_t = m_t - E_t (F_t m_t + c_t),
    L_t = P_t - E_t F_t P_t;                     E_{T-1} = 0, g_{T-1} = m_{T-1}, L_{T-1} = P_{T-1}

combined from the end (``i`` after ``j`` in time): ``E = E_j E_i``, ``g = E_j g_i + g_j``,
``L = E_j L_i E_j^T + L_j``; the suffix ``g, L`` are the smoothed means and covariances.

The **log-likelihood** ``log p(data) = sum_t log E_{N(x; m^-_t, P^-_t)}[site_t(x)]`` comes from
the predictions ``m^-_t = F m_{t-1} + c``, ``P^-_t = F P_{t-1} F^T + Q`` of the filtered moments
(all steps at once), each term in closed form::

    rho - 1/2 log det(I + P Lambda) - 1/2 m^T Lambda m + eta^T m + 1/2 r^T (I + P Lambda)^-1 P r,
    r = eta - Lambda m

All functions are pure and free of ``jax.jit`` (they run with jit disabled); the solves are
LU with partial pivoting (LAPACK on CPU), batched over the scan's elements.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jmbrl.inference.gaussian import Gaussian, LinearGaussian

__all__ = [
    "FilterElement",
    "Filtered",
    "LinearGaussianChain",
    "Site",
    "SmootherElement",
    "filter_elements",
    "filter_operator",
    "observation_site",
    "parallel_filter",
    "parallel_smoother",
    "smoother_elements",
    "smoother_operator",
]


class Site(NamedTuple):
    """Gaussian likelihood factors ``exp(rho_t - 1/2 x^T Lambda_t x + eta_t^T x)``.

    Attributes:
        precision: ``[T, d, d]`` symmetric ``Lambda_t`` (positive semi-definite for a
            measurement; may be singular).
        shift: ``[T, d]`` ``eta_t``.
        log_scale: ``[T]`` ``rho_t`` (only the log-likelihood sees it).
    """

    precision: jax.Array
    shift: jax.Array
    log_scale: jax.Array


class LinearGaussianChain(NamedTuple):
    """A time-varying linear-Gaussian state-space model of ``T`` steps.

    Attributes:
        initial: the prior of ``x_0``, ``mean [d]``, ``cov [d, d]``.
        transition: ``x_{t+1} | x_t ~ N(gain_t x_t + offset_t, cov_t)``: ``gain [T-1, d, d]``,
            ``offset [T-1, d]``, ``cov [T-1, d, d]``.
        site: the :class:`Site` of each step ``[T]``.
    """

    initial: Gaussian
    transition: LinearGaussian
    site: Site


class FilterElement(NamedTuple):
    """An element of the parallel filter (fields with a leading ``[T]`` axis in the scan)."""

    A: jax.Array  # [d, d]
    b: jax.Array  # [d]
    C: jax.Array  # [d, d]
    eta: jax.Array  # [d]
    J: jax.Array  # [d, d]


class SmootherElement(NamedTuple):
    """An element of the parallel smoother (fields with a leading ``[T]`` axis in the scan)."""

    E: jax.Array  # [d, d]
    g: jax.Array  # [d]
    L: jax.Array  # [d, d]


class Filtered(NamedTuple):
    """The result of :func:`parallel_filter`.

    Attributes:
        filtered: ``p(x_t | data_{0:t})``, ``mean [T, d]``, ``cov [T, d, d]``.
        predicted: ``p(x_t | data_{0:t-1})`` (the prior for ``t = 0``), the same shapes.
        log_likelihood: ``[]`` ``log p(data_{0:T-1})`` (with the sites' ``log_scale``).
    """

    filtered: Gaussian
    predicted: Gaussian
    log_likelihood: jax.Array


def _t(a: jax.Array) -> jax.Array:
    return jnp.swapaxes(a, -1, -2)


def _sym(a: jax.Array) -> jax.Array:
    return 0.5 * (a + _t(a))


def _mv(a: jax.Array, x: jax.Array) -> jax.Array:
    return jnp.einsum("...ij,...j->...i", a, x)


def _lu(a: jax.Array):
    """``(lu, P)`` with ``P a = L U`` (partial pivoting; ``P [..., d, d]`` a permutation)."""
    lu, _, perm = jax.lax.linalg.lu(a)
    d = a.shape[-1]
    return lu, (perm[..., :, None] == jnp.arange(d)).astype(a.dtype)


def _lu_solve(factors, b: jax.Array, transpose: bool = False) -> jax.Array:
    """``a^-1 b`` (or ``a^-T b``) for ``b [..., d, k]`` from :func:`_lu`'s factors: four ops
    where ``jnp.linalg.solve`` dispatches dozens (each compiled on its own with jit disabled,
    for every shape of the scan's levels: it was most of the eager tests' time)."""
    lu, P = factors
    tri = jax.lax.linalg.triangular_solve
    if not transpose:  # U^-1 L^-1 P b
        y = tri(lu, P @ b, left_side=True, lower=True, unit_diagonal=True)
        return tri(lu, y, left_side=True, lower=False)
    # a^T = U^T L^T P: P^T L^-T U^-T b
    y = tri(lu, b, left_side=True, lower=False, transpose_a=True)
    y = tri(lu, y, left_side=True, lower=True, unit_diagonal=True, transpose_a=True)
    return _t(P) @ y


def observation_site(
    H: jax.Array, R: jax.Array, y: jax.Array, offset: jax.Array | None = None
) -> Site:
    """The site of the measurements ``y_t = H_t x_t + offset_t + r_t``, ``r_t ~ N(0, R_t)``.

    Args:
        H: ``[T, k, d]``; R: ``[T, k, k]`` positive definite; y: ``[T, k]``;
        offset: ``[T, k]`` or None (zero).

    Returns:
        :class:`Site` ``(H^T R^-1 H, H^T R^-1 (y - offset),
        -1/2 (y - offset)^T R^-1 (y - offset) - 1/2 log det(2 pi R))``.
    """
    r = y if offset is None else y - offset
    chol = jnp.linalg.cholesky(R)
    w = jax.scipy.linalg.cho_solve((chol, True), jnp.concatenate([H, r[..., None]], axis=-1))
    rinv_h, rinv_r = w[..., :-1], w[..., -1]
    precision = _sym(_t(H) @ rinv_h)
    shift = _mv(_t(H), rinv_r)
    k = R.shape[-1]
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    log_scale = -0.5 * jnp.sum(r * rinv_r, axis=-1) - half_logdet - 0.5 * k * math.log(2 * math.pi)
    return Site(precision, shift, log_scale)


def _full_transition(chain: LinearGaussianChain) -> LinearGaussian:
    """The ``T`` transitions with the prior as the first (``F_0 = 0``, ``c_0 = m_0``,
    ``Q_0 = P_0``), so that one formula gives every filtering element."""
    m0, P0 = chain.initial
    tr = chain.transition
    return LinearGaussian(
        jnp.concatenate([jnp.zeros_like(P0)[None], tr.gain]),
        jnp.concatenate([m0[None], tr.offset]),
        jnp.concatenate([P0[None], tr.cov]),
    )


def filter_elements(chain: LinearGaussianChain) -> FilterElement:
    """The ``T`` filtering elements of ``chain`` (the module docstring's formulas), at once."""
    F, c, Q = _full_transition(chain)
    lam, eta, _ = chain.site
    d = c.shape[-1]
    M = jnp.eye(d, dtype=c.dtype) + Q @ lam
    rhs = jnp.concatenate([F, Q, (c + _mv(Q, eta))[..., None]], axis=-1)
    factors = _lu(M)
    sol = _lu_solve(factors, rhs)
    A, C, b = sol[..., :d], _sym(sol[..., d : 2 * d]), sol[..., -1]
    J = _sym(_t(F) @ lam @ A)
    r = eta - _mv(lam, c)
    e = _mv(_t(F), _lu_solve(factors, r[..., None], transpose=True)[..., 0])
    return FilterElement(A, b, C, e, J)


def filter_operator(ei: FilterElement, ej: FilterElement) -> FilterElement:
    """``ei`` then ``ej`` (``ei`` earlier), batched over a leading axis."""
    d = ei.b.shape[-1]
    N = jnp.eye(d, dtype=ei.b.dtype) + ei.C @ ej.J
    rhs = jnp.concatenate([ei.A, ei.C, (ei.b + _mv(ei.C, ej.eta))[..., None]], axis=-1)
    sol = _lu_solve(_lu(N), rhs)  # N^-1 [A_i, C_i, b_i + C_i eta_j]
    g_a, g_c, g_b = sol[..., :d], sol[..., d : 2 * d], sol[..., -1]
    A = ej.A @ g_a
    b = _mv(ej.A, g_b) + ej.b
    C = _sym(ej.A @ g_c @ _t(ej.A) + ej.C)
    # A_i^T N^-T = (N^-1 A_i)^T = g_a^T
    eta = _mv(_t(g_a), ej.eta - _mv(ej.J, ei.b)) + ei.eta
    J = _sym(_t(g_a) @ ej.J @ ei.A + ei.J)
    return FilterElement(A, b, C, eta, J)


def _site_log_normalizer(site: Site, pred: Gaussian) -> jax.Array:
    """``log E_{N(m, P)}[exp(rho - 1/2 x^T Lambda x + eta^T x)]`` for every step ``[T]``."""
    lam, eta, rho = site
    m, P = pred
    d = m.shape[-1]
    factors = _lu(jnp.eye(d, dtype=m.dtype) + P @ lam)
    r = eta - _mv(lam, m)
    # det(I + P Lambda) > 0 (P Lambda is similar to a PSD matrix): log det from U's diagonal
    logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(factors[0], axis1=-2, axis2=-1))), axis=-1)
    quad = jnp.sum(r * _lu_solve(factors, _mv(P, r)[..., None])[..., 0], axis=-1)
    linear = jnp.sum(eta * m, axis=-1) - 0.5 * jnp.sum(m * _mv(lam, m), axis=-1)
    return rho - 0.5 * logdet + linear + 0.5 * quad


def parallel_filter(chain: LinearGaussianChain) -> Filtered:
    """The Kalman filter of ``chain`` as an associative scan: filtered and predicted moments
    ``[T]`` and the log-likelihood."""
    elems = filter_elements(chain)
    out = jax.lax.associative_scan(filter_operator, elems)
    filtered = Gaussian(out.b, out.C)
    tr = chain.transition
    pm = _mv(tr.gain, out.b[:-1]) + tr.offset
    pc = _sym(tr.gain @ out.C[:-1] @ _t(tr.gain) + tr.cov)
    predicted = Gaussian(
        jnp.concatenate([chain.initial.mean[None], pm]),
        jnp.concatenate([chain.initial.cov[None], pc]),
    )
    log_lik = jnp.sum(_site_log_normalizer(chain.site, predicted))
    return Filtered(filtered, predicted, log_lik)


def smoother_elements(chain: LinearGaussianChain, filtered: Filtered) -> SmootherElement:
    """The ``T`` smoothing elements from the filtered (and predicted) moments."""
    m, P = filtered.filtered
    F = chain.transition.gain
    pred = jax.tree.map(lambda a: a[1:], filtered.predicted)  # x_{t+1} from x_t, t < T-1
    FP = F @ P[:-1]
    E = _t(_lu_solve(_lu(pred.cov), FP))  # P F^T (F P F^T + Q)^-1, the prediction symmetric
    g = m[:-1] - _mv(E, pred.mean)
    L = _sym(P[:-1] - E @ FP)
    d = m.shape[-1]
    return SmootherElement(
        jnp.concatenate([E, jnp.zeros((1, d, d), m.dtype)]),
        jnp.concatenate([g, m[-1:]]),
        jnp.concatenate([L, P[-1:]]),
    )


def smoother_operator(later: SmootherElement, earlier: SmootherElement) -> SmootherElement:
    """Combine a smoothing element with one earlier in time (the reverse scan's order:
    ``jax.lax.associative_scan(..., reverse=True)`` passes the later element first)."""
    E = earlier.E @ later.E
    g = _mv(earlier.E, later.g) + earlier.g
    L = _sym(earlier.E @ later.L @ _t(earlier.E) + earlier.L)
    return SmootherElement(E, g, L)


def parallel_smoother(chain: LinearGaussianChain, filtered: Filtered | None = None) -> Gaussian:
    """The RTS smoother of ``chain`` as a reverse associative scan: ``mean [T, d]``,
    ``cov [T, d, d]`` (runs :func:`parallel_filter` first when ``filtered`` is None)."""
    filtered = parallel_filter(chain) if filtered is None else filtered
    elems = smoother_elements(chain, filtered)
    out = jax.lax.associative_scan(smoother_operator, elems, reverse=True)
    return Gaussian(out.g, out.L)
