"""Tests of the I2C temperature strategies (:mod:`jmbrl.control.temperature`).

References, all computed in the tests with NumPy / SciPy (float64) from the formulas of the
module docstring, never with jmbrl code:

* Polyak: ``sum_t E_t / sum_t max_p c_tp`` with ``E_t = sum_p w_p c_tp``;
* MaximumLikelihood: ``T / sum_t E_t``;
* KLConstrained: the mean per-step ``KL(pi_t || w)`` of ``pi_tp ∝ w_p exp(-alpha c_tp)``
  evaluated in NumPy at the returned ``alpha`` (it must equal ``epsilon``), and the root of
  ``KL(exp(s)) - epsilon`` in ``s = log alpha`` by ``scipy.optimize.brentq``; the bounds when
  ``epsilon`` is unreachable (the ``alpha -> inf`` limit ``mean_t -log w_{argmin_p c_tp}``);
* QuadraticModel: ``alpha clip((C_prev - C_post) / (2 (C_prev - C_policy)), 0.1, 10)``, factor 1
  when the denominator is 0;
* Annealing: ``alpha_i = start + (end - start) min(i / N, 1)^2``;
* Constant, the ``initial`` methods and :func:`temperature_from_name` by their definitions;
* batching / compilation: per-state eager calls vs ``jax.vmap`` over 5 states and ``jax.jit``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from jmbrl.control.temperature import (
    Annealing,
    Constant,
    KLConstrained,
    MaximumLikelihood,
    Polyak,
    QuadraticModel,
    TemperatureStats,
    temperature_from_name,
)

T, P = 8, 7  # horizon and nodes per step


def make_stats(
    seed: int = 0,
    horizon: int = T,
    nodes: int = P,
    iteration: int = 3,
    costs: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    dtype=None,
) -> TemperatureStats:
    """Random positive node costs, Dirichlet node weights and cumulative costs."""
    rng = np.random.default_rng(seed)
    if costs is None:
        costs = rng.gamma(2.0, 1.5, size=(horizon, nodes))
    if weights is None:
        weights = rng.dirichlet(np.full(costs.shape[-1], 2.0))
    dtype = dtype or jnp.result_type(float)
    return TemperatureStats(
        node_costs=jnp.asarray(costs, dtype),
        node_weights=jnp.asarray(weights, dtype),
        policy_cost=jnp.asarray(rng.uniform(5.0, 10.0), dtype),
        posterior_cost=jnp.asarray(rng.uniform(2.0, 5.0), dtype),
        prev_policy_cost=jnp.asarray(rng.uniform(10.0, 20.0), dtype),
        iteration=jnp.asarray(iteration, jnp.int32),
    )


def np_mean_kl(alpha: float, costs: np.ndarray, weights: np.ndarray) -> float:
    """Mean over t of ``KL(pi_t || w)``, ``pi_tp = w_p exp(-alpha c_tp) / Z_t`` (zero-weight
    nodes dropped)."""
    costs = np.asarray(costs, np.float64)
    weights = np.asarray(weights, np.float64)
    keep = weights > 0
    c, w = costs[:, keep], weights[keep]
    unnorm = w * np.exp(-alpha * (c - c.min(axis=1, keepdims=True)))  # shift for overflow
    pi = unnorm / unnorm.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(pi > 0, pi * np.log(pi / w), 0.0)
    return float(terms.sum(axis=1).mean())


def np_kl_limit(costs: np.ndarray, weights: np.ndarray) -> float:
    """The ``alpha -> inf`` limit of the mean KL: ``mean_t -log w_{argmin_p c_tp}`` (unique min)."""
    costs, weights = np.asarray(costs), np.asarray(weights)
    return float(np.mean(-np.log(weights[np.argmin(costs, axis=1)])))


def np_expected(stats: TemperatureStats) -> np.ndarray:
    return np.asarray(stats.node_costs, np.float64) @ np.asarray(stats.node_weights, np.float64)


# --------------------------------------------------------------------------------------------
# Polyak and MaximumLikelihood


@pytest.mark.x64
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polyak_matches_formula(seed):
    """Reference: NumPy sum_t sum_p w_p c_tp / sum_t max_p c_tp on random node costs."""
    stats = make_stats(seed)
    costs = np.asarray(stats.node_costs)
    expected = np_expected(stats).sum() / costs.max(axis=1).sum()
    assert 0.0 < expected <= 1.0
    alpha = Polyak().update(jnp.asarray(3.0), stats)
    assert alpha.shape == () and alpha.dtype == jnp.float64
    np.testing.assert_allclose(alpha, expected, rtol=1e-13)
    np.testing.assert_allclose(Polyak().initial(stats), expected, rtol=1e-13)


@pytest.mark.x64
def test_polyak_clipped_and_zero_costs_guarded():
    """Reference: the formula's value clipped to [min_alpha, max_alpha]; 0 / 0 gives min_alpha."""
    stats = make_stats(4)
    raw = np_expected(stats).sum() / np.asarray(stats.node_costs).max(axis=1).sum()
    np.testing.assert_allclose(Polyak(min_alpha=raw + 0.1).update(1.0, stats), raw + 0.1)
    np.testing.assert_allclose(Polyak(max_alpha=raw / 2).update(1.0, stats), raw / 2)
    zero = make_stats(4, costs=np.zeros((T, P)))
    alpha = Polyak(min_alpha=1e-3).update(1.0, zero)
    assert np.isfinite(alpha)
    np.testing.assert_allclose(alpha, 1e-3)


