"""``mm-pendulum``: distil I2C controllers into an SNGP policy with the moment-matching loss
(thesis §5.1.6.1, the M-projection).

1. I2C on ``initial_states`` thesis initial states of the pendulum (true dynamics);
2. the data: each controller's conditional action Gaussian at its posterior state means and at
   their cubature sigma points (:func:`jmbrl.agents.distill.distillation_data`);
3. an SNGP policy trained with the moment-matching loss on a *held-out split by controller*
   (the original put every trajectory in both sets), stopping when both losses are below the
   thesis's threshold or at ``epochs``;
4. closed-loop roll-outs of the policy in the environment from the I2C initial states and two
   states far from them.

Writes ``mm_loss.png`` (symlog train / evaluation loss, thesis Fig. 5.13), ``mm_rollouts.png``,
``policy_fit.png`` (the policy's point-wise fit and roll-out on a held-out controller's
episode, Fig. 5.14), ``far_states.png`` (the policy and every I2C controller from the two far
states, Figs. 5.15-5.16), the policy checkpoint ``policy/`` and ``metrics.json``
(``policy_env_cost``, ``i2c_env_cost``, ``far_policy_env_cost``, ``far_controller_env_cost``,
``train_loss``, ``eval_loss``, ``epochs``, ``train_s``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from experiments.core import FitOptions, RunContext, group, option, register, renamed_group_keys

__all__ = ["MMPendulumConfig", "run"]


@dataclasses.dataclass(frozen=True)
class MMPendulumConfig:
    """Settings of ``mm-pendulum``."""

    seed: int = option(0, "PRNG seed")
    initial_states: int = option(10, "I2C initial states (local controllers)")
    alpha: float = option(5.0, "I2C constant temperature")
    policy: FitOptions = group(
        FitOptions(epochs=300, stop_loss=1e-3, learning_rate=1e-3),
        "the SNGP policy and its moment-matching fit, the eval share held out by controller "
        "(thesis: 2 x 128, stop_loss 1e-3, learning_rate 1e-4 over more epochs)",
    )

    #: the flat keys the group replaced (an old spelling exits 2 naming the new one)
    RENAMED = renamed_group_keys(
        "policy",
        (
            "epochs",
            "stop_loss",
            "eval_fraction",
            "hidden",
            "layers",
            "num_features",
            "learning_rate",
        ),
    )

    def validate(self) -> None:
        if self.initial_states < 2:
            raise ValueError("--initial_states must be >= 2 (one controller is held out)")
        if not 0.0 < self.policy.eval_fraction < 1.0:
            raise ValueError(
                f"--policy.eval_fraction must be in (0, 1), got {self.policy.eval_fraction}"
            )


def _fit_policy(config: MMPendulumConfig, data, bound: float, key, log):
    """The SNGP policy fitted to ``data`` with the moment-matching loss (controllers held out
    for evaluation): ``(fit result, PolicyModel)``."""
    from jmbrl.agents.distill import DistillConfig, distilled_policy, fit_moment_matching

    model = config.policy.sngp(1)
    fit_config = DistillConfig(
        **config.policy.fit_settings(),
        split_by="controller",
        log_every=max(config.policy.epochs // 10, 1),
    )
    fitted = fit_moment_matching(model, data, fit_config, key, log=log)
    # the data's inputs are encode_angle(states): the policy records that encoding, angle 0
    return fitted, distilled_policy(model, fitted.variables, 2, (0,), -bound, bound)


def _save_figures(ctx: RunContext, experts, data, fitted, pm, rollouts) -> None:
    """``mm_loss.png`` (Fig. 5.13), ``mm_rollouts.png``, ``policy_fit.png`` (Fig. 5.14, on the
    first held-out controller's episode) and ``far_states.png`` (Figs. 5.15-5.16)."""
    import jax

    from experiments.figures import loss_figure
    from experiments.pendulum_common import (
        far_states_figure,
        plot_policy_rollouts,
        policy_fit_figure,
    )

    dt = float(experts.p.dt)
    fig = loss_figure(
        fitted.train_loss,
        fitted.eval_loss,
        "moment-matching loss",
        "evaluation (held-out controllers)",
        linthresh=1e-3,
    )
    ctx.save_figure(fig, "mm_loss.png")
    fig = plot_policy_rollouts(rollouts.states, rollouts.actions, dt, "moment-matched SNGP policy")
    ctx.save_figure(fig, "mm_rollouts.png")
    shown = int(np.asarray(data.groups)[fitted.eval_index][0])
    controller = jax.tree.map(lambda a: a[shown], experts.result.controller)
    fig = policy_fit_figure(
        experts.p,
        experts.problem,
        controller.as_policy(),
        pm,
        experts.x0[shown],
        f"I2C controller {shown} (held out)",
        "moment-matched SNGP policy on a held-out controller's episode",
    )
    ctx.save_figure(fig, "policy_fit.png")
    fig = far_states_figure(rollouts.far, dt, rollouts.far_out, "moment-matched SNGP policy")
    ctx.save_figure(fig, "far_states.png")


@register(
    "mm-pendulum",
    MMPendulumConfig,
    "I2C controllers of the pendulum distilled into an SNGP policy by moment matching",
)
def run(config: MMPendulumConfig, ctx: RunContext) -> dict:
    from experiments.pendulum_common import encode_angle, policy_rollouts, solve_i2c_experts
    from jmbrl.agents.distill import distillation_data
    from jmbrl.agents.sngp_policy import as_policy, save_sngp_policy

    experts = solve_i2c_experts(config.seed, config.initial_states, config.alpha, ctx.log)
    i2c_cost = experts.cost
    data = distillation_data(experts.result, encode=encode_angle)
    ctx.log(
        f"  I2C mean env cost {float(i2c_cost.mean()):.1f}; {data.inputs.shape[0]} "
        "training rows (state means and their cubature points)"
    )
    bound = float(experts.p.max_torque)
    fitted, pm = _fit_policy(config, data, bound, experts.key, ctx.log)
    ro = policy_rollouts(
        experts.p, experts.problem, as_policy(pm), experts.result.controller, experts.x0
    )
    cost, far_cost = ro.cost, ro.far_out[0]
    ctx.log(
        f"  policy: mean env cost {float(cost.mean()):.1f} (I2C {float(i2c_cost.mean()):.1f}); "
        f"from far states {np.round(np.asarray(far_cost), 1).tolist()}"
    )
    from jmbrl.envs import PendulumEnv

    env = PendulumEnv(experts.p)  # the physics the experts planned on, recorded
    save_sngp_policy(
        ctx.out_dir / "policy", pm, env_id="Pendulum-v0", env=env, trained_by="mm-pendulum"
    )
    _save_figures(ctx, experts, data, fitted, pm, ro)
    return {
        "policy_env_cost": np.asarray(cost),
        "mean_policy_env_cost": float(cost.mean()),
        "i2c_env_cost": np.asarray(i2c_cost),
        "far_initial_states": np.asarray(ro.far),
        "far_policy_env_cost": np.asarray(far_cost),
        "far_controller_env_cost": ro.far_out[2],
        "train_loss": fitted.train_loss,
        "eval_loss": fitted.eval_loss,
        "held_out_controllers": sorted(set(np.asarray(data.groups)[fitted.eval_index].tolist())),
        "epochs": fitted.epochs,
        "train_s": fitted.train_s,
    }
