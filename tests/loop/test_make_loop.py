"""The loop as a library (:func:`jmbrl.loop.make_loop`) on the double integrator.

References: a hand-written Python loop over :func:`jmbrl.loop.iterate` (the driver the
experiments used before the library had one) for the controllers acting; the NumPy Riccati
gains (``np_lqr``) for the policy distilled by DAgger in the model, whose linear gain
approaches the LQR gain as the real data grow; the uninterrupted run for a run saved and
resumed through :mod:`jmbrl.loop.checkpoint`.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.agents.dagger import DAggerConfig, Learner
from jmbrl.loop import (
    Distill,
    Exploration,
    TransitionBuffer,
    Until,
    collect,
    explore,
    iterate,
    make_loop,
    nearest_rows,
    run,
    spread_states,
)
from jmbrl.loop.checkpoint import load_loop_state, save_loop_state
from tests.control.test_i2c import np_lqr
from tests.loop.test_mbrl import LinearEnv, T, _spec

X0 = np.array([[1.0, 0.0], [-0.5, 1.0], [0.3, -0.8]])
X_EVAL = np.array([[0.8, 0.3], [-1.0, -0.2]])


def linear_learner() -> Learner:
    """A linear policy ``u = L x`` fitted by least squares (no hidden state, so the
    expected gain is plain algebra)."""

    def init(key):
        del key
        return jnp.zeros((1, 2))

    def fit(params, xs, us, key):
        del params, key
        gain = np.linalg.lstsq(np.asarray(xs), np.asarray(us), rcond=None)[0].T
        return jnp.asarray(gain, jnp.float32), {"train_rmse": 0.0}

    def policy(params):
        return lambda key, x, t: params @ x

    return Learner(init, fit, policy)


def _policy_spec(**kw):
    base = _spec(episodes=1, dither_std=1.0)

    def plan_starts(key):
        return jax.random.normal(key, (4, 2))

    distill = Distill(
        linear_learner(),
        DAggerConfig(rounds=2, episodes_per_round=4, horizon=T, buffer_size=10_000, beta0=1.0),
    )
    return dataclasses.replace(
        base,
        acting="policy",
        plan_starts=plan_starts,
        eval_starts={"fixed": X_EVAL},
        distill=distill,
        capacity=2_000,
        **kw,
    )


def _exploration(env):
    data, _ = collect(env, lambda k, x, t: jnp.zeros(1), jax.random.key(1), 1, 5)
    return data._replace(actions=data.actions + 1.0)  # some excitation


def _strip_times(history):
    """The rows without their wall times and compile counts (a resumed process compiles its
    programs again)."""
    return [{k: v for k, v in h.items() if not k.endswith(("_s", "_compiles"))} for h in history]


@pytest.mark.x64
@pytest.mark.compiled
def test_make_loop_with_controllers_acting_is_the_loop_over_iterate():
    """Reference: the Python loop over ``iterate`` the experiments ran before: the same
    buffer, controllers and evaluation per iteration, and the stop at the budget."""
    spec = dataclasses.replace(_spec(episodes=2), plan_starts=X0, capacity=1_000)
    root = jax.random.key(0)
    data = _exploration(spec.env)
    loop = make_loop(spec)
    state = loop.init(root, data)
    buffer = TransitionBuffer.create(1_000, 2, 1, dtype=data.states.dtype).add(data)
    plan = None
    for k in (1, 2):
        buffer, it = iterate(spec, jax.random.fold_in(root, k), k, buffer, X0, plan)
        plan = it.controller
        state, info = loop.update(state)
        for a, b in zip(state.buffer, buffer, strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(state.plan.K, plan.K)
        np.testing.assert_array_equal(info.evaluations["plan"].returns, it.evaluation.returns)
        assert state.env_steps == int(buffer.size) == 5 + 2 * T * k
        assert info.row["eval_success_plan"] == int(np.sum(it.evaluation.success))
    # the budget: after 5 + 4 x 30 steps, another iteration of 2 x 30 would pass it
    result = run(loop, state, Until(budget=5 + 4 * T + 2 * T - 1, solved=False))
    assert result.reason == "budget" and result.state.iteration == 2
    rows = []  # brax's hook: (real steps so far, the iteration's row)
    result = run(
        loop,
        state,
        Until(budget=10_000, iterations=3, solved=False),
        progress_fn=lambda step, row: rows.append((step, row)),
    )
    assert result.reason == "iterations" and result.state.iteration == 3
    assert rows == [(result.state.env_steps, result.state.history[-1])]
    assert rows[0][0] == 5 + 2 * T * 3


@pytest.mark.x64
@pytest.mark.compiled
def test_dagger_in_the_model_learns_the_lqr_gain_as_data_grow():
    """Reference: the NumPy Riccati gain at t = 0. The policy acting, each iteration fits the
    ridge model, plans I2C on it from fresh starts, distils the mixture of its controllers
    into a linear policy by DAgger in the model and acts with that policy: the policy's gain
    approaches the LQR gain as the real data wash the ridge bias out."""
    spec = _policy_spec()
    lqr, _ = np_lqr(T)
    loop = make_loop(spec)
    state = loop.init(jax.random.key(0), _exploration(spec.env))
    errors, steps = [], [state.env_steps]
    for _ in range(5):
        state, info = loop.update(state)
        errors.append(float(np.max(np.abs(np.asarray(state.policy_params) - lqr[0]))))
        steps.append(state.env_steps)
        # the acting episode started from the env's reset and entered the data, counted
        assert info.new.states.shape[0] == T == steps[-1] - steps[-2]
        assert set(info.evaluations) == {"fixed"}
        assert info.dagger is not None and len(info.dagger.history) == 2
    assert errors[-1] < 0.5 * errors[0], errors
    assert errors[-1] < 0.1 * np.max(np.abs(lqr[0])), (errors, lqr[0])


@pytest.mark.x64
@pytest.mark.compiled
def test_guide_episodes_add_the_mixtures_own_episodes_to_the_policys():
    """Reference: the same loop without guide episodes, and the mixture's action computed
    from the iteration's plan (:func:`jmbrl.agents.dagger.mixture_action`). With
    ``guide_episodes=1`` the policy's episode (the same rows) is followed by one of DAgger's
    expert from the env's reset, whose actions are the mixture's at its states and times,
    clipped (no dither here; the guide episodes are dithered as the policy's); every step
    counted."""
    from jmbrl.agents.dagger import mixture_action, mixture_from_i2c

    root = jax.random.key(0)
    spec = dataclasses.replace(_policy_spec(), dither_std=0.0)  # the mixture's own actions
    data = _exploration(spec.env)
    plain, _ = make_loop(spec).update(make_loop(spec).init(root, data))
    guided_loop = make_loop(dataclasses.replace(spec, guide_episodes=1))
    state, info = guided_loop.update(guided_loop.init(root, data))
    assert info.row["guide_steps"] == T and info.row["new_steps"] == 2 * T
    assert state.env_steps == plain.env_steps + T
    new, own = info.new, jax.tree.map(lambda a: a[-T:], state.buffer.ordered())
    np.testing.assert_array_equal(
        np.asarray(plain.buffer.ordered()[0]), state.buffer.ordered()[0][:-T]
    )
    mix = mixture_from_i2c(info.plan)
    bound = spec.env.action_bound
    want = [
        np.clip(np.asarray(mixture_action(mix, t, x).mean), -bound, bound)
        for t, x in enumerate(np.asarray(new.states[T:]))
    ]
    np.testing.assert_allclose(np.asarray(new.actions[T:]), np.stack(want), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(own[0]), np.asarray(new.states[T:]))
    with pytest.raises(ValueError, match="guide_episodes must be >= 0"):
        dataclasses.replace(spec, guide_episodes=-1)


def _failing_planner(spec):
    """``spec.planner`` with every plan flagged as lost positive definiteness."""
    plan = spec.planner

    def failing(params, x0, start):
        result = plan(params, x0, start)
        return result._replace(ok=jnp.zeros_like(result.ok))

    return failing


@pytest.mark.x64
@pytest.mark.compiled
def test_when_every_plan_fails_the_previous_policy_acts_again():
    """Reference: the previous iteration's policy rolled out by ``collect`` with the
    iteration's acting key (``split(fold_in(root, k), 4)[3]``). When every plan of an
    iteration loses positive definiteness there is no expert to distil: the previous policy
    acts, its episode counted and added; in the first iteration there is no previous policy
    and the error says so."""
    root = jax.random.key(0)
    spec = _policy_spec()
    data = _exploration(spec.env)
    state, _ = make_loop(spec).update(make_loop(spec).init(root, data))
    failing = dataclasses.replace(spec)
    failing.__dict__["planner"] = _failing_planner(spec)  # the cached_property's slot
    loop = make_loop(failing)
    after, info = loop.update(state)
    assert info.dagger is None and info.row["dagger_best_round"] == -1
    assert info.row["i2c_failed"] == 4
    np.testing.assert_array_equal(after.policy_params, state.policy_params)
    np.testing.assert_array_equal(after.plan.K, state.plan.K)  # the last plan that acted
    key_act = jax.random.split(jax.random.fold_in(root, 2), 4)[3]
    policy = spec.distill.learner.policy(state.policy_params)
    want, _ = collect(spec.env, policy, key_act, 1, T, dither_std=spec.dither_std)
    np.testing.assert_allclose(info.new.states, want.states, rtol=1e-12)
    assert after.env_steps == state.env_steps + T
    with pytest.raises(FloatingPointError, match="no previous policy"):
        loop.update(loop.init(root, data))


@pytest.mark.x64
@pytest.mark.compiled
def test_when_dagger_diverges_in_the_model_the_previous_policy_acts_again(monkeypatch):
    """Reference: the previous iteration's policy rolled out by ``collect`` with the
    iteration's acting key. When DAgger raises (every roll-out in the model not finite) the
    previous policy acts and the row names the error; in the first iteration, with no
    previous policy, the learner's initial one (``init(fold_in(key_distil, 1))``) acts."""
    import jmbrl.loop.loop as loop_module

    root = jax.random.key(0)
    spec = _policy_spec()
    data = _exploration(spec.env)
    loop = make_loop(spec)
    state, _ = loop.update(loop.init(root, data))

    def diverged(*args, **kwargs):
        raise FloatingPointError("DAgger round 0: the roll-outs or labels are not finite")

    monkeypatch.setattr(loop_module, "_distil", diverged)
    after, info = loop.update(state)
    assert info.dagger is None and "not finite" in info.row["distil_error"]
    np.testing.assert_array_equal(after.policy_params, state.policy_params)
    key_act = jax.random.split(jax.random.fold_in(root, 2), 4)[3]
    policy = spec.distill.learner.policy(state.policy_params)
    want, _ = collect(spec.env, policy, key_act, 1, T, dither_std=spec.dither_std)
    np.testing.assert_allclose(info.new.states, want.states, rtol=1e-12)
    first, info = loop.update(loop.init(root, data))
    assert info.dagger is None and "not finite" in info.row["distil_error"]
    key_distil = jax.random.split(jax.random.fold_in(root, 1), 4)[2]
    init = spec.distill.learner.init(jax.random.fold_in(key_distil, 1))
    np.testing.assert_array_equal(first.policy_params, init)
    key_act = jax.random.split(jax.random.fold_in(root, 1), 4)[3]
    policy = spec.distill.learner.policy(init)
    want, _ = collect(spec.env, policy, key_act, 1, T, dither_std=spec.dither_std)
    np.testing.assert_allclose(info.new.states, want.states, rtol=1e-12)


@pytest.mark.x64
@pytest.mark.compiled
def test_a_saved_and_resumed_loop_ends_as_the_uninterrupted_one(tmp_path):
    """Reference: the uninterrupted run (three iterations with the policy acting); the
    resumed one saved after the first, read back and continued."""
    spec = _policy_spec()
    loop = make_loop(spec)
    start = loop.init(jax.random.key(3), _exploration(spec.env))
    straight = run(loop, start, Until(budget=10_000, iterations=3, solved=False)).state
    one = run(loop, start, Until(budget=10_000, iterations=1, solved=False)).state
    save_loop_state(tmp_path / "s", one, {"experiment": "test", "seed": 3})
    back = load_loop_state(tmp_path / "s", {"experiment": "test", "seed": 3}, jnp.zeros((1, 2)))
    assert back.iteration == 1 and back.env_steps == one.env_steps and back.model_params is None
    resumed = run(loop, back, Until(budget=10_000, iterations=3, solved=False)).state
    assert _strip_times(resumed.history) == _strip_times(straight.history)
    np.testing.assert_array_equal(resumed.policy_params, straight.policy_params)
    for a, b in zip(resumed.buffer, straight.buffer, strict=True):
        np.testing.assert_array_equal(a, b)
    # another run's record is refused, a directory without a state says so
    with pytest.raises(ValueError, match="other settings"):
        load_loop_state(tmp_path / "s", {"experiment": "test", "seed": 4}, jnp.zeros((1, 2)))
    with pytest.raises(FileNotFoundError, match="no loop state"):
        load_loop_state(tmp_path, None)
    # a corrupt payload is named
    payload = next((tmp_path / "s").glob("loop_state.*.msgpack"))
    payload.write_bytes(payload.read_bytes()[:-3])
    with pytest.raises(ValueError, match="SHA-256|checksum"):
        load_loop_state(tmp_path / "s")
    spec_file = json.loads((tmp_path / "s" / "loop_state.json").read_text())
    assert spec_file["iteration"] == 1


@pytest.mark.x64
def test_make_loop_and_exploration_reject_bad_settings():
    """Reference: the contract (a ValueError naming the setting, before any work)."""
    with pytest.raises(ValueError, match="acting must be one of"):
        make_loop(dataclasses.replace(_spec(), acting="distilled", plan_starts=X0))
    with pytest.raises(ValueError, match="needs distill"):
        make_loop(dataclasses.replace(_policy_spec(), distill=None))
    with pytest.raises(ValueError, match="fixed starts"):
        make_loop(dataclasses.replace(_spec(), plan_starts=lambda key: X0))
    with pytest.raises(ValueError, match="plan_starts is required"):
        make_loop(_spec())
    with pytest.raises(ValueError, match="dither_std"):
        Exploration(dither_std=0.0)
    with pytest.raises(ValueError, match="dither_correlation"):
        Exploration(dither_correlation=1.0)
    with pytest.raises(ValueError, match="starts"):
        Exploration(starts="anywhere")
    loop = make_loop(dataclasses.replace(_spec(), plan_starts=X0))
    empty = _exploration(loop.spec.env)
    empty = type(empty)(*(None if a is None else a[:0] for a in empty))
    with pytest.raises(ValueError, match="no transition"):
        loop.init(jax.random.key(0), empty)


def test_spread_states_and_nearest_rows_against_numpy():
    """References: the bounds written out (pendulum: the circle and [-2, 2] rad/s); a NumPy
    nearest-neighbour search with the angle differences wrapped."""
    from jmbrl.envs import make

    env = make("Pendulum-v0")
    x = np.asarray(spread_states(env, jax.random.key(0), 500))
    assert x.shape == (500, 2)
    assert np.all(np.abs(x[:, 0]) <= np.pi) and np.all(np.abs(x[:, 1]) <= 2.0)
    assert x[:, 0].min() < -3.0 and x[:, 0].max() > 3.0  # the whole circle
    rng = np.random.default_rng(0)
    stored, query = rng.uniform(-4, 4, (7, 2)), rng.uniform(-4, 4, (30, 2))
    d = query[:, None] - stored[None]
    d[..., 0] = np.mod(d[..., 0] + np.pi, 2 * np.pi) - np.pi
    want = np.argmin((d**2).sum(-1), 1)
    np.testing.assert_array_equal(nearest_rows(stored, query, (0,)), want)
    # a full turn away is the same angle
    np.testing.assert_array_equal(nearest_rows(stored, stored + [2 * np.pi, 0], (0,)), range(7))


def test_explore_spread_starts_are_the_given_spread():
    """Reference: the first state of each exploration episode is the spread's draw from
    ``split(key)[0]``."""
    from jmbrl.envs import make

    env = make("Pendulum-v0")
    key = jax.random.key(5)
    data = explore(env, Exploration(episodes=3, horizon=4, starts="spread"), key)
    want = spread_states(env, jax.random.split(key)[0], 3)
    np.testing.assert_allclose(np.asarray(data.states)[::4], want, rtol=1e-6)


@pytest.mark.x64
@pytest.mark.compiled
def test_run_goes_on_after_the_solve_when_asked():
    """Reference: the iteration count written out: with every iteration judged solved, the
    run stops at iteration 1 (``after_solved=0``) or goes on to iteration 1 + 2."""
    spec = dataclasses.replace(_spec(), plan_starts=X0, solved=lambda evaluations: True)
    loop = make_loop(spec)
    start = loop.init(jax.random.key(0), _exploration(spec.env))
    at_once = run(loop, start, Until(budget=10_000))
    assert (at_once.reason, at_once.state.iteration, at_once.solved_at) == ("solved", 1, 5 + T)
    on = run(loop, start, Until(budget=10_000, after_solved=2))
    assert (on.reason, on.state.iteration, on.solved_at) == ("solved", 3, 5 + T)
    assert all(h["solved"] for h in on.state.history)


@pytest.mark.x64
@pytest.mark.compiled
@pytest.mark.parametrize("acting", ["controllers", "policy"])
def test_warm_model_trains_on_from_the_last_fit(acting):
    """Reference: the calls the loop makes to ``spec.fit``, recorded: afresh (no ``init``) in
    the first iteration, then from the previous iteration's returned parameters for
    ``warm_model`` epochs; with ``warm_model=0`` always afresh."""
    from tests.loop.test_mbrl import ridge_fit

    base = _spec() if acting == "controllers" else _policy_spec()
    for warm in (0, 7):
        calls = []

        def fit(key, *data, init=None, epochs=None, calls=calls):
            params, info = ridge_fit(key, *data)
            calls.append((init, epochs, params))
            return params, info

        spec = dataclasses.replace(
            base,
            fit=fit,
            warm_model=warm,
            i2c=dataclasses.replace(base.i2c, max_iterations=3),  # plans do not matter here
            plan_starts=base.plan_starts if acting == "policy" else X0,
        )
        loop = make_loop(spec)
        state = loop.init(jax.random.key(0), _exploration(spec.env))
        for _ in range(2):
            state, _ = loop.update(state)
        assert calls[0][:2] == (None, None)
        for (init, epochs, _), (_, _, before) in zip(calls[1:], calls[:-1], strict=True):
            if warm:
                assert epochs == warm
                for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(before), strict=True):
                    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            else:
                assert (init, epochs) == (None, None)
    with pytest.raises(ValueError, match="warm_model must be >= 0"):
        dataclasses.replace(base, warm_model=-1)


