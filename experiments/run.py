"""Command line for the named experiments.

Usage::

    python -m experiments.run                      # the default experiment (i2c-pendulum)
    python -m experiments.run --list               # one line per experiment
    python -m experiments.run NAME --help          # its keys, types and defaults
    python -m experiments.run NAME [--key value ...] [--seed N] [--out DIR] [--quiet]

Each run writes ``runs/<name>/<timestamp>/`` (or ``--out DIR``, which must be new or empty)
with ``config.json`` (written first), ``metrics.json`` (written last) and its PNG plots.
Bad names, keys or values exit with code 2 and say what is valid, before any work; so do
sizes whose memory cannot fit (a rough estimate per experiment against the machine's memory,
:func:`experiments.core.check_memory`).

A run that fails midway writes ``failed.json`` (the error, its type, the time) instead of
``metrics.json`` and exits with code 1; Ctrl-C (SIGINT) and SIGTERM stop it with one line,
``failed.json`` saying it was interrupted, and exit codes 130 and 143. A directory holds
results exactly when it has ``metrics.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import gc
import importlib.util
import os
import platform
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, NamedTuple

from experiments import REGISTRY  # noqa: F401  (imports register every experiment)
from experiments.core import (
    ConfigError,
    RunContext,
    check_memory,
    check_resume,
    config_from_args,
    config_keys,
    describe_config,
    key_value,
    new_run_dir,
    print_list,
    recorded_settings,
    remove_run_dir,
    resume_argument,
)

DEFAULT_EXPERIMENT = "i2c-pendulum"
#: ``--log``: the progress writers (``progress.jsonl`` is always written)
LOG_CHOICES = ("jsonl", "tensorboard")

__all__ = ["DEFAULT_EXPERIMENT", "Interrupted", "main"]


class Interrupted(BaseException):
    """SIGINT or SIGTERM during a run (a BaseException, like KeyboardInterrupt, so that no
    ``except Exception`` inside an experiment swallows it)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Pending:
    """The signal being delivered. Python prints and drops an exception raised while it
    runs a garbage-collection callback (JAX registers one), so a run could go on after
    SIGINT. The handler therefore sends the signal again after half a second, until ``main``
    has caught the Interrupted."""

    timer: threading.Timer | None = None
    caught = False


def _in_gc_callback(frame) -> bool:
    codes = {getattr(callback, "__code__", None) for callback in gc.callbacks}
    while frame is not None:
        if frame.f_code in codes:
            return True
        frame = frame.f_back
    return False


def _raise_interrupted(signum, frame):
    if _Pending.caught:
        return
    _Pending.timer = threading.Timer(0.5, os.kill, (os.getpid(), signum))
    _Pending.timer.daemon = True
    _Pending.timer.start()
    if _in_gc_callback(frame):  # raised here it would be dropped: the resend delivers it
        return
    raise Interrupted(signum)


def _stop_resending() -> None:
    _Pending.caught = True
    if _Pending.timer is not None:
        _Pending.timer.cancel()


def _where(err: BaseException) -> str:
    """``file:line in function`` of the innermost frame of ``err``'s traceback."""
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return ""
    f = frames[-1]
    return f"{f.filename}:{f.lineno} in {f.name}"


def _mark_failed(ctx: RunContext, err: BaseException, started: float) -> None:
    """Write ``failed.json``: a directory without ``metrics.json`` is not a result."""
    ctx.write_json(
        "failed.json",
        {
            "error": str(err),
            "type": type(err).__name__,
            "interrupted": isinstance(err, Interrupted),
            "wall_s": time.perf_counter() - started,
            "failed_at": _dt.datetime.now().isoformat(timespec="seconds"),
            "where": _where(err),
        },
    )


USAGE = (
    "usage: python -m experiments.run [NAME] [--key value ...] [--out DIR] [--quiet] "
    "[--log tensorboard]\n"
    f"  NAME defaults to {DEFAULT_EXPERIMENT}; --list shows the experiments, NAME --help "
    "their keys"
)


