"""``envs-demo``: roll-outs of both environments, plotted.

* the thesis pendulum under the zero policy (it stays hanging: cost 4 per step, 800 in all);
* the Qube under the zero policy and under the energy-based swing-up controller of
  ``quanser_robots`` (it swings up in roughly 2000 steps at 500 Hz and balances).

Each batch of roll-outs is one jitted ``vmap`` of one ``lax.scan``. Writes
``pendulum_rollouts.png``, ``qube_rollouts.png``, ``qube_frames.png`` and ``metrics.json``
(returns per roll-out, swing-up step per roll-out, timings).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import numpy as np

from experiments.core import RunContext, check_finite, option, register

__all__ = ["EnvsDemoConfig", "run"]


@dataclasses.dataclass(frozen=True)
class EnvsDemoConfig:
    """Settings of ``envs-demo``."""

    seed: int = option(0, "PRNG seed of the initial states")
    num_rollouts: int = option(4, "roll-outs per environment and policy")
    pendulum_steps: int = option(200, "steps of the pendulum roll-outs (horizon 200)")
    qube_env: Literal["Qube-100-v0", "Qube-250-v0", "Qube-500-v0"] = option(
        "Qube-500-v0", "Qube timing variant"
    )
    qube_reward: Literal["original", "modified"] = option("original", "Qube reward")
    qube_steps: int = option(0, "steps of the Qube roll-outs (0: the variant's horizon)")

    def validate(self) -> None:
        for key in ("num_rollouts", "pendulum_steps"):
            if getattr(self, key) < 1:
                raise ValueError(f"--{key} must be >= 1, got {getattr(self, key)}")
        if self.qube_steps < 0:
            raise ValueError(f"--qube_steps must be >= 0, got {self.qube_steps}")


def _batched_rollouts(env, policy, key, num: int, steps: int):
    """``num`` roll-outs in one jitted vmap; returns numpy arrays and (compile_s, run_s)."""
    import jax

    from jmbrl.envs import rollout

    fn = jax.jit(jax.vmap(lambda k: rollout(env, policy, k, steps)))
    keys = jax.random.split(key, num)
    t0 = time.perf_counter()
    compiled = fn.lower(keys).compile() if not jax.config.jax_disable_jit else fn
    t1 = time.perf_counter()
    traj = jax.block_until_ready(compiled(keys))
    t2 = time.perf_counter()
    traj = jax.tree.map(np.asarray, traj)
    return traj, t1 - t0, t2 - t1


def _upright_step(alpha: np.ndarray, tol_deg: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """First step within ``tol_deg`` of upright (-1 if never) and whether it stayed there."""
    err = np.abs(np.mod(alpha, 2 * np.pi) - np.pi)
    near = err < np.deg2rad(tol_deg)
    first = np.where(near.any(axis=1), near.argmax(axis=1), -1)
    stayed = np.array([f >= 0 and bool(near[i, f:].all()) for i, f in enumerate(first)], dtype=bool)
    return first, stayed


def _plot_pendulum(traj, dt: float):
    import matplotlib.pyplot as plt

    t = np.arange(traj.states.shape[1]) * dt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for i in range(traj.states.shape[0]):
        axes[0].plot(t, traj.states[i, :, 0], lw=1)
        axes[1].plot(t, traj.states[i, :, 1], lw=1)
        axes[2].plot(t[1:], np.cumsum(-traj.rewards[i]), lw=1)
    axes[0].set(xlabel="time [s]", ylabel=r"$\theta$ [rad] (0 = upright)", title="angle")
    axes[1].set(xlabel="time [s]", ylabel=r"$\dot\theta$ [rad/s]", title="velocity")
    axes[2].set(xlabel="time [s]", ylabel="cumulative cost", title="cost (zero policy)")
    fig.suptitle("Thesis pendulum, zero policy")
    fig.tight_layout()
    return fig


def _plot_qube(trajs: dict, dt: float, reward_kind: str):
    import matplotlib.pyplot as plt

    names = list(trajs)
    fig, axes = plt.subplots(
        4, len(names), figsize=(6.5 * len(names), 9), sharex=True, squeeze=False
    )
    for col, name in enumerate(names):
        traj = trajs[name]
        t = np.arange(traj.states.shape[1]) * dt
        for i in range(traj.states.shape[0]):
            axes[0, col].plot(t, traj.states[i, :, 0], lw=1)
            axes[1, col].plot(t, np.rad2deg(traj.states[i, :, 1]), lw=1)
            axes[2, col].plot(t[1:], traj.actions[i, :, 0], lw=0.8)
            axes[3, col].plot(t[1:], np.cumsum(traj.rewards[i]), lw=1)
        for sign in (-1, 1):
            axes[1, col].axhspan(
                sign * 180 - 10,
                sign * 180 + 10,
                color="green",
                alpha=0.15,
                label="±10° of upright" if sign > 0 else None,
            )
        axes[1, col].legend(loc="lower right", fontsize=8)
        axes[0, col].set(ylabel=r"arm $\theta$ [rad]", title=f"{name} policy")
        axes[1, col].set(ylabel=r"pendulum $\alpha$ [deg] (0 = down)")
        axes[2, col].set(ylabel="voltage [V]")
        axes[3, col].set(ylabel=f"cumulative {reward_kind} reward", xlabel="time [s]")
    fig.suptitle("Qube-Servo 2 roll-outs")
    fig.tight_layout()
    return fig


def _plot_frames(states: np.ndarray, dt: float, count: int = 6):
    import matplotlib.pyplot as plt

    from jmbrl.envs.render import render_qube

    idx = np.linspace(0, states.shape[0] - 1, count).astype(int)
    fig, axes = plt.subplots(1, count, figsize=(2.6 * count, 1.8))
    for ax, i in zip(axes, idx):
        ax.imshow(render_qube(float(states[i, 0]), float(states[i, 1]), size=128))
        ax.set_title(f"t = {i * dt:.2f} s", fontsize=9)
        ax.axis("off")
    fig.suptitle("swing-up: arm from above (left) and pendulum along the arm (right)", fontsize=10)
    return fig


@register(
    "envs-demo",
    EnvsDemoConfig,
    "roll-outs of the pendulum and the Qube (zero policy, energy swing-up), plotted",
)
def run(config: EnvsDemoConfig, ctx: RunContext) -> dict:
    import jax

    from jmbrl.envs import make, qube, zero_policy

    key_pend, key_qube = jax.random.split(jax.random.key(config.seed))
    metrics: dict = {}

    # -- pendulum
    pend = make("Pendulum-v0")
    ctx.log(
        f"pendulum: {config.num_rollouts} roll-outs x {config.pendulum_steps} steps, zero policy"
    )
    traj, compile_s, run_s = _batched_rollouts(
        pend, zero_policy(1), key_pend, config.num_rollouts, config.pendulum_steps
    )
    check_finite("pendulum trajectory", traj.states)
    costs = -traj.rewards.sum(axis=1)
    metrics["pendulum"] = {
        "policy": "zero",
        "cumulative_cost": costs,
        "mean_cumulative_cost": float(costs.mean()),
        "compile_s": compile_s,
        "run_s": run_s,
    }
    ctx.log(
        f"pendulum: mean cumulative cost {costs.mean():.1f} "
        f"(compile {compile_s:.2f} s, run {run_s:.3f} s)"
    )
    ctx.save_figure(_plot_pendulum(traj, pend.dt), "pendulum_rollouts.png")

    # -- Qube
    env = make(config.qube_env, reward=config.qube_reward)
    steps = config.qube_steps or env.horizon
    params = env.params

    def swing_up(key, obs, t):
        del key, t
        return qube.swing_up_policy(params, obs)

    trajs = {}
    metrics["qube"] = {"env": config.qube_env, "reward": config.qube_reward, "steps": steps}
    for name, policy in (("zero", zero_policy(1)), ("swing-up", swing_up)):
        ctx.log(
            f"{config.qube_env}: {config.num_rollouts} roll-outs x {steps} steps, {name} policy"
        )
        traj, compile_s, run_s = _batched_rollouts(
            env, policy, key_qube, config.num_rollouts, steps
        )
        check_finite(f"Qube trajectory ({name} policy)", traj.states)
        returns = traj.rewards.sum(axis=1)
        first, stayed = _upright_step(traj.states[:, :, 1])
        metrics["qube"][name] = {
            "returns": returns,
            "mean_return": float(returns.mean()),
            "first_upright_step": first,
            "balanced_to_end": stayed,
            "any_done": bool(traj.dones.max() > 0),
            "compile_s": compile_s,
            "run_s": run_s,
            "steps_per_s": config.num_rollouts * steps / max(run_s, 1e-9),
        }
        ctx.log(
            f"{name}: mean return {returns.mean():.4g}, upright at steps {first.tolist()}, "
            f"balanced to the end {int(stayed.sum())}/{len(stayed)} "
            f"(compile {compile_s:.2f} s, run {run_s:.3f} s)"
        )
        trajs[name] = traj
    ctx.save_figure(_plot_qube(trajs, env.dt, config.qube_reward), "qube_rollouts.png")
    ctx.save_figure(_plot_frames(trajs["swing-up"].states[0], env.dt), "qube_frames.png")
    return metrics
