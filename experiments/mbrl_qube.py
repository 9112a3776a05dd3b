"""``mbrl-qube``: the closed model-based loop on the Quanser Qube (Furuta pendulum).

The same loop as ``mbrl-pendulum`` (:func:`jmbrl.loop.mbrl.iterate`, driven by
:mod:`experiments.mbrl_common`) on ``Qube-100-v0`` with the thesis's modified reward, or
``--env Qube-500-v0``. Iteration 0 explores with smooth random voltages from the env's reset
(hanging); each iteration fits the SNGP dynamics on all data, plans with I2C on its mean from
the ``N`` evaluation initial states, runs the controllers in the true Qube (the only real
interaction) and evaluates them from all ``N`` states.

**What I2C plans with.** Not the modified reward (its ``|.|`` terms and clip have kinks, and it
is flat in the velocities) but the Qube's own smooth quadratic cost (``qube.cost``: the
pendulum's angle from upright, the arm angle, both velocities and the voltage) plus a barrier
``barrier * relu(|theta| - 1)^2`` on the arm angle: without it the planned swing-up is the
fastest one, which swings the arm past the state box ``|theta| <= 2`` and ends the episode
(I2C on the true dynamics: return 2.5 without, 554 with). The optimum of this cost is the
modified reward's too (upright, arm centred, at rest).

**Horizon and rate.** I2C plans over the whole episode (600 control steps of 10 ms on
``Qube-100``) plus ``plan_margin``: the swing-up takes about a quarter of a second and the rest
is balancing. On the true dynamics the plan's time-varying gains balance as well as an LQR
would (10/10 up, a return of about 554 of 600; SAC: 520.8 after 150 000 steps); on a learned
model they do not, hence the catch below.

**The catch.** With ``--catch_zone Z`` (rad) the acting controllers hand over, within ``Z``
of upright, to the LQR of the fitted model's linearisation at upright
(:func:`jmbrl.control.balance_lqr`, weighted by the planning cost's Hessians there). The
plans' time-indexed gains expect the model's predicted timing and equilibrium; on the real
Qube they swing up and hold for 300-550 of 600 steps, then fall (mean return about 500,
0 of 10 up). The time-invariant LQR holds what they swing up (the energy swing-up with an LQR
catch is the classical Furuta controller). ``--plan_horizon H`` plans only the first ``H``
steps (the swing-up); past it the controllers hold their last gain and the catch balances.

**Data.** Exploration is 10 episodes of smooth random voltages (std 1.5 V, AR(1) 0.5): more
noise ends most episodes at the state box (a real episode ends at its ``done``, and only the
steps up to it count and enter the data). The model sees the safety limiter's command (our
own, known software) rather than the raw voltage it replaces discontinuously near the box
(``--known_limiter``). I2C adds a variance of 1e-6 per predicted step: 1e-7 loses positive
definiteness on the first models, 1e-5 already ruins the plan on the true dynamics.

**Solved**: every evaluation episode swings up and stays up (the env's ``success``) with a
mean return of at least ``solved_return`` (default 90 % of SAC's: 520.8 on Qube-100, 2 633.3
on Qube-500). With ``--acting
policy`` (one SNGP policy distilled by DAgger in the model, as ``mbrl-pendulum``'s) the judged
episodes are the 20 from the env's reset; the far starts (``jmbrl.loop.spread_states``: arm
in [-0.5, 0.5] rad, the pendulum anywhere) are reported beside them. ``--plan_spread 0``
plans from the env's reset only (one swing-up for the policy to learn).

Outputs as ``mbrl-pendulum``: ``metrics.json`` (``env_steps``, ``eval_return``, ``solved``,
``solved_at_env_steps``, ``history``), ``learning_curve.png``, ``model_vs_env.png``,
``iter_<k>/controllers.npz`` (``evaluate --policy tvlgc`` loads them) and ``loop_state/``
(``--resume``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from experiments.core import FitOptions, RunContext, option, redefault, register
from experiments.mbrl_common import MBRLConfig, Task, run_loop
from experiments.sac_common import SAC_RETURNS  # the bar the loop is judged by

__all__ = ["MBRLQubeConfig", "SAC_RETURN", "SAC_RETURNS", "qube_problem", "run"]


#: the SAC expert's return on Qube-100 with the modified reward (150 000 steps, BENCHMARKS.md).
SAC_RETURN = SAC_RETURNS["Qube-100-v0"]


@dataclasses.dataclass(frozen=True)
class MBRLQubeConfig(MBRLConfig):
    """Settings of ``mbrl-qube`` (the shared ones: :class:`MBRLConfig`)."""

    env: Literal["Qube-100-v0", "Qube-500-v0"] = option(
        "Qube-100-v0",
        "environment id (Qube-500-v0 changes the defaults of --alpha 1, --plan_horizon 600, "
        "--explore_episodes 2, --explore_horizon 3000, --noise_correlation 0.87, "
        "--dynamics.epochs 30, --budget 60000, --act_horizon 1000, --max_iterations 50, "
        "--reject_surprise 0, "
        "--keep_validated false)",
    )
    explore_episodes: int = option(10, "iteration 0: exploration episodes")
    explore_horizon: int = option(600, "iteration 0: steps per exploration episode")
    noise_std: float = option(1.5, "iteration 0: std of the smooth random voltages (clipped)")
    noise_correlation: float = option(0.5, "iteration 0: AR(1) correlation of the voltages")
    episodes: int = option(2, "real episodes of the acting policy per iteration")
    budget: int = option(30_000, "real env steps, exploration included")
    iterations: int = option(40, "iteration limit (the budget binds first)")
    plan_states: int = redefault(MBRLConfig, "plan_states", 10)
    plan_spread: float = redefault(MBRLConfig, "plan_spread", 0.0)
    catch_zone: float = redefault(MBRLConfig, "catch_zone", 0.35)
    # 2.5: over seeds 0-4 the iterations after the solve stayed 10/10 up in 14 of 15 (11 of 15
    # without); collapses to 0-5/10 had surprises of 3.0-10.6, solving iterations <= 1.4
    reject_surprise: float = redefault(MBRLConfig, "reject_surprise", 2.5)
    # on: seed 4's one start that fell after the solve (an untried new plan, 9/10) keeps the
    # controller that swung up in its own acting episode (BENCHMARKS.md, staying solved)
    keep_validated: bool = redefault(MBRLConfig, "keep_validated", True)
    dynamics: FitOptions = redefault(
        MBRLConfig, "dynamics", hidden=128, num_features=256, batch_size=128
    )
    policy: FitOptions = redefault(MBRLConfig, "policy", epochs=40, batch_size=128)
    # 10, not 50: on the models I2C never converges within 50, and plans of 10 iterations
    # solve seeds 0-4 in fewer real steps (median 8 786 against 9 865) in a fifth of the
    # plan time (BENCHMARKS.md, the loop's levers: 50 -> 20 -> 10)
    max_iterations: int = option(
        10,
        "I2C iteration limit per plan (Qube-500: 50; --max_iterations 20 or 50: older runs)",
    )
    dynamics_jitter: float = option(
        1e-6, "I2C: variance added to each predicted state covariance (1e-7 loses PD here)"
    )
    known_limiter: bool = option(
        True, "the model sees the safety limiter's command (known software), not the raw action"
    )
    plan_margin: int = option(0, "steps I2C plans past the episode")
    barrier: float = option(100.0, "weight of the arm-angle barrier relu(|theta| - from)^2")
    barrier_from: float = option(0.5, "arm angle (rad) where the barrier starts")
    solved_return: float = option(
        0.0,
        "solved: all N up and mean return >= this (0: 90 % of SAC's return on the env, "
        "520.8 on Qube-100, 2 633.3 on Qube-500)",
    )

    #: the state size the memory estimate sizes the arrays with (experiments/core.py)
    STATE_SIZE = 4

    #: the defaults that change with ``--env`` (keys neither typed nor recorded). Qube-500
    #: steps are 2 ms, 5x shorter: the temperature scales with the step (1, not 5), the plan
    #: covers the first 1.2 s (the swing-up; the catch balances the rest), the exploration
    #: noise keeps its correlation time (0.87 a 2 ms step is 0.5 a 10 ms one) over 2
    #: episodes of 6 s, the model trains 30 epochs on the 5x denser data, and the real
    #: episodes stop after 2 s (swing-up and a second of balance; evaluation runs 6 s)
    ENV_DEFAULTS = {
        "Qube-500-v0": {
            "alpha": 1.0,
            "plan_horizon": 600,
            # 2, not 5: seeds 0-4 solved at 16 039-23 321 real steps (median 17 957) against
            # 35 252 / 37 412 (seeds 0-1) with 5 (BENCHMARKS.md, the Qube at 500 Hz)
            "explore_episodes": 2,
            "explore_horizon": 3000,
            "noise_correlation": 0.87,
            "dynamics.epochs": 30,
            "budget": 60_000,
            "act_horizon": 1000,
            "max_iterations": 50,
            "reject_surprise": 0.0,
            "keep_validated": False,  # its acting episodes (2 s) are shorter than evaluation's
        }
    }

    def validate(self) -> None:
        super().validate()  # --barrier >= 0 is in the shared value table
        if not self.solved_return >= 0:
            raise ValueError(f"--solved_return must be >= 0, got {self.solved_return}")
        if not 0 <= self.barrier_from < 2:
            raise ValueError(f"--barrier_from must be in [0, 2) rad, got {self.barrier_from}")


def qube_problem(env, barrier: float, barrier_from: float):
    """The I2C :class:`jmbrl.control.Problem` of the Qube ``env``: its true dynamics, its
    quadratic cost plus ``barrier * relu(|theta| - barrier_from)^2``, voltage bounds (the
    env's own :meth:`~jmbrl.envs.QubeEnv.planning_problem`)."""
    return env.planning_problem(barrier=barrier, barrier_from=barrier_from)


@register(
    "mbrl-qube",
    MBRLQubeConfig,
    "the closed MBRL loop on the Qube: data -> SNGP -> I2C on the model -> act -> data",
)
def run(config: MBRLQubeConfig, ctx: RunContext) -> dict:
    import functools

    import jax

    from jmbrl.envs import make, qube
    from jmbrl.loop import initial_states

    env = make(config.env, reward="modified")
    x0 = initial_states(env, jax.random.key(config.seed), config.initial_states)
    bar = config.solved_return or 0.9 * SAC_RETURNS[config.env]

    def solved(returns: dict, success: dict) -> bool:
        """Every start of the controllers' set (controllers) or of the env's reset set
        (policy) up, with a mean return of at least ``--solved_return`` there; the far
        (``spread``) starts are reported, not required."""
        judged = "plan" if "plan" in returns else "env"
        return bool(np.all(success[judged])) and float(np.mean(returns[judged])) >= bar

    task = Task(
        name="mbrl-qube",
        env_id=config.env,
        reward="modified",
        env=env,
        problem=qube_problem(env, config.barrier, config.barrier_from),
        x0=x0,
        spread_states=env.explore_states,
        solved=solved,
        score=(env.score_name, env.score),  # the Qube: return
        command=functools.partial(qube.limiter, env.params) if config.known_limiter else None,
    )
    metrics = run_loop(config, ctx, task)
    metrics["sac_return"] = SAC_RETURNS[config.env]
    metrics["solved_return"] = bar
    return metrics