def _split_global(argv: list[str]) -> tuple[dict, list[str]]:
    """Pull ``--out``, ``--quiet``, ``--log``, ``--list`` and ``--help`` out of ``argv``."""
    opts = {"out": None, "quiet": False, "list": False, "help": False, "log": "jsonl"}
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
        elif token == "--log" or token.startswith("--log="):
            if token == "--log":
                if i + 1 >= len(argv):
                    raise ConfigError("--log needs a value: jsonl or tensorboard")
                value, i = argv[i + 1], i + 1
            else:
                value = token.split("=", 1)[1]
            if value not in LOG_CHOICES:
                raise ConfigError(f"--log must be one of {', '.join(LOG_CHOICES)}, got {value!r}")
            if value == "tensorboard" and importlib.util.find_spec("tensorboardX") is None:
                raise ConfigError(
                    "--log tensorboard needs tensorboardX: pip install -e '.[log]' (or make setup)"
                )
            opts["log"] = value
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


class _Invocation(NamedTuple):
    """What a command line asks to run."""

    name: str
    experiment: Any  # the registry's entry
    config: Any  # the experiment's config dataclass
    out_dir: Path
    quiet: bool
    created: tuple[Path, ...] = ()  # the directories new_run_dir made (removed if refused)
    in_place: bool = False  # --resume DIR alone: the run goes on in DIR
    tensorboard: bool = False  # --log tensorboard


def _parse(argv: list[str]) -> _Invocation | int:
    """The run ``argv`` asks for, or the exit code of a command that only printed
    (``--list``, ``--help``: 0) or was refused (2, the error and the usage on stderr)."""
    try:
        opts, rest = _split_global(argv)
        if opts["list"]:
            print_list()
            return 0
        name = DEFAULT_EXPERIMENT
        if rest and not rest[0].startswith("-"):
            name = rest.pop(0)
        elif opts["help"]:  # --help without a name: the general usage and the experiments
            print(USAGE + "\n\nexperiments:")
            print_list()
            return 0
        if name not in REGISTRY:
            raise ConfigError(
                f"unknown experiment {name!r}; valid experiments: {', '.join(sorted(REGISTRY))}"
            )
        experiment = REGISTRY[name]
        if opts["help"]:
            print(
                f"{name}: {experiment.summary}\n\nkeys:\n{describe_config(experiment.config_cls)}"
            )
            print(
                "  --out DIR (default runs/<name>/<timestamp>)  --quiet  --log jsonl|tensorboard "
                "(progress.jsonl always; tensorboard adds event files in DIR/tensorboard)"
            )
            return 0
        resume = resume_argument(rest) if _resumable(experiment) else None
        recorded = None if resume is None else recorded_settings(resume, name)
        config = config_from_args(experiment.config_cls, rest, recorded)
        check_memory(name, config)  # sizes that cannot fit: refused before any work
        created: list[Path] = []
        if resume is not None:  # only the keys the experiment frees may differ
            free = tuple(getattr(config, "RESUME_FREE", ("resume",)))
            check_resume(Path(resume), config, name, free)
        tensorboard = opts["log"] == "tensorboard"
        if resume is not None and opts["out"] is None:  # --resume DIR alone: on in DIR
            return _Invocation(
                name, experiment, config, Path(resume), opts["quiet"], (), True, tensorboard
            )
        out_dir = new_run_dir(name, opts["out"], created=created)
        return _Invocation(
            name, experiment, config, out_dir, opts["quiet"], tuple(created), False, tensorboard
        )
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        print(USAGE, file=sys.stderr)
        return 2


