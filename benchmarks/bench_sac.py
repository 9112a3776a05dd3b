"""Time for the jmbrl SAC expert to solve gymnasium's ``Pendulum-v1``.

Run from the repository root (pin it to one core on a shared machine)::

    taskset -c 0 .venv/bin/python -m benchmarks.bench_sac [--quick] [--out FILE.json]

Each setting trains :func:`jmbrl.agents.sac.train_sac` on ``GymPendulum-v1`` (gymnasium's
``Pendulum-v1`` parameters and reward, 200-step episodes) with [64, 64] networks, in a **fresh
Python process**, evaluating the deterministic policy on 5 episodes every ``eval_every`` env
steps; it stops at the first evaluation with a mean return >= -200 ("solved"). Reported per
setting: ``solve_s`` (from the start of ``train_sac``: compilation, pre-fill, training and
the evaluations), ``process_s`` (the same plus importing jax/brax/jmbrl, from process start),
``env_steps`` at the solving evaluation and the evaluation returns. The issue's references on
this machine (2 cores, default settings, [64, 64]): Stable-Baselines3 SAC 63 s, SBX SAC 28 s.

``--quick`` runs only the default setting; the full run tries a few settings and seeds.
``--trainer both`` runs every setting with jmbrl's loop (:mod:`jmbrl.agents.sac.train`) and
with brax's own ``sac.train`` (the same settings and seed, hence the same learning curve up
to float rounding), alternating, so the two loops' speeds compare on the same machine.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time

T_PROCESS = time.perf_counter()

#: name -> overrides of the SACConfig used here.
SETTINGS = {
    "lr1e-3 envs1 upd1 batch256": dict(learning_rate=1e-3),
    "lr3e-4 envs1 upd1 batch256": dict(learning_rate=3e-4),
    "lr1e-3 envs4 upd4 batch256": dict(learning_rate=1e-3, num_envs=4, grad_updates_per_step=4),
    "lr2e-3 envs4 upd4 batch256": dict(learning_rate=2e-3, num_envs=4, grad_updates_per_step=4),
    "lr1e-3 envs8 upd8 batch128": dict(
        learning_rate=1e-3, num_envs=8, grad_updates_per_step=8, batch_size=128
    ),
}
DEFAULT = "lr1e-3 envs1 upd1 batch256"
THRESHOLD = -200.0
MAX_STEPS = 30_000


class _SolvedError(Exception):
    pass


def _brax_train(env, config, progress) -> None:
    """brax 0.14.2's own trainer with the settings of ``config`` (brax's entropy defaults)."""
    import functools
    import warnings

    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    from jmbrl.agents.sac import ScaledActionWrapper, action_scale

    with warnings.catch_warnings():  # brax calls jax.device_put_replicated (deprecated)
        warnings.simplefilter("ignore", DeprecationWarning)
        brax_sac.train(
            environment=ScaledActionWrapper(env, action_scale(env)),
            num_timesteps=config.num_timesteps,
            episode_length=config.episode_length,
            num_envs=config.num_envs,
            num_eval_envs=config.num_eval_envs,
            learning_rate=config.learning_rate,
            discounting=config.discounting,
            seed=config.seed,
            batch_size=config.batch_size,
            num_evals=config.num_evals,
            tau=config.tau,
            min_replay_size=config.min_replay_size,
            max_replay_size=min(config.max_replay_size, config.num_timesteps),
            grad_updates_per_step=config.grad_updates_per_step,
            deterministic_eval=config.deterministic_eval,
            network_factory=functools.partial(
                sac_networks.make_sac_networks, hidden_layer_sizes=config.hidden_layer_sizes
            ),
            progress_fn=progress,
        )


def _one(overrides: dict, seed: int, eval_every: int, trainer: str = "jmbrl") -> dict:
    """Run one setting in this process; returns the result dict."""
    from jmbrl.agents.sac import SACConfig, train_sac
    from jmbrl.envs import make

    base = dict(
        num_timesteps=MAX_STEPS,
        episode_length=200,
        hidden_layer_sizes=(64, 64),
        min_replay_size=1000,
        num_eval_envs=5,
        num_evals=MAX_STEPS // eval_every + 1,
        seed=seed,
    )
    config = SACConfig(**{**base, **overrides})
    env = make("GymPendulum-v1")
    curve: list[tuple[int, float, float]] = []
    t0 = time.perf_counter()

    def progress(step, m):
        ret = float(m["eval/episode_reward"])
        curve.append((step, ret, time.perf_counter() - t0))
        if ret >= THRESHOLD:
            raise _SolvedError

    solved = False
    try:
        if trainer == "brax":
            _brax_train(env, config, progress)
        else:
            train_sac(env, config, on_eval=progress, log=None)
    except _SolvedError:
        solved = True
    now = time.perf_counter()
    return {
        "solved": solved,
        "solve_s": now - t0 if solved else None,
        "process_s": now - T_PROCESS if solved else None,
        "env_steps": curve[-1][0],
        "final_return": curve[-1][1],
        "curve": curve,
        "first_eval_s": curve[0][2],
        "config": {k: v for k, v in overrides.items()},
        "seed": seed,
        "trainer": trainer,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="only the default setting, 1 seed")
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per setting (full run)")
    parser.add_argument("--eval_every", type=int, default=500, help="env steps between evals")
    parser.add_argument(
        "--trainer",
        choices=("jmbrl", "brax", "both"),
        default="jmbrl",
        help="jmbrl's loop, brax's sac.train, or both alternately (the same settings)",
    )
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one setting
    args = parser.parse_args(argv)
    if args.one:
        spec = json.loads(args.one)
        result = _one(spec["overrides"], spec["seed"], args.eval_every, spec["trainer"])
        print(json.dumps(result))
        return 0

    names = [DEFAULT] if args.quick else list(SETTINGS)
    seeds = [0] if args.quick else list(range(args.seeds))
    print(
        f"SAC on GymPendulum-v1, [64, 64], solved = mean deterministic return of 5 episodes "
        f">= {THRESHOLD:.0f}, eval every {args.eval_every} steps, at most {MAX_STEPS} steps; "
        f"each run a fresh process (affinity {sorted(os.sched_getaffinity(0))})",
        flush=True,
    )
    results, failed = [], []
    trainers = ("jmbrl", "brax") if args.trainer == "both" else (args.trainer,)
    for name, seed, trainer in itertools.product(names, seeds, trainers):
        # one fresh process per (setting, seed, trainer)
        spec = json.dumps({"overrides": SETTINGS[name], "seed": seed, "trainer": trainer})
        cmd = [sys.executable, "-m", "benchmarks.bench_sac", "--one", spec]
        cmd += ["--eval_every", str(args.eval_every)]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(f"{name} seed {seed} {trainer}: FAILED\n{proc.stderr[-2000:]}", flush=True)
            failed.append({"setting": name, "seed": seed, "trainer": trainer,
                           "exit_code": proc.returncode})  # fmt: skip
            continue
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        result["setting"] = name
        results.append(result)
        if result["solved"]:
            print(
                f"{name:<28} seed {seed} {trainer:<5}: solved at {result['env_steps']:>6d} "
                f"steps, {result['solve_s']:6.1f} s from the trainer's start "
                f"({result['process_s']:6.1f} s with imports; first eval, i.e. compile + "
                f"pre-fill, at {result['first_eval_s']:.1f} s), return "
                f"{result['final_return']:.1f}",
                flush=True,
            )
        else:
            print(
                f"{name:<28} seed {seed} {trainer:<5}: NOT solved in {result['env_steps']} "
                f"steps "
                f"(last return {result['final_return']:.1f})",
                flush=True,
            )
    if args.out:
        from benchmarks.common import write_json

        write_json(args.out, {"threshold": THRESHOLD, "results": results, "failed": failed})
    if failed:  # recorded above; the exit code says so too (make bench stops on it)
        print(f"bench_sac: {len(failed)} run(s) failed", flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
