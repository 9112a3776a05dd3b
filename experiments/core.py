"""The experiment registry, typed config parsing and run directories.

An experiment is a frozen dataclass config plus a function ``run(config, ctx) -> metrics``::

    @register("envs-demo", EnvsDemoConfig, "roll-outs of both environments, plotted")
    def run(config: EnvsDemoConfig, ctx: RunContext) -> dict: ...

``python -m experiments.run NAME --key value`` parses ``--key value`` (or ``--key=value``)
against the dataclass field types (``int``, ``float``, ``bool``, ``str``, ``Literal[...]``,
``tuple[int, ...]`` as ``1,2,3``). Unknown names or keys exit with code 2 and list the valid
ones. A library config's keys nest as a group (:func:`group`): ``--dynamics.hidden 128`` sets
``config.dynamics.hidden``, and :class:`FitOptions` defines an SNGP's and its fit's keys once
for every experiment.

Why a parser of our own rather than ``argparse`` (or tyro, simple-parsing): the configs are
the frozen dataclasses the experiments pass on, so parsing straight into them keeps one
definition of every key, its type and its help text. The rules that matter here also go
beyond argparse's: one value table shared by every experiment (:data:`VALUE_RULES`), NaN
only where a key allows it, companions (``--policy KIND PATH``), renamed keys, and exit code
2 before any work. That is about 150 lines; tyro and simple-parsing are not in the stack.
Progress output is ``RunContext.log``: one flushed line with the elapsed time. That is what
a long run in a terminal or a CI log needs; ``logging`` or tqdm would add configuration and
nothing a reader uses.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import sys
import time
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from jmbrl import GYM_HORIZONS
from jmbrl.utils.io import atomic_write_json, config_differences, save_figure

__all__ = [
    "REGISTRY",
    "ConfigError",
    "Experiment",
    "FitOptions",
    "Key",
    "ScheduledFitOptions",
    "build_config",
    "config_keys",
    "flat_settings",
    "group",
    "key_value",
    "renamed_group_keys",
    "renamed_keys",
    "RunContext",
    "check_finite",
    "check_memory",
    "check_resume",
    "check_resume_path",
    "line_or_marker",
    "load_policy_spec",
    "symlog_axis",
    "check_values",
    "config_from_args",
    "machine_memory",
    "memory_estimate",
    "register",
    "remove_run_dir",
]


def option(default, help_text: str, allow_nan: bool = False):
    """A config dataclass field with its ``--help`` text: ``seed: int = option(0, "PRNG seed")``.

    ``allow_nan``: a float key that takes ``nan`` on the command line (where nan means
    "the library's default", as for SAC's target entropy); other floats must be finite."""
    return dataclasses.field(default=default, metadata={"help": help_text, "allow_nan": allow_nan})


def redefault(config_cls: type, key: str, default=None, **changes):
    """``config_cls``'s option ``key`` with another default and the same help text (a
    subclass changes a default without a second definition of the key). For a group
    (:func:`group`) pass the keys that change: ``redefault(MBRLConfig, "dynamics",
    hidden=128)``."""
    field = config_cls.__dataclass_fields__[key]
    if field.metadata.get("group"):
        base = field.default if default is None else default
        return group(dataclasses.replace(base, **changes), field.metadata["help"])
    return option(default, field.metadata["help"], field.metadata.get("allow_nan", False))


def group(default, help_text: str):
    """A config field holding a group of keys: a frozen dataclass instance (e.g.
    :class:`FitOptions`) whose own fields are the keys ``--NAME.KEY`` on the command line::

        dynamics: FitOptions = group(FitOptions(hidden=64), "the SNGP dynamics model")

    gives ``--dynamics.hidden``, ``--dynamics.epochs``, ... with the group class's types and
    help texts (one definition per key, whichever experiment uses it) and this field's
    defaults. ``config.json`` records a group as a nested object."""
    if not (dataclasses.is_dataclass(default) and type(default).__dataclass_params__.frozen):
        raise TypeError(f"a group's default must be a frozen dataclass instance, got {default!r}")
    return dataclasses.field(default=default, metadata={"help": help_text, "group": True})


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """An SNGP and its training, the one definition of these keys for every experiment: its
    size as :class:`jmbrl.models.SNGP` takes it (``layers`` residual layers of width
    ``hidden``, ``SNGP.hidden = (hidden,) * layers``, and ``num_features`` random Fourier
    features) and its fit as :class:`jmbrl.models.train.TrainConfig` (and
    :class:`jmbrl.agents.distill.DistillConfig`) take it; the training defaults are the
    library's."""

    layers: int = option(2, "residual layers")
    hidden: int = option(128, "width of each residual layer")
    num_features: int = option(256, "random Fourier features")
    epochs: int = option(1000, "training epochs of a fit (DAgger: of each round)")
    batch_size: int = option(256, "minibatch size")
    learning_rate: float = option(1e-3, "Adam step size")
    eval_fraction: float = option(0.2, "share of the data held out for the evaluation loss")
    stop_loss: float = option(
        -math.inf, "stop once the train and eval losses are both below it (-inf: never)"
    )

    @property
    def widths(self) -> tuple[int, ...]:
        """``SNGP.hidden``: ``(hidden,) * layers``."""
        return (self.hidden,) * self.layers

    def sngp(self, out_dim: int, **kwargs):
        """The :class:`jmbrl.models.SNGP` of this size with ``out_dim`` outputs."""
        from jmbrl.models import SNGP

        return SNGP(out_dim=out_dim, hidden=self.widths, num_features=self.num_features, **kwargs)

    def describe(self) -> str:
        """``"2x128, 256 features"``."""
        return f"{self.layers}x{self.hidden}, {self.num_features} features"

    def fit_settings(self) -> dict:
        """The training keys by the library's names (``epochs`` is ``max_epochs``)."""
        return {
            "learning_rate": self.learning_rate,
            "batch_size": self.batch_size,
            "max_epochs": self.epochs,
            "eval_fraction": self.eval_fraction,
            "stop_loss": self.stop_loss,
        }

    def train_config(self, **kwargs):
        """:class:`jmbrl.models.train.TrainConfig` of these keys; ``kwargs`` adds the others
        (``log_every``)."""
        from jmbrl.models.train import TrainConfig

        return TrainConfig(**self.fit_settings(), **kwargs)


@dataclasses.dataclass(frozen=True)
class ScheduledFitOptions(FitOptions):
    """:class:`FitOptions` with TrainConfig's learning-rate schedule."""

    lr_schedule: Literal["constant", "cosine"] = option(
        "constant", "the learning rate: constant, or cosine decay to 1 % over the epochs"
    )

    def fit_settings(self) -> dict:
        return {**super().fit_settings(), "lr_schedule": self.lr_schedule}


def renamed_group_keys(group_name: str, keys) -> dict[str, str]:
    """``{old flat key: "GROUP.key"}`` for a config's ``RENAMED``: ``keys`` are the old keys
    that kept their name in the group (an iterable), or ``{old: key in the group}``."""
    pairs = keys.items() if isinstance(keys, dict) else ((k, k) for k in keys)
    return {old: f"{group_name}.{new}" for old, new in pairs}


class Key(NamedTuple):
    """One command-line key of a config: ``name`` (``"seed"``, or ``"dynamics.hidden"`` in a
    group), its type, default, help text and whether it takes NaN."""

    name: str
    type: Any
    default: Any
    help: str
    allow_nan: bool


def config_keys(config_cls: type) -> list[Key]:
    """Every key of ``config_cls`` as the command line spells it, a group's keys as
    ``GROUP.KEY`` (:func:`group`), in field order."""

    def key(name, tp, default, field, help_prefix=""):
        meta = field.metadata
        return Key(
            name, tp, default, help_prefix + meta.get("help", ""), meta.get("allow_nan", False)
        )

    hints = typing.get_type_hints(config_cls)
    keys = []
    for f in dataclasses.fields(config_cls):
        if not f.metadata.get("group"):
            keys.append(key(f.name, hints[f.name], f.default, f))
            continue
        sub_hints, prefix = typing.get_type_hints(type(f.default)), f"{f.metadata['help']}: "
        for g in dataclasses.fields(f.default):
            value = getattr(f.default, g.name)
            keys.append(key(f"{f.name}.{g.name}", sub_hints[g.name], value, g, prefix))
    return keys


_MISSING = object()


def key_value(config, name: str, default=_MISSING):
    """``config``'s value of key ``name`` (``"dynamics.hidden"``: ``config.dynamics.hidden``);
    a missing key raises ``AttributeError`` unless a ``default`` is given."""
    value = config
    for part in name.split("."):
        value = getattr(value, part) if default is _MISSING else getattr(value, part, default)
    return value


def flat_settings(settings: dict) -> dict:
    """A config as a dict with its groups' keys spelled ``GROUP.KEY``
    (``{"dynamics": {"hidden": 64}}`` -> ``{"dynamics.hidden": 64}``)."""
    flat = {}
    for k, v in settings.items():
        if isinstance(v, dict):
            flat.update({f"{k}.{sub}": value for sub, value in v.items()})
        else:
            flat[k] = v
    return flat


def build_config(config_cls: type, settings: dict):
    """``config_cls`` from flat ``settings`` (:func:`flat_settings`): a group's keys replace
    its default's (checked afterwards, as every key, by :func:`check_values`)."""
    top, groups = {}, {}
    for k, v in settings.items():
        head, dot, leaf = k.partition(".")
        if dot:
            groups.setdefault(head, {})[leaf] = v
        else:
            top[k] = v
    for name, changes in groups.items():
        base = top.get(name, config_cls.__dataclass_fields__[name].default)
        top[name] = dataclasses.replace(base, **changes)
    return config_cls(**top)


def renamed_keys(config_cls: type) -> dict[str, str]:
    """The old spellings of ``config_cls``'s keys (:data:`RENAMED` and the config's own
    ``RENAMED``), each followed to the key it now is."""
    table = {**RENAMED, **getattr(config_cls, "RENAMED", {})}
    valid = {k.name for k in config_keys(config_cls)}
    out = {}
    for old, new in table.items():
        seen = {old}
        while new not in valid and new in table and new not in seen:
            seen.add(new)
            new = table[new]
        out[old] = new
    return out


class ConfigError(ValueError):
    """A bad experiment name, key or value (the CLI exits with code 2)."""


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    config_cls: type
    run: Callable[[Any, RunContext], dict]
    summary: str


REGISTRY: dict[str, Experiment] = {}


def register(name: str, config_cls: type, summary: str):
    """Register ``run(config, ctx) -> metrics`` under ``name``."""
    if not (dataclasses.is_dataclass(config_cls) and config_cls.__dataclass_params__.frozen):
        raise TypeError(f"{config_cls.__name__} must be a frozen dataclass")
    if "seed" not in {f.name for f in dataclasses.fields(config_cls)}:
        raise TypeError(f"{config_cls.__name__} needs a `seed: int` field")

    def decorator(fn):
        if name in REGISTRY:
            raise ValueError(f"experiment {name!r} registered twice")
        REGISTRY[name] = Experiment(name, config_cls, fn, summary)
        return fn

    return decorator


# ----------------------------------------------------------------------------------- parsing
def _parse_value(key: str, text: str, tp: Any, allow_nan: bool = False) -> Any:
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        for choice in choices:
            if str(choice) == text:
                return choice
        if key == "env" or key.endswith("_env"):  # an environment id
            if text not in HORIZONS:
                raise ConfigError(
                    f"--{key}: unknown environment id {text!r}; valid ids: "
                    + ", ".join(map(str, choices))
                )
            raise ConfigError(
                f"--{key}: {text} is an environment id, but this experiment runs "
                + ", ".join(map(str, choices))
            )
        raise ConfigError(f"--{key}: {text!r} is not one of {', '.join(map(str, choices))}")
    if origin is tuple:
        args = typing.get_args(tp)
        item_tp = args[0]
        parts = [p for p in text.split(",") if p.strip()]
        if not parts:
            raise ConfigError(f"--{key}: expected a comma-separated list, got {text!r}")
        return tuple(_parse_value(key, p.strip(), item_tp) for p in parts)
    if tp is bool:
        lowered = text.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"--{key}: expected true or false, got {text!r}")
    if tp is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"--{key}: expected an integer, got {text!r}") from None
    if tp is float:
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"--{key}: expected a number, got {text!r}") from None
        if math.isnan(value) and allow_nan:  # option(..., allow_nan=True)
            return value
        if not math.isfinite(value):
            raise ConfigError(f"--{key}: must be finite, got {text!r}")
        return value
    if tp is str:
        return text
    raise ConfigError(f"--{key}: unsupported field type {tp!r}")


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "{" + "|".join(map(str, typing.get_args(tp))) + "}"
    if origin is tuple:
        return f"list of {typing.get_args(tp)[0].__name__}"
    return getattr(tp, "__name__", str(tp))


