"""Named environments: ``make("Qube-500-v0", reward="modified")``, also in brax's registry
(``brax.envs.get_environment("jmbrl_qube", reward="modified")``, :data:`BRAX_NAMES`)."""

from __future__ import annotations

import functools

from jmbrl.envs import pendulum, qube
from jmbrl.envs.base import FunctionalEnv

__all__ = ["BRAX_NAMES", "ENV_IDS", "make", "register_brax_envs"]

ENV_IDS = {
    "Pendulum-v0": "thesis pendulum (g 9.80665, damping 0.01, cost (cos th - 1)^2 + ...)",
    "GymPendulum-v1": "gymnasium Pendulum-v1 parameter set (g 10, speed clip 8, its reward)",
    "Qube-100-v0": "Qube-Servo 2, 200 Hz simulation, 100 Hz control, 600 steps",
    "Qube-250-v0": "Qube-Servo 2, 250 Hz simulation and control, 1500 steps",
    "Qube-500-v0": "Qube-Servo 2, 500 Hz simulation and control, 3000 steps",
}


def make(env_id: str, **kwargs) -> FunctionalEnv:
    """Build a jmbrl environment by id.

    Args:
        env_id: one of :data:`ENV_IDS`.
        **kwargs: for the Qube ``reward="original" | "modified"`` and any
            :class:`~jmbrl.envs.qube.QubeParams` field; for the pendulums any
            :class:`~jmbrl.envs.pendulum.PendulumParams` field.
    """
    if env_id == "Pendulum-v0":
        return pendulum.PendulumEnv(pendulum.thesis_params(**kwargs))
    if env_id == "GymPendulum-v1":
        return pendulum.PendulumEnv(pendulum.gym_params(**kwargs))
    if env_id in qube.TIMINGS:
        reward_kind = kwargs.pop("reward", "original")
        return qube.QubeEnv(qube.params_for(env_id, reward_kind=reward_kind, **kwargs))
    raise ValueError(f"unknown environment {env_id!r}; valid ids: {', '.join(ENV_IDS)}")


#: brax registry name -> jmbrl env id: ``brax.envs.get_environment(name, **kwargs)`` and
#: ``brax.envs.create(name, ...)`` build ``make(env_id, **kwargs)`` once ``jmbrl.envs`` is
#: imported (:func:`register_brax_envs`).
BRAX_NAMES = {
    "jmbrl_pendulum": "Pendulum-v0",
    "jmbrl_gym_pendulum": "GymPendulum-v1",
    "jmbrl_qube": "Qube-500-v0",
    "jmbrl_qube_100": "Qube-100-v0",
    "jmbrl_qube_250": "Qube-250-v0",
    "jmbrl_qube_500": "Qube-500-v0",
}


def register_brax_envs() -> None:
    """Register :data:`BRAX_NAMES` in brax's environment registry (idempotent; ``import
    jmbrl.envs`` calls it), and let brax's training wrappers take typed keys
    (:func:`jmbrl.envs.brax_compat.accept_typed_keys`)."""
    from brax import envs as brax_envs

    from jmbrl.envs.brax_compat import accept_typed_keys

    for name, env_id in BRAX_NAMES.items():
        brax_envs.register_environment(name, functools.partial(make, env_id))
    accept_typed_keys()
