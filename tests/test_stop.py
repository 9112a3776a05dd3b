"""Every run stoppable (issue 25 §3): a real SIGTERM or SIGINT to a long compiled run.

``i2c-pendulum`` with a million iterations and no early stop would run for about an hour;
its solve runs in compiled chunks of about a second, so the signal is handled between
two chunks. Reference: the wall clock from the signal to the process's exit, which must be
within 5 s, and the run directory, marked failed (``failed.json``, interrupted) without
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


def _start(out: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}
    env["JAX_PLATFORMS"] = "cpu"
    args = ["i2c-pendulum", "--initial_states", "2", "--max_iterations", "1000000"]
    return subprocess.Popen(
        [sys.executable, "-m", "experiments.run", *args, "--threshold", "0", "--out", str(out)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_for_progress(proc: subprocess.Popen) -> list[str]:
    """The output lines up to the first progress line of the solve (it is iterating)."""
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
        if "states still iterating" in line:
            return lines
    proc.kill()
    raise AssertionError("no progress line from the solve:\n" + "".join(lines))


@pytest.mark.slow  # a subprocess that compiles I2C (about 15-25 s)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_long_compiled_run_stops_within_5_s(tmp_path, sig):
    out = tmp_path / "run"
    proc = _start(out)
    try:
        lines = _wait_for_progress(proc)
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
