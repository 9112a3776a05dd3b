"""gymnasium adapters: ``gymnasium.make("jmbrl/Qube-500-v0")`` and friends.

``import jmbrl`` registers:

* ``jmbrl/Pendulum-v0`` — the thesis pendulum (200 steps);
* ``jmbrl/GymPendulum-v1`` — gymnasium's ``Pendulum-v1`` parameter set (200 steps);
* ``jmbrl/Qube-100-v0``, ``jmbrl/Qube-250-v0``, ``jmbrl/Qube-500-v0`` — pass
  ``reward="modified"`` for the thesis's reward.

Each is a standard :class:`gymnasium.Env` over the same jitted step as the brax env, with
numpy float32 observations, a ``TimeLimit`` at the horizon and ``render_mode="rgb_array"``.

Each id also has a native vector entry point, :class:`JmbrlVectorEnv`::

    envs = gymnasium.make_vec("jmbrl/Pendulum-v0", 64, vectorization_mode="vector_entry_point")

steps all copies in one jitted, vmapped call (gymnasium's ``next-step`` autoreset: the step
after an episode's end resets that copy and reports reward 0). The ``sync`` mode works too
(a Python loop over copies); the ``async`` mode needs
``vector_kwargs={"context": "spawn"}`` once JAX has run in the process, as forked children
of a process with JAX's threads hang.
This is the Python API boundary: a wrong action shape or a non-finite action raises a
``ValueError`` here instead of silently producing a NaN trajectory.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from jmbrl.envs.base import FunctionalEnv
from jmbrl.envs.pendulum import PendulumEnv
from jmbrl.envs.registry import make
from jmbrl.envs.render import render_pendulum, render_qube

__all__ = ["JmbrlGymEnv", "JmbrlVectorEnv", "register_envs"]


class JmbrlGymEnv(gymnasium.Env):
    """A :class:`gymnasium.Env` around a jmbrl :class:`~jmbrl.envs.base.FunctionalEnv`.

    Args:
        env_id: a :data:`jmbrl.envs.ENV_IDS` id, or ``None`` with ``env`` given.
        render_mode: ``None`` or ``"rgb_array"``.
        env: an already built env (overrides ``env_id``).
        **kwargs: forwarded to :func:`jmbrl.envs.make` (e.g. ``reward="modified"``).

    ``info`` carries ``"state"`` (the physical state after the step, float64 copy) and
    ``"u_applied"`` (the command that reached the system).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        env_id: str | None = "Pendulum-v0",
        render_mode: str | None = None,
        env: FunctionalEnv | None = None,
        **kwargs: Any,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = env if env is not None else make(env_id, **kwargs)
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=int(round(1.0 / self.env.dt)))
        self.observation_space, self.action_space = _spaces(self.env)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        del options
        key = jax.random.key(int(self.np_random.integers(0, 2**31 - 1)))
        self._state = self._reset(key)
        return self._obs(), self._info()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape == () and self.action_space.shape == (1,):
            action = action[None]
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape}, got {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action.tolist()}")
        if np.any(np.abs(action) > np.finfo(np.float32).max):
            raise ValueError(f"action {action.tolist()} does not fit in float32")
        # The new state is kept only once it is known to be finite: a failed step leaves the
        # environment where it was.
        state = self._step(self._state, jnp.asarray(action, jnp.float32))
        obs = np.asarray(state.obs, dtype=np.float32)
        if not np.all(np.isfinite(obs)):
            raise FloatingPointError(
                f"the simulation produced a non-finite state {np.asarray(state.pipeline_state)}"
            )
        reward = float(state.reward)
        if not math.isfinite(reward):
            raise FloatingPointError(
                f"action {action.tolist()} gives a non-finite reward ({reward}): the reward "
                "penalises the action itself, which overflows float32 this far outside the "
                f"action space [{self.action_space.low.tolist()}, "
                f"{self.action_space.high.tolist()}]"
            )
        self._state = state
        terminated = bool(state.done)
        return obs, reward, terminated, False, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        x = np.asarray(self._state.pipeline_state, dtype=np.float64)
        if isinstance(self.env, PendulumEnv):
            return render_pendulum(float(x[0]))
        return render_qube(float(x[0]), float(x[1]))

    def _obs(self) -> np.ndarray:
        return np.asarray(self._state.obs, dtype=np.float32)

    def _info(self) -> dict:
        return {
            "state": np.asarray(self._state.pipeline_state, dtype=np.float64),
            "u_applied": np.asarray(self._state.info["u_applied"], dtype=np.float64),
        }


