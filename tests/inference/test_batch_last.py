"""Tests of :mod:`jmbrl.inference.batch_last`, the batch-last twins of the inference API.

The batch-last kernels hold a batch with its axes *last* (``cov [n, n, *B]``,
``mean [n, *B]``, nodes ``[p, n, *B]``); I2C's batched passes run on them.

Independent references:

* ``jax.vmap`` of the unbatched public functions (:func:`jmbrl.inference.cholesky`,
  :func:`~jmbrl.inference.psd_solve`, :func:`~jmbrl.inference.linear_conditional`,
  :func:`~jmbrl.inference.sigma_points`, :func:`~jmbrl.inference.propagate`,
  :func:`~jmbrl.inference.nudge`), which use LAPACK and batch-first ``vmap`` instead of the
  unrolled closed forms, compared after ``jnp.moveaxis``: values and flags (``ok``, the jitter
  used, the ESS, ``log Z``), element by element;
* each element eagerly through the unbatched function, for its failure contract (a
  ``ValueError`` eagerly, a flag under ``jax.jit``);
* central finite differences of ``np.linalg.cholesky`` for the custom JVP;
* NumPy ``einsum`` / ``@`` for the small matrix helpers.

float64 throughout (``x64``): the closed-form factorisation and LAPACK agree to rounding.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.inference import (
    GaussHermite,
    Gaussian,
    Linearization,
    cholesky,
    cubature,
    linear_conditional,
    nudge,
    propagate,
    psd_solve,
    sigma_points,
)
from jmbrl.inference import batch_last as bl
from tests.inference.references import random_spd

pytestmark = pytest.mark.x64  # float64 throughout: tight references

TOL = {"rtol": 1e-9, "atol": 1e-11}

# 3x3 matrices for the three rungs of the ladder
RANK_ONE = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])  # PSD, singular: needs jitter
NOT_PD = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # eigenvalue -1

RULES = [cubature(), GaussHermite(2), Linearization()]
NODE_RULES = [cubature(), GaussHermite(2)]
RULE_IDS = ["cubature", "gauss_hermite_2", "linearization"]


# --- layout helpers -------------------------------------------------------------------------


def vmap_n(f, nb: int):
    """``f`` vmapped over ``nb`` leading batch axes (of every argument and output)."""
    for _ in range(nb):
        f = jax.vmap(f)
    return f


def to_bl(x, core: int):
    """``[*B, core...] -> [core..., *B]`` (the last ``core`` axes move to the front)."""
    x = jnp.asarray(x)
    return jnp.moveaxis(x, tuple(range(x.ndim - core, x.ndim)), tuple(range(core)))


def from_bl(x, core: int):
    """``[core..., *B] -> [*B, core...]`` (inverse of :func:`to_bl`)."""
    x = jnp.asarray(x)
    return jnp.moveaxis(x, tuple(range(core)), tuple(range(x.ndim - core, x.ndim)))


def spd_batch(batch: tuple[int, ...], n: int, seed: int) -> np.ndarray:
    """``[*B, n, n]`` random SPD matrices (different scales)."""
    count = math.prod(batch)
    mats = [random_spd(n, seed + i, scale=0.5 + i) for i in range(count)]
    return np.stack(mats).reshape(*batch, n, n)


def ladder_batch() -> np.ndarray:
    """``[3, 3, 3]``: [SPD (no jitter), rank one (jitter), not PD (fallback rung)]."""
    return np.stack([random_spd(3, seed=10), RANK_ONE, NOT_PD])


def means(batch: tuple[int, ...], n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((*batch, n))


def assert_close(actual, expected, **tol):
    np.testing.assert_allclose(np.asarray(actual), np.asarray(expected), **(tol or TOL))


# --- matrix helpers -------------------------------------------------------------------------


def test_matrix_helpers_match_numpy_over_two_batch_axes():
    """transpose/symmetrize/matmul/bl.matvec over *B = (2, 3) against NumPy's batch-first
    ``swapaxes`` / ``@``, moved back with ``moveaxis``."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((2, 3, 3, 4)), rng.standard_normal((2, 3, 4, 2))
    x = rng.standard_normal((2, 3, 4))
    abl, bbl, xbl = to_bl(a, 2), to_bl(b, 2), to_bl(x, 1)
    assert_close(from_bl(bl.transpose(abl), 2), np.swapaxes(a, -1, -2))
    sq = a[..., :3]
    assert_close(from_bl(bl.symmetrize(to_bl(sq, 2)), 2), 0.5 * (sq + np.swapaxes(sq, -1, -2)))
    assert_close(from_bl(bl.matmul(abl, bbl), 2), a @ b)
    assert_close(from_bl(bl.matvec(abl, xbl), 1), np.einsum("...ij,...j->...i", a, x))