@pytest.mark.x64
@pytest.mark.parametrize("seed,horizon", [(0, 8), (1, 1), (2, 20)])
def test_maximum_likelihood_matches_formula(seed, horizon):
    """Reference: NumPy T / sum_t E_t (maximiser of prod_t alpha exp(-alpha E_t))."""
    stats = make_stats(seed, horizon=horizon)
    totals = np_expected(stats)
    expected = horizon / totals.sum()
    # the maximiser of the log-likelihood T log(alpha) - alpha sum E_t on a fine grid
    grid = expected * np.linspace(0.5, 1.5, 10001)
    assert abs(grid[np.argmax(horizon * np.log(grid) - grid * totals.sum())] - expected) < (
        1e-3 * expected
    )
    alpha = MaximumLikelihood().update(jnp.asarray(0.1), stats)
    np.testing.assert_allclose(alpha, expected, rtol=1e-13)
    np.testing.assert_allclose(MaximumLikelihood().initial(stats), expected, rtol=1e-13)


@pytest.mark.x64
def test_maximum_likelihood_clipped_and_zero_costs_guarded():
    """Reference: T / sum E_t clipped to the bounds; zero total cost gives max_alpha (finite)."""
    stats = make_stats(5)
    raw = T / np_expected(stats).sum()
    np.testing.assert_allclose(MaximumLikelihood(max_alpha=raw / 3).update(1.0, stats), raw / 3)
    np.testing.assert_allclose(MaximumLikelihood(min_alpha=raw * 3).update(1.0, stats), raw * 3)
    zero = make_stats(5, costs=np.zeros((T, P)))
    np.testing.assert_allclose(MaximumLikelihood(max_alpha=50.0).update(1.0, zero), 50.0)
    np.testing.assert_allclose(MaximumLikelihood().update(1.0, zero), 1e6)


# --------------------------------------------------------------------------------------------
# KLConstrained


