"""Checkpoints of a model: its constructor config, its variables and any extra pytrees
(whitening statistics), written atomically with ``flax.serialization`` (msgpack).

Layout of ``path`` (a directory)::

    model.json      {"class": "SNGP", "config": {...}, "input_dim": ..., "extra_types": {...}}
    state.msgpack   {"format": "jmbrl-model-checkpoint", "sha256": <hex>, "payload": <bytes>}
                    payload: msgpack of {"variables": ..., "extra": {...}, "meta": <model.json>}

``load`` rebuilds the module from the metadata, initialises a template of the right
structure and checks every array's shape against it, so a checkpoint of another shape (or a
missing file) fails with a message naming what is wrong.

Integrity: ``state.msgpack`` is an envelope holding the SHA-256 of its payload, checked before
the payload is decoded, so a flipped or rescaled byte of an array (or of the embedded
metadata) raises ``ValueError`` ("corrupt or was modified (checksum mismatch)") instead of
loading silently. A truncated or foreign file raises ``ValueError`` naming the file too.
``model.json`` is the human-readable copy and is not checked (the embedded metadata is the
one used). Older checkpoints, whose ``state.msgpack`` is the bare payload with no checksum,
still load, unverified: there is nothing to check them against.

Why ``flax.serialization`` and a file layout of our own rather than orbax-checkpoint: every
checkpoint here is written by one process. ``flax.serialization`` is flax's own format for
exactly that case, one file with a checksum, read without a layout of directories and
background writers. Checkpoints of sharded state written across processes are the case for
orbax: :mod:`jmbrl.utils.sharded_checkpoint`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.models.sngp import SNGP, MLPRegressor, NeuralLinear
from jmbrl.models.transforms import Whitening
from jmbrl.utils.io import atomic_write_bytes, atomic_write_json, checksum_mismatch, sha256_hex

__all__ = ["Checkpoint", "KindCheckpoint", "load", "load_kind", "read_info", "save"]

MODEL_CLASSES = {cls.__name__: cls for cls in (SNGP, NeuralLinear, MLPRegressor)}
_CONFIG_FIELDS = {"parent", "name"}
STATE_FILE = "state.msgpack"
META_FILE = "model.json"
_ENVELOPE_FORMAT = "jmbrl-model-checkpoint"


class Checkpoint(NamedTuple):
    """What :func:`load` returns; unpacks as ``model, variables, extra``.

    Attributes:
        model: the rebuilt module (or the one passed to :func:`load`).
        variables: its variables (a pytree of ``jax.Array``).
        extra: the extra pytrees saved with it, by name (whitenings as :class:`Whitening`).
    """

    model: nn.Module
    variables: Any
    extra: dict


class KindCheckpoint(NamedTuple):
    """What :func:`load_kind` returns; unpacks as ``model, variables, extra, info``: the
    fields of :class:`Checkpoint` and ``info``, the metadata dict recorded by :func:`save`
    (its ``kind`` checked)."""

    model: nn.Module
    variables: Any
    extra: dict
    info: dict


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
    atomic_write_bytes(path / STATE_FILE, _envelope(flax.serialization.msgpack_serialize(state)))
    atomic_write_json(path / META_FILE, meta)
    return path


def _envelope(payload: bytes) -> bytes:
    """``payload`` wrapped with its SHA-256.

    The checksum lives inside state.msgpack, next to the bytes it covers, rather than in
    model.json or a third file: the one atomic replace of state.msgpack then writes arrays,
    metadata and checksum together, so no crash can pair a checksum with other bytes (which
    would make a sound checkpoint look corrupt, or hide a corrupt one). Hashing the
    serialised payload bytes, not re-serialised arrays, needs no canonical encoding.
    """
    return flax.serialization.msgpack_serialize(
        {"format": _ENVELOPE_FORMAT, "sha256": sha256_hex(payload), "payload": payload}
    )


def _unpack(file: Path, data: bytes, what: str) -> Any:
    """msgpack-decode ``data`` read from ``file``; a ValueError naming the file if it is not."""
    try:
        return flax.serialization.msgpack_restore(data)
    except Exception as err:  # msgpack raises ValueError, ExtraData, TypeError, ...
        raise ValueError(
            f"{file} is corrupt: its {what} is not valid msgpack ({len(data)} bytes; "
            f"truncated or overwritten?): {type(err).__name__}: {err}"
        ) from None


def _payload(file: Path, data: bytes) -> Any:
    """The state in the bytes of a state.msgpack: the envelope's payload, checked against its
    SHA-256, or (older format, unverified) the bare state."""
    outer = _unpack(file, data, "content")
    if not isinstance(outer, dict):
        raise ValueError(
            f"{file} is not a jmbrl model checkpoint (it holds a {type(outer).__name__}, "
            "not a msgpack map)"
        )
    if "payload" not in outer and "variables" in outer:
        return outer  # written before checksums: accepted unverified (see module doc)
    payload, recorded = outer.get("payload"), outer.get("sha256")
    if (
        outer.get("format") != _ENVELOPE_FORMAT
        or not isinstance(payload, bytes)
        or not isinstance(recorded, str)
    ):
        raise ValueError(
            f"{file} is not a jmbrl model checkpoint or is corrupt (keys {sorted(outer)}; "
            f"expected format {_ENVELOPE_FORMAT!r} with sha256 and payload)"
        )
    mismatch = checksum_mismatch(payload, recorded, "its envelope")
    if mismatch:
        raise ValueError(f"{file} {mismatch}")
    return _unpack(file, payload, "payload")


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
    """``(state, meta)`` of a checkpoint, reading ``state.msgpack`` once.

    Raises:
        FileNotFoundError: a missing file.
        ValueError: a file that is corrupt (checksum mismatch, not msgpack, not JSON) or holds
            no model checkpoint, naming the file.
    """
    for name in (META_FILE, STATE_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(f"no checkpoint at {path}: {name} is missing")
    file = path / STATE_FILE
    state = _payload(file, file.read_bytes())
    if not isinstance(state, dict) or not isinstance(state.get("variables"), dict):
        got = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{file} holds no model variables (got {got}); not a model checkpoint")
    # ``model.json`` is the human-readable copy; the embedded one is authoritative (see save).
    if "meta" in state:
        meta = _parse_meta(file, state["meta"], "its embedded metadata")
    else:
        meta = _parse_meta(path / META_FILE, (path / META_FILE).read_bytes(), "it")
    return state, meta


def _parse_meta(file: Path, text: Any, what: str) -> dict:
    """The metadata dict decoded from ``text``; a ValueError naming ``file`` if malformed."""
    try:
        meta = json.loads(text)
    except (TypeError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError
        raise ValueError(f"{file} is corrupt: {what} is not valid JSON: {err}") from None
    if (
        not isinstance(meta, dict)
        or not isinstance(meta.get("config"), dict)
        or not isinstance(meta.get("input_dim"), int)
    ):
        raise ValueError(
            f"{file} is corrupt: {what} lacks the model's config or input_dim (got {text[:200]!r})"
        )
    return meta


def read_info(path) -> dict[str, Any]:
    """The ``info`` dict a checkpoint was saved with (``{}`` if none).

    Raises:
        FileNotFoundError: the directory or one of its files is missing.
        ValueError: a corrupt checkpoint (see :func:`load`).
    """
    return dict(_read_state(Path(path))[1].get("info", {}))


def load(path, expect_class: str | None = None, model: nn.Module | None = None) -> Checkpoint:
    """Load a checkpoint written by :func:`save`.

    Args:
        path: the checkpoint directory.
        expect_class: if given, the model class name the checkpoint must hold.
        model: if given, load the arrays into this module (e.g. one rebuilt from an edited
            config) instead of the saved config; every array's shape is checked against it.

    Returns:
        :class:`Checkpoint` ``(model, variables, extra)``; whitening entries come back as
        :class:`Whitening`.

    Raises:
        FileNotFoundError: the directory or one of its files is missing.
        ValueError: wrong model class, arrays whose shapes differ from the model's, or a
            corrupt file (checksum mismatch, truncated, not msgpack), naming the file.
    """
    path = Path(path)
    state, meta = _read_state(path)
    return _from_state(path, state, meta, expect_class, model)


def _from_state(path: Path, state: dict, meta: dict, expect_class=None, model=None) -> Checkpoint:
    """The :class:`Checkpoint` of a read checkpoint (see :func:`load`)."""
    cls_name = meta.get("class")
    if cls_name not in MODEL_CLASSES:
        raise ValueError(f"checkpoint {path} holds unknown model class {cls_name!r}")
    if expect_class is not None and cls_name != expect_class:
        raise ValueError(f"checkpoint {path} holds a {cls_name}, expected a {expect_class}")
    if model is None:
        config = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items()}
        try:
            model = MODEL_CLASSES[cls_name](**config)
        except TypeError as err:  # unknown or missing constructor arguments
            raise ValueError(f"checkpoint {path}: cannot rebuild its {cls_name}: {err}") from None
    elif type(model).__name__ != cls_name:
        raise ValueError(
            f"checkpoint {path} holds a {cls_name}, cannot load it into a {type(model).__name__}"
        )
    template = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, meta["input_dim"])))
    template = flax.serialization.to_state_dict(template)
    try:
        _check_shapes(template, state["variables"], "variables")
    except ValueError as err:
        raise ValueError(f"{path / STATE_FILE}: {err}") from None
    variables = jax.tree.map(jnp.asarray, state["variables"])
    extra = {}
    for k, v in state.get("extra", {}).items():
        if meta.get("extra_types", {}).get(k) == "Whitening":
            missing = [f for f in Whitening._fields if not isinstance(v, dict) or f not in v]
            if missing:
                raise ValueError(f"{path / STATE_FILE}: whitening {k!r} lacks {missing}")
            v = Whitening(**{f: jnp.asarray(v[f]) for f in Whitening._fields})
        extra[k] = v
    return Checkpoint(model, variables, extra)


def load_kind(path, kind: str, what: str) -> KindCheckpoint:
    """:func:`load` a checkpoint whose ``info["kind"]`` must be ``kind``.

    Returns :class:`KindCheckpoint` ``(model, variables, extra, info)``.

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        ValueError: another kind of checkpoint (``what`` describes the expected one, e.g.
            "the model/ directory written by sngp-dynamics"), mismatched arrays or a corrupt
            file.
    """
    path = Path(path)
    state, meta = _read_state(path)
    info = dict(meta.get("info", {}))
    if info.get("kind") != kind:
        raise ValueError(
            f"checkpoint {path} is not a {kind} checkpoint (kind {info.get('kind')!r}; "
            f"expected {what})"
        )
    return KindCheckpoint(*_from_state(path, state, meta), info)
