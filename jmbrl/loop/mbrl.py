"""The closed model-based loop of thesis Fig. 5.1, one iteration at a time.

One iteration ``k`` (:func:`iterate`), on the data gathered so far:

1. **fit** the model on all transitions (``spec.fit``);
2. **plan** with I2C on the model's dynamics from the ``N`` initial states ``x0``
   (warm-started from the previous plan when ``spec.warm_start``);
3. **act**: the plan's controllers (one per initial state, :class:`PerState`) run
   ``spec.episodes`` episodes in the true system, cycling through the initial states over the
   iterations (episode ``e`` of iteration ``k`` starts from ``x0[(k - 1) E + e mod N]``).
   This is the only real interaction: every step of it is counted and added to the buffer,
   up to and including an episode's ``done`` (a real episode ends there);
4. **evaluate** the controllers from all ``N`` initial states (deterministic, counted apart,
   never added to the data).

Before the new data enter the buffer the model's one-step error on them is measured: the
honest test of the model, on states it has not been trained on.

The model is a pair of pure functions (so that any model plugs in, and the planner compiles
once for all iterations: the fitted parameters are an argument, not a closure)::

    fit(key, states [D, n], actions [D, m], next_states [D, n]) -> (params, info)
    dynamics(params, x [n], u [m]) -> x_next [n]          # the model's mean step

Keys: iteration ``k`` gets ``key = fold_in(root, k)`` from the caller and splits it into
``(key_fit, key_act)``; nothing else is random, so a loop resumed after iteration ``k`` ends as
the uninterrupted one.

Example (a linear least-squares model; ``experiments/mbrl_common.py`` runs the SNGP one)::

    spec = LoopSpec(env, problem, I2CConfig(horizon=50), fit=lstsq_fit, dynamics=linear)
    buffer = buffer.add(exploration)
    for k in range(1, 6):
        buffer, it = iterate(spec, jax.random.fold_in(root, k), k, buffer, x0, plan)
        plan = it.plan.controller
        print(int(buffer.size), it.evaluation.returns.mean())
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.envs.rollout import Trajectory, after_done
from jmbrl.loop.buffer import TransitionBuffer
from jmbrl.loop.collect import Transitions, collect
from jmbrl.loop.evaluate import Evaluation, evaluate
from jmbrl.loop.policies import PerState
from jmbrl.utils.rows import map_rows
from jmbrl.utils.stages import Stages

__all__ = [
    "IterateResult",
    "catch_rows",
    "caught_controllers",
    "caught_rows",
    "frozen_model_step",
    "Iteration",
    "LoopSpec",
    "acting_rows",
    "iterate",
    "real_transitions",
    "state_error",
]


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """What one model-based loop plans, fits and runs (static).

    Attributes:
        env: the true system (a jmbrl env: its reward, ``done``, success and bounds).
        problem: a :class:`jmbrl.control.Problem` whose cost and action bounds I2C plans with;
            its ``dynamics`` is replaced by the model's each iteration.
        i2c: the :class:`jmbrl.control.I2CConfig` of the planner.
        fit: ``fit(key, states, actions, next_states) -> (params, info)``.
        dynamics: ``dynamics(params, x, u) -> x_next``, the fitted model's mean step.
        episodes: real episodes per iteration ``E``.
        horizon: steps per real and evaluation episode (default: the env's).
        act_horizon: steps per *real* (acting) episode when shorter than ``horizon`` (0: the
            same): on a system where balancing is what the catch does, the steps after the
            swing-up teach little and cost real time; evaluation keeps ``horizon``.
        dither_std: white dither on the acting controllers' actions (0: none).
        warm_start: start each plan from the previous iteration's controllers.
        keep_better: per initial state, the previous controller acts again where the new
            model predicts it a higher return than the new plan's (both rolled out on the
            model's mean with the env's reward and ``done``): a refit model's new plan must
            beat, in that model, what acted before.
        reject_surprise: > 0 (controllers acting): the iteration's new controllers are set
            aside, and the last accepted ones act on with their catch, when the refit
            model's error on the real steps those new controllers just took (the acting
            episodes, counted real data) exceeds this many times the error of the last
            accepted iteration's model on its own acting episodes (the norm of the per-state
            RMSE): the plan went where the model is wrong. The data are kept either way, so
            the next fit learns from them; 0: every new plan is accepted.
        keep_validated: (controllers acting) per start, the controller and catch that
            swung up and held in that start's own real acting episode act in the
            evaluation (and are what the loop hands out) until a newer plan does so in a
            later acting episode; starts with none use the newest plan. The acting
            episodes always try the newest plan, so the real data are the same as without
            it. Needs acting episodes that are evaluation episodes (``act_horizon`` 0 or
            the episode's, no dither). A start whose plans the model improves no further
            thus keeps what worked in reality, instead of an untried new plan.
        warm_model: > 0: from the second fit on, train the model on from the last
            iteration's parameters for this many epochs (``fit(..., init=params,
            epochs=warm_model)``, :class:`jmbrl.models.dynamics.ModelPair`) instead of afresh
            for the fit's own; 0: afresh every iteration.
        catch_zone: > 0: within this many rad of upright the acting controllers hand over to
            the LQR of the fitted model's linearisation at ``env.upright_state``
            (:func:`jmbrl.control.balance_lqr`, weighted by the planning cost's Hessians
            there); 0: the plan's controllers alone.
        catch_cost: the stage cost ``cost(x, u) -> []`` whose Hessians at upright weigh the
            catch's LQR (default ``None``: the planning problem's cost). A planning cost with
            a small force weight (what lets I2C push to the bound while swinging up) makes a
            high-gain LQR that saturates the actuator and fails off the linearisation.

    The fields below are :func:`jmbrl.loop.make_loop`'s (:func:`iterate` ignores them):

    Attributes:
        acting: ``"controllers"`` (the per-start I2C controllers act) or ``"policy"`` (one
            global policy distilled from each plan by DAgger in the model acts).
        plan_starts: ``[N, n]`` fixed planning starts (controllers), or ``plan_starts(key)
            -> [N, n]`` drawn afresh each iteration (policy).
        eval_starts: ``{name: [E, n]}`` fixed evaluation start sets (default with the
            controllers: ``{"plan": plan_starts}``).
        distill: the :class:`jmbrl.loop.Distill` of the policy (policy acting).
        solved: ``solved({name: Evaluation}) -> bool`` (default: every episode of every set
            swung up and held).
        explore: the :class:`jmbrl.loop.Exploration` of iteration 0.
        capacity: the real-data buffer's capacity (FIFO past it).
        guide_episodes: policy acting: real episodes per iteration of DAgger's expert (the
            plan's mixture, :func:`jmbrl.agents.dagger.mixture_policy`) from the env's reset,
            besides the policy's own; they add data along the plans while the policy cannot
            yet follow them (thesis Fig. 5.1 acts with the policy alone: 0). Counted as real
            steps like every other.
    """

    env: Any
    problem: Any
    i2c: Any
    fit: Callable[..., tuple[Any, Any]]
    dynamics: Callable[[Any, jax.Array, jax.Array], jax.Array]
    episodes: int = 1
    horizon: int | None = None
    act_horizon: int = 0
    dither_std: float = 0.0
    warm_start: bool = False
    keep_better: bool = False
    reject_surprise: float = 0.0
    keep_validated: bool = False
    warm_model: int = 0
    catch_zone: float = 0.0
    catch_cost: Callable | None = None
    acting: str = "controllers"
    plan_starts: Any = None
    eval_starts: Any = None
    distill: Any = None
    solved: Callable[[dict], bool] | None = None
    explore: Any = None
    capacity: int = 100_000
    guide_episodes: int = 0

    def __post_init__(self):
        if int(self.episodes) < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if int(self.guide_episodes) < 0:
            raise ValueError(f"guide_episodes must be >= 0, got {self.guide_episodes}")
        if not self.dither_std >= 0:
            raise ValueError(f"dither_std must be >= 0, got {self.dither_std}")
        if int(self.act_horizon) < 0:
            raise ValueError(f"act_horizon must be >= 0, got {self.act_horizon}")
        if not (self.reject_surprise == 0 or self.reject_surprise >= 1):
            raise ValueError(
                f"reject_surprise must be 0 (off) or >= 1 (a ratio of errors), "
                f"got {self.reject_surprise}"
            )
        if self.reject_surprise and self.acting != "controllers":
            raise ValueError("reject_surprise needs acting='controllers' (it keeps controllers)")
        if self.keep_validated and self.acting != "controllers":
            raise ValueError("keep_validated needs acting='controllers' (it keeps controllers)")
        if self.keep_validated and (self.act_episode != self.episode or self.dither_std > 0):
            raise ValueError(
                "keep_validated needs acting episodes that are evaluation episodes (act_horizon "
                f"0 or {self.episode}, dither_std 0), got act_horizon {self.act_horizon}, "
                f"dither_std {self.dither_std}"
            )
        if int(self.warm_model) < 0:
            raise ValueError(f"warm_model must be >= 0 epochs, got {self.warm_model}")
        if not 0 <= self.catch_zone < np.pi:
            raise ValueError(f"catch_zone must be in [0, pi) rad, got {self.catch_zone}")

    def fit_model(self, key, buffer, previous=None):
        """``spec.fit`` on all of ``buffer``'s rows: afresh, or on from ``previous`` (the last
        model's parameters) for ``warm_model`` epochs when both are given."""
        if self.warm_model and previous is not None:
            return self.fit(key, *buffer.ordered(), init=previous, epochs=self.warm_model)
        return self.fit(key, *buffer.ordered())

    @property
    def act_episode(self) -> int:
        """Steps per real (acting) episode: ``act_horizon``, or the episode's."""
        return int(self.act_horizon) or self.episode

    @property
    def episode(self) -> int:
        return int(self.env.horizon if self.horizon is None else self.horizon)

    @functools.cached_property
    def balancer(self):
        """``balance(params) -> Catch``: :func:`jmbrl.control.balance_lqr` of the model with
        ``params`` at the env's upright state, compiled once per spec (traced, so a model
        whose linearisation has no stabilising gain gives ``converged`` False, not an
        error)."""
        from jmbrl.control import balance_lqr

        env = self.env
        goal = jnp.asarray(env.upright_state)

        def balance(params):
            return balance_lqr(
                functools.partial(self.dynamics, params),
                self.problem.cost if self.catch_cost is None else self.catch_cost,
                goal.astype(jax.tree.leaves(params)[0].dtype),
                self.catch_zone,
                env.action_size,
            )

        return jax.jit(balance)

    def acting_policies(self, controller, catch=None) -> PerState:
        """:func:`caught_controllers` of this spec's env."""
        return caught_controllers(self.env, controller, catch)

    @functools.cached_property
    def planner(self):
        """``plan(params, x0 [N, n], start) -> I2CResult``: I2C on the model, compiled once per
        spec (the model's parameters are an argument, so refitting does not recompile) and run
        in chunks of about a second (:func:`jmbrl.utils.chunks.run_in_chunks`: a Ctrl-C or
        SIGTERM is handled between two chunks, not after the whole solve); the result is the
        one-program solve's."""
        from jmbrl.control import make_i2c_solver
        from jmbrl.utils.chunks import run_in_chunks

        def solver(params):
            problem = dataclasses.replace(
                self.problem, dynamics=functools.partial(self.dynamics, params)
            )
            return make_i2c_solver(problem, self.i2c)

        init = jax.jit(lambda params, x0, start: solver(params).init(x0, None, start))
        run = jax.jit(lambda params, state, until: solver(params).run(state, until))
        result = jax.jit(lambda params, state: solver(params).result(state))

        def plan(params, x0, start):
            state = init(params, x0, start)
            state = run_in_chunks(functools.partial(run, params), state, self.i2c.max_iterations)
            return result(params, state)

        return plan


