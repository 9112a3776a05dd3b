"""Tests of the feature networks (:mod:`jmbrl.models.features`).

Independent references:

* numpy SVD (``np.linalg.svd``) of the kernels, for the power-iteration estimate and the
  norm bound c of spectral normalisation (Liu et al. 2020, thesis §2.3.1);
* the bi-Lipschitz bounds derived from the construction: the input layer is a linear map
  with singular values in ``[s_min(W_in), c]``, each residual layer ``h + act(W h + b)`` with a
  1-Lipschitz activation and ``|W| <= c < 1`` is Lipschitz above by ``1 + c`` and below by
  ``1 - c``, so ``s_min(W_in) (1 - c)^L <= |h(x) - h(x')| / |x - x'| <= c (1 + c)^L``;
* the RBF kernel ``a^2 exp(-|h - h'|^2 / (2 l^2))`` that random Fourier features estimate
  (Rahimi & Recht 2007; thesis eq. 2.8–2.12), and scipy.stats KS tests of the fixed draws.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jmbrl.models import SNGP
from jmbrl.models.features import RandomFourierFeatures, SpectralDense, SpectralResidualFeatures
from tests.models.common import D_IN, HIDDEN, small_inputs, small_model

WIDTH = HIDDEN[0]  # the layer shapes of the small SNGP, so eager compiles are shared


def _top_sv(a):
    return float(np.linalg.svd(np.asarray(a, np.float64), compute_uv=False)[0])


def _effective_kernel(layer, variables, d_in):
    """The layer's effective kernel, probed in eval mode: f(e_i) - f(0) for the unit vectors."""
    eye = jnp.eye(d_in)
    out = layer.apply(variables, jnp.concatenate([eye, jnp.zeros((1, d_in))]), train=False)
    return np.asarray(out[:-1] - out[-1:])


def _power_iterate(module, variables, x, steps):
    """``steps`` train-mode calls (one power iteration each), jitted; params unchanged."""

    @jax.jit
    def run(stats):
        def body(_, stats):
            _, upd = module.apply(
                {**variables, "spectral_stats": stats}, x, train=True, mutable=["spectral_stats"]
            )
            return upd["spectral_stats"]

        return jax.lax.fori_loop(0, steps, body, stats)

    return {**variables, "spectral_stats": run(variables["spectral_stats"])}


@pytest.mark.compiled
def test_power_iteration_sigma_converges_to_top_singular_value():
    """Reference: numpy SVD of the kernel. The stored sigma converges to s_max and, being a
    power-iteration estimate |Wᵀv|, never exceeds it on the way."""
    layer = SpectralDense(WIDTH, norm_bound=0.9)
    x = jnp.ones((1, WIDTH))
    variables = layer.init(jax.random.key(0), x)
    s = np.linalg.svd(np.asarray(variables["params"]["kernel"]), compute_uv=False)
    assert s[1] / s[0] < 0.97  # a spectral gap, so 200 iterations converge
    sigmas = []
    v = variables
    for steps in (1, 4, 195):
        v = _power_iterate(layer, v, x, steps)
        sigmas.append(float(v["spectral_stats"]["sigma"]))
    assert all(sg <= s[0] * (1 + 1e-5) for sg in sigmas)
    assert abs(sigmas[0] - s[0]) > abs(sigmas[-1] - s[0])
    np.testing.assert_allclose(sigmas[-1], s[0], rtol=1e-4)
    # u is the top right singular vector of the kernel (up to sign).
    _, _, vt = np.linalg.svd(np.asarray(v["params"]["kernel"]))
    u = np.asarray(v["spectral_stats"]["u"])
    np.testing.assert_allclose(abs(u @ vt[0]), 1.0, atol=1e-3)


@pytest.mark.compiled
def test_effective_kernel_norm_bound():
    """Reference: numpy SVD. With s_max(W) > c the effective kernel has s_max = c; with
    s_max(W) < c it is W itself (SNGP's rule W / max(1, s/c), not the original's W / s)."""
    c = 0.8
    layer = SpectralDense(WIDTH, norm_bound=c)
    x = jnp.ones((1, WIDTH))
    variables = _power_iterate(layer, layer.init(jax.random.key(1), x), x, 300)
    kernel = np.asarray(variables["params"]["kernel"])
    assert _top_sv(kernel) > 1.5 * c
    eff = _effective_kernel(layer, variables, WIDTH)
    np.testing.assert_allclose(_top_sv(eff), c, rtol=1e-4)
    np.testing.assert_allclose(eff, kernel * c / _top_sv(kernel), rtol=1e-4, atol=1e-6)

    small = kernel * (0.5 * c / _top_sv(kernel))
    params = {"params": {**variables["params"], "kernel": jnp.asarray(small)}}
    v_small = _power_iterate(layer, {**variables, **params}, x, 300)
    eff_small = _effective_kernel(layer, v_small, WIDTH)
    np.testing.assert_allclose(_top_sv(eff_small), 0.5 * c, rtol=1e-4)
    np.testing.assert_allclose(eff_small, small, rtol=1e-6, atol=1e-7)