def describe_config(config_cls: type) -> str:
    """One line per key: ``--name TYPE (default ...)`` plus the field's help metadata (a
    group's keys as ``--GROUP.KEY``, :func:`group`)."""
    companions = getattr(config_cls, "companions", {})
    taken = set(companions.values())
    keys = {k.name: k for k in config_keys(config_cls)}
    lines = []
    for key in keys.values():
        if key.name in taken:  # shown with its key: --policy KIND PATH
            continue
        help_text, form = key.help, _type_name(key.type)
        if key.name in companions:  # --key VALUE PATH
            form += " PATH"
            help_text = f"{help_text}; PATH: {keys[companions[key.name]].help}"
        lines.append(f"  --{key.name} {form} (default {key.default!r}) {help_text}")
    return "\n".join(lines)


# Value rules by key, shared by every experiment so that one name means one range (checked
# in config_from_args before any work; a config's own ``validate`` adds what is particular).
# (test, what the value must be)
_POSITIVE = (lambda v: v > 0, "> 0")
_AT_LEAST_ONE = (lambda v: v >= 1, ">= 1")
_NON_NEGATIVE = (lambda v: v >= 0, ">= 0")
_UNIT_OPEN = (lambda v: 0 <= v < 1, "in [0, 1)")
_UNIT_CLOSED = (lambda v: 0 <= v <= 1, "in [0, 1]")
_DISCOUNT = (lambda v: 0 < v <= 1, "in (0, 1]")
SEED_RANGE = (0, 2**32 - 1)
#: the counts and sizes of the value table (each >= 1, or 0 where 0 is its default)
SIZE_KEYS = tuple(
    "act_horizon batch_size budget buffer_size data_rollouts episodes episodes_per_round"
    " epochs eval_episodes eval_rollouts explore_episodes explore_horizon"
    " grad_updates_per_step hidden horizon initial_states iterations layers"
    " max_iterations max_replay_size num_envs num_features num_points num_rollouts"
    " pendulum_steps qube_steps rounds steps replan_every cost_order episode".split()
)
VALUE_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "seed": (lambda v: SEED_RANGE[0] <= v <= SEED_RANGE[1], f"in [0, {SEED_RANGE[1]}]"),
    **dict.fromkeys(
        ("learning_rate alpha_learning_rate alpha reward_scaling kl_epsilon").split(),
        _POSITIVE,
    ),
    **dict.fromkeys(SIZE_KEYS, _AT_LEAST_ONE),
    **dict.fromkeys(
        (
            "action_penalty barrier barrier_from bandwidth catch_zone dither_std dynamics_jitter"
            " after_solved guide_episodes noise_std min_replay_size plan_margin plan_horizon"
            " threshold"
        ).split(),
        _NON_NEGATIVE,
    ),
    "num_evals": (lambda v: v >= 2, ">= 2 (the first and the last evaluation)"),
    "eval_fraction": _UNIT_OPEN,
    "noise_correlation": _UNIT_OPEN,
    "p_sac": _UNIT_CLOSED,
    "beta0": _UNIT_CLOSED,
    "beta_decay": _UNIT_CLOSED,
    "tau": _DISCOUNT,
    "gamma": _DISCOUNT,
}


