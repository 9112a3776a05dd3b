"""Input inference for control (I2C): trajectory optimisation as Gaussian filtering + smoothing.

Thesis §2.4 and §5.1.3; the original implementation, and what it got wrong:
``docs/original-implementation.md`` §3 and §7. One I2C *iteration*, for each
initial state ``s_0 ~ N(m_0, S_0)`` and the current controller ``u_t ~ N(K_t s + k_t, U_t)``:

1. **Forward filter** (``lax.scan`` over ``t = 0 .. T-1``):

   * policy: the joint ``z_t = [s_t; u_t]``, exactly (the controller is linear):
     ``mu_u = K mu_s + k``, ``S_su = S_ss K^T``, ``S_uu = K S_ss K^T + U``;
   * cost nudge: ``N(z; mu_z, S_z) exp(-alpha c~(z))`` moment-matched
     (:func:`jmbrl.inference.nudge`, importance weights on ``cost_rule``'s nodes, or the exact
     update for a quadratic cost), where ``c~`` is the cost plus the action-bound penalty;
   * dynamics: ``s_{t+1} = f(z_t)`` by ``dynamics_rule`` (:func:`jmbrl.inference.propagate`;
     a stochastic model's expected predictive covariance is added), with the cross-covariance
     ``C_t = Cov[z_t, s_{t+1}]`` of the *same* (unclipped) nodes the dynamics saw.

2. **Backward RTS smoother** over the joint state-action trajectory, from the last predicted
   state (``t = T-1 .. 0``): ``J_t = C_t S'_t^-1``,
   ``mu^post_z = mu~_z + J_t (mu^post_{s,t+1} - mu'_t)``,
   ``S^post_z = S~_z + J_t (S^post_{s,t+1} - S'_t) J_t^T``.

3. **Controller update** from each joint posterior: closed loop ``K_t = S_us S_ss^-1``,
   ``k_t = mu_u - K_t mu_s``; open loop ``K_t = 0``, ``k_t = mu_u``; action covariance the
   marginal ``S_uu`` (thesis) or the conditional ``S_uu - K_t S_su``.
   **Action bounds**: the posterior mean action is clipped to the bounds before ``k_t`` is
   formed (so the controller mean at the trajectory never leaves them), and the nudge's cost
   carries the penalty ``action_penalty * |u - clip(u)|^2``, so the optimisation does not push
   the trajectory into the region where the clipped dynamics make ``u`` ineffective (the
   original's stall, thesis §5.2.2.3).

4. **Evaluation** of the new closed-loop controller without the nudge (``alpha = 0``): the
   policy cost, and the node costs the temperature strategy needs
   (:mod:`jmbrl.control.temperature`).

Metrics use the costs *of the means* (as the thesis): ``policy_cost = sum_t c(mu_z,t)`` on the
evaluation pass and ``posterior_cost = sum_t c(mu^post_z,t)``.

**Stopping**, per initial state: a state stops when the absolute change of both its policy and
posterior cost stayed below ``threshold`` for the last ``window`` iterations (two-sided; the
original's test was one-sided and joint over the batch). Stopped states keep their controller;
the others go on until ``max_iterations``.

**Converged** means the plan moved and settled: a state converged when it stopped by the
threshold *and* its policy cost had moved from the initial controller's by at least
``threshold`` (``moved``; a warm start counts as moved, it comes from a plan). A plan that does
nothing (a temperature too small for the nudge to move the belief, a horizon too short for the
actions to change the cost) stops without moving, and is not converged. ``cost_change``, the
final policy cost minus the initial controller's, is the plan's effect beside it.

The whole optimisation, all initial states, is one
``lax.while_loop`` (one compiled program under ``jax.jit``) over a typed :class:`I2CState`,
whose ``init``/``update``/``result`` (:func:`make_i2c_solver`) also step it by hand, and
whose ``run(state, until)`` runs it in chunks the host sees (progress, a stop between them);
per-iteration metrics come back as ``[max_iterations, N]`` arrays, NaN after a state's last
iteration.

Batching: the inputs and results carry the ``N`` initial states on their leading axis; inside,
every array keeps the ``N`` axis *last* (:mod:`jmbrl.inference.batch_last`, see
``_make_batched_passes``: tiny per-state matrices vectorise over the states on CPU). The
states are independent, so ``N`` may be sharded across devices with ``jax.sharding`` (the
loop's only cross-state operation is ``any(active)``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.control.controllers import TVLGC
from jmbrl.control.temperature import Polyak, TemperatureStats
from jmbrl.inference import (
    GaussHermite,
    Gaussian,
    Linearization,
    Rule,
    cubature,
    nudge_quadratic,
    unit_nodes,
)
from jmbrl.inference import batch_last as bl
from jmbrl.utils.checks import check_array

__all__ = [
    "I2CConfig",
    "I2CMetrics",
    "I2CPasses",
    "I2CResult",
    "I2CSolver",
    "I2CState",
    "Problem",
    "initial_controller",
    "make_i2c",
    "make_i2c_solver",
    "make_passes",
]


@dataclasses.dataclass(frozen=True)
class Problem:
    """A finite-horizon control problem for I2C (static: functions and sizes).

    Attributes:
        dynamics: ``f(x [n], u [m]) -> x_next [n]``, or a ``Gaussian`` (a stochastic model:
            predictive mean ``[n]`` and covariance ``[n, n]``).
        cost: ``c(x [n], u [m]) -> []``, the per-step cost.
        state_dim, action_dim: ``n`` and ``m``.
        action_low, action_high: optional bounds (scalars or length-``m`` tuples).
        quadratic_cost: optional ``(W [n+m, n+m], z* [n+m])`` when ``c(z) = 1/2 (z - z*)^T W
            (z - z*)`` exactly; then ``I2CConfig(cost_rule=None)`` uses the exact nudge.
    """

    dynamics: Callable[[jax.Array, jax.Array], Any]
    cost: Callable[[jax.Array, jax.Array], jax.Array]
    state_dim: int
    action_dim: int
    action_low: Any = None
    action_high: Any = None
    quadratic_cost: Any = None

    def __post_init__(self):
        for name in ("state_dim", "action_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"Problem.{name} must be an integer >= 1, got {value!r}")
        bounds = {}
        for name in ("action_low", "action_high"):
            value = getattr(self, name)
            if value is None:
                continue
            try:
                arr = np.asarray(value, dtype=np.float64)
            except jax.errors.TracerArrayConversionError:  # built under jit: unchecked
                continue
            if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != self.action_dim):
                raise ValueError(
                    f"Problem.{name} must be a scalar or have action_dim={self.action_dim} "
                    f"entries, got shape {arr.shape}"
                )
            if np.any(np.isnan(arr)):
                raise ValueError(f"Problem.{name} contains NaN: {arr.tolist()}")
            bounds[name] = arr
        if len(bounds) == 2 and np.any(bounds["action_low"] >= bounds["action_high"]):
            raise ValueError(
                f"Problem.action_low {bounds['action_low'].tolist()} must be below "
                f"action_high {bounds['action_high'].tolist()} in every entry"
            )


@dataclasses.dataclass(frozen=True)
class I2CConfig:
    """I2C settings (static). Defaults follow the thesis (§5.1.3).

    Attributes:
        horizon: ``T``.
        dynamics_rule: rule for the dynamics propagation (cubature).
        cost_rule: rule for the nudge's importance weights (Gauss-Hermite of order 3), or
            ``None`` for the exact update of a quadratic cost (``Problem.quadratic_cost``).
        temperature_rule: nodes of the evaluation pass that the strategy sees (cubature).
        temperature: a strategy of :mod:`jmbrl.control.temperature` (Polyak).
        closed_loop: run the optimisation's forward filter with the feedback gains (the
            original always optimised open loop and evaluated closed loop).
        action_cov: ``"marginal"`` (thesis) or ``"conditional"`` (the Schur complement).
        init_action_cov: variance of the initial controller's actions.
        init_state_cov: variance of the initial state belief (thesis: 1e-6) when none given.
        dynamics_jitter: variance added to each predicted state covariance.
        action_penalty: weight of ``|u - clip(u)|^2`` in the nudge's cost (0 disables).
        max_iterations: iteration limit.
        threshold: the stopping threshold on cost changes (0 disables early stopping).
        window: the number of consecutive iterations the changes must stay below it.
        time_parallel: run each iteration's filter and smoother as associative scans over
            time, linearised where the previous iteration's filter was
            (:mod:`jmbrl.control.i2c_parallel`, which says where the result differs).
    """

    horizon: int = 200
    dynamics_rule: Rule = dataclasses.field(default_factory=cubature)
    cost_rule: Rule | None = GaussHermite(3)
    temperature_rule: Rule = dataclasses.field(default_factory=cubature)
    temperature: Any = Polyak()
    closed_loop: bool = False
    action_cov: str = "marginal"
    init_action_cov: float = 0.2
    init_state_cov: float = 1e-6
    dynamics_jitter: float = 1e-7
    action_penalty: float = 10.0
    max_iterations: int = 100
    threshold: float = 1.0
    window: int = 5
    time_parallel: bool = False

    def __post_init__(self):
        if self.action_cov not in ("marginal", "conditional"):
            raise ValueError(
                f"action_cov must be 'marginal' or 'conditional', got {self.action_cov!r}"
            )
        if self.horizon < 1 or self.max_iterations < 1 or self.window < 1:
            raise ValueError("horizon, max_iterations and window must be positive")


class I2CMetrics(NamedTuple):
    """Per-iteration metrics, ``[max_iterations, N]`` (NaN after a state's last iteration).

    Attributes:
        posterior_cost: cumulative cost of the smoothed posterior means.
        policy_cost: cumulative cost of the closed-loop policy trajectory's means (no nudge).
        expected_policy_cost: the same trajectory's expected cumulative cost.
        alpha: the temperature used by the iteration.
        ess: the smallest effective sample size of the nudge over the horizon.
        max_action: the largest ``|controller mean at the trajectory|``.
    """

    posterior_cost: jax.Array
    policy_cost: jax.Array
    expected_policy_cost: jax.Array
    alpha: jax.Array
    ess: jax.Array
    max_action: jax.Array


class I2CResult(NamedTuple):
    """The result of :func:`make_i2c`'s ``solve`` for ``N`` initial states.

    Attributes:
        controller: closed-loop :class:`TVLGC` ``K [N, T, m, n]``, ``k [N, T, m]``,
            ``cov [N, T, m, m]``.
        open_loop: the same trajectories as open-loop controllers (``K = 0``).
        posterior: the smoothed joint state-action Gaussians, ``mean [N, T, n+m]``,
            ``cov [N, T, n+m, n+m]``.
        policy: the closed-loop evaluation pass's state-action Gaussians (same shapes).
        metrics: :class:`I2CMetrics`.
        iterations: ``[N]`` iterations used per state.
        converged: ``[N]`` bool, stopped by the threshold (not the iteration limit) after the
            plan moved (``moved``): the posterior moved and settled.
        alpha: ``[N]`` the last temperature.
        ok: ``[N]`` bool, False if a covariance was not positive definite (flagged under jit)
            or a nudge's weights all underflowed.
        cost_change: ``[N]`` the final policy cost minus the initial controller's (the plan's
            effect; about 0 for a plan that did nothing).
        moved: ``[N]`` bool, the policy cost moved from the initial controller's by at least
            ``threshold`` (and by more than 0) in some iteration; True for a warm start.
    """

    controller: TVLGC
    open_loop: TVLGC
    posterior: Gaussian
    policy: Gaussian
    metrics: I2CMetrics
    iterations: jax.Array
    converged: jax.Array
    alpha: jax.Array
    ok: jax.Array
    cost_change: jax.Array
    moved: jax.Array


def initial_controller(
    problem: Problem, config: I2CConfig, dtype=None, perturbation: float = 1e-3
) -> TVLGC:
    """The default start: ``k_t = perturbation * sin(20 pi t / (T - 1))``, ``K = 0``,
    ``cov = init_action_cov * I`` (the original's; the tiny sine breaks the symmetry of a
    pendulum started exactly hanging)."""
    dtype = dtype or jnp.result_type(float)
    T, n, m = config.horizon, problem.state_dim, problem.action_dim
    t = jnp.arange(T, dtype=dtype)
    k = perturbation * jnp.sin(20.0 * math.pi * t / max(T - 1, 1))
    return TVLGC(
        jnp.zeros((T, m, n), dtype),
        jnp.broadcast_to(k[:, None], (T, m)),
        jnp.broadcast_to(config.init_action_cov * jnp.eye(m, dtype=dtype), (T, m, m)),
    )


def _bounds(problem: Problem, dtype):
    m = problem.action_dim
    low = -jnp.inf if problem.action_low is None else problem.action_low
    high = jnp.inf if problem.action_high is None else problem.action_high
    low = jnp.broadcast_to(jnp.asarray(low, dtype), (m,))
    high = jnp.broadcast_to(jnp.asarray(high, dtype), (m,))
    return low, high


class _Filtered(NamedTuple):
    prior: Gaussian  # [T] joint before the nudge
    nudged: Gaussian  # [T] joint after the nudge
    predicted: Gaussian  # [T] s_{t+1}
    cross: jax.Array  # [T, n+m, n]
    ess: jax.Array  # [T]
    ok: jax.Array  # [T]


class I2CPasses(NamedTuple):
    """The passes of one I2C iteration for *one* initial state (``vmap`` them for a batch).

    Attributes:
        forward: ``(controller, s0, alpha, low [m], high [m]) -> filtered`` with fields
            ``prior``/``nudged`` (joint Gaussians ``[T]``), ``predicted`` (``s_{t+1}``,
            ``[T]``), ``cross [T, n+m, n]``, ``ess [T]``, ``ok [T]``.
        smooth: ``filtered -> Gaussian [T]`` the smoothed joint state-action posteriors.
        update: ``(posterior, low, high) -> (closed-loop TVLGC, open-loop TVLGC)``.
        evaluate: ``(controller, s0) -> (joints [T], cost of means [], node costs [T, P],
            node weights [P], ok [])``, the closed-loop pass without the nudge.
    """

    forward: Callable
    smooth: Callable
    update: Callable
    evaluate: Callable


def _add_batch(tree):
    """One state as a batch of one, batch axis last (``a -> a[..., None]``)."""
    return jax.tree.map(lambda a: jnp.asarray(a)[..., None], tree)


def _drop_batch(tree):
    return jax.tree.map(lambda a: a[..., 0], tree)


def make_passes(problem: Problem, config: I2CConfig | None = None) -> I2CPasses:
    """The pure per-state passes of I2C (the pieces :func:`make_i2c` loops over).

    They run the batched passes of :func:`_make_batched_passes` on a batch of one."""
    forward_b, smooth_b, update_b, evaluate_b = _make_batched_passes(problem, config)

    def forward(ctrl: TVLGC, s0: Gaussian, alpha, low, high) -> _Filtered:
        return _drop_batch(
            forward_b(_add_batch(ctrl), _add_batch(s0), _add_batch(alpha), low, high)
        )

    def smooth(filt: _Filtered) -> Gaussian:
        return _drop_batch(smooth_b(_add_batch(filt)))

    def update_controller(post: Gaussian, low, high) -> tuple[TVLGC, TVLGC]:
        return _drop_batch(update_b(_add_batch(post), low, high))

    def evaluate(ctrl: TVLGC, s0: Gaussian):
        joints, cost, node_costs, weights, ok = evaluate_b(_add_batch(ctrl), _add_batch(s0))
        return (*_drop_batch((joints, cost, node_costs)), jnp.asarray(weights), ok[0])

    return I2CPasses(forward, smooth, update_controller, evaluate)


class _BatchedPasses(NamedTuple):
    """The passes of :class:`I2CPasses` for a batch of states, batch axes last
    (:func:`_make_batched_passes`)."""

    forward: Callable
    smooth: Callable
    update_controller: Callable
    evaluate: Callable


def _make_batched_passes(problem: Problem, config: I2CConfig | None = None) -> _BatchedPasses:
    """The passes of :class:`I2CPasses` for a batch of states with the batch axes *last*.

    Shapes are those of the per-state passes with ``*B`` appended (``s0.mean [n, *B]``,
    ``ctrl.K [T, m, n, *B]``, ``alpha [*B]``, ``filtered.cross [T, n+m, n, *B]``, ...); the
    evaluation's node weights are ``[P]``, shared by the batch. Batch-last because the
    per-state matrices are tiny (2x2, 3x3, 27 Gauss-Hermite nodes): vmapping the unbatched
    passes (batch axis first) left XLA's CPU fusions with minor axes of size 2-27 and batched
    LAPACK calls on 2x2/3x3 matrices; with the batch minor, every small-matrix entry is a
    contiguous vector over the states (see :mod:`jmbrl.inference.linalg`). It made I2C
    several times faster per iteration at N = 1000 and about twice at N = 10, at the same
    compile time (``benchmarks/bench_i2c.py``; the figures are in BENCHMARKS.md).
    """
    config = I2CConfig() if config is None else config
    if config.cost_rule is None and problem.quadratic_cost is None:
        raise ValueError("cost_rule=None (exact nudge) needs Problem.quadratic_cost = (W, z*)")
    n = problem.state_dim
    return _BatchedPasses(
        forward=partial(_forward, problem, config),
        smooth=partial(_smooth, n),
        update_controller=partial(_update_controller, n, config.action_cov),
        evaluate=partial(_evaluate, problem, config),
    )


def _cost_z(problem: Problem, z):
    """The per-step cost of one joint ``z = [x; u]`` (``[n+m] -> []``)."""
    n = problem.state_dim
    return problem.cost(z[:n], z[n:])


def _dynamics_z(problem: Problem, z):
    """The dynamics of one joint ``z = [x; u]`` (``[n+m] -> [n]`` or a Gaussian)."""
    n = problem.state_dim
    return problem.dynamics(z[:n], z[n:])


def _joint(ctrl_t: TVLGC, s: Gaussian) -> Gaussian:
    """The joint ``[s; u]`` of a state belief and one step of a linear controller, exactly:
    ``mu_u = K mu_s + k``, ``S_su = S_ss K^T``, ``S_uu = K S_ss K^T + U`` (batch-last:
    ``s.mean [n, *B]``, ``ctrl_t.K [m, n, *B]`` -> ``mean [n+m, *B]``)."""
    K, k, U = ctrl_t.K, ctrl_t.k, ctrl_t.cov
    mu_u = bl.matvec(K, s.mean) + k
    s_su = bl.matmul(s.cov, bl.transpose(K))
    s_uu = bl.symmetrize(bl.matmul(K, s_su) + U)
    mean = jnp.concatenate([s.mean, mu_u])
    cov = jnp.concatenate(
        [
            jnp.concatenate([s.cov, s_su], axis=1),
            jnp.concatenate([bl.transpose(s_su), s_uu], axis=1),
        ]
    )
    return Gaussian(mean, cov)


def _predicted(config: I2CConfig, out: Gaussian) -> Gaussian:
    """A predicted state belief with ``dynamics_jitter`` added to its covariance."""
    eye = bl.eye(out.mean.shape[0], out.mean.ndim - 1, out.mean.dtype)
    return Gaussian(out.mean, out.cov + config.dynamics_jitter * eye)


def _nudge(problem: Problem, config: I2CConfig, z: Gaussian, alpha, low, high):
    """The cost nudge ``N(z) exp(-alpha c~(z))`` of the joints ``z`` (``mean [n+m, *B]``):
    the exact update of a quadratic cost when ``cost_rule`` is None, else importance
    weights on the rule's nodes with ``c~`` the cost plus the action-bound penalty."""
    if config.cost_rule is None:
        W, target = problem.quadratic_cost
        exact = jax.vmap(nudge_quadratic, in_axes=(-1, -1, None, None), out_axes=-1)
        flat = jax.tree.map(lambda a: a.reshape(a.shape[: a.ndim - alpha.ndim] + (-1,)), z)
        res = exact(flat, alpha.reshape(-1), W, target)
        return jax.tree.map(lambda a: a.reshape(a.shape[:-1] + alpha.shape), res)
    n = problem.state_dim

    def nudged_cost(z):
        u = z[n:]
        excess = u - jnp.clip(u, low, high)
        return _cost_z(problem, z) + config.action_penalty * jnp.sum(excess**2)

    return bl.nudge(nudged_cost, z, alpha, config.cost_rule)


