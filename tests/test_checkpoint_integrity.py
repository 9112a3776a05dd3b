"""Checkpoints that cannot lie: checksums of the model and SAC checkpoints, errors that name
the corrupt file, the controllers .npz check, the environment check of stored SAC policies, and
the permissions and stale temporaries of :func:`jmbrl.utils.io.atomic_write_bytes`.

Independent references: the array bytes the tests flip or rescale in the files (found in the
file by ``bytes.find`` of the array's own ``tobytes()``), ``hashlib.sha256`` of the file or
of the envelope's payload decoded with the ``msgpack`` package, the truncations and random
bytes the tests write, numpy's own error text for the same foreign files, the sizes of the
two environments, ``os.stat`` modes against the umask the test sets with ``os.umask`` (and
the mode ``open()`` gives a file under it), and ``os.utime`` ages of the planted temporaries.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
import stat
import tempfile
import time

import jax
import msgpack
import numpy as np
import pytest

from jmbrl.agents.sac import PARAMS_FILE, SPEC_FILE, SACConfig, init_params, load_policy
from jmbrl.agents.sac import save_policy as save_sac
from jmbrl.envs import make
from jmbrl.loop.stored import load_controllers, load_stored_policy
from jmbrl.models import MLPRegressor, checkpoint
from jmbrl.utils.io import atomic_write_bytes, current_umask, remove_stale_temporaries
from tests.models.common import D_IN, small_inputs, small_model

SAC_CONFIG = SACConfig(hidden_layer_sizes=(8, 8), seed=3)


# ----------------------------------------------------------------------------- helpers
def _model_checkpoint(tmp_path):
    """A small MLPRegressor checkpoint; returns ``(path, variables)``."""
    model = small_model(MLPRegressor)
    variables = model.init(jax.random.key(0), small_inputs())
    path = checkpoint.save(
        tmp_path / "ckpt", model, variables, input_dim=D_IN, info={"kind": "dynamics"}
    )
    return path, variables


def _kernel(variables) -> np.ndarray:
    """The largest parameter array (random values: its bytes occur once in the file)."""
    return max((np.asarray(v) for v in jax.tree.leaves(variables)), key=np.size)


def _replace_once(file, old: bytes, new: bytes) -> None:
    """Replace the one occurrence of ``old`` in ``file`` by ``new`` (same length)."""
    data = file.read_bytes()
    assert len(old) == len(new) and data.count(old) == 1
    file.write_bytes(data.replace(old, new))


def _flip_byte(arr: np.ndarray, index: int = 5) -> bytes:
    raw = bytearray(arr.tobytes())
    raw[index] ^= 0x10
    return bytes(raw)


def _sac_checkpoint(tmp_path, env_id="Pendulum-v0"):
    env = make("Pendulum-v0")
    params = init_params(SAC_CONFIG, 3, 1)
    return save_sac(tmp_path / "policy", params, SAC_CONFIG, env, env_id=env_id), params


# --------------------------------------------------------------------- model checkpoints
@pytest.mark.slow
def test_model_checkpoint_records_the_sha256_of_its_payload(tmp_path):
    """Reference: the envelope decoded with the msgpack package and hashlib of its payload;
    the payload is the bare state (the older format) holding the saved arrays."""
    path, variables = _model_checkpoint(tmp_path)
    envelope = msgpack.unpackb((path / "state.msgpack").read_bytes())
    assert envelope["sha256"] == hashlib.sha256(envelope["payload"]).hexdigest()
    assert _kernel(variables).tobytes() in envelope["payload"]


@pytest.mark.parametrize("defect", ["flip", "rescale", "meta"])
def test_model_checkpoint_with_changed_bytes_is_refused(tmp_path, defect):
    """Reference: the bytes the test changes (one bit of an array, an array times 2, a digit
    of the embedded metadata); load, load_kind and read_info each raise a ValueError that
    names state.msgpack and the checksum mismatch."""
    path, variables = _model_checkpoint(tmp_path)
    file = path / "state.msgpack"
    kernel = _kernel(variables)
    if defect == "flip":
        _replace_once(file, kernel.tobytes(), _flip_byte(kernel))
    elif defect == "rescale":
        _replace_once(file, kernel.tobytes(), (kernel * 2).astype(kernel.dtype).tobytes())
    else:
        _replace_once(file, f'"input_dim": {D_IN}'.encode(), f'"input_dim": {D_IN + 1}'.encode())
    for load in (
        checkpoint.load,
        checkpoint.read_info,
        lambda p: checkpoint.load_kind(p, "dynamics", "a dynamics checkpoint"),
    ):
        with pytest.raises(ValueError, match="corrupt or was modified") as err:
            load(path)
        assert str(file) in str(err.value) and "checksum mismatch" in str(err.value)


@pytest.mark.parametrize("defect", ["truncated", "random", "empty"])
def test_unreadable_model_state_names_the_file(tmp_path, defect):
    """Reference: the truncation / random bytes written by the test; the ValueError names
    the file and says it is corrupt, not only msgpack's own message."""
    path, _ = _model_checkpoint(tmp_path)
    file = path / "state.msgpack"
    data = file.read_bytes()
    bad = {
        "truncated": data[: len(data) // 2],
        "random": np.random.default_rng(0).bytes(len(data)),
        "empty": b"",
    }[defect]
    file.write_bytes(bad)
    with pytest.raises(ValueError) as err:
        checkpoint.load(path)
    msg = str(err.value)
    assert str(file) in msg and ("corrupt" in msg or "not a jmbrl model checkpoint" in msg), msg


def test_model_checkpoint_of_the_older_format_still_loads(tmp_path):
    """Reference: the saved arrays; a state.msgpack that is the bare payload (how checkpoints
    were written before checksums) loads, unverified, with the same arrays."""
    path, variables = _model_checkpoint(tmp_path)
    file = path / "state.msgpack"
    file.write_bytes(msgpack.unpackb(file.read_bytes())["payload"])
    _, loaded, _ = checkpoint.load(path)
    for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_model_shape_mismatch_names_the_file(tmp_path):
    """Reference: a model with wider hidden layers than the saved one."""
    path, _ = _model_checkpoint(tmp_path)
    wider = small_model(MLPRegressor).clone(hidden=(24, 24))
    with pytest.raises(ValueError, match="shape mismatch") as err:
        checkpoint.load(path, model=wider)
    assert str(path / "state.msgpack") in str(err.value)


# ----------------------------------------------------------------------- SAC checkpoints
def test_sac_policy_json_records_the_sha256_of_the_params(tmp_path):
    """Reference: hashlib of params.msgpack as written."""
    path, _ = _sac_checkpoint(tmp_path)
    spec = json.loads((path / SPEC_FILE).read_text())
    assert spec["params_sha256"] == hashlib.sha256((path / PARAMS_FILE).read_bytes()).hexdigest()


@pytest.mark.parametrize("defect", ["flip", "rescale"])
def test_sac_params_with_changed_bytes_are_refused(tmp_path, defect):
    """Reference: the bytes of a parameter array changed by the test (still a valid msgpack
    of the right shapes, so only the checksum can tell)."""
    path, params = _sac_checkpoint(tmp_path)
    kernel = _kernel(params)
    new = _flip_byte(kernel) if defect == "flip" else (kernel * 2).astype(kernel.dtype).tobytes()
    _replace_once(path / PARAMS_FILE, kernel.tobytes(), new)
    with pytest.raises(ValueError, match="corrupt or was modified") as err:
        load_policy(path)
    assert str(path / PARAMS_FILE) in str(err.value) and "checksum mismatch" in str(err.value)


@pytest.mark.parametrize("defect", ["truncated", "random"])
def test_unreadable_sac_params_name_the_file(tmp_path, defect):
    """Reference: the truncation / random bytes written by the test."""
    path, _ = _sac_checkpoint(tmp_path)
    file = path / PARAMS_FILE
    data = file.read_bytes()
    rng = np.random.default_rng(1)
    bad = data[: len(data) // 2] if defect == "truncated" else rng.bytes(len(data))
    file.write_bytes(bad)
    with pytest.raises(ValueError, match="corrupt or was modified") as err:
        load_policy(path)
    assert str(file) in str(err.value)


def test_sac_checkpoint_without_checksum_loads_unverified(tmp_path):
    """Reference: the saved params; a policy.json without params_sha256 (older format) loads
    them unchanged."""
    path, params = _sac_checkpoint(tmp_path)
    spec = json.loads((path / SPEC_FILE).read_text())
    del spec["params_sha256"]
    (path / SPEC_FILE).write_text(json.dumps(spec))
    _, loaded, _ = load_policy(path)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_malformed_sac_spec_names_the_file(tmp_path):
    """Reference: the key the test deletes from policy.json."""
    path, _ = _sac_checkpoint(tmp_path)
    spec = json.loads((path / SPEC_FILE).read_text())
    del spec["observation_size"]
    (path / SPEC_FILE).write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="observation_size") as err:
        load_policy(path)
    assert str(path / SPEC_FILE) in str(err.value)


# -------------------------------------------------------------------- stored policies
def _write_foreign(tmp_path, kind):
    file = tmp_path / f"controllers-{kind}.npz"
    if kind == "pickle":
        file.write_bytes(pickle.dumps({"K": [1, 2, 3]}))
    else:
        file.write_text("K = 1, 2, 3\n")
    return file


@pytest.mark.parametrize("kind", ["pickle", "text"])
def test_foreign_controllers_file_is_named_without_allow_pickle_advice(tmp_path, kind):
    """Reference: numpy's own message for the same file, which suggests allow_pickle."""
    file = _write_foreign(tmp_path, kind)
    with pytest.raises(ValueError, match="allow_pickle"):
        np.load(file, allow_pickle=False)
    with pytest.raises(ValueError, match="not a controllers .npz written by i2c-pendulum") as e:
        load_controllers(file)
    assert str(file) in str(e.value) and "allow_pickle" not in str(e.value)


def test_object_arrays_in_controllers_file_are_refused_without_allow_pickle_advice(tmp_path):
    """Reference: an .npz of an object array saved by the test."""
    file = tmp_path / "controllers.npz"
    np.savez(file, K=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickled") as err:
        load_controllers(file)
    assert str(file) in str(err.value) and "allow_pickle" not in str(err.value)


def test_stored_sac_policy_on_another_env_is_refused(tmp_path):
    """Reference: the env ids the test records and passes, and the two envs' sizes."""
    path, _ = _sac_checkpoint(tmp_path)
    with pytest.raises(ValueError, match="trained on Pendulum-v0, not Qube-100-v0") as err:
        load_stored_policy("sac", str(path), "Qube-100-v0")
    assert str(path) in str(err.value)
    assert load_stored_policy("sac", str(path), "Pendulum-v0").env_id == "Pendulum-v0"
    assert load_stored_policy("sac", str(path)).env_id == "Pendulum-v0"


def test_stored_sac_policy_without_env_id_must_fit_the_env(tmp_path):
    """Reference: the pendulum's sizes (3, 1) and the Qube's, read from the envs."""
    path, _ = _sac_checkpoint(tmp_path, env_id=None)
    qube = make("Qube-100-v0")
    assert (qube.observation_size, qube.action_size) != (3, 1)
    with pytest.raises(ValueError) as err:
        load_stored_policy("sac", str(path), "Qube-100-v0")
    msg = str(err.value)
    assert str(path) in msg and "Qube-100-v0" in msg
    assert f"{(3, 1)}" in msg and f"{(qube.observation_size, qube.action_size)}" in msg
    assert load_stored_policy("sac", str(path), "Pendulum-v0").env_id == "Pendulum-v0"


# --------------------------------------------------------------------- atomic writes
@pytest.fixture
def umask():
    """Set the umask for one test (returns a setter); restores the previous one."""
    previous = os.umask(0o022)
    yield lambda mask: os.umask(mask)
    os.umask(previous)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_new_file_gets_the_mode_open_would_give_it(tmp_path, umask, mask):
    """Reference: the umask set by the test, and the mode of a file made by open() under
    it; the content is the bytes written."""
    umask(mask)
    assert current_umask() == mask
    target = atomic_write_bytes(tmp_path / "out.bin", b"abc")
    with open(tmp_path / "plain.bin", "wb"):
        pass
    mode = stat.S_IMODE(os.stat(target).st_mode)
    assert mode == 0o666 & ~mask == stat.S_IMODE(os.stat(tmp_path / "plain.bin").st_mode)
    assert target.read_bytes() == b"abc"


def test_rewritten_file_gets_the_umask_mode_not_its_old_one(tmp_path, umask):
    """Reference: a 0600 file (what writes before this rule left) made by the test with
    os.chmod, and the umask set by the test."""
    umask(0o022)
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    os.chmod(target, 0o600)
    atomic_write_bytes(target, b"new")
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o644
    assert target.read_bytes() == b"new"


def _planted_tmp(directory, name, age):
    """A temporary file named as atomic_write_bytes names them (mkstemp, same prefix and
    suffix), its mtime ``age`` seconds ago: what a killed write leaves behind."""
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=directory)
    os.close(fd)
    then = time.time() - age
    os.utime(tmp, (then, then))
    return os.path.basename(tmp)


def test_write_removes_old_temporaries_of_its_target_only(tmp_path):
    """Reference: the temporaries the test plants and their ages: the next write of
    ``state.msgpack`` removes its own hour-old one, keeps its own second-old one (a concurrent
    writer's) and the old ones of other names (``state.msgpack.bak``, ``state``)."""
    stale = _planted_tmp(tmp_path, "state.msgpack", 3600)
    young = _planted_tmp(tmp_path, "state.msgpack", 1)
    others = [_planted_tmp(tmp_path, n, 3600) for n in ("state.msgpack.bak", "state")]
    assert (tmp_path / stale).is_file()
    atomic_write_bytes(tmp_path / "state.msgpack", b"x")
    assert not (tmp_path / stale).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["state.msgpack", young, *others])
    assert remove_stale_temporaries(tmp_path / "state.msgpack", older_than=0.0) == [
        tmp_path / young
    ]


