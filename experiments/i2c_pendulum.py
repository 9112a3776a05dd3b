"""``i2c-pendulum``: I2C on the thesis pendulum, true dynamics (thesis §5.1.5, Fig. 5.7-5.8).

Draws ``initial_states`` initial states from the thesis distribution, runs the whole batched
I2C optimisation as one compiled program, then rolls every closed-loop controller out in the
true environment. Writes

* ``i2c_metrics.png`` — posterior cost, policy cost and alpha per iteration, one line per
  initial state (thesis Fig. 5.8);
* ``i2c_rollouts.png`` — angle, velocity and action of all controllers in the environment
  (thesis Fig. 5.7), with the action bounds;
* ``controllers.npz`` — the closed-loop TVLGCs (``K``, ``k``, ``cov``, ``low``, ``high``), their
  initial states ``x0``, the state marginals ``state_mean``/``state_cov`` of the smoothed
  posteriors (for the mixture), ``env_cost`` and ``env_id``; ``evaluate --policy tvlgc|mixture
  PATH`` reads it;
* ``metrics.json`` — ``env_cost`` (closed-loop cumulative cost in the true environment, one per
  initial state), ``policy_cost``/``posterior_cost`` (final, per state), ``iterations``,
  ``converged``, ``upright``, ``max_abs_action``, ``compile_s``, ``run_s``,
  ``per_iteration_s`` and the per-iteration histories.

The default temperature is the constant ``alpha = 5``: with the thesis's Polyak rule and the
thesis threshold 1 the optimisation stops early (mean environment cost about 142 here, against
the original implementation's 138.5), while ``alpha = 5`` reaches about 132 in 9-14 iterations.
``--temperature polyak --threshold 0.1`` reproduces the thesis's strategy to about 137.
"""

from __future__ import annotations

import dataclasses
import io
import time
from typing import Literal

import numpy as np

from experiments.core import RunContext, check_finite, option, register

__all__ = ["I2CPendulumConfig", "run"]

ORIGINAL_MEAN_ENV_COST = 138.52  # original-implementation.md §6, same 10-state protocol


@dataclasses.dataclass(frozen=True)
class I2CPendulumConfig:
    """Settings of ``i2c-pendulum``."""

    seed: int = option(0, "PRNG seed of the initial states")
    initial_states: int = option(10, "number of initial states N (thesis: 10)")
    horizon: int = option(200, "horizon T")
    max_iterations: int = option(100, "iteration limit")
    threshold: float = option(1.0, "stop a state when its costs changed less (0: never stop)")
    temperature: Literal["constant", "polyak", "ml", "kl", "quadratic", "annealing"] = option(
        "constant", "temperature strategy"
    )
    alpha: float = option(5.0, "alpha of the constant strategy")
    kl_epsilon: float = option(0.1, "KL bound of the kl strategy")
    dynamics_rule: Literal["cubature", "unscented", "gauss-hermite", "linearization"] = option(
        "cubature", "rule for the dynamics propagation"
    )
    cost_rule: Literal["gauss-hermite", "cubature", "monte-carlo"] = option(
        "gauss-hermite", "rule for the cost nudge's importance weights"
    )
    cost_order: int = option(3, "Gauss-Hermite order (or Monte Carlo samples / 100)")
    loop: Literal["open", "closed"] = option(
        "open", "optimise with the open-loop (thesis) or the closed-loop controller"
    )
    action_cov: Literal["marginal", "conditional"] = option(
        "marginal", "controller covariance: posterior marginal (thesis) or conditional"
    )
    action_penalty: float = option(10.0, "weight of the action-bound penalty in the nudge")

    def validate(self) -> None:
        for key in ("initial_states", "horizon", "max_iterations", "cost_order"):
            if getattr(self, key) < 1:
                raise ValueError(f"--{key} must be >= 1, got {getattr(self, key)}")
        if self.threshold < 0:
            raise ValueError(f"--threshold must be >= 0, got {self.threshold}")


def _rule(name: str, order: int):
    from jmbrl.inference import GaussHermite, Linearization, MonteCarlo, Unscented, cubature

    return {
        "cubature": cubature,
        "unscented": lambda: Unscented(alpha=1.0, beta=2.0, kappa=0.0),
        "gauss-hermite": lambda: GaussHermite(order),
        "linearization": Linearization,
        "monte-carlo": lambda: MonteCarlo(100 * order, moment_matching=True),
    }[name]()


def _strategy(config: I2CPendulumConfig):
    from jmbrl.control import temperature

    if config.temperature == "constant":
        return temperature.Constant(value=config.alpha)
    if config.temperature == "kl":
        return temperature.KLConstrained(epsilon=config.kl_epsilon)
    return temperature.temperature_from_name(config.temperature)


