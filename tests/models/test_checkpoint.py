"""Tests of :mod:`jmbrl.models.checkpoint` (save / load of model, variables and whitenings).

Independent references: the saved objects themselves (bit-for-bit equality of every array
and of the predictions), the planted defects (a deleted file, an edited ``model.json``),
the shapes of a template built from the edited config with ``jax.eval_shape``, and the
directory listing (no temporary files).
"""

from __future__ import annotations

import json

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.models import SNGP, MLPRegressor, NeuralLinear, checkpoint
from jmbrl.models.transforms import Whitening, fit_whitening
from tests.models.common import D_IN, small_inputs
from tests.models.common import small_model as _model


def _trained_like_variables(model, seed=0):
    """Init, then move every parameter away from its init (so a loader that re-initialises
    would be caught) and make a train-mode call so the spectral stats are not the defaults."""
    key = jax.random.key(seed)
    x = small_inputs(seed)
    variables = model.init(key, x)
    leaves, treedef = jax.tree.flatten(variables["params"])
    keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
    leaves = [p + 0.1 * jax.random.normal(k, p.shape, p.dtype) for p, k in zip(leaves, keys)]
    variables = {**variables, "params": jax.tree.unflatten(treedef, leaves)}
    if "spectral_stats" in variables:
        _, upd = model.apply(variables, x, train=True, mutable=["spectral_stats"])
        variables = {**variables, **upd}
    return variables, x


def _whitenings():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.normal(size=(50, D_IN)) @ rng.normal(size=(D_IN, D_IN)))
    b = jnp.asarray(rng.normal(size=(50, 2)) * 3.0 + 1.0)
    return fit_whitening(a, "zca"), fit_whitening(b, "standard")


@pytest.mark.parametrize("cls", [SNGP, NeuralLinear, MLPRegressor])
@pytest.mark.slow
def test_checkpoint_round_trip_is_exact(tmp_path, cls):
    """Reference: the saved model, variables and whitenings; load returns equal config,
    bit-identical arrays and bit-identical predictions, and writes no temporary files."""
    model = _model(cls)
    variables, x = _trained_like_variables(model)
    wx, wy = _whitenings()
    path = tmp_path / "ckpt"
    checkpoint.save(path, model, variables, extra={"x_white": wx, "y_white": wy}, input_dim=D_IN)
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "state.msgpack"]

    model2, variables2, extra = checkpoint.load(path, expect_class=cls.__name__)
    assert type(model2) is cls
    assert model2 == model
    assert jax.tree.structure(variables2) == jax.tree.structure(variables)
    for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(variables2), strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for got, want in zip(model2.apply(variables2, x), model.apply(variables, x), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert sorted(extra) == ["x_white", "y_white"]
    for name, want in (("x_white", wx), ("y_white", wy)):
        assert isinstance(extra[name], Whitening)
        for f in Whitening._fields:
            np.testing.assert_array_equal(
                np.asarray(getattr(extra[name], f)), np.asarray(getattr(want, f))
            )
    # Overwriting in place leaves the same two files and the new content.
    variables3, _ = _trained_like_variables(model, seed=5)
    checkpoint.save(path, model, variables3, input_dim=D_IN)
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "state.msgpack"]
    _, variables4, extra4 = checkpoint.load(path)
    assert extra4 == {}
    for a, b in zip(jax.tree.leaves(variables3), jax.tree.leaves(variables4), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_load_missing_directory_or_file_names_it(tmp_path):
    """Reference: the file deleted by the test is the one the error names."""
    with pytest.raises(FileNotFoundError, match="model.json is missing"):
        checkpoint.load(tmp_path / "does-not-exist")
    model = _model(MLPRegressor)
    variables, _ = _trained_like_variables(model)
    path = checkpoint.save(tmp_path / "ckpt", model, variables, input_dim=D_IN)
    (path / "state.msgpack").unlink()
    with pytest.raises(FileNotFoundError, match="state.msgpack is missing"):
        checkpoint.load(path)


@pytest.mark.slow
def test_load_wrong_class_and_save_errors(tmp_path):
    """Reference: the class written by the test; a mismatch is a ValueError naming both."""
    model = _model(MLPRegressor)
    variables, _ = _trained_like_variables(model)
    path = checkpoint.save(tmp_path / "ckpt", model, variables, input_dim=D_IN)
    with pytest.raises(ValueError, match="holds a MLPRegressor, expected a SNGP"):
        checkpoint.load(path, expect_class="SNGP")
    with pytest.raises(ValueError, match="input_dim"):
        checkpoint.save(tmp_path / "other", model, variables)


def _flat_shapes(model):
    """The array shapes of ``model``'s variables by path, via jax.eval_shape (no values)."""
    tree = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, D_IN)))
    flat = jax.tree_util.tree_flatten_with_path(flax.serialization.to_state_dict(tree))[0]
    return {"/".join(str(k.key) for k in p): leaf.shape for p, leaf in flat}