def test_triangular_solves_match_numpy():
    """bl.solve_lower, bl.solve_upper_t and bl.cho_solve against np.linalg.solve, for a
    vector and a matrix right-hand side."""
    cov = spd_batch((4,), 3, seed=1)
    L = np.linalg.cholesky(cov)
    rng = np.random.default_rng(2)
    for rhs in (rng.standard_normal((4, 3, 1)), rng.standard_normal((4, 3, 2))):
        core = 1 if rhs.shape[-1] == 1 else 2
        b = rhs[..., 0] if core == 1 else rhs
        bbl, Lbl = to_bl(b, core), to_bl(L, 2)
        ref_lower = np.linalg.solve(L, rhs)
        ref_upper = np.linalg.solve(np.swapaxes(L, -1, -2), rhs)
        ref_cho = np.linalg.solve(cov, rhs)
        if core == 1:
            ref_lower, ref_upper, ref_cho = ref_lower[..., 0], ref_upper[..., 0], ref_cho[..., 0]
        assert_close(from_bl(bl.solve_lower(Lbl, bbl), core), ref_lower)
        assert_close(from_bl(bl.solve_upper_t(Lbl, bbl), core), ref_upper)
        assert_close(from_bl(bl.cho_solve(Lbl, bbl), core), ref_cho)


# --- Cholesky -------------------------------------------------------------------------------


def assert_cholesky_equal(res_bl, res_ref, **tol):
    """A batch-last CholeskyResult against a batch-first one, element by element."""
    assert_close(from_bl(res_bl.factor, 2), res_ref.factor, **tol)
    assert_close(res_bl.jitter, res_ref.jitter, **tol)
    np.testing.assert_array_equal(np.asarray(res_bl.ok), np.asarray(res_ref.ok))


@pytest.mark.parametrize(
    ("batch", "n"),
    [((4,), 3), ((2, 3), 2), ((3,), bl.MAX_UNROLLED + 1)],
    ids=["B4-n3", "B2x3-n2", "B3-lapack"],
)
def test_cholesky_bl_matches_vmap_on_spd(batch, n):
    """SPD batch: the factor, jitter (0) and ok (True) of vmap(cholesky); also the LAPACK
    branch for n > bl.MAX_UNROLLED, and two batch axes."""
    cov = spd_batch(batch, n, seed=3)
    res = bl.cholesky(to_bl(cov, 2))
    ref = vmap_n(cholesky, len(batch))(jnp.asarray(cov))
    assert res.factor.shape == (n, n, *batch) and res.ok.shape == batch
    assert_cholesky_equal(res, ref)
    assert np.all(np.asarray(res.ok)) and np.all(np.asarray(res.jitter) == 0.0)
    assert_close(from_bl(res.factor, 2), np.linalg.cholesky(cov))


