"""``jmbrl.loop`` against Python loops over the envs' own ``step``, NumPy re-statements and
Monte Carlo statistics."""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.control import TVLGC
from jmbrl.envs import BatchLastEnv, make, pendulum, qube, rollout
from jmbrl.loop import (
    PerState,
    TransitionBuffer,
    Transitions,
    check_model_fits_env,
    collect,
    env_step,
    evaluate,
    from_observation,
    initial_states,
    mean_dynamics,
    model_step,
    noise_sequence,
    uniform,
)
from jmbrl.models.dynamics import DynamicsSpec, fit_dynamics, predict
from jmbrl.models.sngp import SNGP
from jmbrl.models.train import TrainConfig

ENV_IDS = ("Pendulum-v0", "Qube-100-v0")
# One episode count and horizon everywhere: with jit disabled every new shape costs compiles.
EPISODES, HORIZON = 2, 20
TOL = dict(rtol=1e-10, atol=1e-10)  # float64 references of the same arithmetic


def _key_noise(key, dtype):
    """``[1]`` in [-0.5, 0.5): a cheap function of the key (a stochastic policy's draw in a
    few primitives; ``jax.random.normal`` costs dozens with jit disabled)."""
    return (jax.random.key_data(key)[-1:].astype(dtype) / 2.0**32) - 0.5


def _obs_policy(bound):
    """A stochastic, time-varying policy on observations (any size), ``[1]``, that sometimes
    asks for more than ``bound``."""

    def policy(key, obs, t):
        w = jnp.linspace(-1.0, 1.0, obs.shape[0], dtype=obs.dtype)
        return bound * (0.8 * jnp.tanh(w @ obs + 0.05 * t)[None] + _key_noise(key, obs.dtype))

    return policy


def _gym_return(rewards, dones):
    """gym-style return by a Python loop: stop after the first step that reports done."""
    total = 0.0
    for r, d in zip(np.asarray(rewards), np.asarray(dones), strict=True):
        total += float(r)
        if d:
            break
    return total


# -- TransitionBuffer ------------------------------------------------------------------------


@pytest.mark.parametrize("jit", [False, pytest.param(True, marks=pytest.mark.compiled)])
def test_transition_buffer_is_a_fifo_of_fixed_capacity(jit):
    """Reference: a Python ``collections.deque(maxlen=C)`` fed the same transitions: after
    every add (k < C, k == C, k > C, k == 0, wrapping the ring) ``ordered()`` lists its
    contents oldest first and ``size`` is its length; also through ``jax.jit(add)``."""
    capacity, n, m = 5, 2, 1
    buf = TransitionBuffer.create(capacity, n, m, dtype=jnp.float32)
    add = jax.jit(TransitionBuffer.add) if jit else TransitionBuffer.add
    ref = collections.deque(maxlen=capacity)
    counter = 0
    for k in (2, 5, 0, 7, 2, 5, 2):
        ids = np.arange(counter, counter + k, dtype=np.float64)
        counter += k
        data = Transitions(
            states=np.stack([ids, ids + 0.5], axis=1),
            actions=-ids[:, None],
            next_states=np.stack([ids + 0.25, ids + 0.75], axis=1),
            rewards=np.zeros(k),
            dones=np.zeros(k),
        )
        buf = add(buf, data)
        ref.extend(zip(data.states, data.actions, data.next_states, strict=True))
        assert int(buf.size) == len(ref)
        xs, us, xs_next = buf.ordered()
        want = [
            np.array([row[i] for row in ref]).reshape(-1, d) for i, d in ((0, n), (1, m), (2, n))
        ]
        np.testing.assert_array_equal(xs, want[0])
        np.testing.assert_array_equal(us, want[1])
        np.testing.assert_array_equal(xs_next, want[2])
    assert counter > 4 * capacity  # the ring wrapped several times


