"""Argument checks at the public entry points, by chex, raising ``ValueError`` that names the
argument and the function.

Shapes, ranks and dtypes are static, so those checks also hold inside ``jit``/``vmap``;
finiteness is a value check and runs only where the value is concrete (eager calls, or
``JAX_DISABLE_JIT=1``), which is where a user passes data in. Under tracing the entry points
keep their own contract (NaN out, never a silent guess; see :mod:`jmbrl.inference.linalg`).

Usage::

    x0 = check_array(x0, "x0_mean", who="I2C solve", shape=(None, n))   # [N, n], finite
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["check_array"]


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_array(
    value,
    name: str,
    *,
    who: str,
    shape: Sequence[int | None] | None = None,
    rank: int | set[int] | None = None,
    floating: bool = True,
    finite: bool = True,
) -> jax.Array:
    """``value`` as an array (a numpy array stays one), checked; raises ``ValueError`` naming
    ``who`` and ``name``.

    Args:
        value: array-like.
        name: the argument's name in the caller's signature.
        who: the public function, e.g. ``"rollout_model"``.
        shape: the expected shape, ``None`` for a free dimension (chex's convention).
        rank: the expected number of dimensions, or a set of them (when ``shape`` is not
            fixed).
        floating: require a floating dtype (integer states would be truncated silently).
        finite: require no NaN or inf (checked when ``value`` is concrete).
    """
    arr = value if isinstance(value, np.ndarray) else jnp.asarray(value)
    where = f"{who}: {name}"
    if shape is not None:
        wanted = "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"
        chex.assert_shape(
            arr,
            tuple(shape),
            custom_message=f"{where} must have shape {wanted}, got {tuple(arr.shape)}",
            exception_type=ValueError,
        )
    if rank is not None:
        chex.assert_rank(
            arr,
            rank,
            custom_message=(
                f"{where} must have {sorted(rank) if isinstance(rank, set) else rank} "
                f"dimension(s), got shape {tuple(arr.shape)}"
            ),
            exception_type=ValueError,
        )
    if floating:
        chex.assert_type(
            arr,
            float,
            custom_message=f"{where} must be floating point, got {arr.dtype}",
            exception_type=ValueError,
        )
    if finite and _is_concrete(arr):
        chex.assert_tree_all_finite(
            arr,
            custom_message=f"{where} contains NaN or inf",
            exception_type=ValueError,
        )
    return arr