def _forward(problem: Problem, config: I2CConfig, ctrl: TVLGC, s0: Gaussian, alpha, low, high):
    """The optimisation's filter, policy -> nudge -> dynamics, as a :class:`_Filtered`."""

    def step(s, ctrl_t):
        z = _joint(ctrl_t, s)
        res = _nudge(problem, config, z, alpha, low, high)
        zf = res.posterior
        # check_finite=False: a non-finite prediction reaches the next step's nudge,
        # whose ok is False for non-finite costs (log Z), and the evaluation's costs
        pr = bl.propagate(
            partial(_dynamics_z, problem), zf, config.dynamics_rule, check_finite=False
        )
        pred = _predicted(config, pr.output)
        return pred, _Filtered(z, zf, pred, pr.cross_cov, res.ess, res.ok & pr.ok)

    _, out = jax.lax.scan(step, s0, ctrl)
    return out


def _smooth(n: int, filt: _Filtered) -> Gaussian:
    """RTS smoother over the joint state-action trajectories (``mean [T, n+m, *B]``)."""
    last = jax.tree.map(lambda a: a[-1], filt.predicted)

    def step(s_post, inp):
        zf, pred, cross = inp
        gain = bl.transpose(bl.psd_solve(pred.cov, bl.transpose(cross)))  # C S'^-1
        mean = zf.mean + bl.matvec(gain, s_post.mean - pred.mean)
        dcov = bl.matmul(bl.matmul(gain, s_post.cov - pred.cov), bl.transpose(gain))
        cov = bl.symmetrize(zf.cov + dcov)
        return Gaussian(mean[:n], cov[:n, :n]), Gaussian(mean, cov)

    _, post = jax.lax.scan(step, last, (filt.nudged, filt.predicted, filt.cross), reverse=True)
    return post


