"""``mbrl-pendulum``: the closed model-based loop of thesis Fig. 5.1 on the thesis pendulum.

Iteration 0 explores: 5 episodes of 100 steps of smooth random actions (no planner, no
hand-written controller) from the env's own reset, the pendulum hanging. Then each iteration

1. fits the SNGP dynamics on all data so far (afresh, with the iteration's key);
2. runs I2C on the model's mean from the ``N`` evaluation initial states, planning
   ``plan_margin`` steps past the episode, warm-started from the previous iteration's plan;
3. acts with the I2C controllers themselves (each from its own initial state): they are the
   planner's output, and distilling them into one policy (DAgger, ``dagger-pendulum``) would
   add its own error before the loop has shown it works;
4. runs them (optionally dithered) in the true environment for ``episodes`` episodes (one by
   default, cycling through the initial states over the iterations) — the only real
   interaction: every step is counted and added to the data;
5. evaluates them (deterministic) from the ``N`` initial states; these episodes are counted
   apart and never enter the data.

It stops when solved (every evaluation episode swings up and stays up, the env's
``success``, with a mean cost of at most ``solved_cost``) or when the next iteration would
pass the step budget. Per iteration it logs and records the real env steps so far, the
evaluation cost (mean and per state), the model's one-step error on the new data *before*
it is trained on, I2C's convergence and the wall time of each stage.

Writes ``metrics.json`` (``env_steps`` and ``eval_cost`` lists, one entry per iteration,
``solved``, ``solved_at_env_steps``, ``history``), ``learning_curve.png``,
``model_vs_env.png`` (the last iteration's controllers in the model and in the env),
``iter_<k>/controllers.npz`` (the acting policy of every iteration; ``evaluate --policy
tvlgc`` loads it) and ``state.npz`` (the data and plan after the last finished iteration).
``--resume DIR`` continues the run in ``DIR`` from its ``state.npz``: every key is derived
from the seed and the iteration, so the result equals an uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path
from typing import Literal

import numpy as np

from experiments.core import ConfigError, RunContext, check_finite, option, register

__all__ = ["MBRLPendulumConfig", "run"]


@dataclasses.dataclass(frozen=True)
class MBRLPendulumConfig:
    """Settings of ``mbrl-pendulum``."""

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
    warm_start: bool = option(False, "start each iteration's I2C from the previous plan")
    plan_margin: int = option(40, "steps I2C plans past the 200-step episode")
    solved_cost: float = option(150.0, "solved: all N successful and mean cost at most this")
    resume: str = option("", "continue the killed run in this directory")

    def validate(self) -> None:
        for key in (
            "explore_episodes",
            "explore_horizon",
            "episodes",
            "iterations",
            "budget",
            "initial_states",
            "layers",
            "hidden",
            "num_features",
            "epochs",
            "batch_size",
        ):
            if getattr(self, key) < 1:
                raise ValueError(f"--{key} must be >= 1, got {getattr(self, key)}")
        for key in ("noise_std", "learning_rate", "alpha", "solved_cost"):
            if not getattr(self, key) > 0:
                raise ValueError(f"--{key} must be > 0, got {getattr(self, key)}")
        if not self.dither_std >= 0 or self.plan_margin < 0:
            raise ValueError("--dither_std and --plan_margin must be >= 0")
        if not 0 <= self.noise_correlation < 1:
            raise ValueError(f"--noise_correlation must be in [0, 1), got {self.noise_correlation}")
        if self.explore_episodes * self.explore_horizon > self.budget:
            raise ValueError(
                "the exploration alone (--explore_episodes x --explore_horizon) exceeds --budget"
            )
        if self.resume and not (Path(self.resume) / "state.npz").is_file():
            raise ValueError(
                f"--resume {self.resume}: no state.npz there (not an mbrl-pendulum "
                "run, or killed before its first iteration finished)"
            )


def _save_state(path: Path, iteration: int, data, controller, history: list) -> None:
    import jax

    from jmbrl.utils.io import atomic_write_bytes

    buf = io.BytesIO()
    ctrl = jax.tree.map(np.asarray, controller)
    np.savez(
        buf,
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


def _load_state(path: Path):
    import jax.numpy as jnp

    from jmbrl.control import TVLGC

    try:
        z = dict(np.load(path, allow_pickle=False))
        ctrl = TVLGC(*(jnp.asarray(z[k]) for k in ("K", "k", "cov", "low", "high")))
        data = (z["states"], z["actions"], z["next_states"])
        return int(z["iteration"]), data, ctrl, json.loads(str(z["history"]))
    except (OSError, KeyError, ValueError) as err:
        raise ConfigError(f"{path} is not a readable mbrl-pendulum state: {err}") from None


def _check_resume_config(run_dir: Path, config: MBRLPendulumConfig) -> None:
    """The resumed run must have the same settings (``iterations`` and ``budget`` may grow)."""
    try:
        saved = json.loads((run_dir / "config.json").read_text())["config"]
    except (OSError, KeyError, ValueError) as err:
        raise ConfigError(f"--resume {run_dir}: cannot read its config.json: {err}") from None
    now = dataclasses.asdict(config)
    free = {"resume", "iterations", "budget"}
    differ = sorted(k for k in now if k not in free and saved.get(k) != now[k])
    if differ:
        raise ConfigError(
            f"--resume {run_dir} ran with other settings: "
            + ", ".join(f"--{k} {saved.get(k)} (now {now[k]})" for k in differ)
        )


def _learning_curve(history: list):
    import matplotlib.pyplot as plt

    steps = [h["env_steps"] for h in history]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    ax.plot(steps, [h["eval_cost"] for h in history], "o-", label="mean evaluation cost")
    ax.plot(
        steps,
        [h["true_dynamics_reference"] for h in history],
        "k--",
        lw=0.8,
        label="I2C on the true dynamics",
    )
    for h in history:
        ax.annotate(
            f"{h['n_success']}/{len(h['eval_costs'])}",
            (h["env_steps"], h["eval_cost"]),
            textcoords="offset points",
            xytext=(4, 6),
            fontsize=8,
        )
    ax.set(
        xlabel="real environment steps",
        ylabel="cost over 200 steps",
        yscale="log",
        title="MBRL on the pendulum (labels: episodes swung up and held)",
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


@register(
    "mbrl-pendulum",
    MBRLPendulumConfig,
    "the closed MBRL loop on the pendulum: data -> SNGP -> I2C on the model -> act -> data",
)
def run(config: MBRLPendulumConfig, ctx: RunContext) -> dict:
    import jax
    import jax.numpy as jnp

    from experiments.i2c_pendulum import plot_model_vs_env, save_controllers
    from experiments.pendulum_common import initial_states, pendulum_problem
    from experiments.sngp_demo import _spread_states, _state_error
    from jmbrl.control import I2CConfig, make_i2c, temperature
    from jmbrl.envs import make, zero_policy
    from jmbrl.loop import (
        PerState,
        TransitionBuffer,
        Transitions,
        collect,
        evaluate,
        mean_dynamics,
        model_step,
    )
    from jmbrl.models import SNGP
    from jmbrl.models.dynamics import DynamicsSpec, fit_dynamics, predict
    from jmbrl.models.train import TrainConfig

    p, true_problem = pendulum_problem()
    env = make("Pendulum-v0")
    episode = int(env.horizon)
    root = jax.random.key(config.seed)
    x0 = initial_states(p, root, config.initial_states)
    i2c_config = I2CConfig(
        horizon=episode + config.plan_margin,
        temperature=temperature.Constant(value=config.alpha),
        max_iterations=100,
        threshold=1.0,
    )
    spec = DynamicsSpec(env.angle_dims, env.action_bound)
    train = TrainConfig(
        learning_rate=config.learning_rate,
        batch_size=config.batch_size,
        max_epochs=config.epochs,
        log_every=0,
    )
    model = SNGP(
        out_dim=2, hidden=(config.hidden,) * config.layers, num_features=config.num_features
    )
    capacity = config.budget
    buffer = TransitionBuffer.create(capacity, env.state_size, env.action_size)
    add = jax.jit(TransitionBuffer.add)

    # the reference: the same I2C on the true dynamics from the same states (not data)
    reference = jax.jit(make_i2c(true_problem, i2c_config))(x0)
    ref_eval = evaluate(env, PerState.controllers(reference.controller), x0, horizon=episode)
    ref_cost = float(jnp.mean(ref_eval.costs))
    ctx.log(f"mbrl-pendulum: reference (I2C on the true dynamics) cost {ref_cost:.2f}")

    if config.resume:
        _check_resume_config(Path(config.resume), config)
        start, data, controller, history = _load_state(Path(config.resume) / "state.npz")
        buffer = add(buffer, Transitions(*(jnp.asarray(a) for a in data), None, None))
        ctx.log(f"resumed {config.resume} after iteration {start} ({len(data[0])} transitions)")
    else:
        t0 = time.perf_counter()
        k_x0, k_roll = jax.random.split(jax.random.fold_in(root, 0))
        spread = config.explore_starts == "spread"
        explore, _ = collect(
            env,
            zero_policy(env.action_size),
            k_roll,
            config.explore_episodes,
            config.explore_horizon,
            x0=_spread_states(k_x0, config.explore_episodes) if spread else None,
            dither_std=config.noise_std,
            dither_correlation=config.noise_correlation,
        )
        buffer = add(buffer, explore)
        start, controller, history = 0, None, []
        ctx.log(
            f"iteration 0: {int(buffer.size)} exploration steps (smooth random actions) in "
            f"{time.perf_counter() - t0:.1f} s"
        )
    solved_at = next((h["env_steps"] for h in history if h["solved"]), None)
    dm = None
    k = start
    while k < config.iterations and solved_at is None:
        steps_so_far = int(buffer.size)
        if steps_so_far + config.episodes * episode > config.budget:
            ctx.log(f"stop: another iteration would pass the budget of {config.budget} steps")
            break
        k += 1
        key = jax.random.fold_in(root, k)
        k_fit, k_act = jax.random.split(key)
        times = {}
        t0 = time.perf_counter()
        xs, us, xn = buffer.ordered()
        dm, fit_result = fit_dynamics(model, spec, xs, us, xn, train, k_fit, log=None)
        times["fit_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        problem = dataclasses.replace(true_problem, dynamics=mean_dynamics(dm))
        start_ctrl = controller if config.warm_start else None
        result = jax.jit(make_i2c(problem, i2c_config))(x0, None, start_ctrl)
        jax.block_until_ready(result)
        if not bool(np.all(np.asarray(result.ok))):
            raise FloatingPointError(f"I2C on the model failed (iteration {k}): not PD")
        controller = result.controller
        times["i2c_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        # the episodes cycle through the N initial states over the iterations
        rows = (np.arange(config.episodes) + (k - 1) * config.episodes) % config.initial_states
        acting = PerState.controllers(controller).take(rows)
        new, _ = collect(
            env, acting, k_act, config.episodes, episode, x0=x0[rows], dither_std=config.dither_std
        )
        check_finite("collected transitions", new.states)
        pred = jax.vmap(lambda x, u, d=dm: predict(d, x, u)[0])(new.states, new.actions)
        err = _state_error(np.array(pred), np.asarray(new.next_states), env.angle_dims)
        model_rmse = np.sqrt(np.mean(err**2, axis=0))
        buffer = add(buffer, new)
        times["act_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = jax.tree.map(
            np.asarray,
            evaluate(env, PerState.controllers(controller), x0, horizon=episode),
        )
        times["eval_s"] = time.perf_counter() - t0
        cost = float(ev.costs.mean())
        solved = bool(ev.success.all()) and cost <= config.solved_cost
        row = {
            "iteration": k,
            "env_steps": int(buffer.size),
            "eval_cost": cost,
            "eval_costs": ev.costs.tolist(),
            "n_success": int(ev.success.sum()),
            "solved": solved,
            "model_rmse_new_data": model_rmse.tolist(),
            "i2c_converged": int(np.asarray(result.converged).sum()),
            "i2c_iterations": np.asarray(result.iterations).tolist(),
            "final_train_loss": float(fit_result.train_loss[-1]),
            "true_dynamics_reference": ref_cost,
            **times,
        }
        history.append(row)
        it_dir = ctx.out_dir / f"iter_{k}"
        it_dir.mkdir(exist_ok=True)
        save_controllers(it_dir / "controllers.npz", result, x0, ev.costs)
        _save_state(ctx.out_dir / "state.npz", k, buffer.ordered(), controller, history)
        ctx.log(
            f"iteration {k}: {row['env_steps']} real steps, eval cost {cost:.1f} "
            f"({row['n_success']}/{config.initial_states} up; per state "
            f"{np.round(ev.costs, 0).astype(int).tolist()}), model error on the new data "
            f"{np.round(model_rmse, 4).tolist()}, I2C converged {row['i2c_converged']}/"
            f"{config.initial_states}; fit {times['fit_s']:.1f} s, I2C {times['i2c_s']:.1f} s, "
            f"act {times['act_s']:.1f} s, eval {times['eval_s']:.1f} s"
        )
        if solved:
            solved_at = row["env_steps"]
    if history:
        ctx.save_figure(_learning_curve(history), "learning_curve.png")
    if dm is not None:
        policy = PerState.controllers(controller)
        in_env = evaluate(env, policy, x0, horizon=episode)
        in_model = evaluate(env, policy, x0, horizon=episode, step=model_step(dm))
        ctx.save_figure(
            plot_model_vs_env(
                jax.tree.map(np.asarray, in_model.trajectory),
                jax.tree.map(np.asarray, in_env.trajectory),
                float(p.dt),
            ),
            "model_vs_env.png",
        )
    ctx.log(
        f"solved: {solved_at is not None}" + (f" at {solved_at} real steps" if solved_at else "")
    )
    return {
        "env_steps": [h["env_steps"] for h in history],
        "eval_cost": [h["eval_cost"] for h in history],
        "solved": solved_at is not None,
        "solved_at_env_steps": solved_at,
        "true_dynamics_reference": ref_cost,
        "initial_states": np.asarray(x0),
        "history": history,
    }
