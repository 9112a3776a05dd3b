"""The SAC expert: brax's SAC algorithm for the jmbrl environments.

Training runs in :mod:`jmbrl.agents.sac_train`, a loop around brax's networks, losses,
replay buffer and acting (jax 0.9.2 and brax 0.14.2, see ``docs/dependencies.md`` §8). It
follows brax's ``sac.train`` key for key, and its whole state can be saved and resumed. This
module adds what the project needs around it::

    env = jmbrl.envs.make("Pendulum-v0")
    make_policy, params, metrics = train_sac(env, SACConfig(num_timesteps=20_000))
    policy = make_policy(params)                  # deterministic: tanh of the mean
    traj = rollout(env, policy, jax.random.PRNGKey(0), 200)
    save_policy("runs/x/policy", params, config, env, env_id="Pendulum-v0")
    make_policy, params, info = load_policy("runs/x/policy", env=env)

* :class:`SACConfig` — the thesis's settings (§4.1.3: actor and two critics with two hidden
  layers of 64 units, learning rate 3e-4, tau 0.005, replay 500 000 pre-filled with 3000 steps,
  batch 256, one gradient step per environment step, gamma 0.99).
* Actions: brax's tanh-Gaussian policy acts in ``[-1, 1]``; the environment sees
  ``action * action_scale(env)`` (pendulum ``max_torque``, Qube ``act_max``), so the policies
  returned here emit physical actions.
* :func:`make_policy` builds ``policy(key, obs, t) -> action [m]`` for
  :func:`jmbrl.envs.rollout.rollout` (deterministic or stochastic).
* :func:`save_policy` / :func:`load_policy` — flax msgpack of the policy params (and the
  observation normaliser) plus ``policy.json`` with the config, written atomically; a missing
  or mismatched checkpoint raises ``FileNotFoundError`` / ``ValueError`` saying what is wrong.
  ``policy.json`` also records the SHA-256 of ``params.msgpack`` (``params_sha256``), checked
  on load; a spec without it (older checkpoints) loads unverified.

How this SAC differs from the thesis's (mushroom-rl), and whether it matters:

* brax's defaults of the entropy temperature: Adam with learning rate 3e-4 and
  initial ``alpha = 1`` (the thesis used ``lr_alpha = 5e-5`` on Qube-500, 3e-4 on the
  committed Qube-100 agent), and the target entropy is ``-0.5 * action_size`` (mushroom-rl
  and SB3: ``-action_size``). On the pendulum and on Qube-100 the brax defaults solve the
  task; on Qube-500 (3000-step episodes) alpha collapses to about 0.006 and the agent does
  not swing up in 480 000 steps, while the thesis's ``5e-5`` and ``-1`` swing up and hold in
  10/10 evaluation episodes (``qube-sac``'s defaults). So it matters, and :class:`SACConfig`
  has ``alpha_learning_rate`` and
  ``target_entropy`` (brax's trainer builds its alpha optimiser with the fixed 3e-4, one
  reason for the loop of :mod:`jmbrl.agents.sac_train`).
* Actor and critics share one learning rate (the thesis used 3e-4 for both: no difference).
* The replay pre-fill (``min_replay_size``) is collected with the initial, untrained policy,
  as mushroom-rl's ``initial_replay_size``; mushroom's separate ``warmup_transitions`` (no
  updates before 3000 transitions) is the same thing here.
* brax masks the TD error of time-limit truncations (no bootstrapping error at the episode
  cut); mushroom-rl bootstrapped through them. This can only help.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.utils.io import (
    atomic_write_bytes,
    atomic_write_json,
    checksum_mismatch,
    read_spec,
    sha256_hex,
)
from jmbrl.utils.quiet import import_mjx

import_mjx()  # before brax: mujoco.mjx prints a warp notice (jmbrl.utils.quiet)
from brax.envs.base import Env, State, Wrapper  # noqa: E402
from brax.training.acme import running_statistics, specs  # noqa: E402
from brax.training.agents.sac import networks as sac_networks  # noqa: E402

__all__ = [
    "PARAMS_FILE",
    "SPEC_FILE",
    "SACConfig",
    "ScaledActionWrapper",
    "action_distribution",
    "action_scale",
    "init_params",
    "load_policy",
    "make_networks",
    "make_policy",
    "policy_factory",
    "save_policy",
    "train_sac",
]

#: brax's fixed Adam step size of log(alpha) (brax/training/agents/sac/train.py).
BRAX_ALPHA_LR = 3e-4
PARAMS_FILE = "params.msgpack"
SPEC_FILE = "policy.json"
_FORMAT = "jmbrl-sac-policy"
_VERSION = 1

Policy = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
#: ``(normalizer_params, policy_params)``, brax's inference params.
Params = tuple[Any, Any]


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Settings of :func:`train_sac` (defaults: the thesis's Qube-500 agent, §4.1.3).

    Attributes:
        num_timesteps: environment steps (thesis: 240 epochs x 2000).
        episode_length: episode length / horizon in steps (0: the env's horizon).
        hidden_layer_sizes: hidden units of actor and critics.
        learning_rate: Adam learning rate of actor and critics.
        tau: soft target update coefficient.
        discounting: discount factor gamma.
        batch_size: minibatch size of each gradient step.
        min_replay_size: replay pre-fill before training (initial policy).
        max_replay_size: replay buffer capacity.
        num_envs: parallel environments (env steps per training step).
        grad_updates_per_step: gradient steps per training step.
        reward_scaling: reward multiplier in the critic target.
        normalize_observations: running mean/std observation normaliser.
        num_evals: evaluations during training (the learning curve points).
        num_eval_envs: episodes per evaluation.
        deterministic_eval: evaluate the deterministic policy.
        seed: PRNG seed.
        alpha_learning_rate: Adam step size of log(alpha) (brax: 3e-4; thesis Qube-500: 5e-5).
        target_entropy: entropy target of alpha (nan: brax's -0.5 * action size; SB3: -action size).
    """

    num_timesteps: int = 480_000
    episode_length: int = 0
    hidden_layer_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4
    tau: float = 0.005
    discounting: float = 0.99
    batch_size: int = 256
    min_replay_size: int = 3000
    max_replay_size: int = 500_000
    num_envs: int = 1
    grad_updates_per_step: int = 1
    reward_scaling: float = 1.0
    normalize_observations: bool = False
    num_evals: int = 20
    num_eval_envs: int = 10
    deterministic_eval: bool = True
    seed: int = 0
    alpha_learning_rate: float = BRAX_ALPHA_LR
    target_entropy: float = math.nan

    def validate(self) -> None:
        for key in (
            "num_timesteps",
            "batch_size",
            "max_replay_size",
            "num_envs",
            "grad_updates_per_step",
            "num_eval_envs",
        ):
            if getattr(self, key) < 1:
                raise ValueError(f"SACConfig.{key} must be >= 1, got {getattr(self, key)}")
        if self.episode_length < 0:
            raise ValueError(f"SACConfig.episode_length must be >= 0, got {self.episode_length}")
        if self.num_evals < 2:
            raise ValueError(
                f"SACConfig.num_evals must be >= 2 (initial + final), got {self.num_evals}"
            )
        if not 0 <= self.min_replay_size < self.num_timesteps:
            raise ValueError(
                "SACConfig.min_replay_size must be in [0, num_timesteps), got "
                f"{self.min_replay_size} with num_timesteps {self.num_timesteps} (no training "
                "would happen)"
            )
        if not self.hidden_layer_sizes or min(self.hidden_layer_sizes) < 1:
            raise ValueError(
                f"SACConfig.hidden_layer_sizes must be positive, got {self.hidden_layer_sizes}"
            )
        for key in ("learning_rate", "tau", "discounting", "reward_scaling"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SACConfig.{key} must be finite and > 0, got {value}")
        if not (math.isfinite(self.alpha_learning_rate) and self.alpha_learning_rate >= 0):
            raise ValueError(
                "SACConfig.alpha_learning_rate must be finite and >= 0, got "
                f"{self.alpha_learning_rate}"
            )
        if math.isinf(self.target_entropy):
            raise ValueError(
                f"SACConfig.target_entropy must be finite or nan, got {self.target_entropy}"
            )
        if self.tau > 1 or self.discounting > 1:
            raise ValueError(
                f"SACConfig.tau and discounting must be <= 1, got {self.tau}, {self.discounting}"
            )


# ------------------------------------------------------------------------------ actions
def action_scale(env: Env) -> float:
    """The physical action bound of a jmbrl env (``env.action_bound``; brax wrappers are
    looked through via ``unwrapped``)."""
    env = getattr(env, "unwrapped", env)
    try:
        return float(env.action_bound)
    except (AttributeError, NotImplementedError):
        raise ValueError(
            f"cannot tell the action bound of {type(env).__name__}; pass action_scale= explicitly"
        ) from None


class ScaledActionWrapper(Wrapper):
    """Maps the agent's ``[-1, 1]`` actions to ``[-scale, scale]`` before the env's step."""

    def __init__(self, env: Env, scale: float):
        super().__init__(env)
        self.scale = float(scale)

    def step(self, state: State, action: jax.Array) -> State:
        return self.env.step(state, action * self.scale)


# ----------------------------------------------------------------------------- networks
def make_networks(config: SACConfig, observation_size: int, action_size: int):
    """brax ``SACNetworks`` with ``config.hidden_layer_sizes`` (ReLU, tanh-Gaussian actor)."""
    preprocess = running_statistics.normalize if config.normalize_observations else _identity
    return sac_networks.make_sac_networks(
        observation_size=observation_size,
        action_size=action_size,
        preprocess_observations_fn=preprocess,
        hidden_layer_sizes=tuple(config.hidden_layer_sizes),
    )


def _identity(x, y):
    del y
    return x


def init_params(
    config: SACConfig, observation_size: int, action_size: int, key: jax.Array | None = None
) -> Params:
    """Freshly initialised ``(normalizer_params, policy_params)`` (the checkpoint template)."""
    key = jax.random.PRNGKey(config.seed) if key is None else key
    networks = make_networks(config, observation_size, action_size)
    normalizer = running_statistics.init_state(
        specs.Array((observation_size,), jnp.dtype("float32"))
    )
    return normalizer, networks.policy_network.init(key)


def policy_factory(
    config: SACConfig, observation_size: int, action_size: int, scale: float
) -> Callable[..., Policy]:
    """``make_policy(params, deterministic=True) -> policy(key, obs, t) -> action [m]``."""
    networks = make_networks(config, observation_size, action_size)
    dist = networks.parametric_action_distribution

    def make(params: Params, deterministic: bool = True) -> Policy:
        normalizer_params, policy_params = params

        def policy(key, obs, t):
            del t
            logits = networks.policy_network.apply(normalizer_params, policy_params, obs)
            unit = dist.mode(logits) if deterministic else dist.sample(logits, key)
            return (unit * scale).astype(obs.dtype)

        return policy

    return make


def action_distribution(spec: dict[str, Any], params: Params, obs: jax.Array):
    """The policy's action distribution at ``obs [o]`` (or ``[..., o]``) in physical units,
    as a distrax distribution to sample, score and take KLs with::

        make, params, spec = load_policy("runs/pendulum-sac/<ts>/policy")
        dist = action_distribution(spec, params, obs)
        u = dist.sample(seed=key); dist.log_prob(u); dist.kl_divergence(other)

    It is ``scale * tanh(z)`` with ``z ~ N(loc, diag(std^2))`` and brax's ``loc, std`` of
    the actor (``std = softplus(.) + 0.001``): ``distrax.Transformed`` of a
    ``MultivariateNormalDiag`` by ``ScalarAffine(0, scale) . Tanh`` (event shape ``[m]``).
    Training keeps brax's own distribution, which scores the pre-tanh value and so avoids
    the tanh's saturation; here ``log_prob`` of an action at the bound is ``-inf``.

    Args:
        spec: the checkpoint's spec (:func:`load_policy`), or a dict with ``config``
            (:class:`SACConfig`), ``observation_size``, ``action_size``, ``action_scale``.
        params: ``(normalizer_params, policy_params)``.
    """
    import distrax  # lazy: a few seconds of tensorflow-probability's substrate

    config, scale = spec["config"], float(spec["action_scale"])
    networks = make_networks(config, int(spec["observation_size"]), int(spec["action_size"]))
    logits = networks.policy_network.apply(*params, jnp.asarray(obs))
    base = networks.parametric_action_distribution.create_dist(logits)  # brax's loc and std
    bijector = distrax.Chain(
        [distrax.Block(distrax.ScalarAffine(0.0, scale), 1), distrax.Block(distrax.Tanh(), 1)]
    )
    return distrax.Transformed(distrax.MultivariateNormalDiag(base.loc, base.scale), bijector)


def make_policy(
    params: Params,
    config: SACConfig,
    observation_size: int,
    action_size: int,
    scale: float,
    deterministic: bool = True,
) -> Policy:
    """A pure policy ``policy(key, obs [o], t) -> action [m]`` in physical units.

    Deterministic: ``scale * tanh(mean)``; stochastic: ``scale * tanh(mean + std * eps)``
    with ``eps`` drawn from ``key``. Unbatched; ``vmap`` it (or the roll-out) for batches.
    """
    return policy_factory(config, observation_size, action_size, scale)(params, deterministic)


# ----------------------------------------------------------------------------- training
def train_sac(
    env: Env,
    config: SACConfig,
    progress: Callable[[int, dict[str, float]], None] | None = None,
    scale: float | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume_from: str | os.PathLike | None = None,
) -> tuple[Callable[..., Policy], Params, dict[str, Any]]:
    """Train SAC on ``env`` (:func:`jmbrl.agents.sac_train.train`, brax's algorithm).

    Args:
        env: an unwrapped jmbrl (brax) ``Env``; the episode, vmap and auto-reset wrappers
            are added.
        config: :class:`SACConfig` (validated here).
        progress: called after every evaluation as ``progress(env_steps, metrics)`` with
            brax's metrics as floats (``eval/episode_reward``, ``training/critic_loss``, ...).
            An exception raised in it stops training and propagates.
        scale: the action bound (default :func:`action_scale`).
        checkpoint_dir: if given, the whole training state (networks, optimisers, replay
            buffer, env states, keys) is saved there after every evaluation.
        resume_from: the ``checkpoint_dir`` of a stopped run with the same config: training
            continues after its last evaluation and ends as the uninterrupted run would.

    Returns:
        ``(make_policy, params, metrics)``: ``make_policy(params, deterministic=True)`` gives
        a :func:`make_policy` policy; ``params`` the inference params; ``metrics`` brax's last
        metrics plus ``history`` (one entry per evaluation: ``env_steps``, ``eval_return``,
        ``eval_return_std``, ``critic_loss``, ``actor_loss``, ``alpha``, ``wall_s``) and
        ``train_s`` (wall time including compilation).
    """
    config.validate()
    scale = action_scale(env) if scale is None else float(scale)
    episode_length = config.episode_length or int(env.horizon)
    t0 = time.perf_counter()

    def _progress(step, metrics):
        if progress is not None:
            progress(int(step), metrics)

    wrapped = ScaledActionWrapper(env, scale)
    from jmbrl.agents import sac_train

    _, params, final, history = sac_train.train(
        wrapped,
        config,
        episode_length,
        progress=_progress,
        checkpoint_dir=checkpoint_dir,
        resume_from=resume_from,
    )
    metrics: dict[str, Any] = dict(final)
    metrics["history"] = history
    metrics["train_s"] = time.perf_counter() - t0
    make = policy_factory(config, env.observation_size, env.action_size, scale)
    return make, params, metrics


# --------------------------------------------------------------------------- checkpoints
# Integrity: policy.json records the SHA-256 of params.msgpack ("params_sha256") and is
# written after it, so a complete spec vouches for complete, unmodified params; load_policy
# raises ValueError ("corrupt or was modified (checksum mismatch)") when the bytes differ. A
# spec without the field (written before checksums) is read as unverified, older format.
PARAMS_SHA256_KEY = "params_sha256"


def save_policy(
    path: str | os.PathLike,
    params: Params,
    config: SACConfig,
    env: Env,
    env_id: str | None = None,
    scale: float | None = None,
    extra: dict | None = None,
) -> Path:
    """Write ``path/params.msgpack`` and ``path/policy.json`` (atomically); returns ``path``.

    ``policy.json`` records the SHA-256 of the params file (``params_sha256``), which
    :func:`load_policy` checks.
    """
    from flax import serialization

    path = Path(path)
    scale = action_scale(env) if scale is None else float(scale)
    params = jax.tree.map(np.asarray, params)
    payload = serialization.to_bytes(params)
    spec = {
        "format": _FORMAT,
        "version": _VERSION,
        "env_id": env_id,
        "observation_size": int(env.observation_size),
        "action_size": int(env.action_size),
        "action_scale": scale,
        "config": dataclasses.asdict(config),
        "param_shapes": {k: list(v.shape) for k, v in _flat_shapes(params[1]).items()},
        "extra": extra or {},
        PARAMS_SHA256_KEY: sha256_hex(payload),
    }
    atomic_write_bytes(path / PARAMS_FILE, payload)
    atomic_write_json(path / SPEC_FILE, spec)  # last: a complete spec means complete params
    return path


def _checksum_problem(data: bytes, spec: dict) -> str:
    """Why ``data`` (the params file's bytes) fails the spec's checksum; ``""`` if it does not
    (or the spec, of an older checkpoint, records none)."""
    recorded = spec.get(PARAMS_SHA256_KEY)
    return "" if recorded is None else checksum_mismatch(data, recorded, SPEC_FILE)


def _flat_shapes(tree) -> dict[str, np.ndarray]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in flat}


