"""A fused float32 ``sincos`` for the environments' hot paths.

Why by hand: XLA's CPU ``sin`` and ``cos`` each do their own range reduction and are slow
per float32 element (BENCHMARKS.md), which is most of a batched pendulum step; jax,
numpy-on-jax and the other chosen libraries offer no fused or fast variant. This one reduces
once (Cody-Waite, three-part pi/2) and evaluates the Cephes ``sinf``/``cosf`` minimax
polynomials on ``[-pi/4, pi/4]``, several times faster under jit, with an absolute error
below 1.1e-7 (under one float32 ulp of 1) for ``|x| <= 1e4`` (1600 turns; tested against
float64 numpy, jitted and eager). Beyond that the products ``q * C1`` and
``q * C2`` of the reduction are no longer exact in float32 and the error grows (about 1e-6
at ``|x| = 1e5`` and 1e-2 at ``1e6`` when XLA does not fuse them into multiply-adds), far
outside any angle a pendulum episode reaches. Other dtypes (float64
under x64) use ``jnp.sin``/``jnp.cos``, so float64 references stay exact.

Derivatives come from a ``custom_jvp`` rule, ``d sin = cos dx`` and ``d cos = -sin dx``, with
the values the forward pass already computed, instead of autodiff through the reduction and
the polynomials: exact to the same 1.1e-7, and it made an SNGP training epoch at the thesis
sizes (whose random Fourier features are cosines) markedly faster (BENCHMARKS.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["sincos"]

# pi/2 = _C1 + _C2 + _C3 (Cephes' split, doubled), short enough that q * _C1 and q * _C2
# are exact in float32 for |q| < 2^13
_C1, _C2, _C3 = 1.5703125, 4.837512969970703125e-4, 7.549789954891882e-8
_TWO_OVER_PI = 0.6366197723675814
# Cephes sinf / cosf polynomial coefficients on [-pi/4, pi/4]
_S1, _S2, _S3 = -1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4
_K1, _K2, _K3 = 4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5


def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin(x), cos(x))`` elementwise; fused and fast for float32 (see the module)."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    return _sincos_f32(x)


@jax.custom_jvp
def _sincos_f32(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    j = jnp.round(x * _TWO_OVER_PI)
    r = ((x - j * _C1) - j * _C2) - j * _C3
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * _S3))
    c = 1.0 - 0.5 * z + z * z * (_K1 + z * (_K2 + z * _K3))
    q = j.astype(jnp.int32)
    swap = (q & 1) == 1
    sin_x = jnp.where(swap, c, s)
    cos_x = jnp.where(swap, s, c)
    sin_x = jnp.where((q & 2) == 2, -sin_x, sin_x)
    cos_x = jnp.where(((q + 1) & 2) == 2, -cos_x, cos_x)
    return sin_x, cos_x


@_sincos_f32.defjvp
def _sincos_f32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    sin_x, cos_x = _sincos_f32(x)
    return (sin_x, cos_x), (cos_x * dx, -sin_x * dx)
