"""The shared training pieces of :mod:`jmbrl.models.train`: the epoch factory, for any loss.

References: a Python loop of plain ``optax`` steps over the same shuffle (the epoch must be
exactly those steps, whatever the number of batch arrays and their shapes), a counting loss
for the train-mode collections carried between the steps, and the jaxpr of the epoch (one
``lax.scan`` over the minibatches, not a Python loop unrolled into the program).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jmbrl.models.train import make_epoch_fn, split_variables


def _weighted_lsq(variables, x, y, w, train=True, mutable=()):
    """Mean over the batch of ``r^T w r`` with ``r = y - x W``: ``x [b, d], y [b, k],
    w [b, k, k]`` (three batch arrays, one of them ``[b, k, k]``)."""
    r = y - x @ variables["params"]["W"]
    loss = jnp.mean(jnp.einsum("bi,bij,bj->b", r, w, r))
    if mutable:
        stats = variables["spectral_stats"]
        return loss, {"spectral_stats": {"calls": stats["calls"] + 1}}
    return loss


def _data(n=11, d=3, k=2):
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(n, d)), rng.normal(size=(n, k))
    a = rng.normal(size=(n, k, k))
    return x, y, a @ np.swapaxes(a, -1, -2) + np.eye(k)


@pytest.mark.x64
def test_one_epoch_is_the_optax_steps_over_the_shuffled_minibatches():
    """Reference: ``optax.adam`` stepped by hand on the minibatches of
    ``permutation(key, n)[:num_batches * batch_size]`` in order (the last 2 of 11 rows
    dropped); the epoch's loss is the mean of the minibatch losses."""
    x, y, w = _data()
    batch_size, num_batches = 3, 3
    opt = optax.adam(0.1)
    params = {"W": jnp.zeros((3, 2))}
    key = jax.random.key(4)
    epoch = make_epoch_fn(_weighted_lsq, opt, batch_size, num_batches)
    got, stats, _, loss = epoch(params, {}, opt.init(params), {}, x, y, w, key)
    assert stats == {}

    perm = np.asarray(jax.random.permutation(key, x.shape[0]))[: batch_size * num_batches]
    want, state, losses = params, opt.init(params), []
    for b in range(num_batches):
        rows = perm[b * batch_size : (b + 1) * batch_size]

        def batch_loss(p, rows=rows):
            return _weighted_lsq({"params": p}, x[rows], y[rows], w[rows])

        value, grads = jax.value_and_grad(batch_loss)(want)
        updates, state = opt.update(grads, state, want)
        want = optax.apply_updates(want, updates)
        losses.append(value)
    np.testing.assert_allclose(got["W"], want["W"], rtol=1e-12)
    np.testing.assert_allclose(loss, np.mean(losses), rtol=1e-12)


def test_train_mode_collections_are_carried_through_the_steps():
    """Reference: a loss that counts its train-mode calls in ``spectral_stats``; after an
    epoch of 4 minibatches the count is 4 (each step sees the previous step's update), and
    the constants come through :func:`split_variables` untouched."""
    x, y, w = _data(n=8)
    variables = {
        "params": {"W": jnp.zeros((3, 2))},
        "spectral_stats": {"calls": jnp.zeros((), jnp.int32)},
        "rff": {"omega": jnp.ones(2)},
    }
    params, stats, consts = split_variables(variables)
    assert set(stats) == {"spectral_stats"} and set(consts) == {"rff"}
    opt = optax.sgd(0.01)
    epoch = make_epoch_fn(_weighted_lsq, opt, 2, 4)
    _, stats, _, _ = epoch(params, stats, opt.init(params), consts, x, y, w, jax.random.key(0))
    assert int(stats["spectral_stats"]["calls"]) == 4


def test_the_epoch_is_one_scan_over_the_minibatches():
    """Reference: the epoch's jaxpr holds exactly one ``scan`` of ``num_batches`` steps."""
    x, y, w = _data(n=12)
    opt = optax.adam(0.1)
    params = {"W": jnp.zeros((3, 2))}
    epoch = make_epoch_fn(_weighted_lsq, opt, 3, 4)
    with jax.disable_jit(False):
        jaxpr = jax.make_jaxpr(epoch)(params, {}, opt.init(params), {}, x, y, w, jax.random.key(0))
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1 and scans[0].params["length"] == 4


def test_a_minibatch_sharding_constrains_the_minibatches_and_changes_no_value():
    """Reference: the epoch without the constraint. On a one-device mesh the constrained
    epoch gives the same numbers bit for bit, and its jaxpr constrains each of the three
    minibatch stacks (what lets XLA split a minibatch over the devices of a larger mesh)."""
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    x, y, w = _data(n=12)
    opt = optax.adam(0.1)
    params = {"W": jnp.zeros((3, 2))}
    args = (params, {}, opt.init(params), {}, x, y, w, jax.random.key(1))
    sharding = NamedSharding(Mesh(jax.devices()[:1], ("batch",)), P(None, "batch"))
    plain = make_epoch_fn(_weighted_lsq, opt, 3, 4)
    sharded = make_epoch_fn(_weighted_lsq, opt, 3, 4, minibatch_sharding=sharding)
    with jax.disable_jit(False):
        want, got = jax.jit(plain)(*args), jax.jit(sharded)(*args)
        jaxpr = jax.make_jaxpr(sharded)(*args)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    constraints = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "sharding_constraint"]
    assert len(constraints) == 3
