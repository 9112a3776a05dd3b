"""``multihost-demo``: the same program over two real processes (``jax.distributed`` on CPU
with gloo) equals it in one process; the launcher's supervision; the process CLI.

Reference of the two-process run: the same I2C solve, roll-outs and SNGP fit in one process
(process 0 runs them on its own device, ``jmbrl.models.train.fit`` for the fit).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.core import FitOptions, config_from_args
from experiments.multihost import MultihostConfig, _config_args, main, supervise
from tests.subprocess_script import make_command_line

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--initial_states", "8", "--horizon", "30", "--max_iterations", "4",
    "--num_rollouts", "8", "--num_points", "400", "--net.epochs", "3", "--net.batch_size", "40",
    "--net.hidden", "8", "--net.layers", "1", "--net.num_features", "16",
]  # fmt: skip
# the launcher stops its processes after this; the test kills the whole group a bit later
LAUNCH_TIMEOUT_S = 480


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie still answers kill(0) until reaped: it has ended all the same
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except OSError:
        return True


@pytest.mark.compiled
def test_two_processes_equal_one(tmp_path):
    """Reference: the one-process solve, roll-outs and ``fit``. Two processes launched by
    ``make multihost-demo``'s own command line (its relative ``--out runs/multihost/<ts>``,
    run from another directory than the processes' own, the repository's root) give the
    same env costs (to 1e-5), controllers, returns and loss curves (float32 rounding), and
    the orbax checkpoint under that relative path is written and read back."""
    env = dict(os.environ)
    env.pop("JAX_DISABLE_JIT", None)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    cmd = make_command_line(
        "multihost-demo", [*TINY, "--timeout", str(LAUNCH_TIMEOUT_S), "--quiet"]
    )
    assert " --out runs/multihost/" in cmd, cmd
    # a session of its own: on a timeout the launcher and both processes die together
    proc = subprocess.Popen(
        cmd, shell=True, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        log, _ = proc.communicate(timeout=LAUNCH_TIMEOUT_S + 60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("multihost-demo did not finish in time (the processes were killed)")
    runs = list((tmp_path / "runs" / "multihost").iterdir())
    assert len(runs) == 1, runs
    out = runs[0]
    assert proc.returncode == 0, log[-3000:] + "".join(
        p.read_text()[-2000:] for p in sorted(out.glob("process_*.log"))
    )
    assert not (out / "failed.json").exists()
    m = json.loads((out / "metrics.json").read_text())
    assert json.loads((out / "spmd" / "metrics.json").read_text())["env_cost"] == m["env_cost"]
    assert (out / "process_0.log").exists() and (out / "process_1.log").exists()
    assert (m["num_processes"], m["devices"], m["local_devices"]) == (2, 2, 1)
    assert (m["x0_local_shards"], m["x0_devices"]) == (1, 2)
    # I2C: one cost per state, equal to the one-process solve's
    assert len(m["env_cost"]) == len(m["reference_env_cost"]) == 8
    assert m["max_abs_diff"] <= 1e-5, m
    assert m["controller_max_abs_diff"] <= 1e-4, m
    assert all(0 < c < 2000 for c in m["env_cost"])
    # roll-outs: returns of ~-100 agree to float32 rounding
    assert m["rollout_max_abs_diff"] <= 1e-4, m
    # SNGP: the loss curves of the sharded fit and of `fit` in one process
    assert len(m["train_loss"]) == len(m["reference_train_loss"]) == 3
    assert m["loss_max_rel_diff"] <= 1e-5, m
    assert m["train_loss"][-1] < m["train_loss"][0]
    # the orbax checkpoint: both processes wrote their shards, each read it back bit for bit
    # (with the arrays' own shardings and replicated), and one process (this one) reads it
    assert m["checkpoint_roundtrip_max_abs_diff"] == 0.0, m
    assert m["checkpoint_replicated_max_abs_diff"] == 0.0, m
    assert m["checkpoint_sharded_leaves"] == ["gain", "offset", "x", "x0", "y"]
    assert Path(m["checkpoint"]) == out.resolve() / "checkpoint"
    state = Path(m["checkpoint"]) / "0" / "state"
    assert (state / "ocdbt.process_0").is_dir() and (state / "ocdbt.process_1").is_dir()
    _check_checkpoint_in_one_process(m)


def _check_checkpoint_in_one_process(m: dict) -> None:
    """Reference: the fingerprints the two processes recorded of their global arrays (checked
    by ``load``), and the initial states drawn again here from the same seed."""
    import jax
    import numpy as np

    from experiments.pendulum_common import initial_states, pendulum_problem
    from jmbrl.utils import sharded_checkpoint as sc

    target = {
        k: jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype))
        for k, (shape, dtype) in m["checkpoint_leaves"].items()
    }
    restored = sc.load(m["checkpoint"], target)
    assert restored.step == 0 and restored.metadata["seed"] == 0
    p, _ = pendulum_problem()
    x0 = np.asarray(initial_states(p, jax.random.key(0), 8))
    np.testing.assert_array_equal(np.asarray(restored.tree["x0"]), x0)


def test_supervise_stops_the_others_when_one_fails(tmp_path):
    """Reference: the failing command's own exit code and output. When one process fails
    the launcher stops the other at once (a peer would otherwise wait in a collective)."""
    pid_file = tmp_path / "sleeper.pid"
    sleeper = (
        f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    )
    failing = (  # fails once the sleeper runs
        f"import os, sys, time\nwhile not os.path.exists({str(pid_file)!r}): time.sleep(0.05)\n"
        "print('boom'); sys.exit(3)"
    )
    commands = [[sys.executable, "-c", sleeper], [sys.executable, "-c", failing]]
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"process 1 exited with code 3:\s+boom"):
        supervise(commands, logs, timeout=60)
    assert time.monotonic() - t0 < 30
    assert _gone(int(pid_file.read_text()))


def test_supervise_timeout_ends_every_process(tmp_path):
    """Reference: the timeout given. Past it every process is ended and TimeoutError says so."""
    pid_files = [tmp_path / f"{i}.pid" for i in range(2)]
    commands = [
        [sys.executable, "-c", f"import os, time; open({str(p)!r}, 'w').write(str(os.getpid()))"
         "; time.sleep(60)"]
        for p in pid_files
    ]  # fmt: skip
    with pytest.raises(TimeoutError, match="longer than 3 s"):
        supervise(commands, [tmp_path / "a.log", tmp_path / "b.log"], timeout=3)
    for p in pid_files:
        assert _gone(int(p.read_text()))


@pytest.mark.parametrize(
    "argv, message",
    [
        ([], "either --process_id I with --coordinator, or --cluster"),
        (["--process_id", "0"], "--process_id needs --coordinator"),
        (["--process_id", "2", "--coordinator", "localhost:1"], r"must be in \[0, 2\)"),
        (["--cluster", "--process_id", "0"], "either --process_id"),
        (["--process_id", "x"], "expected an integer"),
        (
            ["--process_id", "1", "--coordinator", "h:1", "--net.epochs", "0"],
            "--net.epochs 0 must be",
        ),
    ],
)
def test_process_cli_refuses_bad_usage(argv, message, capsys):
    """Reference: the command line given; each mistake exits 2 naming it, before the runtime
    starts."""
    assert main(argv) == 2
    assert re.search(message, capsys.readouterr().err)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--num_processes", "3"], "--initial_states must split evenly over --num_processes 3"),
        (["--num_rollouts", "63"], "--num_rollouts must split evenly"),
        (["--num_points", "4005"], "the train/eval split of --num_points must split evenly"),
        (["--num_processes", "0"], "--num_processes must be >= 1"),
        (["--timeout", "0"], "--timeout must be > 0"),
    ],
)
def test_launcher_refuses_uneven_batches_before_any_work(argv, message, tmp_path, capsys):
    """Reference: the settings given; a batch that does not split over the processes exits
    2 naming it, and no run directory is made."""
    from experiments.run import main as run_main

    out = tmp_path / "run"
    assert run_main(["multihost-demo", *argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_launcher_passes_every_setting_on():
    """Reference: the config; the processes parse the launcher's arguments (the settings
    that are not the defaults, a group's as ``--net.KEY``) back to it."""
    net = FitOptions(learning_rate=1e-4, hidden=8)
    config = MultihostConfig(initial_states=8, threshold=0.5, reference=False, net=net)
    assert config_from_args(MultihostConfig, _config_args(config)) == config


