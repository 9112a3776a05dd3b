"""Installing where users are (issue 26 §1): the Pythons ``pyproject.toml`` accepts are the
ones its classifiers, the Makefile and ``docs/install.md`` name, and the Makefile's choice of
interpreter refuses an unsupported one in one line and makes ``.venv`` again when a setup did
not finish or another Python made it.

The Makefile is run with ``make -n`` in a copy of it (no ``.venv`` is made, nothing is
downloaded) against stand-in interpreters: shell scripts that print what the Makefile's probe
prints (``cpython-3.12``), on a ``PATH`` that holds only them."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
MAKEFILE = (ROOT / "Makefile").read_text()
MAKE = shutil.which("make")


def _make_list(name: str) -> list[str]:
    """The words of the Makefile's ``NAME := ...`` line."""
    (line,) = re.findall(rf"^{name}\s*:=(.*)$", MAKEFILE, re.M)
    return line.split()


PY_VERSIONS = _make_list("PY_VERSIONS")
CANDIDATES = _make_list("PYTHON_CANDIDATES")
NEEDS = f"jmbrl needs CPython {PY_VERSIONS[0]} to {PY_VERSIONS[-1]}"
_LOW, _HIGH = (int(v.split(".")[1]) for v in (PY_VERSIONS[0], PY_VERSIONS[-1]))


def test_requires_python_classifiers_makefile_and_docs_name_the_same_pythons():
    """Reference: PEP 440 (``packaging``) on ``requires-python``, for every minor 3.6-3.19."""
    spec = SpecifierSet(PYPROJECT["requires-python"])
    accepted = [f"3.{m}" for m in range(6, 20) if spec.contains(f"3.{m}.0")]
    assert accepted == [v for v in accepted if spec.contains(f"{v}.99")]  # whole minors only
    prefix = "Programming Language :: Python :: "
    classified = [c[len(prefix) :] for c in PYPROJECT["classifiers"] if c.startswith(prefix)]
    assert [c for c in classified if re.fullmatch(r"3\.\d+", c)] == accepted
    assert "Programming Language :: Python :: Implementation :: CPython" in PYPROJECT["classifiers"]
    assert PY_VERSIONS == accepted
    assert CANDIDATES == [f"python{v}" for v in accepted] + ["python3"]
    assert "{}.{}".format(*sys.version_info[:2]) in accepted  # the suite runs on one of them
    install = (ROOT / "docs" / "install.md").read_text()
    assert all(v in install for v in accepted), "docs/install.md must name every Python"


@pytest.fixture
def project(tmp_path):
    """A copy of the Makefile and pyproject.toml, and an empty ``bin/`` for stand-ins."""
    assert MAKE is not None, "GNU make is needed: the Makefile is the install path under test"
    for name in ("Makefile", "pyproject.toml"):
        shutil.copy(ROOT / name, tmp_path / name)
    (tmp_path / "bin").mkdir()
    return tmp_path


def _fake(path: Path, version: str) -> str:
    """A stand-in interpreter at ``path`` answering any call as CPython ``version`` would
    answer the Makefile's probe (``pip --version`` included: exit status 0)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"#!/bin/sh\necho cpython-{version}\n")
    path.chmod(0o755)
    return str(path)


def _make(project: Path, *args: str, dry: bool = True) -> subprocess.CompletedProcess:
    """``make -n ARGS`` (``make ARGS`` when not ``dry``) in ``project``, with only its
    stand-ins on ``PATH`` and none of this run's make variables (``MAKEFLAGS``) or ``PYTHON``."""
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "PYTHON")}
    env["PATH"] = str(project / "bin")
    argv = [MAKE, *(["-n"] if dry else []), *args]
    return subprocess.run(argv, cwd=project, env=env, capture_output=True, text=True, timeout=30)


def _refused(result: subprocess.CompletedProcess) -> str:
    assert result.returncode != 0 and result.stdout == "", result
    (line,) = result.stderr.splitlines()  # one line, make's own "Stop." included
    assert NEEDS in line and "PYTHON=/path/to/python3.x" in line
    return line


@pytest.mark.parametrize("version", [f"3.{_LOW - 1}", f"3.{_HIGH + 1}", "2.7"])
def test_an_unsupported_python_given_as_python_is_refused_in_one_line(project, version):
    fake = _fake(project / "bin" / "py", version)
    line = _refused(_make(project, "setup", f"PYTHON={fake}"))
    assert f"PYTHON={fake} is cpython-{version}" in line


def test_a_python_that_does_not_run_is_refused_in_one_line(project):
    line = _refused(_make(project, "setup", "PYTHON=/nonexistent"))
    assert "PYTHON=/nonexistent is not a Python that runs" in line
    line = _refused(_make(project, "which-python", "PYTHON=/nonexistent"))
    assert "PYTHON=/nonexistent" in line


