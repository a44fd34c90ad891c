"""Pinned hash values: a change here invalidates every store, so it must be deliberate."""

import numpy as np
import pytest

from schemas.params import TaskParams, canonical_json
from store.artifact import Artifact
from store.hashing import array_digest, check_hex, file_digest, hash_struct


def test_canonical_json_is_sorted_compact_and_refuses_nan():
    assert canonical_json({"b": 1, "a": [1.5, "é", None]}) == '{"a":[1.5,"é",null],"b":1}'
    with pytest.raises(ValueError, match="non-finite"):
        canonical_json({"x": float("nan")})
    with pytest.raises(ValueError, match="string keys"):
        canonical_json({1: 2})


def test_hash_struct_pinned_and_tagged():
    # sha256(b'["recipe",{"a":1}]'), checkable with any sha256 tool
    assert hash_struct("recipe", {"a": 1}) == "790b2e5842fdb66c5d14b2de85c3ccb845654b4d721fb2aac76b6b1beb34f036"
    assert hash_struct("recipe", {"a": 1}) != hash_struct("artifact", {"a": 1})


def test_array_digest_pinned_and_covers_dtype_shape_bytes():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    assert array_digest(a) == "9e13418601fb6b39506a2bbc522d6d12560b61e11a72b7781ea175b6d8182e1e"
    assert array_digest(a) != array_digest(a.reshape(3, 2))
    assert array_digest(a) != array_digest(a.astype(np.float64))
    assert array_digest(a) == array_digest(np.asfortranarray(a))  # memory layout does not count
    assert array_digest(a) == array_digest(a.astype(">f4"))  # nor byte order
    b = a.copy()
    b[1, 2] += 1e-6
    assert array_digest(a) != array_digest(b)


def test_artifact_digest_covers_names_and_attrs():
    x = np.zeros(3, np.uint8)
    base = Artifact({"data": x}, {"kind": "ndarray"})
    assert base.digest == Artifact({"data": x.copy()}, {"kind": "ndarray"}).digest
    assert base.digest != Artifact({"other": x}, {"kind": "ndarray"}).digest
    assert base.digest != Artifact({"data": x}, {"kind": "dict"}).digest


def test_object_arrays_are_refused():
    with pytest.raises(ValueError, match="without pickle"):
        Artifact({"data": np.array([object()])})


def test_file_digest_is_content_only(tmp_path):
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"hello")
    b.write_bytes(b"hello")
    assert file_digest(a) == file_digest(b)
    b.write_bytes(b"hello!")
    assert file_digest(a) != file_digest(b)


def test_check_hex_refuses_path_parts():
    for bad in ("../etc", "A" * 64, "0" * 63, "0" * 64 + "/x", ""):
        with pytest.raises(ValueError, match="64 lowercase hex"):
            check_hex(bad)
    assert check_hex("0" * 64) == "0" * 64


def test_params_canonical_json_ignores_field_order():
    class P(TaskParams):
        b: int = 2
        a: float = 1.0

    assert P().canonical_json() == P(a=1.0, b=2).canonical_json() == '{"a":1.0,"b":2}'