def caught_controllers(env, controller, catch=None) -> PerState:
    """The stacked controllers as the :class:`PerState` policies that act: each its plan's
    controller, switched to ``catch`` (a :class:`jmbrl.control.Catch`) within its zone of
    upright when given (:func:`jmbrl.loop.policies.caught`)."""
    if catch is None:
        return PerState.controllers(controller)
    # the catch goes into the rows (one copy per state), so the roll-out program takes it as
    # an argument and compiles once per run, not once per iteration's catch
    return caught_rows(env, controller, catch_rows(catch, int(controller.k.shape[0])))


def catch_rows(catch, n: int):
    """``catch`` (one :class:`jmbrl.control.Catch`) as ``n`` rows, each leaf ``[n, ...]``."""
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), catch)


def caught_rows(env, controller, catches) -> PerState:
    """:func:`caught_controllers` with one catch per state: ``catches`` a
    :class:`jmbrl.control.Catch` whose leaves have the controllers' leading axis ``[N, ...]``
    (e.g. :func:`catch_rows`, or the kept pairs of ``LoopSpec.keep_validated``)."""
    return PerState(_caught_maker(env), (controller, catches))


@functools.lru_cache(maxsize=16)
def _caught_maker(env):
    """``make((controller, catch)) -> policy`` of :func:`caught_controllers`, one per env."""
    from jmbrl.loop.policies import caught

    def make(row):
        ctrl, catch = row
        return caught(env, ctrl.as_policy(), catch)

    return make


