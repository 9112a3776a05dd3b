"""Tests of the time-parallel linear-Gaussian filter and smoother (:mod:`jmbrl.inference.parallel`).

Independent reference: a NumPy Kalman filter (predict, then the measurement update with the
gain ``P H^T S^-1``), its log-likelihood ``sum_t log N(y_t; H m^-_t, H P^-_t H^T + R)`` by
``scipy.stats.multivariate_normal``, and a NumPy Rauch-Tung-Striebel smoother, written here on
a random time-varying model (float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from jmbrl.inference import Gaussian, LinearGaussian
from jmbrl.inference.parallel import (
    LinearGaussianChain,
    Site,
    observation_site,
    parallel_filter,
    parallel_smoother,
)
from tests.inference.references import random_spd


def random_model(T: int, d: int, k: int, seed: int):
    rng = np.random.default_rng(seed)
    F = rng.normal(size=(T - 1, d, d)) / np.sqrt(d) + 0.5 * np.eye(d)
    c = rng.normal(size=(T - 1, d))
    Q = np.stack([random_spd(d, seed + 1 + t, 0.3) for t in range(T - 1)])
    H = rng.normal(size=(T, k, d))
    R = np.stack([random_spd(k, seed + 100 + t, 0.5) for t in range(T)])
    y = rng.normal(size=(T, k))
    m0, P0 = rng.normal(size=d), random_spd(d, seed + 200)
    return m0, P0, F, c, Q, H, R, y


def np_kalman_rts(m0, P0, F, c, Q, H, R, y):
    """NumPy Kalman filter and RTS smoother: filtered, predicted, smoothed, log-likelihood."""
    T = len(y)
    pred, filt, log_lik = [], [], 0.0
    m, P = m0, P0
    for t in range(T):
        if t > 0:
            m, P = F[t - 1] @ m + c[t - 1], F[t - 1] @ P @ F[t - 1].T + Q[t - 1]
        pred.append((m, P))
        S = H[t] @ P @ H[t].T + R[t]
        log_lik += multivariate_normal(H[t] @ m, S).logpdf(y[t])
        K = P @ H[t].T @ np.linalg.inv(S)
        m, P = m + K @ (y[t] - H[t] @ m), P - K @ S @ K.T
        filt.append((m, P))
    smooth = [None] * T
    smooth[-1] = filt[-1]
    for t in reversed(range(T - 1)):
        (mf, Pf), (mp, Pp), (ms, Ps) = filt[t], pred[t + 1], smooth[t + 1]
        G = Pf @ F[t].T @ np.linalg.inv(Pp)
        smooth[t] = (mf + G @ (ms - mp), Pf + G @ (Ps - Pp) @ G.T)
    return filt, pred, smooth, log_lik


def _chain(m0, P0, F, c, Q, H, R, y) -> LinearGaussianChain:
    site = observation_site(jnp.asarray(H), jnp.asarray(R), jnp.asarray(y))
    return LinearGaussianChain(
        Gaussian(jnp.asarray(m0), jnp.asarray(P0)),
        LinearGaussian(jnp.asarray(F), jnp.asarray(c), jnp.asarray(Q)),
        site,
    )


def _assert_moments(got: Gaussian, want, rtol=1e-9, atol=1e-10):
    for t, (m, P) in enumerate(want):
        np.testing.assert_allclose(got.mean[t], m, rtol=rtol, atol=atol, err_msg=f"mean t={t}")
        np.testing.assert_allclose(got.cov[t], P, rtol=rtol, atol=atol, err_msg=f"cov t={t}")


@pytest.mark.x64
@pytest.mark.parametrize(
    "T, d, k",
    [pytest.param(7, 3, 2, marks=pytest.mark.slow), (8, 2, 1), (2, 2, 2)],  # eager: ~10 s each
    ids=str,
)
def test_parallel_filter_and_smoother_equal_numpy_kalman_and_rts(T, d, k):
    """Reference: the NumPy Kalman filter / RTS smoother, field by field, on a random
    time-varying model (k < d: every site's precision is singular)."""
    model = random_model(T, d, k, seed=T + d)
    chain = _chain(*model)
    filt, pred, smooth, log_lik = np_kalman_rts(*model)
    out = parallel_filter(chain)
    _assert_moments(out.filtered, filt)
    _assert_moments(out.predicted, pred)
    np.testing.assert_allclose(out.log_likelihood, log_lik, rtol=1e-10)
    _assert_moments(parallel_smoother(chain, out), smooth, rtol=1e-8, atol=1e-9)


@pytest.mark.x64
def test_site_in_information_form_is_a_quadratic_cost():
    """Reference: the NumPy filter with the sites converted back to measurements: a site
    ``(Lambda, eta)`` with ``Lambda = W`` positive definite is the measurement ``y = W^-1 eta``
    of ``x`` with noise ``W^-1``; the smoother's result does not depend on ``log_scale``."""
    T, d = 5, 2
    m0, P0, F, c, Q, *_ = random_model(T, d, 1, seed=3)
    rng = np.random.default_rng(4)
    W = np.stack([random_spd(d, 10 + t) for t in range(T)])
    eta = rng.normal(size=(T, d))
    site = Site(jnp.asarray(W), jnp.asarray(eta), jnp.asarray(rng.normal(size=T)))
    chain = LinearGaussianChain(
        Gaussian(jnp.asarray(m0), jnp.asarray(P0)),
        LinearGaussian(jnp.asarray(F), jnp.asarray(c), jnp.asarray(Q)),
        site,
    )
    H = np.broadcast_to(np.eye(d), (T, d, d))
    R = np.linalg.inv(W)
    y = np.einsum("tij,tj->ti", R, eta)
    filt, _, smooth, _ = np_kalman_rts(m0, P0, F, c, Q, H, R, y)
    _assert_moments(parallel_filter(chain).filtered, filt)
    _assert_moments(parallel_smoother(chain), smooth, rtol=1e-8, atol=1e-9)


@pytest.mark.x64
@pytest.mark.compiled
def test_parallel_smoother_jit_and_vmap():
    """Reference: the NumPy smoother per trajectory, for a vmapped and jitted batch of 3."""
    models = [random_model(9, 3, 2, seed=s) for s in range(3)]
    chains = jax.tree.map(lambda *a: jnp.stack(a), *[_chain(*m) for m in models])
    got = jax.jit(jax.vmap(parallel_smoother))(chains)
    for i, model in enumerate(models):
        _, _, smooth, _ = np_kalman_rts(*model)
        _assert_moments(jax.tree.map(lambda a, i=i: a[i], got), smooth, rtol=1e-8, atol=1e-9)
