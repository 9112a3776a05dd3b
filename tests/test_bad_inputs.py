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
    (["mm-pendulum", "--policy.learning_rate", "-1"], "--policy.learning_rate -1.0 must be > 0"),
    (["mm-pendulum", "--policy.hidden", "0"], "--policy.hidden 0 must be >= 1"),
    (
        ["mm-pendulum", "--policy.eval_fraction", "-0.5"],
        "--policy.eval_fraction -0.5 must be in [0, 1)",
    ),
    (["sngp-dynamics", "--dither_std", "-0.1"], "--dither_std -0.1 must be >= 0"),
    (["pendulum-sac", "--gamma", "1.5"], "--gamma 1.5 must be in (0, 1]"),
    (["pendulum-sac", "--learning_rate", "0"], "--learning_rate 0.0 must be > 0"),
    (
        ["qube-chapter4", "--dynamics.learning_rate", "-1e-3"],
        "--dynamics.learning_rate -0.001 must be > 0",
    ),
    (["dagger-pendulum", "--policy.hidden", "-3"], "--policy.hidden -3 must be >= 1"),
    (["dagger-pendulum", "--beta0", "1.5"], "--beta0 1.5 must be in [0, 1]"),
    # the keys renamed so that one concept has one name say what they are now
    (["qube-chapter4", "--dyn_lr", "1e-3"], "--dyn_lr is now --dynamics.learning_rate"),
    (["qube-chapter4", "--dyn_hidden", "8"], "--dyn_hidden is now --dynamics.hidden"),
    (["qube-chapter4", "--dynamics", "runs/x"], "--dynamics is now --dynamics_path"),
    (["mbrl-qube", "--hidden", "8"], "--hidden is now --dynamics.hidden"),
    (["mbrl-pendulum", "--dagger_epochs", "8"], "--dagger_epochs is now --policy.epochs"),
    (["mbrl-pendulum", "--policy_features", "8"], "--policy_features is now --policy.num_features"),
    (["dagger-pendulum", "--epochs_per_round", "8"], "--epochs_per_round is now --policy.epochs"),
    (["sngp-1d", "--epochs", "8"], "--epochs is now --net.epochs"),
    (["mbrl-qube", "--dynamics", "8"], "--dynamics is a group of keys: --dynamics.layers"),
    (["qube-chapter4", "--sac_steps", "10"], "--sac_steps is now --steps"),
    (["pendulum-sac", "--hidden_layer_sizes", "8,8"], "is now --hidden and --layers"),
    (["mbrl-pendulum", "--alpha", "0"], "--alpha 0.0 must be > 0"),
    # 0 keeps its meaning where it is the default ("choose for me"); negative does not
    (
        ["sngp-dynamics", "--dynamics.hidden", "-1"],
        "--dynamics.hidden -1 must be >= 1 (or 0, the default)",
    ),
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
            "--net.epochs",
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


# ---------------------------------------------------- library boundary (issue 25 §2): errors
def _env_state(env_id: str, **replace):
    """A reset state of ``env_id`` with fields replaced."""
    from jmbrl.envs import make

    env = make(env_id)
    return env, env.reset(jax.random.key(0)).replace(**replace)


def _step(env_id: str, **replace):
    env, state = _env_state(env_id, **replace)
    return env.step(state, jnp.zeros(1))


def _batch_last_step():
    from jmbrl.envs import BatchLastEnv, make

    env = BatchLastEnv(make("Pendulum-v0"), 3)
    state = env.reset(jax.random.key(0))
    return env.step(state.replace(pipeline_state=state.pipeline_state[:1]), jnp.zeros((1, 3)))


def _pendulum(name: str, *args):
    from jmbrl.envs import pendulum

    return getattr(pendulum, name)(pendulum.thesis_params(), *map(jnp.asarray, args))


def _qube(name: str, *args):
    from jmbrl.envs import qube

    return getattr(qube, name)(qube.params_for("Qube-100-v0"), *map(jnp.asarray, args))


def _pendulum_params(**kw):
    from jmbrl.envs.pendulum import PendulumParams

    return PendulumParams(**kw)