@pytest.mark.parametrize("n_pad", [0, bl.MAX_UNROLLED + 1 - 3], ids=["unrolled", "lapack"])
@pytest.mark.parametrize("jitter", [(0.0, 1e-9, 1e-7, 1e-5), (0.0,)], ids=["ladder", "exact"])
def test_cholesky_bl_ladder_rungs_match_vmap(jitter, n_pad):
    """[SPD, rank one, not PD]: the batch-last ladder picks the same rung as vmap(cholesky)
    per element: jitter 0 / a small jitter / the Gershgorin fallback with ok False (with the
    exact-only ladder the rank-one matrix is flagged too). Padded with an identity block for
    the LAPACK branch (n > bl.MAX_UNROLLED)."""
    cov = ladder_batch()
    if n_pad:
        pad = np.zeros((3, 3 + n_pad, 3 + n_pad))
        pad[:, :3, :3] = cov
        pad[:, 3:, 3:] = np.eye(n_pad)
        cov = pad
    res = bl.cholesky(to_bl(cov, 2), jitter)
    ref = jax.vmap(lambda c: cholesky(c, jitter))(jnp.asarray(cov))
    ok, used = np.asarray(res.ok), np.asarray(res.jitter)
    np.testing.assert_array_equal(ok, np.asarray(ref.ok))
    assert_close(used, ref.jitter)
    factor, ref_factor = np.asarray(from_bl(res.factor, 2)), np.asarray(ref.factor)
    assert_close(factor[ok], ref_factor[ok], rtol=1e-8, atol=1e-10)
    # The fallback of NOT_PD with the exact-only ladder is cov + (1 + 10 eps s) I, singular
    # to ~1e-15: its last pivot is pure rounding, so the closed form and LAPACK agree on
    # L L^T (= cov + jitter I), not entrywise on L.
    rebuilt = factor @ np.swapaxes(factor, -1, -2)
    shifted = cov + used[:, None, None] * np.eye(cov.shape[-1])
    assert_close(rebuilt, shifted, rtol=1e-12, atol=1e-12)
    assert_close(rebuilt, ref_factor @ np.swapaxes(ref_factor, -1, -2), rtol=1e-12, atol=1e-12)
    if len(jitter) > 1:
        np.testing.assert_array_equal(ok, [True, True, False])
        assert used[0] == 0.0 and 0.0 < used[1] <= 1e-9 * np.trace(cov[1]) / cov.shape[-1]
    else:
        np.testing.assert_array_equal(ok, [True, False, False])
    assert used[2] > 1.0  # the Gershgorin shift (>= 1 for NOT_PD)
    assert np.all(np.isfinite(np.asarray(res.factor)))  # finite fallback, never NaN


def test_cholesky_bl_failure_contract_element_by_element():
    """The unbatched contract (linalg docstring): eagerly, elements 0 and 1 factorise with the
    batch-last jitter and the not-PD element raises ValueError; under jax.jit it is flagged
    with the batch-last fallback. bl.cholesky itself never raises, eagerly or under jit, and
    returns the same result both ways."""
    cov = ladder_batch()
    res = bl.cholesky(to_bl(cov, 2))  # eager in fast mode: no raise
    with jax.disable_jit(False):
        jres = jax.jit(bl.cholesky)(to_bl(cov, 2))
        jit_ref = jax.jit(cholesky)(jnp.asarray(cov[2]))
    assert_close(jres.factor, res.factor)
    assert_close(jres.jitter, res.jitter)
    np.testing.assert_array_equal(np.asarray(jres.ok), np.asarray(res.ok))
    for i in range(2):
        one = cholesky(jnp.asarray(cov[i]))
        assert bool(one.ok) and bool(res.ok[i])
        assert_close(res.factor[..., i], one.factor, rtol=1e-8, atol=1e-10)
        assert_close(res.jitter[i], one.jitter)
    with jax.disable_jit(True), pytest.raises(ValueError, match="not positive definite"):
        cholesky(jnp.asarray(cov[2]))
    assert not bool(jit_ref.ok) and not bool(res.ok[2])
    assert_close(res.factor[..., 2], jit_ref.factor, rtol=1e-8, atol=1e-10)
    assert_close(res.jitter[2], jit_ref.jitter)


def test_cholesky_bl_rejects_bad_shapes_and_empty_ladders():
    """The same argument checks as the unbatched cholesky."""
    with pytest.raises(ValueError, match=r"\[n, n, \*B\]"):
        bl.cholesky(jnp.zeros((3, 2, 4)))
    with pytest.raises(ValueError, match="at least one level"):
        bl.cholesky(jnp.zeros((2, 2, 4)), jitter=())


