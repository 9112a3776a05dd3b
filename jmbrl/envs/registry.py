"""The environment registry: :func:`register` an id with a factory, :func:`make` it by id.

In gymnax's shape (a dict of factories), with the other registries folded in: one
:func:`register` call also registers the env's gymnasium id (``gymnasium.make("jmbrl/<id>")``,
:mod:`jmbrl.envs.gym_adapter`) and its brax names (``brax.envs.get_environment(name,
**kwargs)`` and ``brax.envs.create``). Each env module ends with its own calls, e.g.
:mod:`jmbrl.envs.pendulum`::

    register("Pendulum-v0", make_thesis, description="thesis pendulum ...",
             brax_names=("jmbrl_pendulum",))

so adding an environment is one module and one ``register`` call; :func:`make`,
:data:`ENV_IDS` and :data:`BRAX_NAMES` read this registry. (The built-in ids' gymnasium
registrations are also made by ``import jmbrl`` alone, from :data:`jmbrl.GYM_HORIZONS`,
which the registry checks.)

Registering an id (or a gymnasium id, or a brax name) that is already taken raises
``ValueError`` unless ``overwrite=True``; :func:`unregister` removes an id from all three.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

from jmbrl.envs.base import FunctionalEnv

__all__ = [
    "BRAX_NAMES",
    "ENV_IDS",
    "EnvSpec",
    "make",
    "register",
    "spec",
    "unregister",
]

#: the gymnasium entry points every registered id's gymnasium id names
GYM_ENTRY_POINT = "jmbrl.envs.gym_adapter:JmbrlGymEnv"
GYM_VECTOR_ENTRY_POINT = "jmbrl.envs.gym_adapter:JmbrlVectorEnv"


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """One registered environment (what :func:`register` recorded).

    Attributes:
        env_id: the jmbrl id, e.g. ``"Qube-500-v0"``.
        factory: ``factory(**kwargs) -> FunctionalEnv``; :func:`make` calls it.
        description: one line for listings (:data:`ENV_IDS`).
        gym_id: its gymnasium id (``"jmbrl/<env_id>"``), or ``None`` for none.
        max_episode_steps: the gymnasium ``TimeLimit`` (the default env's horizon).
        brax_names: its names in brax's registry.
        stored_reward: the ``reward=`` keyword a stored policy's env is made with when its
            checkpoint records none (:func:`jmbrl.loop.stored.env_for`); ``None``: the
            factory takes no ``reward``.
    """

    env_id: str
    factory: Callable[..., FunctionalEnv]
    description: str = ""
    gym_id: str | None = None
    max_episode_steps: int | None = None
    brax_names: tuple[str, ...] = ()
    stored_reward: str | None = None


_SPECS: dict[str, EnvSpec] = {}
_DESCRIPTIONS: dict[str, str] = {}
_BRAX_IDS: dict[str, str] = {}

#: jmbrl env id -> its description, in registration order (a live, read-only view of the
#: registry: ``"Qube-500-v0" in ENV_IDS``, ``", ".join(ENV_IDS)``)
ENV_IDS: Mapping[str, str] = MappingProxyType(_DESCRIPTIONS)

#: brax registry name -> jmbrl env id (live, read-only): ``brax.envs.get_environment(name,
#: **kwargs)`` builds ``make(env_id, **kwargs)``
BRAX_NAMES: Mapping[str, str] = MappingProxyType(_BRAX_IDS)


def _unknown(env_id: str) -> ValueError:
    return ValueError(f"unknown environment id {env_id!r}; valid ids: {', '.join(_SPECS)}")


def spec(env_id: str) -> EnvSpec:
    """The :class:`EnvSpec` of ``env_id`` (``ValueError`` listing the valid ids if none)."""
    try:
        return _SPECS[env_id]
    except (KeyError, TypeError):
        raise _unknown(env_id) from None


def make(env_id: str, **kwargs: Any) -> FunctionalEnv:
    """Build a registered environment: its factory called with ``kwargs``.

    Args:
        env_id: one of :data:`ENV_IDS`.
        **kwargs: the factory's keywords: for the Qube ``reward="original" | "modified"`` and
            any :class:`~jmbrl.envs.qube.QubeParams` field; for the pendulums any
            :class:`~jmbrl.envs.pendulum.PendulumParams` field.

    Raises:
        ValueError: an unknown id (the message lists the valid ones).
    """
    return spec(env_id).factory(**kwargs)


def register(
    env_id: str,
    factory: Callable[..., FunctionalEnv],
    *,
    description: str = "",
    gym: bool = True,
    max_episode_steps: int | None = None,
    brax_names: tuple[str, ...] = (),
    stored_reward: str | None = None,
    overwrite: bool = False,
) -> EnvSpec:
    """Register ``env_id`` for :func:`make`, gymnasium and brax.

    Args:
        env_id: the id, e.g. ``"CartPoleSwingUp-v0"``.
        factory: ``factory(**kwargs) -> FunctionalEnv`` (the class, or a function building
            its params); called once here, without arguments, for the horizon.
        description: one line for listings.
        gym: also register ``"jmbrl/<env_id>"`` with gymnasium (entry points
            :class:`~jmbrl.envs.gym_adapter.JmbrlGymEnv` / ``JmbrlVectorEnv``; the env then
            needs :attr:`~jmbrl.envs.base.FunctionalEnv.observation_bounds`).
        max_episode_steps: gymnasium's ``TimeLimit`` (default: ``factory().horizon``).
        brax_names: names for brax's registry (``brax.envs.get_environment(name, **kw)``
            builds ``make(env_id, **kw)``).
        stored_reward: see :attr:`EnvSpec.stored_reward`.
        overwrite: replace an existing registration of ``env_id`` (its gymnasium id and brax
            names go with it) and take over the gymnasium id and brax names even when
            something else holds them.

    Returns:
        the :class:`EnvSpec` recorded.

    Raises:
        ValueError: ``env_id`` already registered, or its gymnasium id or a brax name taken
            by another environment, and ``overwrite`` is false; a factory that does not
            build a jmbrl ``FunctionalEnv``.
    """
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a non-empty string, got {env_id!r}")
    if env_id in _SPECS and not overwrite:
        raise ValueError(
            f"environment id {env_id!r} is already registered (pass overwrite=True to replace it)"
        )
    brax_names = tuple(brax_names)
    gym_id = f"jmbrl/{env_id}" if gym else None
    if max_episode_steps is None:
        default = factory()
        if not isinstance(default, FunctionalEnv):
            raise ValueError(
                f"the factory of {env_id!r} built a {type(default).__name__}, not a jmbrl "
                "FunctionalEnv"
            )
        max_episode_steps = int(default.horizon)
    new = EnvSpec(
        env_id, factory, description, gym_id, int(max_episode_steps), brax_names, stored_reward
    )
    _check_free(new, overwrite)
    if env_id in _SPECS:
        unregister(env_id)
    if gym_id is not None:
        _register_gym(new)
    _register_brax(new)
    _SPECS[env_id] = new
    _DESCRIPTIONS[env_id] = description
    return new


def unregister(env_id: str) -> EnvSpec:
    """Remove ``env_id`` from the registry, and its gymnasium id and brax names from theirs
    (e.g. a toy env registered for one test). Returns its :class:`EnvSpec`."""
    old = spec(env_id)
    del _SPECS[env_id]
    del _DESCRIPTIONS[env_id]
    if old.gym_id is not None:
        import gymnasium

        if _is_ours(gymnasium.registry.get(old.gym_id), env_id):
            del gymnasium.registry[old.gym_id]
    brax_envs = _brax_registry()
    for name in old.brax_names:
        if _BRAX_IDS.get(name) == env_id:
            del _BRAX_IDS[name]
            brax_envs.pop(name, None)
    return old


# ---------------------------------------------------------------------- gymnasium and brax
def _is_ours(gym_spec, env_id: str, max_episode_steps: int | None = None) -> bool:
    """Whether gymnasium's ``gym_spec`` is the adapter of ``env_id`` (with that horizon, when
    given): ``import jmbrl`` registers the built-in ids before ``jmbrl.envs`` is imported
    (:func:`jmbrl.register_gym_ids`), and registering them again changes nothing."""
    return (
        gym_spec is not None
        and gym_spec.entry_point == GYM_ENTRY_POINT
        and gym_spec.kwargs == {"env_id": env_id}
        and (max_episode_steps is None or gym_spec.max_episode_steps == max_episode_steps)
    )


def _check_free(new: EnvSpec, overwrite: bool) -> None:
    """A ValueError if the gymnasium id or a brax name of ``new`` is held by something else."""
    if overwrite:
        return
    if new.gym_id is not None:
        import gymnasium

        held = gymnasium.registry.get(new.gym_id)
        if held is not None and not _is_ours(held, new.env_id, new.max_episode_steps):
            raise ValueError(
                f"gymnasium id {new.gym_id!r} is already registered (entry point "
                f"{held.entry_point!r}, kwargs {held.kwargs}, max_episode_steps "
                f"{held.max_episode_steps}); pass overwrite=True to replace it"
            )
    brax_envs = _brax_registry()
    for name in new.brax_names:
        owner = _BRAX_IDS.get(name)
        if owner is not None and owner != new.env_id:
            raise ValueError(
                f"brax name {name!r} already builds jmbrl's {owner!r}; pass overwrite=True"
            )
        if owner is None and name in brax_envs:
            raise ValueError(
                f"brax name {name!r} is one of brax's own environments; pass overwrite=True "
                "to replace it"
            )


def _register_gym(new: EnvSpec) -> None:
    import gymnasium

    if _is_ours(gymnasium.registry.get(new.gym_id), new.env_id, new.max_episode_steps):
        return
    gymnasium.registry.pop(new.gym_id, None)  # (overwrite) no "Overriding" warning
    gymnasium.register(
        id=new.gym_id,
        entry_point=GYM_ENTRY_POINT,
        vector_entry_point=GYM_VECTOR_ENTRY_POINT,
        max_episode_steps=new.max_episode_steps,
        kwargs={"env_id": new.env_id},
    )


def _register_brax(new: EnvSpec) -> None:
    from brax import envs as brax_envs

    for name in new.brax_names:
        old = _BRAX_IDS.get(name)
        if old is not None and old != new.env_id:  # overwrite: taken from another jmbrl id
            _SPECS[old] = dataclasses.replace(
                _SPECS[old], brax_names=tuple(n for n in _SPECS[old].brax_names if n != name)
            )
        _BRAX_IDS[name] = new.env_id
        # looked up at call time, so that a later overwrite of env_id is what brax builds
        brax_envs.register_environment(name, functools.partial(make, new.env_id))


def _brax_registry() -> dict:
    """brax's registry dict (``brax.envs._envs``): brax offers no public look-up that does not
    build the env, and no way to remove one."""
    from brax import envs as brax_envs

    return brax_envs._envs
