"""One noisy import, filtered: ``mujoco.mjx`` (which brax imports) prints
``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...`` to stdout on every
machine without NVIDIA warp. The notice is harmless on CPU.

:func:`import_mjx` imports ``mujoco.mjx`` once, with stdout captured only for that import.
Afterwards it writes back every captured line except those two notices, so nothing else a
user's code printed meanwhile is lost. Python caches the module, so the later ``import brax``
statements in jmbrl print nothing. Call it before the first brax import of a module.
"""

from __future__ import annotations

import contextlib
import io
import sys

__all__ = ["NOTICES", "import_mjx", "without_notices"]

#: the line prefixes dropped
NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


@contextlib.contextmanager
def without_notices(prefixes: tuple[str, ...] = NOTICES):
    """Capture stdout inside the block, then print every captured line that does not start
    with one of ``prefixes``."""
    target = sys.stdout
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            yield
    finally:
        for line in captured.getvalue().splitlines(keepends=True):
            if not line.startswith(prefixes):
                target.write(line)


def import_mjx() -> None:
    """Import ``mujoco.mjx`` (brax's dependency) without its warp notices (idempotent)."""
    if "mujoco.mjx" in sys.modules:
        return
    with without_notices():
        import mujoco.mjx  # noqa: F401