def _qube_params(**kw):
    from jmbrl.envs.qube import QubeParams

    return QubeParams(**kw)


def _temperature(name: str, **kw):
    from jmbrl.control import temperature

    return getattr(temperature, name)(**kw)


def _nan_start(who: str):
    """``who`` (evaluate, collect, rollout) from a start state with NaN, values concrete."""
    from jmbrl.envs import make, rollout
    from jmbrl.loop import collect, evaluate

    env = make("Pendulum-v0")
    x0 = jnp.array([[jnp.pi, 0.0], [jnp.nan, 0.0]])
    policy = zero_policy()
    if who == "evaluate":
        return evaluate(env, policy, x0, horizon=3)
    if who == "collect":
        return collect(env, policy, jax.random.key(0), 2, 3, x0=x0)
    state = env.reset(jax.random.key(0)).replace(pipeline_state=x0[1])
    return rollout(env, policy, jax.random.key(0), 3, state=state)


BOUNDARY_CASES = {
    # a state or action of the wrong length: JAX clamps the index (x[1] of [1.0] reads 1.0)
    "pendulum dynamics, a state of one number": (
        lambda: _pendulum("dynamics", [1.0], [0.0]),
        r"pendulum.dynamics: x must have shape [2] (or [2, ...], batch axes last), got (1,)",
    ),
    "pendulum dynamics, an action of two": (
        lambda: _pendulum("dynamics", [1.0, 0.0], [0.0, 1.0]),
        "pendulum.dynamics: u must have shape [1]",
    ),
    "pendulum dynamics, a batch first": (
        lambda: _pendulum("dynamics", np.zeros((5, 2)), np.zeros((5, 1))),
        "pendulum.dynamics: x must have shape [2] (or [2, ...], batch axes last), got (5, 2);"
        " batch with jax.vmap",
    ),
    "pendulum cost, a state of three": (
        lambda: _pendulum("cost", [1.0, 0.0, 0.0], [0.0]),
        "pendulum.cost: x must have shape [2]",
    ),
    "pendulum observe, a state of one": (
        lambda: _pendulum("observe", [1.0]),
        "pendulum.observe: x must have shape [2]",
    ),
    "pendulum swing-up policy on the state": (
        lambda: _pendulum("swing_up_policy", [1.0, 0.0]),
        "pendulum.swing_up_policy: obs must have shape [3]",
    ),
    "qube dynamics, a pendulum's state": (
        lambda: _qube("dynamics", [0.1, 0.0], [0.0]),
        "qube.dynamics: x must have shape [4] (or [4, ...], batch axes last), got (2,)",
    ),
    "qube dynamics, a scalar action": (
        lambda: _qube("dynamics", np.zeros(4), 0.5),
        "qube.dynamics: u must have shape [1]",
    ),
    "qube reward, a state of five": (
        lambda: _qube("reward", np.zeros(5), [0.0]),
        "qube.cost: x must have shape [4]",
    ),
    "qube terminated, a state of two": (
        lambda: _qube("terminated", np.zeros(2)),
        "qube.terminated: x must have shape [4]",
    ),
    "pendulum env step, a state of one": (
        lambda: _step("Pendulum-v0", pipeline_state=jnp.array([1.0])),
        "PendulumEnv.step: state.pipeline_state must have shape [2], got (1,)",
    ),
    "qube env step, an observation of four": (
        lambda: _step("Qube-100-v0", obs=jnp.zeros(4)),
        "QubeEnv.step: state.obs must have shape [6], got (4,)",
    ),
    "batch-last env step, the state's batch cut": (
        _batch_last_step,
        "BatchLastEnv.step: state.pipeline_state must have shape [2, 3], got (1, 3)",
    ),
    # physical constants that make no sense
    "negative pendulum mass": (
        lambda: _pendulum_params(m=-1.0),
        "PendulumParams: m=-1.0 must be a finite number > 0",
    ),
    "zero length and NaN dt, named together": (
        lambda: _pendulum_params(l=0.0, dt=float("nan")),
        "PendulumParams: l=0.0 must be a finite number > 0; dt=nan must be a finite number > 0",
    ),
    "NaN speed limit": (
        lambda: _pendulum_params(max_speed=float("nan")),
        "max_speed=nan must be > 0 (inf: no limit)",
    ),
    "negative damping": (
        lambda: _pendulum_params(damping=-0.1),
        "damping=-0.1 must be a finite number >= 0",
    ),
    "two cost weights for three terms": (
        lambda: _pendulum_params(cost_weights=(1.0, 0.1)),
        "cost_weights=(1.0, 0.1) must have shape [3] (3 numbers)",
    ),
    "a negative initial variance": (
        lambda: _pendulum_params(init_cov=((-1e-2, 0.0), (0.0, 1e-6))),
        "must have a diagonal >= 0 (variances)",
    ),
    "inverted initial bounds": (
        lambda: _pendulum_params(init_low=(1.0, 1.0), init_high=(-1.0, 1.0)),
        "init_low=(1.0, 1.0) must be <= init_high=(-1.0, 1.0)",
    ),
    "a horizon of 0": (
        lambda: _pendulum_params(horizon=0),
        "PendulumParams: horizon=0 must be an integer >= 1",
    ),
    "negative Qube pendulum mass": (
        lambda: _qube_params(Mp=-0.024),
        "QubeParams: Mp=-0.024 must be a finite number > 0",
    ),
    "NaN Qube pendulum length and zero resistance": (
        lambda: _qube_params(Lp=float("nan"), Rm=0),
        "QubeParams: Rm=0 must be a finite number > 0; Lp=nan must be a finite number > 0",
    ),
    "the limiter's band inverted": (
        lambda: _qube_params(th_lim_min=2.0, th_lim_max=1.5),
        "th_lim_min=2.0 must be below th_lim_max=1.5",
    ),
    "a state box of three": (
        lambda: _qube_params(state_max=(2.0, 4.0, 30.0)),
        "state_max=(2.0, 4.0, 30.0) must have shape [4]",
    ),
    # settings the CLI refuses but the library took
    "negative constant temperature": (
        lambda: _temperature("Constant", value=-1.0),
        "Constant: value=-1.0 must be a finite number > 0",
    ),
    "zero constant temperature": (
        lambda: _temperature("Constant", value=0.0),
        "Constant: value=0.0 must be a finite number > 0",
    ),
    "NaN KL bound": (
        lambda: _temperature("KLConstrained", epsilon=float("nan")),
        "KLConstrained: epsilon=nan must be a finite number >= 0",
    ),
    "zero annealing steps": (
        lambda: _temperature("Annealing", steps=0),
        "Annealing: steps=0 must be an integer >= 1",
    ),
    "temperature bounds inverted": (
        lambda: _temperature("Polyak", min_alpha=2.0, max_alpha=1.0),
        "Polyak: min_alpha=2.0 must be <= max_alpha=1.0",
    ),
    "a zero lower temperature bound": (
        lambda: _temperature("MaximumLikelihood", min_alpha=0.0),
        "MaximumLikelihood: min_alpha=0.0 must be a finite number > 0",
    ),
    "SNGP with no outputs": (lambda: SNGP(out_dim=0), "SNGP: out_dim=0 must be an integer >= 1"),
    "SNGP with a zero-width layer": (
        lambda: SNGP(hidden=(0, 0)),
        "SNGP: hidden=(0, 0): every width must be an integer >= 1",
    ),
    "SNGP with no random features": (
        lambda: SNGP(num_features=0),
        "SNGP: num_features=0 must be an integer >= 1",
    ),
    "SNGP with residual layers of two widths": (
        lambda: SNGP(hidden=(8, 16)),
        "SNGP: hidden=(8, 16) must be one constant width >= 1",
    ),
    # NaN start states, concrete: refused (traced ones are flagged, see below)
    "NaN start state in evaluate": (
        lambda: _nan_start("evaluate"),
        "evaluate: x0 contains NaN or inf",
    ),
    "NaN start state in collect": (lambda: _nan_start("collect"), "collect: x0 contains NaN"),
    "NaN start state in rollout": (
        lambda: _nan_start("rollout"),
        "rollout: state.pipeline_state contains NaN or inf",
    ),
}


