"""``evaluate`` and ``qube-chapter4`` end to end on tiny settings.

References: the costs ``i2c-pendulum`` itself reported for its controllers; a one-controller
mixture, which must act as that controller; the brax-style environment's own roll-out (with a
Python loop for the gym-style return); a Python loop through the reloaded SNGP dynamics; and
the round trip of every checkpoint ``qube-chapter4`` writes through ``evaluate``.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.run import main
from jmbrl.agents.sac import SACConfig, init_params, save_policy
from jmbrl.envs import make, rollout
from jmbrl.models import SNGP
from jmbrl.models.dynamics import DynamicsSpec, fit_dynamics, predict, save_dynamics
from jmbrl.models.train import TrainConfig

HORIZON = 40


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


def _gym_return(rewards, dones):
    total = 0.0
    for r, d in zip(rewards, dones, strict=True):
        total += float(r)
        if d:
            break
    return total


@pytest.fixture(scope="module")
def sac_dir(tmp_path_factory):
    """An (untrained) SAC policy checkpoint on Qube-100, as qube-sac writes it."""
    env = make("Qube-100-v0", reward="modified")
    config = SACConfig(hidden_layer_sizes=(8, 8), seed=3)
    path = tmp_path_factory.mktemp("sac") / "policy"
    extra = {"kind": "qube", "reward": "modified"}
    save_policy(path, init_params(config, 6, 1), config, env, env_id="Qube-100-v0", extra=extra)
    return path


@pytest.fixture(scope="module")
def qube_dynamics_dir(tmp_path_factory):
    """A small SNGP Qube dynamics checkpoint fitted for a few epochs on random actions."""
    env = make("Qube-100-v0")
    key = jax.random.key(0)
    x = jax.vmap(lambda k: env.sample_initial_state(env.params, k))(jax.random.split(key, 300))
    x = x + 0.3 * jax.random.normal(key, x.shape)
    u = jax.random.uniform(jax.random.key(1), (300, 1), minval=-5.0, maxval=5.0)
    xn = jax.vmap(lambda a, b: env.dynamics_and_command(env.params, a, b)[0])(x, u)
    model = SNGP(out_dim=4, hidden=(16,), num_features=32)
    dm, _ = fit_dynamics(
        model,
        DynamicsSpec((0, 1), 5.0),
        x,
        u,
        xn,
        TrainConfig(max_epochs=3, batch_size=100, log_every=0),
        jax.random.key(2),
        log=None,
    )
    path = tmp_path_factory.mktemp("dyn") / "dynamics"
    save_dynamics(path, dm, env_id="Qube-100-v0")
    return path


@pytest.mark.compiled
def test_evaluate_tvlgc_reproduces_i2c_costs_and_a_one_controller_mixture_equals_it(tmp_path):
    """Reference: ``i2c-pendulum``'s own closed-loop environment costs; with one controller
    every mixture weight is 1, so the mixture must act exactly as the controller."""
    i2c = tmp_path / "i2c"
    args = ["i2c-pendulum", "--initial_states", "1", "--max_iterations", "3", "--quiet"]
    assert main([*args, "--out", str(i2c)]) == 0
    npz = str(i2c / "controllers.npz")
    for kind in ("tvlgc", "mixture"):
        out = tmp_path / kind
        assert main(["evaluate", "--policy", kind, npz, "--quiet", "--out", str(out)]) == 0
        assert (out / "rollouts.png").read_bytes()[:4] == b"\x89PNG"
        got = _metrics(out)
        assert got["env_id"] == "Pendulum-v0" and got["horizon"] == 200
        np.testing.assert_allclose(
            -np.asarray(got["returns"]), _metrics(i2c)["env_cost"], rtol=1e-4
        )


@pytest.mark.compiled
def test_evaluate_sac_in_the_env_and_in_sngp_dynamics(tmp_path, sac_dir, qube_dynamics_dir):
    """References: the env's own ``rollout`` from the reported initial states (gym return
    by a Python loop), and a Python loop through the reloaded SNGP dynamics' mean."""
    from jmbrl.agents.sac import load_policy
    from jmbrl.models.dynamics import load_dynamics

    env = make("Qube-100-v0", reward="modified")
    make_policy, params, _ = load_policy(sac_dir)
    sac = make_policy(params)
    common = ["--episodes", "2", "--horizon", str(HORIZON), "--quiet"]
    out = tmp_path / "env"
    assert main(["evaluate", "--policy", "sac", str(sac_dir), *common, "--out", str(out)]) == 0
    got = _metrics(out)
    for x0, ret in zip(np.asarray(got["initial_states"]), got["returns"], strict=True):
        start = env.reset(jax.random.key(0))
        start = start.replace(pipeline_state=jnp.asarray(x0), obs=env.observe(env.params, x0))
        ref = rollout(env, sac, jax.random.key(0), HORIZON, state=start)
        np.testing.assert_allclose(ret, _gym_return(ref.rewards, ref.dones), rtol=1e-4)

    out = tmp_path / "model"
    args = ["evaluate", "--policy", "sac", str(sac_dir), "--dynamics", "sngp"]
    assert main([*args, str(qube_dynamics_dir), *common, "--out", str(out)]) == 0
    got = _metrics(out)
    dm, _ = load_dynamics(qube_dynamics_dir)
    step = jax.jit(lambda x, u: predict(dm, x, u)[0])
    for x0, ret in zip(np.asarray(got["initial_states"]), got["returns"], strict=True):
        x, rewards, dones = jnp.asarray(x0), [], []
        for t in range(HORIZON):
            u = sac(None, env.observe(env.params, x), t)
            rewards.append(env.reward(env.params, x, u))
            dones.append(bool(env.terminated(env.params, x)))
            x = step(x, u)
        np.testing.assert_allclose(ret, _gym_return(rewards, dones), rtol=1e-3, atol=1e-3)