class Iteration(NamedTuple):
    """The record of one :func:`iterate` call.

    Attributes:
        params, info: what ``spec.fit`` returned (the model of this iteration).
        plan: the :class:`jmbrl.control.I2CResult` on the model (``[N, ...]``).
        controller: the controllers that acted and were evaluated: the plan's, except that a
            state whose plan failed (``plan.ok`` false: a covariance lost positive
            definiteness) keeps its previous controller, or, in the first iteration, takes
            the first successful state's; when every plan failed, the previous controllers
            act again (in the first iteration that is an error).
        rows: ``[E]`` the initial states the real episodes started from.
        new: the real :class:`Transitions` of this iteration (up to each episode's ``done``).
        trajectory: the real episodes ``[E, ...]`` (whole, also past a ``done``).
        model_error: ``[n]`` the model's one-step RMSE on ``new``, before training on it
            (angles wrapped).
        evaluation: the controllers' :class:`Evaluation` from the ``N`` initial states.
        times: per stage (``fit``, ``plan``, ``act``, ``eval``) its wall seconds ``<stage>_s``,
            the XLA programs compiled in it ``<stage>_compiles`` and their seconds
            ``<stage>_compile_s`` (:class:`jmbrl.utils.stages.Stages`).
        catch: the :class:`jmbrl.control.Catch` that balanced near upright
            (``spec.catch_zone > 0``; else ``None``).
        kept: ``[N]`` bool, the states whose previous controller acted again because the
            model predicted it better (``spec.keep_better``; all False without it).
        model_returns: ``[N]`` the acting controllers' returns predicted by the model (NaN
            where it diverged; ``None`` without ``spec.keep_better``).
    """

    params: Any
    info: Any
    plan: Any
    controller: Any
    rows: np.ndarray
    new: Transitions
    trajectory: Trajectory
    model_error: np.ndarray
    evaluation: Evaluation
    times: dict
    catch: Any = None
    kept: np.ndarray | None = None
    model_returns: np.ndarray | None = None


