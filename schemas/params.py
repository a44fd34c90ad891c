"""Base class of every task's parameters, with the canonical JSON that recipe keys hash."""

from __future__ import annotations

import json
import math
from typing import Any

from pydantic import BaseModel, ConfigDict


def canonical_json(value: Any) -> str:
    """Deterministic JSON text of a JSON-able value.

    Keys sorted, no whitespace, UTF-8 kept, floats in Python's shortest round-trip form,
    NaN and infinities refused (they have no JSON spelling and would hash ambiguously).
    """

    def check(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"canonical JSON cannot encode the non-finite float {v!r}")
        if isinstance(v, dict):
            for k, item in v.items():
                if not isinstance(k, str):
                    raise ValueError(f"canonical JSON needs string keys, got {k!r}")
                check(item)
        elif isinstance(v, (list, tuple)):
            for item in v:
                check(item)
        return v

    return json.dumps(check(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


class TaskParams(BaseModel):
    """Parameters of one task: frozen, no unknown fields, defaults from the thesis.

    Every field that changes a task's result belongs here (and so in the recipe key);
    run hints that do not change results (workers, chunking for speed) do not.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    def canonical_json(self) -> str:
        return canonical_json(self.model_dump(mode="json"))


class NoParams(TaskParams):
    """For tasks that take no parameters."""
