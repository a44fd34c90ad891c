"""The content-addressed artifact store (DESIGN.md section 3). Knows nothing about algorithms.

Two levels, as in Bazel's action cache: a *recipe key* (hash of everything a node's result
depends on) maps to the *content digests* of its outputs, and each content digest maps to
one zarr v3 group holding named arrays and JSON attributes.
"""

from store.artifact import Artifact
from store.hashing import array_digest, check_hex, file_digest, hash_struct
from store.store import GcReport, Ref, Store

__all__ = ["Artifact", "GcReport", "Ref", "Store", "array_digest", "check_hex", "file_digest", "hash_struct"]
