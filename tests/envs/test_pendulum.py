"""Tests of the pendulums (:mod:`jmbrl.envs.pendulum`): the thesis set and gymnasium's set.

Independent references used here (see ``docs/environments.md``):

* the check values of §2 (three steps, discrete Jacobians and eigenvalues, ``B_d``,
  zero-action returns 800.0 / 798.197467, the raw-u cost);
* a hand linearisation of the continuous θ̈ formula of §2 (written out below, not taken
  from jmbrl) and the spec's continuous eigenvalues;
* a test-only float64 NumPy transcription of the §2 / §3 equations (:func:`np_step`,
  :func:`np_cost`);
* gymnasium's own classic ``Pendulum-v1`` (numpy) and its functional JAX pendulum
  ``gymnasium.envs.phys2d.pendulum.PendulumFunctional`` (§3, §5 test 10);
* physics: the symplectic Euler step conserves a modified energy, so the energy of the
  undamped, unforced pendulum does not drift (§5 test 4);
* the defining moments of the initial distributions (normal and uniform, §2 / §3).
"""

from __future__ import annotations

import functools
import math

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.phys2d.pendulum import PendulumFunctional
from gymnasium.envs.phys2d.pendulum import PendulumParams as GymFuncParams
from scipy import stats

from jmbrl.envs import pendulum
from jmbrl.envs.rollout import rollout_dynamics, zero_policy

# Constants of §2, written from the spec text (not read from jmbrl).
G_THESIS = 9.80665
DT = 0.05
DAMPING = 1e-2
K_THESIS = 3.0 * G_THESIS / 2.0  # 3 g / (2 l) with l = 1: 14.709975 1/s^2


# ---------------------------------------------------------------------------------------
# Test-only float64 transcription of §2 (thesis) and §3 (gym), plain Python floats.
# ---------------------------------------------------------------------------------------
def np_step(th, thd, u, g, d, max_speed):
    """One semi-implicit Euler step of §2/§3: clip u, new velocity first, then the angle."""
    ub = min(max(u, -2.0), 2.0)
    thdd = 1.5 * g * math.sin(th) - d * thd + 3.0 * ub
    thd_new = min(max(thd + DT * thdd, -max_speed), max_speed)
    return th + DT * thd_new, thd_new


def np_cost(th, thd, u, variant):
    """§2 cost (raw u, (cos θ - 1)^2) or §3 negative reward (wrapped θ, clipped u)."""
    if variant == "thesis":
        return (math.cos(th) - 1.0) ** 2 + 1e-2 * thd**2 + 1e-2 * u**2
    th_n = ((th + math.pi) % (2.0 * math.pi)) - math.pi
    ub = min(max(u, -2.0), 2.0)
    return th_n**2 + 0.1 * thd**2 + 1e-3 * ub**2


# ---------------------------------------------------------------------------------------
# 1. Check values of §2
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
def test_three_steps_check_values():
    """Reference: §2 check values, three steps with u = 1 from (0.3, -0.2)."""
    params = pendulum.thesis_params()
    expected = [
        (0.3083727371, 0.1674547426),
        (0.3354027953, 0.5406011642),
        (0.3820237925, 0.9324199442),
    ]
    x = jnp.array([0.3, -0.2])
    for want in expected:
        x = pendulum.dynamics(params, x, jnp.array([1.0]))
        assert x.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(x), want, rtol=0, atol=1e-9)


@pytest.mark.x64
def test_discrete_jacobians_and_eigenvalues():
    """Reference: §2 check values of the discrete Jacobian at θ = 0 and the eigenvalues at
    θ = 0 and θ = π; the closed form [[1 + dt² k cos θ, dt(1 - d dt)], [dt k cos θ, 1 - d dt]]
    derived by hand from the §2 update."""
    params = pendulum.thesis_params()
    u0 = jnp.array([0.0])
    jac = jax.jacfwd(lambda x: pendulum.dynamics(params, x, u0))

    a_up = np.asarray(jac(jnp.array([0.0, 0.0])))
    np.testing.assert_allclose(a_up, [[1.03677494, 0.049975], [0.73549875, 0.9995]], atol=1e-8)
    hand = np.array(
        [[1 + DT**2 * K_THESIS, DT * (1 - DAMPING * DT)], [DT * K_THESIS, 1 - DAMPING * DT]]
    )
    np.testing.assert_allclose(a_up, hand, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(a_up).real), [0.8255137, 1.2107612], atol=1e-7
    )

    a_down = np.asarray(jac(jnp.array([math.pi, 0.0])))
    eig_down = np.linalg.eigvals(a_down)
    eig_down = eig_down[np.argsort(eig_down.imag)]
    np.testing.assert_allclose(eig_down, [0.98136 - 0.19086j, 0.98136 + 0.19086j], atol=1e-5)