def _update_controller(n: int, action_cov: str, post: Gaussian, low, high):
    """Closed- and open-loop :class:`TVLGC` from the joint posteriors ``[T, n+m, *B]``."""
    # matrix axes first for the batch-last kernels: [n+m, T, *B], [n+m, n+m, T, *B]
    z = Gaussian(jnp.moveaxis(post.mean, 0, 1), jnp.moveaxis(post.cov, 0, 2))
    lin = bl.linear_conditional(z, tuple(range(n)))
    mu_s, mu_u = z.mean[:n], z.mean[n:]
    unit = (1,) * (mu_u.ndim - 1)
    low_b = jnp.broadcast_to(low.reshape(-1, *unit), mu_u.shape)
    high_b = jnp.broadcast_to(high.reshape(-1, *unit), mu_u.shape)
    mu_u = jnp.clip(mu_u, low_b, high_b)
    marginal = z.cov[n:, n:]
    cov = marginal if action_cov == "marginal" else lin.cov
    closed = TVLGC(lin.gain, mu_u - bl.matvec(lin.gain, mu_s), cov, low_b, high_b)
    opened = TVLGC(jnp.zeros_like(lin.gain), mu_u, marginal, low_b, high_b)
    time_first = (2, 1, 2, 1, 1)  # the T axis of each field, back to the front
    return tuple(
        TVLGC(*(jnp.moveaxis(a, ax, 0) for a, ax in zip(c, time_first))) for c in (closed, opened)
    )


