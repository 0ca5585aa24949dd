"""Checkpoints: round trip, atomic writes, and files that are not checkpoints."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.checkpoint import load_checkpoint, save_checkpoint


def _tree():
    return {"z": jnp.arange(3.0), "state": (jnp.ones((2, 2)), jnp.zeros((), jnp.int32))}


def test_round_trip_keeps_leaves_and_meta(tmp_path):
    path = tmp_path / "checkpoint.npz"
    save_checkpoint(path, _tree(), {"step": 4, "curves": [{"a": 1.5}]})
    tree, meta = load_checkpoint(path, _tree())
    assert meta == {"step": 4, "curves": [{"a": 1.5}]}
    np.testing.assert_array_equal(tree["z"], [0.0, 1.0, 2.0])
    assert tree["state"][1].dtype == jnp.int32
    assert not (tmp_path / "checkpoint.tmp").exists()


def test_a_truncated_checkpoint_is_named_not_a_zip_error(tmp_path):
    path = tmp_path / "checkpoint.npz"
    save_checkpoint(path, _tree(), {"step": 1})
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"checkpoint.npz: not a checkpoint \(.npz\)"):
        load_checkpoint(path, _tree())


@pytest.mark.parametrize("content, message", [
    (b"garbage\x00\x01", r"not a checkpoint \(.npz\)$"),
    (None, "not a jaxslide checkpoint"),
])
def test_other_files_are_refused_without_numpys_pickle_advice(tmp_path, content, message):
    path = tmp_path / "checkpoint.npz"
    if content is None:
        np.savez(path, weights=np.zeros(3))
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as e:
        load_checkpoint(path, _tree())
    assert "pickle" not in str(e.value)


def test_leaf_count_mismatch_names_both_counts(tmp_path):
    path = tmp_path / "checkpoint.npz"
    save_checkpoint(path, _tree(), {"step": 1})
    with pytest.raises(ValueError, match="holds 3 arrays, this run expects 1"):
        load_checkpoint(path, jnp.zeros(2))
