"""``benchmarks/bench_gpu.py --quick`` runs on CPU and writes every case's figures.

Reference: the quick sizes named in the script (``QUICK``) and the JSON layout its
docstring describes; a figure is a positive time.
"""

from __future__ import annotations

import json

import pytest

from benchmarks import bench_gpu


@pytest.mark.compiled
def test_quick_mode_runs_every_case(tmp_path, capsys):
    out = tmp_path / "gpu.json"
    assert bench_gpu.main(["--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["machine"]["quick"] is True and r["machine"]["device_count"] >= 1
    assert [row["n"] for row in r["i2c"]] == list(bench_gpu.QUICK["i2c"])
    assert [row["samples"] for row in r["sngp"]] == list(bench_gpu.QUICK["sngp"])
    assert [row["batch"] for row in r["rollouts"]] == list(bench_gpu.QUICK["rollouts"])
    for rows in (r["i2c"], r["sngp"], r["rollouts"]):
        for row in rows:
            assert "error" not in row, row
            assert row["compile_s"] > 0 and 0 < row["best_run_s"] <= row["run_s"]
    assert all(row["iterations"] == 2 for row in r["i2c"])
    strategies = [(row["n"], row["strategy"]) for row in r["i2c_strategies"]]
    assert strategies == [
        (n, s) for n in bench_gpu.QUICK["i2c_strategies"] for s in ("sequential", "parallel")
    ]
    assert all("error" not in row and row["per_iteration_s"] > 0 for row in r["i2c_strategies"])
    assert r["rollouts"][0]["steps_per_s"] > 0 and r["sngp"][0]["samples_per_s"] > 0
    assert "ms/iteration" in printed and "samples/s" in printed and "steps/s" in printed


def test_unknown_case_is_refused(capsys):
    with pytest.raises(SystemExit) as stop:
        bench_gpu.main(["--quick", "--cases", "i2c,nope"])
    assert stop.value.code == 2 and "unknown cases ['nope']" in capsys.readouterr().err
