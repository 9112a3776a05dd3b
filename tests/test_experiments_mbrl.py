"""``mbrl-pendulum``, ``mbrl-qube`` and receding-horizon I2C on tiny settings.

References: the loop's own accounting re-derived (exploration plus episodes x 200 real steps
per iteration); ``evaluate`` on the stored controllers of an iteration (the env's own
roll-out) reproduces that iteration's evaluation cost; a run killed mid-way and resumed ends
with the uninterrupted run's result; receding-horizon I2C against a Python loop of plain I2C
solves and roll-outs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.pendulum_common import initial_states, pendulum_problem
from experiments.run import main
from jmbrl.control import I2CConfig, make_i2c, temperature
from jmbrl.envs import make, rollout_model
from jmbrl.loop.mpc import make_receding_horizon, shift_controller


def tiny_dynamics(epochs: int) -> list[str]:
    """A tiny SNGP dynamics model for the loop (``--dynamics.*``), fitted ``epochs`` epochs."""
    sizes = {"epochs": epochs, "layers": 1, "hidden": 16, "num_features": 16}
    return [token for k, v in sizes.items() for token in (f"--dynamics.{k}", str(v))]


TINY = ["--explore_episodes", "20", "--explore_horizon", "20", "--episodes", "2"]
TINY += ["--initial_states", "2", *tiny_dynamics(3), "--budget", "1200", "--solved_cost", "1"]
# a few I2C iterations, no plan margin and no true-dynamics reference plan: these runs check
# the accounting and the resume, not convergence (the first run keeps the reference on)
TINY += ["--max_iterations", "3", "--plan_margin", "0"]
NO_REF = ["--reference", "false"]
CONTROLLERS = [*TINY, "--acting", "controllers"]
# the policy acting, as small: 2 planning starts, one DAgger round of 2 epochs, a tiny policy
POLICY = [*TINY, "--acting", "policy", "--plan_states", "2", "--eval_states", "2"]
POLICY += ["--dagger_rounds", "1", "--policy.epochs", "2", "--policy.hidden", "16"]
POLICY += ["--policy.layers", "1", "--policy.num_features", "16", "--dagger_buffer", "1000"]


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


@pytest.mark.compiled
def test_mbrl_pendulum_controllers_count_steps_store_controllers_and_resume_in_place(
    tmp_path, capsys
):
    """The controllers acting: the accounting, the stored controllers replayed by
    ``evaluate``, and a run stopped at an iteration boundary resumed in place by ``--resume
    DIR`` alone (its recorded settings, a larger --iterations) to the uninterrupted result."""
    args = ["mbrl-pendulum", *CONTROLLERS, "--quiet"]
    full = tmp_path / "full"
    assert main([*args, "--iterations", "2", "--out", str(full)]) == 0
    got = _metrics(full)
    assert got["acting"] == "controllers"
    assert got["env_steps"] == [400 + 400, 400 + 800]  # exploration + 2 episodes x 200 each
    assert isinstance(got["true_dynamics_cost"], float)  # the reference plan ran
    assert got["solved"] is False and got["solved_at_env_steps"] is None  # cost bar of 1
    assert len(got["eval_cost"]) == 2 and len(got["history"][0]["eval_costs"]) == 2
    for name in ("learning_curve.png", "model_vs_env.png", "loop_state/loop_state.json"):
        assert (full / name).is_file(), name
    # the stored acting policy of iteration 2 reproduces its evaluation through `evaluate`
    ev = tmp_path / "ev"
    cmd = ["evaluate", "--policy", "tvlgc", str(full / "iter_2" / "controllers.npz")]
    assert main([*cmd, "--horizon", "200", "--quiet", "--out", str(ev)]) == 0
    np.testing.assert_allclose(
        -np.asarray(_metrics(ev)["returns"]), got["history"][1]["eval_costs"], rtol=1e-5
    )
    # stopped at its limit of 1, resumed in place with a limit of 2 and nothing else typed
    one = tmp_path / "one"
    assert main([*args, *NO_REF, "--iterations", "1", "--out", str(one)]) == 0
    config_before = (one / "config.json").read_bytes()
    assert main(["mbrl-pendulum", "--quiet", "--iterations", "2", "--resume", str(one)]) == 0
    two = _metrics(one)
    assert two["env_steps"] == got["env_steps"]
    np.testing.assert_allclose(two["eval_cost"], got["eval_cost"], rtol=1e-6)
    assert (one / "config.json").read_bytes() == config_before  # what later resumes check
    assert json.loads((one / "resumes.json").read_text())[0]["config"]["iterations"] == 2
    # a resume typing another setting is refused before any work, the directory untouched
    before = _digest(full)
    assert main(["mbrl-pendulum", "--quiet", "--dynamics.epochs", "4", "--resume", str(full)]) == 2
    assert _digest(full) == before
    # a truncated loop state: exit code 2 naming the file, the directory left as it was
    payload = next((full / "loop_state").glob("loop_state.*.msgpack"))
    payload.write_bytes(payload.read_bytes()[:100])
    before = _digest(full)
    assert main(["mbrl-pendulum", "--quiet", "--resume", str(full)]) == 2
    assert payload.name in capsys.readouterr().err
    assert _digest(full) == before


@pytest.mark.compiled
def test_mbrl_pendulum_policy_acting_stores_policies_and_resumes_after_a_kill(tmp_path):
    """The policy acting: the stored policy of the last iteration reproduces its
    evaluation from the recorded start sets; the stored model loads; a kill mid-iteration
    (just after iteration 1's state is saved) and ``--resume DIR`` alone end with the
    uninterrupted run's result."""
    from jmbrl.agents.sngp_policy import as_policy, load_sngp_policy
    from jmbrl.control import Catch
    from jmbrl.loop import caught, evaluate, load_run
    from jmbrl.models.dynamics import load_dynamics

    full = tmp_path / "full"
    args = ["mbrl-pendulum", *POLICY, *NO_REF, "--iterations", "2", "--quiet"]
    assert main([*args, "--out", str(full)]) == 0
    got = _metrics(full)
    assert got["acting"] == "policy" and got["env_steps"] == [400 + 400, 400 + 800]
    last = got["history"][-1]
    assert {"eval_success_env", "eval_success_spread", "eval_cost_env", "eval_cost_spread"} <= set(
        last
    )
    pm, info = load_sngp_policy(full / "iter_2" / "policy")
    assert info["env_id"] == "Pendulum-v0"
    env = make("Pendulum-v0")
    catch = Catch.from_dict(info["catch"])  # the default catch acted with the policy
    assert float(catch.zone) == pytest.approx(0.35)
    for name in ("env", "spread"):
        ev = evaluate(env, caught(env, as_policy(pm), catch), jnp.asarray(got["eval_starts"][name]))
        np.testing.assert_allclose(ev.returns, last[f"eval_returns_{name}"], rtol=1e-4, atol=1e-3)
        assert int(ev.success.sum()) == last[f"eval_success_{name}"]
    dm, dinfo = load_dynamics(full / "iter_2" / "model")
    assert dinfo["env_id"] == "Pendulum-v0" and dinfo["iteration"] == 2
    # the same from the run directory alone (jmbrl.loop.load_run)
    run = load_run(full)
    assert (run.experiment, run.iterations, run.failed) == ("mbrl-pendulum", (1, 2), None)
    assert run.metrics == got and run.config["acting"] == "policy"
    stored = run.policy()  # the last iteration's
    assert (stored.label, stored.env_id) == (
        "SNGP with the LQR catch within 0.35 rad",
        "Pendulum-v0",
    )
    ev = evaluate(env, stored.as_loop_policy(), jnp.asarray(got["eval_starts"]["env"]))
    np.testing.assert_allclose(ev.returns, last["eval_returns_env"], rtol=1e-4, atol=1e-3)
    assert run.model(iteration=1).info["iteration"] == 1
    with pytest.raises(FileNotFoundError, match="no iter_5/"):
        run.model(iteration=5)
    # kill a run as soon as its first iteration is saved, then resume it with its directory alone
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "experiments.run", *args, "--out", str(killed)]
    env_vars = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}  # compiled
    proc = subprocess.Popen(cmd, env=env_vars)
    try:
        deadline = time.time() + 600
        while not (killed / "loop_state" / "loop_state.json").exists() and proc.poll() is None:
            assert time.time() < deadline, "no loop state after 600 s"
            time.sleep(0.2)
    finally:
        proc.kill()
        proc.wait()
    if not (killed / "metrics.json").exists():  # killed before the end, as intended
        assert main(["mbrl-pendulum", "--quiet", "--resume", str(killed)]) == 0
    again = _metrics(killed)
    assert again["env_steps"] == got["env_steps"]
    np.testing.assert_allclose(again["eval_cost"], got["eval_cost"], rtol=1e-5)


