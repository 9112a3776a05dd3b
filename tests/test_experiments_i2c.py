"""End-to-end run of ``i2c-pendulum`` on a small setting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.run import DEFAULT_EXPERIMENT, main
from jmbrl.control import TVLGC


@pytest.mark.compiled
def test_i2c_pendulum_writes_plots_controllers_and_metrics(tmp_path):
    """Reference: the saved controllers rolled out here in NumPy on the thesis pendulum
    equations (docs/environments.md §2, written out below) give the reported env_cost; the files
    and metric shapes are as documented."""
    out = tmp_path / "run"
    args = ["i2c-pendulum", "--initial_states", "3", "--max_iterations", "4", "--threshold", "0"]
    assert main([*args, "--quiet", "--out", str(out)]) == 0
    for name in ("i2c_metrics.png", "i2c_rollouts.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("env_cost", "policy_cost", "posterior_cost", "iterations", "upright"):
        assert len(metrics[key]) == 3, key
    assert metrics["iterations"] == [4, 4, 4]
    assert metrics["compile_s"] > 0 and metrics["run_s"] > 0 and metrics["per_iteration_s"] > 0
    assert len(metrics["history"]["alpha"]) == 4
    with np.load(out / "controllers.npz") as npz:
        saved = dict(npz)
    for i in range(3):
        ctrl = TVLGC(*(saved[k][i] for k in ("K", "k", "cov", "low", "high")))
        x, cost = saved["x0"][i].astype(float), 0.0
        for t in range(200):
            u = np.clip(ctrl.K[t] @ x + ctrl.k[t], -2.0, 2.0)
            cost += (np.cos(x[0]) - 1) ** 2 + 0.01 * x[1] ** 2 + 0.01 * u[0] ** 2
            thd = x[1] + 0.05 * (1.5 * 9.80665 * np.sin(x[0]) - 0.01 * x[1] + 3.0 * u[0])
            x = np.array([x[0] + 0.05 * thd, thd])
        np.testing.assert_allclose(cost, metrics["env_cost"][i], rtol=2e-3)


def test_i2c_pendulum_is_the_default_experiment():
    """Reference: the issue's requirement (``make run`` runs i2c-pendulum)."""
    assert DEFAULT_EXPERIMENT == "i2c-pendulum"


@pytest.mark.compiled
def test_a_plan_that_does_nothing_is_not_converged_and_is_warned_about(tmp_path, capsys):
    """Reference: the initial controller (actions of 1e-3), whose policy cost the plan keeps
    when the temperature is 1e-30: the states stop by the threshold without moving, so none
    is converged, the metrics report a cost change of about 0 beside it, and the log warns
    naming --alpha."""
    out = tmp_path / "idle"
    args = ["i2c-pendulum", "--initial_states", "2", "--alpha", "1e-30", "--out", str(out)]
    assert main(args) == 0
    log = capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["converged"] == [False, False] and metrics["plan_moved"] == [False, False]
    assert metrics["did_nothing"] == 2 and max(metrics["iterations"]) < 100
    np.testing.assert_allclose(metrics["cost_change"], 0.0, atol=0.01)
    assert max(metrics["plan_max_action"]) < 2e-3
    assert "converged 0/2" in log
    assert "warning: the plan did nothing for initial states [0, 1]" in log
    assert "raise --alpha (now 1e-30" in log


@pytest.mark.compiled
def test_a_temperature_that_breaks_the_covariances_fails_in_one_line(tmp_path, capsys):
    """Reference: I2C's own flag (``ok`` False: a covariance lost positive definiteness at
    alpha = 1e30): exit code 1, one line naming --alpha, ``failed.json``."""
    out = tmp_path / "hot"
    args = ["i2c-pendulum", "--initial_states", "2", "--alpha", "1e30", "--max_iterations", "3"]
    assert main([*args, "--quiet", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "not positive definite" in err and "lower --alpha (now 1e+30" in err, err
    assert json.loads((out / "failed.json").read_text())["type"] == "FloatingPointError"
