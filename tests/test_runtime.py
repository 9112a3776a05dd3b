"""``jmbrl.utils.runtime.retain_freed_memory``: repeated jitted calls stop page-faulting.

Reference: the kernel's own count of minor page faults (``getrusage``), before and after the
call, in a fresh subprocess (glibc's ``malloc`` settings are process-wide).
"""

from __future__ import annotations

import os
import textwrap

import pytest

from jmbrl.utils import runtime
from tests.subprocess_script import run_json_script

SCRIPT = textwrap.dedent(
    """
    import ctypes, json, resource
    import jax, jax.numpy as jnp, numpy as np
    from jmbrl.envs import BatchLastEnv, make, rollout
    from jmbrl.utils.runtime import retain_freed_memory

    # a batch-last pendulum roll-out, 1024 environments x 200 steps: 6.5 MB of output
    env = BatchLastEnv(make("Pendulum-v0"), 1024)
    f = jax.jit(lambda k: rollout(env, lambda key, obs, t: -obs[1:2], k, 200, initial=False))
    x = jax.random.key(0)
    first = f(x).states

    def faults_per_call(n=20):
        # the median over n calls: a one-off growth of the heap (e.g. when a freed buffer
        # comes back a little late under load) stays out of it
        for _ in range(3):  # let the heap grow to its steady size first
            jax.block_until_ready(f(x))
        counts = []
        for _ in range(n):
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            out = f(x)
            jax.block_until_ready(out)
            del out
            counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        return float(np.median(counts))

    # glibc's initial settings, held fixed (by default it adapts them to the history of
    # frees, so the count would depend on what ran before): blocks >= 128 KiB are mmapped
    libc = ctypes.CDLL("libc.so.6")
    libc.mallopt(-3, 128 * 1024)
    libc.mallopt(-1, 128 * 1024)
    default = faults_per_call()
    accepted = retain_freed_memory()
    retained = faults_per_call()
    print(json.dumps({"default": default, "accepted": accepted, "retained": retained,
                      "same": bool(jnp.array_equal(first, f(x).states))}))
    """
)


def test_rejects_thresholds_glibc_refuses():
    with pytest.raises(ValueError, match="threshold must be in 1 .. 33554432"):
        runtime.retain_freed_memory(runtime.MAX_MMAP_THRESHOLD + 1)
    with pytest.raises(ValueError, match="threshold"):
        runtime.retain_freed_memory(0)


def test_reports_whether_glibc_is_there():
    """Reference: the platform's own C-library report."""
    import platform

    expected = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
    assert runtime.glibc_available() is expected


@pytest.mark.slow
def test_repeated_large_outputs_stop_faulting():
    """Each roll-out's 6.5 MB output costs about one fault per 4 KiB page when glibc serves it
    with a fresh ``mmap``; with freed memory retained, the pages are reused and the faults
    vanish. (The development and CI machines run glibc; elsewhere the call must report that
    it changed nothing.)"""
    if not runtime.glibc_available():
        assert runtime.retain_freed_memory() is False
        return
    result = run_json_script(
        SCRIPT, drop_env=("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")
    )
    pages = 200 * 8 * 1024 * 4 / 4096
    assert result["accepted"] is True
    assert result["default"] > 0.5 * pages, result
    assert result["retained"] < 0.05 * pages, result
    assert result["same"] is True


@pytest.mark.slow  # a fresh interpreter imports jax (and brax): seconds
def test_the_warp_notice_is_dropped_and_nothing_else(capsys):
    """Reference: the lines printed inside the filter (the two notices, then other text)
    and a fresh interpreter's stdout after importing every module that imports brax."""
    import subprocess
    import sys

    from jmbrl.utils.quiet import without_notices

    with without_notices():
        print("Failed to import warp:", "No module named 'warp'")
        print("a line of the user's")
        print("Failed to import mujoco_warp:", "No module named 'warp'")
        print("and another", 2)
    assert capsys.readouterr().out == "a line of the user's\nand another 2\n"
    code = "import jmbrl.envs, jmbrl.agents.sac, jmbrl.agents.sac.train"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == ""


_CACHE_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp
import jax.monitoring
from jmbrl.utils.runtime import enable_compilation_cache
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
enable_compilation_cache(sys.argv[1])
y = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T)(jnp.arange(12.0).reshape(3, 4))
print(json.dumps({"hits": events.count("/jax/compilation_cache/cache_hits"),
                  "y": y.tolist()}))
"""


def test_the_compilation_cache_gives_a_new_process_the_same_program_from_disk(tmp_path):
    """Reference: the first process's result, and jax's own cache-hit event. The first
    process compiles and writes the program to the cache directory; a second, fresh process
    finds it there (a hit) and computes the same numbers."""
    import json
    import subprocess
    import sys

    cache = tmp_path / "cache"

    def run():
        env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}
        out = subprocess.run(
            [sys.executable, "-c", _CACHE_SCRIPT, str(cache)],
            env=env, capture_output=True, text=True, timeout=300, check=True,
        )  # fmt: skip
        return json.loads(out.stdout.strip().splitlines()[-1])

    first = run()
    assert first["hits"] == 0 and any(cache.iterdir())
    second = run()
    assert second["hits"] >= 1 and second["y"] == first["y"]