def test_transition_buffer_rejects_bad_shapes():
    """Reference: the documented shapes ``states/next_states [k, n]``, ``actions [k, m]``
    and ``capacity >= 1``; anything else raises ValueError."""
    buf = TransitionBuffer.create(4, state_dim=2, action_dim=1)
    good = Transitions(
        np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 2)), np.zeros(3), np.zeros(3)
    )
    assert int(buf.add(good).size) == 3
    bad = [
        good._replace(states=np.zeros((3, 3))),
        good._replace(next_states=np.zeros((2, 2))),
        good._replace(actions=np.zeros(3)),
        good._replace(actions=np.zeros((4, 1))),
        good._replace(actions=np.zeros((3, 2))),
    ]
    for data in bad:
        with pytest.raises(ValueError):
            buf.add(data)
    with pytest.raises(ValueError):
        TransitionBuffer.create(0, 2, 1)


# -- collect -----------------------------------------------------------------------------------


def _compiled(f):
    """``jax.jit(f)``, compiled even in the fast (jit disabled) mode: for the references only,
    whose step-by-step Python loops would otherwise compile every primitive anew."""
    jitted = jax.jit(f)

    def call(*args):
        with jax.disable_jit(False):
            return jitted(*args)

    return call


def _env_loop(env, policy, key, episodes, horizon, std=0.0, correlation=0.0, x0=None):
    """Python loop over the env's own brax ``reset``/``step`` with the documented keys.

    ``policy(key, brax_state, t, e)`` is episode ``e``'s policy; ``x0 [E, n]`` optional
    starts (the reset state with its ``pipeline_state`` and ``obs`` replaced)."""

    def reset(k, x):
        state = env.reset(k)
        if x is None:
            return state
        return state.replace(pipeline_state=x, obs=env.observe(env.params, x))

    def step(key_policy, state, t, e, noise_t):
        u = policy(jax.random.fold_in(key_policy, t), state, t, e)
        if std > 0:
            u = jnp.clip(u + noise_t, -env.action_bound, env.action_bound)
        return u, env.step(state, u)

    reset, step = _compiled(reset), _compiled(step)
    noise_of = _compiled(lambda k: noise_sequence(k, horizon, env.action_size, std, correlation))
    out = collections.defaultdict(list)
    for e, k_e in enumerate(jax.random.split(key, episodes)):
        key_noise, key_roll = jax.random.split(k_e)
        key_reset, key_policy = jax.random.split(key_roll)
        state = reset(key_reset, None if x0 is None else x0[e])
        noise = noise_of(key_noise) if std > 0 else jnp.zeros((horizon, env.action_size))
        xs, us, rs, ds = [state.pipeline_state], [], [], []
        for t in range(horizon):
            u, state = step(key_policy, state, t, e, noise[t])
            xs.append(state.pipeline_state)
            us.append(u)
            rs.append(state.reward)
            ds.append(state.done)
        for name, v in zip("xurd", (xs, us, rs, ds), strict=True):
            out[name].append(np.asarray(v))
    return {name: np.stack(v) for name, v in out.items()}


def _check_against(traj, data, ref):
    np.testing.assert_allclose(traj.states, ref["x"], **TOL)
    np.testing.assert_allclose(traj.actions, ref["u"], **TOL)
    np.testing.assert_allclose(traj.rewards, ref["r"], **TOL)
    np.testing.assert_array_equal(traj.dones, ref["d"])
    n, m = ref["x"].shape[-1], ref["u"].shape[-1]
    np.testing.assert_allclose(data.states, ref["x"][:, :-1].reshape(-1, n), **TOL)
    np.testing.assert_allclose(data.actions, ref["u"].reshape(-1, m), **TOL)
    np.testing.assert_allclose(data.next_states, ref["x"][:, 1:].reshape(-1, n), **TOL)
    np.testing.assert_allclose(data.rewards, ref["r"].reshape(-1), **TOL)
    np.testing.assert_array_equal(data.dones, ref["d"].reshape(-1))


