"""The loop's data collection shards its episodes across devices with ``jax.sharding``.

Reference: the same :func:`jmbrl.loop.collect` call on unsharded initial states. Runs in a
subprocess because the number of (CPU) devices is fixed when JAX starts
(``--xla_force_host_platform_device_count=2``).
"""

from __future__ import annotations

import textwrap

import pytest

from tests.subprocess_script import run_json_script

SCRIPT = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from jmbrl.envs import make
    from jmbrl.loop import collect

    env = make("Pendulum-v0")
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    policy = lambda key, x, t: -0.5 * x[1:2]                      # a state policy [n] -> [1]
    x0 = jax.vmap(lambda k: env.sample_initial_state(env.params, k))(
        jax.random.split(jax.random.key(3), 8))
    kwargs = dict(dither_std=0.3, dither_correlation=0.5)
    single = collect(env, policy, jax.random.key(0), 8, 60, x0=x0, **kwargs)
    sharded = collect(env, policy, jax.random.key(0), 8, 60,
                      x0=jax.device_put(x0, NamedSharding(mesh, P("batch"))), **kwargs)
    diff = max(float(jnp.max(jnp.abs(a - b)))
               for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(sharded)))
    states = sharded.trajectory.states
    print(json.dumps({
        "devices": len(jax.devices()),
        "state_shards": len(states.addressable_shards),
        "shard_episodes": [s.data.shape[0] for s in states.addressable_shards],
        "transitions": int(sharded.transitions.states.shape[0]),
        "max_abs_diff": diff,
        "dithered": float(jnp.std(single.trajectory.actions)),
    }))
    """
)


@pytest.mark.compiled
def test_collect_shards_its_episodes_across_two_devices():
    """Eight dithered pendulum episodes, the initial states sharded over two CPU devices: the
    trajectories are sharded four and four and equal the unsharded collection."""
    r = run_json_script(SCRIPT, host_devices=2)
    assert r["devices"] == 2
    assert r["state_shards"] == 2 and r["shard_episodes"] == [4, 4]
    assert r["transitions"] == 8 * 60
    assert r["max_abs_diff"] <= 1e-5, r
    assert r["dithered"] > 0
