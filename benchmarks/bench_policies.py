"""SAC on the Qube (environment steps and gradient updates per second) and the DAgger round.

Run from the repository root (pin it to one core on a shared machine)::

    taskset -c 0 .venv/bin/python -m benchmarks.bench_policies [--quick] [--out FILE.json]

* **SAC**: :func:`jmbrl.agents.sac.train_sac` on ``Qube-100-v0`` (modified reward) with the
  thesis's networks ([64, 64], batch 256) for ``--sac_steps`` steps, at 1 env x 1 update and 4
  envs x 4 updates per training step. Reported: brax's ``training/sps`` (env steps per second
  of the training loop, evaluations excluded), the gradient updates per second it implies
  (``sps * updates / envs``) and the wall time including compilation.
* **DAgger round**: :func:`jmbrl.agents.dagger.dagger` on ``Qube-100-v0`` with the
  ``qube-chapter4`` defaults (SNGP policy 2 x 128, 256 features; 5 roll-outs of 600 steps per
  round; 40 epochs per round; buffer 10 000) and the energy-based swing-up controller as the
  expert (no SAC training needed; the round's cost does not depend on the expert). Reported:
  the time of each round (the first includes compilation) and the mean of the rounds with a
  full buffer, which is the steady-state round time.

``--quick`` (``make bench QUICK=1``) is a smoke test of the same code and JSON on tiny
settings (:data:`QUICK_SAC`, :data:`QUICK_DAGGER`): SAC for 1000 steps after a 500-step
pre-fill, 2 DAgger rounds of 2 roll-outs and 2 epochs of a 1 x 32 policy with a buffer of two
rounds (full in the second, so that the full-buffer mean is computed); its figures mean
nothing.
"""

from __future__ import annotations

import argparse
import sys
import time

#: ``--quick``: SAC's steps per setting and replay pre-fill
QUICK_SAC = {"steps": 1000, "min_replay_size": 500}
#: ``--quick``: the DAgger round's settings (keys of qube-chapter4) and rounds; the buffer
#: holds two rounds (``2 x episodes_per_round`` x the horizon): full from the second
QUICK_DAGGER = {
    "episodes_per_round": 2,
    "policy.epochs": 2,
    "policy.layers": 1,
    "policy.hidden": 32,
    "policy.num_features": 32,
}
QUICK_ROUNDS = 2


def bench_sac(steps: int, min_replay_size: int = 3000) -> list[dict]:
    from jmbrl.agents.sac import SACConfig, train_sac
    from jmbrl.envs import make

    env = make("Qube-100-v0", reward="modified")
    rows = []
    for envs, updates in ((1, 1), (4, 4)):
        config = SACConfig(
            num_timesteps=steps,
            num_envs=envs,
            grad_updates_per_step=updates,
            min_replay_size=min_replay_size,
            num_evals=3,
            num_eval_envs=2,
        )
        t0 = time.perf_counter()
        _, _, metrics = train_sac(env, config, log=None)
        wall = time.perf_counter() - t0
        sps = float(metrics["training/sps"])
        rows.append(
            {
                "num_envs": envs,
                "grad_updates_per_step": updates,
                "env_steps": steps,
                "env_steps_per_s": sps,
                "grad_updates_per_s": sps * updates / envs,
                "wall_s_with_compile": wall,
            }
        )
        print(
            f"SAC Qube-100 {envs} env(s) x {updates} update(s): {sps:8.0f} env steps/s, "
            f"{sps * updates / envs:8.0f} updates/s; {steps} steps in {wall:.1f} s with compile",
            flush=True,
        )
    return rows


def bench_dagger(rounds: int, quick: bool = False) -> dict:
    import jax

    from experiments import REGISTRY  # the CLI's registry: qube-chapter4's own defaults
    from experiments.core import build_config
    from jmbrl.agents.dagger import DAggerConfig, dagger
    from jmbrl.agents.sngp_policy import sngp_learner
    from jmbrl.envs import make, qube

    env = make("Qube-100-v0", reward="modified")
    settings = {}
    if quick:
        buffer = 2 * QUICK_DAGGER["episodes_per_round"] * int(env.horizon)
        settings = {**QUICK_DAGGER, "buffer_size": buffer}
    c = build_config(REGISTRY["qube-chapter4"].config_cls, settings)
    p = env.params
    model = c.policy.sngp(1)
    train = c.policy.train_config(log_every=0)
    learner = sngp_learner(model, 4, train, angle_dims=(0, 1), action_bound=float(p.act_max))
    config = DAggerConfig(
        rounds=rounds,
        episodes_per_round=c.episodes_per_round,
        horizon=int(env.horizon),
        buffer_size=c.buffer_size,
        beta0=c.beta0,
        beta_decay=c.beta_decay,
    )
    stamps = [time.perf_counter()]

    def log(line):
        stamps.append(time.perf_counter())
        print(f"  {line} ({stamps[-1] - stamps[-2]:.2f} s)", flush=True)

    dagger(
        lambda key, x, t: qube.swing_up_policy(p, qube.observe(p, x)),
        learner,
        step=lambda x, u: qube.dynamics(p, x, u),
        reward=lambda x, u: qube.reward(p, x, u),
        initial_states=lambda k, n: jax.vmap(lambda kk: qube.sample_initial_state(p, kk))(
            jax.random.split(k, n)
        ),
        config=config,
        key=jax.random.key(0),
        log=log,
    )
    round_s = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    per_round = c.episodes_per_round * int(env.horizon)
    full = [s for r, s in enumerate(round_s) if (r + 1) * per_round >= c.buffer_size]
    steady = sum(full) / len(full) if full else None
    print(
        f"DAgger round (Qube-100, {c.episodes_per_round} x {env.horizon}-step roll-outs, "
        f"{c.policy.epochs} epochs, buffer {c.buffer_size}): first {round_s[0]:.2f} s "
        "(with compile), full-buffer mean "
        + (f"{steady:.2f} s" if steady is not None else "n/a (buffer never full)"),
        flush=True,
    )
    return {
        "round_s": round_s,
        "steady_round_s": steady,
        "episodes_per_round": c.episodes_per_round,
        "horizon": int(env.horizon),
        "epochs_per_round": c.policy.epochs,
        "buffer_size": c.buffer_size,
        "policy": f"SNGP {c.policy.describe()}",
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--sac_steps", type=int, help="SAC steps per setting (default 20000; --quick: 1000)"
    )
    parser.add_argument("--rounds", type=int, help="DAgger rounds (default 6; --quick: 2)")
    parser.add_argument("--quick", action="store_true", help="tiny settings: a smoke test")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    from benchmarks.common import machine_info, write_json

    info = machine_info()
    if args.sac_steps is None:
        args.sac_steps = QUICK_SAC["steps"] if args.quick else 20_000
    if args.rounds is None:
        args.rounds = QUICK_ROUNDS if args.quick else 6
    prefill = QUICK_SAC["min_replay_size"] if args.quick else 3000
    sac = bench_sac(args.sac_steps, prefill)
    dag = bench_dagger(args.rounds, args.quick)
    if args.out:
        write_json(args.out, {"machine": info, "sac_qube": sac, "dagger": dag})
    return 0


if __name__ == "__main__":
    sys.exit(main())
