"""JAX hygiene of the environments (``docs/environments.md`` §5 test 11).

Both pendulum parameter sets and the Qube (one and two substeps per control step, both
rewards). Independent references used here:

* the same computation with jit disabled (``jax.disable_jit()``) vs compiled, float32 and
  float64;
* per-element evaluation vs ``vmap``;
* central finite differences (float64) for ``grad`` / ``jacfwd``;
* brax's own training wrappers (``VmapWrapper`` + ``EpisodeWrapper`` + ``AutoResetWrapper``)
  and their documented episode semantics; jit's trace cache (``_cache_size``);
* the closed-form dependence of the pendulum step on g (θ̇' is affine in g).
"""

from __future__ import annotations

import contextlib
import io
import math
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.envs import make, pendulum, qube, rollout
from jmbrl.envs.pendulum import PendulumParams

with contextlib.redirect_stdout(io.StringIO()):  # brax/mjx print "Failed to import warp"
    from brax.envs.wrappers import training

# (registry id, make kwargs)
ENVS = [
    ("Pendulum-v0", {}),
    ("GymPendulum-v1", {}),
    ("Qube-100-v0", {}),
    ("Qube-500-v0", {"reward": "modified"}),
]
ENV_NAMES = ["thesis-pendulum", "gym-pendulum", "Qube-100", "Qube-500-modified"]

# The costlier 1024-batch and brax-wrapper tests use one Qube, the thesis's Qube-500 with
# its modified reward; Qube-100 (two substeps per control step) runs in the jit-vs-eager,
# derivative and error tests.
MAIN = [ENVS[0], ENVS[1], ENVS[3]]
MAIN_NAMES = [ENV_NAMES[0], ENV_NAMES[1], ENV_NAMES[3]]


def _make(env_id, kwargs):
    return make(env_id, **kwargs)


def _action_max(env):
    params = env.params
    return float(params.max_torque) if isinstance(params, PendulumParams) else float(params.act_max)


def _tols(x64):
    return dict(rtol=1e-12, atol=1e-12) if x64 else dict(rtol=2e-5, atol=2e-5)


def _assert_trees_close(a, b, **tol):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for la, lb in zip(leaves_a, leaves_b):
        assert la.shape == lb.shape and la.dtype == lb.dtype
        np.testing.assert_allclose(np.asarray(la), np.asarray(lb), **tol)


# ---------------------------------------------------------------------------------------
# 1. jit vs eager, and jit(step) traces once
# ---------------------------------------------------------------------------------------
# float32 for the three main envs; float64 for the thesis pendulum (I2C runs it in float64)
# and the two-substep Qube. Eager steps cost ~10-40 ms each with jit disabled.
JIT_CASES = [
    pytest.param(env_id, kwargs, False, id=f"{name}-float32")
    for (env_id, kwargs), name in zip(MAIN, MAIN_NAMES)
] + [
    pytest.param(*ENVS[0], True, id="thesis-pendulum-x64", marks=pytest.mark.x64),
    pytest.param(*ENVS[2], True, id="Qube-100-x64", marks=pytest.mark.x64),
]
HORIZON = 50