def _record_resume(ctx: RunContext, run: _Invocation, argv: list[str], finished: bool) -> None:
    """A run resumed in its own directory keeps its ``config.json`` (what a later resume is
    checked against) and appends this resume to ``resumes.json``; once it ``finished``, the
    killed run's stale ``failed.json`` goes (a directory holds results exactly when it has
    ``metrics.json``)."""
    import json

    path = run.out_dir / "resumes.json"
    try:
        resumes = json.loads(path.read_text()) if path.is_file() else []
    except ValueError:
        resumes = []
    resumes.append(
        {
            "started": _dt.datetime.now().isoformat(timespec="seconds"),
            "argv": argv,
            "config": dataclasses.asdict(run.config),
        }
    )
    ctx.write_json("resumes.json", resumes)
    if finished:
        (run.out_dir / "failed.json").unlink(missing_ok=True)


def _resumable(experiment) -> bool:
    return any(f.name == "resume" for f in dataclasses.fields(experiment.config_cls))


def _git_commit() -> str | None:
    """The repository's commit (with ``+dirty`` when tracked files differ from it), or
    ``None`` outside a git checkout or without git."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
        if head.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _versions() -> dict:
    """What produced a run: jmbrl's version and git commit, jax's, flax's, optax's, Python's."""
    import flax
    import jax
    import optax

    import jmbrl

    return {
        "jmbrl": jmbrl.__version__,
        "commit": _git_commit(),
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "python": platform.python_version(),
    }


def _write_config(ctx: RunContext, run: _Invocation, argv: list[str]) -> None:
    """``config.json``, the first file of a run: the config, the argv and the versions
    (:func:`_versions`: jmbrl's and its git commit among them)."""
    import jax

    ctx.write_json(
        "config.json",
        {
            "experiment": run.name,
            "config": dataclasses.asdict(run.config),
            "started": _dt.datetime.now().isoformat(timespec="seconds"),
            "argv": argv,
            "versions": _versions(),
            "backend": jax.default_backend(),
        },
    )


@contextlib.contextmanager
def _interruptible():
    """SIGINT and SIGTERM raise :class:`Interrupted` inside the block (only from the main
    thread: a notebook's ``main()`` from another thread keeps Python's default behaviour);
    on leaving it the resending stops and the previous handlers are back."""
    main_thread = threading.current_thread() is threading.main_thread()
    signals = (signal.SIGINT, signal.SIGTERM) if main_thread else ()
    previous = {sig: signal.getsignal(sig) for sig in signals}
    _Pending.caught, _Pending.timer = False, None
    try:
        for sig in previous:
            signal.signal(sig, _raise_interrupted)
        yield
    finally:
        _stop_resending()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


#: config keys whose values make a fit or a plan diverge, named after a FloatingPointError
#: whose message names none (a group's key by its own name: ``dynamics.learning_rate``)
_DIVERGING = ("learning_rate", "alpha", "temperature")


def _setting_hint(message: str, config) -> str:
    """``"; the setting: --key value, ..."`` for the config keys a FloatingPointError's
    ``message`` speaks of (``"lower the learning rate"``: every ``*learning_rate`` key), or
    the keys that make a run diverge (:data:`_DIVERGING`) where it names none; ``""`` when
    the message already names a ``--key`` or the config has none of them."""
    if "--" in message:
        return ""
    text = message.lower()
    names = [k.name for k in config_keys(type(config))]

    def phrase(name):  # dynamics.learning_rate -> "learning rate"
        return name.rpartition(".")[2].replace("_", " ")

    def numeric(name):
        value = key_value(config, name)
        return isinstance(value, (int, float)) and not isinstance(value, bool)

    named = [k for k in names if numeric(k) and phrase(k) in text]
    if not named:
        named = [k for k in names if any(k.endswith(d) for d in _DIVERGING)]
        if not named:
            return ""
        label = "; settings that can make a run diverge"
    else:
        label = "; the setting to change"

    def show(value):
        return f"{value:g}" if isinstance(value, float) else str(value)

    return f"{label}: " + ", ".join(f"--{k} {show(key_value(config, k))}" for k in named)