@pytest.mark.x64
@pytest.mark.parametrize("seed,epsilon", [(0, 0.1), (1, 0.01), (2, 0.5), (3, 0.1)])
def test_kl_constrained_hits_epsilon(seed, epsilon):
    """Reference: NumPy mean KL(pi_t || w) at the returned alpha equals epsilon, and
    scipy.optimize.brentq's root of KL(exp(s)) - epsilon in s = log alpha is the same alpha."""
    stats = make_stats(seed)
    costs, weights = np.asarray(stats.node_costs), np.asarray(stats.node_weights)
    assert np_kl_limit(costs, weights) > epsilon  # reachable
    strategy = KLConstrained(epsilon=epsilon)
    alpha = float(strategy.update(jnp.asarray(1.0), stats))
    np.testing.assert_allclose(np_mean_kl(alpha, costs, weights), epsilon, rtol=1e-9)
    assert np_mean_kl(alpha, costs, weights) <= epsilon * (1 + 1e-12)  # the feasible side

    root = brentq(
        lambda s: np_mean_kl(np.exp(s), costs, weights) - epsilon,
        np.log(strategy.min_alpha),
        np.log(strategy.max_alpha),
        xtol=1e-14,
        rtol=1e-14,
    )
    np.testing.assert_allclose(np.log(alpha), root, rtol=0, atol=1e-9)
    # the KL is increasing in alpha: a slightly larger alpha violates the constraint
    assert np_mean_kl(alpha * 1.01, costs, weights) > epsilon


@pytest.mark.x64
def test_kl_constrained_unreachable_epsilon_gives_bounds():
    """Reference: epsilon above the alpha -> inf limit mean_t -log w_argmin (or a root beyond
    max_alpha) gives max_alpha; epsilon = 0 (or a root below min_alpha) gives min_alpha."""
    stats = make_stats(6)
    costs, weights = np.asarray(stats.node_costs), np.asarray(stats.node_weights)
    limit = np_kl_limit(costs, weights)
    np.testing.assert_allclose(np_mean_kl(1e6, costs, weights), limit, rtol=1e-6)
    alpha = KLConstrained(epsilon=limit + 0.5).update(1.0, stats)
    np.testing.assert_allclose(alpha, 1e6, rtol=1e-12)
    alpha = KLConstrained(epsilon=limit + 0.5, max_alpha=30.0).update(1.0, stats)
    np.testing.assert_allclose(alpha, 30.0, rtol=1e-12)
    np.testing.assert_allclose(KLConstrained(epsilon=0.0).update(1.0, stats), 1e-6, rtol=1e-12)

    root = brentq(lambda s: np_mean_kl(np.exp(s), costs, weights) - 0.1, -10.0, 10.0)
    low = KLConstrained(epsilon=0.1, min_alpha=2 * np.exp(root)).update(1.0, stats)
    np.testing.assert_allclose(low, 2 * np.exp(root), rtol=1e-12)
    high = KLConstrained(epsilon=0.1, max_alpha=0.5 * np.exp(root)).update(1.0, stats)
    np.testing.assert_allclose(high, 0.5 * np.exp(root), rtol=1e-12)

    # constant costs per step: pi = w for every alpha, KL = 0 <= epsilon everywhere
    flat = make_stats(6, costs=np.tile(np.arange(1.0, T + 1.0)[:, None], (1, P)))
    np.testing.assert_allclose(KLConstrained(epsilon=0.1).update(1.0, flat), 1e6, rtol=1e-12)


@pytest.mark.x64
def test_kl_constrained_ignores_zero_weight_nodes():
    """Reference: NumPy KL without the zero-weight node (the cheapest everywhere); the alpha
    equals that of the stats with the node removed."""
    rng = np.random.default_rng(7)
    costs = rng.gamma(2.0, 1.5, size=(T, P))
    costs[:, 2] = -5.0  # would dominate pi if it were not masked
    weights = rng.dirichlet(np.full(P, 2.0))
    weights[2] = 0.0
    weights /= weights.sum()
    alpha = float(
        KLConstrained(epsilon=0.1).update(1.0, make_stats(7, costs=costs, weights=weights))
    )
    assert np.isfinite(alpha)
    np.testing.assert_allclose(np_mean_kl(alpha, costs, weights), 0.1, rtol=1e-9)
    keep = np.arange(P) != 2
    reduced = make_stats(7, costs=costs[:, keep], weights=weights[keep])
    np.testing.assert_allclose(KLConstrained(epsilon=0.1).update(1.0, reduced), alpha, rtol=1e-12)