class IterateResult(NamedTuple):
    """What :func:`iterate` returns; unpacks as ``buffer, it``.

    Attributes:
        buffer: the :class:`TransitionBuffer` with the iteration's new real transitions.
        iteration: the :class:`Iteration` record.
    """

    buffer: TransitionBuffer
    iteration: Iteration


def acting_rows(k: int, episodes: int, num_states: int) -> np.ndarray:
    """``[E]`` initial-state rows of iteration ``k >= 1``: the episodes cycle through the
    ``N`` states over the iterations."""
    return (np.arange(episodes) + (int(k) - 1) * episodes) % int(num_states)


def real_transitions(traj: Trajectory) -> Transitions:
    """The transitions a real system yields from ``traj [E, T, ...]``: each episode up to and
    including the step that reports ``done`` (the episode ends there; later steps are not
    data and are not counted)."""
    keep = ~np.asarray(after_done(traj.dones)).reshape(-1)
    flat = Transitions.from_trajectory(jax.tree.map(np.asarray, traj))
    return Transitions(*(None if a is None else jnp.asarray(a[keep]) for a in flat))


def state_error(pred, true, angle_dims) -> np.ndarray:
    """``pred - true`` (numpy, ``[..., n]``) with the differences of the angle dimensions
    wrapped to ``[-pi, pi)`` (a full turn is no error)."""
    err = np.array(pred, dtype=np.float64) - np.asarray(true)
    for d in angle_dims:
        err[..., d] = np.mod(err[..., d] + np.pi, 2 * np.pi) - np.pi
    return err