@pytest.mark.parametrize(("env_id", "kwargs", "x64"), JIT_CASES)
@pytest.mark.slow
def test_jit_matches_eager_and_step_traces_once(env_id, kwargs, x64):
    """References: (a) the same 50-step roll-out (reset included) with jit disabled,
    written as a plain Python loop of ``reset`` / ``step`` (rollout's documented key use:
    reset with the first half of ``split(key)``), random actions up to 1.5x the action
    bound so the clip is exercised; (b) every leaf of the State (pipeline_state, obs,
    reward, done, info) of a jitted step vs the eager step; (c) jit's trace cache: reset()
    and step() return identical avals (no weak types), so ``jax.jit(env.step)`` traces
    exactly once for two chained calls. Tolerance: float32 XLA may fuse / contract
    differently from op-by-op execution (~1e-6 relative after 50 steps); float64 ~1e-15."""
    env = _make(env_id, kwargs)
    amax = _action_max(env)
    actions = jax.random.uniform(
        jax.random.key(1), (HORIZON, 1), minval=-1.5 * amax, maxval=1.5 * amax
    )
    actions_np = np.asarray(actions)  # numpy indexing below: no per-index slice compiles

    def policy(key, obs, t):
        del key
        return actions[t].astype(obs.dtype)

    key = jax.random.key(2)
    with jax.disable_jit(False):
        compiled = jax.jit(lambda k: rollout(env, policy, k, HORIZON))(key)
    with jax.disable_jit():
        eager_states = [env.reset(jax.random.split(key)[0])]
        for t in range(HORIZON):
            eager_states.append(env.step(eager_states[-1], jnp.asarray(actions_np[t])))
    dtype = jnp.float64 if x64 else jnp.float32
    assert compiled.states.dtype == dtype
    assert compiled.states.shape == (HORIZON + 1, 2 if "Pendulum" in env_id else 4)
    assert np.abs(actions_np).max() > amax  # the clip is exercised
    tol = _tols(x64)
    stack = lambda f: np.stack([f(s) for s in eager_states])  # noqa: E731
    np.testing.assert_allclose(compiled.states, stack(lambda s: s.pipeline_state), **tol)
    np.testing.assert_allclose(compiled.observations, stack(lambda s: s.obs), **tol)
    np.testing.assert_allclose(compiled.rewards, stack(lambda s: s.reward)[1:], **tol)
    np.testing.assert_array_equal(compiled.dones, stack(lambda s: s.done)[1:])
    np.testing.assert_array_equal(compiled.actions, actions_np)

    s0, s1, s2 = eager_states[:3]
    with jax.disable_jit(False):
        # chex raises AssertionError on a second trace (a recompile); its counter is keyed
        # by the function, which the parametrised cases share
        chex.clear_trace_counter()
        step = jax.jit(chex.assert_max_traces(env.step, n=1))
        s1_jit = step(s0, jnp.asarray(actions_np[0]))
        s2_jit = step(s1_jit, jnp.asarray(actions_np[1]))
    for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(s2_jit)):
        assert a.shape == b.shape and a.dtype == b.dtype and a.weak_type == b.weak_type
    assert s2_jit.pipeline_state.dtype == dtype
    _assert_trees_close(s1_jit, s1, **tol)
    _assert_trees_close(s2_jit, s2, **tol)


@pytest.mark.x64
@pytest.mark.parametrize(("env_id", "kwargs"), [ENVS[1], ENVS[3]], ids=[ENV_NAMES[1], ENV_NAMES[3]])
def test_reset_jit_matches_eager_x64(env_id, kwargs):
    """Reference: reset with jit disabled (float64), every leaf of the State (the other
    envs' compiled float64 reset is part of the roll-out above)."""
    env = _make(env_id, kwargs)
    key = jax.random.key(5)
    with jax.disable_jit(False):
        s0_jit = jax.jit(env.reset)(key)
    with jax.disable_jit():
        s0 = env.reset(key)
    assert s0.pipeline_state.dtype == jnp.float64
    _assert_trees_close(s0_jit, s0, **_tols(True))


# ---------------------------------------------------------------------------------------
# 2. vmap over 1024
# ---------------------------------------------------------------------------------------
BATCH = 1024
CHECK = (0, BATCH - 1)


