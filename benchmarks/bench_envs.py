"""Environment throughput: jitted ``lax.scan`` roll-outs against gymnasium's ``Pendulum-v1``.

Run from the repository root::

    .venv/bin/python -m benchmarks.bench_envs [--quick] [--cores N] [--malloc retain|glibc]
        [--out FILE.json]

What is measured (all in one process, on this machine, in this run):

* **jmbrl roll-outs.** For the thesis pendulum (``Pendulum-v0``, 200 steps) and the Qube
  (``Qube-500-v0``, 3000 steps) at batch sizes 1, 64, 1024 and 16384:

  - ``env``: ``jax.jit(jax.vmap(lambda k: rollout(env, policy, k, T, initial=False),
    out_axes=1))`` over split keys: the full :class:`~jmbrl.envs.Trajectory` (brax ``State`` in
    the scan carry, reward, done, observation) in the scan's own time-major ``[T, B, ...]``
    layout, the batch layout ``rollout``'s docstring recommends.
  - ``env batch-last``: ``rollout(BatchLastEnv(env, B), policy, key, T, initial=False)``:
    the same brax env and full trajectory, with the ``B`` environments stepped as one set of
    ``[n, B]`` arrays (``jmbrl.envs.BatchLastEnv``, equal to the vmapped env: tested) instead
    of ``vmap``'s ``[B, n]``; outputs ``[T, n, B]``.
  - ``dynamics``: the same through ``rollout_dynamics`` with the bare ``dynamics`` and
    ``cost`` of the env module and a key-dependent initial state, to show the overhead of
    the brax ``State`` path.

  The policy is a linear feedback on the observation (on the state for ``dynamics``), written
  elementwise: it depends on the observation, so XLA cannot fold the roll-out into a constant,
  and it costs a few multiply-adds, so the environment, not the policy, is measured.
  Compile time (trace + lower, and XLA compile) is timed apart with ``.lower(...).compile()``;
  then the compiled call is run once to warm up and repeated (at least ``min_reps`` times and
  ``min_total_s`` seconds), each call timed with ``jax.block_until_ready``. Reported:
  median and best call time, ``steps/s = batch * T / median`` (env steps; the Qube-500
  has one simulation substep per control step), process CPU time over wall time (about 2:
  XLA ran on both cores; about 1: one core; well below 1: the process waited for a core,
  i.e. other load), and minor page faults per call (fresh output buffers).

* **Variants at batch 1024** (full run; to explain the numbers, not part of the targets; the
  local copies of ``rollout`` are made here and checked equal to ``rollout``):

  - ``env unroll=k``: ``lax.scan(..., unroll=k)`` for k in 1, 2, 4, 8 (``rollout`` has no
    ``unroll`` option);
  - ``env rewards-only``: only the summed reward returned, no trajectory written;
  - ``env random policy``: a uniform-random action from the step key (threefry in the loop);
  - ``env batch-major``: ``rollout`` with the initial state prepended and ``vmap``'s default
    ``out_axes=0`` (``[B, T+1, ...]``): XLA copies the whole trajectory after the loop;
  - ``dynamics trailing [n,B]``: ``rollout_dynamics`` with the batch on the trailing axis
    (states ``[n, B]`` instead of ``vmap``'s ``[B, n]``; the pure functions index ``x[i]``, so
    they take it as is).

* **gymnasium** ``Pendulum-v1``: one env from ``gymnasium.make`` stepped with random actions
  (``action_space.sample()`` per step, and actions drawn in advance, which is the env's own
  step rate), reset at truncation, for a few seconds; ``gymnasium.vector.SyncVectorEnv`` with
  16 and 64 envs (steps/s counting env steps, i.e. ``num_envs`` per ``step`` call). The single
  env is measured again at the end to show drift from other load on the machine.
* **jmbrl's gymnasium ids, one env**: ``gymnasium.make("jmbrl/Pendulum-v0")`` (the thesis
  pendulum) and ``"jmbrl/GymPendulum-v1"`` (``Pendulum-v1``'s physics) stepped the same way,
  right after gymnasium's own (each env reset and stepped 10 times first, so that the
  compile of jmbrl's step is not timed).

Targets (the issue, on the 2-core machine): pendulum env roll-outs at batch 1024 at least
1000x gymnasium's single-env step rate (the faster of the single-env measurements is used, the
stricter choice); Qube env roll-outs at batch 1024 at least 1e7 steps/s. Both use the median
and the faster of the two env layouts (``env``, ``env batch-last``), which return the same
trajectory. One ``jmbrl/Pendulum-v0`` gymnasium env fed pre-drawn actions at least 2e4
steps/s (issue 26; printed beside gymnasium's ``Pendulum-v1`` of the same run).

Process settings (recorded in the JSON's ``machine``):

* ``--malloc retain`` (default) calls :func:`jmbrl.utils.runtime.retain_freed_memory` first:
  without it glibc may map and unmap every call's output buffers (whether it does depends on
  its adaptive threshold, i.e. on what the process allocated before), and then the page
  faults (about 1600, i.e. about 2 ms, per 1024 x 200 pendulum roll-out) cost more than the
  roll-out; ``--malloc glibc`` measures glibc's own settings.
* ``--cores N`` pins the whole process, gymnasium included, to N CPUs before JAX starts.
  With ``--cores 1`` XLA's CPU client gets a one-thread pool and runs each loop iteration's
  handful of microsecond kernels in the calling thread; with two threads it hands some of
  them to the other thread, which costs more than they take (BENCHMARKS.md). ``make bench``
  runs both the default and ``--cores 1``.

``--quick`` (batches 1, 64, 1024, short timings, no variants) is a smoke test of well under a
minute. Timing is sensitive to other processes on the machine: the load average at start and
end is printed and stored.
"""

