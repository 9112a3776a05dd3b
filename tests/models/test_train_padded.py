""":func:`jmbrl.models.train.fit`'s padded, cached training programs.

References: ``optax.adam`` stepped by hand on the model's own loss over the minibatches of
the documented shuffle (the real rows only, ``n_valid // batch_size`` steps, the KL divided
by the real number of rows); the same epoch with other padding values (they must not
matter); and jax's own count of compiled programs (a second fit on more rows of the same
size bucket compiles no training program).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jmbrl.models import SNGP
from jmbrl.models.train import (
    TrainConfig,
    _fit_programs,
    fit,
    padded_rows,
    split_variables,
)
from jmbrl.utils.stages import compile_counts

MODEL = SNGP(out_dim=1, hidden=(8,), num_features=16)


def _data(n, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    return x, (np.sin(x[:, :1]) + 0.1 * rng.normal(size=(n, 1))).astype(np.float32)


def test_padded_rows_is_a_power_of_two_of_minibatches():
    assert [padded_rows(n, 4) for n in (1, 4, 5, 8, 9, 17)] == [4, 4, 8, 8, 16, 32]
    assert padded_rows(6000, 256) == 256 * 32 and padded_rows(8192, 256) == 8192
    assert all(padded_rows(n, 1) >= n for n in range(1, 70))


def test_padded_epoch_is_the_adam_steps_on_the_real_rows_only():
    """Reference: Adam by hand over the minibatches of ``argsort(where(real, uniform, 2))``,
    ``11 // 3 = 3`` steps, each the model's loss with ``num_data = 11``; the padding (5 rows
    of zeros, or of 1e6) changes nothing."""
    n, b, pad = 11, 3, padded_rows(11, 3)
    assert pad == 12
    x, y = _data(n)
    settings = (0.05, 0.0, "constant", 0)
    init_fn, epoch_fn, _ = _fit_programs(MODEL, b, pad // b, settings)
    params, stats, consts = split_variables(MODEL.init(jax.random.key(1), x[:1]))
    key = jax.random.key(2)

    def padded(a, value):
        return jnp.asarray(np.concatenate([a, np.full((pad - n, *a.shape[1:]), value, a.dtype)]))

    outs = [
        epoch_fn(
            params, stats, init_fn(params), consts, padded(x, v), padded(y, v), jnp.int32(n), key
        )
        for v in (0.0, 1e6)
    ]
    draws = np.where(np.arange(pad) < n, np.asarray(jax.random.uniform(key, (pad,))), 2.0)
    perm = np.argsort(draws, kind="stable")
    assert set(perm[: 3 * b].tolist()) <= set(range(n))
    opt = optax.adam(0.05)
    p, s, o, losses = params, stats, opt.init(params), []
    for i in range(n // b):
        rows = perm[i * b : (i + 1) * b]

        def loss(p, s, rows=rows):
            variables = {"params": p, **s, **consts}
            xb, yb = x[rows], y[rows]
            return MODEL.apply(
                variables, xb, yb, n, method="loss", train=True, mutable=["spectral_stats"]
            )

        (value, s), grads = jax.value_and_grad(loss, has_aux=True)(p, s)
        updates, o = opt.update(grads, o, p)
        p, s = optax.apply_updates(p, updates), dict(s)
        losses.append(float(value))
    for got in outs:
        np.testing.assert_allclose(float(got[3]), np.mean(losses), rtol=1e-5)
        for a, w in zip(jax.tree.leaves(got[0]), jax.tree.leaves(p), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(w), rtol=1e-4, atol=1e-6)
        for a, w in zip(jax.tree.leaves(got[1]), jax.tree.leaves(s), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(w), rtol=1e-4, atol=1e-6)
    assert int(np.asarray(jax.tree.leaves(outs[0][2])[0])) == n // b  # Adam's step count


def test_fit_uses_only_its_data_and_learns():
    """A fit on 40 rows lowers its loss; the same rows with 10 more appended fit another
    model (the new rows matter), and refitting the 40 reproduces the first exactly."""
    config = TrainConfig(max_epochs=2, batch_size=8, learning_rate=1e-2, log_every=0)
    x, y = _data(50)
    a = fit(MODEL, x[:40], y[:40], config, jax.random.key(0), log=None)
    b = fit(MODEL, x, y, config, jax.random.key(0), log=None)
    c = fit(MODEL, x[:40], y[:40], config, jax.random.key(0), log=None)
    assert a.train_loss[-1] < a.train_loss[0]
    np.testing.assert_array_equal(a.train_loss, c.train_loss)
    assert not np.allclose(a.train_loss, b.train_loss)


@pytest.mark.compiled
def test_refit_on_more_rows_of_the_bucket_compiles_no_training_program():
    """jax's compile count: a refit on the same rows compiles nothing; one on 420 rows after
    one on 330 (264 and 336 training rows: 9 and 11 minibatches of 32, both padded to 16)
    compiles no epoch, only what the new evaluation size needs; one on 700 rows (18
    minibatches: padded to 32) compiles a new epoch, which takes longer."""
    config = TrainConfig(max_epochs=2, batch_size=32, log_every=0)
    model = SNGP(out_dim=1, hidden=(8,), num_features=24)  # not shared with the other tests
    x, y = _data(700, seed=3)

    def compiles(n):
        before = compile_counts()
        fit(model, x[:n], y[:n], config, jax.random.key(0), log=None)
        after = compile_counts()
        return after[0] - before[0], after[1] - before[1]

    compile_counts()  # installs the listener
    first = compiles(330)
    assert compiles(330) == (0, 0.0)
    grown = compiles(420)
    crossed = compiles(700)
    assert first[0] >= 3 and grown[0] <= 2, (first, grown)
    assert crossed[0] >= 1 and crossed[1] > 2 * grown[1], (grown, crossed)


@pytest.mark.parametrize("value", [0.0, 1e6])
def test_padded_evaluation_is_the_loss_of_the_real_rows(value):
    """The evaluation program on 7 real rows padded to 8 (with zeros, or with 1e6) equals the
    model's own loss on the 7 rows (the per-point ELBO with ``num_data = 20``): the padding
    drops out of the mean of the one-row losses."""
    x, y = _data(7, seed=3)
    _, _, eval_fn = _fit_programs(MODEL, 4, 2, (0.05, 0.0, "constant", 0))
    variables = MODEL.init(jax.random.key(1), x[:1])
    params, stats, consts = split_variables(variables)

    def padded(a):
        return jnp.asarray(np.concatenate([a, np.full((1, *a.shape[1:]), value, a.dtype)]))

    got = eval_fn(params, stats, consts, padded(x), padded(y), jnp.float32(7), jnp.int32(20))
    want = MODEL.apply(variables, x, y, 20, method="loss", train=False)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-5)
