"""``mbrl-cartpole``: the closed model-based loop on PILCO's cart-pole swing-up.

The same loop as ``mbrl-pendulum`` and ``mbrl-qube`` (:func:`jmbrl.loop.mbrl.iterate`, driven by
:mod:`experiments.mbrl_common`) on ``CartPoleSwingUp-v0`` (:mod:`jmbrl.envs.cartpole`: PILCO's
cart 0.5 kg, uniform pole 0.5 kg and 0.6 m, friction 0.1 N s/m, +-10 N, dt 0.1 s, episodes of
5 s). Iteration 0 explores with smooth random forces from the env's reset (hanging); each
iteration fits the SNGP dynamics on all data, plans with I2C on its mean from the ``N`` fixed
starts, runs the controllers in the true cart-pole (the only real interaction, ``--episodes``
episodes an iteration) and evaluates them from all ``N`` starts (not counted, never data).

**What I2C plans with.** Not PILCO's saturating cost (flat, about 1, wherever the pole hangs:
its pull does not reach the start) but the env's smooth planning cost
(``CartPoleEnv.planning_problem``): the tip's squared distance to the target over ``l^2``,
0.01 of both speeds squared and 1e-3 of the force squared; its optimum is the saturating
cost's. The plan covers the first 3 s (``--plan_horizon 30``: the swing-up) and the LQR catch
of the fitted model within 0.35 rad of upright holds the pole (``--catch_zone``), as in the
Qube's loop: I2C's time-indexed gains alone swing it up and let it fall again. On the true
dynamics these settings swing up and hold from 10 of 10 starts (the reference line).

**The catch's gain.** Its LQR is weighed by the planning cost with the force weighted 0.1
(``--catch_force_weight``; :meth:`CartPoleEnv.catch_cost`), not by the planning cost's own
1e-3: that cheap force (what lets I2C push to the 10 N bound while swinging up) gives a gain
of about ``(-15, -7, 36, 6)``, which asks for far more than 10 N a little off upright; the
pole arrives faster than the model predicted, the saturated catch loses it and the cart runs
off (what kept seed 1 from solving within 1 500 real steps, and seed 2 once its plans reached
upright: their plans arrived, the catch did not hold). The softer gain, about ``(-2.4, -2.4,
22, 3.7)``, solves seeds 0-4 at a median of 500 real steps (BENCHMARKS.md).

**Solved**: every one of the ``N`` evaluation episodes swings up and holds (the env's
``success``: the last 2 s within 0.25 rad of upright with the tip within 0.25 m of the target).
The score logged is PILCO's cost summed over the episode (50 steps; hanging throughout: 50).

Outputs as ``mbrl-pendulum``: ``metrics.json`` (``env_steps``, ``eval_cost``, ``solved``,
``solved_at_env_steps``, ``history``), ``learning_curve.png``, ``model_vs_env.png``,
``iter_<k>/controllers.npz`` and ``loop_state/`` (``--resume``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from experiments.core import FitOptions, RunContext, option, redefault, register
from experiments.mbrl_common import MBRLConfig, Task, run_loop

__all__ = ["MBRLCartPoleConfig", "run"]


@dataclasses.dataclass(frozen=True)
class MBRLCartPoleConfig(MBRLConfig):
    """Settings of ``mbrl-cartpole`` (the shared ones: :class:`MBRLConfig`)."""

    env: Literal["CartPoleSwingUp-v0"] = option("CartPoleSwingUp-v0", "environment id")
    explore_episodes: int = redefault(MBRLConfig, "explore_episodes", 2)
    explore_horizon: int = redefault(MBRLConfig, "explore_horizon", 50)
    noise_std: float = option(5.0, "iteration 0: std of the smooth random forces (N, clipped)")
    noise_correlation: float = redefault(MBRLConfig, "noise_correlation", 0.5)
    budget: int = redefault(MBRLConfig, "budget", 1_500)
    iterations: int = redefault(MBRLConfig, "iterations", 30)
    plan_horizon: int = redefault(MBRLConfig, "plan_horizon", 30)
    plan_margin: int = redefault(MBRLConfig, "plan_margin", 0)
    # with the planning cost's gain: seeds 0-2 solve 1 of 3 (seed 1: 9/10 at best); with a
    # gain weighed by a force weight of 0.1 seeds 0-4 all, at a median of 500 real steps
    # within 0.35 rad and 700 within 0.5 (BENCHMARKS.md)
    catch_zone: float = redefault(MBRLConfig, "catch_zone", 0.35)
    catch_force_weight: float = option(
        0.1,
        "the force weight of the cost whose Hessians weigh the catch's LQR (the planning "
        "cost's other weights; its own force weight is 1e-3)",
    )
    speed_weight: float = option(
        0.01, "planning cost: the weight of the cart's and the pole's speed squared (each)"
    )
    barrier: float = option(0.0, "planning cost: weight of the cart barrier relu(|x_c| - from)^2")
    barrier_from: float = option(1.0, "cart position (m) where the barrier starts")
    max_iterations: int = redefault(MBRLConfig, "max_iterations", 50)
    dynamics_jitter: float = redefault(MBRLConfig, "dynamics_jitter", 1e-6)
    # a few hundred transitions: 400 epochs of 64 (seed 0 at 100: 9 of 10 up at best by 1 000
    # real steps; at 400: 10 of 10 at 500 with keep_better)
    dynamics: FitOptions = redefault(MBRLConfig, "dynamics", batch_size=64, epochs=400)
    policy: FitOptions = redefault(MBRLConfig, "policy", batch_size=64)
    keep_better: bool = redefault(MBRLConfig, "keep_better", True)

    POSITIVE_FLOATS = (*MBRLConfig.POSITIVE_FLOATS, "catch_force_weight")

    def validate(self) -> None:
        super().validate()  # --barrier and --barrier_from >= 0: the shared value table
        if not self.speed_weight >= 0:
            raise ValueError(f"--speed_weight must be >= 0, got {self.speed_weight}")

    #: the state size the memory estimate sizes the arrays with (experiments/core.py)
    STATE_SIZE = 4


@register(
    "mbrl-cartpole",
    MBRLCartPoleConfig,
    "the closed MBRL loop on PILCO's cart-pole swing-up: data -> SNGP -> I2C -> act -> data",
)
def run(config: MBRLCartPoleConfig, ctx: RunContext) -> dict:
    import jax

    from jmbrl.envs import make
    from jmbrl.loop import initial_states

    env = make(config.env)
    x0 = initial_states(env, jax.random.key(config.seed), config.initial_states)

    def solved(costs: dict, success: dict) -> bool:
        """Every evaluation episode of the judged set swung up and held (the env's success)."""
        del costs
        return all(bool(np.all(s)) for s in success.values())

    task = Task(
        name="mbrl-cartpole",
        env_id=config.env,
        reward=None,
        env=env,
        problem=env.planning_problem(
            weights=(1.0, config.speed_weight, config.speed_weight, 1e-3),
            barrier=config.barrier,
            barrier_from=config.barrier_from,
        ),
        x0=x0,
        spread_states=env.explore_states,
        solved=solved,
        score=(env.score_name, env.score),  # the cart-pole: cost
        catch_cost=env.catch_cost(config.catch_force_weight),
    )
    return run_loop(config, ctx, task)