@pytest.mark.x64
@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.slow
def test_collect_in_the_env_equals_a_loop_over_env_step(env_id):
    """Reference: a Python loop over the env's own brax ``reset``/``step`` with the keys of
    ``collect``'s docstring (episode keys ``split(key, E)``, ``key_noise, key_roll =
    split(k_e)``, reset with ``split(key_roll)[0]``, policy key ``fold_in(split(key_roll)[1],
    t)``), the smooth dither ``noise_sequence(key_noise, ...)`` added and clipped to the
    bound. (No dither: the evaluate test, through ``collect``, against ``rollout``.)"""
    env = make(env_id)
    bound = env.action_bound
    std, correlation = 0.6 * bound, 0.9
    obs_policy = _obs_policy(bound)
    key, episodes, horizon = jax.random.key(7), EPISODES, HORIZON
    data, traj = collect(
        env,
        from_observation(env, obs_policy),
        key,
        episodes,
        horizon,
        dither_std=std,
        dither_correlation=correlation,
    )
    ref = _env_loop(
        env,
        lambda k, state, t, e: obs_policy(k, state.obs, t),
        key,
        episodes,
        horizon,
        std,
        correlation,
    )
    _check_against(traj, data, ref)
    assert traj.states.shape == (episodes, horizon + 1, env.state_size)
    assert np.any(np.abs(ref["u"]) == bound)  # the clip really acts


@pytest.mark.x64
@pytest.mark.slow
def test_collect_in_a_model_equals_a_python_loop():
    """Reference: a Python loop through a hand-written stochastic linear model
    ``A x + B u + 0.1 w`` with the documented step keys ``fold_in(split(key_roll)[0], t)``
    (policy keys ``fold_in(split(key_roll)[1], t)``), white dither, the pendulum's
    module-level reward."""
    env = make("Pendulum-v0")
    p = env.params
    a_mat = jnp.array([[1.0, 0.05], [0.3, 0.98]])
    b_mat = jnp.array([[0.0], [0.15]])

    def step(key, x, u):
        return a_mat @ x + b_mat @ u + 0.1 * jax.random.normal(key, x.shape, x.dtype)

    def policy(key, x, t):
        return -0.5 * x[:1] + 0.01 * t + 0.6 * _key_noise(key, x.dtype)

    std, correlation = 0.5, 0.0
    key, episodes, horizon = jax.random.key(11), EPISODES, HORIZON
    data, traj = collect(
        env,
        policy,
        key,
        episodes,
        horizon,
        step=step,
        dither_std=std,
        dither_correlation=correlation,
    )

    def ref_step(key_policy, key_model, x, t, noise_t):
        u = policy(jax.random.fold_in(key_policy, t), x, t)
        if std > 0:
            u = jnp.clip(u + noise_t, -env.action_bound, env.action_bound)
        return u, pendulum.reward(p, x, u), step(jax.random.fold_in(key_model, t), x, u)

    ref_step = _compiled(ref_step)
    xs_all, us_all, rs_all = [], [], []
    for k_e in jax.random.split(key, episodes):
        key_noise, key_roll = jax.random.split(k_e)
        key_model, key_policy = jax.random.split(key_roll)
        x = _compiled(env.reset)(key_model).pipeline_state
        noise = jnp.zeros((horizon, 1))
        if std > 0:
            noise = _compiled(lambda k: noise_sequence(k, horizon, 1, std, correlation))(key_noise)
        xs, us, rs = [x], [], []
        for t in range(horizon):
            u, r, x = ref_step(key_policy, key_model, x, t, noise[t])
            xs.append(x)
            us.append(u)
            rs.append(r)
        xs_all.append(xs)
        us_all.append(us)
        rs_all.append(rs)
    ref = dict(
        x=np.asarray(xs_all),
        u=np.asarray(us_all),
        r=np.asarray(rs_all),
        d=np.zeros((episodes, horizon)),
    )
    _check_against(traj, data, ref)
    # the model's noise really acts (a step that dropped its key would fail above)
    noise_free = ref["x"][:, :-1] @ np.asarray(a_mat).T + ref["u"] @ np.asarray(b_mat).T
    assert np.min(np.std(ref["x"][:, 1:] - noise_free, axis=(0, 1))) > 0.05


