"""``qube-chapter4``: the thesis's chapter 4 in one command (SAC expert, SNGP dynamics, SNGP
policy by DAgger, and the four closed-loop combinations).

1. **SAC expert** on the Qube (``qube-sac`` with ``--steps``, written to ``sac/``), or a
   stored one with ``--sac PATH``; likewise ``--dynamics_path PATH`` reuses a stored dynamics
   model in place of step 3 (to vary the policy's settings without refitting it).
2. **Dynamics data**: ``data_rollouts`` roll-outs in the true environment where each step is,
   with probability ``p_sac`` (really 0.5 by default; the original's ``randn > 0.5`` gave
   0.31), the *stochastic* SAC action, else Gaussian white noise of std ``noise_std`` clipped
   to the voltage bound. Transitions after an episode's ``done`` are dropped.
3. **SNGP dynamics** (thesis §4.1.1: 2 x 128 residual layers, 256 random features), delta-state
   targets, sin/cos angles, whitened inputs and targets; saved in ``dynamics/``.
4. **SNGP policy by DAgger from SAC** (:func:`jmbrl.agents.dagger.dagger` in the true
   environment): round 0 executes the expert (the thesis's initial SAC episodes), later rounds
   the learner with the expert mixed in with probability ``beta0 * beta_decay^r``; every
   visited state is labelled with the deterministic SAC action; after each round the learner
   alone is validated on fresh initial states and the best round's policy is kept
   (``--keep_best``); saved in ``policy/``.
5. **Evaluation**: SAC and SNGP policy x environment and SNGP dynamics (its predictive mean,
   or draws with ``--model_rollout sample``), ``eval_episodes`` roll-outs each from the same
   initial states (thesis Figs. 4.6-4.9: ``rollouts_<policy>_<dynamics>.png``).
6. **Training and fit figures** (thesis Figs. 4.1-4.5): ``dynamics_loss.png`` (the dynamics'
   ELBO loss, symlog), ``dynamics_fit.png`` (point-wise fit of the state deltas on a training
   episode, and the predicted deltas integrated from its initial state), ``dynamics_replay.png``
   (the actions of SAC's first evaluation episode replayed open loop in the model),
   ``dagger_stats.png`` (DAgger per round: returns, loss, action RMSE) and ``policy_fit.png``
   (the SNGP policy's predictive action ±2σ at SAC's states, and its own roll-out beside
   SAC's from the same initial state).

``metrics.json`` holds the summary table (``table``: mean/std return and the number upright per
combination), ``quality`` (SNGP policy over SAC mean return in the environment; the issue's
target is >= 0.95), the dynamics fit, the DAgger history and ``dagger_round_s``; ``summary.md``
the table as Markdown. Every stored piece can be re-evaluated with ``evaluate``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import numpy as np

from experiments.core import (
    ConfigError,
    FitOptions,
    RunContext,
    ScheduledFitOptions,
    check_finite,
    group,
    option,
    register,
    renamed_group_keys,
)

__all__ = ["QubeChapter4Config", "run"]


#: the keys the prefixed flat fields (``dyn_hidden``, ``pol_hidden``, ...) had
_SIZE_KEYS = ("layers", "hidden", "num_features", "epochs", "batch_size", "learning_rate")


@dataclasses.dataclass(frozen=True)
class QubeChapter4Config:
    """Settings of ``qube-chapter4``."""

    seed: int = option(0, "PRNG seed")
    env: Literal["Qube-100-v0", "Qube-250-v0", "Qube-500-v0"] = option(
        "Qube-100-v0", "environment id"
    )
    reward: Literal["modified", "original"] = option("modified", "Qube reward")
    sac: str = option("", "a stored SAC policy directory (empty: train one)")
    steps: int = option(150_000, "SAC environment steps when training")
    alpha_learning_rate: float = option(
        3e-4, "SAC entropy-temperature step size (Qube-100: brax's)"
    )
    target_entropy: float = option(
        float("nan"), "SAC entropy target (nan: brax's -0.5)", allow_nan=True
    )
    dynamics_path: str = option("", "a stored dynamics directory (empty: train one)")
    data_rollouts: int = option(100, "dynamics training roll-outs (thesis: 100)")
    p_sac: float = option(0.5, "per-step probability of the stochastic SAC action")
    noise_std: float = option(1.5, "std of the white-noise action (V), clipped to the bound")
    dynamics: ScheduledFitOptions = group(
        ScheduledFitOptions(epochs=150, batch_size=2000, lr_schedule="cosine"),
        "the SNGP dynamics model and its fit (thesis: 2 x 128, 256 features, 500 epochs)",
    )
    rounds: int = option(10, "DAgger rounds")
    episodes_per_round: int = option(5, "roll-outs per DAgger round")
    buffer_size: int = option(
        10_000, "DAgger buffer capacity (thesis: 1e4; Qube-500 needs 1e5, see BENCHMARKS.md)"
    )
    beta0: float = option(1.0, "probability of executing the expert in round 0")
    beta_decay: float = option(0.5, "beta multiplier per round")
    keep_best: bool = option(True, "return the round whose learner alone did best")
    policy: FitOptions = group(
        FitOptions(epochs=40),
        "the SNGP policy DAgger trains, on from its last variables each round (thesis: 2 x 128)",
    )
    eval_episodes: int = option(10, "roll-outs per policy x dynamics combination")
    model_rollout: Literal["mean", "sample"] = option(
        "mean", "under the SNGP dynamics: predictive mean or a draw per step"
    )

    #: the flat keys the groups replaced (an old spelling exits 2 naming the new one)
    RENAMED = {
        "dynamics": "dynamics_path",
        **renamed_group_keys(
            "dynamics",
            {f"dyn_{k}": k for k in _SIZE_KEYS + ("lr_schedule",)},
        ),
        **renamed_group_keys(
            "policy",
            {f"pol_{k}": k for k in _SIZE_KEYS if k != "epochs"} | {"epochs_per_round": "epochs"},
        ),
    }

    # sizes, rates and probabilities are checked by the shared value table of
    # experiments/core.py (no validate of its own)


def _sac_expert(config: QubeChapter4Config, ctx: RunContext):
    """``(sac_dir, sac_metrics or None)``: a stored SAC policy, or one trained now."""
    from pathlib import Path

    if config.sac:
        return Path(config.sac), None
    from experiments.sac_common import QubeSACConfig, run_qube

    sac_config = QubeSACConfig(
        env=config.env,
        reward=config.reward,
        steps=config.steps,
        seed=config.seed,
        alpha_learning_rate=config.alpha_learning_rate,
        target_entropy=config.target_entropy,
    )
    sac_config.validate()
    sub = RunContext(
        name=f"{ctx.name}/sac",
        out_dir=ctx.out_dir / "sac",
        quiet=ctx.quiet,
        tensorboard=ctx.tensorboard,
    )
    sub.out_dir.mkdir(parents=True, exist_ok=True)
    try:
        metrics = run_qube(sac_config, sub)  # sac/sac.jsonl (and sac/tensorboard/) as it runs
    finally:
        sub.close()
    sub.write_json("metrics.json", metrics)
    return sub.out_dir / "policy", metrics


def _stored_dynamics(config: QubeChapter4Config, env):
    """The ``--dynamics_path`` checkpoint, checked against the environment (exit 2 if not)."""
    from jmbrl.loop import check_model_fits_env
    from jmbrl.models.dynamics import load_dynamics

    try:
        dm, info = load_dynamics(config.dynamics_path)
        check_model_fits_env(dm, env, f"dynamics checkpoint {config.dynamics_path}")
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(str(err)) from None
    if info.get("env_id") not in (None, config.env):
        raise ConfigError(
            f"dynamics checkpoint {config.dynamics_path} was trained on {info['env_id']}, "
            f"not {config.env}"
        )
    return dm


def _collect(env, sac_stochastic, config, key):
    """Roll-outs mixing the stochastic SAC action (prob. ``p_sac``) with white noise;
    ``(states, actions, next_states)`` of the steps up to each episode's first ``done``."""
    import jax
    import jax.numpy as jnp

    from jmbrl.envs import rollout_model
    from jmbrl.loop import env_step, from_observation

    bound = env.action_bound
    sac_state = from_observation(env, sac_stochastic)

    def policy(key, x, t):
        k_mix, k_sac, k_noise = jax.random.split(key, 3)
        u_sac = sac_state(k_sac, x, t)
        u_noise = jnp.clip(
            config.noise_std * jax.random.normal(k_noise, (1,), x.dtype), -bound, bound
        )
        return jnp.where(jax.random.bernoulli(k_mix, config.p_sac), u_sac, u_noise)

    def one(k):
        k_x0, k_roll = jax.random.split(k)
        x0 = env.sample_initial_state(env.params, k_x0)
        return rollout_model(
            env_step(env),
            policy,
            x0,
            k_roll,
            int(env.horizon),
            reward=lambda x, u: env.reward(env.params, x, u),
            terminated=lambda x: env.terminated(env.params, x),
        )

    traj = jax.tree.map(
        np.asarray, jax.jit(jax.vmap(one))(jax.random.split(key, config.data_rollouts))
    )
    check_finite("dynamics data", traj.states)
    # keep a step while no done came before it (the done step itself is a real transition)
    keep = (np.cumsum(traj.dones, axis=1) - traj.dones) == 0
    xs, us, xn = traj.states[:, :-1][keep], traj.actions[keep], traj.states[:, 1:][keep]
    return xs, us, xn, traj


