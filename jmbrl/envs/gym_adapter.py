"""gymnasium adapters: ``gymnasium.make("jmbrl/Qube-500-v0")`` and friends.

``import jmbrl`` registers:

* ``jmbrl/Pendulum-v0`` — the thesis pendulum (200 steps);
* ``jmbrl/GymPendulum-v1`` — gymnasium's ``Pendulum-v1`` parameter set (200 steps);
* ``jmbrl/Qube-100-v0``, ``jmbrl/Qube-250-v0``, ``jmbrl/Qube-500-v0`` — pass
  ``reward="modified"`` for the thesis's reward.

Each is a standard :class:`gymnasium.Env` over the same jitted step as the brax env, with
numpy float32 observations, a ``TimeLimit`` at the horizon and ``render_mode="rgb_array"``.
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

from jmbrl.envs import qube
from jmbrl.envs.base import FunctionalEnv
from jmbrl.envs.pendulum import PendulumEnv
from jmbrl.envs.registry import make
from jmbrl.envs.render import render_pendulum, render_qube

__all__ = ["JmbrlGymEnv", "register_envs"]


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
        params = self.env.params
        if isinstance(self.env, PendulumEnv):
            high = np.array([1.0, 1.0, _pendulum_speed_bound(params)], dtype=np.float32)
        else:
            # The original's declared bounds (not enforced, as there).
            high = np.array([1.0, 1.0, 1.0, 1.0, 30.0, 40.0], dtype=np.float32)
        act_max = self.env.action_bound
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(
            -act_max, act_max, shape=(self.env.action_size,), dtype=np.float32
        )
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
    """Register the ``jmbrl/...`` ids with gymnasium (idempotent)."""
    horizons = {"Pendulum-v0": 200, "GymPendulum-v1": 200}
    horizons.update({k: v[2] for k, v in qube.TIMINGS.items()})
    for env_id, horizon in horizons.items():
        gym_id = f"jmbrl/{env_id}"
        if gym_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=gym_id,
            entry_point="jmbrl.envs.gym_adapter:JmbrlGymEnv",
            max_episode_steps=horizon,
            kwargs={"env_id": env_id},
        )
