"""I2C on a learned model: the library path and ``i2c-pendulum --dynamics sngp`` end to end.

References: I2C on the true dynamics (a "model" that wraps them with zero covariance must give
the same controllers); the true environment's own roll-out of the saved controllers; the
CLI contract (bad input exits with code 2 and names the problem, before any work).
"""

from __future__ import annotations

import dataclasses
import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.pendulum_common import initial_states, pendulum_problem
from experiments.run import main
from jmbrl.control import TVLGC, I2CConfig, make_i2c, temperature
from jmbrl.envs import make, pendulum
from jmbrl.inference import Gaussian
from jmbrl.models import SNGP
from jmbrl.models.dynamics import DynamicsModel, DynamicsSpec, encode_inputs, save_dynamics
from jmbrl.models.transforms import fit_whitening


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


@pytest.mark.x64
@pytest.mark.slow
def test_i2c_on_a_zero_covariance_model_of_the_true_dynamics_equals_true_i2c():
    """Reference: I2C on the true pendulum dynamics. A stochastic "model" returning
    ``Gaussian(f(x, u), 0)`` adds nothing to the propagation, so the controllers, posterior
    and costs are the same."""
    p, problem = pendulum_problem()
    f = partial(pendulum.dynamics, p)
    model = dataclasses.replace(
        problem, dynamics=lambda x, u: Gaussian(f(x, u), jnp.zeros((2, 2), x.dtype))
    )
    config = I2CConfig(
        horizon=12, temperature=temperature.Constant(value=5.0), max_iterations=2, threshold=0.0
    )
    x0 = initial_states(p, jax.random.key(0), 2)
    want = make_i2c(problem, config)(x0)
    got = make_i2c(model, config)(x0)
    for a, b in zip(jax.tree.leaves(got.controller), jax.tree.leaves(want.controller), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.metrics.policy_cost, want.metrics.policy_cost, rtol=1e-9)


def _sngp_dynamics(tmp_path, *extra):
    out = tmp_path / "dyn"
    args = ["sngp-dynamics", "--num_rollouts", "40", "--horizon", "50", "--eval_rollouts", "2"]
    args += ["--dynamics.layers", "2", "--dynamics.hidden", "32"]
    args += ["--dynamics.num_features", "64", "--dynamics.epochs", "40"]
    args += ["--dynamics.batch_size", "256", *extra, "--quiet", "--out", str(out)]
    assert main(args) == 0
    return out


@pytest.mark.compiled
def test_i2c_pendulum_on_an_sngp_model_converges_and_reports_both_costs(tmp_path):
    """I2C on an SNGP fitted to true-dynamics data (smooth noise, no planner) converges for
    every state. References: the saved controllers rolled out here in the true environment
    (its own ``rollout`` of brax steps) give the reported ``env_cost``; the comparison run on
    the true dynamics reports the same cost as a plain ``i2c-pendulum`` run."""
    dyn = _sngp_dynamics(tmp_path)
    out = tmp_path / "i2c"
    args = ["i2c-pendulum", "--dynamics", "sngp", "--model", str(dyn / "model")]
    args += ["--initial_states", "3", "--quiet", "--out", str(out)]
    assert main(args) == 0
    got = _metrics(out)
    for key in ("env_cost", "model_cost", "true_dynamics_env_cost", "converged", "upright"):
        assert len(got[key]) == 3, key
    assert all(got["converged"]), got["iterations"]
    assert (out / "model_vs_env.png").read_bytes()[:4] == b"\x89PNG"
    env = make("Pendulum-v0")
    with np.load(out / "controllers.npz") as npz:
        saved = dict(npz)
    assert saved["K"].shape[1] == 240  # planned 40 steps past the 200-step episode
    for i in range(3):
        ctrl = TVLGC(*(jnp.asarray(saved[k][i]) for k in ("K", "k", "cov", "low", "high")))
        x0 = jnp.asarray(saved["x0"][i])
        start = env.reset(jax.random.key(0))
        start = start.replace(pipeline_state=x0, obs=env.observe(env.params, x0))
        # a Python loop over the env's own step, the controller acting on the state
        state, cost = start, 0.0
        for t in range(200):
            state = env.step(state, ctrl.mean(t, state.pipeline_state))
            cost -= float(state.reward)
        np.testing.assert_allclose(cost, got["env_cost"][i], rtol=1e-4)
    ref = tmp_path / "ref"
    args = ["i2c-pendulum", "--initial_states", "3", "--horizon", "240", "--quiet"]
    assert main([*args, "--out", str(ref)]) == 0
    np.testing.assert_allclose(got["true_dynamics_env_cost"], _metrics(ref)["env_cost"], rtol=1e-5)


