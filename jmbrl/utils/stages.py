"""Where a run's time goes: wall seconds and XLA compilations per stage.

:class:`Stages` times named stages (``with stages("fit"): ...``) into a dict of
``<name>_s`` (wall seconds), ``<name>_compiles`` (how many XLA programs were compiled inside
the stage) and ``<name>_compile_s`` (their backend compile seconds). The compilations are
counted with :mod:`jax.monitoring`'s duration event ``/jax/core/compile/backend_compile_duration``
(one per program XLA compiles, cache hits not counted), from a listener installed once per
process. A stage that recompiles every iteration (e.g. a training epoch whose data set grew)
shows as a count above zero in every row.
"""

from __future__ import annotations

import contextlib
import threading
import time

__all__ = ["Stages", "compile_counts"]

_EVENT = "/jax/core/compile/backend_compile_duration"
_lock = threading.Lock()
_counts = {"compiles": 0, "seconds": 0.0}
_installed = False


def _listener(event: str, duration: float, **_) -> None:
    if event == _EVENT:
        with _lock:
            _counts["compiles"] += 1
            _counts["seconds"] += float(duration)


def compile_counts() -> tuple[int, float]:
    """``(programs compiled, their compile seconds)`` in this process since the first call
    (which installs the listener)."""
    global _installed
    if not _installed:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_listener)
        _installed = True
    with _lock:
        return _counts["compiles"], _counts["seconds"]


class Stages:
    """``with stages(name): ...`` records ``name_s``, ``name_compiles`` and
    ``name_compile_s`` in :attr:`times` (a dict; a stage entered twice adds up)."""

    def __init__(self):
        self.times: dict[str, float] = {}
        compile_counts()

    @contextlib.contextmanager
    def __call__(self, name: str):
        compiles0, seconds0 = compile_counts()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            compiles, seconds = compile_counts()
            t = self.times
            t[f"{name}_s"] = t.get(f"{name}_s", 0.0) + time.perf_counter() - t0
            t[f"{name}_compiles"] = t.get(f"{name}_compiles", 0) + compiles - compiles0
            t[f"{name}_compile_s"] = t.get(f"{name}_compile_s", 0.0) + seconds - seconds0
