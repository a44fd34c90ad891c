"""Task values <-> store artifacts, typed by the consuming task's annotations.

A task returns an ndarray, a dataclass of arrays and JSON-able fields, a pydantic model,
a dict of arrays/JSON values, or a plain JSON value. What is stored is arrays plus JSON
attributes only (never pickle); decoding rebuilds the type the reading task asks for.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

import numpy as np
from pydantic import BaseModel, TypeAdapter

from store import Artifact


def _jsonable(value: Any, what: str) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, what) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v, what) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"{what}: cannot store a value of type {type(value).__name__} (arrays and JSON values only)")


def encode(value: Any, what: str = "output") -> Artifact:
    if isinstance(value, np.ndarray):
        return Artifact({"data": value}, {"kind": "ndarray"})
    if isinstance(value, BaseModel):
        return Artifact({}, {"kind": "model", "value": value.model_dump(mode="json")})
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        arrays, fields = {}, {}
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if isinstance(v, np.ndarray):
                arrays[f.name] = v
            else:
                fields[f.name] = _jsonable(v, f"{what}.{f.name}")
        return Artifact(arrays, {"kind": "dataclass", "fields": fields})
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        arrays = {k: v for k, v in value.items() if isinstance(v, np.ndarray)}
        rest = {k: _jsonable(v, f"{what}[{k!r}]") for k, v in value.items() if k not in arrays}
        return Artifact(arrays, {"kind": "dict", "fields": rest})
    return Artifact({}, {"kind": "json", "value": _jsonable(value, what)})


def decode(art: Artifact, target: Any = Any) -> Any:
    kind = art.attrs.get("kind")
    if kind == "ndarray":
        return art.arrays["data"]
    if kind == "dataclass":
        values = {**art.arrays, **art.attrs.get("fields", {})}
        if isinstance(target, type) and dataclasses.is_dataclass(target):
            hints = typing.get_type_hints(target)
            built = {}
            for f in dataclasses.fields(target):
                v = values[f.name]
                built[f.name] = v if isinstance(v, np.ndarray) else TypeAdapter(hints.get(f.name, Any)).validate_python(v)
            return target(**built)
        return values
    if kind == "dict":
        return {**art.arrays, **art.attrs.get("fields", {})}
    if kind in ("model", "json"):
        value = art.attrs.get("value")
        return value if target is Any else TypeAdapter(target).validate_python(value)
    raise ValueError(f"artifact of unknown kind {kind!r}")


def decode_fields(attrs: dict[str, Any]) -> dict[str, Any]:
    """The JSON fields of a dataclass or dict artifact from its attributes alone (its arrays
    left in the store): what metrics and flags read of large per-frame outputs."""
    kind = attrs.get("kind")
    if kind not in ("dataclass", "dict"):
        raise ValueError(f"artifact of kind {kind!r} has no fields to read apart from its arrays")
    return dict(attrs.get("fields", {}))
