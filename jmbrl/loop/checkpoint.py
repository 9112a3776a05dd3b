"""One checkpoint of a :class:`jmbrl.loop.LoopState`, in the project's checked format.

:func:`save_loop_state` writes a directory, each file atomically: ``loop_state.<sha>.msgpack``
(the real data, oldest first, the last plan's controllers, the kept pairs of
``LoopSpec.keep_validated``, the policy's parameters, the root key) and then
``loop_state.json`` (format, version, the iteration, the real steps, the history, the
caller's ``spec`` record and the payload's SHA-256). A kill mid-write leaves
the previous checkpoint readable. :func:`load_loop_state` checks the format, the checksum
and the recorded ``spec`` against the caller's, and rebuilds the state; the loop continued
from it ends as the uninterrupted one (every key is ``fold_in(root, k)``; every fit starts
afresh, so the model's parameters are not stored: ``model_params`` is ``None`` until the next
fit).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.loop.buffer import TransitionBuffer
from jmbrl.loop.collect import Transitions
from jmbrl.loop.loop import LoopState

__all__ = ["LOOP_SPEC_FILE", "is_loop_state", "load_loop_state", "save_loop_state"]

LOOP_STATE_FILE = "loop_state.msgpack"  # written as loop_state.<sha16>.msgpack
LOOP_SPEC_FILE = "loop_state.json"
_FORMAT = "jmbrl-loop-state"
_VERSION = 1
_PLAN_FIELDS = ("K", "k", "cov", "low", "high")


def is_loop_state(path) -> bool:
    """Whether ``path`` holds a :func:`save_loop_state` spec file."""
    return (Path(path) / LOOP_SPEC_FILE).is_file()


def save_loop_state(path, state: LoopState, spec: dict | None = None) -> Path:
    """Write ``state`` to the directory ``path`` (created) with the JSON ``spec`` record
    beside it (e.g. the experiment and its settings; :func:`load_loop_state` compares it).
    Returns the payload's path."""
    from flax import serialization

    from jmbrl.utils.io import to_jsonable, write_checked

    rows = state.buffer.ordered()
    payload: dict[str, Any] = {
        "states": rows.states,
        "actions": rows.actions,
        "next_states": rows.next_states,
        "capacity": np.asarray(state.buffer.capacity),
        "key": np.asarray(jax.random.key_data(state.key)),
    }
    if state.plan is not None:
        payload["plan"] = {f: np.asarray(getattr(state.plan, f)) for f in _PLAN_FIELDS}
    if state.kept is not None:  # LoopSpec.keep_validated
        payload["kept"] = {f: np.asarray(getattr(state.kept.controller, f)) for f in _PLAN_FIELDS}
        payload["kept"]["since"] = np.asarray(state.kept.since)
        if state.kept.catch is not None:
            catch = state.kept.catch._asdict()
            payload["kept_catch"] = {f: np.asarray(v) for f, v in catch.items()}
    if state.policy_params is not None:
        payload["policy"] = serialization.to_state_dict(
            jax.tree.map(np.asarray, state.policy_params)
        )
    record = {
        "format": _FORMAT,
        "version": _VERSION,
        "iteration": int(state.iteration),
        "env_steps": int(state.env_steps),
        "history": to_jsonable(list(state.history)),
        "spec": to_jsonable(spec or {}),
    }
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    data = serialization.msgpack_serialize(payload)
    return write_checked(path, LOOP_STATE_FILE, data, LOOP_SPEC_FILE, record)


def load_loop_state(path, spec: dict | None = None, policy_template: Any = None) -> LoopState:
    """Read a :func:`save_loop_state` directory.

    Args:
        path: the directory.
        spec: the caller's record; when given it must equal the stored one (a resume with
            other settings would not continue the same run).
        policy_template: a pytree of the policy's parameters (e.g. ``learner.init(key)``),
            needed when the state holds a policy.

    Raises:
        FileNotFoundError: no loop state at ``path`` (the message says so).
        ValueError: not a loop state, corrupt (SHA-256), of another spec, or a payload that
            does not fit; each names the file.
    """
    from flax import serialization

    from jmbrl.control import TVLGC
    from jmbrl.utils.io import read_checked, to_jsonable

    record, data, file = read_checked(path, LOOP_SPEC_FILE, _FORMAT, _VERSION, "loop state")
    if spec is not None and record.get("spec") != to_jsonable(spec):
        saved = record.get("spec") or {}
        now = to_jsonable(spec)
        differ = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        raise ValueError(
            f"{Path(path) / LOOP_SPEC_FILE} is the state of a loop with other settings "
            f"(differs in {differ})"
        )
    try:
        raw = serialization.msgpack_restore(data)
        arrays = (jnp.asarray(raw[k]) for k in ("states", "actions", "next_states"))
        rows = Transitions(*arrays, None, None)
        n, m = rows.states.shape[1], rows.actions.shape[1]
        buffer = TransitionBuffer.create(int(raw["capacity"]), n, m, rows.states.dtype)
        buffer = buffer.add(rows)
        plan = None
        if "plan" in raw:
            plan = TVLGC(*(jnp.asarray(raw["plan"][f]) for f in _PLAN_FIELDS))
        kept = None
        if "kept" in raw:
            from jmbrl.control import Catch
            from jmbrl.loop.loop import Kept

            catch = None
            if "kept_catch" in raw:
                catch = Catch(*(jnp.asarray(raw["kept_catch"][f]) for f in Catch._fields))
            kept = Kept(
                TVLGC(*(jnp.asarray(raw["kept"][f]) for f in _PLAN_FIELDS)),
                catch,
                np.asarray(raw["kept"]["since"], np.int64),
            )
        policy = None
        if "policy" in raw:
            if policy_template is None:
                raise ValueError("the state holds a policy: pass policy_template")
            policy = serialization.from_state_dict(policy_template, raw["policy"])
            want = [np.shape(x) for x in jax.tree.leaves(policy_template)]
            if [np.shape(x) for x in jax.tree.leaves(policy)] != want:
                raise ValueError("the policy's parameter shapes differ from the template's")
            policy = jax.tree.map(jnp.asarray, policy)
        key = jax.random.wrap_key_data(jnp.asarray(raw["key"]))
    except Exception as err:  # msgpack / structure errors of many types
        raise ValueError(
            f"{file} is not a readable loop state: {type(err).__name__}: {err}"
        ) from None
    return LoopState(
        int(record["iteration"]),
        buffer,
        int(record["env_steps"]),
        None,
        plan,
        policy,
        tuple(record["history"]),
        key,
        kept,
    )
