"""The README's and the guides' code runs as written: every ``python`` block of README.md and
``docs/*.md`` is executed (jit on, in a fresh namespace; a block whose first line is
``# sketch`` shows names of the reader's own and is only compiled), and every ``python -m
experiments.run`` / ``make run ARGS=...`` command of their ``bash`` blocks names an experiment
and keys that exist, with values the experiment accepts (parsed and validated as the CLI
does, not run: they take minutes).

Every ``make <target>`` that the README and ``docs/`` show (in ``bash`` blocks and inline
code) is a target of the Makefile whose command lines (``make -n``) are well formed: each
runs in bash with the interpreter replaced by ``printf``, each ``python -m MODULE`` names a
module that exists, and each ``experiments.run`` line passes the CLI's parser and validation.
The ``make run`` lines are run for real, as written, from a directory of their own (their
default relative ``runs/<name>/<timestamp>``); ``make multihost-demo``'s own command line (a
relative ``--out``) is run for real in ``tests/test_multihost.py``.

The README is a front page: the two commands a newcomer types come first, it stays short, and
every relative link of the README and the guides points to a file (and a heading) that
exists."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shlex
import subprocess
import warnings
from pathlib import Path

import jax
import pytest

import experiments.run as cli
from experiments.core import REGISTRY, config_from_args, config_keys
from tests.subprocess_script import make_command_line

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"```(\w*)\n(.*?)```", re.S)
#: ``(doc, language, code)`` of every fenced block of the README and the guides
BLOCKS = [(doc, lang, code) for doc in DOCS for lang, code in _FENCE.findall(doc.read_text())]


def _sketch(code: str) -> bool:
    """A block that shows names of the reader's own (its first line ``# sketch``)."""
    return code.lstrip().startswith("# sketch")


def _python_blocks() -> list[tuple[str, Path]]:
    """``(code, doc)`` of the python blocks that run, once each under the first doc that
    shows it (a guide may repeat the README's example)."""
    first: dict[str, Path] = {}
    for doc, lang, code in BLOCKS:
        if lang == "python" and not _sketch(code):
            first.setdefault(code, doc)
    return list(first.items())


PYTHON = _python_blocks()
SKETCHES = [(c, d) for d, lang, c in BLOCKS if lang == "python" and _sketch(c)]


def _commands() -> list[list[str]]:
    """The experiment commands of the README's and the guides' bash blocks, as argv lists
    after ``experiments.run`` (continuation lines joined, comments dropped)."""
    commands = []
    for _, lang, code in BLOCKS:
        if lang != "bash":
            continue
        for line in code.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            if tokens[:3] == ["python", "-m", "experiments.run"]:
                commands.append(tokens[3:])
            elif tokens[:2] == ["make", "run"]:
                args = [t.split("=", 1)[1] for t in tokens[2:] if t.startswith("ARGS=")]
                commands.append(shlex.split(args[0]) if args else [])
    return [list(c) for c in dict.fromkeys(map(tuple, commands))]


COMMANDS = _commands()
README_BLOCKS = [(lang, code) for doc, lang, code in BLOCKS if doc == README]


def _make_commands() -> list[str]:
    """Every ``make ...`` command line of the README and ``docs/``: the lines of their
    ``bash`` blocks (comments dropped) and their inline code spans, deduplicated."""
    found: list[str] = []
    for doc in DOCS:
        text = doc.read_text()
        for lang, code in re.findall(r"```(\w*)\n(.*?)```", text, re.S):
            if lang == "bash":
                for line in code.replace("\\\n", " ").splitlines():
                    tokens = shlex.split(line, comments=True)
                    if tokens[:1] == ["make"]:
                        found.append(shlex.join(tokens))
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        found += [shlex.join(shlex.split(m)) for m in re.findall(r"`(make [^`]+)`", prose)]
    return list(dict.fromkeys(found))


MAKE_COMMANDS = _make_commands()
#: ``[ENV=value ...] .venv/bin/python -m MODULE ARGS``, the Makefile's ``$(PY) -m`` lines
_PY_LINE = re.compile(r"^((?:\w+=\S*\s+)*)\.venv/bin/python -m (\S+)(.*)$")
#: ``[ENV=value ...] .venv/bin/python path/to/script.py ARGS``, a ``$(PY) script`` line
_PY_SCRIPT = re.compile(r"^(?:\w+=\S*\s+)*\.venv/bin/python (\S+\.py)(?:\s.*)?$")


def _recipe(command: str) -> list[str]:
    """The command lines ``command`` (``make TARGET [VAR=value ...]``) runs, from
    ``make -n`` (nothing is run; continuation lines joined)."""
    argv = shlex.split(command)
    dry = subprocess.run(["make", "-n", *argv[1:]], cwd=ROOT, capture_output=True, text=True)
    assert dry.returncode == 0, f"{command}: {dry.stderr.strip()}"
    lines = [line.strip() for line in dry.stdout.replace("\\\n", " ").splitlines()]
    return [line for line in lines if line]