@pytest.mark.compiled
@pytest.mark.parametrize(("env_id", "kwargs"), MAIN, ids=MAIN_NAMES)
def test_vmap_batch(env_id, kwargs):
    """Reference: per-element evaluation with jit disabled (elements 0 and 1023) of reset,
    step, dynamics and a 5-step roll-out vs the vmapped batch of 1024 keys / states
    (compiled: a big batch under scan)."""
    env = _make(env_id, kwargs)
    n_obs, n_x = env.observation_size, (2 if "Pendulum" in env_id else 4)
    amax = _action_max(env)
    keys = jax.random.split(jax.random.key(9), BATCH)
    actions = jax.random.uniform(
        jax.random.key(10), (BATCH, 1), minval=-1.2 * amax, maxval=1.2 * amax
    )
    tol = dict(rtol=1e-5, atol=1e-6)

    def dyn(x, u):
        return env.dynamics_and_command(env.params, x, u)[0]

    def policy(key, obs, t):
        del key
        return actions[t]

    @jax.jit
    def batched(keys, actions):
        states = jax.vmap(env.reset)(keys)
        nxt = jax.vmap(env.step)(states, actions)
        x_next = jax.vmap(dyn)(states.pipeline_state, actions)
        trajs = jax.vmap(lambda k: rollout(env, policy, k, 5))(keys)
        return states, nxt, x_next, trajs

    states, nxt, x_next, trajs = jax.tree.map(np.asarray, batched(keys, actions))
    actions_np = np.asarray(actions)
    assert states.pipeline_state.shape == (BATCH, n_x)
    assert states.obs.shape == (BATCH, n_obs)
    assert states.reward.shape == states.done.shape == (BATCH,)
    assert nxt.pipeline_state.shape == (BATCH, n_x) and nxt.obs.shape == (BATCH, n_obs)
    assert nxt.info["u_applied"].shape == (BATCH, 1)
    assert x_next.shape == (BATCH, n_x)
    assert trajs.states.shape == (BATCH, 6, n_x)
    assert trajs.observations.shape == (BATCH, 6, n_obs)
    assert trajs.actions.shape == (BATCH, 5, 1) and trajs.rewards.shape == (BATCH, 5)
    # the batch really is a batch of different initial states
    assert np.unique(states.pipeline_state[:, 0]).size > BATCH // 2

    with jax.disable_jit():
        for i in CHECK:
            s_i = env.reset(keys[i])
            _assert_trees_close(jax.tree.map(lambda leaf, i=i: leaf[i], states), s_i, **tol)
            a_i = jnp.asarray(actions_np[i])
            n_i = env.step(s_i, a_i)
            _assert_trees_close(jax.tree.map(lambda leaf, i=i: leaf[i], nxt), n_i, **tol)
            np.testing.assert_allclose(x_next[i], dyn(s_i.pipeline_state, a_i), **tol)
            t_i = rollout(env, policy, keys[i], 5)
            _assert_trees_close(jax.tree.map(lambda leaf, i=i: leaf[i], trajs), t_i, **tol)


# ---------------------------------------------------------------------------------------
# 3. grad / jacfwd vs central finite differences
# ---------------------------------------------------------------------------------------
def _away_from(values, centres, period, margin):
    """Push ``values`` at least ``margin`` away from ``centres + k period``."""
    d = np.mod(values - centres, period)
    d = np.minimum(d, period - d)
    return np.where(d < margin, values + 2 * margin, values)


def _pendulum_points(rng, n, variant):
    """States and actions away from the kinks: |u| <= 1.9 (clip at 2), |θ̇| <= 5 (gym
    speed clip at 8 unreachable in one step), gym wrap at θ ≡ π (mod 2π) avoided."""
    th = rng.uniform(-2 * math.pi, 2 * math.pi, n)
    if variant == "gym":
        th = _away_from(th, math.pi, 2 * math.pi, 0.05)
    x = np.c_[th, rng.uniform(-5.0, 5.0, n)]
    u = rng.uniform(-1.9, 1.9, (n, 1))
    return x, u


def _qube_points(rng, n):
    """States and actions away from the kinks: |θ| <= 1.4 and moderate θ̇ (limiter zone
    |θ| > 1.5 not reached within a control step), 0.1 <= |u| <= 4.5 (clip at 5, |u| in the
    modified reward), |θ| >= 0.05 (|θ| in the modified reward), α away from 0 (mod 2π, the
    mod branch cut) and from π (mod 2π, |al_mod| in the modified reward)."""
    th = rng.uniform(0.05, 1.4, n) * rng.choice([-1.0, 1.0], n)
    al = rng.uniform(-3 * math.pi, 3 * math.pi, n)
    al = _away_from(al, 0.0, math.pi, 0.05)
    x = np.c_[th, al, rng.uniform(-3.0, 3.0, n), rng.uniform(-6.0, 6.0, n)]
    u = rng.uniform(0.1, 4.5, (n, 1)) * rng.choice([-1.0, 1.0], (n, 1))
    return x, u