@pytest.mark.x64
@pytest.mark.slow
def test_collect_with_given_x0_and_per_state_policies():
    """Reference: a Python loop over ``env.step`` from each given ``x0`` with the documented
    policy keys, episode ``e`` driven by row ``e`` of the PerState (stochastic state
    feedback); missing ``x0``, wrong row counts and shapes raise ValueError."""
    env = make("Pendulum-v0")
    key = jax.random.key(2)
    x0 = jnp.array([[0.3, 0.0], [5.0, -1.0]])  # theta beyond pi: the policy sees the state
    gains = jnp.array([[-1.0, -0.2], [0.5, 0.1]])

    def make_policy(g):
        return lambda k, x, t: (g @ x)[None] + 0.4 * _key_noise(k, x.dtype)

    data, traj = collect(env, PerState(make_policy, gains), key, EPISODES, HORIZON, x0=x0)
    ref = _env_loop(
        env,
        lambda k, state, t, e: make_policy(gains[e])(k, state.pipeline_state, t),
        key,
        EPISODES,
        HORIZON,
        x0=x0,
    )
    _check_against(traj, data, ref)
    with pytest.raises(ValueError):
        collect(env, PerState(make_policy, gains), key, EPISODES, HORIZON)  # no x0
    with pytest.raises(ValueError):
        collect(env, PerState(make_policy, gains[:1]), key, EPISODES, HORIZON, x0=x0)
    with pytest.raises(ValueError):
        collect(env, make_policy(gains[0]), key, EPISODES, HORIZON, x0=x0[:, :1])
    with pytest.raises(ValueError):
        collect(env, make_policy(gains[0]), key, 0, HORIZON)
    with pytest.raises(ValueError):
        collect(env, make_policy(gains[0]), key, EPISODES, HORIZON, dither_std=-1.0)


# -- evaluate and success -----------------------------------------------------------------