def _evaluate(problem: Problem, config: I2CConfig, ctrl: TVLGC, s0: Gaussian):
    """Closed-loop pass without the nudge: joints, cost of means, node costs, node weights,
    ok (shapes of :class:`I2CPasses`'s ``evaluate`` with the batch axes last)."""
    cost = partial(_cost_z, problem)

    def step(s, ctrl_t):
        z = _joint(ctrl_t, s)
        # one factorisation (and one set of nodes when the rules agree) for both uses
        chol = bl.cholesky(z.cov)
        sp = bl.sigma_points(z, config.temperature_rule, chol=chol)
        if isinstance(config.dynamics_rule, Linearization):
            dyn_points = None
        elif config.dynamics_rule == config.temperature_rule:
            dyn_points = sp
        else:
            dyn_points = bl.sigma_points(z, config.dynamics_rule, chol=chol)
        pr = bl.propagate(
            partial(_dynamics_z, problem), z, config.dynamics_rule, points=dyn_points,
            check_finite=False,
        )  # fmt: skip
        pred = _predicted(config, pr.output)
        node_costs = bl.map_points(cost, sp.points)
        return pred, (z, bl.map_batch(cost, z.mean), node_costs, pr.ok & sp.ok)

    _, (joints, mean_costs, node_costs, ok) = jax.lax.scan(step, s0, ctrl)
    d = problem.state_dim + problem.action_dim
    weights = np.asarray(unit_nodes(config.temperature_rule, d).mean_weights, s0.mean.dtype)
    return joints, jnp.sum(mean_costs, axis=0), node_costs, weights, jnp.all(ok, axis=0)


