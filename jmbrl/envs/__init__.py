"""Environments: pure ``dynamics``/``reward``/``observe`` functions and brax ``Env``s.

* :mod:`jmbrl.envs.pendulum` — the thesis pendulum and gymnasium's ``Pendulum-v1`` set.
* :mod:`jmbrl.envs.qube` — the Quanser Qube-Servo 2 (``Qube-100/250/500-v0``).
* :func:`make` — build one by id; :func:`rollout` — one ``lax.scan`` roll-out.
* :mod:`jmbrl.envs.gym_adapter` — ``gymnasium.make("jmbrl/Qube-500-v0")``.
* brax: importing this package registers :data:`BRAX_NAMES` (``brax.envs.get_environment(
  "jmbrl_pendulum")``, ``"jmbrl_qube"``) and lets ``brax.envs.wrappers.training.wrap`` take
  ``jax.random.key`` keys (:mod:`jmbrl.envs.brax_compat`).
"""

from jmbrl.envs import pendulum, qube
from jmbrl.envs.base import BatchLastEnv, Env, FunctionalEnv, State
from jmbrl.envs.pendulum import PendulumEnv, PendulumParams
from jmbrl.envs.qube import QubeEnv, QubeParams
from jmbrl.envs.registry import BRAX_NAMES, ENV_IDS, make, register_brax_envs
from jmbrl.envs.rollout import (
    Trajectory,
    episode_returns,
    rollout,
    rollout_dynamics,
    rollout_model,
    zero_policy,
)

__all__ = [
    "BRAX_NAMES",
    "ENV_IDS",
    "BatchLastEnv",
    "Env",
    "FunctionalEnv",
    "PendulumEnv",
    "PendulumParams",
    "QubeEnv",
    "QubeParams",
    "State",
    "Trajectory",
    "make",
    "pendulum",
    "qube",
    "episode_returns",
    "rollout",
    "rollout_dynamics",
    "rollout_model",
    "zero_policy",
]

register_brax_envs()
