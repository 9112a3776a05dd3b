"""SNGP training throughput and prediction latency (results go in BENCHMARKS.md).

Run from the repository root::

    .venv/bin/python -m benchmarks.bench_models [--quick] [--out FILE.json]

Measured, float32, on this machine:

* **Training**: one jitted epoch (shuffle + ``lax.scan`` over minibatches with the Adam step)
  of :func:`jmbrl.models.train.make_epoch_fn` for the thesis sizes — pendulum dynamics
  (4 inputs, 2 outputs, 5 x 128 residual layers, 256 RFF, batch 2000, 10 000 samples) and
  Qube dynamics (7 inputs, 4 outputs, 2 x 128, 256 RFF, batch 2000, 10 000 samples). Compile
  time apart; median seconds per epoch and samples per second.
* **Prediction inside one I2C pass**: 10 initial states x 7 sigma points x 200 sequential
  steps, i.e. a ``lax.scan`` of 200 steps whose body predicts the 70 points at once and feeds
  the means back (the dependency structure of a filter pass), with the pendulum model.
* **One pass's predictions in one call**: the same 14 000 points (10 x 7 x 200) predicted by
  one call, mean and covariance, with the pendulum model (thesis size).

Targets: faster than the thesis's PyTorch model, float32 with 2 threads on this kind of
machine (measured for the model-based issue: 108-157 ms an epoch, 37-45 ms for the 14 000
predictions), i.e. an epoch <= 108 ms and the 14 000 predictions <= 37 ms.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import optax

from jmbrl.models import SNGP
from jmbrl.models.train import _split_variables, make_epoch_fn
from jmbrl.utils.io import atomic_write_json

TARGET_EPOCH_S = 0.108
TARGET_PREDICT_S = 0.037
PREDICT_POINTS = 14_000  # 10 initial states x 7 cubature points x 200 steps


def machine_info() -> dict:
    """When and where a benchmark ran (for its JSON)."""
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "load_average": os.getloadavg(),
    }


def _time(fn, *args, reps: int) -> tuple[float, float, list[float]]:
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return compile_s, statistics.median(times), times


def bench_training(
    name: str, d_in: int, d_out: int, layers: int, reps: int, n: int = 10_000, batch: int = 2000
) -> dict:
    key = jax.random.key(0)
    x = jax.random.normal(key, (n, d_in))
    y = jnp.sin(x[:, :d_out]) + 0.01 * jax.random.normal(jax.random.key(1), (n, d_out))
    model = SNGP(out_dim=d_out, hidden=(128,) * layers, num_features=256)
    variables = model.init(key, x[:1])
    params, stats, consts = _split_variables(variables)
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)
    epoch = make_epoch_fn(model, opt, n, batch, n // batch)
    compile_s, median, times = _time(
        epoch, params, stats, opt_state, consts, x, y, jax.random.key(2), reps=reps
    )
    return {
        "case": name,
        "samples": n,
        "batch": batch,
        "layers": layers,
        "compile_s": compile_s,
        "epoch_s": median,
        "best_epoch_s": min(times),
        "samples_per_s": n / median,
    }


def bench_i2c_pass(reps: int, states: int = 10, points: int = 7, steps: int = 200) -> dict:
    model = SNGP(out_dim=2, hidden=(128,) * 5, num_features=256)
    variables = model.init(jax.random.key(0), jnp.zeros((1, 4)))
    x0 = 0.1 * jax.random.normal(jax.random.key(1), (states * points, 3))

    def one_pass(variables, x0):
        def step(x, t):
            u = jnp.sin(0.1 * t) * jnp.ones((x.shape[0], 1))
            mean, cov = model.apply(variables, jnp.concatenate([x, u], axis=-1))
            return x + 0.01 * jnp.concatenate([mean, mean[:, :1]], axis=-1), cov[:, 0, 0]

        return jax.lax.scan(step, x0, jnp.arange(steps, dtype=x0.dtype))

    compile_s, median, times = _time(one_pass, variables, x0, reps=reps)
    return {
        "case": f"{states} states x {points} points x {steps} steps",
        "compile_s": compile_s,
        "pass_s": median,
        "best_pass_s": min(times),
    }


def bench_prediction(reps: int, points: int = PREDICT_POINTS) -> dict:
    """Mean and covariance of ``points`` inputs in one call (pendulum model, thesis size)."""
    model = SNGP(out_dim=2, hidden=(128,) * 5, num_features=256)
    variables = model.init(jax.random.key(0), jnp.zeros((1, 4)))
    z = jax.random.normal(jax.random.key(1), (points, 4))
    compile_s, median, times = _time(model.apply, variables, z, reps=reps)
    return {
        "case": f"{points} points, 5x128, 256 features",
        "compile_s": compile_s,
        "predict_s": median,
        "best_predict_s": min(times),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    reps = 3 if args.quick else 10
    info = machine_info()
    print(f"bench_models: jax {jax.__version__}, {os.cpu_count()} cores, float32")
    rows = [
        bench_training("pendulum dynamics 5x128", 4, 2, 5, reps),
        bench_training("qube dynamics 2x128", 7, 4, 2, reps),
    ]
    for r in rows:
        ok = "PASS" if r["epoch_s"] <= TARGET_EPOCH_S else "FAIL"
        print(
            f"  {r['case']:<26} compile {r['compile_s']:5.2f} s  epoch {r['epoch_s'] * 1e3:7.1f} ms"
            f" (best {r['best_epoch_s'] * 1e3:6.1f})  {r['samples_per_s'] / 1e3:7.1f}k samples/s"
            f"  target <= {TARGET_EPOCH_S * 1e3:.0f} ms: {ok}"
        )
    p = bench_i2c_pass(reps * 3)
    print(
        f"  I2C pass ({p['case']}): compile {p['compile_s']:.2f} s, {p['pass_s'] * 1e3:.2f} ms"
        f" (best {p['best_pass_s'] * 1e3:.2f})"
    )
    q = bench_prediction(reps * 3)
    ok = "PASS" if q["predict_s"] <= TARGET_PREDICT_S else "FAIL"
    print(
        f"  one call ({q['case']}): compile {q['compile_s']:.2f} s, {q['predict_s'] * 1e3:.2f} ms"
        f" (best {q['best_predict_s'] * 1e3:.2f})  target <= {TARGET_PREDICT_S * 1e3:.0f} ms: {ok}"
    )
    info["load_average_end"] = os.getloadavg()
    if args.out:
        atomic_write_json(
            args.out, {"machine": info, "training": rows, "i2c_pass": p, "prediction": q}
        )
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
