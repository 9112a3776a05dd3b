"""``jmbrl.utils.stages``: wall time and XLA compilations per stage.

Reference: jax's own compile log (``jax.log_compiles``), one "Finished XLA compilation" line
for each program it compiles."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from jmbrl.utils.stages import Stages, compile_counts


def test_stages_count_the_compilations_inside_them_and_add_up(caplog):
    def staged(x):
        return jnp.sin(x) * 2.0 + 1.0

    f = jax.jit(staged)
    stages = Stages()
    x3, x5 = jnp.ones(3), jnp.ones(5)  # made outside the stages (their own programs)
    jax.block_until_ready((x3, x5))
    with jax.disable_jit(False), jax.log_compiles(True), caplog.at_level("DEBUG"):
        with stages("first"):
            f(x3).block_until_ready()
        with stages("again"):
            f(x3).block_until_ready()  # cached: no compilation
        with stages("shape"):
            f(x5).block_until_ready()  # a new shape: a new program
        with stages("again"):
            time.sleep(0.01)
    t = stages.times
    # (not f._cache_size(): once 0 in a whole serial fast suite, where the calls went by
    # jax's slower path and compiled all the same)
    logged = [r for r in caplog.records if "Finished XLA compilation of jit(staged)" in r.message]
    assert len(logged) == 2, [r.message for r in caplog.records]
    assert t["first_compiles"] == 1 and t["shape_compiles"] == 1 and t["again_compiles"] == 0
    assert t["first_compile_s"] > 0 and t["again_compile_s"] == 0.0
    assert t["again_s"] >= 0.01 and t["first_s"] >= t["first_compile_s"]
    count, seconds = compile_counts()
    assert count >= 2 and seconds >= t["first_compile_s"] + t["shape_compile_s"]
