"""Bad input, table-driven: every case gets a clear error naming the problem, before any work,
and nothing already saved is touched. The reference of each case is its input: the message
must name the key or argument that was wrong (and, for the CLI, exit with code 2 and write
nothing).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jmbrl.envs  # noqa: F401  (registers the gymnasium ids)
from experiments import REGISTRY
from experiments.core import Experiment
from experiments.run import Interrupted, main
from jmbrl.agents.sngp_policy import PolicyModel, predict_action
from jmbrl.control.i2c import Problem
from jmbrl.envs.rollout import rollout_model, zero_policy
from jmbrl.inference import Gaussian
from jmbrl.inference.nudge import nudge, nudge_quadratic
from jmbrl.inference.propagate import expectation, propagate
from jmbrl.inference.rules import GaussHermite, Linearization, cubature
from jmbrl.models import SNGP
from jmbrl.models.dynamics import DynamicsModel, DynamicsSpec, fit_dynamics, predict
from jmbrl.models.sngp import predictive_distribution
from jmbrl.models.train import TrainConfig, fit

ROOT = Path(__file__).resolve().parents[1]


def _i2c_solve():
    """I2C's solve on the thesis pendulum (built, not run: the checks come first)."""
    from experiments.pendulum_common import pendulum_problem
    from jmbrl.control import I2CConfig, make_i2c

    return make_i2c(pendulum_problem()[1], I2CConfig())


# ------------------------------------------------------------------------------------- CLI
CLI_CASES = [
    (["i2c-pendulum", "--alpha", "0"], "--alpha 0.0 must be > 0"),
    (["i2c-pendulum", "--alpha", "-5"], "--alpha -5.0 must be > 0"),
    (["mm-pendulum", "--learning_rate", "-1"], "--learning_rate -1.0 must be > 0"),
    (["mm-pendulum", "--hidden", "0"], "--hidden 0 must be >= 1"),
    (["mm-pendulum", "--eval_fraction", "-0.5"], "--eval_fraction -0.5 must be in [0, 1)"),
    (["sngp-dynamics", "--dither_std", "-0.1"], "--dither_std -0.1 must be >= 0"),
    (["pendulum-sac", "--gamma", "1.5"], "--gamma 1.5 must be in (0, 1]"),
    (["pendulum-sac", "--learning_rate", "0"], "--learning_rate 0.0 must be > 0"),
    (["qube-chapter4", "--dyn_learning_rate", "-1e-3"], "--dyn_learning_rate -0.001 must be > 0"),
    (["dagger-pendulum", "--hidden", "-3"], "--hidden -3 must be >= 1"),
    (["dagger-pendulum", "--beta0", "1.5"], "--beta0 1.5 must be in [0, 1]"),
    # the keys renamed so that one concept has one name say what they are now
    (["qube-chapter4", "--dyn_lr", "1e-3"], "--dyn_lr is now --dyn_learning_rate"),
    (["qube-chapter4", "--sac_steps", "10"], "--sac_steps is now --steps"),
    (["pendulum-sac", "--hidden_layer_sizes", "8,8"], "is now --hidden and --layers"),
    (["mbrl-pendulum", "--alpha", "0"], "--alpha 0.0 must be > 0"),
    # 0 keeps its meaning where it is the default ("choose for me"); negative does not
    (["sngp-dynamics", "--hidden", "-1"], "--hidden -1 must be >= 1 (or 0, the default)"),
]
# every experiment, not only the numpy-backed ones, refuses seeds outside [0, 2^32)
SEED_CASES = [
    ([name, "--seed", seed], "--seed") for name in sorted(REGISTRY) for seed in ("-1", str(2**64))
]


@pytest.mark.parametrize("argv, message", CLI_CASES + SEED_CASES)
def test_bad_option_exits_2_before_any_work(argv, message, capsys, tmp_path):
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_out_naming_an_existing_file_exits_2_and_keeps_the_file(capsys, tmp_path):
    target = tmp_path / "results.txt"
    target.write_text("keep me")
    assert main(["envs-demo", "--out", str(target), "--quiet"]) == 2
    assert "is an existing file" in capsys.readouterr().err
    assert target.read_text() == "keep me"


@dataclasses.dataclass(frozen=True)
class _FailCfg:
    seed: int = 0


def _failing(error: BaseException):
    def run(config, ctx):
        (ctx.out_dir / "partial.txt").write_text("half done")
        raise error

    return run


