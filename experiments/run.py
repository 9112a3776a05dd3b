"""Command line for the named experiments.

Usage::

    python -m experiments.run                      # the default experiment (i2c-pendulum)
    python -m experiments.run --list               # one line per experiment
    python -m experiments.run NAME --help          # its keys, types and defaults
    python -m experiments.run NAME [--key value ...] [--seed N] [--out DIR] [--quiet]

Each run writes ``runs/<name>/<timestamp>/`` (or ``--out DIR``, which must be new or empty)
with ``config.json`` (written first), ``metrics.json`` (written last) and its PNG plots.
Bad names, keys or values exit with code 2 and say what is valid.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import platform
import sys
import time

from experiments import REGISTRY  # noqa: F401  (imports register every experiment)
from experiments.core import (
    ConfigError,
    RunContext,
    config_from_args,
    describe_config,
    new_run_dir,
    print_list,
)

DEFAULT_EXPERIMENT = "i2c-pendulum"

__all__ = ["DEFAULT_EXPERIMENT", "main"]


def _split_global(argv: list[str]) -> tuple[dict, list[str]]:
    """Pull ``--out``, ``--quiet``, ``--list`` and ``--help`` out of ``argv``."""
    opts = {"out": None, "quiet": False, "list": False, "help": False}
    rest: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in ("--list", "-l"):
            opts["list"] = True
        elif token in ("--help", "-h"):
            opts["help"] = True
        elif token == "--quiet":
            opts["quiet"] = True
        elif token == "--out":
            if i + 1 >= len(argv):
                raise ConfigError("--out needs a directory")
            opts["out"] = argv[i + 1]
            i += 1
        elif token.startswith("--out="):
            opts["out"] = token.split("=", 1)[1]
        else:
            rest.append(token)
        i += 1
    return opts, rest


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 2 bad usage)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        opts, rest = _split_global(argv)
        if opts["list"]:
            print_list()
            return 0
        name = DEFAULT_EXPERIMENT
        if rest and not rest[0].startswith("-"):
            name = rest.pop(0)
        if name not in REGISTRY:
            raise ConfigError(
                f"unknown experiment {name!r}; valid experiments: {', '.join(sorted(REGISTRY))}"
            )
        experiment = REGISTRY[name]
        if opts["help"]:
            print(
                f"{name}: {experiment.summary}\n\nkeys:\n{describe_config(experiment.config_cls)}"
            )
            print("  --out DIR (default runs/<name>/<timestamp>)  --quiet")
            return 0
        config = config_from_args(experiment.config_cls, rest)
        out_dir = new_run_dir(name, opts["out"])
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        print(
            "usage: python -m experiments.run [NAME] [--key value ...] [--out DIR]; "
            "--list shows the experiments, NAME --help their keys",
            file=sys.stderr,
        )
        return 2

    import jax

    ctx = RunContext(name=name, out_dir=out_dir, quiet=opts["quiet"])
    ctx.write_json(
        "config.json",
        {
            "experiment": name,
            "config": dataclasses.asdict(config),
            "started": _dt.datetime.now().isoformat(timespec="seconds"),
            "argv": argv,
            "versions": {"jax": jax.__version__, "python": platform.python_version()},
            "backend": jax.default_backend(),
        },
    )
    ctx.log(f"writing to {out_dir}")
    t0 = time.perf_counter()
    try:
        metrics = experiment.run(config, ctx)
    except ConfigError as err:  # e.g. a missing or mismatched checkpoint named in the config
        print(f"error: {err}", file=sys.stderr)
        # the run wrote nothing but its config: remove the directory it just created
        if sorted(p.name for p in out_dir.iterdir()) == ["config.json"]:
            (out_dir / "config.json").unlink()
            out_dir.rmdir()
        return 2
    metrics = dict(metrics)
    metrics.setdefault("wall_s", time.perf_counter() - t0)
    ctx.write_json("metrics.json", metrics)
    ctx.log(f"done; metrics in {out_dir / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