def _fit_figures(env, dm, dyn_fit, data_traj, evs, pm, history) -> dict:
    """The thesis's chapter-4 training and fit figures, by file name: the dynamics' loss
    (Fig. 4.1), its point-wise fit on a data episode (4.2), the SAC actions replayed open loop
    in the model (4.3), DAgger's statistics (4.4) and the SNGP policy's point-wise fit on a
    SAC episode with its own roll-out beside it (4.5)."""
    from experiments.figures import dagger_figure, loss_figure

    figs = {}
    if dyn_fit is not None:  # None: a stored model (--dynamics)
        figs["dynamics_loss.png"] = loss_figure(
            dyn_fit.train_loss, dyn_fit.eval_loss, "SNGP dynamics: ELBO loss"
        )
    figs["dynamics_fit.png"] = _dynamics_fit_figure(env, dm, data_traj)
    # 4.3 and 4.5: the first evaluation episode of SAC in the environment
    sac_traj, sngp_traj = evs["sac/env"].trajectory, evs["sngp/env"].trajectory
    figs["dynamics_replay.png"] = _replay_figure(env, dm, sac_traj)
    figs["dagger_stats.png"] = dagger_figure(history, title="SNGP policy by DAgger from SAC")
    figs["policy_fit.png"] = _policy_fit_figure(env, pm, sac_traj, sngp_traj)
    return figs