from __future__ import annotations

import argparse
import functools
import gc
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.common import (
    elapsed_s,
    fmt_rate,
    loadavg,
    log,
    machine_info,
    print_table,
    write_json,
)

PENDULUM_TARGET_RATIO = 1000.0
QUBE_TARGET_STEPS_PER_S = 1e7
GYM_SINGLE_TARGET_STEPS_PER_S = 2e4
#: jmbrl's gymnasium ids measured as single envs beside gymnasium's Pendulum-v1
JMBRL_GYM_IDS = ("jmbrl/Pendulum-v0", "jmbrl/GymPendulum-v1")
TARGET_BATCH = 1024


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EnvSpec:
    """One benchmarked environment.

    ``obs_gains`` / ``state_gains``: the linear feedback ``u = -sum_i g_i obs_i`` (resp. on the
    state for the ``dynamics`` path); ``action_max`` bounds the random policy of the variants.
    """

    name: str
    env_id: str
    module_name: str
    horizon: int
    obs_gains: tuple[float, ...]
    state_gains: tuple[float, ...]
    action_max: float


ENV_SPECS = (
    EnvSpec(
        name="pendulum",
        env_id="Pendulum-v0",
        module_name="pendulum",
        horizon=200,
        obs_gains=(0.1, 1.0, 0.1),  # (cos th, sin th, th_dot)
        state_gains=(0.5, 0.1),  # (th, th_dot)
        action_max=2.0,
    ),
    EnvSpec(
        name="qube",
        env_id="Qube-500-v0",
        module_name="qube",
        horizon=3000,
        obs_gains=(0.1, 1.0, 0.1, 1.0, 0.05, 0.05),  # (cos th, sin th, cos al, sin al, dots)
        state_gains=(1.0, 0.1, 0.05, 0.01),  # (th, al, th_dot, al_dot)
        action_max=5.0,
    ),
)


@dataclass(frozen=True)
class Config:
    batch_sizes: tuple[int, ...]
    envs: tuple[str, ...]
    min_reps: int
    max_reps: int
    min_total_s: float
    gym_seconds: float
    gym_vector_sizes: tuple[int, ...]
    variants: bool
    quick: bool


def make_config(args: argparse.Namespace) -> Config:
    if args.quick:
        cfg = dict(
            batch_sizes=(1, 64, 1024),
            min_reps=2,
            max_reps=10,
            min_total_s=0.2,
            gym_seconds=0.5,
            variants=False,
        )
    else:
        cfg = dict(
            batch_sizes=(1, 64, 1024, 16384),
            min_reps=3,
            max_reps=50,
            min_total_s=1.0,
            gym_seconds=3.0,
            variants=True,
        )
    if args.batch_sizes:
        cfg["batch_sizes"] = tuple(int(b) for b in args.batch_sizes.split(","))
    if args.reps is not None:
        cfg["min_reps"] = args.reps
    if args.gym_seconds is not None:
        cfg["gym_seconds"] = args.gym_seconds
    if args.no_variants:
        cfg["variants"] = False
    if args.variants:
        cfg["variants"] = True
    envs = tuple(args.envs.split(",")) if args.envs else tuple(s.name for s in ENV_SPECS)
    unknown = set(envs) - {s.name for s in ENV_SPECS}
    if unknown:
        raise SystemExit(f"unknown env(s) {sorted(unknown)}; choose from pendulum, qube")
    return Config(
        envs=envs,
        gym_vector_sizes=(16, 64),
        quick=bool(args.quick),
        **cfg,  # type: ignore[arg-type]
    )