def _config_from_dict(values: dict) -> SACConfig:
    names = {f.name for f in dataclasses.fields(SACConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown SACConfig keys {unknown}")
    values = dict(values)
    if values.get("target_entropy", 0.0) is None:  # JSON has no NaN: written as null
        values["target_entropy"] = math.nan
    if "hidden_layer_sizes" in values:
        values["hidden_layer_sizes"] = tuple(int(h) for h in values["hidden_layer_sizes"])
    return SACConfig(**values)


def load_policy(
    path: str | os.PathLike, env: Env | None = None
) -> tuple[Callable[..., Policy], Params, dict[str, Any]]:
    """Load a :func:`save_policy` checkpoint.

    Args:
        path: the checkpoint directory.
        env: if given, its observation/action sizes and action bound must match.

    Returns:
        ``(make_policy, params, spec)`` with ``spec`` the JSON (``config`` as a
        :class:`SACConfig`).

    Raises:
        FileNotFoundError: the directory or one of its two files is missing.
        ValueError: not a jmbrl SAC checkpoint, params that do not match the recorded
            config (layer sizes), params whose SHA-256 differs from the one ``policy.json``
            records (corrupt or modified; a spec without one, of older checkpoints, is not
            checked), or an ``env`` of other sizes or bound; each names the file.
    """
    from flax import serialization

    path = Path(path)
    for name in (SPEC_FILE, PARAMS_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(
                f"no SAC policy checkpoint at {path}: {path / name} is missing "
                "(expected the directory written by save_policy / the sac experiments)"
            )
    spec = read_spec(path / SPEC_FILE, _FORMAT, _VERSION, "SAC policy checkpoint")
    try:
        config = _config_from_dict(spec["config"])
        obs_size, act_size = int(spec["observation_size"]), int(spec["action_size"])
        scale = float(spec["action_scale"])
    except (KeyError, TypeError, ValueError) as err:  # a hand-edited or damaged spec
        raise ValueError(
            f"{path / SPEC_FILE} is malformed ({type(err).__name__}: {err}); expected the "
            "config, observation_size, action_size and action_scale save_policy writes"
        ) from None
    if env is not None:
        got = (int(env.observation_size), int(env.action_size), action_scale(env))
        if got != (obs_size, act_size, scale):
            raise ValueError(
                f"checkpoint {path} (env {spec.get('env_id')}) has observation/action size and "
                f"action bound {(obs_size, act_size, scale)}, the environment {got}"
            )
    template = init_params(config, obs_size, act_size)
    file = path / PARAMS_FILE
    data = file.read_bytes()
    corrupt = _checksum_problem(data, spec)
    try:
        params = serialization.from_bytes(template, data)
    except Exception as err:  # msgpack / structure errors of many types
        raise ValueError(
            f"{file} {corrupt + '; it ' if corrupt else ''}does not match its config (hidden "
            f"layers {config.hidden_layer_sizes}, observation size {obs_size}, action size "
            f"{act_size}; {len(data)} bytes): {type(err).__name__}: {err}"
        ) from None
    if corrupt:
        raise ValueError(f"{file} {corrupt}")
    want, got = _flat_shapes(template), _flat_shapes(params)
    for (name, w), g in zip(want.items(), got.values(), strict=True):
        if w.shape != g.shape:
            raise ValueError(
                f"{path / PARAMS_FILE}: parameter {name} has shape {g.shape}, the config "
                f"(hidden layers {config.hidden_layer_sizes}, observation size {obs_size}, "
                f"action size {act_size}) needs {w.shape}"
            )
    params = jax.tree.map(jnp.asarray, params)
    spec = dict(spec, config=config)
    return policy_factory(config, obs_size, act_size, scale), params, spec
