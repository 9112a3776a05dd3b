"""I2C on the thesis pendulum: compile time, time per iteration and total, for N initial states.

Run from the repository root (results go in BENCHMARKS.md)::

    .venv/bin/python -m benchmarks.bench_i2c [--quick] [--sizes 1,10,100,1000] [--out FILE.json]

The problem of thesis §5.1.5 with the true dynamics: T = 200, cubature for the dynamics,
Gauss-Hermite order 3 for the cost nudge, the Polyak temperature, float32. Every size runs a
fixed number of iterations (``threshold = 0``) so that the time per iteration is comparable,
each in a fresh process; "total" is compile plus that many iterations. iLQR
(:func:`jmbrl.control.lqr.ilqr`, vmapped over the same initial states, action bounds +-2) is
timed on the same problem, started from
zero actions and from the energy swing-up controller's actions.

Targets, against the original PyTorch implementation on the Xeon this project first ran on
(0.33-0.60 s per iteration at N = 10, about 2.0 s at N = 1000, 1 thread): N = 10 at least 50x
faster per iteration (6-10 ms) and under 3 s for a whole 16-iteration run including compile
(issue 3); N = 1000 at least 20x faster, 100 ms per iteration (issue 28; issue 3 asked 13x).
The original cannot run here (no PyTorch), so the ratios printed are against those recorded
times, not a same-run measurement.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp

from benchmarks.common import compile_and_time, loadavg, short_machine_info, write_json
from jmbrl.control import I2CConfig, Problem, make_i2c, temperature
from jmbrl.envs import pendulum

ORIGINAL_PER_ITER_S = {10: (0.33, 0.60), 1000: (2.0, 2.0)}
TARGET_PER_ITER_S = {10: 0.010, 1000: 0.100}
TARGET_TOTAL_10_S = 3.0
THESIS_ITERATIONS = 16  # the original's run at N = 10 (docs/original-implementation.md §6)


def _problem():
    p = pendulum.thesis_params()
    return p, Problem(
        functools.partial(pendulum.dynamics, p),
        functools.partial(pendulum.cost, p),
        state_dim=2,
        action_dim=1,
        action_low=-2.0,
        action_high=2.0,
    )


def bench_i2c(n: int, iterations: int, reps: int) -> dict:
    p, problem = _problem()
    config = I2CConfig(temperature=temperature.Polyak(), threshold=0.0, max_iterations=iterations)
    keys = jax.random.split(jax.random.key(0), n)
    x0 = jax.vmap(lambda k: pendulum.sample_initial_state(p, k))(keys)
    t = compile_and_time(make_i2c(problem, config), x0, reps=reps)
    return {
        "n": n,
        "iterations": iterations,
        "compile_s": t.compile_s,
        "run_s": t.median_s,
        "best_run_s": t.min_s,
        "per_iteration_s": t.median_s / iterations,
        "total_s": t.compile_s + t.median_s,
    }


def bench_ilqr(n: int, reps: int, warm: bool) -> dict:
    """iLQR from zero actions, or warm-started with the energy swing-up's actions."""
    from jmbrl.control.lqr import ilqr
    from jmbrl.envs.rollout import rollout_dynamics

    p, problem = _problem()
    keys = jax.random.split(jax.random.key(0), n)
    x0 = jax.vmap(lambda k: pendulum.sample_initial_state(p, k))(keys)
    horizon = int(p.horizon)

    def swing_up(key, x, t):
        return pendulum.swing_up_policy(p, pendulum.observe(p, x))

    def solve(x):
        if warm:
            u0 = rollout_dynamics(problem.dynamics, swing_up, x, jax.random.key(0), horizon).actions
        else:
            u0 = jnp.zeros((horizon, 1))
        u0 = jnp.clip(u0, -2.0, 2.0)
        return ilqr(problem.dynamics, problem.cost, x, u0, action_low=-2.0, action_high=2.0)

    t = compile_and_time(jax.vmap(solve), x0, reps=reps, keep_output=True)
    iters = int(jnp.max(t.output.iterations))
    return {
        "n": n,
        "start": "swing-up" if warm else "zeros",
        "compile_s": t.compile_s,
        "run_s": t.median_s,
        "iterations_max": iters,
        "per_iteration_s": t.median_s / max(iters, 1),
        "mean_cost": float(jnp.mean(t.output.cost)),
    }


def _fresh_process(n: int, iterations: int, reps: int) -> dict:
    """:func:`bench_i2c` in a new Python process, so the compile time is what a user's first
    run sees (a compile in a process that already compiled other sizes took 10-20 % longer)."""
    cmd = [sys.executable, "-m", "benchmarks.bench_i2c", "--one", str(n)]
    cmd += ["--iterations", str(iterations), "--reps", str(reps)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)  # one size, JSON to stdout
    parser.add_argument("--reps", type=int, default=5, help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true", help="sizes 1,10 and fewer repetitions")
    parser.add_argument("--sizes", default="1,10,100,1000", help="comma list of N")
    parser.add_argument("--iterations", type=int, default=THESIS_ITERATIONS)
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    if args.one is not None:
        print(json.dumps(bench_i2c(args.one, args.iterations, args.reps)))
        return 0
    sizes = [1, 10] if args.quick else [int(s) for s in args.sizes.split(",")]
    reps = 2 if args.quick else 5
    info = short_machine_info("i2c")
    print(f"bench_i2c: jax {jax.__version__}, {os.cpu_count()} cores, float32, T = 200")
    rows, ilqr_rows = [], []
    for n in sizes:
        r = _fresh_process(n, args.iterations, reps if n < 1000 else max(2, reps // 2))
        rows.append(r)
        line = (
            f"  I2C  N = {n:5d}: compile {r['compile_s']:5.2f} s, {r['iterations']} iterations "
            f"{r['run_s']:.3f} s = {r['per_iteration_s'] * 1e3:7.1f} ms/iteration, "
            f"total {r['total_s']:.2f} s"
        )
        if n in TARGET_PER_ITER_S:
            lo, hi = ORIGINAL_PER_ITER_S[n]
            ok = r["per_iteration_s"] <= TARGET_PER_ITER_S[n]
            line += (
                f"  ({lo / r['per_iteration_s']:.0f}-{hi / r['per_iteration_s']:.0f}x the "
                f"original; target <= {TARGET_PER_ITER_S[n] * 1e3:.0f} ms: "
                f"{'PASS' if ok else 'FAIL'})"
            )
        if n == 10:
            line += f"; total target < {TARGET_TOTAL_10_S} s: "
            line += "PASS" if r["total_s"] < TARGET_TOTAL_10_S else "FAIL"
        print(line, flush=True)
    for warm in (False, True):
        for n in sizes:
            r = bench_ilqr(n, reps if n < 1000 else 2, warm)
            ilqr_rows.append(r)
            print(
                f"  iLQR ({r['start']:>8s}) N = {n:5d}: compile {r['compile_s']:5.2f} s, "
                f"run {r['run_s']:.3f} s "
                f"({r['iterations_max']} iterations max, "
                f"{r['per_iteration_s'] * 1e3:.1f} ms each), "
                f"mean cost {r['mean_cost']:.1f}",
                flush=True,
            )
    info["load_average_end"] = loadavg()
    if args.out:
        write_json(args.out, {"machine": info, "i2c": rows, "ilqr": ilqr_rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
