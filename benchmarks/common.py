"""Helpers the benchmark scripts share: machine information, timing, JSON output, tables.

Nothing here imports JAX at module level: ``bench_envs --cores N`` pins the process before
JAX starts (JAX sizes its CPU thread pool from the CPUs it may use), and ``bench_sac`` times
its imports from process start, so JAX is imported inside the functions that need it.
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

# The clock of every timing here, by one name so that a test can replace it (a fake clock
# gives known durations) without touching time.perf_counter for JAX itself
_clock = time.perf_counter
# the reference point of log() and elapsed_s(): when the first benchmark module imported this
_T0 = _clock()


# --------------------------------------------------------------------------------------------
# Machine
# --------------------------------------------------------------------------------------------


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (else what :mod:`platform` reports)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def mem_total_gib() -> float | None:
    """Total memory in GiB (one decimal) from ``/proc/meminfo``; None where there is none."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def version(dist: str) -> str | None:
    """The installed version of distribution ``dist``, or None where it is not installed."""
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def loadavg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (2 decimals); None where the OS keeps none.

    Recorded at a benchmark's start and end: other processes on the machine inflate the times.
    """
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def date_utc() -> str:
    """Now, UTC, ISO 8601 to the second."""
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def machine_info() -> dict[str, Any]:
    """When and where a benchmark ran, in full: date, CPU model and counts, memory, platform,
    versions (Python, JAX, jaxlib, gymnasium, numpy, brax), JAX's backend, devices and x64
    setting, ``XLA_FLAGS`` and the load average at start (``loadavg_start``)."""
    import jax
    import numpy as np

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        affinity = None
    return {
        "date_utc": date_utc(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": affinity,
        "mem_total_gib": mem_total_gib(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": version("jaxlib"),
        "gymnasium": version("gymnasium"),
        "numpy": np.__version__,
        "brax": version("brax"),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "jax_enable_x64": bool(jax.config.jax_enable_x64),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "loadavg_start": loadavg(),
    }


# The short layouts of the scripts that recorded less (their JSON keys are kept as they were,
# so that the files in runs/bench and the figures in BENCHMARKS.md stay comparable):
# layout -> (date key, CPU key, load-average key)
SHORT_LAYOUTS = {
    "models": ("date", "machine", "load_average"),  # bench_models, bench_i2c_model, bench_mbrl
    "i2c": ("date_utc", "cpu", "load_average_start"),  # bench_i2c
}


def short_machine_info(layout: str) -> dict[str, Any]:
    """When and where a benchmark ran, briefly: date, CPU (``platform``'s name), core count,
    JAX version and load average at start, under the keys of ``SHORT_LAYOUTS[layout]``."""
    import jax

    date_key, cpu_key, load_key = SHORT_LAYOUTS[layout]
    # "date" was always local time, "date_utc" UTC
    date = date_utc() if date_key == "date_utc" else time.strftime("%Y-%m-%d %H:%M:%S")
    return {
        date_key: date,
        cpu_key: platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        load_key: loadavg(),
    }


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def timed_calls(compiled: Callable, args: Sequence, reps: int) -> list[float]:
    """Wall seconds of each of ``reps`` calls ``compiled(*args)``, each waited for with
    ``jax.block_until_ready`` (JAX dispatches asynchronously: without it the time would be
    the dispatch's only)."""
    import jax

    times = []
    for _ in range(reps):
        t = _clock()
        jax.block_until_ready(compiled(*args))
        times.append(_clock() - t)
    return times


@dataclass(frozen=True)
class Timing:
    """What :func:`compile_and_time` measured: ``compile_s`` (trace, lower and XLA compile),
    ``times_s`` (each timed call) and ``output`` (the warm-up call's result, None unless
    asked for)."""

    compile_s: float
    times_s: list[float]
    output: Any

    @property
    def median_s(self) -> float:
        """The median call: the figure reported (robust to a call slowed by other load)."""
        return statistics.median(self.times_s)

    @property
    def min_s(self) -> float:
        """The best call: the closest to the machine's undisturbed speed."""
        return min(self.times_s)


def compile_and_time(fn: Callable, *args, reps: int, keep_output: bool = False) -> Timing:
    """Compile ``jax.jit(fn)`` for ``args`` (``.lower().compile()``, timed apart), run it once
    to warm up (the first call of a compiled function allocates and may be slower), then time
    ``reps`` calls with :func:`timed_calls`. ``keep_output``: return the warm-up's result
    (else it is freed before the timed calls, so they run with the same memory resident)."""
    import jax

    t0 = _clock()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = _clock() - t0
    output = jax.block_until_ready(compiled(*args))
    if not keep_output:
        output = None
    return Timing(compile_s, timed_calls(compiled, args, reps), output)


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def elapsed_s() -> float:
    """Seconds since this module was first imported (about when the benchmark started)."""
    return _clock() - _T0


def log(msg: str) -> None:
    """Print ``msg`` with the seconds since the start, flushed (progress of long runs)."""
    print(f"[{elapsed_s():7.1f}s] {msg}", flush=True)


def fmt_rate(x: float | None) -> str:
    """A rate with 3 significant digits and a k/M/G suffix (``-`` for None or non-finite)."""
    if x is None or not math.isfinite(x):
        return "-"
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if x >= scale:
            return f"{x / scale:.3g}{unit}"
    return f"{x:.3g}"


def print_table(headers: list[str], rows: list[list[str]], align: str | None = None) -> None:
    """Print a plain fixed-width table (``align``: one ``l``/``r`` per column; default: the
    first column left, the others right)."""
    align = align or "l" + "r" * (len(headers) - 1)
    widths = [max(len(str(c)) for c in col) for col in zip(headers, *rows)]

    def fmt(row):
        cells = [
            str(c).ljust(w) if a == "l" else str(c).rjust(w) for c, w, a in zip(row, widths, align)
        ]
        return "  ".join(cells).rstrip()

    print(fmt(headers))
    print("  ".join("-" * w for w in widths))
    for row in rows:
        print(fmt(row))
    print(flush=True)


def write_json(path: str | os.PathLike, payload: Any, prefix: str = "") -> None:
    """Write ``payload`` as JSON to ``path`` atomically (an interrupted run leaves no half
    file; parent folders are made) and say so."""
    from jmbrl.utils.io import atomic_write_json

    atomic_write_json(path, payload)
    print(f"{prefix}wrote {path}")
