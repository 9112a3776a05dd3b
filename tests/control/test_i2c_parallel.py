"""Tests of I2C in parallel over time (``I2CConfig(time_parallel=True)``,
:mod:`jmbrl.control.i2c_parallel`).

Independent references:

* the sequential I2C pass (:mod:`jmbrl.control.i2c`, itself tested against NumPy Kalman/RTS in
  ``test_i2c.py``): fitted at the sequential filter's own linearisation points, the parallel
  chain is that pass exactly, on the non-linear pendulum too;
* on a linear-quadratic problem, where the linearisation point does not matter, sequential I2C
  iteration by iteration, and the NumPy Riccati gains and optimal cost (``test_i2c.py``);
* the true pendulum rolled out with each strategy's controllers, alone and caught by the LQR
  of the true dynamics near upright (as the loops act), judged by the env's ``success``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.control import I2CConfig, balance_lqr, make_i2c, make_i2c_solver, temperature
from jmbrl.control.i2c import _bounds, _make_batched_passes
from jmbrl.control.i2c_parallel import parallel_posterior
from jmbrl.envs import make, pendulum
from jmbrl.loop import evaluate
from jmbrl.loop.mbrl import caught_controllers
from tests.control.test_i2c import (
    _env_rollouts,
    _pendulum_problem,
    linear_problem,
    np_cost,
    np_filter_smoother,
    np_lqr,
)


def _assert_trees_close(a, b, rtol, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.mark.x64
@pytest.mark.slow  # eager: about 40 s of op-by-op compilation
def test_parallel_chain_at_the_sequential_points_is_the_sequential_pass():
    """Reference: the sequential filter and smoother of one pendulum iteration (cubature
    dynamics, Gauss-Hermite nudge, action bounds). Fitted where the sequential pass
    linearised (sites on its priors, dynamics on its nudged joints, the sites unprojected),
    the associative scans give its posterior and ESS to round-off."""
    _, problem = _pendulum_problem()
    config = I2CConfig(horizon=5, max_iterations=2, threshold=0.0)
    solver = make_i2c_solver(problem, config)
    state = solver.update(solver.init(jnp.array([[3.0, 0.1], [2.5, -0.4]])))
    passes = _make_batched_passes(problem, config)
    low, high = _bounds(problem, state.alpha.dtype)
    filt = passes.forward(state.optimised, state.s0, state.alpha, low, high)
    want = passes.smooth(filt)
    post, ess, ok, (prior, nudged) = parallel_posterior(
        problem, config, state.optimised, state.s0, state.alpha, filt.prior, low, high,
        dynamics_at=filt.nudged, psd_sites=False,
    )  # fmt: skip
    assert bool(jnp.all(ok))
    _assert_trees_close(post, want, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ess, filt.ess, rtol=1e-10)
    # the chain's predicted and filtered joints are the sequential filter's priors and nudges
    _assert_trees_close((prior, nudged), (filt.prior, filt.nudged), rtol=1e-8, atol=1e-10)


@pytest.mark.x64
def test_parallel_iteration_equals_numpy_kalman_and_rts_on_linear_quadratic():
    """Reference: the NumPy Kalman filter (the exact quadratic nudge as a measurement of z)
    and RTS smoother of ``test_i2c.np_filter_smoother``, run with the controller and
    temperature the first iteration uses: its posterior, field by field (float64)."""
    T, alpha, jitter = 3, 3.0, 1e-7
    target = np.array([0.3, -0.2, 0.1])
    config = I2CConfig(
        horizon=T, cost_rule=None, temperature=temperature.Constant(value=alpha),
        init_state_cov=1e-2, dynamics_jitter=jitter, threshold=0.0, max_iterations=1,
        time_parallel=True,
    )  # fmt: skip
    solver = make_i2c_solver(linear_problem(target), config)
    x0 = np.array([[1.0, 0.0], [-0.5, 1.0]])
    state = solver.init(jnp.asarray(x0))
    post = solver.result(solver.update(state)).posterior  # [N, T, ...]
    ctrl = solver.result(state).open_loop  # the controller the first filter runs
    for i in range(2):
        *_, want = np_filter_smoother(
            np.asarray(ctrl.K[i]), np.asarray(ctrl.k[i]), np.asarray(ctrl.cov[i]), x0[i],
            1e-2 * np.eye(2), alpha, target, jitter,
        )  # fmt: skip
        for t in range(T):
            np.testing.assert_allclose(post.mean[i, t], want[t][0], rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(post.cov[i, t], want[t][1], rtol=1e-8, atol=1e-10)


@pytest.mark.x64
@pytest.mark.slow  # eager: two I2C solves, about 40 s of op-by-op compilation
@pytest.mark.parametrize("closed_loop", [False, True], ids=["open", "closed"])
def test_parallel_iterations_equal_sequential_on_linear_quadratic(closed_loop):
    """Reference: sequential I2C on the linear-quadratic problem (exact nudge): every
    iteration's posterior, controllers and costs agree to round-off (float64)."""
    config = I2CConfig(
        horizon=4, cost_rule=None, temperature=temperature.Constant(value=3.0),
        closed_loop=closed_loop, init_state_cov=1e-2, threshold=0.0, max_iterations=3,
    )  # fmt: skip
    problem = linear_problem([0.3, -0.2, 0.1])
    x0 = jnp.array([[1.0, 0.0], [-0.5, 1.0]])
    seq = make_i2c(problem, config)(x0)
    par = make_i2c(problem, dataclasses.replace(config, time_parallel=True))(x0)
    assert bool(jnp.all(par.ok))
    _assert_trees_close(par.posterior, seq.posterior, rtol=1e-9, atol=1e-12)
    _assert_trees_close(par.controller[:3], seq.controller[:3], rtol=1e-9, atol=1e-12)
    _assert_trees_close(par.metrics.policy_cost, seq.metrics.policy_cost, rtol=1e-12, atol=0)


