"""gymnasium adapters: ``gymnasium.make("jmbrl/Qube-500-v0")`` and friends.

``import jmbrl`` registers:

* ``jmbrl/Pendulum-v0`` — the thesis pendulum (200 steps);
* ``jmbrl/GymPendulum-v1`` — gymnasium's ``Pendulum-v1`` parameter set (200 steps);
* ``jmbrl/Qube-100-v0``, ``jmbrl/Qube-250-v0``, ``jmbrl/Qube-500-v0`` — pass
  ``reward="modified"`` for the thesis's reward;

and :func:`jmbrl.envs.register` registers ``jmbrl/<id>`` for every other env. The spaces and
frames are the env's own: ``observation_bounds`` (the observation ``Box``), ``action_bound``
and ``action_size`` (the action ``Box``) and ``render_frame`` (``render()``); an env without
them gets a ``NotImplementedError`` (``ValueError`` for ``render_mode="rgb_array"``) naming
what to define.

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

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from jax.flatten_util import ravel_pytree

from jmbrl.envs.base import FunctionalEnv
from jmbrl.envs.registry import make

__all__ = ["JmbrlGymEnv", "JmbrlVectorEnv", "register_envs"]


class JmbrlGymEnv(gymnasium.Env):
    """A :class:`gymnasium.Env` around a jmbrl :class:`~jmbrl.envs.base.FunctionalEnv`.

    One environment, stepped one call at a time from Python (a gymnasium user's loop, or a
    library such as Stable-Baselines3). **For many environments use the vector env**, which
    steps all copies in one compiled call (thousands of times the steps per second)::

        envs = gymnasium.make_vec("jmbrl/Pendulum-v0", 64,
                                  vectorization_mode="vector_entry_point")

    and for training in JAX use the brax env itself (``jmbrl.envs.make``) under ``vmap``.

    Args:
        env_id: a :data:`jmbrl.envs.ENV_IDS` id, or ``None`` with ``env`` given.
        render_mode: ``None`` or ``"rgb_array"``.
        env: an already built env (overrides ``env_id``).
        **kwargs: forwarded to :func:`jmbrl.envs.make` (e.g. ``reward="modified"``).

    ``info`` carries ``"state"`` (the physical state after the step, float64 copy) and
    ``"u_applied"`` (the command that reached the system).

    Speed: the brax ``State`` is kept as one flat vector (``jax.flatten_util.ravel_pytree``)
    and each ``step`` is one call of a compiled ``vector, action -> next vector`` (the env's
    own ``step`` between an unravel and a ravel), read back as one numpy array. So the
    per-step cost is one dispatch instead of a pytree's flattening and a host copy per
    field: about 10x the steps/s of ``jit(env.step)`` on the ``State``, and 0.65-1x
    gymnasium's own numpy ``Pendulum-v1`` (BENCHMARKS.md, environments).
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
        if render_mode == "rgb_array" and not getattr(self.env, "can_render", False):
            raise ValueError(
                f"{type(self.env).__name__} does not render (render_mode='rgb_array' needs "
                "its render_frame(x) -> uint8 [H, W, 3]); use render_mode=None"
            )
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=int(round(1.0 / self.env.dt)))
        self.observation_space, self.action_space = _spaces(self.env)
        self._reset, self._step, self._unravel, self._fields = _packed_env(self.env)
        self._vec = None  # the State as one flat jax vector
        self._host = None  # the same as a numpy array (read-only view)

    @property
    def _state(self):
        """The brax ``State`` (rebuilt from the flat vector; ``None`` before ``reset``)."""
        return None if self._vec is None else self._unravel(self._vec[:-1])

    @_state.setter
    def _state(self, state) -> None:
        if state is None:
            self._set_vec(None)
            return
        flat = ravel_pytree(state)[0]
        self._set_vec(jnp.append(flat, jnp.all(jnp.isfinite(flat)).astype(flat.dtype)))

    def _set_vec(self, vec) -> None:
        self._vec = vec
        self._host = None if vec is None else np.asarray(vec)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        del options
        key = jax.random.key(int(self.np_random.integers(0, 2**31 - 1)))
        self._set_vec(self._reset(key))
        return self._obs(), self._info()

    def step(self, action):
        if self._vec is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape == () and self.action_space.shape == (1,):
            action = action[None]
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape}, got {action.shape}"
            )
        # -max <= u <= max is False for NaN and +-inf too
        if not all(-_F32_MAX <= v <= _F32_MAX for v in action.tolist()):
            if not np.isfinite(action).all():
                raise ValueError(f"action must be finite, got {action.tolist()}")
            raise ValueError(f"action {action.tolist()} does not fit in float32")
        # Python floats (rounded to float32, the action space's dtype) are the cheapest
        # arguments of a jitted call (no array to transfer).
        u = tuple(action.astype(np.float32).tolist())
        # The new state is kept only once it is known to be finite: a failed step leaves the
        # environment where it was.
        vec = self._step(self._vec, u)
        host = np.asarray(vec)
        f = self._fields
        if not host[-1]:  # the step's own all-finite flag
            if not np.isfinite(host[f["obs"]]).all():
                raise FloatingPointError(
                    f"the simulation produced a non-finite state {host[f['pipeline_state']]}"
                )
            if not np.isfinite(host[f["reward"]]):
                raise FloatingPointError(
                    f"action {action.tolist()} gives a non-finite reward "
                    f"({float(host[f['reward']])}): the reward penalises the action itself, "
                    "which overflows float32 this far outside the action space "
                    f"[{self.action_space.low.tolist()}, {self.action_space.high.tolist()}]"
                )
        self._vec, self._host = vec, host
        obs = host[f["obs"]].astype(np.float32)
        return obs, float(host[f["reward"]]), bool(host[f["done"]]), False, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._vec is None:
            raise RuntimeError("call reset() before render()")
        return self.env.render_frame(self._host[self._fields["pipeline_state"]].astype(np.float64))

    def _obs(self) -> np.ndarray:
        return self._host[self._fields["obs"]].astype(np.float32)

    def _info(self) -> dict:
        f = self._fields
        return {
            "state": self._host[f["pipeline_state"]].astype(np.float64),
            "u_applied": self._host[f["u_applied"]].astype(np.float64),
        }