class I2CState(NamedTuple):
    """The state of an I2C optimisation between iterations (:class:`I2CSolver`).

    Arrays keep the batch of ``N`` initial states on their *last* axis (the layout the
    batch-last passes run in); :meth:`I2CSolver.result` gives them back batch-first.

    Attributes:
        iteration: ``[]`` int, iterations run so far (by any state).
        active: ``[N]`` bool, the state still iterates (not stopped).
        converged: ``[N]`` bool, stopped by the threshold after moving (see ``moved``).
        iterations: ``[N]`` int, iterations each state ran.
        alpha: ``[N]`` the temperature of the next iteration.
        s0: the initial-state Gaussians (``mean [n, N]``, ``cov [n, n, N]``).
        optimised: the controller the next forward filter runs (the open-loop one unless
            ``closed_loop``).
        controller: the closed-loop :class:`TVLGC` (``K [T, m, n, N]``).
        open_loop: the same trajectories as open-loop controllers.
        posterior: the smoothed joint state-action Gaussians (``mean [T, n+m, N]``); before
            the first iteration, the initial controller's evaluation pass.
        policy: the evaluation pass of ``controller`` (same shapes).
        policy_cost: ``[N]`` the evaluation pass's cost of means.
        posterior_cost: ``[N]`` the posterior's cost of means.
        below: ``[N]`` int, consecutive iterations with both cost changes below ``threshold``.
        ok: ``[N]`` bool, every factorisation and nudge so far succeeded.
        metrics: :class:`I2CMetrics` ``[max_iterations, N]``, NaN where not run (iterations
            past ``max_iterations``, possible when stepping by hand, are not recorded).
        initial_cost: ``[N]`` the initial controller's policy cost (of means).
        moved: ``[N]`` bool, ``policy_cost`` moved from ``initial_cost`` by at least
            ``threshold`` (and by more than 0) in some iteration; True from the start for a
            warm start.
        linearisation: ``(prior, nudged)``, the last iteration's filter joints before and
            after the nudge (``mean [T, n+m, N]``), where the time-parallel pass fits its
            sites and its dynamics (:mod:`jmbrl.control.i2c_parallel`); before the first
            iteration, the initial controller's evaluation pass for both.
    """

    iteration: jax.Array
    active: jax.Array
    converged: jax.Array
    iterations: jax.Array
    alpha: jax.Array
    s0: Gaussian
    optimised: TVLGC
    controller: TVLGC
    open_loop: TVLGC
    posterior: Gaussian
    policy: Gaussian
    policy_cost: jax.Array
    posterior_cost: jax.Array
    below: jax.Array
    ok: jax.Array
    metrics: I2CMetrics
    initial_cost: jax.Array
    moved: jax.Array
    linearisation: tuple[Gaussian, Gaussian] | None = None


