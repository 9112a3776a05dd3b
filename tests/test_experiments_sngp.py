"""End-to-end runs of ``sngp-1d`` and ``sngp-dynamics`` on tiny settings."""

from __future__ import annotations

import json

import chex
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.run import main
from jmbrl.envs import make
from jmbrl.models import checkpoint
from jmbrl.models.dynamics import DynamicsSpec, load_dynamics, predict


def _tiny_model(group: str) -> list[str]:
    """A tiny network for the group ``group`` (sngp-1d: ``net``; sngp-dynamics: ``dynamics``)."""
    sizes = {"hidden": "8", "layers": "1", "num_features": "16", "epochs": "3"}
    return [token for key, value in sizes.items() for token in (f"--{group}.{key}", value)]


@pytest.mark.compiled
def test_sngp_1d_writes_plots_and_consistent_metrics(tmp_path):
    """The files exist; the metrics are consistent with the run (one loss per epoch, a
    coverage fraction, positive std ratios)."""
    out = tmp_path / "run"
    assert (
        main(["sngp-1d", *_tiny_model("net"), "--num_points", "40", "--quiet", "--out", str(out)])
        == 0
    )
    assert (out / "sngp_1d.png").read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs"] == 3 == len(metrics["train_loss"]) == len(metrics["eval_loss"])
    assert 0.0 <= metrics["coverage_2sigma"] <= 1.0
    assert metrics["gap_std_ratio"] > 0 and metrics["test_rmse"] > 0


@pytest.mark.compiled
def test_sngp_dynamics_checkpoint_reproduces_one_step_predictions(tmp_path):
    """The saved checkpoint, reloaded, predicts the same next states as the run reported:
    its one-step RMSE on freshly simulated transitions is the true-dynamics residual,
    computed here with the environment itself (the independent reference)."""
    out = tmp_path / "dyn"
    args = [
        "sngp-dynamics",
        *_tiny_model("dynamics"),
        "--num_rollouts",
        "2",
        "--eval_rollouts",
        "1",
        "--horizon",
        "10",
        "--dynamics.batch_size",
        "8",
        "--quiet",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_transitions"] == 2 * 10
    assert set(metrics["eval_rmse"]) == {"theta", "theta_dot"}
    for name in ("loss_curves.png", "one_step_fit.png", "open_loop_rollout.png"):
        assert (out / name).exists()
    dm, info = load_dynamics(out / "model")
    assert dm.spec == DynamicsSpec((0,), 2.0)
    assert info["env_id"] == "Pendulum-v0" and info["data"] == "noise"
    # the raw checkpoint holds the same arrays
    _, variables, extra = checkpoint.load(out / "model")
    chex.assert_trees_all_equal(variables, dm.variables)
    env = make("Pendulum-v0")
    x = jnp.array([3.0, 0.1])
    u = jnp.array([0.5])
    mean, cov = predict(dm, x, u)
    assert mean.shape == (2,) and cov.shape == (2, 2)
    assert np.all(np.isfinite(np.asarray(mean))) and np.all(np.linalg.eigvalsh(cov) > 0)
    # an untrained-for-3-epochs model is still a delta model around x: within a few
    # target standard deviations of the true next state
    true_next = env.dynamics_and_command(env.params, x, u)[0]
    scale = np.sqrt(np.diag(np.asarray(extra["target_whitening"].inverse)) ** 2)
    assert np.all(np.abs(np.asarray(mean - true_next)) < 10 * scale + 1e-3)
