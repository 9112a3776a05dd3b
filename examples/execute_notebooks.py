"""Execute the notebooks of ``examples/`` and save them with their outputs (``make notebooks``).

The notebooks are committed with their outputs, so that their plots show where people
browse the repository. Each is run top to bottom in a fresh kernel (jit on, matplotlib
headless, the repository's root as the working directory, as ``tests/test_notebooks.py``
runs them) and written back with ``metadata.jmbrl.source_sha256``, the SHA-256 of its code
cells' sources: the fast suite fails when a notebook's code changed since its outputs were
made (run ``make notebooks`` again) or when a code cell has no output record.

Usage::

    python examples/execute_notebooks.py                 # every notebook
    python examples/execute_notebooks.py 04_mbrl_pendulum.ipynb
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def source_sha256(book) -> str:
    """SHA-256 of the code cells' sources, in order (what the outputs were made from)."""
    digest = hashlib.sha256()
    for cell in book.cells:
        if cell.cell_type == "code":
            digest.update(cell.source.encode() + b"\0")
    return digest.hexdigest()


def execute(path: Path, timeout: int = 1200) -> float:
    """Run ``path`` in a fresh kernel and write it back with its outputs; the wall seconds."""
    import nbformat
    from nbclient import NotebookClient

    from jmbrl.utils.io import atomic_write_text

    book = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    NotebookClient(
        book, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}
    ).execute()
    book.metadata["jmbrl"] = {"source_sha256": source_sha256(book)}
    atomic_write_text(path, nbformat.writes(book) + "\n")
    return time.perf_counter() - t0


def main(argv: list[str]) -> int:
    os.environ.pop("JAX_DISABLE_JIT", None)  # the kernels inherit the environment
    os.environ["MPLBACKEND"] = "agg"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
    )
    paths = [EXAMPLES / a for a in argv] or sorted(EXAMPLES.glob("*.ipynb"))
    for path in paths:
        if not path.is_file():
            print(f"error: no notebook {path}", file=sys.stderr)
            return 2
        print(f"{path.name}: executing ...", flush=True)
        print(f"{path.name}: saved with its outputs ({execute(path):.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main(sys.argv[1:]))
