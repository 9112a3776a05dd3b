"""The SNGP regression model and its ablations as ``flax.linen`` modules.

``SNGP``: spectral-normalised residual features -> random Fourier features -> the Bayesian
multivariate linear head of :mod:`jmbrl.models.blr`. ``NeuralLinear``: plain MLP features ->
the same head (no spectral norm, no RFF). ``MLPRegressor``: a plain MLP mean with a learned
homoscedastic Gaussian noise (no epistemic uncertainty).

All three share one interface (leading batch dimensions are allowed everywhere)::

    variables = model.init(key, x)                          # params, spectral_stats, rff
    mean, cov = model.apply(variables, x)                   # [..., d_y], [..., d_y, d_y]
    loss, updates = model.apply(variables, x, y, num_data, method="loss", train=True,
                                mutable=["spectral_stats"])  # per-point negative ELBO / NLL

Eval mode (``train=False``, the default) is deterministic: the spectral norms use their
stored estimates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Integral, Real

import flax.linen as nn
import jax
import jax.numpy as jnp

from jmbrl.models import blr
from jmbrl.models.features import MLPFeatures, RandomFourierFeatures, SpectralResidualFeatures

__all__ = ["MLPRegressor", "NeuralLinear", "SNGP", "gaussian_nll", "predictive_distribution"]

_SOFTPLUS_INV_ONE = math.log(math.e - 1.0)  # softplus^-1(1): the posterior S starts at I


def _check_settings(
    module: nn.Module, counts: tuple[str, ...], positive: tuple[str, ...], residual: bool
):
    """Raise one ``ValueError`` naming every bad setting of ``module``: each of ``counts``
    an integer >= 1, ``hidden`` a sequence of them (with ``residual``: not empty and one
    constant width, as the identity skips need), each of ``positive`` a finite number > 0."""
    problems = []

    def bad_count(value) -> bool:
        return isinstance(value, bool) or not isinstance(value, Integral) or value < 1

    for name in counts:
        if bad_count(getattr(module, name)):
            problems.append(f"{name}={getattr(module, name)!r} must be an integer >= 1")
    hidden = module.hidden
    if isinstance(hidden, (str, bytes)) or not isinstance(hidden, Sequence):
        problems.append(f"hidden={hidden!r} must be a sequence of widths >= 1")
    elif any(bad_count(width) for width in hidden):
        problems.append(f"hidden={tuple(hidden)!r}: every width must be an integer >= 1")
    elif residual and len(set(hidden)) != 1:
        problems.append(
            f"hidden={tuple(hidden)!r} must be one constant width >= 1, repeated once per "
            "residual layer (the identity skips need equal widths)"
        )
    for name in positive:
        value = getattr(module, name)
        if isinstance(value, bool) or not isinstance(value, Real) or not 0 < value < math.inf:
            problems.append(f"{name}={value!r} must be a finite number > 0")
    if problems:
        raise ValueError(f"{type(module).__name__}: " + "; ".join(problems))


class _BayesianHead(nn.Module):
    """The matrix-normal head's parameters; returns the posterior as arrays."""

    out_dim: int
    init_noise_var: float

    @nn.compact
    def __call__(self, num_features: int) -> blr.BLRPosterior:
        mean = self.param("mean", nn.initializers.zeros, (num_features, self.out_dim))
        raw = self.param(
            "chol_raw",
            lambda key, shape: jnp.eye(shape[0]) * _SOFTPLUS_INV_ONE,
            (num_features, num_features),
        )
        log_std = self.param(
            "log_noise_std",
            nn.initializers.constant(0.5 * math.log(self.init_noise_var)),
            (self.out_dim,),
        )
        return blr.BLRPosterior(mean, blr.posterior_factor(raw), jnp.exp(2.0 * log_std))


class _HeadModel(nn.Module):
    """Shared predict / loss of the models with a Bayesian head (subclasses set features)."""

    def features(self, x: jax.Array, train: bool = False) -> jax.Array:
        raise NotImplementedError

    def posterior(self, num_features: int) -> blr.BLRPosterior:
        raise NotImplementedError

    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array]:
        phi = self.features(x, train)
        post = self.posterior(phi.shape[-1])
        return blr.predict(post, phi)

    def loss(self, x: jax.Array, y: jax.Array, num_data: int, train: bool = True) -> jax.Array:
        """Per-point negative ELBO of the batch ``x [n, d_in]``, ``y [n, d_y]``."""
        phi = self.features(x, train)
        post = self.posterior(phi.shape[-1])
        return blr.elbo_loss(post, phi, y, num_data, self.prior_var)

    def mm_loss(
        self, x: jax.Array, target_mean: jax.Array, target_cov: jax.Array, train: bool = True
    ) -> jax.Array:
        """Moment-matching loss (thesis §3.5) against Gaussian targets ``[n, d_y]``,
        ``[n, d_y, d_y]``: mean ``KL[N(target) || predictive]``."""
        mean, cov = self(x, train)
        return blr.moment_matching_loss(mean, cov, target_mean, target_cov)


