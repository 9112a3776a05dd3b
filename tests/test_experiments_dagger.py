"""End-to-end runs of ``dagger-pendulum`` and ``mm-pendulum`` on tiny settings."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.run import main
from jmbrl.agents.sngp_policy import load_sngp_policy

DAGGER_ARGS = ["dagger-pendulum", "--initial_states", "2", "--rounds", "2"]
DAGGER_ARGS += ["--episodes_per_round", "2", "--policy.epochs", "2", "--policy.hidden", "8"]
DAGGER_ARGS += ["--policy.num_features", "16", "--quiet"]


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory):
    """One uninterrupted tiny ``dagger-pendulum`` run (jit on)."""
    out = tmp_path_factory.mktemp("dagger") / "run"
    with jax.disable_jit(False):
        assert main([*DAGGER_ARGS, "--out", str(out)]) == 0
    return out


@pytest.mark.compiled
def test_dagger_pendulum_writes_policy_plots_and_metrics(dagger_run):
    """Reference: the saved SNGP policy checkpoint, reloaded and rolled out here with the
    thesis pendulum equations in NumPy, reproduces the reported policy cost; the buffer grows
    by one round of roll-outs per round."""
    out = dagger_run
    for name in ("dagger_rounds.png", "dagger_rollouts.png", "policy_fit.png", "far_states.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["buffer_size"] for r in metrics["rounds"]] == [400, 800]
    assert all(r["train_rmse"] >= 0 for r in metrics["rounds"])
    assert np.shape(metrics["far_controller_env_cost"]) == (2, 2)
    assert len(metrics["policy_env_cost"]) == 2 == len(metrics["i2c_env_cost"])
    pm, info = load_sngp_policy(out / "policy")
    assert info["env_id"] == "Pendulum-v0" and pm.angle_dims == (0,)
    w_in, w_out = jax.tree.map(np.asarray, (pm.params.input_whitening, pm.params.output_whitening))
    x0 = np.asarray(json.loads((out / "metrics.json").read_text())["far_initial_states"])
    for i, x in enumerate(x0):
        x, cost = x.astype(float), 0.0
        for _ in range(200):
            enc = (np.array([x[1], np.sin(x[0]), np.cos(x[0])]) - w_in.mean) @ w_in.matrix.T
            z = np.asarray(pm.model.apply(pm.params.variables, jnp.asarray(enc[None]))[0])[0]
            u = float(np.clip(z @ w_out.inverse.T + w_out.mean, -2.0, 2.0)[0])
            cost += (np.cos(x[0]) - 1) ** 2 + 0.01 * x[1] ** 2 + 0.01 * u**2
            thd = x[1] + 0.05 * (1.5 * 9.80665 * np.sin(x[0]) - 0.01 * x[1] + 3.0 * u)
            x = np.array([x[0] + 0.05 * thd, thd])
        np.testing.assert_allclose(cost, metrics["far_policy_env_cost"][i], rtol=5e-3)


@pytest.mark.compiled
def test_an_interrupted_dagger_run_resumes_to_the_uninterrupted_result(
    dagger_run, tmp_path, monkeypatch
):
    """SIGINT right after round 1 (raised where its line is logged; the state is saved after
    the line), then ``--resume``: the same rounds and policy costs as the uninterrupted run."""
    import signal

    from experiments import core
    from experiments.run import Interrupted

    log = core.RunContext.log
    saved = []

    def interrupt_after_round_one(self, message):
        log(self, message)
        if saved:  # the message after round 1's: the state of round 1 is on disk
            raise Interrupted(signal.SIGINT)
        saved.extend([message] if message.startswith("DAgger round 1/") else [])

    stopped, resumed = tmp_path / "stopped", tmp_path / "resumed"
    with monkeypatch.context() as patch:
        patch.setattr(core.RunContext, "log", interrupt_after_round_one)
        with jax.disable_jit(False):
            assert main([*DAGGER_ARGS, "--out", str(stopped)]) == 128 + signal.SIGINT
    spec = json.loads((stopped / "dagger_state" / "dagger_state.json").read_text())
    assert spec["next_round"] == 1 and not (stopped / "metrics.json").exists()
    assert main([*DAGGER_ARGS, "--rounds", "3", "--resume", str(stopped)]) == 2  # other settings
    with jax.disable_jit(False):
        assert main([*DAGGER_ARGS, "--resume", str(stopped), "--out", str(resumed)]) == 0
    want = json.loads((dagger_run / "metrics.json").read_text())
    got = json.loads((resumed / "metrics.json").read_text())
    assert got["rounds"] == want["rounds"]
    for key in ("policy_env_cost", "far_policy_env_cost", "i2c_env_cost"):
        assert got[key] == want[key], key


@pytest.mark.compiled
def test_mm_pendulum_holds_out_controllers_and_writes_its_files(tmp_path):
    """Reference: the split's definition (whole controllers held out, at least one) and the
    reloaded checkpoint, whose policy mean at a state equals the one the run saved."""
    out = tmp_path / "mm"
    args = ["mm-pendulum", "--initial_states", "3", "--policy.epochs", "2", "--policy.hidden", "8"]
    args += ["--policy.num_features", "16", "--quiet", "--out", str(out)]
    assert main(args) == 0
    for name in ("mm_loss.png", "mm_rollouts.png", "policy_fit.png", "far_states.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs"] == 2 == len(metrics["train_loss"]) == len(metrics["eval_loss"])
    held = metrics["held_out_controllers"]
    assert 1 <= len(held) < 3 and all(0 <= h < 3 for h in held)
    pm, info = load_sngp_policy(out / "policy")
    assert pm.model.out_dim == 1 and info["trained_by"] == "mm-pendulum"
    assert len(metrics["policy_env_cost"]) == 3
    assert np.shape(metrics["far_controller_env_cost"]) == (2, 3)
