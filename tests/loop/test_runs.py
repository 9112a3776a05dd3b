"""``jmbrl.loop.load_run`` on directories that are not (whole) runs. Its reading of a real run
(the policy, the model per iteration, the metrics) is tested on a tiny ``mbrl-pendulum`` run
in ``tests/test_experiments_mbrl.py``; here the references are the files written by hand."""

from __future__ import annotations

import json

import pytest

from jmbrl.loop import load_run


def test_load_run_reads_the_record_and_names_what_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="no run directory"):
        load_run(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="has no config.json"):
        load_run(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="config.json is not valid JSON"):
        load_run(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"seed": 1}))
    with pytest.raises(ValueError, match="not a run's config.json"):
        load_run(tmp_path)
    record = {"experiment": "mbrl-pendulum", "config": {"seed": 3}, "versions": {"jax": "x"}}
    (tmp_path / "config.json").write_text(json.dumps(record))
    failed = {"error": "SIGTERM", "interrupted": True}
    (tmp_path / "failed.json").write_text(json.dumps(failed))
    for k in (10, 2, 1):
        (tmp_path / f"iter_{k}").mkdir()
    (tmp_path / "iter_x").mkdir()  # not an iteration
    run = load_run(str(tmp_path))
    assert (run.experiment, run.config, run.versions) == (
        "mbrl-pendulum",
        {"seed": 3},
        {"jax": "x"},
    )
    assert (run.metrics, run.failed, run.iterations) == (None, failed, (1, 2, 10))
    with pytest.raises(FileNotFoundError, match="no stored policy in .*iter_10"):
        run.policy()
    with pytest.raises(FileNotFoundError, match=r"no stored model in .*iter_2 \(no model or"):
        run.model(2)
    with pytest.raises(FileNotFoundError, match=r"no iter_3/ \(its iterations: \[1, 2, 10\]\)"):
        run.policy(3)
