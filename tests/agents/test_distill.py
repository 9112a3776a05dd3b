"""Tests of the moment-matching distillation (:mod:`jmbrl.agents.distill`, thesis §5.1.6.1).

References: distrax's closed-form KL between multivariate normals, a direct NumPy computation
of the data set (Cholesky factor and ``+-sqrt(n)`` columns for the cubature points), set
disjointness of the split, and the gains of a linear controller family.
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.agents.distill import (
    DistillConfig,
    DistillData,
    distillation_data,
    distilled_policy,
    fit_moment_matching,
    mm_loss,
    split_rows,
    validate_distillation_data,
)
from jmbrl.agents.sngp_policy import as_policy, load_sngp_policy, save_sngp_policy
from jmbrl.control import TVLGC
from jmbrl.inference import Gaussian
from jmbrl.models import SNGP, blr


class FakeI2C(NamedTuple):
    controller: TVLGC
    posterior: Gaussian


def _spd(rng, shape, d, scale=0.3, floor=0.05):
    a = rng.normal(size=(*shape, d, d)) * scale
    return a @ np.swapaxes(a, -1, -2) + floor * np.eye(d)


def _fake(
    N=3, T=4, n=2, m=1, seed=0, bounds=False, K=None, k=None, state_mean=None, action_var=None
):
    rng = np.random.default_rng(seed)
    K = rng.normal(size=(N, T, m, n)) if K is None else np.broadcast_to(K, (N, T, m, n))
    k = rng.normal(size=(N, T, m)) if k is None else np.broadcast_to(k, (N, T, m))
    U = _spd(rng, (N, T), m, 0.2, 0.02)
    if action_var is not None:
        U = np.broadcast_to(action_var * np.eye(m), (N, T, m, m))
    mean = rng.normal(size=(N, T, n + m))
    if state_mean is not None:
        mean[..., :n] = state_mean
    cov = _spd(rng, (N, T), n + m, 0.2, 0.01)
    low = high = None
    if bounds:
        low, high = np.full((N, T, m), -0.5), np.full((N, T, m), 0.5)
    ctrl = TVLGC(*(jnp.asarray(a) for a in (K, k, U)), low=low, high=high)
    return FakeI2C(ctrl, Gaussian(jnp.asarray(mean), jnp.asarray(cov)))


def _distrax_kl(mean_p, cov_p, mean_q, cov_q):
    p = distrax.MultivariateNormalFullCovariance(mean_p, cov_p)
    q = distrax.MultivariateNormalFullCovariance(mean_q, cov_q)
    return np.asarray(p.kl_divergence(q))


@pytest.mark.x64
@pytest.mark.slow
def test_moment_matching_loss_equals_distrax_kl():
    """Reference: distrax's KL[N(target) || N(prediction)], averaged over the batch, both for
    the loss on random Gaussians and for the loss the training uses on an SNGP's
    predictive."""
    rng = np.random.default_rng(1)
    P, m = 7, 3
    mp, mq = rng.normal(size=(P, m)), rng.normal(size=(P, m))
    cp, cq = _spd(rng, (P,), m), _spd(rng, (P,), m)
    ref = _distrax_kl(mp, cp, mq, cq)
    got = blr.moment_matching_loss(mq, cq, mp, cp)  # (prediction, target)
    np.testing.assert_allclose(got, ref.mean(), rtol=1e-10)

    model = SNGP(out_dim=2, hidden=(8, 8), num_features=16)
    x = jnp.asarray(rng.normal(size=(P, 3)))
    variables = model.init(jax.random.key(0), x[:1])
    variables = jax.tree.map(  # a non-trivial head (zero mean, identity S at init)
        lambda a: a + 0.1 * jnp.asarray(rng.normal(size=a.shape)), variables
    )
    tm, tc = rng.normal(size=(P, 2)), _spd(rng, (P,), 2)
    pred_mean, pred_cov = model.apply(variables, x)
    ref = _distrax_kl(tm, tc, np.asarray(pred_mean), np.asarray(pred_cov))
    got = mm_loss(model, variables, x, jnp.asarray(tm), jnp.asarray(tc))
    np.testing.assert_allclose(got, ref.mean(), rtol=1e-9)


@pytest.mark.x64
@pytest.mark.parametrize("with_points", [True, False])
@pytest.mark.parametrize("bounds", [False, True])
def test_distillation_data_matches_numpy(with_points, bounds):
    """Reference: per (i, t), the state marginal's mean and its 2n cubature points
    ``mu +- sqrt(n) chol(S) e_j`` from numpy's Cholesky, each labelled with
    ``clip(K s + k)`` and ``U``; the encode is applied to the states."""
    N, T, n, m = 3, 4, 2, 2
    res = _fake(N, T, n, m, bounds=bounds)

    def encode(s):
        return jnp.concatenate([jnp.sin(s), jnp.cos(s)], axis=-1)

    data = distillation_data(res, encode=encode, sigma_points=with_points)
    K, k, U = (np.asarray(a) for a in res.controller[:3])
    mu = np.asarray(res.posterior.mean)[..., :n]
    S = np.asarray(res.posterior.cov)[..., :n, :n]
    p = 2 * n + 1 if with_points else 1
    assert data.inputs.shape == (N * T * p, 2 * n)
    assert data.target_mean.shape == (N * T * p, m)
    assert data.target_cov.shape == (N * T * p, m, m)
    row = 0
    for i in range(N):
        for t in range(T):
            L = np.linalg.cholesky(S[i, t])
            pts = [mu[i, t]]
            if with_points:
                pts += [mu[i, t] + np.sqrt(n) * L[:, j] for j in range(n)]
                pts += [mu[i, t] - np.sqrt(n) * L[:, j] for j in range(n)]
            for s in pts:
                a = K[i, t] @ s + k[i, t]
                if bounds:
                    a = np.clip(a, -0.5, 0.5)
                np.testing.assert_allclose(
                    data.inputs[row], np.concatenate([np.sin(s), np.cos(s)]), atol=1e-12
                )
                np.testing.assert_allclose(data.target_mean[row], a, atol=1e-12)
                np.testing.assert_allclose(data.target_cov[row], U[i, t], atol=1e-15)
                assert data.groups[row] == i
                row += 1
    assert row == data.inputs.shape[0]
    if bounds:
        assert np.any(np.abs(data.target_mean) == 0.5)  # the clip was exercised


def test_controller_split_holds_out_whole_controllers():
    """No row of a held-out controller (sigma points included) is in the training set; the
    two index sets partition the rows. The random split is a partition too."""
    data = distillation_data(_fake(N=10, T=3))
    tr, ev = split_rows(data.groups, 0.3, "controller", jax.random.key(3))
    held = set(data.groups[ev].tolist())
    assert len(held) == 3
    assert held.isdisjoint(set(data.groups[tr].tolist()))
    assert np.array_equal(np.sort(np.concatenate([tr, ev])), np.arange(data.groups.size))
    tr, ev = split_rows(data.groups, 0.25, "random", jax.random.key(3))
    assert ev.size == round(0.25 * data.groups.size)
    assert np.intersect1d(tr, ev).size == 0
    assert tr.size + ev.size == data.groups.size
    tr, ev = split_rows(data.groups, 0.0)
    assert ev.size == 0 and tr.size == data.groups.size


@pytest.mark.compiled
def test_fit_uses_the_held_out_split():
    """The evaluation rows of the fit are exactly the rows of the held-out controllers."""
    data = distillation_data(_fake(N=4, T=2))
    model = SNGP(out_dim=1, hidden=(4,), num_features=8)
    cfg = DistillConfig(max_epochs=1, batch_size=32, eval_fraction=0.25, log_every=0)
    out = fit_moment_matching(model, data, cfg, jax.random.key(0), log=None)
    assert np.unique(data.groups[out.eval_index]).size == 1
    assert np.intersect1d(data.groups[out.eval_index], data.groups[out.train_index]).size == 0
    assert out.epochs == 1 and np.isfinite(out.train_loss[0]) and np.isfinite(out.eval_loss[0])


@pytest.mark.compiled
def test_distils_a_linear_controller_family():
    """Reference: the common gains. Controllers ``u = K s + k`` (the same K, k for all, at
    states spread over the plane) distilled into a small SNGP: the loss gets low and the
    predicted mean matches ``K s + k`` on the held-out controllers' states."""
    N, T, n, m = 12, 10, 2, 1
    K = np.array([[[0.8, -0.5]]])
    k = np.array([[0.2]])
    rng = np.random.default_rng(4)
    states = rng.uniform(-1.5, 1.5, size=(N, T, n))
    res = _fake(N, T, n, m, K=K, k=k, state_mean=states, action_var=0.01)
    data = distillation_data(res)
    model = SNGP(out_dim=m, hidden=(32, 32), num_features=64)
    cfg = DistillConfig(
        learning_rate=3e-3, batch_size=64, max_epochs=300, stop_loss=5e-3, log_every=0
    )
    out = fit_moment_matching(model, data, cfg, jax.random.key(0), log=None)
    assert out.eval_index.size > 0
    assert out.train_loss[-1] < 1e-2 and out.eval_loss[-1] < 1e-2, (
        out.train_loss[-1],
        out.eval_loss[-1],
    )
    act = as_policy(distilled_policy(model, out.variables, state_dim=n))
    s_eval = data.inputs[out.eval_index]
    pred = np.asarray(jax.vmap(act, in_axes=(None, 0, None))(jax.random.key(0), s_eval, 0))
    ref = s_eval @ K[0].T + k[0]
    assert np.max(np.abs(pred - ref)) < 0.05, np.max(np.abs(pred - ref))
    assert np.mean(np.abs(pred - ref)) < 0.02, np.mean(np.abs(pred - ref))


