"""Tests of the finite-horizon LQR and iLQR baselines (:mod:`jmbrl.control.lqr`).

References: ``scipy.linalg.solve_discrete_are`` (infinite-horizon gain), a plain NumPy Riccati
loop with the textbook formulas (written below, independent of the module's Tassa-form update),
NumPy roll-outs of the controller (exact cost and a Monte Carlo estimate for a Gaussian x0),
random perturbations (optimality), the LQR solution itself for iLQR on an LQ problem, and
central finite differences of a roll-out cost for iLQR's first-order optimality.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jmbrl.control.lqr import (
    LinearController,
    ilqr,
    lqr,
    lqr_cost,
    lqr_expected_cost,
)
from jmbrl.envs import pendulum

# --------------------------------------------------------------------------------------------
# Problems and NumPy references


def random_lq_problem(n=3, m=2, horizon=6, seed=0, time_varying=True):
    """A random LQ problem with every term (cross term, linear terms, dynamics offset), with
    each stage Hessian ``[[Q, N], [N^T, R]]`` positive definite."""
    rng = np.random.default_rng(seed)
    lead = (horizon,) if time_varying else ()

    def spd(k):
        a = rng.standard_normal((*lead, k, k))
        return a @ np.swapaxes(a, -1, -2) + k * np.eye(k)

    stage = spd(n + m)  # joint Hessian, so [[Q, N], [N^T, R]] is positive definite
    return dict(
        A=0.6 * rng.standard_normal((*lead, n, n)),
        B=rng.standard_normal((*lead, n, m)),
        Q=stage[..., :n, :n],
        R=stage[..., n:, n:],
        N=stage[..., :n, n:],
        q=rng.standard_normal((*lead, n)),
        r=rng.standard_normal((*lead, m)),
        c=0.3 * rng.standard_normal((*lead, n)),
        Qf=spd(n) if not time_varying else spd(n)[0],
        qf=rng.standard_normal(n),
    )


def at(x, t, ndim):
    """``x[t]`` if ``x`` has a leading time axis (``ndim + 1`` dims), else ``x``."""
    return x[t] if np.ndim(x) == ndim + 1 else x


def numpy_riccati(A, B, Q, R, N, q, r, c, Qf, qf, horizon):
    """Textbook backward Riccati loop: ``K = -S^-1 (N^T + B^T P A)``,
    ``P = Q + A^T P A - (N + A^T P B) S^-1 (N^T + B^T P A)``, ``S = R + B^T P B``."""
    n, m = np.shape(B)[-2:]
    P, p, v = np.asarray(Qf, float), np.asarray(qf, float), 0.0
    Ks, ks, Ps, ps, vs = [], [], [P], [p], [v]
    for t in reversed(range(horizon)):
        A_t, B_t, c_t = at(A, t, 2), at(B, t, 2), at(c, t, 1)
        Q_t, R_t, N_t = at(Q, t, 2), at(R, t, 2), at(N, t, 2)
        q_t, r_t = at(q, t, 1), at(r, t, 1)
        S = R_t + B_t.T @ P @ B_t
        G = N_t.T + B_t.T @ P @ A_t
        g = r_t + B_t.T @ (P @ c_t + p)
        K = -np.linalg.solve(S, G)
        k = -np.linalg.solve(S, g)
        v = v + 0.5 * c_t @ P @ c_t + p @ c_t - 0.5 * g @ np.linalg.solve(S, g)
        p = q_t + A_t.T @ (P @ c_t + p) - G.T @ np.linalg.solve(S, g)
        P = Q_t + A_t.T @ P @ A_t - G.T @ np.linalg.solve(S, G)
        Ks.append(K), ks.append(k), Ps.append(P), ps.append(p), vs.append(v)
    assert (n, m) == Ks[0].shape[::-1]
    return tuple(np.stack(z[::-1]) for z in (Ks, ks, Ps, ps, vs))


def numpy_rollout_cost(problem, K, k, x0, horizon, du=None):
    """Cost of ``u_t = K_t x_t + k_t (+ du_t)`` from ``x0`` (``[..., n]``, any batch), in NumPy."""
    pr = {name: np.asarray(v) for name, v in problem.items()}
    x = np.asarray(x0, float)
    total = np.zeros(x.shape[:-1])
    for t in range(horizon):
        u = x @ K[t].T + k[t]
        if du is not None:
            u = u + du[t]
        Q_t, R_t, N_t = at(pr["Q"], t, 2), at(pr["R"], t, 2), at(pr["N"], t, 2)
        total += (
            0.5 * np.einsum("...i,ij,...j->...", x, Q_t, x)
            + np.einsum("...i,ij,...j->...", x, N_t, u)
            + 0.5 * np.einsum("...i,ij,...j->...", u, R_t, u)
            + x @ at(pr["q"], t, 1)
            + u @ at(pr["r"], t, 1)
        )
        x = x @ at(pr["A"], t, 2).T + u @ at(pr["B"], t, 2).T + at(pr["c"], t, 1)
    return total + 0.5 * np.einsum("...i,ij,...j->...", x, pr["Qf"], x) + x @ pr["qf"]


def solve(problem, horizon):
    return lqr(
        problem["A"],
        problem["B"],
        problem["Q"],
        problem["R"],
        problem["Qf"],
        horizon,
        N=problem["N"],
        q=problem["q"],
        r=problem["r"],
        qf=problem["qf"],
        c=problem["c"],
    )


# --------------------------------------------------------------------------------------------
# LQR


@pytest.mark.x64
@pytest.mark.slow
def test_long_horizon_first_gain_is_the_infinite_horizon_gain():
    """Reference: scipy.linalg.solve_discrete_are (with the cross term s = N) and its gain
    K = -(R + B^T P B)^-1 (B^T P A + N^T); the finite-horizon P_0 and K_0 converge to them."""
    pr = random_lq_problem(n=3, m=2, seed=1, time_varying=False)
    A, B, Q, R, N = pr["A"], pr["B"], pr["Q"], pr["R"], pr["N"]
    P_inf = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    K_inf = -np.linalg.solve(R + B.T @ P_inf @ B, B.T @ P_inf @ A + N.T)
    sol = lqr(A, B, Q, R, np.zeros((3, 3)), 80, N=N)
    np.testing.assert_allclose(sol.controller.K[0], K_inf, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sol.P[0], P_inf, rtol=1e-9, atol=1e-9)
    # the last gain is the one-step (myopic) gain, far from K_inf: the horizon matters
    assert np.abs(np.asarray(sol.controller.K[-1]) - K_inf).max() > 1e-2


@pytest.mark.x64
def test_time_varying_recursion_matches_numpy_riccati():
    """Reference: the textbook NumPy Riccati loop with N, q, r, c, qf (time-varying)."""
    horizon = 6
    pr = random_lq_problem(horizon=horizon, seed=2)
    sol = solve(pr, horizon)
    K, k, P, p, v = numpy_riccati(**pr, horizon=horizon)
    tol = dict(rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(sol.controller.K, K, **tol)
    np.testing.assert_allclose(sol.controller.k, k, **tol)
    np.testing.assert_allclose(sol.P, P, **tol)
    np.testing.assert_allclose(sol.p, p, **tol)
    np.testing.assert_allclose(sol.value_const, v, **tol)
    assert sol.controller.K.shape == (horizon, 2, 3) and sol.P.shape == (horizon + 1, 3, 3)


@pytest.mark.x64
def test_mixed_time_invariant_and_time_varying_terms():
    """Reference: the NumPy loop again, with A, R, N time-invariant and B, Q, q time-varying."""
    horizon = 5
    pr = random_lq_problem(horizon=horizon, seed=3)
    pr.update(A=pr["A"][0], R=pr["R"][0], N=0.0 * pr["N"][0], r=pr["r"][0], c=pr["c"][0])
    sol = solve(pr, horizon)
    K, k, P, _, _ = numpy_riccati(**pr, horizon=horizon)
    np.testing.assert_allclose(sol.controller.K, K, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(sol.controller.k, k, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(sol.P, P, rtol=1e-10, atol=1e-10)


@pytest.mark.x64
def test_optimal_cost_equals_the_simulated_cost():
    """Reference: the cost of rolling the controller out from x0 in NumPy."""
    horizon = 6
    pr = random_lq_problem(horizon=horizon, seed=4)
    sol = solve(pr, horizon)
    x0 = np.random.default_rng(5).standard_normal(3)
    simulated = numpy_rollout_cost(pr, np.asarray(sol.controller.K), sol.controller.k, x0, 6)
    np.testing.assert_allclose(float(lqr_cost(sol, x0)), simulated, rtol=1e-10)


@pytest.mark.x64
def test_expected_cost_for_a_gaussian_initial_state_matches_monte_carlo():
    """Reference: the mean NumPy roll-out cost over 40000 draws of x0 ~ N(mean, cov), within
    4 standard errors; and the closed-form gap E[V_0] - V_0(mean) = 1/2 tr(P_0 cov)."""
    horizon = 6
    pr = random_lq_problem(horizon=horizon, seed=6)
    sol = solve(pr, horizon)
    rng = np.random.default_rng(7)
    mean = rng.standard_normal(3)
    a = rng.standard_normal((3, 3))
    cov = 0.5 * a @ a.T + 0.1 * np.eye(3)
    x0 = rng.multivariate_normal(mean, cov, size=40_000)
    K, k = np.asarray(sol.controller.K), np.asarray(sol.controller.k)
    costs = numpy_rollout_cost(pr, K, k, x0, horizon)
    expected = float(lqr_expected_cost(sol, mean, cov))
    stderr = costs.std() / np.sqrt(costs.size)
    assert abs(expected - costs.mean()) < 4 * stderr
    gap = expected - float(lqr_cost(sol, mean))
    np.testing.assert_allclose(gap, 0.5 * np.trace(np.asarray(sol.P[0]) @ cov), rtol=1e-10)


@pytest.mark.x64
def test_lqr_controller_beats_random_perturbations():
    """Optimality: perturbing the actions, the offsets k or the gains K at random (50 draws
    each) never lowers the NumPy roll-out cost below the LQR cost."""
    horizon = 6
    pr = random_lq_problem(horizon=horizon, seed=8)
    sol = solve(pr, horizon)
    K, k = np.asarray(sol.controller.K), np.asarray(sol.controller.k)
    x0 = np.random.default_rng(9).standard_normal(3)
    best = numpy_rollout_cost(pr, K, k, x0, horizon)
    rng = np.random.default_rng(10)
    for scale in (1e-3, 1e-1, 1.0):
        for _ in range(50):
            du = scale * rng.standard_normal(k.shape)
            assert numpy_rollout_cost(pr, K, k, x0, horizon, du=du) > best
            assert numpy_rollout_cost(pr, K, k + du, x0, horizon) > best
            dK = scale * rng.standard_normal(K.shape)
            assert numpy_rollout_cost(pr, K + dK, k, x0, horizon) >= best - 1e-12


def test_controller_act_batches_and_traced_time():
    """``act`` on a [5, 4, n] batch equals K_t x + k_t per state (NumPy); a traced t (vmap over
    time) gives the same actions as Python ints."""
    rng = np.random.default_rng(11)
    K = rng.standard_normal((7, 2, 3)).astype(np.float32)
    k = rng.standard_normal((7, 2)).astype(np.float32)
    ctrl = LinearController(jnp.asarray(K), jnp.asarray(k))
    x = rng.standard_normal((5, 4, 3)).astype(np.float32)
    got = ctrl.act(3, jnp.asarray(x))
    assert got.shape == (5, 4, 2)
    np.testing.assert_allclose(got, x @ K[3].T + k[3], rtol=1e-5, atol=1e-5)
    traced = jax.vmap(lambda t: ctrl.act(t, jnp.asarray(x[0, 0])))(jnp.arange(7))
    np.testing.assert_allclose(traced, np.einsum("tmn,n->tm", K, x[0, 0]) + k, rtol=1e-5)


@pytest.mark.x64
@pytest.mark.slow
def test_lqr_jitted_equals_eager_and_flags_non_pd_with_nan():
    """Under jax.jit the solution equals the eager one; a problem with R + B^T P B not
    positive definite raises eagerly and gives NaN gains under jit."""
    pr = random_lq_problem(horizon=4, seed=12)
    eager = solve(pr, 4)
    with jax.disable_jit(False):
        jitted = jax.jit(functools.partial(solve, horizon=4))(pr)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    bad = dict(A=np.eye(2), B=np.eye(2)[:, :1], Q=np.eye(2), R=-np.eye(1), Qf=np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"R \+ B\^T P B is not positive definite at step t = 2"):
        lqr(**bad, horizon=3)
    with jax.disable_jit(False):
        K = jax.jit(lambda b: lqr(**b, horizon=3).controller.K)(bad)
    assert np.all(np.isnan(np.asarray(K)))


@pytest.mark.slow
def test_lqr_rejects_wrong_shapes():
    """Clear ValueErrors name the argument and the expected shape."""
    eye2, eye1 = np.eye(2), np.eye(1)
    B = np.ones((2, 1))
    ok = dict(A=eye2, B=B, Q=eye2, R=eye1, Qf=eye2)
    with pytest.raises(ValueError, match=r"A must have shape \[2, 2\].*\[4, 2, 2\].*\[2, 3\]"):
        lqr(**{**ok, "A": np.ones((2, 3))}, horizon=4)
    with pytest.raises(ValueError, match=r"B must have shape \[n, m\] or \[T, n, m\]"):
        lqr(**{**ok, "B": np.ones(2)}, horizon=4)
    with pytest.raises(ValueError, match=r"Q must have shape .*time-varying over the horizon 4"):
        lqr(**{**ok, "Q": np.ones((3, 2, 2))}, horizon=4)
    with pytest.raises(ValueError, match=r"R must have shape \[1, 1\]"):
        lqr(**{**ok, "R": eye2}, horizon=4)
    with pytest.raises(ValueError, match=r"Qf must have shape \[2, 2\]"):
        lqr(**{**ok, "Qf": eye1}, horizon=4)
    with pytest.raises(ValueError, match=r"N must have shape \[2, 1\]"):
        lqr(**ok, horizon=4, N=np.ones((1, 2)))
    with pytest.raises(ValueError, match=r"q must have shape \[2\]"):
        lqr(**ok, horizon=4, q=np.ones(3))
    with pytest.raises(ValueError, match=r"qf must have shape \[2\]"):
        lqr(**ok, horizon=4, qf=np.ones((4, 2)))
    with pytest.raises(ValueError, match="horizon must be a Python int >= 1"):
        lqr(**ok, horizon=0)
    with pytest.raises(ValueError, match="horizon must be a Python int >= 1"):
        lqr(**ok, horizon=2.0)
    sol = lqr(**ok, horizon=4)
    with pytest.raises(ValueError, match=r"x0 must have shape \[2\]"):
        lqr_cost(sol, np.ones(3))
    with pytest.raises(ValueError, match=r"cov must have shape \[2, 2\]"):
        lqr_expected_cost(sol, np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match=r"states of shape \[\.\.\., 2\]"):
        sol.controller.act(0, np.ones((5, 3)))


# --------------------------------------------------------------------------------------------
# iLQR


def lq_as_callables(pr):
    """The time-invariant LQ problem ``pr`` as iLQR callbacks (no dynamics offset)."""
    A, B, Q, R, N, q, r = (jnp.asarray(pr[name]) for name in "A B Q R N q r".split())
    Qf, qf = jnp.asarray(pr["Qf"]), jnp.asarray(pr["qf"])

    def dynamics(x, u):
        return A @ x + B @ u

    def cost(x, u):
        return 0.5 * x @ Q @ x + x @ N @ u + 0.5 * u @ R @ u + q @ x + r @ u

    def terminal_cost(x):
        return 0.5 * x @ Qf @ x + qf @ x

    return dynamics, cost, terminal_cost


@pytest.mark.x64
@pytest.mark.slow
def test_ilqr_on_a_linear_quadratic_problem_is_lqr():
    """Reference: :func:`lqr` on the same problem. iLQR takes the full Newton step in its first
    iteration and stops at the second (2 iterations), with the LQR gains, offsets, trajectory
    and cost; inactive bounds change nothing."""
    horizon = 8
    pr = random_lq_problem(horizon=horizon, seed=13, time_varying=False)
    pr["c"] = np.zeros(3)
    dynamics, cost, terminal_cost = lq_as_callables(pr)
    sol = solve(pr, horizon)
    x0 = np.random.default_rng(14).standard_normal(3)
    U0 = np.random.default_rng(15).standard_normal((horizon, 2))
    for bounds in ({}, dict(action_low=-1e3, action_high=1e3)):
        run = functools.partial(ilqr, dynamics, cost, terminal_cost=terminal_cost, **bounds)
        res = jax.jit(run)(x0, U0)  # one compiled program in jit mode, eager in fast mode
        assert bool(res.converged) and int(res.iterations) == 2
        np.testing.assert_allclose(res.controller.K, sol.controller.K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.controller.k, sol.controller.k, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(float(res.cost), float(lqr_cost(sol, x0)), rtol=1e-10)
        u_lqr = [sol.controller.act(t, res.states[t]) for t in range(horizon)]
        np.testing.assert_allclose(res.actions, np.stack(u_lqr), rtol=1e-9, atol=1e-9)
        costs = np.asarray(res.costs_per_iteration)
        assert costs.shape == (100,) and np.all(np.isnan(costs[2:]))
        np.testing.assert_allclose(costs[:2], float(res.cost), rtol=1e-12)


@pytest.mark.x64
@pytest.mark.slow
def test_ilqr_respects_active_action_bounds():
    """With tight bounds every action stays inside them, the cost never increases over the
    iterations and is no lower than the unconstrained LQR optimum (a relaxation)."""
    horizon = 8
    pr = random_lq_problem(horizon=horizon, seed=16, time_varying=False)
    pr["c"] = np.zeros(3)
    dynamics, cost, terminal_cost = lq_as_callables(pr)
    x0 = 3.0 * np.random.default_rng(17).standard_normal(3)
    run = functools.partial(
        ilqr,
        dynamics,
        cost,
        terminal_cost=terminal_cost,
        action_low=-0.3,
        action_high=np.array([0.3, 0.2]),
        max_iterations=20,
    )
    res = jax.jit(run)(x0, np.zeros((horizon, 2)))
    u = np.asarray(res.actions)
    assert np.all(u >= -0.3 - 1e-12) and np.all(u[:, 0] <= 0.3 + 1e-12)
    assert np.all(u[:, 1] <= 0.2 + 1e-12)
    assert np.any(np.isclose(np.abs(u), [0.3, 0.2]))  # the bounds are active
    costs = np.asarray(res.costs_per_iteration)[: int(res.iterations)]
    assert np.all(np.diff(costs) <= 0)
    assert float(res.cost) >= float(lqr_cost(solve(pr, horizon), x0)) - 1e-10


def pendulum_problem(horizon=200):
    params = pendulum.thesis_params()
    dynamics = functools.partial(pendulum.dynamics, params)
    cost = functools.partial(pendulum.cost, params)

    def terminal_cost(x):
        return cost(x, jnp.zeros(1, x.dtype))

    solver = functools.partial(
        ilqr,
        dynamics,
        cost,
        terminal_cost=terminal_cost,
        action_low=-params.max_torque,
        action_high=params.max_torque,
    )
    return params, dynamics, cost, terminal_cost, solver


def upright_error(theta):
    """Distance to upright (theta = 0 mod 2 pi)."""
    return np.abs(np.mod(np.asarray(theta) + np.pi, 2 * np.pi) - np.pi)


@pytest.mark.x64
@pytest.mark.compiled
def test_ilqr_swings_up_the_thesis_pendulum():
    """From x0 = (3.1, 0) and U0 = 0, iLQR (with the torque bounds) converges to a swing-up:
    the final state is within 0.1 rad of upright, the cost is far below the zero-action cost
    (computed: about 4 per step, 803 in all), it never increases over the iterations, and the
    returned controller reproduces the trajectory in closed loop."""
    horizon = 200
    _, dynamics, cost, terminal_cost, solver = pendulum_problem(horizon)
    x0 = jnp.array([3.1, 0.0])
    U0 = jnp.zeros((horizon, 1))
    res = jax.jit(solver)(x0, U0)

    def rollout(ctrl):
        def step(x, t):
            u = jnp.clip(ctrl.act(t, x), -2.0, 2.0)
            return dynamics(x, u), (x, cost(x, u))

        x_T, (X, C) = jax.lax.scan(step, x0, jnp.arange(horizon))
        return jnp.concatenate([X, x_T[None]]), jnp.sum(C) + terminal_cost(x_T)

    zero_ctrl = LinearController(jnp.zeros((horizon, 1, 2)), jnp.zeros((horizon, 1)))
    _, zero_cost = jax.jit(rollout)(zero_ctrl)
    assert 790.0 < float(zero_cost) < 810.0
    assert bool(res.converged)
    assert upright_error(res.states[-1, 0]) < 0.1
    assert float(res.cost) < 0.5 * float(zero_cost)
    costs = np.asarray(res.costs_per_iteration)[: int(res.iterations)]
    assert costs.size > 3 and np.all(np.diff(costs) <= 0) and costs[-1] == float(res.cost)
    X, J = jax.jit(rollout)(res.controller)
    np.testing.assert_allclose(X, res.states, atol=1e-6)
    np.testing.assert_allclose(float(J), float(res.cost), rtol=1e-9)


@pytest.mark.x64
@pytest.mark.compiled
def test_ilqr_refines_the_energy_swing_up_to_a_first_order_optimum():
    """Warm-started from the actions of the energy-pumping swing-up heuristic, iLQR lowers its
    cost, holds the pendulum within 0.1 rad of upright over the last 100 steps, and is
    first-order optimal: the central finite-difference gradient of the closed-loop cost with
    respect to the offsets k_t is small at the steps whose action is inside the bounds."""
    horizon = 200
    params, dynamics, cost, terminal_cost, solver = pendulum_problem(horizon)
    x0 = jnp.array([3.1, 0.0])

    def heuristic_step(x, t):
        del t
        u = pendulum.swing_up_policy(params, pendulum.observe(params, x))
        return dynamics(x, u), (u, cost(x, u))

    x_T, (U0, C0) = jax.jit(lambda: jax.lax.scan(heuristic_step, x0, jnp.arange(horizon)))()
    heuristic_cost = float(jnp.sum(C0) + terminal_cost(x_T))
    res = jax.jit(solver)(x0, U0)

    def closed_loop_cost(dk):
        def step(x, inputs):
            t, dk_t = inputs
            u = jnp.clip(res.controller.act(t, x) + dk_t, -2.0, 2.0)
            return dynamics(x, u), cost(x, u)

        x_T, C = jax.lax.scan(step, x0, (jnp.arange(horizon), dk))
        return jnp.sum(C) + terminal_cost(x_T)

    eps = 1e-5
    E = eps * np.eye(horizon)[:, :, None]
    batch = jax.jit(jax.vmap(closed_loop_cost))
    fd = (np.asarray(batch(jnp.asarray(E))) - np.asarray(batch(jnp.asarray(-E)))) / (2 * eps)
    assert bool(res.converged)
    assert float(res.cost) < heuristic_cost < 200.0
    assert np.all(upright_error(res.states[-100:, 0]) < 0.1)
    free = np.abs(np.asarray(res.actions[:, 0])) < 2.0 - 1e-2
    assert free.sum() > 50
    assert np.abs(fd[free]).max() < 0.1


@pytest.mark.x64
@pytest.mark.compiled
def test_ilqr_vmap_over_initial_states_equals_single_runs():
    """A vmap over 4 initial states gives the 4 single runs (masked while_loop)."""
    horizon = 40
    *_, solver = pendulum_problem(horizon)
    solve_one = functools.partial(solver, max_iterations=30)
    x0s = jnp.array([[3.1, 0.0], [2.5, 0.5], [1.0, -1.0], [0.3, 0.0]])
    U0 = jnp.zeros((horizon, 1))
    batched = jax.jit(jax.vmap(solve_one, in_axes=(0, None)))(x0s, U0)
    single = jax.jit(solve_one)
    iterations = []
    for i in range(4):
        one = single(x0s[i], U0)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(np.asarray(b)[i], a, rtol=1e-7, atol=1e-8)
        iterations.append(int(one.iterations))
    assert len(set(iterations)) > 1  # the runs stop at different iterations


@pytest.mark.compiled
def test_ilqr_is_one_compiled_loop():
    """Under jax.jit the dynamics are traced the same number of times for 3 and for 30
    iterations (the iterations are a lax.while_loop, not unrolled), and not again on a second
    call with new values."""

    def count_traces(max_iterations):
        traces = []

        def dynamics(x, u):  # a fresh function, so no trace cache is shared between runs
            traces.append(1)
            return 0.9 * x + u

        def cost(x, u):
            return jnp.sum(x**2) + jnp.sum(u**2)

        run = jax.jit(lambda x0, U0: ilqr(dynamics, cost, x0, U0, max_iterations=max_iterations))
        res = run(jnp.ones(2), jnp.zeros((5, 2)))
        first = len(traces)
        run(2.0 * jnp.ones(2), jnp.ones((5, 2)))
        assert len(traces) == first
        return first, int(res.iterations)

    (few, it_few), (many, it_many) = count_traces(3), count_traces(30)
    assert few == many
    assert it_few <= 3 and it_many <= 30


def test_ilqr_rejects_bad_inputs():
    """Clear ValueErrors for wrong shapes of x0, U0, the bounds and the callbacks' outputs."""

    def dynamics(x, u):
        return x + jnp.sum(u)

    def cost(x, u):
        return jnp.sum(x**2) + jnp.sum(u**2)

    x0, U0 = jnp.ones(2), jnp.zeros((4, 1))
    with pytest.raises(ValueError, match=r"x0 must have shape \[n\] \(vmap ilqr for a batch\)"):
        ilqr(dynamics, cost, jnp.ones((3, 2)), U0)
    with pytest.raises(ValueError, match=r"U0 must have shape \[T, m\]"):
        ilqr(dynamics, cost, x0, jnp.zeros(4))
    with pytest.raises(ValueError, match=r"dynamics\(x \[2\], u \[1\]\) must return shape \[2\]"):
        ilqr(lambda x, u: jnp.concatenate([x, u]), cost, x0, U0)
    with pytest.raises(ValueError, match=r"cost\(x \[2\], u \[1\]\) must return a scalar"):
        ilqr(dynamics, lambda x, u: x**2, x0, U0)
    with pytest.raises(ValueError, match=r"terminal_cost\(x \[2\]\) must return a scalar"):
        ilqr(dynamics, cost, x0, U0, terminal_cost=lambda x: x)
    with pytest.raises(ValueError, match=r"action_low must be a scalar or have shape \[1\]"):
        ilqr(dynamics, cost, x0, U0, action_low=jnp.zeros(3))
    with pytest.raises(ValueError, match="max_iterations must be >= 1"):
        ilqr(dynamics, cost, x0, U0, max_iterations=0)
    with pytest.raises(ValueError, match="step_sizes must be a non-empty sequence"):
        ilqr(dynamics, cost, x0, U0, step_sizes=())
