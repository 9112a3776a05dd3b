"""Balance at the goal with the LQR of a model's linearisation there (the "catch").

A swing-up controller planned over a whole episode is time-indexed: its gains and offsets
``u_t = K_t x + k_t`` expect the state the plan predicted at ``t``. On a learned model that
prediction drifts, and a real pendulum that swung up a little early or late, or sits a little
off the model's equilibrium, is pushed by the plan's offsets until it falls: on the Qube the
loop's plans swing up and hold for 300-550 steps of 600, then fall (mean return about 500,
0 of 10 episodes up). The classical remedy (the energy swing-up with an LQR catch of
Astrom and Furuta, Quanser's own demo) balances with a time-invariant LQR once the pendulum is
near upright. :func:`balance_lqr` builds that LQR from any differentiable model (the loop's
fitted SNGP mean): ``A``, ``B`` are the model's Jacobians at the goal, ``Q``, ``R`` (and the
cross term) the planning cost's Hessians there, and the gain is the infinite-horizon one
(the discrete algebraic Riccati equation's stabilising solution). :func:`with_catch`
switches a policy to it within ``zone`` of upright.

The goal is an equilibrium of the *system* (upright and at rest, zero action): the model's
own offset there, ``f(goal, 0) - goal``, is model error and is left out of the law
``u = -K (x - goal)`` (angle differences wrapped to ``[-pi, pi)``).

The Riccati solve is a doubling iteration in JAX (jittable; tested against scipy's
``solve_discrete_are`` in ``tests/control/test_catch.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Catch", "balance_lqr", "with_catch"]


class Catch(NamedTuple):
    """The balancing law ``u = -K (x - goal)`` within ``zone`` rad of upright.

    Attributes:
        K: ``[m, n]`` the infinite-horizon LQR gain (``u = -K dx``).
        goal: ``[n]`` the equilibrium it balances at.
        zone: ``[]`` the catch acts where the pendulum is within ``zone`` rad of upright.
        converged: ``[]`` bool, the Riccati solve converged (a small residual, a finite
            gain); a catch that did not converge does not act (:func:`with_catch`).
    """

    K: jax.Array
    goal: jax.Array
    zone: jax.Array
    converged: jax.Array

    def as_dict(self) -> dict:
        """JSON values (lists, floats, a bool), e.g. to store beside a policy."""
        import numpy as np

        return {
            "K": np.asarray(self.K, np.float64).tolist(),
            "goal": np.asarray(self.goal, np.float64).tolist(),
            "zone": float(self.zone),
            "converged": bool(self.converged),
        }

    @classmethod
    def from_dict(cls, d: dict, dtype=jnp.float32) -> Catch:
        """The inverse of :meth:`as_dict` (arrays of ``dtype``, default float32); a missing
        key is a ValueError."""
        missing = [k for k in cls._fields if k not in d]
        if missing:
            raise ValueError(f"a stored catch lacks {missing}")
        return cls(
            jnp.asarray(d["K"], dtype),
            jnp.asarray(d["goal"], dtype),
            jnp.asarray(d["zone"], dtype),
            jnp.asarray(bool(d["converged"])),
        )

    def action(self, x: jax.Array, angle_dims: tuple[int, ...] = ()) -> jax.Array:
        """``-K (x - goal)`` for ``x [n]`` -> ``[m]``, the angle differences wrapped."""
        return -(self.K @ _difference(x, self.goal, angle_dims))


def _difference(x, goal, angle_dims):
    dx = jnp.asarray(x) - jnp.asarray(goal, jnp.asarray(x).dtype)
    for d in angle_dims:
        dx = dx.at[d].set(jnp.mod(dx[d] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    return dx


def _dare(A, B, Q, R, N, iterations: int):
    """``P`` of the discrete algebraic Riccati equation with cross term ``N`` by the
    structure-preserving doubling algorithm (Chu et al. 2004), and its relative residual.

    Written here because scipy's ``solve_discrete_are`` runs on the host, outside ``jit``,
    and the plain recursion (:func:`jmbrl.control.lqr` over a long horizon) needs thousands
    of steps where doubling needs ``iterations`` (each doubles the horizon: 40 cover 2^40)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    R_inv_N = jnp.linalg.solve(R, N.T)  # [m, n]
    A_k = A - B @ R_inv_N  # the cross term folded in
    G_k = B @ jnp.linalg.solve(R, B.T)
    H_k = Q - N @ R_inv_N

    def double(_, carry):
        A_k, G_k, H_k = carry
        W = eye + G_k @ H_k
        W_A = jnp.linalg.solve(W, A_k)  # W^-1 A
        W_G = jnp.linalg.solve(W, G_k)  # W^-1 G
        return (
            A_k @ W_A,
            G_k + A_k @ W_G @ A_k.T,
            H_k + A_k.T @ H_k @ W_A,
        )

    _, _, P = jax.lax.fori_loop(0, iterations, double, (A_k, G_k, H_k))
    P = 0.5 * (P + P.T)
    gain = jnp.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    residual = A.T @ P @ A - (A.T @ P @ B + N) @ gain + Q - P
    relative = jnp.max(jnp.abs(residual)) / jnp.maximum(jnp.max(jnp.abs(P)), 1e-30)
    return gain, relative