@pytest.mark.compiled
def test_evaluate_rejects_missing_and_mismatched_checkpoints(
    tmp_path, capsys, sac_dir, qube_dynamics_dir
):
    """Every bad path stops with exit code 2 and a message naming the problem."""
    cases = [
        (["--policy", "sac", str(tmp_path / "nowhere")], "nowhere"),
        (["--policy", "sngp", str(qube_dynamics_dir)], "not a jmbrl-sngp-policy checkpoint"),
        (["--policy", "tvlgc", str(tmp_path / "c.npz")], "no I2C controllers"),
        (["--policy", "sac"], "needs a checkpoint path"),
        (["--policy", "sac", str(sac_dir), "--dynamics", "sngp"], "needs a checkpoint path"),
        (["--policy", "sac", str(sac_dir), "--dynamics", "sngp", str(sac_dir)], "no checkpoint"),
    ]
    for args, message in cases:
        code = main(["evaluate", *args, "--quiet", "--out", str(tmp_path / "o")])
        assert code == 2, args
        assert message in capsys.readouterr().err, args
    # a pendulum dynamics model under a Qube policy: the state sizes differ
    pend = tmp_path / "pend"
    dm_args = ["sngp-dynamics", "--num_rollouts", "2", "--eval_rollouts", "1", "--horizon", "10"]
    dm_args += ["--dynamics.hidden", "8", "--dynamics.layers", "1"]
    dm_args += ["--dynamics.num_features", "16", "--dynamics.epochs", "1"]
    assert main([*dm_args, "--quiet", "--out", str(pend)]) == 0
    args = ["--policy", "sac", str(sac_dir), "--dynamics", "sngp", str(pend / "model")]
    assert main(["evaluate", *args, "--quiet", "--out", str(tmp_path / "p")]) == 2
    assert "2-dim states" in capsys.readouterr().err