@pytest.mark.x64
@pytest.mark.compiled
def test_reject_surprise_keeps_the_last_accepted_controllers_where_the_model_was_wrong():
    """Reference: the rule recomputed by hand from the rows and the same loop without it.
    With ``reject_surprise=1`` an iteration whose refit model erred more on its acting
    episodes (the norm of the per-state RMSE) than the last accepted iteration's did on its
    own is rejected: the last accepted controllers stay the state's plan and its
    evaluation is theirs again (the roll-outs are deterministic); otherwise the new plan is
    the plain loop's. The data are the plain loop's either way."""
    spec = dataclasses.replace(
        _spec(episodes=1), plan_starts=X0, capacity=1_000, reject_surprise=1.0
    )
    data = _exploration(spec.env)
    loop, plain = make_loop(spec), make_loop(dataclasses.replace(spec, reject_surprise=0.0))
    state, other = loop.init(jax.random.key(0), data), plain.init(jax.random.key(0), data)
    accepted = None  # (row, plan, evaluation returns) of the last accepted iteration
    verdicts = []
    for k in range(1, 7):
        state, info = loop.update(state)
        other, other_info = plain.update(other)
        for a, b in zip(state.buffer, other.buffer, strict=True):
            np.testing.assert_array_equal(a, b)
        row = info.row
        assert "rejected" not in other_info.row
        if k == 1:
            assert row["surprise"] is None and row["rejected"] is False
        else:
            want = np.linalg.norm(row["model_rmse_new_data"]) / np.linalg.norm(
                accepted[0]["model_rmse_new_data"]
            )
            assert row["surprise"] == pytest.approx(want, rel=1e-12)
            assert row["rejected"] is bool(want > 1.0)
        verdicts.append(row["rejected"])
        returns = np.asarray(info.evaluations["plan"].returns)
        if row["rejected"]:
            np.testing.assert_array_equal(state.plan.K, accepted[1].K)
            np.testing.assert_array_equal(state.plan.k, accepted[1].k)
            np.testing.assert_allclose(returns, accepted[2], rtol=1e-12)
        else:
            np.testing.assert_array_equal(state.plan.K, other.plan.K)
            np.testing.assert_array_equal(returns, other_info.evaluations["plan"].returns)
            accepted = (row, state.plan, returns)
    assert any(verdicts) and not all(verdicts), verdicts


