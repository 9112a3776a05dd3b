"""Tests of I2C (:mod:`jmbrl.control.i2c`).

Independent references:

* a NumPy Kalman filter (the exact quadratic nudge is a Gaussian measurement update) and a
  NumPy Rauch-Tung-Striebel smoother over the joint state-action trajectory, written here;
* a NumPy finite-horizon Riccati recursion (LQR gains and optimal cost) and a NumPy
  simulation of the controller's cost;
* the thesis pendulum simulated in NumPy-free JAX roll-outs of the *true* dynamics, against
  the original implementation's mean closed-loop cost 138.52
  (``docs/original-implementation.md`` §6);
* N single runs (batching) and jit-disabled vs jit runs.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.control import (
    TVLGC,
    I2CConfig,
    Problem,
    make_i2c,
    make_i2c_solver,
    make_passes,
    temperature,
)
from jmbrl.envs import pendulum
from jmbrl.envs.rollout import rollout_dynamics
from jmbrl.inference import GaussHermite, Gaussian, Linearization, cubature

DT = 0.1
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[0.0], [DT]])
Q = np.eye(2)
R = np.array([[0.1]])
W = np.block([[Q, np.zeros((2, 1))], [np.zeros((1, 2)), R]])


def linear_problem(target=None) -> Problem:
    target = np.zeros(3) if target is None else np.asarray(target)

    def cost(x, u):
        d = jnp.concatenate([x, u]) - target
        return 0.5 * d @ jnp.asarray(W) @ d

    return Problem(
        dynamics=lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u,
        cost=cost,
        state_dim=2,
        action_dim=1,
        quadratic_cost=(W, target),
    )


def np_filter_smoother(K, k, U, m0, S0, alpha, target, jitter):
    """Kalman filter with the cost as a measurement of z, then the RTS smoother (NumPy)."""
    F = np.hstack([A, B])
    nudged, predicted, cross = [], [], []
    m, S = m0, S0
    for t in range(len(k)):
        mz = np.concatenate([m, K[t] @ m + k[t]])
        Sz = np.block([[S, S @ K[t].T], [K[t] @ S, K[t] @ S @ K[t].T + U[t]]])
        P = np.linalg.inv(np.linalg.inv(Sz) + alpha * W)
        mz = P @ (np.linalg.solve(Sz, mz) + alpha * W @ target)
        nudged.append((mz, P))
        m, S = F @ mz, F @ P @ F.T + jitter * np.eye(2)
        predicted.append((m, S))
        cross.append(P @ F.T)
    post = [None] * len(k)
    ms, Ss = predicted[-1]
    for t in reversed(range(len(k))):
        (mz, P), (mp, Sp), C = nudged[t], predicted[t], cross[t]
        J = C @ np.linalg.inv(Sp)
        mz_post = mz + J @ (ms - mp)
        Sz_post = P + J @ (Ss - Sp) @ J.T
        post[t] = (mz_post, Sz_post)
        ms, Ss = mz_post[:2], Sz_post[:2, :2]
    return nudged, predicted, post


@pytest.mark.x64
@pytest.mark.parametrize(
    "rule",
    [
        pytest.param(cubature(), marks=pytest.mark.slow),
        pytest.param(GaussHermite(2), marks=pytest.mark.slow),
        Linearization(),
    ],
    ids=str,
)
def test_filter_and_smoother_equal_kalman_and_rts(rule):
    """Reference: NumPy Kalman filter + RTS smoother; every dynamics rule is exact on the
    affine dynamics and the exact quadratic nudge is a Gaussian measurement update."""
    T = 6
    rng = np.random.default_rng(0)
    K = rng.normal(size=(T, 1, 2)) * 0.5
    k = rng.normal(size=(T, 1))
    U = np.full((T, 1, 1), 0.3)
    m0, S0 = np.array([1.0, -0.5]), np.array([[0.2, 0.05], [0.05, 0.1]])
    target = np.array([0.3, -0.2, 0.1])
    alpha, jitter = 0.7, 1e-7
    config = I2CConfig(horizon=T, cost_rule=None, dynamics_rule=rule, dynamics_jitter=jitter)
    passes = make_passes(linear_problem(target), config)
    inf = jnp.full((1,), jnp.inf)
    filt = passes.forward(TVLGC(K, k, U), Gaussian(m0, S0), alpha, -inf, inf)
    post = passes.smooth(filt)
    nudged, predicted, want_post = np_filter_smoother(K, k, U, m0, S0, alpha, target, jitter)
    for t in range(T):
        np.testing.assert_allclose(filt.nudged.mean[t], nudged[t][0], rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(filt.nudged.cov[t], nudged[t][1], rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(filt.predicted.mean[t], predicted[t][0], rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(filt.predicted.cov[t], predicted[t][1], rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(post.mean[t], want_post[t][0], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(post.cov[t], want_post[t][1], rtol=1e-8, atol=1e-9)


def np_lqr(T):
    """Finite-horizon Riccati recursion for sum_t 1/2 (x'Qx + u'Ru), no terminal cost."""
    P, gains = np.zeros((2, 2)), []
    for _ in range(T):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = Q + A.T @ P @ A + A.T @ P @ B @ K
    return np.array(gains[::-1]), P


def np_cost(K, k, x0):
    x, c = np.asarray(x0, float), 0.0
    for t in range(len(k)):
        u = K[t] @ x + k[t]
        c += 0.5 * (x @ Q @ x + u @ R @ u)
        x = A @ x + B @ u
    return c


@pytest.mark.x64
@pytest.mark.compiled
def test_closed_loop_gains_converge_to_lqr():
    """Reference: NumPy finite-horizon Riccati gains and optimal cost 1/2 x0' P0 x0: the
    closed-loop I2C controller's gains match within 1e-2 and its cost within 1%."""
    T = 30
    gains, P0 = np_lqr(T)
    x0 = np.array([[1.0, 0.0], [-0.5, 1.0]])
    config = I2CConfig(
        horizon=T,
        cost_rule=None,
        temperature=temperature.Constant(value=10.0),
        closed_loop=True,
        init_state_cov=1e-2,
        threshold=0.0,
        max_iterations=200,
    )
    result = jax.jit(make_i2c(linear_problem(), config))(jnp.asarray(x0))
    assert bool(jnp.all(result.ok))
    for i in range(2):
        K, k = np.asarray(result.controller.K[i]), np.asarray(result.controller.k[i])
        np.testing.assert_allclose(K, gains, atol=1e-2)
        optimum = 0.5 * x0[i] @ P0 @ x0[i]
        assert abs(np_cost(K, k, x0[i]) - optimum) <= 0.01 * optimum


