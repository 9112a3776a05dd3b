"""Independent training runs (seeds) in one program, the seed axis sharded over devices.

A seed is a batch axis like the others: ``jax.vmap`` of :func:`jmbrl.models.train.make_epoch_fn`
over the per-seed parameters, optimiser states and keys trains one SNGP per seed on the same
data, and ``jit`` over seed-sharded inputs runs each device's seeds there (no collective).

Reference: each seed trained alone, one after the other, on one device (the same epochs).
Runs in a subprocess because the number of (CPU) devices is fixed when JAX starts
(``--xla_force_host_platform_device_count=2``).
"""

from __future__ import annotations

import textwrap

import pytest

from tests.subprocess_script import run_json_script

SCRIPT = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np, optax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from jmbrl.models import SNGP
    from jmbrl.models.train import make_epoch_fn, model_loss, split_variables

    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, (160, 2)).astype(np.float32)
    y = (np.sin(x[:, :1]) * np.cos(x[:, 1:]) + 0.1 * rng.normal(size=(160, 1))).astype(np.float32)
    x, y = jnp.asarray(x), jnp.asarray(y)
    model = SNGP(out_dim=1, hidden=(16,), num_features=32)
    opt = optax.adam(3e-3)
    epoch = make_epoch_fn(model_loss(model, 160), opt, batch_size=40, num_batches=4)
    seeds, epochs = 4, 3

    # The epoch keys travel between the two sharded programs as raw uint32 key data.
    def init(key):  # one run: its variables, optimiser state and epoch keys (raw data)
        init_key, epoch_key = jax.random.split(key)
        params, stats, consts = split_variables(model.init(init_key, x[:1]))
        epoch_keys = jax.random.key_data(jax.random.split(epoch_key, epochs))
        return params, stats, opt.init(params), consts, epoch_keys

    def train(params, stats, opt_state, consts, keys):  # -> final params, losses [epochs]
        losses = []
        for e in range(epochs):
            key = jax.random.wrap_key_data(keys[e])
            params, stats, opt_state, loss = epoch(params, stats, opt_state, consts, x, y, key)
            losses.append(loss)
        return params, jnp.stack(losses)

    keys = jax.random.split(jax.random.key(0), seeds)
    # reference: one seed at a time on one device
    ref = [jax.jit(train)(*jax.jit(init)(k)) for k in keys]
    ref_losses = np.stack([np.asarray(l) for _, l in ref])

    # all seeds in one program, the seed axis sharded over the devices
    mesh = Mesh(np.array(jax.devices()), ("seed",))
    by_seed = NamedSharding(mesh, P("seed"))
    state = jax.jit(jax.vmap(init), out_shardings=by_seed)(jax.device_put(keys, by_seed))
    params, losses = jax.jit(jax.vmap(train))(*state)
    diff_params = max(
        float(np.max(np.abs(np.asarray(a)[i] - np.asarray(b))))
        for i, (p_i, _) in enumerate(ref)
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p_i))
    )
    print(json.dumps({
        "devices": len(jax.devices()),
        "loss_shards": len(losses.addressable_shards),
        "loss_shard_seeds": [s.data.shape[0] for s in losses.addressable_shards],
        "param_devices": min(len(a.sharding.device_set) for a in jax.tree.leaves(params)),
        "losses": np.asarray(losses).tolist(), "ref_losses": ref_losses.tolist(),
        "loss_max_abs_diff": float(np.max(np.abs(np.asarray(losses) - ref_losses))),
        "param_max_abs_diff": diff_params,
    }))
    """
)


@pytest.mark.compiled
def test_seeds_shard_across_two_devices():
    """Four SNGP runs, the seed axis sharded over two CPU devices (two seeds each): the loss
    curves and final parameters equal the runs trained one by one (float32 rounding), and the
    runs differ from each other (the seeds matter)."""
    # ~15 s alone. It once hung in about two of three runs: jaxlib's LAPACK gesdd deadlocked
    # when both devices ran the SNGP init's SVD at once; the init now uses gesvd
    # (jmbrl/models/features.py), and a hang here is that bug back, so no retries.
    r = run_json_script(SCRIPT, host_devices=2, timeout=120)
    assert r["devices"] == 2
    assert r["loss_shards"] == 2 and r["loss_shard_seeds"] == [2, 2]
    assert r["param_devices"] == 2
    assert r["loss_max_abs_diff"] <= 1e-5, r
    assert r["param_max_abs_diff"] <= 1e-5, r
    first_epoch = [curve[0] for curve in r["ref_losses"]]
    assert len(set(first_epoch)) == 4  # four different runs
    assert all(curve[-1] < curve[0] for curve in r["ref_losses"])