def test_reject_surprise_rebuilds_the_catch_from_its_row_and_checks_its_value():
    """Reference: a :class:`jmbrl.control.Catch` written into a row as the loop writes it
    (``catch_gain``, ``catch_converged``) is rebuilt field for field, dtype included; a
    ratio below 1, or the rule with the policy acting, is refused by name."""
    from jmbrl.control import Catch
    from jmbrl.envs import make
    from jmbrl.loop.loop import _catch_columns, _row_catch

    env = make("Qube-100-v0")
    base = dataclasses.replace(_spec(), env=env, catch_zone=0.35)
    gain = jnp.asarray([[-4.4, 59.0, -1.1, 3.5]], jnp.float32) / 3.0  # not round in float32
    catch = Catch(gain, jnp.asarray(env.upright_state, jnp.float32), jnp.float32(0.35), True)
    rebuilt = _row_catch(base, _catch_columns(catch), jnp.float32)
    for a, b in zip(rebuilt, catch, strict=True):
        assert jnp.asarray(a).dtype == jnp.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert _row_catch(dataclasses.replace(base, catch_zone=0.0), {}, jnp.float32) is None
    with pytest.raises(ValueError, match="reject_surprise must be 0"):
        dataclasses.replace(_spec(), reject_surprise=0.5)
    with pytest.raises(ValueError, match="reject_surprise needs acting='controllers'"):
        dataclasses.replace(_policy_spec(), reject_surprise=2.0)