# --------------------------------------------------------------------------------------------
# jmbrl roll-outs
# --------------------------------------------------------------------------------------------


def linear_policy(gains: tuple[float, ...]) -> Callable:
    """``policy(key, obs, t) = -sum_i gains[i] * obs[i]`` as ``[1]`` (or ``[1, B]``).

    Elementwise (no ``dot``) so it fuses with the step; indexing ``obs[i]`` also works for a
    trailing batch axis (``obs [o, B]``).
    """
    gains = tuple(float(g) for g in gains)

    def policy(key, obs, t):
        del key, t
        u = gains[0] * obs[0]
        for i, g in enumerate(gains[1:], start=1):
            u = u + g * obs[i]
        return (-u)[None]

    return policy


def uniform_policy(action_max: float) -> Callable:
    """Uniform random action in ``[-action_max, action_max]`` from the step key."""
    import jax

    def policy(key, obs, t):
        del t
        return jax.random.uniform(key, (1,), obs.dtype, -action_max, action_max)

    return policy


def rollout_unrolled(env, policy, key, horizon: int, unroll: int):
    """:func:`jmbrl.envs.rollout` with ``lax.scan(..., unroll=unroll)`` (measured here only)."""
    import jax
    import jax.numpy as jnp

    from jmbrl.envs.rollout import Trajectory

    key_reset, key_policy = jax.random.split(key)
    state = env.reset(key_reset)

    def _step(carry, t):
        action = policy(jax.random.fold_in(key_policy, t), carry.obs, t)
        nxt = env.step(carry, action)
        return nxt, (nxt.pipeline_state, nxt.obs, action, nxt.reward, nxt.done)

    _, (xs, obs, actions, rewards, dones) = jax.lax.scan(
        _step, state, jnp.arange(horizon), unroll=unroll
    )
    return Trajectory(
        states=jnp.concatenate([state.pipeline_state[None], xs]),
        observations=jnp.concatenate([state.obs[None], obs]),
        actions=actions,
        rewards=rewards,
        dones=dones,
    )


def _env_and_module(spec: EnvSpec):
    import jmbrl.envs as jenvs

    return jenvs.make(spec.env_id), getattr(jenvs, spec.module_name)


def build_batched(spec: EnvSpec, path: str, horizon: int) -> Callable:
    """A function ``keys [B] -> outputs`` (to be jitted) for one path / variant."""
    import jax

    from jmbrl.envs import rollout, rollout_dynamics

    env, mod = _env_and_module(spec)
    params = env.params
    obs_policy = linear_policy(spec.obs_gains)
    state_policy = linear_policy(spec.state_gains)
    dyn = functools.partial(mod.dynamics, params)
    cost = functools.partial(mod.cost, params)

    if path == "env":
        return jax.vmap(lambda k: rollout(env, obs_policy, k, horizon, initial=False), out_axes=1)
    if path == "env batch-last":
        from jmbrl.envs import BatchLastEnv

        def batch_last(keys):
            batched = BatchLastEnv(env, keys.shape[0])
            return rollout(batched, obs_policy, keys[0], horizon, initial=False)

        return batch_last
    if path == "env batch-major":
        return jax.vmap(lambda k: rollout(env, obs_policy, k, horizon))
    if path == "dynamics":

        def one(k):
            k_init, k_roll = jax.random.split(k)
            x0 = mod.sample_initial_state(params, k_init)
            return rollout_dynamics(dyn, state_policy, x0, k_roll, horizon, cost=cost)

        return jax.vmap(one)
    if path.startswith("env unroll="):
        unroll = int(path.split("=", 1)[1])
        return jax.vmap(lambda k: rollout_unrolled(env, obs_policy, k, horizon, unroll))
    if path == "env rewards-only":
        return jax.vmap(lambda k: rollout(env, obs_policy, k, horizon).rewards.sum())
    if path == "env random policy":
        return jax.vmap(lambda k: rollout(env, uniform_policy(spec.action_max), k, horizon))
    if path == "dynamics trailing [n,B]":

        def trailing(keys):
            k_init, k_roll = jax.vmap(jax.random.split, out_axes=1)(keys)
            x0 = jax.vmap(lambda k: mod.sample_initial_state(params, k))(k_init).T  # [n, B]
            return rollout_dynamics(dyn, state_policy, x0, k_roll[0], horizon, cost=cost)

        return trailing
    raise ValueError(f"unknown path {path!r}")