def test_no_supported_python_on_path_is_refused_naming_what_was_found(project):
    _fake(project / "bin" / "python3", "3.10")
    line = _refused(_make(project, "setup"))
    found = " ".join(f"{p}: none" for p in CANDIDATES[:-1]) + " python3: cpython-3.10"
    assert f"no supported Python on PATH ({found})" in line


@pytest.mark.parametrize(
    ("on_path", "chosen"),
    [
        ({"python3": "3.10", "python3.12": "3.12", "python3.13": "3.13"}, "python3.12"),
        ({"python3": "3.13", "python3.11": "3.11", "python3.12": "3.12"}, "python3.11"),
        ({"python3": "3.12"}, "python3"),
        ({"python3": "3.12", "python3.11": "3.10"}, "python3"),  # a name is not a version
    ],
)
def test_the_first_supported_interpreter_on_path_makes_the_venv(project, on_path, chosen):
    for name, version in on_path.items():
        _fake(project / "bin" / name, version)
    result = _make(project, "setup")
    assert result.returncode == 0, result.stderr
    assert f"{chosen} -m venv .venv" in result.stdout
    assert re.search(r"\.venv/bin/python -m pip install --quiet -e \"?\.\[dev\]", result.stdout)
    which = _make(project, "-s", "which-python", dry=False)
    assert which.stdout == f"{chosen} cpython-{on_path[chosen]}\n", which


def _venv(project: Path, version: str, *, stamp: str | None) -> None:
    """A ``.venv`` whose python answers as ``version``, its stamp older than pyproject.toml,
    newer, or missing (a setup that did not finish)."""
    _fake(project / ".venv" / "bin" / "python", version)
    if stamp is not None:
        (project / ".venv" / ".installed").write_text("")
        t = time.time() - 1000  # in the past: make warns about times in the future
        os.utime(project / "pyproject.toml", (t, t))
        t += -100 if stamp == "old" else 100
        os.utime(project / ".venv" / ".installed", (t, t))


@pytest.mark.parametrize(
    ("version", "stamp", "why"),
    [
        ("3.11", None, "a setup that did not finish left it"),
        ("3.10", None, "a setup that did not finish left it"),
        ("3.10", "old", "its python is cpython-3.10"),
        ("3.13", "new", "its pip does not run"),
        (None, "new", "its python is one that does not run"),
    ],
)
def test_a_venv_left_by_a_failed_or_other_python_setup_is_made_again(project, version, stamp, why):
    _fake(project / "bin" / "python3.11", "3.11")
    _venv(project, version or "3.11", stamp=stamp)
    python = project / ".venv" / "bin" / "python"
    if version is None:  # its interpreter is gone (a dangling link)
        python.unlink()
        python.symlink_to(project / "gone" / "python3.11")
    elif why == "its pip does not run":
        python.write_text(f'#!/bin/sh\n[ "$2" = pip ] && exit 1\necho cpython-{version}\n')
    if version is not None and stamp == "new":  # make sees nothing to do: pyproject changes
        assert "Nothing to be done" in _make(project, "setup").stdout
        os.utime(project / "pyproject.toml")
    result = _make(project, "setup")
    assert result.returncode == 0, result.stderr
    assert f"making .venv again ({why})" in result.stdout
    assert "rm -rf .venv" in result.stdout and "python3.11 -m venv .venv" in result.stdout


def test_a_finished_venv_is_kept_and_updated_in_place_when_pyproject_changes(project):
    _venv(project, "3.12", stamp="old")  # no interpreter on PATH is needed to keep it
    result = _make(project, "setup")
    assert result.returncode == 0, result.stderr
    assert "-m venv" not in result.stdout and "rm -rf" not in result.stdout
    assert '.venv/bin/python -m pip install --quiet -e ".[dev]"' in result.stdout
    # the suite's own make calls (tests/test_readme.py) see the defaults, not ARGS=...
    for target in ("test", "test-jit"):
        lines = _make(project, target, "ARGS=tests/test_install.py").stdout.splitlines()
        assert any(line.startswith("MAKEFLAGS= ARGS= ") and "pytest" in line for line in lines)


def test_python_naming_another_version_than_the_venv_makes_it_again(project):
    _venv(project, "3.11", stamp="new")
    same = _fake(project / "bin" / "other311", "3.11")
    assert "Nothing to be done" in _make(project, "setup", f"PYTHON={same}").stdout
    fake = _fake(project / "bin" / "py312", "3.12")
    result = _make(project, "setup", f"PYTHON={fake}")
    assert result.returncode == 0, result.stderr
    assert f"PYTHON={fake} is cpython-3.12" in result.stdout
    assert f"{fake} -m venv .venv" in result.stdout
    _refused(_make(project, "test", "PYTHON=/nonexistent"))  # even with a finished .venv
