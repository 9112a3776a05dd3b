"""Process-level settings that make small, repeated jitted calls faster on CPU.

A batched roll-out returns fresh output buffers on every call (a pendulum roll-out of 1024
environments x 200 steps returns 6.5 MB). glibc's ``malloc`` can serve blocks of that size
with ``mmap`` and give them back to the kernel with ``munmap`` when JAX frees them (whether it
does depends on an adaptive threshold, so on what the process allocated before); then the
next call writes into pages the kernel must map and zero again: thousands of minor page
faults per call, which took longer than the roll-out itself (BENCHMARKS.md).
:func:`retain_freed_memory` asks glibc to keep such blocks in the heap for reuse instead.

Why by hand: neither JAX (its CPU client allocates with the system ``malloc``) nor the other
chosen libraries expose the allocator; glibc's own knob is ``mallopt``, reached here with
:mod:`ctypes`. The same effect without code: start Python with
``MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=67108864`` in the environment.

The cost is memory: freed blocks of up to ``threshold`` bytes stay in the process (reused by
the next call of the same size) instead of going back to the operating system.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
from pathlib import Path

__all__ = [
    "MAX_MMAP_THRESHOLD",
    "enable_compilation_cache",
    "glibc_available",
    "retain_freed_memory",
]

# mallopt parameter numbers from glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc caps M_MMAP_THRESHOLD at HEAP_MAX_SIZE / 2: 32 MiB on 64-bit builds
MAX_MMAP_THRESHOLD = 32 * 2**20


def _libc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def glibc_available() -> bool:
    """Whether this process runs on glibc, whose ``malloc`` :func:`retain_freed_memory` tunes."""
    return _libc() is not None


def retain_freed_memory(threshold: int = MAX_MMAP_THRESHOLD) -> bool:
    """Keep freed blocks of up to ``threshold`` bytes in the heap instead of unmapping them.

    Sets glibc's ``M_MMAP_THRESHOLD`` to ``threshold`` (blocks below it come from the heap,
    not from ``mmap``) and ``M_TRIM_THRESHOLD`` to ``2 * threshold`` (the heap is not
    shrunk while less than that is free at its top). Affects allocations made after the
    call, process-wide; call it once, e.g. at the top of a notebook or script.

    Args:
        threshold: bytes, ``1 .. MAX_MMAP_THRESHOLD`` (glibc refuses larger values).

    Returns:
        ``True`` if glibc accepted both settings; ``False`` where the C library is not glibc
        (nothing is changed there).

    Raises:
        ValueError: ``threshold`` outside ``1 .. MAX_MMAP_THRESHOLD``.
    """
    threshold = int(threshold)
    if not 1 <= threshold <= MAX_MMAP_THRESHOLD:
        raise ValueError(
            f"threshold must be in 1 .. {MAX_MMAP_THRESHOLD} bytes (glibc's limit), got {threshold}"
        )
    libc = _libc()
    if libc is None:
        return False
    ok_mmap = libc.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(threshold))
    ok_trim = libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2 * threshold))
    return bool(ok_mmap) and bool(ok_trim)


def enable_compilation_cache(directory: str | os.PathLike | None) -> Path | None:
    """Turn on jax's persistent compilation cache in ``directory`` (made if missing), every
    program cached however quick its compile; ``None`` leaves it off. Returns the directory.

    The loop builds fresh closures every iteration (a model fit, DAgger's programs), so jax's
    in-memory cache misses and the same XLA programs compile again each iteration; on disk
    they are found by their HLO. On the toy policy loop of ``tests/loop`` iterations 3-4 took
    6.7 s instead of 19-22 s (BENCHMARKS.md, the loop's speed). The cache is keyed by the
    program, jax's version and its flags, so a hit is the program a compile would give."""
    if directory is None:
        return None
    import jax

    path = Path(directory).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
