"""Tests of the gymnasium adapters (:mod:`jmbrl.envs.gym_adapter`): ``gymnasium.make("jmbrl/...")``.

Independent references used here:

* gymnasium's own API checker ``gymnasium.utils.env_checker.check_env``;
* gymnasium's own numpy ``Pendulum-v1`` (spaces, reward semantics, steps);
* the registrations and horizons of ``docs/environments.md`` §1.1 (Qube
  600 / 1500 / 3000 steps), §2 and §3 (pendulums, 200 steps);
* the canonical reward values of §1.8 / §1.9 (hanging down at rest) for the Qube ``reward``
  kwarg;
* the angle conventions of §1.2 / §2 for the rendered frames (pendulum θ = 0 upright; Qube
  α = 0 hanging down).
"""

from __future__ import annotations

import math
import re
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import jmbrl  # noqa: F401  (registers the jmbrl/... ids)

# (gym id, make kwargs, registered horizon from the spec)
IDS = [
    ("jmbrl/Pendulum-v0", {}, 200),
    ("jmbrl/GymPendulum-v1", {}, 200),
    ("jmbrl/Qube-100-v0", {}, 600),
    ("jmbrl/Qube-250-v0", {}, 1500),
    ("jmbrl/Qube-500-v0", {}, 3000),
    ("jmbrl/Qube-500-v0", {"reward": "modified"}, 3000),
]
ID_NAMES = [
    "Pendulum-v0",
    "GymPendulum-v1",
    "Qube-100",
    "Qube-250",
    "Qube-500",
    "Qube-500-modified",
]

# check_env's advice for Box action spaces outside [-1, 1]; gymnasium's own Pendulum-v1
# ([-2, 2]) triggers it too (asserted in test_box_warning_is_gymnasiums_own).
BOX_ADVICE = "For Box action spaces, we recommend using a symmetric and normalized space"


def _check_env_filtered(env):
    """Run check_env with exactly the Box-range advice ignored; any other warning is an error."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings(
            "ignore", message=".*" + re.escape(BOX_ADVICE), category=UserWarning
        )
        check_env(env)


def test_box_warning_is_gymnasiums_own():
    """Reference: gymnasium's own Pendulum-v1 gets the same check_env advice (so filtering it
    for our [-2, 2] / [-5, 5] action spaces is justified). Its render check needs pygame,
    which is not installed, so that part is skipped for gym's env only."""
    env = gymnasium.make("Pendulum-v1")
    with pytest.warns(UserWarning, match=re.escape(BOX_ADVICE)):
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize(("gym_id", "kwargs", "horizon"), IDS, ids=ID_NAMES)
@pytest.mark.slow
def test_check_env(gym_id, kwargs, horizon):
    """Reference: gymnasium's ``check_env`` (spaces, reset/step determinism, seeding,
    render modes, close) with render_mode="rgb_array"; the registered horizon from the spec."""
    env = gymnasium.make(gym_id, render_mode="rgb_array", **kwargs)
    assert env.spec.max_episode_steps == horizon
    _check_env_filtered(env.unwrapped)
    env.close()


def test_spaces_match_gymnasium_pendulum():
    """Reference: gymnasium's own Pendulum-v1 spaces (obs Box([-1, -1, -8], [1, 1, 8]),
    action Box(-2, 2, (1,)), float32)."""
    ours = gymnasium.make("jmbrl/GymPendulum-v1")
    theirs = gymnasium.make("Pendulum-v1")
    assert ours.observation_space == theirs.observation_space
    assert ours.action_space == theirs.action_space
    thesis = gymnasium.make("jmbrl/Qube-500-v0")
    np.testing.assert_array_equal(thesis.action_space.high, [5.0])  # §1.2: ±5 V
    for env in (ours, theirs, thesis):
        env.close()


# ---------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------
ROD = np.array([204, 77, 77], dtype=np.uint8)


def _with_state(env, x):
    """Set the adapter's physical state (the brax State it steps) to ``x``."""
    import jax.numpy as jnp

    state = env._state
    x = jnp.asarray(x, dtype=state.pipeline_state.dtype)
    env._state = state.replace(pipeline_state=x, obs=env.env.observe(env.env.params, x))


def _rod_rows(frame):
    """Mean row index of the rod-coloured pixels (row 0 is the top of the image)."""
    rows, _ = np.nonzero(np.all(frame == ROD, axis=-1))
    assert rows.size > 0
    return rows.mean()