def test_kl_constrained_float32():
    """Reference: NumPy float64 mean KL at the float32 alpha equals epsilon to float32 accuracy."""
    stats = make_stats(8)
    alpha = KLConstrained(epsilon=0.1).update(jnp.asarray(1.0, jnp.float32), stats)
    assert alpha.dtype == jnp.float32
    kl = np_mean_kl(float(alpha), np.asarray(stats.node_costs), np.asarray(stats.node_weights))
    np.testing.assert_allclose(kl, 0.1, rtol=1e-4)


# --------------------------------------------------------------------------------------------
# QuadraticModel


def np_quadratic(alpha, prev, post, policy, lo=1e-6, hi=1e6):
    den = 2.0 * (prev - policy)
    factor = 1.0 if den == 0.0 else float(np.clip((prev - post) / den, 0.1, 10.0))
    return float(np.clip(alpha * factor, lo, hi))


def quad_stats(prev, post, policy):
    return make_stats(0)._replace(
        prev_policy_cost=jnp.asarray(prev),
        posterior_cost=jnp.asarray(post),
        policy_cost=jnp.asarray(policy),
    )


@pytest.mark.x64
@pytest.mark.parametrize(
    "prev,post,policy,factor",
    [
        (10.0, 4.0, 8.0, 1.5),  # inside [0.1, 10]
        (10.0, 0.0, 9.9, 10.0),  # 50 -> clipped to 10
        (10.0, 9.9, 0.0, 0.1),  # 0.005 -> clipped to 0.1
        (10.0, 12.0, 8.0, 0.1),  # negative (-0.5) -> 0.1
        (10.0, 4.0, 10.0, 1.0),  # stalled policy cost: denominator 0, alpha kept
        (10.0, 10.0, 10.0, 1.0),  # 0 / 0
    ],
)
def test_quadratic_model_factor(prev, post, policy, factor):
    """Reference: alpha clip((C_prev - C_post) / (2 (C_prev - C_policy)), 0.1, 10) in NumPy,
    factor 1 when the denominator is 0 (no NaN / inf)."""
    alpha = 2.5
    expected = np_quadratic(alpha, prev, post, policy)
    np.testing.assert_allclose(expected, alpha * factor, rtol=1e-12)
    out = QuadraticModel().update(jnp.asarray(alpha), quad_stats(prev, post, policy))
    assert np.isfinite(out)
    np.testing.assert_allclose(out, expected, rtol=1e-13)


@pytest.mark.x64
def test_quadratic_model_random_and_bounds():
    """Reference: the NumPy rule on 30 random cost triples; the result clipped to the bounds;
    initial() is T / sum_t E_t (MaximumLikelihood) clipped to the same bounds."""
    rng = np.random.default_rng(9)
    for prev, post, policy, alpha in rng.uniform(0.0, 10.0, size=(30, 4)):
        out = QuadraticModel().update(jnp.asarray(alpha), quad_stats(prev, post, policy))
        np.testing.assert_allclose(out, np_quadratic(alpha, prev, post, policy), rtol=1e-13)
    stats = quad_stats(10.0, 0.0, 9.9)  # factor 10
    np.testing.assert_allclose(QuadraticModel(max_alpha=2.0).update(1.5, stats), 2.0)
    stats = quad_stats(10.0, 12.0, 8.0)  # factor 0.1
    np.testing.assert_allclose(QuadraticModel(min_alpha=0.5).update(1.5, stats), 0.5)

    stats = make_stats(10)
    ml = T / np_expected(stats).sum()
    np.testing.assert_allclose(QuadraticModel().initial(stats), ml, rtol=1e-13)
    np.testing.assert_allclose(QuadraticModel(max_alpha=ml / 2).initial(stats), ml / 2)


# --------------------------------------------------------------------------------------------
# Annealing and Constant