@pytest.mark.x64
@pytest.mark.parametrize("u", [0.0, 1.5, -1.9])
def test_input_jacobian_unclipped(u):
    """Reference: §2 check value B_d = (3 dt², 3 dt) = (0.0075, 0.15) for |u| < 2."""
    params = pendulum.thesis_params()
    for x in ([0.0, 0.0], [math.pi, 0.0], [1.234, -2.5]):
        b = jax.jacfwd(lambda uu, x=x: pendulum.dynamics(params, jnp.array(x), uu))(jnp.array([u]))
        np.testing.assert_allclose(np.asarray(b)[:, 0], [0.0075, 0.15], rtol=1e-14)


@pytest.mark.x64
@pytest.mark.parametrize("u", [2.5, -3.0, 10.0])
def test_input_jacobian_clipped_is_zero(u):
    """Reference: §2 check value B_d = 0 when u is clipped (|u| > 2)."""
    params = pendulum.thesis_params()
    b = jax.jacfwd(lambda uu: pendulum.dynamics(params, jnp.array([0.4, 0.1]), uu))(jnp.array([u]))
    np.testing.assert_array_equal(np.asarray(b), np.zeros((2, 1)))


@pytest.mark.x64
def test_continuous_eigenvalues():
    """Reference: hand linearisation of the §2 formula θ̈ = k sin θ - d θ̇ + 3 ū, i.e.
    A = [[0, 1], [±k, -d]] at θ = 0 / π, and the §2 eigenvalues +3.830362, -3.840362 (upright)
    and -0.005 ± 3.835355j (down). The library's θ̈ is recovered exactly from one step
    (θ̈ = (θ̇' - θ̇) / dt: no speed clip in the thesis set) and linearised by jacfwd."""
    # My own linearisation from the spec formula (no jmbrl involved).
    a_up_hand = np.array([[0.0, 1.0], [K_THESIS, -DAMPING]])
    a_down_hand = np.array([[0.0, 1.0], [-K_THESIS, -DAMPING]])
    eig_up = np.sort(np.linalg.eigvals(a_up_hand).real)
    np.testing.assert_allclose(eig_up, [-3.840362, 3.830362], atol=1e-6)
    eig_down = np.linalg.eigvals(a_down_hand)
    eig_down = eig_down[np.argsort(eig_down.imag)]
    np.testing.assert_allclose(eig_down, [-0.005 - 3.835355j, -0.005 + 3.835355j], atol=1e-6)

    params = pendulum.thesis_params()

    def f_lib(x, u):
        x_next = pendulum.dynamics(params, x, u)
        return jnp.stack([x[1], (x_next[1] - x[1]) / params.dt])

    u0 = jnp.array([0.0])
    for theta, hand in ((0.0, a_up_hand), (math.pi, a_down_hand)):
        a_lib = np.asarray(jax.jacfwd(f_lib)(jnp.array([theta, 0.0]), u0))
        np.testing.assert_allclose(a_lib, hand, rtol=1e-12, atol=1e-12)
        b_lib = np.asarray(jax.jacfwd(f_lib, argnums=1)(jnp.array([theta, 0.0]), u0))
        np.testing.assert_allclose(b_lib[:, 0], [0.0, 3.0], rtol=1e-12)


