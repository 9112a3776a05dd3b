"""Progress you can watch while a run runs: one hook shape, two writers behind it.

The hook is brax's ``progress_fn(step, metrics)``: ``step`` an int (environment steps,
iterations, epochs: the caller says which), ``metrics`` a flat dict of numbers (others are
kept in the JSON lines and skipped by TensorBoard). SAC's ``on_eval`` already has this shape;
the MBRL loop, DAgger and the I2C experiments call it per iteration, round or chunk.

Writers (each a ``progress_fn``; :func:`fan_out` calls several):

* :class:`JsonlWriter` appends one JSON object per call to a ``.jsonl`` file and flushes it,
  so ``tail -f``, pandas (``pd.read_json(path, lines=True)``) or a notebook can follow a run
  live; a resumed run appends to the same file.
* :class:`TensorBoardWriter` writes TensorBoard event files with tensorboardX
  (``tensorboard --logdir runs/`` shows the runs live). tensorboardX rather than clu's metric
  writers: it is a small pure-Python package (numpy and protobuf), where clu brings
  TensorFlow for its TensorBoard writer. It is the optional ``log`` extra
  (``pip install -e ".[log]"``; the ``dev`` extra has it for the tests).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["JsonlWriter", "TensorBoardWriter", "fan_out", "scalars"]

ProgressFn = Callable[[int, dict], None]


def _plain(value: Any):
    """``value`` as JSON takes it: numpy scalars and arrays as numbers and lists, NaN and inf
    as ``null`` (JSON has neither)."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def scalars(metrics: dict) -> dict[str, float]:
    """The finite real numbers of ``metrics`` (booleans as 0/1; lists, strings, NaN dropped),
    by name: what a TensorBoard scalar takes."""
    out = {}
    for name, value in metrics.items():
        if hasattr(value, "ndim") and value.ndim == 0:
            value = value.item()
        if isinstance(value, bool):
            value = float(value)
        if isinstance(value, numbers.Real) and math.isfinite(float(value)):
            out[str(name)] = float(value)
    return out


class JsonlWriter:
    """``progress_fn`` appending ``{"step": step, "wall_time": unix s, **metrics}`` as one line
    of ``path`` (made with its directory when missing), flushed per call."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close)

    def __call__(self, step: int, metrics: dict) -> None:
        row = {"step": int(step), "wall_time": time.time(), **_plain(dict(metrics))}
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class TensorBoardWriter:
    """``progress_fn`` writing each finite scalar of ``metrics`` (:func:`scalars`) as a
    TensorBoard scalar ``prefix + name`` at ``step`` in ``logdir``, flushed per call.

    Raises:
        ModuleNotFoundError: tensorboardX is not installed (the message says how).
    """

    def __init__(self, logdir: str | os.PathLike, prefix: str = ""):
        try:
            from tensorboardX import SummaryWriter
        except ModuleNotFoundError:
            raise ModuleNotFoundError(
                "TensorBoard logging needs tensorboardX: pip install -e '.[log]'"
            ) from None
        self.logdir, self.prefix = Path(logdir), prefix
        self._writer = SummaryWriter(logdir=str(self.logdir))

    def __call__(self, step: int, metrics: dict) -> None:
        for name, value in scalars(metrics).items():
            self._writer.add_scalar(self.prefix + name, value, int(step))
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def fan_out(*writers: ProgressFn | None) -> ProgressFn:
    """One ``progress_fn`` calling each of ``writers`` (``None`` entries skipped) in order."""
    active = [w for w in writers if w is not None]

    def progress_fn(step: int, metrics: dict) -> None:
        for writer in active:
            writer(step, metrics)

    return progress_fn
