"""The ``python -m experiments.run`` entry point, its config parsing and its output files."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Literal

import flax
import jax
import numpy as np
import pytest

import jmbrl
from experiments import REGISTRY
from experiments.core import (
    ConfigError,
    FitOptions,
    ScheduledFitOptions,
    check_finite,
    check_resume,
    config_from_args,
    config_keys,
    describe_config,
    group,
    redefault,
)
from experiments.run import main
from jmbrl.utils.io import atomic_write_json, atomic_write_text, to_jsonable

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--num_rollouts", "2", "--pendulum_steps", "6", "--qube_steps", "12", "--quiet"]


@dataclasses.dataclass(frozen=True)
class _Cfg:
    seed: int = 0
    rate: float = 0.5
    flag: bool = False
    mode: Literal["a", "b"] = "a"
    sizes: tuple[int, ...] = (1, 2)


@dataclasses.dataclass(frozen=True)
class _Grouped:
    seed: int = 0
    net: FitOptions = group(FitOptions(hidden=32, epochs=5), "the tiny net")
    RENAMED = {"width": "net.hidden"}


@dataclasses.dataclass(frozen=True)
class _Regrouped(_Grouped):
    net: FitOptions = redefault(_Grouped, "net", layers=3)


def test_a_group_of_keys_parses_as_group_dot_key(tmp_path):
    """Reference: the group dataclass built by hand. ``--net.KEY`` sets that key of the group
    (the others keep the config's defaults); the help line joins the group's and the key's
    help; the value table checks a group's key by its own name; an old spelling and the bare
    group name are refused naming the keys; a recorded run (nested JSON, or the old flat
    spelling) reads back to the same config; a resume with another group value names it."""
    cfg = config_from_args(_Grouped, ["--net.hidden", "8", "--net.learning_rate=0.01"])
    assert cfg == _Grouped(net=FitOptions(hidden=8, epochs=5, learning_rate=0.01))
    assert config_from_args(_Regrouped, []).net == FitOptions(hidden=32, epochs=5, layers=3)
    help_text = describe_config(_Grouped)
    assert "  --net.hidden int (default 32) the tiny net: width of each residual layer" in help_text
    assert "--net.epochs int (default 5)" in help_text and "\n  --net " not in help_text
    assert describe_config(_Regrouped).count("the tiny net: residual layers") == 1
    for args, message in {
        ("--net.hidden", "0"): "--net.hidden 0 must be >= 1",
        ("--net.learning_rate", "-1"): "--net.learning_rate -1.0 must be > 0",
        ("--width", "8"): "--width is now --net.hidden",
        ("--net", "8"): "--net is a group of keys: --net.layers, --net.hidden",
        ("--net.depth", "8"): "unknown key --net.depth",
    }.items():
        with pytest.raises(ConfigError, match=re.escape(message)):
            config_from_args(_Grouped, list(args))
    # the record config.json holds (a group nested; -inf written as null) reads back
    recorded = json.loads(json.dumps(to_jsonable(dataclasses.asdict(cfg))))
    assert recorded["net"]["hidden"] == 8 and recorded["net"]["stop_loss"] is None
    assert config_from_args(_Grouped, [], recorded) == cfg
    assert config_from_args(_Grouped, [], {"width": 8}).net.hidden == 8  # an old record
    run = tmp_path / "run"
    run.mkdir()
    atomic_write_json(run / "config.json", {"experiment": "x", "config": recorded})
    check_resume(run, cfg, "x", free=())  # the same settings, -inf and null alike
    with pytest.raises(ConfigError, match=re.escape("--net.hidden 8 (now 16)")):
        check_resume(run, _Grouped(net=FitOptions(hidden=16, epochs=5)), "x", free=())


def test_every_network_key_is_defined_once():
    """Reference: :class:`FitOptions`' keys. No experiment defines an SNGP's or a fit's key
    (``num_features``, ``epochs``, ...) or a prefixed copy of one (``dyn_hidden``,
    ``policy_hidden``) outside a group; the SAC experiments' ``hidden``, ``layers``,
    ``batch_size`` and ``learning_rate`` are SACConfig's, their networks' and updates'."""
    sngp_keys = {f.name for f in dataclasses.fields(ScheduledFitOptions)}
    sac = {"pendulum-sac", "qube-sac"}
    for name, experiment in REGISTRY.items():
        for key in config_keys(experiment.config_cls):
            if "." in key.name:
                assert key.name.split(".")[1] in sngp_keys, (name, key.name)
                continue
            stem = key.name.removeprefix("dyn_").removeprefix("pol_").removeprefix("policy_")
            mirrored = stem in sngp_keys | {"features", "epochs_per_round", "dagger_epochs"}
            sac_own = name in sac and key.name in (
                "hidden",
                "layers",
                "batch_size",
                "learning_rate",
            )
            assert not mirrored or sac_own, (name, key.name)


def test_config_parsing_types_and_errors():
    """Parsed values against the literal command-line text; every bad input names its key."""
    cfg = config_from_args(
        _Cfg, ["--rate=0.25", "--flag", "true", "--mode", "b", "--sizes", "3,4,5"]
    )
    assert cfg == _Cfg(rate=0.25, flag=True, mode="b", sizes=(3, 4, 5))
    assert config_from_args(_Cfg, ["--seed", "7"]).seed == 7
    bad = {
        ("--rate", "nan"): "must be finite",
        ("--rate", "inf"): "must be finite",
        ("--rate", "fast"): "expected a number",
        ("--seed", "1.5"): "expected an integer",
        ("--flag", "maybe"): "expected true or false",
        ("--mode", "c"): "not one of a, b",
        ("--nope", "1"): "valid keys: --seed, --rate, --flag, --mode, --sizes",
    }
    for args, message in bad.items():
        with pytest.raises(ConfigError, match=message):
            config_from_args(_Cfg, list(args))
    with pytest.raises(ConfigError, match="needs a value"):
        config_from_args(_Cfg, ["--rate"])


def test_list_and_help(capsys):
    """``--list`` prints one line per registered experiment; ``NAME --help`` lists its keys."""
    assert main(["--list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(REGISTRY)
    assert any(line.startswith("envs-demo ") for line in lines)
    assert main(["envs-demo", "--help"]) == 0
    out = capsys.readouterr().out
    for field in dataclasses.fields(REGISTRY["envs-demo"].config_cls):
        assert f"--{field.name} " in out
    # --help without a name: the usage and the list; evaluate's keys in their --key KIND PATH form
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m experiments.run") and "qube-chapter4 " in out
    assert main(["evaluate", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--policy {sac|sngp|tvlgc|mixture} PATH" in out and "--policy_path" not in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["no-such-experiment"],
            "valid experiments: dagger-pendulum, envs-demo, evaluate, i2c-pendulum",
        ),
        (["envs-demo", "--bogus", "1"], "valid keys: --seed"),
        (["envs-demo", "--num_rollouts", "0"], "--num_rollouts 0 must be >= 1"),
        (["envs-demo", "--qube_env", "Qube-1-v0"], "Qube-100-v0, Qube-250-v0, Qube-500-v0"),
    ],
)
def test_bad_usage_exits_2(argv, message, capsys, tmp_path):
    """Unknown names, keys and values exit with code 2 and say what is valid; nothing is written."""
    assert main(argv + ["--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_module_entry_point_exit_code():
    """``python -m experiments.run`` in a fresh process: exit code 2 and the message on stderr."""
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.run", "envs-demo", "--unknown", "1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == 2
    assert "unknown key --unknown" in proc.stderr


def test_existing_out_dir_is_never_overwritten(tmp_path, capsys):
    """A non-empty ``--out`` is refused and its files are left as they were."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text('{"keep": 1}')
    assert main(["envs-demo", *SMALL, "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert json.loads((out / "metrics.json").read_text()) == {"keep": 1}


def _run(tmp_path: Path, name: str, *extra: str) -> dict:
    out = tmp_path / name
    assert main(["envs-demo", *SMALL, *extra, "--out", str(out)]) == 0
    return {p.name: p for p in out.iterdir()}


@pytest.mark.compiled
def test_envs_demo_writes_config_metrics_plots_and_is_repeatable(tmp_path):
    """End to end on a tiny run: the files exist, the PNGs are PNGs, the numbers are physical
    (a hanging pendulum costs (cos(pi) - 1)^2 = 4 per step) and ``--seed`` repeats a run."""
    files = _run(tmp_path, "a", "--seed", "3")
    assert {
        "config.json",
        "metrics.json",
        "pendulum_rollouts.png",
        "qube_rollouts.png",
        "qube_frames.png",
    } <= set(files)
    for name, path in files.items():
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads(files["config.json"].read_text())
    assert config["experiment"] == "envs-demo"
    assert config["config"]["seed"] == 3 and config["config"]["qube_steps"] == 12
    # what produced it, against git and the installed packages
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parents[1],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    versions = config["versions"]
    assert versions["commit"].removesuffix("+dirty") == head, versions
    assert versions["jmbrl"] == importlib.metadata.version("jmbrl") == jmbrl.__version__
    assert versions["jax"] == jax.__version__ and versions["flax"] == flax.__version__
    metrics = json.loads(files["metrics.json"].read_text())
    costs = np.asarray(metrics["pendulum"]["cumulative_cost"])
    assert costs.shape == (2,)
    # theta ~ pi +- 0.1 at rest: (cos(theta) - 1)^2 = 4 - O(theta - pi)^2 per step
    np.testing.assert_allclose(costs / 6, 4.0, atol=0.2)
    zero = metrics["qube"]["zero"]
    # near hanging at rest: 0.002 * exp(-(pi - eps)^2) per step with |eps| ~ 0.01-0.03 rad
    # (docs/environments.md 1.8), so within exp(2 pi 0.03) - 1 ~ 20 %
    np.testing.assert_allclose(
        np.asarray(zero["returns"]) / 12, 0.002 * math.exp(-(math.pi**2)), rtol=0.2
    )
    assert zero["any_done"] is False

    again = json.loads(_run(tmp_path, "b", "--seed", "3")["metrics.json"].read_text())
    other = json.loads(_run(tmp_path, "c", "--seed", "4")["metrics.json"].read_text())
    assert again["pendulum"]["cumulative_cost"] == metrics["pendulum"]["cumulative_cost"]
    assert again["qube"]["swing-up"]["returns"] == metrics["qube"]["swing-up"]["returns"]
    assert other["pendulum"]["cumulative_cost"] != metrics["pendulum"]["cumulative_cost"]


@pytest.mark.compiled
def test_default_run_dir_layout(tmp_path, monkeypatch):
    """Without ``--out`` a run goes to ``runs/<name>/<timestamp>/`` and two runs never collide."""
    monkeypatch.chdir(tmp_path)
    assert main(["envs-demo", *SMALL]) == 0
    assert main(["envs-demo", *SMALL]) == 0
    runs = sorted((tmp_path / "runs" / "envs-demo").iterdir())
    assert len(runs) == 2
    for run in runs:
        assert (run / "metrics.json").exists() and (run / "config.json").exists()


def test_atomic_writes_leave_old_file_on_failure(tmp_path, monkeypatch):
    """If the final rename fails, the previous file is intact and no temporary file remains."""
    target = tmp_path / "metrics.json"
    atomic_write_json(target, {"a": 1})

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "half")
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_json_has_no_nan_and_check_finite_names_the_quantity(tmp_path):
    """NaN never reaches JSON silently: ``check_finite`` raises with the name; JSON gets null."""
    with pytest.raises(FloatingPointError, match="Qube trajectory contains 1 non-finite"):
        check_finite("Qube trajectory", np.array([0.0, np.nan, 1.0]))
    check_finite("fine", np.ones(3))
    path = atomic_write_json(
        tmp_path / "m.json", {"x": np.array([1.0, np.inf]), "y": np.float32(2)}
    )
    assert json.loads(path.read_text()) == {"x": [1.0, None], "y": 2.0}


def test_symlog_axes_label_values_inside_one_decade_and_single_points_get_a_marker():
    """Reference: the data's own range (120 to 480 lies inside one decade, where a plain
    symlog axis labels no tick) and matplotlib's drawn line (a one-point line has no
    visible segment, so it needs a marker)."""
    import matplotlib

    matplotlib.use("agg")
    import matplotlib.pyplot as plt

    from experiments.core import line_or_marker, symlog_axis

    fig, ax = plt.subplots()
    ax.plot(np.linspace(120, 480, 10))
    symlog_axis(ax)
    ax.set_ylim(110, 490)
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_yticklabels()]
    assert "200" in labels and all(text.replace(".", "").isdigit() for text in labels if text)
    (line,) = ax.plot([0], [150.0], **line_or_marker(1))
    assert line.get_marker() == "o" and line_or_marker(5) == {}
    plt.close(fig)


# ------------------------------------------------------------------------ memory that cannot fit
@pytest.mark.parametrize(
    "argv, key, unit",
    [
        (["i2c-pendulum", "--initial_states", "100000000"], "initial_states", "TB"),
        (["i2c-pendulum", "--max_iterations", "100000000"], "max_iterations", "GB"),
        (["envs-demo", "--pendulum_steps", "100000000"], "pendulum_steps", "GB"),
        (["evaluate", "--policy", "sac", "x", "--episodes", "100000000"], "episodes", "TB"),
    ],
)
def test_sizes_that_cannot_fit_are_refused_before_any_work(argv, key, unit, capsys, tmp_path):
    """Reference: the machine's memory (``os.sysconf``) against the arrays such a run holds
    (I2C's beliefs, its per-iteration metrics ``[max_iterations, N]``, whole roll-outs): exit
    code 2, the key, its value and the estimate named, and no run directory."""
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"--{key} 100000000" in err and f"lower --{key}" in err, err
    assert f" {unit} of memory" in err and "this machine has" in err, err
    assert not (tmp_path / "out").exists()


def test_every_size_key_of_the_value_table_has_a_memory_estimate(monkeypatch):
    """Reference: the value table's size keys (``SIZE_KEYS``, less the ones that count
    repetitions in time, ``TIME_KEYS``). In every experiment each of them at 10^15 is refused
    naming it, while the defaults fit in 1 GB; and the limit is the machine's (here set to 1
    kB by ``JMBRL_MEMORY_BYTES``: the defaults are refused too)."""
    from experiments.core import (
        SIZE_KEYS,
        TIME_KEYS,
        build_config,
        check_memory,
        config_keys,
        memory_estimate,
    )

    for name, experiment in REGISTRY.items():
        base = experiment.config_cls()
        assert 0 < sum(t.bytes for t in memory_estimate(name, base)) < 1e9, name
        check_memory(name, base)
        for key in config_keys(experiment.config_cls):  # a group's keys by their own names
            leaf = key.name.rpartition(".")[2]
            if leaf not in SIZE_KEYS or leaf in TIME_KEYS:
                continue
            huge = build_config(experiment.config_cls, {key.name: 10**15})
            with pytest.raises(ConfigError, match=f"lower --{re.escape(key.name)}$"):
                check_memory(name, huge)
    monkeypatch.setenv("JMBRL_MEMORY_BYTES", "1000")
    with pytest.raises(ConfigError, match="this machine has 1 kB"):
        check_memory("i2c-pendulum", REGISTRY["i2c-pendulum"].config_cls())


# ------------------------------------------------------------------ one clear line, no leftovers
def test_an_out_that_cannot_be_created_exits_2(tmp_path, capsys):
    """Reference: the file system's answer (a path through a file; a place no directory can
    be made in, /proc): exit code 2 with one line naming --out, and nothing made."""
    afile = tmp_path / "afile"
    afile.write_text("")
    cases = {
        str(afile / "sub"): f"--out {afile / 'sub'} cannot be created: {afile} is a file",
        "/proc/jmbrl-no-such/out": "--out /proc/jmbrl-no-such/out cannot be created",
    }
    for out, message in cases.items():
        assert main(["envs-demo", *SMALL, "--out", out]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_refused_run_leaves_no_empty_runs_folder(tmp_path, monkeypatch, capsys):
    """Reference: the working directory before the run (empty). A run refused once it has
    its directory (a missing checkpoint) removes ``runs/<name>/<stamp>/`` and the
    ``runs/<name>/`` and ``runs/`` it made."""
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--policy", "tvlgc", "missing.npz", "--quiet"]) == 2
    assert "no I2C controllers at missing.npz" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "runs" / "evaluate").mkdir(parents=True)  # made by an earlier run: kept
    assert main(["evaluate", "--policy", "tvlgc", "missing.npz", "--quiet"]) == 2
    assert list((tmp_path / "runs").iterdir()) == [tmp_path / "runs" / "evaluate"]
    assert list((tmp_path / "runs" / "evaluate").iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["evaluate", "--policy", "sac", "p", "--env", "Foo-v0"],
            "--env: unknown environment id 'Foo-v0'; valid ids: CartPoleSwingUp-v0, "
            "Pendulum-v0, GymPendulum-v1, Qube-100-v0, Qube-250-v0, Qube-500-v0",
        ),
        (
            ["sngp-dynamics", "--env", "Foo-v0"],
            "--env: unknown environment id 'Foo-v0'; valid ids: Pendulum-v0, Qube-500-v0",
        ),
        (
            ["sngp-dynamics", "--env", "Qube-100-v0"],
            "--env: Qube-100-v0 is an environment id, but this experiment runs Pendulum-v0, "
            "Qube-500-v0",
        ),
        (["pendulum-sac", "--resume", "runs/no-such-run"], "the path does not exist"),
        (["dagger-pendulum", "--resume", "runs/no-such-run"], "the path does not exist"),
        (["mbrl-pendulum", "--resume", "runs/no-such-run"], "the path does not exist"),
    ],
)
def test_unknown_envs_and_mistyped_resume_paths_say_so(argv, message, tmp_path, capsys):
    """Reference: the environment ids of jmbrl.envs and the file system: exit code 2 before
    any work, the message as written, nothing made."""
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_resume_on_a_directory_that_is_not_a_run_says_so(tmp_path, capsys):
    """Reference: a directory without ``config.json`` is no run's."""
    (tmp_path / "other").mkdir()
    args = ["pendulum-sac", "--resume", str(tmp_path / "other"), "--out", str(tmp_path / "o")]
    assert main(args) == 2
    assert "is not a run directory (it has no config.json)" in capsys.readouterr().err