def _pendulum_problem():
    p = pendulum.thesis_params()
    problem = Problem(
        functools.partial(pendulum.dynamics, p),
        functools.partial(pendulum.cost, p),
        state_dim=2,
        action_dim=1,
        action_low=-2.0,
        action_high=2.0,
    )
    return p, problem


def _env_rollouts(p, problem, controllers, x0):
    def one(ctrl, x):
        traj = rollout_dynamics(
            problem.dynamics,
            ctrl.as_policy(),
            x,
            jax.random.key(0),
            int(p.horizon),
            cost=lambda x, u: pendulum.cost(p, x, jnp.clip(u, -p.max_torque, p.max_torque)),
        )
        return -traj.rewards.sum(), traj.states, traj.actions

    return jax.vmap(one)(controllers, x0)


@pytest.mark.compiled
@pytest.mark.parametrize(
    "strategy, threshold",
    [(temperature.Constant(value=5.0), 1.0), (temperature.Polyak(), 0.1)],
    ids=["constant5", "polyak"],
)
def test_pendulum_swing_up_beats_the_original(strategy, threshold):
    """Reference: the true pendulum dynamics rolled out with each controller, and the original
    implementation's mean closed-loop cost 138.52 on 10 thesis initial states: all ten swing
    up (|theta| < 0.25 rad over the last 20 steps), the mean cost is no worse, and the
    controller means stay within the bound +-2."""
    p, problem = _pendulum_problem()
    keys = jax.random.split(jax.random.key(5), 10)
    x0 = jax.vmap(lambda k: pendulum.sample_initial_state(p, k))(keys)
    config = I2CConfig(temperature=strategy, threshold=threshold, max_iterations=100)
    result = jax.jit(make_i2c(problem, config))(x0)
    assert bool(jnp.all(result.ok))
    cost, states, actions = _env_rollouts(p, problem, result.controller, x0)
    theta = np.angle(np.exp(1j * np.asarray(states[:, -20:, 0])))
    assert np.all(np.abs(theta) < 0.25), np.abs(theta).max(axis=1)
    assert float(jnp.mean(cost)) <= 138.52, np.asarray(cost)
    # the controller mean at the planned trajectory is clipped to the bound ...
    assert float(jnp.max(jnp.abs(result.open_loop.k))) <= 2.0 + 1e-6
    # ... and so is the (saturated) feedback along the true roll-outs
    assert float(jnp.max(jnp.abs(actions))) <= 2.0 + 1e-6, float(jnp.max(jnp.abs(actions)))


