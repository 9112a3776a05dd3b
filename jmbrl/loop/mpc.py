"""Receding-horizon I2C: plan on a model, act for a few steps, re-plan from the reached state.

A plan on a learned model can aim for a swing-up the real system cannot follow (the model
over-estimates how much energy one pump adds); the time-varying controller then tracks a
trajectory that no longer exists. Re-planning every ``replan_every`` steps from the state the
*true* system reached, warm-started from the previous plan shifted by those steps, corrects
it (BENCHMARKS.md, "I2C on a learned model").

The whole episode (every re-plan of every initial state) is one ``lax.scan`` over segments, so
``jax.jit`` compiles it into one program.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jmbrl.envs.rollout import Trajectory, episode_returns, rollout_model
from jmbrl.loop.steps import env_step

__all__ = ["RecedingHorizonResult", "make_receding_horizon", "shift_controller"]


class RecedingHorizonResult(NamedTuple):
    """Attributes:
    trajectory: the acted :class:`Trajectory` ``[N, ...]`` (``states [N, T+1, n]``).
    returns: ``[N]`` gym-style returns; success: ``[N]`` the env's success.
    converged, iterations: ``[N, S]`` of each of the ``S`` plans (the first cold, the
    others warm-started)."""

    trajectory: Trajectory
    returns: jax.Array
    success: jax.Array
    converged: jax.Array
    iterations: jax.Array


def shift_controller(ctrl, steps: int):
    """The controller ``steps`` later: time index ``t`` of the result is ``t + steps`` of
    ``ctrl`` (the last step repeated at the end). ``ctrl`` has a leading batch axis
    (``k [N, T, m]``)."""
    horizon = ctrl.k.shape[1]
    idx = jnp.minimum(jnp.arange(horizon) + steps, horizon - 1)
    return jax.tree.map(lambda a: a[:, idx], ctrl)


def make_receding_horizon(problem, config, env, episode: int, replan_every: int, step=None):
    """``run(x0 [N, n]) -> RecedingHorizonResult``: I2C on ``problem`` (e.g. a learned
    model's mean dynamics) re-planned every ``replan_every`` of the ``episode`` steps, acting
    in ``step`` (default: ``env``'s true dynamics) with the env's reward and ``done``.

    Each plan spans ``config.horizon`` steps from the current state (a receding window);
    ``episode`` must be a multiple of ``replan_every``.
    """
    from jmbrl.control import make_i2c

    episode, every = int(episode), int(replan_every)
    if every < 1 or episode % every:
        raise ValueError(
            f"replan_every must be >= 1 and divide the episode ({episode}), got {replan_every}"
        )
    if every > config.horizon:
        raise ValueError(f"replan_every ({every}) exceeds the planning horizon {config.horizon}")
    solve = make_i2c(problem, config)
    step = env_step(env) if step is None else step

    def act(ctrl, x):  # [N] controllers from [N, n] states, `every` steps in the system
        def one(c, xi):
            return rollout_model(
                step,
                c.as_policy(),
                xi,
                jax.random.key(0),
                every,
                reward=lambda s, u: env.reward(env.params, s, u),
                terminated=lambda s: env.terminated(env.params, s),
                observe=lambda s: env.observe(env.params, s),
                initial=False,
            )

        return jax.vmap(one)(ctrl, x)

    def run(x0) -> RecedingHorizonResult:
        x0 = jnp.asarray(x0)
        first = solve(x0)
        seg0 = act(first.controller, x0)

        def segment(carry, _):
            x, ctrl = carry
            res = solve(x, None, ctrl)
            traj = act(res.controller, x)
            nxt = (traj.states[:, -1], shift_controller(res.controller, every))
            return nxt, (traj, res.converged, res.iterations)

        carry0 = (seg0.states[:, -1], shift_controller(first.controller, every))
        segments = episode // every - 1
        if segments:
            _, (trajs, conv, iters) = jax.lax.scan(segment, carry0, None, length=segments)

            # [S-1, N, every, ...] -> [N, (S-1) * every, ...]
            def flat(a):
                a = jnp.moveaxis(a, 0, 1)
                return a.reshape(a.shape[0], -1, *a.shape[3:])

            rest = jax.tree.map(flat, trajs)
            acted = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), seg0, rest)
            converged = jnp.concatenate([first.converged[:, None], conv.T], axis=1)
            iterations = jnp.concatenate([first.iterations[:, None], iters.T], axis=1)
        else:
            acted, converged, iterations = seg0, first.converged[:, None], first.iterations[:, None]
        obs0 = jax.vmap(lambda s: env.observe(env.params, s))(x0)
        traj = acted._replace(
            states=jnp.concatenate([x0[:, None], acted.states], axis=1),
            observations=jnp.concatenate([obs0[:, None], acted.observations], axis=1),
        )
        returns = episode_returns(traj.rewards, traj.dones)
        return RecedingHorizonResult(
            traj, returns, env.success(traj.states, traj.dones), converged, iterations
        )

    return run
