"""brax's training wrappers with typed PRNG keys (``jax.random.key``).

brax 0.14's :class:`brax.envs.wrappers.training.EpisodeWrapper` sizes its episode counters
from the key it is reset with, ``jnp.zeros(rng.shape[:-1])``: right for the legacy
``uint32 [B, 2]`` keys of ``jax.random.PRNGKey``, one axis short for the typed keys of
``jax.random.key`` (shape ``[B]``). ``wrap(env).reset(jax.random.split(jax.random.key(0), B))``
then builds counters of shape ``[]`` beside states of shape ``[B, ...]``, and the next
``step`` fails inside ``VmapWrapper``'s ``vmap`` ("its rank should be at least 1"), whatever
the environment: brax's own envs fail the same way.

:func:`accept_typed_keys` (called on ``import jmbrl.envs``) makes ``EpisodeWrapper.reset``
hand such keys on as their key data (``jax.random.key_data``), which is exactly what
``jax.random.PRNGKey`` users pass: both key styles then give the same states, and brax's
behaviour with legacy keys is unchanged (the original method runs as it was). Typed keys of
another implementation than the default (``impl="rbg"``) are passed through as they are.
Without the patch (:func:`restore_brax_reset`), convert the keys yourself:
``wrapped.reset(jax.random.key_data(keys))``.
"""

from __future__ import annotations

import functools

import jax

__all__ = ["accept_typed_keys", "as_legacy_key", "restore_brax_reset"]


def as_legacy_key(rng: jax.Array) -> jax.Array:
    """A typed key array of the default implementation as its ``uint32`` key data
    (``[...] -> [..., 2]`` for threefry); legacy keys and other implementations unchanged."""
    if not jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return rng
    if str(jax.random.key_impl(rng)) != str(jax.config.jax_default_prng_impl):
        return rng
    return jax.random.key_data(rng)


def accept_typed_keys() -> None:
    """Patch brax's ``EpisodeWrapper.reset`` to take typed keys (idempotent; see the module
    docstring)."""
    from brax.envs.wrappers import training

    reset = training.EpisodeWrapper.reset
    if hasattr(reset, "__jmbrl_original__"):
        return

    @functools.wraps(reset)
    def reset_any_key(self, rng):
        return reset(self, as_legacy_key(rng))

    reset_any_key.__jmbrl_original__ = reset
    training.EpisodeWrapper.reset = reset_any_key


def restore_brax_reset() -> None:
    """Undo :func:`accept_typed_keys` (brax's own ``EpisodeWrapper.reset`` again)."""
    from brax.envs.wrappers import training

    original = getattr(training.EpisodeWrapper.reset, "__jmbrl_original__", None)
    if original is not None:
        training.EpisodeWrapper.reset = original