@pytest.mark.x64
@pytest.mark.compiled
def test_parallel_closed_loop_gains_converge_to_lqr():
    """Reference: the NumPy finite-horizon Riccati gains and optimal cost (as
    ``test_i2c.test_closed_loop_gains_converge_to_lqr``), and the sequential solve's
    controllers, which the parallel one equals to 1e-8."""
    T = 30
    gains, P0 = np_lqr(T)
    x0 = np.array([[1.0, 0.0], [-0.5, 1.0]])
    config = I2CConfig(
        horizon=T, cost_rule=None, temperature=temperature.Constant(value=10.0),
        closed_loop=True, init_state_cov=1e-2, threshold=0.0, max_iterations=200,
    )  # fmt: skip
    par = jax.jit(make_i2c(linear_problem(), dataclasses.replace(config, time_parallel=True)))(
        jnp.asarray(x0)
    )
    seq = jax.jit(make_i2c(linear_problem(), config))(jnp.asarray(x0))
    assert bool(jnp.all(par.ok))
    _assert_trees_close(par.controller[:3], seq.controller[:3], rtol=1e-8, atol=1e-10)
    for i in range(2):
        K, k = np.asarray(par.controller.K[i]), np.asarray(par.controller.k[i])
        np.testing.assert_allclose(K, gains, atol=1e-2)
        optimum = 0.5 * x0[i] @ P0 @ x0[i]
        assert abs(np_cost(K, k, x0[i]) - optimum) <= 0.01 * optimum


@pytest.mark.compiled
@pytest.mark.slow  # two I2C solves of 10 states at T = 200 (about a minute on two cores)
def test_pendulum_parallel_reaches_the_sequential_cost():
    """Reference: the true pendulum rolled out with each strategy's controllers, 10 thesis
    initial states, Polyak temperature (float32). Both are numerically sound (ok, actions
    within the bounds); the sequential pass swings all ten up (mean cost <= 138.52, the
    original's) and the parallel one reaches its mean cost within 5 % (135.5 against 137.0
    measured), though not its last steps (module docstring: 8 of 10 leave the upright band
    in the last 20 steps). Caught by the LQR of the true dynamics within 0.35 rad of upright,
    as the loops act (``jmbrl.control.balance_lqr``), both hold all ten up by the env's own
    success test, at mean costs within 5 % (134.4 against 136.9 measured; 10/10 for both on
    six sets of initial states, BENCHMARKS.md)."""
    p, problem = _pendulum_problem()
    keys = jax.random.split(jax.random.key(5), 10)
    x0 = jax.vmap(lambda k: pendulum.sample_initial_state(p, k))(keys)
    config = I2CConfig(temperature=temperature.Polyak(), threshold=0.1, max_iterations=100)
    seq = jax.jit(make_i2c(problem, config))(x0)
    par = jax.jit(make_i2c(problem, dataclasses.replace(config, time_parallel=True)))(x0)
    assert bool(jnp.all(seq.ok)) and bool(jnp.all(par.ok))
    seq_cost, _, _ = _env_rollouts(p, problem, seq.controller, x0)
    par_cost, _, actions = _env_rollouts(p, problem, par.controller, x0)
    assert float(jnp.mean(seq_cost)) <= 138.52
    seq_mean, par_mean = float(jnp.mean(seq_cost)), float(jnp.mean(par_cost))
    assert abs(par_mean - seq_mean) <= 0.05 * seq_mean, (np.asarray(seq_cost), np.asarray(par_cost))
    assert float(jnp.max(jnp.abs(actions))) <= 2.0 + 1e-6
    env = make("Pendulum-v0")
    goal = jnp.asarray(env.upright_state, x0.dtype)
    catch = balance_lqr(problem.dynamics, problem.cost, goal, 0.35, env.action_size)
    caught = {}
    for name, result in (("sequential", seq), ("parallel", par)):
        ev = evaluate(env, caught_controllers(env, result.controller, catch), x0, horizon=200)
        assert bool(jnp.all(ev.success)), (name, np.asarray(ev.success))
        caught[name] = -float(jnp.mean(ev.returns))
    assert abs(caught["parallel"] - caught["sequential"]) <= 0.05 * caught["sequential"], caught
