"""The README's code runs as written: every ``python`` block is executed (jit on, in a fresh
namespace), and every ``python -m experiments.run`` / ``make run ARGS=...`` command of the
``bash`` blocks names an experiment and keys that exist, with values the experiment accepts
(parsed and validated as the CLI does, not run: they take minutes)."""

from __future__ import annotations

import re
import shlex
import warnings
from pathlib import Path

import jax
import pytest

import experiments.run as cli
from experiments.core import REGISTRY, config_from_args

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```(\w*)\n(.*?)```", README.read_text(), re.S)
PYTHON = [code for lang, code in BLOCKS if lang == "python"]


def _commands() -> list[list[str]]:
    """The experiment commands of the bash blocks, as argv lists after ``experiments.run``
    (continuation lines joined, comments dropped)."""
    commands = []
    for lang, code in BLOCKS:
        if lang != "bash":
            continue
        for line in code.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            if tokens[:3] == ["python", "-m", "experiments.run"]:
                commands.append(tokens[3:])
            elif tokens[:2] == ["make", "run"]:
                args = [t.split("=", 1)[1] for t in tokens[2:] if t.startswith("ARGS=")]
                commands.append(shlex.split(args[0]) if args else [])
    return commands


COMMANDS = _commands()


def test_the_readme_has_code_to_check():
    assert len(PYTHON) >= 5 and len(COMMANDS) >= 10


@pytest.mark.compiled
@pytest.mark.parametrize("code", PYTHON, ids=[f"python-{i}" for i in range(len(PYTHON))])
def test_python_block_runs(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever a block writes stays out of the repository
    with warnings.catch_warnings(), jax.disable_jit(False):
        # the agg backend of a headless test cannot show figures; plt.show() says so
        warnings.filterwarnings("ignore", "FigureCanvasAgg is non-interactive", UserWarning)
        exec(compile(code, str(README), "exec"), {"__name__": "readme"})  # noqa: S102


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(c) or "(default)" for c in COMMANDS])
def test_command_names_a_real_experiment_with_valid_keys(argv):
    """Reference: the CLI's own parser and validation (exit code 2 on any bad key or value).
    A command that reads what an earlier run wrote (a ``runs/...`` path given to
    ``--resume``, ``--model``, ``--sac``, ``--policy``, ...) cannot be validated before that
    run: its keys must still be the experiment's."""
    import dataclasses

    opts, rest = cli._split_global(argv)
    if opts["list"]:
        return
    name = rest.pop(0) if rest and not rest[0].startswith("-") else cli.DEFAULT_EXPERIMENT
    assert name in REGISTRY, name
    config_cls = REGISTRY[name].config_cls
    if opts["help"]:
        return
    if any(token.startswith("runs/") for token in rest):
        fields = {f.name for f in dataclasses.fields(config_cls)}
        keys = [t[2:].split("=")[0] for t in rest if t.startswith("--")]
        assert set(keys) <= fields, sorted(set(keys) - fields)
    else:
        config_from_args(config_cls, rest)  # raises ConfigError if anything is bad