def _grad_cases():
    thesis, gym = pendulum.thesis_params(), pendulum.gym_params()
    q100 = qube.params_for("Qube-100-v0")
    q500 = qube.params_for("Qube-500-v0", reward_kind="modified")
    return {
        "thesis-pendulum": (
            lambda rng, n: _pendulum_points(rng, n, "thesis"),
            {
                "dynamics": lambda x, u: pendulum.dynamics(thesis, x, u),
                "cost": lambda x, u: pendulum.cost(thesis, x, u),
            },
        ),
        "gym-pendulum": (
            lambda rng, n: _pendulum_points(rng, n, "gym"),
            {
                "dynamics": lambda x, u: pendulum.dynamics(gym, x, u),
                "cost": lambda x, u: pendulum.cost(gym, x, u),
            },
        ),
        "Qube-100": (
            _qube_points,
            {
                "dynamics": lambda x, u: qube.dynamics(q100, x, u),
                "cost": lambda x, u: qube.cost(q100, x, u),
            },
        ),
        "Qube-500-modified": (
            _qube_points,
            {
                "original": lambda x, u: qube.original_reward(q500, x, u),
                "reward": lambda x, u: qube.reward(q500, x, u),
            },
        ),
    }


GRAD_ENVS = list(_grad_cases())


def _jacobian_ad(f, x, u):
    """[k, n + m] Jacobian of f(x, u) (k = 1 for scalars): jax.grad for scalar f, jacfwd else."""
    out = f(x, u)
    if out.ndim == 0:
        gx, gu = jax.grad(f, argnums=(0, 1))(x, u)
        return jnp.concatenate([gx, gu])[None]
    jx, ju = jax.jacfwd(f, argnums=(0, 1))(x, u)
    return jnp.concatenate([jx, ju], axis=1)


def _jacobian_fd(f, x, u, h=1e-6):
    """Central finite differences of f at (x, u), all perturbations in one vmap."""
    n = x.shape[0]
    z = jnp.concatenate([x, u])
    eye = jnp.eye(z.shape[0], dtype=z.dtype) * h
    g = lambda zz: jnp.atleast_1d(f(zz[:n], zz[n:]))  # noqa: E731
    plus = jax.vmap(g)(z + eye)
    minus = jax.vmap(g)(z - eye)
    return ((plus - minus) / (2 * h)).T


@pytest.mark.x64
@pytest.mark.compiled
@pytest.mark.parametrize("env_name", GRAD_ENVS)
def test_derivatives_finite_and_match_finite_differences(env_name):
    """Reference: central finite differences (h = 1e-6 in float64: truncation ~h^2 f''' and
    round-off ~1e-16 |f| / h, both far below the 1e-6 tolerance) at 16 random points away
    from the documented kinks, for jacfwd of the dynamics and grad of the cost / rewards
    (the pendulum reward is exactly -cost, tested in test_pendulum.py). Compiled (all
    functions of the env in one jit) to keep the file fast; eager derivatives are
    exercised in the per-env test files."""
    sampler, fns = _grad_cases()[env_name]
    x, u = sampler(np.random.default_rng(GRAD_ENVS.index(env_name)), 16)
    x, u = jnp.asarray(x), jnp.asarray(u)

    @jax.jit
    def derivatives(x, u):
        out = {}
        for name, f in fns.items():
            ad = jax.vmap(lambda xx, uu, f=f: _jacobian_ad(f, xx, uu))(x, u)
            fd = jax.vmap(lambda xx, uu, f=f: _jacobian_fd(f, xx, uu))(x, u)
            out[name] = (ad, fd)
        return out

    for name, (ad, fd) in derivatives(x, u).items():
        ad, fd = np.asarray(ad), np.asarray(fd)
        assert ad.dtype == np.float64 and ad.shape == fd.shape, name
        assert np.all(np.isfinite(ad)), name
        scale = max(1.0, float(np.abs(fd).max()))
        np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-6 * scale, err_msg=name)
        assert np.abs(ad).max() > 0, name  # not a vacuous comparison


