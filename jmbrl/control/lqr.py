"""Finite-horizon LQR and iterative LQR (iLQR): the baselines of the I2C trajectory optimiser.

Notation (kernel-local, as in trajax and the papers): state dimension ``n``, action dimension
``m``, horizon ``T``; trajectories are time-major, ``x [T+1, n]``, ``u [T, m]``, gains
``K [T, m, n]``.

**LQR.** :func:`lqr` solves the time-varying linear-quadratic problem ::

    minimise_u   sum_{t=0}^{T-1} l_t(x_t, u_t)  +  1/2 x_T^T Qf x_T + qf^T x_T
    subject to   x_{t+1} = A_t x_t + B_t u_t + c_t,        x_0 given,

    l_t(x, u) = 1/2 x^T Q_t x + x^T N_t u + 1/2 u^T R_t u + q_t^T x + r_t^T u

by the backward Riccati recursion. The value function is quadratic,
``V_t(x) = 1/2 x^T P_t x + p_t^T x + v_t`` with ``P_T = Qf, p_T = qf, v_T = 0``, and for
``t = T-1, ..., 0`` (``P, p, v`` on the right-hand side are ``P_{t+1}, p_{t+1}, v_{t+1}``)::

    Q_xx = Q + A^T P A          Q_uu = R + B^T P B          Q_ux = N^T + B^T P A
    Q_x  = q + A^T (P c + p)    Q_u  = r + B^T (P c + p)
    K_t  = -Q_uu^-1 Q_ux        k_t  = -Q_uu^-1 Q_u         (optimal u_t = K_t x_t + k_t)
    P_t  = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K
    p_t  = Q_x  + K^T Q_uu k + K^T Q_u  + Q_ux^T k
    v_t  = v + p^T c + 1/2 c^T P c + k^T Q_u + 1/2 k^T Q_uu k

The ``P_t, p_t`` updates are Tassa et al.'s (2012, eq. 11) form, the value of the policy
``(K, k)`` under the quadratic model; for the optimal gains they reduce to the textbook
``P_t = Q_xx - Q_ux^T Q_uu^-1 Q_ux`` and ``p_t = Q_x - Q_ux^T Q_uu^-1 Q_u``, and they stay
correct when ``Q_uu`` is regularised (iLQR below). ``Q_uu`` must be symmetric positive definite
at every step; it is factorised by Cholesky. The optimal cost from ``x_0`` is ``V_0(x_0)``
(:func:`lqr_cost`); for a Gaussian ``x_0 ~ N(mean, cov)`` the expected optimal cost is
``V_0(mean) + 1/2 tr(P_0 cov)`` (:func:`lqr_expected_cost`, the state feedback sees ``x_0``).

**iLQR.** :func:`ilqr` (Li & Todorov 2004; Tassa, Erez & Todorov 2012) minimises
``J(U) = sum_t cost(x_t, u_t) + terminal_cost(x_T)`` for ``x_{t+1} = dynamics(x_t, u_t)``. Each
iteration

1. linearises the dynamics (``jax.jacfwd``) and quadratises the cost (``jax.grad``,
   ``jax.hessian``, with the cross term ``l_xu``) along the current trajectory ``(X, U)``;
   by default each stage Hessian ``[[l_xx, l_xu], [l_ux, l_uu]]`` and the terminal one are
   projected onto the PSD cone (``make_psd``), so the LQ subproblem is convex;
2. solves the LQ problem in the deviations ``dx, du`` (``c = 0``) by the recursion above, with
   Levenberg-Marquardt regularisation ``Q_uu + mu I`` in the gains (``mu`` increased when
   ``Q_uu + mu I`` is not positive definite or the line search fails, decreased after a
   successful step, by Tassa et al.'s schedule); with action bounds the feed-forward step is
   clamped, ``k_t = clip(U_t + k_t) - U_t``, and the feedback rows of the clamped action
   dimensions are zeroed before the value update (a cheap stand-in for box-DDP);
3. rolls out ``u_t = clip(U_t + alpha k_t + K_t (x_t - X_t))`` for every step size ``alpha`` of
   a fixed set at once (``vmap``) and keeps the cheapest roll-out if it lowers the cost (so the
   cost never increases);
4. stops (``converged``) when an accepted step lowers the cost by less than ``tol`` relative,
   or when, with ``mu <= mu_min``, the decrease the quadratic model predicts for a full step,
   ``-(sum k^T Q_u + 1/2 k^T Q_uu k)``, is below ``tol`` relative; it gives up (unconverged)
   after ``max_iterations`` or once ``mu > mu_max``.

iLQR is a local method: on non-convex problems (the pendulum swing-up) the optimum it finds
depends on ``U0``.

The whole optimisation is one ``lax.while_loop``, so ``jax.jit`` of a closure over
:func:`ilqr` compiles to one program and ``jax.vmap`` over ``x0`` solves a batch of initial
states (finished problems are masked, so each equals its single run).

References:
    W. Li and E. Todorov, "Iterative linear quadratic regulator design for nonlinear
    biological movement systems", ICINCO 2004.
    Y. Tassa, T. Erez and E. Todorov, "Synthesis and stabilization of complex behaviors
    through online trajectory optimization", IROS 2012 (regularisation, eq. 10-11; line
    search and schedule, section II-F).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve

from jmbrl.inference.linalg import is_concrete, symmetrize

__all__ = [
    "DEFAULT_STEP_SIZES",
    "ILQRResult",
    "LQRSolution",
    "LinearController",
    "ilqr",
    "lqr",
    "lqr_cost",
    "lqr_expected_cost",
]

#: Line-search step sizes of :func:`ilqr`, ``10^linspace(0, -3, 11)`` (Tassa et al. 2012).
DEFAULT_STEP_SIZES: tuple[float, ...] = tuple(float(a) for a in 10.0 ** np.linspace(0, -3, 11))


class LinearController(NamedTuple):
    """A time-varying affine state feedback ``u_t = K_t x_t + k_t``.

    Attributes:
        K: ``[T, m, n]`` feedback gains.
        k: ``[T, m]`` offsets.
    """

    K: jax.Array
    k: jax.Array

    def act(self, t, x: jax.Array) -> jax.Array:
        """The action at step ``t``.

        Args:
            t: ``[]`` integer time index in ``[0, T)`` (may be traced, e.g. a scan counter).
            x: ``[..., n]`` state(s), any batch shape.

        Returns:
            ``[..., m]`` actions ``K_t x + k_t``.
        """
        x = jnp.asarray(x)
        n = self.K.shape[-1]
        if x.ndim < 1 or x.shape[-1] != n:
            raise ValueError(
                f"LinearController.act expects states of shape [..., {n}], got {x.shape}"
            )
        K_t = jnp.take(self.K, t, axis=0)
        k_t = jnp.take(self.k, t, axis=0)
        return jnp.einsum("mn,...n->...m", K_t, x) + k_t


class LQRSolution(NamedTuple):
    """The solution of :func:`lqr`: the optimal controller and the quadratic value function
    ``V_t(x) = 1/2 x^T P_t x + p_t^T x + value_const_t``.

    Attributes:
        controller: the optimal :class:`LinearController` (``K [T, m, n]``, ``k [T, m]``).
        P: ``[T+1, n, n]`` value Hessians (``P_T = Qf``).
        p: ``[T+1, n]`` value gradients at ``x = 0`` (``p_T = qf``).
        value_const: ``[T+1]`` value constants (``value_const_T = 0``).
    """

    controller: LinearController
    P: jax.Array
    p: jax.Array
    value_const: jax.Array


class ILQRResult(NamedTuple):
    """The result of :func:`ilqr`.

    Attributes:
        controller: :class:`LinearController` around the final trajectory: ``K_t`` is the
            (regularised) LQR gain of the local model at ``(states, actions)`` and
            ``k_t = actions_t - K_t states_t``, so ``controller.act(t, states[t]) ==
            actions[t]``. Action bounds are *not* applied by ``act``; clip its output.
        states: ``[T+1, n]`` final state trajectory (``states[0] = x0``).
        actions: ``[T, m]`` final actions (within the bounds, if given).
        cost: ``[]`` total cost of the final trajectory.
        iterations: ``[]`` int, number of iterations run (backward + forward passes).
        converged: ``[]`` bool, True when a stopping test on ``tol`` was met (False when
            ``max_iterations`` ran out or the regularisation exceeded ``mu_max``).
        costs_per_iteration: ``[max_iterations]`` the cost after iteration ``i`` (unchanged
            when its step was rejected); NaN for iterations not run.
    """

    controller: LinearController
    states: jax.Array
    actions: jax.Array
    cost: jax.Array
    iterations: jax.Array
    converged: jax.Array
    costs_per_iteration: jax.Array


# --------------------------------------------------------------------------------------------
# The Riccati recursion (shared by lqr and ilqr)


class _LQProblem(NamedTuple):
    """Time-varying LQ data, every field with a leading ``T`` axis (see the module docstring):
    ``A [T,n,n], B [T,n,m], Q [T,n,n], R [T,m,m], N [T,n,m], q [T,n], r [T,m], c [T,n]``."""

    A: jax.Array
    B: jax.Array
    Q: jax.Array
    R: jax.Array
    N: jax.Array
    q: jax.Array
    r: jax.Array
    c: jax.Array


class _Backward(NamedTuple):
    K: jax.Array  # [T, m, n]
    k: jax.Array  # [T, m]
    P: jax.Array  # [T+1, n, n]
    p: jax.Array  # [T+1, n]
    value_const: jax.Array  # [T+1]
    ok: jax.Array  # [T] bool, Q_uu + mu I positive definite at step t
    dv_linear: jax.Array  # [T] k^T Q_u
    dv_quadratic: jax.Array  # [T] k^T Q_uu k


def _riccati_step(P, p, v, data: _LQProblem, mu, clamp=None):
    """One backward step ``(P, p, v)_{t+1} -> (P, p, v)_t`` and the gains (module docstring)."""
    A, B, Q, R, N, q, r, c = data
    n, m = B.shape
    Pc_p = P @ c + p
    PA = P @ A
    Qxx = Q + A.T @ PA
    Quu = R + B.T @ (P @ B)
    Qux = N.T + B.T @ PA
    Qx = q + A.T @ Pc_p
    Qu = r + B.T @ Pc_p
    Quu_reg = symmetrize(Quu) + mu * np.eye(m, dtype=Quu.dtype)
    # NaN when Q_uu + mu I is not positive definite (then ok is False)
    factor = jax.lax.linalg.cholesky(Quu_reg, symmetrize_input=False)
    gains = -cho_solve((factor, True), jnp.concatenate([Qux, Qu[:, None]], axis=1))
    ok = jnp.all(jnp.isfinite(gains))
    K, k = gains[:, :n], gains[:, n]
    if clamp is not None:
        u, low, high = clamp
        u_new = u + k
        clamped = (u_new < low) | (u_new > high)
        k = jnp.clip(u_new, low, high) - u
        K = jnp.where(clamped[:, None], 0.0, K)
    KtQuu = K.T @ Quu
    P_t = symmetrize(Qxx + KtQuu @ K + K.T @ Qux + Qux.T @ K)
    p_t = Qx + KtQuu @ k + K.T @ Qu + Qux.T @ k
    dv_linear = k @ Qu
    dv_quadratic = k @ (Quu @ k)
    v_t = v + p @ c + 0.5 * (c @ (P @ c)) + dv_linear + 0.5 * dv_quadratic
    return P_t, p_t, v_t, K, k, ok, dv_linear, dv_quadratic


def _index(tree, t):
    """Every leaf at time ``t`` (``x[t]``), with ``t`` an array operand.

    The scans below carry ``t`` and index with it instead of scanning over ``xs``: with jit
    disabled, ``lax.scan`` slices ``xs`` with a static index, which compiles one slice per step
    and per array on first use (seconds for a 100-step horizon); a dynamic index compiles once.
    """
    return jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, t, keepdims=False), tree)


def _backward(problem: _LQProblem, Qf, qf, mu, clamp=None) -> _Backward:
    """The Riccati recursion over all ``T`` steps (``lax.scan``, ``reverse=True``)."""
    horizon = problem.A.shape[0]

    def step(carry, _):
        t, P, p, v = carry
        data, clamp_t = _index((problem, clamp), t)
        P_t, p_t, v_t, K, k, ok, dv1, dv2 = _riccati_step(P, p, v, data, mu, clamp_t)
        return (t - 1, P_t, p_t, v_t), (P_t, p_t, v_t, K, k, ok, dv1, dv2)

    v_T = jnp.zeros((), Qf.dtype)
    init = (jnp.asarray(horizon - 1, jnp.int32), Qf, qf, v_T)
    _, (P, p, v, K, k, ok, dv1, dv2) = jax.lax.scan(step, init, None, length=horizon, reverse=True)
    P = jnp.concatenate([P, Qf[None]], axis=0)
    p = jnp.concatenate([p, qf[None]], axis=0)
    v = jnp.concatenate([v, v_T[None]], axis=0)
    return _Backward(K, k, P, p, v, ok, dv1, dv2)


def _time_varying(name: str, value, horizon: int, tail: tuple[int, ...], dtype) -> jax.Array:
    """``value`` of shape ``tail`` (time-invariant) or ``(horizon, *tail)`` -> the latter."""
    value = jnp.asarray(value, dtype)
    if value.shape == tail:
        return jnp.broadcast_to(value, (horizon, *tail))
    if value.shape == (horizon, *tail):
        return value
    raise ValueError(
        f"lqr: {name} must have shape {list(tail)} (time-invariant) or "
        f"{[horizon, *tail]} (time-varying over the horizon {horizon}), got {list(value.shape)}"
    )


def lqr(
    A: jax.Array,
    B: jax.Array,
    Q: jax.Array,
    R: jax.Array,
    Qf: jax.Array,
    horizon: int,
    N: jax.Array | None = None,
    q: jax.Array | None = None,
    r: jax.Array | None = None,
    qf: jax.Array | None = None,
    c: jax.Array | None = None,
) -> LQRSolution:
    """Finite-horizon, time-varying discrete LQR by the backward Riccati recursion.

    Every stage argument is either time-invariant (the shape shown) or time-varying with a
    leading ``horizon`` axis (``A [T, n, n]``, ``q [T, n]``, ...). See the module docstring for
    the cost convention and the equations.

    Args:
        A: ``[n, n]`` or ``[T, n, n]`` state matrices.
        B: ``[n, m]`` or ``[T, n, m]`` input matrices.
        Q: ``[n, n]`` or ``[T, n, n]`` state cost Hessians (symmetrised).
        R: ``[m, m]`` or ``[T, m, m]`` action cost Hessians (symmetrised).
        Qf: ``[n, n]`` terminal cost Hessian (symmetrised).
        horizon: ``T``, the number of control steps (a Python int >= 1).
        N: ``[n, m]`` or ``[T, n, m]`` cross term ``x^T N u`` (default 0).
        q: ``[n]`` or ``[T, n]`` linear state cost (default 0).
        r: ``[m]`` or ``[T, m]`` linear action cost (default 0).
        qf: ``[n]`` linear terminal cost (default 0).
        c: ``[n]`` or ``[T, n]`` dynamics offset, ``x_{t+1} = A x + B u + c`` (default 0).

    Returns:
        An :class:`LQRSolution` ``(controller (K [T, m, n], k [T, m]), P [T+1, n, n],
        p [T+1, n], value_const [T+1])``.

    Raises:
        ValueError: for inconsistent shapes or a bad horizon; eagerly (concrete values) also
            when ``R + B^T P B`` is not positive definite at some step. Under tracing that case
            gives NaN gains instead.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ValueError(f"lqr: horizon must be a Python int >= 1, got {horizon!r}")
    horizon = int(horizon)
    B_arr = jnp.asarray(B)
    if B_arr.ndim not in (2, 3):
        raise ValueError(f"lqr: B must have shape [n, m] or [T, n, m], got {list(B_arr.shape)}")
    n, m = B_arr.shape[-2:]
    optional = [x for x in (N, q, r, qf, c) if x is not None]
    dtype = jnp.result_type(float, A, B_arr, Q, R, Qf, *optional)
    zeros = jnp.zeros
    problem = _LQProblem(
        A=_time_varying("A", A, horizon, (n, n), dtype),
        B=_time_varying("B", B_arr, horizon, (n, m), dtype),
        Q=symmetrize(_time_varying("Q", Q, horizon, (n, n), dtype)),
        R=symmetrize(_time_varying("R", R, horizon, (m, m), dtype)),
        N=_time_varying("N", zeros((n, m), dtype) if N is None else N, horizon, (n, m), dtype),
        q=_time_varying("q", zeros(n, dtype) if q is None else q, horizon, (n,), dtype),
        r=_time_varying("r", zeros(m, dtype) if r is None else r, horizon, (m,), dtype),
        c=_time_varying("c", zeros(n, dtype) if c is None else c, horizon, (n,), dtype),
    )
    Qf = jnp.asarray(Qf, dtype)
    if Qf.shape != (n, n):
        raise ValueError(f"lqr: Qf must have shape {[n, n]}, got {list(Qf.shape)}")
    qf = zeros(n, dtype) if qf is None else jnp.asarray(qf, dtype)
    if qf.shape != (n,):
        raise ValueError(f"lqr: qf must have shape {[n]}, got {list(qf.shape)}")
    out = _backward(problem, symmetrize(Qf), qf, jnp.zeros((), dtype))
    if is_concrete(out.ok) and not bool(jnp.all(out.ok)):
        # the failure propagates backwards (NaN), so report the latest failing step
        t = int(np.nonzero(~np.asarray(out.ok))[0].max())
        raise ValueError(
            f"lqr: R + B^T P B is not positive definite at step t = {t} (of {horizon}); "
            "the LQ problem has no unique minimiser"
        )
    return LQRSolution(LinearController(out.K, out.k), out.P, out.p, out.value_const)


