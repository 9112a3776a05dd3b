"""Checkpoints of sharded state, written and read by every process: orbax-checkpoint.

The other checkpoints of jmbrl (:mod:`jmbrl.models.checkpoint`, the SAC and DAgger states) are
written by one process with ``flax.serialization``. State that spans processes (the initial
states of an I2C solve sharded over a global mesh, a sharded data set, replicated variables of
a fit) cannot be: no process holds all of it. orbax-checkpoint, the JAX ecosystem's tool for
this, lets every process write its own shards into one checkpoint and read back any sharding
(also another number of processes). This module keeps jmbrl's guarantees around it::

    from jmbrl.utils import sharded_checkpoint as sc

    sc.save("runs/x/ckpt", step, {"x0": x0, "variables": variables}, metadata={"seed": 0})
    restored = sc.load("runs/x/ckpt", target)     # target: arrays or ShapeDtypeStructs
    restored.tree, restored.metadata, restored.step

Every process calls :func:`save` and :func:`load` with the same arguments (in one process
they are plain calls). A relative ``directory`` is taken from the calling process's current
directory (orbax itself takes only absolute paths); on a cluster give an absolute path on the
shared file system, as each process resolves a relative one against its own directory.

* **Atomic, nothing overwritten.** A step is one directory ``<directory>/<step>``; orbax writes
  it under a temporary name and renames it when every process has finished, so a killed run
  leaves no step that looks complete. Saving a step that exists raises ``ValueError`` and
  leaves it as it was; older steps are kept.
* **Checked on load.** Besides orbax's arrays, a step holds ``spec`` (JSON): the format and
  version, each leaf's path, shape, dtype and fingerprint, and the caller's metadata.
  :func:`load` raises ``FileNotFoundError`` for a missing directory or step, and
  ``ValueError`` naming the leaves when the target's structure, shapes or dtypes differ from
  the saved ones, or when a restored leaf's fingerprint differs from the recorded one ("corrupt
  or was modified").
* **The fingerprint** (:func:`fingerprint`) of a leaf is ``sum_i w_i b_i mod 2^32`` over its
  bytes read as 32-bit words ``b_i``, with odd position weights ``w_i``. It is computed by one
  jitted reduction over the global array, so it needs no gather and does not depend on the
  sharding or the number of processes; any change of a single bit changes it (the weight is
  odd). It detects corruption and mix-ups, not tampering (it is not cryptographic).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from jmbrl.utils.io import to_jsonable

__all__ = ["FORMAT", "VERSION", "Restored", "fingerprint", "load", "save", "steps"]

FORMAT = "jmbrl-sharded-checkpoint"
VERSION = 1
_STATE, _SPEC = "state", "spec"

#: the position weights: w_i = (i * _MULTIPLIER + _OFFSET) | 1 (Knuth's multiplicative hash)
_MULTIPLIER, _OFFSET = np.uint32(2654435761), np.uint32(0x9E3779B9)


class Restored(NamedTuple):
    """What :func:`load` returns.

    Attributes:
        tree: the restored pytree, shaped and sharded as the target.
        metadata: the ``metadata`` given to :func:`save` (JSON form).
        step: the step loaded.
    """

    tree: Any
    metadata: Any
    step: int


def _ocp():
    # orbax takes seconds to import: only the callers of this module pay for it
    import orbax.checkpoint as ocp

    return ocp


def _words(x: jax.Array) -> jax.Array:
    """``x`` as a flat ``uint32`` vector of its bytes (8-, 16-bit values widened)."""
    size = jnp.dtype(x.dtype).itemsize
    if x.dtype == jnp.bool_:
        return x.reshape(-1).astype(jnp.uint32)
    if size in (4, 8):  # a 64-bit value becomes two words
        return jax.lax.bitcast_convert_type(x, jnp.uint32).reshape(-1)
    unsigned = {1: jnp.uint8, 2: jnp.uint16}[size]
    return jax.lax.bitcast_convert_type(x, unsigned).reshape(-1).astype(jnp.uint32)


@jax.jit
def _leaf_fingerprint(x: jax.Array) -> jax.Array:
    words = _words(x)
    weights = (jnp.arange(words.shape[0], dtype=jnp.uint32) * _MULTIPLIER + _OFFSET) | 1
    return jnp.sum(words * weights, dtype=jnp.uint32)  # wraps mod 2^32


def _paths(tree: Any) -> list[tuple[str, Any]]:
    return [(jax.tree_util.keystr(k), v) for k, v in jax.tree_util.tree_leaves_with_path(tree)]


def fingerprint(tree: Any) -> dict[str, int]:
    """``{leaf path: fingerprint}`` of every array of ``tree`` (see the module docstring).

    Leaves may be sharded global arrays (every process must call it then) or NumPy arrays.
    """
    out = {}
    for path, leaf in _paths(tree):
        if jax.dtypes.issubdtype(jnp.result_type(leaf), jax.dtypes.prng_key):
            raise ValueError(f"{path}: store jax.random.key_data(key), not a typed PRNG key")
        out[path] = int(np.asarray(jax.device_get(_leaf_fingerprint(leaf))))
    return out


def _absolute(directory: str | os.PathLike) -> Path:
    """``directory`` as an absolute path (orbax refuses relative ones), ``..`` collapsed."""
    return Path(os.path.abspath(os.fspath(directory)))


def _manager(directory: Path, create: bool):
    ocp = _ocp()
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None, create=create, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(os.fspath(directory), options=options)


def steps(directory: str | os.PathLike) -> list[int]:
    """The committed steps of the checkpoint ``directory`` (``[]`` if it does not exist)."""
    path = _absolute(directory)
    if not path.is_dir():
        return []
    manager = _manager(path, create=False)
    try:
        return sorted(int(s) for s in manager.all_steps())
    finally:
        manager.close()


def _as_array(leaf: Any, where: str) -> Any:
    if isinstance(leaf, (jax.Array, np.ndarray)):
        return leaf
    if isinstance(leaf, (int, float, bool, np.generic)):
        return np.asarray(leaf)
    raise ValueError(f"{where}: a checkpoint leaf must be an array, got {type(leaf).__name__}")


def save(directory: str | os.PathLike, step: int, tree: Any, metadata: Any = None) -> Path:
    """Write ``tree`` as step ``step`` of the checkpoint ``directory`` (every process calls it).

    Args:
        directory: the checkpoint's directory (created if needed; a relative path is taken
            from the current directory); steps are subdirectories.
        step: a non-negative integer not yet saved there.
        tree: a pytree of arrays: global ``jax.Array`` s with any sharding (each process
            writes the shards it holds), single-device arrays or NumPy arrays (written by
            process 0).
        metadata: anything JSON can hold (configs, counters), returned by :func:`load`.

    Returns:
        The step's directory ``directory/step`` (absolute).

    Raises:
        ValueError: for a negative or existing step (nothing is overwritten), or a leaf that
            is not an array.
    """
    path = _absolute(directory)
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"{path}: step must be an integer >= 0, got {step!r}")
    tree = jax.tree.map(lambda leaf: _as_array(leaf, os.fspath(path)), tree)
    if not jax.tree.leaves(tree):
        raise ValueError(f"{path}: nothing to save (the tree has no arrays)")
    spec = {
        "format": FORMAT,
        "version": VERSION,
        "step": int(step),
        "processes": jax.process_count(),
        "leaves": {
            p: {"shape": list(np.shape(leaf)), "dtype": str(jnp.result_type(leaf))}
            for p, leaf in _paths(tree)
        },
        "fingerprints": fingerprint(tree),
        "metadata": to_jsonable(metadata),
    }
    ocp = _ocp()
    manager = _manager(path, create=True)
    try:
        if int(step) in manager.all_steps():
            raise ValueError(
                f"{path}: step {int(step)} exists; a checkpoint step is never overwritten "
                "(save under a new step)"
            )
        manager.save(
            int(step),
            args=ocp.args.Composite(
                **{_STATE: ocp.args.StandardSave(tree), _SPEC: ocp.args.JsonSave(spec)}
            ),
        )
        manager.wait_until_finished()
    finally:
        manager.close()
    return path / str(int(step))


def _replicated_default():
    from jmbrl.utils.distributed import global_mesh

    return NamedSharding(global_mesh(), P())


def _abstract(leaf: Any) -> jax.ShapeDtypeStruct:
    """The restore target of one leaf: its shape, dtype and sharding (replicated over every
    device of every process when it names none)."""
    if isinstance(leaf, jax.ShapeDtypeStruct):
        sharding = leaf.sharding if leaf.sharding is not None else _replicated_default()
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)
    if isinstance(leaf, jax.Array):
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=leaf.sharding)
    leaf = np.asarray(leaf)
    return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=_replicated_default())


def _read_spec(manager, path: Path, step: int) -> dict:
    ocp = _ocp()
    try:
        spec = manager.restore(step, args=ocp.args.Composite(**{_SPEC: ocp.args.JsonRestore()}))
    except Exception as exc:  # orbax raises several types for a missing or unreadable item
        raise ValueError(f"{path / str(step)}: no readable {_SPEC!r} item ({exc})") from exc
    spec = spec[_SPEC]
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise ValueError(f"{path / str(step)}: not a {FORMAT} (its spec says {spec!r:.200})")
    if spec.get("version") != VERSION:
        raise ValueError(
            f"{path / str(step)}: format version {spec.get('version')!r}, this jmbrl reads "
            f"version {VERSION}"
        )
    return spec


def _check_target(spec: dict, abstract: Any, where: Path) -> None:
    saved = spec["leaves"]
    wanted = {p: leaf for p, leaf in _paths(abstract)}
    problems = []
    missing, extra = sorted(set(saved) - set(wanted)), sorted(set(wanted) - set(saved))
    if missing:
        problems.append(f"saved but not in the target: {', '.join(missing)}")
    if extra:
        problems.append(f"in the target but not saved: {', '.join(extra)}")
    for p in sorted(set(saved) & set(wanted)):
        shape, dtype = tuple(saved[p]["shape"]), saved[p]["dtype"]
        leaf = wanted[p]
        if tuple(leaf.shape) != shape or str(leaf.dtype) != dtype:
            problems.append(
                f"{p}: saved {dtype}{list(shape)}, target {leaf.dtype}{list(leaf.shape)}"
            )
    if problems:
        raise ValueError(
            f"{where}: the checkpoint does not match the target: " + "; ".join(problems)
        )


def load(directory: str | os.PathLike, target: Any, step: int | None = None) -> Restored:
    """Read a step of the checkpoint ``directory`` into the shape of ``target``.

    Args:
        directory: the checkpoint's directory (a relative path is taken from the current
            directory).
        target: a pytree like the saved one whose leaves are arrays (their shardings are
            used) or ``jax.ShapeDtypeStruct`` s (with a sharding, or none: replicated).
        step: the step to read (default: the latest).

    Returns:
        :class:`Restored` ``(tree, metadata, step)``.

    Raises:
        FileNotFoundError: no such directory, no committed step in it, or no such step.
        ValueError: another format or version, a target whose structure, shapes or dtypes
            differ from the saved tree (the leaves are named), or a fingerprint mismatch.
    """
    path = _absolute(directory)
    if not path.is_dir():
        raise FileNotFoundError(f"no sharded checkpoint at {path} (no such directory)")
    manager = _manager(path, create=False)
    try:
        available = sorted(int(s) for s in manager.all_steps())
        if not available:
            raise FileNotFoundError(f"{path} holds no complete checkpoint step")
        step = available[-1] if step is None else int(step)
        if step not in available:
            raise FileNotFoundError(f"{path} has no step {step} (steps: {available})")
        spec = _read_spec(manager, path, step)
        abstract = jax.tree.map(_abstract, target)
        _check_target(spec, abstract, path / str(step))
        ocp = _ocp()
        restored = manager.restore(
            step, args=ocp.args.Composite(**{_STATE: ocp.args.StandardRestore(abstract)})
        )[_STATE]
    finally:
        manager.close()
    got = fingerprint(restored)
    bad = sorted(p for p, value in got.items() if spec["fingerprints"].get(p) != value)
    if bad:
        raise ValueError(
            f"{path / str(step)} is corrupt or was modified (checksum mismatch): {', '.join(bad)}"
        )
    return Restored(restored, spec.get("metadata"), step)
