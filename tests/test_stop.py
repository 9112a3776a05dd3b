"""Every run stoppable (issue 25 §3): a real SIGTERM or SIGINT to a long compiled run.

``i2c-pendulum`` with a million iterations and no early stop would run for about an hour;
its solve runs in compiled chunks of about a second, so the signal is handled between
two chunks. ``qube-sac``'s epochs (25 000 training steps, about 25 s each) run in chunks the
same way (:func:`jmbrl.utils.chunks.run_in_chunks`), as does the MBRL loop's I2C; the
receding horizon (``--replan_every``) is one compiled call per re-plan.
Reference: the wall clock from the signal to the process's exit, which must be within 5 s,
and the run directory, marked failed (``failed.json``, interrupted) without
``metrics.json``; the exit code is 128 + the signal.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STARTUP_S = 120  # imports and the compile, on two shared cores
STOP_S = 5.0


#: the long runs: their arguments and the output line that says the long work is under way
I2C_RUN = (
    ["i2c-pendulum", "--initial_states", "2", "--max_iterations", "1000000", "--threshold", "0"],
    "states still iterating",
)
SAC_RUN = (["qube-sac", "--num_evals", "2"], "SAC env steps        0/")  # then one 480k epoch
#: 200 re-plans of the receding horizon, each its own compiled call
MPC_RUN = (["i2c-pendulum", "--initial_states", "2", "--replan_every", "1"], "receding horizon on")


def _start(out: Path, args: list[str]) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.Popen(
        [sys.executable, "-m", "experiments.run", *args, "--out", str(out)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_for_progress(proc: subprocess.Popen, marker: str) -> list[str]:
    """The output lines up to the first line with ``marker`` (the long work is under way)."""
    lines: list[str] = []
    selector = selectors.DefaultSelector()
    selector.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        if not selector.select(timeout=1.0):
            continue
        line = proc.stdout.readline()
        if not line:  # the process ended before iterating
            break
        lines.append(line)
        if marker in line:
            return lines
    proc.kill()
    raise AssertionError(f"no line with {marker!r}:\n" + "".join(lines))


@pytest.mark.slow  # a subprocess that compiles I2C or SAC (about 15-40 s)
@pytest.mark.parametrize(
    ("run", "sig"),
    [
        (I2C_RUN, signal.SIGTERM),
        (I2C_RUN, signal.SIGINT),
        (SAC_RUN, signal.SIGTERM),
        (MPC_RUN, signal.SIGTERM),
    ],
    ids=["i2c-SIGTERM", "i2c-SIGINT", "sac-SIGTERM", "mpc-SIGTERM"],
)
def test_a_long_compiled_run_stops_within_5_s(tmp_path, run, sig):
    out = tmp_path / "run"
    args, marker = run
    proc = _start(out, args)
    try:
        lines = _wait_for_progress(proc, marker)
        if run is SAC_RUN:
            time.sleep(10.0)  # past the pre-fill and the epoch's compile, into its steps
        sent = time.monotonic()
        proc.send_signal(sig)
        rest, _ = proc.communicate(timeout=30)
        stopped_s = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert stopped_s < STOP_S, (stopped_s, "".join(lines) + rest)
    assert proc.returncode == 128 + sig, "".join(lines) + rest
    assert "interrupted" in rest and "Traceback" not in rest, rest
    failed = json.loads((out / "failed.json").read_text())
    assert failed["interrupted"] is True and failed["error"] == sig.name
    assert not (out / "metrics.json").exists()
