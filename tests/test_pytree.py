"""Pytree names and content digests."""
import hashlib

import numpy as np

from urbanvla_jax.pytree import content_sha256


def test_the_content_digest_is_sha256_of_names_dtypes_shapes_and_bytes_in_name_order():
    tree = {"b": np.zeros((2,), np.int32), "a": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}}
    by_hand = hashlib.sha256()
    for name, array in (("a/w", tree["a"]["w"]), ("b", tree["b"])):
        by_hand.update(f"{name}\0{array.dtype.str}\0{array.shape}\0".encode() + array.tobytes())
    assert content_sha256(tree) == by_hand.hexdigest()


def test_the_content_digest_changes_with_any_value_name_or_dtype_and_not_with_layout():
    tree = {"a": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}}
    digest = content_sha256(tree)
    assert content_sha256({"a": {"w": np.asfortranarray(tree["a"]["w"])}}) == digest
    bumped = tree["a"]["w"].copy()
    bumped[1, 2] = np.nextafter(bumped[1, 2], np.inf)
    assert content_sha256({"a": {"w": bumped}}) != digest
    assert content_sha256({"a": {"v": tree["a"]["w"]}}) != digest
    assert content_sha256({"a": {"w": tree["a"]["w"].astype(np.float64)}}) != digest
    assert content_sha256({"a": {"w": tree["a"]["w"].reshape(3, 2)}}) != digest
