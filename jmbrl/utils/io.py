"""Atomic file output: a crash or Ctrl-C never leaves a half-written file behind.

Every writer goes to a temporary file in the target directory and ``os.replace``-s it into
place, which is atomic on POSIX file systems.

Permissions: the file gets ``0o666 & ~umask``, what ``open(path, "w")`` gives a new file (not
``tempfile.mkstemp``'s 0600). A rewritten file gets the same, not its previous bits: the
replace makes a new file, and keeping the old bits would keep the 0600 of every artefact
written before this rule forever.

Temporary files are named ``.{name}.<random>.tmp``. One left behind by a killed write is
removed by the next write of the same ``name`` once it is older than
:data:`STALE_TMP_SECONDS` (see :func:`remove_stale_temporaries` for why not at once).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "STALE_TMP_SECONDS",
    "CheckedRead",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "checksum_mismatch",
    "config_differences",
    "current_umask",
    "read_checked",
    "read_spec",
    "remove_stale_temporaries",
    "save_figure",
    "sha256_hex",
    "to_jsonable",
    "write_checked",
]


# A temporary file of a write still in progress is younger than this: its data is written
# (which updates the mtime) and fsync-ed right before ``os.replace``. A minute is far longer
# than any fsync, and a stale file waiting one minute more for its removal costs nothing.
STALE_TMP_SECONDS = 60.0

# mkstemp's random part: lowercase letters, digits and "_" (no dot, so ``.a.`` does not match
# the temporaries of a target named ``a.b``, whose names are ``.a.b.<random>.tmp``).
_TMP_RANDOM = "[a-z0-9_]+"


def sha256_hex(data: bytes) -> str:
    """The SHA-256 of ``data`` as hex: the checksum both checkpoint formats record."""
    return hashlib.sha256(data).hexdigest()


def checksum_mismatch(data: bytes, recorded: str, where: str) -> str:
    """``""`` if ``data`` hashes to ``recorded``; else why not, as a phrase that follows a file
    name ("is corrupt or was modified ... (SHA-256 checksum mismatch: <where> records ...)")."""
    actual = sha256_hex(data)
    if actual == recorded:
        return ""
    return (
        f"is corrupt or was modified after it was written (SHA-256 checksum mismatch: {where} "
        f"records {recorded}, the file hashes to {actual})"
    )


def current_umask() -> int:
    """The process's umask, read without changing it where ``/proc`` tells it (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # Elsewhere the only way to read it is to set it and set it back, which is not thread-safe:
    # a file another thread creates in between gets the temporary mask. 0o077 (not 0) makes
    # that file private rather than world-writable; a rare, harmless race.
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def _tmp_pattern(name: str) -> re.Pattern:
    return re.compile(re.escape(f".{name}.") + _TMP_RANDOM + re.escape(".tmp"))


def remove_stale_temporaries(
    path: str | os.PathLike, older_than: float = STALE_TMP_SECONDS
) -> list[Path]:
    """Remove the temporary files that :func:`atomic_write_bytes` left for ``path`` (a write
    killed between creating and replacing them) whose mtime is over ``older_than`` seconds old;
    returns the removed paths.

    Only the temporaries of this target name are touched, and only old ones: a concurrent
    writer of the same file owns a young temporary, and removing it would make that writer's
    ``os.replace`` fail. A writer stalled for longer than ``older_than`` loses its write with
    a ``FileNotFoundError`` but never corrupts the target. Errors (a file that vanished, no
    permission) are ignored: cleaning up must never fail the write itself.
    """
    path = Path(path)
    pattern, now, removed = _tmp_pattern(path.name), time.time(), []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    for entry in entries:
        if not pattern.fullmatch(entry.name):
            continue
        try:
            if entry.is_file(follow_symlinks=False) and now - entry.stat().st_mtime > older_than:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path.

    The file gets mode ``0o666 & ~umask``; stale temporaries of earlier killed writes of
    ``path`` are removed (see :func:`remove_stale_temporaries`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~current_umask())  # mkstemp creates it 0600
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(value: Any) -> Any:
    """Convert arrays, numpy scalars, tuples and dataclass-like values into JSON types.

    Non-finite floats become ``None`` (JSON has no NaN); callers that must not produce them
    should check beforehand.
    """
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if hasattr(value, "__array__") and not isinstance(value, (str, bytes)):
        arr = np.asarray(value)
        if arr.ndim == 0:
            return to_jsonable(arr.item())
        return to_jsonable(arr.tolist())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return to_jsonable(value.item())
    return value


