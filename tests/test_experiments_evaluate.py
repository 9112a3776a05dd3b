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
    dm_args += ["--hidden", "8", "--layers", "1", "--num_features", "16", "--epochs", "1"]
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
    args = ["qube-chapter4", "--sac", str(sac_dir), "--data_rollouts", "2", "--dyn_epochs", "2"]
    args += ["--dyn_hidden", "16", "--dyn_layers", "1", "--dyn_num_features", "32"]
    args += ["--rounds", "2", "--episodes_per_round", "1", "--epochs_per_round", "2"]
    args += ["--pol_hidden", "16", "--pol_layers", "1", "--pol_num_features", "32"]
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
    args = ["qube-chapter4", "--sac", str(sac_dir), "--dynamics", str(out / "dynamics")]
    args += ["--data_rollouts", "2", "--rounds", "1", "--episodes_per_round", "1"]
    args += ["--epochs_per_round", "1", "--pol_hidden", "16", "--pol_layers", "1"]
    args += ["--pol_num_features", "32", "--eval_episodes", "2", "--seed", "4", "--quiet"]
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
