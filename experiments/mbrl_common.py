"""The command-line glue both closed-loop experiments share (``mbrl-pendulum``, ``mbrl-qube``).

The loop is the library's (:func:`jmbrl.loop.make_loop`: fit, plan, distil when the policy
acts, act, evaluate; :func:`jmbrl.loop.run` until solved or out of budget); the SNGP model is
:func:`jmbrl.models.dynamics.model_pair`. This module only turns the command line into a
:class:`jmbrl.loop.LoopSpec` and adds what a run writes: per-iteration log lines, the loop's
checked state after every finished iteration (``loop_state/``, what ``--resume`` continues
from), ``iter_<k>/model/`` (the fitted model, :func:`jmbrl.models.dynamics.load_dynamics`),
``iter_<k>/policy/`` (the distilled policy, ``evaluate --policy sngp``) or
``iter_<k>/controllers.npz`` (the acting controllers, ``evaluate --policy tvlgc``), the
learning curve and the last acting policy's roll-outs in the env and the model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from experiments.core import (
    ConfigError,
    FitOptions,
    RunContext,
    check_resume,
    group,
    option,
    renamed_group_keys,
)

__all__ = ["EVAL_STREAM", "MBRLConfig", "Task", "run_loop", "sngp_model"]

#: ``fold_in(key(seed), EVAL_STREAM)`` draws the evaluation starts: a stream no plan uses
#: (iteration ``k`` uses ``fold_in(key(seed), k)``).
EVAL_STREAM = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class MBRLConfig:
    """Settings both closed loops share (each experiment sets its own defaults)."""

    #: the state size the memory estimate sizes the arrays with (experiments/core.py); the
    #: pendulum's here, the Qube's and the cart-pole's in their configs
    STATE_SIZE = 2

    seed: int = option(0, "PRNG seed of the whole loop")
    acting: Literal["controllers", "policy"] = option(
        "controllers",
        "what acts in the real system: the per-start I2C controllers, or one global SNGP "
        "policy distilled from each plan by DAgger in the model (thesis Fig. 5.1)",
    )
    explore_episodes: int = option(5, "iteration 0: exploration episodes")
    explore_horizon: int = option(100, "iteration 0: steps per exploration episode")
    explore_starts: Literal["spread", "env"] = option(
        "env", "iteration 0: the env's reset (hanging), or starts spread over the state space"
    )
    noise_std: float = option(2.0, "iteration 0: std of the smooth random actions (clipped)")
    noise_correlation: float = option(0.9, "iteration 0: AR(1) correlation of the actions")
    episodes: int = option(1, "real episodes of the acting policy per iteration")
    act_horizon: int = option(
        0, "steps per real (acting) episode (0: the env's); evaluation runs the env's"
    )
    dither_std: float = option(0.0, "white dither on the acting policy's actions")
    guide_episodes: int = option(
        0,
        "policy acting: real episodes per iteration of the plan's mixture (DAgger's expert) "
        "from the env's reset besides the policy's, for data along the plans (0: the policy "
        "alone, as thesis Fig. 5.1)",
    )
    iterations: int = option(20, "iteration limit")
    after_solved: int = option(
        0, "iterations to go on after the first solved one (0: stop there), to see it stays"
    )
    budget: int = option(4_000, "real env steps, exploration included")
    initial_states: int = option(
        10, "controllers acting: the planning and evaluation initial states N (thesis: 10)"
    )
    plan_states: int = option(20, "policy acting: planning starts drawn afresh each iteration")
    plan_spread: float = option(
        0.75,
        "policy acting: the share of the planning starts spread over the state space (the "
        "rest from the env's initial distribution, where the policy acts)",
    )
    eval_states: int = option(20, "policy acting: evaluation starts per set (env, spread)")
    dynamics: FitOptions = group(
        FitOptions(layers=2, hidden=64, num_features=128, epochs=100),
        "the SNGP dynamics model, fitted each iteration",
    )
    alpha: float = option(5.0, "I2C's constant temperature")
    max_iterations: int = option(100, "I2C iteration limit per plan")
    dynamics_jitter: float = option(1e-7, "I2C: variance added to each predicted state covariance")
    warm_start: bool = option(False, "start each iteration's I2C from the previous plan")
    time_parallel: bool = option(
        False,
        "I2C's filter and smoother as associative scans over time (I2CConfig.time_parallel): "
        "slower on a 2-core CPU (BENCHMARKS.md), for many-lane devices",
    )
    catch_zone: float = option(
        0.0,
        "within this many rad of upright the acting controllers (or policy) hand over to the "
        "LQR of the fitted model at upright (0: no catch)",
    )
    keep_better: bool = option(
        False,
        "controllers acting: per start, the previous controller acts again where the refit "
        "model predicts it a higher return than the new plan's",
    )
    reject_surprise: float = option(
        0.0,
        "controllers acting (off with the policy): set an iteration's new controllers aside "
        "(the last accepted act on, with their catch) when the refit model's error on their "
        "own acting episodes is over this many times the last accepted iteration's (0: off)",
    )
    keep_validated: bool = option(
        False,
        "controllers acting (off with the policy): per start, the controller and catch that "
        "swung up and held in that start's own real acting episode act in the evaluation, "
        "and are saved, until a newer plan does so (needs --act_horizon 0, no dither)",
    )
    warm_model: int = option(
        0,
        "from the second fit on, train the model on from the last iteration's for this many "
        "epochs instead of afresh for --dynamics.epochs (0: afresh)",
    )
    plan_margin: int = option(40, "steps I2C plans past the episode")
    plan_horizon: int = option(
        0,
        "I2C's horizon in steps (0: the episode plus --plan_margin); past a shorter plan its "
        "controllers hold their last gain, and the catch (--catch_zone) balances",
    )
    dagger_rounds: int = option(4, "policy acting: DAgger rounds in the model per iteration")
    dagger_buffer: int = option(20_000, "policy acting: DAgger's aggregated data set capacity")
    policy: FitOptions = group(
        FitOptions(layers=2, hidden=128, num_features=256, epochs=60),
        "policy acting: the SNGP policy DAgger trains, continued each round",
    )
    reference: bool = option(
        True,
        "also plan on the true dynamics from the same states, for comparison (a real "
        "system has none: false)",
    )
    resume: str = option("", "continue the killed run in this directory")

    #: the flat keys the groups replaced (an old spelling exits 2 naming the new one)
    RENAMED = {
        **renamed_group_keys(
            "dynamics",
            ("layers", "hidden", "num_features", "epochs", "batch_size", "learning_rate"),
        ),
        **renamed_group_keys(
            "policy",
            {
                "policy_hidden": "hidden",
                "policy_layers": "layers",
                "policy_features": "num_features",
                "dagger_epochs": "epochs",
            },
        ),
    }
    #: options a resumed run may change (the others must match the killed run's)
    RESUME_FREE = ("resume", "iterations", "budget", "reference", "after_solved")
    #: keys that must be > 0 beyond the shared value table of experiments/core.py (which
    #: already checks sizes, rates, alpha, dither_std, plan_margin and noise_correlation)
    POSITIVE_FLOATS = ("noise_std", "dynamics_jitter")

    def validate(self) -> None:
        for key in self.POSITIVE_FLOATS:
            if not getattr(self, key) > 0:  # also NaN
                raise ValueError(f"--{key} must be > 0, got {getattr(self, key)}")
        if self.warm_model < 0:
            raise ValueError(f"--warm_model must be >= 0 epochs, got {self.warm_model}")
        if not (self.reject_surprise == 0 or self.reject_surprise >= 1):  # also NaN
            raise ValueError(
                f"--reject_surprise must be 0 (off) or >= 1, got {self.reject_surprise}"
            )
        if not 0.0 <= self.plan_spread <= 1.0:
            raise ValueError(f"--plan_spread must be in [0, 1], got {self.plan_spread}")
        if self.explore_episodes * self.explore_horizon > self.budget:
            raise ValueError(
                "the exploration alone (--explore_episodes x --explore_horizon = "
                f"{self.explore_episodes * self.explore_horizon}) exceeds --budget {self.budget}"
            )
        if self.resume:
            from jmbrl.loop.checkpoint import is_loop_state

            path = Path(self.resume)
            if not path.is_dir():
                raise ValueError(f"--resume {self.resume}: no such directory")
            if not is_loop_state(path / STATE_DIR):
                raise ValueError(
                    f"--resume {self.resume}: not an mbrl run directory (no {STATE_DIR}/ "
                    "there), or killed before its first iteration finished"
                )


#: where a run keeps its loop state (:mod:`jmbrl.loop.checkpoint`)
STATE_DIR = "loop_state"


@dataclasses.dataclass(frozen=True)
class Task:
    """What differs between the systems.

    Attributes:
        name: the experiment's name (recorded with the loop state; a resume must match it).
        env_id, reward: the env (``reward``: the Qube's reward kind, or ``None``).
        env: the jmbrl env.
        problem: the I2C :class:`jmbrl.control.Problem` on the true dynamics (its cost and
            bounds are what the loop plans with; its dynamics gives the reference only).
        x0: ``[N, n]`` the controllers' fixed planning and evaluation starts.
        spread_states: ``spread_states(key, num) -> [num, n]`` exploration starts spread over
            the state space (``--explore_starts spread``).
        solved: ``solved(scores: {set: [E]}, success: {set: [E] bool}) -> bool`` over the
            evaluation sets (controllers: ``"plan"``; policy: ``"env"`` and ``"spread"``).
        score: ``(label, fn)``: what the log and the learning curve show, ``fn(returns) ->``
            a number per episode (the pendulum: its cost; the Qube: its return).
        command: optional ``command(x [n], u [m]) -> u_applied [m]``, a *known* map from the
            action to what reaches the system (the Qube's safety limiter, our own software).
        catch_cost: optional stage cost whose Hessians at upright weigh the catch's LQR
            (:class:`jmbrl.loop.LoopSpec`'s ``catch_cost``; default: ``problem``'s cost).
    """

    name: str
    env_id: str
    reward: str | None
    env: Any
    problem: Any
    x0: Any
    spread_states: Callable | None
    solved: Callable[[dict, dict], bool]
    score: tuple[str, Callable[[np.ndarray], np.ndarray]]
    command: Callable | None = None
    catch_cost: Callable | None = None


def sngp_model(config: MBRLConfig, env, command=None):
    """The SNGP dynamics of ``config`` as the library's
    :class:`~jmbrl.models.dynamics.ModelPair` (fit afresh from the iteration's key)."""
    from jmbrl.models.dynamics import DynamicsSpec, model_pair

    train = config.dynamics.train_config(log_every=0)
    model = config.dynamics.sngp(env.state_size)
    return model_pair(model, DynamicsSpec(env.angle_dims, env.action_bound), train, command)


def policy_learner(config: MBRLConfig, env):
    """The SNGP policy DAgger trains (``--policy.*``), continued from its previous variables
    for ``--policy.epochs`` epochs a round."""
    from jmbrl.agents.sngp_policy import sngp_learner

    model = config.policy.sngp(env.action_size)
    train = config.policy.train_config(log_every=0)
    return sngp_learner(
        model, env.state_size, train, angle_dims=env.angle_dims, action_bound=env.action_bound
    )


def _eval_starts(config: MBRLConfig, task: Task) -> dict:
    """The policy's fixed evaluation sets, from a stream no plan uses: ``env`` (the env's
    initial distribution) and ``spread`` (:func:`jmbrl.loop.spread_states`)."""
    import jax

    from jmbrl.loop import initial_states, spread_states

    k_env, k_spread = jax.random.split(jax.random.fold_in(jax.random.key(config.seed), EVAL_STREAM))
    return {
        "env": initial_states(task.env, k_env, config.eval_states),
        "spread": spread_states(task.env, k_spread, config.eval_states),
    }


def _plan_starts(config: MBRLConfig, env):
    """``plan_starts(key) -> [N, n]``: ``--plan_spread`` of them spread over the state space
    (where the policy is judged), the rest, at least one, from the env's initial
    distribution (where it acts); drawn afresh each iteration."""
    import jax
    import jax.numpy as jnp

    from jmbrl.loop import initial_states, spread_states

    n_spread = min(int(round(config.plan_spread * config.plan_states)), config.plan_states - 1)
    n_env = config.plan_states - n_spread

    def plan_starts(key):
        k_env, k_spread = jax.random.split(key)
        parts = [initial_states(env, k_env, n_env)]
        if n_spread:
            parts.append(spread_states(env, k_spread, n_spread))
        return jnp.concatenate(parts)

    return plan_starts


def _keeps_validated(config: MBRLConfig, env) -> bool:
    """``--keep_validated`` where it can act: the controllers acting, in acting episodes
    that are evaluation episodes (:class:`jmbrl.loop.LoopSpec`'s ``keep_validated``)."""
    full = config.act_horizon in (0, int(env.horizon)) and config.dither_std == 0
    return bool(config.keep_validated and config.acting == "controllers" and full)


def _loop_spec(config: MBRLConfig, task: Task):
    """``(LoopSpec, as_model)`` of ``task``: I2C planning one episode plus ``--plan_margin``
    steps on the SNGP model (``as_model(params)``: its :class:`DynamicsModel`); with
    ``--acting policy`` DAgger distils each plan into the SNGP policy."""
    import jax.numpy as jnp

    from jmbrl.agents.dagger import DAggerConfig
    from jmbrl.control import I2CConfig, temperature
    from jmbrl.loop import Distill, Exploration, LoopSpec

    env = task.env
    i2c = I2CConfig(
        horizon=config.plan_horizon or int(env.horizon) + config.plan_margin,
        temperature=temperature.Constant(value=config.alpha),
        max_iterations=config.max_iterations,
        threshold=1.0,
        dynamics_jitter=config.dynamics_jitter,
        time_parallel=config.time_parallel,
    )
    fit, dynamics, as_model = sngp_model(config, env, task.command)
    explore = Exploration(
        config.explore_episodes,
        config.explore_horizon,
        config.noise_std,
        config.noise_correlation,
        config.explore_starts,
    )
    common = dict(
        episodes=config.episodes,
        act_horizon=config.act_horizon,
        dither_std=config.dither_std,
        warm_start=config.warm_start,
        keep_better=config.keep_better,
        # the rule keeps controllers: with the policy acting it is off (run_loop says so)
        reject_surprise=config.reject_surprise if config.acting == "controllers" else 0.0,
        keep_validated=_keeps_validated(config, env),
        warm_model=config.warm_model,
        catch_zone=config.catch_zone,
        catch_cost=task.catch_cost,
        acting=config.acting,
        explore=explore,
        capacity=config.budget,
    )
    label, score = task.score

    def solved(evaluations):
        scores = {k: score(np.asarray(ev.returns)) for k, ev in evaluations.items()}
        return task.solved(scores, {k: np.asarray(ev.success) for k, ev in evaluations.items()})

    if config.acting == "controllers":
        x0 = jnp.asarray(task.x0)
        spec = LoopSpec(
            env, task.problem, i2c, fit, dynamics, plan_starts=x0, solved=solved, **common
        )
        return spec, as_model
    distill = Distill(
        policy_learner(config, env),
        DAggerConfig(
            rounds=config.dagger_rounds,
            episodes_per_round=config.plan_states,
            horizon=int(env.horizon),
            buffer_size=config.dagger_buffer,
            beta0=1.0,
            keep_best=True,
        ),
    )
    spec = LoopSpec(
        env,
        task.problem,
        i2c,
        fit,
        dynamics,
        plan_starts=_plan_starts(config, env),
        eval_starts=_eval_starts(config, task),
        distill=distill,
        solved=solved,
        guide_episodes=config.guide_episodes,
        **common,
    )
    return spec, as_model


def _state_record(config: MBRLConfig, task: Task) -> dict:
    """What the loop state records of the run (a resume must match it)."""
    settings = {k: v for k, v in dataclasses.asdict(config).items() if k not in config.RESUME_FREE}
    return {"experiment": task.name, "env_id": task.env_id, "config": settings}


def run_loop(config: MBRLConfig, ctx: RunContext, task: Task) -> dict:
    """Run (or resume) the closed loop of ``task``; returns the metrics."""
    import jax

    from jmbrl.loop import Until, make_loop, run

    spec, as_model = _loop_spec(config, task)
    default = type(config).__dataclass_fields__["reject_surprise"].default
    if config.reject_surprise != default and not spec.reject_surprise:  # typed, not in force
        ctx.log("--reject_surprise acts with the controllers acting only: off with the policy")
    typed = config.keep_validated != type(config).__dataclass_fields__["keep_validated"].default
    if config.keep_validated and not spec.keep_validated and (typed or config.acting != "policy"):
        ctx.log(
            "--keep_validated acts with the controllers acting, in acting episodes as long as "
            "the evaluation's and without dither only: off"
        )
    loop = make_loop(spec)
    record = _state_record(config, task)
    state = _resumed_state(config, task, spec)  # checked before any work
    ref_score = _reference_score(config, ctx, task, spec.i2c)
    if state is None:
        state = _explore(ctx, task, loop, jax.random.key(config.seed))

    def on_iteration(state, info):
        _record_iteration(ctx, task, spec, (as_model, record), state, info, ref_score)

    until = Until(config.budget, config.iterations, after_solved=config.after_solved)
    label = task.score[0]  # a bar over the real-step budget (a terminal only)
    bar = ctx.bar("loop", config.budget, " real step", (f"eval_{label}", "n_success"), task.name)
    bar.tick(int(state.env_steps))
    result = run(loop, state, until, on_iteration)
    ctx.close_bar("loop")
    if result.reason == "budget":
        ctx.log(f"stop: another iteration would pass the budget of {config.budget} steps")
    _final_figures(ctx, task, spec, result.state)
    solved_at = result.solved_at
    ctx.log(
        f"solved: {solved_at is not None}" + (f" at {solved_at} real steps" if solved_at else "")
    )
    return _run_metrics(task, list(result.state.history), solved_at, ref_score, spec)


def _explore(ctx: RunContext, task: Task, loop, root):
    """Iteration 0: the exploration (from ``fold_in(root, 0)``) in a fresh loop state."""
    import time

    import jax

    from jmbrl.loop import explore

    spec = loop.spec
    if spec.explore.starts == "spread" and task.spread_states is None:
        raise ConfigError(f"--explore_starts spread is not defined for {task.env_id}")
    t0 = time.perf_counter()
    data = explore(spec.env, spec.explore, jax.random.fold_in(root, 0), task.spread_states)
    state = loop.init(root, data)
    ctx.log(
        f"iteration 0: {state.env_steps} exploration steps (smooth random actions) in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return state


def _resumed_state(config: MBRLConfig, task: Task, spec):
    """With ``--resume``: the killed run's settings checked and its loop state restored;
    ``None`` without."""
    import jax

    from jmbrl.loop.checkpoint import load_loop_state

    if not config.resume:
        return None
    check_resume(Path(config.resume), config, task.name, config.RESUME_FREE)
    template = None
    if spec.distill is not None:
        template = spec.distill.learner.init(jax.random.key(0))
    try:
        return load_loop_state(
            Path(config.resume) / STATE_DIR, _state_record(config, task), template
        )
    except (OSError, ValueError) as err:
        raise ConfigError(f"--resume {config.resume}: {err}") from None


def _reference_score(config: MBRLConfig, ctx: RunContext, task: Task, i2c) -> float | None:
    """The reference: the same I2C on the true dynamics from the controllers' starts (not
    data), its mean score logged; ``None`` with ``--reference false``."""
    import jax
    import jax.numpy as jnp

    from jmbrl.control import make_i2c
    from jmbrl.loop import evaluate
    from jmbrl.loop.mbrl import caught_controllers

    if not config.reference:
        return None
    label, score = task.score
    x0 = jnp.asarray(task.x0)
    reference = jax.jit(make_i2c(task.problem, i2c))(x0)
    catch = None
    if config.catch_zone > 0:  # as the loop acts: caught by the LQR of the true dynamics
        from jmbrl.control import balance_lqr

        env = task.env
        goal = jnp.asarray(env.upright_state, x0.dtype)
        weigh = task.problem.cost if task.catch_cost is None else task.catch_cost
        catch = balance_lqr(task.problem.dynamics, weigh, goal, config.catch_zone, env.action_size)
    policies = caught_controllers(task.env, reference.controller, catch)
    ref_eval = evaluate(task.env, policies, x0, horizon=int(task.env.horizon))
    ref_score = float(np.mean(score(np.asarray(ref_eval.returns))))
    ctx.log(f"{task.name}: reference (I2C on the true dynamics) {label} {ref_score:.2f}")
    return ref_score


def _record_iteration(ctx: RunContext, task: Task, spec, saving, state, info, ref_score):
    """One finished iteration: its row completed with the task's score columns, its model
    (``saving = (as_model, record)``) and acting policy saved, the loop state saved with the
    run's ``record``, its log line."""
    from jmbrl.loop.checkpoint import save_loop_state
    from jmbrl.models.dynamics import save_dynamics

    as_model, record = saving
    # the row is the history's last row (the same dict): the task's columns complete it
    info.row.update(_score_columns(task, info, ref_score))
    k = state.iteration
    it_dir = ctx.out_dir / f"iter_{k}"
    it_dir.mkdir(exist_ok=True)
    save_dynamics(
        it_dir / "model",
        as_model(state.model_params),
        env_id=task.env_id,
        trained_by=task.name,
        iteration=k,
        sees_command=task.command is not None,
        env=task.env,  # its parameters too (jmbrl.utils.physics)
    )
    if spec.acting == "policy":
        from jmbrl.agents.sngp_policy import policy_model, save_sngp_policy

        pm = policy_model(spec.distill.learner, state.policy_params)
        extra = {} if info.catch is None else {"catch": info.catch.as_dict()}  # as it acted
        save_sngp_policy(
            it_dir / "policy", pm, env_id=task.env_id, trained_by=task.name, env=task.env, **extra
        )
    else:
        from jmbrl.loop.stored import save_controllers

        # what the evaluation ran: the kept pairs where --keep_validated holds one
        controller, catch = (state.plan, info.catch) if info.deployed is None else info.deployed
        save_controllers(
            it_dir / "controllers.npz",
            info.plan._replace(controller=controller),
            info.plan_starts,
            task.score[1](info.evaluations["plan"].returns),
            task.env_id,
            task.reward,
            catch=catch,
            env=task.env,
        )
    save_loop_state(ctx.out_dir / STATE_DIR, state, record)
    ctx.progress(int(info.row["env_steps"]), info.row, "loop")  # loop.jsonl, by real steps
    _log_iteration(ctx, task, info)


def _score_columns(task: Task, info, ref_score) -> dict:
    """The task's score columns of a row: ``eval_<label>`` (mean over every evaluation
    episode), per set ``eval_<label>_<set>``; with the controllers also today's per-state
    ``eval_<label>s``, ``eval_returns`` and ``n_success``."""
    label, score = task.score
    evs = info.evaluations
    scores = {name: np.asarray(score(np.asarray(ev.returns))) for name, ev in evs.items()}
    row = {
        f"eval_{label}": float(np.mean(np.concatenate(list(scores.values())))),
        "n_success": int(sum(int(np.sum(ev.success)) for ev in evs.values())),
        f"true_dynamics_{label}": ref_score,
    }
    for name, s in scores.items():
        row[f"eval_{label}_{name}"] = float(np.mean(s))
    if "plan" in evs:
        row[f"eval_{label}s"] = scores["plan"].tolist()
        row["eval_returns"] = np.asarray(evs["plan"].returns).tolist()
    return row


def _log_iteration(ctx: RunContext, task: Task, info) -> None:
    """The log line of one iteration: real steps, evaluation per set, model error, I2C,
    DAgger, times."""
    row, label = info.row, task.score[0]
    sets = ", ".join(
        f"{name} {row[f'eval_{label}_{name}']:.1f} ({row[f'eval_success_{name}']}/"
        f"{len(ev.returns)} up)"
        for name, ev in info.evaluations.items()
    )
    per_state = ""
    if f"eval_{label}s" in row:
        per_state = f"; per state {np.round(row[f'eval_{label}s'], 0).astype(int).tolist()}"
    dagger = ""
    if "dagger_model_return" in row:
        dagger = (
            f", DAgger kept round {row['dagger_best_round'] + 1} (in the model: return "
            f"{row['dagger_model_return']:.1f}, action RMSE {row['dagger_train_rmse']:.3f})"
        )
    times = " ".join(
        f"{k} {row[f'{k}_s']:.1f} s"
        + (f" ({n} compiled)" if (n := row.get(f"{k}_compiles")) else "")
        for k in ("fit", "plan", "distil", "act", "eval")
        if f"{k}_s" in row
    )
    n_plan = len(row["i2c_iterations"])
    if row.get("distil_error"):
        dagger += f"; DAgger failed, the previous policy acted ({row['distil_error']})"
    if "validated_since" in row and any(row["validated_since"]):
        kept = sum(1 for j in row["validated_since"] if j)
        dagger += f", {kept} of {len(row['validated_since'])} starts act with a validated plan"
    if "kept_previous" in row:
        dagger += (
            f", kept {row['kept_previous']} previous (model returns "
            f"{np.round(row['model_returns'], 0).tolist()})"
        )
    ctx.log(
        f"iteration {row['iteration']}: {row['env_steps']} real steps, eval {label} {sets}"
        f"{per_state}; model error on the new data "
        f"{np.round(row['model_rmse_new_data'], 4).tolist()}, I2C converged "
        f"{row['i2c_converged']}/{n_plan} (failed {row['i2c_failed']}){dagger}; {times}"
    )


def _learning_curve(history: list, task: Task):
    import matplotlib.pyplot as plt

    label = task.score[0]
    steps = [h["env_steps"] for h in history]
    sets = sorted({k[len(f"eval_{label}_") :] for h in history for k in h
                   if k.startswith(f"eval_{label}_")})  # fmt: skip
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for name in sets:
        values = [h.get(f"eval_{label}_{name}", np.nan) for h in history]
        ax.plot(steps, values, "o-", label=f"mean evaluation {label}, {name} starts")
        for h, v in zip(history, values, strict=True):
            n = len(h.get(f"eval_returns_{name}", []))
            ax.annotate(
                f"{h.get(f'eval_success_{name}', 0)}/{n}",
                (h["env_steps"], v),
                textcoords="offset points",
                xytext=(4, 6),
                fontsize=7,
            )
    reference = [h.get(f"true_dynamics_{label}") for h in history]
    if any(r is not None for r in reference):  # --reference false: none
        ax.plot(
            steps,
            [np.nan if r is None else r for r in reference],
            "k--",
            lw=0.8,
            label="I2C on the true dynamics (controllers' starts)",
        )
    ax.set(
        xlabel="real environment steps",
        ylabel=f"{label} per episode",
        yscale="log" if label == "cost" else "linear",
        title=f"{task.name} on {task.env_id} (labels: episodes swung up and held)",
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _final_figures(ctx: RunContext, task: Task, spec, state) -> None:
    """The learning curve (with any history) and, when this run fitted a model, the last
    acting policy's roll-outs in the env and in the model (the controllers from their
    starts; the policy from the env's starts)."""
    import jax
    import jax.numpy as jnp

    from jmbrl.loop import evaluate
    from jmbrl.loop.plots import plot_model_vs_env

    if state.history:
        ctx.save_figure(_learning_curve(list(state.history), task), "learning_curve.png")
    if state.model_params is None:
        return
    env, episode = task.env, int(task.env.horizon)
    catch = spec.balancer(state.model_params) if spec.catch_zone > 0 else None  # as it acted
    if spec.acting == "policy":
        from jmbrl.loop.policies import caught

        policy = caught(env, spec.distill.learner.policy(state.policy_params), catch)
        x0 = jnp.asarray(spec.eval_starts["env"])[:10]
    else:
        from jmbrl.loop.loop import deployed_policies

        # what the last evaluation ran: the kept pairs where --keep_validated holds one
        policy, x0 = deployed_policies(spec, state, catch), jnp.asarray(spec.plan_starts)
    in_env = evaluate(env, policy, x0, horizon=episode)

    def model_step(key, x, u, params=state.model_params):
        return spec.dynamics(params, x, u)

    in_model = evaluate(env, policy, x0, horizon=episode, step=model_step)
    ctx.save_figure(
        plot_model_vs_env(
            jax.tree.map(np.asarray, in_model.trajectory),
            jax.tree.map(np.asarray, in_env.trajectory),
            env,
        ),
        "model_vs_env.png",
    )


def _run_metrics(task: Task, history: list, solved_at, ref_score, spec) -> dict:
    """What :func:`run_loop` returns (``metrics.json``): the curve, solved, the history."""
    import jax.numpy as jnp

    label = task.score[0]
    metrics = {
        "acting": spec.acting,
        "env_steps": [h["env_steps"] for h in history],
        f"eval_{label}": [h[f"eval_{label}"] for h in history],
        "solved": solved_at is not None,
        "solved_at_env_steps": solved_at,
        # every iteration after the first solved one solved too (None: not solved)
        "stayed_solved": None
        if solved_at is None
        else all(h["solved"] for h in history if h["env_steps"] >= solved_at),
        f"true_dynamics_{label}": ref_score,
        "initial_states": np.asarray(jnp.asarray(task.x0)),
        "history": history,
    }
    if spec.eval_starts is not None:
        metrics["eval_starts"] = {k: np.asarray(v) for k, v in spec.eval_starts.items()}
    return metrics
