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

Target: faster than the thesis's PyTorch model on the same machine, float32 with 2 threads.
PyTorch is not a jmbrl dependency, so the comparison runs when ``--torch-python`` names a
Python that has it (``benchmarks/torch_reference.py`` rebuilds the original's forward pass
and ELBO epoch; its docstring says how)::

    python3 -m venv /tmp/torch-venv && /tmp/torch-venv/bin/pip install torch numpy
    .venv/bin/python -m benchmarks.bench_models --torch-python /tmp/torch-venv/bin/python

(a CPU build is enough: ``pip install torch --index-url https://download.pytorch.org/whl/cpu``
where no local wheel is at hand). The two run in alternating rounds in one process tree, so a
shared machine's load falls on both alike; the ratio of the medians over all rounds is the
result. Without PyTorch the absolute figures are printed against the PyTorch figures of an
earlier machine (37-45 ms for the 14 000 predictions, 108-157 ms an epoch), which only
compare on that machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from benchmarks.common import compile_and_time, loadavg, short_machine_info, timed_calls, write_json
from jmbrl.models import SNGP
from jmbrl.models.train import make_epoch_fn, model_loss, split_variables

# PyTorch's figures on an earlier machine of this kind (a 2-core Xeon), shown beside the
# absolute figures only for orientation; the target is judged by the A/B (--torch-python)
EARLIER_TORCH_EPOCH_S = (0.108, 0.157)
EARLIER_TORCH_PREDICT_S = (0.037, 0.045)
PREDICT_POINTS = 14_000  # 10 initial states x 7 cubature points x 200 steps


