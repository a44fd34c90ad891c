"""Recipe keys: the hash of everything a node's result depends on, computed before running."""

from __future__ import annotations

import importlib
import importlib.metadata
from functools import lru_cache
from typing import Any

from pydantic import BaseModel

from flows.codehash import code_digest, module_closure, qualified_name
from flows.graph import Node, Out, Resource
from schemas.manifest import Recipe
from schemas.params import canonical_json
from schemas.task import task_libraries, task_version
from store.hashing import hash_struct


@lru_cache(maxsize=256)
def package_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def resolve_callable(path: str) -> Any:
    """Import `module:qualname` (what `qualified_name` produced)."""
    mod, _, qual = path.partition(":")
    obj: Any = importlib.import_module(mod)
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def edits_json(value: Any) -> Any:
    """JSON form of the edits a node reads (models, lists of models, plain JSON)."""
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, (list, tuple)):
        return [edits_json(v) for v in value]
    if isinstance(value, dict):
        return {str(k): edits_json(v) for k, v in value.items()}
    return value


def code_of(fn: Any) -> dict[str, str]:
    return module_closure(qualified_name(fn).partition(":")[0])


def resource_identity(res: Resource) -> dict[str, Any]:
    return {
        "factory": qualified_name(res.factory),
        "code": code_digest(code_of(res.factory)),
        "config_type": qualified_name(type(res.config)),
        "config": res.config.model_dump(mode="json"),
        "packages": {p: package_version(p) for p in res.packages},
    }


def build_recipe(node: Node, digests: dict[str, dict[str, str]]) -> Recipe:
    """The recipe of `node`, given the content digests of every upstream node's outputs."""

    def digest_of(ref: Out) -> str:
        return digests[ref.node][ref.output]

    inputs: dict[str, Any] = {}
    for name, ref in node.inputs.items():
        inputs[name] = [digest_of(r) for r in ref] if isinstance(ref, list) else digest_of(ref)
    edits = {k: edits_json(v) for k, v in node.edits.items()}
    canonical_json(edits)
    return Recipe(
        task=qualified_name(node.task),
        version=task_version(node.task),
        code=code_of(node.task),
        params_type=qualified_name(type(node.params)),
        params=node.params.model_dump(mode="json"),
        inputs=inputs,
        files={k: f.digest for k, f in node.files.items()},
        edits=edits,
        libraries={p: package_version(p) for p in task_libraries(node.task)},
        resources={k: resource_identity(r) for k, r in node.resources.items()},
    )


def recipe_key(recipe: Recipe, outputs: tuple[str, ...]) -> str:
    """The key: the recipe plus the output names the node promises."""
    return hash_struct("recipe", recipe.model_dump(mode="json"), list(outputs))
