"""Run a test script in a fresh Python process and read back its result; the command line a
make target runs.

For what one process cannot undo: the number of (CPU) devices is fixed when JAX starts, and
glibc's ``malloc`` settings are process-wide.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def make_command_line(target: str, args: list[str]) -> str:
    """The command line ``make <target> ARGS=...`` runs (from ``make -n`` in the repository),
    with the venv's interpreter replaced by this one (the steps that set up the venv left
    out): to run a documented make target as written, from any directory."""
    dry = subprocess.run(
        ["make", "-n", target, "ARGS=" + " ".join(args)],
        cwd=ROOT, capture_output=True, text=True, check=True,
    )  # fmt: skip
    lines = [line for line in dry.stdout.splitlines() if "experiments.run" in line]
    assert len(lines) == 1, dry.stdout
    interpreter, rest = lines[0].split(" ", 1)
    assert interpreter == ".venv/bin/python", lines[0]
    return f"{shlex.quote(sys.executable)} {rest}"


def run_json_script(
    script: str,
    host_devices: int | None = None,
    drop_env: tuple[str, ...] = (),
    timeout: float = 300,
) -> dict[str, Any]:
    """Run ``script`` with jit on and return the JSON object printed on its last line.

    Args:
        script: Python source; it must print one JSON object as its last line of output.
        host_devices: if given, JAX starts with that many CPU devices
            (``--xla_force_host_platform_device_count``).
        drop_env: further environment variables to remove for the child.
        timeout: seconds before the child is killed and the test fails.
    """
    env = dict(os.environ)
    env.pop("JAX_DISABLE_JIT", None)
    for var in drop_env:
        env.pop(var, None)
    if host_devices is not None:
        flag = f" --xla_force_host_platform_device_count={int(host_devices)}"
        env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + flag
    out = subprocess.run(
        [sys.executable, "-c", script],
        env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
