"""Tests of the regression models (:mod:`jmbrl.models.sngp`) and their training
(:mod:`jmbrl.models.train`).

Independent references:

* NumPy predictive (eq. 3.19) and a NumPy transcription of eq. B.23 on the model's own
  features (:mod:`tests.models.reference`), scipy.stats.norm for the MLP's Gaussian NLL;
* the true functions ``sin(2x)`` and ``sin(x1) cos(x2)`` with known noise std 0.1 for the
  held-out RMSE, and the nominal 95.45 % mass of ±2σ of a Gaussian for the coverage;
* distance awareness: the predictive std on the training inputs, compared with the std in
  the data gap and far from the data;
* the training history returned by ``fit`` for the stopping rule (first epoch where both
  losses are below the threshold), and the progress lines it logs.

The fits run compiled (``fit`` jits its epoch); they are shared between tests through
module fixtures that re-enable jit themselves, so they cost the same in both test modes.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jmbrl.models import SNGP, MLPRegressor, NeuralLinear
from jmbrl.models.train import TrainConfig, fit
from tests.models import reference as ref
from tests.models.common import (
    BATCH,
    D_IN,
    D_OUT,
    HIDDEN,
    NUM_FEATURES,
    small_inputs,
    small_model,
)

NOISE_STD = 0.1
NOMINAL_2SIGMA = stats.norm.cdf(2.0) - stats.norm.cdf(-2.0)  # 0.9545


def _head_numpy(params):
    """(M, S, noise_var) of a Bayesian head's parameters, in float64 NumPy."""
    head = params["head"]
    chol = ref.chol_factor(np.asarray(head["chol_raw"]))
    return (
        np.asarray(head["mean"], np.float64),
        chol @ chol.T,
        np.exp(2.0 * np.asarray(head["log_noise_std"], np.float64)),
    )


def _std(cov):
    return np.sqrt(np.diagonal(np.asarray(cov), axis1=-2, axis2=-1))


# ---------------------------------------------------------------------------------------
# Shapes and the predictive of the models (no training)
# ---------------------------------------------------------------------------------------
def _moved_head(model, seed):
    """Small-model variables with the head moved away from its init (S != I, M != 0)."""
    x = small_inputs(seed)
    variables = model.init(jax.random.key(seed), x)
    rng = np.random.default_rng(seed)
    head = {
        k: v + jnp.asarray(0.1 * rng.normal(size=np.shape(v)), v.dtype)
        for k, v in variables["params"]["head"].items()
    }
    return {**variables, "params": {**variables["params"], "head": head}}, x


