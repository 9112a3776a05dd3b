"""Tests of the time-varying linear Gaussian controllers (:mod:`jmbrl.control.controllers`).

References, computed in the tests with NumPy (float64) and never with jmbrl code:

* ``mean`` / ``act``: explicit loops ``u[b] = K_t x[b] + k_t`` over every batch index, with
  ``t`` clipped to ``[0, T - 1]`` by hand;
* sampling: the Monte Carlo mean and covariance of 20000 draws vs ``K_t x + k_t`` and
  ``cov_t``, with tolerances from their standard errors (``sqrt(S_ii / N)`` for the mean,
  ``sqrt((S_ii S_jj + S_ij^2) / N)`` for a Gaussian covariance entry);
* ``open_loop``: ``K = 0`` and ``k_t = K_t mu_t + k_t`` in NumPy;
* action bounds: ``np.clip(K_t x + k_t, low_t, high_t)`` for the mean (and ``open_loop``), a
  draw is the clipped mean plus ``L_t eps`` (not clipped);
* ``as_policy``: a NumPy loop ``x_{t+1} = A x_t + B u_t`` vs
  :func:`jmbrl.envs.rollout.rollout_dynamics` (for the stochastic policy the same step keys and
  ``np.linalg.cholesky(cov_t)``);
* pytree use: per-controller calls vs ``jax.vmap`` over a stack and ``jax.tree.map`` indexing;
* ``constant_controller``: ``np.broadcast_to`` / ``c * np.eye(m)`` by hand.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.control.controllers import TVLGC, constant_controller
from jmbrl.envs.rollout import rollout_dynamics

T, M, N = 5, 2, 3  # horizon, action and state dimensions


def random_spd(n: int, rng: np.random.Generator) -> np.ndarray:
    b = rng.standard_normal((n, n))
    return b @ b.T / n + 0.3 * np.eye(n)


def random_controller(seed: int = 0, horizon: int = T, dtype=None) -> TVLGC:
    rng = np.random.default_rng(seed)
    dtype = dtype or jnp.result_type(float)
    K = rng.standard_normal((horizon, M, N))
    k = rng.standard_normal((horizon, M))
    cov = np.stack([random_spd(M, rng) for _ in range(horizon)])
    return TVLGC(jnp.asarray(K, dtype), jnp.asarray(k, dtype), jnp.asarray(cov, dtype))


def np_mean(ctrl: TVLGC, t: int, x: np.ndarray) -> np.ndarray:
    """``K_t x + k_t`` by explicit loops over the batch indices (``t`` clipped by hand)."""
    K, k = np.asarray(ctrl.K, np.float64), np.asarray(ctrl.k, np.float64)
    t = min(max(t, 0), K.shape[0] - 1)
    x = np.asarray(x, np.float64)
    out = np.empty(x.shape[:-1] + (K.shape[1],))
    for idx in np.ndindex(*x.shape[:-1]):
        for i in range(K.shape[1]):
            out[idx + (i,)] = sum(K[t, i, j] * x[idx + (j,)] for j in range(K.shape[2])) + k[t, i]
    return out


# --------------------------------------------------------------------------------------------
# mean / act


@pytest.mark.x64
@pytest.mark.parametrize("batch", [(), (4,), (3, 2)], ids=["n", "Bn", "B1B2n"])
def test_mean_and_act_shapes(batch):
    """Reference: NumPy loops u = K_t x + k_t for x of shape [n], [B, n], [B1, B2, n]."""
    ctrl = random_controller(1)
    x = np.random.default_rng(2).standard_normal(batch + (N,))
    for t in range(T):
        u = ctrl.mean(t, jnp.asarray(x))
        assert u.shape == batch + (M,)
        np.testing.assert_allclose(u, np_mean(ctrl, t, x), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(ctrl.act(t, jnp.asarray(x)), u)  # no key: the mean
        np.testing.assert_array_equal(ctrl.act(jnp.asarray(t), jnp.asarray(x), None), u)
    assert ctrl.horizon == T


@pytest.mark.x64
def test_time_is_clipped_to_horizon():
    """Reference: NumPy mean with t clipped by hand: t >= T uses step T - 1, t < 0 step 0,
    also for a traced t under jax.jit and for the covariance of act() with a key."""
    ctrl = random_controller(3)
    x = np.random.default_rng(4).standard_normal((2, N))
    for t, used in [(T, T - 1), (T + 7, T - 1), (-1, 0), (-5, 0)]:
        np.testing.assert_allclose(ctrl.mean(t, x), np_mean(ctrl, used, x), rtol=1e-12)
        np.testing.assert_allclose(
            jax.jit(ctrl.mean)(jnp.asarray(t), x), np_mean(ctrl, used, x), rtol=1e-12
        )
    key = jax.random.key(0)
    np.testing.assert_array_equal(ctrl.act(T + 3, x, key), ctrl.act(T - 1, x, key))
    np.testing.assert_array_equal(ctrl.act(-2, x, key), ctrl.act(0, x, key))


@pytest.mark.x64
@pytest.mark.parametrize("t", [0, 3])
def test_act_samples_match_mean_and_covariance(t):
    """Reference: Monte Carlo mean / covariance of 20000 draws vs K_t x + k_t and cov_t, within
    5 standard errors (sqrt(S_ii / N), sqrt((S_ii S_jj + S_ij^2) / N))."""
    n_draws = 20000
    ctrl = random_controller(5)
    rng = np.random.default_rng(6)
    x = rng.standard_normal(N)
    xs = np.broadcast_to(x, (n_draws, N))
    u = np.asarray(ctrl.act(t, jnp.asarray(xs), jax.random.key(7)))
    assert u.shape == (n_draws, M)
    mean, cov = np_mean(ctrl, t, x), np.asarray(ctrl.cov[t])
    se_mean = np.sqrt(np.diag(cov) / n_draws)
    np.testing.assert_array_less(np.abs(u.mean(axis=0) - mean), 5 * se_mean)
    se_cov = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov**2) / n_draws)
    np.testing.assert_array_less(np.abs(np.cov(u, rowvar=False) - cov), 5 * se_cov)

    # different states in one call: the residuals u - (K_t x_b + k_t) have covariance cov_t
    xb = rng.standard_normal((n_draws, N))
    ub = np.asarray(ctrl.act(t, jnp.asarray(xb), jax.random.key(8)))
    resid = ub - xb @ np.asarray(ctrl.K[t]).T - np.asarray(ctrl.k[t])
    # the vectorised residuals agree with the loop reference on the first rows
    np.testing.assert_allclose(ub[:50] - np_mean(ctrl, t, xb[:50]), resid[:50], atol=1e-12)
    np.testing.assert_array_less(np.abs(resid.mean(axis=0)), 5 * se_mean)
    np.testing.assert_array_less(np.abs(np.cov(resid, rowvar=False) - cov), 5 * se_cov)


@pytest.mark.x64
def test_act_batched_draws_are_independent_of_batch_shape():
    """Reference: a [B1, B2, n] batch draws the same noise as the flat [B1 B2, n] batch, and the
    noise is L eps with L = np.linalg.cholesky(cov_t), eps = jax.random.normal(key, [.., m])."""
    ctrl = random_controller(9)
    x = np.random.default_rng(10).standard_normal((3, 4, N))
    key = jax.random.key(11)
    u = np.asarray(ctrl.act(2, jnp.asarray(x), key))
    assert u.shape == (3, 4, M)
    eps = np.asarray(jax.random.normal(key, (3, 4, M), jnp.float64))
    chol = np.linalg.cholesky(np.asarray(ctrl.cov[2]))
    expected = np_mean(ctrl, 2, x) + eps @ chol.T
    np.testing.assert_allclose(u, expected, rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------------------------
# open_loop


@pytest.mark.x64
def test_open_loop():
    """Reference: NumPy K = 0 and k_t = K_t mu_t + k_t; covariances unchanged; its mean at any
    state is the closed-loop mean at mu_t."""
    ctrl = random_controller(12)
    mu = np.random.default_rng(13).standard_normal((T, N))
    ol = ctrl.open_loop(jnp.asarray(mu))
    assert isinstance(ol, TVLGC)
    np.testing.assert_array_equal(ol.K, np.zeros((T, M, N)))
    K, k = np.asarray(ctrl.K), np.asarray(ctrl.k)
    expected = np.stack([K[t] @ mu[t] + k[t] for t in range(T)])
    np.testing.assert_allclose(ol.k, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(ol.cov, ctrl.cov)
    assert ol.low is None and ol.high is None
    other = np.random.default_rng(14).standard_normal(N)
    for t in range(T):
        np.testing.assert_allclose(ol.mean(t, other), np_mean(ctrl, t, mu[t]), rtol=1e-12)


# --------------------------------------------------------------------------------------------
# as_policy in rollout_dynamics

A = np.array([[1.0, 0.1, 0.0], [0.0, 0.9, 0.2], [0.05, 0.0, 0.95]])
B = np.array([[0.0, 0.1], [0.1, 0.0], [0.05, 0.05]])


def linear_dynamics(x, u):
    return jnp.asarray(A) @ x + jnp.asarray(B) @ u


def quadratic_cost(x, u):
    return x @ x + 0.1 * u @ u


@pytest.mark.x64
def test_as_policy_in_rollout_dynamics():
    """Reference: a NumPy loop u_t = K_min(t,T-1) x_t + k_t, x_{t+1} = A x_t + B u_t, reward
    -(x^T x + 0.1 u^T u), over a horizon longer than the controller's (clipped steps)."""
    ctrl = random_controller(15)
    x0 = np.array([0.5, -1.0, 0.3])
    horizon = T + 3
    traj = rollout_dynamics(
        linear_dynamics, ctrl.as_policy(), jnp.asarray(x0), jax.random.key(0), horizon,
        cost=quadratic_cost,
    )  # fmt: skip
    xs, us, rs = [x0], [], []
    for t in range(horizon):
        u = np_mean(ctrl, t, xs[-1])
        rs.append(-(xs[-1] @ xs[-1] + 0.1 * u @ u))
        us.append(u)
        xs.append(A @ xs[-1] + B @ u)
    np.testing.assert_allclose(traj.states, np.stack(xs), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(traj.actions, np.stack(us), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(traj.rewards, np.array(rs), rtol=1e-12, atol=1e-12)

    # the same under jax.jit (traced t inside the scan)
    jitted = jax.jit(
        lambda x: rollout_dynamics(linear_dynamics, ctrl.as_policy(), x, jax.random.key(0), horizon)
    )(jnp.asarray(x0))
    np.testing.assert_allclose(jitted.states, np.stack(xs), rtol=1e-12, atol=1e-12)


@pytest.mark.x64
def test_stochastic_policy_in_rollout_dynamics():
    """Reference: a NumPy loop with u_t = K_t x_t + k_t + L_t eps_t, L_t =
    np.linalg.cholesky(cov_t), eps_t = jax.random.normal of the roll-out's policy keys."""
    ctrl = random_controller(16)
    x0 = np.array([0.2, 0.1, -0.4])
    key = jax.random.key(3)
    traj = rollout_dynamics(linear_dynamics, ctrl.as_policy(False), jnp.asarray(x0), key, T)
    key_policy = jax.random.split(key)[1]  # the roll-outs' key scheme (rollout_model)
    xs, us = [x0], []
    for t in range(T):
        eps = np.asarray(jax.random.normal(jax.random.fold_in(key_policy, t), (M,), jnp.float64))
        u = np_mean(ctrl, t, xs[-1]) + np.linalg.cholesky(np.asarray(ctrl.cov[t])) @ eps
        us.append(u)
        xs.append(A @ xs[-1] + B @ u)
    np.testing.assert_allclose(traj.actions, np.stack(us), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(traj.states, np.stack(xs), rtol=1e-10, atol=1e-10)
    deterministic = rollout_dynamics(linear_dynamics, ctrl.as_policy(), jnp.asarray(x0), key, T)
    assert not np.allclose(deterministic.actions, traj.actions)


def test_as_policy_float32_dtypes():
    """Reference: the NumPy loop in float64 (float32 tolerance); actions and states stay float32."""
    ctrl = random_controller(17)
    x0 = np.array([0.5, -1.0, 0.3])
    traj = rollout_dynamics(
        linear_dynamics, ctrl.as_policy(), jnp.asarray(x0, jnp.float32), jax.random.key(0), T
    )
    assert traj.states.dtype == jnp.float32 and traj.actions.dtype == jnp.float32
    xs = [x0]
    for t in range(T):
        xs.append(A @ xs[-1] + B @ np_mean(ctrl, t, xs[-1]))
    np.testing.assert_allclose(traj.states, np.stack(xs), rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------------
# action bounds (low / high)


@pytest.mark.x64
def test_action_bounds_clip_the_mean_not_the_draws():
    """Reference: NumPy clip(K_t x + k_t, low_t, high_t) for the mean (only low, only high, both,
    infinite bounds = none); a draw is that clipped mean + L_t eps, not clipped; open_loop's
    k_t = clip(K_t mu_t + k_t, low_t, high_t)."""
    base = random_controller(40)
    rng = np.random.default_rng(41)
    low = -np.abs(rng.uniform(0.1, 0.8, size=(T, M)))
    high = np.abs(rng.uniform(0.1, 0.8, size=(T, M)))
    x = 2.0 * rng.standard_normal((6, N))  # large: most means saturate
    cases = [(low, high), (low, None), (None, high), (np.full((T, M), -np.inf), None)]
    for lo, hi in cases:
        ctrl = base._replace(
            low=None if lo is None else jnp.asarray(lo),
            high=None if hi is None else jnp.asarray(hi),
        )
        for t in (0, 2, T + 2):
            tc = min(t, T - 1)
            expected = np_mean(base, t, x)
            if lo is not None:
                expected = np.maximum(expected, lo[tc])
            if hi is not None:
                expected = np.minimum(expected, hi[tc])
            np.testing.assert_allclose(ctrl.mean(t, jnp.asarray(x)), expected, rtol=1e-12)
            np.testing.assert_array_equal(ctrl.act(t, jnp.asarray(x)), ctrl.mean(t, x))
    ctrl = base._replace(low=jnp.asarray(low), high=jnp.asarray(high))
    clipped = np.clip(np_mean(base, 1, x), low[1], high[1])
    assert np.any(clipped != np_mean(base, 1, x))  # the bounds are active

    key = jax.random.key(42)
    eps = np.asarray(jax.random.normal(key, (6, M), jnp.float64))
    draw = clipped + eps @ np.linalg.cholesky(np.asarray(base.cov[1])).T
    np.testing.assert_allclose(ctrl.act(1, jnp.asarray(x), key), draw, rtol=1e-10, atol=1e-10)
    assert np.any(draw > high[1]) or np.any(draw < low[1])  # draws leave the bounds

    mu = 2.0 * rng.standard_normal((T, N))
    ol = ctrl.open_loop(jnp.asarray(mu))
    K, k = np.asarray(base.K), np.asarray(base.k)
    expected = np.stack([np.clip(K[t] @ mu[t] + k[t], low[t], high[t]) for t in range(T)])
    np.testing.assert_allclose(ol.k, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(ol.K, np.zeros((T, M, N)))
    np.testing.assert_array_equal(ol.low, low)
    np.testing.assert_array_equal(ol.high, high)

    # bounded controllers stack, vmap and index like the unbounded ones
    ctrls = [ctrl, ctrl._replace(k=ctrl.k + 0.3)]
    stack = jax.tree.map(lambda *a: jnp.stack(a), *ctrls)
    u = jax.vmap(lambda c, x: c.mean(1, x))(stack, jnp.asarray(x[:2]))
    for i, c in enumerate(ctrls):
        np.testing.assert_allclose(u[i], c.mean(1, jnp.asarray(x[i])), rtol=1e-12)
        np.testing.assert_array_equal(jax.tree.map(lambda a, i=i: a[i], stack).low, low)


# --------------------------------------------------------------------------------------------
# pytree: vmap and indexing


@pytest.mark.x64
@pytest.mark.slow
def test_tvlgc_is_a_vmappable_pytree():
    """Reference: per-controller NumPy means vs jax.vmap over a stack of 5 controllers (and
    states), jax.tree.map indexing gives back each controller, jit takes it as an argument."""
    ctrls = [random_controller(20 + i) for i in range(5)]
    stack = jax.tree.map(lambda *a: jnp.stack(a), *ctrls)
    assert isinstance(stack, TVLGC)
    assert len(jax.tree.leaves(stack)) == 3
    assert stack.K.shape == (5, T, M, N) and stack.k.shape == (5, T, M)
    assert stack.cov.shape == (5, T, M, M) and stack.horizon == T
    for i, ctrl in enumerate(ctrls):
        picked = jax.tree.map(lambda a, i=i: a[i], stack)
        assert isinstance(picked, TVLGC)
        for name in ("K", "k", "cov"):
            np.testing.assert_array_equal(getattr(picked, name), getattr(ctrl, name))

    xs = np.random.default_rng(21).standard_normal((5, N))
    for t in (0, 2, T + 1):
        u = jax.vmap(lambda c, x, t=t: c.mean(t, x))(stack, jnp.asarray(xs))
        expected = np.stack([np_mean(c, t, x) for c, x in zip(ctrls, xs)])
        np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)

    # sampling under vmap over controllers and keys: each row as in the unbatched call
    keys = jax.random.split(jax.random.key(22), 5)
    u = jax.vmap(lambda c, x, k: c.act(1, x, k))(stack, jnp.asarray(xs), keys)
    for i, ctrl in enumerate(ctrls):
        np.testing.assert_allclose(u[i], ctrl.act(1, jnp.asarray(xs[i]), keys[i]), rtol=1e-12)

    # open_loop and as_policy under vmap; jit with a controller argument
    mus = np.random.default_rng(23).standard_normal((5, T, N))
    ol = jax.vmap(TVLGC.open_loop)(stack, jnp.asarray(mus))
    for i, ctrl in enumerate(ctrls):
        np.testing.assert_allclose(ol.k[i], ctrl.open_loop(jnp.asarray(mus[i])).k, rtol=1e-12)
    trajs = jax.vmap(
        lambda c, x: rollout_dynamics(linear_dynamics, c.as_policy(), x, jax.random.key(0), T)
    )(stack, jnp.asarray(xs))
    assert trajs.states.shape == (5, T + 1, N)
    first = rollout_dynamics(linear_dynamics, ctrls[0].as_policy(), xs[0], jax.random.key(0), T)
    np.testing.assert_allclose(trajs.states[0], first.states, rtol=1e-12, atol=1e-12)
    mean_at = jax.jit(lambda c, t, x: c.mean(t, x))
    np.testing.assert_allclose(mean_at(ctrls[2], 4, xs[2]), np_mean(ctrls[2], 4, xs[2]))


# --------------------------------------------------------------------------------------------
# constant_controller


@pytest.mark.x64
@pytest.mark.parametrize(
    "mean,cov",
    [
        (0.0, 1.0),
        (0.5, 2.0),
        (np.array([1.0, -2.0]), np.array([[2.0, 0.3], [0.3, 1.0]])),
        (np.arange(T * M, dtype=float).reshape(T, M), 0.25),
    ],
    ids=["defaults", "scalars", "vector_matrix", "per_step_mean"],
)
def test_constant_controller(mean, cov):
    """Reference: NumPy K = 0 [T, m, n], k = broadcast_to(mean, [T, m]), cov = c I or the matrix
    at every step; act() without a key ignores the state."""
    ctrl = constant_controller(T, N, M, mean=mean, cov=cov)
    assert ctrl.K.shape == (T, M, N) and ctrl.k.shape == (T, M) and ctrl.cov.shape == (T, M, M)
    assert ctrl.K.dtype == ctrl.k.dtype == ctrl.cov.dtype == jnp.float64
    np.testing.assert_array_equal(ctrl.K, np.zeros((T, M, N)))
    np.testing.assert_array_equal(ctrl.k, np.broadcast_to(mean, (T, M)))
    cov_np = cov * np.eye(M) if np.ndim(cov) == 0 else cov
    np.testing.assert_array_equal(ctrl.cov, np.broadcast_to(cov_np, (T, M, M)))
    x = np.random.default_rng(30).standard_normal((4, N))
    for t in range(T):
        np.testing.assert_array_equal(ctrl.act(t, x), np.broadcast_to(ctrl.k[t], (4, M)))


def test_constant_controller_dtype():
    """Reference: the requested dtype (default float32 without x64) on all three arrays."""
    ctrl = constant_controller(T, N, M)
    assert ctrl.K.dtype == ctrl.k.dtype == ctrl.cov.dtype == jnp.float32
    with jax.enable_x64(True):
        ctrl = constant_controller(T, N, M, dtype=jnp.float32)
        assert ctrl.K.dtype == ctrl.k.dtype == ctrl.cov.dtype == jnp.float32
        ctrl = constant_controller(T, N, M, dtype=np.dtype("float32"))
        assert ctrl.K.dtype == ctrl.k.dtype == ctrl.cov.dtype == jnp.float32


@pytest.mark.slow
def test_zero_covariance_draws_equal_the_mean():
    """Reference: N(mean, 0) is a point mass; a singular [[1, 1], [1, 1]] covariance gives
    draws whose difference of components is exactly 0 (they lie on its range)."""
    x = jnp.array([0.3, -0.2])
    ctrl = constant_controller(3, 2, 2, mean=1.0, cov=0.0)
    np.testing.assert_array_equal(np.asarray(ctrl.act(0, x, jax.random.key(0))), [1.0, 1.0])
    singular = constant_controller(3, 2, 2, mean=0.0, cov=jnp.ones((2, 2)))
    draws = jax.vmap(lambda k: singular.act(1, x, k))(jax.random.split(jax.random.key(1), 50))
    np.testing.assert_allclose(np.asarray(draws[:, 0] - draws[:, 1]), 0.0, atol=1e-6)
    assert float(jnp.std(draws[:, 0])) > 0.5