def _plot_metrics(metrics: dict, iterations: np.ndarray):
    import matplotlib.pyplot as plt

    names = [
        ("posterior_cost", "posterior cost"),
        ("policy_cost", "policy cost"),
        ("alpha", "alpha"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    for ax, (key, label) in zip(axes, names, strict=True):
        hist = metrics[key]
        for i in range(hist.shape[1]):
            ax.plot(np.arange(iterations[i]), hist[: iterations[i], i], lw=1)
        ax.set_xlabel("iteration")
        ax.set_title(label)
        if key != "alpha":
            ax.set_yscale("symlog")
        ax.grid(alpha=0.3)
    fig.suptitle(f"I2C metrics, {hist.shape[1]} initial states")
    fig.tight_layout()
    return fig


def _plot_rollouts(states: np.ndarray, actions: np.ndarray, dt: float, bound: float):
    import matplotlib.pyplot as plt

    t = np.arange(states.shape[1]) * dt
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    theta = np.angle(np.exp(1j * states[..., 0]))
    for i in range(states.shape[0]):
        axes[0].plot(t, theta[i], lw=1)
        axes[1].plot(t, states[i, :, 1], lw=1)
        axes[2].plot(t[:-1], actions[i, :, 0], lw=1)
    for ax, label in zip(axes, ["theta (rad, 0 = upright)", "theta_dot (rad/s)", "u"], strict=True):
        ax.set_xlabel("t (s)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    for b in (-bound, bound):
        axes[2].axhline(b, color="k", ls="--", lw=0.8)
    fig.suptitle("closed-loop I2C controllers in the true environment")
    fig.tight_layout()
    return fig


@register(
    "i2c-pendulum",
    I2CPendulumConfig,
    "I2C swing-up of the thesis pendulum from N initial states (true dynamics), plotted",
)
def run(config: I2CPendulumConfig, ctx: RunContext) -> dict:
    import jax

    from experiments.pendulum_common import closed_loop, initial_states, pendulum_problem
    from jmbrl.control import I2CConfig, make_i2c
    from jmbrl.utils.io import atomic_write_bytes

    p, problem = pendulum_problem()
    bound = float(p.max_torque)
    i2c_config = I2CConfig(
        horizon=config.horizon,
        dynamics_rule=_rule(config.dynamics_rule, config.cost_order),
        cost_rule=_rule(config.cost_rule, config.cost_order),
        temperature=_strategy(config),
        closed_loop=config.loop == "closed",
        action_cov=config.action_cov,
        action_penalty=config.action_penalty,
        max_iterations=config.max_iterations,
        threshold=config.threshold,
    )
    x0 = initial_states(p, jax.random.key(config.seed), config.initial_states)
    ctx.log(
        f"i2c-pendulum: {config.initial_states} initial states, T = {config.horizon}, "
        f"temperature {config.temperature}, up to {config.max_iterations} iterations"
    )

    solve = jax.jit(make_i2c(problem, i2c_config))
    t0 = time.perf_counter()
    compiled = solve.lower(x0).compile() if not jax.config.jax_disable_jit else solve
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = jax.block_until_ready(compiled(x0))
    run_s = time.perf_counter() - t0
    iterations = np.asarray(result.iterations)
    if not bool(np.all(np.asarray(result.ok))):
        bad = np.flatnonzero(~np.asarray(result.ok)).tolist()
        raise FloatingPointError(
            f"I2C: a covariance was not positive definite for initial states {bad}"
        )
    ctx.log(
        f"  compile {compile_s:.2f} s, run {run_s:.3f} s, iterations {iterations.min()}-"
        f"{iterations.max()} ({run_s / max(iterations.max(), 1) * 1e3:.1f} ms per iteration)"
    )

    def env_rollout(ctrl, x):
        return closed_loop(p, problem, ctrl.as_policy(), x, config.horizon)

    env_cost, states, actions = jax.jit(jax.vmap(env_rollout))(result.controller, x0)
    env_cost, states, actions = (np.asarray(a) for a in (env_cost, states, actions))
    check_finite("environment roll-outs", states)
    theta_tail = np.abs(np.angle(np.exp(1j * states[:, -20:, 0])))
    upright = theta_tail.max(axis=1) < 0.25

    hist = {k: np.asarray(v) for k, v in result.metrics._asdict().items()}
    last = np.maximum(iterations - 1, 0)
    cols = np.arange(config.initial_states)
    metrics = {
        "env_cost": env_cost,
        "mean_env_cost": float(env_cost.mean()),
        "original_mean_env_cost": ORIGINAL_MEAN_ENV_COST,
        "policy_cost": hist["policy_cost"][last, cols],
        "posterior_cost": hist["posterior_cost"][last, cols],
        "iterations": iterations,
        "converged": np.asarray(result.converged),
        "upright": upright,
        "max_abs_action": float(np.abs(actions).max()),
        "final_alpha": np.asarray(result.alpha),
        "compile_s": compile_s,
        "run_s": run_s,
        "per_iteration_s": run_s / max(int(iterations.max()), 1),
        "initial_states": np.asarray(x0),
        "history": {k: v[: int(iterations.max())] for k, v in hist.items()},
    }
    ctx.log(
        f"  environment cost: mean {env_cost.mean():.2f} (original {ORIGINAL_MEAN_ENV_COST}), "
        f"min {env_cost.min():.2f}, max {env_cost.max():.2f}; upright {int(upright.sum())}/"
        f"{upright.size}; max |u| {np.abs(actions).max():.3f} (bound {bound})"
    )
    ctx.save_figure(_plot_metrics(hist, iterations), "i2c_metrics.png")
    ctx.save_figure(_plot_rollouts(states, actions, float(p.dt), bound), "i2c_rollouts.png")
    buf = io.BytesIO()
    ctrl = jax.tree.map(np.asarray, result.controller)
    n = ctrl.K.shape[-1]
    bounds = {k: v for k, v in (("low", ctrl.low), ("high", ctrl.high)) if v is not None}
    np.savez(
        buf,
        K=ctrl.K,
        k=ctrl.k,
        cov=ctrl.cov,
        **bounds,
        x0=np.asarray(x0),
        state_mean=np.asarray(result.posterior.mean[..., :n]),
        state_cov=np.asarray(result.posterior.cov[..., :n, :n]),
        env_cost=env_cost,
        env_id=np.asarray("Pendulum-v0"),
    )
    atomic_write_bytes(ctx.out_dir / "controllers.npz", buf.getvalue())
    return metrics
