"""The whole model-based loop of thesis Fig. 5.1 as a library, in optax's shape.

``loop = make_loop(spec)`` returns :class:`Loop` ``(init, update)`` over a typed
:class:`LoopState`; :func:`run` iterates until solved or out of budget. A notebook drives it
cell by cell and plots from the state::

    spec = LoopSpec(env, problem, i2c, *model_pair(...)[:2], acting="policy",
                    plan_starts=starts, eval_starts={"env": x_env, "spread": x_spread},
                    distill=Distill(learner, DAggerConfig(...)), solved=solved)
    loop = make_loop(spec)
    state = loop.init(key, explore(env, spec.explore, jax.random.fold_in(key, 0)))
    state, info = loop.update(state)                      # one iteration
    result = run(loop, state, Until(budget=3_000))        # until solved or the budget
    plt.plot([h["env_steps"] for h in result.state.history], ...)

**One iteration** ``k`` (key ``fold_in(state.key, k)``), by ``spec.acting``:

* ``"controllers"`` (the per-start I2C controllers act; :func:`jmbrl.loop.iterate`): fit the
  model on all data, plan with I2C from the fixed ``plan_starts``, run the plan's
  controllers in the true system (cycling through the starts over the iterations), evaluate
  them from those starts. Their product is bound to those starts.
* ``"policy"`` (thesis Fig. 5.1, one global policy): fit; plan with I2C on the model from
  planning starts drawn afresh (``plan_starts(key)``); **distil** the plan into an SNGP policy
  by DAgger *in the model* (the importance-weighted mixture of the I2C controllers as the
  expert, :mod:`jmbrl.agents.dagger`), warm-started from the previous iteration's policy;
  **act** with the policy (dithered as configured) in the true system from the env's own
  reset, as a real system starts; **evaluate** the policy apart, from fixed evaluation starts
  that no plan used (``eval_starts``, e.g. the env's distribution and a spread).

Either way only the acting episodes touch the real system: every step of them up to and
including a ``done`` is counted (``state.env_steps``) and added to the buffer; the model's
one-step error on them is measured before it trains on them. The evaluation episodes are
counted apart and never enter the data.

Keys: iteration ``k`` splits ``fold_in(state.key, k)`` (the controllers' path exactly as
:func:`jmbrl.loop.iterate`), so a loop resumed from a saved state ends as the uninterrupted
one (:mod:`jmbrl.loop.checkpoint`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.loop.buffer import TransitionBuffer
from jmbrl.loop.collect import Transitions, collect
from jmbrl.loop.evaluate import evaluate
from jmbrl.loop.mbrl import LoopSpec, frozen_model_step, iterate, real_transitions, state_error
from jmbrl.loop.policies import caught
from jmbrl.utils.rows import map_rows
from jmbrl.utils.stages import Stages

__all__ = [
    "Distill",
    "Exploration",
    "IterationInfo",
    "Kept",
    "Loop",
    "LoopState",
    "RunResult",
    "Until",
    "explore",
    "make_loop",
    "run",
]

ACTING = ("controllers", "policy")


@dataclasses.dataclass(frozen=True)
class Exploration:
    """Iteration 0: smooth random actions from the env's reset (or a spread), no planner.

    The actions are the dither of :func:`jmbrl.loop.collect` on the zero policy: AR(1) noise
    of standard deviation ``dither_std`` and correlation ``dither_correlation``, clipped to
    the env's bound (the same two names everywhere the loop adds noise to actions).

    Attributes:
        episodes, horizon: ``E`` episodes of ``T`` steps.
        dither_std, dither_correlation: the noise (std > 0, correlation in [0, 1)).
        starts: ``"env"`` (the env's reset) or ``"spread"`` (:func:`jmbrl.loop.spread_states`).
    """

    episodes: int = 5
    horizon: int = 100
    dither_std: float = 2.0
    dither_correlation: float = 0.9
    starts: Literal["env", "spread"] = "env"

    def __post_init__(self):
        if int(self.episodes) < 1 or int(self.horizon) < 1:
            raise ValueError(
                f"Exploration: episodes and horizon must be >= 1, got {self.episodes}, "
                f"{self.horizon}"
            )
        if not self.dither_std > 0:
            raise ValueError(f"Exploration: dither_std must be > 0, got {self.dither_std}")
        if not 0.0 <= self.dither_correlation < 1.0:
            raise ValueError(
                f"Exploration: dither_correlation must be in [0, 1), got {self.dither_correlation}"
            )
        if self.starts not in ("env", "spread"):
            raise ValueError(f"Exploration: starts must be 'env' or 'spread', got {self.starts!r}")

    @property
    def steps(self) -> int:
        return int(self.episodes) * int(self.horizon)


def explore(
    env, exploration: Exploration, key: jax.Array, spread: Callable | None = None
) -> Transitions:
    """Iteration 0's real transitions (up to each episode's ``done``), from ``key`` (by
    convention ``fold_in(root, 0)``); ``spread(key, num) -> [num, n]`` replaces
    :func:`jmbrl.loop.spread_states` for ``starts="spread"``."""
    from jmbrl.envs import zero_policy
    from jmbrl.loop.starts import spread_states

    k_x0, k_roll = jax.random.split(key)
    starts = None
    if exploration.starts == "spread":
        draw = spread if spread is not None else functools.partial(spread_states, env)
        starts = draw(k_x0, exploration.episodes)
    _, traj = collect(
        env,
        zero_policy(env.action_size),
        k_roll,
        exploration.episodes,
        exploration.horizon,
        x0=starts,
        dither_std=exploration.dither_std,
        dither_correlation=exploration.dither_correlation,
    )
    return real_transitions(traj)


@dataclasses.dataclass(frozen=True)
class Distill:
    """How the policy-acting loop distils each plan (thesis §5.1.6.2).

    Attributes:
        learner: the DAgger :class:`~jmbrl.agents.dagger.Learner` (e.g.
            :func:`jmbrl.agents.sngp_policy.sngp_learner`); iteration ``k >= 2`` starts it
            from iteration ``k - 1``'s parameters.
        config: the :class:`~jmbrl.agents.dagger.DAggerConfig` of one iteration's DAgger (its
            ``horizon`` is the roll-outs' length in the model; its buffer starts empty each
            iteration, as the expert changes with the plan).
        bandwidth: the mixture's kernel bandwidth (:func:`~jmbrl.agents.dagger.mixture_from_i2c`).
    """

    learner: Any
    config: Any
    bandwidth: float = 0.0


class LoopState(NamedTuple):
    """Where a loop stands after ``iteration`` iterations (0: the exploration only).

    Attributes:
        iteration: the last finished iteration.
        buffer: the :class:`~jmbrl.loop.TransitionBuffer` of the real data.
        env_steps: real steps so far (exploration included; evaluation excluded).
        model_params: the last fitted model's parameters (``None`` before the first fit,
            and after a resume until the next fit: every fit starts afresh from all data).
        plan: the last plan's controllers (:class:`~jmbrl.control.TVLGC` ``[N, ...]``): with
            the controllers acting, those that acted (a failed state's replaced); ``None``
            before the first iteration.
        policy_params: the distilled policy's parameters (policy acting; else ``None``).
        history: one metrics row (a dict of JSON values) per finished iteration.
        key: the loop's root key (iteration ``k`` uses ``fold_in(key, k)``).
        kept: the :class:`Kept` pairs of ``LoopSpec.keep_validated`` (else ``None``).
    """

    iteration: int
    buffer: TransitionBuffer
    env_steps: int
    model_params: Any
    plan: Any
    policy_params: Any
    history: tuple
    key: jax.Array
    kept: Any = None


class Kept(NamedTuple):
    """Per start, the controller and catch that last swung up and held in that start's own
    real acting episode (``LoopSpec.keep_validated``).

    Attributes:
        controller: :class:`~jmbrl.control.TVLGC` ``[N, ...]`` (a row with ``since`` 0 is
            a placeholder, never acted with).
        catch: :class:`~jmbrl.control.Catch` rows ``[N, ...]`` (``None`` without a catch).
        since: ``[N]`` int, the iteration whose acting episode validated the row (0: none).
    """

    controller: Any
    catch: Any
    since: np.ndarray


class IterationInfo(NamedTuple):
    """What :meth:`Loop.update` reports of one iteration (besides the new state).

    Attributes:
        row: the metrics row appended to the history.
        model_info: what ``spec.fit`` returned beside the params (e.g. the ``FitResult``).
        plan: the :class:`~jmbrl.control.I2CResult` on the model (``[N, ...]``).
        plan_starts: ``[N, n]`` the states it planned from.
        new: the real :class:`~jmbrl.loop.Transitions` of the iteration.
        trajectory: the real acting episodes (whole).
        evaluations: ``{name: Evaluation}`` per evaluation start set.
        dagger: the :class:`~jmbrl.agents.dagger.DAggerResult` (policy acting; ``None`` with
            the controllers, and when every plan failed or every DAgger roll-out in the model
            diverged, and the previous policy acted again (in the first iteration the
            learner's initial one): ``row["distil_error"]`` says which).
        catch: the :class:`~jmbrl.control.Catch` that balanced near upright
            (``spec.catch_zone > 0``; else ``None``).
        deployed: ``spec.keep_validated``: ``(controllers [N, ...], catch rows [N, ...] or
            None)`` that the evaluation ran, the kept pairs where a start has one (what the
            loop hands out); else ``None`` (the state's ``plan`` with ``catch``).
    """

    row: dict
    model_info: Any
    plan: Any
    plan_starts: jax.Array
    new: Transitions
    trajectory: Any
    evaluations: dict
    dagger: Any = None
    catch: Any = None
    deployed: Any = None


class Loop(NamedTuple):
    """``init(key, exploration_data) -> LoopState`` and ``update(state) -> (state,
    IterationInfo)``; ``spec`` is the :class:`LoopSpec` both close over."""

    init: Callable[[jax.Array, Transitions], LoopState]
    update: Callable[[LoopState], tuple[LoopState, IterationInfo]]
    spec: LoopSpec


@dataclasses.dataclass(frozen=True)
class Until:
    """When :func:`run` stops: ``after_solved`` iterations after the first solved one
    (``solved=True``; 0: at it), ``iterations`` reached, or the next iteration would pass
    ``budget`` real steps. Going on after the solve shows whether the loop stays solved."""

    budget: int
    iterations: int = 1_000
    solved: bool = True
    after_solved: int = 0


class RunResult(NamedTuple):
    """What :func:`run` returns: the last ``state``, the last ``info`` (``None`` when no
    iteration ran), ``reason`` (``"solved"``, ``"iterations"`` or ``"budget"``) and
    ``solved_at`` (the real steps of the first solved iteration, or ``None``)."""

    state: LoopState
    info: IterationInfo | None
    reason: str
    solved_at: int | None


def _check_spec(spec: LoopSpec) -> None:
    if spec.acting not in ACTING:
        raise ValueError(f"LoopSpec.acting must be one of {ACTING}, got {spec.acting!r}")
    if spec.acting == "policy" and spec.distill is None:
        raise ValueError("LoopSpec(acting='policy') needs distill=Distill(learner, config)")
    if spec.acting == "controllers" and callable(spec.plan_starts):
        raise ValueError("LoopSpec(acting='controllers') plans from fixed starts: an array")
    if spec.plan_starts is None:
        raise ValueError("LoopSpec.plan_starts is required by make_loop")


def make_loop(spec: LoopSpec) -> Loop:
    """The :class:`Loop` of ``spec`` (see the module). ``spec.plan_starts``: ``[N, n]`` fixed
    starts (controllers acting) or ``plan_starts(key) -> [N, n]`` (policy acting: drawn
    afresh each iteration); ``spec.eval_starts``: ``{name: [E, n]}`` (default with the
    controllers: ``{"plan": plan_starts}``); ``spec.solved(evaluations) -> bool``."""
    _check_spec(spec)

    def init(key: jax.Array, data: Transitions) -> LoopState:
        n = int(data.states.shape[0])
        if n < 1:
            raise ValueError("init: the exploration data hold no transition")
        dtype = jnp.asarray(data.states).dtype  # float32, or float64 under x64 data
        buffer = TransitionBuffer.create(
            spec.capacity, spec.env.state_size, spec.env.action_size, dtype
        ).add(data)
        return LoopState(0, buffer, n, None, None, None, (), key)

    def update(state: LoopState) -> tuple[LoopState, IterationInfo]:
        if spec.acting == "controllers":
            return _controllers_iteration(spec, state)
        return _policy_iteration(spec, state)

    return Loop(init, update, spec)


def run(
    loop: Loop,
    state: LoopState,
    until: Until,
    on_iteration: Callable[[LoopState, IterationInfo], None] | None = None,
    progress_fn: Callable[[int, dict], None] | None = None,
) -> RunResult:
    """Iterate ``loop`` from ``state`` until ``until`` says stop; ``on_iteration(state,
    info)`` after each iteration (to log, plot or save; an exception in it stops the run),
    then brax's progress hook ``progress_fn(env_steps, row)`` with the iteration's history
    row (:mod:`jmbrl.utils.progress`: e.g. a ``JsonlWriter`` or a ``ProgressBar``)."""
    first = next((h for h in state.history if h["solved"]), None)
    solved_at = None if first is None else first["env_steps"]
    solved_k = None if first is None else first["iteration"]
    info, reason = None, "iterations"
    per_iteration = loop.spec.episodes * loop.spec.act_episode
    while True:
        if (
            until.solved
            and solved_k is not None
            and state.iteration - solved_k >= int(until.after_solved)
        ):
            reason = "solved"
            break
        if state.iteration >= until.iterations:
            reason = "iterations"
            break
        if state.env_steps + per_iteration > until.budget:
            reason = "budget"
            break
        state, info = loop.update(state)
        if on_iteration is not None:
            on_iteration(state, info)
        if progress_fn is not None:
            progress_fn(int(info.row["env_steps"]), info.row)
        if info.row["solved"] and solved_at is None:
            solved_at, solved_k = info.row["env_steps"], info.row["iteration"]
    return RunResult(state, info, reason, solved_at)


# ----------------------------------------------------------------------------- iterations
def _eval_sets(spec: LoopSpec) -> Mapping[str, Any]:
    if spec.eval_starts is not None:
        return spec.eval_starts
    if spec.acting == "controllers":
        return {"plan": spec.plan_starts}
    raise ValueError("LoopSpec(acting='policy') needs eval_starts={name: [E, n]}")


def _eval_columns(spec: LoopSpec, evaluations: dict) -> dict:
    """Per start set: ``eval_success_<set>`` (episodes up), ``eval_return_<set>`` (mean)
    and ``eval_returns_<set>`` (per episode)."""
    row = {}
    for name, ev in evaluations.items():
        row[f"eval_success_{name}"] = int(np.sum(ev.success))
        row[f"eval_return_{name}"] = float(np.mean(ev.returns))
        row[f"eval_returns_{name}"] = np.asarray(ev.returns).tolist()
    return row


def _solved(spec: LoopSpec, evaluations: dict) -> bool:
    if spec.solved is None:
        return bool(all(np.all(ev.success) for ev in evaluations.values()))
    return bool(spec.solved(evaluations))


def _common_row(k, env_steps, new, model_info, plan, model_error, times) -> dict:
    row = {
        "iteration": k,
        "env_steps": env_steps,
        "new_steps": int(new.states.shape[0]),
        "model_rmse_new_data": np.asarray(model_error).tolist(),
        "i2c_converged": int(np.asarray(plan.converged).sum()),
        "i2c_failed": int((~np.asarray(plan.ok)).sum()),
        "i2c_iterations": np.asarray(plan.iterations).tolist(),
    }
    loss = getattr(model_info, "train_loss", None)
    if loss is not None and np.size(loss):
        row["final_train_loss"] = float(np.asarray(loss)[-1])
    return {**row, **times}


def _controllers_iteration(spec: LoopSpec, state: LoopState):
    """:func:`jmbrl.loop.iterate` (bit for bit), plus the other evaluation sets, each start
    run by the controller planned from its nearest planning start."""
    from jmbrl.loop.starts import nearest_rows

    k = state.iteration + 1
    x0 = jnp.asarray(spec.plan_starts)
    buffer, it = iterate(
        spec, jax.random.fold_in(state.key, k), k, state.buffer, x0, state.plan, state.model_params
    )
    env_steps = state.env_steps + int(it.new.states.shape[0])
    surprise, last = _surprise(spec, state, it.model_error)
    rejected = surprise is not None and surprise > spec.reject_surprise
    controller, catch = it.controller, it.catch
    if rejected:  # the last accepted controllers act on, with their catch
        controller, catch = state.plan, _row_catch(spec, last, state.plan.k.dtype)
    kept, deployed = state.kept, None
    if spec.keep_validated:  # what worked in reality acts where a start has it
        kept = _validated(spec, k, kept, it)
        deployed = _deployed(kept, controller, catch)
    if _holds_pairs(kept):  # deployed: computed above from the same kept pairs
        policies = _policies(spec, *deployed)
    else:
        policies = spec.acting_policies(controller, catch)
    reuse = not rejected and not _holds_pairs(kept)
    evaluations = {}
    stages = Stages()
    stages.times.update(it.times)
    with stages("eval"):  # the other sets, added to iterate's evaluation
        for name, starts in _eval_sets(spec).items():
            if starts is spec.plan_starts and reuse:
                evaluations[name] = it.evaluation
                continue
            starts = jnp.asarray(starts)
            rows = nearest_rows(x0, starts, spec.env.angle_dims)
            policy = policies.take(rows)
            evaluations[name] = jax.tree.map(
                np.asarray, evaluate(spec.env, policy, starts, horizon=spec.episode)
            )
    times = stages.times
    row = _common_row(k, env_steps, it.new, it.info, it.plan, it.model_error, times)
    row.update(_eval_columns(spec, evaluations), acting_rows=it.rows.tolist())
    row.update(_catch_columns(catch))
    if it.model_returns is not None:  # spec.keep_better
        row["kept_previous"] = int(np.sum(it.kept))
        row["model_returns"] = np.asarray(it.model_returns).tolist()
    if spec.reject_surprise:
        row["surprise"] = surprise  # None in the first iteration (nothing to compare)
        row["rejected"] = bool(rejected)
    if kept is not None:
        row["validated_since"] = np.asarray(kept.since).tolist()
    row["solved"] = _solved(spec, evaluations)
    new_state = LoopState(
        k, buffer, env_steps, it.params, controller, None, (*state.history, row), state.key, kept
    )
    info = IterationInfo(
        row, it.info, it.plan, x0, it.new, it.trajectory, evaluations, catch=catch,
        deployed=deployed,
    )  # fmt: skip
    return new_state, info


def _validated(spec: LoopSpec, k: int, kept: Kept | None, it) -> Kept:
    """``kept`` with the rows whose acting episode in iteration ``k`` swung up and held
    replaced by the controller and catch that acted there (``it``: the :class:`Iteration`;
    its acting episodes are evaluation episodes, so their success is the evaluation's)."""
    from jmbrl.loop.mbrl import _pick_leaves, _pick_rows, catch_rows

    n = int(it.controller.k.shape[0])
    traj = it.trajectory
    won = np.zeros(n, bool)
    won[np.asarray(it.rows)[np.asarray(spec.env.success(traj.states, traj.dones), bool)]] = True
    acted_catch = None if it.catch is None else catch_rows(it.catch, n)
    if kept is None:
        kept = Kept(it.controller, acted_catch, np.zeros(n, np.int64))
    catch = kept.catch
    if acted_catch is not None:
        catch = acted_catch if catch is None else _pick_leaves(won, acted_catch, catch)
    return Kept(
        _pick_rows(won, it.controller, kept.controller), catch, np.where(won, k, kept.since)
    )


def deployed_policies(spec: LoopSpec, state: LoopState, catch):
    """The :class:`~jmbrl.loop.PerState` policies the evaluation of ``state`` ran with the
    controllers acting: the kept pairs of ``spec.keep_validated`` where a start has one,
    else ``state.plan`` with ``catch``."""
    if not _holds_pairs(state.kept):
        return spec.acting_policies(state.plan, catch)
    return _policies(spec, *_deployed(state.kept, state.plan, catch))


def _holds_pairs(kept: Kept | None) -> bool:
    """Whether ``kept`` holds a validated pair for some start."""
    return kept is not None and bool(np.any(np.asarray(kept.since) > 0))


def _policies(spec: LoopSpec, controller, catches):
    """The :class:`~jmbrl.loop.PerState` policies of ``controller`` with one catch per row."""
    from jmbrl.loop.mbrl import caught_rows
    from jmbrl.loop.policies import PerState

    if catches is None:
        return PerState.controllers(controller)
    return caught_rows(spec.env, controller, catches)


def _deployed(kept: Kept, controller, catch) -> tuple:
    """``(controllers, catch rows or None)`` that act in the evaluation: the kept pair where
    a start has one, else ``controller`` with ``catch``."""
    from jmbrl.loop.mbrl import _pick_leaves, _pick_rows, catch_rows

    have = np.asarray(kept.since) > 0
    ctrl = _pick_rows(have, kept.controller, controller)
    if catch is None or kept.catch is None:
        return ctrl, None
    return ctrl, _pick_leaves(have, kept.catch, catch_rows(catch, int(controller.k.shape[0])))


def _surprise(spec: LoopSpec, state: LoopState, model_error) -> tuple[float | None, dict | None]:
    """``(surprise, last accepted row)`` for ``spec.reject_surprise``: the norm of the refit
    model's per-state RMSE on this iteration's acting episodes over the same of the last
    accepted iteration's (a row without ``rejected``); ``(None, None)`` when the rule is
    off or nothing came before."""
    if not spec.reject_surprise or state.plan is None:
        return None, None
    last = next((r for r in reversed(state.history) if not r.get("rejected")), None)
    if last is None or "model_rmse_new_data" not in last:
        return None, None
    before = float(np.linalg.norm(last["model_rmse_new_data"]))
    now = float(np.linalg.norm(np.asarray(model_error, np.float64)))
    if before > 0:
        return now / before, last
    return (1.0 if now == 0 else float("inf")), last


def _row_catch(spec: LoopSpec, row: dict, dtype):
    """The :class:`~jmbrl.control.Catch` a history ``row`` acted with, from its
    ``catch_gain`` and ``catch_converged`` (the goal and zone are the spec's); ``None``
    without a catch. Rebuilt from the row, so a resumed run has it too."""
    from jmbrl.control import Catch

    if spec.catch_zone <= 0 or "catch_gain" not in row:
        return None
    stored = {"K": row["catch_gain"], "goal": spec.env.upright_state}
    stored |= {"zone": spec.catch_zone, "converged": row["catch_converged"]}
    return Catch.from_dict(stored, dtype)


def _policy_iteration(spec: LoopSpec, state: LoopState):
    """Fit, plan from fresh starts, distil by DAgger in the model, act from the env's reset,
    evaluate (see the module)."""
    env = spec.env
    k = state.iteration + 1
    key_fit, key_plan, key_distil, key_act = jax.random.split(jax.random.fold_in(state.key, k), 4)
    stages = Stages()

    with stages("fit"):
        params, model_info = spec.fit_model(key_fit, state.buffer, state.model_params)
        jax.block_until_ready(params)

    with stages("plan"):
        x0 = jnp.asarray(spec.plan_starts(key_plan))
        plan = spec.planner(params, x0, None)
        jax.block_until_ready(plan)
        ok = np.asarray(plan.ok)
        if not ok.any() and state.policy_params is None:
            raise FloatingPointError(
                f"I2C on the model failed for every planning start in iteration {k}, with no "
                "previous policy to fall back on: a covariance lost positive definiteness "
                "(raise I2CConfig.dynamics_jitter, lower the temperature)"
            )

    with stages("distil"):
        # every plan failed on this model: no expert to distil, the previous policy acts
        # again; likewise when every DAgger roll-out in the model diverged (mbrl-qube seed 1,
        # iteration 2: the model left the float range along all 10 expert roll-outs)
        out, distil_error = None, ""
        if ok.any():
            try:
                out = _distil(spec, params, plan, x0, ok, state.policy_params, key_distil)
            except FloatingPointError as err:
                distil_error = str(err)
    policy_params = state.policy_params if out is None else out.params
    if policy_params is None:
        # the first distillation diverged (mbrl-qube --acting policy, seed 0, iteration 1:
        # all 10 roll-outs in the first model left the float range): the learner's initial
        # policy acts, the run gathers data and the next iteration distils from scratch
        policy_params = spec.distill.learner.init(jax.random.fold_in(key_distil, 1))

    catch = spec.balancer(params) if spec.catch_zone > 0 else None
    with stages("act"):
        policy = caught(env, spec.distill.learner.policy(policy_params), catch)
        key_guide = jax.random.fold_in(key_act, 1)  # key_act stays the policy's alone
        _, traj = collect(
            env, policy, key_act, spec.episodes, spec.act_episode, dither_std=spec.dither_std
        )
        new = real_transitions(traj)
        guide_steps = 0
        if spec.guide_episodes and ok.any():
            _, guided = collect(
                env,
                _expert(spec, plan, ok),
                key_guide,
                spec.guide_episodes,
                spec.act_episode,
                dither_std=spec.dither_std,
            )
            guided = real_transitions(guided)
            guide_steps = int(guided.states.shape[0])
            new = jax.tree.map(lambda a, b: np.concatenate([a, b]), new, guided)
        if not np.all(np.isfinite(np.asarray(new.next_states))):
            raise FloatingPointError("the collected transitions contain NaN or inf")
        # both compiled once per size bucket (jmbrl.utils.rows), not per episode length
        most = (spec.episodes + spec.guide_episodes) * spec.act_episode  # none ends early
        pred = map_rows(spec.dynamics, params, new.states, new.actions, size=most)
        model_error = np.sqrt(np.mean(state_error(pred, new.next_states, env.angle_dims) ** 2, 0))
        buffer = state.buffer.extend(new, size=most)

    with stages("eval"):
        evaluations = {
            name: jax.tree.map(
                np.asarray, evaluate(env, policy, jnp.asarray(s), horizon=spec.episode)
            )
            for name, s in _eval_sets(spec).items()
        }
    times = stages.times

    env_steps = state.env_steps + int(new.states.shape[0])
    row = _common_row(k, env_steps, new, model_info, plan, model_error, times)
    row.update(**_eval_columns(spec, evaluations), **_dagger_columns(out))
    row.update(_catch_columns(catch))
    row["guide_steps"] = guide_steps
    row["distil_error"] = distil_error  # "" unless DAgger failed and the previous policy acted
    row["solved"] = _solved(spec, evaluations)
    controllers = plan.controller if ok.any() else state.plan
    new_state = LoopState(
        k, buffer, env_steps, params, controllers, policy_params, (*state.history, row), state.key
    )
    info = IterationInfo(row, model_info, plan, x0, new, traj, evaluations, out, catch)
    return new_state, info


def _expert(spec: LoopSpec, plan, ok):
    """DAgger's expert ``expert(key, x, t) -> u``: the mixture of the plan's controllers
    (failed starts weighted 0), its action clipped to the env's bound; a
    :class:`jax.tree_util.Partial` of the mixture, so that DAgger's roll-out program takes
    each iteration's plan as an argument."""
    from jmbrl.agents.dagger import mixture_from_i2c

    mix = mixture_from_i2c(plan, bandwidth=spec.distill.bandwidth)
    mix = mix._replace(log_prior=jnp.where(jnp.asarray(ok), mix.log_prior, -jnp.inf))
    return jax.tree_util.Partial(_clipped_mixture, mix, jnp.asarray(spec.env.action_bound))


def _clipped_mixture(mix, bound, key, x, t):
    from jmbrl.agents.dagger import mixture_policy

    # label what the expert does: the env clips its commands to the action bound, so an
    # unclipped label (tens of volts where the learner strays from a plan) is an outlier
    # the learner's standardised fit would chase for nothing
    return jnp.clip(mixture_policy(mix)(key, x, t), -bound, bound)


@functools.lru_cache(maxsize=16)
def _env_terms(env):
    """``(reward(x, u), terminated(x))`` of ``env``, one pair per env (stable functions, so
    DAgger's cached roll-out program is found again)."""

    def reward(x, u):
        return env.reward(env.params, x, u)

    def terminated(x):
        return env.terminated(env.params, x)

    return reward, terminated


def _distil(spec: LoopSpec, params, plan, x0, ok, previous, key):
    """DAgger in the model: the mixture of the plan's controllers (failed starts weighted 0)
    as the expert, the learner started from ``previous`` (or afresh), roll-outs from the
    planning starts (where the mixture's labels are good), each frozen at its first ``done``
    and dropped if the model still diverges."""
    from jmbrl.agents.dagger import Learner, dagger

    env, distill = spec.env, spec.distill
    learner = distill.learner
    if previous is not None:
        learner = Learner(lambda key: previous, learner.fit, learner.policy, learner.spec)
    good = jnp.asarray(np.flatnonzero(ok))

    def starts(key, num):
        return x0[good[jax.random.randint(key, (num,), 0, good.shape[0])]]

    reward, terminated = _env_terms(env)
    return dagger(
        _expert(spec, plan, ok),
        learner,
        frozen_model_step(spec, params),
        reward,
        starts,
        distill.config,
        key,
        log=None,
        terminated=terminated,
        nonfinite="drop",  # the model may diverge far from its data: drop such roll-outs
    )


def _catch_columns(catch) -> dict:
    """``catch_converged`` and ``catch_gain`` (the LQR gain ``[m, n]``) when a catch acted."""
    if catch is None:
        return {}
    return {
        "catch_converged": bool(catch.converged),
        "catch_gain": np.asarray(catch.K, np.float64).tolist(),
    }


def _dagger_columns(out) -> dict:
    if out is None:  # every plan failed: nothing distilled, the previous policy acted
        return {
            "dagger_best_round": -1,
            "dagger_model_return": float("nan"),
            "dagger_train_rmse": float("nan"),
            "dagger_dropped_episodes": 0,
        }
    last = out.history[out.best_round]
    return {
        "dagger_best_round": int(out.best_round),
        "dagger_model_return": float(last.get("learner_return", last["executed_return"])),
        "dagger_train_rmse": float(last.get("train_rmse", np.nan)),
        "dagger_dropped_episodes": int(sum(h.get("dropped_episodes", 0) for h in out.history)),
    }
