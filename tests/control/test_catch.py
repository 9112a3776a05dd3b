"""The LQR catch (:mod:`jmbrl.control.catch`).

References: scipy's ``solve_discrete_are`` (with the cross term) for the infinite-horizon
gain; the switch written out in NumPy; the true Qube's closed-loop eigenvalues at upright.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jmbrl.control import balance_lqr, with_catch

A = np.array([[1.0, 0.1, 0.0], [0.2, 1.05, 0.1], [0.0, 0.0, 0.9]])
B = np.array([[0.0], [0.1], [0.3]])
Q = np.diag([2.0, 1.0, 0.5])
R = np.array([[0.3]])
N = np.array([[0.05], [0.0], [-0.02]])


def _quadratic_cost(x, u):
    return 0.5 * x @ Q @ x + x @ N @ u + 0.5 * u @ R @ u


@pytest.mark.x64
def test_balance_lqr_is_the_dare_gain_with_the_cross_term():
    """Reference: scipy's DARE solution, K = (R + B'PB)^-1 (B'PA + N'), at an offset goal
    (the linearisation of an affine system is the same anywhere)."""
    goal = np.array([0.5, -1.0, 2.0])

    def dynamics(x, u):
        return jnp.asarray(A) @ (x - goal) + jnp.asarray(B) @ u + goal

    def cost(x, u):
        return _quadratic_cost(x - goal, u)

    catch = balance_lqr(dynamics, cost, jnp.asarray(goal), 0.3, 1)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    want = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    np.testing.assert_allclose(catch.K, want, rtol=1e-8)
    assert bool(catch.converged)
    np.testing.assert_allclose(catch.action(goal + np.array([0.1, 0.0, 0.0])), -want[:, 0] * 0.1)


@pytest.mark.x64
def test_an_unstabilisable_linearisation_is_flagged_not_raised():
    """Reference: an unstable mode the input cannot reach (B = 0 on it): no stabilising gain,
    the recursion diverges; under jit that is ``converged`` False."""
    A_bad = np.diag([1.2, 0.5])
    B_bad = np.array([[0.0], [1.0]])

    def dynamics(x, u):
        return jnp.asarray(A_bad) @ x + jnp.asarray(B_bad) @ u

    def cost(x, u):
        return 0.5 * x @ x + 0.5 * u @ u

    catch = jax.jit(lambda g: balance_lqr(dynamics, cost, g, 0.3, 1))(jnp.zeros(2))
    assert not bool(catch.converged)


@pytest.mark.x64
def test_with_catch_switches_within_the_zone_and_wraps_the_angles():
    """Reference: the switch in NumPy: inside the zone ``-K wrap(x - goal)``, outside the
    wrapped policy's action."""
    catch = balance_lqr(
        lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u, _quadratic_cost,
        jnp.array([0.0, np.pi, 0.0]), 0.25, 1,
    )  # fmt: skip
    catch = catch._replace(goal=jnp.array([0.0, np.pi, 0.0]))

    def base(key, x, t):
        return jnp.array([7.0])

    def upright(x):
        return jnp.mod(x[1], 2 * jnp.pi) - jnp.pi

    policy = with_catch(base, catch, upright, angle_dims=(1,))
    K = np.asarray(catch.K)
    for x in ([0.1, np.pi + 0.2, -0.3], [0.1, -np.pi + 0.1, 0.0], [0.0, np.pi - 0.3, 0.0]):
        x = np.array(x)
        dx = x - np.array([0.0, np.pi, 0.0])
        dx[1] = np.mod(dx[1] + np.pi, 2 * np.pi) - np.pi
        inside = abs(dx[1]) < 0.25
        want = -K @ dx if inside else np.array([7.0])
        np.testing.assert_allclose(policy(None, jnp.asarray(x), 0), want, rtol=1e-10)
    # a catch that did not converge never acts
    off = with_catch(base, catch._replace(converged=jnp.asarray(False)), upright, (1,))
    np.testing.assert_array_equal(off(None, jnp.array([0.0, np.pi, 0.0]), 0), [7.0])


@pytest.mark.x64
def test_the_catch_of_the_true_qube_stabilises_it_at_upright():
    """Reference: the eigenvalues of the true Qube's closed loop ``A - B K`` (finite
    differences of its step, independent of jax's Jacobians) inside the unit circle."""
    from jmbrl.envs import make, qube

    env = make("Qube-100-v0")

    def step(x, u):
        return env.dynamics(env.params, x, u)

    goal = jnp.asarray(env.upright_state, jnp.float64)
    catch = balance_lqr(step, lambda x, u: qube.cost(env.params, x, u), goal, 0.35, 1)
    eps, n = 1e-6, 4
    A_fd = np.stack(
        [(np.asarray(step(goal + eps * e, jnp.zeros(1))) - np.asarray(step(goal - eps * e,
          jnp.zeros(1)))) / (2 * eps) for e in np.eye(n)], axis=1)  # fmt: skip
    B_fd = np.asarray(step(goal, jnp.ones(1) * eps)) - np.asarray(step(goal, -jnp.ones(1) * eps))
    B_fd = (B_fd / (2 * eps))[:, None]
    assert np.max(np.abs(np.linalg.eigvals(A_fd))) > 1.0  # upright is unstable without it
    closed = A_fd - B_fd @ np.asarray(catch.K)
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 1.0
    assert bool(catch.converged)