@pytest.mark.compiled
def test_qube_chapter4_pipeline_and_its_checkpoints_round_trip(tmp_path, sac_dir):
    """The four combinations are reported, DAgger really aggregates its rounds, the data
    mix is the requested one, and ``evaluate`` on the stored SNGP policy and dynamics (same
    seed, so the same initial states) reproduces the table: the checkpoints round-trip."""
    out = tmp_path / "ch4"
    args = ["qube-chapter4", "--sac", str(sac_dir), "--data_rollouts", "2"]
    args += ["--dynamics.epochs", "2", "--dynamics.hidden", "16", "--dynamics.layers", "1"]
    args += ["--dynamics.num_features", "32"]
    args += ["--rounds", "2", "--episodes_per_round", "1", "--policy.epochs", "2"]
    args += ["--policy.hidden", "16", "--policy.layers", "1", "--policy.num_features", "32"]
    args += ["--eval_episodes", "2", "--seed", "4", "--quiet", "--out", str(out)]
    assert main(args) == 0
    got = _metrics(out)
    assert set(got["table"]) == {"sac/env", "sac/sngp", "sngp/env", "sngp/sngp"}
    np.testing.assert_allclose(
        got["quality"],
        got["table"]["sngp/env"]["mean_return"] / got["table"]["sac/env"]["mean_return"],
    )
    assert [r["buffer_size"] for r in got["dagger"]] == [600, 1200]
    assert [r["beta"] for r in got["dagger"]] == [1.0, 0.5]
    assert (out / "summary.md").read_text().count("|") > 20
    for name in ("sac_env", "sac_sngp", "sngp_env", "sngp_sngp"):
        assert (out / f"rollouts_{name}.png").exists()
    for name in ("dynamics_loss", "dynamics_fit", "dynamics_replay", "dagger_stats", "policy_fit"):
        assert (out / f"{name}.png").read_bytes()[:4] == b"\x89PNG", name
    ev = tmp_path / "ev"
    args = ["evaluate", "--policy", "sngp", str(out / "policy"), "--dynamics", "sngp"]
    args += [str(out / "dynamics"), "--episodes", "2", "--seed", "4"]
    assert main([*args, "--quiet", "--out", str(ev)]) == 0
    np.testing.assert_allclose(
        _metrics(ev)["returns"], got["table"]["sngp/sngp"]["returns"], rtol=1e-4, atol=1e-4
    )
    np.testing.assert_allclose(_metrics(ev)["initial_states"], got["initial_states"])
    # under a model, evaluate also runs the policy in the environment (thesis Fig. 5.6)
    np.testing.assert_allclose(
        _metrics(ev)["env_returns"], got["table"]["sngp/env"]["returns"], rtol=1e-4, atol=1e-4
    )
    assert (ev / "env_vs_model.png").read_bytes()[:4] == b"\x89PNG"
    # --dynamics reuses the stored model: the same x0 and model give SAC the same returns
    again = tmp_path / "ch4-stored"
    args = ["qube-chapter4", "--sac", str(sac_dir), "--dynamics_path", str(out / "dynamics")]
    args += ["--data_rollouts", "2", "--rounds", "1", "--episodes_per_round", "1"]
    args += ["--policy.epochs", "1", "--policy.hidden", "16", "--policy.layers", "1"]
    args += ["--policy.num_features", "32", "--eval_episodes", "2", "--seed", "4", "--quiet"]
    assert main([*args, "--out", str(again)]) == 0
    stored = _metrics(again)
    assert stored["dynamics"]["stored"] == str(out / "dynamics")
    np.testing.assert_allclose(
        stored["table"]["sac/sngp"]["returns"], got["table"]["sac/sngp"]["returns"], rtol=1e-6
    )
    assert not (again / "dynamics_loss.png").exists() and (again / "dynamics_fit.png").exists()


