"""The driver both closed-loop experiments share (``mbrl-pendulum``, ``mbrl-qube``).

The loop itself is :mod:`jmbrl.loop.mbrl` (fit, plan, act, evaluate: one pure iteration at a
time); this module adds what a run needs around it: iteration 0's exploration, the SNGP model
as the loop's ``fit``/``dynamics`` pair, the step budget and the stopping rule, per-iteration
logs, ``state.npz`` after every finished iteration (``--resume``), the acting policy of every
iteration, the learning curve and the last iteration's roll-outs in the env and the model.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from experiments.core import ConfigError, RunContext, check_resume, option

__all__ = ["MBRLConfig", "Task", "run_loop", "sngp_model"]


@dataclasses.dataclass(frozen=True)
class MBRLConfig:
    """Settings both closed loops share (each experiment sets its own defaults)."""

    seed: int = option(0, "PRNG seed of the whole loop")
    explore_episodes: int = option(5, "iteration 0: exploration episodes")
    explore_horizon: int = option(100, "iteration 0: steps per exploration episode")
    explore_starts: Literal["spread", "env"] = option(
        "env", "iteration 0: the env's reset (hanging), or starts spread over the state space"
    )
    noise_std: float = option(2.0, "iteration 0: std of the smooth random actions (clipped)")
    noise_correlation: float = option(0.9, "iteration 0: AR(1) correlation of the actions")
    episodes: int = option(1, "real episodes of the acting policy per iteration")
    dither_std: float = option(0.0, "white dither on the acting policy's actions")
    iterations: int = option(20, "iteration limit")
    budget: int = option(4_000, "real env steps, exploration included")
    initial_states: int = option(10, "evaluation initial states N (the thesis's 10)")
    layers: int = option(2, "SNGP hidden layers")
    hidden: int = option(64, "SNGP width")
    num_features: int = option(128, "random Fourier features")
    epochs: int = option(100, "training epochs per iteration")
    batch_size: int = option(256, "minibatch size")
    learning_rate: float = option(1e-3, "Adam step size")
    alpha: float = option(5.0, "I2C's constant temperature")
    max_iterations: int = option(100, "I2C iteration limit per plan")
    dynamics_jitter: float = option(1e-7, "I2C: variance added to each predicted state covariance")
    warm_start: bool = option(False, "start each iteration's I2C from the previous plan")
    plan_margin: int = option(40, "steps I2C plans past the episode")
    reference: bool = option(
        True,
        "also plan on the true dynamics from the same states, for comparison (a real "
        "system has none: false)",
    )
    resume: str = option("", "continue the killed run in this directory")

    #: options a resumed run may change (the others must match the killed run's)
    RESUME_FREE = ("resume", "iterations", "budget", "reference")
    #: keys that must be > 0 beyond the shared value table of experiments/core.py (which
    #: already checks sizes, rates, alpha, dither_std, plan_margin and noise_correlation)
    POSITIVE_FLOATS = ("noise_std", "dynamics_jitter")

    def validate(self) -> None:
        for key in self.POSITIVE_FLOATS:
            if not getattr(self, key) > 0:  # also NaN
                raise ValueError(f"--{key} must be > 0, got {getattr(self, key)}")
        if self.explore_episodes * self.explore_horizon > self.budget:
            raise ValueError(
                "the exploration alone (--explore_episodes x --explore_horizon = "
                f"{self.explore_episodes * self.explore_horizon}) exceeds --budget {self.budget}"
            )
        if self.resume and not (Path(self.resume) / "state.npz").is_file():
            raise ValueError(
                f"--resume {self.resume}: no state.npz there (not an mbrl run, or killed "
                "before its first iteration finished)"
            )


@dataclasses.dataclass(frozen=True)
class Task:
    """What differs between the systems.

    Attributes:
        name: the experiment's name (recorded in ``state.npz``; a resume must match it).
        env_id, reward: the env (``reward``: the Qube's reward kind, or ``None``).
        env: the jmbrl env.
        problem: the I2C :class:`jmbrl.control.Problem` on the true dynamics (its cost and
            bounds are what the loop plans with; its dynamics gives the reference only).
        x0: ``[N, n]`` the planning and evaluation initial states.
        spread_states: ``spread_states(key, num) -> [num, n]`` exploration starts spread over
            the state space (``--explore_starts spread``).
        solved: ``solved(returns [N], success [N]) -> bool``.
        score: ``(label, fn)``: what the log and the learning curve show, ``fn(returns) ->``
            a number per episode (the pendulum: its cost; the Qube: its return).
        command: optional ``command(x [n], u [m]) -> u_applied [m]``, a *known* map from the
            action to what reaches the system (the Qube's safety limiter, our own software):
            the model learns ``(x, command(x, u)) -> x'`` instead of the discontinuous
            ``(x, u) -> x'``.
    """

    name: str
    env_id: str
    reward: str | None
    env: Any
    problem: Any
    x0: Any
    spread_states: Callable | None
    solved: Callable[[np.ndarray, np.ndarray], bool]
    score: tuple[str, Callable[[np.ndarray], np.ndarray]]
    command: Callable | None = None


def sngp_model(config: MBRLConfig, env, command=None):
    """The SNGP dynamics as the loop's ``(fit, dynamics)`` pair (fit afresh from the
    iteration's key on all data; ``params = (variables, input, target whitening)``), the
    actions mapped through the known ``command(x, u)`` first when one is given."""
    import jax
    import jax.numpy as jnp

    from jmbrl.models import SNGP
    from jmbrl.models.dynamics import DynamicsModel, DynamicsSpec, fit_dynamics, predict
    from jmbrl.models.train import TrainConfig

    spec = DynamicsSpec(env.angle_dims, env.action_bound)
    train = TrainConfig(
        learning_rate=config.learning_rate,
        batch_size=config.batch_size,
        max_epochs=config.epochs,
        log_every=0,
    )
    model = SNGP(
        out_dim=env.state_size,
        hidden=(config.hidden,) * config.layers,
        num_features=config.num_features,
    )

    def as_model(params) -> DynamicsModel:
        return DynamicsModel(model, params[0], spec, params[1], params[2])

    def applied(x, u):
        return u if command is None else command(x, u)

    def fit(key, states, actions, next_states):
        actions = jax.vmap(applied)(jnp.asarray(states), jnp.asarray(actions))
        dm, result = fit_dynamics(model, spec, states, actions, next_states, train, key, log=None)
        return (dm.variables, dm.input_whitening, dm.target_whitening), result

    def dynamics(params, x, u):
        return predict(as_model(params), x, applied(x, u))[0]

    return fit, dynamics


def _save_state(path: Path, task: str, iteration: int, data, controller, history) -> None:
    import jax

    from jmbrl.utils.io import atomic_write_bytes

    buf = io.BytesIO()
    ctrl = jax.tree.map(np.asarray, controller)
    np.savez(
        buf,
        task=np.asarray(task),
        iteration=np.asarray(iteration),
        states=data[0],
        actions=data[1],
        next_states=data[2],
        K=ctrl.K,
        k=ctrl.k,
        cov=ctrl.cov,
        low=ctrl.low,
        high=ctrl.high,
        history=np.asarray(json.dumps(history)),
    )
    atomic_write_bytes(path, buf.getvalue())


def _load_state(path: Path, task: str):
    import jax.numpy as jnp

    from jmbrl.control import TVLGC

    try:
        with np.load(path, allow_pickle=False) as npz:
            z = dict(npz)
        ctrl = TVLGC(*(jnp.asarray(z[k]) for k in ("K", "k", "cov", "low", "high")))
        data = (z["states"], z["actions"], z["next_states"])
        saved_task = str(z["task"]) if "task" in z else "mbrl-pendulum"
        out = int(z["iteration"]), data, ctrl, json.loads(str(z["history"]))
    except (OSError, KeyError, ValueError) as err:
        raise ConfigError(f"{path} is not a readable mbrl state: {err}") from None
    if saved_task != task:
        raise ConfigError(f"--resume: {path} is the state of an {saved_task} run, not {task}")
    return out


def _learning_curve(history: list, task: Task):
    import matplotlib.pyplot as plt

    label = task.score[0]
    steps = [h["env_steps"] for h in history]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    ax.plot(steps, [h[f"eval_{label}"] for h in history], "o-", label=f"mean evaluation {label}")
    reference = [h.get(f"true_dynamics_{label}") for h in history]
    if any(r is not None for r in reference):  # --reference false: none
        ax.plot(
            steps,
            [np.nan if r is None else r for r in reference],
            "k--",
            lw=0.8,
            label="I2C on the true dynamics",
        )
    for h in history:
        ax.annotate(
            f"{h['n_success']}/{len(h['eval_returns'])}",
            (h["env_steps"], h[f"eval_{label}"]),
            textcoords="offset points",
            xytext=(4, 6),
            fontsize=8,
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


def _explore(config: MBRLConfig, task: Task, key):
    import jax

    from jmbrl.envs import zero_policy
    from jmbrl.loop import collect
    from jmbrl.loop.mbrl import real_transitions

    k_x0, k_roll = jax.random.split(key)
    if config.explore_starts == "spread":
        if task.spread_states is None:
            raise ConfigError(f"--explore_starts spread is not defined for {task.env_id}")
        starts = task.spread_states(k_x0, config.explore_episodes)
    else:
        starts = None
    _, traj = collect(
        task.env,
        zero_policy(task.env.action_size),
        k_roll,
        config.explore_episodes,
        config.explore_horizon,
        x0=starts,
        dither_std=config.noise_std,
        dither_correlation=config.noise_correlation,
    )
    return real_transitions(traj)


class _LoopState(NamedTuple):
    """What one iteration hands the next (and ``state.npz`` restores on a resume).

    Attributes:
        iteration: the last finished iteration (0: the exploration only).
        buffer: the :class:`jmbrl.loop.TransitionBuffer` of every real transition so far.
        controller: the last iteration's acting controllers (``None`` after iteration 0).
        history: the metrics rows of the finished iterations (appended to in place).
    """

    iteration: int
    buffer: Any
    controller: Any
    history: list


def run_loop(config: MBRLConfig, ctx: RunContext, task: Task) -> dict:
    """Run (or resume) the closed loop of ``task``; returns the metrics."""
    import jax

    spec = _loop_spec(config, task)
    root = jax.random.key(config.seed)
    resumed = _resumed_state(config, task)  # checked before any work
    ref_score = _reference_score(config, ctx, task, spec.i2c)
    state = _resume_or_explore(config, ctx, task, root, resumed)
    state, params, solved_at = _iterate_until_done(config, ctx, task, spec, root, state, ref_score)
    _final_figures(ctx, task, spec.dynamics, state, params)
    ctx.log(
        f"solved: {solved_at is not None}" + (f" at {solved_at} real steps" if solved_at else "")
    )
    return _run_metrics(task, state.history, solved_at, ref_score)


def _loop_spec(config: MBRLConfig, task: Task):
    """The :class:`jmbrl.loop.mbrl.LoopSpec` of ``task``: I2C planning one episode plus
    ``--plan_margin`` steps on the SNGP model."""
    from jmbrl.control import I2CConfig, temperature
    from jmbrl.loop.mbrl import LoopSpec

    env = task.env
    i2c = I2CConfig(
        horizon=int(env.horizon) + config.plan_margin,
        temperature=temperature.Constant(value=config.alpha),
        max_iterations=config.max_iterations,
        threshold=1.0,
        dynamics_jitter=config.dynamics_jitter,
    )
    fit, dynamics = sngp_model(config, env, task.command)
    return LoopSpec(
        env,
        task.problem,
        i2c,
        fit,
        dynamics,
        episodes=config.episodes,
        dither_std=config.dither_std,
        warm_start=config.warm_start,
    )


def _empty_buffer(config: MBRLConfig, env):
    """A transition buffer of ``--budget`` real steps."""
    from jmbrl.loop import TransitionBuffer

    return TransitionBuffer.create(config.budget, env.state_size, env.action_size)


def _resumed_state(config: MBRLConfig, task: Task) -> tuple[_LoopState, int] | None:
    """With ``--resume``: the killed run's settings checked and its state restored, with the
    number of transitions read; ``None`` without."""
    import jax
    import jax.numpy as jnp

    if not config.resume:
        return None
    check_resume(Path(config.resume), config, task.name, config.RESUME_FREE)
    start, data, controller, history = _load_state(Path(config.resume) / "state.npz", task.name)
    buffer = _empty_buffer(config, task.env).add(jax.tree.map(jnp.asarray, _as_transitions(data)))
    return _LoopState(start, buffer, controller, history), len(data[0])


def _reference_score(config: MBRLConfig, ctx: RunContext, task: Task, i2c) -> float | None:
    """The reference: the same I2C on the true dynamics from the same states (not data),
    its mean score logged; ``None`` with ``--reference false``."""
    import jax
    import jax.numpy as jnp

    from jmbrl.control import make_i2c
    from jmbrl.loop import PerState, evaluate

    if not config.reference:
        return None
    label, score = task.score
    x0 = jnp.asarray(task.x0)
    reference = jax.jit(make_i2c(task.problem, i2c))(x0)
    ref_eval = evaluate(
        task.env, PerState.controllers(reference.controller), x0, horizon=int(task.env.horizon)
    )
    ref_score = float(np.mean(score(np.asarray(ref_eval.returns))))
    ctx.log(f"{task.name}: reference (I2C on the true dynamics) {label} {ref_score:.2f}")
    return ref_score


def _resume_or_explore(
    config: MBRLConfig, ctx: RunContext, task: Task, root, resumed
) -> _LoopState:
    """The state the iterations start from: the resumed one, or iteration 0's exploration
    (from ``fold_in(root, 0)``) in an empty buffer; either logged."""
    import time

    import jax

    if resumed is not None:
        state, transitions = resumed
        ctx.log(
            f"resumed {config.resume} after iteration {state.iteration} ({transitions} transitions)"
        )
        return state
    buffer = _empty_buffer(config, task.env)
    t0 = time.perf_counter()
    buffer = buffer.add(_explore(config, task, jax.random.fold_in(root, 0)))
    ctx.log(
        f"iteration 0: {int(buffer.size)} exploration steps (smooth random actions) in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return _LoopState(0, buffer, None, [])


def _iterate_until_done(config: MBRLConfig, ctx, task: Task, spec, root, state, ref_score):
    """Iterations after ``state.iteration`` until ``--iterations``, the budget or solved.

    Returns:
        ``(state, params, solved_at)``: the last state, the last iteration's model
        parameters (``None`` when none ran) and the real steps at which the loop was solved
        (``None``: not solved, counting the resumed history too).
    """
    episode = int(task.env.horizon)
    solved_at = next((h["env_steps"] for h in state.history if h["solved"]), None)
    params = None
    while state.iteration < config.iterations and solved_at is None:
        if int(state.buffer.size) + config.episodes * episode > config.budget:
            ctx.log(f"stop: another iteration would pass the budget of {config.budget} steps")
            break
        state, it, row = _one_iteration(ctx, task, spec, root, state, ref_score)
        params = it.params
        if row["solved"]:
            solved_at = row["env_steps"]
    return state, params, solved_at


def _one_iteration(ctx: RunContext, task: Task, spec, root, state: _LoopState, ref_score):
    """Iteration ``k = state.iteration + 1`` from ``fold_in(root, k)``: its metrics row
    appended to the history, its acting policy and the loop's state saved, its log line.

    Returns:
        ``(state, it, row)``: the new state, the :func:`jmbrl.loop.mbrl.iterate` result and
        the row.
    """
    import jax
    import jax.numpy as jnp

    from experiments.i2c_pendulum import save_controllers
    from jmbrl.loop.mbrl import iterate

    x0 = jnp.asarray(task.x0)
    k = state.iteration + 1
    before = int(state.buffer.size)
    buffer, it = iterate(spec, jax.random.fold_in(root, k), k, state.buffer, x0, state.controller)
    scores = task.score[1](it.evaluation.returns)
    row = _iteration_row(task, k, int(buffer.size) - before, buffer, it, scores, ref_score)
    state.history.append(row)
    state = _LoopState(k, buffer, it.controller, state.history)
    it_dir = ctx.out_dir / f"iter_{k}"
    it_dir.mkdir(exist_ok=True)
    save_controllers(
        it_dir / "controllers.npz",
        it.plan._replace(controller=it.controller),
        x0,
        scores,
        task.env_id,
        task.reward,
    )
    _save_state(
        ctx.out_dir / "state.npz", task.name, k, buffer.ordered(), state.controller, state.history
    )
    _log_iteration(ctx, task.score[0], row, it, scores, x0.shape[0])
    return state, it, row


def _iteration_row(task: Task, k: int, new_steps: int, buffer, it, scores, ref_score) -> dict:
    """Iteration ``k``'s metrics row (the history's and ``metrics.json``'s)."""
    label = task.score[0]
    ev = it.evaluation
    return {
        "iteration": k,
        "env_steps": int(buffer.size),
        "new_steps": new_steps,
        f"eval_{label}": float(np.mean(scores)),
        f"eval_{label}s": np.asarray(scores).tolist(),
        "eval_returns": ev.returns.tolist(),
        "n_success": int(ev.success.sum()),
        "solved": bool(task.solved(ev.returns, ev.success)),
        "acting_rows": it.rows.tolist(),
        "model_rmse_new_data": it.model_error.tolist(),
        "i2c_converged": int(np.asarray(it.plan.converged).sum()),
        "i2c_failed": int((~np.asarray(it.plan.ok)).sum()),
        "i2c_iterations": np.asarray(it.plan.iterations).tolist(),
        "final_train_loss": float(it.info.train_loss[-1]),
        f"true_dynamics_{label}": ref_score,
        **it.times,
    }


def _log_iteration(ctx: RunContext, label: str, row: dict, it, scores, num_states: int) -> None:
    """The log line of one iteration: real steps, evaluation, model error, I2C, times."""
    times = it.times
    ctx.log(
        f"iteration {row['iteration']}: {row['env_steps']} real steps, eval {label} "
        f"{row[f'eval_{label}']:.1f} ({row['n_success']}/{num_states} up; per state "
        f"{np.round(scores, 0).astype(int).tolist()}), model error on the new data "
        f"{np.round(it.model_error, 4).tolist()}, I2C converged {row['i2c_converged']}/"
        f"{num_states} (failed {row['i2c_failed']}); fit {times['fit_s']:.1f} s, "
        f"I2C {times['plan_s']:.1f} s, act {times['act_s']:.1f} s, eval {times['eval_s']:.1f} s"
    )


def _final_figures(ctx: RunContext, task: Task, dynamics, state: _LoopState, params) -> None:
    """The learning curve (with any history) and, when this run fitted a model (``params``),
    the last acting policy's roll-outs in the env and in the model."""
    import jax
    import jax.numpy as jnp

    from experiments.i2c_pendulum import plot_model_vs_env
    from jmbrl.loop import PerState, evaluate

    if state.history:
        ctx.save_figure(_learning_curve(state.history, task), "learning_curve.png")
    if params is None:
        return
    env, x0, episode = task.env, jnp.asarray(task.x0), int(task.env.horizon)
    policy = PerState.controllers(state.controller)
    in_env = evaluate(env, policy, x0, horizon=episode)

    def model_step(key, x, u, params=params):
        return dynamics(params, x, u)

    in_model = evaluate(env, policy, x0, horizon=episode, step=model_step)
    ctx.save_figure(
        plot_model_vs_env(
            jax.tree.map(np.asarray, in_model.trajectory),
            jax.tree.map(np.asarray, in_env.trajectory),
            env,
        ),
        "model_vs_env.png",
    )


def _run_metrics(task: Task, history: list, solved_at, ref_score) -> dict:
    """What :func:`run_loop` returns (``metrics.json``): the curve, solved, the history."""
    import jax.numpy as jnp

    label = task.score[0]
    return {
        "env_steps": [h["env_steps"] for h in history],
        f"eval_{label}": [h[f"eval_{label}"] for h in history],
        "solved": solved_at is not None,
        "solved_at_env_steps": solved_at,
        f"true_dynamics_{label}": ref_score,
        "initial_states": np.asarray(jnp.asarray(task.x0)),
        "history": history,
    }


def _as_transitions(data):
    from jmbrl.loop import Transitions

    return Transitions(*data, None, None)