def balance_lqr(
    dynamics: Callable[[jax.Array, jax.Array], jax.Array],
    cost: Callable[[jax.Array, jax.Array], jax.Array],
    goal: jax.Array,
    zone: float,
    action_dim: int,
    iterations: int = 40,
) -> Catch:
    """The :class:`Catch` of ``dynamics(x [n], u [m]) -> x' [n]`` at ``goal [n]`` (action 0).

    Args:
        dynamics: the (model's mean) step, differentiable.
        cost: the stage cost ``cost(x, u) -> []`` whose Hessians at ``(goal, 0)`` weigh the
            LQR (e.g. the planning problem's, the barrier's flat centre included).
        goal: ``[n]`` the upright equilibrium.
        zone: half-width (rad) of the region around upright where the catch acts.
        action_dim: ``m``.
        iterations: doubling steps of the Riccati solve (each doubles the horizon).

    Returns:
        :class:`Catch`; ``converged`` False (and the gain possibly not finite) where the
        linearisation has no stabilising solution (the Riccati residual is not below
        ``1e-4`` relative in float32, ``1e-8`` in float64). Never raises for that, traced
        or not.
    """
    goal = jnp.asarray(goal)
    u0 = jnp.zeros((action_dim,), goal.dtype)
    A = jax.jacfwd(dynamics, 0)(goal, u0)
    B = jax.jacfwd(dynamics, 1)(goal, u0)
    Q = jax.hessian(cost, 0)(goal, u0)
    R = jax.hessian(cost, 1)(goal, u0)
    N = jax.jacfwd(jax.grad(cost, 0), 1)(goal, u0)  # [n, m], the x^T N u term
    gain, relative = _dare(A, B, 0.5 * (Q + Q.T), 0.5 * (R + R.T), N, int(iterations))
    tol = 1e-8 if goal.dtype == jnp.float64 else 1e-4
    converged = jnp.all(jnp.isfinite(gain)) & (relative < tol)
    return Catch(gain, goal, jnp.asarray(zone, goal.dtype), converged)


def with_catch(
    policy: Callable,
    catch: Catch,
    angle_from_upright: Callable[[jax.Array], jax.Array],
    angle_dims: tuple[int, ...] = (),
) -> Callable:
    """``policy(key, x, t) -> u`` switched to ``catch`` where
    ``|angle_from_upright(x)| < catch.zone`` (and the catch converged)."""

    def caught(key, x, t):
        near = (jnp.abs(angle_from_upright(x)) < catch.zone) & catch.converged
        return jnp.where(near, catch.action(x, angle_dims), policy(key, x, t))

    return caught