@pytest.mark.slow
def test_model_based_cli_rejects_bad_input_with_exit_code_2(tmp_path, capsys):
    """Reference: the CLI contract. Each bad input exits with 2 and a message naming it,
    and the files already saved are untouched."""
    qube_dyn = tmp_path / "qube"  # an (untrained) Qube model checkpoint, as save_dynamics writes
    env = make("Qube-100-v0")
    spec = DynamicsSpec(env.angle_dims, env.action_bound)
    x = jax.random.normal(jax.random.key(0), (20, 4))
    u = jax.random.uniform(jax.random.key(1), (20, 1), minval=-5.0, maxval=5.0)
    z = encode_inputs(spec, x, u)
    model = SNGP(out_dim=4, hidden=(8,), num_features=8)
    dm = DynamicsModel(
        model,
        model.init(jax.random.key(2), z),
        spec,
        fit_whitening(z, "zca"),
        fit_whitening(x, "standard"),
    )
    save_dynamics(qube_dyn / "model", dm, env_id="Qube-100-v0")
    before = {p: p.read_bytes() for p in qube_dyn.rglob("*") if p.is_file()}
    ctrl = tmp_path / "ctrl"  # pendulum controllers, as i2c-pendulum writes them
    ctrl.mkdir()
    shapes = {"K": (2, 5, 1, 2), "k": (2, 5, 1), "cov": (2, 5, 1, 1), "x0": (2, 2)}
    arrays = {name: np.zeros(shape) for name, shape in shapes.items()}
    np.savez(ctrl / "controllers.npz", **arrays, env_id=np.asarray("Pendulum-v0"))
    cases = [
        (["i2c-pendulum", "--dynamics", "sngp", "--model", str(qube_dyn / "model")], "4-dim"),
        (["i2c-pendulum", "--dynamics", "sngp"], "needs --model"),
        (
            ["i2c-pendulum", "--dynamics", "sngp", "--model", str(tmp_path / "none")],
            "no checkpoint",
        ),
        (["i2c-pendulum", "--alpha", "0"], "--alpha"),
        (["sngp-dynamics", "--dither_std", "-1"], "--dither_std"),
        (["sngp-dynamics", "--data", "policy"], "--policy"),
        (
            [
                "sngp-dynamics",
                "--env",
                "qube",
                "--starts",
                "env",
                "--data",
                "policy",
                "--policy_kind",
                "tvlgc",
                "--policy",
                str(ctrl / "controllers.npz"),
            ],
            "Pendulum-v0",
        ),
        (
            [
                "evaluate",
                "--policy",
                "tvlgc",
                str(ctrl / "controllers.npz"),
                "--env",
                "Qube-100-v0",
            ],
            "Pendulum-v0",
        ),
    ]
    for i, (case, message) in enumerate(cases):
        code = main([*case, "--quiet", "--out", str(tmp_path / f"bad{i}")])
        err = capsys.readouterr().err
        assert code == 2, case
        assert message in err, (case, err)
    after = {p: p.read_bytes() for p in qube_dyn.rglob("*") if p.is_file()}
    assert after == before