@pytest.mark.parametrize("gym_id", ["jmbrl/Pendulum-v0", "jmbrl/GymPendulum-v1"])
def test_render_pendulum(gym_id):
    """Reference: §2 / §3 convention θ = 0 upright, θ = π hanging: the rod is drawn above the
    image centre upright and below it hanging; frames are uint8 H x W x 3 and change with
    the state."""
    env = gymnasium.make(gym_id, render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    _with_state(env, [0.0, 0.0])
    up = env.render()
    _with_state(env, [math.pi, 0.0])
    down = env.render()
    assert up.shape == down.shape == frame.shape
    assert np.any(up != down)
    centre = (up.shape[0] - 1) / 2
    assert _rod_rows(up) < centre < _rod_rows(down)
    env.close()


@pytest.mark.parametrize("gym_id", ["jmbrl/Qube-100-v0", "jmbrl/Qube-500-v0"])
def test_render_qube(gym_id):
    """Reference: §1.2 convention α = 0 hanging down, α = π upright (pole tip z = -Lp cos α):
    in the side view (right half of the frame) the pendulum is below the pivot at α = 0 and
    above it at α = π; the arm view (left half) changes with θ."""
    env = gymnasium.make(gym_id, render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    _with_state(env, [0.0, 0.0, 0.0, 0.0])
    hanging = env.render()
    _with_state(env, [0.0, math.pi, 0.0, 0.0])
    upright = env.render()
    _with_state(env, [1.0, 0.0, 0.0, 0.0])
    turned = env.render()
    assert hanging.shape == upright.shape == turned.shape == frame.shape
    width = frame.shape[1]
    side = slice(width // 2, width)
    centre = (frame.shape[0] - 1) / 2
    assert _rod_rows(upright[:, side]) < centre < _rod_rows(hanging[:, side])
    arm = slice(0, width // 2)
    assert np.any(turned[:, arm] != hanging[:, arm])
    env.close()


# ---------------------------------------------------------------------------------------
# TimeLimit
# ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_time_limit_truncates_at_horizon():
    """Reference: §2 horizon of 200 steps for Pendulum-v0 (gymnasium's TimeLimit): truncated
    is False for steps 1..199 and True on step 200; never terminated; a reset restarts the
    count."""
    env = gymnasium.make("jmbrl/Pendulum-v0")
    env.reset(seed=1)
    action = np.zeros((1,), dtype=np.float32)
    for t in range(1, 201):
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated
        assert truncated == (t == 200), t
    env.reset(seed=2)
    _, _, _, truncated, _ = env.step(action)
    assert not truncated
    env.close()


# ---------------------------------------------------------------------------------------
# Bad input, ordering, seeding
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("wrapped", [False, True], ids=["unwrapped", "make"])
@pytest.mark.parametrize("gym_id", ["jmbrl/Pendulum-v0", "jmbrl/Qube-500-v0"])
def test_bad_actions_raise(gym_id, wrapped):
    """Reference: the adapter's documented API boundary (wrong shape or non-finite action ->
    ValueError naming the problem); the state is left unchanged by a rejected action."""
    env = gymnasium.make(gym_id)
    target = env if wrapped else env.unwrapped
    target.reset(seed=0)
    before = np.asarray(env.unwrapped._vec).copy()
    for bad in (
        np.zeros((2,), np.float32),
        np.zeros((1, 1), np.float32),
        np.zeros((0,), np.float32),
    ):
        with pytest.raises(ValueError, match=r"shape \(1,\).*" + re.escape(str(bad.shape))):
            target.step(bad)
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="finite"):
            target.step(np.array([bad], dtype=np.float32))
    np.testing.assert_array_equal(np.asarray(env.unwrapped._vec), before)
    # a scalar is accepted for the one-dimensional action and equals the (1,) action
    obs_scalar, r_scalar, *_ = target.step(np.float32(0.5))
    target.reset(seed=0)
    obs_vec, r_vec, *_ = target.step(np.array([0.5], np.float32))
    np.testing.assert_array_equal(obs_scalar, obs_vec)
    assert r_scalar == r_vec
    env.close()


def test_step_before_reset_raises():
    """Reference: gymnasium's reset-before-step contract (OrderEnforcing raises ResetNeeded
    on the made env); the raw adapter raises its own RuntimeError, also for render."""
    env = gymnasium.make("jmbrl/Pendulum-v0", render_mode="rgb_array")
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros((1,), np.float32))
    raw = gymnasium.make("jmbrl/Qube-500-v0", render_mode="rgb_array").unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        raw.step(np.zeros((1,), np.float32))
    with pytest.raises(RuntimeError, match="reset"):
        raw.render()
    env.close()
    raw.close()


@pytest.mark.parametrize(
    "gym_id", ["jmbrl/Pendulum-v0", "jmbrl/GymPendulum-v1", "jmbrl/Qube-250-v0"]
)
def test_seeding(gym_id):
    """Reference: gymnasium's seeding contract: reset(seed=s) twice gives identical
    observations and states (also after steps in between); different seeds differ."""
    env = gymnasium.make(gym_id)
    obs_a, info_a = env.reset(seed=123)
    env.step(env.action_space.sample())
    obs_b, info_b = env.reset(seed=123)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(info_a["state"], info_b["state"])
    obs_c, info_c = env.reset(seed=124)
    assert np.any(obs_c != obs_a)
    assert np.any(info_c["state"] != info_a["state"])
    env.close()


def test_gym_pendulum_adapter_matches_gymnasium_pendulum():
    """Reference: gymnasium's own numpy Pendulum-v1. Its state is set to our reset state
    (``info["state"]``), then both are stepped with the same float32 actions (some beyond
    ±2): observations, rewards (pre-step state, clipped u), next states, flags agree.

    Tolerance: our adapter computes in float32 (default JAX dtype) while gym keeps a
    float64 state; over 12 steps the float32 round-off stays below ~1e-5."""
    ours = gymnasium.make("jmbrl/GymPendulum-v1")
    theirs = gymnasium.make("Pendulum-v1")
    _, info = ours.reset(seed=7)
    theirs.reset(seed=0)
    theirs.unwrapped.state = np.array(info["state"], dtype=np.float64)
    actions = [0.3, -1.7, 2.0, 3.5, -2.7, 1.0, -0.2, 5.0, -5.0, 0.0, 1.9, -1.1]
    for a in actions:
        act = np.array([a], dtype=np.float32)
        o1, r1, term1, trunc1, info = ours.step(act)
        o2, r2, term2, trunc2, _ = theirs.step(act)
        assert o1.dtype == o2.dtype == np.float32
        np.testing.assert_allclose(o1, o2, rtol=0, atol=1e-5)
        np.testing.assert_allclose(r1, r2, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(info["state"], theirs.unwrapped.state, rtol=0, atol=1e-5)
        np.testing.assert_allclose(info["u_applied"], np.clip([a], -2.0, 2.0), rtol=1e-6)
        assert (term1, trunc1) == (term2, trunc2) == (False, False)
    ours.close()
    theirs.close()


@pytest.mark.parametrize(
    ("kwargs", "action", "expected"),
    [
        ({}, 0.0, 0.002 * math.exp(-(math.pi**2))),
        ({"reward": "modified"}, 0.0, 0.04),
        ({"reward": "modified"}, 5.0, 0.039),
        ({"reward": "modified"}, -5.0, 0.039),
    ],
    ids=["original", "modified", "modified-a5", "modified-a-5"],
)
def test_qube_reward_kwarg(kwargs, action, expected):
    """Reference: §1.8 / §1.9 reward values hanging down at rest at θ = 0: original with a = 0
    0.002 exp(-π²) = 1.0345e-7; modified 0.04 with a = 0 and 0.039 with |a| = 5. The reward
    is computed on the pre-step state, which is set to exactly hanging at rest."""
    env = gymnasium.make("jmbrl/Qube-500-v0", **kwargs)
    env.reset(seed=3)
    _with_state(env.unwrapped, [0.0, 0.0, 0.0, 0.0])
    _, reward, terminated, truncated, _ = env.step(np.array([action], np.float32))
    assert not terminated and not truncated
    np.testing.assert_allclose(reward, expected, rtol=1e-5)
    env.close()


@pytest.mark.parametrize(
    ("gym_id", "kwargs"),
    [("jmbrl/Pendulum-v0", {}), ("jmbrl/Qube-100-v0", {"reward": "modified"})],
    ids=["Pendulum-v0", "Qube-100-modified"],
)
def test_single_env_steps_as_the_brax_env(gym_id, kwargs):
    """Reference: the brax env itself (``jmbrl.envs.make``), reset with the key the gym env
    draws from its seeded ``np_random`` (gymnasium's ``seeding.np_random``) and stepped with
    the same float32 actions (some beyond the bounds) by its own ``step`` on the ``State``:
    observations, rewards, ``terminated``, ``info["state"]`` and ``info["u_applied"]`` agree
    at every step, as does ``terminated`` once the Qube's state is outside its box."""
    import jax
    import jax.numpy as jnp
    from gymnasium.utils import seeding

    from jmbrl.envs import make

    env = gymnasium.make(gym_id, **kwargs)
    brax_env = make(gym_id.removeprefix("jmbrl/"), **kwargs)
    obs, info = env.reset(seed=11)
    key = jax.random.key(int(seeding.np_random(11)[0].integers(0, 2**31 - 1)))
    with jax.disable_jit():  # the reference: eager, on the State pytree
        state = brax_env.reset(key)
        # compiled (the gym env) against eager (the reference): the last float32 bits differ
        np.testing.assert_allclose(obs, np.asarray(state.obs), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(info["state"], state.pipeline_state, rtol=1e-6, atol=1e-7)
        bound = brax_env.action_bound
        actions = np.random.default_rng(0).uniform(-1.5 * bound, 1.5 * bound, (8, 1))
        for action in actions.astype(np.float32):
            obs, reward, terminated, truncated, info = env.step(action)
            state = brax_env.step(state, jnp.asarray(action))
            assert obs.dtype == np.float32 and isinstance(reward, float)
            np.testing.assert_allclose(obs, np.asarray(state.obs), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(reward, float(state.reward), rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(info["state"], state.pipeline_state, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(info["u_applied"], state.info["u_applied"], rtol=1e-6)
            assert (terminated, truncated) == (bool(state.done), False)
        if "Qube" in gym_id:  # the arm past the box |theta| <= 2: done on the next step
            _with_state(env.unwrapped, [2.5, 0.0, 0.0, 0.0])
            ref = brax_env.step(env.unwrapped._state, jnp.zeros(1))
            _, _, terminated, _, _ = env.step(np.zeros(1, np.float32))
            assert terminated and bool(ref.done)
    env.close()


@pytest.mark.compiled
def test_single_env_step_is_one_compiled_program():
    """Reference: jit's own trace cache. Every step, whatever the action's value and dtype
    (numpy float32 or float64, a scalar), and a reset in between, calls the same compiled
    program (no retrace), and the step's outputs are fresh numpy arrays (writing to one
    leaves the env alone)."""
    env = gymnasium.make("jmbrl/Pendulum-v0")
    env.reset(seed=0)
    for action in (np.float32([0.5]), np.float64([-3.0]), np.float32(1.0), [0.2]):
        obs, _, _, _, info = env.step(action)
    env.reset(seed=1)
    obs, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert env.unwrapped._step._cache_size() == 1
    before = env.unwrapped._state.obs
    obs[:] = 7.0
    info["state"][:] = 7.0
    np.testing.assert_array_equal(env.unwrapped._state.obs, before)
    env.close()


def test_native_vector_env_steps_every_copy_as_the_single_env_and_resets_next_step():
    """Reference: each copy stepped on its own with the env's ``step`` from the same state
    and action (vmap against a loop), and gymnasium's next-step autoreset rule: the step
    after the horizon's truncation reports reward 0, no termination, and starts a new
    episode that is truncated again ``horizon`` steps later."""
    import jax

    n, horizon = 2, 3
    envs = gymnasium.make_vec(
        "jmbrl/Pendulum-v0", n, vectorization_mode="vector_entry_point", max_episode_steps=horizon
    )
    assert envs.observation_space.shape == (n, 3) and envs.action_space.shape == (n, 1)
    obs, info = envs.reset(seed=1)
    assert obs.shape == (n, 3) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    single = jax.jit(envs.unwrapped.env.step)
    for t in range(2 * horizon + 1):
        actions = rng.uniform(-2.0, 2.0, size=(n, 1)).astype(np.float32)
        before = envs.unwrapped._states
        obs, reward, terminated, truncated, info = envs.step(actions)
        if t == horizon:  # the reset step
            np.testing.assert_array_equal(reward, 0.0)
            assert not terminated.any() and not truncated.any()
            continue
        for i in range(n):
            state_i = jax.tree.map(lambda a, i=i: a[i], before)
            want = single(state_i, jax.numpy.asarray(actions[i]))
            np.testing.assert_allclose(obs[i], np.asarray(want.obs), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(reward[i], float(want.reward), rtol=1e-6)
        assert truncated.all() == (t in (horizon - 1, 2 * horizon)), t
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 1\)"):
        envs.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite"):
        envs.step(np.full((n, 1), np.nan))


@pytest.mark.slow  # a fresh interpreter imports jax (and brax): seconds
def test_registered_horizons_are_the_envs_and_import_jmbrl_loads_no_env():
    """References: each env's own ``horizon`` (the registrations are a static table, so
    that ``import jmbrl`` need not import the envs), and ``sys.modules`` of a fresh
    interpreter after ``import jmbrl.inference``: no brax, no mujoco, no jmbrl.envs."""
    import subprocess
    import sys

    from jmbrl import GYM_HORIZONS
    from jmbrl.envs import make

    for env_id, horizon in GYM_HORIZONS.items():
        assert make(env_id).horizon == horizon, env_id
        assert gymnasium.spec(f"jmbrl/{env_id}").max_episode_steps == horizon
    code = (
        "import sys, jmbrl.inference; "
        "print([m for m in ('brax', 'mujoco', 'jmbrl.envs') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
