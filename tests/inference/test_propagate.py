"""Tests of moment propagation (:func:`jmbrl.inference.propagate`, :func:`expectation`).

References:

* affine maps ``A x + b``: mean ``A mu + b``, covariance ``A Sigma A^T``, cross ``Sigma A^T``;
* closed-form moments of sines and cosines of a Gaussian
  (:func:`tests.inference.references.trig_moments`), and for the 1-D sigma-point rules the
  Taylor bound of their known error (below);
* Monte Carlo standard errors, with the fourth central moment by ``scipy.integrate.quad``;
* the law of total covariance for stochastic models;
* central finite differences for the Jacobian of Linearization and for ``jax.grad``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from jmbrl.inference import (
    GaussHermite,
    Gaussian,
    Linearization,
    MonteCarlo,
    Unscented,
    cubature,
    expectation,
    propagate,
)
from tests.inference.references import random_spd, trig_moments

pytestmark = pytest.mark.x64  # float64 throughout: tight references, one compile cache

KEY = jax.random.key(0)
MEAN3 = np.array([0.3, -0.5, 1.2])
COV3 = random_spd(3, seed=30)
A23 = np.random.default_rng(31).standard_normal((2, 3))
B2 = np.array([0.7, -1.1])

EXACT_RULES = [
    pytest.param(Linearization(), id="linearization"),
    pytest.param(cubature(), id="cubature"),
    pytest.param(Unscented(0.5, 2.0, 1.0), id="unscented-0.5-2-1"),
    pytest.param(GaussHermite(2), id="gh2"),
    pytest.param(GaussHermite(4), id="gh4"),
    pytest.param(MonteCarlo(200, moment_matching=True), id="mc-moment-matched"),
]


def g3() -> Gaussian:
    return Gaussian(jnp.asarray(MEAN3), jnp.asarray(COV3))


@pytest.mark.parametrize("rule", EXACT_RULES)
@pytest.mark.slow
def test_every_rule_is_exact_on_affine_functions(rule):
    """Reference: A mu + b, A Sigma A^T and Sigma A^T to 1e-12 (n = 3, m = 2)."""
    a, b = jnp.asarray(A23), jnp.asarray(B2)
    out, cross, ok = propagate(lambda x: a @ x + b, g3(), rule, key=KEY)
    assert bool(ok)
    np.testing.assert_allclose(out.mean, A23 @ MEAN3 + B2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.cov, A23 @ COV3 @ A23.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cross, COV3 @ A23.T, rtol=1e-12, atol=1e-12)


TRIG_TERMS = [("sin", [1.0, 0.0]), ("cos", [0.0, 1.0]), ("sin", [1.0, -1.0]), ("cos", [0.5, 2.0])]
MEAN2 = np.array([0.7, -0.4])
COV2 = np.array([[0.5, 0.2], [0.2, 0.3]])


def _trig(x):
    a = jnp.asarray(np.array([t[1] for t in TRIG_TERMS]))
    s = a @ x
    return jnp.array([jnp.sin(s[0]), jnp.cos(s[1]), jnp.sin(s[2]), jnp.cos(s[3])])


def test_high_order_gauss_hermite_matches_closed_form_trig_moments():
    """Reference: closed-form mean, covariance and cross-covariance of sin/cos of linear forms
    of a correlated 2-D Gaussian; Gauss-Hermite of order 30 (900 nodes) to 1e-10."""
    mu, cov, cross = trig_moments(TRIG_TERMS, MEAN2, COV2)
    out, got_cross, _ = propagate(
        _trig, Gaussian(jnp.asarray(MEAN2), jnp.asarray(COV2)), GaussHermite(30)
    )
    np.testing.assert_allclose(out.mean, mu, atol=1e-10)
    np.testing.assert_allclose(out.cov, cov, atol=1e-10)
    np.testing.assert_allclose(got_cross, cross, atol=1e-10)


@pytest.mark.parametrize("kappa", [0.0, 0.5, 2.0])
def test_unscented_sin_moments_are_within_their_taylor_error(kappa):
    """Reference: for x ~ N(mu, s^2), E[sin x] = sin(mu) e^(-s^2/2) and
    E[sin^2 x] = (1 - cos(2 mu) e^(-2 s^2)) / 2. A symmetric rule with 4th and 6th unit moments
    m4 = 1 + lam, m6 = (1 + lam)^2 integrates degree <= 3 exactly, so by Taylor's theorem its
    error on g is at most |g''''(mu)| |m4 - 3| s^4 / 24 + sup|g^(6)| (m6 + 15) s^6 / 720.
    kappa = 2 (= 3 - n) matches the 4th moment, leaving only the s^6 term. Cubature is
    kappa = 0. The variance error follows from those of E[sin] and E[sin^2]."""
    mu, s = 0.7, 0.3
    lam = 1.0 + kappa - 1.0  # alpha = 1, n = 1
    m4, m6 = 1.0 + lam, (1.0 + lam) ** 2
    out, _, _ = propagate(
        lambda x: jnp.sin(x),
        Gaussian(jnp.array([mu]), jnp.array([[s**2]])),
        Unscented(1.0, 0.0, kappa),
    )
    e1 = math.sin(mu) * math.exp(-(s**2) / 2)
    e2 = 0.5 * (1 - math.cos(2 * mu) * math.exp(-2 * s**2))
    bound1 = abs(math.sin(mu)) * abs(m4 - 3) * s**4 / 24 + (m6 + 15) * s**6 / 720
    bound2 = 8 * abs(math.cos(2 * mu)) * abs(m4 - 3) * s**4 / 24 + 32 * (m6 + 15) * s**6 / 720
    err1 = abs(float(out.mean[0]) - e1)
    assert err1 <= bound1
    rule_e2 = float(out.cov[0, 0]) + float(out.mean[0]) ** 2  # w^c = w here (beta = 0)
    var_err = abs(float(out.cov[0, 0]) - (e2 - e1**2))
    assert abs(rule_e2 - e2) <= bound2
    assert var_err <= bound2 + err1 * (abs(float(out.mean[0])) + abs(e1))
    if kappa == 0.0:  # the leading error of cubature is really there: sin(mu) s^4 / 12
        assert err1 >= 0.9 * math.sin(mu) * s**4 / 12


def test_cubature_trig_moments_are_close_for_a_narrow_gaussian():
    """Reference: the closed-form trig moments; with Sigma scaled by 0.01 the degree-3 rule's
    error is O(|Sigma|^2) = O(1e-4) of the O(1) moments, and it shrinks 100x when Sigma shrinks
    10x (the rate of a degree-3 rule)."""
    errs = []
    for scale in (0.1, 0.01):
        mu, cov, cross = trig_moments(TRIG_TERMS, MEAN2, scale * COV2)
        out, got_cross, _ = propagate(
            _trig, Gaussian(jnp.asarray(MEAN2), jnp.asarray(scale * COV2)), cubature()
        )
        errs.append(np.abs(np.asarray(out.mean) - mu).max())
        np.testing.assert_allclose(out.cov, cov, atol=5 * scale**2)
        np.testing.assert_allclose(got_cross, cross, atol=5 * scale**2)
    assert errs[1] < 5e-4
    assert errs[1] < errs[0] / 50


def _central_moment4(fn, mu, s, mean_fx):
    """E[(fn(x) - mean)^4] for x ~ N(mu, s^2) by adaptive quadrature."""
    pdf = stats.norm(mu, s).pdf
    val, _ = integrate.quad(lambda x: (fn(x) - mean_fx) ** 4 * pdf(x), mu - 12 * s, mu + 12 * s)
    return val


@pytest.mark.parametrize(
    ("num", "moment_matching"), [(100, False), (10000, False), (200, True), (20000, True)]
)  # the antithetic runs draw N / 2: the same random shapes as the plain runs
@pytest.mark.slow
def test_monte_carlo_converges_within_standard_errors(num, moment_matching):
    """Reference: closed-form mean and variance of [sin x1, cos x2]; the Monte Carlo estimates
    lie within 5 standard errors, sqrt(Var / N) for the mean and sqrt((mu4 - Var^2) / N) for
    the variance (mu4 by scipy.integrate.quad)."""
    cov = np.diag(np.diag(COV2))
    terms = [("sin", [1.0, 0.0]), ("cos", [0.0, 1.0])]
    mu, var, _ = trig_moments(terms, MEAN2, cov)
    out, _, _ = propagate(
        lambda x: jnp.array([jnp.sin(x[0]), jnp.cos(x[1])]),
        Gaussian(jnp.asarray(MEAN2), jnp.asarray(cov)),
        MonteCarlo(num, moment_matching),
        key=jax.random.key(7),
    )
    sd = np.sqrt(np.diag(cov))
    mu4 = [
        _central_moment4(math.sin, MEAN2[0], sd[0], mu[0]),
        _central_moment4(math.cos, MEAN2[1], sd[1], mu[1]),
    ]
    se_mean = np.sqrt(np.diag(var) / num)
    se_var = np.sqrt((np.array(mu4) - np.diag(var) ** 2) / num)
    assert np.all(np.abs(np.asarray(out.mean) - mu) < 5 * se_mean)
    assert np.all(np.abs(np.diag(np.asarray(out.cov)) - np.diag(var)) < 5 * se_var)


@pytest.mark.parametrize("rule", EXACT_RULES)
def test_stochastic_model_adds_its_covariance(rule):
    """Reference (law of total covariance): for f(x) = N(a x, s^2 I), Cov[y] = a^2 Sigma + s^2 I,
    E[y] = a mu and Cov[x, y] = a Sigma."""
    a, s2 = -1.7, 0.09

    def f(x):
        return Gaussian(a * x, s2 * jnp.eye(3, dtype=x.dtype))

    out, cross, _ = propagate(f, g3(), rule, key=KEY)
    np.testing.assert_allclose(out.mean, a * MEAN3, rtol=1e-12)
    np.testing.assert_allclose(out.cov, a**2 * COV3 + s2 * np.eye(3), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cross, a * COV3, rtol=1e-12, atol=1e-12)


def test_input_dependent_noise_uses_its_expectation_over_the_nodes():
    """Reference: f(x) = N(x, s^2 diag(x^2)) has E[Sigma_f(x)] = s^2 diag(mu^2 + diag Sigma),
    exact for any rule of degree >= 2; Linearization evaluates Sigma_f at the mean only."""
    s2 = 0.04

    def f(x):
        return Gaussian(x, s2 * jnp.diag(x**2))

    expected = COV3 + s2 * np.diag(MEAN3**2 + np.diag(COV3))
    for rule in (cubature(), GaussHermite(3)):
        out, _, _ = propagate(f, g3(), rule)
        np.testing.assert_allclose(out.cov, expected, rtol=1e-12)
    lin, _, _ = propagate(f, g3(), Linearization())
    np.testing.assert_allclose(lin.cov, COV3 + s2 * np.diag(MEAN3**2), rtol=1e-12)


def test_linearization_uses_the_jacobian_at_the_mean():
    """Reference: a central-difference Jacobian J of f at mu (NumPy); mean f(mu),
    covariance J Sigma J^T, cross Sigma J^T."""

    def f_np(x):
        return np.array([np.sin(x[0]) * x[1], np.exp(0.3 * x[2]) - x[0] ** 2])

    def f(x):
        return jnp.array([jnp.sin(x[0]) * x[1], jnp.exp(0.3 * x[2]) - x[0] ** 2])

    h = 1e-6
    jac = np.stack(
        [(f_np(MEAN3 + h * e) - f_np(MEAN3 - h * e)) / (2 * h) for e in np.eye(3)], axis=1
    )
    out, cross, ok = propagate(f, g3(), Linearization())
    assert bool(ok)
    np.testing.assert_allclose(out.mean, f_np(MEAN3), rtol=1e-12)
    np.testing.assert_allclose(out.cov, jac @ COV3 @ jac.T, rtol=1e-8)
    np.testing.assert_allclose(cross, COV3 @ jac.T, rtol=1e-8)


def test_gradient_through_propagate_matches_finite_differences():
    """Reference: central differences (NumPy, float64) of the cubature variance of sin(x1)
    with respect to the input covariance entries; jax.grad goes through the jittered Cholesky."""

    def var_sin(cov):
        out, _, _ = propagate(
            lambda x: jnp.sin(x[:1]), Gaussian(jnp.asarray(MEAN2), cov), cubature()
        )
        return out.cov[0, 0]

    def var_sin_np(cov):
        lf = np.linalg.cholesky(0.5 * (cov + cov.T))
        pts = MEAN2 + np.concatenate([np.sqrt(2) * lf.T, -np.sqrt(2) * lf.T])
        y = np.sin(pts[:, 0])
        return np.mean((y - y.mean()) ** 2)

    h = 1e-6
    fd = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            e = np.zeros((2, 2))
            e[i, j] = h
            fd[i, j] = (var_sin_np(COV2 + e) - var_sin_np(COV2 - e)) / (2 * h)
    np.testing.assert_allclose(jax.grad(var_sin)(jnp.asarray(COV2)), fd, rtol=1e-6, atol=1e-9)


def test_expectation_of_linearization_is_the_value_at_the_mean():
    """Reference: first order, E[g(x)] ~= g(mu): here mu^T mu = 0.65 (exact would add tr Sigma)."""
    g = Gaussian(jnp.asarray(MEAN2, jnp.float32), jnp.asarray(COV2, jnp.float32))
    assert float(expectation(lambda x: x @ x, g, Linearization()).value) == pytest.approx(0.65)
    assert float(expectation(lambda x: x @ x, g, cubature()).value) == pytest.approx(1.45)


def test_propagate_rejects_bad_inputs():
    """Clear errors: batched Gaussians, non-vector outputs, Monte Carlo without a key."""
    g = Gaussian(jnp.zeros(2), jnp.eye(2))
    with pytest.raises(ValueError, match="vmap over a batch"):
        propagate(jnp.sin, Gaussian(jnp.zeros((3, 2)), jnp.tile(jnp.eye(2), (3, 1, 1))), cubature())
    with pytest.raises(ValueError, match=r"vector \[m\]"):
        propagate(lambda x: x @ x, g, cubature())
    with pytest.raises(ValueError, match="needs a PRNG key"):
        propagate(jnp.sin, g, MonteCarlo(10))


@pytest.mark.parametrize("rule", [cubature(), GaussHermite(3), MonteCarlo(200)])
def test_not_pd_input_raises_eagerly_and_is_flagged_under_jit(rule):
    """Eagerly: ValueError naming the problem. Under jit: ok = False and finite outputs (the
    flagged fallback factor), never NaN and never a silent diagonal."""
    bad = Gaussian(jnp.zeros(2), jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="not positive definite"):
        propagate(jnp.sin, bad, rule, key=KEY)
    with jax.disable_jit(False):
        out, cross, ok = jax.jit(lambda g: propagate(jnp.sin, g, rule, key=KEY))(bad)
    assert not bool(ok)
    for a in (out.mean, out.cov, cross):
        assert np.all(np.isfinite(np.asarray(a)))
