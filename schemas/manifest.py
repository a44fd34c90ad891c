"""Artifact manifests: where every array in the store came from."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from schemas.params import canonical_json

FORMAT = 1


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ArrayInfo(_Model):
    shape: tuple[int, ...]
    dtype: str


class OutputInfo(_Model):
    digest: str
    arrays: dict[str, ArrayInfo] = Field(default_factory=dict)


class Recipe(_Model):
    """Everything a node's result depends on; its canonical JSON is what the recipe key hashes.

    Inputs and files appear as content digests only: renaming a file or moving a node in
    the graph does not change a key, changing a byte does.
    """

    task: str
    version: int
    code: dict[str, str]
    params_type: str
    params: dict[str, Any]
    inputs: dict[str, str | list[str]] = Field(default_factory=dict)
    files: dict[str, str] = Field(default_factory=dict)
    edits: dict[str, Any] = Field(default_factory=dict)
    libraries: dict[str, str] = Field(default_factory=dict)
    resources: dict[str, Any] = Field(default_factory=dict)

    def canonical_json(self) -> str:
        return canonical_json(self.model_dump(mode="json"))


class InputLineage(_Model):
    node: str
    output: str
    digest: str
    key: str | None = None


class Manifest(_Model):
    format: int = FORMAT
    key: str
    node: str
    recipe: Recipe
    outputs: dict[str, OutputInfo]
    inputs: dict[str, InputLineage] = Field(default_factory=dict)
    files: dict[str, str] = Field(default_factory=dict, description="argument -> path at run time")
    wall_s: float = 0.0
    created: str = ""
    host: str = ""
    python: str = ""
