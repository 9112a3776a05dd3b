"""``make bench QUICK=1`` runs as written: every command line of its recipe (``make -n``) runs,
exits 0 and writes its JSON file with the keys the full ``make bench`` writes.

Reference for the keys: each script's ``write_json`` payload on its full path, written down
here (:data:`FULL_KEYS`), not read from the quick run: the quick settings may shrink sizes and
counts, not drop what a full run reports. A path ``a.b[]`` means every element of the list
``b`` of the dict ``a`` (there must be at least one); its keys are a subset check, so a key a
full run writes only with options ``make bench`` does not pass (``bench_models``'s
``against_torch``) is not asked for.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_BENCH_LINE = re.compile(r"^\.venv/bin/python -m benchmarks\.(\w+) (.*)$")
#: the variables a caller's environment could set for make; the dry run sees the Makefile's
#: defaults, as ``make bench QUICK=1`` typed in a plain shell does
_MAKE_VARS = ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "ARGS", "QUICK", "TORCH_PYTHON")

_MACHINE = {"cpu_count", "jax"}
_ENV_ROW = {"env", "env_id", "path", "batch", "horizon", "compile_s", "median_s", "min_s"}
_ENV_ROW |= {"steps_per_s", "steps_per_s_best", "outputs_finite", "times_s", "trace_lower_s"}
_ENVS = {
    "": {"benchmark", "machine", "config", "gymnasium", "jmbrl", "variants", "targets"}
    | {"local_copies_max_abs_diff"},
    "machine": _MACHINE | {"cpus_used", "malloc", "loadavg_start", "loadavg_end"},
    "gymnasium[]": {"kind", "name", "num_envs", "presampled_actions", "env_steps", "steps_per_s"},
    "jmbrl[]": _ENV_ROW | {"cpu_median_s", "minor_faults_per_call"},
    "targets": {"pendulum_ratio", "qube_steps_per_s", "gym_single_steps_per_s"},
    "targets.pendulum_ratio": {"ratio", "target", "pass"},
    "targets.qube_steps_per_s": {"steps_per_s", "target", "pass"},
}
_LOOP_ROW = {"seed", "acting", "solved", "solved_at_env_steps", "iterations", "final_n_success"}
_LOOP_ROW |= {"best_score"}
_LOOP_ROW |= {"final_eval_success", "wall_s", "per_iteration_s", "compiles_and_seconds"}
_LOOP_ROW |= {"solve_wall_s"}
_SAC_ROW = {"env", "seed", "bar", "solved", "solved_at_env_steps", "wall_s", "curve"}
_SAC_ROW |= {"solve_wall_s"}
#: output file -> {path: keys} of the full run's JSON (module docstring)
FULL_KEYS: dict[str, dict[str, set[str]]] = {
    "envs.json": _ENVS,
    "envs-1core.json": _ENVS,
    "models.json": {
        "": {"machine", "training", "i2c_pass", "prediction"},
        "machine": _MACHINE | {"load_average_end"},
        "training[]": {"case", "samples", "batch", "layers", "compile_s", "epoch_s"}
        | {"best_epoch_s", "samples_per_s"},
        "i2c_pass": {"case", "compile_s", "pass_s", "best_pass_s"},
        "prediction": {"case", "compile_s", "predict_s", "best_predict_s"},
    },
    "i2c.json": {
        "": {"machine", "i2c", "ilqr"},
        "machine": _MACHINE | {"load_average_end"},
        "i2c[]": {"n", "iterations", "compile_s", "run_s", "best_run_s", "per_iteration_s"}
        | {"total_s"},
        "ilqr[]": {"n", "start", "compile_s", "run_s", "iterations_max", "per_iteration_s"}
        | {"mean_cost"},
    },
    "i2c_model.json": {
        "": {"machine", "rows"},
        "machine": _MACHINE | {"load_average_end"},
        "rows[]": {"case", "n", "iterations", "compile_s", "per_iteration_s"}
        | {"best_per_iteration_s"},
    },
    "sac.json": {
        "": {"threshold", "results"},
        "results[]": {"setting", "seed", "trainer", "solved", "solve_s", "process_s"}
        | {"env_steps", "final_return", "curve", "first_eval_s", "config"},
    },
    "policies.json": {
        "": {"machine", "sac_qube", "dagger"},
        "machine": _MACHINE | {"loadavg_start"},
        "sac_qube[]": {"num_envs", "grad_updates_per_step", "env_steps", "env_steps_per_s"}
        | {"grad_updates_per_s", "wall_s_with_compile"},
        "dagger": {"round_s", "steady_round_s", "episodes_per_round", "horizon"}
        | {"epochs_per_round", "buffer_size", "policy"},
    },
    "mbrl.json": {
        "": {"machine", "pendulum", "qube", "sac", "summary"},
        "pendulum": {"controllers", "policy"},
        "pendulum.controllers[]": _LOOP_ROW,
        "pendulum.policy[]": _LOOP_ROW | {"spread100_up"},
        "qube": {"controllers", "policy"},
        "qube.controllers[]": _LOOP_ROW,
        "qube.policy[]": _LOOP_ROW | {"spread100_up"},
        "sac[]": _SAC_ROW,
        "summary": {"pendulum_controllers", "pendulum_policy", "qube_controllers"}
        | {"qube_policy", "sac_Pendulum-v0", "sac_Qube-100-v0"},
        "summary.qube_policy": {"loop_steps", "loop_wall_s"},
        "summary.sac_Qube-100-v0": {"sac_steps", "sac_wall_s"},
    },
}


@functools.cache
def _bench_lines(*variables: str) -> tuple[tuple[str, str, str], ...]:
    """``(module, out, line)`` of each benchmark line of ``make -n bench VARIABLES``, in
    order (``out``: the ``--out`` argument as written; the venv's set-up lines left out)."""
    env = {k: v for k, v in os.environ.items() if k not in _MAKE_VARS}
    dry = subprocess.run(
        ["make", "-n", "bench", *variables],
        cwd=ROOT, env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    rows = []
    for line in dry.stdout.splitlines():
        match = _BENCH_LINE.match(line.strip())
        if match is not None:
            argv = shlex.split(match.group(2))
            rows.append((match.group(1), argv[argv.index("--out") + 1], line.strip()))
    return tuple(rows)


def test_quick_passes_quick_to_every_line_and_writes_apart():
    """Reference: the Makefile's promise. ``make bench QUICK=1`` runs the same scripts in the
    same order as ``make bench``, each with ``--quick`` (once), writing the same file names
    under ``runs/bench-quick/`` instead of ``runs/bench/``; ``make bench`` itself passes
    ``--quick`` only to ``bench_sac`` (its full run), and ``QUICK=0`` is the full run. Every
    output has its reference keys here."""
    full, quick = _bench_lines(), _bench_lines("QUICK=1")
    assert [m for m, _, _ in quick] == [m for m, _, _ in full] and len(full) == 8, full
    for (_, out_full, line_full), (_, out_quick, line_quick) in zip(full, quick, strict=True):
        assert out_full == "runs/bench/" + Path(out_full).name, line_full
        assert out_quick == "runs/bench-quick/" + Path(out_full).name, line_quick
        assert shlex.split(line_quick).count("--quick") == 1, line_quick
        assert ("--quick" in shlex.split(line_full)) == ("bench_sac" in line_full), line_full
    assert sorted(Path(out).name for _, out, _ in quick) == sorted(FULL_KEYS)
    assert _bench_lines("QUICK=0") == full


def _at(obj, path: str) -> list:
    """The objects at ``path`` (``a.b[]``: every element of list ``b`` of dict ``a``)."""
    found = [obj]
    for part in path.split(".") if path else []:
        each = part.endswith("[]")
        name = part[:-2] if each else part
        assert all(isinstance(o, dict) and name in o for o in found), f"{path}: no {name}"
        found = [o[name] for o in found]
        if each:
            assert all(isinstance(o, list) and o for o in found), f"{path}: no rows"
            found = [row for rows in found for row in rows]
    return found


@pytest.mark.slow  # 23 s to 2.8 min a line, 7.5 min for the 8 on 2 cores (compilation)
@pytest.mark.parametrize("name", sorted(FULL_KEYS))
def test_make_bench_quick_line_runs_as_written_and_writes_its_keys(name, tmp_path):
    """Reference: :data:`FULL_KEYS` (module docstring). The line of ``make bench QUICK=1``
    that writes ``name`` runs as written (the venv's interpreter replaced by this one), jit
    on, exits 0 and leaves a JSON file that parses, with every key of the full run's.

    It runs with its working directory a fresh temporary folder and the repository on
    ``PYTHONPATH`` (as ``tests/test_readme.py`` runs ``make run``): the relative ``--out
    runs/bench-quick/...`` is the one written, resolved there, so the test never writes into
    the clone (a user's own ``runs/bench-quick/``, or ``runs/bench/``, stays untouched) and
    cannot pass on a file an earlier run left. The scripts find nothing else by relative
    path; ``bench_i2c`` and ``bench_sac`` start their fresh processes with ``sys.executable
    -m``, which the inherited ``PYTHONPATH`` resolves the same way."""
    ((module, out, line),) = [r for r in _bench_lines("QUICK=1") if Path(r[1]).name == name]
    interpreter, rest = line.split(" ", 1)
    assert interpreter == ".venv/bin/python", line
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_DISABLE_JIT", *_MAKE_VARS)}
    env.pop("JMBRL_TORCH_PYTHON", None)  # bench_models' A/B default: not what the line says
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run(
        f"{shlex.quote(sys.executable)} {rest}", shell=True, cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, f"{line}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    written = tmp_path / out
    assert written.is_file(), f"{line}: no {out}\n{done.stdout[-2000:]}"
    payload = json.loads(written.read_text())
    for path, keys in FULL_KEYS[name].items():
        for obj in _at(payload, path):
            assert isinstance(obj, dict) and keys <= set(obj), (
                f"{module} {path or '(top)'}: missing {sorted(keys - set(obj))}"
            )


def test_bench_mbrl_exits_nonzero_when_a_loop_run_failed(monkeypatch, tmp_path):
    """A failed loop run is recorded in the JSON and the exit code is 1, not 0 (so ``make
    bench`` stops on it); all runs fine: 0."""
    import json

    from benchmarks import bench_mbrl

    outcome = {"seed": 0, "failed": 2}
    monkeypatch.setattr(bench_mbrl, "mbrl", lambda name, seed, args: dict(outcome, seed=seed))
    monkeypatch.setattr(bench_mbrl, "_table", lambda *a, **k: None)
    monkeypatch.setattr(bench_mbrl, "_summaries", lambda results: None)
    out = tmp_path / "mbrl.json"
    argv = ["--seeds", "0,1", "--acting", "policy", "--no-sac", "--out", str(out)]
    assert bench_mbrl.main(argv) == 1
    assert [r["failed"] for r in json.loads(out.read_text())["pendulum"]["policy"]] == [2, 2]
    outcome = {"seed": 0, "env_steps": 900}
    assert bench_mbrl.main(argv) == 0


def test_bench_mbrl_runs_the_qube_seed_table_with_the_controllers(monkeypatch, tmp_path):
    """Reference: the runs written out: ``--qube_seeds 0,2`` runs mbrl-qube with the
    controllers acting for seeds 0 and 2, with the policy acting for seed 0 only."""
    import json

    from benchmarks import bench_mbrl

    calls = []

    def fake(name, seed, args):
        calls.append((name, seed, args[args.index("--acting") + 1]))
        return {"seed": seed, "solved_at_env_steps": 1, "wall_s": 1.0}

    monkeypatch.setattr(bench_mbrl, "mbrl", fake)
    monkeypatch.setattr(bench_mbrl, "_table", lambda *a, **k: None)
    out = tmp_path / "mbrl.json"
    argv = ["--seeds", "0", "--qube", "--qube_seeds", "0,2", "--no-sac", "--out", str(out)]
    assert bench_mbrl.main(argv) == 0
    assert [c for c in calls if c[0] == "mbrl-qube"] == [
        ("mbrl-qube", 0, "controllers"),
        ("mbrl-qube", 2, "controllers"),
        ("mbrl-qube", 0, "policy"),
    ]
    got = json.loads(out.read_text())
    assert [r["seed"] for r in got["qube"]["controllers"]] == [0, 2]
    assert got["summary"]["qube_controllers"]["loop_steps"] == [1, 1]


def test_bench_mbrl_times_the_loop_to_its_first_solving_row(tmp_path):
    """Reference: rows written by hand: the time to the solve is the first solving row's
    unix time less the run's start (here 130 s), not the last row's (an iteration past the
    solve); no solving row: ``None``."""
    import json

    from benchmarks import bench_mbrl

    rows = [{"wall_time": 1000.0 + t, "solved": s} for t, s in ((40, False), (130, True))]
    rows.append({"wall_time": 1150.0, "solved": True})
    path = tmp_path / "loop.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench_mbrl._solve_wall_s(path, 1000.0) == 130.0
    path.write_text(json.dumps(rows[0]) + "\n")
    assert bench_mbrl._solve_wall_s(path, 1000.0) is None


def test_bench_sac_exits_nonzero_when_a_run_failed(monkeypatch, tmp_path):
    """A child run that exits non-zero is recorded under ``failed`` and the exit code is 1;
    a child that succeeds: its result, exit code 0."""
    import json
    import subprocess
    import types

    from benchmarks import bench_sac

    child = {"returncode": 3, "stdout": ""}

    def run(cmd, **kwargs):
        return types.SimpleNamespace(stderr="boom", **child)

    monkeypatch.setattr(subprocess, "run", run)
    out = tmp_path / "sac.json"
    assert bench_sac.main(["--quick", "--out", str(out)]) == 1
    written = json.loads(out.read_text())
    assert written["results"] == [] and [f["exit_code"] for f in written["failed"]] == [3]
    done = {"solved": False, "env_steps": 10, "final_return": -900.0}
    child.update(returncode=0, stdout=json.dumps(done))
    assert bench_sac.main(["--quick", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["failed"] == []
