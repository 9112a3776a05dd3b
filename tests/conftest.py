"""Test modes for jmbrl.

* Fast mode (default, ``make test``): jit is disabled (``JAX_DISABLE_JIT=1``) throughout and
  the tests marked ``compiled`` or ``slow`` are left out, so the suite takes minutes on two
  cores while every module is still exercised on tiny problems.
* Jit mode (``make test-jit`` or ``JMBRL_JIT=1``): jit on, every test, the compiled paths and
  the long end-to-end runs included. CI runs both.

Markers:

* ``@pytest.mark.x64`` runs a test with ``jax_enable_x64`` (float64 references).
* ``@pytest.mark.compiled`` re-enables jit inside the test: long scans (3000-step Qube
  roll-outs, large batches, whole experiments) are only practical compiled. Jit suite only.
* ``@pytest.mark.slow``: an eager test that takes seconds (long horizons, end-to-end paths,
  eager-against-compiled comparisons). Jit suite only.

Warnings are errors except the known third-party ones listed in ``pyproject.toml``.
"""

from __future__ import annotations

import os

import jax
import pytest

JIT_MODE = os.environ.get("JMBRL_JIT", "0") == "1"

if JIT_MODE:
    jax.config.update("jax_disable_jit", False)
else:
    jax.config.update("jax_disable_jit", True)


def pytest_report_header(config):
    mode = "jit" if JIT_MODE else "fast (jit disabled)"
    return f"jmbrl test mode: {mode}; jax {jax.__version__}"


@pytest.fixture(autouse=True)
def _jax_modes(request):
    """Apply the ``x64`` and ``compiled`` markers."""
    x64 = request.node.get_closest_marker("x64") is not None
    compiled = request.node.get_closest_marker("compiled") is not None
    with jax.enable_x64(x64):
        if compiled:
            with jax.disable_jit(False):
                yield
        else:
            yield


@pytest.fixture
def jit_mode() -> bool:
    """True when the suite runs with jit on."""
    return JIT_MODE
