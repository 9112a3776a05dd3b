"""``mbrl-cartpole`` end to end on tiny settings.

References: the loop's own accounting re-derived (exploration plus one 50-step episode per
iteration); ``evaluate`` on the stored controllers of an iteration (the env's own roll-out,
the catch they acted with included) reproduces that iteration's evaluation cost; the
memory estimate sizes a 4-dimensional state.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import REGISTRY
from experiments.core import memory_estimate
from experiments.run import main
from tests.test_experiments_mbrl import tiny_dynamics

TINY = ["--explore_episodes", "1", "--explore_horizon", "20", "--initial_states", "2"]
TINY += tiny_dynamics(3)
TINY += ["--max_iterations", "3", "--budget", "120", "--iterations", "2", "--reference", "false"]


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


@pytest.mark.compiled
def test_mbrl_cartpole_counts_steps_and_stores_controllers(tmp_path):
    """The accounting (20 exploration steps, then 50 a iteration), the outputs, and the
    stored controllers of iteration 2 replayed by ``evaluate``."""
    out = tmp_path / "run"
    assert main(["mbrl-cartpole", *TINY, "--quiet", "--out", str(out)]) == 0
    got = _metrics(out)
    assert got["acting"] == "controllers"
    assert got["env_steps"] == [20 + 50, 20 + 100]
    assert got["solved"] is False  # 3 epochs, 3 I2C iterations: nothing swings up
    assert len(got["history"][1]["eval_costs"]) == 2
    for cost in got["history"][1]["eval_costs"]:
        assert 0.0 <= cost <= 50.0  # PILCO's cost is in [0, 1) a step
    for name in ("learning_curve.png", "model_vs_env.png", "loop_state/loop_state.json"):
        assert (out / name).is_file(), name
    ev = tmp_path / "ev"
    cmd = ["evaluate", "--policy", "tvlgc", str(out / "iter_2" / "controllers.npz")]
    assert main([*cmd, "--horizon", "50", "--quiet", "--out", str(ev)]) == 0
    np.testing.assert_allclose(
        -np.asarray(_metrics(ev)["returns"]), got["history"][1]["eval_costs"], rtol=1e-5
    )


def test_mbrl_cartpole_memory_estimate_sizes_its_four_states():
    """Reference: the estimate of the same settings with a 2-dimensional state (the
    pendulum's) is smaller: the cart-pole's own size is used, not the pendulum's."""
    config = REGISTRY["mbrl-cartpole"].config_cls()
    four = sum(t.bytes for t in memory_estimate("mbrl-cartpole", config))
    two = sum(
        t.bytes
        for t in memory_estimate("mbrl-cartpole", type("C", (type(config),), {"STATE_SIZE": 2})())
    )
    assert 0 < two < four < 1e9