# ---------------------------------------------------------------------------------------
# 4. brax wrappers
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(("env_id", "kwargs"), MAIN, ids=MAIN_NAMES)
@pytest.mark.slow
def test_brax_training_wrappers(env_id, kwargs):
    """Reference: brax's ``training.wrap`` (VmapWrapper + EpisodeWrapper + AutoResetWrapper)
    semantics: done and truncation at the episode length, step counter reset, auto-reset to
    the first state; between resets each env of the batch follows our own unwrapped,
    eager ``env.reset`` / ``env.step`` (checked for envs 0 and 7). Compiled with jit (reset
    and step on a batch of 8 keys), the wrapped step traces once for 11 calls."""
    env = _make(env_id, kwargs)
    episode_length, batch = 5, 8
    wrapped = training.wrap(env, episode_length=episode_length, action_repeat=1)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)  # raw keys: brax uses rng.shape[:-1]
    amax = _action_max(env)
    actions = np.asarray(
        jax.random.uniform(jax.random.key(3), (11, batch, 1), minval=-amax, maxval=amax)
    )
    tol = dict(rtol=1e-5, atol=1e-6)
    with jax.disable_jit(False):
        reset = jax.jit(wrapped.reset)
        step = jax.jit(wrapped.step)
        states = [jax.tree.map(np.asarray, reset(keys))]
        for t in range(11):
            states.append(jax.tree.map(np.asarray, step(states[-1], actions[t])))
        assert step._cache_size() == 1
    first = states[0].pipeline_state
    assert states[0].obs.shape == (batch, env.observation_size)
    for t in range(1, 12):
        done = t % episode_length == 0
        np.testing.assert_array_equal(states[t].done, np.full(batch, float(done)))
        np.testing.assert_array_equal(states[t].info["truncation"], np.full(batch, float(done)))
        np.testing.assert_array_equal(
            states[t].info["steps"], np.full(batch, (t - 1) % episode_length + 1)
        )
        if done:
            np.testing.assert_array_equal(states[t].pipeline_state, first)
    with jax.disable_jit():
        for i in (0, batch - 1):
            ours = env.reset(jax.random.wrap_key_data(jnp.asarray(np.asarray(keys)[i])))
            np.testing.assert_allclose(first[i], ours.pipeline_state, **tol)
            for t in range(1, 12):
                ours = env.step(ours, jnp.asarray(actions[t - 1, i]))
                np.testing.assert_allclose(states[t].reward[i], ours.reward, **tol)
                if t % episode_length == 0:  # auto-reset: our episode restarts from x0
                    ours = ours.replace(
                        pipeline_state=jnp.asarray(first[i]), obs=jnp.asarray(states[0].obs[i])
                    )
                np.testing.assert_allclose(states[t].pipeline_state[i], ours.pipeline_state, **tol)
                np.testing.assert_allclose(states[t].obs[i], ours.obs, **tol)


# ---------------------------------------------------------------------------------------
# 5. Action-shape errors and params pytrees
# ---------------------------------------------------------------------------------------
BAD_SHAPES = ((2,), (1, 1), (0,), (8, 1))


@pytest.mark.parametrize(("env_id", "kwargs"), ENVS, ids=ENV_NAMES)
def test_wrong_action_shape_raises(env_id, kwargs):
    """Reference: the documented action contract (shape (1,), a scalar accepted): wrong
    shapes raise ValueError naming the expected shape, eagerly and at trace time under jit."""
    env = _make(env_id, kwargs)
    with jax.disable_jit():
        state = env.reset(jax.random.key(0))
        for shape in BAD_SHAPES:
            with pytest.raises(ValueError, match=r"shape \(1,\), got " + re.escape(str(shape))):
                env.step(state, jnp.zeros(shape))
        by_scalar = env.step(state, jnp.asarray(0.7))
        by_vector = env.step(state, jnp.array([0.7]))
    _assert_trees_close(by_scalar, by_vector, rtol=0, atol=0)
    with jax.disable_jit(False):
        step_jit = jax.jit(env.step)
        for shape in BAD_SHAPES:
            with pytest.raises(ValueError, match=r"shape \(1,\), got " + re.escape(str(shape))):
                step_jit(state, jnp.zeros(shape))