class I2CSolver(NamedTuple):
    """I2C as pure functions (:func:`make_i2c_solver`), the optax pattern: ``init`` a state,
    ``update`` it one iteration at a time, read it with ``result``; ``solve`` is all three
    with the stopping rule in one ``lax.while_loop``.

    Attributes:
        init: ``(x0_mean [N, n], x0_cov=None [N, n, n], controller=None) -> I2CState``; the
            controller is an optional warm start (a :class:`TVLGC` with a leading ``N`` axis,
            or one shared by all states).
        update: ``I2CState -> I2CState``, one iteration of the states still active (stopped
            states keep theirs).
        result: ``I2CState -> I2CResult`` (batch axis first).
        solve: ``(x0_mean, x0_cov=None, controller=None) -> I2CResult``, iterating while a
            state is active and fewer than ``max_iterations`` iterations ran.
        run: ``(state, until) -> I2CState``, ``update`` while a state is active and fewer than
            ``min(until, max_iterations)`` iterations ran (one ``lax.while_loop``; ``until``
            may be traced). ``solve`` in host-visible chunks, to report progress or stop
            between them: ``state = run(state, state.iteration + 100)`` until no state is
            active or ``max_iterations`` ran; the result is ``solve``'s.
    """

    init: Callable
    update: Callable
    result: Callable
    solve: Callable
    run: Callable


def make_i2c(problem: Problem, config: I2CConfig | None = None):
    """Build the pure ``solve`` function of I2C for ``problem`` (:func:`make_i2c_solver`'s).

    Returns:
        ``solve(x0_mean [N, n], x0_cov=None [N, n, n], controller=None) -> I2CResult``.
        ``controller`` is an optional warm start (a :class:`TVLGC` with a leading ``N`` axis,
        or one shared by all states). ``jax.jit(solve)`` compiles the whole optimisation.

    Example::

        problem = Problem(partial(pendulum.dynamics, p), partial(pendulum.cost, p), 2, 1,
                          action_low=-2.0, action_high=2.0)
        result = jax.jit(make_i2c(problem, I2CConfig()))(x0)      # x0 [N, 2]
        u = result.controller.act(t, x)                           # per state: index [i]
    """
    return make_i2c_solver(problem, config).solve


def _batch_last_inputs(
    problem: Problem, config: I2CConfig, x0_mean, x0_cov, controller: TVLGC | None
) -> tuple[Gaussian, TVLGC]:
    """The solver's checked inputs, batch axis last: ``s0`` (``mean [n, N]``, ``cov [n, n,
    N]``) and the initial controller (``K [T, m, n, N]``, ..., carrying the problem's bounds).

    Shapes and dtype by chex (static, so also under jit). Not finiteness: a non-finite initial
    state is flagged for that state alone (``ok = False``), the batch goes on."""
    n, m, T = problem.state_dim, problem.action_dim, config.horizon
    x0_mean = check_array(
        jnp.asarray(x0_mean), "x0_mean", who="I2C solve", shape=(None, n), finite=False
    )
    N, dtype = x0_mean.shape[0], x0_mean.dtype
    if x0_cov is None:
        x0_cov = jnp.broadcast_to(config.init_state_cov * jnp.eye(n, dtype=dtype), (N, n, n))
    x0_cov = check_array(
        jnp.asarray(x0_cov, dtype), "x0_cov", who="I2C solve", shape=(N, n, n), finite=False
    )
    s0 = Gaussian(x0_mean, x0_cov)
    low, high = _bounds(problem, dtype)
    if controller is None:
        controller = initial_controller(problem, config, dtype)
    controller = jax.tree.map(lambda a: jnp.asarray(a, dtype), controller)
    # the solver's controllers always carry the problem's bounds (inf where none)
    per_step = (N, T, m) if controller.k.ndim == 3 else (T, m)
    controller = controller._replace(
        low=jnp.broadcast_to(low, per_step), high=jnp.broadcast_to(high, per_step)
    )
    if controller.k.ndim == 2:  # one controller for all states
        controller = jax.tree.map(lambda a: jnp.broadcast_to(a, (N, *a.shape)), controller)
    if controller.k.shape != (N, T, m) or controller.K.shape != (N, T, m, n):
        raise ValueError(
            f"controller must have K [N, T, m, n] = {(N, T, m, n)} and k {(N, T, m)}, "
            f"got {controller.K.shape} and {controller.k.shape}"
        )
    # Inside, every array keeps the batch axis N last (see _make_batched_passes);
    # result() moves it back to the API layout (N first).
    return jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), (s0, controller))


