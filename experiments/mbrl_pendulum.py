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

The iteration is :func:`jmbrl.loop.mbrl.iterate`; the driver around it (exploration, budget,
logs, resume, plots) is :mod:`experiments.mbrl_common`, shared with ``mbrl-qube``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from experiments.core import RunContext, option, register
from experiments.mbrl_common import MBRLConfig, Task, run_loop

__all__ = ["MBRLPendulumConfig", "run"]


@dataclasses.dataclass(frozen=True)
class MBRLPendulumConfig(MBRLConfig):
    """Settings of ``mbrl-pendulum`` (the shared ones: :class:`MBRLConfig`)."""

    solved_cost: float = option(150.0, "solved: all N successful and mean cost at most this")
    spread_misses: int = option(
        1, "policy acting, solved: spread evaluation starts allowed to miss (of --eval_states)"
    )

    POSITIVE_FLOATS = (*MBRLConfig.POSITIVE_FLOATS, "solved_cost")


@register(
    "mbrl-pendulum",
    MBRLPendulumConfig,
    "the closed MBRL loop on the pendulum: data -> SNGP -> I2C on the model -> act -> data",
)
def run(config: MBRLPendulumConfig, ctx: RunContext) -> dict:
    import jax

    from experiments.pendulum_common import initial_states, pendulum_problem
    from experiments.sngp_demo import spread_states
    from jmbrl.envs import make

    p, problem = pendulum_problem()
    x0 = initial_states(p, jax.random.key(config.seed), config.initial_states)

    def solved(costs: dict, success: dict) -> bool:
        """Controllers: all N up; policy: every env start and at least 19 of 20 spread
        starts up (``--spread_misses``); either with a mean cost of at most
        ``--solved_cost`` over every evaluation episode."""
        allowed = {"spread": config.spread_misses}
        ups = all(int(np.sum(~s)) <= allowed.get(k, 0) for k, s in success.items())
        return ups and float(np.mean(np.concatenate(list(costs.values())))) <= config.solved_cost

    task = Task(
        name="mbrl-pendulum",
        env_id="Pendulum-v0",
        reward=None,
        env=make("Pendulum-v0"),
        problem=problem,
        x0=x0,
        spread_states=spread_states,
        solved=solved,
        score=("cost", lambda returns: -np.asarray(returns)),
    )
    return run_loop(config, ctx, task)