class _TightLinearEnv(LinearEnv):
    """The double integrator judged within 0.05 of 0 (not 0.25): some starts' plans hold
    there and some not, and a start that held may lose it under a later plan."""

    upright_tolerance = 0.05


@pytest.mark.x64
@pytest.mark.compiled
def test_keep_validated_acts_with_what_held_in_its_own_real_episode(tmp_path):
    """Reference: the rule recomputed by hand from the plain loop (the same spec without
    it), which has the same data. Per start, ``since`` is the last iteration whose acting
    episode from it held (the env's ``success`` on the plain loop's acting episodes); a
    start with one is evaluated with that iteration's controller and catch, so its return
    is the plain loop's of that iteration (the roll-outs are deterministic), and the others'
    the plain loop's of now; the kept catch rows are those iterations' catches. A state
    saved and read back holds the same pairs and goes on as the uninterrupted run."""
    x0 = np.array([[1.0, 0.0], [-0.5, 1.0], [0.3, -0.8], [2.0, 1.0]])
    spec = dataclasses.replace(
        _spec(episodes=1, dither_std=0.0),
        env=_TightLinearEnv(),
        plan_starts=x0,
        capacity=1_000,
        keep_validated=True,
        catch_zone=0.1,  # each iteration's own catch, kept with its controller
    )
    data = _exploration(spec.env)
    loop, plain = make_loop(spec), make_loop(dataclasses.replace(spec, keep_validated=False))
    state, other = loop.init(jax.random.key(0), data), plain.init(jax.random.key(0), data)
    since, by_iteration, catches_of, kept_any = np.zeros(4, int), {}, {}, False
    for k in range(1, 7):
        state, info = loop.update(state)
        other, other_info = plain.update(other)
        for a, b in zip(state.buffer, other.buffer, strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(state.plan.K, other.plan.K)  # what acts is the same
        traj = other_info.trajectory
        held = np.asarray(spec.env.success(traj.states, traj.dones))
        since[np.asarray(other_info.row["acting_rows"])[held]] = k
        assert info.row["validated_since"] == since.tolist()
        by_iteration[k] = np.asarray(other_info.evaluations["plan"].returns)
        want = np.array([by_iteration[j][i] if j else by_iteration[k][i] for i, j in
                         enumerate(since)])  # fmt: skip
        got = np.asarray(info.evaluations["plan"].returns)
        np.testing.assert_allclose(got, want, rtol=1e-12)
        ctrl, catches = info.deployed
        catches_of[k] = np.asarray(other_info.catch.K)
        for i, j in enumerate(since):
            if j:
                np.testing.assert_array_equal(ctrl.K[i], state.kept.controller.K[i])
                np.testing.assert_array_equal(catches.K[i], catches_of[j])
        kept_any |= bool(np.any((since > 0) & (since < k)))
    # the rule mattered: a start kept an older pair while the plain loop's plan changed
    assert kept_any and not np.allclose(got, by_iteration[6])
    # what a run's end-of-run figure rolls out is what the last evaluation ran
    from jmbrl.loop import evaluate
    from jmbrl.loop.loop import deployed_policies

    again = evaluate(spec.env, deployed_policies(spec, state, info.catch), jnp.asarray(x0))
    np.testing.assert_allclose(np.asarray(again.returns), got, rtol=1e-12)
    # saved and resumed: the same pairs, and the same rows after three more iterations
    three = run(loop, loop.init(jax.random.key(0), data), Until(10_000, 3, solved=False)).state
    save_loop_state(tmp_path / "s", three, {"experiment": "test"})
    back = load_loop_state(tmp_path / "s", {"experiment": "test"})
    for a, b in zip(jax.tree.leaves(back.kept), jax.tree.leaves(three.kept), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    resumed = run(loop, back, Until(10_000, 6, solved=False)).state
    assert _strip_times(resumed.history) == _strip_times(state.history)


def test_keep_validated_is_refused_where_acting_episodes_are_not_evaluation_episodes():
    """Reference: the contract (a ValueError naming the setting): dither, a shorter acting
    episode or the policy acting would make an acting episode's success not the
    evaluation's."""
    with pytest.raises(ValueError, match="keep_validated needs acting episodes"):
        dataclasses.replace(_spec(dither_std=0.5), keep_validated=True)
    with pytest.raises(ValueError, match="keep_validated needs acting episodes"):
        dataclasses.replace(_spec(dither_std=0.0), act_horizon=T // 2, keep_validated=True)
    with pytest.raises(ValueError, match="keep_validated needs acting='controllers'"):
        dataclasses.replace(_policy_spec(), keep_validated=True)
    assert dataclasses.replace(_spec(dither_std=0.0), act_horizon=T, keep_validated=True)