def _cli_argv(line: str) -> tuple[str, list[str]] | None:
    """``(module, argv)`` of a ``$(PY) -m MODULE ...`` line, the arguments expanded by bash
    as make's shell would (``$(date ...)`` included), or ``None`` for another line."""
    match = _PY_LINE.match(line)
    if match is None:
        return None
    env, module, args = match.groups()
    expanded = subprocess.run(
        ["bash", "-c", f"{env}set -- {args}; for a in \"$@\"; do printf '%s\\0' \"$a\"; done"],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert expanded.returncode == 0, f"{line!r}: {expanded.stderr.strip()}"
    return module, expanded.stdout.split("\0")[:-1]


def test_the_readme_has_code_to_check():
    """The README and the guides together hold enough code for these tests to mean something:
    python blocks that run, experiment commands and the Makefile's main targets; the README
    itself keeps a runnable example and a few commands."""
    assert len(PYTHON) >= 8 and len(COMMANDS) >= 15, (len(PYTHON), len(COMMANDS))
    assert any(d == README for _, d in PYTHON), "the README lost its runnable example"
    readme_commands = [c for lang, c in README_BLOCKS if lang == "bash"]
    assert "python -m experiments.run" in "".join(readme_commands)
    targets = {shlex.split(c)[1] for c in MAKE_COMMANDS}
    assert {"run", "test", "test-jit", "lint", "multihost-demo"} <= targets, targets
    assert len(SKETCHES) <= 3, [d.name for _, d in SKETCHES]  # the rest runs


def test_the_readme_starts_with_the_two_commands_and_stays_a_front_page():
    """Reference: issue 26 §3. The first code of the README is the newcomer's ``make run``
    then ``make test``; the README stays a front page (about 250 lines) whose details live in
    the guides it links."""
    lang, code = README_BLOCKS[0]
    lines = [shlex.split(line, comments=True) for line in code.splitlines()]
    assert lang == "bash" and [t[:2] for t in lines if t][:2] == [["make", "run"], ["make", "test"]]
    text = README.read_text()
    assert text.index("`make") > text.index(code), "a command before the two commands"
    assert len(text.splitlines()) <= 250, len(text.splitlines())


#: ``[text](target)`` links (images too), the target up to a space or the closing parenthesis
_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)[^)]*\)")