#: keys renamed so that one concept has one name in every experiment (old -> new): an old
#: key gets an error that names the new one (a config adds its own in ``RENAMED``, e.g. its
#: flat keys now in a group, :func:`renamed_group_keys`; :func:`renamed_keys` follows chains)
RENAMED = {
    "sac_steps": "steps",
    "sac_alpha_lr": "alpha_learning_rate",
    "sac_target_entropy": "target_entropy",
    "dyn_lr": "dyn_learning_rate",
    "pol_lr": "pol_learning_rate",
    "dyn_batch": "dyn_batch_size",
    "pol_batch": "pol_batch_size",
    "dyn_features": "dyn_num_features",
    "pol_features": "pol_num_features",
    "hidden_layer_sizes": "hidden and --layers",
}


def check_values(config) -> None:
    """``ConfigError`` naming every ``--key`` whose value breaks :data:`VALUE_RULES`
    (a list key: each entry; a group's key by its own name: ``--dynamics.hidden`` follows
    ``hidden``). A key whose default is 0 keeps 0 as a legal value: there it means "choose
    for me" (its help says what)."""
    problems = []
    for key in config_keys(type(config)):
        rule = VALUE_RULES.get(key.name.rpartition(".")[2])
        if rule is None:
            continue
        test, what = rule
        value = key_value(config, key.name)
        items = value if isinstance(value, tuple) else (value,)
        auto = key.default == 0 and not isinstance(key.default, bool)
        if not all(test(v) or (auto and v == 0) for v in items):
            what = f"{what} (or 0, the default)" if auto else what
            problems.append(f"--{key.name} {_show(value)} must be {what}")
    if problems:
        raise ConfigError("; ".join(problems))


