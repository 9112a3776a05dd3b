"""``benchmarks/common.py``: the helpers the benchmark scripts share.

References, independent of the code: durations and medians computed by hand from a scripted
fake clock; the JSON keys of the machine information as the scripts recorded them before the
helpers were shared (the files behind BENCHMARKS.md); tables and rates written out by hand.
"""

from __future__ import annotations

import json
import math

import jax
import pytest

from benchmarks import common


class FakeClock:
    """Returns the scripted readings in order and counts the calls."""

    def __init__(self, readings):
        self.readings = list(readings)
        self.calls = 0

    def __call__(self):
        self.calls += 1
        return self.readings.pop(0)


def test_timed_calls_measures_each_call_on_the_clock(monkeypatch):
    # readings: (start, end) per call -> durations 1.0, 3.0, 0.5, 2.0
    clock = FakeClock([0.0, 1.0, 10.0, 13.0, 20.0, 20.5, 30.0, 32.0])
    monkeypatch.setattr(common, "_clock", clock)
    calls = []
    times = common.timed_calls(lambda x: calls.append(x) or x, (7.0,), reps=4)
    assert times == [1.0, 3.0, 0.5, 2.0]
    assert calls == [7.0] * 4 and clock.calls == 8


def test_compile_and_time_median_and_best_against_hand_computed(monkeypatch):
    # compile 0 -> 2.5; then 5 timed calls of 0.4, 0.1, 0.3, 0.9, 0.2 s
    starts = [100.0, 200.0, 300.0, 400.0, 500.0]
    durations = [0.4, 0.1, 0.3, 0.9, 0.2]
    readings = [0.0, 2.5] + [r for s, d in zip(starts, durations) for r in (s, s + d)]
    readings += [600.0, 601.0]  # the second call's compile
    monkeypatch.setattr(common, "_clock", FakeClock(readings))
    with jax.disable_jit(False):  # the suite may run with jit off; the AOT path needs it on
        t = common.compile_and_time(lambda x: x * 2.0, 3.0, reps=5)
        kept = common.compile_and_time(lambda x: x * 2.0, 3.0, reps=0, keep_output=True)
    assert t.compile_s == 2.5
    assert t.times_s == pytest.approx(durations)
    assert t.median_s == pytest.approx(0.3)  # sorted: 0.1 0.2 [0.3] 0.4 0.9
    assert t.min_s == pytest.approx(0.1)
    assert t.output is None  # freed before the timed calls unless asked for
    assert float(kept.output) == 6.0


def test_median_of_an_even_count_is_the_mean_of_the_middle_two():
    t = common.Timing(compile_s=0.0, times_s=[4.0, 1.0, 3.0, 2.0], output=None)
    assert t.median_s == 2.5 and t.min_s == 1.0


def test_machine_info_has_the_recorded_keys():
    info = common.machine_info()
    assert set(info) == {
        "date_utc",
        "cpu_model",
        "cpu_count",
        "cpu_affinity",
        "mem_total_gib",
        "platform",
        "python",
        "jax",
        "jaxlib",
        "gymnasium",
        "numpy",
        "brax",
        "jax_backend",
        "jax_devices",
        "jax_enable_x64",
        "XLA_FLAGS",
        "loadavg_start",
    }
    assert info["jax"] == jax.__version__ and info["cpu_count"] >= 1
    json.dumps(info)  # it goes into the scripts' JSON as it is


@pytest.mark.parametrize(
    "layout, keys",
    [
        ("models", {"date", "cpu_count", "machine", "jax", "load_average"}),
        ("i2c", {"date_utc", "cpu", "cpu_count", "jax", "load_average_start"}),
    ],
)
def test_short_machine_info_keeps_each_layouts_keys(layout, keys):
    assert set(common.short_machine_info(layout)) == keys


def test_loadavg_is_three_rounded_numbers():
    load = common.loadavg()
    assert load is None or (len(load) == 3 and all(round(x, 2) == x for x in load))


@pytest.mark.parametrize(
    "x, text",
    [(None, "-"), (math.nan, "-"), (math.inf, "-"), (12.0, "12"), (1234.0, "1.23k")]
    + [(2.5e7, "25M"), (3.21e9, "3.21G"), (999.0, "999")],
)
def test_fmt_rate(x, text):
    assert common.fmt_rate(x) == text


def test_print_table_aligns_columns(capsys):
    common.print_table(["name", "steps/s"], [["a", "1.2k"], ["longer", "33"]])
    assert capsys.readouterr().out == (
        "name    steps/s\n------  -------\na          1.2k\nlonger       33\n\n"
    )


def test_write_json_round_trips_and_makes_folders(tmp_path, capsys):
    path = tmp_path / "sub" / "out.json"
    common.write_json(path, {"a": (1, 2.5), "b": None})
    assert json.loads(path.read_text()) == {"a": [1, 2.5], "b": None}
    assert capsys.readouterr().out == f"wrote {path}\n"