def _success_reference(env_id, states, dones=None, tolerance=0.25):
    """NumPy re-statement: |angle from upright, wrapped to [-pi, pi)| < tolerance over the
    last 10 % of the ``T`` steps (``T // 10`` states; ``T`` a multiple of 10 here) and never
    done. Pendulum: theta = 0 upright; Qube: alpha = +-pi upright."""
    states = np.asarray(states, dtype=np.float64)
    steps = states.shape[-2] - 1
    assert steps % 10 == 0
    tail = states[..., -(steps // 10) :, :]
    if env_id == "Pendulum-v0":
        angle = np.mod(tail[..., 0] + np.pi, 2 * np.pi) - np.pi
    else:
        angle = np.mod(tail[..., 1], 2 * np.pi) - np.pi
    ok = np.all(np.abs(angle) < tolerance, axis=-1)
    if dones is not None:
        ok &= ~np.any(np.asarray(dones) > 0, axis=-1)
    return ok


@pytest.mark.x64
@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.slow
def test_evaluate_equals_the_env_rollout_from_the_same_states(env_id):
    """Reference: the env's own ``rollout`` (a ``lax.scan`` over ``env.step``) from the same
    initial states with each episode's ``key_roll``, gym-style returns by a Python loop and
    the NumPy success rule. The Qube's second start spins out of the state box (done)."""
    env = make(env_id)
    horizon, key = HORIZON, jax.random.key(5)
    obs_policy = _obs_policy(env.action_bound)
    x0 = initial_states(env, jax.random.key(1), EPISODES)
    if env_id == "Qube-100-v0":
        x0 = x0.at[1].set(jnp.array([0.1, 4.0 * np.pi - 0.3, 0.0, 8.0]))
    else:
        x0 = x0.at[1].set(jnp.array([0.05, 0.0]))  # near upright
    result = evaluate(env, from_observation(env, obs_policy), x0, key, horizon)
    env_rollout = _compiled(lambda k, s: rollout(env, obs_policy, k, horizon, state=s))
    reset = _compiled(
        lambda k, x: env.reset(k).replace(pipeline_state=x, obs=env.observe(env.params, x))
    )
    for e, k_e in enumerate(jax.random.split(key, EPISODES)):
        _, key_roll = jax.random.split(k_e)
        ref = env_rollout(key_roll, reset(k_e, x0[e]))
        np.testing.assert_allclose(result.trajectory.states[e], ref.states, **TOL)
        np.testing.assert_allclose(result.trajectory.actions[e], ref.actions, **TOL)
        np.testing.assert_allclose(result.trajectory.rewards[e], ref.rewards, **TOL)
        np.testing.assert_array_equal(result.trajectory.dones[e], ref.dones)
        np.testing.assert_allclose(result.returns[e], _gym_return(ref.rewards, ref.dones), **TOL)
        np.testing.assert_allclose(result.costs[e], -result.returns[e], **TOL)
        assert bool(result.success[e]) == bool(_success_reference(env_id, ref.states, ref.dones))
    if env_id == "Qube-100-v0":  # the masking after done really happens
        dones = np.asarray(result.trajectory.dones[1])
        assert 0 < dones.sum() < horizon
        assert not np.isclose(result.returns[1], np.sum(result.trajectory.rewards[1]))
    # the policy's raw command is recorded (the env clips it inside)
    assert np.any(np.abs(np.asarray(result.trajectory.actions)) > env.action_bound)


def _hand_made(env_id, horizon=40):
    """Trajectories ``[6, T+1, n]`` and ``dones [6, T]``: 0 ends upright (angle offset by
    whole turns), 1 leaves upright inside the tail, 2 leaves just before the tail, 3 ends
    upright but reports one done, 4 ends upright the other way round (offset -1 turn),
    5 never gets there."""
    rng = np.random.default_rng(0)
    tail = horizon // 10
    s = np.linspace(0.0, 1.0, horizon + 1)
    hanging, upright = (np.pi, 0.0) if env_id == "Pendulum-v0" else (0.0, np.pi)
    wobble = 0.15 * np.sin(7.0 * s)
    base = np.where(s < 0.6, hanging + (upright - hanging) * s / 0.6, upright + wobble)
    angles = np.stack([base + 2 * np.pi, base, base, base, base - 2 * np.pi, base * 0 + hanging])
    angles[1, horizon - 1] = upright + 0.3
    angles[2, horizon - tail] = upright - 0.3
    n = 2 if env_id == "Pendulum-v0" else 4
    states = rng.normal(scale=0.1, size=(6, horizon + 1, n))
    states[..., 0 if env_id == "Pendulum-v0" else 1] = angles
    dones = np.zeros((6, horizon))
    dones[3, 5] = 1.0
    return states, dones


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_success_matches_the_numpy_definition_on_hand_made_trajectories(env_id):
    """Reference: the NumPy re-statement of "within 0.25 rad of upright over the last 10 %
    of the steps and never done" (pendulum theta = 0, Qube alpha = +-pi upright), on
    trajectories whose verdicts are known by construction."""
    env = make(env_id)
    states, dones = _hand_made(env_id)
    want = _success_reference(env_id, states, dones)
    np.testing.assert_array_equal(want, [True, False, True, False, True, False])
    np.testing.assert_array_equal(env.success(states, dones), want)
    np.testing.assert_array_equal(env.success(jnp.asarray(states), jnp.asarray(dones)), want)
    # without dones the done trajectory counts; one trajectory unbatched
    np.testing.assert_array_equal(env.success(states), _success_reference(env_id, states))
    assert bool(env.success(states[0], dones[0])) and not bool(env.success(states[1]))


# -- PerState with I2C-like controllers --------------------------------------------------------


@pytest.mark.x64
@pytest.mark.slow
def test_per_state_tvlgc_equals_evaluating_each_controller_alone():
    """Reference: ``evaluate`` of each TVLGC controller alone (from all the initial states,
    its own row taken); a batch of controllers as ``PerState`` gives the same trajectories,
    returns and success (on the pendulum)."""
    env = make("Pendulum-v0")
    n, m, horizon, num = env.state_size, env.action_size, HORIZON, EPISODES
    rng = np.random.default_rng(3)
    ctrls = TVLGC(
        K=jnp.asarray(rng.normal(scale=0.5, size=(num, horizon, m, n))),
        k=jnp.asarray(rng.normal(scale=0.5 * env.action_bound, size=(num, horizon, m))),
        cov=jnp.broadcast_to(1e-3 * jnp.eye(m), (num, horizon, m, m)),
    )
    x0 = initial_states(env, jax.random.key(4), num) + 0.1 * jnp.asarray(rng.normal(size=(num, n)))
    key = jax.random.key(9)
    result = evaluate(env, PerState.controllers(ctrls), x0, key, horizon)
    for e in range(num):
        one = jax.tree.map(lambda a, e=e: a[e], ctrls)
        # deterministic controllers in the true dynamics: the keys do not matter
        alone = evaluate(env, one.as_policy(), x0, key, horizon)
        np.testing.assert_allclose(result.trajectory.states[e], alone.trajectory.states[e], **TOL)
        np.testing.assert_allclose(result.trajectory.actions[e], alone.trajectory.actions[e], **TOL)
        np.testing.assert_allclose(result.returns[e], alone.returns[e], **TOL)
        assert bool(result.success[e]) == bool(alone.success[e])
    # the rows really differ (a PerState that used row 0 everywhere would fail above)
    assert not np.allclose(result.trajectory.actions[0], result.trajectory.actions[1])


# -- noise_sequence and uniform -------------------------------------------------------------------


@pytest.mark.parametrize("correlation", [0.0, 0.8])
@pytest.mark.slow
def test_noise_sequence_is_stationary_ar1(correlation):
    """Reference: the AR(1) facts, by Monte Carlo over 4000 sequences: mean 0, standard
    deviation ``std`` at every step (stationary from t = 0) and ``corr(e_t, e_{t+k}) = c^k``
    (k = 1, 3), within ~5 standard errors."""
    num, horizon, m, std = 4000, 30, 2, 0.7
    keys = jax.random.split(jax.random.key(0), num)
    e = np.asarray(jax.vmap(lambda k: noise_sequence(k, horizon, m, std, correlation))(keys))
    assert e.shape == (num, horizon, m)
    assert np.max(np.abs(e.mean(axis=0))) < 5 * std / np.sqrt(num)
    assert np.max(np.abs(e.std(axis=0) / std - 1.0)) < 5 / np.sqrt(2 * num)
    for lag in (1, 3):
        c = correlation**lag
        a, b = e[:, :-lag], e[:, lag:]
        corr = ((a * b).mean(axis=0) - a.mean(axis=0) * b.mean(axis=0)) / (
            a.std(axis=0) * b.std(axis=0)
        )
        assert np.max(np.abs(corr - c)) < 5 * (1 - c**2 + 0.05) / np.sqrt(num), (lag, corr)


def test_noise_sequence_rejects_invalid_parameters():
    """Reference: the documented domain ``std >= 0``, ``0 <= correlation < 1``."""
    key = jax.random.key(0)
    assert noise_sequence(key, 5, 1, 0.0, 0.5).shape == (5, 1)
    for std, c in ((-0.1, 0.0), (1.0, 1.0), (1.0, -0.2), (1.0, 1.5)):
        with pytest.raises(ValueError):
            noise_sequence(key, 5, 1, std, c)


def test_uniform_draws_within_bounds_with_the_uniform_moments():
    """Reference: U[low, high] moments by Monte Carlo (mean (low+high)/2, variance
    (high-low)^2/12) and the bounds themselves; the env default is ``+-action_bound``."""
    env = make("Pendulum-v0")
    num = 4000
    keys = jax.random.split(jax.random.key(1), num)
    x = jnp.zeros(2)
    u = np.asarray(jax.vmap(lambda k: uniform(env)(k, x, 0))(keys))
    bound = env.action_bound
    assert u.shape == (num, 1) and u.min() >= -bound and u.max() <= bound
    assert abs(u.mean()) < 5 * (2 * bound / np.sqrt(12)) / np.sqrt(num)
    assert abs(u.var() / ((2 * bound) ** 2 / 12) - 1.0) < 0.06
    assert u.min() < -0.99 * bound and u.max() > 0.99 * bound  # the whole range is used
    low, high = np.array([-1.0, 0.5]), np.array([1.0, 3.5])
    policy = uniform(low=low, high=high, action_dim=2)
    u = np.asarray(jax.vmap(lambda k: policy(k, x, 3))(keys))
    assert u.shape == (num, 2) and np.all(u >= low) and np.all(u <= high)
    np.testing.assert_allclose(u.mean(axis=0), (low + high) / 2, atol=5 * 0.9 / np.sqrt(num))


def test_uniform_rejects_empty_ranges():
    """Reference: ``uniform`` needs ``low < high`` (every dimension) and a size."""
    env = make("Pendulum-v0")
    for kwargs in (
        dict(low=1.0, high=1.0, action_dim=1),
        dict(low=2.0, high=-2.0, action_dim=1),
        dict(low=np.array([0.0, 1.0]), high=np.array([1.0, 1.0]), action_dim=2),
    ):
        with pytest.raises(ValueError):
            uniform(**kwargs)
    with pytest.raises(ValueError):
        uniform(env, low=3.0)  # above the env's bound 2
    with pytest.raises(ValueError):
        uniform(low=-1.0, high=1.0)  # no size


# -- model steps -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pendulum_model():
    """A tiny SNGP pendulum dynamics model fitted for one epoch on 200 random transitions
    (float32; compiled, as the fit is not under test and eager training is slower)."""
    with jax.disable_jit(False):
        return _fit_pendulum_model()


def _fit_pendulum_model():
    env = make("Pendulum-v0")
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    x = jax.random.uniform(
        k1, (200, 2), minval=jnp.array([-np.pi, -3.0]), maxval=jnp.array([np.pi, 3.0])
    )
    u = jax.random.uniform(k2, (200, 1), minval=-2.0, maxval=2.0)
    xn = jax.vmap(lambda a, b: pendulum.dynamics(env.params, a, b))(x, u)
    dm, _ = fit_dynamics(
        SNGP(out_dim=2, hidden=(8,), num_features=8),
        DynamicsSpec((0,), 2.0),
        x,
        u,
        xn,
        TrainConfig(max_epochs=1, batch_size=100, log_every=0, eval_fraction=0.0),
        k3,
        log=None,
    )
    return dm


@pytest.mark.slow
def test_check_model_fits_env(pendulum_model):
    """Reference: the sizes by construction (a pendulum model: 2-dim states, inputs
    2 + 1 angle + 1 action = 4): it fits Pendulum-v0 and not the Qube (4-dim states,
    7 inputs), whose error names both; a spec with other angle dimensions fails too."""
    dm = pendulum_model
    assert check_model_fits_env(dm, make("Pendulum-v0")) is None
    with pytest.raises(ValueError) as err:
        check_model_fits_env(dm, make("Qube-100-v0"), name="my model")
    msg = str(err.value)
    assert "my model" in msg and "2-dim" in msg and "4-dim" in msg and "7 inputs" in msg
    with pytest.raises(ValueError, match="angle"):
        check_model_fits_env(dm._replace(spec=DynamicsSpec((1,), 2.0)), make("Pendulum-v0"))


@pytest.mark.slow
def test_model_step_and_mean_dynamics_are_the_predictive(pendulum_model):
    """Reference: ``predict(dm, x, u)``: its mean for ``model_step(dm, "mean")`` and
    ``mean_dynamics``; ``mean + cholesky(cov) @ normal(key)`` (NumPy Cholesky) for
    ``"sample"``; an unknown mode raises."""
    dm = pendulum_model
    rng = np.random.default_rng(1)
    xs = jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)
    us = jnp.asarray(rng.uniform(-3, 3, size=(4, 1)), jnp.float32)
    mean_step, sample_step, f = model_step(dm, "mean"), model_step(dm, "sample"), mean_dynamics(dm)
    for i in range(4):
        key = jax.random.key(i)
        mean, cov = predict(dm, xs[i], us[i])
        np.testing.assert_allclose(mean_step(key, xs[i], us[i]), mean, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(f(xs[i], us[i]), mean, rtol=1e-6, atol=1e-6)
        chol = np.linalg.cholesky(np.asarray(cov, np.float64))
        want = np.asarray(mean) + chol @ np.asarray(jax.random.normal(key, (2,), jnp.float32))
        np.testing.assert_allclose(sample_step(key, xs[i], us[i]), want, rtol=1e-4, atol=1e-5)
    assert not np.allclose(
        sample_step(jax.random.key(0), xs[0], us[0]), mean_step(None, xs[0], us[0])
    )
    with pytest.raises(ValueError):
        model_step(dm, "bogus")


# -- env facts ---------------------------------------------------------------------------------


@pytest.mark.x64
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_env_facts_match_the_modules_and_params(env_id):
    """Reference: the modules' ``dynamics`` functions and ``env.step``'s next state, the
    params' ``max_torque``/``act_max``, the reset state's shape and the state layouts
    (pendulum ``(theta, theta_dot)``, Qube ``(theta, alpha, theta_dot, alpha_dot)``)."""
    env = make(env_id)
    module, bound, n, angles = (
        (pendulum, env.params.max_torque, 2, (0,))
        if env_id == "Pendulum-v0"
        else (qube, env.params.act_max, 4, (0, 1))
    )
    assert env.action_bound == float(bound) and isinstance(env.action_bound, float)
    assert env.state_size == n == env.reset(jax.random.key(0)).pipeline_state.shape[0]
    assert env.angle_dims == angles
    batched = BatchLastEnv(env, 3)
    assert (batched.action_bound, batched.state_size, batched.angle_dims) == (bound, n, angles)
    rng = np.random.default_rng(2)
    xs = jnp.asarray(rng.normal(scale=0.5, size=(5, n)))
    us = jnp.asarray(rng.uniform(-2 * bound, 2 * bound, size=(5, 1)))  # some beyond the bound
    step = env_step(env)
    for x, u in zip(xs, us, strict=True):
        want = module.dynamics(env.params, x, u)
        np.testing.assert_allclose(env.dynamics(env.params, x, u), want, **TOL)
        np.testing.assert_allclose(step(jax.random.key(0), x, u), want, **TOL)
        state = env.reset(jax.random.key(0)).replace(
            pipeline_state=x, obs=env.observe(env.params, x)
        )
        np.testing.assert_allclose(env.step(state, u).pipeline_state, want, **TOL)


@pytest.mark.slow
def test_initial_states_are_the_env_resets():
    """Reference: a Python loop of ``env.reset(k).pipeline_state`` over ``split(key, num)``
    (the Qube's reset: a Gaussian draw and two zero-voltage steps)."""
    env = make("Qube-100-v0")
    key = jax.random.key(3)
    got = initial_states(env, key, 4)
    reset = _compiled(env.reset)
    want = np.stack([reset(k).pipeline_state for k in jax.random.split(key, 4)])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_evaluation_summary_and_rollout_plots():
    """Reference: NumPy mean/std/sum of the same arrays; the plot's panels follow the env
    (pendulum: angle, velocity, action, reward; Qube: angle, arm, pendulum velocity, action,
    reward)."""
    import matplotlib

    matplotlib.use("Agg")
    from jmbrl.loop import Evaluation, evaluate
    from jmbrl.loop.plots import plot_rollouts

    returns, ups = np.array([-1.0, -3.0, -2.0]), np.array([True, False, True])
    got = Evaluation(returns, ups, None).summary()
    assert got["mean_return"] == pytest.approx(returns.mean())
    assert got["std_return"] == pytest.approx(returns.std())
    assert got["n_upright"] == 2 and got["upright"].tolist() == ups.tolist()
    for env_id, panels in (("Pendulum-v0", 4), ("Qube-100-v0", 5)):
        env = make(env_id)
        x0 = jnp.stack([env.sample_initial_state(env.params, jax.random.key(0))] * 2)
        ev = evaluate(env, lambda k, x, t: jnp.zeros(1), x0, horizon=5)
        fig = plot_rollouts(env, jax.tree.map(np.asarray, ev.trajectory), "t")
        assert len(fig.axes) == panels