@pytest.mark.slow
def test_load_into_model_of_other_shape_names_the_array(tmp_path):
    """Reference: jax.eval_shape templates of the saved and the edited config (num_features
    32 -> 48); the ValueError names one of the arrays whose shapes differ, and both shapes."""
    model = _model(SNGP)
    variables, _ = _trained_like_variables(model)
    path = checkpoint.save(tmp_path / "ckpt", model, variables, input_dim=D_IN)
    meta = json.loads((path / "model.json").read_text())
    saved = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items()}
    edited = SNGP(**{**saved, "num_features": 48})
    want = _flat_shapes(edited)
    have = _flat_shapes(SNGP(**saved))
    differing = {k for k in want if want[k] != have.get(k)}
    assert differing
    with pytest.raises(ValueError, match="shape mismatch") as err:
        checkpoint.load(path, model=edited)
    msg = str(err.value)
    named = [p for p in differing if p in msg]
    assert named, (msg, differing)
    leaf = named[0]
    assert f"expects {tuple(want[leaf])}, the file holds {tuple(have[leaf])}" in msg, msg


@pytest.mark.slow
def test_load_extra_layer_is_a_structure_error(tmp_path):
    """Reference: the layers added to the saved config's hidden by the test; the ValueError
    names where the structures differ and the missing layer."""
    model = _model(SNGP)
    variables, _ = _trained_like_variables(model)
    path = checkpoint.save(tmp_path / "ckpt", model, variables, input_dim=D_IN)
    deeper = model.clone(hidden=tuple(model.hidden) * 2)
    with pytest.raises(ValueError, match=r"structure mismatch at variables/params/body.*res_3"):
        checkpoint.load(path, model=deeper)


def test_interrupted_file_write_leaves_no_temp_file_and_old_checkpoint(tmp_path, monkeypatch):
    """Reference: the checkpoint saved before the interrupted save, and the directory
    listing: a crash while writing a file leaves neither a temp file nor a changed checkpoint."""
    model = _model(SNGP)
    variables, x = _trained_like_variables(model)
    path = checkpoint.save(tmp_path / "ckpt", model, variables, input_dim=D_IN)
    new_vars, _ = _trained_like_variables(model, seed=3)

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated Ctrl-C during the write")

    monkeypatch.setattr("os.fsync", crash)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save(path, model, new_vars, input_dim=D_IN)
    monkeypatch.undo()
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "state.msgpack"]
    model2, variables2, _ = checkpoint.load(path)
    for got, want in zip(model2.apply(variables2, x), model.apply(variables, x), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_interrupted_save_between_files_keeps_checkpoint_consistent(tmp_path, monkeypatch):
    """Reference: the checkpoint saved before. Overwriting it with a model of another shape
    and crashing after state.msgpack but before model.json is replaced must leave a loadable
    checkpoint (the old one or the new one), not new arrays under the old config."""
    model = _model(SNGP)
    variables, x = _trained_like_variables(model)
    path = checkpoint.save(tmp_path / "ckpt", model, variables, input_dim=D_IN)
    bigger = model.clone(hidden=(*model.hidden, *model.hidden))  # two more layers
    big_vars, _ = _trained_like_variables(bigger)
    real_write_json = checkpoint.atomic_write_json

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated Ctrl-C between the two files")

    monkeypatch.setattr(checkpoint, "atomic_write_json", crash)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save(path, bigger, big_vars, input_dim=D_IN)
    monkeypatch.setattr(checkpoint, "atomic_write_json", real_write_json)
    assert not [p.name for p in path.iterdir() if p.name.endswith(".tmp")]
    model2, variables2, _ = checkpoint.load(path)  # must not raise
    want = model.apply(variables, x) if model2 == model else bigger.apply(big_vars, x)
    for got, w in zip(model2.apply(variables2, x), want, strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(w))
