"""Every notebook in ``examples/`` runs top to bottom (nbclient, a fresh kernel each, jit on)
and is committed with the outputs of its current code (``make notebooks``), so its plots show
when browsing and the notebooks cannot rot. The run is in the jit suite only: each one
compiles and runs real programs (the MBRL notebook runs the closed loop)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "examples").glob("*.ipynb"))
sys.path.insert(0, str(ROOT / "examples"))
from execute_notebooks import source_sha256  # noqa: E402


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_committed_outputs_are_those_of_the_current_code(path):
    """Reference: the SHA-256 of the code cells that ``make notebooks`` records beside the
    outputs. Every code cell ran (an execution count), no cell failed, at least one figure
    is in the outputs, and the recorded hash is the code's now."""
    import nbformat

    assert len(NOTEBOOKS) >= 4
    book = nbformat.read(path, as_version=4)
    code = [c for c in book.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code), (
        f"{path.name}: not executed; run make notebooks"
    )
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"], path.name
    assert any("image/png" in o.get("data", {}) for o in outputs), f"{path.name}: no figure"
    recorded = book.metadata.get("jmbrl", {}).get("source_sha256")
    assert recorded == source_sha256(book), (
        f"{path.name}: its code changed since its outputs were made; run make notebooks"
    )


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    # the kernel inherits the environment: jit on, matplotlib headless
    monkeypatch.delenv("JAX_DISABLE_JIT", raising=False)
    monkeypatch.setenv("MPLBACKEND", "agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    book = nbformat.read(path, as_version=4)
    client = NotebookClient(
        book, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}
    )
    client.execute()  # raises CellExecutionError naming the cell and its traceback
