"""An artifact: named numeric arrays plus JSON attributes, identified by its content digest."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from schemas.manifest import ArrayInfo
from schemas.params import canonical_json
from store.hashing import array_digest, hash_struct, normalise_array


@dataclass(frozen=True)
class Artifact:
    """`arrays`: name -> numeric ndarray; `attrs`: JSON-able metadata (part of the digest)."""

    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in self.arrays:
            if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
                raise ValueError(f"artifact array names must be plain non-empty strings, got {name!r}")
        object.__setattr__(
            self, "arrays", {k: normalise_array(v, name=k) for k, v in sorted(self.arrays.items())}
        )
        canonical_json(self.attrs)  # refuse what JSON cannot hold before anything is written

    @cached_property
    def digest(self) -> str:
        return hash_struct(
            "artifact", {k: array_digest(v) for k, v in self.arrays.items()}, self.attrs
        )

    def info(self) -> dict[str, ArrayInfo]:
        return {k: ArrayInfo(shape=tuple(v.shape), dtype=v.dtype.str) for k, v in self.arrays.items()}

    @property
    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.arrays.values()))