def _spaces(env: FunctionalEnv) -> tuple[spaces.Box, spaces.Box]:
    """The observation and action spaces of one copy of ``env``."""
    if isinstance(env, PendulumEnv):
        high = np.array([1.0, 1.0, _pendulum_speed_bound(env.params)], dtype=np.float32)
    else:
        # The original's declared bounds (not enforced, as there).
        high = np.array([1.0, 1.0, 1.0, 1.0, 30.0, 40.0], dtype=np.float32)
    act_max = env.action_bound
    action = spaces.Box(-act_max, act_max, shape=(env.action_size,), dtype=np.float32)
    return spaces.Box(-high, high, dtype=np.float32), action


class JmbrlVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` copies of a jmbrl env stepped in one jitted, vmapped call.

    Args:
        num_envs: the number of copies.
        env_id: a :data:`jmbrl.envs.ENV_IDS` id.
        max_episode_steps: truncation (default: the env's horizon).
        **kwargs: forwarded to :func:`jmbrl.envs.make` (e.g. ``reward="modified"``).

    Autoreset is gymnasium's ``next-step`` mode: a copy that terminated or was truncated is
    reset by the next ``step`` (its action ignored, reward 0). Observations are float32
    ``[num_envs, o]``; ``info["state"]`` holds the physical states ``[num_envs, n]``.
    Actions must have shape ``[num_envs, m]`` and be finite (``ValueError`` otherwise).
    """

    metadata = {"render_modes": [], "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        env_id: str = "Pendulum-v0",
        max_episode_steps: int | None = None,
        **kwargs: Any,
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env = make(env_id, **kwargs)
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps or self.env.horizon)
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        env, limit = self.env, self.max_episode_steps

        def reset(key):
            return jax.vmap(env.reset)(jax.random.split(key, self.num_envs))

        def step(states, steps, pending, actions, key):
            stepped = jax.vmap(env.step)(states, actions)
            fresh = reset(key)

            def pick(new, old):
                mask = pending.reshape(pending.shape + (1,) * (new.ndim - 1))
                return jnp.where(mask, new, old)

            states = jax.tree.map(pick, fresh, stepped)
            steps = jnp.where(pending, 0, steps + 1)
            reward = jnp.where(pending, 0.0, stepped.reward)
            terminated = jnp.where(pending, False, stepped.done > 0)
            truncated = ~pending & ~terminated & (steps >= limit)
            return states, steps, reward, terminated, truncated

        self._reset, self._step = jax.jit(reset), jax.jit(step)
        self._states = self._steps = self._pending = self._key = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        del options
        self._key = jax.random.key(int(self.np_random.integers(0, 2**31 - 1)))
        self._key, key = jax.random.split(self._key)
        self._states = self._reset(key)
        self._steps = jnp.zeros(self.num_envs, jnp.int32)
        self._pending = jnp.zeros(self.num_envs, bool)
        return np.asarray(self._states.obs, dtype=np.float32), self._info()

    def step(self, actions):
        if self._states is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float32)
        want = (self.num_envs,) + self.single_action_space.shape
        if actions.shape != want:
            raise ValueError(f"actions must have shape {want}, got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions must be finite")
        self._key, key = jax.random.split(self._key)
        self._states, self._steps, reward, terminated, truncated = self._step(
            self._states, self._steps, self._pending, jnp.asarray(actions), key
        )
        self._pending = terminated | truncated
        return (
            np.asarray(self._states.obs, dtype=np.float32),
            np.asarray(reward, dtype=np.float64),
            np.asarray(terminated),
            np.asarray(truncated),
            self._info(),
        )

    def _info(self) -> dict:
        return {"state": np.asarray(self._states.pipeline_state, dtype=np.float64)}


def _pendulum_speed_bound(params) -> float:
    """A finite bound on |theta_dot|: the speed clip, or where damping beats the largest
    acceleration ``3g/(2l) + 3 u_max/(m l^2)`` (the velocity can never pass it)."""
    if np.isfinite(params.max_speed):
        return float(params.max_speed)
    max_acc = 1.5 * params.g / params.l + 3.0 * params.max_torque / (params.m * params.l**2)
    if params.damping > 0:
        return float(max_acc / params.damping)
    return float(np.finfo(np.float32).max)


def register_envs() -> None:
    """Register the ``jmbrl/...`` ids with gymnasium (idempotent; ``import jmbrl`` already
    did, see :func:`jmbrl.register_gym_ids`)."""
    from jmbrl import register_gym_ids

    register_gym_ids()