def _digest(run_dir):
    import hashlib

    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def test_mbrl_rejects_bad_options_and_foreign_resume_dirs(tmp_path, capsys):
    """Reference: the CLI contract (exit code 2, the key named, before any work) and the
    files of the directory given to ``--resume`` unchanged byte for byte."""
    cases = [
        (["--budget", "100"], "exceeds --budget"),
        (["--episodes", "0"], "--episodes"),
        (["--dither_std", "-1"], "--dither_std"),
        (["--resume", str(tmp_path)], "not a run directory"),
        (["--resume", str(tmp_path / "missing")], "the path does not exist"),
        (["--acting", "distilled"], "--acting"),
        (["--noise_correlation", "1"], "--noise_correlation"),
    ]
    for case, message in cases:
        assert main(["mbrl-pendulum", *case, "--quiet", "--out", str(tmp_path / "o")]) == 2
        assert message in capsys.readouterr().err, case
    # a directory of another experiment (its config.json says so) with a loop state
    other = tmp_path / "other"
    (other / "loop_state").mkdir(parents=True)
    (other / "config.json").write_text(json.dumps({"experiment": "mbrl-qube", "config": {}}))
    (other / "loop_state" / "loop_state.json").write_text("{}")
    before = _digest(other)
    args = ["mbrl-pendulum", "--resume", str(other), "--quiet", "--out", str(tmp_path / "o2")]
    assert main(args) == 2
    assert "is a mbrl-qube run, not mbrl-pendulum" in capsys.readouterr().err
    assert _digest(other) == before
    # the same experiment with other settings
    from experiments.mbrl_pendulum import MBRLPendulumConfig

    record = dataclasses.asdict(MBRLPendulumConfig(seed=3))
    (other / "config.json").write_text(
        json.dumps({"experiment": "mbrl-pendulum", "config": record})
    )
    before = _digest(other)
    assert main([*args, "--seed", "0"]) == 2  # a setting typed that differs from the record
    assert "--seed 3 (now 0)" in capsys.readouterr().err
    assert _digest(other) == before
    # its settings alone, in place: its loop_state.json is not a loop state, named so
    assert main(["mbrl-pendulum", "--resume", str(other), "--quiet"]) == 2
    assert "is not a jmbrl loop state" in capsys.readouterr().err
    assert _digest(other) == before
    assert main(["mbrl-qube", "--barrier_from", "2", "--quiet", "--out", str(tmp_path / "o3")]) == 2
    assert "--barrier_from" in capsys.readouterr().err