def _tiny():
    p, problem = _pendulum_problem()
    config = I2CConfig(horizon=5, max_iterations=2, threshold=0.0)
    x0 = jnp.array([[3.0, 0.1], [3.3, -0.2]])
    return problem, config, x0


# float64: the t = 0 gains divide by a 1e-6 state covariance, whose float32 round-off depends
# on the order of operations (batched vs single, fused vs eager) - not what these tests check.
@pytest.mark.x64
@pytest.mark.compiled
def test_batched_equals_single_runs():
    """Reference: each initial state solved on its own (N = 1) gives the batched result."""
    problem, config, x0 = _tiny()
    solve = make_i2c(problem, config)
    batched = solve(x0)
    for i in range(x0.shape[0]):
        single = solve(x0[i : i + 1])
        np.testing.assert_allclose(
            batched.controller.K[i], single.controller.K[0], rtol=1e-8, atol=1e-12
        )
        np.testing.assert_allclose(
            batched.controller.k[i], single.controller.k[0], rtol=1e-8, atol=1e-12
        )
        np.testing.assert_allclose(
            batched.metrics.policy_cost[:, i], single.metrics.policy_cost[:, 0], rtol=1e-9
        )


@pytest.mark.x64
@pytest.mark.slow
def test_jit_and_eager_agree():
    """Reference: the same solve with jit disabled and enabled."""
    problem, config, x0 = _tiny()
    solve = make_i2c(problem, config)
    with jax.disable_jit():
        eager = solve(x0)
    with jax.disable_jit(False):
        compiled = jax.jit(solve)(x0)
    np.testing.assert_allclose(eager.controller.k, compiled.controller.k, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(
        eager.metrics.posterior_cost, compiled.metrics.posterior_cost, rtol=1e-9
    )
    np.testing.assert_array_equal(eager.iterations, compiled.iterations)


@pytest.mark.compiled
def test_warm_started_iterations_compile_once():
    """Reference: chex's trace counter. Stepping I2C one iteration per call, as the notebook
    does, traces ``solve`` twice (without and with a warm-start controller, two pytree
    structures) and never again, whatever the number of calls."""
    import chex

    problem, config, x0 = _tiny()
    config = dataclasses.replace(config, max_iterations=1)
    chex.clear_trace_counter()
    one = jax.jit(chex.assert_max_traces(make_i2c(problem, config), n=2))
    result = one(x0)
    costs = [np.asarray(result.metrics.posterior_cost[0])]
    for _ in range(3):
        result = one(x0, None, result.controller)
        costs.append(np.asarray(result.metrics.posterior_cost[0]))
    assert np.all(np.isfinite(costs))


@pytest.mark.compiled
def test_per_state_stopping():
    """Reference: the stopping rule applied by hand to the returned cost histories: a state
    stops at the first iteration where its last `window` cost changes were all below the
    threshold; later entries are NaN; threshold 0 runs to max_iterations."""
    p, problem = _pendulum_problem()
    x0 = jnp.array([[3.1, 0.0], [2.5, 0.3], [3.3, -0.1]])
    config = I2CConfig(
        threshold=1.0, max_iterations=40, temperature=temperature.Constant(value=5.0)
    )
    result = jax.jit(make_i2c(problem, config))(x0)
    pc = np.asarray(result.metrics.policy_cost)
    qc = np.asarray(result.metrics.posterior_cost)
    for i, used in enumerate(np.asarray(result.iterations)):
        assert np.all(np.isfinite(pc[:used, i])) and np.all(np.isnan(pc[used:, i]))
        if bool(result.converged[i]):
            # changes between consecutive iterations; iteration 0 compares with the start
            dp, dq = np.abs(np.diff(pc[:used, i])), np.abs(np.diff(qc[:used, i]))
            window = config.window
            assert np.all(dp[-(window - 1) :] < 1.0) and np.all(dq[-(window - 1) :] < 1.0)
        else:
            assert used == config.max_iterations
    no_stop = I2CConfig(threshold=0.0, max_iterations=7)
    result = jax.jit(make_i2c(problem, no_stop))(x0)
    np.testing.assert_array_equal(result.iterations, [7, 7, 7])
    assert not bool(jnp.any(result.converged))


def test_bad_inputs():
    """Reference: the documented errors (shapes, config values, exact nudge without W)."""
    problem, config, x0 = _tiny()
    solve = make_i2c(problem, config)
    with pytest.raises(ValueError, match=r"I2C solve: x0_mean must have shape \[\*, 2\]"):
        solve(x0[0])
    with pytest.raises(ValueError, match="x0_cov must have shape"):
        solve(x0, jnp.eye(2))
    with pytest.raises(ValueError, match="action_cov"):
        I2CConfig(action_cov="full")
    with pytest.raises(ValueError, match="quadratic_cost"):
        make_i2c(problem, I2CConfig(cost_rule=None))


@pytest.mark.parametrize("bad", ["nan-mean", "non-pd-cov"])
@pytest.mark.slow
def test_a_bad_initial_state_is_flagged_alone(bad):
    """Reference: the same solve with a good state in the bad one's place. Only the bad
    state gets ``ok = False``; every other state's controller and cost history are
    bit-identical to the reference's (the states share one program, not their numbers)."""
    p, problem = _pendulum_problem()
    solve = make_i2c(problem, I2CConfig(horizon=4, max_iterations=2, threshold=0.0))
    x0 = jnp.array([[3.0, 0.1], [3.3, -0.2], [2.9, 0.0], [3.1, 0.05]])
    cov = jnp.broadcast_to(1e-6 * jnp.eye(2), (4, 2, 2))
    ref = solve(x0, cov)
    if bad == "nan-mean":
        x0 = x0.at[2].set(jnp.nan)
    else:
        cov = cov.at[2].set(-jnp.eye(2))
    result = solve(x0, cov)
    np.testing.assert_array_equal(ref.ok, [True] * 4)
    np.testing.assert_array_equal(result.ok, [True, True, False, True])
    others = np.array([0, 1, 3])
    # controllers are [N, ...], metrics [iterations, N]
    for axis, got_tree, want_tree in (
        (0, result.controller, ref.controller),
        (1, result.metrics, ref.metrics),
    ):
        for got, want in zip(jax.tree.leaves(got_tree), jax.tree.leaves(want_tree), strict=True):
            np.testing.assert_array_equal(
                np.take(np.asarray(got), others, axis), np.take(np.asarray(want), others, axis)
            )


@pytest.mark.x64
@pytest.mark.slow  # eager I2C iterations take seconds
def test_one_update_of_the_stepped_solver_is_kalman_and_rts():
    """Reference: the NumPy Kalman filter + RTS smoother. ``init`` on an open-loop controller
    with a constant temperature leaves it as the one the first ``update`` runs, so the
    posterior ``result`` shows after one ``update`` is the exact smoother's."""
    T, alpha, jitter = 6, 0.7, 1e-7
    rng = np.random.default_rng(1)
    k, U = rng.normal(size=(T, 1)), np.full((T, 1, 1), 0.3)
    m0, S0 = np.array([1.0, -0.5]), np.array([[0.2, 0.05], [0.05, 0.1]])
    target = np.array([0.3, -0.2, 0.1])
    config = I2CConfig(
        horizon=T,
        cost_rule=None,
        dynamics_jitter=jitter,
        temperature=temperature.Constant(alpha),  # positional: the value (a regression)
        max_iterations=3,
    )
    solver = make_i2c_solver(linear_problem(target), config)
    state = solver.init(m0[None], S0[None], TVLGC(np.zeros((T, 1, 2)), k, U))
    assert int(state.iteration) == 0 and state.posterior.mean.shape == (T, 3, 1)  # batch last
    state = solver.update(state)
    post = solver.result(state).posterior
    _, _, want = np_filter_smoother(np.zeros((T, 1, 2)), k, U, m0, S0, alpha, target, jitter)
    assert int(state.iteration) == 1 and post.mean.shape == (1, T, 3)  # batch first
    for t in range(T):
        np.testing.assert_allclose(post.mean[0, t], want[t][0], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(post.cov[0, t], want[t][1], rtol=1e-8, atol=1e-9)


@pytest.mark.x64  # eager steps against the compiled while_loop: round-off, not the check
@pytest.mark.slow  # eager I2C iterations take seconds
def test_stepping_by_hand_is_solve():
    """Reference: ``solve`` (its while_loop) against ``init``, three ``update`` s and
    ``result`` - the same arrays; an update past ``max_iterations`` still runs and leaves the
    recorded metrics as they were."""
    problem, config, x0 = _tiny()
    config = dataclasses.replace(config, max_iterations=3)
    solver = make_i2c_solver(problem, config)
    want = solver.solve(x0)
    state = solver.init(x0)
    for _ in range(3):
        state = solver.update(state)
    got = solver.result(state)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-7, atol=1e-9)
    extra = solver.result(solver.update(state))
    assert np.all(np.asarray(extra.iterations) == 4)
    np.testing.assert_array_equal(
        np.asarray(extra.metrics.policy_cost), np.asarray(want.metrics.policy_cost)
    )


@pytest.mark.slow  # eager I2C iterations take seconds
def test_converged_means_the_plan_moved_and_settled():
    """Reference: the initial controller's own policy cost (``init``'s evaluation pass) and
    the stopping rule. A temperature of 1e-30 leaves the nudge without effect: the costs do
    not move, so the state stops by the threshold, but it is not converged (``moved`` False,
    ``cost_change`` 0); at 0.7 the same problem's plan moves and converges, and
    ``cost_change`` is its final policy cost minus the initial one. A warm start counts as
    moved."""
    problem = linear_problem()
    x0 = jnp.array([[1.0, -0.5]])
    base = I2CConfig(horizon=6, cost_rule=None, threshold=1e-2, max_iterations=12)
    idle = dataclasses.replace(base, temperature=temperature.Constant(1e-30))
    result = make_i2c(problem, idle)(x0)
    assert int(result.iterations[0]) == idle.window < idle.max_iterations  # stopped
    assert not bool(result.converged[0]) and not bool(result.moved[0])
    assert abs(float(result.cost_change[0])) < 1e-6

    moving = dataclasses.replace(base, temperature=temperature.Constant(0.7))
    solver = make_i2c_solver(problem, moving)
    initial = float(solver.init(x0).policy_cost[0])
    result = solver.solve(x0)
    used = int(result.iterations[0])
    assert used < moving.max_iterations and bool(result.converged[0]) and bool(result.moved[0])
    final = float(result.metrics.policy_cost[used - 1, 0])
    np.testing.assert_allclose(float(result.cost_change[0]), final - initial, rtol=1e-6)
    assert abs(final - initial) >= moving.threshold
    warm = solver.init(x0, None, jax.tree.map(lambda a: a[0], result.controller))
    assert bool(warm.moved[0])


@pytest.mark.compiled
def test_running_in_chunks_is_solve():
    """Reference: ``solve`` in one compiled program. ``run(state, until)`` in chunks of 1, 2,
    3, ... iterations (each its own compiled call, the host between them), then ``result``,
    gives every output bit for bit, the stopping rule included; ``until`` past
    ``max_iterations`` stops there."""
    p, problem = _pendulum_problem()
    x0 = jnp.array([[3.1, 0.0], [2.5, 0.3], [3.3, -0.1]])
    config = I2CConfig(
        horizon=40, threshold=1.0, max_iterations=25, temperature=temperature.Constant(5.0)
    )
    solver = make_i2c_solver(problem, config)
    want = jax.jit(solver.solve)(x0)
    run = jax.jit(solver.run)
    state, chunk, calls = jax.jit(solver.init)(x0), 1, 0
    while int(state.iteration) < config.max_iterations and bool(jnp.any(state.active)):
        state = run(state, state.iteration + chunk)
        chunk, calls = chunk + 1, calls + 1
    got = jax.jit(solver.result)(state)
    assert calls > 1 and 1 < int(np.max(got.iterations)) < config.max_iterations
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(run(jax.jit(solver.init)(x0), 10**6).iteration) == int(np.max(want.iterations))


@pytest.mark.compiled
def test_run_in_chunks_is_solve_and_reports_each_chunk():
    """Reference: ``solve`` in one compiled program. :func:`jmbrl.utils.chunks.run_in_chunks`
    with chunks of one iteration (``chunk_s`` tiny) calls back after every chunk and ends
    with every output bit for bit; a chunk of no time is refused."""
    from jmbrl.utils.chunks import run_in_chunks

    p, problem = _pendulum_problem()
    x0 = jnp.array([[3.1, 0.0], [2.5, 0.3]])
    config = I2CConfig(
        horizon=30, threshold=1.0, max_iterations=20, temperature=temperature.Constant(5.0)
    )
    solver = make_i2c_solver(problem, config)
    want = jax.jit(solver.solve)(x0)
    seen = []
    state = run_in_chunks(
        jax.jit(solver.run),
        jax.jit(solver.init)(x0),
        config.max_iterations,
        chunk_s=1e-12,
        on_chunk=lambda s, per_iteration: seen.append((int(s.iteration), per_iteration > 0)),
    )
    got = jax.jit(solver.result)(state)
    used = int(np.max(want.iterations))
    assert seen == [(i, True) for i in range(1, used + 1)]
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="chunk_s"):
        run_in_chunks(solver.run, state, 1, chunk_s=0.0)