def _anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation but ``-`` and ``_``
    dropped, spaces as ``-``."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(doc: Path) -> set[str]:
    """The anchors of ``doc``'s headings (outside code blocks), repeats numbered as GitHub
    numbers them (``name``, ``name-1``, ...)."""
    prose = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
    seen: dict[str, int] = {}
    anchors = set()
    for heading in re.findall(r"^#{1,6} (.+)$", prose, re.M):
        base = _anchor(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        anchors.add(base if n == 0 else f"{base}-{n}")
    return anchors


def test_anchor_matches_githubs():
    """Reference: anchors GitHub gives to headings of BENCHMARKS.md (copied from its page)."""
    assert _anchor("Environments (`benchmarks/bench_envs.py`)") == (
        "environments-benchmarksbench_envspy"
    )
    assert _anchor("The global policy in the loop (`mbrl-pendulum --acting policy`)") == (
        "the-global-policy-in-the-loop-mbrl-pendulum---acting-policy"
    )


@pytest.mark.parametrize("doc", DOCS, ids=[d.name for d in DOCS])
def test_every_relative_link_points_to_a_file_and_heading_that_exist(doc):
    """Reference: the repository's files and their headings. Every relative link (outside code
    blocks) of the README and the guides names a file that exists, inside the repository, and
    a link to a heading (``file.md#anchor`` or ``#anchor``) names one the file has. Nothing
    points outside the clone (no absolute paths of this machine)."""
    prose = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
    assert "/work/" not in doc.read_text(), f"{doc.name} names a path of this machine"
    bad = []
    for target in _LINK.findall(prose):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (doc.parent / path).resolve() if path else doc
        if not file.exists() or ROOT not in (file, *file.parents):
            bad.append(f"{target}: no such file")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            bad.append(f"{target}: no heading #{anchor} in {file.name}")
    assert not bad, f"{doc.name}: " + "; ".join(bad)


@pytest.mark.parametrize("code, doc", SKETCHES, ids=[d.name for _, d in SKETCHES])
def test_sketch_block_compiles(code, doc):
    compile(code, str(doc), "exec")


@pytest.mark.compiled
@pytest.mark.parametrize(
    "code, doc", PYTHON, ids=[f"{d.stem}-{i}" for i, (_, d) in enumerate(PYTHON)]
)
def test_python_block_runs(code, doc, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever a block writes stays out of the repository
    with warnings.catch_warnings(), jax.disable_jit(False):
        # the agg backend of a headless test cannot show figures; plt.show() says so
        warnings.filterwarnings("ignore", "FigureCanvasAgg is non-interactive", UserWarning)
        exec(compile(code, str(doc), "exec"), {"__name__": "readme"})  # noqa: S102


@pytest.mark.parametrize("command", MAKE_COMMANDS)
def test_make_command_is_a_target_with_well_formed_command_lines(command):
    """Reference: the Makefile (``make -n``), bash's parser and the CLI's. The target
    exists; every line of its recipe is valid bash; every ``$(PY) -m MODULE`` names an
    installed module or one of the repository's; an ``experiments.run`` line's arguments
    pass the CLI's validation (exit code 2 on any bad key or value)."""
    lines = _recipe(command)
    assert lines, f"{command}: the target runs nothing"
    modules = 0
    for line in lines:
        syntax = subprocess.run(["bash", "-n", "-c", line], capture_output=True, text=True)
        assert syntax.returncode == 0, f"{command}: {line!r}: {syntax.stderr.strip()}"
        script = _PY_SCRIPT.match(line)
        if script is not None:  # $(PY) path/to/script.py: a script of the repository
            assert (ROOT / script.group(1)).is_file(), f"{command}: no script {script.group(1)}"
            modules += 1
            continue
        parsed = _cli_argv(line)
        if parsed is None:
            continue
        module, argv = parsed
        modules += 1
        assert importlib.util.find_spec(module) is not None, f"{command}: no module {module}"
        if module == "experiments.run":
            _check_cli_argv(argv)
    if shlex.split(command)[1] not in ("lab", "setup", "clean"):
        assert modules, f"{command}: no $(PY) -m or $(PY) script line in {lines}"


#: the ``make run`` lines the README and docs show, run for real below
RUN_COMMANDS = [c for c in MAKE_COMMANDS if shlex.split(c)[1] == "run"]


@pytest.mark.slow  # each is a whole default-sized run (about a minute on two shared cores)
@pytest.mark.parametrize("command", RUN_COMMANDS)
def test_make_run_runs_as_written(command, tmp_path):
    """Reference: the CLI's promise. The command line ``make run [ARGS=...]`` runs, run from
    a directory of its own as a newcomer would from the clone (the default, relative
    ``runs/<name>/<timestamp>``), exits 0 and leaves one finished run directory there:
    ``config.json`` naming the experiment, ``metrics.json``, no ``failed.json``."""
    argv = shlex.split(command)
    args = [a.split("=", 1)[1] for a in argv[2:] if a.startswith("ARGS=")]
    args = shlex.split(args[0]) if args else []
    name = args[0] if args and not args[0].startswith("-") else cli.DEFAULT_EXPERIMENT
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run(
        make_command_line("run", [*args, "--quiet"]), shell=True, cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert done.returncode == 0, f"{command}: {done.stderr[-3000:]}"
    (run,) = list((tmp_path / "runs" / name).iterdir())
    assert json.loads((run / "config.json").read_text())["experiment"] == name
    assert (run / "metrics.json").is_file() and not (run / "failed.json").exists()


def test_multihost_demo_writes_under_a_relative_out():
    """Reference: the Makefile. ``make multihost-demo`` passes a relative ``--out``, the
    case ``tests/test_multihost.py`` runs for real (orbax takes only absolute paths)."""
    (line,) = [line for line in _recipe("make multihost-demo") if _PY_LINE.match(line)]
    module, argv = _cli_argv(line)
    out = argv[argv.index("--out") + 1]
    assert module == "experiments.run" and argv[0] == "multihost-demo"
    assert re.fullmatch(r"runs/multihost/\d{8}-\d{6}", out), out


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(c) or "(default)" for c in COMMANDS])
def test_command_names_a_real_experiment_with_valid_keys(argv):
    """Reference: the CLI's own parser and validation (exit code 2 on any bad key or value).
    A command that reads what an earlier run wrote (a ``runs/...`` path given to
    ``--resume``, ``--model``, ``--sac``, ``--policy``, ...) cannot be validated before that
    run: its keys must still be the experiment's."""
    _check_cli_argv(argv)


def _check_cli_argv(argv: list[str]) -> None:
    """``argv`` (after ``experiments.run``) names an experiment, and its keys and values
    pass the CLI's parser and validation (keys only where it reads an earlier run's files)."""

    opts, rest = cli._split_global(argv)
    if opts["list"]:
        return
    name = rest.pop(0) if rest and not rest[0].startswith("-") else cli.DEFAULT_EXPERIMENT
    assert name in REGISTRY, name
    config_cls = REGISTRY[name].config_cls
    if opts["help"]:
        return
    if any(token.startswith("runs/") for token in rest):
        fields = {k.name for k in config_keys(config_cls)}
        keys = [t[2:].split("=")[0] for t in rest if t.startswith("--")]
        assert set(keys) <= fields, sorted(set(keys) - fields)
    else:
        config_from_args(config_cls, rest)  # raises ConfigError if anything is bad