@pytest.mark.compiled
def test_mbrl_qube_counts_only_steps_up_to_done_and_stores_loadable_controllers(tmp_path):
    """References: the loop's own accounting (each iteration's new steps are the buffer's
    growth, at most episodes x 600, fewer when an episode ends at ``done``); ``evaluate`` on
    the stored controllers (which record Qube-100 and the modified reward) reproduces the
    iteration's evaluation returns."""
    out = tmp_path / "qube"
    tiny = ["--explore_episodes", "2", "--explore_horizon", "50", "--episodes", "1"]
    tiny += ["--initial_states", "2", *tiny_dynamics(2)]
    tiny += ["--max_iterations", "2", "--budget", "1400", *NO_REF]
    assert main(["mbrl-qube", *tiny, "--iterations", "2", "--quiet", "--out", str(out)]) == 0
    got = _metrics(out)
    hist = got["history"]
    steps = [100] + got["env_steps"]  # exploration: 2 x 50 (none ends in 50 small steps)
    for h, before, after in zip(hist, steps[:-1], steps[1:], strict=True):
        assert 1 <= h["new_steps"] == after - before <= 600
        assert "rejected" in h  # --reject_surprise 2.5, the Qube-100 default
        assert len(h["validated_since"]) == 2  # --keep_validated, the Qube-100 default
    ev = tmp_path / "ev"
    args = ["evaluate", "--policy", "tvlgc", str(out / "iter_2" / "controllers.npz")]
    assert main([*args, "--quiet", "--out", str(ev)]) == 0
    again = _metrics(ev)
    assert again["env_id"] == "Qube-100-v0" and again.get("reward") == "modified"
    np.testing.assert_allclose(again["returns"], hist[1]["eval_returns"], rtol=1e-5)