def _iteration_metrics(
    n: int, closed: TVLGC, joints: Gaussian, post_cost, policy_cost, node_costs, weights,
    alpha, ess,
) -> I2CMetrics:  # fmt: skip
    """One row ``[N]`` of :class:`I2CMetrics` (batch-last arrays: ``closed.K [T, m, n, N]``,
    ``joints.mean [T, n+m, N]``, ``node_costs [T, p, N]``, ``ess [T, N]``)."""
    mean_action = bl.matvec(
        jnp.moveaxis(closed.K, 0, 2), jnp.moveaxis(joints.mean[:, :n], 0, 1)
    ) + jnp.moveaxis(closed.k, 0, 1)  # [m, T, N]
    return I2CMetrics(
        post_cost,
        policy_cost,
        jnp.sum(node_costs * weights[:, None], axis=(0, 1)),
        alpha,
        jnp.min(ess, axis=0),
        jnp.max(jnp.abs(mean_action), axis=(0, 1)),
    )


# the temperature strategies are written for one state: vmap them over the last axis
_STATS_AXES = TemperatureStats(-1, None, 0, 0, 0, 0)


class _Iterate(NamedTuple):
    """One iteration's new values for every state (batch-last), before the stopping rule."""

    closed: TVLGC
    opened: TVLGC
    posterior: Gaussian
    policy: Gaussian
    policy_cost: jax.Array
    posterior_cost: jax.Array
    alpha: jax.Array
    ok: jax.Array
    metrics: I2CMetrics
    points: tuple[Gaussian, Gaussian]  # the filter's joints before and after the nudge


def make_i2c_solver(problem: Problem, config: I2CConfig | None = None) -> I2CSolver:
    """I2C for ``problem`` as an :class:`I2CSolver` of pure ``init``/``update``/``result``/
    ``solve`` functions, to step the optimisation and look at it between iterations::

        solver = make_i2c_solver(problem, I2CConfig())
        state = jax.jit(solver.init)(x0)                 # x0 [N, n]
        update = jax.jit(solver.update)
        for _ in range(5):
            state = update(state)
            print(solver.result(state).metrics.policy_cost[state.iteration - 1])
        posterior = solver.result(state).posterior      # mean [N, T, n+m]
    """
    config = I2CConfig() if config is None else config
    passes = _make_batched_passes(problem, config)

    # plain functions (not partials), so that inspect, chex's trace counter and help() see them
    def init(x0_mean, x0_cov=None, controller: TVLGC | None = None) -> I2CState:
        """The checked inputs and the initial controller's evaluation, as an :class:`I2CState`."""
        return _init(problem, config, passes, x0_mean, x0_cov, controller)

    def update(state: I2CState) -> I2CState:
        """One I2C iteration of the states still active."""
        return _update(problem, config, passes, state)

    def solve(x0_mean, x0_cov=None, controller: TVLGC | None = None) -> I2CResult:
        """``init``, then ``update`` while a state is active (at most ``max_iterations``)."""
        return _solve(init, update, config.max_iterations, x0_mean, x0_cov, controller)

    def run(state: I2CState, until) -> I2CState:
        """``update`` while a state is active and fewer than ``min(until, max_iterations)``
        iterations ran."""
        return _run(update, config.max_iterations, state, until)

    return I2CSolver(init, update, _result, solve, run)


def _init(
    problem: Problem, config: I2CConfig, passes: _BatchedPasses, x0_mean, x0_cov=None,
    controller: TVLGC | None = None,
) -> I2CState:  # fmt: skip
    """:attr:`I2CSolver.init`: the checked inputs and the initial controller's evaluation."""
    n = problem.state_dim
    warm = controller is not None
    s0, controller = _batch_last_inputs(problem, config, x0_mean, x0_cov, controller)
    N, dtype = s0.mean.shape[-1], s0.mean.dtype
    # Temperature from the initial controller's own trajectory (no wasted iteration 0).
    joints0, pc0, nc0, w0, ok0 = passes.evaluate(controller, s0)
    stats0 = TemperatureStats(nc0, w0, pc0, pc0, pc0, jnp.zeros((N,), jnp.int32))
    alpha0 = jax.vmap(config.temperature.initial, in_axes=(_STATS_AXES,))(stats0)
    opened0 = jax.vmap(TVLGC.open_loop, in_axes=-1, out_axes=-1)(controller, joints0.mean[:, :n])
    nan = jnp.full((config.max_iterations, N), jnp.nan, dtype)
    return I2CState(
        iteration=jnp.zeros((), jnp.int32),
        active=jnp.ones((N,), bool),
        converged=jnp.zeros((N,), bool),
        iterations=jnp.zeros((N,), jnp.int32),
        alpha=alpha0.astype(dtype),
        s0=s0,
        optimised=controller if config.closed_loop else opened0,
        controller=controller,
        open_loop=opened0,
        posterior=joints0,
        policy=joints0,
        policy_cost=pc0,
        posterior_cost=pc0,
        below=jnp.zeros((N,), jnp.int32),
        ok=ok0,
        metrics=I2CMetrics(nan, nan, nan, nan, nan, nan),
        initial_cost=pc0,
        moved=jnp.full((N,), warm),
        linearisation=(joints0, joints0),
    )


