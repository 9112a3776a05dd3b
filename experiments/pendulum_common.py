"""Pieces shared by the pendulum experiments: the I2C problem, closed-loop costs, encodings,
and the steps both distillation experiments (``dagger-pendulum``, ``mm-pendulum``) take."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


def pendulum_problem():
    """``(params, Problem)`` of the thesis pendulum with its true dynamics and bounds +-2 (the
    env's own :meth:`~jmbrl.envs.PendulumEnv.planning_problem`)."""
    from jmbrl.envs import make

    env = make("Pendulum-v0")
    return env.params, env.planning_problem()


def initial_states(p, key, num: int):
    """``[num, 2]`` draws from the thesis's initial-state distribution."""
    import jax

    from jmbrl.envs import pendulum

    return jax.vmap(lambda k: pendulum.sample_initial_state(p, k))(jax.random.split(key, num))


def closed_loop(p, problem, policy, x0, horizon: int | None = None):
    """``(cost [], states [T+1, 2], actions [T, 1])`` of ``policy`` in the true environment
    from ``x0`` (``T`` = ``horizon`` or the environment's); the cost charges the clipped
    action (what the system received)."""
    import jax
    import jax.numpy as jnp

    from jmbrl.envs import pendulum
    from jmbrl.envs.rollout import rollout_dynamics

    bound = float(p.max_torque)
    traj = rollout_dynamics(
        problem.dynamics,
        policy,
        x0,
        jax.random.key(0),
        int(p.horizon) if horizon is None else int(horizon),
        cost=lambda x, u: pendulum.cost(p, x, jnp.clip(u, -bound, bound)),
    )
    return -traj.rewards.sum(), traj.states, traj.actions


class I2CExperts(NamedTuple):
    """The I2C controllers a distillation experiment starts from (:func:`solve_i2c_experts`)."""

    p: Any  #: the thesis pendulum's parameters
    problem: Any  #: its I2C :class:`jmbrl.control.Problem` (true dynamics)
    x0: Any  #: ``[N, 2]`` the initial states
    result: Any  #: the I2C result, one controller per initial state
    cost: Any  #: ``[N]`` each controller's env cost from its own initial state
    key: Any  #: the seed's second key, left for the distillation


def solve_i2c_experts(seed: int, num_states: int, alpha: float, log) -> I2CExperts:
    """I2C (constant temperature ``alpha``) on ``num_states`` draws from the thesis's
    initial-state distribution, keyed by the first half of ``seed``'s split, and each
    controller's closed-loop env cost from its initial state."""
    import jax

    from jmbrl.control import I2CConfig, make_i2c, temperature

    p, problem = pendulum_problem()
    key_x0, key = jax.random.split(jax.random.key(seed))
    x0 = initial_states(p, key_x0, num_states)
    log(f"I2C on {num_states} initial states (alpha {alpha}) ...")
    i2c = jax.jit(make_i2c(problem, I2CConfig(temperature=temperature.Constant(alpha))))
    result = jax.block_until_ready(i2c(x0))
    cost = jax.jit(jax.vmap(lambda c, x: closed_loop(p, problem, c.as_policy(), x)[0]))(
        result.controller, x0
    )
    return I2CExperts(p, problem, x0, result, cost, key)


def encode_angle(obs):
    """``(theta, theta_dot) [..., 2] -> (theta_dot, sin, cos) [..., 3]`` for the policies
    (:func:`jmbrl.models.transforms.encode_angles` with ``angle_dims = (0,)``, the encoding
    the SNGP policy checkpoints record)."""
    from jmbrl.models.transforms import encode_angles

    return encode_angles(obs, (0,))


def plot_policy_rollouts(states, actions, dt: float, title: str):
    """Angle (0 = upright) and action of policy roll-outs ``states [R, T+1, 2]``,
    ``actions [R, T, 1]`` against time."""
    import matplotlib.pyplot as plt
    import numpy as np

    from jmbrl.loop.plots import angle_line

    t = np.arange(states.shape[1]) * dt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for i in range(states.shape[0]):
        axes[0].plot(*angle_line(t, states[i, :, 0]), lw=1)  # broken at the wrap, no stroke
        axes[1].plot(t[:-1], actions[i, :, 0], lw=1)
    axes[0].set_title(title)
    axes[0].set_ylabel("theta (rad, 0 = upright)")
    axes[1].set_ylabel("torque u (N m)")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def far_initial_states():
    """``[2, 2]``: the two states far from the thesis's initial-state distribution from which
    the distilled policies and the I2C controllers are compared (thesis Figs. 5.15-5.16,
    5.19-5.20): horizontal at rest, and hanging down spinning at 3 rad/s."""
    import jax.numpy as jnp

    return jnp.array([[np.pi / 2, 0.0], [np.pi, 3.0]])


def far_rollouts(p, problem, policy, controllers, far, horizon: int | None = None):
    """The policy and every I2C controller (``controllers``: a stacked TVLGC) from each row of
    ``far [F, 2]``: ``(policy_cost [F], policy_states [F, T+1, 2], controller_cost [F, N],
    controller_states [F, N, T+1, 2])`` as numpy, checked finite (``T`` = ``horizon`` or the
    environment's). A controller acts with its feedback around its own nominal trajectory, as
    in the thesis."""
    import jax

    from experiments.core import check_finite

    @jax.jit
    def run(far):
        def run_from(policy, x):
            return closed_loop(p, problem, policy, x, horizon)

        pol_cost, pol_states, _ = jax.vmap(lambda x: run_from(policy, x))(far)

        def controllers_from(x):
            return jax.vmap(lambda c: run_from(c.as_policy(), x)[:2])(controllers)

        ctrl_cost, ctrl_states = jax.vmap(controllers_from)(far)
        return pol_cost, pol_states, ctrl_cost, ctrl_states

    out = jax.tree.map(np.asarray, run(far))
    for part, name in zip(out, ("policy cost", "policy", "controller cost", "controller")):
        check_finite(f"{name} roll-outs from the far initial states", part)
    return out


class PolicyRollouts(NamedTuple):
    """A distilled policy's closed-loop roll-outs (:func:`policy_rollouts`)."""

    cost: Any  #: ``[N]`` env cost from each initial state
    states: np.ndarray  #: ``[N, T+1, 2]``
    actions: np.ndarray  #: ``[N, T, 1]``
    far: Any  #: ``[F, 2]`` the far initial states (:func:`far_initial_states`)
    far_out: tuple  #: the policy and the controllers from them (:func:`far_rollouts`)


def policy_rollouts(p, problem, policy, controllers, x0) -> PolicyRollouts:
    """``policy`` in the true environment from each row of ``x0 [N, 2]`` (its states checked
    finite), and it and every I2C controller (``controllers``) from the far initial states."""
    import jax

    from experiments.core import check_finite

    cost, states, actions = jax.jit(jax.vmap(lambda x: closed_loop(p, problem, policy, x)))(x0)
    far = far_initial_states()
    far_out = far_rollouts(p, problem, policy, controllers, far)
    states, actions = np.asarray(states), np.asarray(actions)
    check_finite("policy roll-outs", states)
    return PolicyRollouts(cost, states, actions, far, far_out)


def far_states_figure(far, dt: float, rollouts, policy_label: str):
    """The distilled policy (top row) and the I2C controllers (bottom row) from each far
    initial state (one column each): the angle from upright against time, the cumulative
    cost in the legend (thesis Figs. 5.15/5.16 and 5.19/5.20). ``rollouts``: the output of
    :func:`far_rollouts`."""
    import matplotlib.pyplot as plt

    pol_cost, pol_states, ctrl_cost, ctrl_states = rollouts
    far = np.asarray(far)
    t = np.arange(pol_states.shape[1]) * dt
    fig, axes = plt.subplots(2, far.shape[0], figsize=(5.2 * far.shape[0], 6), squeeze=False)
    for j, x0 in enumerate(far):
        start = f"x0 = ({x0[0]:.2f}, {x0[1]:.2f})"
        ax = axes[0, j]
        ax.plot(t, np.abs(np.angle(np.exp(1j * pol_states[j, :, 0]))), "C3", lw=1.2)
        ax.set_title(f"{policy_label} from {start}: cost {pol_cost[j]:.1f}", fontsize=9)
        ax = axes[1, j]
        for i in range(ctrl_states.shape[1]):
            ax.plot(t, np.abs(np.angle(np.exp(1j * ctrl_states[j, i, :, 0]))), lw=0.8)
        ax.set_title(
            f"{ctrl_states.shape[1]} I2C controllers from {start}: cost "
            f"{ctrl_cost[j].min():.1f} to {ctrl_cost[j].max():.1f}",
            fontsize=9,
        )
    for ax in axes.ravel():
        ax.set(xlabel="t (s)", ylabel="|theta| from upright (rad)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def policy_fit_figure(p, problem, expert, pm, x0, expert_label: str, title: str):
    """Point-wise and roll-out fit of an SNGP policy on one episode of its expert (thesis
    Figs. 5.14 and 5.18): left, the expert's action along its own closed-loop episode from
    ``x0 [2]`` against the policy's predictive mean ±2σ at the same states; right, the
    policy's own roll-out from ``x0`` against the expert's (angle, velocity, action).
    ``pm``: a :class:`jmbrl.agents.sngp_policy.PolicyModel`."""
    import jax
    import jax.numpy as jnp

    from experiments.figures import Column, fit_figure, state_names
    from jmbrl.agents.sngp_policy import as_policy, predict_action

    @jax.jit
    def run(x0):
        _, xs_e, us_e = closed_loop(p, problem, expert, x0)
        mean, cov = jax.vmap(lambda x: predict_action(pm, x))(xs_e[:-1])
        _, xs_p, us_p = closed_loop(p, problem, as_policy(pm), x0)
        return xs_e, us_e, mean, jnp.sqrt(jnp.diagonal(cov, axis1=-2, axis2=-1)), xs_p, us_p

    xs_e, us_e, mean, std, xs_p, us_p = jax.tree.map(np.asarray, run(jnp.asarray(x0)))
    t = np.arange(us_e.shape[0]) * float(p.dt)
    point = Column(
        "point-wise: action at the expert's states",
        ["u (N m)"],
        t,
        us_e,
        mean,
        std,
        expert_label,
        "SNGP policy",
    )
    roll = Column(
        "roll-out from the same initial state",
        [*state_names(2), "u (N m)"],
        t,
        np.concatenate([xs_e[:-1], us_e], axis=-1),
        np.concatenate([xs_p[:-1], us_p], axis=-1),
        None,
        expert_label,
        "SNGP policy",
    )
    return fit_figure([point, roll], title)