@pytest.mark.compiled
def test_mbrl_qube_500_with_a_short_plan_counts_its_steps_and_catches(tmp_path):
    """References: the loop's own accounting, as above, with 3 000-step episodes of 2 ms
    (at most 3 000 new steps an episode); the plan is ``--plan_horizon`` steps long while
    the episodes run the env's 3 000; the stored controllers carry the catch and
    ``evaluate`` on them reproduces the iteration's evaluation. It plans with the
    time-parallel I2C (``--time_parallel true``; the Qube-100 runs above plan sequentially),
    so the loop runs with either strategy."""
    out = tmp_path / "q500"
    tiny = ["--env", "Qube-500-v0", "--explore_episodes", "2", "--explore_horizon", "50"]
    tiny += ["--episodes", "1", "--initial_states", "2", *tiny_dynamics(2), "--max_iterations", "2"]
    tiny += ["--plan_horizon", "20", "--budget", "6100", "--iterations", "2", *NO_REF]
    tiny += ["--time_parallel", "true"]
    assert main(["mbrl-qube", *tiny, "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["config"]["time_parallel"] is True
    got = _metrics(out)
    hist = got["history"]
    assert got["solved_return"] == pytest.approx(0.9 * 2633.3)
    steps = [100] + got["env_steps"]
    for h, before, after in zip(hist, steps[:-1], steps[1:], strict=True):
        assert 1 <= h["new_steps"] == after - before <= 3000
        assert len(h["eval_returns_plan"]) == 2 and "catch_gain" in h
        assert "rejected" not in h  # Qube-500's default: --reject_surprise 0
    with np.load(out / "iter_2" / "controllers.npz") as npz:
        assert npz["K"].shape[1] == 20 and float(npz["catch_zone"]) == pytest.approx(0.35)
    ev = tmp_path / "ev"
    args = ["evaluate", "--policy", "tvlgc", str(out / "iter_2" / "controllers.npz")]
    assert main([*args, "--quiet", "--out", str(ev)]) == 0
    again = _metrics(ev)
    assert again["env_id"] == "Qube-500-v0" and again["horizon"] == 3000
    np.testing.assert_allclose(again["returns"], hist[1]["eval_returns_plan"], rtol=1e-5)


def test_shift_controller_against_numpy_indexing():
    """Reference: NumPy indexing ``a[:, min(t + s, T - 1)]``."""
    from jmbrl.control import TVLGC

    rng = np.random.default_rng(0)
    ctrl = TVLGC(
        *(jnp.asarray(rng.normal(size=s)) for s in ((2, 6, 1, 2), (2, 6, 1), (2, 6, 1, 1)))
    )
    got = shift_controller(ctrl, 4)
    idx = np.minimum(np.arange(6) + 4, 5)
    for a, b in zip(got[:3], ctrl[:3], strict=True):
        np.testing.assert_array_equal(a, np.asarray(b)[:, idx])


def _act4(env, ctrl, x):
    """``[N]`` controllers acting 4 steps in the true pendulum from ``x [N, n]``."""
    return jax.vmap(
        lambda c, xi: rollout_model(
            lambda k, s, u: env.dynamics(env.params, s, u),
            c.as_policy(),
            xi,
            jax.random.key(0),
            4,
            reward=partial(env.reward, env.params),
        )
    )(ctrl, x)


@pytest.mark.compiled
@pytest.mark.x64
def test_receding_horizon_equals_a_python_loop_of_plans_and_rollouts():
    """Reference: plain I2C solves and env roll-outs chained in Python: plan from x0, act 4
    steps, plan from the reached state warm-started from the shifted plan, act 4 steps."""
    p, problem = pendulum_problem()
    env = make("Pendulum-v0")
    config = I2CConfig(
        horizon=10, temperature=temperature.Constant(value=5.0), max_iterations=3, threshold=0.0
    )
    x0 = initial_states(p, jax.random.key(0), 2)
    got = make_receding_horizon(problem, config, env, 8, 4)(x0)
    solve = make_i2c(problem, config)

    act = partial(_act4, env)
    first = solve(x0)
    a = act(first.controller, x0)
    second = solve(a.states[:, -1], None, shift_controller(first.controller, 4))
    b = act(second.controller, a.states[:, -1])
    want = jnp.concatenate([a.states, b.states[:, 1:]], axis=1)
    np.testing.assert_allclose(got.trajectory.states, want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.returns, a.rewards.sum(1) + b.rewards.sum(1), rtol=1e-9)
    np.testing.assert_array_equal(
        got.iterations, np.stack([first.iterations, second.iterations], 1)
    )


@pytest.mark.compiled
@pytest.mark.x64
def test_receding_horizon_acts_with_the_previous_plan_where_a_plan_failed(monkeypatch):
    """Reference: the Python chain above, where the warm plan of state 1 is made to fail
    (``ok = False``, its controller NaN, as I2C leaves a plan whose covariance lost PD):
    state 1's second segment is the shifted first controller's, state 0's the new plan's;
    ``ok`` says which; no NaN reaches the env."""
    import jmbrl.control as control

    p, problem = pendulum_problem()
    env = make("Pendulum-v0")
    config = I2CConfig(
        horizon=10, temperature=temperature.Constant(value=5.0), max_iterations=3, threshold=0.0
    )
    x0 = initial_states(p, jax.random.key(0), 2)
    real = control.make_i2c

    def failing_make_i2c(problem, config):
        solve = real(problem, config)

        def broken(x, key=None, init=None):
            res = solve(x, key, init)
            if init is None:
                return res
            bad = jnp.asarray([False, True])
            nan = jax.tree.map(
                lambda a: jnp.where(bad.reshape((2,) + (1,) * (a.ndim - 1)), jnp.nan, a),
                res.controller,
            )
            return res._replace(controller=nan, ok=res.ok & ~bad)

        return broken

    monkeypatch.setattr(control, "make_i2c", failing_make_i2c)
    got = make_receding_horizon(problem, config, env, 8, 4)(x0)
    solve = real(problem, config)

    act = partial(_act4, env)
    first = solve(x0)
    a = act(first.controller, x0)
    shifted = shift_controller(first.controller, 4)
    second = solve(a.states[:, -1], None, shifted)
    chosen = jax.tree.map(lambda new, old: jnp.stack([new[0], old[1]]), second.controller, shifted)
    b = act(chosen, a.states[:, -1])
    want = jnp.concatenate([a.states, b.states[:, 1:]], axis=1)
    assert np.all(np.isfinite(got.trajectory.states))
    np.testing.assert_allclose(got.trajectory.states, want, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(
        got.ok, np.stack([first.ok, second.ok & ~np.array([0, 1], bool)], 1)
    )


def test_mbrl_qube_500_takes_its_own_defaults_unless_typed():
    """Reference: ``MBRLQubeConfig.ENV_DEFAULTS`` written out: ``--env Qube-500-v0`` changes
    the defaults it lists, a typed value wins, Qube-100 keeps the dataclass defaults."""
    from experiments.core import config_from_args, key_value
    from experiments.mbrl_qube import MBRLQubeConfig

    q100 = config_from_args(MBRLQubeConfig, [])
    q100_values = (q100.alpha, q100.plan_horizon, q100.budget, q100.dynamics.epochs)
    assert q100_values == (5.0, 0, 30_000, 100)
    q500 = config_from_args(MBRLQubeConfig, ["--env", "Qube-500-v0"])
    for key, value in MBRLQubeConfig.ENV_DEFAULTS["Qube-500-v0"].items():
        assert key_value(q500, key) == value, key  # a group's key too: dynamics.epochs
    assert q500.dynamics.hidden == q100.dynamics.hidden == 128  # the rest of the group stays
    args = ["--env", "Qube-500-v0", "--alpha", "2", "--dynamics.epochs", "7"]
    typed = config_from_args(MBRLQubeConfig, args)
    assert typed.alpha == 2.0 and typed.plan_horizon == 600 and typed.dynamics.epochs == 7


@pytest.mark.compiled
@pytest.mark.parametrize("acting", ["controllers", "policy"])
def test_a_three_iteration_loop_compiles_each_program_once(tmp_path, acting):
    """Reference: jax's count of compiled programs per stage (``<stage>_compiles`` of each
    row, :class:`jmbrl.utils.stages.Stages`). The data are sized so that every padded size
    stays in its bucket over the three iterations (1 300, 1 500 and 1 700 real rows: the
    row-wise programs' 2 048, the training set's 16 minibatches of 128, the evaluation split's
    256): iterations 2 and 3 then compile nothing, in any stage (with the policy acting,
    DAgger's roll-outs in the model included)."""
    sizes = ["--explore_episodes", "13", "--explore_horizon", "100", "--episodes", "1"]
    sizes += ["--initial_states", "2", *tiny_dynamics(2)]
    sizes += ["--budget", "100000", "--solved_cost", "1"]
    sizes += ["--max_iterations", "3", "--plan_margin", "0", *NO_REF, "--acting", acting]
    if acting == "policy":
        sizes += ["--plan_states", "2", "--eval_states", "2", "--dagger_rounds", "2"]
        sizes += ["--policy.epochs", "2", "--policy.hidden", "16", "--policy.layers", "1"]
        sizes += ["--policy.num_features", "16", "--dagger_buffer", "1000"]
    out = tmp_path / "run"
    args = ["mbrl-pendulum", *sizes, "--iterations", "3", "--quiet", "--out", str(out)]
    assert main(args) == 0
    rows = _metrics(out)["history"]
    assert [r["env_steps"] for r in rows] == [1500, 1700, 1900]
    stages = [k for k in rows[0] if k.endswith("_compiles")]
    assert {"fit_compiles", "plan_compiles", "act_compiles", "eval_compiles"} <= set(stages)
    assert sum(rows[0][k] for k in stages) > 0  # the first iteration compiles: counted at all
    for r in rows[1:]:
        assert {k: r[k] for k in stages} == {k: 0 for k in stages}, r["iteration"]


def test_reject_surprise_is_checked_before_the_run(tmp_path, capsys):
    """Reference: the rule's domain (0 off, else a ratio >= 1): a value outside it, NaN
    included, exits 2 naming the option, and no run directory is made."""
    for value in ("0.5", "nan"):
        out = tmp_path / "never"
        assert main(["mbrl-qube", "--reject_surprise", value, "--quiet", "--out", str(out)]) == 2
        assert "--reject_surprise" in capsys.readouterr().err
        assert not out.exists()