def _iterate(
    problem: Problem, config: I2CConfig, passes: _BatchedPasses, state: I2CState
) -> _Iterate:
    """Filter, smooth, update the controllers and evaluate them, for every state."""
    n, dtype = problem.state_dim, state.alpha.dtype
    low, high = _bounds(problem, dtype)
    if config.time_parallel:
        from jmbrl.control.i2c_parallel import parallel_posterior  # imports this module

        prior, nudged = state.linearisation
        post, ess, ok_filter, points = parallel_posterior(
            problem, config, state.optimised, state.s0, state.alpha, prior, low, high,
            dynamics_at=nudged,
        )  # fmt: skip
    else:
        filt = passes.forward(state.optimised, state.s0, state.alpha, low, high)
        post = passes.smooth(filt)
        ess, ok_filter, points = filt.ess, filt.ok, (filt.prior, filt.nudged)
    closed, opened = passes.update_controller(post, low, high)
    joints, policy_cost, node_costs, weights, ok_eval = passes.evaluate(closed, state.s0)
    cost = partial(_cost_z, problem)
    post_cost = jax.vmap(lambda z: bl.map_batch(cost, z))(post.mean).sum(0)  # [N]
    iteration = jnp.full(state.active.shape, state.iteration)
    stats = TemperatureStats(
        node_costs, weights, policy_cost, post_cost, state.policy_cost, iteration
    )
    alpha = jax.vmap(config.temperature.update, in_axes=(0, _STATS_AXES))(state.alpha, stats)
    row = _iteration_metrics(
        n, closed, joints, post_cost, policy_cost, node_costs, weights, state.alpha, ess
    )
    return _Iterate(
        closed, opened, post, joints, policy_cost, post_cost, alpha.astype(dtype),
        jnp.all(ok_filter, axis=0) & ok_eval, row, points,
    )  # fmt: skip


def _advance(config: I2CConfig, state: I2CState, new: _Iterate) -> I2CState:
    """The stopping rule: the active states take the iteration's values, the others keep
    theirs; the metrics row is recorded where a state was active (NaN elsewhere)."""
    active, dtype = state.active, state.alpha.dtype

    def keep(new, old):  # active [N] broadcasts against the last axis
        return jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)

    small = (jnp.abs(new.policy_cost - state.policy_cost) < config.threshold) & (
        jnp.abs(new.posterior_cost - state.posterior_cost) < config.threshold
    )
    below = jnp.where(small, state.below + 1, 0)
    stop = below >= config.window
    change = jnp.abs(new.policy_cost - state.initial_cost)
    moved = state.moved | ((change >= config.threshold) & (change > 0))
    metrics = jax.tree.map(
        lambda h, r: h.at[state.iteration].set(jnp.where(active, r.astype(dtype), jnp.nan)),
        state.metrics,
        new.metrics,
    )
    optimised = new.closed if config.closed_loop else new.opened
    return I2CState(
        iteration=state.iteration + 1,
        active=active & ~stop,
        converged=state.converged | (active & stop & moved),
        iterations=state.iterations + active.astype(jnp.int32),
        alpha=keep(new.alpha, state.alpha),
        s0=state.s0,
        optimised=keep(optimised, state.optimised),
        controller=keep(new.closed, state.controller),
        open_loop=keep(new.opened, state.open_loop),
        posterior=keep(new.posterior, state.posterior),
        policy=keep(new.policy, state.policy),
        policy_cost=keep(new.policy_cost, state.policy_cost),
        posterior_cost=keep(new.posterior_cost, state.posterior_cost),
        below=keep(below, state.below),
        ok=keep(new.ok & state.ok, state.ok),
        metrics=metrics,
        initial_cost=state.initial_cost,
        moved=keep(moved, state.moved),
        linearisation=keep(new.points, state.linearisation),
    )


def _update(
    problem: Problem, config: I2CConfig, passes: _BatchedPasses, state: I2CState
) -> I2CState:
    """:attr:`I2CSolver.update`: one iteration of the states still active."""
    return _advance(config, state, _iterate(problem, config, passes, state))


def _result(state: I2CState) -> I2CResult:
    """:attr:`I2CSolver.result`: the state's controllers and trajectories, batch axis first."""

    def batch_first(tree):
        return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), tree)

    return I2CResult(
        controller=batch_first(state.controller),
        open_loop=batch_first(state.open_loop),
        posterior=batch_first(state.posterior),
        policy=batch_first(state.policy),
        metrics=state.metrics,
        iterations=state.iterations,
        converged=state.converged,
        alpha=state.alpha,
        ok=state.ok,
        cost_change=state.policy_cost - state.initial_cost,
        moved=state.moved,
    )


def _solve(
    init: Callable, update: Callable, limit: int, x0_mean, x0_cov=None,
    controller: TVLGC | None = None,
) -> I2CResult:  # fmt: skip
    """:attr:`I2CSolver.solve`: ``update`` while a state is active and fewer than ``limit``
    iterations ran, in one ``lax.while_loop``."""

    def running(state: I2CState):
        return (state.iteration < limit) & jnp.any(state.active)

    return _result(jax.lax.while_loop(running, update, init(x0_mean, x0_cov, controller)))


def _run(update: Callable, limit: int, state: I2CState, until) -> I2CState:
    """:attr:`I2CSolver.run`: ``update`` while a state is active and fewer than
    ``min(until, limit)`` iterations ran, in one ``lax.while_loop``."""
    stop_at = jnp.minimum(jnp.asarray(until, state.iteration.dtype), limit)

    def running(state: I2CState):
        return (state.iteration < stop_at) & jnp.any(state.active)

    return jax.lax.while_loop(running, update, state)