@pytest.mark.parametrize("case", sorted(BOUNDARY_CASES))
def test_library_boundary_refuses(case):
    """Reference: the input of each case; the message names the function (or class) and
    the argument, and nothing is computed."""
    import re

    call, message = BOUNDARY_CASES[case]
    with pytest.raises(ValueError, match=re.escape(message)):
        call()


def test_wrong_state_shapes_raise_under_jit_too():
    """Reference: the shapes given. Shapes are static, so the checks run at trace time of a
    compiled step (and cost nothing in the compiled program)."""
    from jmbrl.envs import make, pendulum, qube

    p, q = pendulum.thesis_params(), qube.params_for("Qube-100-v0")
    with jax.disable_jit(False):
        with pytest.raises(ValueError, match=r"pendulum.dynamics: x must have shape \[2\]"):
            jax.jit(pendulum.dynamics)(p, jnp.ones(1), jnp.zeros(1))
        with pytest.raises(ValueError, match=r"qube.dynamics: x must have shape \[4\]"):
            jax.jit(qube.dynamics)(q, jnp.ones(3), jnp.zeros(1))
        env = make("Pendulum-v0")
        state = env.reset(jax.random.key(0))
        with pytest.raises(ValueError, match=r"state.pipeline_state must have shape \[2\]"):
            jax.jit(env.step)(state.replace(pipeline_state=jnp.ones(1)), jnp.zeros(1))
        # the right shapes compile and step as before
        assert jax.jit(env.step)(state, jnp.zeros(1)).pipeline_state.shape == (2,)