def _check_state(solution: LQRSolution, name: str, x: jax.Array, ndim: int) -> jax.Array:
    n = solution.P.shape[-1]
    x = jnp.asarray(x)
    if x.shape != (n,) * ndim:
        raise ValueError(f"lqr_cost: {name} must have shape {[n] * ndim}, got {list(x.shape)}")
    return x


def lqr_cost(solution: LQRSolution, x0: jax.Array) -> jax.Array:
    """The optimal cost-to-go ``V_0(x0) = 1/2 x0^T P_0 x0 + p_0^T x0 + value_const_0``.

    Args:
        solution: from :func:`lqr`.
        x0: ``[n]`` initial state (``vmap`` for a batch).

    Returns:
        ``[]`` the total cost of running ``solution.controller`` from ``x0``.
    """
    x0 = _check_state(solution, "x0", x0, 1)
    return 0.5 * x0 @ (solution.P[0] @ x0) + solution.p[0] @ x0 + solution.value_const[0]


def lqr_expected_cost(solution: LQRSolution, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """The expected optimal cost for a Gaussian initial state ``x0 ~ N(mean, cov)``.

    ``E[V_0(x0)] = V_0(mean) + 1/2 tr(P_0 cov)`` (the controller observes ``x0``).

    Args:
        solution: from :func:`lqr`.
        mean: ``[n]`` initial-state mean.
        cov: ``[n, n]`` initial-state covariance.

    Returns:
        ``[]`` the expected total cost.
    """
    mean = _check_state(solution, "mean", mean, 1)
    cov = _check_state(solution, "cov", cov, 2)
    return lqr_cost(solution, mean) + 0.5 * jnp.sum(solution.P[0] * cov.T)


# --------------------------------------------------------------------------------------------
# iLQR


class _ILQRState(NamedTuple):
    """The ``lax.while_loop`` carry of :func:`ilqr`."""

    iteration: jax.Array  # [] int32
    states: jax.Array  # [T+1, n]
    actions: jax.Array  # [T, m]
    cost: jax.Array  # []
    K: jax.Array  # [T, m, n] gains of the last positive definite backward pass
    mu: jax.Array  # [] regularisation
    delta: jax.Array  # [] regularisation schedule factor
    converged: jax.Array  # [] bool
    done: jax.Array  # [] bool
    costs: jax.Array  # [max_iterations]


def _clip(u, low, high):
    if low is not None:
        u = jnp.maximum(u, low)
    if high is not None:
        u = jnp.minimum(u, high)
    return u


def _bound(name: str, value, m: int, dtype) -> jax.Array | None:
    if value is None:
        return None
    value = jnp.asarray(value, dtype)
    if value.shape not in ((), (m,)):
        raise ValueError(f"ilqr: {name} must be a scalar or have shape [{m}], got {value.shape}")
    return jnp.broadcast_to(value, (m,))


def _project_psd(Q, N, R):
    """Clip the negative eigenvalues of the stage Hessians ``[[Q, N], [N^T, R]]`` to 0.

    Args:
        Q: ``[T, n, n]``, N: ``[T, n, m]``, R: ``[T, m, m]``.

    Returns:
        ``(Q, N, R)`` of the nearest (Frobenius) positive semi-definite stage Hessians.
    """
    n = Q.shape[-1]
    H = jnp.concatenate(
        [jnp.concatenate([Q, N], axis=2), jnp.concatenate([jnp.swapaxes(N, 1, 2), R], axis=2)],
        axis=1,
    )
    w, V = jnp.linalg.eigh(symmetrize(H))
    H = symmetrize(jnp.einsum("tij,tj,tkj->tik", V, jnp.maximum(w, 0.0), V))
    return H[:, :n, :n], H[:, :n, n:], H[:, n:, n:]


class _ILQRProblem(NamedTuple):
    """The fixed setting of one :func:`ilqr` run (closed over by its steps; not a pytree
    argument of any transformation)."""

    dynamics: Callable[[jax.Array, jax.Array], jax.Array]
    cost: Callable[[jax.Array, jax.Array], jax.Array]
    terminal_cost: Callable[[jax.Array], jax.Array]
    x0: jax.Array  # [n]
    low: jax.Array | None  # [m]
    high: jax.Array | None  # [m]
    bounded: tuple[jax.Array, jax.Array] | None  # [T, m] bounds of the clamped backward pass
    make_psd: bool
    dtype: Any


class _ILQRSchedule(NamedTuple):
    """The static options of the iterations: line search, stopping test and regularisation."""

    alphas: jax.Array  # [S] step sizes
    tol: float
    tiny: float
    mu_min: float
    mu_max: float
    mu_factor: float
    max_iterations: int


def _check_ilqr_options(x0, U0, max_iterations, step_sizes):
    """``(x0 [n], U0 [T, m], step sizes [S] numpy)`` after the shape and option checks."""
    x0 = jnp.asarray(x0)
    U0 = jnp.asarray(U0)
    if x0.ndim != 1:
        raise ValueError(
            f"ilqr: x0 must have shape [n] (vmap ilqr for a batch), got {list(x0.shape)}"
        )
    if U0.ndim != 2 or U0.shape[0] < 1:
        raise ValueError(f"ilqr: U0 must have shape [T, m] with T >= 1, got {list(U0.shape)}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int | np.integer):
        raise ValueError(f"ilqr: max_iterations must be an int, got {max_iterations!r}")
    if max_iterations < 1:
        raise ValueError(f"ilqr: max_iterations must be >= 1, got {max_iterations}")
    alphas = np.asarray(step_sizes, dtype=float)
    if alphas.ndim != 1 or alphas.size == 0 or not np.all(alphas > 0):
        raise ValueError(
            f"ilqr: step_sizes must be a non-empty sequence of positive numbers, got {step_sizes!r}"
        )
    return x0, U0, alphas


def _check_scalar_output(out, what: str) -> None:
    if getattr(out, "shape", None) != ():
        raise ValueError(
            f"ilqr: {what} must return a scalar, got {getattr(out, 'shape', type(out).__name__)}"
        )


def _ilqr_problem(
    dynamics, cost, terminal_cost, x0, horizon: int, m: int, action_low, action_high, make_psd
) -> _ILQRProblem:
    """The :class:`_ILQRProblem` of checked ``x0`` (already of the run's dtype): the bounds
    broadcast to ``[m]`` (and ``[T, m]``), the callbacks' output shapes checked, a zero
    ``terminal_cost`` when none is given."""
    n, dtype = x0.shape[0], x0.dtype
    low = _bound("action_low", action_low, m, dtype)
    high = _bound("action_high", action_high, m, dtype)
    bounded = None
    if low is not None or high is not None:
        inf = jnp.full((horizon, m), jnp.inf, dtype)
        bounded = (
            -inf if low is None else jnp.broadcast_to(low, (horizon, m)),
            inf if high is None else jnp.broadcast_to(high, (horizon, m)),
        )

    x_spec = jax.ShapeDtypeStruct((n,), dtype)
    u_spec = jax.ShapeDtypeStruct((m,), dtype)
    out = jax.eval_shape(dynamics, x_spec, u_spec)
    if getattr(out, "shape", None) != (n,):
        raise ValueError(
            f"ilqr: dynamics(x [{n}], u [{m}]) must return shape [{n}], got "
            f"{getattr(out, 'shape', type(out).__name__)}"
        )
    _check_scalar_output(jax.eval_shape(cost, x_spec, u_spec), f"cost(x [{n}], u [{m}])")
    if terminal_cost is None:

        def terminal_cost(x):
            del x
            return jnp.zeros((), dtype)

    else:
        _check_scalar_output(jax.eval_shape(terminal_cost, x_spec), f"terminal_cost(x [{n}])")
    return _ILQRProblem(dynamics, cost, terminal_cost, x0, low, high, bounded, make_psd, dtype)


def _ilqr_rollout(pb: _ILQRProblem, X_ref, U_ref, K, k, alpha):
    """Closed-loop roll-out ``u_t = clip(U_t + alpha k_t + K_t (x_t - X_t))`` from ``pb.x0``:
    ``(X [T+1, n], U [T, m], total cost [])``."""

    def step(carry, _):
        t, x = carry
        x_ref, u_ref, K_t, k_t = _index((X_ref, U_ref, K, k), t)
        u = _clip(u_ref + alpha * k_t + K_t @ (x - x_ref), pb.low, pb.high)
        return (t + 1, pb.dynamics(x, u).astype(pb.dtype)), (x, u, pb.cost(x, u))

    init = (jnp.zeros((), jnp.int32), pb.x0)
    (_, x_T), (X, U, C) = jax.lax.scan(step, init, None, length=U_ref.shape[0])
    X = jnp.concatenate([X, x_T[None]], axis=0)
    return X, U, jnp.sum(C) + pb.terminal_cost(x_T)


def _ilqr_backward(pb: _ILQRProblem, X, U, mu) -> _Backward:
    """Steps 1 and 2 of an iteration (module docstring): the LQ model along ``(X, U)`` and its
    regularised (and, with bounds, clamped) Riccati recursion."""
    dynamics, cost, terminal_cost = pb.dynamics, pb.cost, pb.terminal_cost
    A, B = jax.vmap(jax.jacfwd(dynamics, argnums=(0, 1)))(X[:-1], U)
    q, r = jax.vmap(jax.grad(cost, argnums=(0, 1)))(X[:-1], U)
    (Q, N), (_, R) = jax.vmap(jax.hessian(cost, argnums=(0, 1)))(X[:-1], U)
    Qf = jax.hessian(terminal_cost)(X[-1])
    if pb.make_psd:
        Q, N, R = _project_psd(Q, N, R)
        Qf = _project_psd(Qf[None], Qf[None, :, :0], Qf[None, :0, :0])[0][0]
    qf = jax.grad(terminal_cost)(X[-1])
    problem = _LQProblem(A, B, symmetrize(Q), symmetrize(R), N, q, r, jnp.zeros_like(q))
    clamp = None if pb.bounded is None else (U, *pb.bounded)
    return _backward(problem, symmetrize(Qf), qf, mu, clamp)


def _line_search(pb: _ILQRProblem, alphas, state: _ILQRState, bw: _Backward):
    """Step 3: every step size's roll-out at once (``vmap``); ``(X [T+1, n], U [T, m],
    cost [])`` of the cheapest (a non-finite cost counts as ``inf``)."""
    rollout = functools.partial(_ilqr_rollout, pb)
    Xs, Us, Js = jax.vmap(rollout, in_axes=(None, None, None, None, 0))(
        state.states, state.actions, bw.K, bw.k, alphas
    )
    Js = jnp.where(jnp.isfinite(Js), Js, jnp.inf)
    best = jnp.argmin(Js)
    return Xs[best], Us[best], Js[best]


def _converged(sched: _ILQRSchedule, state: _ILQRState, bw: _Backward, ok, accepted, J_new):
    """Step 4's stopping test: an accepted step's relative decrease, or (at ``mu <= mu_min``)
    the quadratic model's predicted relative decrease, below ``tol``."""
    scale = jnp.maximum(jnp.abs(state.cost), sched.tiny)
    predicted = -(jnp.sum(bw.dv_linear) + 0.5 * jnp.sum(bw.dv_quadratic))
    return (accepted & ((state.cost - J_new) < sched.tol * scale)) | (
        ok & (state.mu <= sched.mu_min) & (predicted < sched.tol * scale)
    )


def _regularisation(sched: _ILQRSchedule, state: _ILQRState, accepted, converged):
    """Tassa et al.'s schedule: ``(mu, delta)`` down after an accepted step, unchanged when
    converged without one (at the optimum: the final gains stay), else up."""
    f = sched.mu_factor
    delta_up = jnp.maximum(f, state.delta * f)
    mu_up = jnp.maximum(sched.mu_min, state.mu * delta_up)
    delta_down = jnp.minimum(1.0 / f, state.delta / f)
    mu_down = state.mu * delta_down
    mu_down = jnp.where(mu_down > sched.mu_min, mu_down, 0.0)
    keep = converged & jnp.logical_not(accepted)
    mu = jnp.where(accepted, mu_down, jnp.where(keep, state.mu, mu_up))
    delta = jnp.where(accepted, delta_down, jnp.where(keep, state.delta, delta_up))
    return mu, delta


def _ilqr_iteration(pb: _ILQRProblem, sched: _ILQRSchedule, state: _ILQRState) -> _ILQRState:
    """One iteration (the ``while_loop`` body): backward pass, line search, stopping test and
    regularisation update; the cost never increases (a rejected step keeps the trajectory)."""
    bw = _ilqr_backward(pb, state.states, state.actions, state.mu)
    ok = jnp.all(bw.ok)
    X_new, U_new, J_new = _line_search(pb, sched.alphas, state, bw)
    accepted = ok & (J_new < state.cost)
    converged = _converged(sched, state, bw, ok, accepted, J_new)
    mu, delta = _regularisation(sched, state, accepted, converged)
    J = jnp.where(accepted, J_new, state.cost)
    iteration = state.iteration + 1
    done = converged | (mu > sched.mu_max) | (iteration >= sched.max_iterations)
    return _ILQRState(
        iteration=iteration,
        states=jnp.where(accepted, X_new, state.states),
        actions=jnp.where(accepted, U_new, state.actions),
        cost=J,
        K=jnp.where(ok, bw.K, state.K),
        mu=mu.astype(pb.dtype),
        delta=delta.astype(pb.dtype),
        converged=converged,
        done=done,
        costs=state.costs.at[state.iteration].set(J),
    )


def _not_done(state: _ILQRState):
    return jnp.logical_not(state.done)


def _ilqr_result(pb: _ILQRProblem, final: _ILQRState) -> ILQRResult:
    """The result of the last iteration, with the gains of the local model around the final
    trajectory (the last positive definite ones if that backward pass fails)."""
    bw = _ilqr_backward(pb, final.states, final.actions, final.mu)
    K = jnp.where(jnp.all(bw.ok), bw.K, final.K)
    k = final.actions - jnp.einsum("tmn,tn->tm", K, final.states[:-1])
    return ILQRResult(
        controller=LinearController(K, k),
        states=final.states,
        actions=final.actions,
        cost=final.cost,
        iterations=final.iteration,
        converged=final.converged,
        costs_per_iteration=final.costs,
    )


def ilqr(
    dynamics: Callable[[jax.Array, jax.Array], jax.Array],
    cost: Callable[[jax.Array, jax.Array], jax.Array],
    x0: jax.Array,
    U0: jax.Array,
    *,
    terminal_cost: Callable[[jax.Array], jax.Array] | None = None,
    max_iterations: int = 100,
    tol: float = 1e-6,
    action_low: jax.Array | float | None = None,
    action_high: jax.Array | float | None = None,
    step_sizes: Sequence[float] = DEFAULT_STEP_SIZES,
    mu_init: float = 0.0,
    mu_min: float = 1e-6,
    mu_max: float = 1e10,
    mu_factor: float = 2.0,
    make_psd: bool = True,
) -> ILQRResult:
    """Iterative LQR with Levenberg-Marquardt regularisation and a vectorised line search.

    The algorithm is in the module docstring. Everything runs in one ``lax.while_loop``: jit a
    closure over this function at the call site, and ``vmap`` it over ``x0`` (or ``U0``) for a
    batch.

    Action bounds are handled by *clipping inside the forward pass* (every roll-out, including
    the first one from ``U0``, applies ``clip(u, action_low, action_high)``, so a step is always
    evaluated at its true, clipped cost) and by clamping the feed-forward step in the backward
    pass (module docstring, step 2). This is not box-DDP: no QP is solved for ``m > 1``, so
    with active bounds convergence is slower and only approximately first-order optimal. The
    returned controller is not clipped; clip its output.

    Args:
        dynamics: ``dynamics(x [n], u [m]) -> x_next [n]``, unbatched, differentiable.
        cost: ``cost(x [n], u [m]) -> []`` per-step cost, twice differentiable.
        x0: ``[n]`` initial state.
        U0: ``[T, m]`` initial actions.
        terminal_cost: ``terminal_cost(x [n]) -> []`` on ``x_T`` (default 0).
        max_iterations: most iterations (static, >= 1).
        tol: stop when the relative cost decrease of an accepted step, or the relative
            decrease predicted by the quadratic model, is below ``tol``.
        action_low, action_high: ``[]`` or ``[m]`` bounds (``None`` for unbounded).
        step_sizes: the line search's step sizes ``alpha`` (static, all > 0), evaluated at
            once; the cheapest roll-out is kept if it lowers the cost.
        mu_init: initial regularisation of ``Q_uu``.
        mu_min, mu_max, mu_factor: Tassa et al.'s schedule; ``mu`` below ``mu_min`` is set to
            0, above ``mu_max`` the optimisation stops unconverged.
        make_psd: project each stage's cost Hessian ``[[l_xx, l_xu], [l_ux, l_uu]]`` onto the
            positive semi-definite cone (negative eigenvalues set to 0, as trajax's
            ``make_psd``). A no-op for convex costs; for non-convex ones (the pendulum's
            ``(cos theta - 1)^2`` is concave near hanging) it keeps the LQ subproblem convex, so
            ``Q_uu`` stays positive definite without a huge ``mu`` (with the exact Hessian the
            swing-up needs ``mu ~ 1e3`` and crawls). ``False`` uses the exact cost Hessian.

    Returns:
        An :class:`ILQRResult` ``(controller (K [T, m, n], k [T, m]), states [T+1, n],
        actions [T, m], cost [], iterations [], converged [], costs_per_iteration
        [max_iterations])``.

    Raises:
        ValueError: for wrong shapes of ``x0``, ``U0``, the bounds or the callbacks' outputs,
            or bad static options.
    """
    x0, U0, alphas = _check_ilqr_options(x0, U0, max_iterations, step_sizes)
    n, (horizon, m) = x0.shape[0], U0.shape
    dtype = jnp.result_type(float, x0, U0)
    x0, U0 = x0.astype(dtype), U0.astype(dtype)
    pb = _ilqr_problem(
        dynamics, cost, terminal_cost, x0, horizon, m, action_low, action_high, make_psd
    )
    sched = _ILQRSchedule(
        alphas=jnp.asarray(alphas, dtype),
        tol=tol,
        tiny=float(jnp.finfo(dtype).tiny),
        mu_min=mu_min,
        mu_max=mu_max,
        mu_factor=mu_factor,
        max_iterations=max_iterations,
    )
    zeros_K = jnp.zeros((horizon, m, n), dtype)
    zeros_k = jnp.zeros((horizon, m), dtype)
    # the first roll-out clips U0 to the bounds
    X_init, U_init, J_init = _ilqr_rollout(
        pb, jnp.zeros((horizon + 1, n), dtype), U0, zeros_K, zeros_k, jnp.ones((), dtype)
    )
    init = _ILQRState(
        iteration=jnp.zeros((), jnp.int32),
        states=X_init,
        actions=U_init,
        cost=J_init,
        K=zeros_K,
        mu=jnp.asarray(mu_init, dtype),
        delta=jnp.ones((), dtype),
        converged=jnp.zeros((), bool),
        done=jnp.zeros((), bool),
        costs=jnp.full((max_iterations,), jnp.nan, dtype),
    )
    step = functools.partial(_ilqr_iteration, pb, sched)
    return _ilqr_result(pb, jax.lax.while_loop(_not_done, step, init))