def test_interrupted_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    """Reference: the bytes written before the interrupted write, and the listing."""
    target = atomic_write_bytes(tmp_path / "a.json", b"old")

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(target, b"new")
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"] and target.read_bytes() == b"old"


def test_sac_round_trip_still_exact(tmp_path):
    """Reference: the saved params (the checksum must not change the payload)."""
    path, params = _sac_checkpoint(tmp_path)
    _, loaded, spec = load_policy(path, env=make("Pendulum-v0"))
    assert dataclasses.asdict(spec["config"]) == dataclasses.asdict(SAC_CONFIG)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ------------------------------------------------------------- resumable states (write_checked)
def test_a_kill_between_the_payload_and_the_spec_leaves_the_previous_state_loadable(
    tmp_path, monkeypatch
):
    """Reference: hashlib's digest of the bytes written, and the previous pair read back
    unchanged after a write that dies between its payload and its spec (the spec's atomic
    write raises, as a kill there would stop it); the next complete write removes the
    orphaned payload."""
    from jmbrl.utils import io as jio

    spec = {"format": "test-state", "version": 1, "round": 1}
    jio.write_checked(tmp_path, "state.msgpack", b"first", "state.json", spec)
    saved = json.loads((tmp_path / "state.json").read_text())
    assert saved["sha256"] == hashlib.sha256(b"first").hexdigest()

    def killed(path, value):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(jio, "atomic_write_json", killed)
        with pytest.raises(KeyboardInterrupt):
            jio.write_checked(tmp_path, "state.msgpack", b"second", "state.json", spec)
    assert len(list(tmp_path.glob("state.*.msgpack"))) == 2  # the new payload, orphaned
    got, payload, _ = jio.read_checked(tmp_path, "state.json", "test-state", 1, "test state")
    assert payload == b"first" and got["round"] == 1
    jio.write_checked(tmp_path, "state.msgpack", b"third", "state.json", {**spec, "round": 3})
    assert [p.name for p in tmp_path.glob("state.*.msgpack")] == [
        f"state.{hashlib.sha256(b'third').hexdigest()[:16]}.msgpack"
    ]
    got, payload, _ = jio.read_checked(tmp_path, "state.json", "test-state", 1, "test state")
    assert payload == b"third" and got["round"] == 3
    with pytest.raises(ValueError, match="version 1, this code reads version 2"):
        jio.read_checked(tmp_path, "state.json", "test-state", 2, "test state")
    with pytest.raises(ValueError, match="is not a jmbrl other state"):
        jio.read_checked(tmp_path, "state.json", "other", 1, "other state")
    with pytest.raises(FileNotFoundError, match="state.json is missing"):
        jio.read_checked(tmp_path / "nowhere", "state.json", "test-state", 1, "test state")