def test_effective_kernel_respects_bound_right_after_init():
    """Reference: numpy SVD. A freshly initialised layer used in eval mode (the default
    ``train=False``) must already satisfy s_max(W_eff) <= c: the distance-awareness guarantee
    should not depend on having made train-mode calls first."""
    c = 0.95
    layer = SpectralDense(WIDTH, norm_bound=c)
    variables = layer.init(jax.random.key(0), jnp.zeros((1, WIDTH)))
    raw = _top_sv(variables["params"]["kernel"])
    eff = _top_sv(_effective_kernel(layer, variables, WIDTH))
    assert eff <= c * (1 + 1e-3), (
        f"after init, eval-mode effective kernel has s_max {eff:.4f} > c = {c} "
        f"(raw kernel s_max {raw:.4f}, stored sigma {float(variables['spectral_stats']['sigma'])})"
    )


@pytest.mark.compiled
def test_sngp_layers_converge_and_eval_mode_is_frozen():
    """Reference: numpy SVD of every SpectralDense kernel of an SNGP body. After enough
    train-mode calls each stored sigma equals s_max(kernel); eval mode is deterministic and
    returns the stats unchanged."""
    model = small_model(SNGP)
    x = small_inputs(2)
    init = model.init(jax.random.key(3), x)
    # One train-mode call changes the stats (so the eval-mode check below can fail) ...
    _, upd = model.apply(init, x, train=True, mutable=["spectral_stats"])
    assert float(upd["spectral_stats"]["body"]["res_0"]["sigma"]) != float(
        init["spectral_stats"]["body"]["res_0"]["sigma"]
    )
    # ... and many of them converge to the top singular values.
    variables = _power_iterate(model, init, x, 300)
    stats_tree = variables["spectral_stats"]["body"]
    assert sorted(stats_tree) == ["input"] + [f"res_{i}" for i in range(len(model.hidden))]
    for name, st in stats_tree.items():
        kernel = variables["params"]["body"][name]["kernel"]
        np.testing.assert_allclose(float(st["sigma"]), _top_sv(kernel), rtol=1e-4, err_msg=name)

    out1, upd = model.apply(variables, x, mutable=["spectral_stats"])
    out2 = model.apply(variables, x)
    for a, b in zip(out1, out2, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    jax.tree.map(
        np.testing.assert_array_equal, dict(upd["spectral_stats"]), variables["spectral_stats"]
    )


@pytest.mark.compiled
def test_residual_features_are_bi_lipschitz():
    """Reference: the bounds derived in the module docstring, with numpy SVD for s_min of the
    effective input kernel: s_min (1 - c)^L <= |h(x) - h(x')| / |x - x'| <= c (1 + c)^L."""
    c, L, d_in, width = 0.9, 3, D_IN, WIDTH
    net = SpectralResidualFeatures(hidden=(width,) * L, norm_bound=c)
    x0 = jnp.zeros((1, d_in))
    variables = _power_iterate(net, net.init(jax.random.key(4), x0), x0, 300)
    # Every raw kernel is above c, so the normalisation is active in every layer.
    for name in ("input", *(f"res_{i}" for i in range(L))):
        assert _top_sv(variables["params"][name]["kernel"]) > c, name
    w_in = _effective_kernel(
        SpectralDense(width, c),
        {
            "params": variables["params"]["input"],
            "spectral_stats": variables["spectral_stats"]["input"],
        },
        d_in,
    )
    s_in = np.linalg.svd(w_in, compute_uv=False)
    lower, upper = s_in[-1] * (1 - c) ** L, c * (1 + c) ** L

    rng = np.random.default_rng(4)
    x = rng.normal(size=(400, d_in)) * 3.0
    scale = 10.0 ** rng.uniform(-3, 1, size=(400, 1))
    xp = x + scale * rng.normal(size=(400, d_in))
    h, hp = net.apply(variables, jnp.asarray(x)), net.apply(variables, jnp.asarray(xp))
    ratio = np.linalg.norm(np.asarray(h - hp), axis=1) / np.linalg.norm(xp - x, axis=1)
    assert ratio.max() <= upper * (1 + 1e-3), (ratio.max(), upper)
    assert ratio.min() >= lower * (1 - 1e-3), (ratio.min(), lower)
    assert lower > 0.0
    # Not vacuous: the ratios spread over a good part of the band.
    assert ratio.max() > 1.2 * ratio.min()


RFF_D, RFF_ELL, RFF_AMP = 4096, 1.3, 1.7


def _rff(num_features=RFF_D):
    """RFF of D = num_features: the first D draws of one D = 4096 initialisation (the draws
    are i.i.d., so any D columns are a valid draw for D features)."""
    layer = RandomFourierFeatures(RFF_D, RFF_ELL, RFF_AMP)
    variables = layer.init(jax.random.key(0), jnp.zeros((1, 3)))
    rff = {
        "omega": variables["rff"]["omega"][:, :num_features],
        "phase": variables["rff"]["phase"][:num_features],
    }
    return RandomFourierFeatures(num_features, RFF_ELL, RFF_AMP), {**variables, "rff": rff}


def test_rff_variables_fixed_draws_and_learnable_hyperparameters():
    """Reference: scipy.stats KS tests: omega ~ N(0, 1), phase ~ U[0, 2π); both are constants
    (collection "rff"), the log lengthscale and log amplitude are the learnable params."""
    _, variables = _rff()
    assert sorted(variables) == ["params", "rff"]
    assert sorted(variables["params"]) == ["log_amplitude", "log_lengthscale"]
    params = variables["params"]
    np.testing.assert_allclose(float(params["log_lengthscale"]), np.log(RFF_ELL), rtol=1e-6)
    np.testing.assert_allclose(float(params["log_amplitude"]), np.log(RFF_AMP), rtol=1e-6)
    omega = np.asarray(variables["rff"]["omega"])
    phase = np.asarray(variables["rff"]["phase"])
    assert omega.shape == (3, RFF_D) and phase.shape == (RFF_D,)
    assert stats.kstest(omega.ravel(), "norm").pvalue > 1e-3
    assert stats.kstest(phase, "uniform", args=(0.0, 2 * np.pi)).pvalue > 1e-3


@pytest.mark.slow
def test_rff_kernel_approaches_rbf_and_prior_variance_is_bounded():
    """Reference: a² exp(-|h-h'|²/(2ℓ²)) (RBF kernel, Bochner). At D = 4096 the empirical
    kernel z(h)·z(h') is within 4 a²/√D of it; the error shrinks with D; and the prior variance
    |z(h)|² stays ≈ a² for every D (the original's was D/2)."""
    ell, amp = RFF_ELL, RFF_AMP
    rng = np.random.default_rng(5)
    h = rng.normal(size=(40, 3)) * 1.2
    hp = h + rng.normal(size=(40, 3)) * rng.uniform(0.0, 1.5, size=(40, 1))
    want = amp**2 * np.exp(-np.sum((h - hp) ** 2, axis=1) / (2 * ell**2))
    assert want.min() < 0.3 * amp**2 and want.max() > 0.9 * amp**2
    both = jnp.asarray(np.concatenate([h, hp]))
    errors, sq = {}, {}
    for D in (16, 64, 256, RFF_D):
        layer, variables = _rff(D)
        z = np.asarray(layer.apply(variables, both), np.float64)
        assert z.shape == (80, D)
        errors[D] = np.abs(np.sum(z[:40] * z[40:], axis=1) - want)
        sq[D] = np.sum(z[:40] ** 2, axis=1)
    assert errors[RFF_D].max() < 4.0 * amp**2 / np.sqrt(RFF_D), errors[RFF_D].max()
    assert errors[RFF_D].mean() < errors[64].mean() / 3.0
    for D, v in sq.items():
        # |z|² = a² (1 + mean of cos(2θ_i)), with variance a⁴ / (2D) per point.
        np.testing.assert_allclose(v.mean(), amp**2, atol=5.0 * amp**2 * np.sqrt(0.5 / D / 40))
        assert v.max() < amp**2 * (1 + 6.0 * np.sqrt(0.5 / D)), D