class SNGP(_HeadModel):
    """Spectral-normalised neural Gaussian process regression (thesis §2.3, §3).

    Attributes:
        out_dim: ``d_y``.
        hidden: widths of the residual layers (constant), e.g. ``(128,) * 5``.
        num_features: number of random Fourier features D.
        norm_bound: spectral norm bound c of every layer.
        init_lengthscale, init_amplitude: RFF hyperparameters' initial values (learnable);
            the default amplitude matches unit-variance (whitened) targets.
        init_noise_var: initial diagonal of Sigma_eps (thesis: 1e-2).
        prior_var: sigma0^2 of the weight prior.

    Construction raises one ``ValueError`` naming every bad setting: ``out_dim``,
    ``num_features``, ``n_power_iterations`` and the width of ``hidden`` (one width, at
    least one layer) must be integers >= 1, ``norm_bound`` and the initial values finite
    and > 0.
    """

    out_dim: int = 1
    hidden: Sequence[int] = (128, 128)
    num_features: int = 256
    norm_bound: float = 0.95
    n_power_iterations: int = 1
    init_lengthscale: float = 1.0
    # The head's prior function variance is amplitude^2 * sigma0^2 * Sigma_eps (the output
    # covariance is shared), so amplitude = 1/sqrt(init_noise_var) gives whitened targets a
    # prior of unit variance instead of one 100x smaller than the data.
    init_amplitude: float = 10.0
    init_noise_var: float = 1e-2
    prior_var: float = blr.PRIOR_VARIANCE

    def __post_init__(self):
        _check_settings(
            self,
            ("out_dim", "num_features", "n_power_iterations"),
            ("norm_bound", "init_lengthscale", "init_amplitude", "init_noise_var", "prior_var"),
            residual=True,
        )
        super().__post_init__()

    def setup(self):
        self.body = SpectralResidualFeatures(
            tuple(self.hidden), self.norm_bound, self.n_power_iterations
        )
        self.rff = RandomFourierFeatures(
            self.num_features, self.init_lengthscale, self.init_amplitude
        )
        self.head = _BayesianHead(self.out_dim, self.init_noise_var)

    def features(self, x, train=False):
        return self.rff(self.body(x, train))

    def posterior(self, num_features):
        return self.head(num_features)


class NeuralLinear(_HeadModel):
    """Ablation: MLP features feeding the Bayesian head directly (no spectral norm, no RFF)."""

    out_dim: int = 1
    hidden: Sequence[int] = (128, 128)
    init_noise_var: float = 1e-2
    prior_var: float = blr.PRIOR_VARIANCE

    def __post_init__(self):
        _check_settings(self, ("out_dim",), ("init_noise_var", "prior_var"), residual=False)
        super().__post_init__()

    def setup(self):
        self.body = MLPFeatures(tuple(self.hidden))
        self.head = _BayesianHead(self.out_dim, self.init_noise_var)

    def features(self, x, train=False):
        return self.body(x, train)

    def posterior(self, num_features):
        return self.head(num_features)


def predictive_distribution(model: nn.Module, variables, x: jax.Array):
    """The predictive of ``model`` (SNGP or NeuralLinear) at ``x [n, d_in]`` as a distrax
    distribution of batch shape ``[n]`` and event shape ``[d_out]`` (a
    ``MultivariateNormalTri`` over the checked Cholesky factor of each predictive
    covariance, :func:`jmbrl.inference.gaussian.to_distrax`)::

        dist = predictive_distribution(model, variables, x)
        dist.log_prob(y), dist.sample(seed=key), dist.stddev()
    """
    from jmbrl.inference.gaussian import Gaussian, to_distrax
    from jmbrl.utils.checks import check_array

    x = check_array(x, "x", who="predictive_distribution", rank=2)
    mean, cov = model.apply(variables, x)
    return to_distrax(Gaussian(mean, cov))


def gaussian_nll(mean: jax.Array, var: jax.Array, y: jax.Array) -> jax.Array:
    """Mean negative log-likelihood per point of ``y [n, d]`` under ``N(mean, diag(var))``."""
    return 0.5 * jnp.mean(jnp.sum(jnp.log(2.0 * jnp.pi * var) + (y - mean) ** 2 / var, axis=-1))


class MLPRegressor(nn.Module):
    """Ablation: a plain MLP mean with learned homoscedastic noise (aleatoric only)."""

    out_dim: int = 1
    hidden: Sequence[int] = (128, 128)
    init_noise_var: float = 1e-2

    def __post_init__(self):
        _check_settings(self, ("out_dim",), ("init_noise_var",), residual=False)
        super().__post_init__()

    def setup(self):
        self.body = MLPFeatures(tuple(self.hidden))
        self.out = nn.Dense(self.out_dim)
        self.log_noise_std = self.param(
            "log_noise_std",
            nn.initializers.constant(0.5 * math.log(self.init_noise_var)),
            (self.out_dim,),
        )

    def __call__(self, x, train=False):
        mean = self.out(self.body(x, train))
        var = jnp.exp(2.0 * self.log_noise_std)
        cov = jnp.broadcast_to(jnp.diag(var), mean.shape + (self.out_dim,))
        return mean, cov

    def loss(self, x, y, num_data, train=True):
        del num_data
        mean = self.out(self.body(x, train))
        return gaussian_nll(mean, jnp.exp(2.0 * self.log_noise_std), y)
