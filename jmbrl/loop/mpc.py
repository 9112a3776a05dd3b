"""Receding-horizon I2C: plan on a model, act for a few steps, re-plan from the reached state.

A plan on a learned model can aim for a swing-up the real system cannot follow (the model
over-estimates how much energy one pump adds); the time-varying controller then tracks a
trajectory that no longer exists. Re-planning every ``replan_every`` steps from the state the
*true* system reached, warm-started from the previous plan shifted by those steps, corrects
it (BENCHMARKS.md, "I2C on a learned model").

Each re-plan (of every initial state at once) and its segment of acting is one compiled call
(two programs: the cold first plan and the warm ones), the host between them: a Ctrl-C or
SIGTERM waits for one plan, not for the whole episode. ``run`` is called as it is (its pieces
are jitted; wrapping it in ``jax.jit`` would unroll the segments into one program).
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
    others warm-started).
    ok: ``[N, S]`` False where a plan lost positive definiteness (I2C's ``ok``): that
    segment acted with the previous plan's controller, shifted (the first plan: the zero
    controller), not with the failed plan's NaN."""

    trajectory: Trajectory
    returns: jax.Array
    success: jax.Array
    converged: jax.Array
    iterations: jax.Array
    ok: jax.Array


def shift_controller(ctrl, steps: int):
    """The controller ``steps`` later: time index ``t`` of the result is ``t + steps`` of
    ``ctrl`` (the last step repeated at the end). ``ctrl`` has a leading batch axis
    (``k [N, T, m]``)."""
    horizon = ctrl.k.shape[1]
    idx = jnp.minimum(jnp.arange(horizon) + steps, horizon - 1)
    return jax.tree.map(lambda a: a[:, idx], ctrl)


def make_receding_horizon(
    problem, config, env, episode: int, replan_every: int, step=None, on_plan=None
):
    """``run(x0 [N, n]) -> RecedingHorizonResult`` (host-level, its pieces compiled; see the
    module): I2C on ``problem`` (e.g. a learned
    model's mean dynamics) re-planned every ``replan_every`` of the ``episode`` steps, acting
    in ``step`` (default: ``env``'s true dynamics) with the env's reward and ``done``.

    Each plan spans ``config.horizon`` steps from the current state (a receding window);
    ``episode`` must be a multiple of ``replan_every``. ``on_plan(done, plans)``, if given,
    is called after each plan and its segment (e.g. a progress line).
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

    def kept(res, fallback):  # the plan's controller where it is ok, else the fallback's
        def pick(new, old):
            ok = res.ok.reshape(res.ok.shape + (1,) * (new.ndim - 1))
            return jnp.where(ok, new, old)

        return jax.tree.map(pick, res.controller, fallback)

    def first(x0):  # the cold plan and its segment: (carry, segment)
        res = solve(x0)
        ctrl = kept(res, jax.tree.map(jnp.zeros_like, res.controller))
        traj = act(ctrl, x0)
        carry = (traj.states[:, -1], shift_controller(ctrl, every))
        return carry, (traj, res.converged, res.iterations, res.ok)

    def segment(carry):  # a warm plan from the reached state and its segment
        x, previous = carry
        res = solve(x, None, previous)
        ctrl = kept(res, previous)
        traj = act(ctrl, x)
        nxt = (traj.states[:, -1], shift_controller(ctrl, every))
        return nxt, (traj, res.converged, res.iterations, res.ok)

    first, segment = jax.jit(first), jax.jit(segment)

    def run(x0) -> RecedingHorizonResult:
        x0 = jnp.asarray(x0)
        plans = episode // every
        carry, out = first(x0)
        outs = [out]
        for done in range(1, plans + 1):  # the host between two plans (a stop waits for one
            if on_plan is not None:  # plan, not for the episode)
                on_plan(done, plans)
            if done == plans:
                break
            carry, out = segment(carry)
            outs.append(out)
        acted = jax.tree.map(lambda *a: jnp.concatenate(a, axis=1), *(o[0] for o in outs))
        converged = jnp.stack([o[1] for o in outs], axis=1)
        iterations = jnp.stack([o[2] for o in outs], axis=1)
        ok = jnp.stack([o[3] for o in outs], axis=1)
        obs0 = jax.vmap(lambda s: env.observe(env.params, s))(x0)
        traj = acted._replace(
            states=jnp.concatenate([x0[:, None], acted.states], axis=1),
            observations=jnp.concatenate([obs0[:, None], acted.observations], axis=1),
        )
        returns = episode_returns(traj.rewards, traj.dones)
        return RecedingHorizonResult(
            traj, returns, env.success(traj.states, traj.dones), converged, iterations, ok
        )

    return run
