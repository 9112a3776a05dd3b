"""``jmbrl.utils.sharded_checkpoint``: orbax checkpoints of sharded state, with jmbrl's checks.

References: the arrays written (a round trip must return them bit for bit), a NumPy
computation of the fingerprint (uint32 arithmetic mod 2^32), the contents of a step on disk
before and after a refused save, and, for sharding, the same arrays on one device (a
subprocess with two forced CPU devices). Across two real processes: ``tests/test_multihost.py``.
"""

from __future__ import annotations

import json
import shutil
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.utils import sharded_checkpoint as sc
from tests.subprocess_script import run_json_script


def numpy_fingerprint(a: np.ndarray) -> int:
    """The module's fingerprint in NumPy: the bytes as 32-bit words (8- and 16-bit values
    widened), weights ``(i * 2654435761 + 0x9E3779B9) | 1``, the sum mod 2^32."""
    a = np.ascontiguousarray(a)
    if a.dtype == np.bool_:
        words = a.reshape(-1).astype(np.uint64)
    elif a.dtype.itemsize in (4, 8):
        words = a.reshape(-1).view(np.uint32).astype(np.uint64)
    else:
        words = a.reshape(-1).view({1: np.uint8, 2: np.uint16}[a.dtype.itemsize]).astype(np.uint64)
    i = np.arange(words.size, dtype=np.uint64)
    weights = ((i * 2654435761 + 0x9E3779B9) % 2**32) | 1
    return int(np.sum((words * weights) % 2**32) % 2**32)


def tree_example(scale: float = 1.0) -> dict:
    rng = np.random.default_rng(0)
    return {
        "x": jnp.asarray(scale * rng.standard_normal((6, 3)), jnp.float32),
        "nested": {
            "count": jnp.arange(5, dtype=jnp.int32),
            "mask": jnp.asarray([True, False, True]),
            "half": jnp.asarray(scale * rng.standard_normal(4), jnp.float16),
        },
        "host": np.linspace(0.0, scale, 7, dtype=np.float32),
    }


def assert_trees_equal(a, b) -> None:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize(
    "array",
    [
        np.arange(12, dtype=np.float32).reshape(3, 4) - 5.5,
        np.array([-3, 0, 7, 2**31 - 1], dtype=np.int32),
        np.array([True, False, False, True]),
        np.array([1.5, -2.25, 1e-3], dtype=np.float16),
        np.array([250, 3, 0], dtype=np.uint8),
        np.zeros((0, 2), np.float32),
    ],
    ids=["float32", "int32", "bool", "float16", "uint8", "empty"],
)
def test_fingerprint_equals_the_numpy_reference(array):
    assert sc.fingerprint({"a": array}) == {"['a']": numpy_fingerprint(array)}
    assert sc.fingerprint({"a": jnp.asarray(array)}) == {"['a']": numpy_fingerprint(array)}


@pytest.mark.x64
def test_fingerprint_of_64_bit_values_equals_the_numpy_reference():
    a = np.array([[1.0, -2.0], [np.pi, 1e300]], dtype=np.float64)
    assert sc.fingerprint([jnp.asarray(a)]) == {"[0]": numpy_fingerprint(a)}


def test_fingerprint_changes_with_any_single_bit_and_with_order():
    """Every one of the 32 x 6 single-bit flips changes the fingerprint (odd weights), and so
    does swapping two values."""
    a = np.arange(6, dtype=np.float32) + 0.5
    base = sc.fingerprint(a)[""]
    words = a.view(np.uint32)
    for i in range(a.size):
        for bit in range(32):
            flipped = words.copy()
            flipped[i] ^= np.uint32(1 << bit)
            assert sc.fingerprint(flipped.view(np.float32))[""] != base, (i, bit)
    assert sc.fingerprint(a[[1, 0, 2, 3, 4, 5]])[""] != base


