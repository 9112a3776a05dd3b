"""``multihost-demo``: I2C, roll-outs and SNGP training as one program over several processes.

The processes run JAX's multi-controller runtime (``jax.distributed``, through
:mod:`jmbrl.utils.distributed`): each process runs this same program, the mesh spans the
devices of all of them, and ``jax.jit`` over arrays sharded on that mesh is one SPMD program
in which XLA inserts the collectives. There is no communication of jmbrl's own. Four parts,
each checked against the same computation in one process or against what was written:

1. **I2C** on ``--initial_states`` (64) thesis pendulum initial states, the batch sharded over
   the processes (each passes only its own rows), then every closed-loop controller in the
   true environment: ``env_cost`` per state and ``max_abs_diff`` against the one-process
   solve (also ``controller_max_abs_diff``, the gains and offsets).
2. **Roll-outs** of the pendulum's swing-up policy, the batch of keys sharded:
   ``rollout_max_abs_diff`` of the returns.
3. **SNGP training** (:func:`jmbrl.models.sharded.fit_sharded`) on synthetic data whose
   rows are sharded over the processes: every minibatch is split over the devices and XLA
   reduces the gradients; ``loss_max_abs_diff`` of the loss curves against
   :func:`jmbrl.models.train.fit` in one process.
4. **A checkpoint** (:mod:`jmbrl.utils.sharded_checkpoint`, orbax) of the sharded initial
   states, gains, offsets and data and of the replicated SNGP variables, every process writing
   its own shards into ``--checkpoint_dir`` (the launcher: ``<run>/checkpoint``), then read
   back with the same shardings and replicated: ``checkpoint_roundtrip_max_abs_diff`` and
   ``checkpoint_replicated_max_abs_diff`` (0: bit for bit). One process can read it too.

Two ways to run it::

    # one machine: the launcher starts the processes itself (as torchrun does)
    python -m experiments.run multihost-demo --num_processes 2
    # each process by hand, or one per node of a cluster
    python -m experiments.multihost --process_id 0 --coordinator HOST:PORT --out DIR  # on HOST
    python -m experiments.multihost --process_id 1 --coordinator HOST:PORT
    srun python -m experiments.multihost --cluster --out DIR    # SLURM: JAX reads the job

The processes are started by ``python -m experiments.multihost`` and not by
``experiments.run``, because ``jax.distributed.initialize`` must come before any JAX call and
``experiments.run`` asks JAX for its backend first. Process 0 writes ``config.json``,
``metrics.json`` (or ``failed.json``) in its ``--out``; the other processes write nothing. The
launcher writes its run directory (``runs/multihost-demo/<ts>`` or ``--out``): each process's
log (``process_<i>.log``), process 0's directory ``spmd/`` and the same ``metrics.json``.

Every process draws the same initial states and data from ``--seed`` (a few kilobytes) and
keeps its own rows, so that the one-process reference starts from the same values; with real
data each process would load only its own rows and hand them to ``shard_batch`` alike.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from experiments.core import (
    ConfigError,
    FitOptions,
    RunContext,
    check_finite,
    config_keys,
    group,
    key_value,
    option,
    register,
    renamed_group_keys,
)

__all__ = ["MultihostConfig", "main", "run", "run_processes", "run_spmd", "supervise"]

ROOT = Path(__file__).resolve().parents[2]
NAME = "multihost-demo"


@dataclasses.dataclass(frozen=True)
class MultihostConfig:
    """Settings of ``multihost-demo`` (the launcher's and every process's)."""

    seed: int = option(0, "PRNG seed of the initial states, the data and the fit")
    num_processes: int = option(
        2, "processes (the launcher starts this many; ignored under --cluster)"
    )
    initial_states: int = option(64, "I2C initial states N, split over the processes")
    horizon: int = option(200, "I2C horizon T, also the closed-loop evaluation's length")
    max_iterations: int = option(100, "I2C iteration limit")
    threshold: float = option(1.0, "I2C stopping threshold (0: run every iteration)")
    alpha: float = option(5.0, "I2C's constant temperature")
    num_rollouts: int = option(64, "swing-up roll-outs of the pendulum, split over the processes")
    num_points: int = option(4000, "SNGP training points (synthetic), split over the processes")
    net: FitOptions = group(
        FitOptions(
            epochs=20, batch_size=200, hidden=32, layers=2, num_features=64, learning_rate=3e-3
        ),
        "the SNGP fitted on the synthetic points (its minibatch split over the devices)",
    )
    reference: bool = option(True, "process 0 also runs each part in one process and compares")
    checkpoint_dir: str = option(
        "",
        "directory that every process writes the orbax checkpoint of the sharded arrays to "
        "(on a cluster a shared file system; '': no checkpoint; the launcher uses its run "
        "directory's checkpoint/)",
    )
    timeout: float = option(900.0, "launcher: seconds before the processes are stopped")

    #: the flat keys the group replaced (an old spelling exits 2 naming the new one)
    RENAMED = renamed_group_keys(
        "net", ("epochs", "batch_size", "hidden", "layers", "num_features", "learning_rate")
    )

    def validate(self) -> None:
        if self.num_processes < 1:
            raise ValueError(f"--num_processes must be >= 1, got {self.num_processes}")
        if not self.timeout > 0:
            raise ValueError(f"--timeout must be > 0, got {self.timeout}")
        if self.alpha <= 0:
            raise ValueError(f"--alpha must be > 0, got {self.alpha}")
        # every batch splits evenly over the processes (fit's split holds out the eval share)
        n_eval = round(self.net.eval_fraction * self.num_points)
        sizes = {
            "initial_states": self.initial_states,
            "num_rollouts": self.num_rollouts,
            "net.batch_size": self.net.batch_size,
            "num_points": min(n_eval, self.num_points - n_eval),
        }
        for key, size in sizes.items():
            if size % self.num_processes:
                what = "the train/eval split of --num_points" if key == "num_points" else f"--{key}"
                raise ValueError(
                    f"{what} must split evenly over --num_processes {self.num_processes}"
                    f" (got {self.num_points if key == 'num_points' else size})"
                )


# ------------------------------------------------------------------------ the SPMD program
def _i2c_part(config: MultihostConfig, ctx: RunContext, mesh) -> tuple[dict, dict]:
    """I2C with the initial states sharded, then each controller in the true env. Returns the
    metrics and the sharded arrays (initial states, gains, offsets) for the checkpoint."""
    import jax

    from experiments.pendulum_common import closed_loop, initial_states, pendulum_problem
    from jmbrl.control import I2CConfig, make_i2c, temperature
    from jmbrl.utils import distributed as dist

    p, problem = pendulum_problem()
    i2c = I2CConfig(
        horizon=config.horizon,
        max_iterations=config.max_iterations,
        threshold=config.threshold,
        temperature=temperature.Constant(value=config.alpha),
    )
    solve = make_i2c(problem, i2c)

    def solve_and_evaluate(x0):  # x0 [N, 2] -> controllers, env costs [N], iterations [N]
        result = solve(x0)
        cost = jax.vmap(lambda c, x: closed_loop(p, problem, c.as_policy(), x, config.horizon)[0])(
            result.controller, x0
        )
        return (result.controller.K, result.controller.k), cost, result.iterations

    n = config.initial_states
    x0_all = np.asarray(initial_states(p, jax.random.key(config.seed), n))
    rows = dist.local_rows(n, mesh)
    x0 = dist.shard_batch(x0_all[rows], mesh)  # this process passes only its rows
    ctx.log(f"I2C: {n} initial states, rows {rows.start}:{rows.stop} here")
    t0 = time.perf_counter()
    compiled = jax.jit(solve_and_evaluate).lower(x0).compile()
    t1 = time.perf_counter()
    sharded_gains, cost, iterations = jax.block_until_ready(compiled(x0))
    t2 = time.perf_counter()
    arrays = {"x0": x0, "gain": sharded_gains[0], "offset": sharded_gains[1]}
    gains, cost, iterations = dist.gather((sharded_gains, cost, iterations))
    out = {
        "env_cost": cost.tolist(),
        "mean_env_cost": float(cost.mean()),
        "iterations": iterations.tolist(),
        "i2c_compile_s": t1 - t0,
        "i2c_run_s": t2 - t1,
        "x0_local_shards": len(x0.addressable_shards),
        "x0_devices": len(x0.sharding.device_set),
    }
    check_finite("env costs of the sharded solve", cost)
    ctx.log(f"I2C sharded: mean env cost {cost.mean():.2f} ({t1 - t0:.1f} s compile)")
    if config.reference and jax.process_index() == 0:
        t = time.perf_counter()
        with jax.default_device(jax.local_devices()[0]):  # one device of this process
            gains_1, cost_1, _ = jax.jit(solve_and_evaluate)(x0_all)
            gains_1, cost_1 = jax.tree.map(np.asarray, (gains_1, cost_1))
        out.update(
            reference_env_cost=cost_1.tolist(),
            max_abs_diff=float(np.max(np.abs(cost - cost_1))),
            controller_max_abs_diff=max(
                float(np.max(np.abs(a - b))) for a, b in zip(gains, gains_1, strict=True)
            ),
            reference_i2c_s=time.perf_counter() - t,
        )
        ctx.log(f"I2C one process: max |env cost difference| {out['max_abs_diff']:.3g}")
    return out, arrays


def _rollout_part(config: MultihostConfig, ctx: RunContext, mesh) -> dict:
    """Swing-up roll-outs of the pendulum env, the keys sharded."""
    import jax

    from jmbrl.envs import make, pendulum, rollout
    from jmbrl.utils import distributed as dist

    env = make("Pendulum-v0")

    def policy(key, obs, t):
        return pendulum.swing_up_policy(env.params, obs)

    def returns(key_data):  # [R, 2] raw keys -> [R] returns (keys cross processes as data)
        keys = jax.random.wrap_key_data(key_data)
        return jax.vmap(lambda k: rollout(env, policy, k, env.horizon).rewards.sum())(keys)

    r = config.num_rollouts
    key_data = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(config.seed), r)))
    rows = dist.local_rows(r, mesh)
    t0 = time.perf_counter()
    got = dist.gather(jax.jit(returns)(dist.shard_batch(key_data[rows], mesh)))
    out = {"rollout_mean_return": float(got.mean()), "rollout_s": time.perf_counter() - t0}
    check_finite("sharded roll-out returns", got)
    if config.reference and jax.process_index() == 0:
        with jax.default_device(jax.local_devices()[0]):
            want = np.asarray(jax.jit(returns)(key_data))
        out["rollout_max_abs_diff"] = float(np.max(np.abs(got - want)))
    ctx.log(f"roll-outs: {r} x {env.horizon} steps, mean return {got.mean():.2f}")
    return out


def _data(seed: int, n: int):
    """Synthetic regression data: ``x [n, 2]`` uniform in [-3, 3]^2 and
    ``y = sin(x_1) cos(x_2) + 0.1 noise [n, 1]``, float32."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3.0, 3.0, (n, 2)).astype(np.float32)
    y = np.sin(x[:, :1]) * np.cos(x[:, 1:]) + 0.1 * rng.normal(size=(n, 1))
    return x, y.astype(np.float32)