def bench_training(
    name: str, d_in: int, d_out: int, layers: int, reps: int, n: int = 10_000, batch: int = 2000
) -> dict:
    key = jax.random.key(0)
    x = jax.random.normal(key, (n, d_in))
    y = jnp.sin(x[:, :d_out]) + 0.01 * jax.random.normal(jax.random.key(1), (n, d_out))
    model = SNGP(out_dim=d_out, hidden=(128,) * layers, num_features=256)
    variables = model.init(key, x[:1])
    params, stats, consts = split_variables(variables)
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)
    epoch = make_epoch_fn(model_loss(model, n), opt, batch, n // batch)
    t = compile_and_time(
        epoch, params, stats, opt_state, consts, x, y, jax.random.key(2), reps=reps
    )
    return {
        "case": name,
        "samples": n,
        "batch": batch,
        "layers": layers,
        "compile_s": t.compile_s,
        "epoch_s": t.median_s,
        "best_epoch_s": t.min_s,
        "samples_per_s": n / t.median_s,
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

    t = compile_and_time(one_pass, variables, x0, reps=reps)
    return {
        "case": f"{states} states x {points} points x {steps} steps",
        "compile_s": t.compile_s,
        "pass_s": t.median_s,
        "best_pass_s": t.min_s,
    }


def bench_prediction(reps: int, points: int = PREDICT_POINTS) -> dict:
    """Mean and covariance of ``points`` inputs in one call (pendulum model, thesis size)."""
    model = SNGP(out_dim=2, hidden=(128,) * 5, num_features=256)
    variables = model.init(jax.random.key(0), jnp.zeros((1, 4)))
    z = jax.random.normal(jax.random.key(1), (points, 4))
    t = compile_and_time(model.apply, variables, z, reps=reps)
    return {
        "case": f"{points} points, 5x128, 256 features",
        "compile_s": t.compile_s,
        "predict_s": t.median_s,
        "best_predict_s": t.min_s,
    }


def ab_against_torch(torch_python: str, rounds: int, reps: int) -> dict:
    """Alternating rounds of jmbrl and the PyTorch reference (``torch_reference.py``) on the
    same work: the 14 000 predictions and one epoch at the thesis size. jmbrl runs both its
    ``hidden=(128,) * 5`` (an input projection plus five residual layers: six matrices) and
    ``hidden=(128,) * 4`` (five matrices, as many as the original's five layers)."""
    script = Path(__file__).with_name("torch_reference.py")
    z = jax.random.normal(jax.random.key(1), (PREDICT_POINTS, 4))
    jm: dict[str, dict] = {}
    for layers in (5, 4):
        model = SNGP(out_dim=2, hidden=(128,) * layers, num_features=256)
        variables = model.init(jax.random.key(0), z[:1])
        predict = jax.jit(model.apply).lower(variables, z).compile()
        jax.block_until_ready(predict(variables, z))
        n, batch = 10_000, 2000
        x = jax.random.normal(jax.random.key(2), (n, 4))
        y = jnp.sin(x[:, :2]) + 0.01 * jax.random.normal(jax.random.key(3), (n, 2))
        params, stats, consts = split_variables(variables)
        opt = optax.adam(5e-4)
        epoch_args = (params, stats, opt.init(params), consts, x, y, jax.random.key(4))
        epoch = jax.jit(make_epoch_fn(model_loss(model, n), opt, batch, n // batch))
        epoch = epoch.lower(*epoch_args).compile()
        jax.block_until_ready(epoch(*epoch_args))
        jm[f"jmbrl {layers} residual layers"] = {
            "predict": (predict, (variables, z)),
            "epoch": (epoch, epoch_args),
            "predict_times": [],
            "epoch_times": [],
        }
    torch_times: dict[str, list[float]] = {"predict_times": [], "epoch_times": []}
    torch_info = {}
    for r in range(rounds):
        for row in jm.values():
            row["predict_times"] += timed_calls(*row["predict"], reps)
            row["epoch_times"] += timed_calls(*row["epoch"], max(3, reps // 3))
        cmd = [torch_python, str(script), "--reps", str(reps), "--layers", "5", "--threads", "2"]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        torch_info = json.loads(out.strip().splitlines()[-1])
        for k in torch_times:
            torch_times[k] += torch_info[k]
        print(f"  round {r + 1}/{rounds} done", flush=True)
    result = {"rounds": rounds, "reps": reps, "torch": torch_info["torch"], "rows": []}
    torch_med = {k: statistics.median(v) for k, v in torch_times.items()}
    rows = [("PyTorch original, 5 layers", torch_times)] + [
        (name, {k: row[k] for k in ("predict_times", "epoch_times")}) for name, row in jm.items()
    ]
    for name, times in rows:
        med = {k: statistics.median(v) for k, v in times.items()}
        result["rows"].append(
            {
                "case": name,
                "predict_s": med["predict_times"],
                "best_predict_s": min(times["predict_times"]),
                "epoch_s": med["epoch_times"],
                "best_epoch_s": min(times["epoch_times"]),
                "predict_speedup": torch_med["predict_times"] / med["predict_times"],
                "epoch_speedup": torch_med["epoch_times"] / med["epoch_times"],
            }
        )
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument(
        "--torch-python",
        default=os.environ.get("JMBRL_TORCH_PYTHON"),
        help="a Python with PyTorch: time the original model beside jmbrl's (module docstring)",
    )
    parser.add_argument("--rounds", type=int, default=6, help="A/B rounds with --torch-python")
    args = parser.parse_args(argv)
    reps = 3 if args.quick else 10
    info = short_machine_info("models")
    print(f"bench_models: jax {jax.__version__}, {os.cpu_count()} cores, float32")
    rows = [
        bench_training("pendulum dynamics 5x128", 4, 2, 5, reps),
        bench_training("qube dynamics 2x128", 7, 4, 2, reps),
    ]
    lo, hi = EARLIER_TORCH_EPOCH_S
    for r in rows:
        print(
            f"  {r['case']:<26} compile {r['compile_s']:5.2f} s  epoch {r['epoch_s'] * 1e3:7.1f} ms"
            f" (best {r['best_epoch_s'] * 1e3:6.1f})  {r['samples_per_s'] / 1e3:7.1f}k samples/s"
            f"  (PyTorch on an earlier machine: {lo * 1e3:.0f}-{hi * 1e3:.0f} ms)"
        )
    p = bench_i2c_pass(reps * 3)
    print(
        f"  I2C pass ({p['case']}): compile {p['compile_s']:.2f} s, {p['pass_s'] * 1e3:.2f} ms"
        f" (best {p['best_pass_s'] * 1e3:.2f})"
    )
    q = bench_prediction(reps * 3)
    lo, hi = EARLIER_TORCH_PREDICT_S
    print(
        f"  one call ({q['case']}): compile {q['compile_s']:.2f} s, {q['predict_s'] * 1e3:.2f} ms"
        f" (best {q['best_predict_s'] * 1e3:.2f})  (PyTorch on an earlier machine:"
        f" {lo * 1e3:.0f}-{hi * 1e3:.0f} ms)"
    )
    if not args.torch_python:
        print("  target (faster than PyTorch here): not judged; pass --torch-python to measure")
    results = {"machine": info, "training": rows, "i2c_pass": p, "prediction": q}
    if args.torch_python:
        print(f"A/B against the PyTorch original ({args.rounds} alternating rounds):")
        ab = ab_against_torch(args.torch_python, args.rounds, reps)
        for r in ab["rows"]:
            print(
                f"  {r['case']:<28} predict {r['predict_s'] * 1e3:6.1f} ms"
                f" (best {r['best_predict_s'] * 1e3:5.1f}, {r['predict_speedup']:.2f}x)"
                f"  epoch {r['epoch_s'] * 1e3:6.1f} ms (best {r['best_epoch_s'] * 1e3:5.1f},"
                f" {r['epoch_speedup']:.2f}x)"
            )
        thesis = ab["rows"][1]  # jmbrl at the thesis size, hidden=(128,) * 5
        for what in ("predict", "epoch"):
            ok = "PASS" if thesis[f"{what}_speedup"] > 1.0 else "FAIL"
            print(f"  target: jmbrl's thesis-size {what} faster than PyTorch's: {ok}")
        results["against_torch"] = ab
    info["load_average_end"] = loadavg()
    if args.out:
        write_json(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
