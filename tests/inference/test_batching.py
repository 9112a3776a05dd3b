"""Batching and compilation: ``vmap`` over Gaussians equals per-element calls, and jit agrees
with jit disabled.

References: the unbatched calls themselves (per-element loop) and the eager (``jax.disable_jit``)
evaluation of the same function. The step under test is a miniature I2C filter step built only
from the public API: policy propagation -> joint -> cost nudge -> dynamics propagation ->
the conditional (controller).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.inference import (
    GaussHermite,
    Gaussian,
    Linearization,
    cubature,
    joint,
    linear_conditional,
    nudge,
    propagate,
)
from tests.inference.references import random_spd

MEANS = np.array([[0.3, -0.2], [1.0, 0.5], [-0.7, 2.0]])
COVS = np.stack([random_spd(2, seed=s, scale=0.5) for s in (40, 41, 42)])
ALPHAS = np.array([0.0, 0.5, 2.0])


def batch() -> Gaussian:
    return Gaussian(jnp.asarray(MEANS), jnp.asarray(COVS))


def element(i: int) -> Gaussian:
    return Gaussian(jnp.asarray(MEANS[i]), jnp.asarray(COVS[i]))


def model(x):
    """A pendulum-like nonlinear map [2] -> [2]."""
    return jnp.array([x[0] + 0.1 * x[1], x[1] - 0.5 * jnp.sin(x[0])])


def cost(z):
    return (jnp.cos(z[0]) - 1.0) ** 2 + 0.1 * z[1] ** 2 + 0.1 * z[2] ** 2


def policy(x):
    return jnp.array([-0.8 * x[0] - 0.2 * x[1]])


def filter_step(g: Gaussian, alpha):
    """One I2C-like step: the joint state-action, its nudge, the next state, the controller."""
    action, cross, ok_u = propagate(policy, g, cubature())
    z = joint(g, action, cross)
    nudged = nudge(cost, z, alpha, GaussHermite(3))
    nxt, _, ok_x = propagate(
        lambda zz: model(zz[:2]) + jnp.array([0.0, 0.05]) * zz[2], nudged.posterior, cubature()
    )
    controller = linear_conditional(nudged.posterior, [0, 1])
    return nxt, controller, nudged.ess, ok_u & ok_x & nudged.ok


def _assert_trees_close(a, b, rtol, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.mark.x64
@pytest.mark.parametrize(
    "rule",
    [Linearization(), cubature()],
    ids=["linearization", "cubature"],
)
@pytest.mark.slow
def test_vmap_propagate_equals_per_element_calls(rule):
    """Reference: the per-element loop, both eager: the eager vmap path of fast-mode callers."""
    out = jax.vmap(lambda g: propagate(model, g, rule))(batch())
    for i in range(3):
        _assert_trees_close(
            jax.tree.map(lambda a, i=i: a[i], out),
            propagate(model, element(i), rule),
            rtol=1e-12,
            atol=1e-14,
        )


def _eager_per_element():
    """The reference: the unbatched step, element by element, with jit disabled (float64)."""
    with jax.enable_x64(True), jax.disable_jit(True):
        outs = [filter_step(element(i), ALPHAS[i]) for i in range(3)]
        return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *outs)


@pytest.mark.x64
@pytest.mark.slow
def test_compiled_batched_step_equals_eager_per_element_calls():
    """Reference: the eager (jax.disable_jit) per-element loop. jax.jit(jax.vmap(step)) over a
    batch of 3 Gaussians and temperatures agrees to 1e-12: vmap equals the loop, and the
    compiled program equals the eager one."""
    ref = _eager_per_element()
    with jax.disable_jit(False):
        compiled = jax.jit(jax.vmap(filter_step))(batch(), jnp.asarray(ALPHAS))
    _assert_trees_close(compiled, ref, rtol=1e-12, atol=1e-12)
    assert compiled[0].mean.dtype == jnp.float64
    assert bool(jnp.all(compiled[-1]))


@pytest.mark.parametrize("rule", [cubature(), GaussHermite(3)], ids=["cubature", "gh3"])
def test_float32_compiled_batch_matches_float64_per_element_calls(rule):
    """Reference: the float64 eager per-element propagation; the default-dtype (float32)
    jax.jit(jax.vmap(propagate)) keeps float32 and agrees to float32 accuracy (2e-5)."""
    with jax.enable_x64(True), jax.disable_jit(True):
        ref = [propagate(model, element(i), rule) for i in range(3)]
        ref = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *ref)
    g32 = Gaussian(jnp.asarray(MEANS, jnp.float32), jnp.asarray(COVS, jnp.float32))
    with jax.disable_jit(False):
        out = jax.jit(jax.vmap(lambda g: propagate(model, g, rule)))(g32)
    assert out.output.mean.dtype == jnp.float32 and out.cross_cov.dtype == jnp.float32
    np.testing.assert_array_equal(out.ok, [True] * 3)
    _assert_trees_close(out.output, ref.output, rtol=2e-5, atol=2e-5)
    _assert_trees_close(out.cross_cov, ref.cross_cov, rtol=2e-5, atol=2e-5)


@pytest.mark.x64
def test_jit_flags_only_the_bad_element_of_a_batch():
    """A batch with one covariance that is not PD: under jit only that element is flagged and
    every output stays finite (no NaN leaks into the good elements)."""
    covs = COVS.copy()
    covs[1] = np.array([[1.0, 2.0], [2.0, 1.0]])
    with jax.disable_jit(False):
        out = jax.jit(jax.vmap(lambda g: propagate(model, g, cubature())))(
            Gaussian(jnp.asarray(MEANS), jnp.asarray(covs))
        )
    np.testing.assert_array_equal(out.ok, [True, False, True])
    assert np.all(np.isfinite(np.asarray(out.output.cov)))
    _assert_trees_close(
        jax.tree.map(lambda a: a[0], out), propagate(model, element(0), cubature()), 1e-12, 1e-14
    )
