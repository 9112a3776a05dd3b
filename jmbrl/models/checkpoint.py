"""Checkpoints of a model: its constructor config, its variables and any extra pytrees
(whitening statistics), written atomically with ``flax.serialization`` (msgpack).

Layout of ``path`` (a directory)::

    model.json      {"class": "SNGP", "config": {...}, "input_dim": ..., "extra_types": {...}}
    state.msgpack   {"variables": ..., "extra": {...}, "meta": <model.json as text>}

``load`` rebuilds the module from ``model.json``, initialises a template of the right
structure and checks every array's shape against it, so a checkpoint of another shape (or a
missing file) fails with a message naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.models.sngp import SNGP, MLPRegressor, NeuralLinear
from jmbrl.models.transforms import Whitening
from jmbrl.utils.io import atomic_write_bytes, atomic_write_json

__all__ = ["load", "load_kind", "read_info", "save"]

MODEL_CLASSES = {cls.__name__: cls for cls in (SNGP, NeuralLinear, MLPRegressor)}
_CONFIG_FIELDS = {"parent", "name"}


def _module_config(model: nn.Module) -> dict:
    config = {}
    for f in dataclasses.fields(model):
        if f.name in _CONFIG_FIELDS:
            continue
        value = getattr(model, f.name)
        config[f.name] = list(value) if isinstance(value, tuple) else value
    return config


def save(
    path,
    model: nn.Module,
    variables: Any,
    extra: dict[str, Any] | None = None,
    input_dim: int | None = None,
    info: dict[str, Any] | None = None,
) -> Path:
    """Save ``model``'s config, ``variables`` and ``extra`` pytrees (e.g. whitenings).

    Args:
        path: a directory (created).
        input_dim: the model's input dimension (needed to rebuild the template on load).
        info: JSON-serialisable facts about what the model is for (e.g. ``kind``,
            ``env_id``, ``angle_dims``); :func:`read_info` returns it.
    """
    name = type(model).__name__
    if name not in MODEL_CLASSES:
        raise TypeError(f"cannot checkpoint {name}; known models: {', '.join(MODEL_CLASSES)}")
    if input_dim is None:
        raise ValueError("save needs input_dim (the width of the model's inputs)")
    path = Path(path)
    extra = dict(extra or {})
    state = {
        "variables": jax.tree.map(np.asarray, variables),
        "extra": {
            k: jax.tree.map(np.asarray, dict(v._asdict()) if hasattr(v, "_asdict") else v)
            for k, v in extra.items()
        },
    }
    meta = {
        "class": name,
        "config": _module_config(model),
        "input_dim": int(input_dim),
        "extra_types": {k: type(v).__name__ for k, v in extra.items()},
        "info": dict(info or {}),
    }
    # The metadata also travels inside state.msgpack (as JSON text) and that copy is the one
    # ``load`` trusts: a single atomic file holds arrays and config together, so a crash
    # between the two writes can never pair new arrays with an old config.
    state["meta"] = json.dumps(meta)
    atomic_write_bytes(path / "state.msgpack", flax.serialization.msgpack_serialize(state))
    atomic_write_json(path / "model.json", meta)
    return path


def _check_shapes(template, loaded, where: str = "") -> None:
    if isinstance(template, dict):
        if not isinstance(loaded, dict) or set(template) != set(loaded):
            got = sorted(loaded) if isinstance(loaded, dict) else type(loaded).__name__
            raise ValueError(
                f"checkpoint structure mismatch at {where or '/'}: expected keys "
                f"{sorted(template)}, got {got}"
            )
        for k in template:
            _check_shapes(template[k], loaded[k], f"{where}/{k}")
        return
    t_shape, l_shape = tuple(template.shape), np.shape(loaded)
    if t_shape != l_shape:
        raise ValueError(
            f"checkpoint shape mismatch at {where}: the model expects {t_shape}, "
            f"the file holds {l_shape}"
        )


def _read_state(path: Path) -> tuple[dict, dict]:
    """``(state, meta)`` of a checkpoint, reading ``state.msgpack`` once."""
    for name in ("model.json", "state.msgpack"):
        if not (path / name).is_file():
            raise FileNotFoundError(f"no checkpoint at {path}: {name} is missing")
    state = flax.serialization.msgpack_restore((path / "state.msgpack").read_bytes())
    # ``model.json`` is the human-readable copy; the embedded one is authoritative (see save).
    if "meta" in state:
        return state, json.loads(state["meta"])
    return state, json.loads((path / "model.json").read_text())


def read_info(path) -> dict[str, Any]:
    """The ``info`` dict a checkpoint was saved with (``{}`` if none).

    Raises:
        FileNotFoundError: the directory or one of its files is missing.
    """
    return dict(_read_state(Path(path))[1].get("info", {}))


def load(path, expect_class: str | None = None, model: nn.Module | None = None):
    """Load a checkpoint written by :func:`save`.

    Args:
        path: the checkpoint directory.
        expect_class: if given, the model class name the checkpoint must hold.
        model: if given, load the arrays into this module (e.g. one rebuilt from an edited
            config) instead of the saved config; every array's shape is checked against it.

    Returns:
        ``(model, variables, extra)``; whitening entries come back as :class:`Whitening`.

    Raises:
        FileNotFoundError: the directory or one of its files is missing.
        ValueError: wrong model class, or arrays whose shapes differ from the model's.
    """
    path = Path(path)
    state, meta = _read_state(path)
    return _from_state(path, state, meta, expect_class, model)


def _from_state(path: Path, state: dict, meta: dict, expect_class=None, model=None):
    """The ``(model, variables, extra)`` of a read checkpoint (see :func:`load`)."""
    cls_name = meta.get("class")
    if cls_name not in MODEL_CLASSES:
        raise ValueError(f"checkpoint {path} holds unknown model class {cls_name!r}")
    if expect_class is not None and cls_name != expect_class:
        raise ValueError(f"checkpoint {path} holds a {cls_name}, expected a {expect_class}")
    if model is None:
        config = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items()}
        model = MODEL_CLASSES[cls_name](**config)
    elif type(model).__name__ != cls_name:
        raise ValueError(
            f"checkpoint {path} holds a {cls_name}, cannot load it into a {type(model).__name__}"
        )
    template = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, meta["input_dim"])))
    template = flax.serialization.to_state_dict(template)
    _check_shapes(template, state["variables"], "variables")
    variables = jax.tree.map(jnp.asarray, state["variables"])
    extra = {}
    for k, v in state.get("extra", {}).items():
        if meta.get("extra_types", {}).get(k) == "Whitening":
            v = Whitening(**{f: jnp.asarray(v[f]) for f in Whitening._fields})
        extra[k] = v
    return model, variables, extra


def load_kind(path, kind: str, what: str):
    """:func:`load` a checkpoint whose ``info["kind"]`` must be ``kind``.

    Returns ``(model, variables, extra, info)``.

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        ValueError: another kind of checkpoint (``what`` describes the expected one, e.g.
            "the model/ directory written by sngp-dynamics"), or mismatched arrays.
    """
    path = Path(path)
    state, meta = _read_state(path)
    info = dict(meta.get("info", {}))
    if info.get("kind") != kind:
        raise ValueError(
            f"checkpoint {path} is not a {kind} checkpoint (kind {info.get('kind')!r}; "
            f"expected {what})"
        )
    return (*_from_state(path, state, meta), info)
