"""``sngp-1d`` and ``sngp-dynamics``: the SNGP model on a 1-D regression and on env dynamics.

``sngp-1d`` — noisy ``sin(2x)`` on ``[-3, -1] u [1, 3]``: the predictive mean and the +-2 sigma
band, which widens in the gap and away from the data (distance awareness). Metrics:
``test_rmse``, ``coverage_2sigma`` (held-out points inside +-2 sigma), ``gap_std_ratio``.

``sngp-dynamics`` — roll-outs of the pendulum or the Qube train a delta-state SNGP with
whitened inputs and targets. Data (``--data``): ``noise`` (default; smooth AR(1) random
actions, no planner and no hand-written controller), ``random`` (uniform actions), ``policy``
(a stored ``sngp``/``sac``/``tvlgc``/``mixture`` policy plus white dither, the thesis's two
regimes of §5.2.1), ``dithered`` / ``swing-up`` (the hand-written energy pump with or without
dither). Starts (``--starts``): the env's reset or, for the pendulum's noise and random data,
spread over angle and velocity. The pendulum's defaults (100 x 50 steps, 2 x 64, 128
features, 100 epochs, batch 256) are the ones I2C on the model works with (BENCHMARKS.md);
the Qube's are the thesis's; plots of the symlog loss curves (thesis Fig. 4.1/5.2), the one-step fit
on an evaluation episode and the open-loop roll-out of the model against the environment
from the same actions (Fig. 4.2/4.3/5.3). The model is saved in ``model/`` (a checkpoint
:func:`jmbrl.models.dynamics.load_dynamics` reads; ``evaluate --dynamics sngp PATH`` uses it).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import numpy as np

from experiments.core import (
    ConfigError,
    FitOptions,
    RunContext,
    check_finite,
    group,
    option,
    register,
    renamed_group_keys,
)
from experiments.figures import Column, fit_figure, loss_figure, state_names

__all__ = ["SNGP1DConfig", "SNGPDynamicsConfig"]


def _make_model(kind: str, out_dim: int, hidden: tuple[int, ...], num_features: int):
    from jmbrl.models import SNGP, MLPRegressor, NeuralLinear

    if kind == "sngp":
        return SNGP(out_dim=out_dim, hidden=hidden, num_features=num_features)
    if kind == "neural-linear":
        return NeuralLinear(out_dim=out_dim, hidden=hidden)
    return MLPRegressor(out_dim=out_dim, hidden=hidden)


#: the flat keys the groups replaced (an old spelling exits 2 naming the new one)
_NET_KEYS = ("hidden", "layers", "num_features", "epochs")


# ------------------------------------------------------------------------------------ 1-D
@dataclasses.dataclass(frozen=True)
class SNGP1DConfig:
    """Settings of ``sngp-1d``."""

    seed: int = option(0, "PRNG seed (data, init, shuffles)")
    num_points: int = option(200, "training points")
    noise_std: float = option(0.1, "observation noise std")
    model: Literal["sngp", "neural-linear", "mlp"] = option("sngp", "model family")
    net: FitOptions = group(
        FitOptions(
            hidden=64, layers=2, num_features=128, epochs=400, batch_size=100, learning_rate=3e-3
        ),
        "the network (--model) and its fit",
    )

    RENAMED = renamed_group_keys("net", (*_NET_KEYS, "learning_rate"))

    def validate(self) -> None:
        if self.num_points < 10:
            raise ValueError(f"--num_points must be >= 10, got {self.num_points}")
        if self.noise_std <= 0:
            raise ValueError(f"--noise_std must be > 0, got {self.noise_std}")


def _gap_data(rng: np.random.Generator, n: int, noise_std: float):
    x = np.where(rng.random(n) < 0.5, rng.uniform(-3, -1, n), rng.uniform(1, 3, n))[:, None]
    return x, np.sin(2.0 * x) + noise_std * rng.normal(size=x.shape)


@register("sngp-1d", SNGP1DConfig, "SNGP on noisy 1-D data with a gap: mean and +-2 sigma band")
def run_1d(config: SNGP1DConfig, ctx: RunContext) -> dict:
    import jax
    import jax.numpy as jnp
    import matplotlib.pyplot as plt

    from jmbrl.models.train import fit

    rng = np.random.default_rng(config.seed)
    x, y = _gap_data(rng, config.num_points, config.noise_std)
    x_test, y_test = _gap_data(rng, 1000, config.noise_std)
    net = config.net
    model = _make_model(config.model, 1, net.widths, net.num_features)
    # the batch is capped at the training set (TrainConfig)
    train_config = net.train_config(log_every=max(1, net.epochs // 5))
    ctx.log(f"training {config.model} on {config.num_points} points for <= {net.epochs} epochs")
    result = fit(model, x, y, train_config, jax.random.key(config.seed), log=ctx.log)
    predict = jax.jit(lambda v, q: model.apply(v, q))
    mean_t, cov_t = predict(result.variables, jnp.asarray(x_test, jnp.float32))
    mean_t, std_t = np.asarray(mean_t[:, 0]), np.sqrt(np.asarray(cov_t[:, 0, 0]))
    check_finite("predictions", mean_t)
    grid = np.linspace(-6, 6, 400)[:, None]
    mean_g, cov_g = predict(result.variables, jnp.asarray(grid, jnp.float32))
    mean_g, std_g = np.asarray(mean_g[:, 0]), np.sqrt(np.asarray(cov_g[:, 0, 0]))
    in_gap = np.abs(grid[:, 0]) < 0.8
    on_data = (np.abs(grid[:, 0]) > 1) & (np.abs(grid[:, 0]) < 3)
    metrics = {
        "test_rmse": float(np.sqrt(np.mean((mean_t - y_test[:, 0]) ** 2))),
        "coverage_2sigma": float(np.mean(np.abs(mean_t - y_test[:, 0]) <= 2 * std_t)),
        "gap_std_ratio": float(std_g[in_gap].mean() / std_g[on_data].mean()),
        "far_std_ratio": float(std_g[np.abs(grid[:, 0]) > 5].mean() / std_g[on_data].mean()),
        "noise_std": config.noise_std,
        "train_loss": result.train_loss,
        "eval_loss": result.eval_loss,
        "epochs": result.epochs,
        "train_s": result.train_s,
    }
    ctx.log(
        f"test RMSE {metrics['test_rmse']:.3f} (noise {config.noise_std}), ±2σ coverage "
        f"{metrics['coverage_2sigma']:.1%}, gap/data std {metrics['gap_std_ratio']:.2f}"
    )
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.fill_between(
        grid[:, 0], mean_g - 2 * std_g, mean_g + 2 * std_g, alpha=0.25, label=r"$\pm 2\sigma$"
    )
    ax.plot(grid[:, 0], mean_g, label="predictive mean")
    ax.plot(grid[:, 0], np.sin(2 * grid[:, 0]), "k--", lw=0.8, label="sin(2x)")
    ax.scatter(x[:, 0], y[:, 0], s=6, c="k", alpha=0.5, label="training data")
    ax.set(xlabel="x", ylabel="y", title=f"{config.model}: distance-aware uncertainty")
    ax.set_ylim(-3, 3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    ctx.save_figure(fig, "sngp_1d.png")
    ctx.save_figure(loss_figure(result.train_loss, result.eval_loss), "loss_curves.png")
    return metrics


# ---------------------------------------------------------------------------- dynamics
@dataclasses.dataclass(frozen=True)
class SNGPDynamicsConfig:
    """Settings of ``sngp-dynamics``."""

    seed: int = option(0, "PRNG seed")
    env: Literal["Pendulum-v0", "Qube-500-v0"] = option(
        "Pendulum-v0", "environment id: the thesis pendulum or the thesis's Qube"
    )
    data: Literal["noise", "random", "policy", "dithered", "swing-up"] = option(
        "noise",
        "roll-out policy: smooth random actions, uniform random actions, a stored policy "
        "(--policy PATH) + dither, the hand-written swing-up + dither, the swing-up alone",
    )
    starts: Literal["auto", "env", "spread"] = option(
        "auto",
        "initial states: the env's reset, or spread over angle and velocity (auto: spread for "
        "the pendulum's noise/random data, else the env's)",
    )
    noise_std: float = option(2.0, "--data noise: std of the smooth actions (then clipped)")
    noise_correlation: float = option(0.9, "--data noise: AR(1) correlation of the actions")
    policy: str = option("", "--data policy: the stored policy (a directory, or .npz)")
    policy_kind: Literal["sngp", "sac", "tvlgc", "mixture"] = option(
        "sngp", "--data policy: the kind of the stored policy"
    )
    num_rollouts: int = option(0, "training roll-outs (0: pendulum 100, Qube 50 as the thesis)")
    eval_rollouts: int = option(12, "evaluation roll-outs (thesis: 12)")
    horizon: int = option(0, "steps per roll-out (0: pendulum 50, Qube the env's horizon)")
    dither_std: float = option(0.5, "std of the Gaussian action dither (action units)")
    model: Literal["sngp", "neural-linear", "mlp"] = option("sngp", "model family")
    dynamics: FitOptions = group(
        FitOptions(layers=0, hidden=0, num_features=0, epochs=0, batch_size=0, stop_loss=-10.0),
        "the dynamics model (--model) and its fit, a 0 the env's default (layers 2; hidden: "
        "pendulum 64, Qube 128; num_features 128, 256; epochs 100, 300; batch_size 256, 2000; "
        "the thesis used 5 layers for the pendulum)",
    )

    RENAMED = renamed_group_keys(
        "dynamics", (*_NET_KEYS, "batch_size", "learning_rate", "stop_loss")
    )

    def resolved(self) -> SNGPDynamicsConfig:
        """The config with every automatic (0 / auto) value replaced by the env's default:
        for the pendulum the settings that make I2C on the model work (BENCHMARKS.md, "I2C on
        a learned model"), for the Qube the thesis's."""
        pend = self.env == "Pendulum-v0"
        auto = {"num_rollouts": 100 if pend else 50, "horizon": 50 if pend else 0}
        changes = {k: v for k, v in auto.items() if getattr(self, k) == 0}
        net_auto = {
            "layers": 2,
            "hidden": 64 if pend else 128,
            "num_features": 128 if pend else 256,
            "epochs": 100 if pend else 300,
            "batch_size": 256 if pend else 2000,
        }
        net = {k: v for k, v in net_auto.items() if getattr(self.dynamics, k) == 0}
        changes["dynamics"] = dataclasses.replace(self.dynamics, **net)
        if self.starts == "auto":
            spread = pend and self.data in ("noise", "random")
            changes["starts"] = "spread" if spread else "env"
        return dataclasses.replace(self, **changes)

    def validate(self) -> None:
        if self.eval_rollouts < 1:
            raise ValueError(f"--eval_rollouts must be >= 1, got {self.eval_rollouts}")
        for key in ("num_rollouts", "horizon"):
            if getattr(self, key) < 0:
                raise ValueError(f"--{key} must be >= 0 (0: the env's default)")
        for key in ("layers", "hidden", "num_features", "epochs", "batch_size"):
            if getattr(self.dynamics, key) < 0:
                raise ValueError(f"--dynamics.{key} must be >= 0 (0: the env's default)")
        if self.dither_std < 0:
            raise ValueError(f"--dither_std must be >= 0, got {self.dither_std}")
        if self.noise_std <= 0:
            raise ValueError(f"--noise_std must be > 0, got {self.noise_std}")
        if not 0 <= self.noise_correlation < 1:
            raise ValueError(f"--noise_correlation must be in [0, 1), got {self.noise_correlation}")
        if (self.data == "policy") != bool(self.policy):
            raise ValueError("--data policy and --policy PATH go together")
        if self.starts == "spread" and self.env != "Pendulum-v0":
            raise ValueError("--starts spread is defined for the pendulum only")


def _data_policy(config: SNGPDynamicsConfig, env, env_id: str):
    """``(state policy or PerState, fixed x0 or None, dither (std, correlation), label)``."""
    from jmbrl.envs import zero_policy
    from jmbrl.loop import from_observation, uniform

    if config.data == "noise":
        return (
            zero_policy(env.action_size),
            None,
            (config.noise_std, config.noise_correlation),
            "smooth noise",
        )
    if config.data == "random":
        return uniform(env), None, (0.0, 0.0), "uniform random actions"
    if config.data == "policy":
        from experiments.core import load_policy_spec

        spec = load_policy_spec(config.policy_kind, config.policy, env_id)
        if spec.env_id not in (None, env_id):
            raise ConfigError(
                f"the policy at {config.policy} is for {spec.env_id}, the data env is {env_id}"
            )
        return spec.as_loop_policy(), spec.x0, (config.dither_std, 0.0), f"{spec.label} + dither"
    policy = from_observation(env, lambda k, obs, t: env.demo_policy(obs))
    std = config.dither_std if config.data == "dithered" else 0.0
    return policy, None, (std, 0.0), config.data


def _collect(config, env, env_id: str, key, num: int, horizon: int):
    import jax

    from jmbrl.loop import PerState, collect

    policy, fixed_x0, (std, corr), label = _data_policy(config, env, env_id)
    k_x0, k_roll = jax.random.split(key)
    x0 = None
    if fixed_x0 is not None:  # controllers, each from its own initial state: cycle them
        rows = np.arange(num) % fixed_x0.shape[0]
        x0 = fixed_x0[rows]
        policy = policy.take(rows)
    elif config.starts == "spread":
        x0 = env.explore_states(k_x0, num)
    if isinstance(policy, PerState) and x0 is None:
        raise ConfigError("a per-state policy needs its initial states")
    _, traj = collect(
        env, policy, k_roll, num, horizon, x0=x0, dither_std=std, dither_correlation=corr
    )
    return jax.tree.map(np.asarray, traj), label


def _transitions(train):
    """The roll-outs ``train`` as flat transitions ``(x [M, n], u [M, m], x_next [M, n])``."""
    n = train.states.shape[-1]
    xs = train.states[:, :-1].reshape(-1, n)
    us = train.actions.reshape(-1, train.actions.shape[-1])
    xs_next = train.states[:, 1:].reshape(-1, n)
    return xs, us, xs_next


def _train_model(config: SNGPDynamicsConfig, env, transitions, key, ctx: RunContext):
    """Fit the delta-state model on ``transitions``: ``(DynamicsModel, TrainResult)``."""
    from jmbrl.models.dynamics import DynamicsSpec, fit_dynamics

    xs, us, xs_next = transitions
    spec = DynamicsSpec(angle_dims=env.angle_dims, action_bound=float(env.action_bound))
    net = config.dynamics
    model = _make_model(config.model, xs.shape[-1], net.widths, net.num_features)
    train_config = net.train_config(log_every=max(1, net.epochs // 10))
    ctx.log(f"training {config.model} ({net.describe()}) on {xs.shape[0]} transitions")
    return fit_dynamics(model, spec, xs, us, xs_next, train_config, key, log=ctx.log)


class _ModelFit(NamedTuple):
    """The model on the evaluation roll-outs: one-step predictions and the open-loop replay of
    their actions from their initial states (each ``[E, T, n]``), with the RMSE per state
    dimension."""

    one_step_mean: np.ndarray
    one_step_std: np.ndarray
    one_step_rmse: np.ndarray
    coverage: float  # share of the one-step errors inside ±2σ
    open_loop_mean: np.ndarray
    open_loop_std: np.ndarray
    open_loop_rmse: np.ndarray


def _evaluate_fit(dm, evals) -> _ModelFit:
    """One-step predictions and the open-loop replay of the evaluation roll-outs ``evals``."""
    import jax
    import jax.numpy as jnp

    from jmbrl.loop.mbrl import state_error
    from jmbrl.models.dynamics import predict, replay_actions

    angle_dims = dm.spec.angle_dims
    one_step = jax.jit(jax.vmap(jax.vmap(lambda x, u: predict(dm, x, u))))
    ex, eu = jnp.asarray(evals.states[:, :-1]), jnp.asarray(evals.actions)
    mean1, cov1 = one_step(ex, eu)
    mean1, std1 = np.asarray(mean1), np.sqrt(np.asarray(jnp.diagonal(cov1, axis1=-2, axis2=-1)))
    check_finite("one-step predictions", mean1)
    err1 = state_error(mean1, evals.states[:, 1:], angle_dims)
    eval_rmse = np.sqrt(np.mean(err1**2, axis=(0, 1)))
    coverage = float(np.mean(np.abs(err1) <= 2 * std1))
    roll = jax.jit(jax.vmap(lambda x0, us: replay_actions(dm, x0, us)))
    means_ol, stds_ol = roll(jnp.asarray(evals.states[:, 0]), eu)
    means_ol, stds_ol = np.asarray(means_ol), np.asarray(stds_ol)
    err_ol = state_error(means_ol, evals.states[:, 1:], angle_dims)
    rollout_rmse = np.sqrt(np.mean(err_ol**2, axis=(0, 1)))
    return _ModelFit(mean1, std1, eval_rmse, coverage, means_ol, stds_ol, rollout_rmse)


def _dynamics_metrics(config: SNGPDynamicsConfig, result, fit: _ModelFit, num_transitions: int):
    """The metrics of ``sngp-dynamics``: losses, the fit's RMSE per state and the settings."""
    n = fit.one_step_rmse.size
    names = ["theta", "theta_dot"] if n == 2 else ["theta", "alpha", "theta_dot", "alpha_dot"]
    return {
        "env": config.env,
        "train_loss": result.train_loss,
        "eval_loss": result.eval_loss,
        "final_train_loss": float(result.train_loss[-1]),
        "final_eval_loss": float(result.eval_loss[-1]),
        "eval_rmse": dict(zip(names, fit.one_step_rmse.tolist())),
        "eval_coverage_2sigma": fit.coverage,
        "rollout_rmse": dict(zip(names, fit.open_loop_rmse.tolist())),
        "epochs": result.epochs,
        "train_s": result.train_s,
        "num_transitions": int(num_transitions),
        "settings": dataclasses.asdict(config),
    }


def _save_dynamics_figures(
    result, fit: _ModelFit, evals, horizon: int, dt: float, ctx: RunContext
) -> None:
    """``loss_curves.png``, and the one-step fit and the open-loop roll-out of the first
    evaluation episode (``one_step_fit.png``, ``open_loop_rollout.png``)."""
    ctx.save_figure(loss_figure(result.train_loss, result.eval_loss), "loss_curves.png")
    reference = evals.states[0, 1:]
    t = np.arange(1, horizon + 1) * dt
    names = state_names(reference.shape[-1])
    fit_col = Column(
        "one-step prediction",
        names,
        t,
        reference,
        fit.one_step_mean[0],
        fit.one_step_std[0],
        "environment",
    )
    fig = fit_figure([fit_col], "one-step fit on an evaluation episode")
    ctx.save_figure(fig, "one_step_fit.png")
    replay = Column(
        "open loop, mean (band: each step's ±2σ)",
        names,
        t,
        reference,
        fit.open_loop_mean[0],
        fit.open_loop_std[0],
        "environment",
        "model",
    )
    fig = fit_figure([replay], "open-loop roll-out from the same actions")
    ctx.save_figure(fig, "open_loop_rollout.png")


@register(
    "sngp-dynamics",
    SNGPDynamicsConfig,
    "train an SNGP dynamics model on pendulum or Qube roll-outs; fit and roll-out plots",
)
def run_dynamics(config: SNGPDynamicsConfig, ctx: RunContext) -> dict:
    """Collect roll-outs, train and save the model, evaluate its fit, and plot it."""
    import jax

    from jmbrl.envs import make
    from jmbrl.models.dynamics import save_dynamics

    config = config.resolved()
    env_id = config.env
    env = make(env_id)
    horizon = config.horizon or env.horizon
    key_train, key_eval, key_fit = jax.random.split(jax.random.key(config.seed), 3)
    train, label = _collect(config, env, env_id, key_train, config.num_rollouts, horizon)
    evals, _ = _collect(config, env, env_id, key_eval, config.eval_rollouts, horizon)
    ctx.log(
        f"collected {config.num_rollouts} + {config.eval_rollouts} roll-outs x {horizon} "
        f"steps ({label}, starts: {config.starts if config.data != 'policy' else 'policy'})"
    )
    check_finite("training roll-outs", train.states)
    transitions = _transitions(train)
    dm, result = _train_model(config, env, transitions, key_fit, ctx)
    save_dynamics(ctx.out_dir / "model", dm, env_id=env_id, env=env, data=config.data)
    fit = _evaluate_fit(dm, evals)
    metrics = _dynamics_metrics(config, result, fit, transitions[0].shape[0])
    ctx.log(
        f"one-step RMSE {np.round(fit.one_step_rmse, 4).tolist()}, ±2σ coverage "
        f"{fit.coverage:.1%}, open-loop RMSE {np.round(fit.open_loop_rmse, 3).tolist()}"
    )
    _save_dynamics_figures(result, fit, evals, horizon, env.dt, ctx)
    return metrics
