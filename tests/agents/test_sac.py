"""The SAC expert (brax's trainer on the jmbrl envs): training step, policies, checkpoints,
the ``pendulum-sac`` experiment end to end, and the swing-up quality on the thesis pendulum."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import experiments.sac_experiments  # noqa: F401  (registers pendulum-sac and qube-sac)
from experiments.run import main
from jmbrl.agents.sac import (
    PARAMS_FILE,
    SPEC_FILE,
    SACConfig,
    init_params,
    load_policy,
    make_policy,
    save_policy,
    train_sac,
)
from jmbrl.envs import make, rollout

TINY = SACConfig(
    num_timesteps=1000,
    episode_length=200,
    hidden_layer_sizes=(16, 16),
    batch_size=32,
    min_replay_size=100,
    num_evals=2,
    num_eval_envs=2,
)


@pytest.fixture(scope="module")
def trained():
    """One tiny training run shared by the tests below (jit on: eager SAC is slow)."""
    env = make("Pendulum-v0")
    calls, lines = [], []
    with jax.disable_jit(False):
        make_pol, params, metrics = train_sac(
            env, TINY, on_eval=lambda s, m: calls.append(s), log=lines.append
        )
    return env, make_pol, params, metrics, calls, lines


@pytest.mark.compiled
def test_tiny_training_gives_finite_metrics_and_policies_of_the_right_shape(trained):
    env, make_pol, params, metrics, calls, lines = trained
    assert calls[0] == 0 and calls[-1] >= TINY.num_timesteps and len(calls) == 2
    # one log line per evaluation: env steps and the evaluation return
    assert len(lines) == 2 and all("eval return" in line for line in lines)
    assert f"{calls[-1]}/{TINY.num_timesteps}" in lines[-1]
    hist = metrics["history"]
    assert hist["env_steps"] == calls
    for key in ("critic_loss", "actor_loss", "alpha"):
        assert np.isfinite(hist[key][-1]), key
    assert np.all(np.isfinite(hist["eval_return"]))
    assert metrics["train_s"] > 0 and 0 < hist["alpha"][-1] < 1.0  # see the alpha test
    obs = env.reset(jax.random.PRNGKey(0)).obs
    det, sto = make_pol(params), make_pol(params, deterministic=False)
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    a = det(k1, obs, 0)
    assert a.shape == (1,) and a.dtype == obs.dtype
    np.testing.assert_array_equal(a, det(k2, obs, 5))  # deterministic ignores key and time
    s1, s2 = sto(k1, obs, 0), sto(k2, obs, 0)
    assert s1.shape == (1,) and not np.array_equal(s1, s2)
    batch = jax.vmap(sto, in_axes=(0, None, None))(jax.random.split(k1, 64), obs, 0)
    assert batch.shape == (64, 1)
    assert np.all(np.abs(batch) <= 2.0)  # tanh-squashed, scaled to max_torque
    assert np.abs(batch).max() > 1.0  # really scaled (brax alone acts in [-1, 1])
    same = make_policy(params, TINY, 3, 1, 2.0)
    np.testing.assert_array_equal(same(k1, obs, 0), a)
    traj = jax.jit(lambda k: rollout(env, det, k, 200))(k1)
    assert traj.actions.shape == (200, 1) and np.all(np.isfinite(traj.rewards))


@pytest.mark.compiled
def test_checkpoint_round_trip_gives_identical_actions(trained, tmp_path):
    env, make_pol, params, _, _, _ = trained
    save_policy(tmp_path / "policy", params, TINY, env, env_id="Pendulum-v0")
    make2, params2, spec = load_policy(tmp_path / "policy", env=env)
    assert spec["config"] == TINY and spec["env_id"] == "Pendulum-v0"
    keys = jax.random.split(jax.random.PRNGKey(3), 4)

    def actions(policy):
        return jax.jit(jax.vmap(lambda k: rollout(env, policy, k, 200).actions))(keys)

    for deterministic in (True, False):
        np.testing.assert_array_equal(
            actions(make_pol(params, deterministic)), actions(make2(params2, deterministic))
        )


@pytest.mark.slow
def test_missing_and_mismatched_checkpoints_raise_clear_errors(tmp_path):
    env = make("Pendulum-v0")
    config = dataclasses.replace(TINY, hidden_layer_sizes=(8, 8))
    params = init_params(config, 3, 1)
    with pytest.raises(FileNotFoundError, match="no SAC policy checkpoint"):
        load_policy(tmp_path / "nowhere")
    path = save_policy(tmp_path / "ok", params, config, env)
    make_pol, loaded, _ = load_policy(path, env=env)
    obs = jnp.ones(3)
    np.testing.assert_array_equal(
        make_pol(loaded)(None, obs, 0), make_policy(params, config, 3, 1, 2.0)(None, obs, 0)
    )
    with pytest.raises(ValueError, match="observation/action size"):
        load_policy(path, env=make("Qube-100-v0"))
    spec = json.loads((path / SPEC_FILE).read_text())
    (path / SPEC_FILE).write_text(
        json.dumps(dict(spec, config=dict(spec["config"], hidden_layer_sizes=[16, 16])))
    )
    with pytest.raises(ValueError, match=r"has shape .* needs"):
        load_policy(path)
    (path / SPEC_FILE).write_text(json.dumps(dict(spec, format="something else")))
    with pytest.raises(ValueError, match="not a jmbrl SAC policy checkpoint"):
        load_policy(path)
    (path / SPEC_FILE).write_text(json.dumps(spec))
    (path / PARAMS_FILE).write_bytes(b"not msgpack")
    with pytest.raises(ValueError, match="does not match its config"):
        load_policy(path)
    (path / PARAMS_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=PARAMS_FILE):
        load_policy(path)


def test_config_validation_names_the_problem():
    """A bad setting is refused when the config is built, naming the field."""
    with pytest.raises(ValueError, match="min_replay_size"):
        dataclasses.replace(TINY, min_replay_size=1000)
    with pytest.raises(ValueError, match="num_evals"):
        dataclasses.replace(TINY, num_evals=1)
    with pytest.raises(ValueError, match="hidden_layer_sizes"):
        dataclasses.replace(TINY, hidden_layer_sizes=())
    with pytest.raises(ValueError, match="target_entropy"):
        SACConfig(target_entropy=float("inf"))


EXPERIMENT_ARGS = ["pendulum-sac", "--steps", "1000", "--min_replay_size", "100"]
EXPERIMENT_ARGS += ["--hidden", "16", "--layers", "2", "--batch_size", "32", "--num_evals", "3"]
EXPERIMENT_ARGS += ["--eval_episodes", "3", "--quiet"]


@pytest.fixture(scope="module")
def experiment_run(tmp_path_factory):
    """One uninterrupted ``pendulum-sac`` run (jit on)."""
    out = tmp_path_factory.mktemp("sac") / "run"
    with jax.disable_jit(False):
        assert main([*EXPERIMENT_ARGS, "--out", str(out)]) == 0
    return out


@pytest.mark.compiled
def test_pendulum_sac_experiment_writes_checkpoint_plots_and_metrics(experiment_run):
    out = experiment_run
    for name in ("learning_curve.png", "rollouts.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["eval_returns"]) == 3
    np.testing.assert_allclose(metrics["mean_return"], np.mean(metrics["eval_returns"]), rtol=1e-6)
    assert metrics["env_steps"] >= 1000 and metrics["train_s"] > 0
    assert len(metrics["history"]["env_steps"]) == 3
    env = make("Pendulum-v0")
    make_pol, params, spec = load_policy(out / "policy", env=env)
    assert spec["config"].hidden_layer_sizes == (16, 16)
    # The saved policy reproduces the reported evaluation returns.
    keys = jax.random.split(jax.random.PRNGKey(10_000), 3)
    returns = jax.jit(jax.vmap(lambda k: rollout(env, make_pol(params), k, 200).rewards.sum()))(
        keys
    )
    np.testing.assert_allclose(returns, metrics["eval_returns"], rtol=1e-5)


@pytest.mark.compiled
def test_an_interrupted_sac_run_resumes_to_the_uninterrupted_result(
    experiment_run, tmp_path, monkeypatch
):
    """SIGINT at the second evaluation (raised where the progress line is logged), then
    ``--resume``: the policy is bit-identical to the uninterrupted run's, and so are the
    learning curve and the evaluation returns."""
    import signal

    from experiments import core
    from experiments.run import Interrupted

    lines = []
    log = core.RunContext.log

    def log_then_interrupt(self, message):
        log(self, message)
        if "eval return" in message:
            lines.append(message)
            if len(lines) == 2:
                raise Interrupted(signal.SIGINT)

    stopped, resumed = tmp_path / "stopped", tmp_path / "resumed"
    with monkeypatch.context() as patch:
        patch.setattr(core.RunContext, "log", log_then_interrupt)
        with jax.disable_jit(False):
            assert main([*EXPERIMENT_ARGS, "--out", str(stopped)]) == 128 + signal.SIGINT
    assert (stopped / "failed.json").is_file() and not (stopped / "metrics.json").exists()
    # other settings, or a directory without a SAC state, are refused before any work
    assert main([*EXPERIMENT_ARGS, "--batch_size", "16", "--resume", str(stopped)]) == 2
    assert main([*EXPERIMENT_ARGS, "--resume", str(tmp_path)]) == 2
    with jax.disable_jit(False):
        assert main([*EXPERIMENT_ARGS, "--resume", str(stopped), "--out", str(resumed)]) == 0
    want = json.loads((experiment_run / "metrics.json").read_text())
    got = json.loads((resumed / "metrics.json").read_text())
    assert got["eval_returns"] == want["eval_returns"]
    for key in ("env_steps", "eval_return", "critic_loss", "alpha"):
        assert got["history"][key] == want["history"][key], key
    a = (experiment_run / "policy" / PARAMS_FILE).read_bytes()
    assert (resumed / "policy" / PARAMS_FILE).read_bytes() == a


def test_qube_sac_config_accepts_the_other_timings():
    from experiments.core import config_from_args
    from experiments.sac_experiments import QubeSACConfig

    config = config_from_args(QubeSACConfig, ["--env", "Qube-100-v0", "--steps", "5000"])
    assert config.env == "Qube-100-v0" and config.sac_config().num_timesteps == 5000


@pytest.mark.compiled
def test_sac_swings_up_the_thesis_pendulum():
    """Quality: 8000 steps (about 25 s on one CPU core) give a return far above hanging
    (about -800 per 200-step episode); the swing-up optimum is about -135."""
    env = make("Pendulum-v0")
    config = SACConfig(
        num_timesteps=8000,
        episode_length=200,
        learning_rate=1e-3,
        min_replay_size=1000,
        num_evals=3,
        num_eval_envs=10,
    )
    _, _, metrics = train_sac(env, config)
    assert metrics["eval/episode_reward"] > -400, metrics["history"]["eval_return"]


@pytest.mark.compiled
@pytest.mark.parametrize(
    "overrides", [{"alpha_learning_rate": 0.0}, {"target_entropy": 50.0}], ids=["lr0", "target50"]
)
def test_alpha_learning_rate_and_target_entropy_take_effect(overrides):
    """References, by Adam's sign-like steps: with step size 0 log(alpha) never moves, so
    alpha stays exactly 1; with an entropy target far above any tanh-Gaussian's entropy
    the alpha-loss gradient is always negative, so log(alpha) only rises, by at most the step
    size (3e-4) per update (brax's default target lets it fall below 1 on this problem)."""
    env = make("Pendulum-v0")
    config = dataclasses.replace(TINY, **overrides)
    with jax.disable_jit(False):
        _, _, metrics = train_sac(env, config)
    alpha = metrics["history"]["alpha"][-1]
    if "alpha_learning_rate" in overrides:
        assert alpha == 1.0
    else:
        updates = TINY.num_timesteps - TINY.min_replay_size  # one update per env step
        assert 1.05 < alpha <= np.exp(3e-4 * (updates + 10))
