"""Real env steps to solve, and wall time per iteration by stage, of the closed MBRL loop
(controllers acting and the distilled policy acting), beside SAC's env steps to the same bar
measured in the same run.

Run from the repository root::

    .venv/bin/python -m benchmarks.bench_mbrl [--seeds 0,1,2,3,4] [--acting controllers,policy] \\
        [--qube] [--qube_seeds 0,1,2,3,4] [--no-sac] [--quick] [--out FILE.json]

* **mbrl-pendulum** with its defaults for each seed and each ``--acting``:
  ``solved_at_env_steps`` (the real steps, exploration included, when the loop's bar is met)
  and the mean wall seconds per iteration of each stage (fit, I2C, distil, act = real
  roll-outs, eval), from the run's ``metrics.json``. Controllers: all 10 evaluation episodes
  from their own starts up with a mean cost of at most 150. Policy: the one distilled policy
  up from all 20 starts of the env's distribution and at least 19 of 20 spread starts, mean
  cost at most 150; its last policy is then run from 100 fresh spread starts (``evaluate
  --policy sngp ... --episodes 100 --starts spread --seed 7``): ``spread100_up``.
* **mbrl-qube** (``--qube``) likewise on Qube-100 (solved: 10/10 up from the env's reset and a
  mean return of at least 90 % of SAC's 520.8), the controllers acting for each of
  ``--qube_seeds`` (default 0-4: the seed table), the policy acting for the first of them
  only (not solved yet on the Qube; each run goes to the budget). Every row records its
  ``best_score`` (the best mean evaluation return, or cost), so an unsolved seed still says
  how far it got.
* **SAC** (unless ``--no-sac``): ``pendulum-sac``'s and ``qube-sac``'s settings (Qube-100:
  brax's entropy settings), evaluated every ``--sac_eval_every`` env steps on 10 episodes of
  the deterministic policy; the env steps of the first evaluation whose mean meets the same
  cost or return bar. This bar omits the "all up" half of the loop's criterion (brax's
  evaluation reports only the mean), so it is, if anything, lenient to SAC.

The JSON holds per system and acting ``loop_steps`` and ``loop_wall_s`` (lists over seeds)
beside the per-seed rows, and ``sac_steps``/``sac_wall_s``. Both wall times are to the bar:
SAC's from ``train_sac``'s call to its first evaluation at the bar, the loop's from
``experiments.run.main``'s call to its first solving row in ``loop.jsonl`` (``None`` when
unsolved); ``run_wall_s`` is the loop's whole run (iterations past the solve, figures).
Every loop run passes ``--reference false``: the true-dynamics reference plan is a
diagnostic the loop does not use, so its seconds are not the loop's.

``--quick`` (``make bench QUICK=1``) is a smoke test of the same runs and JSON on tiny
settings (:data:`QUICK_LOOP`: one iteration of a tiny model, plan and policy; seed 0 unless
``--seeds``; SAC for :data:`QUICK_SAC_STEPS` steps, evaluated every 500): nothing is solved
and the figures mean nothing; it checks that every path runs and writes its keys.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

STAGES = ("fit_s", "plan_s", "distil_s", "act_s", "eval_s")
#: ``--quick``: the closed loops' options (both systems, both actings): one iteration of a
#: tiny exploration, model, plan and policy (the sizes of tests/test_experiments_mbrl.py)
QUICK_LOOP = ["--iterations", "1", "--explore_episodes", "2", "--explore_horizon", "50"]
QUICK_LOOP += ["--episodes", "1", "--initial_states", "2", "--dynamics.epochs", "2"]
QUICK_LOOP += ["--dynamics.layers", "1", "--dynamics.hidden", "16", "--dynamics.num_features", "16"]
QUICK_LOOP += ["--max_iterations", "2"]
QUICK_LOOP += ["--reference", "false", "--plan_states", "2", "--eval_states", "2"]
QUICK_LOOP += ["--dagger_rounds", "1", "--policy.epochs", "2", "--dagger_buffer", "1000"]
QUICK_LOOP += ["--policy.hidden", "16", "--policy.layers", "1", "--policy.num_features", "16"]
#: ``--quick``: SAC's env steps (and replay pre-fill) on each system
QUICK_SAC_STEPS, QUICK_SAC_PREFILL = 1000, 500


class _SolvedError(Exception):
    pass


def mbrl(name: str, seed: int, args: list[str]) -> dict:
    """One run of experiment ``name``: steps to solve and the per-stage mean seconds.

    Always with ``--reference false``: the true-dynamics reference plan is a diagnostic the
    loop never uses (the experiments' own runs log it), so it is not timed as the loop's."""
    from experiments.run import main

    if "--reference" not in args:
        args = [*args, "--reference", "false"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        t0, t0_unix = time.perf_counter(), time.time()
        rc = main([name, "--seed", str(seed), *args, "--quiet", "--out", str(out)])
        wall = time.perf_counter() - t0
        if rc != 0:
            return {"seed": seed, "failed": rc}
        metrics = json.loads((out / "metrics.json").read_text())
        history = metrics["history"]
        solve_wall = _solve_wall_s(out / "loop.jsonl", t0_unix)
        spread100 = None
        if metrics.get("acting") == "policy":
            spread100 = _spread100(name, out / f"iter_{len(history)}" / "policy")
    stages = {s: sum(h[s] for h in history) / len(history) for s in STAGES if s in history[0]}
    compiles = {  # XLA programs compiled per stage, summed over the run, and their seconds
        s[:-2]: [sum(h.get(f"{s[:-2]}_compiles", 0) for h in history),
                 round(sum(h.get(f"{s[:-2]}_compile_s", 0.0) for h in history), 2)]
        for s in STAGES if s in history[0]
    }  # fmt: skip
    last = history[-1]
    scores = metrics.get("eval_return") or metrics.get("eval_cost") or []
    best = (max if "eval_return" in metrics else min)(scores) if scores else None
    row = {
        "seed": seed,
        "acting": metrics.get("acting", "controllers"),
        "solved": metrics["solved"],
        "solved_at_env_steps": metrics["solved_at_env_steps"],
        "iterations": len(history),
        "best_score": best,
        "final_n_success": last["n_success"],
        "final_eval_success": {
            k[len("eval_success_") :]: v for k, v in last.items() if k.startswith("eval_success_")
        },
        "wall_s": wall,
        "solve_wall_s": solve_wall,
        "per_iteration_s": stages,
        "compiles_and_seconds": compiles,
    }
    if spread100 is not None:
        row["spread100_up"] = spread100
    return row


def _solve_wall_s(rows_file: Path, t0_unix: float) -> float | None:
    """Seconds from the run's start to the row of the first solving iteration (``None``
    if none solved): the loop's time to the bar, as SAC's is to its first evaluation at
    the bar. It leaves out what follows the solve (iterations past it with
    ``--after_solved``, the end-of-run figures) but counts all before it: imports are
    already done, the env, the exploration, every compile, every evaluation and, unless
    ``--reference false``, the true-dynamics reference plan."""
    for line in rows_file.read_text().splitlines():
        row = json.loads(line)
        if row.get("solved"):
            return row["wall_time"] - t0_unix
    return None


def _spread100(name: str, policy_dir: Path) -> int:
    """Episodes of 100 swung up and held by the stored policy from 100 spread starts: the
    starts of ``evaluate --starts spread --seed 7`` (:func:`jmbrl.loop.spread_states` from
    the evaluation's start key)."""
    from jmbrl.envs import make
    from jmbrl.loop import evaluate, evaluation_keys, spread_states
    from jmbrl.loop.stored import load_stored_policy

    stored = load_stored_policy("sngp", str(policy_dir))  # with its catch, if it acted so
    env = make(stored.env_id, **({"reward": "modified"} if name == "mbrl-qube" else {}))
    keys = evaluation_keys(7)
    ev = evaluate(env, stored.policy, spread_states(env, keys.x0, 100), keys.rollouts)
    return int(ev.success.sum())


def sac(kind: str, seed: int, eval_every: int, quick: bool = False) -> dict:
    """SAC's env steps to the bar (``kind``: ``pendulum`` or ``qube``); ``quick``: only
    :data:`QUICK_SAC_STEPS` steps."""
    from experiments.sac_common import SAC_RETURNS, PendulumSACConfig, QubeSACConfig
    from jmbrl.agents.sac import train_sac
    from jmbrl.envs import make

    if kind == "pendulum":
        settings = PendulumSACConfig(seed=seed, steps=40_000)
        env, bar = make("Pendulum-v0"), -150.0
    else:
        settings = QubeSACConfig(
            env="Qube-100-v0",
            reward="modified",
            steps=300_000,
            alpha_learning_rate=3e-4,
            target_entropy=math.nan,
            seed=seed,
        )
        env, bar = make("Qube-100-v0", reward="modified"), 0.9 * SAC_RETURNS["Qube-100-v0"]
    import dataclasses

    if quick:
        settings = dataclasses.replace(
            settings, steps=QUICK_SAC_STEPS, min_replay_size=QUICK_SAC_PREFILL
        )
    config = dataclasses.replace(settings.sac_config(), num_evals=settings.steps // eval_every + 1)
    curve = []
    t0 = time.perf_counter()

    def progress(step, m):
        curve.append((int(step), float(m["eval/episode_reward"])))
        if curve[-1][1] >= bar:
            raise _SolvedError

    try:
        train_sac(env, config, on_eval=progress, log=None)
        solved = False
    except _SolvedError:
        solved = True
    wall = time.perf_counter() - t0  # to the bar, if met: it stops there
    return {
        "seed": seed,
        "bar": bar,
        "solved": solved,
        "solved_at_env_steps": curve[-1][0] if solved else None,
        "wall_s": wall,
        "solve_wall_s": wall if solved else None,
        "curve": curve,
    }


def _table(name: str, rows: list[dict]) -> None:
    print(f"\n{name}")
    for r in rows:
        if "failed" in r:
            print(f"  seed {r['seed']}: FAILED (exit code {r['failed']})")
            continue
        stages = r.get("per_iteration_s")
        times = (
            "  per iteration: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in stages.items())
            if stages
            else ""
        )
        extra = f", {r['spread100_up']}/100 spread starts up" if "spread100_up" in r else ""
        print(
            f"  seed {r['seed']}: solved {r['solved']} at {r['solved_at_env_steps']} real steps"
            f"{_seconds(r)}{extra}{times}",
            flush=True,
        )


def _seconds(r: dict) -> str:
    solve = r.get("solve_wall_s")
    to_solve = f"{solve:.0f} s to the solve, " if solve is not None else ""
    return f" ({to_solve}{r['wall_s']:.0f} s the whole run)"


def main(argv=None) -> int:
    from benchmarks.common import short_machine_info, write_json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", help="pendulum seeds (default 0,1,2,3,4; --quick: 0)")
    parser.add_argument("--acting", default="controllers,policy", help="what acts, each")
    parser.add_argument("--qube", action="store_true", help="also mbrl-qube")
    parser.add_argument(
        "--qube_seeds", help="mbrl-qube seeds, controllers acting (default 0,1,2,3,4; --quick: 0)"
    )
    parser.add_argument("--qube_args", default="", help="extra mbrl-qube options")
    parser.add_argument("--no-sac", dest="sac", action="store_false", help="skip SAC")
    parser.add_argument("--sac_eval_every", type=int, help="default 1000 (--quick: 500)")
    parser.add_argument("--quick", action="store_true", help="tiny settings: a smoke test")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    if args.seeds is None:
        args.seeds = "0" if args.quick else "0,1,2,3,4"
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if args.qube_seeds is None:
        args.qube_seeds = "0" if args.quick else "0,1,2,3,4"
    qube_seeds = [int(s) for s in args.qube_seeds.split(",") if s]
    actings = [a for a in args.acting.split(",") if a]
    eval_every = args.sac_eval_every
    if eval_every is None:
        eval_every = 500 if args.quick else 1000
    loop = QUICK_LOOP if args.quick else []
    print(
        f"bench_mbrl: {os.cpu_count()} cores, seeds {seeds}, acting {actings}"
        + (" (--quick: tiny settings)" if args.quick else ""),
        flush=True,
    )
    results = {"machine": short_machine_info("models"), "pendulum": {}, "qube": {}, "sac": []}
    for acting in actings:
        rows = results["pendulum"].setdefault(acting, [])
        for seed in seeds:
            rows.append(mbrl("mbrl-pendulum", seed, [*loop, "--acting", acting]))
            _table(f"mbrl-pendulum --acting {acting}", rows[-1:])
    if args.qube:
        for acting in actings:
            rows = results["qube"].setdefault(acting, [])
            for seed in qube_seeds if acting == "controllers" else qube_seeds[:1]:
                extra = [*loop, "--acting", acting, *args.qube_args.split()]
                rows.append(mbrl("mbrl-qube", seed, extra))
                _table(f"mbrl-qube --acting {acting}", rows[-1:])
    if args.sac:
        pendulum = sac("pendulum", 0, eval_every, args.quick)
        results["sac"].append({"env": "Pendulum-v0", **pendulum})
        if args.qube:
            every = eval_every if args.quick else 10 * eval_every
            results["sac"].append({"env": "Qube-100-v0", **sac("qube", 0, every, args.quick)})
        _table("SAC (first evaluation meeting the bar)", results["sac"])
    _summaries(results)
    if args.out:
        write_json(args.out, results)
    failed = [
        f"{system} --acting {acting} seed {r['seed']}"
        for system in ("pendulum", "qube")
        for acting, rows in results[system].items()
        for r in rows
        if "failed" in r
    ]
    if failed:  # recorded in the JSON above; the exit code says so too
        print(f"bench_mbrl: {len(failed)} loop run(s) failed: {', '.join(failed)}")
        return 1
    return 0


def _summaries(results: dict) -> None:
    """``loop_steps``/``loop_wall_s`` per system and acting (lists over seeds) and
    ``sac_steps``/``sac_wall_s`` per env, so that a table can be rebuilt from the JSON."""
    summary = {}
    for system in ("pendulum", "qube"):
        for acting, rows in results[system].items():
            summary[f"{system}_{acting}"] = {
                "loop_steps": [r.get("solved_at_env_steps") for r in rows],
                "loop_wall_s": [r.get("solve_wall_s") for r in rows],
                "run_wall_s": [r.get("wall_s") for r in rows],
            }
    for r in results["sac"]:
        summary[f"sac_{r['env']}"] = {
            "sac_steps": r["solved_at_env_steps"],
            "sac_wall_s": r["wall_s"],
        }
    results["summary"] = summary


if __name__ == "__main__":
    raise SystemExit(main())