def _all_finite(out) -> bool:
    import jax

    return bool(all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree_util.tree_leaves(out)))


def _minor_faults() -> int:
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    except (ImportError, OSError):
        return 0


def time_compiled(compiled, args, cfg: Config) -> dict[str, Any]:
    """Warm up once, then time calls until ``min_reps`` and ``min_total_s`` are both met.

    Per call: wall time, process CPU time (all threads; ``cpu / wall`` near 2 means XLA used
    both cores, near 1 one core, and a wall time well above the CPU time means the process
    waited for a core) and minor page faults (fresh output buffers).
    """
    import jax

    out = jax.block_until_ready(compiled(*args))
    finite = _all_finite(out)
    del out
    times: list[float] = []
    cpu: list[float] = []
    faults: list[int] = []
    while len(times) < cfg.max_reps and (len(times) < cfg.min_reps or sum(times) < cfg.min_total_s):
        f0, c0, t0 = _minor_faults(), time.process_time(), time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        t1, c1, f1 = time.perf_counter(), time.process_time(), _minor_faults()
        del out
        times.append(t1 - t0)
        cpu.append(c1 - c0)
        faults.append(f1 - f0)
    return {"times_s": times, "cpu_s": cpu, "minor_faults": faults, "outputs_finite": finite}


def bench_case(spec: EnvSpec, path: str, batch: int, cfg: Config) -> dict[str, Any]:
    import jax

    horizon = spec.horizon
    keys = jax.random.split(jax.random.key(0), batch)
    fn = jax.jit(build_batched(spec, path, horizon))
    t0 = time.perf_counter()
    lowered = fn.lower(keys)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    timing = time_compiled(compiled, (keys,), cfg)
    del compiled, lowered, fn
    gc.collect()
    times = timing["times_s"]
    median = statistics.median(times)
    cpu_median = statistics.median(timing["cpu_s"])
    steps = batch * horizon
    return {
        "env": spec.name,
        "env_id": spec.env_id,
        "path": path,
        "batch": batch,
        "horizon": horizon,
        "steps_per_call": steps,
        "trace_lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "times_s": times,
        "cpu_s": timing["cpu_s"],
        "minor_faults_per_call": timing["minor_faults"],
        "median_s": median,
        "min_s": min(times),
        "cpu_median_s": cpu_median,
        "steps_per_s": steps / median,
        "steps_per_s_best": steps / min(times),
        "outputs_finite": timing["outputs_finite"],
    }


def check_local_copies(spec: EnvSpec, unrolls: tuple[int, ...]) -> float:
    """Max abs difference of the local roll-out copies to ``rollout`` (4 envs, <= 50 steps)."""
    import jax

    from jmbrl.envs import rollout

    env, _ = _env_and_module(spec)
    policy = linear_policy(spec.obs_gains)
    horizon = min(spec.horizon, 50)
    keys = jax.random.split(jax.random.key(1), 4)
    ref = jax.jit(jax.vmap(lambda k: rollout(env, policy, k, horizon)))(keys)

    candidates = [
        jax.jit(jax.vmap(lambda k, u=u: rollout_unrolled(env, policy, k, horizon, u)))(keys)
        for u in unrolls
    ]
    worst = 0.0
    for got in candidates:
        for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
            worst = max(worst, float(np.max(np.abs(np.asarray(a) - np.asarray(b)))))
    return worst


# --------------------------------------------------------------------------------------------
# gymnasium
# --------------------------------------------------------------------------------------------


def _action_label(presampled: bool) -> str:
    return "(actions drawn in advance)" if presampled else "(action_space.sample())"