@pytest.mark.x64
@pytest.mark.compiled
def test_zero_action_returns():
    """Reference: §2 check values, zero-action cost over 200 steps: 800.0 from (π, 0) and
    798.197467 from (π - 0.1, 0). (Compiled: a 200-step eager scan compiles one slice per
    step index and takes ~25 s.)"""
    params = pendulum.thesis_params()
    x0 = jnp.array([[math.pi, 0.0], [math.pi - 0.1, 0.0]])

    def total_cost(x):
        traj = rollout_dynamics(
            functools.partial(pendulum.dynamics, params),
            zero_policy(1),
            x,
            jax.random.key(0),
            params.horizon,
            cost=functools.partial(pendulum.cost, params),
        )
        return -jnp.sum(traj.rewards)

    assert params.horizon == 200
    costs = np.asarray(jax.jit(jax.vmap(total_cost))(x0))
    np.testing.assert_allclose(costs[0], 800.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(costs[1], 798.197467, rtol=0, atol=1e-6)


@pytest.mark.x64
def test_cost_uses_raw_action_dynamics_clipped():
    """Reference: §2 (the cost reads the unclipped u; clipping is part of the dynamics) and
    its canonical values (0 upright at rest, 4 hanging at rest); §3 (gym reward uses the
    clipped u, minimum -16.2736044)."""
    p = pendulum.thesis_params()
    x = jnp.array([0.7, -1.3])
    c2 = pendulum.cost(p, x, jnp.array([2.0]))
    c3 = pendulum.cost(p, x, jnp.array([3.0]))
    assert float(c3) > float(c2)
    np.testing.assert_allclose(float(c3 - c2), 1e-2 * (9.0 - 4.0), rtol=1e-12)
    np.testing.assert_array_equal(
        np.asarray(pendulum.dynamics(p, x, jnp.array([3.0]))),
        np.asarray(pendulum.dynamics(p, x, jnp.array([2.0]))),
    )
    np.testing.assert_allclose(float(pendulum.cost(p, jnp.zeros(2), jnp.zeros(1))), 0.0, atol=0)
    np.testing.assert_allclose(
        float(pendulum.cost(p, jnp.array([math.pi, 0.0]), jnp.zeros(1))), 4.0, rtol=1e-15
    )
    np.testing.assert_allclose(
        float(pendulum.reward(p, x, jnp.array([3.0]))), -float(c3), rtol=1e-15
    )

    q = pendulum.gym_params()
    np.testing.assert_array_equal(
        np.asarray(pendulum.cost(q, x, jnp.array([3.0]))),
        np.asarray(pendulum.cost(q, x, jnp.array([2.0]))),
    )
    worst = pendulum.reward(q, jnp.array([math.pi - 1e-12, 8.0]), jnp.array([5.0]))
    np.testing.assert_allclose(float(worst), -16.2736044, atol=1e-7)


@pytest.mark.x64
@pytest.mark.parametrize("variant", ["thesis", "gym"])
def test_matches_numpy_transcription(variant):
    """Reference: a test-only float64 transcription of the §2 / §3 equations (np_step,
    np_cost) at random states, including |u| > 2 and (gym) the ±8 speed clip."""
    if variant == "thesis":
        params, g, d, vmax = pendulum.thesis_params(), G_THESIS, DAMPING, math.inf
    else:
        params, g, d, vmax = pendulum.gym_params(), 10.0, 0.0, 8.0
    rng = np.random.default_rng(7)
    n = 256
    xs = np.c_[rng.uniform(-3 * math.pi, 3 * math.pi, n), rng.uniform(-9.0, 9.0, n)]
    us = rng.uniform(-4.0, 4.0, (n, 1))
    x_next = np.asarray(
        jax.vmap(pendulum.dynamics, (None, 0, 0))(params, jnp.asarray(xs), jnp.asarray(us))
    )
    c = np.asarray(jax.vmap(pendulum.cost, (None, 0, 0))(params, jnp.asarray(xs), jnp.asarray(us)))
    want_x = np.array([np_step(x[0], x[1], u[0], g, d, vmax) for x, u in zip(xs, us)])
    want_c = np.array([np_cost(x[0], x[1], u[0], variant) for x, u in zip(xs, us)])
    np.testing.assert_allclose(x_next, want_x, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(c, want_c, rtol=1e-13, atol=1e-13)
    if variant == "gym":
        assert np.any(np.abs(want_x[:, 1]) == 8.0), "the sample should hit the speed clip"


@pytest.mark.x64
@pytest.mark.parametrize("variant", ["thesis", "gym"])
@pytest.mark.slow
def test_env_step_equals_numpy_transcription(variant):
    """Reference: np_step / np_cost (float64 transcription). PendulumEnv.step (which, for the
    thesis set, reuses cos/sin from the observation) must give the transcription's state,
    reward and observation over a 200-step random-action episode with |u| up to 4."""
    if variant == "thesis":
        env, g, d, vmax = pendulum.PendulumEnv(), G_THESIS, DAMPING, math.inf
    else:
        env, g, d, vmax = pendulum.PendulumEnv(pendulum.gym_params()), 10.0, 0.0, 8.0
    rng = np.random.default_rng(11)
    state = env.reset(jax.random.PRNGKey(3))
    x = np.asarray(state.pipeline_state, dtype=np.float64)
    for _ in range(200):
        u = rng.uniform(-4.0, 4.0)
        state = env.step(state, jnp.array([u]))
        want_r = -np_cost(x[0], x[1], u, variant)
        x = np.asarray(np_step(x[0], x[1], u, g, d, vmax))
        np.testing.assert_allclose(np.asarray(state.pipeline_state), x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(float(state.reward), want_r, rtol=1e-12, atol=1e-12)
        want_obs = [math.cos(x[0]), math.sin(x[0]), x[1]]
        np.testing.assert_allclose(np.asarray(state.obs), want_obs, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(state.info["u_applied"]), [np.clip(u, -2, 2)])


# ---------------------------------------------------------------------------------------
# 2. Step-by-step equivalence with gymnasium's numpy Pendulum-v1
# ---------------------------------------------------------------------------------------
N_EPISODES = 10
N_STEPS = 200


def _gym_episodes(action_dtype):
    """Run gymnasium's own Pendulum-v1 for N_EPISODES x N_STEPS random actions in [-4, 4].

    Returns states [E, T+1, 2] (float64, gym's ``state``), actions [E, T, 1], observations
    [E, T, 3] (float32) and rewards [E, T].
    """
    env = gymnasium.make("Pendulum-v1").unwrapped
    rng = np.random.default_rng(2024)
    states, actions, observations, rewards = [], [], [], []
    for episode in range(N_EPISODES):
        env.reset(seed=episode)
        s = [np.array(env.state, dtype=np.float64)]
        acts = rng.uniform(-4.0, 4.0, (N_STEPS, 1)).astype(action_dtype)
        obs, rew = [], []
        for a in acts:
            o, r, terminated, truncated, _ = env.step(a)
            assert not terminated and not truncated
            s.append(np.array(env.state, dtype=np.float64))
            obs.append(o)
            rew.append(r)
        states.append(s)
        actions.append(acts)
        observations.append(obs)
        rewards.append(rew)
    env.close()
    return (
        np.array(states),
        np.array(actions),
        np.array(observations),
        np.array(rewards, dtype=np.float64),
    )


def _our_rollouts(x0, actions):
    """Open-loop roll-outs of gym_params() with the given actions, vmapped over episodes."""
    params = pendulum.gym_params()

    def one(x, acts):
        traj = rollout_dynamics(
            functools.partial(pendulum.dynamics, params),
            lambda key, x, t: acts[t],
            x,
            jax.random.key(0),
            acts.shape[0],
            cost=functools.partial(pendulum.cost, params),
        )
        obs = jax.vmap(functools.partial(pendulum.observe, params))(traj.states[1:])
        return traj.states, obs, traj.rewards

    return jax.vmap(one)(jnp.asarray(x0), jnp.asarray(actions, dtype=jnp.float64))


@pytest.mark.x64
@pytest.mark.compiled
def test_open_loop_equals_gymnasium_pendulum_float64_actions():
    """Reference: gymnasium's own numpy Pendulum-v1 (``gymnasium.make("Pendulum-v1")``),
    10 episodes x 200 random actions in [-4, 4], float64 actions.

    With float64 actions gym computes everything in float64, so our open-loop roll-out from
    gym's start state must follow gym's trajectory to round-off (observations are float32 in
    gym, hence their looser tolerance)."""
    states, actions, observations, rewards = _gym_episodes(np.float64)
    assert np.abs(actions).max() > 3.5 and np.any(np.abs(states[..., 1]) == 8.0)
    xs, obs, rew = jax.jit(_our_rollouts)(states[:, 0], actions)
    np.testing.assert_allclose(np.asarray(xs), states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rew), rewards, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(obs), observations, rtol=0, atol=1e-6)


@pytest.mark.x64
def test_step_by_step_equals_gymnasium_pendulum_float32_actions():
    """Reference: gymnasium's own numpy Pendulum-v1, 10 episodes x 200 random float32
    actions in [-4, 4] (what ``action_space.sample()`` gives), each step compared from
    gym's own pre-step state.

    Tolerance: gym's state is float64, but with a float32 action NumPy evaluates the
    ``3 / (m l^2) * u`` term and ``0.001 * u**2`` in float32 (NEP 50 scalar promotion), so
    each step differs from float64 by up to ~6 * 2^-24 * dt ≈ 2e-8 in θ̇ (and the float32
    observation rounds by ~5e-7 at |θ̇| = 8); errors of one step only, not accumulated.
    (Open loop, the swinging pendulum amplifies these 2e-8 steps to ~5e-5 in the reward
    over 200 steps, so the open-loop comparison above uses float64 actions instead.)"""
    params = pendulum.gym_params()
    states, actions, observations, rewards = _gym_episodes(np.float32)
    pre = jnp.asarray(states[:, :-1].reshape(-1, 2))
    acts = jnp.asarray(actions.reshape(-1, 1), dtype=jnp.float64)
    nxt = jax.vmap(pendulum.dynamics, (None, 0, 0))(params, pre, acts)
    rew = jax.vmap(pendulum.reward, (None, 0, 0))(params, pre, acts)
    obs = jax.vmap(pendulum.observe, (None, 0))(params, nxt)
    np.testing.assert_allclose(np.asarray(nxt), states[:, 1:].reshape(-1, 2), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(rew), rewards.reshape(-1), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(obs), observations.reshape(-1, 3), rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------
# 3. Cross-check with gymnasium's functional JAX pendulum (§5 test 10)
# ---------------------------------------------------------------------------------------
def _functional_batch(n=512, seed=3):
    """Random states with |θ̇| <= 5 (then |θ̇'| <= 5 + dt (15 + 6) < 8: no speed clip) and
    actions in [-3, 3] (some clipped)."""
    rng = np.random.default_rng(seed)
    xs = np.c_[rng.uniform(-2 * math.pi, 2 * math.pi, n), rng.uniform(-5.0, 5.0, n)]
    us = rng.uniform(-3.0, 3.0, (n, 1))
    return jnp.asarray(xs), jnp.asarray(us)


def _functional_transition(xs, us, g=10.0):
    func = PendulumFunctional()
    fparams = GymFuncParams(g=g)
    return jax.vmap(lambda s, a: func.transition(s, a, None, fparams))(xs, us)


@pytest.mark.x64
@pytest.mark.parametrize("g", [10.0, G_THESIS])
def test_undamped_thesis_transition_equals_gymnasium_functional(g):
    """Reference: gymnasium's ``PendulumFunctional.transition`` (phys2d). With damping 0 and
    no speed clip hit, the thesis transition (g passed to both) must be bit-identical when
    evaluated op by op (same operations in the same order); compiled, XLA may contract
    multiply-adds differently, so allow a few ulps there."""
    xs, us = _functional_batch()
    params = pendulum.thesis_params(g=g, damping=0.0)
    theirs = _functional_transition(xs, us, g=g)
    assert np.abs(np.asarray(theirs)[:, 1]).max() < 8.0
    with jax.disable_jit():
        ours = jax.vmap(pendulum.dynamics, (None, 0, 0))(params, xs, us)
        theirs_eager = _functional_transition(xs, us, g=g)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs_eager))
    with jax.disable_jit(False):
        ours_jit = jax.jit(jax.vmap(pendulum.dynamics, (None, 0, 0)))(params, xs, us)
    np.testing.assert_allclose(np.asarray(ours_jit), np.asarray(theirs), rtol=0, atol=1e-14)


@pytest.mark.x64
def test_damping_difference_to_gymnasium_functional():
    """Reference: gymnasium's ``PendulumFunctional.transition`` with g = 10 and §5 test 10:
    with damping d = 0.01 on, ours - theirs = (-d θ̇ dt², -d θ̇ dt) exactly (to round-off)."""
    xs, us = _functional_batch(seed=4)
    params = pendulum.thesis_params(g=10.0)
    assert params.damping == DAMPING
    ours = np.asarray(jax.vmap(pendulum.dynamics, (None, 0, 0))(params, xs, us))
    theirs = np.asarray(_functional_transition(xs, us))
    thd = np.asarray(xs)[:, 1]
    diff = ours - theirs
    np.testing.assert_allclose(diff[:, 1], -DAMPING * thd * DT, rtol=0, atol=1e-14)
    np.testing.assert_allclose(diff[:, 0], -DAMPING * thd * DT**2, rtol=0, atol=1e-14)
    assert np.abs(diff[:, 1]).max() > 1e-3  # the damping term is really there


# ---------------------------------------------------------------------------------------
# 4. Energy behaviour of the symplectic Euler step (§5 test 4)
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
@pytest.mark.compiled
@pytest.mark.parametrize(
    "x0", [(math.pi - 1.0, 0.0), (0.2, 0.0), (math.pi, 8.0)], ids=["swing", "large", "rotate"]
)
def test_energy_bounded_no_drift(x0):
    """Reference: physics. With d = 0, u = 0 the Hamiltonian H = θ̇²/2 + k cos θ is separable
    and the velocity-first (symplectic) Euler step conserves the modified Hamiltonian
    H~ = H + (dt/2) k θ̇ sin θ + O(dt²) (backward error analysis), so over 1e4 steps the
    energy error stays within the O(dt) band |H - H~| and shows no secular drift. An
    explicit-Euler control run (test-only) drifts by orders of magnitude more."""
    params = pendulum.thesis_params(damping=0.0)
    n_steps = 10_000
    roll = jax.jit(
        lambda x: rollout_dynamics(
            functools.partial(pendulum.dynamics, params),
            zero_policy(1),
            x,
            jax.random.key(0),
            n_steps,
        ).states
    )
    th, thd = np.asarray(roll(jnp.array(x0))).T
    energy = 0.5 * thd**2 + K_THESIS * np.cos(th)
    err = energy - energy[0]
    band = 0.5 * DT * K_THESIS * np.abs(thd * np.sin(th))
    # bounded: within the O(dt) band of the modified Hamiltonian (both ends), plus O(dt²) slack
    assert np.abs(err).max() <= 2.0 * band.max() + 0.05
    # no drift: the second half's error is no larger than the first half's, the trend ~ 0
    half = n_steps // 2
    assert np.abs(err[half:]).max() <= 1.05 * np.abs(err[: half + 1]).max()
    slope = np.polyfit(np.arange(n_steps + 1) * DT, err, 1)[0]  # per second
    assert abs(slope) * n_steps * DT < 0.05 * max(np.abs(err).max(), 1e-3)
    # the modified Hamiltonian is conserved one order better
    modified = energy + 0.5 * DT * K_THESIS * thd * np.sin(th)
    assert np.abs(modified - modified[0]).max() < 0.25 * max(np.abs(err).max(), 1e-3)

    # control: explicit Euler (old velocity in the angle update) gains energy steadily
    th_e, thd_e = x0
    for _ in range(n_steps):
        th_e, thd_e = th_e + DT * thd_e, thd_e + DT * K_THESIS * math.sin(th_e)
    explicit_err = 0.5 * thd_e**2 + K_THESIS * math.cos(th_e) - energy[0]
    assert explicit_err > 100.0 * np.abs(err).max()


# ---------------------------------------------------------------------------------------
# 5. Initial distributions and periodicity
# ---------------------------------------------------------------------------------------
N_DRAWS = 20_000


def _draws(params, seed):
    keys = jax.random.split(jax.random.key(seed), N_DRAWS)
    return np.asarray(
        jax.vmap(functools.partial(pendulum.sample_initial_state, params))(keys), dtype=np.float64
    )


def test_thesis_initial_distribution():
    """Reference: §2, x0 ~ N((π, 0), diag(1e-2, 1e-6)); sample moments of 2e4 draws within
    ~5 standard errors (mean: σ/√n; variance: σ²√(2/n); covariance: σ1σ2/√n), plus a
    Kolmogorov-Smirnov test of the standardised marginals against N(0, 1)."""
    x = _draws(pendulum.thesis_params(), seed=11)
    assert x.shape == (N_DRAWS, 2)
    n = N_DRAWS
    sd = np.array([0.1, 1e-3])
    mean = x.mean(axis=0)
    assert np.all(np.abs(mean - [math.pi, 0.0]) < 5 * sd / math.sqrt(n)), mean
    cov = np.cov(x.T)
    assert np.all(np.abs(np.diag(cov) / sd**2 - 1.0) < 5 * math.sqrt(2.0 / n)), cov
    assert abs(cov[0, 1]) < 5 * sd[0] * sd[1] / math.sqrt(n)
    z = (x - np.array([math.pi, 0.0])) / sd
    for j in range(2):
        assert stats.kstest(z[:, j], "norm").pvalue > 1e-3


def test_gym_initial_distribution():
    """Reference: §3, x0 ~ U([-π, π] x [-1, 1]): support, mean 0 and variance (2a)²/12 within
    ~5 standard errors, no correlation, and a Kolmogorov-Smirnov test against the uniform."""
    x = _draws(pendulum.gym_params(), seed=12)
    half = np.array([math.pi, 1.0])
    assert np.all(np.abs(x) <= half)
    # both ends of each interval are reached: P(no draw within 0.1% of an end) = e^-10
    assert np.all(x.min(axis=0) < -0.999 * half) and np.all(x.max(axis=0) > 0.999 * half)
    n = N_DRAWS
    var = half**2 / 3.0
    assert np.all(np.abs(x.mean(axis=0)) < 5 * np.sqrt(var / n)), x.mean(axis=0)
    # Var of the sample variance of U(-a, a): (μ4 - σ⁴)/n with μ4 = a⁴/5
    se_var = np.sqrt((half**4 / 5 - var**2) / n)
    assert np.all(np.abs(x.var(axis=0) - var) < 5 * se_var), x.var(axis=0)
    assert abs(np.corrcoef(x.T)[0, 1]) < 5 / math.sqrt(n)
    for j in range(2):
        assert stats.kstest(x[:, j], "uniform", args=(-half[j], 2 * half[j])).pvalue > 1e-3


@pytest.mark.x64
@pytest.mark.parametrize("variant", ["thesis", "gym"])
def test_periodic_in_theta(variant):
    """Reference: §5 test 7 (symmetry). The dynamics commute with θ -> θ + 2π (the angle
    shifts, the velocity is unchanged), the cost and the observation are 2π-periodic."""
    params = pendulum.thesis_params() if variant == "thesis" else pendulum.gym_params()
    rng = np.random.default_rng(5)
    n = 200
    xs = np.c_[rng.uniform(-math.pi, math.pi, n), rng.uniform(-6.0, 6.0, n)]
    if variant == "gym":  # keep away from the wrap θ = ±π where round-off may flip the branch
        xs[:, 0] = np.clip(xs[:, 0], -math.pi + 1e-3, math.pi - 1e-3)
    us = rng.uniform(-3.0, 3.0, (n, 1))
    shift = np.array([2 * math.pi, 0.0])
    dyn = jax.vmap(pendulum.dynamics, (None, 0, 0))
    cost = jax.vmap(pendulum.cost, (None, 0, 0))
    obs = jax.vmap(pendulum.observe, (None, 0))
    for k in (1, -3):
        xk = jnp.asarray(xs + k * shift)
        np.testing.assert_allclose(
            np.asarray(dyn(params, xk, jnp.asarray(us))),
            np.asarray(dyn(params, jnp.asarray(xs), jnp.asarray(us))) + k * shift,
            rtol=0,
            atol=1e-12,
        )
        np.testing.assert_allclose(
            np.asarray(cost(params, xk, jnp.asarray(us))),
            np.asarray(cost(params, jnp.asarray(xs), jnp.asarray(us))),
            rtol=0,
            atol=1e-11,
        )
        np.testing.assert_allclose(
            np.asarray(obs(params, xk)),
            np.asarray(obs(params, jnp.asarray(xs))),
            rtol=0,
            atol=1e-13,
        )


def test_params_check_leaves_jax_rebuilt_params_alone():
    """Reference: the check's contract (concrete Python and NumPy numbers only). JAX rebuilds
    params with other leaves: gradients (negative here), stacked batches, tracers, axis
    placeholders; none is refused, while a NumPy batch with one bad mass is, elementwise."""
    params = pendulum.thesis_params()
    x, u = jnp.array([0.8, 1.5]), jnp.array([0.4])

    # d theta_dot' / d m < 0 for u > 0: the gradient has negative leaves, as JAX arrays
    grads = jax.grad(lambda p: pendulum.dynamics(p, x, u)[1])(params)
    assert isinstance(grads, pendulum.PendulumParams) and float(grads.m) < 0
    # a tree of NumPy 0-d arrays (as a checkpoint restores it), then one of axis specs
    np_params = jax.tree.map(np.asarray, params)
    assert float(np_params.m) == 1.0
    assert jax.tree.map(lambda _: None, params).m is None
    # a vmapped batch of masses (traced inside, stacked NumPy outside)
    masses = np.array([0.5, 1.0, 2.0])
    batch = jax.tree.map(lambda *leaves: np.stack(leaves), *[params.replace(m=m) for m in masses])
    out = jax.vmap(pendulum.dynamics, in_axes=(0, None, None))(batch, x, u)
    assert out.shape == (3, 2)
    with pytest.raises(ValueError, match=r"PendulumParams: m=array\(\[ 0.5, -1. ,  2. \]\)"):
        params.replace(m=np.array([0.5, -1.0, 2.0]))
    with pytest.raises(ValueError, match=r"PendulumParams: dt=0 must be a finite number > 0"):
        params.replace(dt=0)


def test_float32_env_step_rounds_as_the_pure_functions_and_near_float64():
    """float32 (the default): the brax env's thesis step reads sin and cos off the
    observation, the pure ``dynamics`` / ``cost`` compute them (both with
    :func:`jmbrl.utils.fastmath.sincos`), so the two agree to 2 ulp, step by step, over a
    200-step random-action episode (the same floats eagerly; under jit the two programs may
    fuse a multiply-add differently: 1 ulp of the reward was seen; with ``jnp.sin``/``cos``
    in the pure functions the states differed by up to 6 ulp in this episode, which this
    catches); and both stay within float32 round-off of the float64 transcription
    (:func:`np_step`, :func:`np_cost`) applied to the same pre-step state."""
    env = pendulum.PendulumEnv()
    p = env.params
    rng = np.random.default_rng(5)
    state = env.reset(jax.random.PRNGKey(7))
    step = jax.jit(env.step)
    dyn = jax.jit(functools.partial(pendulum.dynamics, p))
    cost = jax.jit(functools.partial(pendulum.cost, p))
    for _ in range(200):
        x = state.pipeline_state
        assert x.dtype == jnp.float32
        u = jnp.asarray([rng.uniform(-4.0, 4.0)], jnp.float32)
        state = step(state, u)
        np.testing.assert_array_max_ulp(np.asarray(state.pipeline_state), dyn(x, u), maxulp=2)
        np.testing.assert_array_max_ulp(np.asarray(state.reward), -np.asarray(cost(x, u)), 2)
        xd, ud = np.asarray(x, np.float64), float(u[0])
        want = np_step(xd[0], xd[1], ud, G_THESIS, DAMPING, math.inf)
        np.testing.assert_allclose(np.asarray(state.pipeline_state), want, rtol=2e-6, atol=2e-6)
        want_c = np_cost(xd[0], xd[1], ud, "thesis")
        np.testing.assert_allclose(float(state.reward), -want_c, rtol=2e-6, atol=2e-6)