def _fit_part(config: MultihostConfig, ctx: RunContext, mesh) -> tuple[dict, dict]:
    """An SNGP fit with the rows sharded over the processes, against ``fit`` in one. Returns
    the metrics and the arrays for the checkpoint (the sharded data, the replicated
    variables flattened to ``variables/<path>``)."""
    import jax

    from jmbrl.models.train import fit
    from jmbrl.utils import distributed as dist

    model = config.net.sngp(1)
    train = config.net.train_config(log_every=0)
    x_all, y_all = _data(config.seed, config.num_points)
    rows = dist.local_rows(config.num_points, mesh)
    x, y = dist.shard_batch((x_all[rows], y_all[rows]), mesh)
    key = jax.random.key(config.seed)
    from jmbrl.models.sharded import fit_sharded

    result = fit_sharded(model, x, y, train, key, mesh)
    out = {
        "train_loss": result.train_loss.tolist(),
        "eval_loss": result.eval_loss.tolist(),
        "fit_s": result.train_s,
    }
    ctx.log(f"SNGP sharded: {result.epochs} epochs, train loss {result.train_loss[-1]:.4f}")
    if config.reference and jax.process_index() == 0:
        with jax.default_device(jax.local_devices()[0]):
            ref = fit(model, x_all, y_all, train, key, log=None)
        diff = max(
            float(np.max(np.abs(result.train_loss - ref.train_loss))),
            float(np.max(np.abs(result.eval_loss - ref.eval_loss))),
        )
        scale = float(np.max(np.abs(np.concatenate([ref.train_loss, ref.eval_loss]))))
        out.update(
            reference_train_loss=ref.train_loss.tolist(),
            reference_eval_loss=ref.eval_loss.tolist(),
            loss_max_abs_diff=diff,
            loss_max_rel_diff=diff / max(scale, 1e-30),
            reference_fit_s=ref.train_s,
        )
        ctx.log(f"SNGP one process: max |loss difference| {diff:.3g}")
    from flax import traverse_util

    flat = traverse_util.flatten_dict(dict(result.variables), sep="/")
    return out, {"x": x, "y": y, **{f"variables/{k}": v for k, v in flat.items()}}