@pytest.mark.parametrize(
    "error, code",
    [
        (RuntimeError("the model diverged"), 1),
        (Interrupted(signal.SIGINT), 130),
        (Interrupted(signal.SIGTERM), 143),
    ],
)
def test_a_run_failing_midway_marks_its_directory(error, code, monkeypatch, tmp_path, capsys):
    """A failure after work started leaves ``failed.json`` with the error and no
    ``metrics.json`` (so nothing reads the directory as a result)."""
    monkeypatch.setitem(REGISTRY, "fails", Experiment("fails", _FailCfg, _failing(error), "x"))
    out = tmp_path / "run"
    assert main(["fails", "--out", str(out), "--quiet"]) == code
    failed = json.loads((out / "failed.json").read_text())
    assert failed["error"] == str(error) and failed["type"] == type(error).__name__
    assert failed["interrupted"] == isinstance(error, Interrupted)
    assert not (out / "metrics.json").exists()
    assert (out / "config.json").is_file() and (out / "partial.txt").is_file()
    err = capsys.readouterr().err
    if isinstance(error, Interrupted):
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_sigint_stops_a_real_run_with_one_line(tmp_path):
    """SIGINT to ``python -m experiments.run`` mid-run: exit code 130, one line on stderr, the
    directory marked failed (interrupted)."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "experiments.run",
            "sngp-1d",
            "--epochs",
            "100000",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "config.json").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(3.0)  # well inside the work
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:  # a failed test leaves no process or open pipe behind
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "interrupted" in err
    failed = json.loads((out / "failed.json").read_text())
    assert failed["interrupted"] is True and failed["error"] == "SIGINT"
    assert not (out / "metrics.json").exists()


# --------------------------------------------------------------------------------- library
def _x(n=64, d=3):
    return np.random.default_rng(0).normal(size=(n, d)).astype(np.float32)


LIBRARY_CASES = {
    "target wider than out_dim": (
        lambda: fit(SNGP(out_dim=1, hidden=(8,)), _x(), _x(d=2), TrainConfig(max_epochs=1)),
        ValueError,
        "the targets y have 2 column(s) but the SNGP predicts out_dim=1",
    ),
    "target narrower than out_dim": (
        lambda: fit(SNGP(out_dim=2, hidden=(8,)), _x(), _x(d=1), TrainConfig(max_epochs=1)),
        ValueError,
        "have 1 column(s) but the SNGP predicts out_dim=2",
    ),
    "negative eval_fraction": (
        lambda: fit(SNGP(out_dim=1), _x(), _x(d=1), TrainConfig(eval_fraction=-0.5)),
        ValueError,
        "eval_fraction=-0.5 must be in [0, 1)",
    ),
    "max_epochs 0": (
        lambda: TrainConfig(max_epochs=0),
        ValueError,
        "max_epochs=0 must be an integer >= 1",
    ),
    "batch_size 0": (
        lambda: TrainConfig(batch_size=0),
        ValueError,
        "batch_size=0 must be an integer >= 1",
    ),
    "several bad settings named at once": (
        lambda: TrainConfig(learning_rate=-1.0, lr_schedule="linear"),
        ValueError,
        "learning_rate=-1.0 must be a finite number > 0; lr_schedule='linear' must be one of",
    ),
    "inverted action bounds": (
        lambda: Problem(lambda x, u: x, lambda x, u: 0.0, 2, 1, action_low=2.0, action_high=-2.0),
        ValueError,
        "action_low 2.0 must be below action_high -2.0",
    ),
    "bounds of the wrong length": (
        lambda: Problem(lambda x, u: x, lambda x, u: 0.0, 2, 1, action_high=(1.0, 2.0)),
        ValueError,
        "action_high must be a scalar or have action_dim=1 entries",
    ),
    "state_dim 0": (
        lambda: Problem(lambda x, u: x, lambda x, u: 0.0, 0, 1),
        ValueError,
        "state_dim must be an integer >= 1",
    ),
    "negative alpha in nudge": (
        lambda: nudge(lambda z: z @ z, Gaussian(jnp.zeros(2), jnp.eye(2)), -5.0, GaussHermite(3)),
        ValueError,
        "nudge: alpha must be finite and >= 0",
    ),
    "NaN alpha in nudge_quadratic": (
        lambda: nudge_quadratic(
            Gaussian(jnp.zeros(2), jnp.eye(2)), jnp.nan, jnp.eye(2), jnp.ones(2)
        ),
        ValueError,
        "nudge_quadratic: alpha must be finite and >= 0",
    ),
    "integer initial states in I2C's solve": (
        lambda: _i2c_solve()(jnp.array([[3, 0]])),
        ValueError,
        "I2C solve: x0_mean must be floating point, got int32",
    ),
    "I2C initial covariances of the wrong shape": (
        lambda: _i2c_solve()(jnp.zeros((3, 2)), jnp.zeros((3, 2))),
        ValueError,
        "I2C solve: x0_cov must have shape [3, 2, 2], got (3, 2)",
    ),
    "inf initial state in a model roll-out": (
        lambda: rollout_model(
            lambda k, x, u: x, zero_policy(), jnp.array([jnp.inf, 0.0]), jax.random.key(0), 3
        ),
        ValueError,
        "rollout_model: x0 contains NaN or inf",
    ),
    "a batch of states in one dynamics prediction": (
        lambda: predict(
            DynamicsModel(None, None, None, None, None), jnp.zeros((4, 2)), jnp.zeros(1)
        ),
        ValueError,
        "dynamics predict: x must have 1 dimension(s), got shape (4, 2)",
    ),
    "a repeated angle dimension in a dynamics spec": (
        lambda: DynamicsSpec(angle_dims=(0, 0)),
        ValueError,
        "DynamicsSpec.angle_dims must be distinct state indices >= 0, got (0, 0)",
    ),
    "a non-integer angle dimension": (
        lambda: DynamicsSpec(angle_dims=(0.5,)),
        ValueError,
        "DynamicsSpec.angle_dims must be integers, got (0.5,)",
    ),
    "a NaN action bound in a dynamics spec": (
        lambda: DynamicsSpec(action_bound=float("nan")),
        ValueError,
        "DynamicsSpec.action_bound must be > 0, got nan",
    ),
    "an angle dimension past the state": (
        lambda: fit_dynamics(
            SNGP(out_dim=2), DynamicsSpec((2,), 2.0), _x(d=2), _x(d=1), _x(d=2), log=None
        ),
        ValueError,
        "spec.angle_dims (2,) name a dimension past the state's 2",
    ),
    "a batch of states in one policy action": (
        lambda: predict_action(PolicyModel(None, None, (0,), -2.0, 2.0), jnp.zeros((4, 2))),
        ValueError,
        "SNGP policy predict_action: x must have 1 dimension(s), got shape (4, 2)",
    ),
    "one point for the SNGP predictive distribution": (
        lambda: predictive_distribution(None, None, jnp.zeros(3)),
        ValueError,
        "predictive_distribution: x must have 2 dimension(s), got shape (3,)",
    ),
    "integer inputs to fit": (
        lambda: fit(None, np.zeros((5, 1), dtype=np.int64), np.zeros((5, 1)), TrainConfig()),
        ValueError,
        "fit: inputs x must be floating point, got int64",
    ),
    "linearisation of a non-PD covariance": (
        lambda: propagate(lambda x: 2.0 * x, Gaussian(jnp.zeros(2), -jnp.eye(2)), Linearization()),
        ValueError,
        "not positive definite",
    ),
}


@pytest.mark.parametrize("case", sorted(LIBRARY_CASES))
def test_library_bad_input(case):
    call, error, message = LIBRARY_CASES[case]
    with pytest.raises(error) as info:
        call()
    assert message in str(info.value)


@pytest.mark.parametrize("rule", [Linearization(), cubature(), GaussHermite(3)])
def test_propagate_flags_a_function_that_returns_nan(rule):
    """``ok`` is False when ``f`` returns NaN at a node (it was True), and True for the same
    finite function (the control)."""
    g = Gaussian(jnp.zeros(2), jnp.eye(2))
    bad = propagate(lambda x: jnp.where(x[0] > -10, jnp.nan, x), g, rule)
    assert not bool(bad.ok)
    good = propagate(lambda x: 2.0 * x, g, rule)
    assert bool(good.ok)
    np.testing.assert_allclose(good.output.cov, 4.0 * np.eye(2), atol=1e-5)
    assert not bool(expectation(lambda x: jnp.log(x[0] - 100.0), g, rule).ok)


def test_gym_huge_finite_action_is_an_error_and_leaves_the_state():
    """The thesis cost 1e-2 u^2 on the unclipped action overflows float32 for |u| > 1.8e20:
    a clear error instead of a reward of -inf, and the env stays where it was."""
    env = gym.make("jmbrl/Pendulum-v0")
    env.reset(seed=0)
    before = env.unwrapped._state.pipeline_state
    with pytest.raises(FloatingPointError, match="non-finite reward"):
        env.step(np.array([1e20]))
    np.testing.assert_array_equal(env.unwrapped._state.pipeline_state, before)
    with pytest.raises(ValueError, match="does not fit in float32"):
        env.step(np.array([1e40]))
    _, reward, *_ = env.step(np.array([1e3]))  # large but representable: a finite cost
    assert np.isfinite(reward) and reward < -1e4 + 10


def test_problem_bounds_under_jit_are_not_checked_but_accepted():
    """A Problem built inside jit (traced bounds) cannot be checked; it must still build."""

    @jax.jit
    def build(high):
        Problem(lambda x, u: x, lambda x, u: 0.0, 2, 1, action_low=-high, action_high=high)
        return high

    assert float(build(jnp.float32(2.0))) == 2.0


def test_nan_is_taken_only_where_a_key_allows_it():
    """``--target_entropy nan`` (brax's default, as the qube-sac docs say) parses to NaN; a
    NaN rate is refused with the key named."""
    from experiments.core import ConfigError, config_from_args
    from experiments.sac_experiments import QubeSACConfig

    assert np.isnan(config_from_args(QubeSACConfig, ["--target_entropy", "nan"]).target_entropy)
    with pytest.raises(ConfigError, match="--learning_rate: must be finite"):
        config_from_args(QubeSACConfig, ["--learning_rate", "nan"])
