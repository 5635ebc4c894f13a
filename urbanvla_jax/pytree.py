"""Pytree key paths as '/'-joined names: the keys of checkpoints, bundles and optimizer masks."""
from __future__ import annotations

import hashlib

import jax
import numpy as np


def path_to_str(path) -> str:
    """'/'-joined names of a ``jax.tree_util`` key path (dict keys, attributes, indices)."""
    parts = []
    for key in path:
        if isinstance(key, jax.tree_util.DictKey):
            parts.append(str(key.key))
        elif isinstance(key, jax.tree_util.GetAttrKey):
            parts.append(key.name)
        elif isinstance(key, jax.tree_util.SequenceKey):
            parts.append(str(key.idx))
        else:
            parts.append(str(key))
    return "/".join(parts)


def flatten_dict(tree) -> dict:
    """'/'-joined path -> leaf of a pytree (a nested dict of arrays, say)."""
    return {path_to_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def unflatten_dict(flat: dict) -> dict:
    """Inverse of ``flatten_dict`` for nested dicts: {"a/b": x} -> {"a": {"b": x}}."""
    tree: dict = {}
    for path, leaf in flat.items():
        *parents, name = path.split("/")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"path {path!r}: {part!r} is both a leaf and a subtree")
        if name in node:
            raise ValueError(f"path {path!r}: given twice, or a subtree and a leaf")
        node[name] = leaf
    return tree


def content_sha256(tree) -> str:
    """Hex sha256 of a pytree's content: each leaf's '/'-joined path, dtype, shape and bytes
    (C order), in path order. Two trees have the same digest exactly when they hold the same
    arrays under the same names, however they were loaded or sharded."""
    digest = hashlib.sha256()
    for name, leaf in sorted(flatten_dict(tree).items()):
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{name}\0{array.dtype.str}\0{array.shape}\0".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()