@pytest.mark.compiled
def test_qube_chapter4_data_mixes_sac_and_noise_with_the_requested_probability(sac_dir):
    """Reference: the binomial law. With ``noise_std = 0`` a noise step's action is exactly
    0 and a stochastic SAC action never is, so the share of zero actions estimates
    ``1 - p_sac`` (1200 steps: std 0.014)."""
    from experiments.qube_chapter4 import QubeChapter4Config, _collect
    from jmbrl.agents.sac import load_policy

    env = make("Qube-100-v0", reward="modified")
    make_policy, params, _ = load_policy(sac_dir)
    config = QubeChapter4Config(data_rollouts=2, p_sac=0.5, noise_std=0.0)
    _, _, _, traj = _collect(
        env, make_policy(params, deterministic=False), config, jax.random.key(5)
    )
    zero_share = float(np.mean(traj.actions == 0.0))
    assert abs(zero_share - 0.5) < 0.06, zero_share


# ------------------------------------------------------- stored controllers from other starts
STORED_X0 = np.array([[np.pi, 0.0], [1.0, 1.5], [-2.0, -1.0]], np.float32)
STEPS = 12


@pytest.fixture(scope="module")
def controllers_npz(tmp_path_factory):
    """Three TVLGCs of ``STEPS`` steps on the pendulum (PD-like gains, different offsets), as
    i2c-pendulum writes them (``save_controllers``), planned from ``STORED_X0``."""
    from types import SimpleNamespace

    from jmbrl.control import TVLGC
    from jmbrl.inference import Gaussian
    from jmbrl.loop.stored import save_controllers

    C, T = STORED_X0.shape[0], STEPS
    K = np.broadcast_to(np.array([[-1.5, -0.4]], np.float32), (C, T, 1, 2)).copy()
    K[1] *= 0.5
    k = (np.arange(C, dtype=np.float32)[:, None, None] - 1.0) * np.ones((C, T, 1), np.float32)
    bound = np.full((C, T, 1), 2.0, np.float32)
    ctrl = TVLGC(K, k, np.full((C, T, 1, 1), 0.1, np.float32), -bound, bound)
    posterior = Gaussian(np.zeros((C, T, 3), np.float32), np.tile(np.eye(3), (C, T, 1, 1)))
    path = tmp_path_factory.mktemp("ctrl") / "controllers.npz"
    save_controllers(path, SimpleNamespace(controller=ctrl, posterior=posterior), STORED_X0, 0)
    return path, ctrl


def _numpy_pendulum_return(K, k, x0, steps):
    """The thesis pendulum (docs/environments.md §2) under ``u = clip(K_t x + k_t, -2, 2)``."""
    x, cost = np.asarray(x0, np.float64), 0.0
    for t in range(steps):
        u = np.clip(K[t] @ x + k[t], -2.0, 2.0)
        cost += (np.cos(x[0]) - 1) ** 2 + 0.01 * x[1] ** 2 + 0.01 * u[0] ** 2
        thd = x[1] + 0.05 * (1.5 * 9.80665 * np.sin(x[0]) - 0.01 * x[1] + 3.0 * u[0])
        x = np.array([x[0] + 0.05 * thd, thd])
    return -cost


def test_evaluate_refuses_a_horizon_the_controllers_do_not_cover(tmp_path, capsys, controllers_npz):
    """Reference: the file's own length (``STEPS``). ``--horizon 1000`` is refused with exit
    code 2 naming --horizon and that length, and no run directory is left."""
    path, _ = controllers_npz
    for kind in ("tvlgc", "mixture"):
        out = tmp_path / kind
        code = main(
            ["evaluate", "--policy", kind, str(path), "--horizon", "1000", "--out", str(out)]
        )
        assert code == 2
        err = capsys.readouterr().err
        assert f"--horizon 1000: the controllers at {path} cover {STEPS} steps" in err, err
        assert not out.exists()