def _run_experiment(run: _Invocation, ctx: RunContext, started: float) -> dict | int:
    """The experiment's metrics, or the exit code of a run that did not finish: 2 for a
    config error found while running (a run directory holding only its config is removed),
    128 + the signal for an interrupt, 1 for any other error (``failed.json`` written)."""
    try:
        with _interruptible():
            return run.experiment.run(run.config, ctx)
    except ConfigError as err:  # e.g. a missing or mismatched checkpoint named in the config
        print(f"error: {err}", file=sys.stderr)
        if run.in_place:  # the resumed run's directory stays as it was
            return 2
        if sorted(p.name for p in run.out_dir.iterdir()) == ["config.json"]:
            remove_run_dir(run.out_dir, run.created)  # and runs/<name>/ if made for it
        else:
            _mark_failed(ctx, err, started)
        return 2
    except Interrupted as err:
        _mark_failed(ctx, err, started)
        print(
            f"interrupted ({err}); the run directory {run.out_dir} is marked failed",
            file=sys.stderr,
        )
        return 128 + err.signum
    except FloatingPointError as err:  # a diverging fit or plan: one line, the setting named
        _mark_failed(ctx, err, started)
        print(
            f"error: {run.name} failed: {err}{_setting_hint(str(err), run.config)} (the run "
            f"directory {run.out_dir} is marked failed: failed.json)",
            file=sys.stderr,
        )
        return 1
    except Exception as err:
        _mark_failed(ctx, err, started)
        traceback.print_exc()
        print(
            f"error: {run.name} failed: {type(err).__name__}: {err}\n"
            f"(the run directory {run.out_dir} is marked failed: failed.json)",
            file=sys.stderr,
        )
        return 1


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 1 failed, 2 bad usage, 128 + signal)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    run = _parse(argv)
    if isinstance(run, int):
        return run
    ctx = RunContext(
        name=run.name, out_dir=run.out_dir, quiet=run.quiet, tensorboard=run.tensorboard
    )
    if not run.in_place:
        _write_config(ctx, run, argv)
    ctx.log(f"writing to {run.out_dir}")
    t0 = time.perf_counter()
    try:
        metrics = _run_experiment(run, ctx, t0)
    finally:
        ctx.close()  # the progress files, complete however the run ended
    if run.in_place and metrics != 2:  # a refused resume leaves the directory as it was
        _record_resume(ctx, run, argv, finished=not isinstance(metrics, int))
    if isinstance(metrics, int):
        return metrics
    metrics = dict(metrics)
    metrics.setdefault("wall_s", time.perf_counter() - t0)
    ctx.write_json("metrics.json", metrics)
    ctx.log(f"done; metrics in {run.out_dir / 'metrics.json'}")
    return 0


def _exit(code: int) -> None:
    """Leave the process with ``code``. After an interrupt (128 + signal) at once: the run is
    marked failed and its files are written, and the interpreter's finalisation (XLA's
    teardown took 1-3 s on two loaded cores) would keep a stopped run alive past the 5 s
    a stop may take."""
    if code >= 128:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


#: where ``python -m experiments.run`` keeps compiled XLA programs between iterations and runs:
#: opt-in (``JMBRL_COMPILATION_CACHE=~/.cache/jmbrl/jax``). Off by default: loading cached
#: programs made XLA:CPU print a machine-feature mismatch error (risk of SIGILL) per program
COMPILATION_CACHE = "off"


def _compilation_cache() -> str | None:
    where = os.environ.get("JMBRL_COMPILATION_CACHE", COMPILATION_CACHE)
    return None if where.lower() in ("", "off", "0", "none") else where


if __name__ == "__main__":
    from jmbrl.utils.runtime import enable_compilation_cache

    enable_compilation_cache(_compilation_cache())  # the command line only, not main()
    _exit(main())
