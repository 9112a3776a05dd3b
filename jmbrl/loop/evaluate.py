"""Returns and success of a state policy from fixed initial states, in the env or a model."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jmbrl.envs.rollout import Trajectory, episode_returns
from jmbrl.loop.collect import collect
from jmbrl.utils.checks import check_array

__all__ = ["Evaluation", "EvaluationKeys", "evaluate", "evaluation_keys", "initial_states"]


class Evaluation(NamedTuple):
    """Attributes:
    returns: ``[E]`` gym-style returns (nothing after the first ``done``);
    success: ``[E]`` bool, the env's :meth:`~jmbrl.envs.base.FunctionalEnv.success`;
    trajectory: the :class:`~jmbrl.envs.rollout.Trajectory` ``[E, ...]``."""

    returns: jax.Array
    success: jax.Array
    trajectory: Trajectory

    @property
    def finite(self) -> jax.Array:
        """``bool [E]``: the episode's return and roll-out (states, actions, rewards) are
        finite; ``False`` flags an episode whose policy (or model) returned NaN or inf, so
        its return and success mean nothing."""
        ok = jnp.isfinite(jnp.asarray(self.returns))
        return ok if self.trajectory is None else ok & self.trajectory.finite

    @property
    def costs(self) -> jax.Array:
        """``-returns`` (the pendulum's cumulative cost)."""
        return -self.returns

    def summary(self) -> dict:
        """``returns`` and ``upright`` (= success) per episode, ``mean_return``,
        ``std_return`` and ``n_upright``, and ``finite`` per episode with ``n_nonfinite``
        (:attr:`finite`) (numpy / Python numbers, for a metrics file)."""
        import numpy as np

        returns, ups = np.asarray(self.returns), np.asarray(self.success)
        finite = np.asarray(self.finite)
        return {
            "returns": returns,
            "mean_return": float(returns.mean()),
            "std_return": float(returns.std()),
            "upright": ups,
            "n_upright": int(ups.sum()),
            "finite": finite,
            "n_nonfinite": int((~finite).sum()),
        }


class EvaluationKeys(NamedTuple):
    """The keys of an evaluation (:func:`evaluation_keys`); unpacks as
    ``key_x0, key_rollouts``.

    Attributes:
        x0: the key of the initial states (:func:`initial_states`).
        rollouts: the key of the roll-outs (:func:`evaluate`).
    """

    x0: jax.Array
    rollouts: jax.Array


def evaluation_keys(seed: int) -> EvaluationKeys:
    """:class:`EvaluationKeys` ``(key_x0, key_rollouts)`` of an evaluation with ``seed``:
    every comparison made with the same seed starts from the same states and draws the same
    keys."""
    return EvaluationKeys(*jax.random.split(jax.random.key(seed)))


def initial_states(env, key: jax.Array, num: int) -> jax.Array:
    """``[num, n]`` draws from the env's initial-state distribution (``split(key, num)``)."""
    keys = jax.random.split(key, int(num))
    return jax.vmap(lambda k: env.sample_initial_state(env.params, k))(keys)


def evaluate(
    env, policy, x0, key: jax.Array | None = None, horizon: int | None = None, step=None
) -> Evaluation:
    """Roll ``policy`` out from every ``x0 [E, n]`` and score it.

    Args:
        env: the jmbrl env whose reward, ``done`` and success are used.
        policy: a state policy or a :class:`~jmbrl.loop.PerState` (one per initial state).
        x0: ``[E, n]`` initial states (the same for every comparison).
        key: roll-out key (default ``key(0)``; matters for stochastic policies and models).
        horizon: steps (default: the env's).
        step: model step (default: the true dynamics).

    Returns:
        :class:`Evaluation`; ``Evaluation.finite [E]`` is ``False`` for an episode where the
        policy (or model) returned NaN or inf.

    Raises:
        ValueError: ``x0`` that is not ``[E, n]`` or, when concrete, holds NaN or inf.
    """
    x0 = check_array(x0, "x0", who="evaluate", rank=2, floating=False)
    key = jax.random.key(0) if key is None else key
    _, traj = collect(env, policy, key, x0.shape[0], horizon, x0=x0, step=step)
    returns = episode_returns(traj.rewards, traj.dones)
    return Evaluation(returns, env.success(traj.states, traj.dones), traj)
