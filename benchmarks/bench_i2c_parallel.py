"""I2C in parallel over time against the sequential pass: one iteration, for N initial states.

Run from the repository root (results go in BENCHMARKS.md, "I2C in parallel over time")::

    .venv/bin/python -m benchmarks.bench_i2c_parallel [--sizes 1,10] [--horizons 200]
        [--reps 5] [--out FILE.json]

The thesis pendulum of ``bench_i2c`` (T = 200, cubature dynamics, Gauss-Hermite 3 nudge,
Polyak temperature, float32). For each strategy (``I2CConfig(time_parallel=False/True)``) and
each N it times, compiled, after one warm-up call:

* ``iteration``: :attr:`I2CSolver.update` from the initial state, one whole I2C iteration
  (filter and smoother, controller update, evaluation pass, temperature);
* ``filter_smoother``: the part the strategy replaces, the sequential ``forward`` + ``smooth``
  passes or :func:`jmbrl.control.i2c_parallel.parallel_posterior` (its linearisation
  included).

The associative scans have ``2 ceil(log2 T)`` levels each (16 at T = 200) against the
sequential scans' ``T`` steps, and about twice the arithmetic; on a CPU with two cores the
levels cannot run their elements side by side for long, so the sequential pass is expected to
be faster there (the point of the parallel form is a GPU's many lanes).
"""

from __future__ import annotations

import argparse
import math
import os

import jax

from benchmarks.bench_i2c import _problem  # the thesis pendulum, as bench_i2c times it
from benchmarks.common import compile_and_time, cpu_model, loadavg, short_machine_info, write_json
from jmbrl.control import I2CConfig, make_i2c_solver, temperature
from jmbrl.envs import pendulum


def bench(n: int, horizon: int, parallel: bool, reps: int) -> dict:
    """One strategy at one size: compile and median times of an iteration and of the
    filter/smoother part."""
    from jmbrl.control.i2c import _bounds, _make_batched_passes
    from jmbrl.control.i2c_parallel import parallel_posterior

    p, problem = _problem()
    config = I2CConfig(
        horizon=horizon, temperature=temperature.Polyak(), threshold=0.0, max_iterations=2,
        time_parallel=parallel,
    )  # fmt: skip
    keys = jax.random.split(jax.random.key(0), n)
    x0 = jax.vmap(lambda k: pendulum.sample_initial_state(p, k))(keys)
    solver = make_i2c_solver(problem, config)
    state = jax.block_until_ready(jax.jit(solver.init)(x0))
    it = compile_and_time(solver.update, state, reps=reps)

    passes = _make_batched_passes(problem, config)
    low, high = _bounds(problem, state.alpha.dtype)

    def filter_smoother(state):
        if parallel:
            prior, nudged = state.linearisation
            args = (state.optimised, state.s0, state.alpha, prior, low, high)
            return parallel_posterior(problem, config, *args, dynamics_at=nudged)[0]
        return passes.smooth(passes.forward(state.optimised, state.s0, state.alpha, low, high))

    fs = compile_and_time(filter_smoother, state, reps=reps)
    return {
        "strategy": "parallel" if parallel else "sequential",
        "n": n,
        "horizon": horizon,
        "scan_steps": 2 * math.ceil(math.log2(horizon)) if parallel else horizon,
        "compile_iteration_s": it.compile_s,
        "iteration_s": it.median_s,
        "best_iteration_s": it.min_s,
        "filter_smoother_s": fs.median_s,
        "best_filter_smoother_s": fs.min_s,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,10", help="comma list of N")
    parser.add_argument("--horizons", default="200", help="comma list of T")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    info = short_machine_info("i2c")
    info["cpu_model"] = cpu_model()
    info["backend"] = jax.default_backend()
    print(
        f"bench_i2c_parallel: jax {jax.__version__}, {jax.default_backend()}, "
        f"{os.cpu_count()} cores, float32 ({info['cpu_model']})"
    )
    rows = []
    for horizon in (int(t) for t in args.horizons.split(",")):
        for n in (int(s) for s in args.sizes.split(",")):
            pair = [bench(n, horizon, parallel, args.reps) for parallel in (False, True)]
            seq, par = pair
            for r in pair:
                print(
                    f"  T = {horizon:5d} N = {n:6d} {r['strategy']:>10s}: iteration "
                    f"{r['iteration_s'] * 1e3:8.2f} ms (filter+smoother "
                    f"{r['filter_smoother_s'] * 1e3:8.2f} ms, {r['scan_steps']} scan steps), "
                    f"compile {r['compile_iteration_s']:.1f} s",
                    flush=True,
                )
            speedup = seq["iteration_s"] / par["iteration_s"]
            print(f"  T = {horizon:5d} N = {n:6d} parallel speed-up per iteration: {speedup:.2f}x")
            rows.extend(pair)
    info["load_average_end"] = loadavg()
    if args.out:
        write_json(args.out, {"machine": info, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