@pytest.mark.x64
@pytest.mark.parametrize("variant", ["thesis", "gym"])
def test_vmap_over_pendulum_params(variant):
    """Reference: the §2 step is affine in g with slope dt * 3/(2l) * sin θ in θ̇' (and dt
    times that in θ'), away from the speed clip; per-element evaluation. Params fields are
    pytree leaves (vmap/jit trace them), ``variant`` and ``horizon`` are static."""
    base = pendulum.thesis_params() if variant == "thesis" else pendulum.gym_params()
    x = jnp.array([0.8, 1.5])
    u = jnp.array([0.4])
    gs = np.linspace(8.0, 12.0, 9)

    out = np.asarray(
        jax.vmap(lambda g: pendulum.dynamics(base.replace(g=g), x, u))(jnp.asarray(gs))
    )
    assert out.shape == (9, 2)
    for i in (0, 4, 8):
        np.testing.assert_allclose(
            out[i], pendulum.dynamics(base.replace(g=float(gs[i])), x, u), rtol=1e-15
        )
    slope = base.dt * 1.5 / base.l * math.sin(0.8)
    np.testing.assert_allclose(out[:, 1] - out[0, 1], (gs - gs[0]) * slope, atol=1e-13)
    np.testing.assert_allclose(out[:, 0] - out[0, 0], (gs - gs[0]) * slope * base.dt, atol=1e-13)

    # a whole batched params pytree (stacked leaves) with in_axes=0
    batched = jax.tree.map(
        lambda *leaves: jnp.stack(leaves), *[base.replace(g=float(g)) for g in gs]
    )
    assert batched.variant == base.variant and batched.horizon == base.horizon
    out_tree = jax.vmap(pendulum.dynamics, in_axes=(0, None, None))(batched, x, u)
    np.testing.assert_allclose(np.asarray(out_tree), out, rtol=1e-15)
    cost_tree = jax.vmap(pendulum.cost, in_axes=(0, None, None))(batched, x, u)
    assert cost_tree.shape == (9,)

    # leaves vs static fields
    leaves = jax.tree.leaves(base)
    assert base.g in leaves and base.dt in leaves
    assert base.variant not in leaves and base.horizon not in leaves
    with jax.disable_jit(False):
        dyn = jax.jit(lambda p, x, u: pendulum.dynamics(p, x, u))  # a fresh trace cache
        dyn(base, x, u)
        dyn(base.replace(g=9.0), x, u)  # new leaf value: same trace
        assert dyn._cache_size() == 1
        other = pendulum.gym_params() if variant == "thesis" else pendulum.thesis_params()
        dyn(other, x, u)  # new static variant: new trace
        assert dyn._cache_size() == 2


def test_vmap_over_qube_params():
    """Reference: per-element evaluation. QubeParams fields are pytree leaves: vmap (under
    jit) over a batch of pendulum masses Mp; fs / fs_ctrl / reward_kind stay static (part of
    the treedef)."""
    base = qube.params_for("Qube-500-v0")
    x = jnp.array([0.1, 2.0, 0.5, -1.0])
    u = jnp.array([1.5])
    masses = np.linspace(0.02, 0.03, 5)
    with jax.disable_jit(False):
        out = jax.jit(jax.vmap(lambda mp: qube.dynamics(base.replace(Mp=mp), x, u)))(
            jnp.asarray(masses)
        )
    out = np.asarray(out)
    assert out.shape == (5, 4)
    for i in (0, 4):
        np.testing.assert_allclose(
            out[i], qube.dynamics(base.replace(Mp=float(masses[i])), x, u), rtol=1e-5
        )
    assert np.unique(np.asarray(out[:, 3])).size == 5
    assert jax.tree.structure(base) != jax.tree.structure(qube.params_for("Qube-100-v0"))
    assert jax.tree.structure(base) != jax.tree.structure(base.replace(reward_kind="modified"))