_F32_MAX = float(np.finfo(np.float32).max)


def _packed_env(env: FunctionalEnv):
    """The env's reset and step on its ``State`` raveled into one flat vector.

    Returns ``(reset, step, unravel, fields)``: ``reset(key) -> vec`` and ``step(vec, u) ->
    vec`` (both jitted; ``u`` a tuple of ``action_size`` numbers), ``unravel(vec) ->
    State``, and ``fields``, where each of ``pipeline_state``, ``obs``, ``u_applied``
    (slices) and ``reward``, ``done`` (indices) lies in ``vec``. ``vec`` is the raveled
    ``State`` followed by one flag, 1 when all of it is finite (read without scanning the
    vector in numpy). ``step`` raises ``ValueError`` at trace time if ``env.step`` returns
    a ``State`` of another structure than ``env.reset`` (its layout would not match).
    """
    template = jax.eval_shape(env.reset, jax.random.key(0))
    zeros = jax.tree.map(lambda a: np.zeros(a.shape, a.dtype), template)
    flat, unravel = ravel_pytree(zeros)
    treedef = jax.tree.structure(template)

    def pack(state):
        flat = ravel_pytree(state)[0]
        return jnp.append(flat, jnp.all(jnp.isfinite(flat)).astype(flat.dtype))

    def reset(key):
        return pack(env.reset(key))

    def step(vec, u):
        state = unravel(vec[:-1])
        action = jnp.stack([jnp.asarray(v, state.pipeline_state.dtype) for v in u])
        nxt = env.step(state, action)
        if jax.tree.structure(nxt) != treedef:
            raise ValueError(
                f"{type(env).__name__}.step returns a State of another structure than reset "
                f"({jax.tree.structure(nxt)} vs {treedef})"
            )
        return pack(nxt)

    # Where each field lies: unravel the positions 0, 1, 2, ... (exact in float32 below 2**24).
    where = unravel(np.arange(flat.size).astype(flat.dtype))
    fields = {}
    for name, leaf in (
        ("pipeline_state", where.pipeline_state),
        ("obs", where.obs),
        ("u_applied", where.info["u_applied"]),
        ("reward", where.reward),
        ("done", where.done),
    ):
        index = np.asarray(leaf, dtype=np.int64).ravel()
        if leaf.ndim == 0:
            fields[name] = int(index[0])
        else:
            fields[name] = slice(int(index[0]), int(index[-1]) + 1)
    return jax.jit(reset), jax.jit(step), unravel, fields


def _spaces(env: FunctionalEnv) -> tuple[spaces.Box, spaces.Box]:
    """The observation and action spaces of one copy of ``env``: its
    ``observation_bounds`` and ``+-action_bound`` (``NotImplementedError`` naming what the
    env lacks)."""
    low, high = (np.asarray(b, dtype=np.float32) for b in env.observation_bounds)
    want = (env.observation_size,)
    if low.shape != want or high.shape != want:
        raise ValueError(
            f"{type(env).__name__}.observation_bounds must be two arrays of shape {want} "
            f"(observation_size), got {low.shape} and {high.shape}"
        )
    act_max = env.action_bound
    action = spaces.Box(-act_max, act_max, shape=(env.action_size,), dtype=np.float32)
    return spaces.Box(low, high, dtype=np.float32), action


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


def register_envs() -> None:
    """Register the ``jmbrl/...`` ids with gymnasium (idempotent; ``import jmbrl`` already
    did, see :func:`jmbrl.register_gym_ids`)."""
    from jmbrl import register_gym_ids

    register_gym_ids()
