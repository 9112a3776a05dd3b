"""``dagger-pendulum``: distil I2C controllers into one SNGP policy by DAgger (thesis §5.1.6.2).

1. I2C on ``initial_states`` thesis initial states of the pendulum (true dynamics);
2. the importance-weighted mixture of the resulting controllers (thesis eqs. 5.8-5.12, in
   log space) is the expert;
3. DAgger: each round rolls out the SNGP *policy* from fresh initial states, labels the visited
   states with the mixture's mean action, aggregates them (bounded buffer) and retrains the
   policy with the ELBO;
4. the final policy, the mixture and the I2C controllers are rolled out in the environment
   from the I2C initial states and from two states far from them.

Writes ``dagger_rounds.png`` (cost of the executed policy and of the learner alone, the loss
and the action RMSE per round), ``dagger_rollouts.png`` (the policy's roll-outs),
``policy_fit.png`` (its point-wise fit and roll-out on an episode of the expert, thesis Fig.
5.18), ``far_states.png`` (the policy and every I2C controller from the two far states, Figs.
5.19-5.20), the policy checkpoint ``policy/`` and ``metrics.json`` (``policy_env_cost``,
``mixture_env_cost``, ``i2c_env_cost`` per initial state, ``far_policy_env_cost``,
``far_controller_env_cost``, ``rounds``, ``train_s``).

After every round the DAgger state goes to ``dagger_state/``
(:func:`jmbrl.agents.dagger.save_dagger_state`). ``--resume DIR`` continues a stopped run
from it in a new run directory: the I2C expert is solved again (the same program and seed
give the same controllers) and DAgger goes on with the next round, ending as the
uninterrupted run would.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from experiments.core import (
    FitOptions,
    RunContext,
    check_resume,
    group,
    option,
    register,
    renamed_group_keys,
)

__all__ = ["DaggerPendulumConfig", "run"]


@dataclasses.dataclass(frozen=True)
class DaggerPendulumConfig:
    """Settings of ``dagger-pendulum``."""

    seed: int = option(0, "PRNG seed")
    initial_states: int = option(10, "I2C initial states (local controllers)")
    alpha: float = option(5.0, "I2C constant temperature")
    rounds: int = option(10, "DAgger rounds")
    episodes_per_round: int = option(10, "policy roll-outs per round")
    buffer_size: int = option(10_000, "aggregated data set capacity")
    beta0: float = option(1.0, "probability of executing the expert in round 0 (halves each round)")
    keep_best: bool = option(True, "return the round whose policy alone did best")
    bandwidth: float = option(0.0, "mixture kernel bandwidth (0: thesis weights)")
    policy: FitOptions = group(
        FitOptions(epochs=100),
        "the SNGP policy, trained on from its last variables each round (thesis: 2 x 128, "
        "learning_rate 1e-4 over many more epochs)",
    )
    resume: str = option("", "continue the stopped run in this directory (its dagger_state/)")

    #: the flat keys the group replaced (an old spelling exits 2 naming the new one)
    RENAMED = renamed_group_keys(
        "policy",
        {"epochs_per_round": "epochs"}
        | {k: k for k in ("hidden", "layers", "num_features", "learning_rate")},
    )
    #: options a resumed run may change (the others must match the stopped run's)
    RESUME_FREE = ("resume",)
    #: where a run saves its DAgger state after every round
    STATE_DIR = "dagger_state"

    def validate(self) -> None:  # sizes and beta0: the shared value table (experiments/core.py)
        if self.resume:
            from jmbrl.agents.dagger import DAGGER_SPEC_FILE

            if not (Path(self.resume) / self.STATE_DIR / DAGGER_SPEC_FILE).is_file():
                raise ValueError(
                    f"--resume {self.resume}: no {self.STATE_DIR}/{DAGGER_SPEC_FILE} there (not "
                    "a dagger-pendulum run, or stopped before its first round ended)"
                )


def _mixture_expert(experts, bandwidth: float, log):
    """The importance-weighted mixture of the I2C controllers as the DAgger expert, and its env
    cost from the I2C initial states (logged beside the controllers')."""
    import jax

    from experiments.pendulum_common import closed_loop
    from jmbrl.agents.dagger import mixture_from_i2c, mixture_policy

    p, problem = experts.p, experts.problem
    expert = mixture_policy(mixture_from_i2c(experts.result, bandwidth=bandwidth))
    mix_cost = jax.jit(jax.vmap(lambda x: closed_loop(p, problem, expert, x)[0]))(experts.x0)
    log(
        f"  I2C controllers: mean env cost {float(experts.cost.mean()):.1f}; "
        f"their mixture: {float(mix_cost.mean()):.1f}"
    )
    return expert, mix_cost


def _learner_and_config(config: DaggerPendulumConfig, p):
    """The SNGP policy learner (trained ``--policy.epochs`` epochs a round) and the DAgger
    settings of the run."""
    from jmbrl.agents.dagger import DAggerConfig
    from jmbrl.agents.sngp_policy import sngp_learner
    from jmbrl.envs import PendulumEnv

    model = config.policy.sngp(1)
    train = config.policy.train_config(log_every=0)
    angle_dims, bound = PendulumEnv().angle_dims, float(p.max_torque)
    learner = sngp_learner(model, 2, train, angle_dims=angle_dims, action_bound=bound)
    dcfg = DAggerConfig(
        rounds=config.rounds,
        episodes_per_round=config.episodes_per_round,
        horizon=int(p.horizon),
        buffer_size=config.buffer_size,
        beta0=config.beta0,
        keep_best=config.keep_best,
    )
    return learner, dcfg


def _run_dagger(config: DaggerPendulumConfig, ctx: RunContext, experts, expert, learner, dcfg):
    """DAgger from ``expert`` in the true environment (continuing ``--resume``'s saved state
    where given), saving its state after every round: ``(DAgger result, train seconds)``."""
    from experiments.pendulum_common import initial_states
    from jmbrl.agents.dagger import dagger, load_dagger_state, save_dagger_state
    from jmbrl.envs import pendulum

    p = experts.p
    state = None
    if config.resume:
        state = load_dagger_state(Path(config.resume) / config.STATE_DIR, learner, dcfg)
        ctx.log(f"resuming {config.resume} after DAgger round {state.next_round}")
    t0 = time.perf_counter()
    bar = ctx.bar("dagger", config.rounds, " round", show=("executed_return",), desc="DAgger")
    bar.tick(0 if state is None else state.next_round)
    out = dagger(
        expert,
        learner,
        step=experts.problem.dynamics,
        reward=lambda x, u: -pendulum.cost(p, x, u),
        initial_states=lambda k, n: initial_states(p, k, n),
        config=dcfg,
        key=experts.key,
        log=ctx.log,
        state=state,
        on_round=lambda s: (
            save_dagger_state(ctx.out_dir / config.STATE_DIR, s, dcfg),
            ctx.progress(s.next_round, s.history[-1], "dagger"),  # dagger.jsonl, by round
        ),
    )
    ctx.close_bar("dagger")
    return out, time.perf_counter() - t0


def _save_figures(ctx: RunContext, experts, expert, pm, history, rollouts) -> None:
    """``dagger_rounds.png``, ``dagger_rollouts.png``, ``policy_fit.png`` (Fig. 5.18, on the
    expert's episode from the first initial state) and ``far_states.png`` (Figs. 5.19-5.20)."""
    from experiments.figures import dagger_figure
    from experiments.pendulum_common import (
        far_states_figure,
        plot_policy_rollouts,
        policy_fit_figure,
    )

    dt = float(experts.p.dt)
    fig = dagger_figure(history, as_cost=True, title="DAgger from the I2C mixture")
    ctx.save_figure(fig, "dagger_rounds.png")
    fig = plot_policy_rollouts(rollouts.states, rollouts.actions, dt, "SNGP policy")
    ctx.save_figure(fig, "dagger_rollouts.png")
    fig = policy_fit_figure(
        experts.p,
        experts.problem,
        expert,
        pm,
        experts.x0[0],
        "I2C mixture (expert)",
        "SNGP policy by DAgger on an episode of its expert",
    )
    ctx.save_figure(fig, "policy_fit.png")
    fig = far_states_figure(rollouts.far, dt, rollouts.far_out, "SNGP policy (DAgger)")
    ctx.save_figure(fig, "far_states.png")


@register(
    "dagger-pendulum",
    DaggerPendulumConfig,
    "I2C controllers of the pendulum distilled into an SNGP policy by DAgger (mixture expert)",
)
def run(config: DaggerPendulumConfig, ctx: RunContext) -> dict:
    from experiments.pendulum_common import policy_rollouts, solve_i2c_experts
    from jmbrl.agents.sngp_policy import policy_model, save_sngp_policy

    if config.resume:  # the same experiment and settings, checked before any work
        check_resume(Path(config.resume), config, ctx.name, config.RESUME_FREE)
    experts = solve_i2c_experts(config.seed, config.initial_states, config.alpha, ctx.log)
    expert, mix_cost = _mixture_expert(experts, config.bandwidth, ctx.log)
    learner, dcfg = _learner_and_config(config, experts.p)
    out, train_s = _run_dagger(config, ctx, experts, expert, learner, dcfg)
    ro = policy_rollouts(
        experts.p,
        experts.problem,
        learner.policy(out.params),
        experts.result.controller,
        experts.x0,
    )
    pol_cost, i2c_cost, far_cost = ro.cost, experts.cost, ro.far_out[0]
    ctx.log(
        f"  SNGP policy: mean env cost {float(pol_cost.mean()):.1f} "
        f"(mixture {float(mix_cost.mean()):.1f}, I2C {float(i2c_cost.mean()):.1f}); "
        f"from far states {np.round(np.asarray(far_cost), 1).tolist()}"
    )
    pm = policy_model(learner, out.params)
    from jmbrl.envs import PendulumEnv

    env = PendulumEnv(experts.p)  # the physics the experts planned on, recorded
    save_sngp_policy(
        ctx.out_dir / "policy", pm, env_id="Pendulum-v0", env=env, trained_by="dagger-pendulum"
    )
    _save_figures(ctx, experts, expert, pm, out.history, ro)
    return {
        "policy_env_cost": np.asarray(pol_cost),
        "mean_policy_env_cost": float(pol_cost.mean()),
        "mixture_env_cost": np.asarray(mix_cost),
        "i2c_env_cost": np.asarray(i2c_cost),
        "far_initial_states": np.asarray(ro.far),
        "far_policy_env_cost": np.asarray(far_cost),
        "far_controller_env_cost": ro.far_out[2],
        "rounds": out.history,
        "train_s": train_s,
    }