@pytest.mark.x64
@pytest.mark.parametrize("start,end,steps", [(1e-2, 5.0, 35), (0.5, 2.0, 4), (3.0, 1.0, 6)])
def test_annealing_schedule(start, end, steps):
    """Reference: closed form alpha_i = start + (end - start) min(i / N, 1)^2, with alpha_0 from
    initial() and alpha_{i+1} from update() of the stats of iteration i."""
    strategy = Annealing(start=start, end=end, steps=steps)
    stats = make_stats(0)
    alphas = [strategy.initial(stats)]
    for i in range(steps + 5):
        alphas.append(strategy.update(alphas[-1], stats._replace(iteration=jnp.asarray(i))))
    i = np.arange(steps + 6)
    expected = start + (end - start) * np.minimum(i / steps, 1.0) ** 2
    np.testing.assert_allclose(np.asarray(alphas), expected, rtol=1e-13)
    assert float(alphas[steps]) == pytest.approx(end) and float(alphas[-1]) == pytest.approx(end)


@pytest.mark.x64
def test_annealing_clipped():
    """Reference: the closed-form schedule clipped to [min_alpha, max_alpha]."""
    stats = make_stats(0)
    strategy = Annealing(start=0.0, end=5.0, steps=10, min_alpha=1e-3, max_alpha=2.0)
    np.testing.assert_allclose(strategy.initial(stats), 1e-3)
    for i in range(12):
        expected = np.clip(5.0 * min((i + 1) / 10, 1.0) ** 2, 1e-3, 2.0)
        out = strategy.update(1.0, stats._replace(iteration=jnp.asarray(i)))
        np.testing.assert_allclose(out, expected, rtol=1e-13)


def test_constant():
    """Reference: the constant itself (clipped), whatever alpha and the stats, in their dtype."""
    stats = make_stats(1)
    for alpha in (0.01, 1.0, 300.0):
        out = Constant(value=2.5).update(jnp.asarray(alpha), stats)
        assert out.shape == () and out.dtype == stats.policy_cost.dtype
        np.testing.assert_allclose(out, 2.5)
    np.testing.assert_allclose(Constant(value=2.5).initial(stats), 2.5)
    np.testing.assert_allclose(Constant().initial(stats), 1.0)
    np.testing.assert_allclose(Constant(value=1e9).update(1.0, stats), 1e6)
    np.testing.assert_allclose(Constant(value=1e-9).initial(stats), 1e-6)
    # 0 or below never nudges the belief (I2C would "converge" on the zero policy): refused
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"Constant: value=.* must be a finite number > 0"):
            Constant(value=bad)
    np.testing.assert_allclose(Constant(value=5.0, max_alpha=3.0).initial(stats), 3.0)
    # positionally the first argument is the strategy's own setting, never a bound (it was
    # min_alpha: Constant(0.5) gave 1.0, clipped up from nothing)
    np.testing.assert_allclose(Constant(0.5).initial(stats), 0.5)
    np.testing.assert_allclose(Annealing(0.1, 2.0, 4).start, 0.1)


@pytest.mark.x64
def test_initial_methods():
    """Reference: initial() equals update() for Polyak / ML / KL (the rules ignore the incoming
    alpha), the ML value for QuadraticModel, and start / value for Annealing / Constant."""
    stats = make_stats(11)
    for strategy in (Polyak(), MaximumLikelihood(), KLConstrained(epsilon=0.2)):
        np.testing.assert_allclose(strategy.initial(stats), strategy.update(7.0, stats))
    ml = T / np_expected(stats).sum()
    np.testing.assert_allclose(QuadraticModel().initial(stats), ml, rtol=1e-13)
    np.testing.assert_allclose(Annealing(start=0.3).initial(stats), 0.3)
    np.testing.assert_allclose(Constant(value=0.7).initial(stats), 0.7)
    for strategy in STRATEGIES:
        out = strategy.initial(stats)
        assert out.shape == () and out.dtype == jnp.float64


# --------------------------------------------------------------------------------------------
# temperature_from_name