def test_round_trip_returns_the_arrays_bit_for_bit(tmp_path):
    tree = tree_example()
    step_dir = sc.save(tmp_path / "ckpt", 3, tree, metadata={"seed": 7, "note": "first"})
    assert step_dir == tmp_path / "ckpt" / "3" and step_dir.is_dir()
    restored = sc.load(tmp_path / "ckpt", tree)
    assert restored.step == 3 and restored.metadata == {"seed": 7, "note": "first"}
    assert_trees_equal(restored.tree, tree)
    # a target of ShapeDtypeStructs (no sharding: replicated) reads the same values
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), tree)
    assert_trees_equal(sc.load(tmp_path / "ckpt", abstract).tree, tree)


def test_the_latest_step_is_read_by_default_and_older_ones_are_kept(tmp_path):
    path = tmp_path / "ckpt"
    sc.save(path, 0, tree_example(1.0))
    sc.save(path, 5, tree_example(2.0))
    assert sc.steps(path) == [0, 5]
    assert_trees_equal(sc.load(path, tree_example()).tree, tree_example(2.0))
    assert_trees_equal(sc.load(path, tree_example(), step=0).tree, tree_example(1.0))


def test_an_existing_step_is_never_overwritten(tmp_path):
    path = tmp_path / "ckpt"
    sc.save(path, 0, tree_example(1.0))
    before = sorted((p.relative_to(path), p.read_bytes()) for p in path.rglob("*") if p.is_file())
    with pytest.raises(ValueError, match="step 0 exists; a checkpoint step is never overwritten"):
        sc.save(path, 0, tree_example(2.0))
    after = sorted((p.relative_to(path), p.read_bytes()) for p in path.rglob("*") if p.is_file())
    assert after == before
    assert_trees_equal(sc.load(path, tree_example()).tree, tree_example(1.0))


def test_missing_checkpoints_raise_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="no sharded checkpoint at .*no such directory"):
        sc.load(tmp_path / "nowhere", tree_example())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no complete checkpoint step"):
        sc.load(tmp_path / "empty", tree_example())
    sc.save(tmp_path / "ckpt", 1, tree_example())
    with pytest.raises(FileNotFoundError, match=r"has no step 2 \(steps: \[1\]\)"):
        sc.load(tmp_path / "ckpt", tree_example(), step=2)
    assert sc.steps(tmp_path / "nowhere") == []


def test_an_unfinished_step_is_not_a_step(tmp_path):
    """orbax writes a step under a temporary name and renames it when it is complete: a
    directory left by a killed writer is not listed and not loaded."""
    path = tmp_path / "ckpt"
    sc.save(path, 0, tree_example(1.0))
    shutil.copytree(path / "0", path / "1.orbax-checkpoint-tmp-123")
    assert sc.steps(path) == [0]
    assert sc.load(path, tree_example()).step == 0


def test_a_target_of_another_structure_shape_or_dtype_is_named(tmp_path):
    path = tmp_path / "ckpt"
    sc.save(path, 0, tree_example())
    smaller = tree_example()
    del smaller["nested"]["mask"]
    with pytest.raises(ValueError, match=r"saved but not in the target: \['nested'\]\['mask'\]"):
        sc.load(path, smaller)
    reshaped = {**tree_example(), "x": jnp.zeros((6, 4), jnp.float32)}
    with pytest.raises(ValueError, match=r"\['x'\]: saved float32\[6, 3\], target float32\[6, 4\]"):
        sc.load(path, reshaped)
    retyped = {**tree_example(), "host": np.zeros(7, np.int32)}
    with pytest.raises(ValueError, match=r"\['host'\]: saved float32\[7\], target int32\[7\]"):
        sc.load(path, retyped)


def test_data_that_differs_from_its_fingerprint_is_refused(tmp_path):
    """The arrays of a step swapped for other arrays of the same shapes (as a corrupted or
    mixed-up copy would be): load names the leaves whose fingerprints differ."""
    sc.save(tmp_path / "a", 0, tree_example(1.0))
    other = tree_example(1.0)
    other["x"] = other["x"].at[2, 1].add(1.0)
    sc.save(tmp_path / "b", 0, other)
    shutil.rmtree(tmp_path / "a" / "0" / "state")
    shutil.copytree(tmp_path / "b" / "0" / "state", tmp_path / "a" / "0" / "state")
    with pytest.raises(
        ValueError, match=r"corrupt or was modified \(checksum mismatch\): \['x'\]$"
    ):
        sc.load(tmp_path / "a", tree_example())