@pytest.mark.slow
def test_policy_clips_to_bounds():
    """The policy is the predictive mean, clipped (reference: ``model.apply`` and np.clip)."""
    model = SNGP(out_dim=2, hidden=(4,), num_features=8)
    variables = model.init(jax.random.key(0), jnp.zeros((1, 3)))
    variables = jax.tree.map(lambda a: a + 0.5, variables)
    obs = jnp.array([0.3, -1.0, 2.0])
    mean = np.asarray(model.apply(variables, obs[None])[0][0])
    low, high = mean.min() + 1e-3, mean.max() - 1e-3
    act = as_policy(distilled_policy(model, variables, 3, low=low, high=high))
    np.testing.assert_allclose(act(jax.random.key(0), obs, 0), np.clip(mean, low, high))


@pytest.mark.slow
def test_distilled_policy_encodes_angles_and_survives_its_checkpoint(tmp_path):
    """Reference: ``model.apply`` at ``(theta_dot, sin theta, cos theta)``, the encoding of
    the data (``encode_angles(x, (0,))``), clipped; the :class:`PolicyModel` saved and
    loaded again acts the same and records the encoding and the bounds."""
    model = SNGP(out_dim=1, hidden=(4,), num_features=8)
    variables = model.init(jax.random.key(1), jnp.zeros((1, 3)))
    variables = jax.tree.map(lambda a: a + 0.3, variables)
    x = jnp.array([0.4, -1.2])
    enc = jnp.array([[-1.2, np.sin(0.4), np.cos(0.4)]])
    mean = float(model.apply(variables, enc)[0][0, 0])
    pm = distilled_policy(model, variables, 2, (0,), low=-abs(mean) / 2, high=abs(mean) / 2)
    want = np.clip(mean, -abs(mean) / 2, abs(mean) / 2)
    np.testing.assert_allclose(as_policy(pm)(None, x, 0), [want], rtol=1e-6)
    save_sngp_policy(tmp_path / "policy", pm, env_id="Pendulum-v0")
    loaded, info = load_sngp_policy(tmp_path / "policy")
    assert loaded.angle_dims == (0,) and info["state_dim"] == 2
    assert (loaded.low, loaded.high) == (pm.low, pm.high)
    np.testing.assert_array_equal(as_policy(loaded)(None, x, 0), as_policy(pm)(None, x, 0))