def _dynamics_fit_figure(env, dm, data_traj):
    """Fig. 4.2: the dynamics' point-wise fit on data episode 0, up to its first done."""
    import jax
    import jax.numpy as jnp

    from experiments.figures import Column, fit_figure, state_names
    from jmbrl.models.dynamics import predict

    dt, names = float(env.dt), state_names(env.state_size)
    dones = np.asarray(data_traj.dones[0])
    steps = int(np.argmax(dones)) + 1 if dones.any() else dones.size
    xs, us = np.asarray(data_traj.states[0]), np.asarray(data_traj.actions[0, :steps])
    mean, cov = jax.jit(jax.vmap(lambda x, u: predict(dm, x, u)))(xs[:steps], us)
    delta_pred = np.asarray(mean) - xs[:steps]
    std = np.sqrt(np.asarray(jnp.diagonal(cov, axis1=-2, axis2=-1)))
    t = np.arange(1, steps + 1) * dt
    return fit_figure(
        [
            Column("state deltas", names, t, xs[1 : steps + 1] - xs[:steps], delta_pred, std),
            Column(
                "the predicted deltas integrated from the initial state",
                names,
                t,
                xs[1 : steps + 1],
                xs[0] + np.cumsum(delta_pred, axis=0),
            ),
        ],
        "SNGP dynamics: point-wise fit on a training episode",
    )


