"""Plots of roll-outs that every experiment shows (matplotlib, imported lazily)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_rollouts"]


def plot_rollouts(env, traj, title: str):
    """States, action and cumulative reward of ``E`` roll-outs ``traj`` (``states
    [E, T+1, n]``) of ``env`` (thesis Figs. 4.6-4.9).

    Panels: the pendulum's angle from upright (``env.angle_from_upright``); for a 2-state env
    (the pendulum) its velocity, otherwise (the Qube) the arm angle and the pendulum's
    velocity; the action with the env's bound dashed; the cumulative reward.
    """
    import matplotlib.pyplot as plt

    states = np.asarray(traj.states)
    t = np.arange(states.shape[1]) * float(env.dt)
    angle = np.asarray(env.angle_from_upright(env.params, np.moveaxis(states, -1, 0)))
    panels = [("angle from upright (rad)", np.abs(angle))]
    if env.state_size == 2:
        panels.append(("angular velocity (rad/s)", states[..., 1]))
    else:
        panels.append(("arm angle theta (rad)", states[..., 0]))
        panels.append(("pendulum velocity (rad/s)", states[..., 3]))
    panels.append(("action", np.asarray(traj.actions)[..., 0]))
    panels.append(("cumulative reward", np.cumsum(np.asarray(traj.rewards), axis=1)))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.2))
    for ax, (label, values) in zip(axes, panels, strict=True):
        tt = t if values.shape[1] == t.size else t[1:]
        for e in range(values.shape[0]):
            ax.plot(tt, values[e], lw=0.9)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
    for b in (-env.action_bound, env.action_bound):
        axes[-2].axhline(b, color="k", ls="--", lw=0.7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