def _show(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def config_from_args(config_cls: type, args: list[str], defaults: dict | None = None):
    """Build ``config_cls`` from ``["--key", "value", "--other=value", ...]``; keys not on
    the command line take ``defaults`` (e.g. a resumed run's recorded settings,
    :func:`recorded_settings`) before the config's own defaults. A group's keys are
    ``--GROUP.KEY`` (:func:`group`); an old spelling (:func:`renamed_keys`) is refused naming
    the new one, and a recorded old spelling is read as the new key."""
    keys = config_keys(config_cls)
    hints = {k.name: k.type for k in keys}
    valid = list(hints)
    groups = {f.name for f in dataclasses.fields(config_cls) if f.metadata.get("group")}
    renamed = renamed_keys(config_cls)
    nan_ok = {k.name for k in keys if k.allow_nan}
    # a recorded null is a NaN or inf (JSON has neither): NaN where the key takes NaN, None
    # where it is optional; else the key keeps its default (the resume check names it if the
    # run differed)
    optional = {k.name for k in keys if k.default is None}
    recorded = {
        renamed.get(k, k): math.nan if v is None and k in nan_ok else v
        for k, v in flat_settings(defaults or {}).items()
    }
    overrides: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v
        for k, v in recorded.items()
        if k in valid and (v is not None or k in optional)
    }
    i = 0
    while i < len(args):
        token = args[i]
        if not token.startswith("--"):
            raise ConfigError(f"expected --key value, got {token!r}")
        key, eq, value = token[2:].partition("=")
        key = key.replace("-", "_")
        if key not in valid and key in renamed:
            raise ConfigError(f"--{key} is now --{renamed[key]} (one name per concept)")
        if key in groups:
            raise ConfigError(
                f"--{key} is a group of keys: "
                + ", ".join(f"--{k}" for k in valid if k.startswith(f"{key}."))
            )
        if key not in valid:
            raise ConfigError(
                f"unknown key --{key} for {config_cls.__name__}; valid keys: "
                + ", ".join(f"--{k}" for k in valid)
            )
        if not eq:
            if i + 1 >= len(args):
                raise ConfigError(f"--{key} needs a value")
            i += 1
            value = args[i]
        overrides[key] = _parse_value(key, value, hints[key], key in nan_ok)
        i += 1
        # ``--policy sac PATH``: a config may name a companion key that takes the bare
        # token after the value (``companions = {"policy": "policy_path"}``).
        companion = getattr(config_cls, "companions", {}).get(key)
        if companion and i < len(args) and not args[i].startswith("--"):
            overrides[companion] = _parse_value(companion, args[i], hints[companion])
            i += 1
    # a config may change some defaults with its env (``ENV_DEFAULTS = {env_id: {key:
    # value}}``, e.g. mbrl-qube's Qube-500 settings): they apply to keys neither typed nor
    # recorded
    env_defaults = getattr(config_cls, "ENV_DEFAULTS", {})
    if env_defaults:
        env_field = next(f for f in dataclasses.fields(config_cls) if f.name == "env")
        for k, v in env_defaults.get(overrides.get("env", env_field.default), {}).items():
            overrides.setdefault(k, v)
    config = build_config(config_cls, overrides)
    check_values(config)
    check_resume_path(config)
    validate = getattr(config, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as err:
            raise ConfigError(str(err)) from None
    return config


# --------------------------------------------------------------------------- memory sizes
# A run whose arrays cannot fit is refused before any work (exit code 2), naming the size keys
# and the estimated memory: a rough estimate per experiment (within a factor of about two of
# the peak resident memory measured for i2c-pendulum at 1 000 and 8 000 initial states),
# enough to tell a typo (--initial_states 100000000) from a large run. The keys of the value
# table that only count repetitions (epochs, iterations, rounds, steps) hold no memory.
F32 = 4  # bytes per float32
#: size keys of the value table that count repetitions in time, not arrays in memory
TIME_KEYS = frozenset(
    "epochs iterations rounds steps num_evals grad_updates_per_step replan_every".split()
)
#: the environments' episode lengths: jmbrl's own table (:data:`jmbrl.GYM_HORIZONS`, which the
#: env registry checks against every registration), read without importing jax
HORIZONS = GYM_HORIZONS


class MemoryTerm(NamedTuple):
    """A part of a run's memory: the ``keys`` whose values size it, what it holds, bytes."""

    keys: tuple[str, ...]
    what: str
    bytes: float


def _size(config, key: str, auto: float = 1) -> float:
    """``config.key`` as a number (``auto`` where it is 0, "choose for me", or absent; a
    group's key as ``GROUP.KEY``)."""
    value = key_value(config, key, 0)
    return float(value) if value else float(auto)


def _i2c_terms(config, n: int, m: int, horizon: float, states="initial_states") -> list:
    """I2C on ``N`` states over ``T`` steps: the beliefs, controllers and filter passes kept
    per state and step (about 120 floats for the pendulum plus the nudge's nodes, scaled by
    the joint's size squared) and the per-iteration metrics ``[max_iterations, N]``."""
    N, d = _size(config, states), n + m
    order = _size(config, "cost_order", 3)
    nodes = 100 * order if getattr(config, "cost_rule", "") == "monte-carlo" else order**d
    per_step = 120 * (d / 3) ** 2 + nodes
    keys = (states, "horizon", "episode", "plan_margin", "plan_horizon", "cost_order")
    terms = [MemoryTerm(keys, "I2C's beliefs and controllers", F32 * N * horizon * per_step)]
    if hasattr(config, "cost_order"):
        terms.append(MemoryTerm(("cost_order", states), "I2C's nudge nodes", F32 * N * nodes * d))
    if hasattr(config, "max_iterations"):
        its = _size(config, "max_iterations", 100)
        metrics = 2 * 6 * F32 * its * N  # the state's and the result's
        terms.append(MemoryTerm(("max_iterations", states), "I2C's per-iteration metrics", metrics))
    return terms


def _net_terms(config, group: str, batch_auto: float = 256, data_dim: float = 8) -> list:
    """An SNGP (or MLP) of the group ``group`` (:class:`FitOptions`, ``--GROUP.hidden`` x
    ``--GROUP.layers``, ``--GROUP.num_features``): its parameters with Adam's moments and
    gradients (the head's covariance factor is features x features) and a minibatch's
    activations."""
    prefix = f"{group}."
    h = _size(config, f"{prefix}hidden", 128)
    L = _size(config, f"{prefix}layers", 2)
    D = _size(config, f"{prefix}num_features", 256)
    B = _size(config, f"{prefix}batch_size", batch_auto)
    params = L * h * h + data_dim * h + D * h + D * D + D * data_dim
    keys = tuple(f"{prefix}{k}" for k in ("hidden", "layers", "num_features"))
    return [
        MemoryTerm(keys, "the network's parameters and Adam's state", 5 * F32 * params),
        MemoryTerm(
            (f"{prefix}batch_size", *keys), "a minibatch's activations", 4 * F32 * B * (L * h + D)
        ),
    ]


def _rollouts(keys: tuple[str, ...], what: str, count: float, steps: float, width: float):
    """Roll-outs kept whole: states, observations, actions, rewards (``width`` floats a
    step), on the device, on the host and in the figures (x 3)."""
    return MemoryTerm(keys, what, 3 * F32 * count * steps * width)


def _env_id(config, *fields: str, default: str = "Pendulum-v0") -> str:
    for field in fields:
        value = getattr(config, field, "")
        if value in HORIZONS:
            return value
    return default


def _i2c_pendulum_memory(c) -> list:
    margin = 40 if getattr(c, "dynamics", "true") == "sngp" else 0
    horizon = _size(c, "horizon", _size(c, "episode", 200) + margin)
    return [
        *_i2c_terms(c, 2, 1, horizon),
        _rollouts(("initial_states", "episode"), "the closed-loop roll-outs",
                  _size(c, "initial_states"), _size(c, "episode", 200), 10),
    ]  # fmt: skip


def _envs_demo_memory(c) -> list:
    qube_steps = _size(c, "qube_steps", HORIZONS[_env_id(c, "qube_env", default="Qube-500-v0")])
    R = _size(c, "num_rollouts")
    return [
        _rollouts(("num_rollouts", "pendulum_steps"), "the pendulum roll-outs", R,
                  _size(c, "pendulum_steps"), 8),
        _rollouts(("num_rollouts", "qube_steps"), "the Qube roll-outs (two policies)", 2 * R,
                  qube_steps, 13),
    ]  # fmt: skip


def _evaluate_memory(c) -> list:
    horizon = _size(c, "horizon", HORIZONS[_env_id(c, "env", default="Qube-500-v0")])
    return [
        _rollouts(("episodes", "horizon"), "the roll-outs (in the model and the env)",
                  2 * _size(c, "episodes"), horizon, 14),
    ]  # fmt: skip


def _sngp_1d_memory(c) -> list:
    P = _size(c, "num_points")
    h, L, D = _size(c, "net.hidden"), _size(c, "net.layers"), _size(c, "net.num_features")
    return [
        MemoryTerm(("num_points", "net.hidden", "net.layers", "net.num_features"),
                   "the data's activations", 4 * F32 * P * (L * h + D)),
        *_net_terms(c, "net", batch_auto=P, data_dim=1),
    ]  # fmt: skip


def _sngp_dynamics_memory(c) -> list:
    qube = _env_id(c, "env").startswith("Qube")
    horizon = _size(c, "horizon", HORIZONS["Qube-500-v0"] if qube else 50)
    count = _size(c, "num_rollouts", 50 if qube else 100) + _size(c, "eval_rollouts", 12)
    return [
        _rollouts(("num_rollouts", "eval_rollouts", "horizon"), "the roll-outs",
                  count, horizon, 20),
        *_net_terms(c, "dynamics", batch_auto=2000 if qube else 256),
    ]  # fmt: skip


def _sac_memory(c, obs: int, env_id: str) -> list:
    horizon = _size(c, "horizon", HORIZONS[env_id])
    h, L = _size(c, "hidden", 64), _size(c, "layers", 2)
    params = 6 * (L * h * h + 2 * obs * h)  # the actor, two critics, their targets
    return [
        MemoryTerm(("max_replay_size",), "the replay buffer",
                   F32 * _size(c, "max_replay_size") * (2 * obs + 4)),
        MemoryTerm(("hidden", "layers"), "the networks and Adam's state", 4 * F32 * params),
        MemoryTerm(("batch_size", "num_envs", "hidden", "layers"), "a minibatch's activations",
                   8 * F32 * (_size(c, "batch_size") + _size(c, "num_envs")) * L * h),
        _rollouts(("eval_episodes", "horizon"), "the evaluation roll-outs",
                  _size(c, "eval_episodes"), horizon, 2 * obs + 3),
    ]  # fmt: skip


def _qube_chapter4_memory(c) -> list:
    horizon = HORIZONS[_env_id(c, "env", default="Qube-500-v0")]
    return [
        _rollouts(("data_rollouts",), "the dynamics data", _size(c, "data_rollouts"), horizon, 15),
        *_net_terms(c, "dynamics", 2000),
        MemoryTerm(("buffer_size",), "DAgger's buffer", 4 * F32 * _size(c, "buffer_size") * 8),
        _rollouts(("episodes_per_round",), "a DAgger round's roll-outs",
                  _size(c, "episodes_per_round"), horizon, 15),
        *_net_terms(c, "policy", 256),
        _rollouts(("eval_episodes",), "the evaluation roll-outs (four combinations)",
                  4 * _size(c, "eval_episodes"), horizon, 15),
    ]  # fmt: skip


def _dagger_pendulum_memory(c) -> list:
    return [
        *_i2c_terms(c, 2, 1, 200),
        MemoryTerm(("buffer_size",), "DAgger's buffer", 4 * F32 * _size(c, "buffer_size") * 6),
        _rollouts(("episodes_per_round",), "a round's roll-outs",
                  _size(c, "episodes_per_round"), 200, 10),
        *_net_terms(c, "policy"),
    ]  # fmt: skip


def _mm_pendulum_memory(c) -> list:
    return [*_i2c_terms(c, 2, 1, 200), *_net_terms(c, "policy")]


def _mbrl_memory(c) -> list:
    env_id = _env_id(c, "env")
    qube = env_id.startswith("Qube")
    n = c.STATE_SIZE  # each loop config says its env's state size
    horizon = getattr(c, "plan_horizon", 0) or (
        HORIZONS[env_id] + _size(c, "plan_margin", 0 if qube else 40)
    )
    states = max(_size(c, "initial_states"), _size(c, "plan_states"))
    plan = [
        t._replace(bytes=t.bytes * states / _size(c, "initial_states"))
        for t in _i2c_terms(c, n, 1, horizon)
    ]
    return [
        *plan,
        MemoryTerm(("budget",), "the real transitions and the model's training copies",
                   4 * F32 * _size(c, "budget") * (3 * n + 4)),
        _rollouts(("explore_episodes", "explore_horizon"), "the exploration episodes",
                  _size(c, "explore_episodes"), _size(c, "explore_horizon"), 3 * n + 3),
        _rollouts(("episodes", "act_horizon"), "an iteration's real episodes",
                  _size(c, "episodes"), _size(c, "act_horizon", HORIZONS[env_id]), 3 * n + 3),
        _rollouts(("eval_states",), "the evaluation roll-outs",
                  2 * _size(c, "eval_states", 20), HORIZONS[env_id], 3 * n + 3),
        *_net_terms(c, "dynamics"),
        *_net_terms(c, "policy"),
    ]  # fmt: skip


def _multihost_memory(c) -> list:
    horizon = _size(c, "horizon", 200)
    return [
        *_i2c_terms(c, 2, 1, horizon),
        _rollouts(("num_rollouts", "horizon"), "the swing-up roll-outs",
                  _size(c, "num_rollouts"), horizon, 8),
        MemoryTerm(("num_points",), "the SNGP's data", 4 * F32 * _size(c, "num_points") * 8),
        *_net_terms(c, "net"),
    ]  # fmt: skip


#: per experiment, ``estimate(config) -> [MemoryTerm]`` (a rough peak of its arrays)
MEMORY_ESTIMATES: dict[str, Callable[[Any], list]] = {
    "i2c-pendulum": _i2c_pendulum_memory,
    "envs-demo": _envs_demo_memory,
    "evaluate": _evaluate_memory,
    "sngp-1d": _sngp_1d_memory,
    "sngp-dynamics": _sngp_dynamics_memory,
    "pendulum-sac": lambda c: _sac_memory(c, 3, _env_id(c, "env")),
    "qube-sac": lambda c: _sac_memory(c, 6, _env_id(c, "env", default="Qube-500-v0")),
    "qube-chapter4": _qube_chapter4_memory,
    "dagger-pendulum": _dagger_pendulum_memory,
    "mm-pendulum": _mm_pendulum_memory,
    "mbrl-pendulum": _mbrl_memory,
    "mbrl-qube": _mbrl_memory,
    "mbrl-cartpole": _mbrl_memory,
    "multihost-demo": _multihost_memory,
}


def memory_estimate(name: str, config) -> list[MemoryTerm]:
    """The rough memory of experiment ``name`` with ``config``, by part; an experiment
    without an estimate gets ``[]``."""
    estimate = MEMORY_ESTIMATES.get(name)
    return [] if estimate is None else list(estimate(config))


def machine_memory() -> int:
    """Bytes of memory this process may use: the physical memory (``os.sysconf`` pages), or
    the cgroup's limit where lower; ``JMBRL_MEMORY_BYTES`` overrides both."""
    override = os.environ.get("JMBRL_MEMORY_BYTES")
    if override:
        return int(float(override))
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for limit in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(limit).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return int(total)


def _show_bytes(n: float) -> str:
    for unit, size in (("EB", 1e18), ("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


def check_memory(name: str, config, available: float | None = None) -> None:
    """``ConfigError`` when the rough memory of experiment ``name`` with ``config``
    (:func:`memory_estimate`) exceeds ``available`` (default :func:`machine_memory`), naming
    the keys of its largest part with their values and the estimate."""
    terms = memory_estimate(name, config)
    total = sum(t.bytes for t in terms)
    available = machine_memory() if available is None else available
    if total <= available:
        return
    worst = max(terms, key=lambda t: t.bytes)
    keys = [k for k in worst.keys if key_value(config, k, 0)]  # set (0: automatic)
    defaults = {k.name: k.default for k in config_keys(type(config))}

    def grown(key):  # how far a key is past its default
        return float(key_value(config, key)) / max(float(defaults.get(key) or 1), 1.0)

    sizes = " x ".join(f"--{k} {_show(key_value(config, k))}" for k in keys)
    raise ConfigError(
        f"{sizes} needs about {_show_bytes(worst.bytes)} of memory for {worst.what} (about "
        f"{_show_bytes(total)} in all, a rough estimate); this machine has "
        f"{_show_bytes(available)}: lower --{max(keys, key=grown)}"
    )


# ------------------------------------------------------------------------------- run output
def new_run_dir(
    name: str, out: str | None, root: str | Path = "runs", created: list | None = None
) -> Path:
    """``runs/<name>/<timestamp>/`` (unique), or ``out``, which must not hold results yet.

    A directory that cannot be created (a path through a file, a place without write
    permission) is a :class:`ConfigError` naming it. ``created`` (a list) gets the
    directories made here, outermost first, so that a refused run can remove them again
    (:func:`remove_run_dir`)."""
    if out is not None:
        path = Path(out)
        if path.exists() and not path.is_dir():
            raise ConfigError(f"--out {path} is an existing file, not a directory")
        if path.exists() and any(path.iterdir()):
            raise ConfigError(
                f"--out {path} already exists and is not empty; choose a new directory "
                "(nothing already saved is overwritten)"
            )
        _make_dirs(path, f"--out {path}", created)
        return path
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / name / stamp
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"{stamp}-{n}")
        n += 1
    _make_dirs(path, f"the run directory {path} (choose another with --out DIR)", created)
    return path


def _make_dirs(path: Path, what: str, created: list | None) -> None:
    """``path.mkdir(parents=True)``, an ``OSError`` as a one-line :class:`ConfigError`."""
    missing, existing = [], path
    while not existing.exists() and existing != existing.parent:
        missing.append(existing)
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise ConfigError(f"{what} cannot be created: {existing} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{what} cannot be created: {err.strerror or err}") from None
    if created is not None:
        created.extend(reversed(missing))


def remove_run_dir(path: Path, created=()) -> None:
    """Remove the directory of a refused run: ``path`` if it holds nothing but its
    ``config.json``, then the directories in ``created`` (:func:`new_run_dir`) left empty,
    so that a refused run leaves no empty ``runs/<name>/`` behind."""
    path = Path(path)
    if path.is_dir() and {p.name for p in path.iterdir()} <= {"config.json"}:
        (path / "config.json").unlink(missing_ok=True)
        path.rmdir()
    for directory in sorted(map(Path, created), key=lambda p: len(p.parts), reverse=True):
        if directory.is_dir() and not any(directory.iterdir()):
            directory.rmdir()


def resume_argument(args: list[str]) -> str | None:
    """The value of ``--resume`` in ``args`` (``--resume DIR`` or ``--resume=DIR``), or
    ``None``."""
    for i, token in enumerate(args):
        if token == "--resume" and i + 1 < len(args):
            return args[i + 1]
        if token.startswith("--resume="):
            return token.split("=", 1)[1]
    return None


def recorded_settings(run_dir: str, experiment: str) -> dict:
    """The settings a run in ``run_dir`` recorded (its ``config.json``), so that ``--resume
    DIR`` alone continues it as it was started; a missing path, a directory that is not a
    run or a run of another experiment is a :class:`ConfigError` saying which."""
    path = Path(run_dir)
    if not path.exists():
        raise ConfigError(f"--resume {run_dir}: the path does not exist")
    if not path.is_dir():
        raise ConfigError(f"--resume {run_dir} is a file, not a run directory")
    try:
        saved = json.loads((path / "config.json").read_text())
    except FileNotFoundError:
        raise ConfigError(
            f"--resume {run_dir} is not a run directory (it has no config.json)"
        ) from None
    except (OSError, ValueError) as err:
        raise ConfigError(f"--resume {run_dir}: cannot read its config.json: {err}") from None
    if not isinstance(saved, dict) or not isinstance(saved.get("config", {}), dict):
        raise ConfigError(f"--resume {run_dir}: its config.json is not a run's record")
    if saved.get("experiment", experiment) != experiment:
        raise ConfigError(
            f"--resume {run_dir} is a {saved.get('experiment')} run, not {experiment}"
        )
    settings = dict(saved.get("config", {}))
    settings.pop("resume", None)
    return settings


def check_resume_path(config) -> None:
    """A ``--resume`` path that does not exist, or is not a run's directory, as a
    :class:`ConfigError` saying so (before the experiment's own checks of what it holds)."""
    resume = getattr(config, "resume", "")
    if not isinstance(resume, str) or not resume:
        return
    path = Path(resume)
    if not path.exists():
        raise ConfigError(f"--resume {resume}: the path does not exist")
    if not path.is_dir():
        raise ConfigError(f"--resume {resume} is a file, not a run directory")
    if not (path / "config.json").is_file():
        raise ConfigError(f"--resume {resume} is not a run directory (it has no config.json)")


def check_resume(run_dir: Path, config: Any, experiment: str, free: tuple[str, ...]) -> None:
    """A resumed run must be the same experiment with the same settings as the run in
    ``run_dir`` (its ``config.json``); only the keys in ``free`` may change. Raises
    :class:`ConfigError` naming each differing ``--key`` with both values."""
    try:
        saved = json.loads((Path(run_dir) / "config.json").read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"--resume {run_dir}: cannot read its config.json: {err}") from None
    if saved.get("experiment", experiment) != experiment:
        raise ConfigError(
            f"--resume {run_dir} is a {saved.get('experiment')} run, not {experiment}"
        )
    renamed = renamed_keys(type(config))
    saved = {renamed.get(k, k): v for k, v in flat_settings(saved.get("config", {})).items()}
    now = flat_settings(dataclasses.asdict(config))
    differ = [k for k in config_differences(saved, now) if k not in free]
    if differ:
        raise ConfigError(
            f"--resume {run_dir} ran with other settings: "
            + ", ".join(f"--{k} {saved.get(k)} (now {now[k]})" for k in differ)
        )


@dataclasses.dataclass
class RunContext:
    """What an experiment gets besides its config: where to write and how to report."""

    name: str
    out_dir: Path
    quiet: bool = False
    tensorboard: bool = False  # --log tensorboard: progress() also writes event files
    _t0: float = dataclasses.field(default_factory=time.perf_counter)
    _writers: dict = dataclasses.field(default_factory=dict)
    _bars: dict = dataclasses.field(default_factory=dict)

    def progress(self, step: int, metrics: dict, stream: str = "progress") -> None:
        """brax's ``progress_fn(step, metrics)`` of the run: one JSON line appended to
        ``<stream>.jsonl`` in the run directory and flushed (a resumed run appends), with
        ``--log tensorboard`` the scalars as ``<stream>/<name>`` in ``tensorboard/``
        (:mod:`jmbrl.utils.progress`), and the stream's progress bar (:meth:`bar`) moved
        to ``step``."""
        from jmbrl.utils.progress import JsonlWriter, TensorBoardWriter

        if stream not in self._writers:
            self._writers[stream] = JsonlWriter(self.out_dir / f"{stream}.jsonl")
        self._writers[stream](step, metrics)
        if self.tensorboard:
            if "tensorboard" not in self._writers:
                self._writers["tensorboard"] = TensorBoardWriter(self.out_dir / "tensorboard")
            self._writers["tensorboard"](step, {f"{stream}/{k}": v for k, v in metrics.items()})
        if stream in self._bars:
            self._bars[stream](step, metrics)

    def bar(self, stream: str, total: int, unit: str, show: tuple[str, ...] = (), desc: str = ""):
        """Open the progress bar of ``stream`` (:class:`jmbrl.utils.progress.ProgressBar`:
        rate and time left), ``total`` ``unit``s long, showing the metrics named in
        ``show``: :meth:`progress` on the stream moves it, :meth:`tick` moves it between
        rows, and :meth:`close_bar` (or :meth:`close`) ends it. It draws only on a terminal
        and never with ``--quiet``; the run's log lines print above it. The bar, returned."""
        from jmbrl.utils.progress import ProgressBar

        self.close_bar(stream)
        self._bars[stream] = ProgressBar(
            total, desc or stream, unit, show, enabled=False if self.quiet else None
        )
        return self._bars[stream]

    def tick(self, step: int, stream: str) -> None:
        """Move ``stream``'s progress bar to ``step`` without writing a row (none: nothing)."""
        if stream in self._bars:
            self._bars[stream].tick(step)

    def close_bar(self, stream: str) -> None:
        """Close ``stream``'s progress bar, if one is open."""
        bar = self._bars.pop(stream, None)
        if bar is not None:
            bar.close()

    def close(self) -> None:
        """Close the progress writers and bars (the CLI calls it when the run ends, however)."""
        for writer in [*self._writers.values(), *self._bars.values()]:
            writer.close()
        self._writers.clear()
        self._bars.clear()

    def log(self, message: str) -> None:
        """A progress line with the elapsed time, flushed at once (above any open bar)."""
        if not self.quiet:
            elapsed = time.perf_counter() - self._t0
            line = f"[{self.name} {elapsed:7.1f}s] {message}"
            drawn = [bar for bar in self._bars.values() if bar.enabled]
            if drawn:
                drawn[0].write(line)
            else:
                print(line, flush=True)

    def save_figure(self, fig, filename: str) -> Path:
        path = save_figure(fig, self.out_dir / filename)
        self.log(f"wrote {path}")
        return path

    def write_json(self, filename: str, value: Any) -> Path:
        return atomic_write_json(self.out_dir / filename, value)


def symlog_axis(ax, linthresh: float = 1.0) -> None:
    """A symlog y axis whose ticks read as values: ticks at 1, 2 and 5 of every decade on
    both sides of the linear band, labelled in plain numbers (``200``, ``-0.5``), so a curve
    that stays inside one decade still shows where it is."""
    from matplotlib import ticker

    ax.set_yscale("symlog", linthresh=linthresh)
    ax.yaxis.set_major_locator(
        ticker.SymmetricalLogLocator(base=10, linthresh=linthresh, subs=(1.0, 2.0, 5.0))
    )
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_locator(ticker.NullLocator())


def line_or_marker(n: int) -> dict:
    """Plot keywords for a curve of ``n`` points: with one point a line draws nothing, so
    it gets a marker."""
    return {"marker": "o", "ms": 4} if n == 1 else {}


def check_finite(name: str, value: Any) -> None:
    """Raise ``FloatingPointError`` naming ``name`` if ``value`` holds NaN or inf."""
    arr = np.asarray(value)
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise FloatingPointError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")


def print_list(stream=None) -> None:
    """One line per registered experiment: its name and summary."""
    stream = sys.stdout if stream is None else stream
    width = max((len(n) for n in REGISTRY), default=0)
    for name, exp in sorted(REGISTRY.items()):
        print(f"{name:<{width}}  {exp.summary}", file=stream)


def load_policy_spec(kind: str, path: str, env_id: str = ""):
    """:func:`jmbrl.loop.stored.load_stored_policy` with its errors as CLI errors (exit 2)."""
    from jmbrl.loop.stored import load_stored_policy

    try:
        return load_stored_policy(kind, path, env_id)
    except (FileNotFoundError, ValueError) as err:
        # the library names its argument env_id; on the command line that is --env
        message = str(err)
        for library, cli in (
            ("leave env_id empty", "drop --env"),
            ("env_id=", "--env "),
            ("pass env_id", "pass --env"),
        ):
            message = message.replace(library, cli)
        raise ConfigError(message) from None