def _checkpoint_part(config: MultihostConfig, ctx: RunContext, arrays: dict) -> dict:
    """The sharded and replicated arrays written by every process into one orbax checkpoint
    (:mod:`jmbrl.utils.sharded_checkpoint`), then read back twice: with their own shardings
    and replicated on every device. Both must equal what was written, bit for bit."""
    import jax
    import jax.numpy as jnp

    from jmbrl.utils import distributed as dist
    from jmbrl.utils import sharded_checkpoint as sc

    if not config.checkpoint_dir:
        ctx.log("checkpoint: skipped (no --checkpoint_dir)")
        return {}
    path = Path(os.path.abspath(config.checkpoint_dir))  # a relative one: from this directory
    step = max(sc.steps(path), default=-1) + 1  # a rerun into the same directory appends
    t0 = time.perf_counter()
    sc.save(path, step, arrays, metadata={"what": "multihost-demo arrays", "seed": config.seed})
    t1 = time.perf_counter()
    same = sc.load(path, arrays, step=step).tree
    t2 = time.perf_counter()
    replicated = sc.load(
        path, {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in arrays.items()}, step=step
    ).tree

    @jax.jit
    def max_abs_diff(a, b):  # one SPMD reduction per pair, replicated result
        return jnp.max(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)))

    def worst(tree):
        return max(float(dist.gather(max_abs_diff(arrays[k], tree[k]))) for k in arrays)

    out = {
        "checkpoint": os.fspath(path),
        "checkpoint_step": step,
        "checkpoint_leaves": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
        "checkpoint_sharded_leaves": sorted(
            k for k, v in arrays.items() if not v.sharding.is_fully_replicated
        ),
        "checkpoint_roundtrip_max_abs_diff": worst(same),
        "checkpoint_replicated_max_abs_diff": worst(replicated),
        "checkpoint_save_s": t1 - t0,
        "checkpoint_load_s": t2 - t1,
    }
    ctx.log(
        f"checkpoint: {len(arrays)} arrays in {path}, read back with max |difference| "
        f"{out['checkpoint_roundtrip_max_abs_diff']:.3g} (own shardings) and "
        f"{out['checkpoint_replicated_max_abs_diff']:.3g} (replicated)"
    )
    return out