def _replay_figure(env, dm, sac_traj):
    """Fig. 4.3: SAC's actions of its first evaluation episode replayed open loop in the
    model, against the environment's states."""
    import jax

    from experiments.figures import Column, fit_figure, state_names
    from jmbrl.models.dynamics import replay_actions

    xs, us = np.asarray(sac_traj.states[0]), np.asarray(sac_traj.actions[0])
    t = np.arange(1, us.shape[0] + 1) * float(env.dt)
    means, stds = jax.tree.map(
        np.asarray, jax.jit(lambda x0, u: replay_actions(dm, x0, u))(xs[0], us)
    )
    return fit_figure(
        [
            Column(
                "open loop, mean (band: each step's ±2σ)",
                state_names(env.state_size),
                t,
                xs[1:],
                means,
                stds,
                "environment",
                "SNGP dynamics",
            )
        ],
        "SAC's actions replayed open loop in the SNGP dynamics",
    )


def _policy_fit_figure(env, pm, sac_traj, sngp_traj):
    """Fig. 4.5: the SNGP policy's actions at SAC's states of its first evaluation episode,
    and the policy's own roll-out from the same initial state."""
    import jax
    import jax.numpy as jnp

    from experiments.figures import Column, fit_figure, state_names
    from jmbrl.agents.sngp_policy import predict_action

    names = state_names(env.state_size)
    xs, us = np.asarray(sac_traj.states[0]), np.asarray(sac_traj.actions[0])
    t0 = np.arange(us.shape[0]) * float(env.dt)
    mean, cov = jax.jit(jax.vmap(lambda x: predict_action(pm, x)))(xs[:-1])
    std = np.sqrt(np.asarray(jnp.diagonal(cov, axis1=-2, axis2=-1)))
    return fit_figure(
        [
            Column(
                "point-wise: action at SAC's states",
                ["u (V)"],
                t0,
                us,
                np.asarray(mean),
                std,
                "SAC",
                "SNGP policy",
            ),
            Column(
                "the SNGP policy's roll-out from the same initial state",
                [*names, "u (V)"],
                t0,
                np.concatenate([xs[:-1], us], axis=-1),
                np.concatenate(
                    [np.asarray(sngp_traj.states[0, :-1]), np.asarray(sngp_traj.actions[0])],
                    axis=-1,
                ),
                None,
                "SAC",
                "SNGP policy",
            ),
        ],
        "SNGP policy (DAgger) against the SAC expert",
    )


def _summary_markdown(table: dict, quality: float, env_id: str, episodes: int) -> str:
    lines = [
        f"# qube-chapter4 on {env_id}: {episodes} roll-outs per combination",
        "",
        "| policy | dynamics | mean return | std | upright |",
        "|---|---|---:|---:|---:|",
    ]
    for name, row in table.items():
        pol, dyn = name.split("/")
        lines.append(
            f"| {pol} | {dyn} | {row['mean_return']:.2f} | {row['std_return']:.2f} | "
            f"{row['n_upright']}/{episodes} |"
        )
    lines += ["", f"SNGP policy / SAC expert mean return in the environment: {quality:.3f}"]
    return "\n".join(lines) + "\n"