def _check_finite(name: str, value) -> None:
    if not np.all(np.isfinite(np.asarray(value))):
        raise FloatingPointError(f"{name} contain NaN or inf")


def iterate(
    spec: LoopSpec,
    key: jax.Array,
    k: int,
    buffer: TransitionBuffer,
    x0: jax.Array,
    previous=None,
    previous_params=None,
) -> IterateResult:
    """Run iteration ``k >= 1`` of the loop: fit, plan, act, evaluate (see the module).

    Args:
        spec: the :class:`LoopSpec`.
        key: this iteration's key (``fold_in(root, k)`` by convention).
        k: the iteration number (chooses the acting rows).
        buffer: all real data so far (at least one transition).
        x0: ``[N, n]`` the planning and evaluation initial states.
        previous: the previous iteration's controllers (used when ``spec.warm_start``).
        previous_params: the previous iteration's model parameters (used when
            ``spec.warm_model``).

    Returns:
        :class:`IterateResult` ``(buffer with the new transitions, Iteration)``.

    Raises:
        ValueError: an empty buffer or a wrong ``x0`` shape.
        FloatingPointError: the fitted model, the plan or the new data are not finite, or the
            plan lost positive definiteness.
    """
    env = spec.env
    x0 = jnp.asarray(x0)
    if x0.ndim != 2 or x0.shape[1] != env.state_size:
        raise ValueError(f"x0 must have shape [N, {env.state_size}], got {tuple(x0.shape)}")
    if int(buffer.size) < 1:
        raise ValueError("the buffer is empty: collect some data before the first iteration")
    key_fit, key_act = jax.random.split(key)
    stages = Stages()

    with stages("fit"):
        params, info = spec.fit_model(key_fit, buffer, previous_params)
        jax.block_until_ready(params)

    with stages("plan"):
        start = previous if spec.warm_start else None
        plan = spec.planner(params, x0, start)
        jax.block_until_ready(plan)
        controller = _keep_failed(plan, previous, k)
        _check_finite("the plan's controllers", controller.k)
        catch = spec.balancer(params) if spec.catch_zone > 0 else None
        kept, model_returns = np.zeros(x0.shape[0], bool), None
        if spec.keep_better and previous is not None and previous.K.shape == controller.K.shape:
            controller, kept, model_returns = _keep_better(
                spec, params, controller, previous, x0, catch
            )

    with stages("act"):
        controllers = spec.acting_policies(controller, catch)
        rows = acting_rows(k, spec.episodes, x0.shape[0])
        _, traj = collect(
            env,
            controllers.take(rows),
            key_act,
            spec.episodes,
            spec.act_episode,
            x0=x0[rows],
            dither_std=spec.dither_std,
        )
        new = real_transitions(traj)
        _check_finite("the collected transitions", new.next_states)
        # both compiled once per size bucket (jmbrl.utils.rows), not per episode length
        most = spec.episodes * spec.act_episode  # the rows of episodes that never end early
        pred = map_rows(spec.dynamics, params, new.states, new.actions, size=most)
        _check_finite("the model's predictions", pred)
        err = state_error(pred, new.next_states, env.angle_dims)
        model_error = np.sqrt(np.mean(err**2, axis=0))
        buffer = buffer.extend(new, size=most)

    with stages("eval"):
        ev = jax.tree.map(np.asarray, evaluate(env, controllers, x0, horizon=spec.episode))
    times = stages.times
    record = Iteration(
        params, info, plan, controller, rows, new, traj, model_error, ev, times, catch, kept,
        model_returns,
    )  # fmt: skip
    return IterateResult(buffer, record)


