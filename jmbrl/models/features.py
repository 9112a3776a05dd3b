"""Feature networks of the SNGP: spectral-normalised residual layers and random Fourier features.

Spectral normalisation with a bound ``c`` (Liu et al. 2020, thesis §2.3.1)::

    W_eff = W / max(1, sigma(W) / c)

where ``sigma(W)`` is estimated by power iteration (thesis eq. 2.6–2.7). The power-iteration
vector ``u`` and the estimate ``sigma`` live in the ``"spectral_stats"`` collection; with
``train=True`` one power iteration runs per call (apply with ``mutable=["spectral_stats"]``),
with ``train=False`` the stored estimate is used and the layer is deterministic.

``flax.linen.SpectralNorm`` is not used because it always divides by sigma (norm exactly 1);
SNGP's bound c needs sigma itself so that layers already below c are left alone.

Residual layer (a real identity skip, so the map is bi-Lipschitz with constants
``1 - c`` and ``1 + c`` for a 1-Lipschitz activation and ``c < 1``)::

    h <- h + act(W_eff h + b)

Random Fourier features with random phase (Rahimi & Recht 2007), scaled so that the prior
variance does not grow with the number of features D::

    z(h) = amplitude * sqrt(2 / D) * cos(Omega h / lengthscale + b),
    Omega ~ N(0, I) [D, d_h], b ~ U[0, 2 pi) [D]      (fixed, collection "rff")

so ``E[z(h) . z(h')] = amplitude^2 exp(-|h - h'|^2 / (2 lengthscale^2))`` and
``|z|^2 -> amplitude^2``.
``log_lengthscale`` and ``log_amplitude`` are learnable parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from jmbrl.utils.fastmath import sincos

__all__ = ["MLPFeatures", "RandomFourierFeatures", "SpectralDense", "SpectralResidualFeatures"]


def _l2_normalize(x: jax.Array, eps: float = 1e-12) -> jax.Array:
    return x / jnp.sqrt(jnp.sum(x * x) + eps)


def _top_right_singular(w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Top right singular vector ``[d_out]`` and largest singular value ``[]`` of ``w``.

    LAPACK's ``gesvd`` (``SvdAlgorithm.QR``), not the default ``gesdd``: jaxlib 0.9's ``gesdd``
    call deadlocks XLA:CPU when two devices run it at once (an SNGP's init ``vmap``-ed over
    seeds sharded on two forced host devices hung 5 of 5 runs; with ``gesvd`` 0 of 5, and
    the full seed-sharding test 0 of 10). Same decomposition, same result to rounding.
    """
    _, s, vt = jax.lax.linalg.svd(w, full_matrices=False, algorithm=jax.lax.linalg.SvdAlgorithm.QR)
    return vt[0], s[0]


def elu(x: jax.Array) -> jax.Array:
    """ELU, ``x`` for ``x > 0`` else ``exp(x) - 1``: ``flax.linen.elu`` up to a few float32
    ulps near 0, written with ``exp`` because XLA's CPU ``expm1`` costs about a fifth of the
    five 128-wide residual layers' time at 14 000 points (BENCHMARKS.md)."""
    return jnp.where(x > 0, x, jnp.exp(jnp.minimum(x, 0.0)) - 1.0)


class SpectralDense(nn.Module):
    """A dense layer whose kernel's spectral norm is kept at most ``norm_bound``.

    Attributes:
        features: output width.
        norm_bound: the bound ``c`` on the largest singular value.
        n_power_iterations: power iterations per training call.
    """

    features: int
    norm_bound: float = 0.95
    n_power_iterations: int = 1

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        d_in = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (d_in, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        # Initialise the power-iteration state from an exact SVD of the initial kernel, so a
        # freshly initialised layer already satisfies the bound in eval mode (the guarantee must
        # not depend on having made train-mode calls first). One SVD at init only.
        u_var = self.variable("spectral_stats", "u", lambda: _top_right_singular(kernel)[0])
        sigma_var = self.variable("spectral_stats", "sigma", lambda: _top_right_singular(kernel)[1])
        if train:
            u = u_var.value
            w = jax.lax.stop_gradient(kernel)
            for _ in range(self.n_power_iterations):  # static, usually 1
                v = _l2_normalize(w @ u)
                u = _l2_normalize(w.T @ v)
            sigma = v @ w @ u
            if not self.is_initializing():
                u_var.value = u
                sigma_var.value = sigma
        else:
            sigma = sigma_var.value
        scale = jnp.maximum(1.0, sigma / self.norm_bound)
        return x @ (kernel / scale) + bias


class SpectralResidualFeatures(nn.Module):
    """Input projection followed by spectral-normalised residual layers.

    ``x [..., d_in] -> h [..., width]``. The input projection is spectral-normalised too; the
    residual layers are ``h + act(SN(W) h + b)``, all of width ``hidden[0]`` (an identity skip
    needs equal widths, so ``hidden`` must be constant).

    Attributes:
        hidden: layer widths, e.g. ``(128,) * 5``; the number of residual layers is
            ``len(hidden)``.
        norm_bound: spectral norm bound c.
        activation: a 1-Lipschitz activation.
    """

    hidden: Sequence[int] = (128, 128)
    norm_bound: float = 0.95
    n_power_iterations: int = 1
    activation: Callable[[jax.Array], jax.Array] = elu

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        widths = tuple(self.hidden)
        if not widths or len(set(widths)) != 1:
            raise ValueError(f"residual layers need one constant width, got hidden={widths}")
        width = widths[0]
        h = SpectralDense(width, self.norm_bound, self.n_power_iterations, name="input")(x, train)
        for i in range(len(widths)):
            layer = SpectralDense(width, self.norm_bound, self.n_power_iterations, name=f"res_{i}")
            h = h + self.activation(layer(h, train))
        return h


class MLPFeatures(nn.Module):
    """Plain MLP features (the ablation without spectral norm and skip): ``x -> h``."""

    hidden: Sequence[int] = (128, 128)
    activation: Callable[[jax.Array], jax.Array] = elu

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        del train
        h = x
        for width in self.hidden:
            h = self.activation(nn.Dense(width)(h))
        return h


class RandomFourierFeatures(nn.Module):
    """Random Fourier features ``h [..., d_h] -> z [..., num_features]`` (module docstring).

    Attributes:
        num_features: D.
        init_lengthscale, init_amplitude: initial values of the learnable hyperparameters.
    """

    num_features: int = 256
    init_lengthscale: float = 1.0
    init_amplitude: float = 1.0

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:
        d_h = h.shape[-1]
        omega = self.variable(
            "rff",
            "omega",
            lambda: jax.random.normal(self.make_rng("params"), (d_h, self.num_features)),
        ).value
        phase = self.variable(
            "rff",
            "phase",
            lambda: jax.random.uniform(
                self.make_rng("params"), (self.num_features,), maxval=2.0 * jnp.pi
            ),
        ).value
        log_lengthscale = self.param(
            "log_lengthscale", nn.initializers.constant(jnp.log(self.init_lengthscale)), ()
        )
        log_amplitude = self.param(
            "log_amplitude", nn.initializers.constant(jnp.log(self.init_amplitude)), ()
        )
        proj = h @ omega / jnp.exp(log_lengthscale) + phase
        # fused float32 cosine (exact jnp.cos in float64): XLA's own, and its derivative,
        # were a large share of a training step at the thesis sizes (jmbrl.utils.fastmath)
        cos_proj = sincos(proj)[1]
        return jnp.exp(log_amplitude) * jnp.sqrt(2.0 / self.num_features) * cos_proj