@register(
    "qube-chapter4",
    QubeChapter4Config,
    "thesis chapter 4: SAC -> SNGP dynamics -> SNGP policy by DAgger -> 4 closed-loop runs",
)
def run(config: QubeChapter4Config, ctx: RunContext) -> dict:
    import jax

    from jmbrl.agents.sngp_policy import save_sngp_policy
    from jmbrl.envs import make
    from jmbrl.loop import from_observation
    from jmbrl.utils.io import atomic_write_bytes

    env = make(config.env, reward=config.reward)
    key_data, key_dyn, key_dagger = jax.random.split(jax.random.key(config.seed + 1), 3)
    timings: dict[str, float] = {}

    t0 = time.perf_counter()  # 1. the SAC expert
    sac_dir, sac_metrics, make_sac, sac_params = _load_expert(config, ctx, env)
    sac_state = from_observation(env, make_sac(sac_params, deterministic=True))
    timings["sac_s"] = time.perf_counter() - t0
    ctx.log(f"SAC expert: {sac_dir}")

    t0 = time.perf_counter()  # 2. dynamics data
    xs, us, xn, data_traj = _collect(
        env, make_sac(sac_params, deterministic=False), config, key_data
    )
    timings["data_s"] = time.perf_counter() - t0
    ctx.log(
        f"dynamics data: {config.data_rollouts} roll-outs x {int(env.horizon)} steps, p_sac "
        f"{config.p_sac}: {xs.shape[0]} transitions before done"
    )

    t0 = time.perf_counter()  # 3. SNGP dynamics
    dm, dyn_fit, one_step_rmse = _dynamics(config, ctx, env, (xs, us, xn), key_dyn)
    timings["dynamics_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()  # 4. the SNGP policy by DAgger from SAC
    out, pm = _dagger_from(config, ctx, env, sac_state, key_dagger)
    timings["dagger_s"] = time.perf_counter() - t0
    save_sngp_policy(
        ctx.out_dir / "policy",
        pm,
        env_id=config.env,
        env=env,
        reward=config.reward,
        trained_by=ctx.name,
    )

    # 5. the four combinations, 6. the training and fit figures
    table, evs, figures, x0 = _four_combinations(config, env, sac_state, pm, dm)
    figures.update(_fit_figures(env, dm, dyn_fit, data_traj, evs, pm, out.history))
    for name, fig in figures.items():
        ctx.save_figure(fig, name)
    quality = table["sngp/env"]["mean_return"] / table["sac/env"]["mean_return"]
    for name, row in table.items():
        ctx.log(
            f"  {name:<10} mean return {row['mean_return']:8.2f} +- {row['std_return']:6.2f}, "
            f"upright {row['n_upright']}/{config.eval_episodes}"
        )
    ctx.log(f"  SNGP policy / SAC in the environment: {quality:.3f} (target >= 0.95)")
    markdown = _summary_markdown(table, quality, config.env, config.eval_episodes)
    atomic_write_bytes(ctx.out_dir / "summary.md", markdown.encode())
    return {
        "env_id": config.env,
        "table": table,
        "quality": quality,
        "quality_target_met": bool(quality >= 0.95),
        "sac_dir": str(sac_dir),
        "sac": None
        if sac_metrics is None
        else {k: sac_metrics[k] for k in ("mean_return", "n_upright", "train_s", "env_steps")},
        "dynamics": {
            "transitions": int(xs.shape[0]),
            "p_sac": config.p_sac,
            "one_step_rmse": one_step_rmse,
            **_fit_summary(config, dyn_fit),
        },
        "dagger": out.history,
        "dagger_round_s": timings["dagger_s"] / max(len(out.history), 1),
        "dagger_best_round": int(out.best_round),
        "timings": timings,
        "initial_states": x0,
        "data_returns_mean": float(data_traj.rewards.sum(axis=1).mean()),
    }


def _load_expert(config: QubeChapter4Config, ctx: RunContext, env):
    """Step 1: ``(sac_dir, sac_metrics or None, make_policy, params)``, checked against the
    environment (exit 2 on a missing or foreign checkpoint)."""
    from jmbrl.agents.sac import load_policy

    sac_dir, sac_metrics = _sac_expert(config, ctx)
    try:
        make_sac, sac_params, sac_spec = load_policy(sac_dir, env=env)
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(str(err)) from None
    if sac_spec.get("env_id") not in (None, config.env):
        raise ConfigError(
            f"SAC checkpoint {sac_dir} was trained on {sac_spec['env_id']}, not {config.env}"
        )
    return sac_dir, sac_metrics, make_sac, sac_params


def _dynamics(config: QubeChapter4Config, ctx: RunContext, env, data, key):
    """Step 3: the SNGP dynamics fitted on ``data = (xs, us, xs_next)`` (or ``--dynamics_path``),
    saved in ``dynamics/``: ``(model, FitResult or None, one-step RMSE [n] on the data)``."""
    import jax

    from jmbrl.models.dynamics import DynamicsSpec, fit_dynamics, predict, save_dynamics

    xs, us, xn = data
    if config.dynamics_path:  # a stored model (the data still draws the fit figure)
        dm, dyn_fit = _stored_dynamics(config, env), None
        ctx.log(f"SNGP dynamics: {config.dynamics_path}")
    else:
        dyn_model = config.dynamics.sngp(env.state_size)
        dyn_train = config.dynamics.train_config(log_every=max(1, config.dynamics.epochs // 5))
        spec = DynamicsSpec(env.angle_dims, env.action_bound)
        dm, dyn_fit = fit_dynamics(dyn_model, spec, xs, us, xn, dyn_train, key, log=ctx.log)
    save_dynamics(ctx.out_dir / "dynamics", dm, env_id=config.env, env=env, reward=config.reward)
    err = np.asarray(jax.jit(jax.vmap(lambda x, u: predict(dm, x, u)[0]))(xs, us)) - xn
    one_step_rmse = np.sqrt(np.mean(err**2, axis=0))
    ctx.log(f"  one-step RMSE on the training data {np.round(one_step_rmse, 4).tolist()}")
    return dm, dyn_fit, one_step_rmse


def _fit_summary(config: QubeChapter4Config, dyn_fit) -> dict:
    if dyn_fit is None:
        return {"stored": config.dynamics_path}
    return {
        "epochs": dyn_fit.epochs,
        "final_train_loss": float(dyn_fit.train_loss[-1]),
        "final_eval_loss": float(dyn_fit.eval_loss[-1]) if dyn_fit.eval_loss.size else None,
        "train_s": dyn_fit.train_s,
    }


def _dagger_from(config: QubeChapter4Config, ctx: RunContext, env, sac_state, key):
    """Step 4: DAgger of an SNGP policy from the SAC expert in the true environment:
    ``(DAggerResult, PolicyModel)``."""
    import jax

    from jmbrl.agents.dagger import DAggerConfig, dagger
    from jmbrl.agents.sngp_policy import policy_model, sngp_learner

    pol_model = config.policy.sngp(env.action_size)
    pol_train = config.policy.train_config(log_every=0)
    learner = sngp_learner(
        pol_model,
        env.state_size,
        pol_train,
        angle_dims=env.angle_dims,
        action_bound=env.action_bound,
    )
    dcfg = DAggerConfig(
        rounds=config.rounds,
        episodes_per_round=config.episodes_per_round,
        horizon=int(env.horizon),
        buffer_size=config.buffer_size,
        beta0=config.beta0,
        beta_decay=config.beta_decay,
        keep_best=config.keep_best,
    )

    def initial_states(k, n):
        return jax.vmap(lambda kk: env.sample_initial_state(env.params, kk))(jax.random.split(k, n))

    out = dagger(
        sac_state,
        learner,
        step=lambda x, u: env.dynamics_and_command(env.params, x, u)[0],
        reward=lambda x, u: env.reward(env.params, x, u),
        initial_states=initial_states,
        config=dcfg,
        key=key,
        log=ctx.log,
        terminated=lambda x: env.terminated(env.params, x),
    )
    return out, policy_model(learner, out.params)


def _four_combinations(config: QubeChapter4Config, env, sac_state, pm, dm):
    """Step 5: SAC and the SNGP policy, each in the environment and in the SNGP dynamics,
    from the same initial states (those of ``evaluate --seed``): ``(table, evaluations,
    figures, x0)`` keyed ``"<policy>/<dynamics>"``."""
    import jax

    from jmbrl.agents.sngp_policy import as_policy
    from jmbrl.loop import evaluate, evaluation_keys, initial_states, model_step
    from jmbrl.loop.plots import plot_rollouts

    key_x0, key_roll = evaluation_keys(config.seed)
    x0 = initial_states(env, key_x0, config.eval_episodes)
    steps = {
        "env": lambda k, x, u: env.dynamics_and_command(env.params, x, u)[0],
        "sngp": model_step(dm, config.model_rollout),
    }
    policies = {"sac": (sac_state, "SAC"), "sngp": (as_policy(pm), "SNGP (DAgger)")}
    table, evs, figures = {}, {}, {}
    for pol_name, (policy, pol_label) in policies.items():
        for dyn_name, step in steps.items():
            ev = jax.tree.map(
                np.asarray, evaluate(env, policy, x0, key_roll, int(env.horizon), step)
            )
            check_finite(f"{pol_name} roll-out states in {dyn_name}", ev.trajectory.states)
            table[f"{pol_name}/{dyn_name}"] = ev.summary()
            evs[f"{pol_name}/{dyn_name}"] = ev
            dyn_label = "environment" if dyn_name == "env" else "SNGP dynamics"
            figures[f"rollouts_{pol_name}_{dyn_name}.png"] = plot_rollouts(
                env,
                ev.trajectory,
                f"{pol_label} policy, {dyn_label}, {config.env}: mean return "
                f"{ev.returns.mean():.1f}",
            )
    return table, evs, figures, x0
