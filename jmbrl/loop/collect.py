"""Collecting transitions with any state policy, in the environment or in a learned model."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jmbrl.envs.rollout import Trajectory, rollout_model
from jmbrl.loop.policies import PerState, dithered
from jmbrl.loop.steps import env_step
from jmbrl.utils.checks import check_array

__all__ = ["Collected", "Transitions", "collect", "noise_sequence"]


class Transitions(NamedTuple):
    """Flat transitions ``x -> x'`` under ``u``, ``N`` of them.

    Attributes:
        states: ``[N, n]``; actions: ``[N, m]`` (the commands the policy gave, dither
        included); next_states: ``[N, n]``; rewards: ``[N]``; dones: ``[N]`` (0/1).
    """

    states: jax.Array
    actions: jax.Array
    next_states: jax.Array
    rewards: jax.Array
    dones: jax.Array

    @classmethod
    def from_trajectory(cls, traj: Trajectory) -> Transitions:
        """The transitions of a (batch of) time-major trajectories ``states [..., T+1, n]``."""
        n, m = traj.states.shape[-1], traj.actions.shape[-1]
        return cls(
            traj.states[..., :-1, :].reshape(-1, n),
            traj.actions.reshape(-1, m),
            traj.states[..., 1:, :].reshape(-1, n),
            traj.rewards.reshape(-1),
            traj.dones.reshape(-1),
        )


class Collected(NamedTuple):
    """What :func:`collect` returns; unpacks as ``transitions, trajectory``.

    Attributes:
        transitions: the flat :class:`Transitions` ``[E * T]`` (every step, ``done`` or not).
        trajectory: the :class:`~jmbrl.envs.rollout.Trajectory` ``[E, ...]`` of the
            episodes (``observations`` are ``env.observe`` of its states).
    """

    transitions: Transitions
    trajectory: Trajectory

    @property
    def finite(self) -> jax.Array:
        """``bool [E]``: the episode's states, actions and rewards are all finite
        (:attr:`Trajectory.finite <jmbrl.envs.rollout.Trajectory.finite>`); ``False``: the
        policy or the model returned NaN or inf, and its transitions are not data."""
        return self.trajectory.finite


def _check_noise(std, correlation) -> None:
    if not std >= 0:  # also NaN
        raise ValueError(f"noise std must be >= 0, got {std}")
    if not 0.0 <= correlation < 1.0:
        raise ValueError(f"noise correlation must be in [0, 1), got {correlation}")


def noise_sequence(key, horizon: int, action_dim: int, std: float, correlation: float = 0.0):
    """A stationary AR(1) (discrete Ornstein-Uhlenbeck) noise sequence ``[T, m]``.

    ``e_0 = std w_0``, ``e_t = c e_{t-1} + sqrt(1 - c^2) std w_t`` with ``w_t ~ N(0, I)``:
    every ``e_t`` has standard deviation ``std`` and ``corr(e_t, e_{t+k}) = c^k``. ``c = 0`` is
    white noise; ``c`` near 1 gives smooth actions that pump energy into a pendulum.
    """
    _check_noise(std, correlation)
    w = std * jax.random.normal(key, (int(horizon), int(action_dim)))
    if w.shape[0] == 1:  # a zero-length scan fails with jit disabled
        return w
    scale = jnp.sqrt(1.0 - correlation**2)

    def ar(e, w_t):
        e = correlation * e + scale * w_t
        return e, e

    _, rest = jax.lax.scan(ar, w[0], w[1:])
    return jnp.concatenate([w[:1], rest])


def collect(
    env,
    policy,
    key: jax.Array,
    episodes: int,
    horizon: int | None = None,
    *,
    x0: jax.Array | None = None,
    step=None,
    dither_std: float = 0.0,
    dither_correlation: float = 0.0,
) -> Collected:
    """Run ``episodes`` episodes of ``policy`` and return their transitions and trajectories.

    Args:
        env: a jmbrl env (its reward, ``done``, bound and initial states are used).
        policy: a state policy ``policy(key, x, t) -> u``, or a :class:`PerState` (one per
            episode; then ``x0`` is required).
        key: PRNG key. Episode ``e`` uses ``k_e = split(key, episodes)[e]``,
            ``key_noise, key_roll = split(k_e)``; its start (unless ``x0`` is given) is
            ``env.sample_initial_state(params, split(key_roll)[0])`` (so with no dither an
            episode is :func:`jmbrl.envs.rollout`'s with ``key_roll``), and the roll-out is
            :func:`jmbrl.envs.rollout_model` with ``key_roll``.
        episodes: ``E``; horizon: steps per episode (default: the env's).
        x0: optional ``[E, n]`` initial states.
        step: model step ``step(key, x, u) -> x'`` (default: the true dynamics,
            :func:`env_step`), e.g. :func:`jmbrl.loop.model_step` to collect in a model.
        dither_std, dither_correlation: additive :func:`noise_sequence` dither per episode;
            the dithered action is clipped to ``+-env.action_bound``.

    Returns:
        :class:`Collected` ``(Transitions [E * T], Trajectory [E, ...])``; the trajectory's
        ``observations`` are ``env.observe`` of its states; ``Collected.finite [E]`` is
        ``False`` for an episode where the policy (or model) returned NaN or inf.

    Raises:
        ValueError: ``x0`` of the wrong shape or, when concrete, with NaN or inf.

    A policy that is a closure is a constant of its roll-out, so each call compiles afresh
    (about a second for the pendulum): collect many episodes per call rather than few. A
    :class:`PerState` in the true system runs a program cached per env, settings and its
    ``make``, with its ``rows`` an argument. A policy that is a
    :class:`jax.tree_util.Partial` (e.g.
    :func:`jmbrl.agents.sngp_policy.as_policy`) in the true system is an argument of a
    program cached per env, horizon and dither: a new policy of the same function (the
    loop's next iteration) runs without compiling again.
    """
    episodes = int(episodes)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    horizon = int(env.horizon if horizon is None else horizon)
    default_step = step is None
    step = env_step(env) if step is None else step
    if isinstance(policy, PerState):
        if x0 is None:
            raise ValueError("a PerState policy needs x0, one initial state per policy")
        rows = policy.rows
        make = policy.make
    else:
        rows = None

        def make(_):
            return policy

    if x0 is not None:
        x0 = jnp.asarray(x0)
        if x0.shape != (episodes, env.state_size):
            raise ValueError(
                f"x0 must have shape ({episodes}, {env.state_size}), got {tuple(x0.shape)}"
            )
        check_array(x0, "x0", who="collect", floating=False)  # NaN or inf, when concrete
    if rows is not None and policy.size != episodes:
        raise ValueError(f"the PerState policy has {policy.size} rows for {episodes} episodes")
    _check_noise(dither_std, dither_correlation)

    keys = jax.random.split(key, episodes)
    settings = (int(horizon), float(dither_std), float(dither_correlation))
    if rows is None and default_step and isinstance(policy, jax.tree_util.Partial):
        # the policy is an argument of a program cached per env and settings: a new
        # iteration's policy of the same function runs without compiling again
        traj = _cached_program(env, *settings)(keys, x0, policy)
    elif rows is not None and default_step:
        # per-state policies: their rows are an argument of a program cached per env,
        # settings and ``make`` (the loop's controllers compile once per run)
        traj = _cached_per_state(env, make, *settings)(keys, x0, rows)
    else:  # a closure: its values are constants of a program compiled for this call
        one = _episode(env, make, step, *settings)
        traj = jax.jit(jax.vmap(one))(keys, x0, rows)
    return Collected(Transitions.from_trajectory(traj), traj)


def _episode(env, make, step, horizon: int, dither_std: float, dither_correlation: float):
    """``one(key, start | None, row) -> Trajectory``: one episode of :func:`collect`."""

    def one(k, start, row):
        key_noise, key_roll = jax.random.split(k)
        if start is None:
            start = env.sample_initial_state(env.params, jax.random.split(key_roll)[0])
        pol = make(row)
        if dither_std > 0:
            noise = noise_sequence(
                key_noise, horizon, env.action_size, dither_std, dither_correlation
            )
            pol = dithered(pol, noise.astype(start.dtype), env.action_bound)
        return rollout_model(
            step,
            pol,
            start,
            key_roll,
            horizon,
            reward=lambda x, u: env.reward(env.params, x, u),
            terminated=lambda x: env.terminated(env.params, x),
            observe=lambda x: env.observe(env.params, x),
        )

    return one


@functools.lru_cache(maxsize=64)
def _cached_per_state(env, make, horizon: int, dither_std: float, dither_correlation: float):
    """``program(keys [E], x0 [E, n], rows) -> Trajectory``: :func:`collect`'s episodes of a
    :class:`PerState` in the true system, compiled once per env, ``make`` and settings."""
    return jax.jit(
        jax.vmap(_episode(env, make, env_step(env), horizon, dither_std, dither_correlation))
    )


@functools.lru_cache(maxsize=64)
def _cached_program(env, horizon: int, dither_std: float, dither_correlation: float):
    """``program(keys [E], x0 [E, n] | None, policy) -> Trajectory``: :func:`collect`'s
    episodes in the true system with ``policy`` (a :class:`jax.tree_util.Partial`) an
    argument, compiled once per env, settings and policy function (jit's own cache)."""
    step = env_step(env)

    def program(keys, x0, policy):
        one = _episode(env, lambda _: policy, step, horizon, dither_std, dither_correlation)
        return jax.vmap(one)(keys, x0, None)

    return jax.jit(program)