NAMES = {
    "constant": Constant,
    "polyak": Polyak,
    "ml": MaximumLikelihood,
    "kl": KLConstrained,
    "quadratic": QuadraticModel,
    "annealing": Annealing,
}


@pytest.mark.parametrize("name", sorted(NAMES))
def test_temperature_from_name(name):
    """Reference: the documented name -> class table; keyword arguments reach the constructor."""
    strategy = temperature_from_name(name)
    assert type(strategy) is NAMES[name]
    assert strategy == NAMES[name]()
    assert temperature_from_name(name, max_alpha=7.0) == NAMES[name](max_alpha=7.0)
    assert temperature_from_name("kl", epsilon=0.3, iterations=20) == KLConstrained(
        epsilon=0.3, iterations=20
    )


def test_temperature_from_name_unknown():
    """Reference: the documented list of names; an unknown name raises ValueError listing all."""
    with pytest.raises(ValueError, match="unknown temperature strategy 'reps'") as info:
        temperature_from_name("reps")
    for name in NAMES:
        assert name in str(info.value)
    with pytest.raises(TypeError):
        temperature_from_name("polyak", epsilon=0.1)


# --------------------------------------------------------------------------------------------
# vmap and jit

STRATEGIES = (
    Constant(value=2.0),
    Polyak(),
    MaximumLikelihood(),
    KLConstrained(epsilon=0.1, iterations=20),  # fewer bisection steps: fast eager tests
    QuadraticModel(),
    Annealing(),
)
IDS = [type(s).__name__ for s in STRATEGIES]
BATCH_ITERATIONS = (0, 3, 10, 34, 50)


def batch_of_stats():
    """Five different states (also different iterations), unbatched and stacked."""
    singles = [make_stats(20 + b, iteration=i) for b, i in enumerate(BATCH_ITERATIONS)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *singles)
    alphas = jnp.asarray([0.3, 1.0, 2.0, 5.0, 0.05], jnp.float32)
    return singles, stacked, alphas


@pytest.mark.parametrize("strategy", STRATEGIES, ids=IDS)
@pytest.mark.slow
def test_vmap_matches_per_state(strategy):
    """Reference: per-state calls of update() / initial() vs jax.vmap over a batch of 5 states."""
    singles, stacked, alphas = batch_of_stats()
    batched = jax.vmap(strategy.update)(alphas, stacked)
    batched_initial = jax.vmap(strategy.initial)(stacked)
    assert batched.shape == (5,) and batched.dtype == jnp.float32
    assert batched_initial.shape == (5,) and batched_initial.dtype == jnp.float32
    per_state = [strategy.update(a, s) for a, s in zip(alphas, singles)]
    per_state_initial = [strategy.initial(s) for s in singles]
    np.testing.assert_allclose(batched, per_state, rtol=1e-5)
    np.testing.assert_allclose(batched_initial, per_state_initial, rtol=1e-5)
    assert len(set(np.asarray(batched).tolist())) > 1 or isinstance(strategy, Constant)


@pytest.mark.compiled
@pytest.mark.parametrize("strategy", STRATEGIES, ids=IDS)
def test_jit_matches_eager(strategy):
    """Reference: eager per-state calls (jit disabled) vs jax.jit of the vmapped update/initial."""
    singles, stacked, alphas = batch_of_stats()
    with jax.disable_jit():
        eager = [strategy.update(a, s) for a, s in zip(alphas, singles)]
        eager_initial = [strategy.initial(s) for s in singles]
    compiled = jax.jit(jax.vmap(strategy.update))(alphas, stacked)
    compiled_initial = jax.jit(jax.vmap(strategy.initial))(stacked)
    single = jax.jit(strategy.update)(alphas[1], singles[1])
    np.testing.assert_allclose(compiled, eager, rtol=1e-5)
    np.testing.assert_allclose(compiled_initial, eager_initial, rtol=1e-5)
    np.testing.assert_allclose(single, eager[1], rtol=1e-5)
    assert compiled.dtype == jnp.float32