def test_bad_input_raises_clear_errors():
    res = _fake()
    bad_k = res._replace(controller=res.controller._replace(k=res.controller.k[:, :-1]))
    with pytest.raises(ValueError, match="controller.k has shape"):
        distillation_data(bad_k)
    bad_post = res._replace(posterior=Gaussian(res.posterior.mean[..., :-1], res.posterior.cov))
    with pytest.raises(ValueError, match="posterior.mean has shape"):
        distillation_data(bad_post)
    nan_post = res._replace(
        posterior=Gaussian(res.posterior.mean.at[0, 1, 0].set(jnp.nan), res.posterior.cov)
    )
    with pytest.raises(ValueError, match="non-finite"):
        distillation_data(nan_post)
    not_pd = res._replace(
        posterior=Gaussian(res.posterior.mean, res.posterior.cov.at[1, 2].set(-1.0))
    )
    with pytest.raises(ValueError, match="not positive definite"):
        distillation_data(not_pd)

    data = distillation_data(res)
    with pytest.raises(ValueError, match="target_cov must be"):
        validate_distillation_data(data.inputs, data.target_mean, data.target_cov[:-1], data.groups)
    with pytest.raises(ValueError, match="inputs has non-finite"):
        x = data.inputs.copy()
        x[3, 0] = np.nan
        validate_distillation_data(x, *data[1:])
    with pytest.raises(ValueError, match="target_cov is not positive definite"):
        validate_distillation_data(*data[:2], np.zeros_like(data.target_cov), data.groups)
    with pytest.raises(ValueError, match="split_by"):
        split_rows(data.groups, 0.2, "time")
    with pytest.raises(ValueError, match="at least 2 controllers"):
        split_rows(np.zeros(5, int), 0.2, "controller")
    with pytest.raises(ValueError, match="out_dim"):
        fit_moment_matching(SNGP(out_dim=3), DistillData(*data), log=None)
