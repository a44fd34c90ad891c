"""Pure hashing: tagged structures, arrays by (dtype, shape, bytes), files by content.

Every hash covers a structure led by a type tag (`hash_struct("recipe", ...)`), so hashes
of different kinds never collide. All digests are 64 lowercase hex characters (SHA-256).
Literal values are pinned in tests/test_hashing.py: changing anything here invalidates
every store, so do it only on purpose.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

import numpy as np

from schemas.params import canonical_json

HEX64 = re.compile(r"^[0-9a-f]{64}$")

#: numpy kinds an artifact may hold: bool, signed/unsigned int, float, complex.
ARRAY_KINDS = "biufc"


def check_hex(value: str, what: str = "key") -> str:
    """Refuse anything but a 64-hex digest, so user input never becomes a path part."""
    if not isinstance(value, str) or not HEX64.match(value):
        raise ValueError(f"{what} must be 64 lowercase hex characters, got {value!r}")
    return value


def hash_struct(tag: str, *parts: Any) -> str:
    """SHA-256 of the canonical JSON of `[tag, *parts]`."""
    return hashlib.sha256(canonical_json([tag, *parts]).encode("utf-8")).hexdigest()


def normalise_array(arr: np.ndarray, name: str = "array") -> np.ndarray:
    """C-contiguous, little-endian copy (or view) of `arr`; refuses object and other non-numeric dtypes."""
    a = np.asarray(arr)
    if a.dtype.kind not in ARRAY_KINDS:
        raise ValueError(
            f"{name}: artifacts hold numeric or bool arrays only, got dtype {a.dtype} "
            "(object, string and structured arrays cannot be stored without pickle)"
        )
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and np.little_endian is False):
        a = a.astype(a.dtype.newbyteorder("<"))
    # not np.ascontiguousarray: it turns 0-d arrays into 1-d ones
    return a if a.flags.c_contiguous else a.copy(order="C")


def array_digest(arr: np.ndarray) -> str:
    """Digest of an array's dtype, shape and bytes (C order, little-endian)."""
    a = normalise_array(arr)
    h = hashlib.sha256()
    h.update(canonical_json(["ndarray", a.dtype.str, list(a.shape)]).encode("utf-8"))
    h.update(memoryview(a).cast("B") if a.size else b"")
    return h.hexdigest()


def file_digest(path: Path | str) -> str:
    """Digest of a file's bytes (its name and times do not count)."""
    with open(path, "rb") as f:
        inner = hashlib.file_digest(f, "sha256").hexdigest()
    return hash_struct("file", inner)


def files_digest(digests: list[str]) -> str:
    """Digest of an ordered list of file digests (an image folder)."""
    return hash_struct("files", list(digests))