def run_spmd(config: MultihostConfig, ctx: RunContext) -> dict:
    """The program every process runs once the runtime is up: the three parts on the
    global mesh. Returns the metrics (the comparisons on process 0)."""
    import jax

    from jmbrl.utils import distributed as dist

    info = dist.process_info()
    mesh = dist.global_mesh()
    metrics = {
        "process_id": info.process_id,
        "num_processes": info.num_processes,
        "devices": info.device_count,
        "local_devices": info.local_device_count,
        "backend": info.backend,
        "jax": jax.__version__,
        "initial_states": config.initial_states,
    }
    i2c_metrics, i2c_arrays = _i2c_part(config, ctx, mesh)
    metrics.update(i2c_metrics)
    metrics.update(_rollout_part(config, ctx, mesh))
    fit_metrics, fit_arrays = _fit_part(config, ctx, mesh)
    metrics.update(fit_metrics)
    metrics.update(_checkpoint_part(config, ctx, {**i2c_arrays, **fit_arrays}))
    return metrics


# --------------------------------------------------------------- one process of the program
def _split_process_args(argv: list[str]) -> tuple[dict, list[str]]:
    """Pull this process's own flags out of ``argv`` (the rest are config keys)."""
    opts = {"process_id": None, "coordinator": None, "cluster": False, "out": None}
    opts["quiet"] = False
    rest: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        name, eq, value = token.partition("=")
        if name in ("--cluster", "--quiet"):
            opts[name[2:]] = True
        elif name in ("--process_id", "--coordinator", "--out"):
            if not eq:
                if i + 1 >= len(argv):
                    raise ConfigError(f"{name} needs a value")
                i += 1
                value = argv[i]
            opts[name[2:]] = value
        else:
            rest.append(token)
        i += 1
    if opts["process_id"] is not None:
        try:
            opts["process_id"] = int(opts["process_id"])
        except ValueError:
            raise ConfigError(
                f"--process_id: expected an integer, got {opts['process_id']!r}"
            ) from None
    return opts, rest