def _np_cholesky_fd(cov: np.ndarray, dcov: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central difference of np.linalg.cholesky(sym(cov)) along dcov, per batch element."""

    def f(m):
        return np.linalg.cholesky(0.5 * (m + np.swapaxes(m, -1, -2)))

    return (f(cov + h * dcov) - f(cov - h * dcov)) / (2 * h)


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
def test_cholesky_bl_jvp_matches_vmap_and_finite_differences():
    """jax.jvp through bl.cholesky (custom JVP) equals jax.jvp through vmap(cholesky), and
    both equal central finite differences of np.linalg.cholesky, over *B = (2, 3); the
    tangent is not symmetric (both symmetrise first)."""
    cov = spd_batch((2, 3), 3, seed=5)
    dcov = np.random.default_rng(6).standard_normal(cov.shape)
    _, t_bl = jax.jvp(lambda c: bl.cholesky(c).factor, (to_bl(cov, 2),), (to_bl(dcov, 2),))
    _, t_ref = jax.jvp(
        lambda c: vmap_n(cholesky, 2)(c).factor, (jnp.asarray(cov),), (jnp.asarray(dcov),)
    )
    assert_close(from_bl(t_bl, 2), t_ref)
    assert_close(t_ref, _np_cholesky_fd(cov, dcov), rtol=1e-6, atol=1e-8)


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
def test_cholesky_bl_grad_matches_vmap_and_finite_differences():
    """jax.grad of sum(W * factor) through bl.cholesky equals it through vmap(cholesky) and
    central finite differences (entrywise), for B = 3."""
    cov = spd_batch((3,), 3, seed=7)
    w = np.random.default_rng(8).standard_normal(cov.shape)
    g_bl = jax.grad(lambda c: jnp.sum(to_bl(w, 2) * bl.cholesky(c).factor))(to_bl(cov, 2))
    g_ref = jax.grad(lambda c: jnp.sum(w * jax.vmap(cholesky)(c).factor))(jnp.asarray(cov))
    assert_close(from_bl(g_bl, 2), g_ref)
    fd = np.zeros_like(cov)
    for i in range(3):
        for j in range(3):
            e = np.zeros_like(cov)
            e[:, i, j] = 1.0
            fd[:, i, j] = np.sum(w * _np_cholesky_fd(cov, e), axis=(1, 2))
    assert_close(g_ref, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
def test_cholesky_bl_jvp_on_the_ladder_matches_vmap():
    """At the rank-one and not-PD elements (the loop body runs) the JVP still matches
    vmap(cholesky): the chosen jitter is a constant in both rules."""
    cov = ladder_batch()
    dcov = np.random.default_rng(9).standard_normal(cov.shape)
    p_bl, t_bl = jax.jvp(lambda c: bl.cholesky(c).factor, (to_bl(cov, 2),), (to_bl(dcov, 2),))
    p_ref, t_ref = jax.jvp(
        lambda c: jax.vmap(cholesky)(c).factor, (jnp.asarray(cov),), (jnp.asarray(dcov),)
    )
    assert_close(from_bl(p_bl, 2), p_ref, rtol=1e-8, atol=1e-10)
    # the rank-one element's tangent scales like 1 / sqrt(jitter): compare relatively
    assert_close(from_bl(t_bl, 2), t_ref, rtol=1e-5, atol=1e-8)
    assert np.all(np.isfinite(np.asarray(t_bl)))


# --- solves and conditionals ----------------------------------------------------------------


@pytest.mark.parametrize("k", [None, 2], ids=["vector", "matrix"])
@pytest.mark.parametrize("n", [3, bl.MAX_UNROLLED + 1], ids=["unrolled", "lapack"])
def test_psd_solve_bl_matches_vmap(k, n):
    """bl.psd_solve over [SPD, SPD, not PD] (NaN there, as vmap(psd_solve)), vector and
    matrix right-hand sides, closed form and LAPACK branch."""
    cov = spd_batch((3,), n, seed=11)
    cov[2, :2, :2] = [[1.0, 2.0], [2.0, 1.0]]
    cov[2, :2, 2:] = cov[2, 2:, :2] = 0.0
    rng = np.random.default_rng(12)
    b = rng.standard_normal((3, n) if k is None else (3, n, k))
    core = 1 if k is None else 2
    x = bl.psd_solve(to_bl(cov, 2), to_bl(b, core))
    ref = jax.vmap(psd_solve)(jnp.asarray(cov), jnp.asarray(b))
    assert_close(from_bl(x, core), ref)
    assert np.all(np.isnan(np.asarray(ref[2]))) and np.all(np.isfinite(np.asarray(ref[:2])))
    direct = np.linalg.solve(cov[:2], b[:2] if k else b[:2, :, None])
    assert_close(ref[:2], direct if k else direct[..., 0])


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
def test_psd_solve_bl_two_batch_axes_and_jitter():
    """*B = (2, 3) with one rank-one matrix (solved with jitter): equals vmap(vmap(psd_solve))
    to the conditioning of the jittered matrix."""
    cov = spd_batch((2, 3), 3, seed=13)
    cov[1, 2] = RANK_ONE
    b = means((2, 3), 3, seed=14)
    x = bl.psd_solve(to_bl(cov, 2), to_bl(b, 1))
    ref = vmap_n(psd_solve, 2)(jnp.asarray(cov), jnp.asarray(b))
    assert_close(from_bl(x, 1), ref, rtol=1e-6, atol=1e-9)
    assert np.all(np.isfinite(np.asarray(x)))


@pytest.mark.parametrize(
    ("batch", "given"), [((4,), (0,)), ((2, 3), (2, 0)), ((3,), (1, 2))], ids=str
)
@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
def test_linear_conditional_bl_matches_vmap(batch, given):
    """gain, offset and conditional covariance of vmap(linear_conditional), given indices in
    any order, one or two batch axes."""
    n = 3
    cov, mu = spd_batch(batch, n, seed=15), means(batch, n, seed=16)
    res = bl.linear_conditional(Gaussian(to_bl(mu, 1), to_bl(cov, 2)), given)
    ref = vmap_n(lambda m, c: linear_conditional(Gaussian(m, c), given), len(batch))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    assert_close(from_bl(res.gain, 2), ref.gain)
    assert_close(from_bl(res.offset, 1), ref.offset)
    assert_close(from_bl(res.cov, 2), ref.cov)


@pytest.mark.slow  # seconds of eager first-use compilation
def test_linear_conditional_bl_not_pd_given_block_is_nan_as_vmap():
    """A not-PD given block gives NaN in that element only, as vmap(linear_conditional)."""
    cov = ladder_batch()
    cov[0] = random_spd(3, seed=17)
    mu = means((3,), 3, seed=18)
    given = (0, 1)
    res = bl.linear_conditional(Gaussian(to_bl(mu, 1), to_bl(cov, 2)), given)
    ref = jax.vmap(lambda m, c: linear_conditional(Gaussian(m, c), given))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    gain, ref_gain = np.asarray(from_bl(res.gain, 2)), np.asarray(ref.gain)
    np.testing.assert_array_equal(np.isnan(gain), np.isnan(ref_gain))
    assert np.all(np.isnan(gain[2])) and np.all(np.isfinite(gain[:2]))
    assert_close(gain[:2], ref_gain[:2], rtol=1e-6, atol=1e-9)  # [1]: jittered rank one


# --- sigma points and propagation -----------------------------------------------------------


def f_det(x):
    """A smooth [3] -> [2] function."""
    return jnp.stack([jnp.sin(x[0]) + 0.5 * x[1] * x[2], jnp.cos(x[1] - x[2]) + 0.1 * x[0] ** 2])


def f_stoch(x):
    """A stochastic model: Gaussian(mean [2], cov [2, 2]) with an input-dependent cov."""
    s = 0.1 + 0.05 * jnp.tanh(x[0])
    return Gaussian(f_det(x), jnp.array([[s, 0.01], [0.01, 2 * s]]))


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
@pytest.mark.parametrize("batch", [(4,), (2, 3)], ids=["B4", "B2x3"])
@pytest.mark.parametrize("rule", NODE_RULES, ids=RULE_IDS[:2])
def test_sigma_points_bl_matches_vmap(rule, batch):
    """Points [p, n, *B], the weights and ok of vmap(sigma_points)."""
    cov, mu = spd_batch(batch, 3, seed=19), means(batch, 3, seed=20)
    sp = bl.sigma_points(Gaussian(to_bl(mu, 1), to_bl(cov, 2)), rule)
    ref = vmap_n(lambda m, c: sigma_points(Gaussian(m, c), rule), len(batch))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    assert_close(from_bl(sp.points, 2), ref.points)
    idx = (0,) * len(batch)
    assert_close(sp.mean_weights, ref.mean_weights[idx])
    assert_close(sp.cov_weights, ref.cov_weights[idx])
    np.testing.assert_array_equal(np.asarray(sp.ok), np.asarray(ref.ok))


@pytest.mark.parametrize("rule", NODE_RULES, ids=RULE_IDS[:2])
def test_sigma_points_bl_flags_the_bad_element_and_reuses_chol(rule):
    """[SPD, rank one, not PD]: ok = [True, True, False] as vmap(sigma_points), the points
    equal (fallback factor included), and passing chol= gives the same points."""
    cov, mu = ladder_batch(), means((3,), 3, seed=21)
    g = Gaussian(to_bl(mu, 1), to_bl(cov, 2))
    sp = bl.sigma_points(g, rule)
    ref = jax.vmap(lambda m, c: sigma_points(Gaussian(m, c), rule))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    np.testing.assert_array_equal(np.asarray(sp.ok), [True, True, False])
    np.testing.assert_array_equal(np.asarray(sp.ok), np.asarray(ref.ok))
    assert_close(from_bl(sp.points, 2), ref.points, rtol=1e-8, atol=1e-10)
    again = bl.sigma_points(g, rule, chol=bl.cholesky(g.cov))
    assert_close(again.points, sp.points, rtol=0, atol=0)


def test_sigma_points_bl_rejects_linearization_as_unbatched():
    """Linearization has no nodes: both raise the same ValueError."""
    cov, mu = spd_batch((3,), 3, seed=22), means((3,), 3, seed=23)
    with pytest.raises(ValueError, match="no nodes"):
        sigma_points(Gaussian(jnp.asarray(mu[0]), jnp.asarray(cov[0])), Linearization())
    with pytest.raises(ValueError, match="no nodes"):
        bl.sigma_points(Gaussian(to_bl(mu, 1), to_bl(cov, 2)), Linearization())


def assert_propagated_equal(res, ref, **tol):
    assert_close(from_bl(res.output.mean, 1), ref.output.mean, **tol)
    assert_close(from_bl(res.output.cov, 2), ref.output.cov, **tol)
    assert_close(from_bl(res.cross_cov, 2), ref.cross_cov, **tol)
    np.testing.assert_array_equal(np.asarray(res.ok), np.asarray(ref.ok))


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
@pytest.mark.parametrize("f", [f_det, f_stoch], ids=["deterministic", "stochastic"])
@pytest.mark.parametrize("batch", [(4,), (2, 3)], ids=["B4", "B2x3"])
@pytest.mark.parametrize("rule", RULES, ids=RULE_IDS)
def test_propagate_bl_matches_vmap(rule, batch, f):
    """Output mean [m, *B], cov [m, m, *B], cross-covariance [n, m, *B] and ok of
    vmap(propagate), for each rule, a deterministic and a stochastic f, *B = (4,), (2, 3)."""
    cov, mu = spd_batch(batch, 3, seed=24), means(batch, 3, seed=25)
    res = bl.propagate(f, Gaussian(to_bl(mu, 1), to_bl(cov, 2)), rule)
    ref = vmap_n(lambda m, c: propagate(f, Gaussian(m, c), rule), len(batch))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    assert_propagated_equal(res, ref)
    assert np.all(np.asarray(res.ok))


@pytest.mark.parametrize("rule", RULES, ids=RULE_IDS)
def test_propagate_bl_flags_a_not_pd_input_as_vmap(rule):
    """Every rule on [SPD, rank one, not PD]: ok = [True, True, False] as vmap(propagate), the
    moments equal (the not-PD element's from the fallback factor), and for the node rules
    points= gives the same result. (Linearization factorises the input covariance only to
    check it, as the unbatched propagate does.)"""
    cov, mu = ladder_batch(), means((3,), 3, seed=26)
    g = Gaussian(to_bl(mu, 1), to_bl(cov, 2))
    res = bl.propagate(f_det, g, rule)
    ref = jax.vmap(lambda m, c: propagate(f_det, Gaussian(m, c), rule))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    assert_propagated_equal(res, ref, rtol=1e-7, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(res.ok), [True, True, False])
    if not isinstance(rule, Linearization):
        again = bl.propagate(f_det, g, rule, points=bl.sigma_points(g, rule))
        assert_close(again.output.mean, res.output.mean, rtol=0, atol=0)


@pytest.mark.parametrize("rule", RULES, ids=RULE_IDS)
def test_propagate_bl_flags_a_non_finite_output_as_vmap(rule):
    """An f that returns NaN for one element of the batch (a state with x[0] > 10): ok is
    False there only, as vmap(propagate) flags it (no silent NaN)."""

    def f_nan(x):
        return jnp.where(x[0] > 10.0, jnp.nan, 1.0) * f_det(x)

    cov, mu = spd_batch((3,), 3, seed=30), means((3,), 3, seed=31)
    mu[1, 0] = 50.0
    res = bl.propagate(f_nan, Gaussian(to_bl(mu, 1), to_bl(cov, 2)), rule)
    ref = jax.vmap(lambda m, c: propagate(f_nan, Gaussian(m, c), rule))(
        jnp.asarray(mu), jnp.asarray(cov)
    )
    np.testing.assert_array_equal(np.asarray(ref.ok), [True, False, True])
    np.testing.assert_array_equal(np.asarray(res.ok), np.asarray(ref.ok))
    if not isinstance(rule, Linearization):  # the caller's opt-out (I2C checks downstream)
        unchecked = bl.propagate(f_nan, Gaussian(to_bl(mu, 1), to_bl(cov, 2)), rule,
                                 check_finite=False)  # fmt: skip
        np.testing.assert_array_equal(np.asarray(unchecked.ok), [True, True, True])
        assert not np.all(np.isfinite(np.asarray(unchecked.output.mean)[:, 1]))


# --- nudge ----------------------------------------------------------------------------------


def smooth_cost(z):
    """A smooth, non-quadratic cost [3] -> []."""
    return 0.5 * jnp.sum((z - jnp.array([0.5, -0.3, 0.2])) ** 2) + 0.3 * jnp.cos(z[0] + z[2])


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
@pytest.mark.parametrize("batch", [(4,), (2, 3)], ids=["B4", "B2x3"])
@pytest.mark.parametrize("rule", NODE_RULES, ids=RULE_IDS[:2])
def test_nudge_bl_matches_vmap(rule, batch):
    """Posterior mean/cov, ESS, log Z and ok of vmap(nudge), a different alpha per element
    (0 included: the ESS is then 1 / sum w_i^2)."""
    cov, mu = spd_batch(batch, 3, seed=27), means(batch, 3, seed=28)
    alpha = np.array([0.0, 0.5, 2.0, 8.0, 1.0, 3.0])[: math.prod(batch)].reshape(batch)
    res = bl.nudge(smooth_cost, Gaussian(to_bl(mu, 1), to_bl(cov, 2)), jnp.asarray(alpha), rule)
    ref = vmap_n(lambda m, c, a: nudge(smooth_cost, Gaussian(m, c), a, rule), len(batch))(
        jnp.asarray(mu), jnp.asarray(cov), jnp.asarray(alpha)
    )
    assert_close(from_bl(res.posterior.mean, 1), ref.posterior.mean)
    assert_close(from_bl(res.posterior.cov, 2), ref.posterior.cov)
    assert_close(res.ess, ref.ess)
    assert_close(res.log_normalizer, ref.log_normalizer)
    np.testing.assert_array_equal(np.asarray(res.ok), np.asarray(ref.ok))
    assert res.ess.shape == batch and np.all(np.asarray(res.ok))
    cov_bl = np.asarray(res.posterior.cov)
    np.testing.assert_array_equal(cov_bl, np.swapaxes(cov_bl, 0, 1))  # exactly symmetric
    # alpha = 0 (the first element): the ESS of the prior weights
    wm = np.asarray(bl.sigma_points(Gaussian(to_bl(mu, 1), to_bl(cov, 2)), rule).mean_weights)
    assert float(np.asarray(res.ess).reshape(-1)[0]) == pytest.approx(1 / np.sum(wm**2))


@pytest.mark.parametrize("rule", NODE_RULES, ids=RULE_IDS[:2])
def test_nudge_bl_flags_a_not_pd_prior_as_vmap(rule):
    """[SPD, rank one, not PD] priors: ok = [True, True, False] as vmap(nudge), never raised;
    the moments agree (the flagged one from the fallback nodes)."""
    cov, mu = ladder_batch(), means((3,), 3, seed=29)
    alpha = jnp.array([1.0, 0.5, 2.0])
    res = bl.nudge(smooth_cost, Gaussian(to_bl(mu, 1), to_bl(cov, 2)), alpha, rule)
    ref = jax.vmap(lambda m, c, a: nudge(smooth_cost, Gaussian(m, c), a, rule))(
        jnp.asarray(mu), jnp.asarray(cov), alpha
    )
    np.testing.assert_array_equal(np.asarray(res.ok), [True, True, False])
    np.testing.assert_array_equal(np.asarray(res.ok), np.asarray(ref.ok))
    assert_close(from_bl(res.posterior.mean, 1), ref.posterior.mean, rtol=1e-7, atol=1e-9)
    assert_close(from_bl(res.posterior.cov, 2), ref.posterior.cov, rtol=1e-6, atol=1e-9)
    assert_close(res.ess, ref.ess, rtol=1e-7)


def test_nudge_bl_rejects_linearization_as_unbatched():
    """Both need a node rule."""
    cov, mu = spd_batch((3,), 3, seed=30), means((3,), 3, seed=31)
    with pytest.raises(ValueError, match="node rule"):
        nudge(smooth_cost, Gaussian(jnp.asarray(mu[0]), jnp.asarray(cov[0])), 1.0, Linearization())
    with pytest.raises(ValueError, match="node rule"):
        bl.nudge(smooth_cost, Gaussian(to_bl(mu, 1), to_bl(cov, 2)), jnp.ones(3), Linearization())


# --- bl.map_batch / bl.map_points / bl.weighted_cov -----------------------------------------------


def test_map_bl_matches_vmap_with_a_pytree_output():
    """bl.map_batch over x [n, 2, 3] equals vmap(vmap(f)) for an f returning a Gaussian."""
    x = means((2, 3), 3, seed=32)
    out = bl.map_batch(f_stoch, to_bl(x, 1))
    ref = vmap_n(f_stoch, 2)(jnp.asarray(x))
    assert_close(from_bl(out.mean, 1), ref.mean)
    assert_close(from_bl(out.cov, 2), ref.cov)


@pytest.mark.slow  # the full grid in the jit suite; the fast suite keeps one case a kernel
@pytest.mark.parametrize("size", ["small", "large"])
def test_map_points_bl_matches_vmap(size):
    """bl.map_points over nodes [p, n, *B] equals vmap over nodes and batch, both below and
    above bl.MIN_ELEMENTS_COMPUTED_ONCE (the lax.cond branch)."""
    p, n = 7, 3
    b = 2 if size == "small" else bl.MIN_ELEMENTS_COMPUTED_ONCE // (p * n) + 1
    pts = np.random.default_rng(33).standard_normal((b, p, n))
    assert (pts.size >= bl.MIN_ELEMENTS_COMPUTED_ONCE) == (size == "large")
    out = bl.map_points(f_det, jnp.moveaxis(jnp.asarray(pts), 0, -1))  # [p, n, b]
    ref = vmap_n(f_det, 2)(jnp.asarray(pts))  # [b, p, m]
    assert_close(jnp.moveaxis(out, -1, 0), ref)


@pytest.mark.parametrize("per_element", [False, True], ids=["w[p]", "w[p,*B]"])
def test_weighted_cov_bl_matches_einsum(per_element):
    """sum_p w[p] d[p] d[p]^T against NumPy einsum, weights shared or per element, *B = (2, 3);
    the result is exactly symmetric."""
    rng = np.random.default_rng(34)
    d = rng.standard_normal((5, 3, 2, 3))
    w = rng.uniform(0.1, 1.0, (5, 2, 3) if per_element else (5,))
    ref = np.einsum("pi...,pj...,p...->ij...", d, d, w if per_element else w[:, None, None])
    out = np.asarray(bl.weighted_cov(jnp.asarray(w), jnp.asarray(d)))
    assert_close(out, ref)
    np.testing.assert_array_equal(out, np.swapaxes(out, 0, 1))