def test_evaluate_tvlgc_from_other_starts_uses_the_nearest_controller(
    tmp_path, capsys, controllers_npz
):
    """References: ``jmbrl.loop.spread_states`` with the seed's key (the starts), the nearest
    stored x0 by a NumPy angle-wrapped distance (the controller each start uses), and a NumPy
    loop of that controller on the pendulum's equations (the returns). With --horizon 0 the
    roll-outs run the controllers' length, and the log says so."""
    from jmbrl.loop import evaluation_keys, spread_states

    path, ctrl = controllers_npz
    out = tmp_path / "spread"
    args = ["evaluate", "--policy", "tvlgc", str(path), "--starts", "spread", "--episodes", "6"]
    assert main([*args, "--seed", "3", "--out", str(out)]) == 0
    log = capsys.readouterr().out
    got = _metrics(out)
    assert got["horizon"] == STEPS and f"the controllers cover {STEPS} steps" in log
    assert "each uses the controller planned from the nearest" in log
    env = make("Pendulum-v0")
    want_x0 = np.asarray(spread_states(env, evaluation_keys(3).x0, 6))
    np.testing.assert_array_equal(got["initial_states"], want_x0)
    diff = want_x0[:, None, :] - STORED_X0[None].astype(np.float64)
    diff[..., 0] = np.angle(np.exp(1j * diff[..., 0]))  # wrapped to (-pi, pi]
    rows = np.argmin((diff**2).sum(-1), axis=1)
    assert got["start_controller"] == rows.tolist()
    np.testing.assert_allclose(got["start_distance"], np.sqrt((diff**2).sum(-1).min(1)), rtol=1e-5)
    K, k = np.asarray(ctrl.K), np.asarray(ctrl.k)
    want = [_numpy_pendulum_return(K[r], k[r], x, STEPS) for r, x in zip(rows, want_x0)]
    np.testing.assert_allclose(got["returns"], want, rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def sngp_policy_dir(tmp_path_factory):
    """An untrained SNGP pendulum policy (angle encoded, actions within +-2)."""
    from jmbrl.agents.distill import distilled_policy
    from jmbrl.agents.sngp_policy import save_sngp_policy

    model = SNGP(out_dim=1, hidden=(4,), num_features=8)
    variables = model.init(jax.random.key(1), jnp.zeros((1, 3)))
    pm = distilled_policy(model, variables, 2, (0,), low=-2.0, high=2.0)
    path = tmp_path_factory.mktemp("sngp") / "policy"
    save_sngp_policy(path, pm, env_id="Pendulum-v0")
    return path


def test_evaluate_sngp_draws_fresh_starts_per_seed_and_from_the_spread(tmp_path, sngp_policy_dir):
    """Reference: ``jmbrl.loop.initial_states`` / ``spread_states`` with the key of
    ``evaluation_keys(seed)``: ``--episodes N --seed S`` draws N starts from the env's
    initial distribution (another seed, other starts), ``--starts spread`` from the spread."""
    from experiments.evaluation import EvaluateConfig, _starts
    from jmbrl.loop import evaluation_keys, initial_states, spread_states
    from jmbrl.loop.stored import load_stored_policy

    env = make("Pendulum-v0")
    base = ["evaluate", "--policy", "sngp", str(sngp_policy_dir), "--horizon", "3", "--quiet"]
    runs = {}
    for name, extra in {
        "env": ["--episodes", "4", "--seed", "2"],
        "spread": ["--episodes", "5", "--seed", "1", "--starts", "spread"],
    }.items():
        assert main([*base, *extra, "--out", str(tmp_path / name)]) == 0
        runs[name] = _metrics(tmp_path / name)
    want = np.asarray(initial_states(env, evaluation_keys(2).x0, 4))
    np.testing.assert_array_equal(runs["env"]["initial_states"], want)
    assert len(runs["env"]["returns"]) == 4
    want = np.asarray(spread_states(env, evaluation_keys(1).x0, 5))
    np.testing.assert_array_equal(runs["spread"]["initial_states"], want)
    assert runs["spread"]["starts"].startswith("starts spread")
    # another seed, other starts (the same selection as the run's)
    spec = load_stored_policy("sngp", str(sngp_policy_dir))
    config = EvaluateConfig(policy="sngp", policy_path=str(sngp_policy_dir), episodes=4)
    other, _ = _starts(config, env, spec, evaluation_keys(3).x0)
    assert other.shape == (4, 2) and not np.allclose(other, runs["env"]["initial_states"])


def _two_stored_controllers(seed: int):
    """Two random 5-step pendulum TVLGCs and an I2C-result stand-in to save them from:
    ``(controller, result)``."""
    from types import SimpleNamespace

    from jmbrl.control import TVLGC

    T, rng = 5, np.random.default_rng(seed)
    ctrl = TVLGC(
        jnp.asarray(rng.normal(size=(2, T, 1, 2))),
        jnp.asarray(rng.normal(size=(2, T, 1))),
        jnp.ones((2, T, 1, 1)),
    )
    posterior = SimpleNamespace(mean=jnp.zeros((2, T, 3)), cov=jnp.zeros((2, T, 3, 3)))
    return ctrl, SimpleNamespace(controller=ctrl, posterior=posterior)


def _check_switch(ctrl, act, gains, zones, states) -> None:
    """``act(row, controller row, x) -> u`` against the switch in NumPy: ``-gains[row] dx``
    within ``zones[row]`` of upright (the pendulum's angle 0, wrapped), the controller's
    mean action at step 2 outside."""
    for x in states:
        x = np.array(x)
        angle = np.mod(x[0] + np.pi, 2 * np.pi) - np.pi
        dx = np.array([angle, x[1]])
        for row in (0, 1):
            c = jax.tree.map(lambda a, r=row: a[r], ctrl)
            want = -gains[row] @ dx if abs(angle) < zones[row] else c.mean(2, x)
            np.testing.assert_allclose(act(row, c, jnp.asarray(x)), want, rtol=1e-10)


@pytest.mark.x64
def test_stored_controllers_with_a_catch_act_as_the_loop_did(tmp_path):
    """Reference: the switch in NumPy. ``save_controllers`` with a :class:`Catch` writes it
    beside the controllers; ``load_stored_policy("tvlgc")`` balances with it within its zone
    of upright (the pendulum's angle 0) and follows the controller outside; a file with part
    of a catch is refused, naming the file."""
    from jmbrl.control import Catch
    from jmbrl.loop.stored import load_stored_policy, save_controllers

    ctrl, result = _two_stored_controllers(0)
    catch = Catch(jnp.array([[3.0, 0.5]]), jnp.zeros(2), jnp.asarray(0.3), jnp.asarray(True))
    path = tmp_path / "controllers.npz"
    save_controllers(path, result, np.zeros((2, 2)), np.zeros(2), catch=catch)
    stored = load_stored_policy("tvlgc", str(path))
    assert "catch" in stored.label
    _check_switch(
        ctrl, lambda row, c, x: stored.policy(None, x, 2, c), np.array([[[3.0, 0.5]]] * 2),
        np.array([0.3, 0.3]), ([0.1, -0.4], [2 * np.pi - 0.2, 0.3], [1.0, 0.0]),
    )  # fmt: skip
    with np.load(path) as npz:
        partial = {k: npz[k] for k in npz.files if k != "catch_zone"}
    np.savez(tmp_path / "part.npz", **partial)
    with pytest.raises(ValueError, match="part.npz holds"):
        load_stored_policy("tvlgc", str(tmp_path / "part.npz"))


@pytest.mark.x64
def test_stored_controllers_with_one_catch_each_act_each_with_its_own(tmp_path):
    """Reference: the switch in NumPy, per controller. ``save_controllers`` with catch rows
    (``K [C, m, n]``, what ``LoopSpec.keep_validated`` hands out) writes them as rows;
    ``load_stored_policy("tvlgc")`` balances controller ``c`` with catch ``c``; rows that
    are not one per controller are refused, naming the file."""
    from jmbrl.control import Catch
    from jmbrl.loop.stored import load_stored_policy, save_controllers

    ctrl, result = _two_stored_controllers(1)
    gains, zones = np.array([[[3.0, 0.5]], [[-1.0, 2.0]]]), np.array([0.3, 0.6])
    catch = Catch(jnp.asarray(gains), jnp.zeros((2, 2)), jnp.asarray(zones), jnp.ones(2, bool))
    path = tmp_path / "controllers.npz"
    save_controllers(path, result, np.zeros((2, 2)), np.zeros(2), catch=catch)
    stored = load_stored_policy("tvlgc", str(path))
    assert "one per controller" in stored.label
    policy = stored.as_loop_policy()

    def act(row, c, x):  # the loop's way: the policy of row `row` of the PerState
        one = policy.take(jnp.asarray([row]))
        return one.make(jax.tree.map(lambda a: a[0], one.rows))(None, x, 2)

    _check_switch(ctrl, act, gains, zones, ([0.1, -0.4], [2 * np.pi - 0.45, 0.3], [1.0, 0.0]))
    with np.load(path) as npz:
        wrong = {k: npz[k] for k in npz.files} | {"catch_zone": np.array([0.3, 0.6, 0.1])}
    np.savez(tmp_path / "rows.npz", **wrong)
    with pytest.raises(ValueError, match="rows.npz: its catch rows are not one per controller"):
        load_stored_policy("tvlgc", str(tmp_path / "rows.npz"))


@pytest.mark.x64
def test_a_stored_sngp_policy_with_a_catch_acts_as_the_loop_did(tmp_path):
    """Reference: the switch in NumPy. ``save_sngp_policy`` with ``catch=Catch.as_dict()``
    (what an mbrl run stores): ``load_stored_policy("sngp")`` balances with it within its
    zone of upright and follows the SNGP policy outside; a damaged catch is named."""
    from jmbrl.agents.distill import distilled_policy
    from jmbrl.agents.sngp_policy import as_policy, save_sngp_policy
    from jmbrl.control import Catch
    from jmbrl.loop.stored import load_stored_policy

    model = SNGP(out_dim=1, hidden=(4,), num_features=8)
    variables = model.init(jax.random.key(1), jnp.zeros((1, 3)))
    pm = distilled_policy(model, variables, 2, (0,), low=-2.0, high=2.0)
    catch = Catch(jnp.array([[3.0, 0.5]]), jnp.zeros(2), jnp.asarray(0.3), jnp.asarray(True))
    save_sngp_policy(tmp_path / "p", pm, env_id="Pendulum-v0", catch=catch.as_dict())
    stored = load_stored_policy("sngp", str(tmp_path / "p"))
    assert "catch" in stored.label
    plain = as_policy(pm)
    for x in ([0.1, -0.4], [2 * np.pi - 0.2, 0.3], [1.0, 0.0]):
        x = np.array(x)
        angle = np.mod(x[0] + np.pi, 2 * np.pi) - np.pi
        want = (
            -np.array([[3.0, 0.5]]) @ np.array([angle, x[1]])
            if abs(angle) < 0.3
            else np.asarray(plain(jax.random.key(0), jnp.asarray(x), 0))
        )
        got = stored.policy(jax.random.key(0), jnp.asarray(x), 0)
        np.testing.assert_allclose(got, want, rtol=1e-6)
    bad = {k: v for k, v in catch.as_dict().items() if k != "zone"}
    save_sngp_policy(tmp_path / "bad", pm, env_id="Pendulum-v0", catch=bad)
    with pytest.raises(ValueError, match=r"bad: a stored catch lacks \['zone'\]"):
        load_stored_policy("sngp", str(tmp_path / "bad"))
