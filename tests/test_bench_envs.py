"""``benchmarks/bench_envs.py``'s single gymnasium env measurements and their target.

References: the counts the loop must have made (whole chunks of 1000 steps, a reset every
200 steps of ``TimeLimit``) and the target's definition (``jmbrl/Pendulum-v0`` fed
pre-drawn actions, beside gymnasium's ``Pendulum-v1`` measured the same way)."""

from __future__ import annotations

import pytest

from benchmarks import bench_envs


@pytest.mark.compiled  # 1000 steps of the jmbrl env: compiled, well under a second
@pytest.mark.parametrize("gym_id", ["Pendulum-v1", "jmbrl/Pendulum-v0"])
def test_bench_gym_single_counts_steps_and_resets(gym_id):
    r = bench_envs.bench_gym_single(0.0, True, gym_id)
    assert r["env_steps"] == 1000 and r["resets"] == 5  # one chunk; 200-step episodes
    assert r["kind"] == ("jmbrl_single" if gym_id.startswith("jmbrl/") else "single")
    assert r["gym_id"] == gym_id and r["steps_per_s"] > 0


def test_judge_gym_single_uses_the_presampled_rates():
    def row(kind, gym_id, presampled, rate):
        return dict(kind=kind, gym_id=gym_id, presampled_actions=presampled, steps_per_s=rate)

    rows = [
        row("single", "Pendulum-v1", True, 50e3),
        row("single", "Pendulum-v1", False, 10e3),
        row("jmbrl_single", "jmbrl/Pendulum-v0", True, 25e3),
        row("jmbrl_single", "jmbrl/Pendulum-v0", False, 5e3),
        row("jmbrl_single", "jmbrl/GymPendulum-v1", True, 90e3),
    ]
    got = bench_envs.judge_gym_single(rows)
    assert got["steps_per_s"] == 25e3 and got["ratio_to_gymnasium"] == 0.5 and got["pass"]
    rows[2]["steps_per_s"] = 19e3
    assert not bench_envs.judge_gym_single(rows)["pass"]
    assert bench_envs.judge_gym_single(rows[:2]) is None