def bench_gym_single(
    seconds: float, presampled: bool, gym_id: str = "Pendulum-v1"
) -> dict[str, Any]:
    """One ``gymnasium.make(gym_id)`` env stepped for ``seconds`` (reset at each episode's
    end), after a reset and 10 untimed steps (jmbrl's ids compile their step there)."""
    import gymnasium as gym

    if gym_id.startswith("jmbrl/"):
        import jmbrl  # noqa: F401  (registers the jmbrl/... ids)

    env = gym.make(gym_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    low, high = float(env.action_space.low[0]), float(env.action_space.high[0])
    for _ in range(10):
        env.step(env.action_space.sample())
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    chunk = 1000
    steps = resets = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while True:
        if presampled:
            actions = rng.uniform(low, high, (chunk, 1)).astype(np.float32)
            for i in range(chunk):
                _, _, term, trunc, _ = env.step(actions[i])
                if term or trunc:
                    env.reset()
                    resets += 1
        else:
            for _ in range(chunk):
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                if term or trunc:
                    env.reset()
                    resets += 1
        steps += chunk
        if time.perf_counter() >= deadline:
            break
    elapsed = time.perf_counter() - t0
    env.close()
    jmbrl_id = gym_id.startswith("jmbrl/")
    return {
        "name": (f"{gym_id} " if jmbrl_id else "")
        + "single "
        + ("(actions drawn in advance)" if presampled else "(action_space.sample())"),
        "kind": "jmbrl_single" if jmbrl_id else "single",
        "gym_id": gym_id,
        "num_envs": 1,
        "presampled_actions": presampled,
        "env_steps": steps,
        "resets": resets,
        "elapsed_s": elapsed,
        "steps_per_s": steps / elapsed,
    }


def bench_gym_vector(num_envs: int, seconds: float, presampled: bool) -> dict[str, Any]:
    import gymnasium as gym

    venv = gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1") for _ in range(num_envs)])
    venv.reset(seed=0)
    venv.action_space.seed(0)
    low = float(venv.single_action_space.low[0])
    high = float(venv.single_action_space.high[0])
    rng = np.random.default_rng(0)
    chunk = 100
    calls = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while True:
        if presampled:
            actions = rng.uniform(low, high, (chunk, num_envs, 1)).astype(np.float32)
            for i in range(chunk):
                venv.step(actions[i])
        else:
            for _ in range(chunk):
                venv.step(venv.action_space.sample())
        calls += chunk
        if time.perf_counter() >= deadline:
            break
    elapsed = time.perf_counter() - t0
    venv.close()
    return {
        "name": f"SyncVectorEnv x{num_envs} " + _action_label(presampled),
        "kind": "sync_vector",
        "num_envs": num_envs,
        "presampled_actions": presampled,
        "step_calls": calls,
        # autoreset (NEXT_STEP) spends 1 of every 201 calls per sub-env on a reset
        "env_steps": calls * num_envs,
        "elapsed_s": elapsed,
        "steps_per_s": calls * num_envs / elapsed,
    }


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_envs",
        description="Steps/s of jitted jmbrl roll-outs vs gymnasium Pendulum-v1.",
    )
    p.add_argument("--quick", action="store_true", help="smoke test: batches 1,64,1024, short")
    p.add_argument("--out", metavar="FILE.json", help="write all results as JSON")
    p.add_argument("--batch-sizes", metavar="B1,B2,..", help="override the batch sizes")
    p.add_argument("--envs", metavar="NAMES", help="comma list of pendulum,qube (default both)")
    p.add_argument("--reps", type=int, help="minimum timed repetitions per case")
    p.add_argument("--gym-seconds", type=float, help="seconds per gymnasium measurement")
    p.add_argument(
        "--cores",
        type=int,
        metavar="N",
        help="pin the process (jmbrl and gymnasium) to N of its CPUs before JAX starts "
        "(default: all)",
    )
    p.add_argument(
        "--malloc",
        choices=("retain", "glibc"),
        default="retain",
        help="retain: jmbrl.utils.runtime.retain_freed_memory() first (default); glibc: "
        "glibc's own malloc settings",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--variants", action="store_true", help="run the batch-1024 variants")
    g.add_argument("--no-variants", action="store_true", help="skip the batch-1024 variants")
    return p.parse_args(argv)


def _result_rows(results: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    for r in results:
        rows.append(
            [
                r["env"],
                r["path"],
                str(r["batch"]),
                str(r["horizon"]),
                f"{r['trace_lower_s']:.2f}",
                f"{r['compile_s']:.2f}",
                f"{r['median_s'] * 1e3:.3f}",
                f"{r['min_s'] * 1e3:.3f}",
                f"{r['cpu_median_s'] / r['median_s']:.2f}",
                str(int(statistics.median(r["minor_faults_per_call"]))),
                str(len(r["times_s"])),
                fmt_rate(r["steps_per_s"]),
                fmt_rate(r["steps_per_s_best"]),
                "ok" if r["outputs_finite"] else "NON-FINITE",
            ]
        )
    return rows


_RESULT_HEADERS = [
    "env",
    "path",
    "batch",
    "T",
    "trace+lower s",
    "compile s",
    "median ms",
    "best ms",
    "cpu/wall",
    "faults",
    "reps",
    "steps/s",
    "best steps/s",
    "finite",
]


def apply_process_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Pin the CPUs and set the allocator (before JAX creates its CPU client, which sizes its
    thread pool from the CPUs the process may use)."""
    if "jax" in sys.modules and args.cores is not None:
        raise SystemExit("--cores must take effect before JAX is imported")
    settings: dict[str, Any] = {"cores_requested": args.cores, "malloc": args.malloc}
    if args.cores is not None:
        allowed = sorted(os.sched_getaffinity(0))
        if not 1 <= args.cores <= len(allowed):
            raise SystemExit(f"--cores must be in 1..{len(allowed)}, got {args.cores}")
        os.sched_setaffinity(0, allowed[: args.cores])
    settings["cpus_used"] = sorted(os.sched_getaffinity(0))
    if args.malloc == "retain":
        from jmbrl.utils.runtime import retain_freed_memory

        settings["malloc_retain_accepted"] = retain_freed_memory()
    return settings


def print_machine(info: dict[str, Any], cfg: Config) -> None:
    print("== machine")
    for k, v in info.items():
        print(f"  {k:16s} {v}")
    print(
        f"  mode             {'quick' if cfg.quick else 'full'}; batches {cfg.batch_sizes}; "
        f"min reps {cfg.min_reps}, min {cfg.min_total_s} s per case; gym {cfg.gym_seconds} s",
        flush=True,
    )


def run_gym(cfg: Config) -> list[dict[str, Any]]:
    """The gymnasium measurements (run first, while nothing else of ours is resident)."""
    gym_results: list[dict[str, Any]] = []
    for presampled in (False, True):
        log(f"gymnasium Pendulum-v1 single env, presampled={presampled} ...")
        gym_results.append(bench_gym_single(cfg.gym_seconds, presampled))
    for gym_id in JMBRL_GYM_IDS:
        for presampled in (False, True):
            log(f"{gym_id} single env (gymnasium.make), presampled={presampled} ...")
            gym_results.append(bench_gym_single(cfg.gym_seconds, presampled, gym_id))
    for n in cfg.gym_vector_sizes:
        for presampled in (False, True):
            log(f"gymnasium SyncVectorEnv x{n}, presampled={presampled} ...")
            gym_results.append(bench_gym_vector(n, cfg.gym_seconds, presampled))
    return gym_results


def run_gym_drift(cfg: Config) -> list[dict[str, Any]]:
    """The single gymnasium env again at the end (drift from other load on the machine)."""
    log("gymnasium Pendulum-v1 single env again (drift check) ...")
    gym_end = [bench_gym_single(cfg.gym_seconds, p) for p in (False, True)]
    for g in gym_end:
        g["name"] += ", at end"
    return gym_end


def run_rollouts(specs: list[EnvSpec], cfg: Config) -> list[dict[str, Any]]:
    """The jmbrl roll-outs: every env, path and batch size."""
    results: list[dict[str, Any]] = []
    for spec in specs:
        for path in ("env", "env batch-last", "dynamics"):
            for batch in cfg.batch_sizes:
                log(f"{spec.name} {path} batch {batch} x {spec.horizon} steps ...")
                r = bench_case(spec, path, batch, cfg)
                log(
                    f"  compile {r['compile_s']:.2f} s, median {r['median_s'] * 1e3:.2f} ms "
                    f"({len(r['times_s'])} reps): {fmt_rate(r['steps_per_s'])} steps/s"
                )
                results.append(r)
    return results


def run_variants(
    specs: list[EnvSpec], cfg: Config
) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The variants at the target batch, and the local copies' max abs difference to
    ``rollout`` per env (both empty without ``cfg.variants``)."""
    variants: list[dict[str, Any]] = []
    unroll_check: dict[str, float] = {}
    if not cfg.variants:
        return variants, unroll_check
    unrolls = (1, 2, 4, 8)
    variant_paths = [f"env unroll={u}" for u in unrolls] + [
        "env rewards-only",
        "env random policy",
        "env batch-major",
        "dynamics trailing [n,B]",
    ]
    for spec in specs:
        unroll_check[spec.name] = check_local_copies(spec, unrolls)
        log(
            f"{spec.name}: local roll-out copies vs rollout, max abs diff "
            f"{unroll_check[spec.name]:.2e}"
        )
        for path in variant_paths:
            log(f"{spec.name} variant '{path}' batch {TARGET_BATCH} ...")
            r = bench_case(spec, path, TARGET_BATCH, cfg)
            log(
                f"  compile {r['compile_s']:.2f} s, median {r['median_s'] * 1e3:.2f} ms: "
                f"{fmt_rate(r['steps_per_s'])} steps/s"
            )
            variants.append(r)
    return variants, unroll_check


def print_results(
    gym_results: list[dict[str, Any]],
    results: list[dict[str, Any]],
    variants: list[dict[str, Any]],
    unroll_check: dict[str, float],
) -> None:
    print()
    print("== gymnasium Pendulum-v1 and jmbrl's gymnasium ids (one Python process, one core)")
    print_table(
        ["measurement", "env steps", "seconds", "steps/s"],
        [
            [g["name"], str(g["env_steps"]), f"{g['elapsed_s']:.2f}", fmt_rate(g["steps_per_s"])]
            for g in gym_results
        ],
    )
    print("== jmbrl roll-outs (jit(vmap(scan)); steps/s = batch*T/median)")
    print(
        "   cpu/wall: process CPU time / wall time of a call (2 = both cores busy, < 1 = "
        "waited for a core); faults: minor page faults per call"
    )
    print_table(_RESULT_HEADERS, _result_rows(results), align="llrrrrrrrrrrrl")
    if variants:
        print(f"== variants at batch {TARGET_BATCH} (see the module docstring)")
        print_table(_RESULT_HEADERS, _result_rows(variants), align="llrrrrrrrrrrrl")
        for name, diff in unroll_check.items():
            print(f"  {name}: local copies (unroll) vs rollout, max abs diff {diff:.2e}")
        print()


def _find_env(results: list[dict[str, Any]], env_name: str) -> dict[str, Any] | None:
    """The faster of the two env layouts at the target batch (same trajectory)."""
    found = [
        r
        for r in results
        if r["env"] == env_name
        and r["path"] in ("env", "env batch-last")
        and r["batch"] == TARGET_BATCH
    ]
    return max(found, key=lambda r: r["steps_per_s"]) if found else None


def judge_pendulum(
    results: list[dict[str, Any]], gym_results: list[dict[str, Any]]
) -> dict[str, Any] | None:
    """The pendulum target (env roll-outs vs gymnasium's faster single env); prints it."""
    single = [g for g in gym_results if g["kind"] == "single"]
    gym_best = max(g["steps_per_s"] for g in single) if single else None
    gym_sampled = [g["steps_per_s"] for g in single if not g["presampled_actions"]]
    pend = _find_env(results, "pendulum")
    if pend is None or not gym_best:
        print(f"  pendulum target: not measured (needs batch {TARGET_BATCH} and pendulum)")
        return None
    ratio = pend["steps_per_s"] / gym_best
    ok = ratio >= PENDULUM_TARGET_RATIO
    print(
        f"  pendulum {pend['path']} @ batch {TARGET_BATCH}: {fmt_rate(pend['steps_per_s'])} "
        "steps/s / "
        f"gymnasium single env {fmt_rate(gym_best)} steps/s = {ratio:.0f}x "
        f"(target >= {PENDULUM_TARGET_RATIO:.0f}x): {'PASS' if ok else 'FAIL'}"
    )
    if gym_sampled:
        print(
            f"    (vs the single env with action_space.sample() per step, "
            f"{fmt_rate(max(gym_sampled))} steps/s: "
            f"{pend['steps_per_s'] / max(gym_sampled):.0f}x)"
        )
    return {
        "path": pend["path"],
        "jmbrl_steps_per_s": pend["steps_per_s"],
        "gym_single_steps_per_s": gym_best,
        "ratio": ratio,
        "ratio_vs_action_space_sample": pend["steps_per_s"] / max(gym_sampled)
        if gym_sampled
        else None,
        "target": PENDULUM_TARGET_RATIO,
        "pass": ok,
    }


def judge_gym_single(gym_results: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The single gymnasium env target (``jmbrl/Pendulum-v0`` fed pre-drawn actions, beside
    gymnasium's own ``Pendulum-v1`` measured the same way in the same run); prints it."""

    def rate(kind, gym_id):
        found = [
            g["steps_per_s"]
            for g in gym_results
            if g["kind"] == kind and g.get("gym_id") == gym_id and g["presampled_actions"]
        ]
        return max(found) if found else None

    ours, theirs = rate("jmbrl_single", JMBRL_GYM_IDS[0]), rate("single", "Pendulum-v1")
    if ours is None:
        print(f"  gymnasium single env target: not measured ({JMBRL_GYM_IDS[0]})")
        return None
    ok = ours >= GYM_SINGLE_TARGET_STEPS_PER_S
    beside = ""
    if theirs:
        beside = f", {ours / theirs:.2f}x gymnasium's Pendulum-v1 ({fmt_rate(theirs)})"
    print(
        f"  {JMBRL_GYM_IDS[0]} single env: {fmt_rate(ours)} steps/s{beside} "
        f"(target >= {fmt_rate(GYM_SINGLE_TARGET_STEPS_PER_S)}): {'PASS' if ok else 'FAIL'}"
    )
    return {
        "gym_id": JMBRL_GYM_IDS[0],
        "steps_per_s": ours,
        "gymnasium_pendulum_v1_steps_per_s": theirs,
        "ratio_to_gymnasium": ours / theirs if theirs else None,
        "target": GYM_SINGLE_TARGET_STEPS_PER_S,
        "pass": ok,
    }


def judge_qube(results: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The Qube target (env roll-outs' steps/s); prints it."""
    qube = _find_env(results, "qube")
    if qube is None:
        print(f"  qube target: not measured (needs batch {TARGET_BATCH} and qube)")
        return None
    ok = qube["steps_per_s"] >= QUBE_TARGET_STEPS_PER_S
    print(
        f"  qube {qube['path']} @ batch {TARGET_BATCH}: {fmt_rate(qube['steps_per_s'])} "
        "steps/s "
        f"(target >= {fmt_rate(QUBE_TARGET_STEPS_PER_S)}): {'PASS' if ok else 'FAIL'}"
    )
    return {
        "path": qube["path"],
        "steps_per_s": qube["steps_per_s"],
        "target": QUBE_TARGET_STEPS_PER_S,
        "fraction_of_target": qube["steps_per_s"] / QUBE_TARGET_STEPS_PER_S,
        "pass": ok,
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    cfg = make_config(args)
    settings = apply_process_settings(args)

    import jax

    if jax.config.jax_disable_jit:
        log("JAX_DISABLE_JIT is set; re-enabling jit for the benchmark")
        jax.config.update("jax_disable_jit", False)

    info = machine_info()
    info.update(settings)
    print_machine(info, cfg)

    gym_results = run_gym(cfg)
    specs = [s for s in ENV_SPECS if s.name in cfg.envs]
    results = run_rollouts(specs, cfg)
    variants, unroll_check = run_variants(specs, cfg)
    gym_results.extend(run_gym_drift(cfg))
    info["loadavg_end"] = loadavg()
    info["total_wall_s"] = round(elapsed_s(), 1)

    print_results(gym_results, results, variants, unroll_check)
    print(
        f"== targets (process on {len(info['cpus_used'])} CPU(s) {info['cpus_used']}, "
        f"malloc {info['malloc']})"
    )
    targets: dict[str, Any] = {}
    pendulum = judge_pendulum(results, gym_results)
    if pendulum is not None:
        targets["pendulum_ratio"] = pendulum
    qube = judge_qube(results)
    if qube is not None:
        targets["qube_steps_per_s"] = qube
    gym_single = judge_gym_single(gym_results)
    if gym_single is not None:
        targets["gym_single_steps_per_s"] = gym_single
    print(
        f"  load average start {info['loadavg_start']}, end {info['loadavg_end']} "
        f"(other processes on the machine inflate the times); total {info['total_wall_s']} s"
    )

    if args.out:
        payload = {
            "benchmark": "benchmarks.bench_envs",
            "machine": info,
            "config": {k: v for k, v in cfg.__dict__.items()},
            "gymnasium": gym_results,
            "jmbrl": results,
            "variants": variants,
            "local_copies_max_abs_diff": unroll_check,
            "targets": targets,
        }
        write_json(args.out, payload, prefix="  ")
    return 0


if __name__ == "__main__":
    sys.exit(main())
