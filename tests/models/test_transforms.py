"""Tests of :mod:`jmbrl.models.transforms` (whitening, angle encoding, delta targets, action
clamping, dithering) and of the data validation.

Independent references: NumPy sample moments (``np.mean``, ``np.cov``), the inverse matrix
square root of the sample covariance from ``scipy.linalg.sqrtm`` (ZCA),
``scipy.stats.zscore`` (per-dimension standardisation), NumPy ``sin``/``cos``/``clip`` and
the sample moments of the dithering noise.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy import stats

from jmbrl.models import transforms as tf


def _correlated(n=300, seed=0):
    rng = np.random.default_rng(seed)
    a = np.array([[2.0, 0.0, 0.0], [1.2, 0.5, 0.0], [-0.7, 0.3, 0.9]])
    return rng.normal(size=(n, 3)) @ a.T + np.array([5.0, -3.0, 0.5])


@pytest.mark.x64
def test_zca_whitening_zero_mean_identity_covariance():
    """Reference: NumPy mean / sample covariance (np.cov) and scipy.linalg.sqrtm: the ZCA
    matrix is the symmetric inverse square root of the sample covariance."""
    x = _correlated()
    w = tf.fit_whitening(jnp.asarray(x), "zca")
    z = np.asarray(w.apply(jnp.asarray(x)))
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cov(z, rowvar=False), np.eye(3), atol=1e-5)
    c = np.cov(x, rowvar=False)
    np.testing.assert_allclose(
        np.asarray(w.matrix), np.linalg.inv(scipy.linalg.sqrtm(c)).real, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(w.inverse), scipy.linalg.sqrtm(c).real, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(w.mean), x.mean(axis=0), rtol=1e-12)


@pytest.mark.x64
def test_standard_whitening_is_per_dimension_zscore():
    """Reference: scipy.stats.zscore (per-dimension, population std); the correlation
    structure is kept, only the scales change."""
    x = _correlated(seed=1)
    w = tf.fit_whitening(jnp.asarray(x), "standard")
    z = np.asarray(w.apply(jnp.asarray(x)))
    np.testing.assert_allclose(z, stats.zscore(x, axis=0), atol=1e-5)
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=1e-5)
    np.testing.assert_allclose(
        np.corrcoef(z, rowvar=False), np.corrcoef(x, rowvar=False), atol=1e-10
    )


@pytest.mark.x64
def test_standard_whitening_of_uncorrelated_data_has_identity_covariance():
    """Reference: NumPy sample covariance of independent columns (identity within sampling
    error once standardised)."""
    rng = np.random.default_rng(2)
    x = rng.normal(size=(5000, 2)) * np.array([3.0, 0.2]) + np.array([1.0, -1.0])
    z = np.asarray(tf.fit_whitening(jnp.asarray(x), "standard").apply(jnp.asarray(x)))
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cov(z, rowvar=False), np.eye(2), atol=0.05)


@pytest.mark.x64
@pytest.mark.parametrize("method", ["zca", "standard"])
def test_whitening_round_trips_mean_and_covariance(method):
    """Reference: the original data and its NumPy sample covariance; invert_mean undoes
    apply, and invert_cov maps the whitened sample covariance back to the original one
    (mean AND covariance, single and batched)."""
    x = _correlated(seed=3)
    w = tf.fit_whitening(jnp.asarray(x), method)
    z = w.apply(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(w.invert_mean(z)), x, rtol=1e-12, atol=1e-12)
    cz = np.cov(np.asarray(z), rowvar=False)
    np.testing.assert_allclose(
        np.asarray(w.invert_cov(jnp.asarray(cz))), np.cov(x, rowvar=False), rtol=1e-10, atol=1e-12
    )
    # Batched covariances [k, d, d]: each is A C Aᵀ with A the NumPy inverse of the matrix.
    covs = np.stack([cz, 2.0 * np.eye(3), np.diag([0.1, 1.0, 3.0])])
    a = np.linalg.inv(np.asarray(w.matrix))
    want = np.einsum("ij,kjl,ml->kim", a, covs, a)
    np.testing.assert_allclose(np.asarray(w.invert_cov(jnp.asarray(covs))), want, rtol=1e-10)
    # Whitened covariance of the data: identity for ZCA, the correlation matrix for z-scores.
    want_cz = np.eye(3) if method == "zca" else np.corrcoef(x, rowvar=False) * len(x) / (len(x) - 1)
    np.testing.assert_allclose(cz, want_cz, atol=1e-5)


@pytest.mark.x64
def test_whitening_constant_dimension_and_bad_input():
    """Reference: a constant column stays finite (eps) and maps to 0; wrong shapes and
    unknown methods raise ValueError."""
    rng = np.random.default_rng(4)
    x = np.column_stack([rng.normal(size=50), np.full(50, 2.0)])
    for method in ("zca", "standard"):
        w = tf.fit_whitening(jnp.asarray(x), method)
        z = np.asarray(w.apply(jnp.asarray(x)))
        assert np.all(np.isfinite(np.asarray(w.matrix)))
        np.testing.assert_allclose(z[:, 1], 0.0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(w.invert_mean(jnp.asarray(z))), x, atol=1e-9)
    with pytest.raises(ValueError, match=r"\[n >= 2, d\]"):
        tf.fit_whitening(jnp.ones((1, 3)))
    with pytest.raises(ValueError, match=r"\[n >= 2, d\]"):
        tf.fit_whitening(jnp.ones(5))
    with pytest.raises(ValueError, match="unknown whitening method 'pca'"):
        tf.fit_whitening(jnp.asarray(x), "pca")


def test_identity_whitening_is_a_no_op():
    """Reference: the input itself."""
    w = tf.identity_whitening(2)
    x = jnp.array([[1.5, -2.0], [0.0, 3.0]])
    np.testing.assert_array_equal(np.asarray(w.apply(x)), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(w.invert_cov(jnp.eye(2) * 2)), 2 * np.eye(2))


@pytest.mark.x64
def test_encode_angles_matches_numpy():
    """Reference: NumPy sin/cos, with the documented order (other dims, sin, cos)."""
    rng = np.random.default_rng(5)
    x = rng.uniform(-4, 4, size=(2, 6, 4))
    got = np.asarray(tf.encode_angles(jnp.asarray(x), (1, 3)))
    want = np.concatenate([x[..., [0, 2]], np.sin(x[..., [1, 3]]), np.cos(x[..., [1, 3]])], axis=-1)
    assert got.shape == (2, 6, 6)
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(tf.encode_angles(jnp.asarray(x), ())), x)
    # Angles 2π apart encode identically.
    shifted = x.copy()
    shifted[..., 1] += 2 * np.pi
    np.testing.assert_allclose(
        np.asarray(tf.encode_angles(jnp.asarray(shifted), [1, 3])), want, atol=1e-13
    )


@pytest.mark.x64
def test_delta_targets_round_trip():
    """Reference: NumPy x' - x, and undelta(x, delta(x, x')) = x'."""
    rng = np.random.default_rng(6)
    x, x_next = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    d = np.asarray(tf.delta_targets(jnp.asarray(x), jnp.asarray(x_next)))
    np.testing.assert_array_equal(d, x_next - x)
    np.testing.assert_allclose(
        np.asarray(tf.undelta(jnp.asarray(x), jnp.asarray(d))), x_next, rtol=0, atol=1e-15
    )