@pytest.mark.parametrize("cls", [SNGP, NeuralLinear])
def test_batch_predictive_is_per_point_and_matches_numpy(cls):
    """Reference: NumPy eq. 3.19 applied point by point to the model's features; a batch
    (with extra leading dims) gives one [d_y, d_y] covariance per point, equal to the
    prediction for that point alone."""
    model = small_model(cls)
    variables, x = _moved_head(model, 0)
    x = x.reshape(2, BATCH // 2, D_IN)
    mean, cov = model.apply(variables, x)
    assert mean.shape == (2, BATCH // 2, D_OUT) and cov.shape == (2, BATCH // 2, D_OUT, D_OUT)
    phi = np.asarray(model.apply(variables, x, method="features"), np.float64)
    m, s, nv = _head_numpy(variables["params"])
    for i, j in np.ndindex(2, BATCH // 2):
        want_m, want_c = ref.predictive(phi[i, j], m, s, nv)
        np.testing.assert_allclose(np.asarray(mean[i, j]), want_m, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(cov[i, j]), want_c, rtol=1e-5, atol=1e-7)
    one_m, one_c = model.apply(variables, x[1, 2])
    assert one_m.shape == (D_OUT,) and one_c.shape == (D_OUT, D_OUT)
    np.testing.assert_allclose(np.asarray(one_c), np.asarray(cov[1, 2]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(one_m), np.asarray(mean[1, 2]), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("cls", [SNGP, NeuralLinear])
def test_model_loss_is_appendix_b_elbo_of_its_features(cls):
    """Reference: NumPy eq. B.23 on the model's features, per point, KL scaled by n/N."""
    model = small_model(cls)
    variables, x = _moved_head(model, 1)
    y = np.random.default_rng(1).normal(size=(BATCH, D_OUT))
    phi = np.asarray(model.apply(variables, x, method="features"))
    m, s, nv = _head_numpy(variables["params"])
    got = model.apply(variables, x, jnp.asarray(y), 300, method="loss", train=False)
    np.testing.assert_allclose(float(got), -ref.elbo(phi, y, m, s, nv, 300) / BATCH, rtol=1e-5)


def test_mlp_regressor_loss_is_gaussian_nll():
    """Reference: scipy.stats.norm.logpdf with the model's mean and per-dimension noise
    variance, summed over outputs and averaged over points."""
    model = small_model(MLPRegressor)
    x = small_inputs(2)
    y = np.random.default_rng(2).normal(size=(BATCH, D_OUT))
    variables = model.init(jax.random.key(2), x)
    log_std = np.array([-0.7, 0.4])
    params = {**variables["params"], "log_noise_std": jnp.asarray(log_std, jnp.float32)}
    variables = {**variables, "params": params}
    mean, cov = model.apply(variables, x)
    assert mean.shape == (BATCH, D_OUT) and cov.shape == (BATCH, D_OUT, D_OUT)
    np.testing.assert_allclose(np.asarray(cov[3]), np.diag(np.exp(2 * log_std)), rtol=1e-6)
    want = -stats.norm.logpdf(y, np.asarray(mean), np.exp(log_std)).sum(axis=1).mean()
    got = model.apply(variables, x, jnp.asarray(y), BATCH, method="loss")
    np.testing.assert_allclose(float(got), want, rtol=1e-5)


# ---------------------------------------------------------------------------------------
# Fits (compiled), shared by the tests below
# ---------------------------------------------------------------------------------------
def _gap_data(rng, n):
    x = np.concatenate([rng.uniform(-3, -1, n // 2), rng.uniform(1, 3, n - n // 2)])[:, None]
    return x, np.sin(2 * x) + NOISE_STD * rng.normal(size=x.shape)


def _plane_data(rng, n):
    x = rng.uniform(-2, 2, size=(n, 2))
    f = np.sin(x[:, :1]) * np.cos(x[:, 1:])
    return x, f + NOISE_STD * rng.normal(size=f.shape)


FIT_CONFIG = TrainConfig(learning_rate=5e-3, batch_size=100, max_epochs=150, log_every=0)
MLP_CONFIG = TrainConfig(
    learning_rate=1e-2, batch_size=50, max_epochs=60, eval_fraction=0.25, log_every=5
)
GAP_X, GAP_Y = _gap_data(np.random.default_rng(0), 400)
GAP_TEST_X, GAP_TEST_Y = _gap_data(np.random.default_rng(10), 1000)
GAP_QUERIES = {
    "train": GAP_X,
    "test": GAP_TEST_X,
    "gap": np.linspace(-0.5, 0.5, 21)[:, None],
    "far": np.concatenate([np.linspace(-9, -5, 20), np.linspace(5, 9, 20)])[:, None],
}


class Fitted(NamedTuple):
    model: Any
    result: Any
    lines: list
    pred: dict  # query name -> (mean [n, d_y], cov [n, d_y, d_y]) as NumPy


def _fit_and_predict(model, x, y, config, key, queries):
    """fit (compiled) and one jitted prediction on all query sets at once."""
    lines: list[str] = []
    with jax.disable_jit(False):
        result = fit(model, x, y, config, jax.random.key(key), log=lines.append)
        xq = jnp.asarray(np.concatenate(list(queries.values())))
        mean, cov = jax.jit(model.apply)(result.variables, xq)
    pred, start = {}, 0
    for name, q in queries.items():
        sl = slice(start, start + len(q))
        pred[name] = (np.asarray(mean[sl]), np.asarray(cov[sl]))
        start += len(q)
    return Fitted(model, result, lines, pred)


@pytest.fixture(scope="module")
def gap_fit():
    """SNGP trained on sin(2x) + noise, x in [-3, -1] ∪ [1, 3] (the sngp-1d picture)."""
    model = SNGP(out_dim=1, hidden=HIDDEN, num_features=NUM_FEATURES)
    return _fit_and_predict(model, GAP_X, GAP_Y, FIT_CONFIG, 1, GAP_QUERIES)


@pytest.fixture(scope="module")
def mlp_fit():
    """MLPRegressor on the same data, 60 epochs without a threshold, progress logged."""
    model = MLPRegressor(out_dim=1, hidden=HIDDEN)
    return _fit_and_predict(model, GAP_X, GAP_Y, MLP_CONFIG, 3, GAP_QUERIES)


def _check_fit(fitted, name, f_test, y_test):
    mean, cov = fitted.pred[name]
    std = _std(cov)
    rmse = float(np.sqrt(np.mean((mean - y_test) ** 2)))
    coverage = float(np.mean(np.abs(y_test - mean) <= 2.0 * std))
    f_rmse = float(np.sqrt(np.mean((mean - f_test) ** 2)))
    assert rmse < 2.0 * NOISE_STD, rmse
    assert f_rmse < NOISE_STD, f_rmse  # the mean is closer to f than the noise level
    assert 0.85 <= coverage <= 0.99, (coverage, NOMINAL_2SIGMA)
    assert fitted.result.epochs == FIT_CONFIG.max_epochs
    assert fitted.result.train_loss[-1] < fitted.result.train_loss[0] - 10.0


@pytest.mark.compiled
def test_fit_1d_reaches_target_rmse_and_calibrated_intervals(gap_fit):
    """Reference: held-out points of sin(2x) + N(0, 0.1²) on the data region: RMSE < 2·0.1
    and ±2σ coverage within 85–99 % of the nominal 95.45 %."""
    _check_fit(gap_fit, "test", np.sin(2 * GAP_TEST_X), GAP_TEST_Y)


@pytest.mark.compiled
def test_fit_2d_reaches_target_rmse_and_calibrated_intervals():
    """Reference: held-out points of sin(x1) cos(x2) + N(0, 0.1²): RMSE < 2·0.1 and ±2σ
    coverage within 85–99 % of the nominal 95.45 %."""
    x, y = _plane_data(np.random.default_rng(1), 600)
    x_test, y_test = _plane_data(np.random.default_rng(11), 1000)
    model = SNGP(out_dim=1, hidden=HIDDEN, num_features=NUM_FEATURES)
    fitted = _fit_and_predict(model, x, y, FIT_CONFIG, 2, {"test": x_test})
    _check_fit(fitted, "test", np.sin(x_test[:, :1]) * np.cos(x_test[:, 1:]), y_test)


@pytest.mark.compiled
def test_distance_awareness_in_gap_and_far_from_data(gap_fit):
    """Reference: the predictive std on the training inputs. In the gap (|x| <= 0.5) it is
    larger, and far from the data (|x| >= 5) much larger (towards the prior)."""
    std_data, std_gap, std_far = (_std(gap_fit.pred[k][1])[:, 0] for k in ("train", "gap", "far"))
    assert std_gap.mean() > 1.2 * std_data.mean(), (std_gap.mean(), std_data.mean())
    assert std_gap.min() > np.median(std_data)
    assert std_far.min() > 2.0 * std_data.max(), (std_far.min(), std_data.max())
    assert std_far.mean() > 3.0 * std_data.mean()


# ---------------------------------------------------------------------------------------
# Ablations, and the training loop's stopping rule and log on the MLP's fit
# ---------------------------------------------------------------------------------------
def _check_like_sngp(fitted, sngp_fitted):
    """Same shapes and dtypes as the SNGP's predictions on every query set, a positive
    variance, and a mean that has learnt sin(2x) on the training inputs."""
    for name, (mean, cov) in fitted.pred.items():
        s_mean, s_cov = sngp_fitted.pred[name]
        assert mean.shape == s_mean.shape == (len(GAP_QUERIES[name]), 1), name
        assert cov.shape == s_cov.shape == (len(GAP_QUERIES[name]), 1, 1), name
        assert mean.dtype == s_mean.dtype and cov.dtype == s_cov.dtype
        assert np.all(cov > 0)
    mean = fitted.pred["train"][0]
    assert np.sqrt(np.mean((mean - np.sin(2 * GAP_X)) ** 2)) < 0.5


@pytest.mark.compiled
def test_neural_linear_fits_and_predicts_with_sngp_shapes(gap_fit):
    """Reference: the SNGP's output shapes on the same inputs and the true function sin(2x)
    for the fit quality; without an eval split the eval loss is the train loss."""
    config = dataclasses.replace(FIT_CONFIG, max_epochs=40, learning_rate=1e-2, eval_fraction=0.0)
    model = NeuralLinear(out_dim=1, hidden=HIDDEN)
    fitted = _fit_and_predict(model, GAP_X, GAP_Y, config, 3, GAP_QUERIES)
    result = fitted.result
    assert result.epochs == 40 and result.train_loss.shape == (40,)
    np.testing.assert_array_equal(result.eval_loss, result.train_loss)
    assert result.train_loss[-1] < result.train_loss[0]
    _check_like_sngp(fitted, gap_fit)


@pytest.mark.compiled
def test_mlp_regressor_fits_and_predicts_with_sngp_shapes(gap_fit, mlp_fit):
    """Reference: the SNGP's output shapes, sin(2x), and scipy.stats.norm's NLL of the
    fitted model on the data (the MLP's loss is the Gaussian NLL)."""
    result = mlp_fit.result
    assert result.epochs == 60 and result.train_loss.shape == result.eval_loss.shape == (60,)
    assert result.train_loss[-1] < result.train_loss[0]
    _check_like_sngp(mlp_fit, gap_fit)
    m, c = mlp_fit.pred["train"]
    want = -stats.norm.logpdf(GAP_Y, m, _std(c)).sum(axis=1).mean()
    got = mlp_fit.model.apply(
        result.variables, jnp.asarray(GAP_X), jnp.asarray(GAP_Y), len(GAP_X), method="loss"
    )
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    # Aleatoric only: the same std everywhere, even far from the data.
    np.testing.assert_allclose(_std(mlp_fit.pred["far"][1]), _std(c)[0, 0], rtol=1e-6)


@pytest.mark.slow
def test_fit_logs_progress_lines(mlp_fit):
    """Reference: the returned history: one line every log_every epochs, carrying that
    epoch's train and eval losses."""
    result, lines = mlp_fit.result, mlp_fit.lines
    epochs = list(range(0, MLP_CONFIG.max_epochs, MLP_CONFIG.log_every))
    assert len(lines) == len(epochs), lines
    pattern = re.compile(r"epoch\s+(\d+)\s+train\s+(\S+)\s+eval\s+(\S+)")
    for line, epoch in zip(lines, epochs, strict=True):
        m = pattern.search(line)
        assert m, line
        assert int(m.group(1)) == epoch
        np.testing.assert_allclose(float(m.group(2)), result.train_loss[epoch], rtol=1e-4)
        np.testing.assert_allclose(float(m.group(3)), result.eval_loss[epoch], rtol=1e-4)


@pytest.mark.compiled
def test_stopping_rule_stops_exactly_when_both_losses_are_below(mlp_fit):
    """Reference: the history of the same fit run without a threshold: with stop_loss set,
    fit runs exactly up to the first epoch where train AND eval loss are below it (earlier
    epochs with only one of them below do not stop it), the histories agree, and the
    stopping epoch is logged."""
    tr, ev = mlp_fit.result.train_loss, mlp_fit.result.eval_loss

    def first_both_below(s):
        idx = np.nonzero((tr < s) & (ev < s))[0]
        return int(idx[0]) if idx.size else None

    # A threshold reached mid-run, with an earlier epoch where only one loss is below it.
    chosen = None
    for s in np.sort(np.concatenate([tr, ev])):
        e = first_both_below(s)
        if e is None or not 3 <= e <= 50 or e % MLP_CONFIG.log_every == 0:
            continue
        if np.any((tr[:e] < s) != (ev[:e] < s)):
            chosen = (float(s), e)
            break
    assert chosen is not None, "no threshold separates 'one below' from 'both below'"
    stop, e_star = chosen
    lines: list[str] = []
    res = fit(
        mlp_fit.model,
        GAP_X,
        GAP_Y,
        dataclasses.replace(MLP_CONFIG, stop_loss=stop),
        jax.random.key(3),
        log=lines.append,
    )
    assert res.epochs == e_star + 1 < MLP_CONFIG.max_epochs
    assert len(res.train_loss) == len(res.eval_loss) == res.epochs
    np.testing.assert_array_equal(res.train_loss, tr[: res.epochs])
    np.testing.assert_array_equal(res.eval_loss, ev[: res.epochs])
    assert res.train_loss[-1] < stop and res.eval_loss[-1] < stop
    assert not np.any((res.train_loss[:-1] < stop) & (res.eval_loss[:-1] < stop))
    assert f"epoch {e_star:5d}" in lines[-1]  # the stopping epoch is logged
    assert res.train_s > 0.0


# ---------------------------------------------------------------------------------------
# Bad data
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("x", "y", "message"),
    [
        (
            np.zeros((5, 1)),
            np.array([[0.0], [1.0], [np.nan], [0.0], [0.0]]),
            r"targets contain 1 NaN/inf value\(s\) \(first rows: \[2\]\)",
        ),
        (
            np.zeros((5, 1)),
            np.array([[0.0], [1.0], [np.inf], [0.0], [-np.inf]]),
            r"targets contain 2 NaN/inf",
        ),
        (np.array([[0.0], [np.nan], [1.0]]), np.zeros((3, 1)), r"inputs contain 1 NaN/inf"),
        (np.zeros((5, 1)), np.zeros((4, 1)), "inputs have 5 rows but targets have 4"),
        (np.zeros((5, 1)), np.zeros(5), "fit: targets y must have 2 dimension"),
        (np.zeros((0, 1)), np.zeros((0, 1)), "the data set is empty"),
    ],
    ids=["nan-target", "inf-target", "nan-input", "lengths", "rank", "empty"],
)
def test_fit_rejects_bad_data_with_clear_message(x, y, message):
    """Reference: the defect planted in the data; fit fails before training starts."""
    with pytest.raises(ValueError, match=message):
        fit(SNGP(hidden=(8,), num_features=8), x, y, TrainConfig(max_epochs=1), log=None)


def test_fit_rejects_data_left_empty_by_the_eval_split():
    """Reference: 2 points with eval_fraction 0.9 leave no training point; that is bad data
    (a ValueError saying so), not a 'training diverged' FloatingPointError."""
    x, y = np.array([[0.0], [1.0]]), np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match="(?i)train"):
        fit(MLPRegressor(hidden=(4,)), x, y, TrainConfig(max_epochs=2, eval_fraction=0.9), log=None)


@pytest.mark.slow  # distrax's import and an eager SNGP init take seconds
def test_sngp_predictive_distribution_scores_as_the_predictive_moments():
    """Reference: scipy's log-density at the mean and covariance ``model.apply`` returns,
    point by point."""
    from scipy import stats

    from jmbrl.models import SNGP
    from jmbrl.models.sngp import predictive_distribution

    model = SNGP(out_dim=2, hidden=(8,), num_features=16)
    x = jax.random.normal(jax.random.key(0), (4, 3))
    variables = model.init(jax.random.key(1), x)
    dist = predictive_distribution(model, variables, x)
    assert dist.batch_shape == (4,) and dist.event_shape == (2,)
    mean, cov = (np.asarray(v, dtype=np.float64) for v in model.apply(variables, x))
    y = np.asarray(jax.random.normal(jax.random.key(2), (4, 2)))
    want = [stats.multivariate_normal(mean[i], cov[i]).logpdf(y[i]) for i in range(4)]
    np.testing.assert_allclose(dist.log_prob(jnp.asarray(y)), want, rtol=1e-4)