# ---------------------------------------------- library boundary (issue 25 §2): the flags
def _nan_midway(key, x, t):
    """A policy that returns NaN at step 3 from a state below 3 rad (the second start)."""
    return jnp.where((t == 3) & (x[0] < 3.0), jnp.nan, 0.0)[None]


def test_a_policy_returning_nan_is_flagged_per_episode():
    """Reference: which episode's policy returned NaN (the second). ``finite`` is False for
    that episode only, in evaluate, collect and a single rollout; the first episode's numbers
    are as with the zero policy (the flag changes no result)."""
    from jmbrl.envs import make, rollout
    from jmbrl.loop import collect, evaluate

    env = make("Pendulum-v0")
    x0 = jnp.array([[jnp.pi, 0.0], [1.0, 0.0]])
    ev = evaluate(env, _nan_midway, x0, horizon=6)
    assert ev.finite.tolist() == [True, False]
    assert ev.trajectory.finite.tolist() == [True, False]
    summary = ev.summary()
    assert summary["n_nonfinite"] == 1 and summary["finite"].tolist() == [True, False]
    zero = evaluate(env, zero_policy(), x0, horizon=6)
    assert zero.finite.tolist() == [True, True] and zero.summary()["n_nonfinite"] == 0
    np.testing.assert_array_equal(ev.returns[0], zero.returns[0])
    assert len(ev) == 3  # still unpacks as (returns, success, trajectory)

    data = collect(env, _nan_midway, jax.random.key(0), 2, 6, x0=x0)
    assert data.finite.tolist() == [True, False]
    transitions, traj = data  # still unpacks as (transitions, trajectory)
    assert traj.finite.shape == (2,)

    state = env.reset(jax.random.key(0)).replace(pipeline_state=x0[1], obs=env.observe(
        env.params, x0[1]))  # fmt: skip
    assert not bool(rollout(env, _nan_midway, jax.random.key(0), 6, state=state).finite)
    assert bool(rollout(env, zero_policy(), jax.random.key(0), 6).finite)


def test_a_traced_nan_start_state_is_flagged_not_refused():
    """Reference: the start states given. Under jit a NaN start cannot be refused (the value
    is not known at trace time): the roll-out is flagged instead."""
    x0 = jnp.array([[0.5, 0.0], [jnp.nan, 0.0]])

    @jax.jit
    def roll(x0):
        return jax.vmap(
            lambda x: rollout_model(lambda k, x, u: 0.9 * x, zero_policy(), x, jax.random.key(0), 4)
        )(x0)

    with jax.disable_jit(False):
        assert roll(x0).finite.tolist() == [True, False]
