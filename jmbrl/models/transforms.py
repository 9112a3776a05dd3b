"""Transforms users compose around a model, and data validation.

* :class:`Whitening` — affine ``z = (x - mean) @ W^T`` fitted on data (ZCA or z-score); its
  inverse is applied to predictive means *and* covariances (``Sigma_x = A Sigma_z A^T``).
* :func:`encode_angles` — replace angle dimensions by ``(sin, cos)``.
* :func:`delta_targets` / :func:`undelta` — learn ``x' - x`` instead of ``x'``.
* :func:`clamp_actions`, :func:`dither` — action clipping and keyed exploration noise.
* :func:`validate_regression_data` — NaN/inf, shape and emptiness checks with clear errors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.utils.rows import masked_moments

__all__ = [
    "Whitening",
    "clamp_actions",
    "delta_targets",
    "dither",
    "encode_angles",
    "fit_whitening",
    "identity_whitening",
    "undelta",
    "validate_regression_data",
]


class Whitening(NamedTuple):
    """``z = (x - mean) @ matrix.T`` and back: ``x = z @ inverse.T + mean``.

    Attributes:
        mean: ``[d]``.
        matrix: ``W [d, d]``.
        inverse: ``W^-1 [d, d]``.
    """

    mean: jax.Array
    matrix: jax.Array
    inverse: jax.Array

    def apply(self, x: jax.Array) -> jax.Array:
        """Whiten ``x [..., d]``."""
        return (x - self.mean) @ self.matrix.T

    def invert_mean(self, z: jax.Array) -> jax.Array:
        """Unwhiten a mean ``z [..., d]``."""
        return z @ self.inverse.T + self.mean

    def invert_cov(self, cov: jax.Array) -> jax.Array:
        """Unwhiten a covariance ``[..., d, d]``: ``W^-1 cov W^-T``."""
        return self.inverse @ cov @ self.inverse.T


def identity_whitening(dim: int, dtype=None) -> Whitening:
    """The no-op whitening of dimension ``dim``."""
    eye = jnp.eye(dim, dtype=dtype)
    return Whitening(jnp.zeros(dim, dtype=dtype), eye, eye)


def fit_whitening(x: jax.Array, method: str = "zca", eps: float = 1e-6) -> Whitening:
    """Fit a whitening on data ``x [n, d]``.

    Args:
        method: ``"zca"`` (full: ``W = U diag((s + eps)^-1/2) U^T`` of the sample covariance)
            or ``"standard"`` (per-dimension z-score).
        eps: added to the variances, so constant dimensions stay finite.
    """
    x = jnp.asarray(x)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"fit_whitening needs data of shape [n >= 2, d], got {tuple(x.shape)}")
    if method not in ("zca", "standard"):
        raise ValueError(f"unknown whitening method {method!r}; use 'zca' or 'standard'")
    # one program per size bucket, not per number of rows (the loop refits on data that grow)
    mean, cov, var = masked_moments(x)
    if method == "standard":
        std = jnp.sqrt(var + eps)
        return Whitening(mean, jnp.diag(1.0 / std), jnp.diag(std))
    s, u = jnp.linalg.eigh(0.5 * (cov + cov.T))
    s = jnp.maximum(s, 0.0) + eps
    matrix = (u * s**-0.5) @ u.T
    inverse = (u * s**0.5) @ u.T
    return Whitening(mean, matrix, inverse)


def encode_angles(x: jax.Array, angle_dims: Sequence[int]) -> jax.Array:
    """Replace each angle dimension of ``x [..., d]`` by ``(sin, cos)``: ``[..., d + k]``.

    The non-angle dimensions keep their order and come first, then ``sin`` of each angle,
    then ``cos`` of each angle.
    """
    angle_dims = tuple(angle_dims)
    if not angle_dims:
        return x
    d = x.shape[-1]
    other = [i for i in range(d) if i not in angle_dims]
    angles = x[..., list(angle_dims)]
    return jnp.concatenate([x[..., other], jnp.sin(angles), jnp.cos(angles)], axis=-1)


def delta_targets(x: jax.Array, x_next: jax.Array) -> jax.Array:
    """Targets ``x_next - x`` for a delta-state dynamics model."""
    return x_next - x


def undelta(x: jax.Array, delta_mean: jax.Array) -> jax.Array:
    """Next-state mean from a predicted delta (the covariance is unchanged)."""
    return x + delta_mean


def clamp_actions(u: jax.Array, bound: float | jax.Array) -> jax.Array:
    """Clip actions to ``[-bound, bound]``."""
    return jnp.clip(u, -bound, bound)


def dither(key: jax.Array, u: jax.Array, std: float) -> jax.Array:
    """Add ``N(0, std^2)`` exploration noise to actions ``u``."""
    return u + std * jax.random.normal(key, jnp.shape(u), dtype=jnp.result_type(u))


def validate_regression_data(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Check a data set ``x [n, d_in]``, ``y [n, d_y]`` and return it as numpy arrays.

    Raises:
        ValueError: empty data, wrong ranks, mismatched lengths, or NaN/inf values (the
            message names which array and how many entries).
    """
    from jmbrl.utils.checks import check_array

    # ranks and dtypes by chex; finiteness below by numpy, which can say which rows are bad
    for name, arr in (("inputs x", x), ("targets y", y)):
        check_array(np.asarray(arr), name, who="fit", rank=2, finite=False)
    x, y = np.asarray(x), np.asarray(y)
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"inputs have {x.shape[0]} rows but targets have {y.shape[0]}")
    if x.shape[0] == 0:
        raise ValueError("the data set is empty")
    for name, arr in (("inputs", x), ("targets", y)):
        bad = arr.size - int(np.count_nonzero(np.isfinite(arr)))
        if bad:
            rows = np.unique(np.nonzero(~np.isfinite(arr))[0])
            raise ValueError(
                f"{name} contain {bad} NaN/inf value(s) (first rows: {rows[:5].tolist()})"
            )
    return x, y