def test_distributed_helpers_in_one_process():
    """Reference: the host arrays given. Without ``initialize`` the helpers act on this
    process's devices: its rows are all rows, and gather returns the data unchanged."""
    import jax
    import numpy as np

    from jmbrl.utils import distributed as dist

    mesh = dist.global_mesh()
    info = dist.process_info()
    assert (info.process_id, info.num_processes) == (0, 1)
    assert mesh.shape == {"batch": len(jax.devices())}
    n = 4 * mesh.size
    assert dist.local_rows(n, mesh) == slice(0, n)
    x = np.arange(2 * n, dtype=np.float32).reshape(n, 2)
    g = dist.shard_batch({"x": x}, mesh)["x"]
    assert g.shape == (n, 2) and g.sharding == dist.batch_sharding(mesh)
    np.testing.assert_array_equal(dist.gather(g), x)
    key = dist.replicate(jax.random.key(3), mesh)
    np.testing.assert_array_equal(jax.random.key_data(key), jax.random.key_data(jax.random.key(3)))


def test_sharded_checkpoint_takes_a_relative_path(tmp_path, monkeypatch):
    """Reference: the array saved. orbax refuses relative paths; ``save``, ``steps`` and
    ``load`` take one from the current directory (as ``make multihost-demo``'s ``--out``)."""
    import numpy as np

    from jmbrl.utils import sharded_checkpoint as sc

    monkeypatch.chdir(tmp_path)
    x = np.arange(6, dtype=np.float32).reshape(3, 2)
    assert sc.save("runs/ckpt", 0, {"x": x}) == tmp_path / "runs" / "ckpt" / "0"
    assert sc.steps("runs/ckpt") == [0]
    np.testing.assert_array_equal(np.asarray(sc.load("runs/ckpt", {"x": x}).tree["x"]), x)