def atomic_write_json(path: str | os.PathLike, value: Any) -> Path:
    """Write ``value`` as indented JSON atomically."""
    return atomic_write_text(path, json.dumps(to_jsonable(value), indent=2, sort_keys=False) + "\n")


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import io

    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


# ----------------------------------------------------------- a payload with a checked spec
# The layout of the resumable training states (SAC's, DAgger's), rewritten again and again
# in one directory: a binary payload and a JSON spec that names the payload file and records
# its SHA-256. The payload goes to a new file named by its hash (``state.<sha>.msgpack``)
# and the spec is replaced after it, so a kill at any moment leaves either the old pair or the
# new one, both complete; older payloads are removed once the new spec is in place.
def write_checked(
    directory: str | os.PathLike, payload_name: str, payload: bytes, spec_name: str, spec: dict
) -> Path:
    """Write the payload as ``directory/<stem>.<sha256[:16]><suffix>`` of ``payload_name``,
    then ``directory/spec_name`` (``spec`` plus ``"payload"``, the file's name, and
    ``"sha256"``), each atomically; then remove the payloads of earlier writes. Returns the
    payload's path."""
    directory = Path(directory)
    digest = sha256_hex(payload)
    base = Path(payload_name)
    target = directory / f"{base.stem}.{digest[:16]}{base.suffix}"
    atomic_write_bytes(target, payload)
    atomic_write_json(directory / spec_name, {**spec, "payload": target.name, "sha256": digest})
    for old in directory.glob(f"{base.stem}.*{base.suffix}"):
        if old.name != target.name:
            old.unlink(missing_ok=True)
    return target


def read_spec(spec_file: Path, fmt: str, version: int, what: str) -> dict:
    """The JSON spec of a checkpoint, checked: a dict whose ``format`` is ``fmt`` and whose
    ``version`` is ``version``; else ``ValueError`` naming the file (``what`` names the
    thing in the message)."""
    try:
        spec = json.loads(Path(spec_file).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{spec_file} is not valid JSON: {err}") from None
    if not isinstance(spec, dict) or spec.get("format") != fmt:
        raise ValueError(f"{spec_file} is not a jmbrl {what}")
    if spec.get("version") != version:
        raise ValueError(
            f"{spec_file}: {what} version {spec.get('version')}, this code reads version {version}"
        )
    return spec


class CheckedRead(NamedTuple):
    """What :func:`read_checked` returns; unpacks as ``spec, payload, payload_file``.

    Attributes:
        spec: the parsed spec (JSON dict; its ``format``, ``version`` and checksum checked).
        payload: the payload's bytes (their SHA-256 matches the spec's).
        payload_file: the payload's path.
    """

    spec: dict
    payload: bytes
    payload_file: Path


def read_checked(
    directory: str | os.PathLike,
    spec_name: str,
    fmt: str,
    version: int,
    what: str,
) -> CheckedRead:
    """Read a :func:`write_checked` pair: :class:`CheckedRead` ``(spec, payload, payload
    path)``.

    ``fmt`` and ``version`` must match the spec's ``format`` and ``version``; ``what`` names
    the thing in messages ("SAC training state").

    Raises:
        FileNotFoundError: the directory, the spec or the payload it names is missing.
        ValueError: the spec is not JSON, of another format or version, or the payload's
            SHA-256 differs from the recorded one; each message names the file.
    """
    directory = Path(directory)
    spec_file = directory / spec_name
    if not spec_file.is_file():
        raise FileNotFoundError(f"no {what} at {directory}: {spec_file} is missing")
    spec = read_spec(spec_file, fmt, version, what)
    name = str(spec.get("payload", ""))
    payload_file = directory / name
    if not name or Path(name).name != name:
        raise ValueError(f"{spec_file} names no payload file in its directory ({name!r})")
    if not payload_file.is_file():
        raise FileNotFoundError(f"no {what} at {directory}: {payload_file} is missing")
    payload = payload_file.read_bytes()
    corrupt = checksum_mismatch(payload, str(spec.get("sha256", "")), spec_name)
    if corrupt:
        raise ValueError(f"{payload_file} {corrupt}")
    return CheckedRead(spec, payload, payload_file)


def config_differences(saved: Any, now: dict) -> list[str]:
    """The keys of ``now`` (a config as a dict) whose values differ from ``saved`` (the same
    config read back from JSON: tuples as lists, NaN and inf as null)."""
    saved = saved if isinstance(saved, dict) else {}
    return [k for k in now if _json_form(saved.get(k)) != _json_form(now[k])]


def _json_form(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_form(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_form(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):  # JSON writes null
        return None
    return value