PROCESS_USAGE = (
    "usage: python -m experiments.multihost [--num_processes N --process_id I "
    "--coordinator HOST:PORT | --cluster] [--out DIR] [--quiet] [--key value ...]\n"
    "  one process of multihost-demo; python -m experiments.run multihost-demo launches "
    "them all on this machine"
)


def main(argv: list[str] | None = None) -> int:
    """One process of the run (``python -m experiments.multihost``); returns the exit code
    (0 ok, 1 failed, 2 bad usage)."""
    import datetime as _dt
    import json
    import traceback

    from experiments.core import config_from_args, new_run_dir
    from jmbrl.utils import distributed as dist

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        opts, rest = _split_process_args(argv)
        config = config_from_args(MultihostConfig, rest)
        pid = opts["process_id"]
        if opts["cluster"] == (pid is not None):
            raise ConfigError("give either --process_id I with --coordinator, or --cluster")
        if pid is not None and not opts["coordinator"]:
            raise ConfigError("--process_id needs --coordinator HOST:PORT")
        if pid is not None and not 0 <= pid < config.num_processes:
            raise ConfigError(f"--process_id {pid} must be in [0, {config.num_processes})")
        out_dir = new_run_dir("multihost", opts["out"]) if pid == 0 else None
        # first of all JAX calls: after it every device of every process is in jax.devices()
        if opts["cluster"]:
            info = dist.initialize()  # JAX reads the job from the environment (SLURM, ...)
            if info.process_id == 0:
                out_dir = new_run_dir("multihost", opts["out"])
        else:
            info = dist.initialize(opts["coordinator"], config.num_processes, pid)
    except ConfigError as err:
        print(f"error: {err}\n{PROCESS_USAGE}", file=sys.stderr)
        dist.shutdown()
        return 2

    # only process 0 writes: the others may not even share its file system
    first = info.process_id == 0
    ctx = RunContext(f"{NAME} p{info.process_id}", out_dir or Path("."), opts["quiet"])
    try:
        if first:
            ctx.write_json(
                "config.json",
                {
                    "experiment": NAME,
                    "config": dataclasses.asdict(config),
                    "started": _dt.datetime.now().isoformat(timespec="seconds"),
                    "argv": argv,
                    "process": info._asdict(),
                },
            )
        ctx.log(
            f"process {info.process_id} of {info.num_processes}: {info.local_device_count} of "
            f"{info.device_count} {info.backend} devices here"
        )
        t0 = time.perf_counter()
        metrics = run_spmd(config, ctx)
        metrics["wall_s"] = time.perf_counter() - t0
        if first:
            ctx.write_json("metrics.json", metrics)
            ctx.log(f"done; metrics in {ctx.out_dir / 'metrics.json'}")
        else:
            print(json.dumps({"process_id": info.process_id, "wall_s": metrics["wall_s"]}))
        return 0
    except Exception as err:
        traceback.print_exc()
        if first:
            ctx.write_json(
                "failed.json",
                {"error": str(err), "type": type(err).__name__, "process_id": info.process_id},
            )
        return 1
    finally:
        dist.shutdown()


