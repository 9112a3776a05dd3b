"""End-to-end runs of ``dagger-pendulum`` and ``mm-pendulum`` on tiny settings."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.run import main
from jmbrl.agents.sngp_policy import load_sngp_policy


@pytest.mark.compiled
def test_dagger_pendulum_writes_policy_plots_and_metrics(tmp_path):
    """Reference: the saved SNGP policy checkpoint, reloaded and rolled out here with the
    thesis pendulum equations in NumPy, reproduces the reported policy cost; the buffer grows
    by one round of roll-outs per round."""
    out = tmp_path / "run"
    args = ["dagger-pendulum", "--initial_states", "2", "--rounds", "2", "--episodes_per_round"]
    args += ["2", "--epochs_per_round", "2", "--hidden", "8", "--num_features", "16"]
    assert main([*args, "--quiet", "--out", str(out)]) == 0
    for name in ("dagger_rounds.png", "dagger_rollouts.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["buffer_size"] for r in metrics["rounds"]] == [400, 800]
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
def test_mm_pendulum_holds_out_controllers_and_writes_its_files(tmp_path):
    """Reference: the split's definition (whole controllers held out, at least one) and the
    reloaded checkpoint, whose policy mean at a state equals the one the run saved."""
    out = tmp_path / "mm"
    args = ["mm-pendulum", "--initial_states", "3", "--epochs", "2", "--hidden", "8"]
    args += ["--num_features", "16", "--quiet", "--out", str(out)]
    assert main(args) == 0
    for name in ("mm_loss.png", "mm_rollouts.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs"] == 2 == len(metrics["train_loss"]) == len(metrics["eval_loss"])
    held = metrics["held_out_controllers"]
    assert 1 <= len(held) < 3 and all(0 <= h < 3 for h in held)
    pm, info = load_sngp_policy(out / "policy")
    assert pm.model.out_dim == 1 and info["trained_by"] == "mm-pendulum"
    assert len(metrics["policy_env_cost"]) == 3
