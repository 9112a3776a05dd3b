"""Property-based test of the command line's value table (issue 25 §4).

For every experiment and every option the command line parses (integers, numbers, booleans,
choices, lists; paths are free text), a random value that is out of the option's range
(:data:`experiments.core.VALUE_RULES`), NaN or infinite where a number must be finite, or of
the wrong type is refused by the parsing entry (``experiments.run._parse``, in-process: no
subprocess per example) with exit code 2 and a message naming the option, within a time limit:
never a traceback, never a started run (no run directory).

Reference: the value table itself (each rule's test, and the rule that 0 stays legal for a key
whose default is 0) and the field types of the configs.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
import typing
from datetime import timedelta
from pathlib import Path
from typing import Literal

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from experiments import REGISTRY
from experiments.core import VALUE_RULES, Key, config_keys
from experiments.run import _parse

#: seconds one refusal may take: the parse runs no JAX and takes milliseconds; a hang or a
#: started run takes far longer. 1.0 s failed once (1.17 s) on two cores shared by four jobs
LIMIT_S = 2.0
_BOOL_WORDS = {"1", "true", "yes", "on", "0", "false", "no", "off"}


def _options() -> list[tuple[str, Key, object]]:
    """``(experiment, key, type)`` of every option with a parsed (not free-text) type, a
    group's keys as ``GROUP.KEY``."""
    out = []
    for name in sorted(REGISTRY):
        for key in config_keys(REGISTRY[name].config_cls):
            if key.type is not str:
                out.append((name, key, key.type))
    return out


OPTIONS = _options()


def _number(value) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


@st.composite
def bad_values(draw, field: Key, tp) -> str:
    """A command-line text the option must refuse."""
    origin = typing.get_origin(tp)
    not_a_number = st.sampled_from(["abc", "", "1,2", "0x", "--", "one", "1..2", "true"])
    if origin is Literal:
        choices = {str(c) for c in typing.get_args(tp)}
        return draw(st.text(max_size=12).filter(lambda t: t not in choices))
    if origin is tuple:
        return draw(st.sampled_from(["", ",", "a,b", "1,x", "1.5", "nan"]))
    if tp is bool:
        return draw(st.text(max_size=8).filter(lambda t: t.lower() not in _BOOL_WORDS))
    kind = draw(st.sampled_from(["type", "range", "nonfinite"]))
    rule = VALUE_RULES.get(field.name.rpartition(".")[2])
    if kind == "range" and rule is not None:
        test = rule[0]
        auto = field.default == 0 and not isinstance(field.default, bool)
        if tp is int:
            value = draw(st.one_of(st.integers(-(10**12), 10**12), st.integers(-(2**70), 2**70)))
        else:
            value = draw(st.floats(-1e12, 1e12, allow_nan=False))
        assume(not test(value) and not (auto and value == 0))
        return _number(value)
    if kind == "nonfinite" and tp is float:
        if field.allow_nan:
            return draw(st.sampled_from(["inf", "-inf", "1e999"]))
        return draw(st.sampled_from(["nan", "NaN", "inf", "-inf", "1e999"]))
    if tp is int:
        return draw(st.one_of(not_a_number, st.sampled_from(["1.5", "nan", "1e3", "inf"])))
    return draw(not_a_number)


def _refused(name: str, key: str, text: str) -> tuple[object, str, float, bool]:
    """``_parse``'s answer to ``NAME --key text``: (code, stderr, seconds, run dir made)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        err = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = _parse([name, f"--{key}", text, "--out", str(out)])
        return code, err.getvalue(), time.perf_counter() - t0, out.exists()


def _check(name: str, key: str, text: str) -> None:
    code, err, seconds, made = _refused(name, key, text)
    where = f"{name} --{key} {text!r}: {err}"
    assert code == 2, where
    assert err.startswith("error: ") and f"--{key}" in err, where
    assert "Traceback" not in err, where
    assert not made, where
    assert seconds < LIMIT_S, (seconds, where)


def test_every_option_has_a_bad_value_that_is_refused():
    """Each option once, deterministically: a wrong type (and NaN for a finite number)."""
    for name, field, tp in OPTIONS:
        origin = typing.get_origin(tp)
        if origin is Literal or tp is bool:
            texts = ["not-a-choice"]
        elif origin is tuple:
            texts = ["a,b"]
        elif tp is int:
            texts = ["1.5", "abc"]
        else:
            texts = ["abc", "inf"] + ([] if field.allow_nan else ["nan"])
        for text in texts:
            _check(name, field.name, text)


@settings(
    max_examples=150,
    deadline=timedelta(milliseconds=1000 * LIMIT_S),
    database=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)
@given(data=st.data())
def test_random_bad_values_are_refused_with_exit_code_2(data):
    """A random option of a random experiment, a random bad value: exit code 2, the option
    named, no traceback, no run directory, within ``LIMIT_S``."""
    name, field, tp = data.draw(st.sampled_from(OPTIONS), label="option")
    text = data.draw(bad_values(field, tp), label="value")
    _check(name, field.name, text)


@pytest.mark.parametrize("text", ["nan", "inf"])
def test_nan_is_only_taken_where_an_option_allows_it(text):
    """Reference: ``option(..., allow_nan=True)`` (SAC's target entropy: nan is "brax's
    default"); inf never."""
    code, err, _, made = _refused("qube-sac", "target_entropy", text)
    if text == "nan":
        assert not isinstance(code, int) and made  # a run would start: its directory exists
    else:
        assert code == 2 and "--target_entropy: must be finite" in err and not made