# ----------------------------------------------------------------------------- the launcher
def _free_port() -> int:
    """A TCP port free on this machine now (the OS picks it; process 0 binds it soon
    after, so another program taking it in between is possible but unlikely)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _config_args(config: MultihostConfig) -> list[str]:
    """``--key value`` for every setting that is not its default, as the processes parse
    them back (a group's keys as ``--GROUP.KEY``)."""
    args = []
    for key in config_keys(type(config)):
        value = key_value(config, key.name)
        if value == key.default:
            continue
        args += [f"--{key.name}", str(value).lower() if isinstance(value, bool) else str(value)]
    return args


def _child_env() -> dict:
    """The launcher's environment for the processes: jit on (the program is the compiled
    one; eager mode would run each op across processes), the repository importable."""
    env = dict(os.environ)
    env.pop("JAX_DISABLE_JIT", None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def supervise(commands: list[list[str]], logs: list[Path], timeout: float, env=None) -> None:
    """Run ``commands`` at once, each with its output in its log, until all exit 0.

    The first process that fails (or the timeout) stops the others at once: a process of a
    multi-controller program whose peer has died would otherwise wait in its next collective
    until the runtime's heartbeat gives up. The processes are always ended when this
    returns or raises (also on Ctrl-C).

    Raises:
        RuntimeError: a process exited non-zero (its index, code and the end of its log).
        TimeoutError: the processes ran longer than ``timeout`` seconds.
    """
    procs: list[subprocess.Popen] = []
    files = []
    try:
        for cmd, log in zip(commands, logs, strict=True):
            files.append(open(log, "w"))  # noqa: SIM115  (closed below)
            procs.append(
                subprocess.Popen(cmd, stdout=files[-1], stderr=subprocess.STDOUT, cwd=ROOT, env=env)
            )
        deadline = time.monotonic() + timeout
        while True:
            codes = [p.poll() for p in procs]
            for i, code in enumerate(codes):
                if code not in (None, 0):
                    files[i].flush()
                    tail = Path(logs[i]).read_text(errors="replace")[-2000:]
                    raise RuntimeError(f"process {i} exited with code {code}:\n{tail}")
            if all(code == 0 for code in codes):
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"the processes ran longer than {timeout:g} s")
            time.sleep(0.1)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in files:
            f.close()


def run_processes(config: MultihostConfig, out: Path, timeout: float | None = None) -> dict:
    """Start ``config.num_processes`` processes of the program on this machine (process 0
    coordinates on a free local port), wait for them and return process 0's metrics.

    Writes ``out/process_<i>.log`` and process 0's ``out/spmd/``. A relative ``out`` (and
    ``checkpoint_dir``) is taken from this process's current directory: the processes get
    absolute paths, as they run in the repository's root and orbax takes only absolute ones."""
    import json

    out = Path(os.path.abspath(out))
    if config.checkpoint_dir:
        config = dataclasses.replace(config, checkpoint_dir=os.path.abspath(config.checkpoint_dir))
    port = _free_port()
    n = config.num_processes
    if not config.checkpoint_dir:
        config = dataclasses.replace(config, checkpoint_dir=str(out / "checkpoint"))
    commands = [
        [sys.executable, "-m", "experiments.multihost", "--process_id", str(i)]
        + ["--coordinator", f"localhost:{port}", "--out", str(out / "spmd")]
        + _config_args(config)
        for i in range(n)
    ]
    logs = [out / f"process_{i}.log" for i in range(n)]
    supervise(commands, logs, config.timeout if timeout is None else timeout, _child_env())
    return json.loads((out / "spmd" / "metrics.json").read_text())


@register(
    NAME,
    MultihostConfig,
    "I2C, roll-outs and SNGP training sharded over processes (jax.distributed), "
    "checked against one process",
)
def run(config: MultihostConfig, ctx: RunContext) -> dict:
    ctx.log(f"starting {config.num_processes} processes (logs: process_<i>.log)")
    t0 = time.perf_counter()
    metrics = run_processes(config, ctx.out_dir)
    metrics["launcher_wall_s"] = time.perf_counter() - t0
    for key in ("max_abs_diff", "rollout_max_abs_diff", "loss_max_abs_diff"):
        if key in metrics:
            ctx.log(f"{key}: {metrics[key]:.3g}")
    ctx.log(f"mean env cost {metrics['mean_env_cost']:.2f} over {config.initial_states} states")
    return metrics
