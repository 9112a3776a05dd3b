"""Pieces shared by the pendulum experiments: the I2C problem, closed-loop costs, encodings."""

from __future__ import annotations

import functools


def pendulum_problem():
    """``(params, Problem)`` of the thesis pendulum with its true dynamics and bounds +-2."""
    from jmbrl.control import Problem
    from jmbrl.envs import pendulum

    p = pendulum.thesis_params()
    bound = float(p.max_torque)
    return p, Problem(
        functools.partial(pendulum.dynamics, p),
        functools.partial(pendulum.cost, p),
        state_dim=2,
        action_dim=1,
        action_low=-bound,
        action_high=bound,
    )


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

    t = np.arange(states.shape[1]) * dt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for i in range(states.shape[0]):
        axes[0].plot(t, np.angle(np.exp(1j * states[i, :, 0])), lw=1)
        axes[1].plot(t[:-1], actions[i, :, 0], lw=1)
    axes[0].set_title(f"theta (0 = upright), {title}")
    axes[1].set_title("u")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