def test_a_foreign_or_newer_spec_is_refused(tmp_path):
    sc.save(tmp_path / "ckpt", 0, tree_example())
    spec_file = tmp_path / "ckpt" / "0" / "spec" / "metadata"
    spec = json.loads(spec_file.read_text())
    spec_file.write_text(json.dumps({**spec, "version": sc.VERSION + 1}))
    with pytest.raises(ValueError, match=f"format version {sc.VERSION + 1}, this jmbrl reads"):
        sc.load(tmp_path / "ckpt", tree_example())
    spec_file.write_text(json.dumps({**spec, "format": "something-else"}))
    with pytest.raises(ValueError, match="not a jmbrl-sharded-checkpoint"):
        sc.load(tmp_path / "ckpt", tree_example())


@pytest.mark.parametrize(
    ("step", "tree", "message"),
    [
        (-1, {"a": np.ones(2)}, "step must be an integer >= 0"),
        (1.5, {"a": np.ones(2)}, "step must be an integer >= 0"),
        (0, {"a": "text"}, "a checkpoint leaf must be an array, got str"),
        (0, {}, "nothing to save"),
        (0, {"k": jax.random.key(0)}, "store jax.random.key_data"),
    ],
    ids=["negative step", "float step", "string leaf", "empty tree", "typed key"],
)
def test_bad_saves_raise_value_error(tmp_path, step, tree, message):
    with pytest.raises(ValueError, match=message):
        sc.save(tmp_path / "ckpt", step, tree)
    assert sc.steps(tmp_path / "ckpt") == []


SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from jmbrl.utils import sharded_checkpoint as sc

    mesh = Mesh(np.array(jax.devices()), ("batch",))
    rows, rep = NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())
    x = np.arange(24, dtype=np.float32).reshape(8, 3) / 7.0
    w = np.linspace(-1, 1, 5, dtype=np.float32)
    tree = {"x": jax.device_put(x, rows), "w": jax.device_put(w, rep)}
    path = tempfile.mkdtemp() + "/ckpt"
    sc.save(path, 0, tree)
    same = sc.load(path, tree).tree
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    as_one = sc.load(path, {"x": jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one),
                            "w": jax.ShapeDtypeStruct(w.shape, w.dtype)}).tree
    print(json.dumps({
        "devices": len(jax.devices()),
        "x_shards": len(same["x"].addressable_shards),
        "x_shard_rows": [s.data.shape[0] for s in same["x"].addressable_shards],
        "x_equal": bool(np.array_equal(np.asarray(same["x"]), x)),
        "w_equal": bool(np.array_equal(np.asarray(same["w"]), w)),
        "w_replicated": same["w"].sharding.is_fully_replicated,
        "one_device_equal": bool(np.array_equal(np.asarray(as_one["x"]), x)),
        "one_device_devices": len(as_one["x"].sharding.device_set),
        "fingerprint_sharded": sc.fingerprint(tree["x"])[""],
        "fingerprint_host": sc.fingerprint(x)[""],
    }))
    """
)


@pytest.mark.compiled
def test_a_sharded_array_round_trips_over_two_devices():
    """Reference: the same arrays on the host. Sharded over two CPU devices, an array is
    written shard by shard and read back with its sharding, or onto one device; its
    fingerprint (one reduction over the sharded array) equals the host array's."""
    r = run_json_script(SHARDED_SCRIPT, host_devices=2)
    assert r["devices"] == 2
    assert r["x_shards"] == 2 and r["x_shard_rows"] == [4, 4]
    assert r["x_equal"] and r["w_equal"] and r["w_replicated"]
    assert r["one_device_equal"] and r["one_device_devices"] == 1
    assert r["fingerprint_sharded"] == r["fingerprint_host"]