def _keep_failed(plan, previous, k: int):
    """The plan's controllers, with the failed states' replaced (see :class:`Iteration`)."""
    ok = np.asarray(plan.ok)
    if ok.all():
        return plan.controller
    ctrl = plan.controller
    usable = previous is not None and previous.K.shape == ctrl.K.shape
    if not ok.any():
        if usable:
            # every plan lost positive definiteness on this model: the previous controllers
            # act again (the run goes on and gathers data; a refit may plan again), instead
            # of the run stopping (mbrl-qube seed 1, iteration 2, did so)
            return previous
        raise FloatingPointError(
            f"I2C on the model failed for every initial state in iteration {k}, with no "
            "previous controllers to fall back on: a covariance lost positive definiteness "
            "(raise I2CConfig.dynamics_jitter, lower the temperature)"
        )
    if not usable:
        first = int(np.argmax(ok))
        previous = ctrl._replace(
            K=jnp.broadcast_to(ctrl.K[first], ctrl.K.shape),
            k=jnp.broadcast_to(ctrl.k[first], ctrl.k.shape),
            cov=jnp.broadcast_to(ctrl.cov[first], ctrl.cov.shape),
        )

    return _pick_rows(ok, ctrl, previous)


def _pick_rows(mask, new, old):
    """The TVLGC ``[N, ...]`` with row ``i`` from ``new`` where ``mask[i]``, else ``old``
    (the bounds are ``new``'s)."""
    gains = _pick_leaves(mask, (new.K, new.k, new.cov), (old.K, old.k, old.cov))
    return new._replace(K=gains[0], k=gains[1], cov=gains[2])


def _pick_leaves(mask, new, old):
    """The pytree (every leaf ``[N, ...]``, e.g. catch rows) with row ``i`` of ``new``
    where ``mask[i]``, else of ``old``."""
    mask = jnp.asarray(mask)
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (jnp.ndim(a) - 1)), a, b), new, old
    )


def frozen_model_step(spec: LoopSpec, params):
    """``step(x, u) -> x'``: the model's mean step, frozen at a ``done`` state (a real episode
    ends there; the model, with no data past the box, would diverge). A
    :class:`jax.tree_util.Partial` of ``params``, so a program that takes it as an argument
    (DAgger's roll-outs) runs the next refit without compiling again."""
    return jax.tree_util.Partial(_frozen_step(spec.env, spec.dynamics), params)


@functools.lru_cache(maxsize=16)
def _frozen_step(env, dynamics):
    def step(params, x, u):
        return jnp.where(env.terminated(env.params, x), x, dynamics(params, x, u))

    return step


def _model_returns(spec: LoopSpec, params, controllers, x0, catch=None) -> np.ndarray:
    """``[S, N]`` the returns on the model's mean step (frozen at a ``done``, with the env's
    reward) of each of ``S`` controller sets (``controllers``, a sequence of TVLGCs ``[N,
    ...]``, one per row of ``x0``), in one roll-out program; -inf where the model diverged."""
    n, sets = x0.shape[0], len(controllers)
    stacked = jax.tree.map(lambda *a: jnp.concatenate(a), *controllers)
    model = frozen_model_step(spec, params)
    ev = evaluate(
        spec.env,
        spec.acting_policies(stacked, catch),
        jnp.tile(x0, (sets, 1)),
        horizon=spec.episode,
        step=lambda key, x, u: model(x, u),
    )
    returns = np.asarray(ev.returns, dtype=np.float64)
    returns = np.where(np.asarray(ev.finite) & np.isfinite(returns), returns, -np.inf)
    return returns.reshape(sets, n)


def _keep_better(spec: LoopSpec, params, controller, previous, x0, catch=None):
    """Per state, the previous controller where the model predicts it a strictly higher
    return than the new one (both with ``catch``): ``(controllers, kept [N], model returns
    [N] of them)``."""
    new, old = _model_returns(spec, params, (controller, previous), x0, catch)
    kept = old > new
    returns = np.where(kept, old, new)
    return (
        _pick_rows(~kept, controller, previous),
        kept,
        np.where(np.isfinite(returns), returns, np.nan),
    )