def test_clamp_actions_matches_numpy_clip():
    """Reference: np.clip, with a scalar and a per-dimension bound."""
    u = np.array([[-3.0, 0.5], [2.5, -0.1], [1.0, 7.0]], np.float32)
    np.testing.assert_array_equal(
        np.asarray(tf.clamp_actions(jnp.asarray(u), 2.0)), np.clip(u, -2.0, 2.0)
    )
    bound = np.array([1.0, 5.0], np.float32)
    np.testing.assert_array_equal(
        np.asarray(tf.clamp_actions(jnp.asarray(u), jnp.asarray(bound))), np.clip(u, -bound, bound)
    )


def test_dither_noise_moments():
    """Reference: sample mean and std of the added noise (N(0, std²), 4-sigma bands); the
    noise is keyed (same key, same noise) and keeps shape and dtype."""
    u = jnp.full((20000,), 0.7, jnp.float32)
    out = tf.dither(jax.random.key(0), u, 0.3)
    assert out.shape == u.shape and out.dtype == u.dtype
    noise = np.asarray(out, np.float64) - 0.7
    assert abs(noise.mean()) < 4 * 0.3 / np.sqrt(20000)
    assert abs(noise.std() - 0.3) < 4 * 0.3 / np.sqrt(2 * 20000)
    assert stats.kstest(noise / 0.3, "norm").pvalue > 1e-3
    np.testing.assert_array_equal(np.asarray(tf.dither(jax.random.key(0), u, 0.3)), np.asarray(out))
    assert not np.array_equal(np.asarray(tf.dither(jax.random.key(1), u, 0.3)), np.asarray(out))


# ---------------------------------------------------------------------------------------
# Data validation
# ---------------------------------------------------------------------------------------
def _bad_cases():
    rng = np.random.default_rng(7)
    x, y = rng.normal(size=(10, 2)), rng.normal(size=(10, 1))
    y_nan = y.copy()
    y_nan[3, 0] = np.nan
    y_inf = y.copy()
    y_inf[[4, 8], 0] = np.inf
    x_nan = x.copy()
    x_nan[0, 1] = np.nan
    x_ninf = x.copy()
    x_ninf[9, 0] = -np.inf
    return [
        ("nan-target", x, y_nan, r"targets contain 1 NaN/inf value\(s\) \(first rows: \[3\]\)"),
        ("inf-target", x, y_inf, r"targets contain 2 NaN/inf value\(s\) \(first rows: \[4, 8\]\)"),
        ("nan-input", x_nan, y, r"inputs contain 1 NaN/inf value\(s\) \(first rows: \[0\]\)"),
        ("ninf-input", x_ninf, y, r"inputs contain 1 NaN/inf value\(s\) \(first rows: \[9\]\)"),
        ("lengths", x, y[:7], "inputs have 10 rows but targets have 7"),
        ("rank-y", x, y[:, 0], re.escape("targets y must have 2 dimension(s), got shape (10,)")),
        ("rank-x", x[:, :, None], y, re.escape("x must have 2 dimension(s), got shape (10, 2, 1)")),
        ("empty", np.zeros((0, 2)), np.zeros((0, 1)), "the data set is empty"),
    ]


BAD_CASES = _bad_cases()


@pytest.mark.parametrize(
    ("x", "y", "message"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_validate_regression_data_rejects_bad_data(x, y, message):
    """Reference: the defect planted in the data (which array, how many entries, which rows)."""
    with pytest.raises(ValueError, match=message):
        tf.validate_regression_data(x, y)


def test_validate_regression_data_accepts_good_data():
    """Reference: the input arrays, returned unchanged as NumPy."""
    x, y = [[1.0, 2.0], [3.0, 4.0]], [[0.5], [1.5]]
    xv, yv = tf.validate_regression_data(x, y)
    assert isinstance(xv, np.ndarray) and isinstance(yv, np.ndarray)
    np.testing.assert_array_equal(xv, np.asarray(x))
    np.testing.assert_array_equal(yv, np.asarray(y))
