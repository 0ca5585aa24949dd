"""Checkpoints of training and tuning runs: a pytree's leaves in one ``.npz`` plus a JSON
``meta`` entry, written atomically (a crash mid-write leaves the previous checkpoint); and
the same atomic write for a run's text results (:func:`write_text_atomic`)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.validate import read_npz


def save_checkpoint(path: Path, tree, meta: dict) -> None:
    """Write the leaves of ``tree`` (in tree order) and ``meta`` (JSON) to ``path``."""
    path = Path(path)
    leaves = jax.tree_util.tree_leaves(tree)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)),
                 **{f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})
    tmp.replace(path)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename,
    so that an interrupted write leaves the previous file (or none), never a truncated one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def load_checkpoint(path: Path, template, *, numpy: bool = False, check_meta=None):
    """(tree shaped like ``template``, meta). A file that is not a checkpoint (not an .npz,
    truncated, without the meta entry or the leaves) or whose leaf count does not match
    raises ValueError naming the file. Only ``template``'s structure is used, not its
    leaves' shapes.

    numpy: the leaves as the NumPy arrays stored, dtypes kept (host-side state such as
    int64 counts and float64 sums), instead of jnp arrays in JAX's default dtypes (which
    turns them into int32 and float32 unless x64 is on).
    check_meta: called with the meta entry before the leaves are matched to ``template``,
    so that a caller's check that the file is of its own run raises first, with its
    message."""
    path = Path(path)
    data = read_npz(path, "a checkpoint (.npz)")
    names = ["meta"] + [f"leaf_{i:04d}" for i in range(len(data) - 1)]
    if sorted(data) != sorted(names):
        raise ValueError(f"{path}: not a jaxslide checkpoint (entries {sorted(data)[:5]}...)")
    try:
        meta = json.loads(str(data["meta"]))
    except ValueError as e:
        raise ValueError(f"{path}: the checkpoint's meta entry is not JSON: {e}") from None
    if check_meta is not None:
        check_meta(meta)
    leaves = [data[name] for name in names[1:]]
    treedef = jax.tree_util.tree_structure(template)
    if treedef.num_leaves != len(leaves):
        raise ValueError(f"{path}: checkpoint holds {len(leaves)} arrays, this run expects "
                         f"{treedef.num_leaves}")
    convert = np.asarray if numpy else jnp.asarray
    return jax.tree_util.tree_unflatten(treedef, [convert(x) for x in leaves]), meta