@dataclasses.dataclass(frozen=True)
class _FailingConfig:
    seed: int = 0
    learning_rate: float = 1e12
    fail_with: str = "fpe"


def _failing_run(config, ctx):
    if config.fail_with == "fpe":
        raise FloatingPointError("epoch loop diverged at epoch 0 (lower the learning rate)")
    if config.fail_with == "nan":
        raise FloatingPointError("roll-out states contains 3 non-finite value(s) (NaN or inf)")
    from experiments.core import ConfigError

    raise ConfigError(f"--resume {ctx.out_dir}: state.npz is truncated (damaged)")


@pytest.mark.parametrize(
    "fail_with, code, message",
    [
        ("fpe", 1, "(lower the learning rate); the setting to change: --learning_rate 1e+12"),
        ("nan", 1, "settings that can make a run diverge: --learning_rate 1e+12"),
        ("config", 2, "state.npz is truncated (damaged)"),
    ],
)
def test_a_diverging_run_and_a_damaged_file_fail_in_one_line(
    fail_with, code, message, tmp_path, capsys, monkeypatch
):
    """Reference: the exception the run raised. A FloatingPointError (a diverging fit) is one
    line naming the setting to change, exit code 1 and ``failed.json``; a ConfigError raised
    while loading (a truncated ``state.npz``) exits with 2 and removes the run directory."""
    from experiments.core import Experiment

    experiment = Experiment("failing", _FailingConfig, _failing_run, "fails")
    monkeypatch.setitem(REGISTRY, "failing", experiment)
    out = tmp_path / "out"
    assert main(["failing", "--fail_with", fail_with, "--quiet", "--out", str(out)]) == code
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    if code == 1:
        assert json.loads((out / "failed.json").read_text())["type"] == "FloatingPointError"
    else:
        assert not out.exists()
